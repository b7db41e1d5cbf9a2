//! The recorder service: every message of its runs into SQLite.
//!
//! It does not subscribe to the messages of a step: each service sends it, every few
//! milliseconds, a [`LogBatch`] of what it published (its `log` key), so the recorder is never
//! one more destination on a step's critical path. What a person sends comes from outside the
//! services, so for a run with a human teacher it also subscribes to that run's feedback.
//!
//! The Zenoh callback only copies bytes into a channel. This task decodes and folds messages
//! into the [`RecorderCore`]; the rows it returns go to one writer task, which writes them in
//! batches (one `BEGIN IMMEDIATE` transaction of multi-row `INSERT`s each). A run is complete
//! when its record is gap-free and every service has ended its log; it is announced on its
//! status key once the transaction holding its last rows has committed, so that whoever waits
//! for "complete" finds the whole run in the database. The recorder answers "is run R
//! complete?" on its queryable, with the same meaning. On SIGINT or SIGTERM it stops taking
//! messages, writes what it has and closes the database.

use super::{unknown, Runs, Started, Whose};
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Duration;
use tokio::sync::mpsc;
use tracing::{error, info, info_span, Instrument};
use tutelage_bus::{now_us, Bus, BusError, Raw};
use tutelage_recorder::{RecorderCore, Row};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::validate::Invalid;
use tutelage_schemas::{
    codec, Control, ControlMsg, LogBatch, ParticipantRecord, RunId, RunState, RunStatus, Service,
};
use tutelage_store::{SqliteStore, Store, StoreError};

#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The writer could not commit (the file locked by another program for longer than the
    /// busy timeout, a full disk, an I/O error): the recorder withdraws, so that the submitter
    /// hands its runs to a live recorder, which gets them from the services' kept logs.
    #[error("the database {} cannot be written ({cause}): this recorder withdraws; its runs go to another recorder (or to this one, started again)", db.display())]
    Write { db: PathBuf, cause: StoreError },
}

/// The largest batch the writer takes at once.
const BATCH: usize = 20_000;
/// How long the writer gathers rows before a transaction: one transaction per message would
/// cost more CPU than the messages themselves.
const GATHER: Duration = Duration::from_millis(20);

/// How often the inbound messages are taken off their channel, all at once: the recorder is
/// off every step's critical path, and a task woken for each message takes a core's share from
/// the services that are on it.
const DRAIN: Duration = Duration::from_millis(5);

/// What the writer is sent: rows, and the statuses of runs whose last rows are among them (or
/// in earlier sends), to be announced once those rows are committed.
pub struct ToWrite {
    rows: Vec<Row>,
    statuses: Vec<RunStatus>,
    /// A study's records of its participants, each answered once it is committed (or refused).
    participants: Vec<(ParticipantRecord, zenoh::query::Query)>,
}

impl ToWrite {
    fn rows(rows: Vec<Row>, statuses: Vec<RunStatus>) -> Self {
        ToWrite {
            rows,
            statuses,
            participants: Vec::new(),
        }
    }
}

