//! The learner service: one learner core (`make_agent`: Q-learning or Leo's goal learner) per run.
//!
//! Lockstep: decision `k` is taken once observation `k` and the simulated teacher's answer to
//! it have both arrived, in whatever order. Real time: decision `k` is taken `wait_ms` after
//! action `k - 1` was published (Algorithm 1, line 7), with whatever feedback arrived by then;
//! the credit-assignment rule decides which action each reward is about. Strategy changes
//! (per run, or per condition) are queued in the core and take effect at the next decision.

use super::Runs;
use crate::bus::{now_us, shutdown_signal, Bus, BusError, Raw};
use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use tokio::sync::Notify;
use tokio::time::{Duration, Instant};
use tracing::{error, info, info_span, warn, Instrument};
use tutelage_learner::{make_agent, Agent, Inbound};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::validate::Invalid;
use tutelage_schemas::{
    Control, ControlMsg, FeedbackSource, Observation, Pacing, Ready, RunId, Service,
};

struct Live {
    core: Box<dyn Agent>,
    experiment: String,
    condition: String,
    pacing: Pacing,
    observations: BTreeMap<u64, Observation>,
    /// Feedback not yet consumed, with its arrival time.
    feedback: Vec<Inbound>,
    /// Real time: the earliest moment of the next decision.
    not_before: Option<Instant>,
}

impl Live {
    /// Whether the next decision can be taken now; if it must wait for time, until when.
    fn ready(&self, now: Instant) -> Result<bool, Instant> {
        let k = self.core.next_step();
        let Some(obs) = self.observations.get(&k) else {
            return Ok(false);
        };
        if !obs.expects_feedback() {
            return Ok(true);
        }
        match self.pacing {
            Pacing::Lockstep => Ok(self
                .feedback
                .iter()
                .any(|f| f.feedback.source == FeedbackSource::Simulated && f.feedback.step == k)),
            Pacing::RealTime { .. } => match self.not_before {
                Some(t) if t > now => Err(t),
                _ => Ok(true),
            },
        }
    }
}

/// What the callbacks and the task share.
#[derive(Default)]
struct State {
    live: HashMap<RunId, Live>,
    runs: Runs,
}

pub async fn run(bus: Bus) -> Result<(), BusError> {
    let span = info_span!("learner", instance = %bus.instance);
    async move {
        let state: Arc<Mutex<State>> = Arc::default();
        // Woken when a callback has set a real-time run's next decision time.
        let timers = Arc::new(Notify::new());
        let (_c, mut control) = bus.subscribe(&keys::all_runs(Topic::Control)).await?;
        let (_cc, mut condition_control) = bus.subscribe(&keys::all_condition_control()).await?;
        let mut steps = Vec::new();
        for topic in [Topic::Obs, Topic::Feedback] {
            let (b, st, timers) = (bus.clone(), state.clone(), timers.clone());
            steps.push(
                bus.subscribe_with(&keys::all_runs(topic), move |raw| {
                    match on_step_message(&b, &mut st.lock().unwrap(), &raw, topic) {
                        Ok(true) => timers.notify_one(),
                        Ok(false) => {}
                        Err(e) => error!(error = %e, "taking a step"),
                    }
                })
                .await?,
            );
        }
        let _token = bus.announce(Service::Learner).await?;
        info!("ready");
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            let wake = {
                let st = state.lock().unwrap();
                st.live.values().filter_map(|l| l.not_before).min()
            }
            .unwrap_or_else(|| Instant::now() + Duration::from_secs(3600));
            tokio::select! {
                _ = &mut stop => break,
                _ = tokio::time::sleep_until(wake) => {}
                _ = timers.notified() => {}
                Some(raw) = control.recv() => {
                    let Some(msg) = bus.decode::<ControlMsg>(&raw) else { continue };
                    let mut st = state.lock().unwrap();
                    let State { live, runs } = &mut *st;
                    match msg.control {
                        Control::Start { spec, assignment } => {
                            if runs.start(&spec.run, &assignment, Service::Learner, &bus.instance) {
                                match make_agent(&spec) {
                                    Ok(core) => {
                                        bus.follow(&spec.run, &[Topic::Obs, Topic::Feedback])?;
                                        live.insert(spec.run.clone(), Live {
                                            core,
                                            experiment: spec.experiment.clone(),
                                            condition: spec.condition.clone(),
                                            pacing: spec.protocol.pacing,
                                            observations: BTreeMap::new(),
                                            feedback: Vec::new(),
                                            not_before: None,
                                        });
                                        let ready = Ready { run: spec.run.clone(), service: Service::Learner, instance: bus.instance.clone() };
                                        bus.put(&keys::run(&spec.run, Topic::Ready), &ready)?;
                                    }
                                    Err(e) => bus.reject(&raw.key, &Invalid::Refused(e.to_string())),
                                }
                            }
                        }
                        Control::SetStrategy { strategy } => {
                            if let Some(l) = live.get_mut(&msg.run) {
                                match l.core.set_strategy(&strategy) {
                                    Ok(()) => info!(run = %msg.run, strategy = %strategy.name, "strategy change queued"),
                                    Err(e) => bus.reject(&raw.key, &Invalid::Refused(e.to_string())),
                                }
                            }
                        }
                    }
                }
                Some(raw) = condition_control.recv() => {
                    let Some(msg) = bus.decode::<ControlMsg>(&raw) else { continue };
                    let Control::SetStrategy { strategy } = msg.control else { continue };
                    let parts: Vec<&str> = raw.key.split('/').collect();
                    let (exp, cond) = (parts.get(2).copied().unwrap_or(""), parts.get(3).copied().unwrap_or(""));
                    let mut st = state.lock().unwrap();
                    for (run, l) in st.live.iter_mut().filter(|(_, l)| l.experiment == exp && l.condition == cond) {
                        match l.core.set_strategy(&strategy) {
                            Ok(()) => info!(run = %run, strategy = %strategy.name, "strategy change queued"),
                            Err(e) => { bus.reject(&raw.key, &Invalid::Refused(e.to_string())); break }
                        }
                    }
                }
            }
            // Every real-time run whose wait is over.
            let mut st = state.lock().unwrap();
            let now = Instant::now();
            let due: Vec<RunId> = st
                .live
                .iter()
                .filter(|(_, l)| l.not_before.is_some_and(|t| t <= now))
                .map(|(r, _)| r.clone())
                .collect();
            for run in due {
                advance(&bus, &mut st, &run)?;
            }
        }
        // Nothing is published after the last log: the callbacks stop, and the one under way
        // finishes before the lock is taken.
        drop(steps);
        let st = state.lock().unwrap();
        info!(live = st.live.len(), "stopping");
        bus.flush_logs()?;
        bus.report();
        Ok(())
    }
    .instrument(span)
    .await
}

