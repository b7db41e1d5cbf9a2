//! The writer: rows in batches, one `BEGIN IMMEDIATE` transaction of multi-row idempotent
//! `INSERT`s each, in a few fixed statement shapes; a row under a recorded key is compared by
//! what it says and refused if it differs; a later attempt's `Run` row replaces the earlier
//! attempt's rows in its transaction.

use crate::*;
use sqlx::{QueryBuilder, Sqlite, SqliteConnection};
use std::future::Future;
use tutelage_recorder::Row;
use tutelage_schemas::{FeedbackSource, Outcome, Pacing, RunState};

/// What a batch did beyond writing its rows: the rows it refused because a different row
/// was already recorded under the same key (the recorded one is kept; each refusal is also
/// written to `rejected`).
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Written {
    /// (table, run, how many rows, or a description) of every refusal.
    pub conflicts: Vec<Conflict>,
    /// Rows left out because their run had a refused row before: once a run's record holds a
    /// row of another session, nothing more of that delivery is mixed in.
    pub skipped: u64,
    /// Runs whose recorder said `complete` that were written as a gap ([`NOT_WHOLE`]): some of
    /// their rows were refused. Whoever announces their state announces that.
    pub not_whole: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Conflict {
    pub table: &'static str,
    pub run: String,
    pub rows: u64,
    pub what: String,
}

impl std::fmt::Display for Conflict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} row(s) of {} for run {} differ from the rows recorded under the same key ({}): \
             the recorded rows were kept",
            self.rows, self.table, self.run, self.what
        )
    }
}

/// A place rows can be written to, one batch at a time.
pub trait Store: Send {
    fn write(&mut self, rows: Vec<Row>)
        -> impl Future<Output = Result<Written, StoreError>> + Send;
}

/// The row counts of the multi-row `INSERT`s: a batch is cut into statements of these sizes,
/// largest first, so that a table has only these few statement texts and sqlx's statement cache
/// keeps them prepared (with any row count, each statement was parsed and compiled anew: 12% of
/// the recorder's CPU in `perf`). 1,024 rows of the widest table (17 columns) are 17,408
/// bound parameters, under SQLite's limit of 32,766; fewer, larger statements are fewer round
/// trips to sqlx's worker thread.
pub(crate) const SHAPES: [usize; 6] = [1024, 256, 64, 16, 4, 1];

/// `rows` cut into chunks whose lengths are in [`SHAPES`].
pub(crate) fn shaped<T>(mut rows: &[T]) -> impl Iterator<Item = &[T]> {
    std::iter::from_fn(move || {
        let n = SHAPES.into_iter().find(|&n| n <= rows.len())?;
        let (chunk, rest) = rows.split_at(n);
        rows = rest;
        Some(chunk)
    })
}

pub fn outcome(o: Outcome) -> &'static str {
    match o {
        Outcome::Continue => "continue",
        Outcome::Goal => "goal",
        Outcome::Disaster => "disaster",
        Outcome::Truncated => "truncated",
    }
}

pub fn source(s: FeedbackSource) -> &'static str {
    match s {
        FeedbackSource::Simulated => "simulated",
        FeedbackSource::Human => "human",
    }
}

pub(crate) fn json(p: &tutelage_schemas::Params) -> String {
    serde_json::to_string(&p.0).expect("a map of numbers serialises")
}

pub(crate) type Binder<'r, R> =
    &'r (dyn Fn(&mut sqlx::query_builder::Separated<'_, 'r, Sqlite, &'static str>, &'r R) + Sync);

/// One table's idempotent insert: `columns` in order, of which `key` is the primary key and
/// `content` what makes two rows the same row: what the row says, not when it was said. The
/// times a message was sent, decided or received (`decided_us`, `sent_us`, `received_us`) are
/// left out: an attempt played again from its seed (a run cut by an interruption and submitted
/// again) says the same at other times, and its rows are the same rows.
pub(crate) struct Table {
    name: &'static str,
    columns: &'static str,
    content: &'static [&'static str],
}

