//! Several databases as one: `tutelage merge OUT IN…`, and the analysis of several files.
//!
//! A sweep spread over machines leaves one SQLite file per recorder. Merging copies every row of
//! each input into the output, table by table, in one transaction per input, and refuses the
//! whole input (nothing of it is written) if any of its rows has the key of a different row
//! already there: another experiment under the same name with another plan, another session
//! under a run id. The same row again (a file merged twice, a run recorded by two recorders) is a
//! no-op. Rows are compared without their timestamps and instance names, which say when and by
//! whom a row was recorded, not what it records.

use crate::{open_read_only, SqliteStore, StoreError};
use sqlx::{Connection, SqliteConnection};
use std::path::{Path, PathBuf};

/// The tables of a Tutelage database, in an order that keeps foreign keys satisfied: an
/// experiment, its runs and their attempts, a study's participants and their answers, each
/// attempt's rows, the refusals.
fn tables() -> impl Iterator<Item = &'static str> {
    ["experiments", "runs", "attempts", "participants", "answers"]
        .into_iter()
        .chain(crate::ATTEMPT_TABLES)
        .chain(["rejected"])
}

/// What merging one input did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Merged {
    pub input: PathBuf,
    /// Rows copied per table (rows already there are not counted).
    pub rows: Vec<(&'static str, u64)>,
}

#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("database: {0}")]
    Sql(#[from] sqlx::Error),
    #[error(
        "{input}: {rows} row(s) of table {table} have the key of a different row already merged \
         (for example {example}); nothing of {input} was merged — give one of the experiments \
         another name, or leave that file out"
    )]
    Conflict {
        input: String,
        table: &'static str,
        rows: i64,
        example: String,
    },
    #[error("{0} is the output; it cannot also be an input")]
    SelfMerge(String),
}

/// Whether a column records when or by whom, not what (left out of the comparison).
fn circumstantial(column: &str) -> bool {
    column.ends_with("_us") || column.ends_with("_instance")
}

/// Merges each of `inputs` (Tutelage databases of this schema, only read) into `out` (created
/// if missing): each input entirely or, on a conflict, not at all.
pub async fn merge(out: &Path, inputs: &[PathBuf]) -> Result<Vec<Merged>, MergeError> {
    // Every input must be ours, of this schema, and readable, before anything is merged: one
    // that is not refuses the whole command with its name and the reason (a truncated file
    // after a good one left the good one merged and the rest untried).
    for input in inputs {
        if input.canonicalize().ok() == out.canonicalize().ok() {
            return Err(MergeError::SelfMerge(input.display().to_string()));
        }
        open_read_only(input).await?.close().await?;
    }
    let mut store = SqliteStore::open(out).await?;
    let mut done = Vec::new();
    for input in inputs {
        let c = store.connection();
        sqlx::query("ATTACH DATABASE ? AS src")
            .bind(input.to_string_lossy().as_ref())
            .execute(&mut *c)
            .await?;
        let result = merge_one(c, input).await;
        sqlx::query("DETACH DATABASE src").execute(&mut *c).await?;
        done.push(result?);
    }
    store.close().await?;
    Ok(done)
}

async fn merge_one(c: &mut SqliteConnection, input: &Path) -> Result<Merged, MergeError> {
    sqlx::query("BEGIN IMMEDIATE").execute(&mut *c).await?;
    let result = copy_tables(c, input).await;
    match &result {
        Ok(_) => sqlx::query("COMMIT").execute(&mut *c).await?,
        Err(_) => sqlx::query("ROLLBACK").execute(&mut *c).await?,
    };
    result
}

async fn copy_tables(c: &mut SqliteConnection, input: &Path) -> Result<Merged, MergeError> {
    let mut rows = Vec::new();
    for table in tables() {
        let info: Vec<(String, i64)> = sqlx::query_as(&format!(
            "SELECT name, pk FROM pragma_table_info('{table}', 'main')"
        ))
        .fetch_all(&mut *c)
        .await?;
        let columns: Vec<&str> = info.iter().map(|(n, _)| n.as_str()).collect();
        let list = columns.join(", ");
        let n = if table == "rejected" {
            // No natural key: a refusal is the same refusal when all it says is the same.
            let same = ["key", "reason", "received_us"]
                .map(|k| format!("t.{k} IS v.{k}"))
                .join(" AND ");
            sqlx::query(&format!(
                "INSERT INTO main.rejected (key, reason, received_us) SELECT key, reason, received_us \
                 FROM src.rejected v WHERE NOT EXISTS (SELECT 1 FROM main.rejected t WHERE {same})"
            ))
            .execute(&mut *c)
            .await?
            .rows_affected()
        } else {
            let key: Vec<&str> = info
                .iter()
                .filter(|(_, pk)| *pk > 0)
                .map(|(n, _)| n.as_str())
                .collect();
            let on_key = key
                .iter()
                .map(|k| format!("t.{k} = v.{k}"))
                .collect::<Vec<_>>()
                .join(" AND ");
            let same = columns
                .iter()
                .filter(|k| !circumstantial(k))
                .map(|k| format!("t.{k} IS v.{k}"))
                .collect::<Vec<_>>()
                .join(" AND ");
            let (conflicts, example): (i64, Option<String>) = sqlx::query_as(&format!(
                "SELECT COUNT(*), MIN({first}) FROM src.{table} v \
                 WHERE EXISTS (SELECT 1 FROM main.{table} t WHERE {on_key}) \
                 AND NOT EXISTS (SELECT 1 FROM main.{table} t WHERE {on_key} AND {same})",
                first = format!("CAST(v.{} AS TEXT)", key[0]),
            ))
            .fetch_one(&mut *c)
            .await?;
            if conflicts > 0 {
                return Err(MergeError::Conflict {
                    input: input.display().to_string(),
                    table,
                    rows: conflicts,
                    example: example.unwrap_or_default(),
                });
            }
            sqlx::query(&format!(
                "INSERT INTO main.{table} ({list}) SELECT {list} FROM src.{table} WHERE true ON CONFLICT DO NOTHING"
            ))
            .execute(&mut *c)
            .await?
            .rows_affected()
        };
        rows.push((table, n));
    }
    Ok(Merged {
        input: input.to_owned(),
        rows,
    })
}
