//! The command line: one binary for every service, the runners and the analysis.
//!
//! Each subcommand parses its arguments here and calls into the library; nothing here is
//! logic that a test would want to reach.

use crate::bus::{shutdown_signal, Bus, BusOptions, DEFAULT_HUB};
use crate::submit::StrategyTarget;
use crate::up::{is_listening, Services};
use crate::{serve, submit};
use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::time::Instant;
use tutelage_analysis::summary as report;
use tutelage_environment::graph::StateGraph;
use tutelage_environment::kitchen::Kitchen;
use tutelage_environment::Model;
use tutelage_schemas::experiment::Experiment;
use tutelage_schemas::{Outcome, PluginSpec, RunId};
use tutelage_sim::{plan, runner};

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
        /// Also write every session to this SQLite file, as the recorder would.
        #[arg(long)]
        db: Option<PathBuf>,
    },
    /// Run the environment service.
    Environment {
        #[command(flatten)]
        bus: BusOptions,
    },
    /// Run the learner service.
    Learner {
        #[command(flatten)]
        bus: BusOptions,
    },
    /// Run the teacher service (simulated teachers).
    Teacher {
        #[command(flatten)]
        bus: BusOptions,
    },
    /// Run the recorder service, writing every run to a SQLite file.
    Recorder {
        #[command(flatten)]
        bus: BusOptions,
        #[arg(long, default_value = "tutelage.db")]
        db: PathBuf,
        /// How much of the CPU the recorder claims. It is on no step's path: by default it
        /// takes only what the services leave (see the README's performance section), and
        /// confirms a run complete once it is written, however far behind it is.
        #[arg(long, value_enum, default_value_t = serve::recorder::Priority::Idle)]
        priority: serve::recorder::Priority,
    },
    /// Start the four services as separate processes on loopback, until SIGINT or SIGTERM.
    Up {
        /// Where the recorder listens and the others (and `tutelage experiment`) connect.
        #[arg(long, default_value = DEFAULT_HUB)]
        listen: String,
        #[arg(long, default_value = "tutelage.db")]
        db: PathBuf,
    },
    /// Run a Zenoh router from a configuration file (authentication, access control, TLS), for
    /// machines beyond this one: `deploy/zenoh/router.json5`.
    Router {
        #[arg(long)]
        config: PathBuf,
        /// Listen here instead of the file's endpoints.
        #[arg(long)]
        listen: Vec<String>,
    },
    /// Run an experiment file on the services: the running ones at --connect, or, when none
    /// answer there, four started for it. Prints each condition's summary.
    Experiment {
        file: PathBuf,
        /// Join as a client of a router (with --zenoh-config for its credentials).
        #[arg(long)]
        client: bool,
        #[arg(long = "zenoh-config")]
        zenoh_config: Option<PathBuf>,
        /// Where running services are found.
        #[arg(long, default_value = DEFAULT_HUB)]
        connect: String,
        /// The database, when the services are started for this experiment.
        #[arg(long, default_value = "tutelage.db")]
        db: PathBuf,
        /// Sessions played at once.
        #[arg(long, default_value_t = 16)]
        window: usize,
        /// Override the file's number of teachers per condition.
        #[arg(long)]
        teachers: Option<u32>,
    },
    /// Run a study with people: each participant who opens the address consents, then teaches a
    /// fresh run of a condition chosen by balanced randomization, in real time.
    Study {
        file: PathBuf,
        /// Where the web page is served, e.g. 127.0.0.1:8080 (0.0.0.0:8080 for other machines).
        #[arg(long, default_value = "127.0.0.1:8080")]
        listen: String,
        /// Where running services are found; without any there, four are started.
        #[arg(long, default_value = DEFAULT_HUB)]
        connect: String,
        #[arg(long, default_value = "tutelage.db")]
        db: PathBuf,
        /// Join as a client of a router (with --zenoh-config for its credentials).
        #[arg(long)]
        client: bool,
        #[arg(long = "zenoh-config")]
        zenoh_config: Option<PathBuf>,
    },
    /// Serve the teaching page for one running run (for a remote teacher).
    Teach {
        #[arg(long)]
        run: String,
        /// Where the web page is served.
        #[arg(long, default_value = "127.0.0.1:8080")]
        listen: String,
        #[command(flatten)]
        bus: BusOptions,
    },
    /// Change the feedback strategy of running learners.
    Strategy {
        #[command(subcommand)]
        what: StrategyCommand,
    },
    /// Table I for an experiment in the database: each condition against the baseline.
    Compare {
        #[arg(long, default_value = "tutelage.db")]
        db: PathBuf,
        /// The experiment (default: the only one in the database).
        #[arg(long)]
        experiment: Option<String>,
        /// The condition the others are compared with.
        #[arg(long)]
        baseline: Option<String>,
        #[arg(long, value_enum, default_value = "table")]
        format: FormatArg,
    },
    /// Write the figures of an experiment as SVG files.
    Plot {
        #[arg(long, default_value = "tutelage.db")]
        db: PathBuf,
        #[arg(long)]
        experiment: Option<String>,
        #[arg(long, default_value = "figures")]
        out: PathBuf,
    },
    /// Write the per-session measures and the raw events of an experiment as CSV files.
    Export {
        #[arg(long, default_value = "tutelage.db")]
        db: PathBuf,
        #[arg(long)]
        experiment: Option<String>,
        #[arg(long, default_value = "export")]
        out: PathBuf,
    },
    /// Benchmarks that start real processes and print their figures.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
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
enum BenchCommand {
    /// Steps per second of one lockstep run across processes, in memory, and the transport's limit.
    Bus {
        /// Training actions of each lockstep run.
        #[arg(long, default_value_t = 5000)]
        actions: u32,
        /// Rounds of (ping-pongs, one run); the medians are compared.
        #[arg(long, default_value_t = 5)]
        rounds: u32,
    },
    /// Recorder ingest under concurrent runs, against a plain multi-row insert.
    Recorder {
        #[arg(long, default_value_t = 64)]
        runs: u32,
        #[arg(long, default_value_t = 1000)]
        actions: u32,
    },
    /// `tutelage compare` on a database of many sessions.
    Compare {
        #[arg(long, default_value_t = 1000)]
        sessions: u32,
    },
    /// The echo side of the ping-pong (started by `bench bus`).
    #[command(hide = true)]
    Pong {
        #[arg(long)]
        connect: String,
    },
    /// One role of the bare relay (started by `bench bus`).
    #[command(hide = true)]
    Relay {
        #[arg(long, value_enum)]
        role: crate::bench::RelayRole,
        #[arg(long)]
        connect: Vec<String>,
        #[arg(long)]
        listen: String,
    },
}