/// Writes rows as they come, in batches, until the channel closes; then closes the database.
/// A writer that waited for rows sleeps for [`GATHER`] after the first of them and then takes
/// whatever has arrived: a task that woke for every message would spend more on waking than on
/// writing. With a backlog it does not sleep (it did: a writer behind slept a third of the time,
/// `bench recorder`).
/// A run's final status is published on its status key after the transaction that holds its
/// last rows has committed, and reported on `committed` for the recorder's queryable: a run
/// is "complete" only once a query of the database would see all of it.
pub async fn writer(
    mut store: SqliteStore,
    db: PathBuf,
    mut rx: mpsc::UnboundedReceiver<ToWrite>,
    bus: Bus,
    committed: mpsc::UnboundedSender<RunId>,
) -> Result<u64, RecorderError> {
    let failed = |cause: StoreError| RecorderError::Write {
        db: db.clone(),
        cause,
    };
    let mut written = 0u64;
    let (announce, announced) = mpsc::unbounded_channel();
    let announcing = tokio::spawn(self::announce(announced, bus, committed));
    loop {
        // With a backlog, the next transaction starts at once; only a writer that had to wait
        // gathers for a while.
        let first = match rx.try_recv() {
            Ok(first) => first,
            Err(mpsc::error::TryRecvError::Disconnected) => break,
            Err(mpsc::error::TryRecvError::Empty) => match rx.recv().await {
                Some(first) => {
                    tokio::time::sleep(GATHER).await;
                    first
                }
                None => break,
            },
        };
        let ToWrite {
            mut rows,
            mut statuses,
            mut participants,
        } = first;
        while rows.len() < BATCH {
            match rx.try_recv() {
                Ok(more) => {
                    rows.extend(more.rows);
                    statuses.extend(more.statuses);
                    participants.extend(more.participants);
                }
                Err(_) => break,
            }
        }
        written += rows.len() as u64;
        let w = store.write(rows).await.map_err(failed)?;
        for k in &w.conflicts {
            error!(table = k.table, run = %k.run, rows = k.rows, "refused: {k}");
        }
        // What the file holds is what is announced: a run with refused rows is not whole.
        for s in statuses.iter_mut() {
            if w.not_whole.iter().any(|r| r == s.run.as_str()) {
                s.state = RunState::Gap {
                    missing: tutelage_store::NOT_WHOLE.into(),
                };
            }
        }
        for (record, query) in participants {
            let answer = match store.record_participant(&record).await.map_err(failed)? {
                Ok(()) => Ok(codec::encode(&true)),
                Err(why) => {
                    error!(run = %record.run, "participant record refused: {why}");
                    store
                        .write(vec![Row::Rejected {
                            key: query.key_expr().as_str().to_owned(),
                            reason: why.clone(),
                            received_us: now_us(),
                        }])
                        .await
                        .map_err(failed)?;
                    Err(why)
                }
            };
            let key = query.key_expr().as_str().to_owned();
            let _ = match answer {
                Ok(bytes) => query.reply(key, bytes).await,
                Err(why) => query.reply_err(why).await,
            };
        }
        if !statuses.is_empty() {
            let _ = announce.send(statuses);
        }
    }
    drop(announce);
    announcing.await.expect("the announcing task")?;
    store.close().await.map_err(failed)?;
    Ok(written)
}

/// Announces committed runs' statuses, in the order committed, and reports each on `committed`:
/// a task of its own, so that the writer's next transaction does not wait for the publishing
/// (a sweep's statuses took a seventh of the writer's time).
async fn announce(
    mut statuses: mpsc::UnboundedReceiver<Vec<RunStatus>>,
    bus: Bus,
    committed: mpsc::UnboundedSender<RunId>,
) -> Result<(), RecorderError> {
    while let Some(batch) = statuses.recv().await {
        for s in batch {
            match &s.state {
                RunState::Complete { .. } => info!(run = %s.run, steps = s.steps, "run complete"),
                RunState::Gap { missing } => {
                    error!(run = %s.run, missing = %missing, "run finished with a gap")
                }
                _ => {}
            }
            bus.put(&keys::run_by(&s.run, Topic::Status, &bus.instance), &s)?;
            let _ = committed.send(s.run);
        }
    }
    Ok(())
}

/// The recorder's state between messages.
struct Recorder {
    bus: Bus,
    core: RecorderCore,
    runs: Runs,
    /// Where every subscription delivers, including those declared per run.
    inbound: mpsc::UnboundedSender<Raw>,
    /// The feedback subscription of each live run whose teacher is a person: what a person
    /// sends reaches the recorder directly, as no service logs it.
    people: HashMap<RunId, zenoh::pubsub::Subscriber<()>>,
    /// A reading connection to the file: is a started run already recorded there?
    reader: sqlx::SqliteConnection,
    /// Statuses of attempts ended by an `Abort`, to announce once their rows are committed.
    ended: Vec<RunStatus>,
    /// The `Ready` still to be said again of each attempt begun here whose first log batch has
    /// not come.
    ready_again: HashMap<RunId, super::ReadyAgain>,
    /// Of the runs whose `Start` is among the messages being taken, those the file holds: only
    /// those can be recorded there for good already.
    in_file: std::collections::HashSet<String>,
    /// When to ask the services for what they kept of an attempt begun here (its run, attempt
    /// and that time), in the order begun: [`RECOVER_AFTER_US`] after its start.
    recover_at: std::collections::VecDeque<(u64, RunId, u32)>,
    /// Runs nobody started that messages came for, each given one `rejected` row.
    unknown_runs: std::collections::HashSet<RunId>,
    /// Those rows, each written only if its run is still unknown [`UNKNOWN_GRACE_US`] after its
    /// message (in the order they came): a recorder started in the middle of an experiment
    /// hears the logs of runs whose `Start` it has not heard yet, and which are handed to it a
    /// moment later; a row for each made `compare` warn of refused messages (a false alarm).
    unknown_rows: std::collections::VecDeque<(u64, RunId, Row)>,
}

