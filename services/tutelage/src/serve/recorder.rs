//! The recorder service: every message of its runs into SQLite.
//!
//! The Zenoh callback only copies bytes into a channel. This task decodes and folds messages
//! into the [`RecorderCore`]; the rows it returns go to one writer task, which writes them in
//! batches (one `BEGIN IMMEDIATE` transaction of multi-row `INSERT`s each). Completed runs are
//! announced on their status key, and the recorder answers "is run R complete?" on its
//! queryable. On SIGINT or SIGTERM it stops taking messages, writes what it has and closes the
//! database.

use super::{unknown, Runs, Whose};
use crate::bus::{now_us, shutdown_signal, Bus, BusError};
use std::path::PathBuf;
use std::time::Duration;
use tokio::sync::mpsc;
use tracing::{error, info, info_span, Instrument};
use tutelage_recorder::{RecorderCore, Row, SqliteStore, Store, StoreError};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::validate::Invalid;
use tutelage_schemas::{
    codec, Control, ControlMsg, Decision, Observation, Ready, RunId, RunState, Service,
    StrategyChanged,
};

#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The largest batch the writer takes at once.
const BATCH: usize = 5_000;
/// How long the writer gathers rows before a transaction: one transaction per message would
/// cost more CPU than the messages themselves.
const GATHER: Duration = Duration::from_millis(20);

/// How often the inbound messages are taken off their channel, all at once. The recorder is
/// off every step's critical path; waking it for each message would take a core's share from
/// the services that are on it (on two cores, a third of a step's time went to such wake-ups).
const DRAIN: Duration = Duration::from_millis(5);

/// Writes rows as they come, in batches, until the channel closes; then closes the database.
/// After the first rows of a batch it sleeps for [`GATHER`] and then takes whatever has
/// arrived: a task that woke for every message would spend more on waking than on writing.
pub async fn writer(
    mut store: SqliteStore,
    mut rx: mpsc::UnboundedReceiver<Vec<Row>>,
) -> Result<u64, StoreError> {
    let mut written = 0u64;
    while let Some(mut batch) = rx.recv().await {
        tokio::time::sleep(GATHER).await;
        while batch.len() < BATCH {
            match rx.try_recv() {
                Ok(more) => batch.extend(more),
                Err(_) => break,
            }
        }
        written += batch.len() as u64;
        store.write(batch).await?;
    }
    store.close().await?;
    Ok(written)
}

pub async fn run(bus: Bus, db: PathBuf) -> Result<(), RecorderError> {
    let span = info_span!("recorder", instance = %bus.instance, db = %db.display());
    async move {
        let store = SqliteStore::open(&db).await?;
        let (rows_tx, rows_rx) = mpsc::unbounded_channel();
        let writer = tokio::spawn(writer(store, rows_rx));
        let (_all, mut inbound) = bus.subscribe(&keys::everything()).await?;
        let (qtx, mut queries) = mpsc::unbounded_channel::<zenoh::query::Query>();
        let _queryable = bus
            .session
            .declare_queryable(keys::all_status_queries())
            .callback(move |q| {
                let _ = qtx.send(q);
            })
            .await
            .map_err(BusError::from)?;
        let _token = bus.announce(Service::Recorder).await?;
        info!("ready");
        let mut core = RecorderCore::new();
        let mut runs = Runs::default();
        let mut tick = tokio::time::interval(Duration::from_millis(50));
        let mut drain = tokio::time::interval(DRAIN);
        drain.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => break,
                _ = tick.tick() => {
                    let (rows, statuses) = core.poll(now_us());
                    if !rows.is_empty() {
                        let _ = rows_tx.send(rows);
                    }
                    for s in statuses {
                        match &s.state {
                            RunState::Complete { .. } => info!(run = %s.run, steps = s.steps, "run complete"),
                            RunState::Gap { missing } => error!(run = %s.run, missing = %missing, "run finished with a gap"),
                            _ => {}
                        }
                        runs.finish(&s.run);
                        bus.put(&keys::run(&s.run, Topic::Status), &s).await?;
                    }
                }
                Some(q) = queries.recv() => {
                    let key = q.key_expr().as_str().to_owned();
                    let status = key.rsplit('/').next().and_then(|r| RunId::new(r).ok()).map(|r| core.status(&r));
                    if let Some(s) = status {
                        let _ = q.reply(key, codec::encode(&s)).await;
                    }
                }
                _ = drain.tick() => {
                    let mut rows = Vec::new();
                    while let Ok(raw) = inbound.try_recv() {
                        take(&bus, &mut core, &mut runs, &raw, &mut rows).await?;
                    }
                    if !rows.is_empty() {
                        let _ = rows_tx.send(rows);
                    }
                }
            }
        }
        info!(live = core.live_runs(), "stopping: writing what has arrived");
        let mut rows = Vec::new();
        while let Ok(raw) = inbound.try_recv() {
            take(&bus, &mut core, &mut runs, &raw, &mut rows).await?;
        }
        let _ = rows_tx.send(rows);
        let (rows, _) = core.poll(now_us());
        let _ = rows_tx.send(rows);
        drop(rows_tx);
        let written = writer.await.expect("writer task")?;
        info!(rows = written, "database closed");
        bus.report();
        Ok(())
    }
    .instrument(span)
    .await
}