#[derive(Subcommand)]
enum StrategyCommand {
    /// `tutelage strategy set --run R undo`, or `--experiment E --condition C undo`: the change
    /// takes effect at the run's next decision and keeps its value function.
    Set {
        #[arg(long, conflicts_with_all = ["experiment", "condition"])]
        run: Option<String>,
        #[arg(long, requires = "condition")]
        experiment: Option<String>,
        #[arg(long, requires = "experiment")]
        condition: Option<String>,
        strategy: String,
        /// A strategy parameter, name=value (repeatable).
        #[arg(long = "param", value_parser = parse_param)]
        params: Vec<(String, f64)>,
        #[arg(long, default_value = DEFAULT_HUB)]
        connect: String,
    },
}

fn parse_param(s: &str) -> Result<(String, f64), String> {
    let (k, v) = s.split_once('=').ok_or("expected name=value")?;
    Ok((k.to_owned(), v.parse().map_err(|e| format!("{v}: {e}"))?))
}

#[derive(Subcommand)]
enum KitchenCommand {
    /// State counts, actions per state, and the shortest successful sequence.
    Stats,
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
    match cli.command {
        Command::Environment { bus } => service(bus, "environment", |b| async move {
            Ok(serve::environment::run(b).await?)
        }),
        Command::Learner { bus } => service(bus, "learner", |b| async move {
            Ok(serve::learner::run(b).await?)
        }),
        Command::Teacher { bus } => service(bus, "teacher", |b| async move {
            Ok(serve::teacher::run(b).await?)
        }),
        Command::Recorder { bus, db, priority } => {
            serve::recorder::set_priority(priority)?;
            service(bus, "recorder", |b| async move {
                Ok(serve::recorder::run(b, db).await?)
            })
        }
        Command::Up { listen, db } => runtime()?.block_on(up(listen, db)),
        Command::Experiment {
            file,
            client,
            zenoh_config,
            connect,
            db,
            window,
            teachers,
        } => runtime()?.block_on(experiment(
            file,
            connect,
            db,
            window,
            teachers,
            client,
            zenoh_config,
        )),
        Command::Router { config, listen } => runtime()?.block_on(router(config, listen)),
        Command::Study {
            file,
            listen,
            connect,
            db,
            client,
            zenoh_config,
        } => runtime()?.block_on(study(file, listen, connect, db, client, zenoh_config)),
        Command::Teach { run, listen, bus } => runtime()?.block_on(teach(run, listen, bus)),
        Command::Compare {
            db,
            experiment,
            baseline,
            format,
        } => runtime()?.block_on(async move {
            let mut conn = open_existing(&db).await?;
            let c = tutelage_analysis::compare::compare(
                &mut conn,
                experiment.as_deref(),
                baseline.as_deref(),
            )
            .await?;
            print!("{}", tutelage_analysis::compare::render(&c, format.into()));
            Ok(())
        }),
        Command::Plot {
            db,
            experiment,
            out,
        } => runtime()?.block_on(async move {
            let mut conn = open_existing(&db).await?;
            let e = only_experiment(&mut conn, experiment).await?;
            for p in tutelage_analysis::plot::plot(&mut conn, &e, &out).await? {
                println!("{}", p.display());
            }
            Ok(())
        }),
        Command::Export {
            db,
            experiment,
            out,
        } => runtime()?.block_on(async move {
            let mut conn = open_existing(&db).await?;
            let e = only_experiment(&mut conn, experiment).await?;
            for (p, n) in tutelage_analysis::export::export(&mut conn, &e, &out).await? {
                println!("{} ({n} rows)", p.display());
            }
            Ok(())
        }),
        Command::Bench { what } => runtime()?.block_on(async move {
            match what {
                BenchCommand::Bus { actions, rounds } => crate::bench::bus(actions, rounds).await,
                BenchCommand::Recorder { runs, actions } => {
                    crate::bench::recorder(runs, actions).await
                }
                BenchCommand::Pong { connect } => crate::bench::pong(connect).await,
                BenchCommand::Relay {
                    role,
                    connect,
                    listen,
                } => crate::bench::relay(role, connect, listen).await,
                BenchCommand::Compare { sessions } => crate::bench::compare(sessions).await,
            }
        }),
        Command::Strategy {
            what:
                StrategyCommand::Set {
                    run,
                    experiment,
                    condition,
                    strategy,
                    params,
                    connect,
                },
        } => runtime()?.block_on(strategy_set(
            run, experiment, condition, strategy, params, connect,
        )),
        Command::Kitchen {
            what: KitchenCommand::Stats,
        } => kitchen_stats(),
        Command::Simulate {
            teachers,
            seed,
            experiment,
            threads,
            db,
        } => simulate(teachers, seed, experiment, threads, db),
        Command::Trace {
            experiment,
            run,
            limit,
        } => trace(experiment, &run, limit),
    }
}

