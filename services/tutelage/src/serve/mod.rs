//! The four services: each a core from its crate behind a thin Zenoh adapter; and the worker,
//! which plays whole simulated runs with the cores side by side (the in-memory runner).
//!
//! Every adapter has the same shape: subscribe to its keys, announce itself with a liveliness
//! token, then take messages — decode (rejections are counted and logged by
//! [`tutelage_bus::Bus::decode`]), hand the message to the core of its run, publish what the core
//! returns — until SIGINT or SIGTERM.
//!
//! A step's messages (observation, feedback, decision) are taken in Zenoh's callback, on the
//! thread that received them, with the service's state behind a mutex: handing each to the
//! service's task cost a thread wake-up per hop, and a step is three hops. Everything else
//! (starting a run, readiness, strategy changes, real-time timers) goes through a channel to
//! the service's task. The recorder takes everything through its channel: it is on no step's
//! path.

pub mod environment;
pub mod learner;
pub mod recorder;
pub mod teacher;
pub mod worker;

use std::collections::{HashMap, HashSet};
use tracing::info;
use tutelage_bus::{Bus, BusError, Raw};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::validate::Invalid;
use tutelage_schemas::{
    Assignment, Control, ControlMsg, Failed, Logged, Ready, RunId, RunSpec, Service,
};

/// The runs an instance has heard of: its own, and those assigned to other instances.
#[derive(Default)]
pub struct Runs {
    others: HashSet<RunId>,
    finished: HashSet<RunId>,
    /// The attempt of each run this instance plays or played.
    attempts: HashMap<RunId, u32>,
    /// Who plays each run this instance plays (the `Start`'s assignment, without its resume):
    /// a message of the run is taken only from the instance named for what it carries.
    assigned: HashMap<RunId, Assignment>,
    /// Every run heard of, oldest first: beyond [`MAX_RUNS_KNOWN`] the oldest is forgotten, so
    /// that a flood of `Start`s (for instances that do not exist, say) costs bounded memory.
    order: std::collections::VecDeque<RunId>,
}

/// How many runs an instance remembers having heard of (a few MiB): a forgotten run's late
/// messages are refused as a run nobody started, counted and logged.
pub const MAX_RUNS_KNOWN: usize = 100_000;

/// What a `Start` means to an instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Started {
    /// A new attempt for this instance: build its part (an older attempt's is dropped).
    Begin,
    /// The attempt this instance already plays (the `Start` hands the run to another recorder):
    /// nothing changes here.
    Playing,
    /// Another instance's, or an attempt older than this instance's.
    NotMine,
}

/// What an instance makes of a message's run.
pub enum Whose {
    Mine,
    /// Another instance plays it, or it is over: ignore quietly.
    NotMine,
    Unknown,
}

impl Runs {
    /// Records a started run; what this instance makes of it.
    pub fn start(
        &mut self,
        run: &RunId,
        assignment: &Assignment,
        service: Service,
        instance: &str,
    ) -> Started {
        let who = assignment.instance_of(service);
        self.remember(run);
        let known = self.attempts.get(run).copied();
        if known.is_some_and(|a| a > assignment.attempt) {
            return Started::NotMine;
        }
        if known == Some(assignment.attempt) && who == instance {
            return Started::Playing;
        }
        self.finished.remove(run);
        if who == instance {
            self.others.remove(run);
            self.attempts.insert(run.clone(), assignment.attempt);
            self.assigned.insert(
                run.clone(),
                Assignment {
                    resume: None,
                    ..assignment.clone()
                },
            );
            Started::Begin
        } else {
            // An attempt played elsewhere: whatever this instance had of the run is over.
            self.others.insert(run.clone());
            self.attempts.remove(run);
            self.assigned.remove(run);
            Started::NotMine
        }
    }

