//! `tutelage export`: the per-session measures, the raw events and the study's participants and
//! answers as CSV files, for R, pandas or a spreadsheet, and the same tables as Parquet files,
//! for pandas, polars, R's arrow and DuckDB with the columns' types kept. Each table is one
//! query's result. The CSV has its column names as header — also when it has no row (a file
//! pandas can read) — written by the `csv` crate (every field that needs it quoted: commas,
//! quotes, line breaks). The Parquet file types each column by what it holds: whole numbers as
//! `INT64`, numbers as `DOUBLE`, anything else as text (`UTF8`), every column nullable; a column
//! with no value takes the type its table declares.

use sqlx::{Column, Executor, Row, SqliteConnection, TypeInfo, ValueRef};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("database: {0}")]
    Sql(#[from] sqlx::Error),
    #[error("writing {0}: {1}")]
    Io(PathBuf, std::io::Error),
    #[error("writing {0}: {1}")]
    Csv(PathBuf, csv::Error),
    #[error("writing {0}: {1}")]
    Parquet(PathBuf, parquet::errors::ParquetError),
}

/// The files written, and the query behind each (`?` is the experiment).
pub const FILES: &[(&str, &str)] = &[
    // `compared`: whether `compare` and `plot` count the session (a participant who did not
    // finish the study's flow taught a complete session that they leave out).
    ("sessions.csv", concat!("SELECT *, ", crate::compare::followed_the_flow!(), " AS compared FROM session_measures WHERE experiment = ? ORDER BY run_id")),
    ("steps.csv", "SELECT s.* FROM step_rewards s JOIN runs r USING (run_id) WHERE r.experiment = ? ORDER BY s.run_id, s.step"),
    ("feedback.csv", "SELECT f.*, c.step AS credited_step, c.credited_at FROM feedback f JOIN runs r USING (run_id) \
                      LEFT JOIN credits c ON c.run_id = f.run_id AND c.source = f.source AND c.feedback_seq = f.seq \
                      WHERE r.experiment = ? ORDER BY f.run_id, f.source, f.seq"),
    ("strategy_changes.csv", "SELECT s.* FROM strategy_changes s JOIN runs r USING (run_id) WHERE r.experiment = ? ORDER BY s.run_id, s.seq"),
    ("episodes.csv", "SELECT e.* FROM episodes e JOIN runs r USING (run_id) WHERE r.experiment = ? ORDER BY e.run_id, e.episode"),
    // A study's participants (their consent and how they ended; the link's secret only as its
    // hash, as the database holds it) and their answers to the questionnaire.
    ("participants.csv", "SELECT p.* FROM participants p JOIN runs r USING (run_id) WHERE r.experiment = ? ORDER BY p.run_id"),
    ("answers.csv", "SELECT a.* FROM answers a JOIN runs r USING (run_id) WHERE r.experiment = ? ORDER BY a.run_id, a.question"),
];

fn cell(row: &sqlx::sqlite::SqliteRow, i: usize) -> String {
    let raw = row.try_get_raw(i).expect("column index in range");
    if raw.is_null() {
        return String::new();
    }
    match raw.type_info().name() {
        "INTEGER" => row
            .try_get::<i64, _>(i)
            .map(|v| v.to_string())
            .unwrap_or_default(),
        "REAL" => row
            .try_get::<f64, _>(i)
            .map(|v| v.to_string())
            .unwrap_or_default(),
        _ => row.try_get::<String, _>(i).unwrap_or_default(),
    }
}

/// Writes the CSV and Parquet files of `experiment` into `dir`; returns (file, rows) for each.
pub async fn export(
    db: &mut SqliteConnection,
    experiment: &str,
    dir: &Path,
) -> Result<Vec<(PathBuf, usize)>, ExportError> {
    std::fs::create_dir_all(dir).map_err(|e| ExportError::Io(dir.to_owned(), e))?;
    let mut written = Vec::new();
    for (name, query) in FILES {
        // The header from the statement itself, so that a table with no row has one too.
        let described = (&mut *db).describe(query).await?;
        let header: Vec<String> = described
            .columns()
            .iter()
            .map(|c| c.name().to_owned())
            .collect();
        let declared: Vec<String> = described
            .columns()
            .iter()
            .map(|c| c.type_info().name().to_owned())
            .collect();
        let rows = sqlx::query(query)
            .bind(experiment)
            .fetch_all(&mut *db)
            .await?;
        let path = dir.join(name);
        let failed = |e| ExportError::Csv(path.clone(), e);
        let mut out = csv::Writer::from_path(&path).map_err(failed)?;
        out.write_record(&header).map_err(failed)?;
        for r in &rows {
            out.write_record((0..r.columns().len()).map(|i| cell(r, i)))
                .map_err(failed)?;
        }
        out.flush().map_err(|e| ExportError::Io(path.clone(), e))?;
        written.push((path, rows.len()));
        let path = dir.join(name.replace(".csv", ".parquet"));
        parquet_file(&path, &header, &declared, &rows)
            .map_err(|e| ExportError::Parquet(path.clone(), e))?;
        written.push((path, rows.len()));
    }
    Ok(written)
}