pub(crate) const STEPS: Table = Table {
    name: "steps",
    columns: "run_id, step, phase, episode, state, action, action_name, chosen_by, strategy, \
              next_state, outcome, env_reward, credited, decided_us, request, belief, confidence",
    content: &[
        "run_id",
        "step",
        "phase",
        "episode",
        "state",
        "action",
        "action_name",
        "chosen_by",
        "strategy",
        "next_state",
        "outcome",
        "env_reward",
        "credited",
        "request",
        "belief",
        "confidence",
    ],
};
pub(crate) const EPISODES: Table = Table {
    name: "episodes",
    columns: "run_id, episode, phase, outcome, first_step, last_step, actions",
    content: &[
        "run_id",
        "episode",
        "phase",
        "outcome",
        "first_step",
        "last_step",
        "actions",
    ],
};
pub(crate) const FEEDBACK: Table = Table {
    name: "feedback",
    columns:
        "run_id, source, seq, step, reward, guidance, end_training, sent_us, received_us, delay_us",
    content: &[
        "run_id",
        "source",
        "seq",
        "step",
        "reward",
        "guidance",
        "end_training",
        "delay_us",
    ],
};
pub(crate) const CREDITS: Table = Table {
    name: "credits",
    columns: "run_id, source, feedback_seq, step, reward, credited_at",
    content: &[
        "run_id",
        "source",
        "feedback_seq",
        "step",
        "reward",
        "credited_at",
    ],
};
pub(crate) const CHANGES: Table = Table {
    name: "strategy_changes",
    columns: "run_id, seq, step, from_strategy, to_strategy, to_params, received_us",
    content: &[
        "run_id",
        "seq",
        "step",
        "from_strategy",
        "to_strategy",
        "to_params",
    ],
};

/// What a segment's writes found, and the runs refused so far.
pub(crate) struct Segment<'a> {
    conflicts: &'a mut Vec<Conflict>,
    refused: &'a mut std::collections::HashSet<String>,
    /// Runs whose `complete` was written as a gap (some of their rows were refused).
    not_whole: &'a mut Vec<String>,
    skipped: u64,
}

/// The gap of a run whose recorder found it complete but some of whose rows the store refused.
pub const NOT_WHOLE: &str = "rows of this attempt differ from the rows recorded under the same \
     keys, and were refused (see the table rejected): the record is not whole";

/// One table's rows for [`insert_idempotent`], with how a row binds to its columns.
pub(crate) struct Bulk<'r> {
    table: &'static Table,
    rows: &'r [&'r Row],
    bind: Binder<'r, Row>,
}

