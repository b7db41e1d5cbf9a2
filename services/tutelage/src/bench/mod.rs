//! `tutelage bench …`: benchmarks that start real processes and print their figures.
//!
//! - `bench bus`: rounds of a bare Zenoh ping-pong between two processes (the transport's
//!   limit), a bare relay of a step's message pattern across four processes (no work), and one
//!   lockstep run across the four service processes; then the same run in memory. The
//!   ping-pong and the relay answer in Zenoh's callbacks, as the services answer a step's
//!   messages, so that the baseline is the transport's tightest. Beside each
//!   time it prints the CPU the `tutelage` processes used per step: on two cores a thread
//!   woken for a message waits for a core, so CPU saved is latency saved, and CPU is far less
//!   disturbed than wall time by what else the machine runs.
//! - `bench recorder`: the recorder fed the log batches of 64 concurrent sessions as fast as the
//!   bus takes them, against a plain multi-row `INSERT` into SQLite measured in the same run.
//!
//! - `bench faults`: each service killed mid-experiment: the time to detect it, to retry, and
//!   the experiment's extra time.
//!
//! - `bench gateway`: many simulated participants on one study gateway: the time from a
//!   reward's send to its row committed, and from an action to the page showing it.
//!
//! - `bench sweep`: sessions per second of a sweep in memory on all cores, with workers, and
//!   through the services.
//!
//! - `bench flood`: messages about runs nobody started, and each service's memory meanwhile.
//!
//! Nothing here asserts: the machines are noisy, so the figures are printed for a person.
//!
//! One file a benchmark: `transport.rs` (the ping-pong and the bare relay), `bus.rs`
//! (`bench bus`), `recorder.rs` (`bench recorder`), `compare.rs` (`bench compare`), `faults.rs`
//! (`bench faults`); what they
//! share is here.

mod bus;
mod compare;
mod faults;
mod flood;
mod gateway;
mod python;
mod recorder;
mod sweep;
mod transport;

pub use bus::bus;
pub use compare::compare;
pub use faults::faults;
pub use flood::flood;
pub use gateway::gateway;
pub use python::python;
pub use recorder::recorder;
pub use sweep::sweep_bench;
pub use transport::{pong, relay, RelayRole};

use crate::process::exe;
use crate::up::Services;
use anyhow::{Context, Result};
use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::process::Command;
use tokio::sync::Notify;
use tutelage_bus::{free_loopback_endpoint, Bus, BusConfig};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::{RunSpec, RunState, RunStatus, Service};
use tutelage_sim::plan;
use tutelage_sim::runner::run_session;

fn bench_experiment(name: &str, teachers: u32, actions: u32) -> String {
    bench_experiment_in(name, teachers, actions, "name = \"kitchen\"")
}

/// [`bench_experiment`] in the world its `[environment]` table's body names.
fn bench_experiment_in(name: &str, teachers: u32, actions: u32, environment: &str) -> String {
    format!(
        "name = \"{name}\"\nseed = 3\nteachers = {teachers}\n[environment]\n{environment}\n[teacher]\nmodel = \"oracle\"\n\
         population = {{ goals_to_finish = [1000000, 1000000] }}\n[session]\nmax_training_actions = {actions}\nmax_test_actions = 20\n\
         [[condition]]\nname = \"undo\"\nstrategy = \"undo\"\n"
    )
}
async fn token(bus: &Bus, key: String) -> Result<zenoh::liveliness::LivelinessToken> {
    bus.session
        .liveliness()
        .declare_token(key)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
}

/// A bus that listens on a free loopback port (returned too), for the children to connect to.
async fn hub_bus(name: &'static str) -> Result<(Bus, String)> {
    let hub = free_loopback_endpoint()?;
    let bus = Bus::open(
        &BusConfig {
            listen: vec![hub.clone()],
            ..Default::default()
        },
        name,
    )
    .await?;
    Ok((bus, hub))
}

/// The four services as processes on `db`, or with `workers` the recorder and that many
/// workers (what a sweep needs), and a bus of this process connected to them, once all are up.
async fn services_and_bus(db: &Path, workers: usize) -> Result<(Services, Bus)> {
    let services = if workers > 0 {
        Services::spawn_only(None, db, true, &[Service::Recorder], workers).await?
    } else {
        Services::spawn(None, db, true).await?
    };
    let bus = Bus::open(
        &BusConfig {
            connect: vec![services.hub.clone()],
            listen: vec![free_loopback_endpoint()?],
            ..Default::default()
        },
        "bench",
    )
    .await?;
    services
        .wait_ready(&bus.session, Duration::from_secs(30))
        .await?;
    Ok((services, bus))
}

/// Waits until `n` liveliness tokens match `key`: the children are up.
async fn wait_tokens(bus: &Bus, key: &str, n: usize) -> Result<()> {
    let t0 = Instant::now();
    loop {
        let r = bus
            .session
            .liveliness()
            .get(key)
            .timeout(Duration::from_millis(300))
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut seen = 0;
        while r.recv_async().await.is_ok() {
            seen += 1;
        }
        if seen >= n {
            return Ok(());
        }
        anyhow::ensure!(
            t0.elapsed() < Duration::from_secs(20),
            "the benchmark's processes did not come up ({key})"
        );
    }
}
/// CPU time (ns) used so far by every thread of every process of this program (the processes
/// whose name is this one's: `tutelage`, or what a copy of the binary is called), from the
/// scheduler's own accounting (`/proc/PID/task/TID/schedstat`); 0 where there is no `/proc`.
fn cpu_ns() -> u64 {
    let Ok(procs) = std::fs::read_dir("/proc") else {
        return 0;
    };
    let ours = std::fs::read_to_string("/proc/self/comm").unwrap_or_default();
    let mut total = 0;
    for p in procs.flatten() {
        let comm = std::fs::read_to_string(p.path().join("comm")).unwrap_or_default();
        if comm.trim() != ours.trim() {
            continue;
        }
        let Ok(tasks) = std::fs::read_dir(p.path().join("task")) else {
            continue;
        };
        for t in tasks.flatten() {
            let stat = std::fs::read_to_string(t.path().join("schedstat")).unwrap_or_default();
            total += stat
                .split_whitespace()
                .next()
                .and_then(|ns| ns.parse::<u64>().ok())
                .unwrap_or(0);
        }
    }
    total
}

/// Runs `f` and returns its result with the CPU (µs) all `tutelage` processes used meanwhile.
async fn with_cpu<T>(f: impl std::future::Future<Output = Result<T>>) -> Result<(T, f64)> {
    let before = cpu_ns();
    let out = f.await?;
    Ok((out, cpu_ns().saturating_sub(before) as f64 / 1e3))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
