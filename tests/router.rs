//! Through a real router started from the deployment's own configuration
//! (`deploy/zenoh/router.json5`, user/password authentication, access control with default
//! deny): an authorized teacher's feedback is recorded; a client without credentials, and a
//! teacher publishing control messages or another run's key, are refused and nothing of theirs
//! is recorded; the teaching page in a browser and the Python teacher, each with its own user,
//! reach their own runs through it.

mod common;

use common::*;
use std::path::Path;
use std::process::Command;
use std::time::Duration;
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::{codec, Control, ControlMsg, PluginSpec, RunId};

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

/// `acl.toml` submitted through the router as the lab.
fn lab_experiment(dir: &Path, router: &str) -> Proc {
    Proc::start_in(
        dir,
        &[
            "experiment",
            "acl.toml",
            "--client",
            "--zenoh-config",
            "roles/lab.json5",
            "--connect",
            router,
        ],
    )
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
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&credentials, std::fs::Permissions::from_mode(0o600)).unwrap();
    std::fs::create_dir_all(dir.join("roles")).unwrap();
    for role in ROLES {
        let name = format!("roles/{role}.json5");
        write(dir, &name, &own(deploy(&name)));
    }
    write(dir, "teacher.json5", &own(deploy("teacher.json5")));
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
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&credentials, std::fs::Permissions::from_mode(0o644)).unwrap();
    let (code, _, err) = tutelage_in(Some(&dir), &["router", "--config", "router.json5"]);
    assert!(code != Some(0) && err.contains("chmod 600"), "{err}");
    std::fs::set_permissions(&credentials, std::fs::Permissions::from_mode(0o600)).unwrap();
    write(&dir, "acl.toml", &acl_experiment(200, 30));
    let (r, router, procs) = router_and_services(&dir);
    let mut exp = lab_experiment(&dir, &router);

    // A client without credentials is turned away.
    let intruder = client(&dir, None, &router).await;
    if let Ok(s) = &intruder {
        let _ = s
            .put(
                keys::run(&RunId::new(RUN).unwrap(), Topic::Feedback),
                r#"{"run":"acl.undo.t000.r0","seq":77,"reward":-0.77}"#,
            )
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .await;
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
            keys::run(&RunId::new(RUN).unwrap(), Topic::Obs),
            codec::encode(&forged),
        )
        .await;
    // …publishes feedback for it…
    let run = RunId::new(RUN).unwrap();
    for seq in 1..=3 {
        teacher
            .put(
                keys::run(&run, Topic::Feedback),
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
        .declare_publisher(keys::run(&run, Topic::Feedback))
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
            keys::run(&RunId::new(OTHER).unwrap(), Topic::Feedback),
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

/// The router's configuration with a second remote teacher, `teacher-p001`, for `run_b`, made
/// as `deploy/README.md` tells a lab to: the four `teacher-p000-*` rules, its policy and its
/// subject copied for the new user and run.
fn with_second_teacher(conf: &str, run_b: &str) -> String {
    let first_rule = conf.find("id: \"teacher-p000-feedback\"").unwrap();
    let start = conf[..first_rule].rfind("      {").unwrap();
    let end = conf.find("    ],\n    subjects: [").unwrap();
    let rules = &conf[start..end];
    let policy_at = conf
        .find("        rules: [\"teacher-p000-feedback\"")
        .unwrap();
    let policy_start = conf[..policy_at].rfind("      {").unwrap();
    let policy_end = policy_at + conf[policy_at..].find("      },\n").unwrap() + "      },\n".len();
    let policy = &conf[policy_start..policy_end];
    let subject = "      { id: \"teacher-p000\", usernames: [\"teacher-p000\"] },\n";
    assert!(conf.contains(subject));
    let run_a = RUN;
    let second = |s: &str| {
        s.replace("teacher-p000", "teacher-p001")
            .replace(run_a, run_b)
    };
    let mut out = String::new();
    out.push_str(&conf[..end]);
    out.push_str(&second(rules));
    out.push_str(&conf[end..policy_end]);
    out.push_str(&second(policy));
    out.push_str(&conf[policy_end..]);
    out.replace(subject, &format!("{subject}{}", second(subject)))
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
    deployment(
        &dir,
        |conf| with_second_teacher(&conf, OTHER),
        "teacher-p001:t3st-secret-teacher-p001\n",
    );
    let teacher = own(deploy("teacher.json5"));
    write(
        &dir,
        "teacher-p001.json5",
        &teacher.replace("teacher-p000", "teacher-p001"),
    );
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
    let mut exp = lab_experiment(&dir, &router);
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
/// its password leaked) sends everything that is not a teacher's to say. The router keeps every
/// message on another service's key from everyone (a lab client hearing all of `tutelage/**`
/// gets none of them); what it may put on its own keys but passes for another service, or for a
/// person, is refused by the service that receives it; the record equals a clean run's.
#[tokio::test(flavor = "multi_thread")]
async fn through_the_router_each_service_says_only_what_is_its_own() {
    use tutelage_schemas::{
        Decision, LogBatch, Logged, Observation, Ready, RunState, RunStatus, Service, SessionStatus,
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
    let heard = witness
        .declare_subscriber(format!("{}/**", keys::ROOT))
        .await
        .unwrap();
    let forger = client(&dir, Some("roles/teacher.json5"), &router)
        .await
        .expect("the teacher's user is let in");
    let fake = forger
        .liveliness()
        .declare_token(keys::alive(Service::Environment, "forged"))
        .await;

    // What the router must keep from everyone, and what it lets through to be refused.
    let mut denied: Vec<(String, Vec<u8>)> = Vec::new();
    let mut passed: Vec<(String, Vec<u8>, zenoh::bytes::Encoding)> = Vec::new();
    let octets = zenoh::bytes::Encoding::APPLICATION_OCTET_STREAM;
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
        let mut other = spec.clone();
        other.seed ^= 1;
        other.strategy = PluginSpec::named("symmetric");
        let start = tutelage::submit::start(&other, 1, 1, |_| "forged".to_owned());
        let status = RunStatus {
            run: run.clone(),
            attempt: 1,
            state: RunState::Aborted {
                reason: "forged".into(),
            },
            steps: 0,
        };
        let ready = |service| Ready {
            run: run.clone(),
            attempt: 1,
            service,
            instance: "forged".into(),
        };
        let log = LogBatch {
            run: run.clone(),
            attempt: 1,
            service: Service::Learner,
            instance: "forged".into(),
            entries: vec![(0, Logged::Decision(decision.clone()))],
            last: Some(1),
        };
        let learner_key = keys::run_from(run, Topic::Log, Service::Learner);
        let teacher_log = keys::run_from(run, Topic::Log, Service::Teacher);
        denied.extend([
            (keys::run(run, Topic::Obs), codec::encode(&obs)),
            (keys::run(run, Topic::Decision), codec::encode(&decision)),
            (keys::run(run, Topic::Control), codec::encode(&start)),
            (keys::run(run, Topic::Status), codec::encode(&status)),
            (
                keys::run_from(run, Topic::Ready, Service::Recorder),
                codec::encode(&ready(Service::Recorder)),
            ),
            (learner_key, codec::encode(&log)),
        ]);
        passed.extend([
            // A learner's log on the teacher's key: the recorder refuses it.
            (teacher_log, codec::encode(&log), octets.clone()),
            // A recorder's `Ready` on the teacher's key: the environment refuses it.
            (
                keys::run_from(run, Topic::Ready, Service::Teacher),
                codec::encode(&ready(Service::Recorder)),
                octets.clone(),
            ),
            // A person's reward in a run a simulated teacher teaches: the learner refuses it.
            (
                keys::run(run, Topic::Feedback),
                format!(r#"{{"run":"{run}","seq":1,"reward":-1.0}}"#).into_bytes(),
                zenoh::bytes::Encoding::APPLICATION_JSON,
            ),
        ]);
    }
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

    let mut exp = lab_experiment(&dir, &router);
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
    let ok = exp.wait(Duration::from_secs(120)).success();
    let logs: Vec<String> = procs.iter().map(|p| p.log()).collect();
    assert!(ok, "{}\n{}", exp.log(), logs.join("\n"));
    assert!(
        exp.log().contains(&format!("{} complete", runs.len())),
        "{}",
        exp.log()
    );
    drop(fake);

    // Nothing on another service's key reached anyone; what it may put did.
    let (mut got_denied, mut got_passed) = (0, 0);
    while let Ok(Some(s)) = heard.try_recv() {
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
        "the router let another service's message through"
    );
    assert!(
        got_passed > 0,
        "the forger was never heard: the test tried nothing"
    );
    let [recorder, environment, learner, _] = &logs[..] else {
        unreachable!()
    };
    assert!(
        environment.contains("says it is the recorder's on the teacher's key"),
        "{environment}"
    );
    assert!(
        learner.contains("feedback from a Human teacher in a run taught by a Simulated one"),
        "{learner}"
    );
    assert!(!recorder.contains("forged\""), "{recorder}");
    for mut p in procs {
        p.terminate();
    }
    drop(r);

    let mut conn = open_db(&dir.join("acl.db")).await;
    for spec in &runs {
        assert_recorded_as_in_memory(&mut conn, spec).await;
    }
    let refused: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM rejected WHERE reason LIKE '%says it is the learner''s on the teacher''s key%'",
    )
    .fetch_one(&mut conn)
    .await
    .unwrap();
    assert!(
        refused > 0,
        "the recorder did not record refusing a learner's log on the teacher's key"
    );
    let (forged_players, changes, people): (i64, i64, i64) = sqlx::query_as(
        "SELECT (SELECT COUNT(*) FROM attempts WHERE 'forged' IN (environment_instance, \
         learner_instance, teacher_instance, recorder_instance)), (SELECT COUNT(*) FROM strategy_changes), \
         (SELECT COUNT(*) FROM participants)",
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
