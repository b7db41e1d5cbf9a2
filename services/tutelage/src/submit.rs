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
use tutelage_schemas::validate::Invalid;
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
        resume: None,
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

/// The control message that starts attempt `attempt` of a person's session carried on from an
/// earlier attempt by fresh instances (`resume`: what its learner took, `docs/protocol.md`).
pub fn resume(
    spec: &RunSpec,
    seq: u64,
    attempt: u32,
    resume: tutelage_schemas::Resume,
    instance_of: impl Fn(Service) -> String,
) -> ControlMsg {
    let mut msg = start(spec, seq, attempt, instance_of);
    if let Control::Start { assignment, .. } = &mut msg.control {
        assignment.resume = Some(Box::new(resume));
    }
    msg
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

/// Whether runs can be played by these live instances: the four services, or a worker and a
/// recorder.
fn can_play(instances: &HashMap<Service, Vec<String>>) -> bool {
    let has = |s: &Service| instances.get(s).is_some_and(|v| !v.is_empty());
    Service::ALL.iter().all(has) || [Service::Worker, Service::Recorder].iter().all(has)
}

/// Waits up to `limit` until every service has a live instance on the bus, or a worker and a
/// recorder do (workers play whole simulated runs).
pub async fn wait_for_instances(bus: &Bus, limit: Duration) -> Result<(), SubmitError> {
    let t0 = Instant::now();
    loop {
        let found = tutelage_bus::discover(&bus.session, Duration::from_millis(500)).await?;
        if can_play(&found) {
            return Ok(());
        }
        if t0.elapsed() > limit {
            return Err(BusError::NotAllUp(limit, format!("{found:?}")).into());
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// How the experiment went: each run's final state (in the plan's order) and what it took.
#[derive(Debug)]
pub struct Report {
    pub runs: Vec<(RunSpec, RunState)>,
    /// Runs the recorders' files held for good before the submission: answered with their
    /// recorded state, not played again.
    pub already: usize,
    /// Runs the files held as cut short (an attempt still `running` there that nobody records,
    /// a simulated run's gap or abort): played again whole as their next attempt.
    pub resumed: usize,
    /// Attempts ended because a player disappeared, the run stalled or its record had a gap,
    /// and played again.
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
    /// Runs are played by workers (each run's environment, learner and teacher one worker),
    /// not by the services.
    workers: bool,
    /// Players of a run that stalled: no more runs go to them while another instance of their
    /// service is live (a player that takes runs and never plays them, or a paused one, would
    /// otherwise keep getting its share).
    benched: std::collections::HashSet<String>,
}

impl Live {
    /// The services a run needs: a worker and a recorder, or the four.
    fn needed(&self) -> &'static [Service] {
        if self.workers {
            &[Service::Worker, Service::Recorder]
        } else {
            &Service::ALL
        }
    }

    fn all_present(&self) -> bool {
        self.needed()
            .iter()
            .all(|s| self.instances.get(s).is_some_and(|v| !v.is_empty()))
    }

    /// The instance that plays `service`'s part of the run started at `turn`.
    fn pick(&self, service: Service, turn: usize) -> String {
        let service = match service {
            Service::Recorder => Service::Recorder,
            _ if self.workers => Service::Worker,
            s => s,
        };
        let v = &self.instances[&service];
        let fit: Vec<&String> = v.iter().filter(|i| !self.benched.contains(*i)).collect();
        if fit.is_empty() {
            v[turn % v.len()].clone()
        } else {
            fit[turn % fit.len()].clone()
        }
    }

    /// No more runs for the players of a stalled run; whether any was not benched before.
    fn bench(&mut self, a: &Assignment) -> Vec<String> {
        let mut newly = Vec::new();
        for s in [Service::Environment, Service::Learner, Service::Teacher] {
            let i = instance_of(a, s);
            if self.benched.insert(i.to_owned()) {
                newly.push(i.to_owned());
            }
        }
        newly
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
        Service::Worker => &a.environment,
    }
}

/// A liveliness change: (service, instance, alive).
type Presence = (Service, String, bool);

/// An experiment being played: what waits, what plays, what is being aborted, what ended.
struct Submission<'a> {
    bus: &'a Bus,
    runs: &'a [RunSpec],
    live: Live,
    /// (run index, attempt) to start, first first.
    queue: VecDeque<(usize, u32)>,
    flying: HashMap<RunId, InFlight>,
    /// Attempts whose `Abort` was sent: the recorder's answer (its final status for that
    /// attempt) says whether it ended aborted, or had already ended otherwise.
    aborting: HashMap<RunId, (InFlight, Instant)>,
    /// Runs whose recorder died while no other was live.
    orphans: Vec<RunId>,
    ended: Vec<Option<RunState>>,
    /// Each run's first attempt in this submission (1, or the next after one the file holds).
    first_attempt: Vec<u32>,
    done: usize,
    retried: usize,
    handed_over: usize,
    seq: u64,
    events: Vec<(Instant, Event)>,
}

impl Submission<'_> {
    fn next_seq(&mut self) -> u64 {
        self.seq += 1;
        self.seq
    }

    fn finish(&mut self, index: usize, state: RunState) {
        self.ended[index] = Some(state);
        self.done += 1;
    }

    /// Starts what the window and the live instances allow.
    fn start_queued(&mut self, window: usize) -> Result<(), SubmitError> {
        while self.live.all_present() && self.flying.len() + self.aborting.len() < window.max(1) {
            let Some((i, attempt)) = self.queue.pop_front() else {
                break;
            };
            let spec = &self.runs[i];
            let (seq, turn) = (self.next_seq(), self.live.turn);
            self.live.turn += 1;
            let msg = start(spec, seq, attempt, |s| self.live.pick(s, turn));
            let Control::Start { assignment, .. } = &msg.control else {
                unreachable!()
            };
            let assignment = assignment.clone();
            self.bus.put(&keys::run(&spec.run, Topic::Control), &msg)?;
            if attempt > 1 {
                info!(run = %spec.run, attempt, "playing the run again");
                self.events.push((Instant::now(), Event::PlayedAgain));
            }
            let f = InFlight {
                index: i,
                attempt,
                assignment,
                steps: 0,
                progress_at: Instant::now(),
            };
            self.flying.insert(spec.run.clone(), f);
        }
        Ok(())
    }

    /// Asks for the end of `run`'s attempt (in flight): its players drop it, and the recorder
    /// answers with how the attempt ended.
    fn request_abort(&mut self, run: &RunId, reason: String) -> Result<(), SubmitError> {
        let Some(f) = self.flying.remove(run) else {
            return Ok(());
        };
        let msg = abort(run, self.next_seq(), f.attempt, reason, false);
        self.bus.put(&keys::run(run, Topic::Control), &msg)?;
        self.aborting.insert(run.clone(), (f, Instant::now()));
        Ok(())
    }

    /// Attempt `f` ended aborted: the run is played again (first, if `first`), unless a person
    /// taught it or it is out of attempts.
    fn after_abort(&mut self, f: InFlight, reason: String, first: bool) {
        self.again_or(f, RunState::Aborted { reason }, first);
    }

    /// Attempt `f` ended in `state` (aborted, or a gap): the run is played again from its seed
    /// as the next attempt (first, if `first`), unless a person taught it or this submission
    /// has given it [`MAX_ATTEMPTS`] attempts; then it ends in `state`.
    fn again_or(&mut self, f: InFlight, state: RunState, first: bool) {
        let tried = f.attempt + 1 - self.first_attempt[f.index];
        if self.runs[f.index].taught_by_a_person() || tried >= MAX_ATTEMPTS {
            self.finish(f.index, state);
        } else {
            self.retried += 1;
            let again = (f.index, f.attempt + 1);
            if first {
                self.queue.push_front(again);
            } else {
                self.queue.push_back(again);
            }
        }
    }

    /// A liveliness token appeared or went.
    fn presence(
        &mut self,
        service: Service,
        instance: &str,
        alive: bool,
    ) -> Result<(), SubmitError> {
        if alive {
            self.live.add(service, instance);
            if service == Service::Recorder {
                for run in std::mem::take(&mut self.orphans) {
                    self.hand_over(&run)?;
                }
            }
            return Ok(());
        }
        self.live.remove(service, instance);
        let hit: Vec<RunId> = self
            .flying
            .iter()
            .filter(|(_, f)| instance_of(&f.assignment, service) == instance)
            .map(|(r, _)| r.clone())
            .collect();
        if !hit.is_empty() {
            self.events
                .push((Instant::now(), Event::Disappeared(service)));
            warn!(service = service.as_str(), instance = %instance, runs = hit.len(), "an instance playing runs disappeared");
        }
        for run in hit {
            if service == Service::Recorder {
                if self
                    .live
                    .instances
                    .get(&Service::Recorder)
                    .is_some_and(|v| !v.is_empty())
                {
                    self.hand_over(&run)?;
                } else {
                    self.orphans.push(run);
                }
            } else {
                let reason = format!("the {} instance {instance} disappeared", service.as_str());
                self.request_abort(&run, reason)?;
            }
        }
        if service == Service::Recorder {
            // Aborts that recorder would have answered: ended here, as no one else will.
            let unanswered: Vec<RunId> = self
                .aborting
                .iter()
                .filter(|(_, (f, _))| f.assignment.recorder == instance)
                .map(|(r, _)| r.clone())
                .collect();
            for run in unanswered {
                let (f, _) = self.aborting.remove(&run).expect("aborting");
                self.after_abort(f, format!("its recorder {instance} disappeared"), true);
            }
        }
        Ok(())
    }

    /// The recorder of `run`'s attempt in flight (or being aborted).
    fn recorder_of(&self, run: &RunId) -> Option<&str> {
        self.flying
            .get(run)
            .or_else(|| self.aborting.get(run).map(|(f, _)| f))
            .map(|f| f.assignment.recorder.as_str())
    }

    /// A run's status from its recorder: the end of an attempt in flight, or the answer to an
    /// abort. Refused: every run of the plan would be, so the submission stops.
    fn status(
        &mut self,
        status: RunStatus,
        progress: bool,
        t0: Instant,
    ) -> Result<(), SubmitError> {
        if !status.state.is_final() {
            return Ok(());
        }
        let f = if self
            .flying
            .get(&status.run)
            .is_some_and(|f| f.attempt == status.attempt)
        {
            self.flying.remove(&status.run).expect("in flight")
        } else if self
            .aborting
            .get(&status.run)
            .is_some_and(|(f, _)| f.attempt == status.attempt)
        {
            let (f, _) = self.aborting.remove(&status.run).expect("aborting");
            if let RunState::Aborted { reason } = status.state {
                self.after_abort(f, reason, true);
                return Ok(());
            }
            f
        } else {
            return Ok(());
        };
        if let RunState::Refused { reason } = &status.state {
            return Err(SubmitError::Refused {
                run: status.run,
                reason: reason.clone(),
            });
        }
        // A record with a gap is not a result: a simulated run is played again whole.
        if let RunState::Gap { missing } = &status.state {
            warn!(run = %status.run, attempt = f.attempt, missing = %missing, "the record has a gap: playing the run again");
            self.again_or(f, status.state, true);
            return Ok(());
        }
        self.finish(f.index, status.state);
        if progress && (self.done % 10 == 0 || self.done == self.runs.len()) {
            eprintln!(
                "  {}/{} sessions ended ({:.1} s)",
                self.done,
                self.runs.len(),
                t0.elapsed().as_secs_f64()
            );
        }
        Ok(())
    }

    /// Aborts the runs with no new recorded step for `stall` (the steps are asked of the
    /// recorders), and ends as aborted the aborts nobody answered within `stall`.
    async fn look_for_stalls(&mut self, stall: Duration) -> Result<(), SubmitError> {
        let mut asks = tokio::task::JoinSet::new();
        for run in self.flying.keys() {
            let (bus, run) = (self.bus.clone(), run.clone());
            asks.spawn(async move {
                let steps = bus.run_steps(&run, Duration::from_secs(2)).await;
                (run, steps)
            });
        }
        let mut stalled = Vec::new();
        while let Some(Ok((run, steps))) = asks.join_next().await {
            let Some(f) = self.flying.get_mut(&run) else {
                continue;
            };
            match steps {
                Ok(Some(n)) if n != f.steps => {
                    f.steps = n;
                    f.progress_at = Instant::now();
                }
                _ if f.progress_at.elapsed() > stall => stalled.push((run, f.steps, f.attempt)),
                _ => {}
            }
        }
        for (run, steps, attempt) in stalled {
            let reason = format!("no progress for {} s (step {steps})", stall.as_secs());
            warn!(run = %run, attempt, reason = %reason, "stalled");
            if let Some(f) = self.flying.get(&run) {
                for i in self.live.bench(&f.assignment) {
                    warn!(instance = %i, "a player of a stalled run: no more runs go to it while another instance of its service is live");
                }
            }
            self.request_abort(&run, reason)?;
        }
        let unanswered: Vec<RunId> = self
            .aborting
            .iter()
            .filter(|(_, (_, at))| at.elapsed() > stall)
            .map(|(r, _)| r.clone())
            .collect();
        for run in unanswered {
            let (f, _) = self.aborting.remove(&run).expect("aborting");
            self.after_abort(
                f,
                format!("no answer to its abort for {} s", stall.as_secs()),
                false,
            );
        }
        Ok(())
    }

    /// Ends as aborted the runs that have waited `stall` for a service with no live instance.
    fn give_up_waiting(&mut self, stall: Duration) {
        let missing: Vec<&str> = self
            .live
            .needed()
            .iter()
            .filter(|s| self.live.instances.get(s).is_none_or(|v| v.is_empty()))
            .map(|s| s.as_str())
            .collect();
        let reason = format!(
            "no live {} instance to play it for {} s",
            missing.join(" or "),
            stall.as_secs()
        );
        warn!(runs = self.queue.len(), reason = %reason, "giving up on the runs that wait");
        for (i, _) in std::mem::take(&mut self.queue) {
            self.finish(
                i,
                RunState::Aborted {
                    reason: reason.clone(),
                },
            );
        }
    }

    /// Asks the recorders what their files hold of each queued run (in parallel): a run recorded
    /// for good ends at once with its recorded state; a run the files hold at attempt `a`, not
    /// whole, is queued as attempt `a + 1` (its earlier rows are replaced). How many of each.
    async fn ask_the_files(&mut self) -> Result<(usize, usize), SubmitError> {
        let queued: Vec<usize> = self.queue.iter().map(|(i, _)| *i).collect();
        let specs: Vec<&RunSpec> = queued.iter().map(|&i| &self.runs[i]).collect();
        let answers = queued
            .iter()
            .copied()
            .zip(ask_files(self.bus, &specs, Duration::ZERO).await?);
        let (mut already, mut resumed) = (0, 0);
        let mut queue = VecDeque::new();
        for (i, status) in answers {
            match status.state {
                RunState::Refused { reason } => {
                    return Err(SubmitError::Refused {
                        run: status.run,
                        reason,
                    })
                }
                s if s.is_final() => {
                    already += 1;
                    self.finish(i, s);
                }
                _ if status.attempt > 0 => {
                    resumed += 1;
                    info!(run = %status.run, recorded_attempt = status.attempt, "cut short before: playing it again whole");
                    self.first_attempt[i] = status.attempt + 1;
                    queue.push_back((i, status.attempt + 1));
                }
                _ => queue.push_back((i, 1)),
            }
        }
        self.queue = queue;
        Ok((already, resumed))
    }

    /// Gives the recording of `run` (in flight) to a live recorder: the same `Start`, the same
    /// attempt, another recorder.
    fn hand_over(&mut self, run: &RunId) -> Result<(), SubmitError> {
        let Some(f) = self.flying.get(run) else {
            return Ok(());
        };
        let recorder = self.live.pick(Service::Recorder, f.index);
        info!(run = %run, attempt = f.attempt, recorder = %recorder, "handing the run to another recorder");
        let seq = self.next_seq();
        let f = self.flying.get_mut(run).expect("in flight");
        f.assignment.recorder = recorder;
        f.progress_at = Instant::now();
        let a = f.assignment.clone();
        let msg = start(&self.runs[f.index], seq, f.attempt, |s| {
            instance_of(&a, s).to_owned()
        });
        self.bus.put(&keys::run(run, Topic::Control), &msg)?;
        self.handed_over += 1;
        self.events.push((Instant::now(), Event::HandedOver));
        Ok(())
    }
}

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
    let mut sub = Submission {
        bus,
        runs,
        live: Live::default(),
        queue: (0..runs.len()).map(|i| (i, 1)).collect(),
        flying: HashMap::new(),
        aborting: HashMap::new(),
        orphans: Vec::new(),
        ended: vec![None; runs.len()],
        first_attempt: vec![1; runs.len()],
        done: 0,
        retried: 0,
        handed_over: 0,
        seq: 0,
        events: Vec::new(),
    };
    // The instances alive now: the subscription's history, and a query to be sure.
    for (s, v) in tutelage_bus::discover(&bus.session, Duration::from_secs(1)).await? {
        for i in v {
            sub.live.add(s, &i);
        }
    }
    let t0 = Instant::now();
    // Until either way of playing has what it needs: the four services, or a worker and a
    // recorder (the liveliness history may come in after the query's answer).
    while !can_play(&sub.live.instances) && t0.elapsed() < Duration::from_secs(10) {
        if let Ok(Some((service, instance, alive))) =
            tokio::time::timeout(Duration::from_millis(200), presence.recv()).await
        {
            sub.presence(service, &instance, alive)?;
        }
    }
    // Workers play whole simulated runs when any is live; a person's run needs the services.
    sub.live.workers = sub
        .live
        .instances
        .get(&Service::Worker)
        .is_some_and(|v| !v.is_empty())
        && runs.iter().all(|r| !r.taught_by_a_person());
    // Then wait only for what that way of playing needs (not the services, if workers play).
    while !sub.live.all_present() && t0.elapsed() < Duration::from_secs(10) {
        if let Ok(Some((service, instance, alive))) =
            tokio::time::timeout(Duration::from_millis(200), presence.recv()).await
        {
            sub.presence(service, &instance, alive)?;
        }
    }
    for s in sub.live.needed() {
        if sub.live.instances.get(s).is_none_or(|v| v.is_empty()) {
            return Err(SubmitError::NoInstance(s.as_str()));
        }
    }
    if progress {
        let count = |s: Service| sub.live.instances.get(&s).map_or(0, Vec::len);
        let (w, r) = (count(Service::Worker), count(Service::Recorder));
        let plural = |n: usize| if n == 1 { "" } else { "s" };
        if sub.live.workers {
            eprintln!(
                "  played by {w} worker{} (whole runs in their processes), recorded by {r} recorder{}",
                plural(w),
                plural(r)
            );
        } else {
            eprintln!(
                "  played by the services (environment, learner, teacher), recorded by {r} recorder{}",
                plural(r)
            );
        }
    }
    let (_sub, mut statuses) = bus.subscribe(&keys::all_runs(Topic::Status)).await?;
    // What the files hold already: a run recorded for good is answered at once; one cut short
    // by an interruption is played again whole, as the attempt after the file's.
    let (already, resumed) = sub.ask_the_files().await?;
    if progress && already + resumed > 0 {
        eprintln!(
            "  {already} runs already recorded (not played again), {resumed} cut short before (played again whole)"
        );
    }
    let mut look = tokio::time::interval(stall.min(Duration::from_secs(20)) / 4);
    look.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    // Since when runs have waited for a service with no live instance.
    let mut waiting_since: Option<Instant> = None;
    while sub.done < runs.len() {
        if sub.live.all_present() || sub.queue.is_empty() {
            waiting_since = None;
        } else if waiting_since.get_or_insert_with(Instant::now).elapsed() > stall {
            // Nobody to play them: they end aborted rather than wait for ever.
            sub.give_up_waiting(stall);
            continue;
        }
        sub.start_queued(window)?;
        tokio::select! {
            Some((service, instance, alive)) = presence.recv() => sub.presence(service, &instance, alive)?,
            Some(raw) = statuses.recv() => {
                if let Some(status) = bus.decode::<RunStatus>(&raw) {
                    // Only the run's own recorder says how it ended.
                    let from = keys::parse_run_key(&raw.key).and_then(|k| k.instance);
                    if sub.recorder_of(&status.run).is_some_and(|r| Some(r) != from) {
                        bus.reject(&raw.key, &Invalid::NotAssigned {
                            key: raw.key.clone(),
                            assigned: format!("recorder {}", sub.recorder_of(&status.run).unwrap_or_default()),
                        });
                        continue;
                    }
                    sub.status(status, progress, t0)?;
                }
            }
            _ = look.tick() => sub.look_for_stalls(stall).await?,
        }
    }
    let Submission {
        ended,
        retried,
        handed_over,
        events,
        ..
    } = sub;
    Ok(Report {
        runs: runs
            .iter()
            .cloned()
            .zip(ended)
            .map(|(s, e)| (s, e.expect("every run ended")))
            .collect(),
        already,
        resumed,
        retried,
        handed_over,
        events,
    })
}

