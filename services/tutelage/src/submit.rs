//! Submitting an experiment to running services and waiting until every run has ended.
//!
//! Runs are assigned round-robin to the live instances of each service (so a second instance
//! takes a share), started a window at a time, and counted done when the recorder announces
//! their final state (complete, gap, aborted, abandoned, refused) after its rows are committed.
//!
//! The submitter watches the instances through their liveliness tokens. When an instance that
//! plays a run disappears, the run's attempt is ended (`Abort`, with the reason) and the run is
//! played again from its seed on live instances as the next attempt; lockstep runs are
//! deterministic, so the retried record equals a clean one. A recorder that disappears is not a
//! reason to play again: its runs are handed to a live recorder (the same `Start`, the same
//! attempt, another recorder), which gets what it lacks from the services' kept logs. A run
//! taught by a person cannot be played again: its attempt ends as aborted. A run is judged
//! stalled by its own progress (the steps its recorder has), never by how long it takes.

use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tracing::{info, warn};
use tutelage_bus::{Bus, BusError};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::{
    Assignment, Control, ControlMsg, RunId, RunSpec, RunState, RunStatus, Service,
};

#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("no live {0} instance on the bus")]
    NoInstance(&'static str),
    #[error("the recorder refused run {run}: {reason}")]
    Refused { run: RunId, reason: String },
    #[error("run {run} is not playing ({why}); nothing was sent")]
    NotPlaying { run: RunId, why: String },
    #[error("{0:?} is not a valid experiment or condition name")]
    BadName(String),
}

/// How many attempts a simulated run gets before it is left aborted.
pub const MAX_ATTEMPTS: u32 = 3;

/// The control message that starts attempt `attempt` of `spec` on the instances `instance_of`
/// names (a person's run is given to no simulated teacher). Every way of starting a run builds
/// it here.
pub fn start(
    spec: &RunSpec,
    seq: u64,
    attempt: u32,
    instance_of: impl Fn(Service) -> String,
) -> ControlMsg {
    let assignment = Assignment {
        attempt,
        environment: instance_of(Service::Environment),
        learner: instance_of(Service::Learner),
        teacher: if spec.taught_by_a_person() {
            tutelage_schemas::spec::HUMAN.to_owned()
        } else {
            instance_of(Service::Teacher)
        },
        recorder: instance_of(Service::Recorder),
    };
    ControlMsg {
        run: spec.run.clone(),
        seq,
        control: Control::Start {
            spec: spec.clone(),
            assignment,
        },
    }
}

/// The control message that ends attempt `attempt` of `run`.
pub fn abort(run: &RunId, seq: u64, attempt: u32, reason: String, abandoned: bool) -> ControlMsg {
    ControlMsg {
        run: run.clone(),
        seq,
        control: Control::Abort {
            attempt,
            reason,
            abandoned,
        },
    }
}

/// Waits up to `limit` until every service has a live instance on the bus.
pub async fn wait_for_instances(bus: &Bus, limit: Duration) -> Result<(), SubmitError> {
    tutelage_bus::wait_for_services(&bus.session, limit).await?;
    Ok(())
}

/// How the experiment went: each run's final state (in the plan's order) and what it took.
#[derive(Debug)]
pub struct Report {
    pub runs: Vec<(RunSpec, RunState)>,
    /// Attempts ended because a player disappeared or the run stalled, and played again.
    pub retried: usize,
    /// Runs handed to another recorder because theirs disappeared.
    pub handed_over: usize,
    /// When what happened happened (for `bench faults`).
    pub events: Vec<(Instant, Event)>,
}

/// Something the submitter did about a fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// An instance of this service that played runs disappeared.
    Disappeared(Service),
    /// A run's next attempt was started.
    PlayedAgain,
    /// A run was handed to another recorder.
    HandedOver,
}

impl Report {
    /// How many runs ended in each state, in the order complete, gap, aborted, abandoned,
    /// refused (states no run ended in are left out).
    pub fn counts(&self) -> Vec<(&'static str, usize)> {
        ["complete", "gap", "aborted", "abandoned", "refused"]
            .into_iter()
            .map(|k| (k, self.runs.iter().filter(|(_, s)| s.as_str() == k).count()))
            .filter(|(_, n)| *n > 0)
            .collect()
    }

    /// The complete runs with their measures, in the plan's order.
    pub fn complete(&self) -> Vec<(RunSpec, tutelage_schemas::Measures)> {
        self.runs
            .iter()
            .filter_map(|(s, st)| match st {
                RunState::Complete { measures } => Some((s.clone(), *measures)),
                _ => None,
            })
            .collect()
    }

