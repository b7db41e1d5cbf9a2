//! Through a real router started from the deployment's own configuration
//! (`deploy/zenoh/router.json5`, user/password authentication, access control with default
//! deny): an authorized teacher's feedback is recorded; a client without credentials, and a
//! teacher publishing control messages or another run's key, are refused and nothing of theirs
//! is recorded; the teaching page in a browser and the Python teacher, each with its own user,
//! reach their own runs through it.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::{codec, Control, ControlMsg, PluginSpec, RunId};
use zenoh::Wait;

const RUN: &str = "acl.undo.t000.r0";
const OTHER: &str = "acl.undo.t001.r0";

fn deploy(name: &str) -> String {
    std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../deploy/zenoh")
            .join(name),
    )
    .unwrap()
}

async fn client(
    dir: &Path,
    config: Option<&str>,
    router: &str,
) -> Result<zenoh::Session, tutelage_bus::BusError> {
    tutelage_bus::open_session(&tutelage_bus::BusConfig {
        connect: vec![router.to_owned()],
        client: true,
        zenoh_config: config.map(|f| dir.join(f)),
        ..Default::default()
    })
    .await
}

/// `acl.toml` submitted through the router as the lab (with `extra` arguments).
fn lab_experiment(dir: &Path, router: &str, extra: &[&str]) -> Proc {
    let mut args = vec![
        "experiment",
        "acl.toml",
        "--client",
        "--zenoh-config",
        "roles/lab.json5",
        "--connect",
        router,
    ];
    args.extend(extra);
    Proc::start_in(dir, &args)
}

/// Waits for an experiment; asserts that it succeeded with all `n` runs complete; the services'
/// logs.
fn all_complete(exp: &mut Proc, procs: &[Proc], n: usize) -> Vec<String> {
    let ok = exp.wait(Duration::from_secs(180)).success();
    let logs: Vec<String> = procs.iter().map(|p| p.log()).collect();
    assert!(ok, "{}\n{}", exp.log(), logs.join("\n"));
    assert!(
        exp.log().contains(&format!("{n} complete")),
        "{}",
        exp.log()
    );
    logs
}

/// Stops the services and the router; asserts that every run of `runs` is recorded in `acl.db`
/// as the in-memory runner plays it; the database.
async fn stop_and_check(
    procs: Vec<Proc>,
    router: Proc,
    dir: &Path,
    runs: &[tutelage_schemas::RunSpec],
) -> sqlx::SqliteConnection {
    for mut p in procs {
        p.terminate();
    }
    drop(router);
    let mut conn = open_db(&dir.join("acl.db")).await;
    for spec in runs {
        assert_recorded_as_in_memory(&mut conn, spec).await;
    }
    conn
}

/// What the shipped files hold in place of passwords, replaced as a lab must (the router
/// refuses the placeholders).
fn own(text: String) -> String {
    text.replace("change-me", "t3st-secret")
}

/// The service roles, each with its client configuration in `deploy/zenoh/roles/`.
const ROLES: [&str; 6] = [
    "environment",
    "learner",
    "teacher",
    "worker",
    "recorder",
    "lab",
];

/// The deployment's files in `dir`: the router's configuration (with this test's run in place
/// of the example participant's, then `edit`), the credentials with `more` lines (mode 600),
/// each role's client configuration and the remote teacher's, all with passwords of their own.
fn deployment(dir: &Path, edit: impl Fn(String) -> String, more: &str) {
    let conf = own(deploy("router.json5"))
        .replace("deploy/zenoh/credentials.txt", "credentials.txt")
        .replace("study.undo.p000.r0", RUN);
    write(dir, "router.json5", &edit(conf));
    let credentials = write(
        dir,
        "credentials.txt",
        &format!("{}{more}", own(deploy("credentials.txt"))),
    );
    private(&credentials);
    private(&dir.join("router.json5"));
    std::fs::create_dir_all(dir.join("roles")).unwrap();
    for role in ROLES {
        let name = format!("roles/{role}.json5");
        private(&write(dir, &name, &own(deploy(&name))));
    }
    private(&write(dir, "teacher.json5", &own(deploy("teacher.json5"))));
}

/// A file that holds a password, as a lab must keep it (mode 600: the router and the services
/// refuse one that others can read).
fn private(file: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(file, std::fs::Permissions::from_mode(0o600)).unwrap();
    file.to_owned()
}

