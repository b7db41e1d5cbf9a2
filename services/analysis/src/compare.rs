//! `tutelage compare`: Table I for an experiment, from the database's views.
//!
//! The numbers come from `measure_values` (one row per session and measure); means, standard
//! deviations and counts equal `condition_measures`'s, and `docs/sql.md` shows how to get t and
//! its degrees of freedom with plain SQL. Every measure of Table I is better when lower, so the
//! one-tailed tests ask whether a condition is *below* the baseline.
//!
//! Where the same teacher taught both conditions (the same teacher index and session seed), the
//! pairs are also tested (paired t, Wilcoxon signed-rank). Actions to the goal is censored: a
//! session that never reached the goal has no value, so beside the mean over those that did,
//! the comparison reports how many reached it, the Kaplan–Meier median (a session that did not
//! is counted as still on its way at its last training action) and the log-rank test.

use crate::stats::{
    cohen_d, kaplan_meier, log_rank, mann_whitney, mean, mean_interval, paired_t, sd, sign_test,
    welch, wilcoxon, Tail, TimeToEvent,
};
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
    /// `None` from fewer than two sessions.
    pub baseline_sd: Option<f64>,
    pub n: usize,
    pub mean: f64,
    pub sd: Option<f64>,
    /// `None` when the baseline's mean is 0.
    pub change_percent: Option<f64>,
    pub t: Option<f64>,
    pub df: Option<f64>,
    pub p_one_tailed: Option<f64>,
    pub cohen_d: Option<f64>,
    pub mann_whitney_p: Option<f64>,
    /// Sessions of this condition whose teacher (index and seed) also taught a compared
    /// session of the baseline, and the paired tests over them (one-tailed).
    pub pairs: usize,
    pub paired_t: Option<f64>,
    pub paired_p: Option<f64>,
    pub wilcoxon_p: Option<f64>,
    /// `# actions to G` only: the sign test over every pair (one-tailed: did this condition's
    /// session reach the goal sooner than its pair's?), a session that never did counting as
    /// later than any that did.
    pub sign_test_p: Option<f64>,
    /// Why a test is missing or what the row's numbers count, in words.
    pub note: Option<String>,
}

/// Reaching the goal in one condition, censored sessions counted.
#[derive(Debug, Clone, Serialize)]
pub struct GoalLine {
    pub condition: String,
    pub sessions: usize,
    pub reached: usize,
    /// Kaplan–Meier median actions to the first goal, with its 95% interval; `None` where the
    /// estimate never falls to one half.
    pub median: Option<f64>,
    pub median_low: Option<f64>,
    pub median_high: Option<f64>,
    /// The log-rank test against the baseline (none for the baseline itself); p one-tailed:
    /// does this condition reach the goal sooner?
    pub log_rank_chi2: Option<f64>,
    pub log_rank_p: Option<f64>,
}

/// One measure of one condition across an experiment's replicates (each replicate gives every
/// teacher's session a seed of its own): is the result one seed's luck?
#[derive(Debug, Clone, Serialize)]
pub struct ReplicateLine {
    pub measure: String,
    pub label: String,
    pub condition: String,
    /// Replicates with at least two sessions in both conditions.
    pub replicates: usize,
    /// Of those, how many give a one-tailed Welch p below .05 (the condition lower).
    pub significant: usize,
    /// The condition's mean minus the baseline's, averaged over the replicates, with its 95%
    /// interval over them (Student's t, replicates − 1 degrees of freedom).
    pub difference: f64,
    pub difference_low: f64,
    pub difference_high: f64,
    /// That difference against the baseline's mean over every replicate.
    pub change_percent: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub experiment: String,
    pub baseline: String,
    pub lines: Vec<Line>,
    /// Reaching the goal, per condition (the baseline first).
    pub goal: Vec<GoalLine>,
    /// Across replicates, when the experiment has two or more (empty otherwise).
    pub replicates: Vec<ReplicateLine>,
    /// The experiment's runs that are not compared, by state (`aborted`, `abandoned`, `gap`,
    /// `running`): only complete sessions are.
    pub left_out: Vec<(String, i64)>,
    /// The experiment's runs that received refused messages, and how many messages in all
    /// (the view `run_refusals`): what was refused is not in their record.
    pub refused: (i64, i64),
}

