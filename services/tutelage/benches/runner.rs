//! The in-memory runner's speed on one core: `cargo bench --bench runner`.
//!
//! Plays the paper's design (both conditions) on one thread, several times, and prints
//! steps per second for each repetition and the best. No assertion: the figure is printed.

use std::time::Instant;
use tutelage_schemas::experiment::Experiment;
use tutelage_sim::{plan, runner};

fn main() {
    let teachers = std::env::var("TEACHERS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let mut e = Experiment::parse(plan::TABLE1).expect("table1.toml parses");
    e.teachers = teachers;
    let runs = plan::plan(&e).expect("table1.toml plans");
    // Warm-up: builds the oracle's distances once, as every later run shares them.
    runner::run_session(&runs[0]).expect("run");
    let mut best: f64 = 0.0;
    for rep in 1..=5 {
        let t0 = Instant::now();
        let results = runner::run_all(&runs, 1, false).expect("runs");
        let secs = t0.elapsed().as_secs_f64();
        let steps: usize = results.iter().map(|r| r.record.step_count()).sum();
        let rate = steps as f64 / secs;
        best = best.max(rate);
        println!("runner/in-memory rep {rep}: {} sessions, {steps} steps in {secs:.3} s = {rate:.0} steps/s (1 thread)", runs.len());
    }
    println!("runner/in-memory best: {best:.0} steps/s on one core");
}
