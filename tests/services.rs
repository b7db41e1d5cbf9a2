//! Cross-service tests: the four services as real processes on a real Zenoh bus (loopback,
//! multicast scouting off, OS-chosen ports), writing a real SQLite file.

mod common;

use common::*;
use std::time::Duration;
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::{codec, Feedback, FeedbackSource, PluginSpec, RunId};
use tutelage_sim::plan;
use tutelage_sim::runner::{play, Hooks};

/// The central test: the same experiment in the in-memory runner and across four service
/// processes gives identical step tables and feedback, timestamps aside.
#[tokio::test(flavor = "multi_thread")]
async fn four_processes_record_exactly_what_the_in_memory_runner_plays() {
    let dir = scratch("determinism");
    // The three strategies, refine's requests for guidance included.
    let text = small_experiment("det", 3, "").replace(
        "[[condition]]\nname = \"undo\"",
        "[[condition]]\nname = \"refine\"\nstrategy = \"refine\"\n\n[[condition]]\nname = \"undo\"",
    );
    let (mut p, db) = experiment_alone(&dir, "det", &text);
    assert!(p.wait(Duration::from_secs(120)).success(), "{}", p.log());
    assert!(p.log().contains("9/9 sessions ended"), "{}", p.log());
    let (_, runs) = plan::load(&text).unwrap();
    assert!(runs.iter().any(|r| r.strategy.name == "refine"));

    let mut conn = open_db(&db).await;
    for spec in &runs {
        let mem = assert_recorded_as_in_memory(&mut conn, spec).await;
        assert!(!mem.record.steps().is_empty(), "{} has no steps", spec.run);
        let status: String = sqlx::query_scalar("SELECT status FROM runs WHERE run_id = ?")
            .bind(spec.run.as_str())
            .fetch_one(&mut conn)
            .await
            .unwrap();
        assert_eq!(status, "complete");
    }
}

/// A refused experiment file names the line and the reason, and nothing starts.
#[test]
fn a_mistaken_experiment_file_is_refused_before_anything_runs() {
    let dir = scratch("refused");
    let text = small_experiment("bad", 2, "").replace(
        "strategy = \"undo\"",
        "strategy = \"undo\"\nparams = { treshold = -0.5 }",
    );
    let (mut p, db) = experiment_alone(&dir, "bad", &text);
    let status = p.wait(Duration::from_secs(30));
    assert!(!status.success());
    let log = p.log();
    assert!(log.contains("line 23") && log.contains("treshold"), "{log}");
    assert!(
        !log.contains("starting four"),
        "services were started: {log}"
    );
    assert!(!db.exists());
}

