//! Helpers for the cross-service tests: real processes of the `tutelage` binary on loopback
//! (multicast scouting is always off; ports are picked by the OS), and the SQLite file they
//! write, read back with sqlx.

#![allow(dead_code)]

use sqlx::{Row, SqliteConnection};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_tutelage")
}

/// The process id `up` gave `service` most recently (its first line of ids, or its last
/// "running again").
pub fn pid_of(log: &str, service: &str) -> i32 {
    let again = format!("the {service} is running again (pid ");
    if let Some(line) = log.lines().rev().find(|l| l.contains(&again)) {
        let at = line.find(&again).unwrap() + again.len();
        return line[at..].trim_end_matches(')').parse().unwrap();
    }
    let line = log.lines().find(|l| l.contains("process ids:")).unwrap();
    let at = line.find(&format!("{service} ")).unwrap() + service.len() + 1;
    line[at..]
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

/// `tutelage up` on a free loopback endpoint with the database `db`, once the four services
/// are up; and that endpoint (the hub).
pub fn start_up(db: &Path) -> (Proc, String) {
    let hub = free_endpoint();
    let up = Proc::start(&["up", "--listen", &hub, "--db", db.to_str().unwrap()]);
    up.wait_for("the four services are up", 1, Duration::from_secs(60));
    (up, hub)
}

/// A Zenoh session of the test's own, a peer connected to `hub`.
pub async fn session_at(hub: &str) -> zenoh::Session {
    tutelage_bus::open_session(&tutelage_bus::BusConfig {
        connect: vec![hub.to_owned()],
        ..Default::default()
    })
    .await
    .unwrap()
}

/// A fresh directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    tutelage::process::scratch_dir(&format!("test-{name}")).unwrap()
}

/// A loopback endpoint on a port the OS chose (nothing listens on it yet).
pub fn free_endpoint() -> String {
    tutelage_bus::free_loopback_endpoint().unwrap()
}

/// A child process whose standard error is collected.
pub struct Proc {
    child: Child,
    pub log: Arc<Mutex<String>>,
}

impl Proc {
    pub fn start(args: &[&str]) -> Proc {
        Self::start_in(&std::env::temp_dir(), args)
    }

