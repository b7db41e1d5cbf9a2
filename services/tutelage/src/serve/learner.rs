//! The learner service: one [`LearnerSession`] (Q-learning or Leo's goal learner inside the
//! learner shell) per run it plays.
//!
//! The session protocol (lockstep and real-time pacing, early observations, duplicates, the
//! real-time deadline) is the core's ([`tutelage_learner::session`]); this adapter only
//! decodes, hands each message to its run's session with the time it arrived, publishes what
//! the session emits, and sleeps until the earliest deadline of its runs. Strategy changes
//! (per run, or per condition) are queued in the session and take effect at the next decision.

use super::ControlEvent;
use std::sync::{Arc, Mutex};
use tokio::sync::Notify;
use tokio::time::{Duration, Instant};
use tracing::{error, info, info_span, warn, Instrument};
use tutelage_bus::{now_us, Bus, BusError, Raw};
use tutelage_learner::{LearnerSession, Output};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::validate::Invalid;
use tutelage_schemas::{Control, ControlMsg, Observation, RunId, Service};

struct Live {
    session: LearnerSession,
    experiment: String,
    condition: String,
}

/// What the callbacks and the task share.
type State = super::Held<Live>;

/// Serves until `shutdown` completes; then what was received is handled and logged, and the
/// logs are flushed to the recorder.
pub async fn run(
    bus: Bus,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), BusError> {
    let span = info_span!("learner", instance = %bus.instance);
    async move {
        let state: Arc<Mutex<State>> = Arc::default();
        // Woken when a callback has set a real-time run's next decision time.
        let timers = Arc::new(Notify::new());
        let (_cc, mut condition_control) = bus.subscribe(&keys::all_condition_control()).await?;
        let mut steps = Vec::new();
        for topic in [Topic::Obs, Topic::Feedback, Topic::Person] {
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
        let mut player = super::Player::start(&bus, Service::Learner, state.clone()).await?;
        let stop = shutdown;
        tokio::pin!(stop);
        loop {
            let wake = {
                let st = state.lock().unwrap();
                st.live.values().filter_map(|l| l.session.poll_timeout()).min()
            }
            .map_or_else(
                || Instant::now() + Duration::from_secs(3600),
                |t| Instant::now() + Duration::from_micros(t.saturating_sub(now_us())),
            );
            tokio::select! {
                _ = &mut stop => break,
                _ = tokio::time::sleep_until(wake) => {}
                _ = timers.notified() => {}
                Some(raw) = player.control.recv() => {
                    let mut st = state.lock().unwrap();
                    let event = st.take_control(&bus, &raw, Service::Learner);
                    let live = &mut st.live;
                    match event {
                        ControlEvent::Begin(spec, assignment) => match LearnerSession::resume(&spec, assignment.resume.as_deref()) {
                            Ok(session) => {
                                bus.follow(&spec.run, &[
                                    (Topic::Obs, &assignment.environment),
                                    (Topic::Feedback, &assignment.teacher),
                                    (Topic::Person, ""),
                                ])?;
                                live.insert(spec.run.clone(), Live {
                                    session,
                                    experiment: spec.experiment.clone(),
                                    condition: spec.condition.clone(),
                                });
                                super::say_ready(&bus, &spec.run, assignment.attempt, Service::Learner)?;
                            }
                            Err(e) => bus.reject(&raw.key, &Invalid::Refused(e.to_string())),
                        },
                        ControlEvent::SetStrategy(run, strategy) => {
                            if let Some(l) = live.get_mut(&run) {
                                match l.session.set_strategy(&strategy) {
                                    Ok(()) => info!(run = %run, strategy = %strategy.name, "strategy change queued"),
                                    Err(e) => bus.reject(&raw.key, &Invalid::Refused(e.to_string())),
                                }
                            }
                        }
                        ControlEvent::Abort(_) | ControlEvent::Nothing => {}
                    }
                }
                Some(raw) = condition_control.recv() => {
                    let Some(msg) = bus.decode::<ControlMsg>(&raw) else { continue };
                    let Control::SetStrategy { strategy } = msg.control else { continue };
                    let Some((exp, cond)) = keys::parse_condition_control(&raw.key) else { continue };
                    let mut st = state.lock().unwrap();
                    for (run, l) in st.live.iter_mut().filter(|(_, l)| l.experiment == exp && l.condition == cond) {
                        match l.session.set_strategy(&strategy) {
                            Ok(()) => info!(run = %run, strategy = %strategy.name, "strategy change queued"),
                            Err(e) => { bus.reject(&raw.key, &Invalid::Refused(e.to_string())); break }
                        }
                    }
                }
            }
            // Every real-time run whose wait is over.
            let mut st = state.lock().unwrap();
            let now = now_us();
            let due: Vec<RunId> = st
                .live
                .iter()
                .filter(|(_, l)| l.session.poll_timeout().is_some_and(|t| t <= now))
                .map(|(r, _)| r.clone())
                .collect();
            for run in due {
                if let Some(l) = st.live.get_mut(&run) {
                    l.session.handle_timeout(now);
                }
                publish(&bus, &mut st, &run)?;
            }
        }
        // Nothing is published after the last log: the callbacks stop, and the one under way
        // finishes before the lock is taken.
        drop(steps);
        let live = state.lock().unwrap().live.len();
        player.stop(&bus, live)
    }
    .instrument(span)
    .await
}

/// Takes an observation or a feedback message (in Zenoh's callback) and publishes every
/// decision of its run that it made possible; whether the run now waits for a time.
fn on_step_message(bus: &Bus, st: &mut State, raw: &Raw, topic: Topic) -> Result<bool, BusError> {
    let (run, handled) = match topic {
        Topic::Obs => {
            let Some(o) = bus.decode::<Observation>(raw) else {
                return Ok(false);
            };
            if !st.runs.admit(bus, &raw.key, &o.run, &st.live) {
                return Ok(false);
            }
            let run = o.run.clone();
            let l = st.live.get_mut(&run).expect("mine");
            (run, l.session.handle_observation(o, raw.received_us))
        }
        _ => {
            let Some(f) = bus.decode_feedback(raw) else {
                return Ok(false);
            };
            if !st.runs.admit(bus, &raw.key, &f.run, &st.live) {
                return Ok(false);
            }
            let run = f.run.clone();
            let l = st.live.get_mut(&run).expect("mine");
            // A person's message this learner takes is in its log too, kept until the run is
            // committed: the recorder hears it even if it subscribed to the run's feedback after
            // the page sent it (a person's first reward was credited and missing before).
            let person = (f.source == tutelage_schemas::FeedbackSource::Human).then(|| f.clone());
            let handled = l.session.handle_feedback(f, raw.received_us);
            if let (Ok(()), Some(f)) = (&handled, person) {
                bus.log_as(tutelage_schemas::Service::Learner, f);
            }
            (run, handled)
        }
    };
    if let Err(e) = handled {
        bus.reject(&raw.key, &Invalid::Refused(e.to_string()));
        return Ok(false);
    }
    publish(bus, st, &run)?;
    Ok(st
        .live
        .get(&run)
        .is_some_and(|l| l.session.poll_timeout().is_some()))
}

/// Publishes what `run`'s session emitted; ends the run when its session is over.
fn publish(bus: &Bus, st: &mut State, run: &RunId) -> Result<(), BusError> {
    let State { live, runs, .. } = st;
    let Some(l) = live.get_mut(run) else {
        return Ok(());
    };
    while let Some(out) = l.session.poll_output() {
        match out {
            Output::StrategyChanged(c) => {
                info!(run = %run, step = c.step, from = %c.from, to = %c.to.name, "strategy changed");
                bus.publish(c)?;
            }
            Output::Decision(d) => bus.publish(d)?,
            Output::Refused(e) => warn!(run = %run, error = %e, "observation refused"),
            Output::Failed(f) => {
                live.remove(run);
                return runs.fail(bus, f);
            }
            Output::Finished => {
                live.remove(run);
                runs.finish(run);
                bus.end_run(run)?;
                return Ok(());
            }
        }
    }
    Ok(())
}