/// Garbage, a wrong wire version, NaN and out-of-range rewards, messages for unknown runs and
/// messages on another run's key, published onto the runs' keys while they play: every
/// service keeps running, counts and logs each, and the record equals a clean run's.
#[tokio::test(flavor = "multi_thread")]
async fn bad_messages_are_counted_and_change_nothing() {
    let dir = scratch("bad-input");
    let text = small_experiment("noisy", 2, "");
    let file = write(&dir, "noisy.toml", &text);
    let db = dir.join("noisy.db");
    let (mut up, hub) = start_up(&db);

    let (_, runs) = plan::load(&text).unwrap();
    let session = session_at(&hub).await;

    let mut exp = experiment_at(&file, &hub, &[]);
    let bad = |run: &RunId, reward: f64| Feedback {
        run: run.clone(),
        seq: 999_999,
        step: 1,
        reward: Some(reward),
        guidance: None,
        end_training: false,
        source: FeedbackSource::Simulated,
        sent_at_us: 0,
        delay_us: None,
    };
    let stranger = RunId::new("nobody.started.this").unwrap();
    let mut sent = 0;
    for round in 0..30 {
        for spec in &runs {
            let r = &spec.run;
            let mut wrong_version = codec::encode(&bad(r, 0.5));
            wrong_version[0] = codec::WIRE_VERSION + 1;
            let puts: Vec<(String, Vec<u8>)> = vec![
                (
                    keys::run_by(r, Topic::Obs, "noise"),
                    vec![0xde, 0xad, 0xbe, 0xef],
                ),
                (
                    keys::run_by(r, Topic::Decision, "noise"),
                    vec![codec::WIRE_VERSION, 2, 3],
                ),
                (keys::run(r, Topic::Control), b"not a message".to_vec()),
                (
                    keys::run_from(r, Topic::Log, tutelage_schemas::Service::Learner, "noise"),
                    vec![codec::WIRE_VERSION, 9, 9, 9],
                ),
                (keys::run_by(r, Topic::Feedback, "noise"), wrong_version),
                (
                    keys::run_by(r, Topic::Feedback, "noise"),
                    codec::encode(&bad(r, f64::NAN)),
                ),
                (
                    keys::run_by(r, Topic::Feedback, "noise"),
                    codec::encode(&bad(r, 1.5)),
                ),
                (
                    keys::run_by(r, Topic::Feedback, "noise"),
                    codec::encode(&bad(&stranger, 0.5)),
                ),
                (
                    keys::run_by(&stranger, Topic::Feedback, "noise"),
                    codec::encode(&bad(&stranger, 0.5)),
                ),
            ];
            for (k, v) in puts {
                session.put(k, v).await.unwrap();
                sent += 1;
            }
        }
        if round % 5 == 0 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    let ok = exp.wait(Duration::from_secs(120)).success();
    assert!(ok, "{}\n{}", exp.log(), up.log());
    assert!(up.is_running(), "a service stopped: {}", up.log());
    // Read while the recorder still runs: "complete" means every row is committed.
    let mut conn = open_db(&db).await;
    for spec in &runs {
        assert_recorded_as_in_memory(&mut conn, spec).await;
    }
    assert!(up.terminate().success(), "{}", up.log());
    let log = up.log();
    for service in ["environment", "learner", "teacher", "recorder"] {
        let n = log
            .lines()
            .filter(|l| {
                l.starts_with(&format!("[{service:<11}]")) && l.contains("rejected message")
            })
            .count();
        assert!(n > 0, "the {service} logged no rejection");
    }
    let wrong = format!("wire version {}", codec::WIRE_VERSION + 1);
    for reason in [
        wrong.as_str(),
        "is not a finite number",
        "unknown run",
        "malformed",
        "on the key of run",
    ] {
        assert!(log.contains(reason), "no rejection for {reason:?}");
    }
    assert!(
        log.contains("bad messages"),
        "no rejection counts at shutdown"
    );
    assert!(sent > 0);

    let rejected: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM rejected")
        .fetch_one(&mut conn)
        .await
        .unwrap();
    assert!(
        rejected > 0,
        "the recorder kept no record of what it refused"
    );
    let bad_logs: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM rejected WHERE key LIKE '%/log/%'")
            .fetch_one(&mut conn)
            .await
            .unwrap();
    assert!(bad_logs > 0, "a malformed log batch was not refused");
    // Each run says it received refused messages, and `compare` says so too.
    for spec in &runs {
        let refused: Option<i64> =
            sqlx::query_scalar("SELECT refused FROM run_refusals WHERE run_id = ?")
                .bind(spec.run.as_str())
                .fetch_optional(&mut conn)
                .await
                .unwrap();
        assert!(
            refused.unwrap_or(0) > 0,
            "{} does not say it refused messages",
            spec.run
        );
    }
    let (_, text, _) = tutelage_in(
        None,
        &[
            "compare",
            "--db",
            db.to_str().unwrap(),
            "--experiment",
            "noisy",
        ],
    );
    assert!(
        text.contains(&format!(
            "{} of the experiment's runs received refused messages",
            runs.len()
        )),
        "{text}"
    );
}

/// `tutelage strategy set` on a condition switches its running learners from symmetric to
/// UNDO at a step boundary: the switch is recorded, later steps show UNDO choices, and each
/// session equals the in-memory session swapped at the same step, which it could not if the
/// value function had been reset.
#[tokio::test(flavor = "multi_thread")]
async fn a_strategy_swapped_mid_run_is_recorded_and_keeps_q() {
    swapped_mid_run("hot-swap", "").await;
}

/// A learner written in Python (`deploy/python/qlearner.py`, NumPy) learns the kitchen from the
/// native simulated teachers across the four services, is switched from symmetric to UNDO
/// while it plays, and is recorded exactly as the native one is: the switch in
/// `strategy_changes`, UNDO choices after it, each session equal to the in-memory one swapped
/// at the same step. It learns: every session reaches the goal in training.
#[tokio::test(flavor = "multi_thread")]
async fn a_python_learner_learns_the_kitchen_and_is_swapped_mid_run() {
    tutelage_python::register();
    let class = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../deploy/python/qlearner.py")
        .canonicalize()
        .unwrap();
    let learner = format!(
        "[learner]\nname = \"python\"\nparams = {{ class = \"{}:QLearner\", alpha = 0.3, gamma = 0.75, temperature = 0.1 }}\n",
        class.display()
    );
    let db = swapped_mid_run("python-swap", &learner).await;
    let mut conn = open_db(&db).await;
    let (runs, goals): (i64, i64) = sqlx::query_as(
        "SELECT COUNT(*), SUM(EXISTS (SELECT 1 FROM steps s WHERE s.run_id = r.run_id \
         AND s.phase = 'training' AND s.outcome = 'goal')) FROM runs r WHERE r.status = 'complete'",
    )
    .fetch_one(&mut conn)
    .await
    .unwrap();
    assert_eq!(
        (runs, goals),
        (24, 24),
        "sessions, and those that reached the goal"
    );
}

/// The hot-swap test for the learner `learner` (an experiment file's `[learner]` table, or
/// nothing for the default): returns the database.
async fn swapped_mid_run(name: &str, learner: &str) -> std::path::PathBuf {
    let dir = scratch(name);
    let text = r#"name = "swap"
seed = 5
teachers = 24

[environment]
name = "kitchen"

[teacher]
model = "oracle"
population = { goals_to_finish = [1000, 1000] }

[session]
max_training_actions = 2000
max_test_actions = 50

[[condition]]
name = "flip"
strategy = "symmetric"
"#
    .replace("[teacher]", &format!("{learner}[teacher]"));
    let file = write(&dir, "swap.toml", &text);
    let db = dir.join("swap.db");
    let (mut up, hub) = start_up(&db);
    let mut exp = experiment_at(&file, &hub, &["--window", "4"]);
    // Once a few sessions are done, the ones playing get the change.
    exp.wait_for("sessions recorded", 0, Duration::from_secs(60));
    up.wait_for("run complete", 2, Duration::from_secs(60));
    let mut set = Proc::start(&[
        "strategy",
        "set",
        "--experiment",
        "swap",
        "--condition",
        "flip",
        "undo",
        "--connect",
        &hub,
    ]);
    assert!(set.wait(Duration::from_secs(30)).success(), "{}", set.log());
    let ok = exp.wait(Duration::from_secs(180)).success();
    assert!(ok, "{}\n{}", exp.log(), up.log());
    // A change for a run that is over, or that nobody started, is refused: nothing is sent.
    let (_, runs) = plan::load(&text).unwrap();
    for (run, why) in [
        (runs[0].run.as_str(), "it is over and recorded"),
        ("swap.undo.t999.r0", "no recorder on the bus knows it"),
    ] {
        let mut late = Proc::start(&["strategy", "set", "--run", run, "undo", "--connect", &hub]);
        assert!(
            !late.wait(Duration::from_secs(30)).success(),
            "{}",
            late.log()
        );
        assert!(late.log().contains(why), "{}", late.log());
    }
    up.terminate();

    let mut conn = open_db(&db).await;
    let changes: Vec<(String, i64, String, String)> = sqlx::query_as(
        "SELECT run_id, step, from_strategy, to_strategy FROM strategy_changes ORDER BY run_id",
    )
    .fetch_all(&mut conn)
    .await
    .unwrap();
    assert!(
        !changes.is_empty(),
        "no run was switched; log:\n{}",
        up.log()
    );
    // UNDO is chosen only after a punishment of a reversible action, which a teacher who has
    // taught the task may not give for hundreds of steps: across the switched runs, some.
    let mut undos_after = 0;
    for (run, at, from, to) in &changes {
        assert_eq!((from.as_str(), to.as_str()), ("symmetric", "undo"));
        let spec = runs.iter().find(|r| r.run.as_str() == run).unwrap();
        let recorded = steps(&mut conn, run).await;
        let at = *at as usize;
        assert!(recorded[..at]
            .iter()
            .all(|s| s.6 == "symmetric" && s.5.as_deref() != Some("undo")));
        assert!(recorded[at..].iter().all(|s| s.6 == "undo"));
        undos_after += recorded[at..]
            .iter()
            .filter(|s| s.5.as_deref() == Some("undo"))
            .count();
        let swapped = play(
            spec,
            Hooks {
                swap: Some(&mut |o| (o.step == at as u64).then(|| PluginSpec::named("undo"))),
                observe: None,
            },
        )
        .unwrap();
        assert_eq!(
            recorded,
            memory_steps(&swapped.record),
            "{run} differs from the in-memory swap at step {at}"
        );
    }
    assert!(undos_after > 0, "no switched run ever chose UNDO");
    db
}

/// A second learner joining the bus takes a share of the runs, and the record is the same.
#[tokio::test(flavor = "multi_thread")]
async fn a_second_learner_instance_takes_a_share_of_the_runs() {
    let dir = scratch("share");
    let text = small_experiment("share", 3, "");
    let file = write(&dir, "share.toml", &text);
    let db = dir.join("share.db");
    let (up, hub) = start_up(&db);
    let second = Proc::start(&["learner", "--connect", &hub]);
    second.wait_for("ready", 1, Duration::from_secs(30));
    tokio::time::sleep(Duration::from_secs(1)).await;
    let mut exp = experiment_at(&file, &hub, &[]);
    let ok = exp.wait(Duration::from_secs(120)).success();
    assert!(ok, "{}\n{}", exp.log(), up.log());
    let mut conn = open_db(&db).await;
    let learners: Vec<String> = sqlx::query_scalar("SELECT DISTINCT learner_instance FROM runs")
        .fetch_all(&mut conn)
        .await
        .unwrap();
    assert_eq!(learners.len(), 2, "{learners:?}");
    let (_, runs) = plan::load(&text).unwrap();
    for spec in &runs {
        assert_recorded_as_in_memory(&mut conn, spec).await;
    }
}

/// Leonardo's dialog (the goal-hypothesis learner, the workspace teacher, refinement and
/// marking wrong) across the four processes gives the in-memory session, beliefs included.
#[tokio::test(flavor = "multi_thread")]
async fn leos_task_learning_runs_across_processes_as_in_one() {
    let dir = scratch("leo");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../deploy/experiments/workspace.toml"
    ))
    .unwrap()
    .replace("teachers = 50", "teachers = 4");
    let (mut p, db) = experiment_alone(&dir, "ws", &text);
    assert!(p.wait(Duration::from_secs(120)).success(), "{}", p.log());
    assert!(
        p.log().contains("# demonstrations"),
        "compare shows the workspace measures: {}",
        p.log()
    );
    let (_, runs) = plan::load(&text).unwrap();
    let mut conn = open_db(&db).await;
    for spec in &runs {
        let mem = assert_recorded_as_in_memory(&mut conn, spec).await;
        let beliefs: Vec<(Option<String>, Option<f64>)> =
            sqlx::query_as("SELECT belief, confidence FROM steps WHERE run_id = ? ORDER BY step")
                .bind(spec.run.as_str())
                .fetch_all(&mut conn)
                .await
                .unwrap();
        let expected: Vec<(Option<String>, Option<f64>)> = mem
            .record
            .steps()
            .into_iter()
            .map(|s| {
                (
                    s.belief.as_ref().map(|b| b.0.clone()),
                    s.belief.map(|b| b.1),
                )
            })
            .collect();
        assert_eq!(beliefs, expected, "beliefs of {}", spec.run);
        assert!(expected.iter().any(|b| b.0.is_some()));
    }
}

/// The interpretations of the literature (`deploy/experiments/interpretations.toml`: the
/// Q-learner's strategies, TAMER, COACH and SABL) across four processes record what the
/// in-memory runner plays, run by run, and the credits of TAMER's spread rewards with them.
#[tokio::test(flavor = "multi_thread")]
async fn every_interpretation_runs_across_processes_as_in_one() {
    let dir = scratch("interpretations");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../deploy/experiments/interpretations.toml"
    ))
    .unwrap()
    .replace("teachers = 97", "teachers = 2");
    let (mut p, db) = experiment_alone(&dir, "interp", &text);
    assert!(p.wait(Duration::from_secs(180)).success(), "{}", p.log());
    assert!(p.log().contains("14 complete"), "{}", p.log());
    let (e, runs) = plan::load(&text).unwrap();
    assert_eq!(e.conditions.len(), 7);
    let mut conn = open_db(&db).await;
    for spec in &runs {
        assert_recorded_as_in_memory(&mut conn, spec).await;
        let learner: String = sqlx::query_scalar("SELECT learner FROM runs WHERE run_id = ?")
            .bind(spec.run.as_str())
            .fetch_one(&mut conn)
            .await
            .unwrap();
        assert_eq!(learner, spec.learner.name, "{}", spec.run);
    }
}

