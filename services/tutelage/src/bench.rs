//! `tutelage bench …`: benchmarks that start real processes and print their figures.
//!
//! - `bench bus`: a bare Zenoh ping-pong between two processes (the transport's limit), one
//!   lockstep run across the four service processes, and the same run in memory.
//! - `bench recorder`: the recorder fed the messages of 64 concurrent sessions as fast as the
//!   bus takes them, against a plain multi-row `INSERT` into SQLite measured in the same run.
//!
//! Nothing here asserts: the machines are noisy, so the figures are printed for a person.

use crate::bus::{free_loopback_endpoint, Bus, BusOptions};
use crate::plan;
use crate::runner::run_session;
use crate::up::{exe, Services};
use anyhow::{Context, Result};
use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};
use tokio::process::Command;
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::{Assignment, Control, ControlMsg, RunSpec, RunState, RunStatus, Service};

const PING: &str = "tutelage/bench/ping";
const PONG: &str = "tutelage/bench/pong";

fn bench_experiment(name: &str, teachers: u32, actions: u32) -> String {
    format!(
        "name = \"{name}\"\nseed = 3\nteachers = {teachers}\n[environment]\nname = \"kitchen\"\n[teacher]\nmodel = \"oracle\"\n\
         population = {{ goals_to_finish = [1000000, 1000000] }}\n[session]\nmax_training_actions = {actions}\nmax_test_actions = 20\n\
         [[condition]]\nname = \"undo\"\nstrategy = \"undo\"\n"
    )
}