/// How long a message of an unknown run waits for its run to become known before its
/// `rejected` row is written.
const UNKNOWN_GRACE_US: u64 = 10_000_000;

/// How many unknown runs the recorder writes a `rejected` row for (the first message of each);
/// messages about more are only counted.
const MAX_UNKNOWN_RUNS: usize = 10_000;

/// How long after its start a run's record is looked at: if it is not complete by then, the
/// services are asked for what they kept of its log (all of it when this recorder took over
/// from one that died). A run played and logged whole by then (a worker's) costs no query: a
/// query per run reached every process of a sweep, each answering it.
const RECOVER_AFTER_US: u64 = 250_000;

/// How long a recorder waits for the services' answers about a run's kept log.
const RECOVERY_WAIT: Duration = Duration::from_secs(5);

/// Asks the services for what they kept of `run`'s log; their answers join the inbound
/// messages as log batches (the recorder's record takes each message once, whichever way it
/// came).
async fn recover(bus: Bus, run: RunId, inbound: mpsc::UnboundedSender<Raw>) {
    let key = keys::run(&run, Topic::Log);
    // Every reply counts: Zenoh's default consolidation would keep one per key.
    let replies = match bus
        .session
        .get(&key)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(RECOVERY_WAIT)
        .await
    {
        Ok(r) => r,
        Err(e) => {
            tracing::warn!(run = %run, error = %e, "asking for the services' logs");
            return;
        }
    };
    let mut batches = 0;
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else { continue };
        batches += 1;
        let _ = inbound.send(Raw {
            key: sample.key_expr().as_str().to_owned(),
            payload: sample.payload().to_bytes().into_owned(),
            format: tutelage_schemas::codec::Format::Bincode,
            received_us: now_us(),
        });
    }
    tracing::debug!(run = %run, batches, "the services' kept logs");
}

