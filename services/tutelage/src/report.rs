//! Per-condition summaries of finished sessions, as the terminal shows them.

use std::fmt::Write;
use tutelage_schemas::Measures;

/// Mean and sample standard deviation.
pub fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

/// One line per condition: the means (± sd) of the five measures of Table I and the test score.
/// `sessions` pairs each session's condition with its measures.
pub fn summary(sessions: &[(String, Measures)], conditions: &[String]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<12} {:>4} {:>13} {:>12} {:>13} {:>17} {:>15} {:>8} {:>12} {:>8}",
        "condition",
        "n",
        "# states",
        "# F",
        "# F before G",
        "# actions to G",
        "# actions",
        "test ok",
        "test acts",
        "+ in Q1"
    );
    for c in conditions {
        let ms: Vec<&Measures> = sessions
            .iter()
            .filter(|(k, _)| k == c)
            .map(|(_, m)| m)
            .collect();
        let col = |f: &dyn Fn(&Measures) -> f64| {
            let (m, sd) = mean_sd(&ms.iter().map(|r| f(r)).collect::<Vec<_>>());
            format!("{m:.2} ±{sd:.1}")
        };
        let reached: Vec<f64> = ms
            .iter()
            .filter_map(|m| m.actions_to_goal.map(f64::from))
            .collect();
        let (g, gsd) = mean_sd(&reached);
        let ok = ms.iter().filter(|m| m.test_success).count();
        let pos: Vec<f64> = ms.iter().filter_map(|m| m.first_quarter_positive).collect();
        let _ = writeln!(
            out,
            "{:<12} {:>4} {:>13} {:>12} {:>13} {:>17} {:>15} {:>8} {:>12} {:>7.1}%",
            c,
            ms.len(),
            col(&|m| f64::from(m.unique_states)),
            col(&|m| f64::from(m.failures)),
            col(&|m| f64::from(m.failures_before_goal)),
            format!("{g:.2} ±{gsd:.1} ({})", reached.len()),
            col(&|m| f64::from(m.actions)),
            format!("{ok}/{}", ms.len()),
            col(&|m| f64::from(m.test_actions)),
            100.0 * mean_sd(&pos).0,
        );
    }
    out += "# actions to G: mean over the sessions that reached the goal (their count in parentheses).\n";
    out += "test ok: test episodes that baked the cake; + in Q1: the teachers' share of positive rewards in the first quarter.\n";
    out
}
