//! The environment service: one [`EnvironmentCore`] per run it plays.
//!
//! A run starts when its `Start` control names this instance; the first observation is
//! published when the core says every participant is ready
//! ([`EnvironmentCore::handle_ready`]); each decision is answered with the next observation, in Zenoh's
//! callback (see [`super`]). A service may say it is ready before this one has seen the
//! `Start` (they all receive it independently): such early words are kept until the run
//! starts here.

use super::{Beside, ControlEvent, Held};
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex};
use tracing::{error, info, info_span, warn, Instrument};
use tutelage_bus::{Bus, BusError, Raw};
use tutelage_environment::{EnvError, EnvironmentCore};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::validate::Invalid;
use tutelage_schemas::{Decision, Ready, RunId, Service, SessionStatus};

/// The most runs whose `Ready`s are kept before their `Start`.
const MAX_EARLY: usize = 1024;

/// What the callback and the task share.
type State = Held<EnvironmentCore, Early>;

/// Services ready for an attempt this instance has not seen start yet (a `Ready` normally
/// precedes its `Start` by microseconds), at most [`MAX_EARLY`] runs, the oldest dropped.
#[derive(Default)]
struct Early {
    said: HashMap<RunId, (u32, HashSet<(Service, String)>)>,
    order: VecDeque<RunId>,
}

impl Early {
    /// Keeps `r` until its attempt starts here.
    fn note(&mut self, r: &Ready) {
        if !self.said.contains_key(&r.run) {
            // A flood of `Ready`s for runs nobody starts costs a bounded map.
            if self.order.len() >= MAX_EARLY {
                if let Some(old) = self.order.pop_front() {
                    self.said.remove(&old);
                }
            }
            self.order.push_back(r.run.clone());
        }
        let e = self
            .said
            .entry(r.run.clone())
            .or_insert_with(|| (r.attempt, HashSet::new()));
        if e.0 < r.attempt {
            *e = (r.attempt, HashSet::new());
        }
        if e.0 == r.attempt {
            e.1.insert((r.service, r.instance.clone()));
        }
    }

    /// The services (and their instances) that said they were ready for `attempt` of `run`.
    fn take(&mut self, run: &RunId, attempt: u32) -> HashSet<(Service, String)> {
        match self.said.remove(run) {
            Some((a, said)) if a == attempt => said,
            _ => HashSet::new(),
        }
    }
}

impl Beside for Early {
    fn forget(&mut self, run: &RunId) {
        self.said.remove(run);
    }
}

