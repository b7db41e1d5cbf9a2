//! `tutelage up`: the four services as child processes on loopback, until SIGINT or SIGTERM.

use super::{runtime, Execute};
use crate::process::is_listening;
use crate::up::Services;
use anyhow::Result;
use std::path::PathBuf;
use tutelage_bus::{shutdown_signal, Bus, BusConfig, DEFAULT_HUB};

/// Start the four services as separate processes on loopback, until SIGINT or SIGTERM; a
/// service that dies is started again (with a growing wait while it keeps dying).
#[derive(clap::Args)]
pub struct Up {
    /// Where the recorder listens and the others (and `tutelage experiment`) connect.
    #[arg(long, default_value = DEFAULT_HUB)]
    listen: String,
    #[arg(long, default_value = "tutelage.db")]
    db: PathBuf,
    /// Also start this many workers (`tutelage worker`): an experiment with no person in it is
    /// then played by them, whole runs at a time, instead of by the services.
    #[arg(long, default_value_t = 0)]
    workers: usize,
}

impl Execute for Up {
    fn execute(self) -> Result<()> {
        runtime()?.block_on(self.run())
    }
}

impl Up {
    async fn run(self) -> Result<()> {
        let Up {
            listen,
            db,
            workers,
        } = self;
        anyhow::ensure!(
            !is_listening(&listen),
            "something already listens on {listen}: are the services up already?"
        );
        let mut services =
            Services::spawn_only(Some(listen.clone()), &db, false, &Services::FOUR, workers)
                .await?;
        let bus = Bus::open(
            &BusConfig {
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
            "tutelage: the four services are up{}; the hub is {listen}, the database {}",
            if workers > 0 {
                format!(
                    ", and {workers} worker{}",
                    if workers == 1 { "" } else { "s" }
                )
            } else {
                String::new()
            },
            db.display()
        );
        let pids: Vec<String> = services
            .pids()
            .iter()
            .map(|(name, pid)| format!("{name} {pid}"))
            .collect();
        eprintln!("tutelage: process ids: {}", pids.join(", "));
        eprintln!("tutelage: run an experiment with `tutelage experiment FILE`; stop with Ctrl-C");
        // A service that dies is started again; the others keep running.
        services.supervise(shutdown_signal()).await;
        drop(bus);
        services.stop().await;
        Ok(())
    }
}