/// Two runs a person teaches in real time (`wait_ms`, `max_training_actions` each).
fn acl_experiment(wait_ms: u32, actions: u32) -> String {
    format!(
        "name = \"acl\"\nseed = 2\nteachers = 2\n[environment]\nname = \"kitchen\"\n[teacher]\nmodel = \"human\"\n\
         [session]\nwait_ms = {wait_ms}\nmax_training_actions = {actions}\nmax_test_actions = 3\n\
         [[condition]]\nname = \"undo\"\nstrategy = \"undo\"\n"
    )
}

/// The router of `dir`'s `router.json5` on a free endpoint, and the four services joined
/// through it, each with its role's user (the recorder writing `acl.db`).
fn router_and_services(dir: &Path) -> (Proc, String, Vec<Proc>) {
    let router = free_endpoint();
    let r = Proc::start_in(
        dir,
        &["router", "--config", "router.json5", "--listen", &router],
    );
    r.wait_for("zenoh router", 1, Duration::from_secs(30));
    let mut procs = Vec::new();
    for s in ["recorder", "environment", "learner", "teacher"] {
        let config = format!("roles/{s}.json5");
        let mut args = vec![
            s,
            "--client",
            "--connect",
            &router,
            "--zenoh-config",
            &config,
        ];
        if s == "recorder" {
            args.extend(["--db", "acl.db"]);
        }
        let p = Proc::start_in(dir, &args);
        p.wait_for("ready", 1, Duration::from_secs(30));
        procs.push(p);
    }
    (r, router, procs)
}