    /// Starts `tutelage ARGS` in the directory `dir`.
    pub fn start_in(dir: &Path, args: &[&str]) -> Proc {
        let mut child = Command::new(bin())
            .current_dir(dir)
            .args(args)
            .env("RUST_LOG", "info,zenoh=warn")
            .env("VIRTUAL_ENV", project_venv())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start tutelage");
        let log = Arc::new(Mutex::new(String::new()));
        for stream in [
            Box::new(child.stdout.take().unwrap()) as Box<dyn std::io::Read + Send>,
            Box::new(child.stderr.take().unwrap()),
        ] {
            let log = log.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stream).lines().map_while(Result::ok) {
                    let mut l = log.lock().unwrap();
                    l.push_str(&line);
                    l.push('\n');
                }
            });
        }
        Proc { child, log }
    }

    /// Kills the process at once (SIGKILL), as a crash would, and waits for it.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    pub fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// Sends `signal` (SIGINT: a Ctrl-C at the terminal) to the process.
    pub fn signal(&self, signal: i32) {
        // SAFETY: kill(2) on our own child's process id.
        unsafe {
            libc::kill(self.child.id() as i32, signal);
        }
    }

    pub fn is_running(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// Waits for the process to exit by itself.
    pub fn wait(&mut self, limit: Duration) -> std::process::ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                std::thread::sleep(Duration::from_millis(100)); // let the log threads drain
                return s;
            }
            if t0.elapsed() > limit {
                let _ = self.child.kill();
                panic!("timed out after {limit:?}; log:\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Like [`Proc::wait`], with `other`'s log too if it times out.
    pub fn wait_or_dump(&mut self, limit: Duration, other: &Proc) -> std::process::ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                std::thread::sleep(Duration::from_millis(100));
                return s;
            }
            if t0.elapsed() > limit {
                let _ = self.child.kill();
                panic!(
                    "timed out after {limit:?}; log:\n{}\n{}",
                    self.log(),
                    other.log()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// SIGTERM, then waits.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        tutelage::process::terminate(self.child.id());
        self.wait(Duration::from_secs(30))
    }

    /// Waits until the log contains `needle` `n` times.
    pub fn wait_for(&self, needle: &str, n: usize, limit: Duration) {
        let t0 = Instant::now();
        while self.log().matches(needle).count() < n {
            assert!(
                t0.elapsed() < limit,
                "no {n} x {needle:?} after {limit:?}; log:\n{}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Proc {
    /// SIGTERM first, so that a process can stop its own children; SIGKILL if it lingers.
    fn drop(&mut self) {
        if self.is_running() {
            tutelage::process::terminate(self.child.id());
            let t0 = Instant::now();
            while self.is_running() && t0.elapsed() < Duration::from_secs(10) {
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

pub async fn open_db(path: &Path) -> SqliteConnection {
    tutelage_store::open_read_only(path)
        .await
        .expect("open the database")
}

/// One row of the step table, timestamps aside, as a comparable tuple.
pub type StepTuple = (
    i64,
    String,
    i64,
    i64,
    Option<i64>,
    Option<String>,
    String,
    Option<i64>,
    Option<String>,
    Option<f64>,
    Option<f64>,
    Option<f64>,
);

pub async fn steps(db: &mut SqliteConnection, run: &str) -> Vec<StepTuple> {
    sqlx::query(
        "SELECT step, phase, episode, state, action, COALESCE(chosen_by, request), strategy, next_state, outcome, \
         env_reward, credited, teacher_reward FROM step_rewards WHERE run_id = ? ORDER BY step",
    )
    .bind(run)
    .fetch_all(db)
    .await
    .unwrap()
    .into_iter()
    .map(|r| {
        (
            r.get(0), r.get(1), r.get(2), r.get(3), r.get(4), r.get(5), r.get(6), r.get(7), r.get(8), r.get(9),
            r.get(10), r.get(11),
        )
    })
    .collect()
}

/// The in-memory runner's step rows in the same shape.
pub fn memory_steps(record: &tutelage_recorder::RunRecord) -> Vec<StepTuple> {
    use tutelage_store::outcome;
    record
        .steps()
        .into_iter()
        .map(|s| {
            (
                s.step as i64,
                s.phase.as_str().to_owned(),
                i64::from(s.episode),
                i64::from(s.state.0),
                s.action.map(|a| i64::from(a.0)),
                s.chosen_by
                    .map(|c| c.as_str().to_owned())
                    .or(s.request.map(str::to_owned)),
                s.strategy.to_string(),
                s.next_state.map(|n| i64::from(n.0)),
                s.outcome.map(|o| outcome(o).to_owned()),
                s.env_reward,
                s.credited,
                s.teacher_reward,
            )
        })
        .collect()
}

/// Feedback rows, timestamps aside.
/// A run's feedback as recorded: source, seq, step, reward, guidance, end of training and the
/// teacher's delay.
pub type FeedbackRows = Vec<(
    String,
    i64,
    i64,
    Option<f64>,
    Option<i64>,
    bool,
    Option<i64>,
)>;

pub async fn feedback(db: &mut SqliteConnection, run: &str) -> FeedbackRows {
    sqlx::query("SELECT source, seq, step, reward, guidance, end_training, delay_us FROM feedback WHERE run_id = ? ORDER BY source, seq")
        .bind(run)
        .fetch_all(db)
        .await
        .unwrap()
        .into_iter()
        .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3), r.get(4), r.get(5), r.get(6)))
        .collect()
}

pub fn memory_feedback(record: &tutelage_recorder::RunRecord) -> FeedbackRows {
    let mut v: Vec<_> = record
        .feedback
        .iter()
        .map(|f| {
            (
                tutelage_store::source(f.source).to_owned(),
                f.seq as i64,
                f.step as i64,
                f.reward,
                f.guidance.map(|o| i64::from(o.0)),
                f.end_training,
                f.delay_us.map(|d| d as i64),
            )
        })
        .collect();
    v.sort_by(|a, b| (a.0.clone(), a.1).cmp(&(b.0.clone(), b.1)));
    v
}

/// A command of the binary run to its end (in `dir`, if given): its exit code, its standard
/// output and its standard error.
pub fn tutelage_in(dir: Option<&Path>, args: &[&str]) -> (Option<i32>, String, String) {
    let mut c = Command::new(bin());
    c.env("VIRTUAL_ENV", project_venv());
    if let Some(d) = dir {
        c.current_dir(d);
    }
    let out = c.args(args).output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The Python interpreter of the project's own environment (`.venv`, which `tests/run` makes
/// and installs the tests' packages into), or the system's `python3` when there is none.
pub fn python() -> PathBuf {
    let venv = project_venv().join("bin/python3");
    if venv.exists() {
        venv
    } else {
        PathBuf::from("python3")
    }
}

/// `tutelage simulate --experiment FILE --db memory.db` run in `dir` (where a lab's own module
/// sits): its exit code, the database it wrote and its standard error.
pub fn simulate_in(dir: &Path, file: &Path) -> (Option<i32>, PathBuf, String) {
    let mem = dir.join("memory.db");
    let (code, _, err) = tutelage_in(
        Some(dir),
        &[
            "simulate",
            "--experiment",
            file.to_str().unwrap(),
            "--db",
            mem.to_str().unwrap(),
        ],
    );
    (code, mem, err)
}

/// The standard output of a command that must have succeeded (else its output and error are
/// the failure's message).
pub fn stdout_of_success(out: &std::process::Output) -> String {
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

/// The project's virtual environment (`tests/run` makes it): the embedded interpreter of a
/// `tutelage` started in a scratch directory finds gymnasium there through `VIRTUAL_ENV`.
pub fn project_venv() -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv");
    p.canonicalize().unwrap_or(p)
}

pub fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// Writes `text` as `{name}.toml` in `dir` and starts `tutelage experiment` on it, with no
/// services found at its endpoint (so it starts four of its own) and the database
/// `{name}.db` in `dir`.
pub fn experiment_alone(dir: &Path, name: &str, text: &str) -> (Proc, PathBuf) {
    experiment_alone_with(dir, name, text, &[])
}

/// `tutelage experiment FILE --db DB` started in `dir` (where a lab's own Python module sits
/// beside its file), with services of its own.
pub fn experiment_in(dir: &Path, file: &Path, db: &Path) -> Proc {
    Proc::start_in(
        dir,
        &[
            "experiment",
            file.to_str().unwrap(),
            "--db",
            db.to_str().unwrap(),
            "--connect",
            &free_endpoint(),
        ],
    )
}

/// [`experiment_alone`] with more arguments for `tutelage experiment`.
pub fn experiment_alone_with(
    dir: &Path,
    name: &str,
    text: &str,
    extra: &[&str],
) -> (Proc, PathBuf) {
    let file = write(dir, &format!("{name}.toml"), text);
    let db = dir.join(format!("{name}.db"));
    let endpoint = free_endpoint();
    let mut args = vec![
        "experiment",
        file.to_str().unwrap(),
        "--db",
        db.to_str().unwrap(),
        "--connect",
        &endpoint,
    ];
    args.extend_from_slice(extra);
    (Proc::start(&args), db)
}

/// `tutelage experiment FILE` on the services at `hub`, with more arguments.
pub fn experiment_at(file: &Path, hub: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["experiment", file.to_str().unwrap(), "--connect", hub];
    args.extend_from_slice(extra);
    Proc::start(&args)
}

/// A free TCP port on loopback.
pub fn free_port() -> u16 {
    let endpoint = free_endpoint();
    endpoint.rsplit(':').next().unwrap().parse().unwrap()
}

/// `tutelage study FILE` on a free loopback port, with its own services on the database `db`
/// and `extra` arguments, once its page is open; and the port.
pub fn start_study(file: &Path, db: &Path, extra: &[&str]) -> (Proc, u16) {
    let port = free_port();
    let (listen, endpoint) = (format!("127.0.0.1:{port}"), free_endpoint());
    let mut args = vec![
        "study",
        file.to_str().unwrap(),
        "--listen",
        &listen,
        "--connect",
        &endpoint,
        "--db",
        db.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let study = Proc::start(&args);
    study.wait_for("open at http://", 1, Duration::from_secs(60));
    (study, port)
}

/// A small experiment: both conditions, `teachers` teachers, short sessions.
/// `{name}.toml` (a [`small_experiment`] with `teachers`) played in memory into `{name}.db` in
/// `dir` (`tutelage simulate --db`): the database's path.
pub fn simulated_db(dir: &Path, name: &str, teachers: u32) -> PathBuf {
    let file = write(
        dir,
        &format!("{name}.toml"),
        &small_experiment(name, teachers, ""),
    );
    let db = dir.join(format!("{name}.db"));
    let (code, _, err) = tutelage_in(
        None,
        &[
            "simulate",
            "--experiment",
            file.to_str().unwrap(),
            "--db",
            db.to_str().unwrap(),
        ],
    );
    assert_eq!(code, Some(0), "{err}");
    db
}

pub fn small_experiment(name: &str, teachers: u32, extra: &str) -> String {
    format!(
        r#"name = "{name}"
seed = 11
teachers = {teachers}

[environment]
name = "kitchen"

[teacher]
model = "oracle"
{extra}

[session]
max_training_actions = 400
max_test_actions = 50

[[condition]]
name = "baseline"
strategy = "symmetric"

[[condition]]
name = "undo"
strategy = "undo"
"#
    )
}

/// Plays `spec` in the in-memory runner and asserts that the database recorded the same steps
/// and the same feedback, timestamps aside (what every cross-process test relies on); returns
/// the in-memory session for the comparisons a test adds.
pub async fn assert_recorded_as_in_memory(
    db: &mut SqliteConnection,
    spec: &tutelage_schemas::RunSpec,
) -> tutelage_sim::runner::RunResult {
    let mem = tutelage_sim::runner::run_session(spec).unwrap();
    assert_eq!(
        steps(db, spec.run.as_str()).await,
        memory_steps(&mem.record),
        "steps of {}",
        spec.run
    );
    assert_eq!(
        feedback(db, spec.run.as_str()).await,
        memory_feedback(&mem.record),
        "feedback of {}",
        spec.run
    );
    mem
}

/// `tests/browser`, once playwright-core is installed there (`tests/run` installs it).
pub fn browser_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/browser");
    assert!(
        dir.join("node_modules/playwright-core").exists(),
        "playwright-core is not installed: run `npm install` in tests/browser (tests/run does)"
    );
    dir
}

/// Runs the browser script `script` of `tests/browser` with `args` and returns the JSON line of
/// what it saw (its last line); a failed script fails the test with its output and `context`.
pub fn browse(script: &str, args: &[&str], context: &str) -> serde_json::Value {
    let out = Command::new("node")
        .current_dir(browser_dir())
        .arg(script)
        .args(args)
        .output()
        .expect("node runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{script}: {stdout}\n{}\n{context}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(stdout.lines().last().unwrap_or_default()).unwrap()
}
