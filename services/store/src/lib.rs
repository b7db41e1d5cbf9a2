//! Where rows go: the [`Store`] trait, and SQLite through sqlx.
//!
//! SQLite in WAL mode with `synchronous = NORMAL`; the schema in `migrations/` is applied when
//! the store opens. Each batch is one `BEGIN IMMEDIATE` transaction of multi-row `INSERT`s
//! (an immediate transaction takes the write lock up front, so a reader cannot make it fail
//! half-way with SQLITE_BUSY).

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqliteSynchronous};
use sqlx::{ConnectOptions, Connection, QueryBuilder, Sqlite, SqliteConnection};
use std::future::Future;
use std::path::Path;
use tutelage_recorder::Row;
use tutelage_schemas::{FeedbackSource, Outcome, Pacing, RunState};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Sql(#[from] sqlx::Error),
    #[error("migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("there is no database at {0}")]
    Missing(std::path::PathBuf),
    #[error("{path} is not a Tutelage database ({reason}); nothing was changed in it")]
    NotOurs {
        path: std::path::PathBuf,
        reason: String,
    },
}

/// The schema, embedded at build time.
static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../../migrations");

/// The options every connection to a Tutelage database starts from: the file, and a wait of
/// up to 10 s for another connection's write lock instead of failing at once.
pub fn options(path: &Path) -> SqliteConnectOptions {
    SqliteConnectOptions::new()
        .filename(path)
        .busy_timeout(std::time::Duration::from_secs(10))
}

/// Options for writing: created if missing, WAL, `synchronous = NORMAL` (a commit survives a
/// crash of the process; the last ones may be lost only if the machine loses power).
pub fn writable(path: &Path) -> SqliteConnectOptions {
    options(path)
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Normal)
}

/// Opens an existing Tutelage database for reading only, as the analysis does: a file that is
/// missing, or that is not Tutelage's (no schema of ours, or another version of it), is
/// refused and left as it was.
pub async fn open_read_only(path: &Path) -> Result<SqliteConnection, StoreError> {
    if !path.exists() {
        return Err(StoreError::Missing(path.to_owned()));
    }
    let not_ours = |reason: String| StoreError::NotOurs {
        path: path.to_owned(),
        reason,
    };
    let mut conn = options(path)
        .read_only(true)
        .connect()
        .await
        .map_err(|e| not_ours(e.to_string()))?;
    let applied: Vec<(i64, Vec<u8>)> = sqlx::query_as(
        "SELECT version, checksum FROM _sqlx_migrations WHERE success ORDER BY version",
    )
    .fetch_all(&mut conn)
    .await
    .map_err(|_| not_ours("it has no Tutelage schema".into()))?;
    for m in MIGRATOR.iter() {
        match applied.iter().find(|(v, _)| *v == m.version) {
            Some((_, sum)) if *sum == *m.checksum => {}
            Some(_) => {
                return Err(not_ours(format!(
                    "its migration {} differs from this Tutelage's",
                    m.version
                )))
            }
            None => {
                return Err(not_ours(format!(
                    "migration {} ({}) is not applied: a recorder of this version upgrades it",
                    m.version, m.description
                )))
            }
        }
    }
    Ok(conn)
}

/// A place rows can be written to, one batch at a time.
pub trait Store: Send {
    fn write(&mut self, rows: Vec<Row>) -> impl Future<Output = Result<(), StoreError>> + Send;
}

/// The row counts of the multi-row `INSERT`s: a batch is cut into statements of these sizes,
/// largest first, so that a table has only these few statement texts and sqlx's statement cache
/// keeps them prepared (with any row count, each statement was parsed and compiled anew: 12% of
/// the recorder's CPU in `perf`). 256 rows stay well under SQLite's limit on bound parameters.
const SHAPES: [usize; 5] = [256, 64, 16, 4, 1];