/// Records until `shutdown` completes; then everything received is committed before it returns.
pub async fn run(
    bus: Bus,
    db: PathBuf,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), RecorderError> {
    let span = info_span!("recorder", instance = %bus.instance, db = %db.display());
    // A file grown past the process's size limit (`RLIMIT_FSIZE`) fails the write (`EFBIG`), as
    // a full disk does, instead of killing the process with `SIGXFSZ`: the writer's failure is
    // then said with its cause, and the recorder withdraws as for any other.
    // SAFETY: signal(2) with SIG_IGN, before any thread of this function writes.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
    async move {
        let mut store = SqliteStore::open(&db).await?;
        let experiments = store.experiments().await?;
        let (rows_tx, rows_rx) = mpsc::unbounded_channel::<ToWrite>();
        let (committed_tx, mut committed) = mpsc::unbounded_channel();
        let mut writer = tokio::spawn(writer(store, db.clone(), rows_rx, bus.clone(), committed_tx));
        let (tx, mut inbound) = mpsc::unbounded_channel();
        let _control = bus.subscribe_into(&keys::all_runs(Topic::Control), tx.clone()).await?;
        let _logs = bus.subscribe_into(&keys::all_runs(Topic::Log), tx.clone()).await?;
        let (qtx, mut queries) = mpsc::unbounded_channel::<zenoh::query::Query>();
        let _queryable = bus
            .session
            .declare_queryable(keys::all_status_queries())
            .callback(move |q| {
                let _ = qtx.send(q);
            })
            .await
            .map_err(BusError::from)?;
        let (ptx, mut participant_queries) = mpsc::unbounded_channel::<zenoh::query::Query>();
        let _participants = bus
            .session
            .declare_queryable(keys::all_participant_queries(&bus.instance))
            .callback(move |q| {
                let _ = ptx.send(q);
            })
            .await
            .map_err(BusError::from)?;
        let _token = bus.announce(Service::Recorder).await?;
        info!("ready");
        let reader = tutelage_store::reader(&db).await?;
        let mut r = Recorder {
            bus: bus.clone(),
            core: RecorderCore::new(),
            runs: Runs::default(),
            inbound: tx,
            people: HashMap::new(),
            reader,
            ended: Vec::new(),
            ready_again: HashMap::new(),
            in_file: Default::default(),
            recover_at: Default::default(),
            unknown_runs: Default::default(),
            unknown_rows: Default::default(),
        };
        // An experiment in the database stays bound to the plan it was run from.
        for (name, plan) in &experiments {
            r.core.know_experiment(name, plan);
        }
        let mut tick = tokio::time::interval(Duration::from_millis(50));
        let mut drain = tokio::time::interval(DRAIN);
        drain.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let stop = shutdown;
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => break,
                // The writer ends only when told to, or when the file cannot be written: then the
                // recorder withdraws at once (its token goes), saying why.
                ended = &mut writer => {
                    let e = match ended.expect("writer task") {
                        Err(e) => e,
                        Ok(_) => RecorderError::Write { db: db.clone(), cause: StoreError::Io { path: db.clone(), what: "the writer stopped".into() } },
                    };
                    error!("{e}");
                    return Err(e);
                }
                _ = tick.tick() => {
                    let (rows, statuses) = r.poll(now_us());
                    if !rows.is_empty() || !statuses.is_empty() {
                        let _ = rows_tx.send(ToWrite::rows(rows, statuses));
                    }
                }
                Some(run) = committed.recv() => {
                    r.core.committed(&run);
                    // Its status is out: the run's publishers and followed keys go.
                    bus.end_run(&run)?;
                }
                Some(q) = participant_queries.recv() => {
                    // A study's participant: written in the writer's order, answered on commit.
                    let raw = Raw {
                        key: q.key_expr().as_str().to_owned(),
                        payload: q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default(),
                        format: codec::Format::Bincode,
                        received_us: now_us(),
                    };
                    let decoded = bus
                        .try_decode::<ParticipantRecord>(&raw)
                        .and_then(|rec| {
                            let run = keys::parse_participant_query(&raw.key);
                            tutelage_schemas::validate::of_run(run.unwrap_or_default(), rec)
                        });
                    match decoded {
                        Ok(record) => {
                            let _ = rows_tx.send(ToWrite {
                                rows: Vec::new(),
                                statuses: Vec::new(),
                                participants: vec![(record, q)],
                            });
                        }
                        Err(why) => {
                            let mut rows = Vec::new();
                            r.refused(&raw, &why.to_string(), &mut rows);
                            let _ = rows_tx.send(ToWrite::rows(rows, Vec::new()));
                            let _ = q.reply_err(why.to_string()).await;
                        }
                    }
                }
                Some(q) = queries.recv() => {
                    let key = q.key_expr().as_str().to_owned();
                    let Some(run) = keys::parse_status_query(&key).and_then(|run| RunId::new(run).ok()) else {
                        continue;
                    };
                    let mut status = r.core.status(&run);
                    // A submitter about to start the run asks what the file holds of it.
                    let asked = q.payload().map(|p| Raw {
                        key: key.clone(),
                        payload: p.to_bytes().into_owned(),
                        format: codec::Format::Bincode,
                        received_us: now_us(),
                    });
                    // What the file holds is the answer unless the run is being recorded here
                    // (live, or its last rows not yet committed).
                    if let Some(ask) = asked.and_then(|raw| bus.decode::<tutelage_schemas::RecordedQuery>(&raw)) {
                        if status.state != RunState::Running {
                            status = r.from_file(&run, &ask.plan).await;
                        }
                    }
                    let _ = q.reply(key, codec::encode(&status)).await;
                }
                _ = drain.tick() => {
                    let mut rows = Vec::new();
                    let took = r.take_all(&mut inbound, &mut rows).await?;
                    r.unknown_overdue(now_us(), &mut rows);
                    let mut statuses = std::mem::take(&mut r.ended);
                    // A run whose last message just came is complete now, not at the next tick.
                    if took {
                        let (more, done) = r.poll(now_us());
                        rows.extend(more);
                        statuses.extend(done);
                    }
                    if !rows.is_empty() || !statuses.is_empty() {
                        let _ = rows_tx.send(ToWrite::rows(rows, statuses));
                    }
                }
            }
        }
        info!(live = r.core.live_runs(), "stopping: writing what has arrived");
        let mut rows = Vec::new();
        r.take_all(&mut inbound, &mut rows).await?;
        // No more waiting: every message of an unknown run is judged by what is known now.
        r.unknown_overdue(u64::MAX, &mut rows);
        let (more, mut statuses) = r.core.poll(now_us());
        rows.extend(more);
        statuses.append(&mut r.ended);
        let _ = rows_tx.send(ToWrite::rows(rows, statuses));
        drop(rows_tx);
        let written = writer.await.expect("writer task")?;
        info!(rows = written, "database closed");
        bus.report();
        Ok(())
    }
    .instrument(span)
    .await
}

