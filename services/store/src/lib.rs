//! Where rows go: the [`Store`] trait, and SQLite through sqlx.
//!
//! SQLite in WAL mode with `synchronous = NORMAL`; the schema in `migrations/` is applied when
//! the store opens. Each batch is one `BEGIN IMMEDIATE` transaction of multi-row `INSERT`s
//! (an immediate transaction takes the write lock up front, so a reader cannot make it fail
//! half-way with SQLITE_BUSY). [`merge`] makes one database of several.
//!
//! A module a job: `open` (the connect options, the migrations, the analysis's read-only
//! connection with this binary's views, the one-writer lock), `reads` (what the services and
//! the commands read, as named rows), `participants` (a study's records and the seats a study
//! opened again gives back), `removal` (`experiment --replace`), `writer` (the batches), `row`
//! (a named row read by its columns' names). SQL lives here and in the analysis only
//! (`tests/layout`).

pub mod merge;
mod open;
mod participants;
mod reads;
mod removal;
mod row;
mod writer;

use open::*;
pub use open::{no_other_writer, open_read_only, options, reader, writable};
pub use participants::{condition_counts, open_seats, OpenSeat};
pub use reads::*;
use row::row;
use writer::*;
pub use writer::{outcome, source, Conflict, Store, Written, NOT_WHOLE};

use sqlx::{ConnectOptions, Connection, SqliteConnection};
use std::path::Path;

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

pub struct SqliteStore {
    conn: SqliteConnection,
    /// Runs with a refused row: the rest of what is delivered for them is left out.
    refused: std::collections::HashSet<String>,
    /// The file, locked for this writer alone while the store is open ([`writer_lock`]).
    _writer: std::fs::File,
}

impl SqliteStore {
    /// Opens (creating if missing) the database at `path` and applies the migrations.
    pub async fn open(path: &Path) -> Result<Self, StoreError> {
        let lock = writer_lock(path)?;
        // Foreign keys are off while the migrations run (a migration that rebuilds a table
        // needs them off, and SQLite cannot turn them off inside a migration's transaction),
        // then checked and turned on.
        let mut conn = writable(path).foreign_keys(false).connect().await?;
        migrator().await?.run(&mut conn).await?;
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

    pub fn connection(&mut self) -> &mut SqliteConnection {
        &mut self.conn
    }

    pub async fn close(self) -> Result<(), StoreError> {
        self.conn.close().await?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tutelage_recorder::Row;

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
