//! The options by which a command joins the bus, declared once and flattened into each command.

use anyhow::Result;
use std::path::PathBuf;
use tutelage_bus::{free_loopback_endpoint, Bus, BusConfig, DEFAULT_HUB};

/// A service's place on the bus: where it listens, what it connects to.
#[derive(Debug, Clone, clap::Args)]
pub struct BusArgs {
    /// Endpoints to listen on, e.g. tcp/127.0.0.1:7450 (repeatable). Default: a free loopback
    /// port (none for a client).
    #[arg(long = "listen")]
    pub listen: Vec<String>,
    /// Endpoints to connect to (repeatable).
    #[arg(long = "connect")]
    pub connect: Vec<String>,
    #[command(flatten)]
    pub auth: ClientArgs,
}

/// Joining through a router: as a Zenoh client, with a configuration file for its credentials.
#[derive(Debug, Clone, clap::Args)]
pub struct ClientArgs {
    /// Join as a Zenoh client of a router instead of as a peer.
    #[arg(long)]
    pub client: bool,
    /// A Zenoh configuration file (JSON5) to start from: credentials, TLS, a router's address.
    #[arg(long = "zenoh-config")]
    pub zenoh_config: Option<PathBuf>,
}

/// A command that talks to running services: the hub it connects to.
#[derive(Debug, Clone, clap::Args)]
pub struct HubArgs {
    /// Where running services are found.
    #[arg(long, default_value = DEFAULT_HUB)]
    pub connect: String,
    #[command(flatten)]
    pub auth: ClientArgs,
}

/// Listens on a free loopback port unless the process is a client (which listens on nothing).
fn listen_unless_client(listen: Vec<String>, client: bool) -> Result<Vec<String>> {
    Ok(if listen.is_empty() && !client {
        vec![free_loopback_endpoint()?]
    } else {
        listen
    })
}

impl BusArgs {
    pub fn config(self) -> Result<BusConfig> {
        Ok(BusConfig {
            listen: listen_unless_client(self.listen, self.auth.client)?,
            connect: self.connect,
            client: self.auth.client,
            zenoh_config: self.auth.zenoh_config,
        })
    }
}

impl HubArgs {
    pub fn config(&self) -> Result<BusConfig> {
        Ok(BusConfig {
            listen: listen_unless_client(Vec::new(), self.auth.client)?,
            connect: vec![self.connect.clone()],
            client: self.auth.client,
            zenoh_config: self.auth.zenoh_config.clone(),
        })
    }

    /// Joins the bus as `role` (the name in its log lines).
    pub async fn open(&self, role: &'static str) -> Result<Bus> {
        Ok(Bus::open(&self.config()?, role).await?)
    }
}