/// Inserts the rows of `tables` (but those of a refused run); a row whose key is taken is left
/// out. If some were left out, those that differ from the recorded row are counted, per run,
/// into `conflicts`: the same row twice is a no-op, a different row under the same key is
/// refused and reported.
///
/// Pipelined: while SQLite executes one multi-row statement on sqlx's worker thread, this task
/// binds the next one (the rows' values turned into the statement's arguments). The two took
/// turns before: in `simulate --db` of 2,000 sessions, binding was 1.0 s beside the worker's
/// 4.3 s, and the worker waited for it.
pub(crate) async fn insert_idempotent<'r>(
    c: &mut SqliteConnection,
    tables: &[Bulk<'r>],
    out: &mut Segment<'_>,
) -> Result<(), sqlx::Error> {
    type Job<'j, 'r> = (&'j Bulk<'r>, &'r [&'r Row]);
    let jobs: Vec<Job<'_, 'r>> = tables
        .iter()
        .flat_map(|t| shaped(t.rows).map(move |chunk| (t, chunk)))
        .collect();
    // A job's statement, of the rows of its chunk whose run is not refused (none: no statement).
    let build = |(t, chunk): &Job<'_, 'r>, refused: &std::collections::HashSet<String>| {
        let rows: Vec<&'r Row> = chunk
            .iter()
            .copied()
            .filter(|r| !refused.contains(row_run(r).as_str()))
            .collect();
        let q = (!rows.is_empty()).then(|| {
            let mut q = QueryBuilder::<Sqlite>::new(format!(
                "INSERT INTO {} ({}) ",
                t.table.name, t.table.columns
            ));
            q.push_values(rows.iter(), |mut b, r| (t.bind)(&mut b, r));
            q.push(" ON CONFLICT DO NOTHING");
            q
        });
        (q, rows)
    };
    let mut next = jobs.first().map(|j| build(j, out.refused));
    for (i, job) in jobs.iter().enumerate() {
        let (q, rows) = next.take().expect("built before its turn");
        out.skipped += (job.1.len() - rows.len()) as u64;
        let Some(mut q) = q else {
            next = jobs.get(i + 1).map(|j| build(j, out.refused));
            continue;
        };
        // `join` polls the statement first, which hands it to the worker thread, then binds
        // the next while it runs.
        let refused = &*out.refused;
        let (done, built) = futures_util::future::join(q.build().execute(&mut *c), async {
            jobs.get(i + 1).map(|j| build(j, refused))
        })
        .await;
        next = built;
        if done?.rows_affected() == rows.len() as u64 {
            continue;
        }
        // The slow path, only when a key was taken: which of these rows has no identical
        // recorded row (the ones just inserted have, trivially).
        let t = job.0.table;
        let same = t
            .content
            .iter()
            .map(|col| format!("t.{col} IS v.{col}"))
            .collect::<Vec<_>>()
            .join(" AND ");
        let mut q = QueryBuilder::<Sqlite>::new(format!("WITH v({}) AS (", t.columns));
        q.push_values(rows.iter(), |mut b, r| (job.0.bind)(&mut b, r));
        q.push(format!(
            ") SELECT v.run_id, COUNT(*) FROM v WHERE NOT EXISTS (SELECT 1 FROM {} t WHERE {same}) GROUP BY v.run_id",
            t.name
        ));
        let differing: Vec<(String, i64)> = q.build_query_as().fetch_all(&mut *c).await?;
        for (run, n) in &differing {
            out.refused.insert(run.clone());
            out.conflicts.push(Conflict {
                table: t.name,
                run: run.clone(),
                rows: *n as u64,
                what: "another delivery or another session under this run id".into(),
            });
        }
        if !differing.is_empty() {
            // The rest of what is delivered for a refused run is left out: bind the next again.
            next = jobs.get(i + 1).map(|j| build(j, out.refused));
        }
    }
    Ok(())
}

/// The run a row of a run's tables belongs to.
pub(crate) fn row_run(r: &Row) -> &tutelage_schemas::RunId {
    match r {
        Row::Step { run, .. }
        | Row::Episode { run, .. }
        | Row::Feedback { run, .. }
        | Row::Credit { run, .. }
        | Row::StrategyChange { run, .. }
        | Row::Finished { run, .. } => run,
        Row::Run { spec, .. } => &spec.run,
        Row::Experiment { .. } | Row::Rejected { .. } => unreachable!("not a run's row"),
    }
}

/// The spec columns of `runs` that say which session a run is, as one string to compare.
pub(crate) const RUN_IDENTITY: &str = "experiment || '|' || condition || '|' || strategy || '|' || strategy_params || '|' || \
     environment || '|' || environment_params || '|' || learner || '|' || learner_params || '|' || \
     teacher_model || '|' || teacher_params || '|' || teacher_index || '|' || seed || '|' || pacing || '|' || \
     COALESCE(wait_ms, '') || '|' || credit_rule || '|' || max_training_actions || '|' || max_test_actions";

pub(crate) fn run_identity(s: &tutelage_schemas::RunSpec) -> String {
    let (pacing, wait) = match s.protocol.pacing {
        Pacing::Lockstep => ("lockstep", String::new()),
        Pacing::RealTime { wait_ms } => ("realtime", wait_ms.to_string()),
    };
    [
        s.experiment.clone(),
        s.condition.clone(),
        s.strategy.name.clone(),
        json(&s.strategy.params),
        s.environment.name.clone(),
        json(&s.environment.params),
        s.learner.name.clone(),
        json(&s.learner.params),
        s.teacher.name.clone(),
        json(&s.teacher.params),
        s.teacher_index.to_string(),
        (s.seed as i64).to_string(),
        pacing.to_owned(),
        wait,
        s.protocol.credit.name.clone(),
        s.protocol.max_training_actions.to_string(),
        s.protocol.max_test_actions.to_string(),
    ]
    .join("|")
}