#[tokio::test(flavor = "multi_thread")]
async fn the_router_lets_a_teacher_publish_its_own_feedback_and_nothing_else() {
    let dir = scratch("router");
    deployment(&dir, |conf| conf, "");
    let credentials = dir.join("credentials.txt");
    // The shipped placeholders, and a credentials file others can read, are refused at start.
    write(&dir, "placeholder.json5", &deploy("router.json5"));
    let (code, _, err) = tutelage_in(Some(&dir), &["router", "--config", "placeholder.json5"]);
    assert!(
        code != Some(0) && err.contains("placeholder password"),
        "{err}"
    );
    // Every file that holds a password, refused while others can read it: the credentials,
    // the router's own configuration, a service's client configuration.
    use std::os::unix::fs::PermissionsExt;
    let readable = |f: &Path| {
        std::fs::set_permissions(f, std::fs::Permissions::from_mode(0o644)).unwrap();
    };
    for file in ["credentials.txt", "router.json5"] {
        readable(&dir.join(file));
        let (code, _, err) = tutelage_in(Some(&dir), &["router", "--config", "router.json5"]);
        assert!(
            code != Some(0)
                && err.contains(&format!("{file} holds a password"))
                && err.contains("chmod 600"),
            "{file}: {err}"
        );
        private(&dir.join(file));
    }
    let _ = credentials;
    readable(&dir.join("roles/learner.json5"));
    let (code, _, err) = tutelage_in(
        Some(&dir),
        &[
            "learner",
            "--client",
            "--connect",
            &free_endpoint(),
            "--zenoh-config",
            "roles/learner.json5",
        ],
    );
    assert!(
        code != Some(0) && err.contains("learner.json5 holds a password"),
        "{err}"
    );
    private(&dir.join("roles/learner.json5"));
    write(&dir, "acl.toml", &acl_experiment(200, 30));
    let (r, router, procs) = router_and_services(&dir);
    let mut exp = lab_experiment(&dir, &router, &[]);

    // A client without credentials is turned away.
    let intruder = client(&dir, None, &router).await;
    if let Ok(s) = &intruder {
        let _ = s
            .put(
                keys::run(&RunId::new(RUN).unwrap(), Topic::Person),
                r#"{"run":"acl.undo.t000.r0","seq":77,"reward":-0.77}"#,
            )
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .await;
    }

    // The simulated teacher service's user, leaked, tries to take the person's session over:
    // three hundred rewards of -1 in the person's numbering, on the person's key (the router
    // refuses it) and on its own teacher keys (the learner refuses a person's message there).
    let service_teacher = client(&dir, Some("roles/teacher.json5"), &router)
        .await
        .expect("the teacher service's user is let in");
    let takeover = |seq: u64| format!(r#"{{"run":"{RUN}","seq":{seq},"reward":-1.0}}"#);
    let run_id = RunId::new(RUN).unwrap();
    for seq in 1..=300 {
        for key in [
            keys::run(&run_id, Topic::Person),
            keys::run_by(&run_id, Topic::Feedback, "teacher.takeover"),
        ] {
            let _ = service_teacher
                .put(key, takeover(seq))
                .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                .await;
        }
    }

    // The teacher reads its run's observations…
    let teacher = client(&dir, Some("teacher.json5"), &router)
        .await
        .expect("the teacher's credentials are accepted");
    let obs = teacher
        .declare_subscriber(keys::run(&RunId::new(RUN).unwrap(), Topic::Obs))
        .await
        .unwrap();
    let first = tokio::time::timeout(Duration::from_secs(30), obs.recv_async())
        .await
        .unwrap_or_else(|_| {
            let logs: Vec<String> = procs.iter().map(|p| p.log()).collect();
            panic!(
                "the teacher sees no observation of its run\n{}\n{}",
                exp.log(),
                logs.join("\n")
            )
        })
        .unwrap();
    // …but may not publish one: a forged "the session is over" must not reach the services.
    let mut forged: tutelage_schemas::Observation =
        codec::decode(&first.payload().to_bytes()).unwrap();
    forged.seq += 1000;
    forged.step += 1;
    forged.status = tutelage_schemas::SessionStatus::Finished {
        test_success: true,
        test_actions: 1,
    };
    let _ = teacher
        .put(
            keys::run_by(&RunId::new(RUN).unwrap(), Topic::Obs, "teacher-p000.x"),
            codec::encode(&forged),
        )
        .await;
    // …publishes feedback for it…
    let run = RunId::new(RUN).unwrap();
    for seq in 1..=3 {
        teacher
            .put(
                keys::run(&run, Topic::Person),
                format!(r#"{{"run":"{RUN}","seq":{seq},"reward":0.9}}"#),
            )
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    // …and through a declared publisher, as the teaching page and the Python teacher do (the
    // router must tell it that the run's feedback has subscribers, or it drops what it sends).
    let publisher = teacher
        .declare_publisher(keys::run(&run, Topic::Person))
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    for seq in 4..=8 {
        publisher
            .put(format!(r#"{{"run":"{RUN}","seq":{seq},"reward":0.9}}"#))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(150)).await;
    }
    // …and tries what it may not: control of its run, feedback for another run.
    let swap = ControlMsg {
        run: run.clone(),
        seq: 1,
        control: Control::SetStrategy {
            strategy: PluginSpec::named("symmetric"),
        },
    };
    let _ = teacher
        .put(keys::run(&run, Topic::Control), codec::encode(&swap))
        .await;
    let _ = teacher
        .put(
            keys::run(&RunId::new(OTHER).unwrap(), Topic::Person),
            format!(r#"{{"run":"{OTHER}","seq":101,"reward":-0.9}}"#),
        )
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        .await;

    let ok = exp.wait(Duration::from_secs(120)).success();
    let logs: String = procs.iter().map(|p| p.log()).collect::<Vec<_>>().join("\n");
    assert!(ok, "{}\n{logs}", exp.log());
    for mut p in procs {
        p.terminate();
    }
    drop(r);

    let mut conn = open_db(&dir.join("acl.db")).await;
    let mine: Vec<(i64, f64)> = sqlx::query_as(
        "SELECT seq, reward FROM feedback WHERE run_id = ? AND source = 'human' ORDER BY seq",
    )
    .bind(RUN)
    .fetch_all(&mut conn)
    .await
    .unwrap();
    assert_eq!(
        mine,
        (1..=8).map(|seq| (seq, 0.9)).collect::<Vec<_>>(),
        "the authorized teacher's feedback, all of it, and only it"
    );
    let (status, steps): (String, i64) = sqlx::query_as(
        "SELECT status, (SELECT COUNT(*) FROM steps s WHERE s.run_id = r.run_id) FROM runs r WHERE run_id = ?",
    )
    .bind(RUN)
    .fetch_one(&mut conn)
    .await
    .unwrap();
    assert_eq!(status, "complete", "the forged observation ended the run");
    assert!(steps > 30, "the run played {steps} steps");
    let other: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM feedback WHERE run_id = ? AND source = 'human'")
            .bind(OTHER)
            .fetch_one(&mut conn)
            .await
            .unwrap();
    assert_eq!(other, 0, "feedback for another run got through");
    let changes: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM strategy_changes")
        .fetch_one(&mut conn)
        .await
        .unwrap();
    assert_eq!(changes, 0, "a teacher's control message got through");
    assert!(
        intruder.is_err() || mine.iter().all(|(s, _)| *s != 77),
        "a client without credentials was heard"
    );
}

/// The remote path end to end, from the deployment's own files: two runs a person teaches
/// through the router, one from the teaching page in a real browser (`tutelage teach` with the
/// teacher's credentials), one from the Python teacher with a second teacher's user. Every
/// reward of each is recorded in its own run; the second teacher, pointed at the first's run,
/// is shown none of its observations and gets nothing into it (a forged put on another run's key
/// is the test above).
#[tokio::test(flavor = "multi_thread")]
async fn the_page_and_the_python_teacher_through_the_router_reach_their_own_runs_only() {
    browser_dir();
    let dir = scratch("router-remote");
    deployment(&dir, |conf| conf, "");
    // The second teacher is let in as deploy/README.md tells a lab to: `tutelage grant` writes
    // its rules, its password and its client configuration.
    let grant = |out: &str| {
        tutelage_in(
            Some(&dir),
            &[
                "grant",
                "--config",
                "router.json5",
                "--run",
                OTHER,
                "--user",
                "teacher-p001",
                "--out",
                out,
            ],
        )
    };
    let (code, _, err) = grant("teacher-p001.json5");
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("restart the router"), "{err}");
    // Asked again, it refuses and changes nothing.
    let before = std::fs::read_to_string(dir.join("router.json5")).unwrap();
    let (code, _, err) = grant("again.json5");
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("already has a user `teacher-p001`"), "{err}");
    let after = std::fs::read_to_string(dir.join("router.json5")).unwrap();
    assert_eq!(after, before);
    assert!(!dir.join("again.json5").exists());
    write(&dir, "acl.toml", &acl_experiment(500, 40));
    let (r, router, procs) = router_and_services(&dir);
    // The teacher's page, joined through the router with the teacher's own user.
    let page_port = free_port();
    let listen = format!("127.0.0.1:{page_port}");
    let page = Proc::start_in(
        &dir,
        &[
            "teach",
            "--run",
            RUN,
            "--wait-ms",
            "500",
            "--client",
            "--connect",
            &router,
            "--zenoh-config",
            "teacher.json5",
            "--listen",
            &listen,
        ],
    );
    page.wait_for("teaching page for", 1, Duration::from_secs(30));
    let url = page
        .log()
        .split_whitespace()
        .find(|w| w.starts_with("http://") && w.contains("token="))
        .unwrap()
        .to_owned();
    let mut exp = lab_experiment(&dir, &router, &[]);
    let python = |run: &str, config: &str| {
        Command::new(python())
            .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/python/teacher.py"))
            .args([
                "--client",
                "--config",
                config,
                "--connect",
                &router,
                "--run",
                run,
            ])
            .args(["--reward", "0.9", "--count", "4", "--delay", "0.1"])
            .current_dir(&dir)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap()
    };
    let mut own_run = python(OTHER, "teacher-p001.json5");
    let mut wrong_run = python(RUN, "teacher-p001.json5");
    let seen = browse("remote.mjs", &[&url], &page.log());
    assert_eq!(seen["sent"], 3, "{seen}");
    assert_eq!(
        seen["end_dead"],
        serde_json::json!([]),
        "the remote teacher's end screen shows controls that do nothing: {seen}"
    );
    let ok = exp.wait(Duration::from_secs(120)).success();
    let logs: String = procs.iter().map(|p| p.log()).collect::<Vec<_>>().join("\n");
    assert!(ok, "{}\n{logs}", exp.log());
    let _ = own_run.wait();
    let _ = wrong_run.kill();
    let _ = wrong_run.wait();
    drop(page);
    for mut p in procs {
        p.terminate();
    }
    drop(r);
    let mut conn = open_db(&dir.join("acl.db")).await;
    let rewards = |run: &'static str| {
        sqlx::query_as::<_, (i64, f64)>(
            "SELECT seq, reward FROM feedback WHERE run_id = ? AND source = 'human' AND reward IS NOT NULL ORDER BY seq",
        )
        .bind(run)
    };
    let a = rewards(RUN).fetch_all(&mut conn).await.unwrap();
    assert_eq!(
        a,
        [(1, 0.4), (2, -0.3), (3, 0.2)],
        "the page's rewards, all of them, and nothing from the other teacher"
    );
    let b = rewards(OTHER).fetch_all(&mut conn).await.unwrap();
    assert_eq!(
        b,
        (1..=4).map(|s| (s, 0.9)).collect::<Vec<_>>(),
        "the Python teacher's rewards"
    );
}

/// Who may say what, through the router from the deployment's own files: while an experiment
/// plays, a client with the simulated teacher service's user (a teacher written elsewhere, or
/// its password leaked) sends everything that is not a teacher's to say, and speaks as a teacher
/// instance of its own, `teacher.forged`, that no run's assignment names: forged feedback, a
/// forged `Ready`, forged log batches pushed at every run and given as answers to the recorder's
/// queries of the kept logs. The router keeps every message on another service's or another
/// user's key from everyone (a lab client hearing every run's keys gets none of them); what
/// it may put on its own keys is refused by the service that receives it, written in `rejected`,
/// and the record equals a clean run's.
#[tokio::test(flavor = "multi_thread")]
async fn through_the_router_each_service_says_only_what_is_its_own() {
    use tutelage_schemas::{
        Decision, Feedback, FeedbackSource, LogBatch, Logged, Observation, Ready, RunState,
        RunStatus, Service, SessionStatus,
    };
    let dir = scratch("router-roles");
    deployment(&dir, |conf| conf, "");
    let text = small_experiment("roles", 4, "")
        .replace("max_training_actions = 400", "max_training_actions = 3000");
    write(&dir, "acl.toml", &text);
    let (_, runs) = tutelage_sim::plan::load(&text).unwrap();
    let (r, router, procs) = router_and_services(&dir);
    let witness = client(&dir, Some("roles/lab.json5"), &router)
        .await
        .unwrap();
    // It hears every run's keys and the conditions' control (the lab may hear no more).
    let heard = witness
        .declare_subscriber(format!("{}/run/**", keys::ROOT))
        .await
        .unwrap();
    let heard_conditions = witness
        .declare_subscriber(keys::all_condition_control())
        .await
        .unwrap();
    let forger = client(&dir, Some("roles/teacher.json5"), &router)
        .await
        .expect("the teacher's user is let in");
    let fake = forger
        .liveliness()
        .declare_token(keys::alive(Service::Environment, "environment.forged"))
        .await;
    const ME: &str = "teacher.forged";

    // What the router must keep from everyone, and what it lets through to be refused.
    let mut denied: Vec<(String, Vec<u8>)> = Vec::new();
    let mut passed: Vec<(String, Vec<u8>, zenoh::bytes::Encoding)> = Vec::new();
    let mut answers: Vec<(String, Vec<u8>)> = Vec::new();
    let octets = zenoh::bytes::Encoding::APPLICATION_OCTET_STREAM;
    let json = zenoh::bytes::Encoding::APPLICATION_JSON;
    for spec in &runs {
        let run = &spec.run;
        let obs = Observation {
            run: run.clone(),
            seq: 2,
            step: 1,
            phase: tutelage_schemas::Phase::Test,
            episode: 0,
            state: tutelage_schemas::StateIndex(0),
            actions: vec![],
            undo: None,
            transition: None,
            status: SessionStatus::Finished {
                test_success: true,
                test_actions: 1,
            },
            asking: false,
        };
        let decision = Decision {
            run: run.clone(),
            seq: 1,
            step: 0,
            command: tutelage_schemas::Command::EndTraining,
            strategy: "symmetric".into(),
            credited: None,
            credits: vec![],
            decided_us: 0,
            belief: None,
            took: vec![],
        };
        let feedback = Feedback {
            run: run.clone(),
            seq: 1,
            step: 1,
            reward: Some(-1.0),
            guidance: None,
            end_training: false,
            source: FeedbackSource::Simulated,
            sent_at_us: 0,
            delay_us: None,
        };
        let mut other = spec.clone();
        other.seed ^= 1;
        other.strategy = PluginSpec::named("symmetric");
        let start = tutelage_orchestrate::start(&other, 1, 1, |_| ME.to_owned());
        let status = RunStatus {
            run: run.clone(),
            attempt: 1,
            state: RunState::Aborted {
                reason: "forged".into(),
            },
            steps: 0,
        };
        let ready = |service, instance: &str| Ready {
            run: run.clone(),
            attempt: 1,
            service,
            instance: instance.into(),
        };
        let log = |service, instance: &str, entries: Vec<(u64, Logged)>| LogBatch {
            run: run.clone(),
            attempt: 1,
            service,
            instance: instance.into(),
            last: Some(entries.len() as u64),
            entries,
        };
        // Six hundred forged feedback messages, as the teacher's log of the run.
        let forged_log = log(
            Service::Teacher,
            ME,
            (1..=600)
                .map(|seq| {
                    (
                        0,
                        Logged::Feedback(Feedback {
                            seq,
                            ..feedback.clone()
                        }),
                    )
                })
                .collect(),
        );
        let person = format!(r#"{{"run":"{run}","seq":1,"reward":-1.0}}"#).into_bytes();
        denied.extend([
            // Other services' keys, and other users' names on its own service's keys.
            (
                keys::run_by(run, Topic::Obs, "environment.forged"),
                codec::encode(&obs),
            ),
            (keys::run_by(run, Topic::Obs, ME), codec::encode(&obs)),
            (
                keys::run_by(run, Topic::Decision, "learner.forged"),
                codec::encode(&decision),
            ),
            (keys::run(run, Topic::Control), codec::encode(&start)),
            (
                keys::run_by(run, Topic::Status, "recorder.forged"),
                codec::encode(&status),
            ),
            (
                keys::run_from(run, Topic::Ready, Service::Recorder, "recorder.forged"),
                codec::encode(&ready(Service::Recorder, "recorder.forged")),
            ),
            (
                keys::run_from(run, Topic::Log, Service::Learner, "learner.forged"),
                codec::encode(&log(
                    Service::Learner,
                    "learner.forged",
                    vec![(0, Logged::Decision(decision.clone()))],
                )),
            ),
            (
                keys::run_from(run, Topic::Log, Service::Teacher, "worker.forged"),
                codec::encode(&log(
                    Service::Teacher,
                    "worker.forged",
                    forged_log.entries.clone(),
                )),
            ),
            // A person's feedback: only the lab's gateway and a run's remote teacher.
            (keys::run(run, Topic::Person), person.clone()),
        ]);
        passed.extend([
            // The teacher's log, from a teacher instance the run's assignment does not name:
            // the recorder refuses it.
            (
                keys::run_from(run, Topic::Log, Service::Teacher, ME),
                codec::encode(&forged_log),
                octets.clone(),
            ),
            // A learner's log on the teacher's key: refused.
            (
                keys::run_from(run, Topic::Log, Service::Teacher, ME),
                codec::encode(&log(
                    Service::Learner,
                    ME,
                    vec![(0, Logged::Decision(decision.clone()))],
                )),
                octets.clone(),
            ),
            // Feedback and a `Ready` from the unassigned teacher: the learner and the
            // environment refuse them.
            (
                keys::run_by(run, Topic::Feedback, ME),
                codec::encode(&feedback),
                octets.clone(),
            ),
            (
                keys::run_from(run, Topic::Ready, Service::Teacher, ME),
                codec::encode(&ready(Service::Teacher, ME)),
                octets.clone(),
            ),
            // A person's reward on a teacher's key: refused.
            (keys::run_by(run, Topic::Feedback, ME), person, json.clone()),
        ]);
        answers.push((
            keys::run_from(run, Topic::Log, Service::Teacher, ME),
            codec::encode(&forged_log),
        ));
    }
    // It answers the recorder's queries of the runs' kept logs with its forgeries.
    let answers = std::sync::Arc::new(answers);
    let given = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let (a, g) = (answers.clone(), given.clone());
    let _answering = forger
        .declare_queryable(keys::all_runs(Topic::Log))
        .callback(move |q| {
            let run = keys::parse_log_query(q.key_expr().as_str())
                .unwrap_or_default()
                .to_owned();
            for (key, bytes) in a.iter().filter(|(k, _)| k.contains(&format!("/{run}/"))) {
                if q.reply(key, bytes.clone()).wait().is_ok() {
                    g.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
            }
        })
        .await
        .unwrap();
    let swap = ControlMsg {
        run: runs[0].run.clone(),
        seq: 1,
        control: Control::SetStrategy {
            strategy: PluginSpec::named("symmetric"),
        },
    };
    denied.push((
        keys::condition_control("roles", "undo"),
        codec::encode(&swap),
    ));

    let mut exp = lab_experiment(&dir, &router, &[]);
    let mut rounds = 0;
    while exp.is_running() && rounds < 3000 {
        for (key, bytes) in &denied {
            let _ = forger
                .put(key, bytes.clone())
                .encoding(octets.clone())
                .await;
        }
        for (key, bytes, encoding) in &passed {
            let _ = forger
                .put(key, bytes.clone())
                .encoding(encoding.clone())
                .await;
        }
        // A participant's record, asked of every recorder.
        let _ = forger
            .get(keys::participant_query("*", &runs[0].run))
            .payload(b"forged".to_vec())
            .timeout(Duration::from_millis(50))
            .await;
        rounds += 1;
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let logs = all_complete(&mut exp, &procs, runs.len());
    drop(fake);

    // Nothing on another service's or user's key reached anyone; what it may put did.
    let (mut got_denied, mut got_passed) = (0, 0);
    let mut samples = Vec::new();
    while let Ok(Some(s)) = heard.try_recv() {
        samples.push(s);
    }
    while let Ok(Some(s)) = heard_conditions.try_recv() {
        samples.push(s);
    }
    for s in samples {
        let (key, bytes) = (s.key_expr().as_str(), s.payload().to_bytes());
        if denied.iter().any(|(k, b)| k == key && b[..] == bytes[..]) {
            got_denied += 1;
        }
        if passed
            .iter()
            .any(|(k, b, _)| k == key && b[..] == bytes[..])
        {
            got_passed += 1;
        }
    }
    assert_eq!(
        got_denied, 0,
        "the router let another service's or user's message through"
    );
    assert!(
        got_passed > 0,
        "the forger was never heard: the test tried nothing"
    );
    let [recorder, environment, learner, _] = &logs[..] else {
        unreachable!()
    };
    for (who, log) in [("environment", environment), ("learner", learner)] {
        assert!(
            log.contains("is not the instance this run's assignment names"),
            "the {who} took the unassigned teacher's messages\n{log}"
        );
    }
    assert!(
        learner.contains("says it is the person's on the teacher's key"),
        "{learner}"
    );
    assert!(
        recorder.contains("teacher.forged is not the instance this run's assignment names"),
        "the recorder took the unassigned teacher's log\n{recorder}"
    );
    let mut conn = stop_and_check(procs, r, &dir, &runs).await;
    let count = |pattern: &'static str| {
        sqlx::query_scalar::<_, i64>("SELECT COUNT(*) FROM rejected WHERE reason LIKE ?")
            .bind(pattern)
    };
    let unassigned = count("%teacher.forged is not the instance this run's assignment names%")
        .fetch_one(&mut conn)
        .await
        .unwrap();
    assert!(
        unassigned > 0,
        "the recorder did not record refusing the forged logs"
    );
    let (forged_players, changes, people): (i64, i64, i64) = sqlx::query_as(
        "SELECT (SELECT COUNT(*) FROM attempts WHERE environment_instance LIKE '%forged' \
         OR learner_instance LIKE '%forged' OR teacher_instance LIKE '%forged' OR recorder_instance LIKE '%forged'), \
         (SELECT COUNT(*) FROM strategy_changes), (SELECT COUNT(*) FROM participants)",
    )
    .fetch_one(&mut conn)
    .await
    .unwrap();
    assert_eq!(
        (forged_players, changes, people),
        (0, 0, 0),
        "a forged instance, strategy change or participant record got in"
    );
}

/// A helper's user added as `deploy/README.md` says ("One user per instance"): a line in the
/// credentials, a copy of its role's `say-…` rule with the user's name, a subject and a policy.
fn with_helper(conf: &str, role: &str, user: &str) -> String {
    let rule_at = conf.find(&format!("id: \"say-{role}\"")).unwrap();
    let start = conf[..rule_at].rfind("      {").unwrap();
    let end = rule_at + conf[rule_at..].find("      },\n").unwrap() + "      },\n".len();
    let rule = conf[start..end]
        .replace(&format!("say-{role}"), &format!("say-{user}"))
        .replace(&format!("{role}.$*"), &format!("{user}.$*"));
    let subjects = "    subjects: [\n";
    let policies = "    policies: [\n";
    let rules_end = conf.find("    ],\n    subjects: [").unwrap();
    let mut out = String::new();
    out.push_str(&conf[..rules_end]);
    out.push_str(&rule);
    out.push_str(&conf[rules_end..]);
    out.replacen(
        subjects,
        &format!("{subjects}      {{ id: \"{user}\", usernames: [\"{user}\"] }},\n"),
        1,
    )
    .replacen(
        policies,
        &format!(
            "{policies}      {{ rules: [\"hear\", \"listen\", \"ask\", \"keep-logs\", \"say-{user}\"], subjects: [\"{user}\"] }},\n"
        ),
        1,
    )
}

/// A fake worker: a helper's `worker-helper` user (added as `deploy/README.md` says) declares a
/// worker's liveliness token and never plays what it is given; and, with the same user, tries a
/// token in the shipped `worker` user's name. The router refuses the second; the first gets its
/// share of the runs, each of which stalls once, then no more; every run is played by the real
/// worker and recorded as in memory, and the submitter's exit status and summary say so.
#[tokio::test(flavor = "multi_thread")]
async fn a_player_that_takes_runs_and_never_plays_them_loses_them_to_one_that_does() {
    use tutelage_schemas::Service;
    let dir = scratch("router-fake-worker");
    deployment(
        &dir,
        |conf| with_helper(&conf, "worker", "worker-helper"),
        "worker-helper:t3st-secret-worker-helper\n",
    );
    private(&write(
        &dir,
        "worker-helper.json5",
        &own(deploy("roles/worker.json5"))
            .replace("\"worker\"", "\"worker-helper\"")
            .replace("t3st-secret-worker", "t3st-secret-worker-helper"),
    ));
    let text = small_experiment("fake", 4, "");
    write(&dir, "acl.toml", &text);
    let (_, runs) = tutelage_sim::plan::load(&text).unwrap();
    let router = free_endpoint();
    let r = Proc::start_in(
        &dir,
        &["router", "--config", "router.json5", "--listen", &router],
    );
    r.wait_for("zenoh router", 1, Duration::from_secs(30));
    let mut procs = Vec::new();
    for (s, config) in [
        ("recorder", "roles/recorder.json5"),
        ("worker", "roles/worker.json5"),
    ] {
        let mut args = vec![
            s,
            "--client",
            "--connect",
            &router,
            "--zenoh-config",
            config,
        ];
        if s == "recorder" {
            args.extend(["--db", "acl.db"]);
        }
        let p = Proc::start_in(&dir, &args);
        p.wait_for("ready", 1, Duration::from_secs(30));
        procs.push(p);
    }
    let helper = client(&dir, Some("worker-helper.json5"), &router)
        .await
        .expect("the helper's user is let in");
    let fake = helper
        .liveliness()
        .declare_token(keys::alive(Service::Worker, "worker-helper.fake"))
        .await
        .unwrap();
    let impostor = helper
        .liveliness()
        .declare_token(keys::alive(Service::Worker, "worker.impostor"))
        .await
        .unwrap();
    let lab = client(&dir, Some("roles/lab.json5"), &router)
        .await
        .unwrap();
    let seen = tutelage_bus::discover(&lab, Duration::from_secs(2))
        .await
        .unwrap();
    let workers = seen.get(&Service::Worker).cloned().unwrap_or_default();
    assert!(
        workers.iter().any(|w| w == "worker-helper.fake"),
        "the helper's own token is heard: {workers:?}"
    );
    assert!(
        !workers.iter().any(|w| w == "worker.impostor"),
        "a token in another user's name got through: {workers:?}"
    );
    let mut exp = lab_experiment(&dir, &router, &["--stall", "5", "--window", "2"]);
    all_complete(&mut exp, &procs, runs.len());
    assert!(
        exp.log().contains("no more runs go to it"),
        "the fake worker was never given a run: the test tried nothing\n{}",
        exp.log()
    );
    drop((fake, impostor));
    stop_and_check(procs, r, &dir, &runs).await;
}

/// A service that cannot join says why in words: a role file whose password the router's
/// credentials do not give that user ("refused to let the user … join", naming the file), and
/// a router address where nothing answers. Before: "Unable to connect to any of [tcp/…]" both
/// times.
#[tokio::test(flavor = "multi_thread")]
async fn a_wrong_password_and_a_missing_router_are_said_in_words() {
    let dir = scratch("router-words");
    deployment(&dir, |c| c, "");
    let wrong = own(deploy("roles/teacher.json5")).replace("t3st-secret", "not-the-password");
    private(&write(&dir, "roles/wrong.json5", &wrong));
    let router = free_endpoint();
    let mut r = Proc::start_in(
        &dir,
        &["router", "--config", "router.json5", "--listen", &router],
    );
    r.wait_for("zenoh router", 1, Duration::from_secs(30));
    let join = |endpoint: &str, config: &str| {
        let args = [
            "teacher",
            "--client",
            "--connect",
            endpoint,
            "--zenoh-config",
            config,
        ];
        tutelage_in(Some(&dir), &args)
    };
    let (code, _, err) = join(&router, "roles/wrong.json5");
    assert_ne!(code, Some(0), "{err}");
    assert!(
        err.contains("refused to let the user \"teacher\" join")
            && err.contains("roles/wrong.json5"),
        "{err}"
    );
    let (code, _, err) = join(&free_endpoint(), "roles/teacher.json5");
    assert_ne!(code, Some(0), "{err}");
    assert!(err.contains("nothing answers at tcp/127.0.0.1:"), "{err}");
    assert!(r.terminate().success(), "{}", r.log());
}