    /// Notes a run heard of; forgets the oldest beyond [`MAX_RUNS_KNOWN`].
    fn remember(&mut self, run: &RunId) {
        if self.attempts.contains_key(run)
            || self.others.contains(run)
            || self.finished.contains(run)
        {
            return;
        }
        self.order.push_back(run.clone());
        while self.order.len() > MAX_RUNS_KNOWN {
            let old = self.order.pop_front().expect("not empty");
            self.others.remove(&old);
            self.finished.remove(&old);
            self.attempts.remove(&old);
            self.assigned.remove(&old);
        }
    }

    /// An `Abort` of `attempt`, or the recorder's final status of it: whether this instance
    /// was playing that attempt (it then drops its part; the run's late messages are ignored
    /// quietly).
    pub fn abort(&mut self, run: &RunId, attempt: u32) -> bool {
        if self.attempts.get(run) == Some(&attempt) && !self.finished.contains(run) {
            self.finished.insert(run.clone());
            true
        } else {
            false
        }
    }

    /// The attempt this instance plays or played of `run`.
    pub fn attempt(&self, run: &RunId) -> Option<u32> {
        self.attempts.get(run).copied()
    }

    /// Who plays `run`, for a run this instance plays.
    pub fn assignment(&self, run: &RunId) -> Option<&Assignment> {
        self.assigned.get(run)
    }

    /// Whether another instance plays this run.
    pub fn is_other(&self, run: &RunId) -> bool {
        self.others.contains(run)
    }

    pub fn finish(&mut self, run: &RunId) {
        self.finished.insert(run.clone());
    }

    /// This instance's plugin failed in a run (`failed`, as its core numbered it): the run's log
    /// says so and ends, and the recorder ends the attempt `aborted` with the reason. The
    /// caller drops the run from the ones it plays.
    pub fn fail(&mut self, bus: &Bus, failed: Failed) -> Result<(), BusError> {
        let run = failed.run.clone();
        tracing::warn!(run = %run, service = failed.service.as_str(), reason = %failed.reason,
            "the plugin failed: the attempt ends");
        bus.log_as(failed.service, Logged::Failed(failed));
        self.finish(&run);
        bus.end_run(&run)
    }

    /// Whether a message about `run` is for this instance (it is among `live`, the runs it
    /// plays) and came from the instance the run's assignment names for it; a message for a
    /// run nobody started, or from another instance, is rejected (counted and logged) on the
    /// way.
    pub fn admit<V>(&self, bus: &Bus, key: &str, run: &RunId, live: &HashMap<RunId, V>) -> bool {
        match self.whose(run, live.contains_key(run)) {
            Whose::Mine => match (self.assigned.get(run), keys::parse_run_key(key)) {
                (Some(a), Some(k)) if !k.from_assigned(a) => {
                    bus.reject(key, &not_assigned(key, a));
                    false
                }
                _ => true,
            },
            Whose::NotMine => false,
            Whose::Unknown => {
                bus.reject(key, &unknown(run));
                false
            }
        }
    }

    pub fn whose(&self, run: &RunId, live: bool) -> Whose {
        if live {
            Whose::Mine
        } else if self.others.contains(run) || self.finished.contains(run) {
            Whose::NotMine
        } else {
            Whose::Unknown
        }
    }
}

/// The refusal of a message from an instance the run's assignment does not name.
pub fn not_assigned(key: &str, a: &Assignment) -> Invalid {
    Invalid::NotAssigned {
        key: key.to_owned(),
        assigned: format!(
            "environment {}, learner {}, teacher {}, recorder {}",
            a.environment, a.learner, a.teacher, a.recorder
        ),
    }
}

/// When a `Ready` is said again after the first (ms): an instance that has just joined (a
/// restarted environment) may not be known to this one's session yet when the `Start` of a
/// retried attempt comes, and a `Ready` sent before its subscription is known reaches nobody.
/// The environment takes a `Ready` more than once as once.
const READY_AGAIN_MS: [u64; 4] = [100, 300, 700, 1500];

