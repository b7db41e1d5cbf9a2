//! The teacher service for simulated teachers: one [`TeacherCore`] per run it plays.
//!
//! In lockstep each answer is published at once; in real time after the teacher model's
//! delay, as a person's would arrive.

use super::Runs;
use crate::bus::{shutdown_signal, Bus, BusError};
use std::collections::HashMap;
use tracing::{info, info_span, Instrument};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::validate::Invalid;
use tutelage_schemas::{
    Control, ControlMsg, Observation, Pacing, Ready, RunId, Service, SessionStatus,
};
use tutelage_teacher::TeacherCore;

pub async fn run(bus: Bus) -> Result<(), BusError> {
    let span = info_span!("teacher", instance = %bus.instance);
    async move {
        let (_c, mut control) = bus.subscribe(&keys::all_runs(Topic::Control)).await?;
        let (_o, mut observations) = bus.subscribe(&keys::all_runs(Topic::Obs)).await?;
        let _token = bus.announce(Service::Teacher).await?;
        info!("ready");
        let mut live: HashMap<RunId, (TeacherCore, Pacing)> = HashMap::new();
        let mut runs = Runs::default();
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => break,
                Some(raw) = control.recv() => {
                    let Some(msg) = bus.decode::<ControlMsg>(&raw) else { continue };
                    if let Control::Start { spec, assignment } = msg.control {
                        if runs.start(&spec.run, &assignment, Service::Teacher, &bus.instance) {
                            match TeacherCore::new(&spec) {
                                Ok(core) => {
                                    bus.follow(&spec.run, &[Topic::Obs])?;
                                    live.insert(spec.run.clone(), (core, spec.protocol.pacing));
                                    let ready = Ready { run: spec.run.clone(), service: Service::Teacher, instance: bus.instance.clone() };
                                    bus.put(&keys::run(&spec.run, Topic::Ready), &ready).await?;
                                }
                                Err(e) => bus.reject(&raw.key, &Invalid::Refused(e.to_string())),
                            }
                        }
                    }
                }
                Some(raw) = observations.recv() => {
                    let Some(o) = bus.decode::<Observation>(&raw) else { continue };
                    if !runs.admit(&bus, &raw.key, &o.run, live.contains_key(&o.run)) {
                        continue;
                    }
                    let (core, pacing) = live.get_mut(&o.run).expect("mine");
                    if let Some(answer) = core.on_observation(&o) {
                        match pacing {
                            Pacing::Lockstep => bus.publish(&answer.feedback).await?,
                            Pacing::RealTime { .. } => {
                                let bus = bus.clone();
                                tokio::spawn(async move {
                                    tokio::time::sleep(answer.delay).await;
                                    let mut f = answer.feedback;
                                    f.sent_at_us = crate::bus::now_us();
                                    let _ = bus.publish(&f).await;
                                });
                            }
                        }
                    }
                    if matches!(o.status, SessionStatus::Finished { .. }) {
                        live.remove(&o.run);
                        runs.finish(&o.run);
                        bus.end_run(&o.run).await?;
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