fn kitchen_stats() -> Result<()> {
    let k = Kitchen::default();
    let g = StateGraph::explore(&k);
    let counts: Vec<usize> = g.states.iter().map(|s| k.available(*s).len()).collect();
    let path = g
        .shortest_path(Outcome::Goal)
        .context("the goal is unreachable")?;
    println!("Sophie's Kitchen");
    println!("  state variables: agent location (3), flour (4), eggs (4), bowl (4), spoon (4), tray (4),");
    println!("                   bowl contents (5), tray contents (3)");
    println!(
        "  product of the variables' domains:          {}",
        k.state_space()
    );
    println!(
        "  reachable from the initial state (BFS):     {} non-terminal states",
        g.states.len()
    );
    println!(
        "  terminal states reached by one more action: {} goal, {} disaster",
        g.terminal_states(Outcome::Goal),
        g.terminal_states(Outcome::Disaster)
    );
    println!(
        "  actions per reachable state:                {} to {}",
        counts.iter().min().unwrap(),
        counts.iter().max().unwrap()
    );
    println!(
        "  shortest successful sequence:               {} actions",
        path.len()
    );
    for (i, a) in path.iter().enumerate() {
        println!("    {:>2}. {}", i + 1, k.action_name(*a));
    }
    Ok(())
}

