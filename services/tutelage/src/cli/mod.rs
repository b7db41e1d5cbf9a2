//! The command line: one file per command (dora's shape), each a clap struct that knows how to
//! execute itself; shared options are flattened from [`bus_args`]. Logic a test would want to
//! reach lives in the library modules and crates these call.

mod analysis;
mod bench;
mod bus_args;
mod calibrate;
mod experiment;
mod grant;
mod kitchen;
mod replay;
mod router;
mod services;
mod simulate;
mod strategy;
mod study;
mod up;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::Path;
use tutelage_schemas::experiment::Experiment;
use tutelage_schemas::RunSpec;

#[derive(Parser)]
#[command(
    name = "tutelage",
    version,
    about = "Interactive reinforcement-learning experiments with human and simulated teachers"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    Kitchen(kitchen::Kitchen),
    Simulate(simulate::Simulate),
    Calibrate(calibrate::Calibrate),
    Environment(services::Environment),
    Learner(services::Learner),
    Teacher(services::Teacher),
    Recorder(services::Recorder),
    Worker(services::Worker),
    Up(up::Up),
    Router(router::Router),
    Grant(grant::Grant),
    Experiment(experiment::ExperimentCmd),
    Study(study::Study),
    Teach(study::Teach),
    Lab(study::LabView),
    Strategy(strategy::Strategy),
    Compare(analysis::Compare),
    Plot(analysis::Plot),
    Export(analysis::Export),
    Merge(analysis::Merge),
    Bench(bench::Bench),
    Trace(simulate::Trace),
    Replay(replay::Replay),
}

/// What every command does once parsed.
trait Execute {
    fn execute(self) -> Result<()>;
}

pub fn main() -> Result<()> {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .init();
    // The Python worlds join the registry before anything plans or plays a run.
    tutelage_python::register();
    match cli.command {
        Command::Kitchen(c) => c.execute(),
        Command::Simulate(c) => c.execute(),
        Command::Calibrate(c) => c.execute(),
        Command::Environment(c) => c.execute(),
        Command::Learner(c) => c.execute(),
        Command::Teacher(c) => c.execute(),
        Command::Recorder(c) => c.execute(),
        Command::Worker(c) => c.execute(),
        Command::Up(c) => c.execute(),
        Command::Router(c) => c.execute(),
        Command::Grant(c) => c.execute(),
        Command::Experiment(c) => c.execute(),
        Command::Study(c) => c.execute(),
        Command::Teach(c) => c.execute(),
        Command::Lab(c) => c.execute(),
        Command::Strategy(c) => c.execute(),
        Command::Compare(c) => c.execute(),
        Command::Plot(c) => c.execute(),
        Command::Export(c) => c.execute(),
        Command::Merge(c) => c.execute(),
        Command::Bench(c) => c.execute(),
        Command::Trace(c) => c.execute(),
        Command::Replay(c) => c.execute(),
    }
}

/// A multi-threaded runtime for a command's asynchronous part (Zenoh needs several threads).
fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

/// An experiment file read, parsed and planned, with the command line's overrides; refused
/// with the file's name, its line and the reason. Without a file: the paper's design.
fn load_experiment(
    file: Option<&Path>,
    teachers: Option<u32>,
    seed: Option<u64>,
) -> Result<(String, Experiment, Vec<RunSpec>)> {
    let (name, text) = match file {
        Some(p) => (
            p.display().to_string(),
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        ),
        None => (
            "deploy/experiments/table1.toml (built in)".into(),
            tutelage_sim::plan::TABLE1.to_owned(),
        ),
    };
    let mut e = Experiment::parse(&text).with_context(|| format!("{name} is refused"))?;
    if let Some(t) = teachers {
        anyhow::ensure!(t >= 1, "--teachers must be at least 1");
        e.teachers = t;
    }
    if let Some(s) = seed {
        e.seed = s;
    }
    let runs = tutelage_sim::plan::plan(&e).with_context(|| format!("{name} is refused"))?;
    Ok((name, e, runs))
}

/// Closes a Zenoh session, as an error of the command if it fails.
async fn close(session: &zenoh::Session) -> Result<()> {
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the Zenoh session: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_is_well_formed() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
    }
}