/// What a column holds, as Parquet will store it.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Int,
    Real,
    Text,
}

/// The kind of column `i`: by its values (SQLite types each value, not each column), or, with no
/// value at all, by its declared type.
fn kind(rows: &[sqlx::sqlite::SqliteRow], i: usize, declared: &str) -> Kind {
    let mut kind = None;
    for r in rows {
        let raw = r.try_get_raw(i).expect("column index in range");
        if raw.is_null() {
            continue;
        }
        let this = match raw.type_info().name() {
            "INTEGER" => Kind::Int,
            "REAL" => Kind::Real,
            _ => return Kind::Text,
        };
        kind = Some(match (kind, this) {
            (None, k) => k,
            (Some(Kind::Int), Kind::Int) => Kind::Int,
            _ => Kind::Real,
        });
    }
    kind.unwrap_or(match declared {
        "INTEGER" | "BOOLEAN" => Kind::Int,
        "REAL" => Kind::Real,
        _ => Kind::Text,
    })
}

/// Writes `rows` as one Parquet row group, each column typed by [`kind`].
fn parquet_file(
    path: &Path,
    header: &[String],
    declared: &[String],
    rows: &[sqlx::sqlite::SqliteRow],
) -> Result<(), parquet::errors::ParquetError> {
    use parquet::basic::{LogicalType, Repetition, Type as Physical};
    use parquet::column::writer::ColumnWriter;
    use parquet::data_type::ByteArray;
    use parquet::schema::types::Type;
    use std::sync::Arc;
    let kinds: Vec<Kind> = (0..header.len())
        .map(|i| kind(rows, i, &declared[i]))
        .collect();
    let fields = header
        .iter()
        .zip(&kinds)
        .map(|(name, k)| {
            let (physical, logical) = match k {
                Kind::Int => (Physical::INT64, None),
                Kind::Real => (Physical::DOUBLE, None),
                Kind::Text => (Physical::BYTE_ARRAY, Some(LogicalType::String)),
            };
            Type::primitive_type_builder(name, physical)
                .with_repetition(Repetition::OPTIONAL)
                .with_logical_type(logical)
                .build()
                .map(Arc::new)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let schema = Arc::new(
        Type::group_type_builder("tutelage")
            .with_fields(fields)
            .build()?,
    );
    let file = std::fs::File::create(path)?;
    let props = Arc::new(parquet::file::properties::WriterProperties::builder().build());
    let mut writer = parquet::file::writer::SerializedFileWriter::new(file, schema, props)?;
    let mut group = writer.next_row_group()?;
    let mut i = 0;
    while let Some(mut column) = group.next_column()? {
        // Definition levels: 1 where the row has a value, 0 for NULL.
        let present: Vec<bool> = rows
            .iter()
            .map(|r| !r.try_get_raw(i).expect("column index in range").is_null())
            .collect();
        let levels: Vec<i16> = present.iter().map(|p| i16::from(*p)).collect();
        let with_value = || {
            rows.iter()
                .zip(&present)
                .filter(|(_, p)| **p)
                .map(|(r, _)| r)
        };
        match column.untyped() {
            ColumnWriter::Int64ColumnWriter(w) => {
                let v: Vec<i64> = with_value()
                    .map(|r| r.try_get(i).unwrap_or_default())
                    .collect();
                w.write_batch(&v, Some(&levels), None)?;
            }
            ColumnWriter::DoubleColumnWriter(w) => {
                // A whole number among reals (SQLite keeps 2.0 as 2 in places) as a real.
                let v: Vec<f64> = with_value()
                    .map(|r| {
                        r.try_get::<f64, _>(i)
                            .or_else(|_| r.try_get::<i64, _>(i).map(|n| n as f64))
                            .unwrap_or(f64::NAN)
                    })
                    .collect();
                w.write_batch(&v, Some(&levels), None)?;
            }
            ColumnWriter::ByteArrayColumnWriter(w) => {
                let v: Vec<ByteArray> = with_value()
                    .map(|r| ByteArray::from(cell(r, i).into_bytes()))
                    .collect();
                w.write_batch(&v, Some(&levels), None)?;
            }
            _ => unreachable!("only the three kinds are declared"),
        }
        column.close()?;
        i += 1;
    }
    group.close()?;
    writer.close()?;
    Ok(())
}