impl Recorder {
    /// Takes every message that has arrived; whether there was any.
    async fn take_all(
        &mut self,
        inbound: &mut mpsc::UnboundedReceiver<Raw>,
        rows: &mut Vec<Row>,
    ) -> Result<bool, BusError> {
        let mut taken = Vec::new();
        while let Ok(raw) = inbound.try_recv() {
            taken.push(raw);
        }
        self.look_up_starts(&taken).await;
        for raw in &taken {
            self.take(raw, rows).await?;
        }
        Ok(!taken.is_empty())
    }

    /// Finds which of the runs with a control message among `taken` the file holds, in one
    /// query, for [`Recorder::begin`]. On a failed read every one is looked up on its own.
    async fn look_up_starts(&mut self, taken: &[Raw]) {
        let runs: Vec<&str> = taken
            .iter()
            .filter_map(|raw| keys::parse_run_key(&raw.key))
            .filter(|k| k.topic == Topic::Control)
            .map(|k| k.run)
            .collect();
        if runs.is_empty() {
            return;
        }
        self.in_file = match tutelage_store::known(&mut self.reader, &runs).await {
            Ok(found) => found,
            Err(e) => {
                tracing::warn!(error = %e, "reading which runs the file holds");
                runs.iter().map(|r| r.to_string()).collect()
            }
        };
    }

    /// The `rejected` rows of messages about unknown runs whose grace is over: for a run still
    /// unknown, as it was; for a run started here meanwhile, only a message from an instance its
    /// assignment does not name (a forger's, refused as such); a run another recorder records
    /// is not this one's to judge.
    fn unknown_overdue(&mut self, now: u64, rows: &mut Vec<Row>) {
        while self.unknown_rows.front().is_some_and(|(at, ..)| *at <= now) {
            let (_, run, row) = self.unknown_rows.pop_front().expect("a front");
            if let Whose::Unknown = self.runs.whose(&run, self.core.knows(&run)) {
                rows.push(row);
                continue;
            }
            let (
                Some(a),
                Row::Rejected {
                    key, received_us, ..
                },
            ) = (self.runs.assignment(&run), &row)
            else {
                continue;
            };
            if keys::parse_run_key(key).is_some_and(|k| !k.from_assigned(a)) {
                rows.push(Row::Rejected {
                    reason: super::not_assigned(key, a).to_string(),
                    key: key.clone(),
                    received_us: *received_us,
                });
            }
        }
    }