/// Ends the transaction a `BEGIN IMMEDIATE` opened on `c`: committed if `result` is `Ok`,
/// rolled back (and the error returned) if not.
pub(crate) async fn end_transaction<T>(
    c: &mut SqliteConnection,
    result: Result<T, sqlx::Error>,
) -> Result<T, StoreError> {
    match result {
        Ok(v) => {
            sqlx::query("COMMIT").execute(&mut *c).await?;
            Ok(v)
        }
        Err(e) => {
            let _ = sqlx::query("ROLLBACK").execute(&mut *c).await;
            Err(e.into())
        }
    }
}

/// The tables that hold an attempt's rows, removed when a later attempt starts.
pub(crate) const ATTEMPT_TABLES: [&str; 6] = [
    "steps",
    "episodes",
    "feedback",
    "credits",
    "strategy_changes",
    "sessions",
];

/// Binds the instance of each of the four services (NULL in memory), in the column order
/// environment, learner, teacher, recorder.
pub(crate) trait BindInstances<'q> {
    fn bind_instances(self, assignment: &'q Option<tutelage_schemas::Assignment>) -> Self;
}

impl<'q> BindInstances<'q> for sqlx::query::Query<'q, Sqlite, sqlx::sqlite::SqliteArguments<'q>> {
    fn bind_instances(self, assignment: &'q Option<tutelage_schemas::Assignment>) -> Self {
        let of = |f: fn(&tutelage_schemas::Assignment) -> &String| {
            assignment.as_ref().map(|a| f(a).clone())
        };
        self.bind(of(|a| &a.environment))
            .bind(of(|a| &a.learner))
            .bind(of(|a| &a.teacher))
            .bind(of(|a| &a.recorder))
    }
}