/// `rows` cut into chunks whose lengths are in [`SHAPES`].
fn shaped<T>(mut rows: &[T]) -> impl Iterator<Item = &[T]> {
    std::iter::from_fn(move || {
        let n = SHAPES.into_iter().find(|&n| n <= rows.len())?;
        let (chunk, rest) = rows.split_at(n);
        rows = rest;
        Some(chunk)
    })
}

pub struct SqliteStore {
    conn: SqliteConnection,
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

fn json(p: &tutelage_schemas::Params) -> String {
    serde_json::to_string(&p.0).expect("a map of numbers serialises")
}

impl SqliteStore {
    /// Opens (creating if missing) the database at `path` and applies the migrations.
    pub async fn open(path: &Path) -> Result<Self, StoreError> {
        let mut conn = writable(path).connect().await?;
        MIGRATOR.run(&mut conn).await?;
        Ok(SqliteStore { conn })
    }

    /// The experiments the database holds, with the plan each was run from.
    pub async fn experiments(&mut self) -> Result<Vec<(String, String)>, StoreError> {
        Ok(sqlx::query_as("SELECT name, plan FROM experiments")
            .fetch_all(&mut self.conn)
            .await?)
    }

    pub fn connection(&mut self) -> &mut SqliteConnection {
        &mut self.conn
    }