/// Takes an observation or a feedback message (in Zenoh's callback) and every decision of its
/// run that can then be taken; whether the run now waits for a time (real-time pacing).
fn on_step_message(bus: &Bus, st: &mut State, raw: &Raw, topic: Topic) -> Result<bool, BusError> {
    let run = match topic {
        Topic::Obs => {
            let Some(o) = bus.decode::<Observation>(raw) else {
                return Ok(false);
            };
            if !st.runs.admit(bus, &raw.key, &o.run, &st.live) {
                return Ok(false);
            }
            let l = st.live.get_mut(&o.run).expect("mine");
            if o.step < l.core.next_step() || l.observations.contains_key(&o.step) {
                bus.reject(
                    &raw.key,
                    &Invalid::Refused(format!("duplicate observation {}", o.step)),
                );
                return Ok(false);
            }
            let run = o.run.clone();
            l.observations.insert(o.step, o);
            run
        }
        _ => {
            let Some(f) = bus.decode_feedback(raw) else {
                return Ok(false);
            };
            if !st.runs.admit(bus, &raw.key, &f.run, &st.live) {
                return Ok(false);
            }
            let l = st.live.get_mut(&f.run).expect("mine");
            if l.pacing == Pacing::Lockstep
                && f.source == FeedbackSource::Simulated
                && (f.step < l.core.next_step()
                    || l.feedback
                        .iter()
                        .any(|g| g.feedback.source == f.source && g.feedback.step == f.step))
            {
                bus.reject(
                    &raw.key,
                    &Invalid::Refused(format!("duplicate answer to observation {}", f.step)),
                );
                return Ok(false);
            }
            let run = f.run.clone();
            l.feedback.push(Inbound {
                feedback: f,
                received_us: raw.received_us,
            });
            run
        }
    };
    advance(bus, st, &run)?;
    Ok(st.live.get(&run).is_some_and(|l| l.not_before.is_some()))
}

/// Takes every decision of `run` that can be taken now.
fn advance(bus: &Bus, st: &mut State, run: &RunId) -> Result<(), BusError> {
    let State { live, runs } = st;
    loop {
        let Some(l) = live.get_mut(run) else {
            return Ok(());
        };
        let now = Instant::now();
        match l.ready(now) {
            Ok(true) => {}
            Ok(false) => return Ok(()),
            Err(t) => {
                l.not_before = Some(t);
                return Ok(());
            }
        }
        l.not_before = None;
        let k = l.core.next_step();
        let obs = l.observations.remove(&k).expect("ready");
        let inbound: Vec<Inbound> = match l.pacing {
            // Lockstep: the answers to this observation and any earlier, unconsumed feedback.
            Pacing::Lockstep => {
                let (now_due, later): (Vec<Inbound>, Vec<Inbound>) =
                    std::mem::take(&mut l.feedback)
                        .into_iter()
                        .partition(|f| f.feedback.step <= k);
                l.feedback = later;
                now_due
            }
            Pacing::RealTime { .. } => std::mem::take(&mut l.feedback),
        };
        match l.core.decide(&obs, &inbound, now_us()) {
            Ok((decision, changed)) => {
                if let Some(c) = changed {
                    info!(run = %run, step = c.step, from = %c.from, to = %c.to.name, "strategy changed");
                    bus.publish(c)?;
                }
                match decision {
                    Some(d) => {
                        bus.publish(d)?;
                        if let Pacing::RealTime { wait_ms } = l.pacing {
                            l.not_before =
                                Some(Instant::now() + Duration::from_millis(u64::from(wait_ms)));
                        }
                    }
                    None => {
                        live.remove(run);
                        runs.finish(run);
                        bus.end_run(run)?;
                        return Ok(());
                    }
                }
            }
            Err(e) => {
                warn!(run = %run, error = %e, "observation refused");
                return Ok(());
            }
        }
    }
}
