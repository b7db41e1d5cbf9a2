//! `tutelage environment | learner | teacher | recorder`: one service, until SIGINT or SIGTERM.

use super::bus_args::BusArgs;
use super::{close, runtime, Execute};
use crate::process::Priority;
use crate::serve;
use anyhow::Result;
use std::path::PathBuf;
use tutelage_bus::{shutdown_signal, Bus};

/// Run the environment service.
#[derive(clap::Args)]
pub struct Environment {
    #[command(flatten)]
    bus: BusArgs,
}

/// Run the learner service.
#[derive(clap::Args)]
pub struct Learner {
    #[command(flatten)]
    bus: BusArgs,
}

/// Run the teacher service (simulated teachers).
#[derive(clap::Args)]
pub struct Teacher {
    #[command(flatten)]
    bus: BusArgs,
}

/// Run a worker: it plays whole simulated runs (the three cores side by side, the in-memory
/// runner) on every core, taking them from the submitter, and gives their logs to a recorder.
#[derive(clap::Args)]
pub struct Worker {
    #[command(flatten)]
    bus: BusArgs,
    /// Runs played at once (default: the machine's cores).
    #[arg(long)]
    threads: Option<usize>,
    /// How much of the CPU the worker claims (as the recorder's `--priority`). By default
    /// nice 19: it plays runs far faster than a recorder writes them, and a recorder it
    /// starves of the CPU makes the whole sweep slower.
    #[arg(long, default_value = "low")]
    priority: Priority,
}

/// Run the recorder service, writing every run to a SQLite file.
#[derive(clap::Args)]
pub struct Recorder {
    #[command(flatten)]
    bus: BusArgs,
    #[arg(long, default_value = "tutelage.db")]
    db: PathBuf,
    /// How much of the CPU the recorder claims: `idle` (`SCHED_IDLE`), `low` (nice 19) or
    /// `normal`. It is on no step's path: by default it takes only what the services leave
    /// (see docs/performance.md), and confirms a run complete once it is
    /// written, however far behind it is. Fed by workers, it is the sweep's bottleneck:
    /// `tutelage up --workers N` starts it at `normal`.
    #[arg(long, default_value = "idle")]
    priority: Priority,
}

/// Runs one service until it is asked to stop, then closes its session.
fn service<F, Fut>(args: BusArgs, name: &'static str, body: F) -> Result<()>
where
    F: FnOnce(Bus) -> Fut,
    Fut: std::future::Future<Output = Result<()>>,
{
    runtime()?.block_on(async move {
        let config = args.config()?;
        let bus = Bus::open(&config, name).await?;
        tracing::info!(service = name, instance = %bus.instance, listen = ?config.listen, connect = ?config.connect, "joined the bus");
        body(bus.clone()).await?;
        close(&bus.session).await
    })
}

impl Execute for Environment {
    fn execute(self) -> Result<()> {
        service(self.bus, "environment", |b| async move {
            Ok(serve::environment::run(b, shutdown_signal()).await?)
        })
    }
}

impl Execute for Learner {
    fn execute(self) -> Result<()> {
        service(self.bus, "learner", |b| async move {
            Ok(serve::learner::run(b, shutdown_signal()).await?)
        })
    }
}

impl Execute for Teacher {
    fn execute(self) -> Result<()> {
        service(self.bus, "teacher", |b| async move {
            Ok(serve::teacher::run(b, shutdown_signal()).await?)
        })
    }
}

impl Execute for Worker {
    fn execute(self) -> Result<()> {
        self.priority.set()?;
        let threads = self
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
        service(self.bus, "worker", move |b| async move {
            Ok(serve::worker::run(b, threads, shutdown_signal()).await?)
        })
    }
}

impl Execute for Recorder {
    fn execute(self) -> Result<()> {
        self.priority.set()?;
        let db = self.db;
        service(self.bus, "recorder", |b| async move {
            Ok(serve::recorder::run(b, db, shutdown_signal()).await?)
        })
    }
}