/// Serves until `shutdown` completes; then what was received is handled and logged, and the
/// logs are flushed to the recorder.
pub async fn run(
    bus: Bus,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), BusError> {
    let span = info_span!("environment", instance = %bus.instance);
    async move {
        let state: Arc<Mutex<State>> = Arc::default();
        let (_r, mut ready) = bus.subscribe(&keys::all_runs(Topic::Ready)).await?;
        let (b, st) = (bus.clone(), state.clone());
        let _d = bus
            .subscribe_with(&keys::all_runs(Topic::Decision), move |raw| {
                if let Err(e) = on_decision(&b, &mut st.lock().unwrap(), &raw) {
                    error!(error = %e, "answering a decision");
                }
            })
            .await?;
        let mut player = super::Player::start(&bus, Service::Environment, state.clone()).await?;
        let stop = shutdown;
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => break,
                Some(raw) = player.control.recv() => {
                    let mut st = state.lock().unwrap();
                    let (spec, attempt, assignment) = match st.take_control(&bus, &raw, Service::Environment) {
                        ControlEvent::Begin(spec, a) => (spec, a.attempt, a),
                        _ => continue,
                    };
                    match EnvironmentCore::new(&spec) {
                        Ok(mut core) => {
                            info!(run = %spec.run, "run started");
                            bus.follow(&spec.run, &[(Topic::Decision, &assignment.learner)])?;
                            // Only the `Ready`s of the instances the assignment names.
                            let said = st.beside.take(&spec.run, attempt);
                            let mut failed = None;
                            for (s, _) in said.into_iter().filter(|(s, i)| assignment.instance_of(*s) == i) {
                                match core.handle_ready(s) {
                                    Ok(Some(first)) => bus.publish(first)?,
                                    Ok(None) => {}
                                    Err(e) => failed = Some(e),
                                }
                            }
                            st.live.insert(spec.run.clone(), core);
                            if let Some(e) = failed {
                                if let Some(e) = refuse_or_end(&bus, &mut st, &spec.run, e)? {
                                    warn!(run = %spec.run, error = %e, "the first episode could not start");
                                }
                            }
                        }
                        Err(e) => bus.reject(&raw.key, &Invalid::Refused(e.to_string())),
                    }
                }
                Some(raw) = ready.recv() => {
                    let Some(r) = bus.decode::<Ready>(&raw) else { continue };
                    let mut st = state.lock().unwrap();
                    let State { live, beside, runs } = &mut *st;
                    let playing = runs.attempt(&r.run);
                    let l = match live.get_mut(&r.run) {
                        Some(l) if playing == Some(r.attempt) => l,
                        // An attempt this instance has not seen start yet: kept until it does.
                        _ if !runs.is_other(&r.run) && playing.is_none_or(|a| a < r.attempt) => {
                            beside.note(&r);
                            continue;
                        }
                        _ => continue,
                    };
                    // Only from the instance the run's assignment names for that service.
                    if let Some(a) = runs.assignment(&r.run) {
                        if a.instance_of(r.service) != r.instance {
                            bus.reject(&raw.key, &super::not_assigned(&raw.key, a));
                            continue;
                        }
                    }
                    match l.handle_ready(r.service) {
                        Ok(Some(first)) => bus.publish(first)?,
                        Ok(None) => {}
                        Err(e) => {
                            if let Some(e) = refuse_or_end(&bus, &mut st, &r.run, e)? {
                                warn!(run = %r.run, error = %e, "the first episode could not start");
                            }
                        }
                    }
                }
            }
        }
        // Nothing is published after the last log: the callbacks stop, and the one under way
        // finishes before the lock is taken.
        drop(_d);
        let live = state.lock().unwrap().live.len();
        player.stop(&bus, live)
    }
    .instrument(span)
    .await
}

/// Answers one decision with the next observation (in Zenoh's callback).
fn on_decision(bus: &Bus, st: &mut State, raw: &Raw) -> Result<(), BusError> {
    let Some(d) = bus.decode::<Decision>(raw) else {
        return Ok(());
    };
    if !st.runs.admit(bus, &raw.key, &d.run, &st.live) {
        return Ok(());
    }
    let core = st.live.get_mut(&d.run).expect("mine");
    match core.on_decision(&d) {
        Ok(obs) => {
            let (status, step) = (obs.status, obs.step);
            bus.publish(obs)?;
            if matches!(status, SessionStatus::Finished { .. }) {
                info!(run = %d.run, steps = step, "session finished");
                st.live.remove(&d.run);
                st.runs.finish(&d.run);
                bus.end_run(&d.run)?;
            }
        }
        Err(e) => {
            if let Some(e) = refuse_or_end(bus, st, &d.run, e)? {
                warn!(run = %d.run, error = %e, "decision refused");
                bus.reject(&raw.key, &Invalid::Refused(e.to_string()));
            }
        }
    }
    Ok(())
}

/// An error of a run's core, as the core judges it (`EnvironmentCore::fail_on`): the world's
/// engine failed (a Python environment raised), so the run's log says so and ends, and the
/// recorder ends the attempt `aborted` with the reason; any other error is returned, to refuse.
fn refuse_or_end(
    bus: &Bus,
    st: &mut State,
    run: &RunId,
    e: EnvError,
) -> Result<Option<EnvError>, BusError> {
    let Some(core) = st.live.get_mut(run) else {
        return Ok(Some(e));
    };
    match core.fail_on(e) {
        Ok(failed) => {
            st.live.remove(run);
            st.runs.fail(bus, failed)?;
            Ok(None)
        }
        Err(e) => Ok(Some(e)),
    }
}