/// `tutelage replay` reads a recorded session from the database the services wrote and feeds
/// it to another learner; a run that is not there is refused with its name, exit status 1.
#[test]
fn a_recorded_session_replays_into_another_interpretation_and_a_missing_one_is_refused() {
    let dir = scratch("replay");
    let tamer = "\n[[condition]]\nname = \"tamer\"\nlearner = \"tamer\"\nstrategy = \"tamer\"\n";
    let file = small_experiment("rep", 4, "") + tamer;
    let (mut p, db) = experiment_alone(&dir, "rep", &file);
    let (_, runs) = plan::load(&file).unwrap();
    assert!(p.wait(Duration::from_secs(120)).success(), "{}", p.log());
    let db = db.to_str().unwrap();
    let out = std::process::Command::new(bin())
        .args([
            "replay",
            "rep.baseline.t000.r0",
            "--db",
            db,
            "--learner",
            "tamer",
        ])
        .output()
        .unwrap();
    let text = stdout_of_success(&out);
    let mem = tutelage_sim::runner::run_session(&runs[0]).unwrap();
    assert!(
        text.contains(&format!("{} training actions", mem.measures.actions))
            && text.contains("into tamer (tamer)"),
        "{text}"
    );
    // A TAMER session of the same experiment, replayed from the file into its own learner: its
    // rewards credited over the delay window by the delays the file kept, so the recorded test.
    for t in 0..4 {
        assert_replays_to_its_test(&format!("rep.tamer.t00{t}.r0"), db, "tamer");
    }
    // A Q-learner crediting by a delay window of its file's (1–9 s, on the lockstep clock),
    // replayed into its own learner: the window is the run's, read from the file, so the test is
    // the recorded one (with the rule's default window, some are not).
    let windowed = small_experiment("win", 4, "").replacen(
        "[session]\n",
        "[session]\ncredit = \"delay-window\"\ncredit_params = { min_s = 1.0, max_s = 9.0 }\n",
        1,
    );
    let (mut w, wdb) = experiment_alone(&scratch("replay-window"), "win", &windowed);
    assert!(w.wait(Duration::from_secs(120)).success(), "{}", w.log());
    for t in 0..4 {
        for condition in ["baseline", "undo"] {
            let run = format!("win.{condition}.t00{t}.r0");
            assert_replays_to_its_test(&run, wdb.to_str().unwrap(), "q-learning");
        }
    }
    let out = std::process::Command::new(bin())
        .args(["replay", "rep.baseline.t999.r0", "--db", db])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("has no run rep.baseline.t999.r0"));
}

/// `tutelage replay RUN --db DB` into the run's own learner (`learner`) gives the recorded test.
fn assert_replays_to_its_test(run: &str, db: &str, learner: &str) {
    let out = std::process::Command::new(bin())
        .args(["replay", run, "--db", db])
        .output()
        .unwrap();
    let text = stdout_of_success(&out);
    let line = text
        .lines()
        .find(|l| l.contains(&format!("test: recorded learner ({learner}, ")))
        .unwrap_or_else(|| panic!("{text}"));
    let recorded = line.split(") ").nth(1).and_then(|t| t.split(' ').next());
    let replayed = line.rsplit(' ').next();
    assert_eq!(recorded, replayed, "{run}: {line}");
}

/// Workers (`tutelage up --workers 2`) play whole runs in their processes; the record of every
/// run equals the in-memory one, as through the services. A worker killed while it plays has
/// its runs played again elsewhere (attempt 2), and the record is still the clean one.
#[tokio::test(flavor = "multi_thread")]
async fn workers_play_whole_runs_and_a_killed_worker_costs_nothing_of_the_record() {
    let dir = scratch("workers");
    let db = dir.join("w.db");
    let hub = free_endpoint();
    let up = Proc::start(&[
        "up",
        "--listen",
        &hub,
        "--db",
        db.to_str().unwrap(),
        "--workers",
        "2",
    ]);
    up.wait_for("and 2 workers", 1, Duration::from_secs(60));
    // Fed by workers, the recorder is the sweep's bottleneck: it runs at the system's default
    // priority and the workers at nice 19 (`docs/performance.md` measures both
    // orders).
    let (nice, policy) = scheduling(pid_of(&up.log(), "recorder"));
    assert_eq!(
        (nice, policy),
        (0, libc::SCHED_OTHER),
        "the recorder beside workers"
    );
    let (nice, policy) = scheduling(pid_of(&up.log(), "worker"));
    assert_eq!((nice, policy), (19, libc::SCHED_OTHER), "a worker");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../deploy/experiments/table1.toml"
    ))
    .unwrap()
    .replace("name = \"table1\"", "name = \"wk\"")
    .replace("teachers = 97", "teachers = 60");
    let file = write(&dir, "wk.toml", &text);
    let mut exp = experiment_at(&file, &hub, &["--window", "8"]);
    exp.wait_for("played by 2 workers", 1, Duration::from_secs(60));
    // The worker is frozen first, so that the runs given to it cannot end before it dies (it
    // plays a run in milliseconds), then killed: its attempts are certainly in flight.
    let worker = pid_of(&up.log(), "worker");
    // SAFETY: kill(2) on a process id read from `up`'s log, a child of ours.
    unsafe {
        libc::kill(worker, libc::SIGSTOP);
    }
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: as above.
    unsafe {
        libc::kill(worker, libc::SIGKILL);
    }
    assert!(
        exp.wait_or_dump(Duration::from_secs(180), &up).success(),
        "{}",
        exp.log()
    );
    assert!(exp.log().contains("120 complete"), "{}", exp.log());
    let (_, runs) = plan::load(&text).unwrap();
    let mut conn = open_db(&db).await;
    for spec in &runs {
        assert_recorded_as_in_memory(&mut conn, spec).await;
    }
    let (aborted, rejected): (i64, i64) = sqlx::query_as(
        "SELECT (SELECT COUNT(*) FROM attempts WHERE status = 'aborted'), (SELECT COUNT(*) FROM rejected)",
    )
    .fetch_one(&mut conn)
    .await
    .unwrap();
    assert_eq!(rejected, 0, "nothing refused");
    // The worker was killed while the window held runs on both: some of its attempts were
    // aborted and played again on the other (the record above is the clean one all the same).
    assert!(aborted >= 1, "no attempt of the killed worker was aborted");
}

/// A process's nice value and scheduling policy, from `/proc/PID/stat` (fields 19 and 41).
fn scheduling(pid: i32) -> (i64, i32) {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // The fields after the command's name, which is in parentheses and may hold spaces.
    let rest: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..].split(' ').collect();
    (rest[16].parse().unwrap(), rest[38].parse().unwrap())
}