    /// One line per run that did not end complete: its id, state and why.
    pub fn problems(&self) -> Vec<String> {
        self.runs
            .iter()
            .filter_map(|(s, st)| match st {
                RunState::Complete { .. } => None,
                RunState::Gap { missing } => Some(format!("{}: gap ({missing})", s.run)),
                RunState::Aborted { reason } => Some(format!("{}: aborted ({reason})", s.run)),
                RunState::Abandoned { reason } => Some(format!("{}: abandoned ({reason})", s.run)),
                other => Some(format!("{}: {}", s.run, other.as_str())),
            })
            .collect()
    }

    pub fn all_complete(&self) -> bool {
        self.runs
            .iter()
            .all(|(_, s)| matches!(s, RunState::Complete { .. }))
    }
}

/// One attempt under way.
struct InFlight {
    index: usize,
    attempt: u32,
    assignment: Assignment,
    /// The steps its recorder had at the last look, and when that number last changed.
    steps: u64,
    progress_at: Instant,
}

/// The live instances of each service, kept from the liveliness subscription.
#[derive(Default)]
struct Live {
    instances: HashMap<Service, Vec<String>>,
    turn: usize,
}

impl Live {
    fn all_present(&self) -> bool {
        Service::ALL
            .iter()
            .all(|s| self.instances.get(s).is_some_and(|v| !v.is_empty()))
    }

    fn pick(&self, service: Service, turn: usize) -> String {
        let v = &self.instances[&service];
        v[turn % v.len()].clone()
    }

    fn add(&mut self, service: Service, instance: &str) {
        let v = self.instances.entry(service).or_default();
        if !v.iter().any(|i| i == instance) {
            v.push(instance.to_owned());
            v.sort();
        }
    }

    fn remove(&mut self, service: Service, instance: &str) {
        if let Some(v) = self.instances.get_mut(&service) {
            v.retain(|i| i != instance);
        }
    }
}

fn instance_of(a: &Assignment, s: Service) -> &str {
    match s {
        Service::Environment => &a.environment,
        Service::Learner => &a.learner,
        Service::Teacher => &a.teacher,
        Service::Recorder => &a.recorder,
    }
}

/// A liveliness change: (service, instance, alive).
type Presence = (Service, String, bool);