    /// The runs that can be completed now, and the queries of kept logs that are due: the
    /// rows to write and the statuses to announce once they are committed.
    fn poll(&mut self, now: u64) -> (Vec<Row>, Vec<RunStatus>) {
        let (rows, statuses) = self.core.poll(now);
        for s in &statuses {
            self.runs.finish(&s.run);
            self.people.remove(&s.run);
            if let Some(again) = self.ready_again.remove(&s.run) {
                again.stop();
            }
        }
        // A finished session still not whole: ask the services again for what they kept (a
        // tail lost on the way, a log batch that never came).
        for (run, attempt) in self.core.overdue(now) {
            tracing::info!(run = %run, attempt, "finished but not whole: asking the services for their kept logs again");
            tokio::spawn(recover(self.bus.clone(), run, self.inbound.clone()));
        }
        while self.recover_at.front().is_some_and(|(at, ..)| *at <= now) {
            let (_, run, attempt) = self.recover_at.pop_front().expect("a front");
            // Still being recorded, as that attempt, and not complete: ask.
            if self.core.attempt(&run) == Some(attempt) {
                tokio::spawn(recover(self.bus.clone(), run, self.inbound.clone()));
            }
        }
        (rows, statuses)
    }

    /// Folds one inbound message into the core, appending the rows it yields to `rows` (a bad
    /// message becomes a `Rejected` row). A `Start` for this instance is answered with `Ready`.
    async fn take(&mut self, raw: &Raw, rows: &mut Vec<Row>) -> Result<(), BusError> {
        let bus = &self.bus;
        let Some(key) = keys::parse_run_key(&raw.key) else {
            return Ok(());
        };
        let topic = key.topic;
        let Ok(run) = RunId::new(key.run) else {
            return Ok(());
        };
        let now = raw.received_us;
        if topic == Topic::Control {
            let msg = match bus.try_decode::<ControlMsg>(raw) {
                Ok(m) => m,
                Err(why) => {
                    self.refused(raw, &why.to_string(), rows);
                    return Ok(());
                }
            };
            match msg.control {
                Control::Start { spec, assignment } => {
                    if self
                        .runs
                        .start(&spec.run, &assignment, Service::Recorder, &bus.instance)
                        == Started::Begin
                    {
                        self.begin(spec, assignment, now, &raw.key, rows).await?;
                    }
                }
                Control::Abort {
                    attempt,
                    reason,
                    abandoned,
                } => {
                    // Every request is answered (after the commit of its row, if it has one).
                    let (row, answer) = self.core.abort(&run, attempt, &reason, abandoned, now);
                    if let Some(row) = row {
                        info!(run = %run, attempt, reason = %reason, abandoned, "attempt ended");
                        self.runs.abort(&run, attempt);
                        self.people.remove(&run);
                        if let Some(again) = self.ready_again.remove(&run) {
                            again.stop();
                        }
                        rows.push(row);
                    }
                    self.ended.extend(answer);
                }
                Control::SetStrategy { .. } => {}
            }
            return Ok(());
        }
        if !self.core.is_live(&run) {
            if let Whose::Unknown = self.runs.whose(&run, self.core.knows(&run)) {
                let why = unknown(&run);
                bus.reject(&raw.key, &why);
                // One `rejected` row for each of the first [`MAX_UNKNOWN_RUNS`] unknown runs
                // (its first message), then none: a flood of made-up run ids costs the file and
                // the memory a bounded amount; the bus counts every message, and its log says so.
                if self.unknown_runs.len() < MAX_UNKNOWN_RUNS
                    && self.unknown_runs.insert(run.clone())
                {
                    let mut row = Vec::with_capacity(1);
                    self.refused(raw, &why.to_string(), &mut row);
                    self.unknown_rows.extend(
                        row.into_iter()
                            .map(|r| (now + UNKNOWN_GRACE_US, run.clone(), r)),
                    );
                }
            }
            return Ok(());
        }
        // Who said it: a log only from the instances the run's assignment names (the router
        // keeps each key to its instance's user), so a batch from anyone else is refused and
        // its refusal recorded.
        if let Some(a) = self.runs.assignment(&run) {
            if !key.from_assigned(a) {
                let why = super::not_assigned(&raw.key, a);
                bus.reject(&raw.key, &why);
                self.refused(raw, &why.to_string(), rows);
                return Ok(());
            }
        }
        match topic {
            Topic::Log => {
                let batch = match bus.try_decode::<LogBatch>(raw) {
                    Ok(b) => b,
                    Err(why) => {
                        self.refused(raw, &why.to_string(), rows);
                        return Ok(());
                    }
                };
                // A batch of another attempt than the one recorded is late: its rows are not this
                // attempt's.
                if self.core.attempt(&run) != Some(batch.attempt) {
                    tracing::debug!(run = %run, attempt = batch.attempt, "a log batch of another attempt, ignored");
                    return Ok(());
                }
                // The run has begun: whoever waited for this recorder's `Ready` heard it.
                if let Some(again) = self.ready_again.remove(&run) {
                    again.stop();
                }
                for (at, m) in &batch.entries {
                    rows.extend(self.core.logged(m, *at));
                }
                if let Some(published) = batch.last {
                    self.core.log_ended(&run, batch.service, published);
                }
            }
            Topic::Person => match bus.try_decode_feedback(raw) {
                Ok(f) => rows.extend(self.core.feedback(&f, now)),
                Err(why) => self.refused(raw, &why.to_string(), rows),
            },
            _ => {}
        }
        Ok(())
    }

