//! Feedback strategies: how a learner interprets a teacher's feedback.
//!
//! A strategy decides both how feedback updates the value function (by default the plain
//! Q-learning update) and whether it overrides the next action selection. The symmetric
//! baseline never overrides; UNDO (Algorithm 1) answers a negative reward after a reversible
//! action by reversing it. Strategies hold no value function of their own, so replacing one
//! between two steps keeps everything learned: this is what hot-swapping relies on.

use crate::qtable::{QParams, QTable, Update};
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{ActionId, ChosenBy, Feedback, Observation};

/// What a strategy sees when the learner is about to choose an action.
pub struct Cycle<'a> {
    pub obs: &'a Observation,
    /// The total reward credited to the previous decision ("reward last cycle"), if it was an
    /// action whose outcome the learner has seen.
    pub last_reward: Option<f64>,
    /// The previous action, if the previous decision was one.
    pub last_action: Option<ActionId>,
}

pub trait FeedbackStrategy: Send {
    /// The registry name.
    fn name(&self) -> &'static str;
    /// The name and parameters that would rebuild this strategy (recorded with runs).
    fn spec(&self) -> PluginSpec;
    /// Every feedback event the learner receives, including silences.
    fn on_feedback(&mut self, _feedback: &Feedback) {}
    /// Updates the value function for one transition; the default is Algorithm 1, line 9.
    fn update(&mut self, q: &mut QTable, u: &Update, p: &QParams) -> f64 {
        q.q_learning(u, p)
    }
    /// Overrides the next action selection, or leaves it to the policy with `None`.
    fn choose(&mut self, _cycle: &Cycle<'_>) -> Option<(ActionId, ChosenBy)> {
        None
    }
}

/// The baseline: feedback only updates Q, positive and negative alike.
pub struct Symmetric;

impl FeedbackStrategy for Symmetric {
    fn name(&self) -> &'static str {
        "symmetric"
    }
    fn spec(&self) -> PluginSpec {
        PluginSpec::named("symmetric")
    }
}

/// Algorithm 1: after a reward below `threshold` for a reversible action, the next action is
/// that action's undo (when it is available).
pub struct Undo {
    /// The paper's −0.25: "reward last cycle < −.25".
    pub threshold: f64,
}

impl FeedbackStrategy for Undo {
    fn name(&self) -> &'static str {
        "undo"
    }
    fn spec(&self) -> PluginSpec {
        PluginSpec::named("undo").with("threshold", self.threshold)
    }
    fn choose(&mut self, c: &Cycle<'_>) -> Option<(ActionId, ChosenBy)> {
        let r = c.last_reward?;
        c.last_action?;
        let u = c.obs.undo?;
        (r < self.threshold && c.obs.actions.iter().any(|a| a.id == u))
            .then_some((u, ChosenBy::Undo))
    }
}

/// The names the registry knows.
pub const STRATEGIES: &[&str] = &["symmetric", "undo"];

/// The strategy registry: a name and parameters to an implementation.
pub fn make_strategy(spec: &PluginSpec) -> Result<Box<dyn FeedbackStrategy>, ParamError> {
    let mut r = spec.params.reader(&spec.name);
    let s: Box<dyn FeedbackStrategy> = match spec.name.as_str() {
        "symmetric" => Box::new(Symmetric),
        "undo" => Box::new(Undo {
            threshold: r.take("threshold", -0.25, -1.0, 1.0)?,
        }),
        other => {
            return Err(ParamError::UnknownPlugin {
                kind: "strategy",
                name: other.to_owned(),
                known: STRATEGIES.join(", "),
            })
        }
    };
    r.finish()?;
    Ok(s)
}
