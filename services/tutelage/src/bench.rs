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
//! Nothing here asserts: the machines are noisy, so the figures are printed for a person.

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
    format!(
        "name = \"{name}\"\nseed = 3\nteachers = {teachers}\n[environment]\nname = \"kitchen\"\n[teacher]\nmodel = \"oracle\"\n\
         population = {{ goals_to_finish = [1000000, 1000000] }}\n[session]\nmax_training_actions = {actions}\nmax_test_actions = 20\n\
         [[condition]]\nname = \"undo\"\nstrategy = \"undo\"\n"
    )
}

/// The echo side of the ping-pong, in its own process: each ping is answered in Zenoh's
/// callback, as the services answer a step's messages.
pub async fn pong(connect: String) -> Result<()> {
    let bus = Bus::open(
        &BusConfig {
            connect: vec![connect],
            listen: vec![free_loopback_endpoint()?],
            ..Default::default()
        },
        "pong",
    )
    .await?;
    let (b, pong) = (bus.clone(), keys::bench("pong"));
    let _s = bus
        .subscribe_with(&keys::bench("ping"), move |raw| {
            if let Err(e) = b.put_raw(&pong, raw.payload) {
                tracing::error!(error = %e, "pong");
            }
        })
        .await?;
    let _token = token(&bus, keys::bench("pong-ready")).await?;
    std::future::pending::<()>().await;
    Ok(())
}

/// A role of the bare relay: a step's message pattern without the services' work.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RelayRole {
    /// Answers each observation with feedback.
    Teacher,
    /// Answers when it holds both the observation and the feedback of a step.
    Learner,
    /// Takes the others' logs off its channel every 5 ms, as the recorder does.
    Recorder,
}

impl RelayRole {
    pub const NAMES: [&'static str; 3] = ["teacher", "learner", "recorder"];

    pub fn parse(name: &str) -> Option<RelayRole> {
        match name {
            "teacher" => Some(RelayRole::Teacher),
            "learner" => Some(RelayRole::Learner),
            "recorder" => Some(RelayRole::Recorder),
            _ => None,
        }
    }
}

/// What a relay process published since its last log, sent on every [`tutelage_bus::LOG_PERIOD`]
/// as the services send theirs to the recorder.
type RelayLog = Arc<Mutex<Vec<u8>>>;

fn relay_log(bus: &Bus) -> RelayLog {
    let log = RelayLog::default();
    let (bus, l) = (bus.clone(), log.clone());
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(tutelage_bus::LOG_PERIOD);
        loop {
            tick.tick().await;
            let batch = std::mem::take(&mut *l.lock().unwrap());
            if !batch.is_empty() && bus.put_raw(&relay_key("log"), batch).is_err() {
                return;
            }
        }
    });
    log
}

/// Publishes step `seq`'s message on `topic` and logs it.
fn relay_put(bus: &Bus, log: &RelayLog, topic: &str, seq: u64) {
    let payload = relay_payload(seq);
    log.lock().unwrap().extend_from_slice(&payload);
    if let Err(e) = bus.put_raw(&relay_key(topic), payload) {
        tracing::error!(error = %e, topic, "relay");
    }
}

fn relay_key(topic: &str) -> String {
    keys::bench(&format!("relay/{topic}"))
}

