//! Per-condition summaries of finished sessions, as the terminal shows them.

use crate::runner::RunResult;
use std::fmt::Write;

/// Mean and sample standard deviation.
pub fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 { xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (m, var.sqrt())
}

/// The share of positive rewards among the teacher's rewards in the first quarter of training.
pub fn first_quarter_positive_share(r: &RunResult) -> Option<f64> {
    let quarter = (u64::from(r.measures.actions) + 3) / 4;
    let rewards: Vec<f64> = r
        .record
        .feedback
        .iter()
        .filter(|f| r.record.credited_step(f.source, f.seq).is_some_and(|k| k < quarter))
        .filter_map(|f| f.reward)
        .collect();
    (!rewards.is_empty()).then(|| rewards.iter().filter(|r| **r > 0.0).count() as f64 / rewards.len() as f64)
}

/// One line per condition: the means (± sd) of the five measures of Table I and the test score.
pub fn summary(results: &[RunResult], conditions: &[String]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<12} {:>4} {:>13} {:>12} {:>13} {:>16} {:>15} {:>9} {:>11} {:>9}",
        "condition", "n", "# states", "# F", "# F before G", "# actions to G", "# actions", "test ok", "test acts", "+ in Q1"
    );
    for c in conditions {
        let rs: Vec<&RunResult> = results.iter().filter(|r| &r.spec.condition == c).collect();
        let col = |f: &dyn Fn(&RunResult) -> f64| {
            let (m, sd) = mean_sd(&rs.iter().map(|r| f(r)).collect::<Vec<_>>());
            format!("{m:.2} ±{sd:.1}")
        };
        let reached: Vec<f64> = rs.iter().filter_map(|r| r.measures.actions_to_goal.map(f64::from)).collect();
        let (g, gsd) = mean_sd(&reached);
        let ok = rs.iter().filter(|r| r.measures.test_success).count();
        let pos: Vec<f64> = rs.iter().filter_map(|r| first_quarter_positive_share(r)).collect();
        let _ = writeln!(
            out,
            "{:<12} {:>4} {:>13} {:>12} {:>13} {:>16} {:>15} {:>9} {:>11} {:>8.1}%",
            c,
            rs.len(),
            col(&|r| f64::from(r.measures.unique_states)),
            col(&|r| f64::from(r.measures.failures)),
            col(&|r| f64::from(r.measures.failures_before_goal)),
            format!("{g:.2} ±{gsd:.1} ({})", reached.len()),
            col(&|r| f64::from(r.measures.actions)),
            format!("{ok}/{}", rs.len()),
            col(&|r| f64::from(r.measures.test_actions)),
            100.0 * mean_sd(&pos).0,
        );
    }
    out += "# actions to G: mean over the sessions that reached the goal (their count in parentheses).\n";
    out += "test ok: test episodes that baked the cake; + in Q1: the teachers' share of positive rewards in the first quarter.\n";
    out
}
