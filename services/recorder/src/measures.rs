//! The paper's per-session measures (Table I), computed from a run's record.
//!
//! The SQL views in `migrations/` compute the same from the database; a test checks that the
//! two agree.

use crate::assemble::RunRecord;
use std::collections::HashSet;
use tutelage_schemas::{Measures, Outcome, Phase};

/// The measures of a finished session.
pub fn measures(record: &RunRecord) -> Option<Measures> {
    let (test_success, test_actions) = record.finished?;
    let steps = record.steps();
    let training: Vec<_> = steps
        .iter()
        .filter(|s| s.phase == Phase::Training && s.action.is_some())
        .collect();
    let states: HashSet<_> = training.iter().map(|s| s.state).collect();
    let first_goal = training
        .iter()
        .position(|s| s.outcome == Some(Outcome::Goal));
    let disaster = |s: &&&crate::StepRow| s.outcome == Some(Outcome::Disaster);
    let quarter = (training.len() as u64).div_ceil(4);
    let rewards: Vec<f64> = record
        .feedback
        .iter()
        .filter(|f| {
            record
                .credited_step(f.source, f.seq)
                .is_some_and(|k| k < quarter)
        })
        .filter_map(|f| f.reward)
        .collect();
    Some(Measures {
        unique_states: states.len() as u32,
        failures: training.iter().filter(disaster).count() as u32,
        failures_before_goal: training[..first_goal.unwrap_or(training.len())]
            .iter()
            .filter(disaster)
            .count() as u32,
        actions_to_goal: first_goal.map(|i| i as u32 + 1),
        actions: training.len() as u32,
        goals: training
            .iter()
            .filter(|s| s.outcome == Some(Outcome::Goal))
            .count() as u32,
        test_success,
        test_actions,
        first_quarter_positive: (!rewards.is_empty())
            .then(|| rewards.iter().filter(|r| **r > 0.0).count() as f64 / rewards.len() as f64),
    })
}
