//! Sessions played in this process and written to the database exactly as the recorder
//! service would write them: `tutelage simulate --db`, the fast path for large sweeps.
//!
//! The same recorder core folds the same messages, shown by the in-memory runner's hook, into
//! the same rows; only the transport is missing.

use tutelage_recorder::RecorderCore;
use tutelage_schemas::spec::PluginSpec;
use tutelage_schemas::{Observation, RunSpec};
use tutelage_sim::runner::{play, Hooks, RunError};
use tutelage_store::{SqliteStore, Store};

/// Plays every run in this process and writes them to the database at `db` exactly as the
/// recorder service would: the same core folds the same messages into the same rows.
pub async fn record(runs: &[RunSpec], db: &std::path::Path) -> Result<(), RecordError> {
    record_with(runs, db, |_, _| None).await
}

/// Like [`record`], with `swap(spec, observation)` as a hot-swap hook.
pub async fn record_with(
    runs: &[RunSpec],
    db: &std::path::Path,
    swap: impl Fn(&RunSpec, &Observation) -> Option<PluginSpec>,
) -> Result<(), RecordError> {
    let mut store = SqliteStore::open(db).await?;
    let mut core = RecorderCore::new();
    for spec in runs {
        let mut rows = core.start(spec, None, 0).map_err(|e| RunError::Recorder {
            run: spec.run.to_string(),
            reason: e.to_string(),
        })?;
        play(
            spec,
            Hooks {
                swap: Some(&mut |o| swap(spec, o)),
                observe: Some(&mut |m, at| rows.extend(core.logged(m, at))),
            },
        )?;
        rows.extend(core.poll(0).0);
        store.write(rows).await?;
    }
    store.close().await?;
    Ok(())
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Run(#[from] RunError),
    #[error(transparent)]
    Store(#[from] tutelage_store::StoreError),
}