/// Folds one inbound message into the core, appending the rows it yields to `rows` (a bad
/// message becomes a `Rejected` row). A `Start` for this instance is answered with `Ready`.
async fn take(
    bus: &Bus,
    core: &mut RecorderCore,
    runs: &mut Runs,
    raw: &crate::bus::Raw,
    rows: &mut Vec<Row>,
) -> Result<(), BusError> {
    let Some((run, topic)) = keys::parse_run_key(&raw.key) else {
        return Ok(());
    };
    let Ok(run) = RunId::new(run) else {
        return Ok(());
    };
    let now = raw.received_us;
    let taken = match topic {
        Topic::Control => {
            let Some(msg) = bus.decode::<ControlMsg>(raw) else {
                return Ok(());
            };
            if let Control::Start { spec, assignment } = msg.control {
                if runs.start(&spec.run, &assignment, Service::Recorder, &bus.instance) {
                    match core.start(&spec, Some(&assignment), now) {
                        Ok(started) => {
                            rows.extend(started);
                            let ready = Ready {
                                run: spec.run.clone(),
                                service: Service::Recorder,
                                instance: bus.instance.clone(),
                            };
                            bus.put(&keys::run(&spec.run, Topic::Ready), &ready).await?;
                        }
                        Err(e) => bus.reject(&raw.key, &Invalid::Refused(e.to_string())),
                    }
                }
            }
            return Ok(());
        }
        Topic::Ready | Topic::Status => return Ok(()),
        _ if !core.is_live(&run) => {
            if let Whose::Unknown = runs.whose(&run, core.knows(&run)) {
                let why = unknown(&run);
                bus.reject(&raw.key, &why);
                rows.push(Row::Rejected {
                    key: raw.key.clone(),
                    reason: why.to_string(),
                    received_us: now,
                });
            }
            return Ok(());
        }
        Topic::Obs => bus
            .decode::<Observation>(raw)
            .map(|o| core.observation(&o, now)),
        Topic::Decision => bus.decode::<Decision>(raw).map(|d| core.decision(&d)),
        Topic::Feedback => bus.decode_feedback(raw).map(|f| core.feedback(&f, now)),
        Topic::Event => bus
            .decode::<StrategyChanged>(raw)
            .map(|s| core.strategy_changed(&s, now)),
    };
    match taken {
        Some(taken) => rows.extend(taken),
        None => rows.push(Row::Rejected {
            key: raw.key.clone(),
            reason: "see the recorder's log".into(),
            received_us: now,
        }),
    }
    Ok(())
}
