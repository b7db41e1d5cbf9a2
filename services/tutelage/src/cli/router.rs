//! `tutelage router`: a Zenoh router from a configuration file, for machines beyond this one.

use super::{close, runtime, Execute};
use anyhow::Result;
use std::path::PathBuf;
use tutelage_bus::{shutdown_signal, BusConfig};

/// Run a Zenoh router from a configuration file (authentication, access control, TLS), for
/// machines beyond this one: `deploy/zenoh/router.json5`.
#[derive(clap::Args)]
pub struct Router {
    #[arg(long)]
    config: PathBuf,
    /// Listen here instead of the file's endpoints.
    #[arg(long)]
    listen: Vec<String>,
}

impl Execute for Router {
    fn execute(self) -> Result<()> {
        runtime()?.block_on(async move {
            let opts = BusConfig {
                listen: self.listen,
                zenoh_config: Some(self.config.clone()),
                ..Default::default()
            };
            let session = tutelage_bus::open_as(&opts, "router").await?;
            eprintln!(
                "tutelage: zenoh router {} up ({})",
                session.zid(),
                self.config.display()
            );
            shutdown_signal().await;
            close(&session).await
        })
    }
}