fn read_experiment(path: &Option<PathBuf>) -> Result<(String, String)> {
    match path {
        Some(p) => Ok((
            p.display().to_string(),
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )),
        None => Ok((
            "deploy/experiments/table1.toml (built in)".into(),
            plan::TABLE1.to_owned(),
        )),
    }
}

fn simulate(
    teachers: Option<u32>,
    seed: Option<u64>,
    experiment: Option<PathBuf>,
    threads: usize,
    db: Option<PathBuf>,
) -> Result<()> {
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
    eprintln!(
        "{}: {} conditions x {} teachers x {} replicates = {} sessions, seed {}",
        e.name,
        e.conditions.len(),
        e.teachers,
        e.replicates,
        runs.len(),
        e.seed
    );
    let t0 = Instant::now();
    let results = runner::run_all(&runs, threads, true)?;
    let steps: usize = results.iter().map(|r| r.record.steps().len()).sum();
    let secs = t0.elapsed().as_secs_f64();
    eprintln!(
        "  {steps} steps in {secs:.2} s ({:.0} steps/s)",
        steps as f64 / secs
    );
    let conditions: Vec<String> = e.conditions.iter().map(|c| c.name.clone()).collect();
    let sessions: Vec<_> = results
        .iter()
        .map(|r| (r.spec.condition.clone(), r.measures))
        .collect();
    print!("{}", report::summary(&sessions, &conditions));
    if let Some(db) = db {
        anyhow::ensure!(
            !db.exists(),
            "{} exists already: simulate writes a new database",
            db.display()
        );
        runtime()?.block_on(crate::record::record(&runs, &db))?;
        eprintln!("  every session written to {}", db.display());
    }
    Ok(())
}