/// A sweep recorded in two files is analysed as one: the halves merged, or given together to
/// `compare`, give the comparison of the whole; merging again adds nothing; a file with another
/// plan under the same experiment name is refused and nothing of it is merged.
#[test]
fn two_halves_of_a_sweep_merge_into_the_whole_and_a_conflicting_file_is_refused() {
    let dir = scratch("merge");
    let text = small_experiment("split", 6, "");
    let file = write(&dir, "split.toml", &text);
    let db = |n: &str| dir.join(n).to_str().unwrap().to_owned();
    let run = |args: &[&str]| tutelage_in(None, args);
    let (code, _, err) = run(&[
        "simulate",
        "--experiment",
        file.to_str().unwrap(),
        "--db",
        &db("whole.db"),
    ]);
    assert_eq!(code, Some(0), "{err}");
    // Each half: the whole with the other half's runs removed, as two recorders would have written.
    for (half, gone) in [("a.db", "t00[0-2]"), ("b.db", "t00[3-5]")] {
        std::fs::copy(db("whole.db"), db(half)).unwrap();
        let tables = [
            "credits",
            "feedback",
            "steps",
            "episodes",
            "sessions",
            "attempts",
            "strategy_changes",
            "runs",
        ];
        let sql: String = tables
            .iter()
            .map(|t| format!("DELETE FROM {t} WHERE run_id GLOB '*.{gone}.*';"))
            .collect();
        tokio::runtime::Runtime::new().unwrap().block_on(async {
            let mut store = tutelage_store::SqliteStore::open(std::path::Path::new(&db(half)))
                .await
                .unwrap();
            sqlx::raw_sql(&format!("PRAGMA foreign_keys = OFF; {sql}"))
                .execute(store.connection())
                .await
                .unwrap();
            store.close().await.unwrap();
        });
    }
    let whole = run(&["compare", "--db", &db("whole.db"), "--format", "csv"]).1;
    let (code, out, err) = run(&["merge", &db("m.db"), &db("a.db"), &db("b.db")]);
    assert_eq!(code, Some(0), "{err}");
    assert!(
        out.contains("6 runs") && out.contains("merged into"),
        "{out}"
    );
    assert_eq!(
        run(&["compare", "--db", &db("m.db"), "--format", "csv"]).1,
        whole
    );
    assert_eq!(
        run(&[
            "compare",
            "--db",
            &db("a.db"),
            "--db",
            &db("b.db"),
            "--format",
            "csv"
        ])
        .1,
        whole
    );
    let (_, again, _) = run(&["merge", &db("m.db"), &db("a.db")]);
    assert!(again.contains("nothing new"), "{again}");
    // Another seed under the same experiment name: another plan.
    let other = write(&dir, "other.toml", &text.replacen("seed = ", "seed = 1", 1));
    let (code, _, err) = run(&[
        "simulate",
        "--experiment",
        other.to_str().unwrap(),
        "--db",
        &db("other.db"),
    ]);
    assert_eq!(code, Some(0), "{err}");
    let (code, _, err) = run(&["merge", &db("m.db"), &db("other.db")]);
    assert_eq!(code, Some(1));
    assert!(
        err.contains("table experiments") && err.contains("nothing of"),
        "{err}"
    );
    assert_eq!(
        run(&["compare", "--db", &db("m.db"), "--format", "csv"]).1,
        whole,
        "m.db changed"
    );
    // A truncated file among good ones: every input is checked before anything is merged, and
    // the damaged one is named with what SQLite said of it; nothing of the others is merged.
    let bytes = std::fs::read(db("other.db")).unwrap();
    std::fs::write(db("cut.db"), &bytes[..bytes.len().min(20_000)]).unwrap();
    let (code, _, err) = run(&[
        "merge",
        &db("n.db"),
        &db("a.db"),
        &db("cut.db"),
        &db("b.db"),
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("cut.db") && err.contains("cannot be read") && err.contains("malformed"),
        "{err}"
    );
    assert!(
        !dir.join("n.db").exists(),
        "an input was merged before the refusal"
    );
}

/// A real-time run across four processes equals the same run on the in-memory runner's virtual
/// clock. The learner decides `wait_ms` (300 ms) after its previous decision with whatever
/// feedback has arrived; the teacher answers each observation after its own delay (50–100 ms
/// here); the delay-window rule credits each reward to the action taken 0.2–0.5 s before it
/// arrived. On the virtual clock these times are exact; over the bus each is late by the
/// scheduling of a few processes (milliseconds). So what must be equal is everything that
/// depends on which side of a boundary a message falls — every choice, every credit (which
/// step each reward went to), every reward, the feedback itself — as long as no delay comes
/// within the scheduling noise of a boundary: here the nearest boundary is 100 ms away (an
/// answer arrives 200–250 ms before the next decision; a reward is 350–400 ms after the action
/// it is credited to, inside 200–500 ms). Timestamps themselves are not compared.
#[tokio::test(flavor = "multi_thread")]
async fn a_real_time_run_across_processes_equals_the_same_run_on_the_virtual_clock() {
    let dir = scratch("real-time");
    let text = small_experiment(
        "rt",
        2,
        "population = { delay_mean_s = [0.06, 0.08], delay_sd_s = [0.0, 0.005] }",
    )
    .replace("max_training_actions = 400", "max_training_actions = 30")
    .replace(
        "max_test_actions = 50",
        "max_test_actions = 20\nwait_ms = 300\ncredit = \"delay-window\"\ncredit_params = { min_s = 0.2, max_s = 0.5 }",
    );
    let (mut p, db) = experiment_alone(&dir, "rt", &text);
    assert!(p.wait(Duration::from_secs(120)).success(), "{}", p.log());
    let (_, runs) = plan::load(&text).unwrap();
    let mut conn = open_db(&db).await;
    let mut credited_late = 0;
    for spec in &runs {
        let mem = assert_recorded_as_in_memory(&mut conn, spec).await;
        let credits: Vec<(i64, i64)> = sqlx::query_as(
            "SELECT feedback_seq, step FROM credits WHERE run_id = ? AND source = 'simulated' ORDER BY feedback_seq",
        )
        .bind(spec.run.as_str())
        .fetch_all(&mut conn)
        .await
        .unwrap();
        let mut expected: Vec<(i64, i64)> = mem
            .record
            .feedback
            .iter()
            .filter_map(|f| {
                mem.record
                    .credited_step(f.source, f.seq)
                    .map(|s| (f.seq as i64, s as i64))
            })
            .collect();
        expected.sort_unstable();
        assert_eq!(credits, expected, "credits of {}", spec.run);
        // The window is doing its work: rewards go to the action before the latest.
        credited_late += mem
            .record
            .feedback
            .iter()
            .filter(|f| {
                mem.record
                    .credited_step(f.source, f.seq)
                    .is_some_and(|s| s + 1 < f.step)
            })
            .count();
    }
    assert!(
        credited_late > 0,
        "no reward was credited to an older action"
    );
}

/// The four adapters need no process of their own: started as tasks of one process on four
/// Zenoh sessions, each with a stop signal of its own, they play an experiment into a real
/// SQLite file that equals the in-memory record, and each returns cleanly when told to stop.
#[tokio::test(flavor = "multi_thread")]
async fn the_four_adapters_in_one_process_record_the_runs_and_stop_when_told() {
    use tutelage::serve;
    use tutelage_bus::{Bus, BusConfig};
    let dir = scratch("in-process");
    let db = dir.join("one.db");
    let text = small_experiment("one", 2, "");
    let (_, runs) = plan::load(&text).unwrap();
    // Each listens on a port of its own and connects to every one before it, as `up` does.
    let mut earlier: Vec<String> = Vec::new();
    let mut open = |name: &'static str| {
        let listen = free_endpoint();
        let config = BusConfig {
            listen: vec![listen.clone()],
            connect: earlier.clone(),
            ..Default::default()
        };
        earlier.push(listen);
        async move { Bus::open(&config, name).await.unwrap() }
    };
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let signal = || {
        let mut rx = stopped.clone();
        async move {
            let _ = rx.wait_for(|s| *s).await;
        }
    };
    // The recorder's future is not `Send` (it holds its store across awaits): it gets a thread
    // of its own, on the same runtime.
    let (bus, rt, stop_recorder) = (
        open("recorder").await,
        tokio::runtime::Handle::current(),
        signal(),
    );
    let db_path = db.clone();
    let recorder = tokio::task::spawn_blocking(move || {
        rt.block_on(serve::recorder::run(bus, db_path, stop_recorder))
    });
    let environment = tokio::spawn(serve::environment::run(open("environment").await, signal()));
    let teacher = tokio::spawn(serve::teacher::run(open("teacher").await, signal()));
    let learner = tokio::spawn(serve::learner::run(open("learner").await, signal()));
    let submitter = open("experiment").await;
    tutelage::submit::wait_for_instances(&submitter, Duration::from_secs(20))
        .await
        .unwrap();
    let results = tutelage::submit::run_all(&submitter, &runs, 4, false, Duration::from_secs(60))
        .await
        .unwrap();
    assert_eq!(results.runs.len(), runs.len());
    assert!(results.all_complete(), "{:?}", results.problems());
    let mut conn = open_db(&db).await;
    for spec in &runs {
        assert_recorded_as_in_memory(&mut conn, spec).await;
    }
    stop.send(true).unwrap();
    for (name, task) in [
        ("environment", environment),
        ("teacher", teacher),
        ("learner", learner),
    ] {
        let done = tokio::time::timeout(Duration::from_secs(20), task)
            .await
            .unwrap_or_else(|_| panic!("the {name} did not stop"));
        assert!(done.unwrap().is_ok(), "the {name} failed");
    }
    let done = tokio::time::timeout(Duration::from_secs(20), recorder)
        .await
        .expect("the recorder did not stop");
    assert!(done.unwrap().is_ok(), "the recorder failed");
}

