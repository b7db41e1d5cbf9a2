//! The paper's per-session measures (Table I), over the training phase of one session.

use crate::assemble::StepRow;
use std::collections::HashSet;
use tutelage_schemas::{Outcome, Phase};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measures {
    /// Distinct states in which the agent took a training action.
    pub unique_states: u32,
    /// Training episodes that ended in a disaster.
    pub failures: u32,
    /// Disasters before the first goal (all of them when the goal was never reached).
    pub failures_before_goal: u32,
    /// Actions up to and including the one that first reached the goal; `None` if never.
    pub actions_to_goal: Option<u32>,
    /// Training actions.
    pub actions: u32,
    pub goals: u32,
    /// The test episode: success, and its number of actions.
    pub test_success: bool,
    pub test_actions: u32,
}

impl Measures {
    pub fn of(steps: &[StepRow], test: (bool, u32)) -> Measures {
        let training: Vec<&StepRow> =
            steps.iter().filter(|s| s.phase == Phase::Training && s.action.is_some()).collect();
        let states: HashSet<_> = training.iter().map(|s| s.state).collect();
        let first_goal = training.iter().position(|s| s.outcome == Some(Outcome::Goal));
        let disaster = |s: &&&StepRow| s.outcome == Some(Outcome::Disaster);
        Measures {
            unique_states: states.len() as u32,
            failures: training.iter().filter(disaster).count() as u32,
            failures_before_goal: training[..first_goal.unwrap_or(training.len())].iter().filter(disaster).count() as u32,
            actions_to_goal: first_goal.map(|i| i as u32 + 1),
            actions: training.len() as u32,
            goals: training.iter().filter(|s| s.outcome == Some(Outcome::Goal)).count() as u32,
            test_success: test.0,
            test_actions: test.1,
        }
    }
}