/// What the recorders' files hold of each of `specs`, in their order ([`Bus::recorded_state`]),
/// 64 questions at a time. A recorder says `Running` of a run whose status it has published
/// until its own loop has heard the commit: such an answer is asked again for up to `settle`.
async fn ask_files(
    bus: &Bus,
    specs: &[&RunSpec],
    settle: Duration,
) -> Result<Vec<RunStatus>, SubmitError> {
    const AT_ONCE: usize = 64;
    let mut answers = Vec::with_capacity(specs.len());
    for chunk in specs.chunks(AT_ONCE) {
        let mut asks = tokio::task::JoinSet::new();
        for (n, spec) in chunk.iter().enumerate() {
            let (bus, run, plan) = (bus.clone(), spec.run.clone(), spec.plan.clone());
            asks.spawn(async move {
                let t0 = Instant::now();
                loop {
                    let s = bus
                        .recorded_state(&run, &plan, Duration::from_secs(2))
                        .await;
                    match &s {
                        Ok(st) if st.state == RunState::Running && t0.elapsed() < settle => {
                            tokio::time::sleep(Duration::from_millis(50)).await;
                        }
                        _ => return (n, s),
                    }
                }
            });
        }
        let mut got = Vec::with_capacity(chunk.len());
        while let Some(joined) = asks.join_next().await {
            let (n, s) = joined.expect("a status query");
            got.push((n, s?));
        }
        got.sort_by_key(|(n, _)| *n);
        answers.extend(got.into_iter().map(|(_, s)| s));
    }
    Ok(answers)
}