/// Tells the run's environment that this instance has subscribed to the run's keys (now, and
/// again a few times: [`READY_AGAIN_MS`], until [`ReadyAgain::stop`]).
pub fn say_ready(
    bus: &Bus,
    run: &RunId,
    attempt: u32,
    service: Service,
) -> Result<ReadyAgain, BusError> {
    let ready = Ready {
        run: run.clone(),
        attempt,
        service,
        instance: bus.instance.clone(),
    };
    let key = keys::run_from(run, Topic::Ready, service, &bus.instance);
    bus.put(&key, &ready)?;
    let bus = bus.clone();
    let again = tokio::spawn(async move {
        let mut waited = 0;
        for at in READY_AGAIN_MS {
            tokio::time::sleep(std::time::Duration::from_millis(at - waited)).await;
            waited = at;
            if bus.put(&key, &ready).is_err() {
                return;
            }
        }
    });
    Ok(ReadyAgain(again.abort_handle()))
}

/// The repetitions of a `Ready` still to come. Dropped, they still come; stopped, they do not:
/// once the run has begun, whoever waited for the `Ready` has heard it (a sweep's recorder said
/// each five times, to every peer: 9% of its CPU).
pub struct ReadyAgain(tokio::task::AbortHandle);

impl ReadyAgain {
    pub fn stop(self) {
        self.0.abort();
    }
}

/// What a player keeps of a run beside its live part, forgotten with it: the environment's
/// `Ready`s heard before the run's `Start`; nothing for the learner and the teacher.
pub trait Beside: Default + Send + 'static {
    fn forget(&mut self, run: &RunId);
}

impl Beside for () {
    fn forget(&mut self, _run: &RunId) {}
}

/// The state a player service (environment, learner, teacher) shares between its callbacks
/// and its task: each live run's part, the runs it plays, and what it keeps beside them.
pub struct Held<V, B = ()> {
    pub live: HashMap<RunId, V>,
    pub runs: Runs,
    pub beside: B,
}

impl<V, B: Default> Default for Held<V, B> {
    fn default() -> Self {
        Held {
            live: HashMap::new(),
            runs: Runs::default(),
            beside: B::default(),
        }
    }
}

impl<V: Send + 'static, B: Beside> Held<V, B> {
    /// The attempts it plays now (what [`look_for_missed_ends`] asks the recorders after).
    pub fn playing(&self) -> Vec<(RunId, u32)> {
        self.live
            .keys()
            .filter_map(|r| self.runs.attempt(r).map(|a| (r.clone(), a)))
            .collect()
    }

    /// Drops what it holds of `run`.
    pub fn forget(&mut self, run: &RunId) {
        self.live.remove(run);
        self.beside.forget(run);
    }

    /// A message on a run's control key, as [`Runs::take_control`] takes it; the part of a run
    /// whose attempt is aborted is forgotten here.
    pub fn take_control(&mut self, bus: &Bus, raw: &Raw, service: Service) -> ControlEvent {
        let event = self.runs.take_control(bus, raw, service);
        if let ControlEvent::Abort(run) = &event {
            self.forget(run);
        }
        event
    }

    /// Attempt `attempt` of `run` ended (an abort, or an end the recorder said): forgotten, if
    /// it is the attempt played here.
    pub fn ended(&mut self, run: &RunId, attempt: u32) {
        if self.runs.abort(run, attempt) {
            self.forget(run);
        }
    }
}

/// A player service once its step subscriptions are in place: the messages on every run's
/// control key (`control`, for its task), live on the bus (its token), the ends of attempts
/// applied to its state as they are told, and asking the recorders after ends it missed.
pub struct Player {
    _control: zenoh::pubsub::Subscriber<()>,
    pub control: tokio::sync::mpsc::UnboundedReceiver<Raw>,
    token: zenoh::liveliness::LivelinessToken,
    ending: tokio::task::AbortHandle,
    looking: tokio::task::AbortHandle,
}