/// Writes a run's `Run` row: a new run; the next attempt of a known run (the earlier attempt's
/// rows go, in this transaction); the same attempt again (a recorder taking over a run in
/// flight, or the same plan run again: the run is kept as it is, the recorder noted). A row
/// that does not fit (another session under the id, an older attempt) is refused.
pub(crate) async fn write_run(
    c: &mut SqliteConnection,
    r: &Row,
    out: &mut Segment<'_>,
) -> Result<(), sqlx::Error> {
    let Row::Run {
        spec: s,
        attempt,
        assignment,
        goal,
        started_us,
    } = r
    else {
        unreachable!()
    };
    let run = s.run.to_string();
    let instance =
        |f: fn(&tutelage_schemas::Assignment) -> &String| assignment.as_ref().map(|a| f(a).clone());
    let known: Option<(i64, String)> = sqlx::query_as(&format!(
        "SELECT attempt, {RUN_IDENTITY} FROM runs WHERE run_id = ?"
    ))
    .bind(&run)
    .fetch_optional(&mut *c)
    .await?;
    let attempt = i64::from(*attempt);
    let refuse = |what: String, out: &mut Segment<'_>| {
        out.refused.insert(run.clone());
        out.conflicts.push(Conflict {
            table: "runs",
            run: run.clone(),
            rows: 1,
            what,
        });
    };
    match known {
        Some((a, identity)) if identity != run_identity(s) => {
            refuse(
                format!("attempt {attempt} of another session than the recorded attempt {a}"),
                out,
            );
            return Ok(());
        }
        Some((a, _)) if a > attempt => {
            refuse(
                format!("attempt {attempt}, older than the recorded attempt {a}"),
                out,
            );
            return Ok(());
        }
        Some((a, _)) if a == attempt => {
            sqlx::query("UPDATE runs SET recorder_instance = ? WHERE run_id = ?")
                .bind(instance(|a| &a.recorder))
                .bind(&run)
                .execute(&mut *c)
                .await?;
            sqlx::query(
                "UPDATE attempts SET recorder_instance = ? WHERE run_id = ? AND attempt = ?",
            )
            .bind(instance(|a| &a.recorder))
            .bind(&run)
            .bind(attempt)
            .execute(&mut *c)
            .await?;
            return Ok(());
        }
        Some((a, _)) => {
            // A later attempt starts clean: what was refused of an earlier one is gone with it.
            out.refused.remove(&run);
            // A person's feedback is the run's, not an attempt's: a person's session carried on
            // after a crash keeps what they sent (the new attempt takes it again).
            let person = s.taught_by_a_person();
            for t in ATTEMPT_TABLES
                .iter()
                .filter(|t| !(person && **t == "feedback"))
            {
                sqlx::query(&format!("DELETE FROM {t} WHERE run_id = ?"))
                    .bind(&run)
                    .execute(&mut *c)
                    .await?;
            }
            sqlx::query(
                "UPDATE attempts SET status = 'aborted', reason = COALESCE(reason, ?), finished_us = COALESCE(finished_us, ?) \
                 WHERE run_id = ? AND attempt = ? AND status = 'running'",
            )
            .bind(format!("replaced by attempt {attempt}"))
            .bind(*started_us as i64)
            .bind(&run)
            .bind(a)
            .execute(&mut *c)
            .await?;
            sqlx::query(
                "UPDATE runs SET attempt = ?, status = 'running', gap = NULL, reason = NULL, test_success = NULL, \
                 test_actions = NULL, started_us = ?, finished_us = NULL, environment_instance = ?, learner_instance = ?, \
                 teacher_instance = ?, recorder_instance = ? WHERE run_id = ?",
            )
            .bind(attempt)
            .bind(*started_us as i64)
            .bind_instances(assignment)
            .bind(&run)
            .execute(&mut *c)
            .await?;
        }
        None => {
            let (pacing, wait) = match s.protocol.pacing {
                Pacing::Lockstep => ("lockstep", None),
                Pacing::RealTime { wait_ms } => ("realtime", Some(i64::from(wait_ms))),
            };
            sqlx::query(
                "INSERT INTO runs (run_id, experiment, condition, strategy, strategy_params, environment, \
                 environment_params, learner, learner_params, teacher_model, teacher_params, teacher_index, seed, \
                 pacing, wait_ms, credit_rule, credit_params, max_training_actions, max_test_actions, status, started_us, \
                 environment_instance, learner_instance, teacher_instance, recorder_instance, goal, attempt) \
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 'running', ?, ?, ?, ?, ?, ?, ?)",
            )
            .bind(&run)
            .bind(&s.experiment)
            .bind(&s.condition)
            .bind(&s.strategy.name)
            .bind(json(&s.strategy.params))
            .bind(&s.environment.name)
            .bind(json(&s.environment.params))
            .bind(&s.learner.name)
            .bind(json(&s.learner.params))
            .bind(&s.teacher.name)
            .bind(json(&s.teacher.params))
            .bind(i64::from(s.teacher_index))
            .bind(s.seed as i64)
            .bind(pacing)
            .bind(wait)
            .bind(&s.protocol.credit.name)
            .bind(json(&s.protocol.credit.params))
            .bind(i64::from(s.protocol.max_training_actions))
            .bind(i64::from(s.protocol.max_test_actions))
            .bind(*started_us as i64)
            .bind_instances(assignment)
            .bind(goal.clone())
            .bind(attempt)
            .execute(&mut *c)
            .await?;
        }
    }
    sqlx::query(
        "INSERT INTO attempts (run_id, attempt, status, started_us, environment_instance, learner_instance, \
         teacher_instance, recorder_instance) VALUES (?, ?, 'running', ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
    )
    .bind(&run)
    .bind(attempt)
    .bind(*started_us as i64)
    .bind_instances(assignment)
    .execute(&mut *c)
    .await?;
    Ok(())
}