/// Plays every run on the services, `window` at a time, until each has ended; a run with no
/// progress for `stall` is aborted (and played again, if it is simulated).
pub async fn run_all(
    bus: &Bus,
    runs: &[RunSpec],
    window: usize,
    progress: bool,
    stall: Duration,
) -> Result<Report, SubmitError> {
    let (ptx, mut presence) = mpsc::unbounded_channel::<Presence>();
    let _alive = bus
        .session
        .liveliness()
        .declare_subscriber(keys::all_alive())
        .history(true)
        .callback(move |sample| {
            if let Some((service, instance)) = keys::parse_alive(sample.key_expr().as_str()) {
                let alive = sample.kind() == zenoh::sample::SampleKind::Put;
                let _ = ptx.send((service, instance.to_owned(), alive));
            }
        })
        .await
        .map_err(BusError::from)?;
    // The instances alive now: the subscription's history, and a query to be sure.
    let mut live = Live::default();
    for (s, v) in tutelage_bus::discover(&bus.session, Duration::from_secs(1)).await? {
        for i in v {
            live.add(s, &i);
        }
    }
    let t0 = Instant::now();
    while !live.all_present() && t0.elapsed() < Duration::from_secs(10) {
        if let Ok(Some((service, instance, alive))) =
            tokio::time::timeout(Duration::from_millis(200), presence.recv()).await
        {
            if alive {
                live.add(service, &instance);
            } else {
                live.remove(service, &instance);
            }
        }
    }
    for s in Service::ALL {
        if live.instances.get(&s).is_none_or(|v| v.is_empty()) {
            return Err(SubmitError::NoInstance(s.as_str()));
        }
    }
    let (_sub, mut statuses) = bus.subscribe(&keys::all_runs(Topic::Status)).await?;
    let mut queue: VecDeque<(usize, u32)> = (0..runs.len()).map(|i| (i, 1)).collect();
    let mut flying: HashMap<RunId, InFlight> = HashMap::new();
    let mut orphans: Vec<RunId> = Vec::new();
    let mut ended: Vec<Option<RunState>> = vec![None; runs.len()];
    let (mut retried, mut handed_over, mut seq) = (0usize, 0usize, 0u64);
    let mut events = Vec::new();
    let mut done = 0;
    let t0 = Instant::now();
    let mut look = tokio::time::interval(stall.min(Duration::from_secs(20)) / 4);
    look.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    // Since when runs have waited for a service with no live instance.
    let mut waiting_since: Option<Instant> = None;
    while done < runs.len() {
        if live.all_present() || queue.is_empty() {
            waiting_since = None;
        } else if waiting_since.get_or_insert_with(Instant::now).elapsed() > stall {
            // Nobody to play them: they end aborted rather than wait for ever.
            let missing: Vec<&str> = Service::ALL
                .iter()
                .filter(|s| live.instances.get(s).is_none_or(|v| v.is_empty()))
                .map(|s| s.as_str())
                .collect();
            let reason = format!(
                "no live {} instance to play it for {} s",
                missing.join(" or "),
                stall.as_secs()
            );
            warn!(runs = queue.len(), reason = %reason, "giving up on the runs that wait");
            for (i, _) in queue.drain(..) {
                ended[i] = Some(RunState::Aborted {
                    reason: reason.clone(),
                });
                done += 1;
            }
            continue;
        }
        // Start what the window and the live instances allow.
        while live.all_present() && flying.len() < window.max(1) {
            let Some((i, attempt)) = queue.pop_front() else {
                break;
            };
            let spec = &runs[i];
            seq += 1;
            let turn = live.turn;
            live.turn += 1;
            let msg = start(spec, seq, attempt, |s| live.pick(s, turn));
            let Control::Start { assignment, .. } = &msg.control else {
                unreachable!()
            };
            let assignment = assignment.clone();
            bus.put(&keys::run(&spec.run, Topic::Control), &msg)?;
            if attempt > 1 {
                info!(run = %spec.run, attempt, "playing the run again");
                events.push((Instant::now(), Event::PlayedAgain));
            }
            flying.insert(
                spec.run.clone(),
                InFlight {
                    index: i,
                    attempt,
                    assignment,
                    steps: 0,
                    progress_at: Instant::now(),
                },
            );
        }
        tokio::select! {
            Some((service, instance, alive)) = presence.recv() => {
                if alive {
                    live.add(service, &instance);
                    if service == Service::Recorder {
                        for run in std::mem::take(&mut orphans) {
                            handed_over += hand_over(bus, runs, &mut flying, &live, &run, &mut seq, &mut events)? as usize;
                        }
                    }
                    continue;
                }
                live.remove(service, &instance);
                let hit: Vec<RunId> = flying
                    .iter()
                    .filter(|(_, f)| instance_of(&f.assignment, service) == instance)
                    .map(|(r, _)| r.clone())
                    .collect();
                if !hit.is_empty() {
                    events.push((Instant::now(), Event::Disappeared(service)));
                    warn!(service = service.as_str(), instance = %instance, runs = hit.len(), "an instance playing runs disappeared");
                }
                for run in hit {
                    if service == Service::Recorder {
                        if live.instances.get(&Service::Recorder).is_some_and(|v| !v.is_empty()) {
                            handed_over += hand_over(bus, runs, &mut flying, &live, &run, &mut seq, &mut events)? as usize;
                        } else {
                            orphans.push(run);
                        }
                        continue;
                    }
                    let reason = format!("the {} instance {instance} disappeared", service.as_str());
                    let f = flying.remove(&run).expect("in flight");
                    // Played again first: its place in the window was taken by the dead.
                    if let Some(again) = end_attempt(bus, runs, &run, &f, reason, &mut seq, &mut ended, &mut done)? {
                        retried += 1;
                        queue.push_front(again);
                    }
                }
            }
            Some(raw) = statuses.recv() => {
                let Some(status) = bus.decode::<RunStatus>(&raw) else { continue };
                if !status.state.is_final() {
                    continue;
                }
                let Some(f) = flying.get(&status.run) else { continue };
                if f.attempt != status.attempt {
                    continue;
                }
                let f = flying.remove(&status.run).expect("in flight");
                if let RunState::Refused { reason } = &status.state {
                    // Every run of the plan would be refused alike: stop at the first.
                    return Err(SubmitError::Refused { run: status.run, reason: reason.clone() });
                }
                ended[f.index] = Some(status.state);
                done += 1;
                if progress && (done % 10 == 0 || done == runs.len()) {
                    eprintln!("  {done}/{} sessions ended ({:.1} s)", runs.len(), t0.elapsed().as_secs_f64());
                }
            }
            _ = look.tick() => {
                // A run is stalled when its recorder has seen no new step for `stall`.
                let mut stalled = Vec::new();
                let mut asks = tokio::task::JoinSet::new();
                for run in flying.keys() {
                    let (bus, run) = (bus.clone(), run.clone());
                    asks.spawn(async move {
                        let steps = bus.run_steps(&run, Duration::from_secs(2)).await;
                        (run, steps)
                    });
                }
                while let Some(Ok((run, steps))) = asks.join_next().await {
                    let Some(f) = flying.get_mut(&run) else { continue };
                    match steps {
                        Ok(Some(n)) if n != f.steps => {
                            f.steps = n;
                            f.progress_at = Instant::now();
                        }
                        _ if f.progress_at.elapsed() > stall => stalled.push(run),
                        _ => {}
                    }
                }
                for run in stalled {
                    let f = flying.remove(&run).expect("in flight");
                    let reason = format!("no progress for {} s (step {})", stall.as_secs(), f.steps);
                    warn!(run = %run, attempt = f.attempt, reason = %reason, "stalled");
                    if let Some(again) = end_attempt(bus, runs, &run, &f, reason, &mut seq, &mut ended, &mut done)? {
                        retried += 1;
                        queue.push_back(again);
                    }
                }
            }
        }
    }
    let runs = runs
        .iter()
        .cloned()
        .zip(ended)
        .map(|(s, e)| (s, e.expect("every run ended")))
        .collect();
    Ok(Report {
        runs,
        retried,
        handed_over,
        events,
    })
}