impl Player {
    pub async fn start<V: Send + 'static, B: Beside>(
        bus: &Bus,
        service: Service,
        state: std::sync::Arc<std::sync::Mutex<Held<V, B>>>,
    ) -> Result<Player, BusError> {
        // Subscribed before the token: whoever starts a run here waits for the token.
        let (_control, control) = bus.subscribe(&keys::all_runs(Topic::Control)).await?;
        let token = bus.announce(service).await?;
        let mut ends = bus.ends();
        let st = state.clone();
        let ending = tokio::spawn(async move {
            while let Some((run, attempt)) = ends.recv().await {
                st.lock().unwrap().ended(&run, attempt);
            }
        })
        .abort_handle();
        let looking = look_for_missed_ends(bus, state, Held::playing);
        info!("ready");
        Ok(Player {
            _control,
            control,
            token,
            ending,
            looking,
        })
    }

    /// The end of the service's life, once its step callbacks are gone ([`stop`]); it is live
    /// until its last logs are sent.
    pub fn stop(self, bus: &Bus, live: usize) -> Result<(), BusError> {
        self.looking.abort();
        self.ending.abort();
        let stopped = stop(bus, live);
        drop(self.token);
        stopped
    }
}

/// The end of a service's life, once its step callbacks are gone: its last log batches go
/// to the recorder and its count of refused messages to its log.
pub fn stop(bus: &Bus, live: usize) -> Result<(), BusError> {
    info!(live, "stopping");
    bus.flush_logs()?;
    bus.report();
    Ok(())
}

/// What a service's task makes of a message on a run's control key.
pub enum ControlEvent {
    /// Build this instance's part of a new attempt (the bus's log of the run starts anew).
    Begin(RunSpec, Assignment),
    /// Drop this instance's part of the run (an `Abort` of the attempt it plays).
    Abort(RunId),
    /// A strategy change for the run.
    SetStrategy(RunId, tutelage_schemas::PluginSpec),
    /// Nothing for this instance.
    Nothing,
}

impl Runs {
    /// A message on a run's control key, as this instance takes it: `Start`s and `Abort`s are
    /// recorded either way; a refused message is counted and logged.
    pub fn take_control(&mut self, bus: &Bus, raw: &Raw, service: Service) -> ControlEvent {
        let Some(msg) = bus.decode::<ControlMsg>(raw) else {
            return ControlEvent::Nothing;
        };
        match msg.control {
            Control::Start { spec, assignment } => {
                match self.start(&spec.run, &assignment, service, &bus.instance) {
                    Started::Begin => {
                        bus.begin_run(&spec.run, assignment.attempt);
                        ControlEvent::Begin(spec, assignment)
                    }
                    Started::Playing | Started::NotMine => ControlEvent::Nothing,
                }
            }
            Control::Abort {
                attempt, reason, ..
            } => {
                if self.abort(&msg.run, attempt) {
                    info!(run = %msg.run, attempt, reason = %reason, "attempt aborted");
                    bus.abort_run(&msg.run, attempt);
                    ControlEvent::Abort(msg.run)
                } else {
                    ControlEvent::Nothing
                }
            }
            Control::SetStrategy { strategy } => ControlEvent::SetStrategy(msg.run, strategy),
        }
    }
}

/// How often a service asks the recorders whether the attempts it plays are still on.
pub const LOOK_AGAIN: std::time::Duration = std::time::Duration::from_secs(5);

