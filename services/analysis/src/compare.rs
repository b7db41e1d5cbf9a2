//! `tutelage compare`: Table I for an experiment, from the database's views.
//!
//! The numbers come from `measure_values` (one row per session and measure); means, standard
//! deviations and counts equal `condition_measures`'s, and `docs/sql.md` shows how to get t and
//! its degrees of freedom with plain SQL. Every measure of Table I is better when lower, so the
//! one-tailed tests ask whether a condition is *below* the baseline.

use crate::stats::{cohen_d, mann_whitney, mean, sd, welch, Tail};
use serde::Serialize;
use sqlx::{Row as _, SqliteConnection};
use std::collections::BTreeMap;
use std::fmt::Write;

/// The measures, in Table I's order, with their labels.
pub const MEASURES: &[(&str, &str)] = &[
    ("unique_states", "# states"),
    ("failures", "# F"),
    ("failures_before_goal", "# F before G"),
    ("actions_to_goal", "# actions to G"),
    ("actions", "# actions"),
    ("test_actions", "test: # actions"),
    ("demonstrations", "# demonstrations"),
    ("turns", "# feedback turns"),
];

#[derive(Debug, thiserror::Error)]
pub enum CompareError {
    #[error("database: {0}")]
    Sql(#[from] sqlx::Error),
    #[error("the database holds no complete session{0}")]
    Empty(String),
    #[error("the database holds several experiments ({0}): name one with --experiment")]
    Ambiguous(String),
    #[error("experiment {0} has no condition {1:?} (it has {2})")]
    NoCondition(String, String, String),
}

#[derive(Debug, Clone, Serialize)]
pub struct Line {
    pub measure: String,
    pub label: String,
    pub condition: String,
    pub baseline_n: usize,
    pub baseline_mean: f64,
    pub baseline_sd: f64,
    pub n: usize,
    pub mean: f64,
    pub sd: f64,
    pub change_percent: f64,
    pub t: Option<f64>,
    pub df: Option<f64>,
    pub p_one_tailed: Option<f64>,
    pub cohen_d: Option<f64>,
    pub mann_whitney_p: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub experiment: String,
    pub baseline: String,
    pub lines: Vec<Line>,
    /// The experiment's runs that are not compared, by state (`aborted`, `abandoned`, `gap`,
    /// `running`): only complete sessions are.
    pub left_out: Vec<(String, i64)>,
}

/// Reads the sessions of `experiment` (the only one in the database when `None`) and compares
/// every condition with `baseline` (default: the condition named "baseline", else the one
/// running the symmetric strategy, else the first by name).
pub async fn compare(
    db: &mut SqliteConnection,
    experiment: Option<&str>,
    baseline: Option<&str>,
) -> Result<Comparison, CompareError> {
    let experiment = match experiment {
        Some(e) => e.to_owned(),
        None => {
            let all: Vec<String> =
                sqlx::query_scalar("SELECT DISTINCT experiment FROM sessions ORDER BY 1")
                    .fetch_all(&mut *db)
                    .await?;
            match all.len() {
                0 => return Err(CompareError::Empty(String::new())),
                1 => all[0].clone(),
                _ => return Err(CompareError::Ambiguous(all.join(", "))),
            }
        }
    };
    let rows = sqlx::query("SELECT condition, measure, CAST(value AS REAL) FROM measure_values WHERE experiment = ? ORDER BY run_id")
        .bind(&experiment)
        .fetch_all(&mut *db)
        .await?;
    let left_out: Vec<(String, i64)> = sqlx::query_as(
        "SELECT status, COUNT(*) FROM runs WHERE experiment = ? AND status != 'complete' GROUP BY status ORDER BY status",
    )
    .bind(&experiment)
    .fetch_all(&mut *db)
    .await?;
    if rows.is_empty() {
        let left = if left_out.is_empty() {
            String::new()
        } else {
            format!(" (left out: {})", left_out_words(&left_out))
        };
        return Err(CompareError::Empty(format!(
            " of experiment {experiment}{left}"
        )));
    }
    let mut values: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
    for r in rows {
        let v: f64 = r.get::<f64, _>(2);
        values
            .entry(r.get(0))
            .or_default()
            .entry(r.get(1))
            .or_default()
            .push(v);
    }
    let conditions: Vec<String> = values.keys().cloned().collect();
    let baseline = match baseline {
        Some(b) if values.contains_key(b) => b.to_owned(),
        Some(b) => {
            return Err(CompareError::NoCondition(
                experiment,
                b.into(),
                conditions.join(", "),
            ))
        }
        None if values.contains_key("baseline") => "baseline".into(),
        None => {
            let sym: Option<String> = sqlx::query_scalar(
                "SELECT s.condition FROM sessions s JOIN runs r USING (run_id) WHERE s.experiment = ? AND r.strategy = 'symmetric' ORDER BY 1 LIMIT 1",
            )
            .bind(&experiment)
            .fetch_optional(&mut *db)
            .await?;
            sym.unwrap_or_else(|| conditions[0].clone())
        }
    };
    let empty = Vec::new();
    let mut lines = Vec::new();
    for c in conditions.iter().filter(|c| **c != baseline) {
        for (measure, label) in MEASURES {
            let b = values[&baseline].get(*measure).unwrap_or(&empty);
            let x = values[c].get(*measure).unwrap_or(&empty);
            if b.is_empty() || x.is_empty() {
                continue;
            }
            let w = welch(x, b, Tail::Less);
            lines.push(Line {
                measure: (*measure).into(),
                label: (*label).into(),
                condition: c.clone(),
                baseline_n: b.len(),
                baseline_mean: mean(b),
                baseline_sd: sd(b),
                n: x.len(),
                mean: mean(x),
                sd: sd(x),
                change_percent: (mean(x) - mean(b)) / mean(b) * 100.0,
                t: w.map(|w| w.t),
                df: w.map(|w| w.df),
                p_one_tailed: w.map(|w| w.p),
                cohen_d: cohen_d(x, b),
                mann_whitney_p: mann_whitney(x, b, Tail::Less).map(|m| m.p),
            });
        }
    }
    Ok(Comparison {
        experiment,
        baseline,
        lines,
        left_out,
    })
}

/// "2 abandoned, 1 aborted".
fn left_out_words(left_out: &[(String, i64)]) -> String {
    let what: Vec<String> = left_out.iter().map(|(k, n)| format!("{n} {k}")).collect();
    what.join(", ")
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

fn p(v: Option<f64>) -> String {
    match v {
        None => "-".into(),
        Some(v) if v < 0.001 => format!("{v:.1e}"),
        Some(v) => format!("{v:.3}"),
    }
}

/// How a comparison is printed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Table,
    Markdown,
    Csv,
    Json,
}

pub fn render(c: &Comparison, format: Format) -> String {
    let mut out = String::new();
    match format {
        Format::Json => out = serde_json::to_string_pretty(c).expect("serialisable") + "\n",
        Format::Csv => {
            out += "experiment,baseline,condition,measure,baseline_n,baseline_mean,baseline_sd,n,mean,sd,change_percent,t,df,p_one_tailed,cohen_d,mann_whitney_p\n";
            for l in &c.lines {
                let f = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
                let _ = writeln!(
                    out,
                    "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                    c.experiment,
                    c.baseline,
                    l.condition,
                    l.measure,
                    l.baseline_n,
                    l.baseline_mean,
                    l.baseline_sd,
                    l.n,
                    l.mean,
                    l.sd,
                    l.change_percent,
                    f(l.t),
                    f(l.df),
                    f(l.p_one_tailed),
                    f(l.cohen_d),
                    f(l.mann_whitney_p)
                );
            }
        }
        Format::Markdown | Format::Table => {
            let md = format == Format::Markdown;
            let mut current = "";
            for l in &c.lines {
                if l.condition != current {
                    current = &l.condition;
                    let _ = writeln!(
                        out,
                        "\n{} against {} (experiment {}; one-tailed: is {} lower?)\n",
                        l.condition, c.baseline, c.experiment, l.condition
                    );
                    if md {
                        let _ = writeln!(out, "| Measure | Mean {} (sd) | Mean {} (sd) | chg | t(df) | p | d | MWU p |", c.baseline, l.condition);
                        let _ = writeln!(out, "| --- | --- | --- | --- | --- | --- | --- | --- |");
                    } else {
                        let _ = writeln!(
                            out,
                            "{:<16} {:>20} {:>20} {:>7} {:>16} {:>8} {:>6} {:>8}",
                            "measure",
                            format!("{} (sd)", c.baseline),
                            format!("{} (sd)", l.condition),
                            "chg",
                            "t(df)",
                            "p",
                            "d",
                            "MWU p"
                        );
                    }
                }
                let b = format!(
                    "{:.2} ({:.1}) n={}",
                    l.baseline_mean, l.baseline_sd, l.baseline_n
                );
                let x = format!("{:.2} ({:.1}) n={}", l.mean, l.sd, l.n);
                let chg = format!("{:+.0}%", l.change_percent);
                let t = match (l.t, l.df) {
                    (Some(t), Some(df)) => format!("{t:.2}({df:.0})"),
                    _ => "-".into(),
                };
                if md {
                    let _ = writeln!(
                        out,
                        "| {} | {b} | {x} | {chg} | {t} | {} | {} | {} |",
                        l.label,
                        p(l.p_one_tailed),
                        opt(l.cohen_d, 2),
                        p(l.mann_whitney_p)
                    );
                } else {
                    let _ = writeln!(
                        out,
                        "{:<16} {b:>20} {x:>20} {chg:>7} {t:>16} {:>8} {:>6} {:>8}",
                        l.label,
                        p(l.p_one_tailed),
                        opt(l.cohen_d, 2),
                        p(l.mann_whitney_p)
                    );
                }
            }
            if !c.left_out.is_empty() {
                let _ = writeln!(
                    out,
                    "\nLeft out (only complete sessions are compared): {}.",
                    left_out_words(&c.left_out)
                );
            }
            if !md {
                out += "\nchg: the condition's mean against the baseline's; t: Welch's t of condition minus baseline; p: one-tailed;\nd: Cohen's d (pooled sd); MWU p: one-tailed Mann-Whitney U (normal approximation). # actions to G counts only\nthe sessions that reached the goal.\n";
            }
        }
    }
    out
}
