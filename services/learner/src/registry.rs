//! The learner registry: every learner plugin and the strategies each one understands, by name.
//!
//! The one place that maps a run's `learner` and `strategy` names to implementations; the
//! planner and the command line ask it whether a strategy suits a learner, instead of keeping
//! lists of their own. The native learners are listed here; a learner whose code lives outside
//! this crate (a Python learner, which needs an embedded interpreter) is [`register`]ed by the
//! binary at start, so every caller finds it the same way. Its strategies are its own (a
//! Python class names them), so its checks take the learner's parameters too.

use crate::agent::{Agent, Learner, LearnerError};
use crate::coach::{CoachLearner, CoachParams};
use crate::goal::{GoalAgent, GOAL_STRATEGIES};
use crate::qlearning::QLearner;
use crate::sabl::{SablLearner, SablParams};
use crate::strategy::STRATEGIES;
use crate::tamer::{Tamer, TamerParams};
use tutelage_schemas::spec::{Added, ParamError, PluginSpec};
use tutelage_schemas::RunSpec;

/// A learner made outside this crate: how to make it and check it.
#[derive(Clone, Copy)]
pub struct Registered {
    pub name: &'static str,
    pub make: fn(&RunSpec) -> Result<Box<dyn Agent>, LearnerError>,
    /// Whether the learner (its name and parameters) can be made.
    pub check_learner: fn(&PluginSpec) -> Result<(), ParamError>,
    /// Whether this learner, with these parameters, understands the strategy.
    pub check_strategy: fn(&PluginSpec, &PluginSpec) -> Result<(), ParamError>,
}

static REGISTERED: Added<Registered> = Added::new();

/// Adds a learner made outside this crate; registering a name again replaces it.
pub fn register(learner: Registered) {
    REGISTERED.add(learner.name, learner);
}

fn registered(name: &str) -> Option<Registered> {
    REGISTERED.get(name)
}

/// The learner plugins, each with the strategies it understands.
pub const LEARNERS: &[(&str, &[&str])] = &[
    (QLearner::NAME, STRATEGIES),
    (GoalAgent::NAME, GOAL_STRATEGIES),
    (Tamer::NAME, &[Tamer::NAME]),
    (CoachLearner::NAME, &[CoachLearner::NAME]),
    (SablLearner::NAME, &[SablLearner::NAME]),
];

fn unknown(name: &str) -> ParamError {
    ParamError::UnknownPlugin {
        kind: "learner",
        name: name.to_owned(),
        known: LEARNERS
            .iter()
            .map(|(n, _)| *n)
            .chain(REGISTERED.names())
            .collect::<Vec<_>>()
            .join(", "),
    }
}

/// The run's learner plugin, with its parameters and strategy checked.
pub fn make_agent(spec: &RunSpec) -> Result<Box<dyn Agent>, LearnerError> {
    Ok(match spec.learner.name.as_str() {
        QLearner::NAME => Box::new(QLearner::new(spec)?),
        GoalAgent::NAME => Box::new(GoalAgent::new(spec)?),
        Tamer::NAME => Box::new(Tamer::new(spec)?),
        CoachLearner::NAME => Box::new(CoachLearner::new(spec)?),
        SablLearner::NAME => Box::new(SablLearner::new(spec)?),
        other => match registered(other) {
            Some(l) => (l.make)(spec)?,
            None => return Err(unknown(other).into()),
        },
    })
}

/// The run's learner: its plugin in the shell every learner shares, strategy changes checked
/// here.
pub fn learner(spec: &RunSpec) -> Result<Learner, LearnerError> {
    Ok(Learner::from_agent(spec, make_agent(spec)?, check_strategy))
}

/// Whether the learner plugin exists and takes these parameters.
pub fn check_learner(learner: &PluginSpec) -> Result<(), ParamError> {
    match learner.name.as_str() {
        QLearner::NAME => crate::qtable::QParams::from_spec(learner).map(|_| ()),
        GoalAgent::NAME => GoalAgent::check_params(learner),
        Tamer::NAME => TamerParams::from_spec(learner).map(drop),
        CoachLearner::NAME => CoachParams::from_spec(learner).map(drop),
        SablLearner::NAME => SablParams::from_spec(learner).map(drop),
        other => match registered(other) {
            Some(l) => (l.check_learner)(learner),
            None => Err(unknown(other)),
        },
    }
}