/// `tutelage up` supervises its children: the learner and then the recorder killed with
/// SIGKILL are started again on their endpoints (the exit logged), the others keep running,
/// and an experiment submitted afterwards is played and recorded as in memory.
#[tokio::test(flavor = "multi_thread")]
async fn up_starts_a_killed_service_again_and_the_next_experiment_is_recorded() {
    use tutelage_schemas::Service;
    let dir = scratch("supervise");
    let db = dir.join("sup.db");
    let (mut up, hub) = start_up(&db);
    let watcher = session_at(&hub).await;
    // Waits until exactly one instance of `service` is on the bus, and not `old`.
    let one_new = |service: Service, old: Option<String>| {
        let watcher = &watcher;
        async move {
            for _ in 0..300 {
                let found = tutelage_bus::discover(watcher, Duration::from_millis(200))
                    .await
                    .unwrap();
                if let Some([only]) = found.get(&service).map(Vec::as_slice) {
                    if Some(only) != old.as_ref() {
                        return only.clone();
                    }
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            panic!("no single new {service:?} on the bus")
        }
    };
    for (n, (service, name)) in [
        (Service::Learner, "learner"),
        (Service::Recorder, "recorder"),
    ]
    .into_iter()
    .enumerate()
    {
        let before = one_new(service, None).await;
        // SAFETY: kill(2) on a process id read from `up`'s log, a child of ours.
        unsafe {
            libc::kill(pid_of(&up.log(), name), libc::SIGKILL);
        }
        up.wait_for(&format!("the {name} exited"), 1, Duration::from_secs(20));
        up.wait_for("is running again", n + 1, Duration::from_secs(30));
        let after = one_new(service, Some(before)).await;
        assert!(after.starts_with(name), "{after}");
        assert!(up.is_running(), "up stopped: {}", up.log());
    }
    let text = small_experiment("sup", 2, "");
    let file = write(&dir, "sup.toml", &text);
    let mut exp = experiment_at(&file, &hub, &[]);
    assert!(
        exp.wait(Duration::from_secs(120)).success(),
        "{}\n{}",
        exp.log(),
        up.log()
    );
    let (_, runs) = plan::load(&text).unwrap();
    let mut conn = open_db(&db).await;
    for spec in &runs {
        assert_recorded_as_in_memory(&mut conn, spec).await;
    }
    assert!(up.terminate().success(), "{}", up.log());
}

/// An experiment in a database is bound to its plan: the same file again adds to it, a
/// changed file under the same name is refused with the name and what to do, and the database
/// is left as it was; with `--replace` the changed file runs and nothing of the old one stays.
#[tokio::test(flavor = "multi_thread")]
async fn a_changed_plan_under_an_existing_name_is_refused_and_changes_nothing() {
    let dir = scratch("identity");
    let text = small_experiment("same", 1, "");
    let (mut first, db) = experiment_alone(&dir, "same", &text);
    assert!(
        first.wait(Duration::from_secs(120)).success(),
        "{}",
        first.log()
    );
    let snapshot = |db: std::path::PathBuf| async move {
        let mut conn = open_db(&db).await;
        let mut all = Vec::new();
        for t in [
            "experiments",
            "runs",
            "attempts",
            "steps",
            "feedback",
            "credits",
            "episodes",
            "rejected",
        ] {
            let n: i64 = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM {t}"))
                .fetch_one(&mut conn)
                .await
                .unwrap();
            all.push((t, n));
        }
        let plans: Vec<(String, String)> = sqlx::query_as("SELECT name, plan FROM experiments")
            .fetch_all(&mut conn)
            .await
            .unwrap();
        (all, plans)
    };
    let before = snapshot(db.clone()).await;
    assert_eq!(before.1.len(), 1);
    assert_eq!(
        before.1[0].1.len(),
        16,
        "the plan's fingerprint is recorded"
    );
    // The same file again, on fresh services (as after a restart, or a `Start` replayed): every
    // run is answered with its recorded state, none is played or written again, and the
    // comparison printed is the same.
    let (mut again, _) = experiment_alone(&dir, "same", &text);
    assert!(
        again.wait(Duration::from_secs(120)).success(),
        "{}",
        again.log()
    );
    // The submitter asks the recorders' files before it starts anything: both are answered
    // at once, and no `Start` is sent.
    let log = again.log();
    assert!(
        log.contains("2 runs already recorded (not played again)"),
        "{log}"
    );
    assert!(log.contains("2 complete"), "{log}");
    let table = |log: &str| {
        log.lines()
            .filter(|l| l.starts_with("# ") || l.starts_with("test: "))
            .map(str::to_owned)
            .collect::<Vec<_>>()
    };
    assert!(!table(&log).is_empty(), "{log}");
    assert_eq!(table(&log), table(&first.log()), "the comparison changed");
    assert_eq!(snapshot(db.clone()).await, before, "the database changed");
    // The same name, another seed: refused.
    let changed = text.replace("seed = 11", "seed = 12");
    let (mut second, _) = experiment_alone(&dir, "same", &changed);
    assert!(
        !second.wait(Duration::from_secs(120)).success(),
        "{}",
        second.log()
    );
    let log = second.log();
    assert!(
        log.contains("\"same\"") && log.contains("another plan") && log.contains("name"),
        "{log}"
    );
    assert_eq!(snapshot(db.clone()).await, before, "the database changed");
    // With --replace, the changed file runs under the name, and nothing of the old one stays.
    let (mut third, _) = experiment_alone_with(&dir, "same", &changed, &["--replace"]);
    assert!(
        third.wait(Duration::from_secs(120)).success(),
        "{}",
        third.log()
    );
    let after = snapshot(db.clone()).await;
    assert_ne!(after.1, before.1, "the plan was not replaced");
    let (_, runs) = plan::load(&changed).unwrap();
    let mut conn = open_db(&db).await;
    for spec in &runs {
        assert_recorded_as_in_memory(&mut conn, spec).await;
    }
    let seeds: Vec<i64> = sqlx::query_scalar("SELECT DISTINCT seed FROM runs")
        .fetch_all(&mut conn)
        .await
        .unwrap();
    let new: Vec<i64> = runs.iter().map(|r| r.seed as i64).collect();
    assert!(
        seeds.iter().all(|s| new.contains(s)),
        "a run of the old plan stayed: {seeds:?}"
    );
}

/// A study participant's session counts only if they finished the study's flow (the
/// questionnaire, then the end page and its code): `compare` leaves out a complete run whose
/// participant did not, and says so. Here a simulated experiment's file stands for a study's:
/// two of its runs get participant records, one finished and one not.
#[tokio::test(flavor = "multi_thread")]
async fn compare_leaves_out_a_participant_who_did_not_finish_the_flow() {
    let dir = scratch("flow");
    let db = simulated_db(&dir, "flow", 4);
    let table = |db: &std::path::Path| {
        let (code, out, err) = tutelage_in(None, &["compare", "--db", db.to_str().unwrap()]);
        assert_eq!(code, Some(0), "{err}");
        out
    };
    let before = table(&db);
    assert!(before.contains("n=4"), "{before}");
    {
        use sqlx::ConnectOptions;
        let mut w = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(&db)
            .connect()
            .await
            .unwrap();
        for (run, ended) in [
            ("flow.undo.t000.r0", Some("completed")),
            ("flow.undo.t001.r0", None),
        ] {
            sqlx::query(
                "INSERT INTO participants (run_id, study, condition, consent_sha256, consented_us, token_sha256, ended) \
                 VALUES (?, 'flow', 'undo', 'c', 1, 't', ?)",
            )
            .bind(run)
            .bind(ended)
            .execute(&mut w)
            .await
            .unwrap();
        }
        sqlx::query("INSERT INTO answers (run_id, question, answer, answered_us) VALUES ('flow.undo.t000.r0', 'strategy', ?, 2)")
            .bind("I rewarded, then \"waited\"\r\nand undid")
            .execute(&mut w)
            .await
            .unwrap();
    }
    let after = table(&db);
    assert!(
        after.contains("1 complete whose participant did not finish the study"),
        "{after}"
    );
    assert!(
        after.contains("n=3"),
        "the unfinished run was compared: {after}"
    );
    assert!(
        after.contains("n=4"),
        "the finished one was left out: {after}"
    );
    // `plot` counts the same sessions, and `export` keeps every one, saying which are compared.
    let out = dir.join("figures");
    let (code, _, err) = tutelage_in(
        None,
        &[
            "plot",
            "--db",
            db.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
    );
    assert_eq!(code, Some(0), "{err}");
    let curves = std::fs::read_to_string(out.join("learning_curves.svg")).unwrap();
    assert!(
        curves.contains("undo (n = 3)"),
        "the plot counts the unfinished run"
    );
    // Each figure in both formats: a PNG at 307 dots to the inch of its 3.5 or 7 inches.
    for (name, width) in [
        ("learning_curves", 1075),
        ("measures", 2150),
        ("feedback_q1", 2150),
    ] {
        let png = std::fs::read(out.join(format!("{name}.png"))).unwrap();
        assert_eq!(&png[1..4], b"PNG", "{name}.png is not a PNG");
        let w = u32::from_be_bytes(png[16..20].try_into().unwrap());
        assert_eq!(w, width, "{name}.png's width");
        assert!(out.join(format!("{name}.svg")).exists());
    }
    let out = dir.join("export");
    let (code, _, err) = tutelage_in(
        None,
        &[
            "export",
            "--db",
            db.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
    );
    assert_eq!(code, Some(0), "{err}");
    let csv = std::fs::read_to_string(out.join("sessions.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let (run, compared) = (
        header.iter().position(|h| *h == "run_id").unwrap(),
        header.iter().position(|h| *h == "compared").unwrap(),
    );
    let left_out: Vec<&str> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[compared] == "0")
        .map(|f| f[run])
        .collect();
    assert_eq!(csv.lines().count(), 1 + 8, "every session exported: {csv}");
    assert_eq!(left_out, ["flow.undo.t001.r0"], "{csv}");
    // A table with no row still has its header (pandas reads it); the study's participants
    // come out too, quoted where their fields need it.
    let changes = std::fs::read_to_string(out.join("strategy_changes.csv")).unwrap();
    assert_eq!(changes.lines().count(), 1, "{changes:?}");
    assert!(changes.starts_with("run_id,"), "{changes:?}");
    let participants = std::fs::read_to_string(out.join("participants.csv")).unwrap();
    assert_eq!(participants.lines().count(), 1 + 2, "{participants}");
    assert!(participants.contains("flow.undo.t000.r0") && participants.contains("completed"));
    let answers = std::fs::read_to_string(out.join("answers.csv")).unwrap();
    assert_eq!(
        answers,
        "run_id,question,answer,answered_us\nflow.undo.t000.r0,strategy,\"I rewarded, then \"\"waited\"\"\r\nand undid\",2\n"
    );
    // Beside each CSV, the same table as Parquet, its columns typed: the counts as whole
    // numbers, the shares as reals, the names and the answer (line break and all) as text.
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::record::RowAccessor;
    let open = |name: &str| {
        SerializedFileReader::new(std::fs::File::open(out.join(name)).unwrap()).unwrap()
    };
    let sessions = open("sessions.parquet");
    assert_eq!(sessions.metadata().file_metadata().num_rows(), 8);
    let schema = sessions.metadata().file_metadata().schema_descr();
    let physical = |name: &str| {
        schema
            .columns()
            .iter()
            .find(|c| c.name() == name)
            .map(|c| c.physical_type())
            .unwrap_or_else(|| panic!("no column {name}"))
    };
    use parquet::basic::Type as P;
    assert_eq!(physical("run_id"), P::BYTE_ARRAY);
    assert_eq!(physical("failures"), P::INT64);
    assert_eq!(physical("positive_share"), P::DOUBLE);
    assert_eq!(physical("compared"), P::INT64);
    let answers = open("answers.parquet");
    let row = answers.get_row_iter(None).unwrap().next().unwrap().unwrap();
    assert_eq!(
        row.get_string(2).unwrap(),
        "I rewarded, then \"waited\"\r\nand undid"
    );
    assert_eq!(row.get_long(3).unwrap(), 2);
    // An empty table is a valid file with its columns.
    let changes = open("strategy_changes.parquet");
    assert_eq!(changes.metadata().file_metadata().num_rows(), 0);
    assert!(
        changes
            .metadata()
            .file_metadata()
            .schema_descr()
            .num_columns()
            > 3
    );
}

/// Plays `file` (under `deploy/experiments`) in memory with `teachers` teachers into `db`, and
/// returns `compare`'s JSON and its table.
fn simulated_comparison(
    file: &str,
    teachers: &str,
    db: &std::path::Path,
) -> (serde_json::Value, String) {
    let file = format!(
        "{}/../../deploy/experiments/{file}",
        env!("CARGO_MANIFEST_DIR")
    );
    let db = db.to_str().unwrap();
    let (code, _, err) = tutelage_in(
        None,
        &[
            "simulate",
            "--experiment",
            &file,
            "--teachers",
            teachers,
            "--db",
            db,
        ],
    );
    assert_eq!(code, Some(0), "{err}");
    let (code, json, err) = tutelage_in(None, &["compare", "--db", db, "--format", "json"]);
    assert_eq!(code, Some(0), "{err}");
    let (_, text, _) = tutelage_in(None, &["compare", "--db", db]);
    (serde_json::from_str(&json).unwrap(), text)
}

/// The baseline an experiment file names is the one `compare` sets the others against, whatever
/// it is called (`tamer-window.toml`'s is "published"; before, compare ignored the file and took
/// "far", the first by name). `--baseline` still chooses another.
#[test]
fn compare_sets_every_condition_against_the_files_own_baseline() {
    let dir = scratch("compare-baseline");
    let (c, text) = simulated_comparison("tamer-window.toml", "6", &dir.join("w.db"));
    assert_eq!(c["baseline"], "published", "{text}");
    assert!(text.contains("near against published"), "{text}");
    let db = dir.join("w.db");
    let (code, text, err) = tutelage_in(
        None,
        &[
            "compare",
            "--db",
            db.to_str().unwrap(),
            "--baseline",
            "near",
        ],
    );
    assert_eq!(code, Some(0), "{err}");
    assert!(text.contains("published against near"), "{text}");
}

/// The line of `measure` (against the baseline) in a comparison's JSON.
fn line_of<'a>(c: &'a serde_json::Value, measure: &str) -> &'a serde_json::Value {
    c["lines"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["measure"] == measure)
        .unwrap()
}

/// `compare` on one session a condition prints the means and says why there is no spread and
/// no test, instead of NaN, "-" or a p-value from one number against one; the actions to the
/// goal are tested over every session, those that never reached it ranked last; and with
/// replicates, it says in how many each difference is significant and pools it.
#[test]
fn compare_says_why_it_has_no_test_and_counts_every_session_to_the_goal() {
    let dir = scratch("compare-small");
    let (c, text) = simulated_comparison("table1.toml", "1", &dir.join("one.db"));
    assert!(!text.contains("NaN"), "{text}");
    assert!(
        text.contains("1 session in baseline: a spread and a test need two or more"),
        "{text}"
    );
    for line in c["lines"].as_array().unwrap() {
        for test in [
            "t",
            "p_one_tailed",
            "mann_whitney_p",
            "paired_p",
            "wilcoxon_p",
            "sd",
        ] {
            assert!(line[test].is_null(), "{test} from one session: {line}");
        }
    }
    for g in c["goal"].as_array().unwrap() {
        assert!(g["log_rank_p"].is_null(), "{g}");
    }
    // With 40 teachers: the actions to G row has no Welch t (a mean over the sessions that
    // reached it), and its rank and sign tests count all 40 pairs.
    let (c, _) = simulated_comparison("table1.toml", "40", &dir.join("forty.db"));
    let to_goal = line_of(&c, "actions_to_goal");
    assert!(
        to_goal["t"].is_null() && to_goal["paired_p"].is_null(),
        "{to_goal}"
    );
    assert!(to_goal["mann_whitney_p"].is_number(), "{to_goal}");
    assert!(to_goal["sign_test_p"].is_number(), "{to_goal}");
    assert_eq!(to_goal["pairs"], 40, "{to_goal}");
    let states = line_of(&c, "unique_states");
    assert!(
        states["t"].is_number() && states["sd"].is_number(),
        "{states}"
    );
    assert!(
        c["replicates"].as_array().unwrap().is_empty(),
        "one replicate: nothing to pool"
    );
    // With replicates (table1-seeds: 5, and 3 conditions against the baseline, 5 measures each,
    // not the censored one).
    let (c, text) = simulated_comparison("table1-seeds.toml", "6", &dir.join("seeds.db"));
    let reps = c["replicates"].as_array().unwrap();
    assert_eq!(reps.len(), 15, "{reps:?}");
    for r in reps {
        assert_eq!(r["replicates"], 5, "{r}");
        let (d, lo, hi) = (
            r["difference"].as_f64().unwrap(),
            r["difference_low"].as_f64().unwrap(),
            r["difference_high"].as_f64().unwrap(),
        );
        assert!(lo <= d && d <= hi, "{r}");
    }
    assert!(text.contains("Across replicates"), "{text}");
}

/// Gymnasium's toy-text tasks by their registry ids, each taught by the simulated oracle
/// through the four services (the baseline against UNDO where actions reverse): every run
/// `complete`, and its steps and feedback equal the in-memory runner's, which steps the same
/// Gymnasium environment in this test's own process.
#[tokio::test(flavor = "multi_thread")]
async fn gymnasium_tasks_run_across_processes_as_in_one() {
    tutelage_python::register();
    let dir = scratch("gymnasium");
    for (name, params) in [
        (
            "lake",
            r#"id = "FrozenLake-v1", is_slippery = false, actions = "left, down, right, up", undo = "left:right, up:down""#,
        ),
        (
            "cliff",
            r#"id = "CliffWalking-v1", actions = "up, right, down, left", undo = "up:down, left:right""#,
        ),
        ("taxi", r#"id = "Taxi-v3""#),
        // No table: explored by its state hash, its actions named by MiniGrid.
        (
            "grid",
            r#"id = "minigrid:MiniGrid-Empty-5x5-v0", undo = "left:right""#,
        ),
        // Slippery: each move goes where it was meant a third of the time.
        (
            "slippery",
            r#"id = "FrozenLake-v1", actions = "left, down, right, up", undo = "left:right, up:down""#,
        ),
    ] {
        let text = small_experiment(name, 3, "").replace(
            "[environment]\nname = \"kitchen\"",
            &format!("[environment]\nname = \"gymnasium\"\nparams = {{ {params} }}"),
        );
        let (mut p, db) = experiment_alone(&dir, name, &text);
        assert!(p.wait(Duration::from_secs(120)).success(), "{}", p.log());
        assert!(p.log().contains("6/6 sessions ended"), "{}", p.log());
        assert!(p.log().contains("undo against baseline"), "{}", p.log());
        let (_, runs) = plan::load(&text).unwrap();
        let mut conn = open_db(&db).await;
        let mut goals = 0;
        for spec in &runs {
            let mem = assert_recorded_as_in_memory(&mut conn, spec).await;
            assert!(!mem.record.steps().is_empty(), "{} has no steps", spec.run);
            goals += mem.measures.goals;
            let status: String = sqlx::query_scalar("SELECT status FROM runs WHERE run_id = ?")
                .bind(spec.run.as_str())
                .fetch_one(&mut conn)
                .await
                .unwrap();
            assert_eq!(status, "complete", "{}", spec.run);
        }
        if name == "lake" {
            assert!(goals > 0, "{name}: no session reached the goal");
        }
        // The oracle judges by the task's own table: it praises and it scolds.
        let (praise, blame): (i64, i64) = sqlx::query_as(
            "SELECT SUM(reward > 0), SUM(reward < 0) FROM feedback WHERE reward IS NOT NULL",
        )
        .fetch_one(&mut conn)
        .await
        .unwrap();
        assert!(
            praise > 0 && blame > 0,
            "{name}: {praise} praised, {blame} blamed"
        );
        if name == "taxi" {
            // No undo was named: UNDO has nothing to take back, and never does.
            let undone: i64 =
                sqlx::query_scalar("SELECT COUNT(*) FROM steps WHERE chosen_by = 'undo'")
                    .fetch_one(&mut conn)
                    .await
                    .unwrap();
            assert_eq!(undone, 0);
        }
    }
}

/// A simulated teacher written in Python (`deploy/python/value_teacher.py`: it judges by the
/// Q-function of value iteration over FrozenLake's own table, each teacher with its own values
/// drawn from the population ranges) teaches FrozenLake across the four services: every run
/// `complete` and equal, step by step, to the in-memory run of the same file; the native
/// learner learns from it; and its teachers differ as their drawn values say.
#[tokio::test(flavor = "multi_thread")]
async fn a_python_teacher_teaches_frozenlake_across_processes_as_in_one() {
    tutelage_python::register();
    let dir = scratch("python-teacher");
    let class = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../deploy/python/value_teacher.py")
        .canonicalize()
        .unwrap();
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../deploy/experiments/frozenlake-python-teacher.toml"),
    )
    .unwrap()
    .replace(
        "deploy/python/value_teacher.py",
        &class.display().to_string(),
    )
    .replace("teachers = 24", "teachers = 4");
    let (mut p, db) = experiment_alone(&dir, "pyteacher", &text);
    assert!(p.wait(Duration::from_secs(120)).success(), "{}", p.log());
    assert!(p.log().contains("8/8 sessions ended"), "{}", p.log());
    let (_, runs) = plan::load(&text).unwrap();
    let mut conn = open_db(&db).await;
    let mut goals = 0;
    for spec in &runs {
        goals += assert_recorded_as_in_memory(&mut conn, spec)
            .await
            .measures
            .goals;
    }
    assert!(
        goals >= runs.len() as u32,
        "{goals} goals in {} sessions",
        runs.len()
    );
    // Each teacher answers about as often as its drawn probability says.
    let rows: Vec<(String, f64)> = sqlx::query_as(
        "SELECT r.run_id, CAST(COUNT(f.reward) AS REAL) / COUNT(*) FROM runs r \
         JOIN feedback f USING (run_id) WHERE r.condition = 'baseline' GROUP BY r.run_id",
    )
    .fetch_all(&mut conn)
    .await
    .unwrap();
    for (run, share) in &rows {
        let spec = runs.iter().find(|r| r.run.as_str() == run).unwrap();
        let drawn = spec.teacher.params.0["feedback_probability"]
            .number()
            .unwrap();
        assert!(
            (share - drawn).abs() < 0.1,
            "{run}: answered {share}, drew {drawn}"
        );
    }
}

/// A Python teacher that raises when asked about step 17 of some runs
/// (`tests/data/fragile_teacher.py`): as for an environment and a learner, each such run ends
/// `aborted` with the exception's last line, the others `complete` and equal to the in-memory
/// record.
#[tokio::test(flavor = "multi_thread")]
async fn a_python_teacher_that_raises_aborts_its_run_with_the_reason_and_the_rest_complete() {
    tutelage_python::register();
    let dir = scratch("raising-teacher");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    for from in [
        "deploy/python/value_teacher.py",
        "tests/data/fragile_teacher.py",
    ] {
        let from = root.join(from);
        std::fs::copy(&from, dir.join(from.file_name().unwrap())).unwrap();
    }
    let class = dir.join("fragile_teacher.py");
    let text =
        std::fs::read_to_string(root.join("deploy/experiments/frozenlake-python-teacher.toml"))
            .unwrap()
            .replace(
                "deploy/python/value_teacher.py:ValueTeacher",
                &format!("{}:Fragile", class.display()),
            )
            .replace("teachers = 24", "teachers = 4");
    raising_plugin_aborts_its_runs(
        &dir,
        &text,
        "ZeroDivisionError: the teacher lost count at step 17",
    )
    .await;
}

/// Every experiment file the repository ships is planned without a complaint (a file the docs
/// tell people to run must run), the Gymnasium ones with the worlds the binary registers.
#[test]
fn every_shipped_experiment_file_is_accepted() {
    tutelage_python::register();
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/experiments");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            // Paths in a file are the working directory's, which is the repository's root
            // for the commands the docs give, and this package's folder for its tests.
            let text = std::fs::read_to_string(&path).unwrap().replace(
                "\"deploy/",
                &format!("\"{}/../../deploy/", env!("CARGO_MANIFEST_DIR")),
            );
            // A calibration file is `tutelage calibrate`'s, not an experiment.
            if text.contains("[[candidate]]") {
                continue;
            }
            if let Err(e) = plan::load(&text) {
                panic!("{}: {e}", path.display());
            }
            n += 1;
        }
    }
    assert!(n >= 11, "only {n} files under {dir}");
}