fn seq_of(raw: &tutelage_bus::Raw) -> u64 {
    raw.payload
        .get(..8)
        .map_or(0, |b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
}

fn relay_payload(seq: u64) -> Vec<u8> {
    let mut p = seq.to_le_bytes().to_vec();
    p.resize(64, 0);
    p
}

async fn token(bus: &Bus, key: String) -> Result<zenoh::liveliness::LivelinessToken> {
    bus.session
        .liveliness()
        .declare_token(key)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
}

/// One role of the bare relay, in its own process (started by `bench bus`). The teacher and
/// the learner answer in Zenoh's callbacks, as the services do.
pub async fn relay(role: RelayRole, connect: Vec<String>, listen: String) -> Result<()> {
    let bus = Bus::open(
        &BusConfig {
            connect,
            listen: vec![listen],
            ..Default::default()
        },
        "relay",
    )
    .await?;
    let ready = relay_key(&format!("ready/{role:?}"));
    let log = relay_log(&bus);
    let mut subs = Vec::new();
    match role {
        RelayRole::Teacher => {
            let b = bus.clone();
            subs.push(
                bus.subscribe_with(&relay_key("obs"), move |raw| {
                    let q = seq_of(&raw);
                    relay_put(&b, &log, "feedback", q);
                })
                .await?,
            );
        }
        RelayRole::Learner => {
            // The latest observation and feedback seen, by step.
            let seen: Arc<Mutex<(Option<u64>, Option<u64>)>> = Arc::default();
            for topic in ["obs", "feedback"] {
                let (b, log, seen) = (bus.clone(), log.clone(), seen.clone());
                subs.push(
                    bus.subscribe_with(&relay_key(topic), move |raw| {
                        let q = Some(seq_of(&raw));
                        let mut seen = seen.lock().unwrap();
                        if topic == "obs" {
                            seen.0 = q
                        } else {
                            seen.1 = q
                        }
                        if seen.0 == seen.1 {
                            seen.0 = None;
                            relay_put(&b, &log, "decision", q.expect("some"));
                        }
                    })
                    .await?,
                );
            }
        }
        RelayRole::Recorder => {
            let (s, mut all) = bus.subscribe(&relay_key("log")).await?;
            subs.push(s);
            let _t = token(&bus, ready).await?;
            let mut tick = tokio::time::interval(Duration::from_millis(5));
            let mut seen = 0u64;
            loop {
                tick.tick().await;
                while all.try_recv().is_ok() {
                    seen += 1;
                }
                std::hint::black_box(seen);
            }
        }
    }
    let _t = token(&bus, ready).await?;
    std::future::pending::<()>().await;
    Ok(())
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

/// Exchanges driven from Zenoh's callback: each answer on the key listened to sends the next
/// message, until the count is reached. No task is woken on the way, as in the services.
struct Volley {
    /// Publishes message number `k`.
    send: Arc<dyn Fn(u64) + Send + Sync>,
    left: Arc<AtomicU64>,
    seq: Arc<AtomicU64>,
    done: Arc<Notify>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Volley {
    async fn new(bus: &Bus, answers: &str, send: Arc<dyn Fn(u64) + Send + Sync>) -> Result<Volley> {
        let (left, seq, done) = (
            Arc::new(AtomicU64::new(0)),
            Arc::new(AtomicU64::new(0)),
            Arc::new(Notify::new()),
        );
        let (l, q, d, s) = (left.clone(), seq.clone(), done.clone(), send.clone());
        let sub = bus
            .subscribe_with(answers, move |_| {
                if l.fetch_sub(1, Ordering::SeqCst) > 1 {
                    s(q.fetch_add(1, Ordering::SeqCst) + 1);
                } else {
                    d.notify_one();
                }
            })
            .await?;
        Ok(Volley {
            send,
            left,
            seq,
            done,
            _sub: sub,
        })
    }

    /// The mean time of `n` exchanges, one after the other.
    async fn mean(&self, n: u32) -> Result<Duration> {
        self.left.store(u64::from(n), Ordering::SeqCst);
        let t0 = Instant::now();
        (self.send)(self.seq.fetch_add(1, Ordering::SeqCst) + 1);
        tokio::time::timeout(Duration::from_secs(60), self.done.notified())
            .await
            .context("the benchmark's other processes stopped answering")?;
        Ok(t0.elapsed() / n)
    }
}

/// The bare relay: this process plays the environment; three children play the rest.
struct Relay {
    volley: Volley,
    _children: Vec<tokio::process::Child>,
}

impl Relay {
    async fn start() -> Result<Relay> {
        let (bus, hub) = hub_bus("relay-environment").await?;
        let mut earlier = vec![hub];
        let mut children = Vec::new();
        for role in ["recorder", "teacher", "learner"] {
            let listen = free_loopback_endpoint()?;
            let mut cmd = Command::new(exe());
            cmd.args(["bench", "relay", "--role", role, "--listen", &listen]);
            for e in &earlier {
                cmd.args(["--connect", e]);
            }
            children.push(cmd.kill_on_drop(true).spawn()?);
            crate::process::wait_listening(&listen, Duration::from_secs(20)).await;
            earlier.push(listen);
        }
        wait_tokens(&bus, &relay_key("ready/*"), 3).await?;
        let (b, log) = (bus.clone(), relay_log(&bus));
        let send = Arc::new(move |k| relay_put(&b, &log, "obs", k));
        let relay = Relay {
            volley: Volley::new(&bus, &relay_key("decision"), send).await?,
            _children: children,
        };
        relay.mean_step(200).await?;
        Ok(relay)
    }

    /// The mean time of `steps` steps: observation, feedback, decision.
    async fn mean_step(&self, steps: u32) -> Result<Duration> {
        self.volley.mean(steps).await
    }
}

/// The ping side and the pong process it talks to.
struct PingPong {
    volley: Volley,
    _child: tokio::process::Child,
}

impl PingPong {
    async fn start() -> Result<PingPong> {
        let (bus, hub) = hub_bus("ping").await?;
        let child = Command::new(exe())
            .args(["bench", "pong", "--connect", &hub])
            .kill_on_drop(true)
            .spawn()?;
        wait_tokens(&bus, &keys::bench("pong-ready"), 1).await?;
        let (b, ping) = (bus.clone(), keys::bench("ping"));
        let send = Arc::new(move |_| {
            if let Err(e) = b.put_raw(&ping, vec![7u8; 64]) {
                tracing::error!(error = %e, "ping");
            }
        });
        let p = PingPong {
            volley: Volley::new(&bus, &keys::bench("pong"), send).await?,
            _child: child,
        };
        p.mean_rtt(200).await?;
        Ok(p)
    }

    /// The mean round trip of `rounds` pings of 64 bytes.
    async fn mean_rtt(&self, rounds: u32) -> Result<Duration> {
        self.volley.mean(rounds).await
    }
}

/// The four services and a submitter connected to them, for lockstep runs one at a time.
struct Lockstep {
    services: Services,
    bus: Bus,
    runs: Vec<RunSpec>,
    played: u32,
}

impl Lockstep {
    async fn start(actions: u32, dir: &Path) -> Result<Lockstep> {
        let (_, runs) = plan::load(&bench_experiment("benchbus", 1, actions))?;
        let services = Services::spawn(None, &dir.join("bench-bus.db"), true).await?;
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
        Ok(Lockstep {
            services,
            bus,
            runs,
            played: 0,
        })
    }

    /// Plays one run to the recorder's "complete"; returns its steps, the seconds from its
    /// submission to "complete", and the µs per step while it played (from the learner's
    /// first decision to its last, as recorded in `steps.decided_us`), without the start
    /// and the recorder's confirmation, which a run pays once.
    async fn run(&mut self) -> Result<(u64, f64, f64)> {
        let mut spec = self.runs[0].clone();
        spec.run = tutelage_schemas::RunId::new(format!("benchbus.undo.t000.n{}", self.played))?;
        self.played += 1;
        let t0 = Instant::now();
        let done = crate::submit::run_all(
            &self.bus,
            std::slice::from_ref(&spec),
            1,
            false,
            Duration::from_secs(120),
        )
        .await?;
        let secs = t0.elapsed().as_secs_f64();
        let m = done[0].1;
        let mut conn = sqlx::ConnectOptions::connect(
            &tutelage_store::options(&self.services.db).read_only(true),
        )
        .await?;
        let (first, last, decisions): (i64, i64, i64) = sqlx::query_as(
            "SELECT MIN(decided_us), MAX(decided_us), COUNT(*) FROM steps WHERE run_id = ?",
        )
        .bind(spec.run.as_str())
        .fetch_one(&mut conn)
        .await?;
        anyhow::ensure!(decisions > 1, "the run recorded no steps");
        let playing = (last - first) as f64 / (decisions - 1) as f64;
        Ok((u64::from(m.actions + m.test_actions) + 1, secs, playing))
    }
}

/// CPU time (ns) used so far by every thread of every `tutelage` process, from the
/// scheduler's own accounting (`/proc/PID/task/TID/schedstat`); 0 where there is no `/proc`.
fn cpu_ns() -> u64 {
    let Ok(procs) = std::fs::read_dir("/proc") else {
        return 0;
    };
    let mut total = 0;
    for p in procs.flatten() {
        let comm = std::fs::read_to_string(p.path().join("comm")).unwrap_or_default();
        if comm.trim() != "tutelage" {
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

/// `rounds` times in turn: 1,000 ping-pongs and 1,000 bare relay steps, one lockstep run of
/// `actions` training actions, then 1,000 relay steps and 1,000 ping-pongs again. The machines
/// are noisy; interleaving lets all three see the same noise, and the medians are what is
/// compared.
pub async fn bus(actions: u32, rounds: u32) -> Result<()> {
    let dir = crate::process::scratch_dir("bench")?;
    std::fs::create_dir_all(&dir)?;
    let ping = PingPong::start().await?;
    let relay = Relay::start().await?;
    let mut lockstep = Lockstep::start(actions, &dir).await?;
    lockstep.run().await?; // warm-up
    println!("bench bus: {rounds} rounds of (1000 zenoh ping-pongs, 1000 bare relay steps, one lockstep run of {actions} training actions, 1000 relay steps, 1000 ping-pongs)");
    println!("  µs per step; in brackets, µs of CPU per step of all tutelage processes");
    println!(
        "  round   ping-pong RTT   1.5 RTT   bare relay (CPU)   services playing (CPU)   whole run   overhead"
    );
    // Per round: RTT, bare relay, its CPU, services while playing, their CPU, whole run, overhead.
    let mut rows: Vec<[f64; 7]> = Vec::new();
    for round in 1..=rounds {
        // The baselines are taken half before and half after the run, so that a change in the
        // machine's load during the round falls on them as on the run.
        let (rtt_before, (bare_before, cpu_before)) = (
            ping.mean_rtt(1000).await?,
            with_cpu(relay.mean_step(1000)).await?,
        );
        let ((steps, secs, playing), cpu) = with_cpu(lockstep.run()).await?;
        let ((bare_after, cpu_after), rtt_after) = (
            with_cpu(relay.mean_step(1000)).await?,
            ping.mean_rtt(1000).await?,
        );
        let rtt = (rtt_before + rtt_after).as_secs_f64() / 2.0 * 1e6;
        let bare = (bare_before + bare_after) / 2;
        let relay_cpu = cpu_before + cpu_after;
        let row = [
            rtt,
            bare.as_secs_f64() * 1e6,
            relay_cpu / 2000.0,
            playing,
            cpu / steps as f64,
            secs / steps as f64 * 1e6,
            // A lockstep step is three one-way hops: observation to the teacher, feedback to
            // the learner, decision to the environment: 1.5 round trips.
            (playing / (1.5 * rtt) - 1.0) * 100.0,
        ];
        let [rtt, bare, relay_cpu, playing, cpu, whole, overhead] = row;
        println!(
            "  {round:>5}   {rtt:>10.1} µs  {:>6.1} µs   {bare:>6.1} ({relay_cpu:>5.0})   {playing:>12.1} ({cpu:>5.0})   {whole:>9.1}   {overhead:>+7.0}%",
            1.5 * rtt
        );
        rows.push(row);
    }
    drop(relay);
    lockstep.services.stop().await;
    let (_, runs) = plan::load(&bench_experiment("benchbus", 1, actions))?;
    let t0 = Instant::now();
    let mem = run_session(&runs[0])?;
    let mem_secs = t0.elapsed().as_secs_f64();
    let mem_steps = mem.record.steps().len() as f64;
    let m = |i: usize| median(rows.iter().map(|r| r[i]).collect());
    let (rtt, playing) = (m(0), m(3));
    println!("medians:");
    println!("  zenoh ping-pong, 2 processes, 64 B, express:  round trip {rtt:.1} µs");
    println!(
        "  transport limit for a step (1.5 round trips): {:.1} µs = {:.0} steps/s",
        1.5 * rtt,
        1e6 / (1.5 * rtt)
    );
    println!(
        "  bare relay (a step's messages, 4 processes, no work): {:.1} µs per step, {:.0} µs of CPU",
        m(1),
        m(2)
    );
    println!(
        "  four service processes over zenoh, while playing: {playing:.1} µs per step = {:.0} steps/s, {:.0} µs of CPU",
        1e6 / playing,
        m(4)
    );
    println!(
        "  the whole run, from submission to the recorder's \"complete\": {:.1} µs per step",
        m(5)
    );
    println!(
        "  in-memory runner:                             {:.2} µs per step = {:.0} steps/s",
        mem_secs / mem_steps * 1e6,
        mem_steps / mem_secs
    );
    println!(
        "  services' overhead on the transport's round trips, while playing: {:+.0}% (median of the rounds; target: at most +25%)",
        m(6)
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// The entries in one log batch of the recorder benchmark: about what a service sends every
/// 5 ms at lockstep speed.
const BENCH_BATCH: usize = 32;

/// A session's messages as the three services would log them for the recorder, in the order
/// lockstep produces them: (the key, the encoded batch, how many messages it carries).
fn session_logs(spec: &RunSpec) -> Result<Vec<(String, Vec<u8>, usize)>> {
    use tutelage_schemas::{codec::encode, LogBatch, Logged};
    use tutelage_sim::runner::{play, Hooks};
    let key = keys::run(&spec.run, Topic::Log);
    let batch = |service: Service, entries: Vec<(u64, Logged)>, last: bool| {
        let n = entries.len();
        let b = LogBatch {
            run: spec.run.clone(),
            service,
            instance: "bench".into(),
            entries,
            last,
        };
        (key.clone(), encode(&b), n)
    };
    let mut out = Vec::new();
    let mut pending: Vec<(Service, Vec<(u64, Logged)>)> =
        [Service::Environment, Service::Learner, Service::Teacher]
            .into_iter()
            .map(|s| (s, Vec::new()))
            .collect();
    play(
        spec,
        Hooks {
            swap: None,
            observe: Some(&mut |m, _| {
                let i = match m.service() {
                    Service::Environment => 0,
                    Service::Learner => 1,
                    _ => 2,
                };
                let (service, entries) = &mut pending[i];
                entries.push((tutelage_bus::now_us(), m.clone()));
                if entries.len() == BENCH_BATCH {
                    out.push(batch(*service, std::mem::take(entries), false));
                }
            }),
        },
    )?;
    for (service, entries) in pending {
        out.push(batch(service, entries, true));
    }
    Ok(out)
}

/// A plain multi-row insert of `n` step-shaped rows, 100 per statement, in one transaction.
async fn plain_insert(path: &Path, n: usize) -> Result<f64> {
    use sqlx::{ConnectOptions, QueryBuilder, Sqlite};
    let mut conn = tutelage_store::writable(path).connect().await?;
    sqlx::query("CREATE TABLE t (run_id TEXT, step INTEGER, phase TEXT, episode INTEGER, state INTEGER, action INTEGER, \
                 action_name TEXT, chosen_by TEXT, strategy TEXT, next_state INTEGER, outcome TEXT, env_reward REAL, credited REAL, \
                 PRIMARY KEY (run_id, step)) WITHOUT ROWID")
        .execute(&mut conn)
        .await?;
    let t0 = Instant::now();
    sqlx::query("BEGIN IMMEDIATE").execute(&mut conn).await?;
    for chunk in (0..n).collect::<Vec<_>>().chunks(100) {
        let mut q = QueryBuilder::<Sqlite>::new("INSERT INTO t ");
        q.push_values(chunk, |mut b, i| {
            b.push_bind(format!("run{}", i % 64))
                .push_bind(*i as i64)
                .push_bind("training")
                .push_bind(0i64)
                .push_bind(*i as i64 % 4000)
                .push_bind(3i64)
                .push_bind("PICK-UP flour")
                .push_bind("policy")
                .push_bind("undo")
                .push_bind(*i as i64 % 4000)
                .push_bind("continue")
                .push_bind(0.0f64)
                .push_bind(0.5f64);
        });
        q.build().execute(&mut conn).await?;
    }
    sqlx::query("COMMIT").execute(&mut conn).await?;
    Ok(n as f64 / t0.elapsed().as_secs_f64())
}

pub async fn recorder(runs_n: u32, actions: u32) -> Result<()> {
    let dir = crate::process::scratch_dir("bench-rec")?;
    std::fs::create_dir_all(&dir)?;
    let db = dir.join("bench-recorder.db");
    let (_, runs) = plan::load(&bench_experiment("benchrec", runs_n, actions))?;
    let per_run: Vec<Vec<(String, Vec<u8>, usize)>> =
        runs.iter().map(session_logs).collect::<Result<_>>()?;
    let messages: usize = per_run.iter().flatten().map(|(_, _, n)| n).sum();
    let batches: usize = per_run.iter().map(Vec::len).sum();

    let hub = free_loopback_endpoint()?;
    let mut child = Command::new(exe())
        .args(["recorder", "--listen", &hub])
        .arg("--db")
        .arg(&db)
        .env("RUST_LOG", "warn")
        .kill_on_drop(true)
        .spawn()?;
    crate::process::wait_listening(&hub, Duration::from_secs(20)).await;
    let bus = Bus::open(
        &BusConfig {
            connect: vec![hub],
            listen: vec![free_loopback_endpoint()?],
            ..Default::default()
        },
        "bench",
    )
    .await?;
    let recorder = loop {
        let found = tutelage_bus::discover(&bus.session, Duration::from_millis(500)).await?;
        if let Some(r) = found.get(&Service::Recorder).and_then(|v| v.first()) {
            break r.clone();
        }
    };
    let (_s, mut statuses) = bus.subscribe(&keys::all_runs(Topic::Status)).await?;
    let (_r, mut ready) = bus.subscribe(&keys::all_runs(Topic::Ready)).await?;
    for spec in &runs {
        // Only the recorder plays these runs: the benchmark sends it the others' logs.
        let msg = crate::submit::start(spec, 1, |s| match s {
            Service::Recorder => recorder.clone(),
            _ => "none".into(),
        });
        bus.put(&keys::run(&spec.run, Topic::Control), &msg)?;
    }
    for _ in 0..runs.len() {
        tokio::time::timeout(Duration::from_secs(20), ready.recv())
            .await
            .context("the recorder did not take the runs")?;
    }
    // Interleave the 64 sessions' log batches, one from each in turn, as fast as the bus takes
    // them.
    let t0 = Instant::now();
    let mut last_sent: HashMap<String, Instant> = HashMap::new();
    let longest = per_run.iter().map(Vec::len).max().unwrap_or(0);
    for i in 0..longest {
        for (spec, msgs) in runs.iter().zip(&per_run) {
            if let Some((k, v, _)) = msgs.get(i) {
                bus.session
                    .put(k.clone(), v.clone())
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .await
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                if i + 1 == msgs.len() {
                    last_sent.insert(spec.run.to_string(), Instant::now());
                }
            }
        }
    }
    let sent_secs = t0.elapsed().as_secs_f64();
    let mut lags = Vec::new();
    while lags.len() < runs.len() {
        let raw = tokio::time::timeout(Duration::from_secs(60), statuses.recv())
            .await
            .context("the recorder stalled")?
            .context("closed")?;
        let Some(s) = bus.decode::<RunStatus>(&raw) else {
            continue;
        };
        anyhow::ensure!(
            matches!(s.state, RunState::Complete { .. }),
            "run {} ended {:?}",
            s.run,
            s.state
        );
        if let Some(t) = last_sent.get(s.run.as_str()) {
            lags.push(t.elapsed().as_secs_f64());
        }
    }
    let all_secs = t0.elapsed().as_secs_f64();
    if let Some(pid) = child.id() {
        crate::process::terminate(pid);
    }
    let _ = child.wait().await;
    let mut conn = tutelage_store::open_read_only(&db).await?;
    let mut rows = 0i64;
    for t in ["steps", "feedback", "credits", "episodes", "runs"] {
        let n: i64 = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM {t}"))
            .fetch_one(&mut conn)
            .await?;
        rows += n;
    }
    let plain = plain_insert(&dir.join("plain.db"), rows as usize).await?;
    lags.sort_by(f64::total_cmp);
    println!(
        "bench recorder ({} concurrent sessions, {messages} messages in {batches} log batches, {rows} rows)",
        runs.len()
    );
    println!(
        "  published in {sent_secs:.2} s ({:.0} messages/s)",
        messages as f64 / sent_secs
    );
    println!(
        "  recorded and complete in {all_secs:.2} s: {:.0} rows/s",
        rows as f64 / all_secs
    );
    println!(
        "  lag from a session's last message to its 'complete': median {:.0} ms, max {:.0} ms",
        lags[lags.len() / 2] * 1e3,
        lags.last().unwrap_or(&0.0) * 1e3
    );
    println!("  plain multi-row INSERT (100 rows a statement, one transaction), same rows: {plain:.0} rows/s");
    println!(
        "  recorder / plain insert: {:.2} (target: within a factor of two)",
        rows as f64 / all_secs / plain
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// `tutelage compare` on a database of `sessions` sessions: the time of the comparison alone.
pub async fn compare(sessions: u32) -> Result<()> {
    let dir = crate::process::scratch_dir("bench-cmp")?;
    std::fs::create_dir_all(&dir)?;
    let db = dir.join("compare.db");
    let text = bench_experiment("benchcmp", sessions / 2, 200).replace(
        "[[condition]]",
        "[[condition]]\nname = \"baseline\"\nstrategy = \"symmetric\"\n[[condition]]",
    );
    let (_, runs) = plan::load(&text)?;
    let t0 = Instant::now();
    crate::record::record(&runs, &db).await?;
    println!(
        "bench compare: a database of {} sessions written in {:.1} s",
        runs.len(),
        t0.elapsed().as_secs_f64()
    );
    let mut best = f64::INFINITY;
    for rep in 1..=5 {
        let t = Instant::now();
        let mut store = tutelage_store::SqliteStore::open(&db).await?;
        let c = tutelage_analysis::compare::compare(store.connection(), None, None).await?;
        let _ = tutelage_analysis::compare::render(&c, tutelage_analysis::compare::Format::Table);
        store.close().await?;
        let secs = t.elapsed().as_secs_f64();
        best = best.min(secs);
        println!(
            "  compare rep {rep}: {:.1} ms ({} lines)",
            secs * 1e3,
            c.lines.len()
        );
    }
    println!(
        "  best: {:.1} ms for {} sessions (target: under 1 s)",
        best * 1e3,
        runs.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
