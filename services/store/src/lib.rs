//! Where rows go: the [`Store`] trait, and SQLite through sqlx.
//!
//! SQLite in WAL mode with `synchronous = NORMAL`; the schema in `migrations/` is applied when
//! the store opens. Each batch is one `BEGIN IMMEDIATE` transaction of multi-row `INSERT`s
//! (an immediate transaction takes the write lock up front, so a reader cannot make it fail
//! half-way with SQLITE_BUSY). [`merge`] makes one database of several.

pub mod merge;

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
    #[error(
        "{0} is being written by another recorder or command: one database has one writer; \
         stop the other (`tutelage up`, `tutelage recorder`, `simulate --db`, `merge`) or give \
         this one another file"
    )]
    Taken(std::path::PathBuf),
    #[error("{path}: {what}")]
    Io {
        path: std::path::PathBuf,
        what: String,
    },
}

/// The schema, embedded at build time.
static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../../migrations");

/// The options every connection to a Tutelage database starts from: the file, a wait of up to
/// 10 s for another connection's write lock instead of failing at once, and no statement logs
/// (sqlx's "slow statement" warnings name every large batch and merge as if it were a fault).
pub fn options(path: &Path) -> SqliteConnectOptions {
    SqliteConnectOptions::new()
        .filename(path)
        .busy_timeout(std::time::Duration::from_secs(10))
        .disable_statement_logging()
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
    .map_err(|e| match &e {
        sqlx::Error::Database(d) if d.message().contains("no such table") => {
            not_ours("it has no Tutelage schema".into())
        }
        // A damaged or truncated file says so, rather than being called another program's.
        _ => not_ours(format!("it cannot be read: {e}")),
    })?;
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
    if let Some((v, _)) = applied
        .iter()
        .find(|(v, _)| MIGRATOR.iter().all(|m| m.version != *v))
    {
        return Err(not_ours(format!(
            "its migration {v} is unknown to this Tutelage: it was written by a newer version; read it with that one"
        )));
    }
    own_views(&mut conn)
        .await
        .map_err(|e| not_ours(format!("its views could not be read: {e}")))?;
    Ok(conn)
}

/// Gives a reading connection this binary's own views, as temporary views (which SQLite finds
/// before the file's under the same names): every measure the analysis reads is then defined
/// by the migrations built into this binary, not by whatever the file says its views are (a
/// doctored view printed UNDO -93% states). The definitions are those the migrations leave in
/// an empty in-memory database.
async fn own_views(conn: &mut SqliteConnection) -> Result<(), StoreError> {
    let mut scratch = SqliteConnectOptions::new()
        .in_memory(true)
        .foreign_keys(false)
        .connect()
        .await?;
    // Every migration's text in one script (no await in a loop: sqlx's executor bounds then
    // keep the caller's future from being `Send` for every lifetime, which the gateway needs).
    let script: String = MIGRATOR.iter().map(|m| format!("{};\n", m.sql)).collect();
    sqlx::Executor::execute(&mut scratch, script.as_str()).await?;
    let views: Vec<(String,)> =
        sqlx::query_as("SELECT sql FROM sqlite_master WHERE type = 'view' ORDER BY rowid")
            .fetch_all(&mut scratch)
            .await?;
    scratch.close().await?;
    let temporary: String = views
        .into_iter()
        .filter_map(|(sql,)| {
            sql.strip_prefix("CREATE VIEW")
                .map(|body| format!("CREATE TEMP VIEW{body};\n"))
        })
        .collect();
    sqlx::Executor::execute(&mut *conn, temporary.as_str()).await?;
    Ok(())
}

/// What the file holds of a run that must not be recorded again: a complete run, or a person's
/// run in any final state (a person's session cannot be played again from its seed; it may
/// only be carried on, as a later attempt, by the study that holds their feedback).
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    /// The plan of the experiment it was recorded under.
    pub plan: String,
    /// Its recorded state, as the recorder announced it (`attempt` the recorded attempt).
    pub status: tutelage_schemas::RunStatus,
    /// A person taught it.
    pub person: bool,
    /// The experiment it was recorded under.
    pub experiment: String,
}

/// Which of `runs` the file holds at all, in one query: the recorder asks this of the runs whose
/// `Start`s came together, and [`recorded`] only of those (a query per `Start` was half the
/// time its main task spent on `Start`s in a sweep).
pub async fn known(
    c: &mut SqliteConnection,
    runs: &[&str],
) -> Result<std::collections::HashSet<String>, StoreError> {
    let mut found = std::collections::HashSet::new();
    for chunk in runs.chunks(512) {
        let mut q = QueryBuilder::<Sqlite>::new("SELECT run_id FROM runs WHERE run_id IN (");
        let mut list = q.separated(", ");
        for r in chunk {
            list.push_bind(*r);
        }
        q.push(")");
        let rows: Vec<(String,)> = q.build_query_as().fetch_all(&mut *c).await?;
        found.extend(rows.into_iter().map(|(r,)| r));
    }
    Ok(found)
}

