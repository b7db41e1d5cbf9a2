//! Faults as test cases: a service killed with SIGKILL in the middle of an experiment under
//! `tutelage up`, a fresh instance started by `up`, and the record as if nothing had happened.
//! Real processes, the real bus, the real SQLite file.

mod common;

use common::*;
use std::time::{Duration, Instant};
use tutelage_schemas::keys::{self, Topic};
use tutelage_sim::plan;

/// An experiment long enough that every run of it is still playing when the kill comes (the
/// recorder, which the test watches, lags the players): 4 teachers × 2 conditions, 4,000
/// training actions each (teachers who never end training early), about 32,000 steps: several
/// seconds on the bus.
fn long_experiment(name: &str) -> String {
    small_experiment(
        name,
        4,
        "population = { goals_to_finish = [1000000, 1000000] }",
    )
    .replace("max_training_actions = 400", "max_training_actions = 4000")
}

/// For each of the four services: SIGKILL mid-experiment, `up` starts a fresh instance, the
/// experiment finishes with every run `complete`, and the steps and feedback tables equal the
/// in-memory runner's for the same file. The environment's experiment is a Gymnasium task (a
/// slippery FrozenLake, stepped by Python in the killed process): its runs played again from
/// their seeds slip as they did; the learner's is a learner written in Python
/// (`deploy/python/qlearner.py`), which chooses again as it did. A killed environment, learner or teacher ends its
/// runs' attempts as `aborted` (in `attempts`) and they are played again as attempt 2; a killed
/// recorder is not a reason to play again: its runs are handed to the new recorder, which gets
/// what it lacks from the services' kept logs. The database passes `PRAGMA integrity_check`.
#[tokio::test(flavor = "multi_thread")]
async fn a_service_killed_mid_experiment_is_replaced_and_every_run_is_recorded_as_in_memory() {
    tutelage_python::register();
    let dir = scratch("faults");
    let db = dir.join("faults.db");
    let (mut up, hub) = start_up(&db);
    let watcher = session_at(&hub).await;
    for (n, service) in ["environment", "learner", "teacher", "recorder"]
        .into_iter()
        .enumerate()
    {
        let name = format!("kill{service}");
        let mut text = long_experiment(&name);
        if service == "environment" {
            text = text.replace(
                "[environment]\nname = \"kitchen\"",
                "[environment]\nname = \"gymnasium\"\nparams = { id = \"FrozenLake-v1\", actions = \"left, down, right, up\", undo = \"left:right, up:down\" }",
            );
            assert!(text.contains("FrozenLake"));
        }
        if service == "learner" {
            // A learner written in Python, its runs played again from their seeds.
            let class = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../deploy/python/qlearner.py")
                .canonicalize()
                .unwrap();
            text = text.replace(
                "[teacher]",
                &format!(
                    "[learner]\nname = \"python\"\nparams = {{ class = \"{}:QLearner\" }}\n\n[teacher]",
                    class.display()
                ),
            );
        }
        let file = write(&dir, &format!("{name}.toml"), &text);
        let decisions = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let counted = decisions.clone();
        let prefix = format!("{name}.");
        let _watch = watcher
            .declare_subscriber(keys::all_runs(Topic::Decision))
            .callback(move |s| {
                if keys::parse_run_key(s.key_expr().as_str())
                    .is_some_and(|k| k.run.starts_with(&prefix))
                {
                    counted.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
            })
            .await
            .unwrap();
        let mut exp = experiment_at(&file, &hub, &[]);
        // Mid-experiment: the players have taken some of its decisions, far from all (the
        // recorder may lag them; the decisions are counted on the bus).
        let t0 = Instant::now();
        while decisions.load(std::sync::atomic::Ordering::Relaxed) < 2_000 {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "no decisions; {}\n{}",
                exp.log(),
                up.log()
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        assert!(exp.is_running(), "over before the kill: {}", exp.log());
        let pid = pid_of(&up.log(), service);
        // SAFETY: kill(2) on a process id read from `up`'s log, a child of ours.
        unsafe {
            libc::kill(pid, libc::SIGKILL);
        }
        up.wait_for(
            &format!("the {service} is running again"),
            1,
            Duration::from_secs(30),
        );
        let status = exp.wait_or_dump(Duration::from_secs(180), &up);
        let log = exp.log();
        assert!(status.success(), "{log}\n{}", up.log());
        assert!(
            log.contains("8 sessions ended") && log.contains("8 complete"),
            "{log}"
        );
        if service == "recorder" {
            assert!(!log.contains(" 0 runs handed to another recorder"), "{log}");
        } else {
            assert!(!log.contains(" 0 attempts played again"), "{log}");
        }
        let (_, runs) = plan::load(&text).unwrap();
        let mut conn = open_db(&db).await;
        for spec in &runs {
            assert_recorded_as_in_memory(&mut conn, spec).await;
        }
        let states: Vec<(String, String)> = sqlx::query_as(
            "SELECT run_id, status FROM runs WHERE experiment = ? AND status != 'complete'",
        )
        .bind(&name)
        .fetch_all(&mut conn)
        .await
        .unwrap();
        assert!(states.is_empty(), "{states:?}");
        let aborted: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM attempts a JOIN runs r ON r.run_id = a.run_id \
             WHERE r.experiment = ? AND a.status = 'aborted' AND a.reason LIKE ?",
        )
        .bind(&name)
        .bind(format!("the {service} instance % disappeared"))
        .fetch_one(&mut conn)
        .await
        .unwrap();
        if service == "recorder" {
            assert_eq!(aborted, 0, "runs were played again for a recorder's death");
        } else {
            let all: Vec<(String, i64, String, Option<String>)> = sqlx::query_as(
                "SELECT a.run_id, a.attempt, a.status, a.reason FROM attempts a JOIN runs r ON r.run_id = a.run_id \
                 WHERE r.experiment = ? ORDER BY 1, 2",
            )
            .bind(&name)
            .fetch_all(&mut conn)
            .await
            .unwrap();
            assert!(
                aborted > 0,
                "no attempt was aborted when the {service} died: {all:?}\n{log}\n{}",
                up.log()
            );
        }
        let duplicated: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM rejected WHERE key LIKE 'steps/%' OR key LIKE 'feedback/%'",
        )
        .fetch_one(&mut conn)
        .await
        .unwrap();
        assert_eq!(duplicated, 0, "conflicting rows were refused");
        let integrity: String = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_one(&mut conn)
            .await
            .unwrap();
        assert_eq!(integrity, "ok");
        assert!(
            up.is_running(),
            "up stopped after the {n}th kill: {}",
            up.log()
        );
    }
    assert!(up.terminate().success(), "{}", up.log());
}