/// A lab's own Gymnasium task, a Python module beside its experiment file (`id =
/// "corridor:Corridor-v0"` imports it, as `gymnasium.make` does): played across the four
/// processes and by `simulate` in another, both started in the file's directory, the two
/// records are the same, run by run.
#[tokio::test(flavor = "multi_thread")]
async fn a_labs_own_gymnasium_task_beside_its_file_is_taught_and_recorded() {
    let dir = scratch("own-task");
    let module = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/corridor.py");
    std::fs::copy(module, dir.join("corridor.py")).unwrap();
    let text = small_experiment("corridor", 2, "").replace(
        "[environment]\nname = \"kitchen\"",
        "[environment]\nname = \"gymnasium\"\nparams = { id = \"corridor:Corridor-v0\", length = 8, actions = \"back, forward\", undo = \"back:forward\" }",
    );
    let file = write(&dir, "corridor.toml", &text);
    let db = dir.join("corridor.db");
    let mut p = experiment_in(&dir, &file, &db);
    assert!(p.wait(Duration::from_secs(120)).success(), "{}", p.log());
    assert!(p.log().contains("4/4 sessions ended"), "{}", p.log());
    let (code, mem, err) = simulate_in(&dir, &file);
    assert_eq!(code, Some(0), "{err}");
    let (mut a, mut b) = (open_db(&db).await, open_db(&mem).await);
    let runs: Vec<String> = sqlx::query_scalar("SELECT run_id FROM runs ORDER BY run_id")
        .fetch_all(&mut a)
        .await
        .unwrap();
    assert_eq!(runs.len(), 4);
    for run in &runs {
        let s = steps(&mut a, run).await;
        assert!(!s.is_empty(), "{run}");
        assert_eq!(s, steps(&mut b, run).await, "steps of {run}");
        assert_eq!(
            feedback(&mut a, run).await,
            feedback(&mut b, run).await,
            "feedback of {run}"
        );
    }
    // Without the module on the path the file is refused before anything runs, with why.
    let elsewhere = scratch("own-task-elsewhere");
    let (code, _, err) = tutelage_in(
        Some(&elsewhere),
        &["simulate", "--experiment", file.to_str().unwrap()],
    );
    assert_eq!(code, Some(1));
    assert!(err.contains("No module named 'corridor'"), "{err}");
}

