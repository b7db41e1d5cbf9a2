//! The thin layer between the service cores and Zenoh.
//!
//! Opening a session (peer or client, multicast scouting off, explicit endpoints), publishing
//! a message (bincode with the wire version, congestion control `Block`: nothing may be
//! dropped), subscribing into a channel (the Zenoh callback only copies bytes into a channel;
//! decoding and everything slow happen in the service's task), and decoding with the count
//! and the log of every rejected message in one place, [`Bus::decode`].

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tutelage_schemas::codec::{self, Format};
use tutelage_schemas::validate::{Invalid, Validate};
use tutelage_schemas::{keys, Service};
use zenoh::bytes::Encoding;
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("zenoh: {0}")]
    Zenoh(#[from] zenoh::Error),
    #[error("zenoh configuration {key} = {value}: {error}")]
    Config {
        key: String,
        value: String,
        error: String,
    },
    #[error("could not find a free loopback port: {0}")]
    Port(std::io::Error),
}

/// How a process joins the bus. The embedded default is a peer on loopback that listens on a
/// port the OS picks and connects to the endpoints it is given.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct BusOptions {
    /// Endpoints to listen on, e.g. tcp/127.0.0.1:7450 (repeatable). Default for services: a
    /// free loopback port.
    #[arg(long = "listen")]
    pub listen: Vec<String>,
    /// Endpoints to connect to (repeatable).
    #[arg(long = "connect")]
    pub connect: Vec<String>,
    /// Join as a Zenoh client of a router instead of as a peer.
    #[arg(long)]
    pub client: bool,
    /// A Zenoh configuration file (JSON5) to start from: credentials, TLS, a router's address.
    #[arg(long = "zenoh-config")]
    pub zenoh_config: Option<PathBuf>,
}

/// The endpoint where `tutelage up` listens by default, and where `tutelage experiment` and
/// the other commands look for running services.
pub const DEFAULT_HUB: &str = "tcp/127.0.0.1:7450";

/// A free TCP port on loopback, as a Zenoh endpoint. The OS picks the port; it is released
/// just before Zenoh binds it.
pub fn free_loopback_endpoint() -> Result<String, BusError> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(BusError::Port)?;
    let port = l.local_addr().map_err(BusError::Port)?.port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

fn set(config: &mut zenoh::Config, key: &str, value: String) -> Result<(), BusError> {
    config
        .insert_json5(key, &value)
        .map_err(|e| BusError::Config {
            key: key.into(),
            value,
            error: e.to_string(),
        })
}

fn list(v: &[String]) -> String {
    serde_json::to_string(v).expect("strings serialise")
}

pub async fn open_session(opts: &BusOptions) -> Result<Session, BusError> {
    open_as(opts, if opts.client { "client" } else { "peer" }).await
}

/// Opens a session in `mode` ("peer", "client" or "router").
pub async fn open_as(opts: &BusOptions, mode: &str) -> Result<Session, BusError> {
    let mut config = match &opts.zenoh_config {
        Some(p) => zenoh::Config::from_file(p)?,
        None => zenoh::Config::default(),
    };
    set(&mut config, "mode", format!("\"{mode}\""))?;
    set(&mut config, "scouting/multicast/enabled", "false".into())?;
    if !opts.listen.is_empty() {
        set(&mut config, "listen/endpoints", list(&opts.listen))?;
    }
    if !opts.connect.is_empty() {
        set(&mut config, "connect/endpoints", list(&opts.connect))?;
    }
    Ok(zenoh::open(config).await?)
}

/// A sample as it came off the bus, before decoding.
#[derive(Debug)]
pub struct Raw {
    pub key: String,
    pub payload: Vec<u8>,
    pub format: Format,
    /// When the callback took it (µs since the epoch): a service may take messages off its
    /// channel in batches, and the recorder stores this as the feedback's received time.
    pub received_us: u64,
}

/// A service's connection to the bus.
#[derive(Clone)]
pub struct Bus {
    pub session: Session,
    pub service: &'static str,
    pub instance: String,
    rejected: Arc<AtomicU64>,
    by_reason: Arc<std::sync::Mutex<HashMap<String, u64>>>,
    /// A declared publisher per key this instance publishes on. A declared key is sent as a
    /// number and its route is computed once; `session.put` on a string computes the route of
    /// every message again, in the sender and in every receiver.
    publishers: Arc<std::sync::Mutex<HashMap<String, Arc<Publisher<'static>>>>>,
}

impl Bus {
    pub async fn open(opts: &BusOptions, service: &'static str) -> Result<Bus, BusError> {
        let session = open_session(opts).await?;
        let instance = format!("{service}-{}", session.zid());
        Ok(Bus {
            session,
            service,
            instance,
            rejected: Arc::default(),
            by_reason: Arc::default(),
            publishers: Arc::default(),
        })
    }

    /// Publishes a message in the binary wire format. `Block`: a full queue waits, never drops.
    pub async fn put<T: serde::Serialize>(&self, key: &str, msg: &T) -> Result<(), BusError> {
        let publisher = self.publisher(key)?;
        publisher.put(codec::encode(msg)).await?;
        Ok(())
    }