/// Every [`LOOK_AGAIN`], asks the recorders about each attempt `playing` returns (the runs the
/// service holds, with their attempts); an attempt the recorder has ended, or that a later
/// attempt has replaced, is ended here as on its final status ([`Bus::attempt_ended`]): the
/// service's `ends` drop it. A final status is heard once; a process paused meanwhile (SIGSTOP,
/// a laptop's lid closed) would otherwise play on attempts that ended without it, answering
/// the next attempt's messages.
pub fn look_for_missed_ends<S: Send + 'static>(
    bus: &Bus,
    state: std::sync::Arc<std::sync::Mutex<S>>,
    playing: fn(&S) -> Vec<(RunId, u32)>,
) -> tokio::task::AbortHandle {
    let bus = bus.clone();
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(LOOK_AGAIN);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        tick.tick().await;
        loop {
            tick.tick().await;
            let held = playing(&state.lock().unwrap());
            for (run, attempt) in held {
                let Ok(Some(s)) = bus
                    .recorded_status(&run, std::time::Duration::from_secs(2))
                    .await
                else {
                    continue;
                };
                if ended_elsewhere(&s, attempt) {
                    tracing::warn!(run = %run, attempt, recorded_attempt = s.attempt, state = s.state.as_str(), "an attempt played here ended without this instance hearing it: dropped");
                    bus.attempt_ended(&run, attempt);
                }
            }
        }
    })
    .abort_handle()
}

/// Whether the recorder's `status` of a run says that attempt `attempt`, which an instance holds,
/// is over: it ended (a final state of that attempt), or a later attempt replaced it.
pub fn ended_elsewhere(status: &tutelage_schemas::RunStatus, attempt: u32) -> bool {
    status.attempt > attempt || (status.attempt == attempt && status.state.is_final())
}

/// The rejection for a message of a run nobody started.
pub fn unknown(run: &RunId) -> Invalid {
    Invalid::UnknownRun(run.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assignment(attempt: u32, learner: &str) -> Assignment {
        Assignment {
            attempt,
            environment: "e".into(),
            learner: learner.into(),
            teacher: "t".into(),
            recorder: "r".into(),
            resume: None,
        }
    }

    /// An attempt held by a paused instance is over when the recorder has ended it or started a
    /// later one; not while that attempt still plays, nor because an earlier one ended.
    #[test]
    fn an_attempt_is_over_when_ended_or_replaced() {
        use tutelage_schemas::{RunState, RunStatus};
        let status = |attempt, state| RunStatus {
            run: RunId::new("x.c.t000.r0").unwrap(),
            attempt,
            state,
            steps: 0,
        };
        let aborted = || RunState::Aborted {
            reason: "gone".into(),
        };
        assert!(ended_elsewhere(&status(1, aborted()), 1));
        assert!(ended_elsewhere(&status(2, RunState::Running), 1));
        assert!(!ended_elsewhere(&status(1, RunState::Running), 1));
        assert!(!ended_elsewhere(&status(1, aborted()), 2));
    }

    /// A `Start` again (a replay, or a hand-over to another recorder) changes nothing for an
    /// instance that plays the attempt; a later attempt begins anew; an older one is ignored;
    /// and a flood of `Start`s for other instances costs a bounded memory.
    #[test]
    fn starts_are_taken_by_attempt_and_remembered_within_a_bound() {
        let mut runs = Runs::default();
        let r = RunId::new("x.c.t000.r0").unwrap();
        let me =
            |runs: &mut Runs, a: u32| runs.start(&r, &assignment(a, "l1"), Service::Learner, "l1");
        assert_eq!(me(&mut runs, 1), Started::Begin);
        assert_eq!(
            me(&mut runs, 1),
            Started::Playing,
            "a replayed Start re-ran the run"
        );
        assert!(runs.abort(&r, 1));
        assert!(!runs.abort(&r, 1), "an attempt aborted twice");
        assert_eq!(me(&mut runs, 2), Started::Begin);
        assert_eq!(
            me(&mut runs, 1),
            Started::NotMine,
            "an older attempt was taken"
        );
        for i in 0..MAX_RUNS_KNOWN + 10 {
            let other = RunId::new(format!("flood.c.t{i}.r0")).unwrap();
            runs.start(&other, &assignment(1, "nobody"), Service::Learner, "l1");
        }
        assert!(runs.others.len() <= MAX_RUNS_KNOWN && runs.order.len() <= MAX_RUNS_KNOWN);
    }
}