/// A run's final state: its `runs` row (only for the attempt it is about, and a complete run
/// stays complete), its `attempts` row and, when complete, its measures in `sessions`.
pub(crate) async fn write_finished(
    c: &mut SqliteConnection,
    r: &Row,
    out: &mut Segment<'_>,
) -> Result<(), sqlx::Error> {
    let Row::Finished {
        run,
        attempt,
        state,
        finished_us,
    } = r
    else {
        unreachable!()
    };
    // A run some of whose rows were refused is not whole, whatever its recorder saw: the rows
    // in the file are partly another delivery's.
    let not_whole;
    let state = if matches!(state, RunState::Complete { .. }) && out.refused.contains(run.as_str())
    {
        not_whole = RunState::Gap {
            missing: NOT_WHOLE.into(),
        };
        out.not_whole.push(run.to_string());
        &not_whole
    } else {
        state
    };
    let (gap, reason, success, actions) = match state {
        RunState::Complete { measures: m } => (
            None,
            None,
            Some(m.test_success),
            Some(i64::from(m.test_actions)),
        ),
        RunState::Gap { missing } => (Some(missing.clone()), None, None, None),
        RunState::Aborted { reason } | RunState::Abandoned { reason } => {
            (None, Some(reason.clone()), None, None)
        }
        // A refused run has no row to finish.
        RunState::Running | RunState::Unknown | RunState::Refused { .. } => return Ok(()),
    };
    let status = state.as_str();
    let (run, attempt) = (run.to_string(), i64::from(*attempt));
    sqlx::query(
        "UPDATE runs SET status = ?, gap = ?, reason = ?, test_success = ?, test_actions = ?, finished_us = ? \
         WHERE run_id = ? AND attempt = ? AND status != 'complete'",
    )
    .bind(status)
    .bind(&gap)
    .bind(&reason)
    .bind(success)
    .bind(actions)
    .bind(*finished_us as i64)
    .bind(&run)
    .bind(attempt)
    .execute(&mut *c)
    .await?;
    sqlx::query(
        "UPDATE attempts SET status = ?, reason = ?, finished_us = ? WHERE run_id = ? AND attempt = ? AND status != 'complete'",
    )
    .bind(status)
    .bind(gap.or(reason))
    .bind(*finished_us as i64)
    .bind(&run)
    .bind(attempt)
    .execute(&mut *c)
    .await?;
    if let RunState::Complete { measures: m } = state {
        sqlx::query(
            "INSERT INTO sessions (run_id, experiment, condition, unique_states, failures, \
             failures_before_goal, actions_to_goal, actions, goals, test_success, test_actions, positive_share_q1, positive_share) \
             SELECT run_id, experiment, condition, ?, ?, ?, ?, ?, ?, ?, ?, ?, ? FROM runs WHERE run_id = ? AND attempt = ? \
             ON CONFLICT DO NOTHING",
        )
        .bind(i64::from(m.unique_states))
        .bind(i64::from(m.failures))
        .bind(i64::from(m.failures_before_goal))
        .bind(m.actions_to_goal.map(i64::from))
        .bind(i64::from(m.actions))
        .bind(i64::from(m.goals))
        .bind(m.test_success)
        .bind(i64::from(m.test_actions))
        .bind(m.first_quarter_positive)
        .bind(m.positive_share)
        .bind(&run)
        .bind(attempt)
        .execute(&mut *c)
        .await?;
    }
    Ok(())
}

