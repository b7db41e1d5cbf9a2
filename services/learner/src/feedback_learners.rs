//! What the learners that learn from the teacher's feedback alone share: TAMER
//! ([`crate::tamer`]), COACH ([`crate::coach`]) and SABL ([`crate::sabl`]), each in its own file
//! with its paper's update rule. None of them learns from the environment's reward: that is
//! what they claim, that a person's feedback is enough. `docs/interpretations.md` gives each
//! rule, its defaults and what was checked.
//!
//! Here, once: [`Taken`] (a training action: its step, state, action and when) and the recent
//! ones, the guidance rule every learner here follows (the next action is one on the object
//! pointed at), a greedy choice with ties broken at random, the rewards of a feedback batch, and
//! the one interpretation each has, its own: its strategy has the learner's name, and the
//! Q-learner's strategies are refused (they share no value function).

use crate::agent::Inbound;
use rand::Rng;
use std::collections::VecDeque;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{
    ActionId, ChosenBy, FeedbackSource, ObjectId, Observation, Phase, StateIndex,
};

use crate::credit::HISTORY;

/// A training action as the learner took it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Taken {
    pub step: u64,
    pub at_us: u64,
    pub state: StateIndex,
    pub action: ActionId,
}

impl Taken {
    /// `action`, taken at `at_us` in answer to `obs`.
    pub(crate) fn of(obs: &Observation, action: ActionId, at_us: u64) -> Self {
        Taken {
            step: obs.step,
            at_us,
            state: obs.state,
            action,
        }
    }
}

/// The recent training actions, oldest first.
#[derive(Debug, Default)]
pub(crate) struct Recent(pub(crate) VecDeque<Taken>);

impl Recent {
    pub(crate) fn push(&mut self, t: Taken) {
        self.0.push_back(t);
        if self.0.len() > HISTORY {
            self.0.pop_front();
        }
    }
    pub(crate) fn latest(&self) -> Option<Taken> {
        self.0.back().copied()
    }
}

/// The candidates for the next action and what chose it: in the test, all of them (greedy);
/// in training, those on the object pointed at, if any (guidance), else all (the policy). The
/// shell never asks a learner to choose among none.
pub(crate) fn candidates(
    obs: &Observation,
    guidance: Option<ObjectId>,
) -> (Vec<ActionId>, ChosenBy) {
    let all = || obs.actions.iter().map(|a| a.id).collect();
    if obs.phase == Phase::Test {
        return (all(), ChosenBy::Greedy);
    }
    if let Some(o) = guidance {
        let on: Vec<ActionId> = obs
            .actions
            .iter()
            .filter(|a| a.involves(o))
            .map(|a| a.id)
            .collect();
        if !on.is_empty() {
            return (on, ChosenBy::Guidance);
        }
    }
    (all(), ChosenBy::Policy)
}

/// The action of highest `value` among `among`, ties broken at random.
pub(crate) fn argmax(
    among: &[ActionId],
    value: impl Fn(ActionId) -> f64,
    rng: &mut impl Rng,
) -> ActionId {
    let m = among
        .iter()
        .map(|a| value(*a))
        .fold(f64::NEG_INFINITY, f64::max);
    let best: Vec<ActionId> = among
        .iter()
        .copied()
        .filter(|a| value(*a) >= m - 1e-12)
        .collect();
    best[rng.gen_range(0..best.len())]
}

/// The strategy methods of an [`Agent`] whose one interpretation is its own name (`Self::NAME`).
macro_rules! one_reading {
    () => {
        fn strategy_name(&self) -> &'static str {
            Self::NAME
        }
        fn strategy_spec(&self) -> tutelage_schemas::spec::PluginSpec {
            tutelage_schemas::spec::PluginSpec::named(Self::NAME)
        }
        fn replace_strategy(
            &mut self,
            spec: &tutelage_schemas::spec::PluginSpec,
        ) -> Result<(), $crate::agent::LearnerError> {
            Ok($crate::feedback_learners::one_strategy(Self::NAME, spec)?)
        }
    };
}
pub(crate) use one_reading;

/// The one strategy of a learner here: its own name, no parameters.
pub(crate) fn one_strategy(learner: &str, spec: &PluginSpec) -> Result<(), ParamError> {
    if spec.name == learner {
        spec.params.reader(learner).finish()
    } else {
        Err(ParamError::UnknownPlugin {
            kind: "strategy",
            name: spec.name.clone(),
            known: format!(
                "{learner} (the {learner} learner has one interpretation, its own; the Q-learner's \
                 strategies share no value function with it)"
            ),
        })
    }
}

/// The teacher's rewards in `feedback`, with when they arrived.
pub(crate) fn rewards(
    feedback: &[Inbound],
) -> impl Iterator<Item = (f64, u64, FeedbackSource, u64)> + '_ {
    feedback.iter().filter_map(|f| {
        f.feedback
            .reward
            .map(|r| (r, f.received_us, f.feedback.source, f.feedback.seq))
    })
}

/// What the tests of the learners here share: a run of one learner, its observations, rewards
/// and actions.
#[cfg(test)]
pub(crate) mod test_support {
    use super::*;
    use tutelage_schemas::RunSpec;
    use tutelage_schemas::{AvailableAction, Feedback, RunId, SessionStatus};

    pub(crate) fn spec(learner: PluginSpec) -> RunSpec {
        let name = learner.name.clone();
        RunSpec::lone(
            "t",
            PluginSpec::named("kitchen"),
            learner,
            PluginSpec::named(&name),
            PluginSpec::named("oracle"),
        )
    }

    pub(crate) const S: StateIndex = StateIndex(5);
    pub(crate) const A: ActionId = ActionId(1);
    pub(crate) const B: ActionId = ActionId(2);

    pub(crate) fn taken(step: u64, at_s: f64, action: ActionId) -> Taken {
        Taken {
            step,
            at_us: (at_s * 1e6) as u64,
            state: S,
            action,
        }
    }

    pub(crate) fn reward(r: Option<f64>, seq: u64) -> Inbound {
        Inbound {
            feedback: Feedback {
                run: RunId::new("t").unwrap(),
                seq,
                step: 0,
                reward: r,
                guidance: None,
                end_training: false,
                source: FeedbackSource::Human,
                sent_at_us: 0,
                delay_us: None,
            },
            received_us: 0,
        }
    }

    pub(crate) fn obs(step: u64) -> Observation {
        Observation {
            run: RunId::new("t").unwrap(),
            seq: step + 1,
            step,
            phase: Phase::Training,
            episode: 0,
            state: S,
            actions: vec![
                AvailableAction { id: A, objects: 1 },
                AvailableAction { id: B, objects: 2 },
            ],
            undo: None,
            transition: None,
            status: SessionStatus::Running,
            asking: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::*;
    use tutelage_schemas::spec::PluginSpec;

    #[test]
    fn these_learners_refuse_the_q_learners_strategies() {
        for l in ["tamer", "coach", "sabl"] {
            let mut x = spec(PluginSpec::named(l));
            x.strategy = PluginSpec::named("undo");
            let e = crate::registry::make_agent(&x)
                .err()
                .expect("refused")
                .to_string();
            assert!(e.contains("share no value function"), "{e}");
        }
    }
}
