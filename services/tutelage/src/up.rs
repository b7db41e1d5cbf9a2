//! Starting the four services as separate processes on one machine.
//!
//! The recorder listens on the hub endpoint; the others listen on a loopback port of their own
//! and connect to every service started before them, so every peer reaches every other
//! directly (Zenoh's gossip adds whoever joins later, such as `tutelage experiment`). Each
//! child's log lines are printed with its name in front. `Services::supervise` starts a
//! service that exits again, on the same endpoint.

use crate::process::{exe, wait_listening, Priority};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};
use tutelage_bus::{free_loopback_endpoint, BusError};
use tutelage_schemas::Service;

#[derive(Debug, thiserror::Error)]
pub enum UpError {
    #[error("starting {0}: {1}")]
    Spawn(&'static str, std::io::Error),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Store(#[from] tutelage_store::StoreError),
}

/// One service process and how to start it again.
struct Supervised {
    service: Service,
    /// The endpoint it listens on (the recorder's is the hub).
    listen: String,
    child: Child,
    started: Instant,
    /// The wait before the next restart, doubled by each quick death.
    backoff: Duration,
}

/// The four service processes, and any workers.
pub struct Services {
    children: Vec<Supervised>,
    /// The endpoint the recorder listens on; everyone else connects to it.
    pub hub: String,
    pub db: PathBuf,
    quiet: bool,
    /// The recorder's `--priority`, kept for its restarts.
    recorder_priority: Priority,
}

/// The first wait before a service that died is started again, and the longest.
const BACKOFF: (Duration, Duration) = (Duration::from_millis(250), Duration::from_secs(8));
/// A service that ran this long before it died is restarted after the first wait again.
const STABLE: Duration = Duration::from_secs(30);

impl Services {
    /// The four services in the order they start. The teacher starts before the learner:
    /// Zenoh sends a sample to its subscribers in the order they connected, and of the
    /// environment's observation the teacher's copy is on a lockstep step's path (its answer
    /// is what the learner waits for), the learner's is not (docs/performance.md:
    /// 75 µs to the teacher before, 48 µs after).
    pub const FOUR: [Service; 4] = [
        Service::Recorder,
        Service::Environment,
        Service::Teacher,
        Service::Learner,
    ];

    /// Starts the four services. `hub`: the endpoint for the recorder to listen on (a free
    /// loopback port when `None`). `quiet`: the children log warnings only, unless `RUST_LOG`
    /// says otherwise (for commands whose own progress is what a user wants to read).
    pub async fn spawn(hub: Option<String>, db: &Path, quiet: bool) -> Result<Services, UpError> {
        Self::spawn_only(hub, db, quiet, &Self::FOUR, 0).await
    }

    /// Starts `services` (the recorder first: it listens on `hub`), as [`Services::spawn`],
    /// and then `workers` workers (`tutelage worker`). A sweep played by workers needs only
    /// the recorder. With workers the recorder runs at the system's default priority and they
    /// at nice 19 (their default): fed by workers, the recorder is the sweep's bottleneck, and
    /// one left only what they leave slowed it (docs/performance.md measures it).
    pub async fn spawn_only(
        hub: Option<String>,
        db: &Path,
        quiet: bool,
        services_to_start: &[Service],
        workers: usize,
    ) -> Result<Services, UpError> {
        // One database has one writer: a recorder that could not open it would be started
        // again and again.
        if services_to_start.contains(&Service::Recorder) {
            tutelage_store::no_other_writer(db)?;
        }
        let hub = match hub {
            Some(h) => h,
            None => free_loopback_endpoint()?,
        };
        let mut services = Services {
            children: Vec::new(),
            hub: hub.clone(),
            db: db.to_owned(),
            quiet,
            recorder_priority: if workers > 0 {
                Priority::Normal
            } else {
                Priority::Idle
            },
        };
        // Each connects to every one started before it: the mesh is complete from the start,
        // and no message waits for gossip or takes a detour through a third peer.
        let workers = std::iter::repeat_n(Service::Worker, workers);
        for service in services_to_start.iter().copied().chain(workers) {
            let listen = if service == Service::Recorder {
                hub.clone()
            } else {
                free_loopback_endpoint()?
            };
            let earlier: Vec<String> = services.children.iter().map(|c| c.listen.clone()).collect();
            let child = services.start(service, &listen, &earlier).await?;
            services.children.push(Supervised {
                service,
                listen,
                child,
                started: Instant::now(),
                backoff: BACKOFF.0,
            });
        }
        Ok(services)
    }