/// The run `run` if it is recorded for good (see [`Recorded`]); `None` for a run the file does not
/// hold, one still running, or a simulated run's gap or abort (those may be played again).
pub async fn recorded(
    c: &mut SqliteConnection,
    run: &tutelage_schemas::RunId,
) -> Result<Option<Recorded>, StoreError> {
    Ok(in_file(c, run).await?.filter(|r| r.for_good()))
}

impl Recorded {
    /// Whether the run must not be recorded again: complete, or a person's run ended.
    pub fn for_good(&self) -> bool {
        match self.status.state {
            RunState::Complete { .. } => true,
            RunState::Running | RunState::Unknown => false,
            _ => self.person,
        }
    }
}

/// What the file holds of `run`, whatever its state (`running`: an attempt that is being
/// recorded, or one cut short by an interruption; its `attempt` is the file's).
pub async fn in_file(
    c: &mut SqliteConnection,
    run: &tutelage_schemas::RunId,
) -> Result<Option<Recorded>, StoreError> {
    type Head = (
        String,
        i64,
        String,
        Option<String>,
        Option<String>,
        String,
        i64,
        String,
    );
    let head: Option<Head> = sqlx::query_as(
        "SELECT e.plan, r.attempt, r.status, r.reason, r.gap, r.teacher_model, \
         (SELECT COUNT(*) FROM steps s WHERE s.run_id = r.run_id), r.experiment \
         FROM runs r JOIN experiments e ON e.name = r.experiment WHERE r.run_id = ?",
    )
    .bind(run.as_str())
    .fetch_optional(&mut *c)
    .await?;
    let Some((plan, attempt, status, reason, gap, teacher, steps, experiment)) = head else {
        return Ok(None);
    };
    let reason = reason.unwrap_or_default();
    let state = match status.as_str() {
        "complete" => {
            type M = (
                i64,
                i64,
                i64,
                Option<i64>,
                i64,
                i64,
                bool,
                i64,
                Option<f64>,
                Option<f64>,
            );
            let m: Option<M> = sqlx::query_as(
                "SELECT unique_states, failures, failures_before_goal, actions_to_goal, actions, \
                 goals, test_success, test_actions, positive_share_q1, positive_share \
                 FROM sessions WHERE run_id = ?",
            )
            .bind(run.as_str())
            .fetch_optional(&mut *c)
            .await?;
            let Some(m) = m else { return Ok(None) };
            let n = |v: i64| u32::try_from(v).unwrap_or(u32::MAX);
            RunState::Complete {
                measures: tutelage_schemas::Measures {
                    unique_states: n(m.0),
                    failures: n(m.1),
                    failures_before_goal: n(m.2),
                    actions_to_goal: m.3.map(n),
                    actions: n(m.4),
                    goals: n(m.5),
                    test_success: m.6,
                    test_actions: n(m.7),
                    first_quarter_positive: m.8,
                    positive_share: m.9,
                },
            }
        }
        "gap" => RunState::Gap {
            missing: gap.unwrap_or_default(),
        },
        "aborted" => RunState::Aborted { reason },
        "abandoned" => RunState::Abandoned { reason },
        _ => RunState::Running,
    };
    Ok(Some(Recorded {
        person: teacher == tutelage_schemas::spec::HUMAN,
        experiment,
        plan,
        status: tutelage_schemas::RunStatus {
            run: run.clone(),
            attempt: u32::try_from(attempt).unwrap_or(0),
            state,
            steps: u64::try_from(steps).unwrap_or(0),
        },
    }))
}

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
const SHAPES: [usize; 6] = [1024, 256, 64, 16, 4, 1];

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
    /// Runs with a refused row: the rest of what is delivered for them is left out.
    refused: std::collections::HashSet<String>,
    /// The file, locked for this writer alone while the store is open ([`writer_lock`]).
    _writer: std::fs::File,
}

/// Whether a writer could open `path` now (none holds it): what `up` asks before it starts a
/// recorder on it, so that a second `up` on one database is refused at once, with why.
pub fn no_other_writer(path: &Path) -> Result<(), StoreError> {
    writer_lock(path).map(drop)
}