/// A run that is compared: not a study participant's, or one whose participant finished the
/// study's flow (the questionnaire, then the end page and its code). A person who stopped after
/// the test episode taught a complete session but did not take part as the study says.
/// `compare`, `plot` and `export` (its `compared` column) count the same sessions.
macro_rules! followed_the_flow {
    () => {
        "run_id NOT IN (SELECT run_id FROM participants WHERE ended IS NOT 'completed')"
    };
}
pub(crate) use followed_the_flow;
pub const FOLLOWED_THE_FLOW: &str = followed_the_flow!();

/// The baseline when none is asked for: the experiment file's `baseline`, as the database kept
/// it; for a database from before it was kept, the condition named "baseline", else the one
/// running the symmetric strategy, else the first by name.
async fn default_baseline(
    db: &mut SqliteConnection,
    experiment: &str,
    conditions: &[String],
) -> Result<String, CompareError> {
    let has = |c: &str| conditions.iter().any(|k| k == c);
    let declared: Option<String> =
        sqlx::query_scalar("SELECT baseline FROM experiments WHERE name = ? AND baseline != ''")
            .bind(experiment)
            .fetch_optional(&mut *db)
            .await?;
    if let Some(b) = declared.filter(|b| has(b)) {
        return Ok(b);
    }
    if has("baseline") {
        return Ok("baseline".into());
    }
    let sym: Option<String> = sqlx::query_scalar(
        "SELECT s.condition FROM sessions s JOIN runs r USING (run_id) \
         WHERE s.experiment = ? AND r.strategy = 'symmetric' ORDER BY 1 LIMIT 1",
    )
    .bind(experiment)
    .fetch_optional(&mut *db)
    .await?;
    Ok(sym.unwrap_or_else(|| conditions[0].clone()))
}

