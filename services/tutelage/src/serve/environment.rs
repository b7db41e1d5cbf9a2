//! The environment service: one [`EnvironmentCore`] per run it plays.
//!
//! A run starts when its `Start` control names this instance; the first observation is
//! published once the learner, the teacher and the recorder have said they are ready (so none
//! of them can miss it); each decision is answered with the next observation. A service may
//! say it is ready before this one has seen the `Start` (they all receive it independently):
//! such early words are kept until the run starts here.

use super::Runs;
use crate::bus::{shutdown_signal, Bus, BusError};
use std::collections::{HashMap, HashSet};
use tracing::{info, info_span, warn, Instrument};
use tutelage_environment::EnvironmentCore;
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::validate::Invalid;
use tutelage_schemas::{Control, ControlMsg, Decision, Ready, RunId, Service, SessionStatus};

struct Live {
    core: EnvironmentCore,
    waiting: HashSet<Service>,
}

pub async fn run(bus: Bus) -> Result<(), BusError> {
    let span = info_span!("environment", instance = %bus.instance);
    async move {
        let (_c, mut control) = bus.subscribe(&keys::all_runs(Topic::Control)).await?;
        let (_d, mut decisions) = bus.subscribe(&keys::all_runs(Topic::Decision)).await?;
        let (_r, mut ready) = bus.subscribe(&keys::all_runs(Topic::Ready)).await?;
        let _token = bus.announce(Service::Environment).await?;
        info!("ready");
        let mut live: HashMap<RunId, Live> = HashMap::new();
        let mut early: HashMap<RunId, HashSet<Service>> = HashMap::new();
        let mut runs = Runs::default();
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => break,
                Some(raw) = control.recv() => {
                    let Some(msg) = bus.decode::<ControlMsg>(&raw) else { continue };
                    if let Control::Start { spec, assignment } = msg.control {
                        if runs.start(&spec.run, &assignment, Service::Environment, &bus.instance) {
                            match EnvironmentCore::new(&spec) {
                                Ok(core) => {
                                    info!(run = %spec.run, "run started");
                                    bus.follow(&spec.run, &[Topic::Decision])?;
                                    // A person may join late: the agent does not wait for one.
                                    let mut waiting = HashSet::from([Service::Learner, Service::Recorder]);
                                    if spec.teacher.name != crate::HUMAN {
                                        waiting.insert(Service::Teacher);
                                    }
                                    for s in early.remove(&spec.run).unwrap_or_default() {
                                        waiting.remove(&s);
                                    }
                                    let mut l = Live { core, waiting };
                                    if l.waiting.is_empty() {
                                        let obs = l.core.start();
                                        bus.publish(&obs).await?;
                                    }
                                    live.insert(spec.run.clone(), l);
                                }
                                Err(e) => bus.reject(&raw.key, &Invalid::Refused(e.to_string())),
                            }
                        } else {
                            early.remove(&spec.run);
                        }
                    }
                }
                Some(raw) = ready.recv() => {
                    let Some(r) = bus.decode::<Ready>(&raw) else { continue };
                    let Some(l) = live.get_mut(&r.run) else {
                        if !runs.is_other(&r.run) {
                            early.entry(r.run.clone()).or_default().insert(r.service);
                        }
                        continue;
                    };
                    if l.waiting.remove(&r.service) && l.waiting.is_empty() {
                        let obs = l.core.start();
                        bus.publish(&obs).await?;
                    }
                }
                Some(raw) = decisions.recv() => {
                    let Some(d) = bus.decode::<Decision>(&raw) else { continue };
                    if !runs.admit(&bus, &raw.key, &d.run, live.contains_key(&d.run)) {
                        continue;
                    }
                    let l = live.get_mut(&d.run).expect("mine");
                    match l.core.on_decision(&d) {
                        Ok(obs) => {
                            bus.publish(&obs).await?;
                            if matches!(obs.status, SessionStatus::Finished { .. }) {
                                info!(run = %d.run, steps = obs.step, "session finished");
                                live.remove(&d.run);
                                runs.finish(&d.run);
                                bus.end_run(&d.run).await?;
                            }
                        }
                        Err(e) => {
                            warn!(run = %d.run, error = %e, "decision refused");
                            bus.reject(&raw.key, &Invalid::Refused(e.to_string()));
                        }
                    }
                }
            }
        }
        info!(live = live.len(), "stopping");
        bus.flush_logs().await?;
        bus.report();
        Ok(())
    }
    .instrument(span)
    .await
}