impl Store for SqliteStore {
    async fn write(&mut self, rows: Vec<Row>) -> Result<Written, StoreError> {
        let mut written = Written::default();
        if rows.is_empty() {
            return Ok(written);
        }
        let (c, refused) = (&mut self.conn, &mut self.refused);
        sqlx::query("BEGIN IMMEDIATE").execute(&mut *c).await?;
        let result: Result<(), sqlx::Error> = async {
            // A `Run` row may start a run's next attempt, which removes the rows of the earlier
            // one: the rows of its run before it are written before it, those after it after.
            // So a segment ends before a `Run` row whose run it already has rows of; the other
            // runs' rows are written together, in as few statements as their number allows
            // (a segment per run cost 23 statements a run, each a round trip to sqlx's worker).
            let mut from = 0;
            while from < rows.len() {
                let mut runs = std::collections::HashSet::new();
                let mut to = from;
                for r in &rows[from..] {
                    match r {
                        Row::Experiment { .. } | Row::Rejected { .. } => {}
                        Row::Run { spec, .. } if runs.contains(spec.run.as_str()) => break,
                        r => {
                            if !runs.contains(row_run(r).as_str()) {
                                runs.insert(row_run(r).as_str());
                            }
                        }
                    }
                    to += 1;
                }
                let segment = &rows[from..to];
                from = to;
                let mut out = Segment {
                    conflicts: &mut written.conflicts,
                    refused: &mut *refused,
                    not_whole: &mut written.not_whole,
                    skipped: 0,
                };
                write_segment(&mut *c, segment, &mut out).await?;
                written.skipped += out.skipped;
            }
            // Every refusal is kept with the rejected messages.
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_micros() as u64);
            let refusals: Vec<Row> = written
                .conflicts
                .iter()
                .map(|k| Row::Rejected {
                    key: format!("{}/{}", k.table, k.run),
                    reason: k.to_string(),
                    received_us: now,
                })
                .collect();
            let mut out = Segment {
                conflicts: &mut Vec::new(),
                refused: &mut Default::default(),
                not_whole: &mut Vec::new(),
                skipped: 0,
            };
            write_segment(&mut *c, &refusals, &mut out).await
        }
        .await;
        end_transaction(c, result).await?;
        Ok(written)
    }
}

