//! The teacher registry: every simulated teacher model by name, and how an experiment's
//! population of teachers of a model is drawn.
//!
//! A person is not a model: a run whose teacher is [`tutelage_schemas::spec::HUMAN`] has no
//! simulated teacher, and the planner never asks this registry for one. A model made outside
//! this crate (a teacher written in Python, which needs an embedded interpreter) is
//! [`register`]ed by the binary at start; its parameters shared by every teacher come from the
//! file's `[teacher] params`, each teacher's own from the `population` ranges.

use crate::model::{Oracle, TeacherParams};
use crate::population::Population;
use crate::published::{Coach, CoachParams, Griffith, GriffithParams, Sabl, SablParams};
use crate::teacher::TeacherModel;
use crate::workspace::Dialog;
use std::collections::BTreeMap;
use tutelage_schemas::spec::{Added, ParamError, Params, PluginSpec};
use tutelage_schemas::RunSpec;

/// A teacher model made outside this crate: how to make one and check one teacher's parameters.
#[derive(Clone, Copy)]
pub struct Registered {
    pub name: &'static str,
    pub make: fn(&RunSpec) -> Result<Box<dyn TeacherModel>, ParamError>,
    pub check: fn(&PluginSpec) -> Result<(), ParamError>,
}

static REGISTERED: Added<Registered> = Added::new();

/// Adds a teacher model made outside this crate; registering a name again replaces it.
pub fn register(model: Registered) {
    REGISTERED.add(model.name, model);
}

fn registered(name: &str) -> Option<Registered> {
    REGISTERED.get(name)
}

/// The simulated teacher models.
pub const TEACHERS: &[&str] = &[
    Oracle::NAME,
    Griffith::NAME,
    Sabl::NAME,
    Coach::NAME,
    Dialog::NAME,
];

fn unknown(name: &str) -> ParamError {
    ParamError::UnknownPlugin {
        kind: "teacher model",
        name: name.to_owned(),
        known: TEACHERS
            .iter()
            .copied()
            .chain(REGISTERED.names())
            .chain([tutelage_schemas::spec::HUMAN])
            .collect::<Vec<_>>()
            .join(", "),
    }
}

/// The run's teacher model, with its parameters checked.
pub fn make_teacher(spec: &RunSpec) -> Result<Box<dyn TeacherModel>, ParamError> {
    Ok(match spec.teacher.name.as_str() {
        Oracle::NAME => Box::new(Oracle::new(spec)?),
        Griffith::NAME => Box::new(Griffith::new(spec)?),
        Sabl::NAME => Box::new(Sabl::new(spec)?),
        Coach::NAME => Box::new(Coach::new(spec)?),
        Dialog::NAME => Box::new(Dialog::new(spec)?),
        other => match registered(other) {
            Some(m) => (m.make)(spec)?,
            None => return Err(unknown(other)),
        },
    })
}

/// `n` teachers of `model` from an experiment's shared parameters and parameter ranges under
/// `seed`, each checked. Every kitchen model draws each parameter uniformly from its range;
/// where a range is not given, the oracle draws from its default population and the published
/// models take their papers' defaults. The workspace teacher takes each range's low end, the
/// same for every teacher. A registered model (Python) takes `shared` as they are and draws each
/// range; the native models take no shared parameters.
pub fn population(
    model: &str,
    shared: &Params,
    ranges: &BTreeMap<String, (f64, f64)>,
    n: u32,
    seed: u64,
) -> Result<Vec<PluginSpec>, ParamError> {
    if let Some(m) = registered(model) {
        let mut known = PluginSpec {
            name: model.to_owned(),
            params: shared.clone(),
        };
        for (k, (lo, _)) in ranges {
            known.params.0.insert(k.clone(), (*lo).into());
        }
        let mut population = Population::of(known);
        for (name, (lo, hi)) in ranges {
            population.set(name, *lo, *hi)?;
        }
        let mut teachers = population.draw(n, seed)?;
        for t in &mut teachers {
            for (k, v) in &shared.0 {
                t.params.0.insert(k.clone(), v.clone());
            }
            (m.check)(t)?;
        }
        return Ok(teachers);
    }
    if let Some(name) = shared.0.keys().next() {
        return Err(ParamError::Refused {
            plugin: model.to_owned(),
            why: format!(
                "takes no [teacher] params (here {name:?}): its teachers' parameters are drawn \
                 from population ranges (a fixed value as a range [v, v])"
            ),
        });
    }
    type Check = fn(&PluginSpec) -> Result<(), ParamError>;
    let defaults = PluginSpec::named(model);
    let (mut population, check): (Population, Check) = match model {
        Oracle::NAME => (Population::default(), |s| {
            TeacherParams::from_spec(s).map(drop)
        }),
        Griffith::NAME => (
            Population::of(GriffithParams::from_spec(&defaults)?.to_spec()),
            |s| GriffithParams::from_spec(s).map(drop),
        ),
        Sabl::NAME => (
            Population::of(SablParams::from_spec(&defaults)?.to_spec()),
            |s| SablParams::from_spec(s).map(drop),
        ),
        Coach::NAME => (
            Population::of(CoachParams::from_spec(&defaults)?.to_spec()),
            |s| CoachParams::from_spec(s).map(drop),
        ),
        Dialog::NAME => {
            let mut t = PluginSpec::named(Dialog::NAME);
            for (k, (lo, _)) in ranges {
                t = t.with(k, *lo);
            }
            return Ok(vec![t; n as usize]);
        }
        other => return Err(unknown(other)),
    };
    for (name, (lo, hi)) in ranges {
        population.set(name, *lo, *hi)?;
    }
    let teachers = population.draw(n, seed)?;
    for t in &teachers {
        check(t)?;
    }
    Ok(teachers)
}