fn trace(experiment: Option<PathBuf>, run: &str, limit: usize) -> Result<()> {
    let (name, text) = read_experiment(&experiment)?;
    let (_, runs) = plan::load(&text).with_context(|| format!("{name} is refused"))?;
    let spec = runs
        .iter()
        .find(|r| r.run.as_str() == run)
        .with_context(|| format!("{name} has no run {run}"))?;
    let result = runner::run_session(spec)?;
    let model = tutelage_environment::make_model(&spec.environment)?;
    for s in result.record.steps().iter().take(limit) {
        let action = s
            .action
            .map_or("END TRAINING".to_owned(), |a| model.action_name(a));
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

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

/// Runs one service until it is asked to stop. A service started without endpoints listens on
/// a free loopback port.
fn service<F, Fut>(mut opts: BusOptions, name: &'static str, body: F) -> Result<()>
where
    F: FnOnce(Bus) -> Fut,
    Fut: std::future::Future<Output = Result<()>>,
{
    runtime()?.block_on(async move {
        if opts.listen.is_empty() && !opts.client {
            opts.listen.push(crate::bus::free_loopback_endpoint()?);
        }
        let bus = Bus::open(&opts, name).await?;
        tracing::info!(service = name, instance = %bus.instance, listen = ?opts.listen, connect = ?opts.connect, "joined the bus");
        body(bus.clone()).await?;
        bus.session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        Ok(())
    })
}

async fn up(listen: String, db: PathBuf) -> Result<()> {
    anyhow::ensure!(
        !is_listening(&listen),
        "something already listens on {listen}: are the services up already?"
    );
    let mut services = Services::spawn(Some(listen.clone()), &db, false).await?;
    let bus = Bus::open(
        &BusOptions {
            connect: vec![listen.clone()],
            ..Default::default()
        },
        "up",
    )
    .await?;
    services
        .wait_ready(&bus.session, std::time::Duration::from_secs(30))
        .await?;
    eprintln!(
        "tutelage: the four services are up; the hub is {listen}, the database {}",
        db.display()
    );
    eprintln!("tutelage: run an experiment with `tutelage experiment FILE`; stop with Ctrl-C");
    tokio::select! {
        _ = shutdown_signal() => {}
        name = services.any_exit() => eprintln!("tutelage: the {name} exited; stopping the others"),
    }
    drop(bus);
    services.stop().await;
    Ok(())
}

async fn experiment(
    file: PathBuf,
    connect: String,
    db: PathBuf,
    window: usize,
    teachers: Option<u32>,
    client: bool,
    zenoh_config: Option<PathBuf>,
) -> Result<()> {
    let text =
        std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let mut e =
        Experiment::parse(&text).with_context(|| format!("{} is refused", file.display()))?;
    if let Some(t) = teachers {
        anyhow::ensure!(t >= 1, "--teachers must be at least 1");
        e.teachers = t;
    }
    let runs = plan::plan(&e).with_context(|| format!("{} is refused", file.display()))?;
    let started_here = !is_listening(&connect);
    let (services, hub) = if !started_here {
        eprintln!("tutelage: using the services at {connect}");
        (None, connect)
    } else {
        eprintln!(
            "tutelage: no services at {connect}; starting four for this experiment (database {})",
            db.display()
        );
        let s = Services::spawn(None, &db, true).await?;
        let hub = s.hub.clone();
        (Some(s), hub)
    };
    let bus = Bus::open(
        &BusOptions {
            connect: vec![hub],
            listen: if client {
                vec![]
            } else {
                vec![crate::bus::free_loopback_endpoint()?]
            },
            client,
            zenoh_config,
        },
        "experiment",
    )
    .await?;
    let result = async {
        services_ready(&bus, services.as_ref()).await?;
        eprintln!(
            "{}: {} conditions x {} teachers x {} replicates = {} sessions",
            e.name,
            e.conditions.len(),
            e.teachers,
            e.replicates,
            runs.len()
        );
        let t0 = Instant::now();
        let results = submit::run_all(
            &bus,
            &runs,
            window,
            true,
            std::time::Duration::from_secs(120),
        )
        .await?;
        let steps: u64 = results
            .iter()
            .map(|(_, m)| u64::from(m.actions + m.test_actions))
            .sum();
        eprintln!(
            "  {} sessions, {steps} actions recorded in {:.1} s",
            results.len(),
            t0.elapsed().as_secs_f64()
        );
        anyhow::Ok(results)
    }
    .await;
    if let Some(s) = services {
        s.stop().await;
    }
    let results = result?;
    let conditions: Vec<String> = e.conditions.iter().map(|c| c.name.clone()).collect();
    let sessions: Vec<_> = results
        .iter()
        .map(|(s, m)| (s.condition.clone(), *m))
        .collect();
    print!("{}", report::summary(&sessions, &conditions));
    if started_here && conditions.len() > 1 {
        let mut conn = open_existing(&db).await?;
        let c = tutelage_analysis::compare::compare(&mut conn, Some(&e.name), Some(&e.baseline))
            .await?;
        print!(
            "{}",
            tutelage_analysis::compare::render(&c, tutelage_analysis::compare::Format::Table)
        );
        println!(
            "\nThe database is {}; `tutelage compare --db {}` prints this again.",
            db.display(),
            db.display()
        );
    } else {
        println!(
            "\n`tutelage compare --experiment {}` on the services' database prints Table I.",
            e.name
        );
    }
    Ok(())
}

/// Opens an existing Tutelage database for reading (refusing a file that is not one).
async fn open_existing(db: &std::path::Path) -> Result<sqlx::SqliteConnection> {
    Ok(tutelage_store::open_read_only(db).await?)
}

async fn only_experiment(
    conn: &mut sqlx::SqliteConnection,
    named: Option<String>,
) -> Result<String> {
    if let Some(e) = named {
        return Ok(e);
    }
    let all: Vec<String> = sqlx::query_scalar("SELECT name FROM experiments ORDER BY 1")
        .fetch_all(conn)
        .await?;
    match all.as_slice() {
        [one] => Ok(one.clone()),
        [] => anyhow::bail!("the database holds no experiment"),
        many => anyhow::bail!(
            "the database holds several experiments ({}): name one with --experiment",
            many.join(", ")
        ),
    }
}

/// Waits a little for the services' liveliness tokens to reach a fresh session.
/// Waits until the services are on the bus: the ones started here, or any instance of each.
async fn services_ready(bus: &Bus, started: Option<&Services>) -> Result<()> {
    match started {
        Some(s) => Ok(s
            .wait_ready(&bus.session, std::time::Duration::from_secs(30))
            .await?),
        None => wait_for_instances(bus).await,
    }
}

async fn wait_for_instances(bus: &Bus) -> Result<()> {
    let t0 = Instant::now();
    loop {
        match submit::instances(bus).await {
            Ok(_) => return Ok(()),
            Err(e) if t0.elapsed() > std::time::Duration::from_secs(10) => return Err(e.into()),
            Err(_) => tokio::time::sleep(std::time::Duration::from_millis(200)).await,
        }
    }
}

async fn strategy_set(
    run: Option<String>,
    experiment: Option<String>,
    condition: Option<String>,
    strategy: String,
    params: Vec<(String, f64)>,
    connect: String,
) -> Result<()> {
    let mut spec = PluginSpec::named(&strategy);
    for (k, v) in params {
        spec = spec.with(&k, v);
    }
    tutelage_learner::check_strategy_for_any(&spec).context("the strategy is refused")?;
    let target = match (run, experiment, condition) {
        (Some(r), _, _) => StrategyTarget::Run(RunId::new(r)?),
        (None, Some(experiment), Some(condition)) => StrategyTarget::Condition {
            experiment,
            condition,
        },
        _ => anyhow::bail!("name a run (--run) or a condition (--experiment and --condition)"),
    };
    let bus = Bus::open(
        &BusOptions {
            connect: vec![connect],
            listen: vec![crate::bus::free_loopback_endpoint()?],
            ..Default::default()
        },
        "cli",
    )
    .await?;
    wait_for_instances(&bus).await?;
    submit::set_strategy(&bus, target, spec).await?;
    // Give the message time to leave before the session closes.
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    bus.session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    eprintln!("tutelage: strategy change sent");
    Ok(())
}

async fn study(
    file: PathBuf,
    listen: String,
    connect: String,
    db: PathBuf,
    client: bool,
    zenoh_config: Option<PathBuf>,
) -> Result<()> {
    let text =
        std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let (e, _) = plan::load(&text).with_context(|| format!("{} is refused", file.display()))?;
    anyhow::ensure!(
        e.teacher_model == crate::HUMAN,
        "{}: a study needs [teacher] model = \"human\"",
        file.display()
    );
    let services = if is_listening(&connect) {
        None
    } else {
        eprintln!(
            "tutelage: no services at {connect}; starting four for this study (database {})",
            db.display()
        );
        Some(Services::spawn(Some(connect.clone()), &db, false).await?)
    };
    let listen_bus = if client {
        vec![]
    } else {
        vec![crate::bus::free_loopback_endpoint()?]
    };
    let bus = Bus::open(
        &BusOptions {
            connect: vec![connect],
            listen: listen_bus,
            client,
            zenoh_config,
        },
        "gateway",
    )
    .await?;
    services_ready(&bus, services.as_ref()).await?;
    eprintln!(
        "tutelage: study {} ({} conditions) open at http://{listen}/",
        e.name,
        e.conditions.len()
    );
    let gateway = crate::gateway::Gateway::new(bus, Some(crate::gateway::Study::new(e)));
    let served = crate::gateway::serve(gateway, &listen).await;
    if let Some(s) = services {
        s.stop().await;
    }
    Ok(served?)
}

async fn teach(run: String, listen: String, mut opts: BusOptions) -> Result<()> {
    let run = RunId::new(run)?;
    if opts.listen.is_empty() && !opts.client {
        opts.listen.push(crate::bus::free_loopback_endpoint()?);
    }
    let bus = Bus::open(&opts, "gateway").await?;
    let gateway = crate::gateway::Gateway::new(bus, None);
    let token = gateway.serve_run(run.clone(), &PluginSpec::named("kitchen"))?;
    eprintln!("tutelage: teaching page for {run} at http://{listen}/teach?token={token}");
    Ok(crate::gateway::serve(gateway, &listen).await?)
}

async fn router(config: PathBuf, listen: Vec<String>) -> Result<()> {
    let opts = BusOptions {
        listen,
        zenoh_config: Some(config.clone()),
        ..Default::default()
    };
    let session = crate::bus::open_as(&opts, "router").await?;
    eprintln!(
        "tutelage: zenoh router {} up ({})",
        session.zid(),
        config.display()
    );
    shutdown_signal().await;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    Ok(())
}

/// How `compare` prints ([`tutelage_analysis::compare::Format`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum FormatArg {
    Table,
    Markdown,
    Csv,
    Json,
}

impl From<FormatArg> for tutelage_analysis::compare::Format {
    fn from(f: FormatArg) -> Self {
        use tutelage_analysis::compare::Format;
        match f {
            FormatArg::Table => Format::Table,
            FormatArg::Markdown => Format::Markdown,
            FormatArg::Csv => Format::Csv,
            FormatArg::Json => Format::Json,
        }
    }
}
