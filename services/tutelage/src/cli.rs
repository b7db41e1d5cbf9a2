//! The command line: one binary for every service, the runners and the analysis.
//!
//! Each subcommand parses its arguments here and calls into the library; nothing here is
//! logic that a test would want to reach.

use crate::{plan, report, runner};
use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::time::Instant;
use tutelage_environment::graph::StateGraph;
use tutelage_environment::kitchen::Kitchen;
use tutelage_environment::Model;
use tutelage_schemas::experiment::Experiment;
use tutelage_schemas::Outcome;

#[derive(Parser)]
#[command(name = "tutelage", version, about = "Interactive reinforcement-learning experiments with human and simulated teachers")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Facts about Sophie's Kitchen.
    Kitchen {
        #[command(subcommand)]
        what: KitchenCommand,
    },
    /// Play an experiment in this process, with no bus and no database, and print each
    /// condition's summary. Without --experiment: the paper's design (table1.toml).
    Simulate {
        /// Teachers per condition (overrides the experiment file).
        #[arg(long)]
        teachers: Option<u32>,
        /// The experiment's seed (overrides the experiment file).
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long)]
        experiment: Option<PathBuf>,
        /// Worker threads (the result does not depend on it).
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Play one session of an experiment in this process and print every step.
    Trace {
        #[arg(long)]
        experiment: Option<PathBuf>,
        /// The run id (as `tutelage simulate` names them, for example table1.undo.t003.r0).
        run: String,
        /// Print at most this many steps.
        #[arg(long, default_value_t = 200)]
        limit: usize,
    },
}

#[derive(Subcommand)]
enum KitchenCommand {
    /// State counts, actions per state, and the shortest successful sequence.
    Stats,
}

pub fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Kitchen { what: KitchenCommand::Stats } => kitchen_stats(),
        Command::Simulate { teachers, seed, experiment, threads } => simulate(teachers, seed, experiment, threads),
        Command::Trace { experiment, run, limit } => trace(experiment, &run, limit),
    }
}

fn kitchen_stats() -> Result<()> {
    let k = Kitchen::default();
    let g = StateGraph::explore(&k);
    let counts: Vec<usize> = g.states.iter().map(|s| k.available(*s).len()).collect();
    let path = g.shortest_path(Outcome::Goal).context("the goal is unreachable")?;
    println!("Sophie's Kitchen");
    println!("  state variables: agent location (3), flour (4), eggs (4), bowl (4), spoon (4), tray (4),");
    println!("                   bowl contents (5), tray contents (3)");
    println!("  product of the variables' domains:          {}", k.state_space());
    println!("  reachable from the initial state (BFS):     {} non-terminal states", g.states.len());
    println!("  terminal states reached by one more action: {} goal, {} disaster",
        g.terminal_states(Outcome::Goal), g.terminal_states(Outcome::Disaster));
    println!("  actions per reachable state:                {} to {}", counts.iter().min().unwrap(), counts.iter().max().unwrap());
    println!("  shortest successful sequence:               {} actions", path.len());
    for (i, a) in path.iter().enumerate() {
        println!("    {:>2}. {}", i + 1, k.action_name(*a));
    }
    Ok(())
}

fn read_experiment(path: &Option<PathBuf>) -> Result<(String, String)> {
    match path {
        Some(p) => Ok((p.display().to_string(), std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?)),
        None => Ok(("deploy/experiments/table1.toml (built in)".into(), plan::TABLE1.to_owned())),
    }
}

fn simulate(teachers: Option<u32>, seed: Option<u64>, experiment: Option<PathBuf>, threads: usize) -> Result<()> {
    let (name, text) = read_experiment(&experiment)?;
    let mut e = Experiment::parse(&text).with_context(|| format!("{name} is refused"))?;
    if let Some(t) = teachers {
        anyhow::ensure!(t >= 1, "--teachers must be at least 1");
        e.teachers = t;
    }
    if let Some(s) = seed {
        e.seed = s;
    }
    let runs = plan::plan(&e).with_context(|| format!("{name} is refused"))?;
    eprintln!("{}: {} conditions x {} teachers x {} replicates = {} sessions, seed {}", e.name,
        e.conditions.len(), e.teachers, e.replicates, runs.len(), e.seed);
    let t0 = Instant::now();
    let results = runner::run_all(&runs, threads, true)?;
    let steps: usize = results.iter().map(|r| r.record.steps().len()).sum();
    let secs = t0.elapsed().as_secs_f64();
    eprintln!("  {steps} steps in {secs:.2} s ({:.0} steps/s)", steps as f64 / secs);
    let conditions: Vec<String> = e.conditions.iter().map(|c| c.name.clone()).collect();
    print!("{}", report::summary(&results, &conditions));
    Ok(())
}

fn trace(experiment: Option<PathBuf>, run: &str, limit: usize) -> Result<()> {
    let (name, text) = read_experiment(&experiment)?;
    let (_, runs) = plan::load(&text).with_context(|| format!("{name} is refused"))?;
    let spec = runs.iter().find(|r| r.run.as_str() == run).with_context(|| format!("{name} has no run {run}"))?;
    let result = runner::run_session(spec)?;
    let model = tutelage_environment::make_model(&spec.environment)?;
    for s in result.record.steps().iter().take(limit) {
        let action = s.action.map_or("END TRAINING".to_owned(), |a| model.action_name(a));
        println!(
            "{:>5} {:?} ep{:<3} {:<28} {:<9} teacher {:>6} credited {:>6} {:?}  | {}",
            s.step,
            s.phase,
            s.episode,
            action,
            s.chosen_by.map_or("", |c| c.as_str()),
            s.teacher_reward.map_or("-".into(), |r| format!("{r:+.2}")),
            s.credited.map_or("-".into(), |r| format!("{r:+.2}")),
            s.outcome.unwrap_or(Outcome::Continue),
            model.render(s.state),
        );
    }
    println!("{:?}", result.measures);
    Ok(())
}