/// The echo side of the ping-pong, in its own process.
pub async fn pong(connect: String) -> Result<()> {
    let bus = Bus::open(
        &BusOptions {
            connect: vec![connect],
            listen: vec![free_loopback_endpoint()?],
            ..Default::default()
        },
        "pong",
    )
    .await?;
    let (_s, mut rx) = bus.subscribe(PING).await?;
    let _token = bus
        .session
        .liveliness()
        .declare_token("tutelage/bench/pong-ready")
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    while let Some(raw) = rx.recv().await {
        bus.session
            .put(PONG, raw.payload)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .express(true)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(())
}

async fn ping_pong(rounds: usize) -> Result<Duration> {
    let hub = free_loopback_endpoint()?;
    let bus = Bus::open(
        &BusOptions {
            listen: vec![hub.clone()],
            ..Default::default()
        },
        "ping",
    )
    .await?;
    let mut child = Command::new(exe())
        .args(["bench", "pong", "--connect", &hub])
        .kill_on_drop(true)
        .spawn()?;
    let (_s, mut rx) = bus.subscribe(PONG).await?;
    let t0 = Instant::now();
    loop {
        let r = bus
            .session
            .liveliness()
            .get("tutelage/bench/pong-ready")
            .timeout(Duration::from_millis(300))
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if r.recv_async().await.is_ok() {
            break;
        }
        anyhow::ensure!(
            t0.elapsed() < Duration::from_secs(20),
            "the pong process did not come up"
        );
    }
    let payload = vec![7u8; 64];
    let mut rtts = Vec::with_capacity(rounds);
    for i in 0..rounds + 200 {
        let t = Instant::now();
        bus.session
            .put(PING, payload.clone())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .express(true)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        tokio::time::timeout(Duration::from_secs(5), rx.recv())
            .await
            .context("no pong")?;
        if i >= 200 {
            rtts.push(t.elapsed());
        }
    }
    let _ = child.kill().await;
    rtts.sort();
    Ok(rtts.iter().sum::<Duration>() / rtts.len() as u32)
}

/// One lockstep run across the four services; returns (steps, seconds).
async fn services_run(actions: u32, dir: &Path) -> Result<(u64, f64)> {
    let text = bench_experiment("benchbus", 1, actions);
    let (_, runs) = plan::load(&text)?;
    let services = Services::spawn(None, &dir.join("bench-bus.db"), true).await?;
    let bus = Bus::open(
        &BusOptions {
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
    // A warm-up run, then the measured one.
    crate::submit::run_all(&bus, &runs, 1, false, Duration::from_secs(60)).await?;
    let mut again = runs[0].clone();
    again.run = tutelage_schemas::RunId::new("benchbus.undo.t000.again")?;
    let t0 = Instant::now();
    let done = crate::submit::run_all(&bus, &[again], 1, false, Duration::from_secs(60)).await?;
    let secs = t0.elapsed().as_secs_f64();
    services.stop().await;
    let m = done[0].1;
    Ok((u64::from(m.actions + m.test_actions) + 1, secs))
}

pub async fn bus(actions: u32) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("tutelage-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let rtt = ping_pong(5000).await?;
    let (steps, secs) = services_run(actions, &dir).await?;
    let (_, runs) = plan::load(&bench_experiment("benchbus", 1, actions))?;
    let t0 = Instant::now();
    let mem = run_session(&runs[0])?;
    let mem_secs = t0.elapsed().as_secs_f64();
    let mem_steps = mem.record.steps().len() as f64;
    let per_step = secs / steps as f64;
    // A lockstep step is three one-way hops: observation to the teacher, feedback to the
    // learner, decision to the environment: 1.5 round trips.
    let floor = 1.5 * rtt.as_secs_f64();
    println!("bench bus (one run, {actions} training actions, lockstep)");
    println!(
        "  zenoh ping-pong, 2 processes, 64 B, express:  round trip {:.1} µs",
        rtt.as_secs_f64() * 1e6
    );
    println!(
        "  transport limit for a step (1.5 round trips): {:.1} µs = {:.0} steps/s",
        floor * 1e6,
        1.0 / floor
    );
    println!("  four service processes over zenoh:            {:.1} µs per step = {:.0} steps/s ({steps} steps in {secs:.2} s)", per_step * 1e6, steps as f64 / secs);
    println!(
        "  in-memory runner:                             {:.2} µs per step = {:.0} steps/s",
        mem_secs / mem_steps * 1e6,
        mem_steps / mem_secs
    );
    println!(
        "  services' overhead on the transport's round trips: {:+.0}% (target: at most +25%)",
        (per_step / floor - 1.0) * 100.0
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// Every message of a session, in the order lockstep produces them, with its key.
fn session_messages(spec: &RunSpec) -> Result<Vec<(String, Vec<u8>)>> {
    use crate::runner::{run_session_observed, Message};
    use tutelage_schemas::codec::encode;
    let mut out = Vec::new();
    run_session_observed(
        spec,
        |_| None,
        |m| {
            out.push(match m {
                Message::Observation(o) => (keys::run(&spec.run, Topic::Obs), encode(o)),
                Message::Feedback(f) => (keys::run(&spec.run, Topic::Feedback), encode(f)),
                Message::Decision(d) => (keys::run(&spec.run, Topic::Decision), encode(d)),
                Message::StrategyChanged(c) => (keys::run(&spec.run, Topic::Event), encode(c)),
            })
        },
    )?;
    Ok(out)
}

/// A plain multi-row insert of `n` step-shaped rows, 100 per statement, in one transaction.
async fn plain_insert(path: &Path, n: usize) -> Result<f64> {
    use sqlx::{ConnectOptions, QueryBuilder, Sqlite};
    let mut conn = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(path)
        .create_if_missing(true)
        .journal_mode(sqlx::sqlite::SqliteJournalMode::Wal)
        .synchronous(sqlx::sqlite::SqliteSynchronous::Normal)
        .connect()
        .await?;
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
    let dir = std::env::temp_dir().join(format!("tutelage-bench-rec-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let db = dir.join("bench-recorder.db");
    let (_, runs) = plan::load(&bench_experiment("benchrec", runs_n, actions))?;
    let per_run: Vec<Vec<(String, Vec<u8>)>> =
        runs.iter().map(session_messages).collect::<Result<_>>()?;
    let messages: usize = per_run.iter().map(Vec::len).sum();

    let hub = free_loopback_endpoint()?;
    let mut child = Command::new(exe())
        .args(["recorder", "--listen", &hub])
        .arg("--db")
        .arg(&db)
        .env("RUST_LOG", "warn")
        .kill_on_drop(true)
        .spawn()?;
    crate::up::wait_listening(&hub, Duration::from_secs(20)).await;
    let bus = Bus::open(
        &BusOptions {
            connect: vec![hub],
            listen: vec![free_loopback_endpoint()?],
            ..Default::default()
        },
        "bench",
    )
    .await?;
    let recorder = loop {
        let found = crate::bus::discover(&bus.session, Duration::from_millis(500)).await?;
        if let Some(r) = found.get(&Service::Recorder).and_then(|v| v.first()) {
            break r.clone();
        }
    };
    let (_s, mut statuses) = bus.subscribe(&keys::all_runs(Topic::Status)).await?;
    let (_r, mut ready) = bus.subscribe(&keys::all_runs(Topic::Ready)).await?;
    for spec in &runs {
        let assignment = Assignment {
            environment: "none".into(),
            learner: "none".into(),
            teacher: "none".into(),
            recorder: recorder.clone(),
        };
        let msg = ControlMsg {
            run: spec.run.clone(),
            seq: 1,
            control: Control::Start {
                spec: spec.clone(),
                assignment,
            },
        };
        bus.put(&keys::run(&spec.run, Topic::Control), &msg).await?;
    }
    for _ in 0..runs.len() {
        tokio::time::timeout(Duration::from_secs(20), ready.recv())
            .await
            .context("the recorder did not take the runs")?;
    }
    // Interleave the 64 sessions' messages, one from each in turn, as fast as the bus takes them.
    let t0 = Instant::now();
    let mut last_sent: HashMap<String, Instant> = HashMap::new();
    let longest = per_run.iter().map(Vec::len).max().unwrap_or(0);
    for i in 0..longest {
        for (spec, msgs) in runs.iter().zip(&per_run) {
            if let Some((k, v)) = msgs.get(i) {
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
    unsafe {
        libc::kill(child.id().unwrap_or(0) as i32, libc::SIGTERM);
    }
    let _ = child.wait().await;
    let mut conn =
        sqlx::ConnectOptions::connect(&sqlx::sqlite::SqliteConnectOptions::new().filename(&db))
            .await?;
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
        "bench recorder ({} concurrent sessions, {messages} messages, {rows} rows)",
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
    let dir = std::env::temp_dir().join(format!("tutelage-bench-cmp-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let db = dir.join("compare.db");
    let text = bench_experiment("benchcmp", sessions / 2, 200).replace(
        "[[condition]]",
        "[[condition]]\nname = \"baseline\"\nstrategy = \"symmetric\"\n[[condition]]",
    );
    let (_, runs) = plan::load(&text)?;
    let t0 = Instant::now();
    crate::runner::record(&runs, &db).await?;
    println!(
        "bench compare: a database of {} sessions written in {:.1} s",
        runs.len(),
        t0.elapsed().as_secs_f64()
    );
    let mut best = f64::INFINITY;
    for rep in 1..=5 {
        let t = Instant::now();
        let mut store = tutelage_recorder::SqliteStore::open(&db).await?;
        let c = crate::compare::compare(store.connection(), None, None).await?;
        let _ = crate::compare::render(&c, crate::compare::Format::Table);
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