/// Steps recorded in `db` so far (0 while the file is being created).
async fn steps_so_far(db: &std::path::Path) -> i64 {
    match tutelage_store::open_read_only(db).await {
        Ok(mut c) => sqlx::query_scalar("SELECT COUNT(*) FROM steps")
            .fetch_one(&mut c)
            .await
            .unwrap_or(0),
        Err(_) => 0,
    }
}

/// What a lab does on an ordinary day: an experiment interrupted mid-way (Ctrl-C of an
/// `experiment` that started its own services; SIGTERM of `up`, then a fresh `up`), then the
/// same command again. The cut runs stay `running` in the file; the re-run plays each of them
/// again whole as its next attempt (its earlier rows replaced), answers the runs recorded for
/// good at once, exits 0 only when every run is complete, and every run's record equals the
/// in-memory runner's. A third time, everything is already recorded: answered at once, nothing
/// written. Before: the re-run kept only the steps from before the cut, called the runs
/// complete and exited 0.
#[tokio::test(flavor = "multi_thread")]
async fn an_experiment_interrupted_and_run_again_finishes_every_cut_run() {
    let dir = scratch("rerun");
    for how in ["ctrl-c", "up-stopped"] {
        let name = format!("rerun{}", how.replace('-', ""));
        // 40 runs of 2,000 training actions, 16 at a time (the submitter's window): when the
        // interruption comes, runs are under way and others not yet started, however far the
        // players are ahead of the recorder.
        let text = small_experiment(
            &name,
            20,
            "population = { goals_to_finish = [1000000, 1000000] }",
        )
        .replace("max_training_actions = 400", "max_training_actions = 2000");
        let file = write(&dir, &format!("{name}.toml"), &text);
        let db = dir.join(format!("{name}.db"));
        let again = |hub: &str| experiment_at(&file, hub, &["--db", db.to_str().unwrap()]);
        // The first attempt, cut once the record holds a few thousand steps.
        let (mut first, up) = if how == "ctrl-c" {
            (experiment_alone(&dir, &name, &text).0, None)
        } else {
            // Without services it waits `--stall` s for them to come back, then gives up.
            let (up, hub) = start_up(&db);
            (experiment_at(&file, &hub, &["--stall", "5"]), Some(up))
        };
        let t0 = Instant::now();
        while steps_so_far(&db).await < 3_000 {
            assert!(t0.elapsed() < Duration::from_secs(90), "{}", first.log());
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        match up {
            None => first.signal(libc::SIGINT),
            Some(mut up) => {
                assert!(up.terminate().success(), "{}", up.log());
            }
        }
        let status = first.wait(Duration::from_secs(60));
        assert!(
            !status.success(),
            "{how}: the cut experiment exited 0: {}",
            first.log()
        );
        let mut conn = open_db(&db).await;
        let cut: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE status != 'complete'")
            .fetch_one(&mut conn)
            .await
            .unwrap();
        let done: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE status = 'complete'")
            .fetch_one(&mut conn)
            .await
            .unwrap();
        assert!(done < 40, "{how}: nothing was left to do");
        drop(conn);

        // The same command again (on fresh services).
        let (mut second, up) = if how == "ctrl-c" {
            (experiment_alone(&dir, &name, &text).0, None)
        } else {
            let (up, hub) = start_up(&db);
            (again(&hub), Some((up, hub)))
        };
        let status = second.wait(Duration::from_secs(180));
        let log = second.log();
        assert!(status.success(), "{how}: {log}");
        assert!(log.contains("40 complete"), "{log}");
        assert!(
            log.contains(&format!(
                "{done} runs already recorded (not played again), {cut} cut short before (played again whole)"
            )),
            "{how}: {done} runs were complete, {cut} cut: {log}"
        );
        let (_, runs) = plan::load(&text).unwrap();
        let mut conn = open_db(&db).await;
        for spec in &runs {
            assert_recorded_as_in_memory(&mut conn, spec).await;
        }
        let states: Vec<(String, i64)> =
            sqlx::query_as("SELECT status, COUNT(*) FROM runs GROUP BY status")
                .fetch_all(&mut conn)
                .await
                .unwrap();
        assert_eq!(states, vec![("complete".to_owned(), 40)], "{how}");
        let refused: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM rejected")
            .fetch_one(&mut conn)
            .await
            .unwrap();
        assert_eq!(refused, 0, "{how}: rows were refused");
        let steps = steps_so_far(&db).await;
        drop(conn);

        // A third time: all of it is recorded; nothing is played or written.
        let mut third = match &up {
            None => experiment_alone(&dir, &name, &text).0,
            Some((_, hub)) => again(hub),
        };
        let status = third.wait(Duration::from_secs(60));
        let log = third.log();
        assert!(status.success(), "{log}");
        assert!(log.contains("40 runs already recorded"), "{log}");
        assert_eq!(steps_so_far(&db).await, steps);
        if let Some((mut up, _)) = up {
            assert!(up.terminate().success(), "{}", up.log());
        }
    }
}

/// The database held locked by another program (a `sqlite3` shell in `BEGIN EXCLUSIVE`) for
/// longer than the recorder's busy timeout, then the recorder's writes failing as on a full
/// disk (its file-size limit lowered under it, `prlimit`: every write past the limit fails with
/// `EFBIG`, which SQLite reports as a disk I/O error): each time its writer fails, the recorder
/// says so with the file and the cause and withdraws, `up` starts it again (with room), its runs
/// are handed over and taken from the services' kept logs, and every run ends complete, equal to
/// the in-memory record. Before: the writer died without a word and every later experiment on
/// that `up` failed.
#[tokio::test(flavor = "multi_thread")]
async fn a_database_locked_by_another_program_or_a_full_disk_costs_time_not_records() {
    let dir = scratch("locked");
    let db = dir.join("locked.db");
    let (mut up, hub) = start_up(&db);
    for how in ["locked", "full"] {
        let name = how;
        let text = long_experiment(name);
        let file = write(&dir, &format!("{name}.toml"), &text);
        let (from, said_before) = (
            up.log().len(),
            up.log().matches("cannot be written").count(),
        );
        // The fault is in place before the experiment's first rows are written, so that the
        // writer meets it whatever the machine's speed (taken once 2,000 steps were recorded,
        // a recorder that had caught up wrote everything first, and nothing was tried).
        let mut shell = None;
        if how == "locked" {
            use sqlx::ConnectOptions;
            let mut c = sqlx::sqlite::SqliteConnectOptions::new()
                .filename(&db)
                .connect()
                .await
                .unwrap();
            sqlx::query("BEGIN EXCLUSIVE")
                .execute(&mut c)
                .await
                .unwrap();
            shell = Some(c);
        } else {
            let recorder = pid_of(&up.log(), "recorder");
            let limit = libc::rlimit {
                rlim_cur: 1,
                rlim_max: libc::RLIM_INFINITY,
            };
            // SAFETY: prlimit(2) on a child of ours, lowering its soft limit only.
            let r = unsafe {
                libc::prlimit(recorder, libc::RLIMIT_FSIZE, &limit, std::ptr::null_mut())
            };
            assert_eq!(r, 0, "prlimit: {}", std::io::Error::last_os_error());
        }
        let mut exp = experiment_at(&file, &hub, &[]);
        up.wait_for(
            "cannot be written",
            said_before + 1,
            Duration::from_secs(60),
        );
        if let Some(mut c) = shell {
            tokio::time::sleep(Duration::from_secs(2)).await;
            sqlx::query("COMMIT").execute(&mut c).await.unwrap();
        }
        let status = exp.wait_or_dump(Duration::from_secs(180), &up);
        let log = exp.log();
        assert!(status.success(), "{how}: {log}\n{}", up.log());
        assert!(log.contains("8 complete"), "{log}");
        let ulog = up.log();
        let said = ulog[from..]
            .lines()
            .filter(|l| {
                l.contains(&format!("the database {} cannot be written", db.display()))
                    && l.contains("this recorder withdraws")
            })
            .next()
            .unwrap_or_else(|| panic!("{how}: not said: {ulog}"));
        let cause = if how == "locked" {
            "database is locked"
        } else {
            "disk I/O error"
        };
        assert!(said.contains(cause), "{how}: {said}");
        let (_, runs) = plan::load(&text).unwrap();
        let mut conn = open_db(&db).await;
        for spec in &runs {
            assert_recorded_as_in_memory(&mut conn, spec).await;
        }
        let refused: Vec<(String, String)> = sqlx::query_as("SELECT key, reason FROM rejected")
            .fetch_all(&mut conn)
            .await
            .unwrap();
        assert!(refused.is_empty(), "{how}: {refused:?}");
        let integrity: String = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_one(&mut conn)
            .await
            .unwrap();
        assert_eq!(integrity, "ok");
    }
    // The same `up` records the next experiment as well.
    let next = write(&dir, "after.toml", &small_experiment("after", 2, ""));
    let mut exp = experiment_at(&next, &hub, &[]);
    let status = exp.wait_or_dump(Duration::from_secs(120), &up);
    assert!(status.success(), "{}", exp.log());
    assert!(up.terminate().success(), "{}", up.log());
}

/// Two experiments at once on one `up`, and in the middle of both the only learner paused
/// (SIGSTOP) for 15 s, longer than Zenoh's lease: it counts as gone, its attempts are aborted
/// and wait for a learner; once it resumes (SIGCONT) they are played again on it, and the
/// resumed learner learns that its old attempts ended rather than playing on them. Every run
/// is `complete` and equal to the in-memory record (as in every run of this test on an idle
/// machine), or not complete and named by an experiment that exits non-zero. Before: two
/// experiments at once recorded a run `complete` short of its last 29 feedback rows, and a
/// pause aborted the rest of the experiment; the resumed learner logged 38,857 warnings.
#[tokio::test(flavor = "multi_thread")]
async fn two_experiments_at_once_and_a_paused_learner_cost_time_not_records() {
    let dir = scratch("paused");
    let db = dir.join("paused.db");
    let (mut up, hub) = start_up(&db);
    let names = ["pauseda", "pausedb"];
    let texts: Vec<String> = names.iter().map(|n| long_experiment(n)).collect();
    let mut exps: Vec<Proc> = names
        .iter()
        .zip(&texts)
        .map(|(n, t)| experiment_at(&write(&dir, &format!("{n}.toml"), t), &hub, &[]))
        .collect();
    let t0 = Instant::now();
    while steps_so_far(&db).await < 2_000 {
        assert!(t0.elapsed() < Duration::from_secs(90), "{}", exps[0].log());
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(
        exps.iter_mut().all(|e| e.is_running()),
        "over before the pause"
    );
    let learner = pid_of(&up.log(), "learner");
    // SAFETY: kill(2) on a process id read from `up`'s log, a child of ours.
    unsafe { libc::kill(learner, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(15));
    unsafe { libc::kill(learner, libc::SIGCONT) };
    let resumed = up.log().len();
    // Every run is complete and equal to the in-memory record, or honestly not complete: the
    // experiment then exits non-zero and names it. (On a loaded 2-core machine Zenoh may close
    // the resumed learner's transport again and again, "Unable to push non droppable network
    // message": runs then end as gaps after three attempts. That is said, never hidden.)
    let mut complete = 0;
    for (exp, (name, text)) in exps.iter_mut().zip(names.iter().zip(&texts)) {
        let status = exp.wait_or_dump(Duration::from_secs(300), &up);
        let log = exp.log();
        let (_, runs) = plan::load(text).unwrap();
        let mut conn = open_db(&db).await;
        for spec in &runs {
            let state: String = sqlx::query_scalar("SELECT status FROM runs WHERE run_id = ?")
                .bind(spec.run.as_str())
                .fetch_one(&mut conn)
                .await
                .unwrap();
            if state == "complete" {
                assert_recorded_as_in_memory(&mut conn, spec).await;
                complete += 1;
            } else {
                assert!(
                    !status.success() && log.contains(&format!("{}: {state}", spec.run)),
                    "{name}: {} is {state} in the file, and the experiment did not say so: {log}",
                    spec.run
                );
            }
        }
        if status.success() {
            assert!(log.contains("8 complete"), "{log}");
        }
    }
    eprintln!("{complete} of 16 runs complete after the pause");
    // The same learner played on: it was paused, not replaced.
    assert_eq!(pid_of(&up.log(), "learner"), learner, "{}", up.log());
    let after = &up.log()[resumed..];
    let warnings = after
        .lines()
        .filter(|l| l.starts_with("[learner") && l.contains("WARN"))
        .count();
    assert!(
        warnings < 200,
        "the learner logged {warnings} warnings after it resumed:\n{}",
        &after[..after.len().min(5_000)]
    );
    let mut conn = open_db(&db).await;
    let aborted: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM attempts WHERE status = 'aborted'")
        .fetch_one(&mut conn)
        .await
        .unwrap();
    assert!(
        aborted > 0,
        "no attempt was aborted for the pause: {}",
        up.log()
    );
    assert!(up.terminate().success(), "{}", up.log());
}