/// Ends the attempt `f` of `run` (an `Abort` with the reason): the next attempt to play, or,
/// for a run taught by a person or out of attempts, `None` (it has ended as aborted).
#[allow(clippy::too_many_arguments)]
fn end_attempt(
    bus: &Bus,
    runs: &[RunSpec],
    run: &RunId,
    f: &InFlight,
    reason: String,
    seq: &mut u64,
    ended: &mut [Option<RunState>],
    done: &mut usize,
) -> Result<Option<(usize, u32)>, SubmitError> {
    *seq += 1;
    let msg = abort(run, *seq, f.attempt, reason.clone(), false);
    bus.put(&keys::run(run, Topic::Control), &msg)?;
    if runs[f.index].taught_by_a_person() || f.attempt >= MAX_ATTEMPTS {
        ended[f.index] = Some(RunState::Aborted { reason });
        *done += 1;
        Ok(None)
    } else {
        Ok(Some((f.index, f.attempt + 1)))
    }
}

/// Gives the recording of `run` (in flight) to a live recorder: the same `Start`, the same
/// attempt, another recorder. Whether it was handed over (it is still in flight).
fn hand_over(
    bus: &Bus,
    runs: &[RunSpec],
    flying: &mut HashMap<RunId, InFlight>,
    live: &Live,
    run: &RunId,
    seq: &mut u64,
    events: &mut Vec<(Instant, Event)>,
) -> Result<bool, SubmitError> {
    let Some(f) = flying.get_mut(run) else {
        return Ok(false);
    };
    let recorder = live.pick(Service::Recorder, f.index);
    info!(run = %run, attempt = f.attempt, recorder = %recorder, "handing the run to another recorder");
    f.assignment.recorder = recorder;
    *seq += 1;
    let a = f.assignment.clone();
    let msg = start(&runs[f.index], *seq, f.attempt, |s| {
        instance_of(&a, s).to_owned()
    });
    bus.put(&keys::run(run, Topic::Control), &msg)?;
    f.progress_at = Instant::now();
    events.push((Instant::now(), Event::HandedOver));
    Ok(true)
}

/// Sends a strategy change to one run, or to every run of a condition.
pub async fn set_strategy(
    bus: &Bus,
    target: StrategyTarget,
    strategy: tutelage_schemas::PluginSpec,
) -> Result<(), SubmitError> {
    let (key, run) = match &target {
        StrategyTarget::Run(r) => {
            // A change for a run that is not playing would be heard by nobody.
            let why = match bus.run_status(r, Duration::from_secs(2)).await? {
                RunState::Running => None,
                RunState::Unknown => Some("no recorder on the bus knows it".to_owned()),
                RunState::Complete { .. } => Some("it is over and recorded".to_owned()),
                RunState::Gap { missing } => Some(format!("it is over, with a gap: {missing}")),
                RunState::Refused { reason } => Some(format!("the recorder refused it: {reason}")),
                RunState::Aborted { reason } => Some(format!("it was aborted: {reason}")),
                RunState::Abandoned { reason } => Some(format!("its teacher left: {reason}")),
            };
            if let Some(why) = why {
                return Err(SubmitError::NotPlaying {
                    run: r.clone(),
                    why,
                });
            }
            (keys::run(r, Topic::Control), r.clone())
        }
        StrategyTarget::Condition {
            experiment,
            condition,
        } => (
            keys::condition_control(experiment, condition),
            RunId::new(format!("{experiment}.{condition}"))
                .map_err(|e| SubmitError::BadName(e.0))?,
        ),
    };
    let msg = ControlMsg {
        run,
        seq: 1,
        control: Control::SetStrategy { strategy },
    };
    bus.put(&key, &msg)?;
    Ok(())
}

pub enum StrategyTarget {
    Run(RunId),
    Condition {
        experiment: String,
        condition: String,
    },
}