    /// Publishes bytes as they are (the benchmarks' payloads).
    pub async fn put_raw(&self, key: &str, bytes: Vec<u8>) -> Result<(), BusError> {
        self.publisher(key)?.put(bytes).await?;
        Ok(())
    }

    fn publisher(&self, key: &str) -> Result<Arc<Publisher<'static>>, BusError> {
        let mut all = self.publishers.lock().unwrap();
        if let Some(p) = all.get(key) {
            return Ok(p.clone());
        }
        let p = Arc::new(
            self.session
                .declare_publisher(key.to_owned())
                .encoding(Encoding::APPLICATION_OCTET_STREAM)
                .congestion_control(CongestionControl::Block)
                .express(true)
                .wait()?,
        );
        all.insert(key.to_owned(), p.clone());
        Ok(p)
    }

    /// Drops the publishers of a run that is over here.
    pub fn forget(&self, run: &tutelage_schemas::RunId) {
        let prefix = keys::run_prefix(run);
        self.publishers
            .lock()
            .unwrap()
            .retain(|k, _| !k.starts_with(&prefix));
    }

    /// Subscribes to `key_expr`; samples arrive on the returned channel.
    pub async fn subscribe(
        &self,
        key_expr: &str,
    ) -> Result<(zenoh::pubsub::Subscriber<()>, mpsc::UnboundedReceiver<Raw>), BusError> {
        let (tx, rx) = mpsc::unbounded_channel();
        let sub = self
            .session
            .declare_subscriber(key_expr.to_owned())
            .callback(move |sample| {
                let format = if sample
                    .encoding()
                    .to_string()
                    .starts_with("application/json")
                {
                    Format::Json
                } else {
                    Format::Bincode
                };
                let _ = tx.send(Raw {
                    key: sample.key_expr().as_str().to_owned(),
                    payload: sample.payload().to_bytes().into_owned(),
                    format,
                    received_us: now_us(),
                });
            })
            .await?;
        Ok((sub, rx))
    }

    /// Announces this instance with a liveliness token (kept alive as long as it is held).
    pub async fn announce(
        &self,
        service: Service,
    ) -> Result<zenoh::liveliness::LivelinessToken, BusError> {
        Ok(self
            .session
            .liveliness()
            .declare_token(keys::alive(service, &self.instance))
            .await?)
    }

    /// Decodes a binary message of a per-run key, checking that it belongs to that run.
    /// A rejected message is counted and logged with its reason; `None` is returned.
    pub fn decode<T: serde::de::DeserializeOwned + Validate>(&self, raw: &Raw) -> Option<T> {
        let result = match raw.format {
            Format::Bincode => codec::decode::<T>(&raw.payload),
            Format::Json => Err(Invalid::Encoding("application/json".into())),
        };
        self.check(raw, result)
    }

    /// Like [`Bus::decode`] for feedback, which may also be JSON.
    pub fn decode_feedback(&self, raw: &Raw) -> Option<tutelage_schemas::Feedback> {
        self.check(raw, codec::decode_feedback(&raw.payload, raw.format))
    }

    fn check<T: Validate>(&self, raw: &Raw, result: Result<T, Invalid>) -> Option<T> {
        let result = result.and_then(|m| match keys::parse_run_key(&raw.key) {
            Some((run, _)) => tutelage_schemas::validate::on_key(run, m),
            None => Ok(m),
        });
        match result {
            Ok(m) => Some(m),
            Err(e) => {
                self.reject(&raw.key, &e);
                None
            }
        }
    }

    /// Counts and logs a rejected message.
    pub fn reject(&self, key: &str, why: &Invalid) {
        let n = self.rejected.fetch_add(1, Ordering::Relaxed) + 1;
        let kind = why
            .to_string()
            .split(':')
            .next()
            .unwrap_or_default()
            .to_owned();
        *self.by_reason.lock().unwrap().entry(kind).or_default() += 1;
        tracing::warn!(service = self.service, key, reason = %why, rejected_total = n, "rejected message");
    }

    pub fn rejected(&self) -> u64 {
        self.rejected.load(Ordering::Relaxed)
    }

    /// Logs the rejection counts by reason (at shutdown).
    pub fn report(&self) {
        tracing::info!(service = self.service, rejected = self.rejected(), by_reason = ?self.by_reason.lock().unwrap(), "bad messages");
    }
}

/// Resolves when the process is asked to stop (SIGINT or SIGTERM).
pub async fn shutdown_signal() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
}

/// The live instances of each service, from their liveliness tokens.
pub async fn discover(
    session: &Session,
    wait: Duration,
) -> Result<HashMap<Service, Vec<String>>, BusError> {
    let replies = session
        .liveliness()
        .get(keys::all_alive())
        .timeout(wait)
        .await?;
    let mut found: HashMap<Service, Vec<String>> = HashMap::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Some((service, instance)) = keys::parse_alive(sample.key_expr().as_str()) {
                found.entry(service).or_default().push(instance.to_owned());
            }
        }
    }
    for v in found.values_mut() {
        v.sort();
        v.dedup();
    }
    Ok(found)
}

/// Microseconds since the Unix epoch.
pub fn now_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}