/// Reads the sessions of `experiment` (the only one in the database when `None`) and compares
/// every condition with `baseline` (default: [`default_baseline`]).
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
    let rows = sqlx::query(&format!("SELECT m.condition, m.measure, CAST(m.value AS REAL), r.teacher_index, r.seed, m.run_id FROM measure_values m JOIN runs r USING (run_id) WHERE m.experiment = ? AND m.{FOLLOWED_THE_FLOW} ORDER BY m.run_id"))
        .bind(&experiment)
        .fetch_all(&mut *db)
        .await?;
    let mut left_out: Vec<(String, i64)> = sqlx::query_as(
        "SELECT status, COUNT(*) FROM runs WHERE experiment = ? AND status != 'complete' GROUP BY status ORDER BY status",
    )
    .bind(&experiment)
    .fetch_all(&mut *db)
    .await?;
    let unfinished: i64 = sqlx::query_scalar(&format!(
        "SELECT COUNT(*) FROM runs WHERE experiment = ? AND status = 'complete' AND NOT {FOLLOWED_THE_FLOW}"
    ))
    .bind(&experiment)
    .fetch_one(&mut *db)
    .await?;
    if unfinished > 0 {
        left_out.push((
            "complete whose participant did not finish the study (no questionnaire and code recorded)"
                .into(),
            unfinished,
        ));
    }
    let refused: (i64, i64) = sqlx::query_as(
        "SELECT COUNT(*), COALESCE(SUM(f.refused), 0) FROM run_refusals f JOIN runs r USING (run_id) WHERE r.experiment = ?",
    )
    .bind(&experiment)
    .fetch_one(&mut *db)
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
    // condition → measure → (teacher index, seed) → value.
    let mut values: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
    let mut keyed: BTreeMap<(String, String), BTreeMap<(i64, i64), f64>> = BTreeMap::new();
    // (condition, measure) → replicate → values.
    let mut by_replicate: BTreeMap<(String, String), BTreeMap<u32, Vec<f64>>> = BTreeMap::new();
    for r in rows {
        let v: f64 = r.get::<f64, _>(2);
        let (c, m): (String, String) = (r.get(0), r.get(1));
        if let Some(k) = replicate_of(&r.get::<String, _>(5)) {
            by_replicate
                .entry((c.clone(), m.clone()))
                .or_default()
                .entry(k)
                .or_default()
                .push(v);
        }
        keyed
            .entry((c.clone(), m.clone()))
            .or_default()
            .insert((r.get(3), r.get(4)), v);
        values.entry(c).or_default().entry(m).or_default().push(v);
    }
    let mut times: BTreeMap<String, Vec<TimeToEvent>> = BTreeMap::new();
    // Actions to the goal of every session, one that never reached it as infinitely late: the
    // rank and sign tests of that measure count every session.
    let mut censored: BTreeMap<String, BTreeMap<(i64, i64), f64>> = BTreeMap::new();
    for (c, to_goal, actions, teacher, seed) in
        sqlx::query_as::<_, (String, Option<i64>, i64, i64, i64)>(&format!(
            "SELECT s.condition, s.actions_to_goal, s.actions, r.teacher_index, r.seed FROM sessions s JOIN runs r USING (run_id) WHERE s.experiment = ? AND s.{FOLLOWED_THE_FLOW} ORDER BY s.run_id"
        ))
        .bind(&experiment)
        .fetch_all(&mut *db)
        .await?
    {
        times.entry(c.clone()).or_default().push(TimeToEvent {
            time: to_goal.unwrap_or(actions) as f64,
            event: to_goal.is_some(),
        });
        censored
            .entry(c)
            .or_default()
            .insert((teacher, seed), to_goal.map_or(f64::INFINITY, |t| t as f64));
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
        None => default_baseline(db, &experiment, &conditions).await?,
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
            let none = BTreeMap::new();
            let kb = keyed
                .get(&(baseline.clone(), (*measure).to_owned()))
                .unwrap_or(&none);
            let kx = keyed
                .get(&(c.clone(), (*measure).to_owned()))
                .unwrap_or(&none);
            let (px, pb): (Vec<f64>, Vec<f64>) = kx
                .iter()
                .filter_map(|(k, v)| kb.get(k).map(|u| (*v, *u)))
                .unzip();
            let mut line = Line {
                measure: (*measure).into(),
                label: (*label).into(),
                condition: c.clone(),
                baseline_n: b.len(),
                baseline_mean: mean(b),
                baseline_sd: (b.len() >= 2).then(|| sd(b)),
                n: x.len(),
                mean: mean(x),
                sd: (x.len() >= 2).then(|| sd(x)),
                change_percent: (mean(b) != 0.0).then(|| (mean(x) - mean(b)) / mean(b) * 100.0),
                t: None,
                df: None,
                p_one_tailed: None,
                cohen_d: None,
                mann_whitney_p: None,
                pairs: px.len(),
                paired_t: None,
                paired_p: None,
                wilcoxon_p: None,
                sign_test_p: None,
                note: None,
            };
            let (cs, bs) = (
                censored.get(c).unwrap_or(&none),
                censored.get(&baseline).unwrap_or(&none),
            );
            if *measure == "actions_to_goal" {
                // A mean over the sessions that reached the goal compares the lucky ones: the
                // tests rank every session, those that never reached it last.
                let (all_x, all_b): (Vec<f64>, Vec<f64>) = (
                    cs.values().copied().collect(),
                    bs.values().copied().collect(),
                );
                let (qx, qb): (Vec<f64>, Vec<f64>) = cs
                    .iter()
                    .filter_map(|(k, v)| bs.get(k).map(|u| (*v, *u)))
                    .unzip();
                line.pairs = qx.len();
                if all_x.len() >= 2 && all_b.len() >= 2 {
                    line.mann_whitney_p = mann_whitney(&all_x, &all_b, Tail::Less).map(|m| m.p);
                }
                if qx.len() >= 2 {
                    line.sign_test_p = sign_test(&qx, &qb, Tail::Less).map(|s| s.p);
                }
                line.note = Some(
                    "mean over the sessions that reached it; the tests count every session".into(),
                );
            } else if x.len() < 2 || b.len() < 2 {
                line.note = Some(format!(
                    "{} session{} in {}: a spread and a test need two or more",
                    x.len().min(b.len()),
                    if x.len().min(b.len()) == 1 { "" } else { "s" },
                    if b.len() < 2 { &baseline } else { c }
                ));
            } else {
                let w = welch(x, b, Tail::Less);
                line.t = w.map(|w| w.t);
                line.df = w.map(|w| w.df);
                line.p_one_tailed = w.map(|w| w.p);
                line.cohen_d = cohen_d(x, b);
                line.mann_whitney_p = mann_whitney(x, b, Tail::Less).map(|m| m.p);
                let pt = paired_t(&px, &pb, Tail::Less);
                line.paired_t = pt.map(|t| t.t);
                line.paired_p = pt.map(|t| t.p);
                line.wilcoxon_p = wilcoxon(&px, &pb, Tail::Less).map(|w| w.p);
            }
            lines.push(line);
        }
    }
    let no_times = Vec::new();
    let tb = times.get(&baseline).unwrap_or(&no_times);
    let mut order = vec![baseline.clone()];
    order.extend(conditions.iter().filter(|c| **c != baseline).cloned());
    let goal = order
        .iter()
        .filter_map(|c| {
            let t = times.get(c)?;
            let km = kaplan_meier(t)?;
            let lr = (c != &baseline && t.len() >= 2 && tb.len() >= 2)
                .then(|| log_rank(t, tb, Tail::Less))
                .flatten();
            Some(GoalLine {
                condition: c.clone(),
                sessions: km.n,
                reached: km.events,
                median: km.median,
                median_low: km.median_low,
                median_high: km.median_high,
                log_rank_chi2: lr.map(|l| l.chi2),
                log_rank_p: lr.map(|l| l.p),
            })
        })
        .collect();
    let mut replicates = Vec::new();
    for c in conditions.iter().filter(|c| **c != baseline) {
        for (measure, label) in MEASURES {
            // A mean over the sessions that reached the goal is no estimate to pool.
            if *measure == "actions_to_goal" {
                continue;
            }
            let (Some(xs), Some(bs)) = (
                by_replicate.get(&(c.clone(), (*measure).to_owned())),
                by_replicate.get(&(baseline.clone(), (*measure).to_owned())),
            ) else {
                continue;
            };
            let (mut diffs, mut significant, mut all_b) = (Vec::new(), 0, Vec::new());
            for (k, x) in xs {
                let Some(b) = bs.get(k).filter(|b| b.len() >= 2 && x.len() >= 2) else {
                    continue;
                };
                diffs.push(mean(x) - mean(b));
                significant += usize::from(welch(x, b, Tail::Less).is_some_and(|w| w.p < 0.05));
                all_b.extend_from_slice(b);
            }
            let Some((d, lo, hi)) = mean_interval(&diffs) else {
                continue;
            };
            let base = mean(&all_b);
            replicates.push(ReplicateLine {
                measure: (*measure).into(),
                label: (*label).into(),
                condition: c.clone(),
                replicates: diffs.len(),
                significant,
                difference: d,
                difference_low: lo,
                difference_high: hi,
                change_percent: (base != 0.0).then(|| d / base * 100.0),
            });
        }
    }
    Ok(Comparison {
        experiment,
        baseline,
        lines,
        goal,
        replicates,
        left_out,
        refused,
    })
}