/// Takes the database file for one writer: an exclusive `flock` on the file itself (SQLite's
/// own locks are `fcntl` locks, which `flock` neither takes nor disturbs), released when the
/// store closes or its process dies. Two recorders on one file would each believe it holds
/// every run it records, and each would announce "complete" of rows the other may refuse.
fn writer_lock(path: &Path) -> Result<std::fs::File, StoreError> {
    let io = |e: std::io::Error| StoreError::Io {
        path: path.to_owned(),
        what: e.to_string(),
    };
    // An empty file is an empty SQLite database: creating it here changes nothing.
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .map_err(io)?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(StoreError::Taken(path.to_owned())),
        Err(std::fs::TryLockError::Error(e)) => Err(io(e)),
    }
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
        let lock = writer_lock(path)?;
        // Foreign keys are off while the migrations run (a migration that rebuilds a table
        // needs them off, and SQLite cannot turn them off inside a migration's transaction),
        // then checked and turned on.
        let mut conn = writable(path).foreign_keys(false).connect().await?;
        MIGRATOR.run(&mut conn).await?;
        let broken: Vec<(String,)> =
            sqlx::query_as("SELECT \"table\" FROM pragma_foreign_key_check")
                .fetch_all(&mut conn)
                .await?;
        if let Some((table,)) = broken.first() {
            return Err(StoreError::NotOurs {
                path: path.to_owned(),
                reason: format!("its table {table} has rows that refer to nothing"),
            });
        }
        sqlx::query("PRAGMA foreign_keys = ON")
            .execute(&mut conn)
            .await?;
        // A writer's cache of 64 MiB (the default is 2 MiB: the steps of concurrent runs land
        // all over the table's B-tree) and a checkpoint every 16,384 pages instead of 1,000:
        // 8.8 s -> 7.9 s for the 1.41 M rows of a 2,000-session sweep (`simulate --db`).
        for pragma in [
            "PRAGMA cache_size = -65536",
            "PRAGMA wal_autocheckpoint = 16384",
        ] {
            sqlx::query(pragma).execute(&mut conn).await?;
        }
        Ok(SqliteStore {
            conn,
            refused: Default::default(),
            _writer: lock,
        })
    }

    /// Whether rows of `run` were refused since its attempt began here: a different row under
    /// a recorded key. Such a run's record is not whole, and is never written `complete`.
    pub fn refused(&self, run: &str) -> bool {
        self.refused.contains(run)
    }

    /// The experiments the database holds, with the plan each was run from.
    pub async fn experiments(&mut self) -> Result<Vec<(String, String)>, StoreError> {
        Ok(sqlx::query_as("SELECT name, plan FROM experiments")
            .fetch_all(&mut self.conn)
            .await?)
    }

    /// Removes everything recorded of experiment `name` (its runs, their rows and attempts,
    /// the experiment and its plan), in one transaction; the number of runs removed.
    pub async fn remove_experiment(&mut self, name: &str) -> Result<u64, StoreError> {
        let c = &mut self.conn;
        sqlx::query("BEGIN IMMEDIATE").execute(&mut *c).await?;
        let result: Result<u64, sqlx::Error> = async {
            let of_runs = "WHERE run_id IN (SELECT run_id FROM runs WHERE experiment = ?)";
            for t in ATTEMPT_TABLES.iter().chain(&["attempts"]) {
                sqlx::query(&format!("DELETE FROM {t} {of_runs}"))
                    .bind(name)
                    .execute(&mut *c)
                    .await?;
            }
            for t in ["answers", "participants"] {
                let of_study = "WHERE run_id IN (SELECT run_id FROM participants WHERE study = ?)";
                sqlx::query(&format!("DELETE FROM {t} {of_study}"))
                    .bind(name)
                    .execute(&mut *c)
                    .await?;
            }
            let runs = sqlx::query("DELETE FROM runs WHERE experiment = ?")
                .bind(name)
                .execute(&mut *c)
                .await?
                .rows_affected();
            sqlx::query("DELETE FROM experiments WHERE name = ?")
                .bind(name)
                .execute(&mut *c)
                .await?;
            Ok(runs)
        }
        .await;
        end_transaction(c, result).await
    }

    /// Records one event of a study's participant, in its own transaction. The same event
    /// again is a no-op; one that contradicts what is recorded (another consent under the run,
    /// another answer to a question, another ending) is refused with the reason, and nothing
    /// recorded is changed. An answer or an ending needs the participant's consent first.
    pub async fn record_participant(
        &mut self,
        r: &tutelage_schemas::ParticipantRecord,
    ) -> Result<Result<(), String>, StoreError> {
        use tutelage_schemas::ParticipantEvent as E;
        let c = &mut self.conn;
        sqlx::query("BEGIN IMMEDIATE").execute(&mut *c).await?;
        let run = r.run.as_str();
        let at = r.at_us as i64;
        let result: Result<Result<(), String>, sqlx::Error> = async {
            let consented: Option<(String, String, Option<String>, String)> = sqlx::query_as(
                "SELECT study, condition, participant, consent_sha256 FROM participants WHERE run_id = ?",
            )
            .bind(run)
            .fetch_optional(&mut *c)
            .await?;
            Ok(match (&r.event, consented) {
                (E::Consented { participant, consent_sha256, token_sha256 }, None) => {
                    sqlx::query("INSERT INTO participants (run_id, study, condition, participant, consent_sha256, consented_us, token_sha256) VALUES (?, ?, ?, ?, ?, ?, ?)")
                        .bind(run).bind(&r.study).bind(&r.condition).bind(participant).bind(consent_sha256).bind(at).bind(token_sha256)
                        .execute(&mut *c).await?;
                    Ok(())
                }
                (E::Consented { participant, consent_sha256, .. }, Some(k)) => {
                    if (k.0.as_str(), k.1.as_str(), k.2.as_ref(), k.3.as_str())
                        == (r.study.as_str(), r.condition.as_str(), participant.as_ref(), consent_sha256.as_str())
                    {
                        Ok(())
                    } else {
                        Err(format!("run {run} already has another participant's consent; nothing was changed"))
                    }
                }
                (_, None) => Err(format!("run {run} has no recorded consent: nothing else of its participant is recorded")),
                (E::Answered { question, answer }, Some(_)) => {
                    let had: Option<(String,)> = sqlx::query_as("SELECT answer FROM answers WHERE run_id = ? AND question = ?")
                        .bind(run).bind(question).fetch_optional(&mut *c).await?;
                    match had {
                        None => {
                            sqlx::query("INSERT INTO answers (run_id, question, answer, answered_us) VALUES (?, ?, ?, ?)")
                                .bind(run).bind(question).bind(answer).bind(at)
                                .execute(&mut *c).await?;
                            Ok(())
                        }
                        Some((a,)) if &a == answer => Ok(()),
                        Some(_) => Err(format!("question {question:?} of run {run} is already answered otherwise; the first answer is kept")),
                    }
                }
                (E::TimeUp, Some(_)) => {
                    sqlx::query("UPDATE participants SET time_up_us = ? WHERE run_id = ? AND time_up_us IS NULL")
                        .bind(at).bind(run).execute(&mut *c).await?;
                    Ok(())
                }
                (E::Ended { how, completion_code }, Some(_)) => {
                    let had: (Option<String>, Option<String>) = sqlx::query_as("SELECT ended, completion_code FROM participants WHERE run_id = ?")
                        .bind(run).fetch_one(&mut *c).await?;
                    match had {
                        (None, _) => {
                            sqlx::query("UPDATE participants SET ended = ?, ended_us = ?, completion_code = ? WHERE run_id = ?")
                                .bind(how).bind(at).bind(completion_code).bind(run)
                                .execute(&mut *c).await?;
                            Ok(())
                        }
                        (Some(h), code) if &h == how && &code == completion_code => Ok(()),
                        (Some(h), _) => Err(format!("the participant of run {run} already ended ({h}); that is kept")),
                    }
                }
            })
        }
        .await;
        end_transaction(c, result).await
    }

    pub fn connection(&mut self) -> &mut SqliteConnection {
        &mut self.conn
    }

    pub async fn close(self) -> Result<(), StoreError> {
        self.conn.close().await?;
        Ok(())
    }
}

