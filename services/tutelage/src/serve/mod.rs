//! The four services: each a core from its crate behind a thin Zenoh adapter.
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

use std::collections::{HashMap, HashSet};
use tracing::info;
use tutelage_bus::{Bus, BusError, Raw};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::validate::Invalid;
use tutelage_schemas::{Assignment, Control, ControlMsg, Ready, RunId, RunSpec, Service};

/// The runs an instance has heard of: its own, and those assigned to other instances.
#[derive(Default)]
pub struct Runs {
    others: HashSet<RunId>,
    finished: HashSet<RunId>,
}

/// What an instance makes of a message's run.
pub enum Whose {
    Mine,
    /// Another instance plays it, or it is over: ignore quietly.
    NotMine,
    Unknown,
}

impl Runs {
    /// Records a started run; whether this instance plays it.
    pub fn start(
        &mut self,
        run: &RunId,
        assignment: &Assignment,
        service: Service,
        instance: &str,
    ) -> bool {
        let who = match service {
            Service::Environment => &assignment.environment,
            Service::Learner => &assignment.learner,
            Service::Teacher => &assignment.teacher,
            Service::Recorder => &assignment.recorder,
        };
        self.finished.remove(run);
        if who == instance {
            self.others.remove(run);
            true
        } else {
            self.others.insert(run.clone());
            false
        }
    }

    /// Whether another instance plays this run.
    pub fn is_other(&self, run: &RunId) -> bool {
        self.others.contains(run)
    }

    pub fn finish(&mut self, run: &RunId) {
        self.finished.insert(run.clone());
    }

    /// Whether a message about `run` is for this instance (it is among `live`, the runs it
    /// plays); a message for a run nobody started is rejected (counted and logged) on the way.
    pub fn admit<V>(&self, bus: &Bus, key: &str, run: &RunId, live: &HashMap<RunId, V>) -> bool {
        match self.whose(run, live.contains_key(run)) {
            Whose::Mine => true,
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

/// Tells the run's environment that this instance has subscribed to the run's keys.
pub fn say_ready(bus: &Bus, run: &RunId, service: Service) -> Result<(), BusError> {
    let ready = Ready {
        run: run.clone(),
        service,
        instance: bus.instance.clone(),
    };
    bus.put(&keys::run(run, Topic::Ready), &ready)
}

/// The end of a service's life, once its step callbacks are gone: its last log batches go
/// to the recorder and its count of refused messages to its log.
pub fn stop(bus: &Bus, live: usize) -> Result<(), BusError> {
    info!(live, "stopping");
    bus.flush_logs()?;
    bus.report();
    Ok(())
}

impl Runs {
    /// A control message that starts a run: its spec, and whether this instance plays it
    /// (recorded either way). `None` for anything else (a refused message is counted).
    pub fn take_start(
        &mut self,
        bus: &Bus,
        raw: &Raw,
        service: Service,
    ) -> Option<(RunSpec, bool)> {
        let msg = bus.decode::<ControlMsg>(raw)?;
        let Control::Start { spec, assignment } = msg.control else {
            return None;
        };
        let mine = self.start(&spec.run, &assignment, service, &bus.instance);
        Some((spec, mine))
    }
}

/// The rejection for a message of a run nobody started.
pub fn unknown(run: &RunId) -> Invalid {
    Invalid::UnknownRun(run.to_string())
}