    /// Starts recording an attempt assigned to this instance: its rows, its keys, and a query of
    /// the services' kept logs (what they published before this recorder had the run: all of
    /// it when this recorder takes over a run from one that died).
    async fn begin(
        &mut self,
        spec: tutelage_schemas::RunSpec,
        assignment: tutelage_schemas::Assignment,
        now: u64,
        key: &str,
        rows: &mut Vec<Row>,
    ) -> Result<(), BusError> {
        // A run recorded for good is not recorded again (a `Start` replayed, a finished
        // experiment submitted again): its recorded state is the answer, and nothing is written.
        // (A person's run ended otherwise than complete may go on only as a later attempt.)
        if self.core.attempt(&spec.run).is_none() && self.in_file.contains(spec.run.as_str()) {
            let found = tutelage_store::recorded(&mut self.reader, &spec.run)
                .await
                .unwrap_or_else(|e| {
                    tracing::warn!(run = %spec.run, error = %e, "reading whether the run is recorded");
                    None
                });
            if let Some(rec) = found {
                // A person's session ended by a fault may be carried on, as a later attempt.
                let again = matches!(rec.status.state, RunState::Complete { .. })
                    || assignment.attempt <= rec.status.attempt;
                if again && (rec.plan == spec.plan || rec.plan.is_empty()) {
                    let recorded_attempt = rec.status.attempt;
                    let status = RunStatus {
                        attempt: assignment.attempt,
                        ..rec.status
                    };
                    info!(run = %spec.run, recorded_attempt, state = status.state.as_str(), "already recorded: not recorded again");
                    self.runs.finish(&spec.run);
                    self.core.recorded(status.clone());
                    self.bus.put(
                        &keys::run_by(&spec.run, Topic::Status, &self.bus.instance),
                        &status,
                    )?;
                    return Ok(());
                }
            }
        }
        let bus = &self.bus;
        match self.core.start(&spec, Some(&assignment), now) {
            Ok(started) => {
                rows.extend(started);
                // A person's feedback comes straight from the page, not in a log.
                if spec.taught_by_a_person() {
                    let key = keys::run(&spec.run, Topic::Person);
                    let sub = bus.subscribe_into(&key, self.inbound.clone()).await?;
                    self.people.insert(spec.run.clone(), sub);
                    // A session carried on: every message the person sent is in its resume,
                    // including those sent while no recorder listened (between the attempts).
                    // Those already recorded are no-ops.
                    for (f, received_us, _) in assignment.resume.iter().flat_map(|r| &r.feedback) {
                        rows.extend(self.core.feedback(f, *received_us));
                    }
                }
                let logs: Vec<Service> = spec
                    .participants()
                    .iter()
                    .copied()
                    .filter(|s| *s != Service::Recorder)
                    .collect();
                self.core.expect_logs(&spec.run, &logs);
                let again =
                    super::say_ready(bus, &spec.run, assignment.attempt, Service::Recorder)?;
                if let Some(earlier) = self.ready_again.insert(spec.run.clone(), again) {
                    earlier.stop();
                }
                self.recover_at.push_back((
                    now + RECOVER_AFTER_US,
                    spec.run.clone(),
                    assignment.attempt,
                ));
            }
            Err(e) => {
                bus.reject(key, &Invalid::Refused(e.to_string()));
                // The submitter hears it at once, and nothing is written.
                let status = self.core.status(&spec.run);
                if matches!(status.state, RunState::Refused { .. }) {
                    self.runs.finish(&spec.run);
                    bus.put(
                        &keys::run_by(&spec.run, Topic::Status, &bus.instance),
                        &status,
                    )?;
                }
            }
        }
        Ok(())
    }