type Binder<'r, R> =
    &'r (dyn Fn(&mut sqlx::query_builder::Separated<'_, 'r, Sqlite, &'static str>, &'r R) + Sync);

/// One table's idempotent insert: `columns` in order, of which `key` is the primary key and
/// `content` what makes two rows the same row: what the row says, not when it was said. The
/// times a message was sent, decided or received (`decided_us`, `sent_us`, `received_us`) are
/// left out: an attempt played again from its seed (a run cut by an interruption and submitted
/// again) says the same at other times, and its rows are the same rows.
struct Table {
    name: &'static str,
    columns: &'static str,
    content: &'static [&'static str],
}

const STEPS: Table = Table {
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
const EPISODES: Table = Table {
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
const FEEDBACK: Table = Table {
    name: "feedback",
    columns: "run_id, source, seq, step, reward, guidance, end_training, sent_us, received_us",
    content: &[
        "run_id",
        "source",
        "seq",
        "step",
        "reward",
        "guidance",
        "end_training",
    ],
};
const CREDITS: Table = Table {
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
const CHANGES: Table = Table {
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
struct Segment<'a> {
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
struct Bulk<'r> {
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
async fn insert_idempotent<'r>(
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
fn row_run(r: &Row) -> &tutelage_schemas::RunId {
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
const RUN_IDENTITY: &str = "experiment || '|' || condition || '|' || strategy || '|' || strategy_params || '|' || \
     environment || '|' || environment_params || '|' || learner || '|' || learner_params || '|' || \
     teacher_model || '|' || teacher_params || '|' || teacher_index || '|' || seed || '|' || pacing || '|' || \
     COALESCE(wait_ms, '') || '|' || credit_rule || '|' || max_training_actions || '|' || max_test_actions";

fn run_identity(s: &tutelage_schemas::RunSpec) -> String {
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
async fn end_transaction<T>(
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
trait BindInstances<'q> {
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
async fn write_run(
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
                 pacing, wait_ms, credit_rule, max_training_actions, max_test_actions, status, started_us, \
                 environment_instance, learner_instance, teacher_instance, recorder_instance, goal, attempt) \
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 'running', ?, ?, ?, ?, ?, ?, ?)",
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
async fn write_finished(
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
async fn write_segment(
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
                                .push_bind(*received_us as i64);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A new, empty Tutelage database of this test process named `name`, and its path.
    async fn fresh(name: &str) -> (SqliteStore, std::path::PathBuf) {
        let dir = std::env::temp_dir().join(format!("tutelage-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(format!("{name}.db"));
        let _ = std::fs::remove_file(&path);
        (SqliteStore::open(&path).await.unwrap(), path)
    }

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

    /// A short session's rows, as the recorder's core makes them from the in-memory runner's
    /// messages (attempt `attempt`).
    fn session_rows(seed: u64, attempt: u32) -> Vec<Row> {
        session_rows_of("idem.undo.t000.r0", seed, attempt)
    }

    fn session_rows_of(run: &str, seed: u64, attempt: u32) -> Vec<Row> {
        use tutelage_schemas::spec::{PluginSpec, SessionProtocol};
        let named = PluginSpec::named;
        let mut spec = tutelage_schemas::RunSpec::lone(
            run,
            named("kitchen"),
            named("q-learning"),
            named("undo"),
            named("oracle"),
        );
        spec.seed = seed;
        spec.protocol = SessionProtocol {
            max_training_actions: 80,
            max_test_actions: 20,
            ..Default::default()
        };
        let msgs = tutelage_sim::runner::messages(&spec).unwrap();
        let assignment = tutelage_schemas::Assignment {
            attempt,
            environment: "e".into(),
            learner: "l".into(),
            teacher: "t".into(),
            recorder: "r".into(),
            resume: None,
        };
        let mut core = tutelage_recorder::RecorderCore::new();
        let mut rows = core.start(&spec, Some(&assignment), 1).unwrap();
        for m in &msgs {
            rows.extend(core.logged(m, 2));
        }
        rows.extend(core.poll(3).0);
        rows
    }

    /// `rows` with step 5 saying another state: a forged or corrupted delivery.
    fn with_step_5_changed(rows: &[Row]) -> Vec<Row> {
        let mut forged = rows.to_vec();
        for r in forged.iter_mut() {
            if let Row::Step { step, .. } = r {
                if step.step == 5 {
                    step.state = tutelage_schemas::StateIndex(step.state.0 + 1);
                }
            }
        }
        forged
    }

    async fn counts(s: &mut SqliteStore) -> Vec<i64> {
        let mut v = Vec::new();
        for t in [
            "steps", "feedback", "credits", "episodes", "sessions", "runs", "rejected",
        ] {
            let n: i64 = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM {t}"))
                .fetch_one(s.connection())
                .await
                .unwrap();
            v.push(n);
        }
        v
    }

    /// The same rows delivered twice change nothing; a different row under a recorded key is
    /// refused, reported and kept in `rejected`, and the recorded row stays; a later attempt's
    /// `Run` row replaces the earlier attempt's rows in its transaction.
    /// A study participant's records: the same again is a no-op, a contradicting one is
    /// refused and changes nothing, and nothing is recorded before the consent.
    #[tokio::test]
    async fn participant_records_are_idempotent_and_never_overwritten() {
        use tutelage_schemas::{ParticipantEvent as E, ParticipantRecord, RunId};
        let (mut store, _) = fresh("part").await;
        let rec = |run: &str, event: E| ParticipantRecord {
            run: RunId::new(run).unwrap(),
            study: "s".into(),
            condition: "undo".into(),
            event,
            at_us: 7,
        };
        let consent = |who: &str| E::Consented {
            participant: Some(who.into()),
            consent_sha256: "a".repeat(64),
            token_sha256: "b".repeat(64),
        };
        let answer = |a: &str| E::Answered {
            question: "q".into(),
            answer: a.into(),
        };
        let mut put = async |r: ParticipantRecord| store.record_participant(&r).await.unwrap();
        assert!(
            put(rec("s.undo.p000.s1", answer("5"))).await.is_err(),
            "an answer before consent"
        );
        assert_eq!(put(rec("s.undo.p000.s1", consent("P1"))).await, Ok(()));
        assert_eq!(
            put(rec("s.undo.p000.s1", consent("P1"))).await,
            Ok(()),
            "the same consent again"
        );
        assert!(
            put(rec("s.undo.p000.s1", consent("P2"))).await.is_err(),
            "another participant's"
        );
        assert_eq!(put(rec("s.undo.p000.s1", answer("5"))).await, Ok(()));
        assert_eq!(put(rec("s.undo.p000.s1", answer("5"))).await, Ok(()));
        assert!(
            put(rec("s.undo.p000.s1", answer("2"))).await.is_err(),
            "another answer"
        );
        let ended = |how: &str| E::Ended {
            how: how.into(),
            completion_code: None,
        };
        assert_eq!(put(rec("s.undo.p000.s1", ended("completed"))).await, Ok(()));
        assert!(put(rec("s.undo.p000.s1", ended("abandoned")))
            .await
            .is_err());
        let row: (String, String, String) = sqlx::query_as(
            "SELECT p.participant, a.answer, p.ended FROM participants p JOIN answers a USING (run_id)",
        )
        .fetch_one(store.connection())
        .await
        .unwrap();
        assert_eq!(
            row,
            ("P1".into(), "5".into(), "completed".into()),
            "the first of each is kept"
        );
    }

    #[tokio::test]
    async fn the_same_row_twice_is_a_no_op_and_a_different_row_is_refused_never_replaces() {
        let (mut store, path) = fresh("idem").await;
        let dir = path.parent().unwrap().to_owned();
        let rows = session_rows(3, 1);
        assert!(store
            .write(rows.clone())
            .await
            .unwrap()
            .conflicts
            .is_empty());
        let first = counts(&mut store).await;
        assert!(first[0] > 80 && first[4] == 1, "{first:?}");
        let steps_before: Vec<(i64, Option<i64>)> =
            sqlx::query_as("SELECT step, action FROM steps ORDER BY step")
                .fetch_all(store.connection())
                .await
                .unwrap();
        // Again, all of it: a recorder that recovered the run from the services' logs.
        assert!(store
            .write(rows.clone())
            .await
            .unwrap()
            .conflicts
            .is_empty());
        assert_eq!(
            counts(&mut store).await,
            first,
            "a second delivery changed the tables"
        );
        // The same session with one step that differs (a forged or corrupted delivery): that
        // row is refused, and the rest of the delivery is left out.
        let forged = with_step_5_changed(&rows);
        let w = store.write(forged).await.unwrap();
        assert!(
            w.conflicts
                .iter()
                .any(|k| k.table == "steps" && k.rows == 1),
            "{:?}",
            w.conflicts
        );
        let after = counts(&mut store).await;
        assert_eq!(after[..6], first[..6], "a conflicting row was written");
        assert!(after[6] > 0, "the refusals are not in `rejected`");
        // Another session under the same run id and attempt (another seed): its `Run` row is
        // refused, and nothing of it is written.
        let other = session_rows(4, 1);
        let w = store.write(other).await.unwrap();
        assert!(
            w.conflicts.iter().any(|k| k.table == "runs"),
            "{:?}",
            w.conflicts
        );
        assert!(w.skipped > 80, "{w:?}");
        assert_eq!(
            counts(&mut store).await[..6],
            first[..6],
            "another session's rows were mixed in"
        );
        let steps_after: Vec<(i64, Option<i64>)> =
            sqlx::query_as("SELECT step, action FROM steps ORDER BY step")
                .fetch_all(store.connection())
                .await
                .unwrap();
        assert_eq!(steps_before, steps_after, "a recorded row was replaced");
        // Attempt 2 of the run; one step that differs stands for anything the retry did
        // differently from the first attempt. It is accepted, and only its rows remain.
        let mut retry = session_rows(3, 2);
        for r in retry.iter_mut() {
            if let Row::Step { step, .. } = r {
                if step.step == 7 {
                    step.state = tutelage_schemas::StateIndex(step.state.0 + 1);
                }
            }
        }
        let w = store.write(retry.clone()).await.unwrap();
        assert!(w.conflicts.is_empty() && w.skipped == 0, "{w:?}");
        let (attempt, status): (i64, String) = sqlx::query_as("SELECT attempt, status FROM runs")
            .fetch_one(store.connection())
            .await
            .unwrap();
        assert_eq!((attempt, status.as_str()), (2, "complete"));
        let attempts: Vec<(i64, String)> =
            sqlx::query_as("SELECT attempt, status FROM attempts ORDER BY attempt")
                .fetch_all(store.connection())
                .await
                .unwrap();
        assert_eq!(
            attempts,
            [(1, "complete".to_owned()), (2, "complete".to_owned())]
        );
        let fresh_path = dir.join("fresh.db");
        let _ = std::fs::remove_file(&fresh_path);
        let mut fresh = SqliteStore::open(&fresh_path).await.unwrap();
        fresh.write(retry).await.unwrap();
        let retried: Vec<(i64, Option<i64>)> =
            sqlx::query_as("SELECT step, action FROM steps ORDER BY step")
                .fetch_all(store.connection())
                .await
                .unwrap();
        let clean: Vec<(i64, Option<i64>)> =
            sqlx::query_as("SELECT step, action FROM steps ORDER BY step")
                .fetch_all(fresh.connection())
                .await
                .unwrap();
        assert_eq!(retried, clean, "rows of attempt 1 mixed with attempt 2's");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// One transaction holding a run's first attempt, another run's rows in between, and the
    /// first run's second attempt (a recorder behind, whose batch spans a retry): the first run
    /// ends with exactly the second attempt's rows, the other with all of its own, as if each
    /// had been written alone.
    #[tokio::test]
    async fn a_retry_inside_one_batch_replaces_only_its_own_runs_earlier_rows() {
        let steps_of = |rows: &[Row], run: &str| -> Vec<(u64, u32)> {
            rows.iter()
                .filter_map(|r| match r {
                    Row::Step { run: r, step, .. } if r.as_str() == run => {
                        Some((step.step, step.state.0))
                    }
                    _ => None,
                })
                .collect()
        };
        let (x, y) = ("batch.undo.t000.r0", "batch.undo.t001.r0");
        let first = session_rows_of(x, 3, 1);
        let other = session_rows_of(y, 5, 1);
        let mut retry = session_rows_of(x, 3, 2);
        for r in retry.iter_mut() {
            if let Row::Step { step, .. } = r {
                if step.step == 7 {
                    step.state = tutelage_schemas::StateIndex(step.state.0 + 1);
                }
            }
        }
        // The two runs' rows interleaved, as concurrent runs' rows arrive, then the retry.
        let mut batch = Vec::new();
        let (mut a, mut b) = (first.iter(), other.iter());
        loop {
            match (a.next(), b.next()) {
                (None, None) => break,
                (p, q) => batch.extend(p.into_iter().chain(q).cloned()),
            }
        }
        batch.extend(retry.iter().cloned());
        let (mut store, path) = fresh("batch").await;
        let w = store.write(batch).await.unwrap();
        assert!(w.conflicts.is_empty() && w.skipped == 0, "{w:?}");
        for (run, expected) in [(x, steps_of(&retry, x)), (y, steps_of(&other, y))] {
            let recorded: Vec<(i64, i64)> =
                sqlx::query_as("SELECT step, state FROM steps WHERE run_id = ? ORDER BY step")
                    .bind(run)
                    .fetch_all(store.connection())
                    .await
                    .unwrap();
            let expected: Vec<(i64, i64)> = expected
                .iter()
                .map(|&(k, s)| (k as i64, i64::from(s)))
                .collect();
            assert_eq!(recorded, expected, "the steps of {run}");
        }
        let attempts: Vec<(String, i64, String)> =
            sqlx::query_as("SELECT run_id, attempt, status FROM attempts ORDER BY run_id, attempt")
                .fetch_all(store.connection())
                .await
                .unwrap();
        let a = |r: &str, n: i64| (r.to_owned(), n, "complete".to_owned());
        assert_eq!(attempts, [a(x, 1), a(x, 2), a(y, 1)]);
        let _ = std::fs::remove_dir_all(path.parent().unwrap());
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
    /// A re-run of a run cut short by an interruption says the same at other times: its rows,
    /// whose times differ, are the same rows (a no-op, no refusal). A run with a refused row is
    /// never written `complete`: its recorder's "complete" becomes a gap that says why, and the
    /// writer is told so that it announces that. Issue: the re-run's rows refused for their
    /// timestamps and the cut run recorded `complete` with a tenth of its steps.
    #[tokio::test]
    async fn timestamps_do_not_make_rows_differ_and_a_run_with_refused_rows_is_never_complete() {
        let (mut store, _path) = fresh("retimed").await;
        let rows = session_rows(3, 1);
        // The first 30 steps, as a run cut short leaves them.
        let cut: Vec<Row> = rows
            .iter()
            .filter(|r| match r {
                Row::Step { step, .. } => step.step < 30,
                Row::Run { .. } | Row::Experiment { .. } => true,
                _ => false,
            })
            .cloned()
            .collect();
        assert!(store.write(cut).await.unwrap().conflicts.is_empty());
        let mut again = rows.clone();
        for r in again.iter_mut() {
            match r {
                Row::Step { step, .. } => step.decided_us += 1_000_000,
                Row::Feedback {
                    feedback,
                    received_us,
                    ..
                } => {
                    feedback.sent_at_us += 1_000_000;
                    *received_us += 1_000_000;
                }
                _ => {}
            }
        }
        let w = store.write(again).await.unwrap();
        assert!(w.conflicts.is_empty(), "{:?}", w.conflicts);
        assert!(w.not_whole.is_empty());
        let (status, steps): (String, i64) =
            sqlx::query_as("SELECT status, (SELECT COUNT(*) FROM steps) FROM runs")
                .fetch_one(store.connection())
                .await
                .unwrap();
        let whole = rows
            .iter()
            .filter(|r| matches!(r, Row::Step { .. }))
            .count();
        assert_eq!((status.as_str(), steps), ("complete", whole as i64));

        // Another run whose re-delivery says something else at one step: refused, and however
        // its recorder ends it, the file says it is not whole.
        let (mut store, _path) = fresh("not-whole").await;
        let rows = session_rows(3, 1);
        let head: Vec<Row> = rows
            .iter()
            .filter(|r| !matches!(r, Row::Finished { .. }))
            .cloned()
            .collect();
        store.write(head).await.unwrap();
        let forged = with_step_5_changed(&rows);
        let w = store.write(forged).await.unwrap();
        assert!(!w.conflicts.is_empty());
        assert_eq!(w.not_whole, vec!["idem.undo.t000.r0".to_owned()]);
        let (status, gap): (String, Option<String>) =
            sqlx::query_as("SELECT status, gap FROM runs")
                .fetch_one(store.connection())
                .await
                .unwrap();
        assert_eq!(status, "gap");
        assert_eq!(gap.as_deref(), Some(NOT_WHOLE));
        let sessions: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM sessions")
            .fetch_one(store.connection())
            .await
            .unwrap();
        assert_eq!(sessions, 0, "a run that is not whole has no measures");
    }

    /// One database has one writer: a second store on the same file is refused with why, and
    /// the file can be opened again once the first is closed.
    #[tokio::test]
    async fn a_second_writer_of_one_database_is_refused() {
        let (store, path) = fresh("one-writer").await;
        let second = SqliteStore::open(&path).await;
        assert!(
            matches!(&second, Err(StoreError::Taken(p)) if *p == path),
            "{:?}",
            second.err()
        );
        let text = second.err().unwrap().to_string();
        assert!(text.contains("one database has one writer"), "{text}");
        store.close().await.unwrap();
        SqliteStore::open(&path)
            .await
            .unwrap()
            .close()
            .await
            .unwrap();
    }
    /// The analysis reads this binary's views, not the file's: a view doctored in the file
    /// changes nothing of what a reading connection sees. A file with a migration this binary
    /// does not know (written by a newer version) is refused.
    #[tokio::test]
    async fn the_analysis_reads_its_own_views_and_refuses_a_newer_schema() {
        let (mut store, path) = fresh("doctored").await;
        store.write(session_rows(3, 1)).await.unwrap();
        let honest: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM session_measures")
            .fetch_one(store.connection())
            .await
            .unwrap();
        assert_eq!(honest, 1);
        sqlx::query("DROP VIEW run_refusals")
            .execute(store.connection())
            .await
            .unwrap();
        sqlx::query(
            "CREATE VIEW run_refusals AS SELECT 'idem.undo.t000.r0' AS run_id, 999 AS refused, \
             0 AS first_us, 0 AS last_us, 'forged' AS a_reason",
        )
        .execute(store.connection())
        .await
        .unwrap();
        store.close().await.unwrap();
        let mut c = open_read_only(&path).await.unwrap();
        let refusals: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM run_refusals")
            .fetch_one(&mut c)
            .await
            .unwrap();
        assert_eq!(refusals, 0, "the file's doctored view was read");
        let measured: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM session_measures")
            .fetch_one(&mut c)
            .await
            .unwrap();
        assert_eq!(measured, 1);
        drop(c);
        // A migration of a newer Tutelage.
        let mut w = writable(&path).connect().await.unwrap();
        sqlx::query(
            "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time) \
             VALUES (9999, 'from the future', 1, x'00', 0)",
        )
        .execute(&mut w)
        .await
        .unwrap();
        w.close().await.unwrap();
        let e = open_read_only(&path).await.unwrap_err().to_string();
        assert!(
            e.contains("migration 9999 is unknown to this Tutelage"),
            "{e}"
        );
    }
}
