//! `tutelage experiment FILE`: an experiment played on the services (the running ones, or four
//! started for it), its summary and, on a database of its own, Table I.

use super::analysis::open_existing;
use super::bus_args::HubArgs;
use super::{close, load_experiment, runtime, Execute};
use crate::process::is_listening;
use crate::submit;
use crate::up::Services;
use anyhow::Result;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tutelage_analysis::compare;
use tutelage_analysis::summary::summary;
use tutelage_bus::Bus;

/// Run an experiment file on the services: the running ones at --connect, or, when none
/// answer there, four started for it. Prints each condition's summary.
#[derive(clap::Args)]
pub struct ExperimentCmd {
    file: PathBuf,
    #[command(flatten)]
    hub: HubArgs,
    /// The database, when the services are started for this experiment.
    #[arg(long, default_value = "tutelage.db")]
    db: PathBuf,
    /// Sessions played at once.
    #[arg(long, default_value_t = 16)]
    window: usize,
    /// Override the file's number of teachers per condition.
    #[arg(long)]
    teachers: Option<u32>,
    /// Seconds without a new recorded step after which a run is judged stalled: its attempt is
    /// aborted and a simulated run played again. A slow run that makes progress never is.
    #[arg(long, default_value_t = 60)]
    stall: u64,
    /// Remove everything the database holds of an experiment of this name first (its runs and
    /// their rows, its plan), so that a changed file can be run under the same name. Only with
    /// the database of the services started for this experiment (`--db`).
    #[arg(long)]
    replace: bool,
}

/// Waits until the services are on the bus: the ones started here, or any instance of each.
pub async fn services_ready(bus: &Bus, started: Option<&Services>) -> Result<()> {
    match started {
        Some(s) => Ok(s.wait_ready(&bus.session, Duration::from_secs(30)).await?),
        None => Ok(submit::wait_for_instances(bus, Duration::from_secs(10)).await?),
    }
}

impl Execute for ExperimentCmd {
    fn execute(self) -> Result<()> {
        runtime()?.block_on(self.run())
    }
}

impl ExperimentCmd {
    async fn run(self) -> Result<()> {
        let (_, e, runs) = load_experiment(Some(&self.file), self.teachers, None)?;
        let connect = &self.hub.connect;
        let started_here = !is_listening(connect);
        let mut hub = self.hub.clone();
        if self.replace {
            anyhow::ensure!(
                started_here,
                "--replace removes rows from the database, which here is the running services' \
                 (at {connect}): stop them, or run the changed file under another name"
            );
            let mut store = tutelage_store::SqliteStore::open(&self.db).await?;
            let n = store.remove_experiment(&e.name).await?;
            store.close().await?;
            eprintln!(
                "tutelage: removed experiment {:?} ({n} runs) from {}",
                e.name,
                self.db.display()
            );
        }
        let mut services = if started_here {
            eprintln!(
                "tutelage: no services at {connect}; starting four for this experiment (database {})",
                self.db.display()
            );
            let s = Services::spawn(None, &self.db, true).await?;
            hub.connect = s.hub.clone();
            Some(s)
        } else {
            eprintln!("tutelage: using the services at {connect}");
            None
        };
        let bus = hub.open("experiment").await?;
        services_ready(&bus, services.as_ref()).await?;
        let result = async {
            eprintln!(
                "{}: {} conditions x {} teachers x {} replicates = {} sessions",
                e.name,
                e.conditions.len(),
                e.teachers,
                e.replicates,
                runs.len()
            );
            // A person teaches each run from its page: say how to open it.
            for r in runs.iter().filter(|r| r.taught_by_a_person()) {
                let wait = r.protocol.pacing.wait_ms();
                eprintln!(
                    "  {run} waits for its teacher; their page: tutelage teach --run {run} --wait-ms {wait} --connect {hub} --listen 127.0.0.1:8080\n    (from another machine, through the lab's router: --client --connect tcp/ROUTER:7447 --zenoh-config teacher.json5 with the teacher's own user, deploy/README.md section 4)",
                    run = r.run,
                    hub = hub.connect,
                );
            }
            let t0 = Instant::now();
            let report = submit::run_all(
                &bus,
                &runs,
                self.window,
                true,
                Duration::from_secs(self.stall),
            )
            .await?;
            let complete = report.complete();
            let steps: u64 = complete
                .iter()
                .map(|(_, m)| u64::from(m.actions + m.test_actions))
                .sum();
            let counts: Vec<String> = report
                .counts()
                .iter()
                .map(|(k, n)| format!("{n} {k}"))
                .collect();
            eprintln!(
                "  {} sessions ended in {:.1} s: {} ({steps} actions recorded); {} already recorded, {} cut short before and played again whole, {} attempts played again, {} runs handed to another recorder",
                report.runs.len(),
                t0.elapsed().as_secs_f64(),
                counts.join(", "),
                report.already,
                report.resumed,
                report.retried,
                report.handed_over,
            );
            for p in report.problems() {
                eprintln!("  {p}");
            }
            // The summary counts what the database holds: asked of the files, not remembered.
            let disagree = submit::verify(&bus, &report).await?;
            for d in &disagree {
                eprintln!("  {d}");
            }
            anyhow::ensure!(
                disagree.is_empty(),
                "{} runs announced complete are not complete in the database (above): the record is not what the services said; run the same command again to play them again",
                disagree.len()
            );
            anyhow::Ok(report)
        };
        // The services started here are supervised like `up`'s: one that dies is started again.
        // Ctrl-C (or SIGTERM) ends the submission; what happens to its runs is said.
        let interrupted = tutelage_bus::shutdown_signal();
        let result = match services.as_mut() {
            Some(s) => tokio::select! {
                r = result => Some(r),
                _ = interrupted => None,
                _ = s.supervise(std::future::pending()) => unreachable!("supervises until dropped"),
            },
            None => tokio::select! {
                r = result => Some(r),
                _ = interrupted => None,
            },
        };
        let own = services.is_some();
        if let Some(s) = services {
            s.stop().await;
        }
        close(&bus.session).await?;
        let Some(result) = result else {
            if own {
                eprintln!(
                    "tutelage: interrupted; the services it started have stopped and committed what they received ({}). The runs not finished stay there as running; the same command again answers the finished ones at once and plays the others again whole.",
                    self.db.display()
                );
            } else {
                eprintln!(
                    "tutelage: interrupted; the runs already started keep playing on the services at {connect}. The same command again answers the finished ones at once and plays the others again whole."
                );
            }
            std::process::exit(130);
        };
        let report = result?;
        let conditions: Vec<String> = e.conditions.iter().map(|c| c.name.clone()).collect();
        let sessions: Vec<_> = report
            .complete()
            .into_iter()
            .map(|(s, m)| (s.condition, m))
            .collect();
        print!("{}", summary(&sessions, &conditions));
        if started_here && conditions.len() > 1 {
            let mut conn = open_existing(&self.db).await?;
            let c = compare::compare(&mut conn, Some(&e.name), Some(&e.baseline)).await?;
            print!("{}", compare::render(&c, compare::Format::Table));
            println!(
                "\nThe database is {}; `tutelage compare --db {}` prints this again.",
                self.db.display(),
                self.db.display()
            );
        } else {
            println!(
                "\n`tutelage compare --experiment {}` on the services' database prints Table I.",
                e.name
            );
        }
        if !report.all_complete() {
            anyhow::bail!(
                "{} of {} sessions did not end complete (above); the summary counts only the complete ones",
                report.runs.len() - sessions.len(),
                report.runs.len()
            );
        }
        Ok(())
    }
}