/// The strategies a native learner understands (a registered one names its own).
pub fn strategies_for(learner: &str) -> Result<&'static [&'static str], ParamError> {
    LEARNERS
        .iter()
        .find(|(n, _)| *n == learner)
        .map(|(_, s)| *s)
        .ok_or_else(|| unknown(learner))
}

/// Whether `strategy` (its name and parameters) is one that `learner` understands.
pub fn check_strategy(learner: &PluginSpec, strategy: &PluginSpec) -> Result<(), ParamError> {
    if let Some(l) = registered(&learner.name) {
        return (l.check_strategy)(learner, strategy);
    }
    let learner = learner.name.as_str();
    let own = strategies_for(learner)?;
    if !own.contains(&strategy.name.as_str()) {
        if let Some((owner, _)) = LEARNERS
            .iter()
            .find(|(_, names)| names.contains(&strategy.name.as_str()))
        {
            return Err(ParamError::OtherLearner {
                strategy: strategy.name.clone(),
                owner: (*owner).to_owned(),
                learner: learner.to_owned(),
                known: own.join(", "),
            });
        }
    }
    match learner {
        QLearner::NAME => crate::strategy::make_strategy(strategy).map(|_| ()),
        GoalAgent::NAME => crate::goal::goal_strategy(strategy).map(|_| ()),
        Tamer::NAME | CoachLearner::NAME | SablLearner::NAME => {
            crate::feedback_learners::one_strategy(learner, strategy)
        }
        other => Err(unknown(other)),
    }
}

/// Whether some learner understands `strategy`; the error of the first learner that knows its
/// name, or a list of every strategy when none does.
pub fn check_strategy_for_any(strategy: &PluginSpec) -> Result<(), ParamError> {
    for (learner, names) in LEARNERS {
        if names.contains(&strategy.name.as_str()) {
            return check_strategy(&PluginSpec::named(learner), strategy);
        }
    }
    let mut known: Vec<&str> = LEARNERS
        .iter()
        .flat_map(|(_, s)| s.iter().copied())
        .collect();
    known.sort_unstable();
    known.dedup();
    Err(ParamError::UnknownPlugin {
        kind: "strategy",
        name: strategy.name.clone(),
        known: known.join(", "),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_learner_knows_its_own_strategies_and_refuses_the_others() {
        let check_strategy = |l: &str, s: &PluginSpec| check_strategy(&PluginSpec::named(l), s);
        assert!(check_strategy("q-learning", &PluginSpec::named("undo")).is_ok());
        assert!(check_strategy("q-learning", &PluginSpec::named("mark-wrong")).is_err());
        assert!(check_strategy("goal-hypothesis", &PluginSpec::named("mark-wrong")).is_ok());
        assert!(check_strategy("goal-hypothesis", &PluginSpec::named("undo")).is_err());
        assert!(check_strategy("sarsa", &PluginSpec::named("undo")).is_err());
        // Across kinds: refused, saying that nothing is shared and what to do instead.
        let e = check_strategy("q-learning", &PluginSpec::named("tamer"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("share no value function") && e.contains("learner = \"tamer\""),
            "{e}"
        );
        let e = check_strategy("tamer", &PluginSpec::named("undo"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("q-learning learner's"), "{e}");
        // `refine` is both learners' name for refinement; its parameters are the learner's.
        assert!(check_strategy_for_any(&PluginSpec::named("mark-wrong")).is_ok());
        assert!(check_strategy_for_any(&PluginSpec::named("undo").with("threshold", -0.5)).is_ok());
        assert!(check_strategy_for_any(&PluginSpec::named("undo").with("treshold", -0.5)).is_err());
        let e = check_strategy_for_any(&PluginSpec::named("undoo")).unwrap_err();
        assert!(
            e.to_string().contains("mark-wrong") && e.to_string().contains("undo"),
            "{e}"
        );
    }
}
