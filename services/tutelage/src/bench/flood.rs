//! `tutelage bench flood`: messages about runs nobody started, sent to the four services for a
//! while at a steady rate, and each service's resident memory before, during and after.
//!
//! Such messages are refused, counted and (the first of each run) recorded; what a service
//! keeps of them must not grow with their number: a 5-minute flood at 3,000 a second once took
//! the recorder from 41 to 109 MB, rising, with 300,000 rows in `rejected` and 85 MB of log.
//! The figures are printed, never asserted (the machines are noisy).

use super::services_and_bus;
use anyhow::Result;
use std::time::{Duration, Instant};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::{codec, Feedback, FeedbackSource, RunId, Service};

/// A process's resident memory (MB), from `/proc/PID/status` (0 where there is none).
fn rss_mb(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Floods the services with `rate` messages a second for `seconds`, each about another run
/// nobody started (feedback, an observation's key, a log batch's key in turn), and prints each
/// service's RSS before, at every fifth of the flood, and after; then the rows of `rejected`.
pub async fn flood(seconds: u64, rate: u64) -> Result<()> {
    let dir = crate::process::scratch_dir("bench-flood")?;
    let db = dir.join("flood.db");
    let (services, bus) = services_and_bus(&db, 0).await?;
    let pids = services.pids();
    let line = |at: &str| {
        let parts: Vec<String> = pids
            .iter()
            .map(|(name, pid)| format!("{name} {:.1}", rss_mb(*pid)))
            .collect();
        println!("  {at:>8}: RSS MB {}", parts.join(", "));
    };
    println!(
        "bench flood: {rate} messages a second for {seconds} s, each about a run nobody started"
    );
    tokio::time::sleep(Duration::from_secs(1)).await;
    line("before");
    let t0 = Instant::now();
    let mut sent = 0u64;
    let mut next_report = 1;
    let total = seconds * rate;
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    while sent < total {
        tick.tick().await;
        let due = (t0.elapsed().as_secs_f64() * rate as f64) as u64;
        while sent < due.min(total) {
            let run = RunId::new(format!("flood.c.t{sent}.r0"))?;
            let f = Feedback {
                run: run.clone(),
                seq: 1,
                step: 0,
                reward: Some(1.0),
                guidance: None,
                end_training: false,
                source: FeedbackSource::Simulated,
                sent_at_us: 0,
                delay_us: None,
            };
            let key = match sent % 3 {
                0 => keys::run_by(&run, Topic::Feedback, "flood"),
                1 => keys::run_by(&run, Topic::Obs, "flood"),
                _ => keys::run_from(&run, Topic::Log, Service::Teacher, "flood"),
            };
            // Undeclared puts, as an attacker's script would send them.
            bus.session
                .put(&key, codec::encode(&f))
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            sent += 1;
        }
        if sent * 5 >= total * next_report {
            line(&format!("{} s", t0.elapsed().as_secs()));
            next_report += 1;
        }
    }
    tokio::time::sleep(Duration::from_secs(3)).await;
    line("after");
    let mut conn = tutelage_store::open_read_only(&db).await?;
    let rows: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM rejected")
        .fetch_one(&mut conn)
        .await?;
    println!("  {sent} messages sent, each about another run; {rows} rows in rejected");
    services.stop().await;
    Ok(())
}