    pub async fn close(self) -> Result<(), StoreError> {
        self.conn.close().await?;
        Ok(())
    }
}

impl Store for SqliteStore {
    async fn write(&mut self, rows: Vec<Row>) -> Result<(), StoreError> {
        if rows.is_empty() {
            return Ok(());
        }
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
        let c = &mut self.conn;
        sqlx::query("BEGIN IMMEDIATE").execute(&mut *c).await?;
        let result: Result<(), sqlx::Error> = async {
            for chunk in shaped(&experiments) {
                let mut q = QueryBuilder::<Sqlite>::new(
                    "INSERT OR IGNORE INTO experiments (name, plan, created_us) ",
                );
                q.push_values(chunk, |mut b, r| {
                    let Row::Experiment { name, plan, at_us } = r else {
                        unreachable!()
                    };
                    b.push_bind(name.clone())
                        .push_bind(plan.clone())
                        .push_bind(*at_us as i64);
                });
                q.build().execute(&mut *c).await?;
            }
            for chunk in shaped(&runs) {
                let mut q = QueryBuilder::<Sqlite>::new(
                    "INSERT OR REPLACE INTO runs (run_id, experiment, condition, strategy, strategy_params, environment, \
                     environment_params, learner, learner_params, teacher_model, teacher_params, teacher_index, seed, \
                     pacing, wait_ms, credit_rule, max_training_actions, max_test_actions, status, started_us, \
                     environment_instance, learner_instance, teacher_instance, recorder_instance, goal) ",
                );
                q.push_values(chunk, |mut b, r| {
                    let Row::Run { spec: s, assignment, goal, started_us } = r else { unreachable!() };
                    let (pacing, wait) = match s.protocol.pacing {
                        Pacing::Lockstep => ("lockstep", None),
                        Pacing::RealTime { wait_ms } => ("realtime", Some(i64::from(wait_ms))),
                    };
                    b.push_bind(s.run.to_string())
                        .push_bind(s.experiment.clone())
                        .push_bind(s.condition.clone())
                        .push_bind(s.strategy.name.clone())
                        .push_bind(json(&s.strategy.params))
                        .push_bind(s.environment.name.clone())
                        .push_bind(json(&s.environment.params))
                        .push_bind(s.learner.name.clone())
                        .push_bind(json(&s.learner.params))
                        .push_bind(s.teacher.name.clone())
                        .push_bind(json(&s.teacher.params))
                        .push_bind(i64::from(s.teacher_index))
                        .push_bind(s.seed as i64)
                        .push_bind(pacing)
                        .push_bind(wait)
                        .push_bind(s.protocol.credit.name.clone())
                        .push_bind(i64::from(s.protocol.max_training_actions))
                        .push_bind(i64::from(s.protocol.max_test_actions))
                        .push_bind("running")
                        .push_bind(*started_us as i64)
                        .push_bind(assignment.as_ref().map(|a| a.environment.clone()))
                        .push_bind(assignment.as_ref().map(|a| a.learner.clone()))
                        .push_bind(assignment.as_ref().map(|a| a.teacher.clone()))
                        .push_bind(assignment.as_ref().map(|a| a.recorder.clone()))
                        .push_bind(goal.clone());
                });
                q.build().execute(&mut *c).await?;
            }
            for chunk in shaped(&steps) {
                let mut q = QueryBuilder::<Sqlite>::new(
                    "INSERT OR REPLACE INTO steps (run_id, step, phase, episode, state, action, action_name, chosen_by, \
                     strategy, next_state, outcome, env_reward, credited, decided_us, request, belief, confidence) ",
                );
                q.push_values(chunk, |mut b, r| {
                    let Row::Step { run, step: s, action_name } = r else { unreachable!() };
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
                });
                q.build().execute(&mut *c).await?;
            }
            for chunk in shaped(&episodes) {
                let mut q = QueryBuilder::<Sqlite>::new(
                    "INSERT OR REPLACE INTO episodes (run_id, episode, phase, outcome, first_step, last_step, actions) ",
                );
                q.push_values(chunk, |mut b, r| {
                    let Row::Episode { run, episode, phase: p, outcome: o, first_step, last_step, actions } = r else {
                        unreachable!()
                    };
                    b.push_bind(run.to_string())
                        .push_bind(i64::from(*episode))
                        .push_bind(p.as_str())
                        .push_bind(o.clone())
                        .push_bind(*first_step as i64)
                        .push_bind(*last_step as i64)
                        .push_bind(*actions as i64);
                });
                q.build().execute(&mut *c).await?;
            }
            for chunk in shaped(&feedback) {
                let mut q = QueryBuilder::<Sqlite>::new(
                    "INSERT OR IGNORE INTO feedback (run_id, source, seq, step, reward, guidance, end_training, sent_us, \
                     received_us) ",
                );
                q.push_values(chunk, |mut b, r| {
                    let Row::Feedback { run, feedback: f, received_us } = r else { unreachable!() };
                    b.push_bind(run.to_string())
                        .push_bind(source(f.source))
                        .push_bind(f.seq as i64)
                        .push_bind(f.step as i64)
                        .push_bind(f.reward)
                        .push_bind(f.guidance.map(|o| i64::from(o.0)))
                        .push_bind(f.end_training)
                        .push_bind(f.sent_at_us as i64)
                        .push_bind(*received_us as i64);
                });
                q.build().execute(&mut *c).await?;
            }
            for chunk in shaped(&credits) {
                let mut q = QueryBuilder::<Sqlite>::new(
                    "INSERT OR IGNORE INTO credits (run_id, source, feedback_seq, step, reward, credited_at) ",
                );
                q.push_values(chunk, |mut b, r| {
                    let Row::Credit { run, credit, credited_at } = r else { unreachable!() };
                    b.push_bind(run.to_string())
                        .push_bind(source(credit.source))
                        .push_bind(credit.feedback_seq as i64)
                        .push_bind(credit.step as i64)
                        .push_bind(credit.reward)
                        .push_bind(*credited_at as i64);
                });
                q.build().execute(&mut *c).await?;
            }
            for chunk in shaped(&changes) {
                let mut q = QueryBuilder::<Sqlite>::new(
                    "INSERT OR IGNORE INTO strategy_changes (run_id, seq, step, from_strategy, to_strategy, to_params, \
                     received_us) ",
                );
                q.push_values(chunk, |mut b, r| {
                    let Row::StrategyChange { run, change, received_us } = r else { unreachable!() };
                    b.push_bind(run.to_string())
                        .push_bind(change.seq as i64)
                        .push_bind(change.step as i64)
                        .push_bind(change.from.clone())
                        .push_bind(change.to.name.clone())
                        .push_bind(json(&change.to.params))
                        .push_bind(*received_us as i64);
                });
                q.build().execute(&mut *c).await?;
            }
            for r in &finished {
                let Row::Finished { run, state, finished_us } = r else { unreachable!() };
                let (status, gap, success, actions) = match state {
                    RunState::Complete { measures: m } => {
                        ("complete", None, Some(m.test_success), Some(i64::from(m.test_actions)))
                    }
                    RunState::Gap { missing } => ("gap", Some(missing.clone()), None, None),
                    // A refused run has no row to finish.
                    RunState::Running | RunState::Unknown | RunState::Refused { .. } => continue,
                };
                sqlx::query(
                    "UPDATE runs SET status = ?, gap = ?, test_success = ?, test_actions = ?, finished_us = ? WHERE run_id = ?",
                )
                .bind(status)
                .bind(gap)
                .bind(success)
                .bind(actions)
                .bind(*finished_us as i64)
                .bind(run.to_string())
                .execute(&mut *c)
                .await?;
                if let RunState::Complete { measures: m } = state {
                    sqlx::query(
                        "INSERT OR REPLACE INTO sessions (run_id, experiment, condition, unique_states, failures, \
                         failures_before_goal, actions_to_goal, actions, goals, test_success, test_actions, positive_share_q1) \
                         SELECT run_id, experiment, condition, ?, ?, ?, ?, ?, ?, ?, ?, ? FROM runs WHERE run_id = ?",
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
                    .bind(run.to_string())
                    .execute(&mut *c)
                    .await?;
                }
            }
            for chunk in shaped(&rejected) {
                let mut q = QueryBuilder::<Sqlite>::new("INSERT INTO rejected (key, reason, received_us) ");
                q.push_values(chunk, |mut b, r| {
                    let Row::Rejected { key, reason, received_us } = r else { unreachable!() };
                    b.push_bind(key.clone()).push_bind(reason.clone()).push_bind(*received_us as i64);
                });
                q.build().execute(&mut *c).await?;
            }
            Ok(())
        }
        .await;
        match result {
            Ok(()) => {
                sqlx::query("COMMIT").execute(&mut *c).await?;
                Ok(())
            }
            Err(e) => {
                let _ = sqlx::query("ROLLBACK").execute(&mut *c).await;
                Err(e.into())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn the_analysis_refuses_a_file_that_is_not_tutelages_and_leaves_it_as_it_was() {
        let dir = std::env::temp_dir().join(format!("tutelage-store-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let theirs = dir.join("theirs.db");
        let _ = std::fs::remove_file(&theirs);
        let mut conn = writable(&theirs).connect().await.unwrap();
        sqlx::query("CREATE TABLE participants (id INTEGER PRIMARY KEY, name TEXT)")
            .execute(&mut conn)
            .await
            .unwrap();
        conn.close().await.unwrap();
        let before = std::fs::read(&theirs).unwrap();
        let e = open_read_only(&theirs).await.unwrap_err();
        assert!(matches!(e, StoreError::NotOurs { .. }), "{e}");
        assert!(e.to_string().contains("not a Tutelage database"), "{e}");
        assert_eq!(std::fs::read(&theirs).unwrap(), before, "the file changed");

        let missing = dir.join("nothing-here.db");
        assert!(matches!(
            open_read_only(&missing).await,
            Err(StoreError::Missing(_))
        ));
        assert!(!missing.exists(), "a missing database was created");

        let ours = dir.join("ours.db");
        let _ = std::fs::remove_file(&ours);
        SqliteStore::open(&ours)
            .await
            .unwrap()
            .close()
            .await
            .unwrap();
        open_read_only(&ours).await.unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_batch_is_cut_into_the_statement_shapes_and_nothing_is_lost() {
        for n in [0usize, 1, 3, 4, 5, 63, 64, 255, 256, 257, 1000] {
            let rows: Vec<usize> = (0..n).collect();
            let chunks: Vec<&[usize]> = shaped(&rows).collect();
            assert!(
                chunks.iter().all(|c| SHAPES.contains(&c.len())),
                "{n}: {chunks:?}"
            );
            assert_eq!(chunks.concat(), rows, "{n}");
        }
    }
}
