//! From an experiment to its runs, with every plugin checked before anything runs.
//!
//! Each plugin validates its own parameters, and each plugin kind's registry in its crate
//! knows its names (environments, learners and their strategies, teacher models, credit
//! rules); this module only builds the run specs and turns a plugin's refusal into an error
//! that names the line of the experiment file it came from.

use tutelage_environment::EnvironmentCore;
use tutelage_schemas::experiment::{Experiment, ExperimentError};
use tutelage_schemas::spec::HUMAN;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::RunSpec;
use tutelage_teacher::TeacherCore;

/// The default experiment: the paper's design, as `deploy/experiments/table1.toml` holds it.
pub const TABLE1: &str = include_str!("../../../deploy/experiments/table1.toml");

/// Every run of `e`: conditions × teachers × replicates, conditions outermost.
pub fn plan(e: &Experiment) -> Result<Vec<RunSpec>, ExperimentError> {
    let at = |line: usize| {
        move |err: ParamError| ExperimentError {
            line,
            reason: err.to_string(),
        }
    };
    if e.teacher_model == HUMAN && e.protocol.pacing == tutelage_schemas::Pacing::Lockstep {
        return Err(ExperimentError {
            line: e.lines.teacher,
            reason: "a human teacher needs real-time pacing: set [session] wait_ms".into(),
        });
    }
    // The credit rule, here rather than in the learner: a misspelt rule used to be planned,
    // then refused by the learner of every run, each of which stalled and was played again.
    tutelage_learner::make_credit(&e.protocol.credit).map_err(at(e.lines.credit))?;
    let teachers = if e.teacher_model == HUMAN {
        if let Some(name) = e.population.keys().next() {
            return Err(ExperimentError {
                line: e.lines.teacher,
                reason: format!(
                    "a person teaches this experiment: the population parameter {name:?} means nothing here"
                ),
            });
        }
        vec![PluginSpec::named(HUMAN); e.teachers as usize]
    } else {
        tutelage_teacher::population(
            &e.teacher_model,
            &e.teacher_params,
            &e.population,
            e.teachers,
            e.seed,
        )
        .map_err(at(e.lines.teacher))?
    };
    let plan = if e.teacher_model == HUMAN {
        e.plan_hash(&[])
    } else {
        e.plan_hash(&teachers)
    };
    let mut runs = Vec::new();
    for c in &e.conditions {
        for (i, teacher) in teachers.iter().enumerate() {
            for r in 0..e.replicates {
                runs.push(e.run_spec(
                    e.run_id(&c.name, i as u32, r),
                    c,
                    i as u32,
                    r,
                    teacher.clone(),
                    &plan,
                ));
            }
        }
        // Each plugin checks its parameters once per condition, before anything runs.
        let spec = runs.last().expect("teachers >= 1");
        EnvironmentCore::new(spec).map_err(|err| ExperimentError {
            line: e.lines.environment,
            reason: err.to_string(),
        })?;
        // The learner and its parameters, then the condition's strategy for that learner.
        let learner_line = if c.learner.is_some() {
            c.learner_line
        } else {
            e.lines.learner
        };
        tutelage_learner::check_learner(&spec.learner).map_err(at(learner_line))?;
        tutelage_learner::check_strategy(&spec.learner, &spec.strategy).map_err(|err| {
            let line = if matches!(err, ParamError::UnknownPlugin { .. }) {
                c.strategy_line
            } else {
                c.params_line
            };
            ExperimentError {
                line,
                reason: err.to_string(),
            }
        })?;
        if e.teacher_model != HUMAN {
            TeacherCore::new(spec).map_err(at(e.lines.teacher))?;
        }
    }
    Ok(runs)
}

/// Parses and plans an experiment file's text.
pub fn load(text: &str) -> Result<(Experiment, Vec<RunSpec>), ExperimentError> {
    let e = Experiment::parse(text)?;
    let runs = plan(&e)?;
    Ok((e, runs))
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_misspelt_credit_rule_is_refused_with_its_line() {
        let text = super::TABLE1.replacen("[session]", "[session]\ncredit = \"delay-windw\"", 1);
        let line = text
            .lines()
            .position(|l| l.contains("delay-windw"))
            .unwrap()
            + 1;
        let err = super::load(&text).unwrap_err();
        assert_eq!(err.line, line, "{err:?}");
        assert!(
            err.reason.contains("delay-windw") && err.reason.contains("delay-window"),
            "{err:?}"
        );
        assert!(super::load(super::TABLE1).is_ok());
    }
}