/// The replicate of a simulated run, from its id (`….t{teacher}.r{replicate}`); `None` for a
/// participant's run.
fn replicate_of(run_id: &str) -> Option<u32> {
    let (rest, last) = run_id.rsplit_once('.')?;
    rest.rsplit_once('.')?.1.strip_prefix('t')?;
    last.strip_prefix('r')?.parse().ok()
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
            out += "experiment,baseline,condition,measure,baseline_n,baseline_mean,baseline_sd,n,mean,sd,change_percent,t,df,p_one_tailed,cohen_d,mann_whitney_p,pairs,paired_t,paired_p,wilcoxon_p,sign_test_p,note\n";
            for l in &c.lines {
                let f = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
                let _ = writeln!(
                    out,
                    "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                    c.experiment,
                    c.baseline,
                    l.condition,
                    l.measure,
                    l.baseline_n,
                    l.baseline_mean,
                    f(l.baseline_sd),
                    l.n,
                    l.mean,
                    f(l.sd),
                    f(l.change_percent),
                    f(l.t),
                    f(l.df),
                    f(l.p_one_tailed),
                    f(l.cohen_d),
                    f(l.mann_whitney_p),
                    l.pairs,
                    f(l.paired_t),
                    f(l.paired_p),
                    f(l.wilcoxon_p),
                    f(l.sign_test_p),
                    l.note
                        .as_deref()
                        .map_or(String::new(), |n| format!("\"{n}\""))
                );
            }
        }
        Format::Markdown | Format::Table => {
            let md = format == Format::Markdown;
            if !c.goal.is_empty() {
                let _ = writeln!(
                    out,
                    "Reaching the goal (experiment {}; sessions that never did are counted, not dropped):\n",
                    c.experiment
                );
                if md {
                    let _ = writeln!(out, "| Condition | reached | KM median actions to G [95% CI] | log-rank χ², p |");
                    let _ = writeln!(out, "| --- | --- | --- | --- |");
                }
                for g in &c.goal {
                    let end = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.0}"));
                    let median = match g.median {
                        Some(m) => {
                            format!("{m:.0} [{}, {}]", end(g.median_low), end(g.median_high))
                        }
                        None => "not reached by half".into(),
                    };
                    let lr = match (g.log_rank_chi2, g.log_rank_p) {
                        (Some(x), Some(q)) => format!("{x:.2}, {}", p(Some(q))),
                        _ => "-".into(),
                    };
                    let reached = format!("{}/{}", g.reached, g.sessions);
                    if md {
                        let _ = writeln!(out, "| {} | {reached} | {median} | {lr} |", g.condition);
                    } else {
                        let _ = writeln!(
                            out,
                            "{:<16} reached {reached:>9}   KM median {median:<22} log-rank {lr}",
                            g.condition
                        );
                    }
                }
            }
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
                        let _ = writeln!(out, "| Measure | Mean {} (sd) | Mean {} (sd) | chg | t(df) | p | d | MWU p | pairs | paired p | Wilcoxon p |", c.baseline, l.condition);
                        let _ = writeln!(
                            out,
                            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
                        );
                    } else {
                        let _ = writeln!(
                            out,
                            "{:<16} {:>20} {:>20} {:>7} {:>16} {:>8} {:>6} {:>8} {:>5} {:>8} {:>8}",
                            "measure",
                            format!("{} (sd)", c.baseline),
                            format!("{} (sd)", l.condition),
                            "chg",
                            "t(df)",
                            "p",
                            "d",
                            "MWU p",
                            "pairs",
                            "paired p",
                            "W p"
                        );
                    }
                }
                let spread = |v: Option<f64>| v.map_or("no sd".into(), |v| format!("{v:.1}"));
                let b = format!(
                    "{:.2} ({}) n={}",
                    l.baseline_mean,
                    spread(l.baseline_sd),
                    l.baseline_n
                );
                let x = format!("{:.2} ({}) n={}", l.mean, spread(l.sd), l.n);
                let chg = l.change_percent.map_or("-".into(), |c| format!("{c:+.0}%"));
                // The sign test stands in the paired column of the censored measure.
                let paired = match l.sign_test_p {
                    Some(q) => format!("{} sign", p(Some(q))),
                    None => p(l.paired_p),
                };
                let t = match (l.t, l.df) {
                    (Some(t), Some(df)) => format!("{t:.2}({df:.0})"),
                    _ => "-".into(),
                };
                if md {
                    let _ = writeln!(
                        out,
                        "| {} | {b} | {x} | {chg} | {t} | {} | {} | {} | {} | {paired} | {} |",
                        l.note
                            .as_ref()
                            .map_or(l.label.clone(), |n| format!("{} ({n})", l.label)),
                        p(l.p_one_tailed),
                        opt(l.cohen_d, 2),
                        p(l.mann_whitney_p),
                        l.pairs,
                        p(l.wilcoxon_p)
                    );
                } else {
                    let _ = writeln!(
                        out,
                        "{:<16} {b:>20} {x:>20} {chg:>7} {t:>16} {:>8} {:>6} {:>8} {:>5} {paired:>8} {:>8}",
                        l.label,
                        p(l.p_one_tailed),
                        opt(l.cohen_d, 2),
                        p(l.mann_whitney_p),
                        l.pairs,
                        p(l.wilcoxon_p)
                    );
                    if let Some(n) = &l.note {
                        let _ = writeln!(out, "{:<16} ({n})", "");
                    }
                }
            }
            if !c.replicates.is_empty() {
                let _ = writeln!(
                    out,
                    "\nAcross replicates (each gives every teacher's session a seed of its own): replicates with p < .05,\nand the difference of means averaged over them with its 95% interval:\n"
                );
                if md {
                    let _ = writeln!(
                        out,
                        "| Condition | Measure | p < .05 in | difference [95% CI] | chg |"
                    );
                    let _ = writeln!(out, "| --- | --- | --- | --- | --- |");
                }
                for r in &c.replicates {
                    let within = format!("{} of {}", r.significant, r.replicates);
                    let diff = format!(
                        "{:+.2} [{:+.2}, {:+.2}]",
                        r.difference, r.difference_low, r.difference_high
                    );
                    let chg = r.change_percent.map_or("-".into(), |c| format!("{c:+.0}%"));
                    if md {
                        let _ = writeln!(
                            out,
                            "| {} | {} | {within} | {diff} | {chg} |",
                            r.condition, r.label
                        );
                    } else {
                        let _ = writeln!(
                            out,
                            "{:<16} {:<16} p < .05 in {within:>8}   {diff:<26} {chg}",
                            r.condition, r.label
                        );
                    }
                }
            }
            if !c.left_out.is_empty() {
                let _ = writeln!(
                    out,
                    "\nLeft out (only complete sessions are compared): {}.",
                    left_out_words(&c.left_out)
                );
            }
            if c.refused.0 > 0 {
                let _ = writeln!(
                    out,
                    "\n{} of the experiment's runs received refused messages ({} in all; none of them is in the record): SELECT * FROM run_refusals.",
                    c.refused.0, c.refused.1
                );
            }
            if !md {
                out += "\nchg: the condition's mean against the baseline's; t: Welch's t of condition minus baseline; p: one-tailed;\nd: Cohen's d (pooled sd); MWU p: one-tailed Mann-Whitney U (normal approximation); pairs: sessions whose teacher\ntaught both conditions, paired p: paired t, W p: Wilcoxon signed-rank (both one-tailed). # actions to G: its mean\ncounts only the sessions that reached the goal; its tests count every session: the median (Kaplan-Meier, the \"-\"\nend of an interval: not reached) and the log-rank test (one-tailed: sooner?) above, MWU with the sessions that\nnever reached it ranked last, and a sign test on which of a pair reached it sooner.\n";
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_simulated_run_id_names_its_replicate_and_a_participants_none() {
        assert_eq!(super::replicate_of("table1.undo.t012.r3"), Some(3));
        assert_eq!(super::replicate_of("study.undo.p004.s1"), None);
        assert_eq!(super::replicate_of("r1"), None);
    }
}
