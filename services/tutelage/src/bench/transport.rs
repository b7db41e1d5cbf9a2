//! The transport's own figures: a bare Zenoh ping-pong between two processes, and a bare
//! relay of a step's message pattern across four processes with none of the services' work.
//! Both answer in Zenoh's callbacks, as the services do, so the baseline is the tightest.

use super::*;

/// The echo side of the ping-pong, in its own process: each ping is answered in Zenoh's
/// callback, as the services answer a step's messages.
pub async fn pong(connect: String) -> Result<()> {
    let bus = Bus::open(
        &BusConfig {
            connect: vec![connect],
            listen: vec![free_loopback_endpoint()?],
            ..Default::default()
        },
        "pong",
    )
    .await?;
    let (b, pong) = (bus.clone(), keys::bench("pong"));
    let _s = bus
        .subscribe_with(&keys::bench("ping"), move |raw| {
            if let Err(e) = b.put_raw(&pong, raw.payload) {
                tracing::error!(error = %e, "pong");
            }
        })
        .await?;
    let _token = token(&bus, keys::bench("pong-ready")).await?;
    std::future::pending::<()>().await;
    Ok(())
}

/// A role of the bare relay: a step's message pattern without the services' work.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RelayRole {
    /// Answers each observation with feedback.
    Teacher,
    /// Answers when it holds both the observation and the feedback of a step.
    Learner,
    /// Takes the others' logs off its channel every 5 ms, as the recorder does.
    Recorder,
}

impl RelayRole {
    pub const NAMES: [&'static str; 3] = ["teacher", "learner", "recorder"];

    pub fn parse(name: &str) -> Option<RelayRole> {
        match name {
            "teacher" => Some(RelayRole::Teacher),
            "learner" => Some(RelayRole::Learner),
            "recorder" => Some(RelayRole::Recorder),
            _ => None,
        }
    }
}

/// What a relay process published since its last log, sent on every [`tutelage_bus::LOG_PERIOD`]
/// as the services send theirs to the recorder.
type RelayLog = Arc<Mutex<Vec<u8>>>;

fn relay_log(bus: &Bus) -> RelayLog {
    let log = RelayLog::default();
    let (bus, l) = (bus.clone(), log.clone());
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(tutelage_bus::LOG_PERIOD);
        loop {
            tick.tick().await;
            let batch = std::mem::take(&mut *l.lock().unwrap());
            if !batch.is_empty() && bus.put_raw(&relay_key("log"), batch).is_err() {
                return;
            }
        }
    });
    log
}

/// Publishes step `seq`'s message on `topic` and logs it.
fn relay_put(bus: &Bus, log: &RelayLog, topic: &str, seq: u64) {
    let payload = relay_payload(seq);
    log.lock().unwrap().extend_from_slice(&payload);
    if let Err(e) = bus.put_raw(&relay_key(topic), payload) {
        tracing::error!(error = %e, topic, "relay");
    }
}

fn relay_key(topic: &str) -> String {
    keys::bench(&format!("relay/{topic}"))
}

