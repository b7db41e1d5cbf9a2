//! The teacher service for simulated teachers: one [`TeacherCore`] per run it plays.
//!
//! An observation is answered in Zenoh's callback, on the thread that received it (see
//! [`super`]); the `Start` of a run is taken in the service's task. In lockstep each answer is
//! published at once; in real time after the teacher model's delay, as a person's would arrive.

use super::ControlEvent;
use std::sync::{Arc, Mutex};
use tracing::{error, info_span, Instrument};
use tutelage_bus::{Bus, BusError, Raw};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::validate::Invalid;
use tutelage_schemas::{Observation, Pacing, Service, SessionStatus};
use tutelage_teacher::TeacherCore;

/// What the callback and the task share.
type State = super::Held<(TeacherCore, Pacing)>;

/// Serves until `shutdown` completes; then what was received is handled and logged, and the
/// logs are flushed to the recorder.
pub async fn run(
    bus: Bus,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), BusError> {
    let span = info_span!("teacher", instance = %bus.instance);
    async move {
        let state: Arc<Mutex<State>> = Arc::default();
        let (b, st, rt) = (
            bus.clone(),
            state.clone(),
            tokio::runtime::Handle::current(),
        );
        let _o = bus
            .subscribe_with(&keys::all_runs(Topic::Obs), move |raw| {
                if let Err(e) = on_observation(&b, &mut st.lock().unwrap(), &raw, &rt) {
                    error!(error = %e, "answering an observation");
                }
            })
            .await?;
        let mut player = super::Player::start(&bus, Service::Teacher, state.clone()).await?;
        let stop = shutdown;
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => break,
                Some(raw) = player.control.recv() => {
                    let mut st = state.lock().unwrap();
                    let (spec, assignment) = match st.take_control(&bus, &raw, Service::Teacher) {
                        ControlEvent::Begin(spec, assignment) => (spec, assignment),
                        _ => continue,
                    };
                    match TeacherCore::new(&spec) {
                        Ok(core) => {
                            bus.follow(&spec.run, &[(Topic::Obs, &assignment.environment)])?;
                            st.live.insert(spec.run.clone(), (core, spec.protocol.pacing));
                            super::say_ready(&bus, &spec.run, assignment.attempt, Service::Teacher)?;
                        }
                        Err(e) => bus.reject(&raw.key, &Invalid::Refused(e.to_string())),
                    }
                }
            }
        }
        // Nothing is published after the last log: the callbacks stop, and the one under way
        // finishes before the lock is taken.
        drop(_o);
        let live = state.lock().unwrap().live.len();
        player.stop(&bus, live)
    }
    .instrument(span)
    .await
}

/// Answers one observation (in Zenoh's callback). A real-time answer waits on the runtime.
fn on_observation(
    bus: &Bus,
    st: &mut State,
    raw: &Raw,
    rt: &tokio::runtime::Handle,
) -> Result<(), BusError> {
    let Some(o) = bus.decode::<Observation>(raw) else {
        return Ok(());
    };
    if !st.runs.admit(bus, &raw.key, &o.run, &st.live) {
        return Ok(());
    }
    let (core, pacing) = st.live.get_mut(&o.run).expect("mine");
    let answer = match core.on_observation(&o) {
        Ok(a) => a,
        // The model failed (a Python teacher raised).
        Err(failed) => {
            st.live.remove(&o.run);
            return st.runs.fail(bus, failed);
        }
    };
    if let Some(mut f) = answer {
        match pacing {
            Pacing::Lockstep => bus.publish(f)?,
            Pacing::RealTime { .. } => {
                let bus = bus.clone();
                rt.spawn(async move {
                    tokio::time::sleep(f.delay()).await;
                    f.sent_at_us = tutelage_bus::now_us();
                    if let Err(e) = bus.publish(f) {
                        error!(error = %e, "publishing a delayed answer");
                    }
                });
            }
        }
    }
    if matches!(o.status, SessionStatus::Finished { .. }) {
        st.live.remove(&o.run);
        st.runs.finish(&o.run);
        bus.end_run(&o.run)?;
    }
    Ok(())
}