/// How long [`verify`] waits for a recorder that still calls a run running.
const VERIFY_WAIT: Duration = Duration::from_secs(10);

/// Asks the recorders' files again, after the submission, for the state of every run the report
/// calls complete: each line says of one run that the file does not hold it complete (so the
/// summary would count a run that is not in the record). Empty when they agree.
pub async fn verify(bus: &Bus, report: &Report) -> Result<Vec<String>, SubmitError> {
    let complete: Vec<&RunSpec> = report
        .runs
        .iter()
        .filter(|(_, s)| matches!(s, RunState::Complete { .. }))
        .map(|(spec, _)| spec)
        .collect();
    let mut out = Vec::new();
    for s in ask_files(bus, &complete, VERIFY_WAIT).await? {
        let run = &s.run;
        if !matches!(s.state, RunState::Complete { .. }) {
            let held = match &s.state {
                RunState::Unknown if s.attempt == 0 => "nothing of it".to_owned(),
                RunState::Unknown => format!("attempt {} as running", s.attempt),
                RunState::Running => format!(
                    "attempt {} as still being recorded after {} s",
                    s.attempt,
                    VERIFY_WAIT.as_secs()
                ),
                other => format!("attempt {} as {}", s.attempt, other.as_str()),
            };
            out.push(format!(
                "{run}: announced complete, but the database holds {held}"
            ));
        }
    }
    out.sort();
    Ok(out)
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