fn seq_of(raw: &tutelage_bus::Raw) -> u64 {
    raw.payload
        .get(..8)
        .map_or(0, |b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
}

fn relay_payload(seq: u64) -> Vec<u8> {
    let mut p = seq.to_le_bytes().to_vec();
    p.resize(64, 0);
    p
}

/// One role of the bare relay, in its own process (started by `bench bus`). The teacher and
/// the learner answer in Zenoh's callbacks, as the services do.
pub async fn relay(role: RelayRole, connect: Vec<String>, listen: String) -> Result<()> {
    let bus = Bus::open(
        &BusConfig {
            connect,
            listen: vec![listen],
            ..Default::default()
        },
        "relay",
    )
    .await?;
    let ready = relay_key(&format!("ready/{role:?}"));
    let log = relay_log(&bus);
    let mut subs = Vec::new();
    match role {
        RelayRole::Teacher => {
            let b = bus.clone();
            subs.push(
                bus.subscribe_with(&relay_key("obs"), move |raw| {
                    let q = seq_of(&raw);
                    relay_put(&b, &log, "feedback", q);
                })
                .await?,
            );
        }
        RelayRole::Learner => {
            // The latest observation and feedback seen, by step.
            let seen: Arc<Mutex<(Option<u64>, Option<u64>)>> = Arc::default();
            for topic in ["obs", "feedback"] {
                let (b, log, seen) = (bus.clone(), log.clone(), seen.clone());
                subs.push(
                    bus.subscribe_with(&relay_key(topic), move |raw| {
                        let q = Some(seq_of(&raw));
                        let mut seen = seen.lock().unwrap();
                        if topic == "obs" {
                            seen.0 = q
                        } else {
                            seen.1 = q
                        }
                        if seen.0 == seen.1 {
                            seen.0 = None;
                            relay_put(&b, &log, "decision", q.expect("some"));
                        }
                    })
                    .await?,
                );
            }
        }
        RelayRole::Recorder => {
            let (s, mut all) = bus.subscribe(&relay_key("log")).await?;
            subs.push(s);
            let _t = token(&bus, ready).await?;
            let mut tick = tokio::time::interval(Duration::from_millis(5));
            let mut seen = 0u64;
            loop {
                tick.tick().await;
                while all.try_recv().is_ok() {
                    seen += 1;
                }
                std::hint::black_box(seen);
            }
        }
    }
    let _t = token(&bus, ready).await?;
    std::future::pending::<()>().await;
    Ok(())
}
/// Exchanges driven from Zenoh's callback: each answer on the key listened to sends the next
/// message, until the count is reached. No task is woken on the way, as in the services.
struct Volley {
    /// Publishes message number `k`.
    send: Arc<dyn Fn(u64) + Send + Sync>,
    left: Arc<AtomicU64>,
    seq: Arc<AtomicU64>,
    done: Arc<Notify>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Volley {
    async fn new(bus: &Bus, answers: &str, send: Arc<dyn Fn(u64) + Send + Sync>) -> Result<Volley> {
        let (left, seq, done) = (
            Arc::new(AtomicU64::new(0)),
            Arc::new(AtomicU64::new(0)),
            Arc::new(Notify::new()),
        );
        let (l, q, d, s) = (left.clone(), seq.clone(), done.clone(), send.clone());
        let sub = bus
            .subscribe_with(answers, move |_| {
                if l.fetch_sub(1, Ordering::SeqCst) > 1 {
                    s(q.fetch_add(1, Ordering::SeqCst) + 1);
                } else {
                    d.notify_one();
                }
            })
            .await?;
        Ok(Volley {
            send,
            left,
            seq,
            done,
            _sub: sub,
        })
    }

    /// The mean time of `n` exchanges, one after the other.
    async fn mean(&self, n: u32) -> Result<Duration> {
        self.left.store(u64::from(n), Ordering::SeqCst);
        let t0 = Instant::now();
        (self.send)(self.seq.fetch_add(1, Ordering::SeqCst) + 1);
        tokio::time::timeout(Duration::from_secs(60), self.done.notified())
            .await
            .context("the benchmark's other processes stopped answering")?;
        Ok(t0.elapsed() / n)
    }
}

/// The bare relay: this process plays the environment; three children play the rest.
pub(super) struct Relay {
    volley: Volley,
    _children: Vec<tokio::process::Child>,
}

impl Relay {
    pub(super) async fn start() -> Result<Relay> {
        let (bus, hub) = hub_bus("relay-environment").await?;
        let mut earlier = vec![hub];
        let mut children = Vec::new();
        for role in ["recorder", "teacher", "learner"] {
            let listen = free_loopback_endpoint()?;
            let mut cmd = Command::new(exe());
            cmd.args(["bench", "relay", "--role", role, "--listen", &listen]);
            for e in &earlier {
                cmd.args(["--connect", e]);
            }
            children.push(cmd.kill_on_drop(true).spawn()?);
            crate::process::wait_listening(&listen, Duration::from_secs(20)).await;
            earlier.push(listen);
        }
        wait_tokens(&bus, &relay_key("ready/*"), 3).await?;
        let (b, log) = (bus.clone(), relay_log(&bus));
        let send = Arc::new(move |k| relay_put(&b, &log, "obs", k));
        let relay = Relay {
            volley: Volley::new(&bus, &relay_key("decision"), send).await?,
            _children: children,
        };
        relay.mean_step(200).await?;
        Ok(relay)
    }

    /// The mean time of `steps` steps: observation, feedback, decision.
    pub(super) async fn mean_step(&self, steps: u32) -> Result<Duration> {
        self.volley.mean(steps).await
    }
}

/// The ping side and the pong process it talks to.
pub(super) struct PingPong {
    volley: Volley,
    _child: tokio::process::Child,
}

impl PingPong {
    pub(super) async fn start() -> Result<PingPong> {
        let (bus, hub) = hub_bus("ping").await?;
        let child = Command::new(exe())
            .args(["bench", "pong", "--connect", &hub])
            .kill_on_drop(true)
            .spawn()?;
        wait_tokens(&bus, &keys::bench("pong-ready"), 1).await?;
        let (b, ping) = (bus.clone(), keys::bench("ping"));
        let send = Arc::new(move |_| {
            if let Err(e) = b.put_raw(&ping, vec![7u8; 64]) {
                tracing::error!(error = %e, "ping");
            }
        });
        let p = PingPong {
            volley: Volley::new(&bus, &keys::bench("pong"), send).await?,
            _child: child,
        };
        p.mean_rtt(200).await?;
        Ok(p)
    }

    /// The mean round trip of `rounds` pings of 64 bytes.
    pub(super) async fn mean_rtt(&self, rounds: u32) -> Result<Duration> {
        self.volley.mean(rounds).await
    }
}