    /// Starts one service process listening on `listen` and connected to `connect`, its log
    /// lines printed with its name in front; returns once it listens.
    async fn start(
        &self,
        service: Service,
        listen: &str,
        connect: &[String],
    ) -> Result<Child, UpError> {
        let name = service.as_str();
        let mut cmd = Command::new(exe());
        cmd.arg(name);
        cmd.args(["--listen", listen]);
        for e in connect {
            cmd.args(["--connect", e]);
        }
        if service == Service::Recorder {
            cmd.arg("--db").arg(&self.db);
            cmd.args(["--priority", self.recorder_priority.as_str()]);
        }
        if self.quiet && std::env::var_os("RUST_LOG").is_none() {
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
        // It must be listening before anyone tries to connect to it.
        wait_listening(listen, Duration::from_secs(20)).await;
        Ok(child)
    }

    /// Supervises the services until `stop` completes: a service that exits (killed, crashed,
    /// or stopped by hand) is started again on the same endpoint and connected to the others,
    /// after a wait that doubles while it keeps dying quickly (logged with its exit status).
    /// The others keep running throughout.
    pub async fn supervise(&mut self, stop: impl std::future::Future<Output = ()>) {
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => return,
                _ = tokio::time::sleep(Duration::from_millis(100)) => {}
            }
            for i in 0..self.children.len() {
                let Ok(Some(status)) = self.children[i].child.try_wait() else {
                    continue;
                };
                let c = &mut self.children[i];
                if c.started.elapsed() > STABLE {
                    c.backoff = BACKOFF.0;
                }
                let (name, wait) = (c.service.as_str(), c.backoff);
                c.backoff = (c.backoff * 2).min(BACKOFF.1);
                eprintln!("tutelage: the {name} exited ({status}); starting it again in {wait:?}");
                tracing::warn!(service = name, %status, ?wait, "service exited; restarting");
                tokio::select! {
                    _ = &mut stop => return,
                    _ = tokio::time::sleep(wait) => {}
                }
                match self.restart(i).await {
                    Ok(pid) => eprintln!("tutelage: the {name} is running again (pid {pid})"),
                    Err(e) => eprintln!("tutelage: starting the {name} again failed: {e}"),
                }
            }
        }
    }

    /// Starts child `i` again on its endpoint, connected to the others; its new process id.
    async fn restart(&mut self, i: usize) -> Result<u32, UpError> {
        let others: Vec<String> = self
            .children
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, c)| c.listen.clone())
            .collect();
        let (service, listen) = (self.children[i].service, self.children[i].listen.clone());
        let child = self.start(service, &listen, &others).await?;
        let c = &mut self.children[i];
        c.child = child;
        c.started = Instant::now();
        Ok(c.child.id().unwrap_or(0))
    }

    /// A fault, for the fault benchmark: `service` is killed with SIGKILL; returns once it has
    /// exited. [`Services::start_again`] brings it back.
    pub async fn kill(&mut self, service: Service) {
        if let Some(c) = self.children.iter_mut().find(|c| c.service == service) {
            let _ = c.child.start_kill();
            let _ = c.child.wait().await;
        }
    }

    /// Starts `service` again on its endpoint (after [`Services::kill`]).
    pub async fn start_again(&mut self, service: Service) -> Result<u32, UpError> {
        let i = self
            .children
            .iter()
            .position(|c| c.service == service)
            .expect("the four services are children");
        self.restart(i).await
    }

    /// The process ids of the services, by name (for a person who wants to stop one).
    pub fn pids(&self) -> Vec<(&'static str, u32)> {
        self.children
            .iter()
            .filter_map(|c| c.child.id().map(|p| (c.service.as_str(), p)))
            .collect()
    }

    /// Waits until every process started has announced itself on the bus.
    pub async fn wait_ready(
        &self,
        session: &zenoh::Session,
        limit: Duration,
    ) -> Result<(), UpError> {
        let t0 = Instant::now();
        // Every child started, workers included: an experiment submitted next is played by
        // them.
        let count = |s: Service| self.children.iter().filter(|c| c.service == s).count();
        loop {
            let found = tutelage_bus::discover(session, Duration::from_millis(300)).await?;
            if self
                .children
                .iter()
                .all(|c| found.get(&c.service).map_or(0, Vec::len) >= count(c.service))
            {
                break;
            }
            if t0.elapsed() > limit {
                return Err(UpError::Bus(BusError::NotAllUp(
                    limit,
                    format!("{found:?}"),
                )));
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        Ok(())
    }

    /// Asks every child to stop (SIGTERM: the recorder writes what it has) and waits for them.
    pub async fn stop(mut self) {
        for c in &self.children {
            if let Some(pid) = c.child.id() {
                crate::process::terminate(pid);
            }
        }
        for c in &mut self.children {
            let (name, child) = (c.service.as_str(), &mut c.child);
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
}
