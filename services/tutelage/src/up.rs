//! Starting the four services as separate processes on one machine.
//!
//! The recorder listens on the hub endpoint; the others listen on a loopback port of their own
//! and connect to every service started before them, so every peer reaches every other
//! directly (Zenoh's gossip adds whoever joins later, such as `tutelage experiment`). Each
//! child's log lines are printed with its name in front.

use crate::process::{exe, wait_listening};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};
use tutelage_bus::{discover, free_loopback_endpoint, BusError};
use tutelage_schemas::Service;

#[derive(Debug, thiserror::Error)]
pub enum UpError {
    #[error("starting {0}: {1}")]
    Spawn(&'static str, std::io::Error),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("the services did not all announce themselves within {0:?} (seen: {1})")]
    NotReady(Duration, String),
}

/// The four service processes.
pub struct Services {
    children: Vec<(&'static str, Child)>,
    /// The endpoint the recorder listens on; everyone else connects to it.
    pub hub: String,
    pub db: PathBuf,
}

impl Services {
    /// Starts the four services. `hub`: the endpoint for the recorder to listen on (a free
    /// loopback port when `None`). `quiet`: the children log warnings only, unless `RUST_LOG`
    /// says otherwise (for commands whose own progress is what a user wants to read).
    pub async fn spawn(hub: Option<String>, db: &Path, quiet: bool) -> Result<Services, UpError> {
        let hub = match hub {
            Some(h) => h,
            None => free_loopback_endpoint()?,
        };
        let mut children = Vec::new();
        // Each connects to every one started before it: the mesh is complete from the start,
        // and no message waits for gossip or takes a detour through a third peer.
        // The teacher starts before the learner: Zenoh sends a sample to its subscribers in the
        // order they connected, and of the environment's observation the teacher's copy is on a
        // lockstep step's path (its answer is what the learner waits for), the learner's is not
        // (the README's performance section: 75 µs to the teacher before, 48 µs after).
        let mut earlier: Vec<String> = Vec::new();
        for service in [
            Service::Recorder,
            Service::Environment,
            Service::Teacher,
            Service::Learner,
        ] {
            let name = service.as_str();
            let mut cmd = Command::new(exe());
            cmd.arg(name);
            let listen = if service == Service::Recorder {
                hub.clone()
            } else {
                free_loopback_endpoint()?
            };
            cmd.args(["--listen", &listen]);
            for e in &earlier {
                cmd.args(["--connect", e]);
            }
            if service == Service::Recorder {
                cmd.arg("--db").arg(db);
            }
            if quiet && std::env::var_os("RUST_LOG").is_none() {
                cmd.env("RUST_LOG", "warn,zenoh=error");
            }
            cmd.stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .kill_on_drop(true);
            // SAFETY: prctl(2) in the child between fork and exec, touching no memory: the child
            // is sent SIGTERM when this process dies, however it dies, so no service outlives it.
            unsafe {
                cmd.pre_exec(|| {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                    Ok(())
                });
            }
            let mut child = cmd.spawn().map_err(|e| UpError::Spawn(name, e))?;
            for stream in [
                child
                    .stdout
                    .take()
                    .map(|s| Box::new(s) as Box<dyn tokio::io::AsyncRead + Unpin + Send>),
                child.stderr.take().map(|s| Box::new(s) as _),
            ]
            .into_iter()
            .flatten()
            {
                tokio::spawn(async move {
                    let mut lines = BufReader::new(stream).lines();
                    while let Ok(Some(line)) = lines.next_line().await {
                        eprintln!("[{name:<11}] {line}");
                    }
                });
            }
            children.push((name, child));
            // Each must be listening before the next tries to connect to it.
            wait_listening(&listen, Duration::from_secs(20)).await;
            earlier.push(listen);
        }
        Ok(Services {
            children,
            hub,
            db: db.to_owned(),
        })
    }

    /// Waits until each of the four has announced itself on the bus.
    pub async fn wait_ready(
        &self,
        session: &zenoh::Session,
        limit: Duration,
    ) -> Result<(), UpError> {
        let t0 = Instant::now();
        loop {
            let found = discover(session, Duration::from_millis(500)).await?;
            if Service::ALL
                .iter()
                .all(|s| found.get(s).is_some_and(|v| !v.is_empty()))
            {
                return Ok(());
            }
            if t0.elapsed() > limit {
                return Err(UpError::NotReady(limit, format!("{found:?}")));
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Asks every child to stop (SIGTERM: the recorder writes what it has) and waits for them.
    pub async fn stop(mut self) {
        for (_, child) in &self.children {
            if let Some(pid) = child.id() {
                crate::process::terminate(pid);
            }
        }
        for (name, child) in &mut self.children {
            match tokio::time::timeout(Duration::from_secs(20), child.wait()).await {
                Ok(Ok(status)) if !status.success() => {
                    eprintln!("[{name:<11}] exited with {status}")
                }
                Ok(_) => {}
                Err(_) => {
                    eprintln!("[{name:<11}] did not stop in time; killing it");
                    let _ = child.kill().await;
                }
            }
        }
    }

    /// Waits until any child exits, returning its name.
    pub async fn any_exit(&mut self) -> &'static str {
        loop {
            for (name, child) in &mut self.children {
                if let Ok(Some(_)) = child.try_wait() {
                    return name;
                }
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
}
