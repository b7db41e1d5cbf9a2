//! The two faces of an environment: the pure [`Model`] and the episodic [`Environment`].

use crate::EnvError;
use std::sync::Arc;
use tutelage_schemas::{ActionId, AvailableAction, ObjectId, Outcome, StateIndex};

/// A world's rules, as a deterministic function over canonical state indices.
///
/// State indices are dense in `0..state_space()`, so a tabular learner can use them directly
/// and a planner can keep per-state arrays. Everything a learner needs to know about actions
/// (their objects, their undo) comes from here, so the learner never depends on a world.
pub trait Model: Send + Sync {
    /// The registry name, for example `"kitchen"`.
    fn name(&self) -> &'static str;
    /// The size of the product of the state variables' domains: every index is below it.
    fn state_space(&self) -> u32;
    fn action_count(&self) -> u16;
    /// The state an episode starts in. The seed is there for worlds with random starts;
    /// the kitchen always starts with everything on the shelf.
    fn initial_state(&self, seed: u64) -> StateIndex;
    /// Every state an episode may start in (Taxi's passenger and destination are drawn at
    /// each reset): a search of the world starts from all of them.
    fn starts(&self) -> Vec<StateIndex> {
        vec![self.initial_state(0)]
    }
    /// The actions available in `s`, in increasing id order.
    fn available(&self, s: StateIndex) -> Vec<ActionId>;
    /// The effect of `a` in `s`: the next state, the outcome and the environment's own reward.
    /// `a` must be available in `s`.
    fn transition(&self, s: StateIndex, a: ActionId) -> (StateIndex, Outcome, f64);
    /// Every outcome of `a` in `s` with its probability: the next state and the outcome. A
    /// world without chance has one, its [`Model::transition`].
    fn outcomes(&self, s: StateIndex, a: ActionId) -> Vec<(f64, StateIndex, Outcome)> {
        let (next, outcome, _) = self.transition(s, a);
        vec![(1.0, next, outcome)]
    }
    /// The action that reverses `a`, if any (the paper's undo table).
    fn undo(&self, a: ActionId) -> Option<ActionId>;
    /// Bit `i` is set when `a` involves object `i`.
    fn action_objects(&self, a: ActionId) -> u32;
    fn object_names(&self) -> &'static [&'static str];
    fn action_name(&self, a: ActionId) -> String;
    /// A human-readable description of `s`.
    fn render(&self, s: StateIndex) -> String;

    /// A picture of `s` (PNG), for a world that draws itself (a Gymnasium task's `rgb_array`
    /// frame) and has no text frame to show a person; `None` when it has none.
    fn picture(&self, _s: StateIndex) -> Option<std::sync::Arc<Vec<u8>>> {
        None
    }

    /// The task's goal in words, for worlds whose goal is a parameter (Leo's workspace), so
    /// that a learner's beliefs can be checked against it.
    fn goal_description(&self) -> Option<String> {
        None
    }

    /// Whether every action has one outcome, so that [`Model::transition`] is the world's
    /// whole truth. A world with chance in it (a slippery FrozenLake) says no: its
    /// `transition` gives the most likely outcome only, and its episodes are played by its
    /// [`Model::engine`].
    fn deterministic(&self) -> bool {
        true
    }

    /// A world with an engine of its own (a Gymnasium environment, whose `step` and random
    /// stream are its own) gives a fresh one for each run; a world that is its own function
    /// gives none and is played by [`Simulator`] ([`episodes`]).
    fn engine(&self) -> Option<Result<Box<dyn Environment>, EnvError>> {
        None
    }

    /// The available actions with their objects, as observations carry them.
    fn available_actions(&self, s: StateIndex) -> Vec<AvailableAction> {
        self.available(s)
            .into_iter()
            .map(|id| AvailableAction {
                id,
                objects: self.action_objects(id),
            })
            .collect()
    }

    /// The object named `name`, if the world has one.
    fn object(&self, name: &str) -> Option<ObjectId> {
        self.object_names()
            .iter()
            .position(|n| *n == name)
            .map(|i| ObjectId(i as u8))
    }
}

/// A fresh episode player for one run of `model`: its own engine, or [`Simulator`].
pub fn episodes(model: &Arc<dyn Model>) -> Result<Box<dyn Environment>, EnvError> {
    model
        .engine()
        .unwrap_or_else(|| Ok(Box::new(Simulator::new(model.clone(), None))))
}

/// The result of one [`Environment::step`], as Gymnasium returns it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub state: StateIndex,
    pub reward: f64,
    /// The episode reached a terminal state (goal or disaster): do not bootstrap.
    pub terminated: bool,
    /// The episode was cut short by the step limit: bootstrap as usual.
    pub truncated: bool,
    pub outcome: Outcome,
}

/// The episodic interface in the spirit of Gymnasium.
pub trait Environment: Send {
    /// A new episode, seeded. Only a world's own engine can fail here (a Python
    /// environment that raises).
    fn reset(&mut self, seed: u64) -> Result<StateIndex, EnvError>;
    fn step(&mut self, a: ActionId) -> Result<Step, EnvError>;
    fn state(&self) -> StateIndex;
    fn available_actions(&self) -> Vec<AvailableAction>;
    fn render(&self) -> String;
}

/// Any [`Model`] as an [`Environment`], with an optional per-episode step limit.
pub struct Simulator {
    pub model: Arc<dyn Model>,
    state: StateIndex,
    steps: u32,
    /// Episodes longer than this are truncated; `None` lets them run.
    pub max_episode_steps: Option<u32>,
}

impl Simulator {
    pub fn new(model: Arc<dyn Model>, max_episode_steps: Option<u32>) -> Self {
        let state = model.initial_state(0);
        Simulator {
            model,
            state,
            steps: 0,
            max_episode_steps,
        }
    }
}

impl Environment for Simulator {
    fn reset(&mut self, seed: u64) -> Result<StateIndex, EnvError> {
        self.state = self.model.initial_state(seed);
        self.steps = 0;
        Ok(self.state)
    }

    fn step(&mut self, a: ActionId) -> Result<Step, EnvError> {
        if !self.model.available(self.state).contains(&a) {
            return Err(EnvError::Unavailable {
                action: a.0,
                state: self.state.0,
            });
        }
        let (next, mut outcome, reward) = self.model.transition(self.state, a);
        self.state = next;
        self.steps += 1;
        if outcome == Outcome::Continue && self.max_episode_steps.is_some_and(|m| self.steps >= m) {
            outcome = Outcome::Truncated;
        }
        Ok(Step {
            state: next,
            reward,
            terminated: outcome.terminated(),
            truncated: outcome == Outcome::Truncated,
            outcome,
        })
    }

    fn state(&self) -> StateIndex {
        self.state
    }

    fn available_actions(&self) -> Vec<AvailableAction> {
        self.model.available_actions(self.state)
    }

    fn render(&self) -> String {
        self.model.render(self.state)
    }
}