/// On a slippery FrozenLake the simulated teachers know the odds: the actions they call right
/// are the ones that give the best chance of reaching the goal (value iteration over
/// Gymnasium's own table; in the states where one action alone is best, the textbook policy).
#[test]
fn on_a_slippery_lake_the_oracle_calls_right_what_raises_the_chance_of_the_goal() {
    tutelage_python::register();
    let spec = PluginSpec::named("gymnasium").with(
        "id",
        tutelage_schemas::spec::Param::Text("FrozenLake-v1".into()),
    );
    let k = tutelage_teacher::oracle::Knowledge::of(&spec).unwrap();
    assert!(!k.model.deterministic());
    let best = |s: u32| -> Vec<u16> {
        (0..4)
            .filter(|a| {
                k.is_optimal(
                    tutelage_schemas::StateIndex(s),
                    tutelage_schemas::ActionId(*a),
                )
            })
            .collect()
    };
    // left 0, down 1, right 2, up 3; the holes are 5, 7, 11, 12 and the goal 15.
    for (s, a) in [(1, 3), (4, 0), (8, 3), (9, 1), (10, 0), (13, 2), (14, 1)] {
        assert_eq!(best(s), [a], "state {s}");
    }
    // A teacher beside a hole calls the move away from it progress.
    assert!(
        k.goal_distance(tutelage_schemas::StateIndex(14))
            < k.goal_distance(tutelage_schemas::StateIndex(10))
    );
}

