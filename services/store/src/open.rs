//! Opening a Tutelage database: the connect options, the embedded migrations, the analysis's
//! read-only connection with this binary's own views, and the one-writer lock.

use crate::*;
use futures_util::future::BoxFuture;
use sqlx::error::BoxDynError;
use sqlx::migrate::{Migration, MigrationSource, MigrationType, Migrator};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqliteSynchronous};
use sqlx::{ConnectOptions, Connection, SqliteConnection};
use std::borrow::Cow;
use std::path::Path;

/// The schema's migrations in order, `(version, description, SQL)`, embedded at build time
/// (`build.rs` lists `migrations/`).
const MIGRATIONS: &[(i64, &str, &str)] = include!(concat!(env!("OUT_DIR"), "/migrations.rs"));

/// The embedded migrations as sqlx's migrator takes them: the description and the `-- no-transaction`
/// opt-out read as sqlx reads a migrations directory, so a database migrated by an earlier build
/// (sqlx's `migrate!`) has the same versions and checksums.
#[derive(Debug)]
struct Embedded;

impl<'s> MigrationSource<'s> for Embedded {
    fn resolve(self) -> BoxFuture<'s, Result<Vec<Migration>, BoxDynError>> {
        Box::pin(async {
            Ok(MIGRATIONS
                .iter()
                .map(|&(version, description, sql)| {
                    Migration::new(
                        version,
                        Cow::Borrowed(description),
                        MigrationType::Simple,
                        Cow::Borrowed(sql),
                        sql.starts_with("-- no-transaction"),
                    )
                })
                .collect())
        })
    }
}

/// The schema's migrator.
pub(crate) async fn migrator() -> Result<Migrator, StoreError> {
    Ok(Migrator::new(Embedded).await?)
}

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
    let migrator = migrator().await?;
    for m in migrator.iter() {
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
        .find(|(v, _)| migrator.iter().all(|m| m.version != *v))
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
pub(crate) async fn own_views(conn: &mut SqliteConnection) -> Result<(), StoreError> {
    let mut scratch = SqliteConnectOptions::new()
        .in_memory(true)
        .foreign_keys(false)
        .connect()
        .await?;
    // Every migration's text in one script (no await in a loop: sqlx's executor bounds then
    // keep the caller's future from being `Send` for every lifetime, which the gateway needs).
    let script: String = MIGRATIONS
        .iter()
        .map(|(_, _, sql)| format!("{sql};\n"))
        .collect();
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

/// Whether a writer could open `path` now (none holds it): what `up` asks before it starts a
/// recorder on it, so that a second `up` on one database is refused at once, with why.
pub fn no_other_writer(path: &Path) -> Result<(), StoreError> {
    writer_lock(path).map(drop)
}

/// Takes the database file for one writer: an exclusive `flock` on the file itself (SQLite's
/// own locks are `fcntl` locks, which `flock` neither takes nor disturbs), released when the
/// store closes or its process dies. Two recorders on one file would each believe it holds
/// every run it records, and each would announce "complete" of rows the other may refuse.
pub(crate) fn writer_lock(path: &Path) -> Result<std::fs::File, StoreError> {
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

/// A read-only connection beside the writer (the recorder's: is a started run in the file?),
/// without the analysis's views.
pub async fn reader(path: &Path) -> Result<SqliteConnection, StoreError> {
    Ok(options(path).read_only(true).connect().await?)
}