    /// What the file holds of `run`, for a submitter about to start it under `plan`: its state
    /// if it is recorded for good, `Refused` if its experiment is bound to another plan here,
    /// else `Unknown` with the file's attempt (0 when the file does not hold it).
    async fn from_file(&mut self, run: &RunId, plan: &str) -> RunStatus {
        let unknown = |attempt| RunStatus {
            run: run.clone(),
            attempt,
            state: RunState::Unknown,
            steps: 0,
        };
        let found = match tutelage_store::in_file(&mut self.reader, run).await {
            Ok(found) => found,
            Err(e) => {
                tracing::warn!(run = %run, error = %e, "reading what the file holds of a run");
                return unknown(0);
            }
        };
        let Some(rec) = found else {
            return unknown(0);
        };
        if !rec.plan.is_empty() && rec.plan != plan {
            let why = tutelage_recorder::core::StartError::OtherPlan {
                name: rec.experiment.clone(),
                recorded: rec.plan.clone(),
                offered: plan.to_owned(),
            };
            return RunStatus {
                state: RunState::Refused {
                    reason: why.to_string(),
                },
                ..unknown(rec.status.attempt)
            };
        }
        if rec.for_good() {
            rec.status
        } else {
            unknown(rec.status.attempt)
        }
    }

    /// Keeps a record of a message the recorder refused (it is also counted and logged).
    fn refused(&self, raw: &Raw, reason: &str, rows: &mut Vec<Row>) {
        rows.push(Row::Rejected {
            key: raw.key.clone(),
            reason: reason.into(),
            received_us: raw.received_us,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tutelage_bus::{free_loopback_endpoint, BusConfig};

    /// Whoever hears that a run is over finds its rows in the database: the writer publishes
    /// the status after the transaction holding the rows has committed.
    #[tokio::test(flavor = "multi_thread")]
    async fn a_run_is_announced_only_after_its_rows_are_committed() {
        let dir = std::env::temp_dir().join(format!("tutelage-writer-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let db = dir.join("writer.db");
        let _ = std::fs::remove_file(&db);
        let opts = BusConfig {
            listen: vec![free_loopback_endpoint().unwrap()],
            ..Default::default()
        };
        let bus = Bus::open(&opts, "recorder-under-test").await.unwrap();
        let (_s, mut statuses) = bus.subscribe(&keys::all_runs(Topic::Status)).await.unwrap();
        let store = SqliteStore::open(&db).await.unwrap();
        let (tx, rx) = mpsc::unbounded_channel();
        let (committed_tx, mut committed) = mpsc::unbounded_channel();
        let writing = tokio::spawn(writer(store, db.clone(), rx, bus.clone(), committed_tx));

        let run = RunId::new("w.undo.t000").unwrap();
        tx.send(ToWrite::rows(
            vec![Row::Experiment {
                name: "w".into(),
                plan: String::new(),
                baseline: String::new(),
                at_us: 1,
            }],
            vec![RunStatus {
                run: run.clone(),
                attempt: 1,
                state: RunState::Gap {
                    missing: "none, a test".into(),
                },
                steps: 0,
            }],
        ))
        .unwrap();
        let raw = tokio::time::timeout(Duration::from_secs(10), statuses.recv())
            .await
            .expect("a status")
            .expect("open");
        let mut conn = sqlx::ConnectOptions::connect(&tutelage_store::options(&db).read_only(true))
            .await
            .unwrap();
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM experiments WHERE name = 'w'")
            .fetch_one(&mut conn)
            .await
            .unwrap();
        assert_eq!(n, 1, "the status of {} came before its rows", raw.key);
        assert_eq!(committed.recv().await, Some(run));
        drop(tx);
        assert_eq!(writing.await.unwrap().unwrap(), 1);
    }
}
