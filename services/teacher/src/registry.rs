//! The teacher registry: every simulated teacher model by name, and how an experiment's
//! population of teachers of a model is drawn.
//!
//! A person is not a model: a run whose teacher is [`tutelage_schemas::spec::HUMAN`] has no
//! simulated teacher, and the planner never asks this registry for one.

use crate::model::Oracle;
use crate::population::Population;
use crate::workspace::Dialog;
use std::collections::BTreeMap;
use std::time::Duration;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{ObjectId, Observation, RunSpec};

/// A simulated teacher: it answers the observations that expect feedback.
pub trait TeacherModel: Send {
    /// The answer to a training observation of a running session.
    fn answer(&mut self, obs: &Observation) -> Reply;
}

/// A teacher's answer to one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    pub reward: Option<f64>,
    pub guidance: Option<ObjectId>,
    pub end_training: bool,
    /// Real-time pacing only: how long after the observation the answer is sent.
    pub delay: Duration,
}

/// The simulated teacher models.
pub const TEACHERS: &[&str] = &[Oracle::NAME, Dialog::NAME];

fn unknown(name: &str) -> ParamError {
    ParamError::UnknownPlugin {
        kind: "teacher model",
        name: name.to_owned(),
        known: format!("{}, {}", TEACHERS.join(", "), tutelage_schemas::spec::HUMAN),
    }
}

/// The run's teacher model, with its parameters checked.
pub fn make_teacher(spec: &RunSpec) -> Result<Box<dyn TeacherModel>, ParamError> {
    Ok(match spec.teacher.name.as_str() {
        Oracle::NAME => Box::new(Oracle::new(spec)?),
        Dialog::NAME => Box::new(Dialog::new(spec)?),
        other => return Err(unknown(other)),
    })
}

/// `n` teachers of `model` from an experiment's parameter ranges under `seed`. The oracle
/// draws each parameter uniformly from its range (the default population where a range is not
/// given); the workspace teacher takes each range's low end, the same for every teacher.
pub fn population(
    model: &str,
    ranges: &BTreeMap<String, (f64, f64)>,
    n: u32,
    seed: u64,
) -> Result<Vec<PluginSpec>, ParamError> {
    match model {
        Oracle::NAME => {
            let mut population = Population::default();
            for (name, (lo, hi)) in ranges {
                population.set(name, *lo, *hi)?;
            }
            population.draw(n, seed)
        }
        Dialog::NAME => {
            let mut t = PluginSpec::named(Dialog::NAME);
            for (k, (lo, _)) in ranges {
                t = t.with(k, *lo);
            }
            Ok(vec![t; n as usize])
        }
        other => Err(unknown(other)),
    }
}