/// A scratch directory holding a lab's modules from `tests/data`, on the embedded interpreter's
/// path too (the in-memory runner of a test imports them as the services do).
fn lab_dir(name: &str, modules: &[&str]) -> std::path::PathBuf {
    let dir = scratch(name);
    for module in modules {
        let from = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/data")
            .join(module);
        std::fs::copy(from, dir.join(module)).unwrap();
    }
    tutelage_python::interpreter::add_to_path(&dir).unwrap();
    dir
}

/// A Python environment that raises at the 17th step of some runs (`tests/data/collapsing.py`):
/// each such run ends `aborted` with the exception's last line as the reason, after the fault
/// policy's three attempts, and the experiment says so and exits non-zero; every other run is
/// `complete` and equal to the in-memory record. Which runs fail is the same in memory.
#[tokio::test(flavor = "multi_thread")]
async fn a_python_environment_that_raises_aborts_its_run_with_the_reason_and_the_rest_complete() {
    tutelage_python::register();
    let dir = lab_dir("raising", &["corridor.py", "collapsing.py"]);
    let text = small_experiment("raising", 4, "").replace(
        "[environment]\nname = \"kitchen\"",
        "[environment]\nname = \"gymnasium\"\nparams = { id = \"collapsing:Collapsing-v0\", length = 8, actions = \"back, forward\", undo = \"back:forward\" }",
    );
    raising_plugin_aborts_its_runs(&dir, &text, "ValueError: the floor gave way at step 17").await;
}

/// A Python environment whose 17th step never returns in some runs (`tests/data/stuck.py`):
/// its `time_limit_s` interrupts the call, and each such run ends `aborted` saying so, after
/// three attempts, never a hung experiment; the others are `complete`, as in memory.
#[tokio::test(flavor = "multi_thread")]
async fn a_python_environment_that_hangs_is_interrupted_and_its_run_aborted() {
    tutelage_python::register();
    let dir = lab_dir("stuck", &["corridor.py", "collapsing.py", "stuck.py"]);
    let text = small_experiment("stuck", 4, "").replace(
        "[environment]\nname = \"kitchen\"",
        "[environment]\nname = \"gymnasium\"\nparams = { id = \"stuck:Stuck-v0\", length = 8, actions = \"back, forward\", undo = \"back:forward\", time_limit_s = 0.5 }",
    );
    raising_plugin_aborts_its_runs(
        &dir,
        &text,
        "it took longer than 0.5 s and was interrupted (the plugin's time_limit_s)",
    )
    .await;
}

/// A Python learner that raises when asked for step 17 of some runs
/// (`tests/data/fragile_learner.py`): as for an environment, each such run ends `aborted` with
/// the exception's last line after three attempts, the others are `complete` and equal to the
/// in-memory record, and `simulate --db` records the same.
#[tokio::test(flavor = "multi_thread")]
async fn a_python_learner_that_raises_aborts_its_run_with_the_reason_and_the_rest_complete() {
    tutelage_python::register();
    let dir = scratch("raising-learner");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    for from in ["deploy/python/qlearner.py", "tests/data/fragile_learner.py"] {
        let from = root.join(from);
        std::fs::copy(&from, dir.join(from.file_name().unwrap())).unwrap();
    }
    let class = dir.join("fragile_learner.py");
    let text = small_experiment("fragile", 4, "").replace(
        "[teacher]",
        &format!(
            "[learner]\nname = \"python\"\nparams = {{ class = \"{}:Fragile\" }}\n\n[teacher]",
            class.display()
        ),
    );
    raising_plugin_aborts_its_runs(
        &dir,
        &text,
        "RuntimeError: the learner lost its table at step 17",
    )
    .await;
}

/// Plays `text` (whose Python plugin raises in some runs, with a reason ending in `reason`)
/// across the services in `dir`, then checks the record run by run against the in-memory one.
async fn raising_plugin_aborts_its_runs(dir: &std::path::Path, text: &str, reason_end: &str) {
    let file = write(dir, "raising.toml", text);
    let db = dir.join("raising.db");
    let mut p = experiment_in(dir, &file, &db);
    let status = p.wait(Duration::from_secs(180));
    let log = p.log();
    assert!(!status.success(), "{log}");
    assert!(log.contains(reason_end), "{log}");
    let (_, runs) = plan::load(text).unwrap();
    let mut conn = open_db(&db).await;
    let (mut failed, mut whole) = (0, 0);
    for spec in &runs {
        let (state, reason): (String, Option<String>) =
            sqlx::query_as("SELECT status, reason FROM runs WHERE run_id = ?")
                .bind(spec.run.as_str())
                .fetch_one(&mut conn)
                .await
                .unwrap();
        match tutelage_sim::runner::run_session(spec) {
            Err(tutelage_sim::runner::RunError::Failed { reason: why, .. }) => {
                failed += 1;
                assert_eq!(state, "aborted", "{}", spec.run);
                let reason = reason.unwrap_or_default();
                assert_eq!(reason, why, "{}", spec.run);
                assert!(reason.ends_with(reason_end), "{reason}");
                let attempts: Vec<String> = sqlx::query_scalar(
                    "SELECT status FROM attempts WHERE run_id = ? ORDER BY attempt",
                )
                .bind(spec.run.as_str())
                .fetch_all(&mut conn)
                .await
                .unwrap();
                assert_eq!(attempts, ["aborted", "aborted", "aborted"], "{}", spec.run);
            }
            Ok(_) => {
                whole += 1;
                assert_eq!(state, "complete", "{}", spec.run);
                assert_recorded_as_in_memory(&mut conn, spec).await;
            }
            Err(e) => panic!("{e}"),
        }
    }
    assert!(failed > 0 && whole > 0, "{failed} failed, {whole} whole");
    // `simulate --db` records the same: the failing runs `aborted` with the same reasons, and
    // it fails too.
    let (code, mem, err) = simulate_in(dir, &file);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("did not end complete"), "{err}");
    let sql = "SELECT run_id, status, reason FROM runs ORDER BY run_id";
    let in_memory: Vec<(String, String, Option<String>)> = sqlx::query_as(sql)
        .fetch_all(&mut open_db(&mem).await)
        .await
        .unwrap();
    let services: Vec<(String, String, Option<String>)> =
        sqlx::query_as(sql).fetch_all(&mut conn).await.unwrap();
    assert_eq!(services, in_memory);
}

/// The Python package (`bindings/python`, which `tests/run` builds and installs into `.venv`)
/// decodes a message exactly as the services encode it and encodes a person's feedback that the
/// services' own decoder accepts; a malformed payload is a `ValueError` with the reason.
#[test]
fn the_python_package_speaks_the_wire_format_through_the_schemas() {
    let spec = &plan::load(&small_experiment("sdk", 1, "")).unwrap().1[0];
    let first = tutelage_sim::runner::messages(spec)
        .unwrap()
        .into_iter()
        .find_map(|m| match m {
            tutelage_schemas::Logged::Observation(o) if o.step == 3 => Some(o),
            _ => None,
        })
        .unwrap();
    let hex: String = codec::encode(&first)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let script = "import json, sys, tutelage\n\
        obs = tutelage.decode('observation', bytes.fromhex(sys.argv[1]))\n\
        print(json.dumps(obs))\n\
        print(tutelage.encode_feedback(obs['run'], 1, obs['step'], reward=-0.5, sent_at_us=7).hex())\n\
        try:\n    tutelage.decode('observation', bytes.fromhex(sys.argv[1])[:9])\nexcept ValueError as e:\n    print(e)\n";
    let out = std::process::Command::new(python())
        .args(["-c", script, &hex])
        .output()
        .unwrap();
    let text = stdout_of_success(&out);
    let mut lines = text.lines();
    let decoded: serde_json::Value = serde_json::from_str(lines.next().unwrap()).unwrap();
    assert_eq!(decoded, serde_json::to_value(&first).unwrap());
    let bytes: Vec<u8> = (0..lines.next().unwrap().len() / 2)
        .map(|i| u8::from_str_radix(&text.lines().nth(1).unwrap()[2 * i..2 * i + 2], 16).unwrap())
        .collect();
    let f = codec::decode_feedback(&bytes, codec::Format::Bincode).unwrap();
    assert_eq!(
        (
            f.run.as_str(),
            f.seq,
            f.step,
            f.reward,
            f.source,
            f.sent_at_us
        ),
        (
            first.run.as_str(),
            1,
            3,
            Some(-0.5),
            FeedbackSource::Human,
            7
        )
    );
    let refusal = lines.next().unwrap();
    assert!(
        !refusal.is_empty(),
        "a truncated payload is refused with why"
    );
}