/// Writes rows in the open transaction, a multi-row statement per table and shape.
pub(crate) async fn write_segment(
    c: &mut SqliteConnection,
    rows: &[Row],
    out: &mut Segment<'_>,
) -> Result<(), sqlx::Error> {
    {
        let mut experiments = Vec::new();
        let mut runs = Vec::new();
        let mut steps = Vec::new();
        let mut episodes = Vec::new();
        let mut feedback = Vec::new();
        let mut credits = Vec::new();
        let mut changes = Vec::new();
        let mut finished = Vec::new();
        let mut rejected = Vec::new();
        for r in rows {
            match r {
                Row::Experiment { .. } => experiments.push(r),
                Row::Run { .. } => runs.push(r),
                Row::Step { .. } => steps.push(r),
                Row::Episode { .. } => episodes.push(r),
                Row::Feedback { .. } => feedback.push(r),
                Row::Credit { .. } => credits.push(r),
                Row::StrategyChange { .. } => changes.push(r),
                Row::Finished { .. } => finished.push(r),
                Row::Rejected { .. } => rejected.push(r),
            }
        }
        // In the primary key's order (a stable sort: of two rows under one key, the first
        // delivered is still the one inserted): the concurrent runs' steps arrive interleaved,
        // and a B-tree takes a run's steps faster one after another than scattered.
        steps.sort_by(|a, b| match (a, b) {
            (
                Row::Step {
                    run: r, step: s, ..
                },
                Row::Step {
                    run: q, step: t, ..
                },
            ) => (r.as_str(), s.step).cmp(&(q.as_str(), t.step)),
            _ => unreachable!("only steps"),
        });
        {
            for chunk in shaped(&experiments) {
                let mut q = QueryBuilder::<Sqlite>::new(
                    "INSERT OR IGNORE INTO experiments (name, plan, baseline, created_us) ",
                );
                q.push_values(chunk, |mut b, r| {
                    let Row::Experiment {
                        name,
                        plan,
                        baseline,
                        at_us,
                    } = r
                    else {
                        unreachable!()
                    };
                    b.push_bind(name.clone())
                        .push_bind(plan.clone())
                        .push_bind(baseline.clone())
                        .push_bind(*at_us as i64);
                });
                q.build().execute(&mut *c).await?;
            }
            for r in &runs {
                write_run(&mut *c, r, out).await?;
            }
            insert_idempotent(
                &mut *c,
                &[
                    Bulk {
                        table: &STEPS,
                        rows: &steps,
                        bind: &|b, r| {
                            let Row::Step {
                                run,
                                step: s,
                                action_name,
                            } = r
                            else {
                                unreachable!()
                            };
                            b.push_bind(run.to_string())
                                .push_bind(s.step as i64)
                                .push_bind(s.phase.as_str())
                                .push_bind(i64::from(s.episode))
                                .push_bind(i64::from(s.state.0))
                                .push_bind(s.action.map(|a| i64::from(a.0)))
                                .push_bind(action_name.clone())
                                .push_bind(s.chosen_by.map(|c| c.as_str()))
                                .push_bind(s.strategy.to_string())
                                .push_bind(s.next_state.map(|n| i64::from(n.0)))
                                .push_bind(s.outcome.map(outcome))
                                .push_bind(s.env_reward)
                                .push_bind(s.credited)
                                .push_bind(s.decided_us as i64)
                                .push_bind(s.request)
                                .push_bind(s.belief.as_ref().map(|b| b.0.clone()))
                                .push_bind(s.belief.as_ref().map(|b| b.1));
                        },
                    },
                    Bulk {
                        table: &EPISODES,
                        rows: &episodes,
                        bind: &|b, r| {
                            let Row::Episode {
                                run,
                                episode,
                                phase: p,
                                outcome: o,
                                first_step,
                                last_step,
                                actions,
                            } = r
                            else {
                                unreachable!()
                            };
                            b.push_bind(run.to_string())
                                .push_bind(i64::from(*episode))
                                .push_bind(p.as_str())
                                .push_bind(o.clone())
                                .push_bind(*first_step as i64)
                                .push_bind(*last_step as i64)
                                .push_bind(*actions as i64);
                        },
                    },
                    Bulk {
                        table: &FEEDBACK,
                        rows: &feedback,
                        bind: &|b, r| {
                            let Row::Feedback {
                                run,
                                feedback: f,
                                received_us,
                            } = r
                            else {
                                unreachable!()
                            };
                            b.push_bind(run.to_string())
                                .push_bind(source(f.source))
                                .push_bind(f.seq as i64)
                                .push_bind(f.step as i64)
                                .push_bind(f.reward)
                                .push_bind(f.guidance.map(|o| i64::from(o.0)))
                                .push_bind(f.end_training)
                                .push_bind(f.sent_at_us as i64)
                                .push_bind(*received_us as i64)
                                .push_bind(f.delay_us.map(|d| d as i64));
                        },
                    },
                    Bulk {
                        table: &CREDITS,
                        rows: &credits,
                        bind: &|b, r| {
                            let Row::Credit {
                                run,
                                credit,
                                credited_at,
                            } = r
                            else {
                                unreachable!()
                            };
                            b.push_bind(run.to_string())
                                .push_bind(source(credit.source))
                                .push_bind(credit.feedback_seq as i64)
                                .push_bind(credit.step as i64)
                                .push_bind(credit.reward)
                                .push_bind(*credited_at as i64);
                        },
                    },
                    Bulk {
                        table: &CHANGES,
                        rows: &changes,
                        bind: &|b, r| {
                            let Row::StrategyChange {
                                run,
                                change,
                                received_us,
                            } = r
                            else {
                                unreachable!()
                            };
                            b.push_bind(run.to_string())
                                .push_bind(change.seq as i64)
                                .push_bind(change.step as i64)
                                .push_bind(change.from.clone())
                                .push_bind(change.to.name.clone())
                                .push_bind(json(&change.to.params))
                                .push_bind(*received_us as i64);
                        },
                    },
                ],
                out,
            )
            .await?;
            for r in &finished {
                write_finished(&mut *c, r, out).await?;
            }
            for chunk in shaped(&rejected) {
                let mut q =
                    QueryBuilder::<Sqlite>::new("INSERT INTO rejected (key, reason, received_us) ");
                q.push_values(chunk, |mut b, r| {
                    let Row::Rejected {
                        key,
                        reason,
                        received_us,
                    } = r
                    else {
                        unreachable!()
                    };
                    b.push_bind(key.clone())
                        .push_bind(reason.clone())
                        .push_bind(*received_us as i64);
                });
                q.build().execute(&mut *c).await?;
            }
            Ok(())
        }
    }
}
