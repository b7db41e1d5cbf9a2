//! People's side: the teaching page in a real browser (Debian's chromium driven by
//! playwright-core), a teacher written in Python, and real-time pacing. `.ci/run` installs
//! chromium, playwright-core (in tests/browser) and the eclipse-zenoh Python package.

mod common;

use common::*;
use sqlx::Row;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const STUDY: &str = r#"name = "pagetest"
seed = 3
teachers = 1

[environment]
name = "kitchen"

[teacher]
model = "human"

[session]
wait_ms = 400
max_training_actions = 2000
max_test_actions = 30

[study]
consent = "consent.txt"
participant_param = "PROLIFIC_PID"
completion_code = "TUT-7Q2X"

[[study.question]]
id = "understood"
text = "How well did Sophie understand your feedback?"
scale = [1, 7]
labels = ["not at all", "very well"]

[[study.question]]
id = "negative_meant"
text = "When you gave a negative reward, what did you mostly mean?"
choices = ["that action was bad", "undo it", "something else"]

[[study.question]]
id = "strategy"
text = "How did you decide what to reward?"
optional = true

[[condition]]
name = "undo"
strategy = "undo"
"#;

/// The test study's design with a Gymnasium task instead of the kitchen.
fn gym_study() -> String {
    gymnasium_study("lakestudy", "id = \"FrozenLake-v1\", is_slippery = false, actions = \"left, down, right, up\", undo = \"left:right, up:down\"")
}

/// The test study with a Gymnasium task (`params`) in place of the kitchen.
fn gymnasium_study(name: &str, params: &str) -> String {
    STUDY
        .replace("name = \"pagetest\"", &format!("name = \"{name}\""))
        .replace(
            "[environment]\nname = \"kitchen\"",
            &format!("[environment]\nname = \"gymnasium\"\nparams = {{ {params} }}"),
        )
}

/// A study of `text` for a browser test, in a scratch directory of its own (`scratch`): the
/// study running, its port, its database and the directory for screenshots.
fn browser_study(
    scratch_name: &str,
    name: &str,
    text: &str,
) -> (Proc, u16, std::path::PathBuf, std::path::PathBuf) {
    browser_dir();
    let dir = scratch(scratch_name);
    let file = study_file(&dir, &format!("{name}.toml"), text);
    let db = dir.join(format!("{name}.db"));
    let (study, port) = start_study(&file, &db, &[]);
    let shots = dir.join("screenshots");
    std::fs::create_dir_all(&shots).unwrap();
    (study, port, db, shots)
}

/// `gym.mjs` through the study on `port` as participant `pid` on `device` (`extra`: its last
/// arguments): what it saw, once it saw no error and the kitchen hidden.
fn teach_a_gymnasium_task(
    study: &Proc,
    port: u16,
    shots: &Path,
    device: &str,
    pid: &str,
    extra: &[&str],
) -> serde_json::Value {
    let base = format!("http://127.0.0.1:{port}");
    let mut args = vec![base.as_str(), shots.to_str().unwrap(), device, pid];
    args.extend_from_slice(extra);
    let seen = browse("gym.mjs", &args, &study.log());
    assert!(
        seen.get("error").is_none(),
        "{device}: {seen}\n{}",
        study.log()
    );
    assert_eq!(seen["kitchen_hidden"], true, "{device}: {seen}");
    seen
}

/// The run of the participant `pid`, once it is recorded complete.
async fn complete_run_of(db: &Path, pid: &str) -> String {
    let mut conn = open_db(db).await;
    let run: String = sqlx::query_scalar("SELECT run_id FROM participants WHERE participant = ?")
        .bind(pid)
        .fetch_one(&mut conn)
        .await
        .unwrap();
    let runs = wait_complete(db, Duration::from_secs(90)).await;
    assert!(
        runs.iter().any(|(r, st)| r == &run && st == "complete"),
        "{runs:?}"
    );
    run
}

/// The frames of `run`'s replay in the experimenter's view of the study on `port`.
fn replay_frames(study: &Proc, port: u16, run: &str) -> Vec<String> {
    let key: String = study
        .log()
        .split("lab?key=")
        .nth(1)
        .expect("the study prints the experimenter's address")
        .chars()
        .take_while(|c| c.is_ascii_hexdigit())
        .collect();
    let (code, body) = http(
        port,
        "GET",
        &format!("/lab/api/replay?run={run}&key={key}"),
        "",
    );
    assert_eq!(code, 200, "{body}");
    let replay: serde_json::Value = serde_json::from_str(&body).unwrap();
    replay["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["frame"].as_str().unwrap_or("").to_owned())
        .collect()
}

/// The lab's consent text of the test studies.
const CONSENT: &str = "# Consent\nYou teach a robot. Your feedback is recorded under a code.\n\n- You may stop at any time.\n";

/// Writes a study file `name` and its consent text into `dir`.
fn study_file(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    write(dir, "consent.txt", CONSENT);
    write(dir, name, text)
}

fn sha256_hex(text: &str) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(text.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

async fn wait_complete(db: &Path, limit: Duration) -> Vec<(String, String)> {
    let t0 = Instant::now();
    loop {
        if db.exists() {
            let mut conn = open_db(db).await;
            let rows: Vec<(String, String)> = sqlx::query_as("SELECT run_id, status FROM runs")
                .fetch_all(&mut conn)
                .await
                .unwrap_or_default();
            if !rows.is_empty() && rows.iter().all(|(_, s)| s == "complete") {
                return rows;
            }
        }
        assert!(t0.elapsed() < limit, "no complete run after {limit:?}");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
}

/// A participant's whole flow in a real browser, on a desktop and on a 375-px phone (touch):
/// consent (the browser holds back "Start" until the box is ticked), instructions, the drawn
/// kitchen, a positive reward held on the reward bar while Sophie acts on — credited to the
/// action on screen when the finger went down, not the one at the release — a negative one, a
/// tap on an object, a swipe on the kitchen that sends nothing, the keyboard, "Test Sophie", the
/// end screen with the test's result, the questionnaire (one left unanswered, then all) and the
/// completion code. The database then holds each participant's id from the link, the hash of
/// the consent text they agreed to, their answers, their completion, and their rewards with
/// the step shown and the step credited. Screenshots of every page are written beside the
/// database (docs/screenshots/ keeps a set).
#[tokio::test(flavor = "multi_thread")]
async fn a_participant_goes_through_the_study_in_a_real_browser_on_a_desktop_and_a_phone() {
    let (study, port, db, shots) = browser_study("browser", "study", STUDY);
    for (device, pid) in [("desktop", "PID-desk-1"), ("phone", "PID-phone-2")] {
        let base = format!("http://127.0.0.1:{port}");
        let seen = browse(
            "teach.mjs",
            &[&base, shots.to_str().unwrap(), device, pid],
            &study.log(),
        );
        assert_eq!(seen["viewport_tag"], 1, "{device}: {seen}");
        assert!(
            seen["consent_text"]
                .as_str()
                .unwrap()
                .contains("You teach a robot"),
            "the lab's text: {seen}"
        );
        assert_eq!(
            seen["held_back"], true,
            "{device}: Start went through without consent: {seen}"
        );
        assert_eq!(
            seen["bar_positive"], "#1f77b4",
            "{device}: up is blue: {seen}"
        );
        assert_eq!(seen["sign_positive"], "+", "{device}: {seen}");
        assert_eq!(
            seen["bar_negative"], "#e66100",
            "{device}: down is orange: {seen}"
        );
        assert_eq!(seen["sign_negative"], "−", "{device}: {seen}");
        assert!(
            seen["pointed_now"]
                .as_str()
                .unwrap()
                .starts_with("You pointed at the flour"),
            "{device}: a tap on an object is acknowledged: {seen}"
        );
        let after = seen["pointed_after"].as_str().unwrap();
        assert!(
            after.starts_with("Sophie used the flour")
                || after.starts_with("Sophie could not use the flour there"),
            "{device}: what became of the pointing: {seen}"
        );
        assert_eq!(
            seen["sent_before_swipe"], seen["sent_after_swipe"],
            "{device}: a swipe on the kitchen sent feedback: {seen}"
        );
        let pressed = seen["pressed_step"].as_i64().unwrap();
        assert!(
            seen["step_at_release"].as_i64().unwrap() > pressed,
            "{device}: Sophie did not act during the held reward, so the test shows nothing: {seen}"
        );
        assert!(
            seen["credit_while_dragging"]
                .as_str()
                .unwrap()
                .contains(&format!("(step {})", pressed - 1)),
            "{device}: the page names the action the reward goes to by its step in the record (steps.step): {seen}"
        );
        assert!(
            seen["score"].as_str().unwrap().contains("actions"),
            "{seen}"
        );
        assert_eq!(seen["phase_at_end"], "The test is over", "{seen}");
        assert!(
            seen["missing"]
                .as_str()
                .unwrap()
                .contains("negative reward"),
            "{seen}"
        );
        assert_eq!(seen["completion_code"], "TUT-7Q2X");
        let said = &seen["disaster_said"];
        assert_eq!(said["shown"], true, "{device}: {seen}");
        assert!(
            said["text"]
                .as_str()
                .unwrap()
                .starts_with("✗ A disaster: USE flour on tray spoiled the cake"),
            "{device}: {seen}"
        );
        assert!(
            said["bottom"].as_f64().unwrap() <= 667.0,
            "{device}: a disaster is said where the eye is, on the first screen: {seen}"
        );
        assert!(
            seen["smallest_label"].as_f64().unwrap() >= 12.0,
            "{device}: an object's name reads smaller than 12 px: {seen}"
        );
        assert_eq!(
            seen["labels_over_planks"],
            serde_json::json!([]),
            "{device}: names drawn over the shelf's planks: {seen}"
        );
        // Every page of the flow: no visible button or link that does nothing.
        let pages = seen["dead"].as_object().unwrap();
        assert!(pages.len() >= 5, "{device}: pages checked: {seen}");
        for (page, dead) in pages {
            assert_eq!(
                dead,
                &serde_json::json!([]),
                "{device}: on {page}, controls that do nothing: {seen}"
            );
        }
        let ring = &seen["ring"];
        assert!(
            ring["text"].as_str().unwrap_or("").contains("ring")
                && ring["px"].as_f64().unwrap() >= 12.0
                && ring["overlaps"] == 0
                && ring["inside"] == true,
            "{device}: the kitchen's ring is not drawn where it reads, clear of everything: {seen}"
        );
        if device == "desktop" {
            assert!(
                seen["buttons_bottom"].as_f64().unwrap() <= 800.0,
                "Good, Bad and Test Sophie are not all on a 1280x800 screen: {seen}"
            );
        }
        if device == "phone" {
            assert!(
                seen["scroll_width"].as_f64().unwrap() <= 375.0,
                "the page is wider than the phone: {seen}"
            );
            assert!(
                seen["buttons_bottom"].as_f64().unwrap() <= 667.0,
                "Good, Bad and Test Sophie are not all on a 375x667 phone's first screen: {seen}"
            );
        }
        let mut conn = open_db(&db).await;
        let (run, consent, ended, code): (String, String, Option<String>, Option<String>) = sqlx::query_as(
            "SELECT run_id, consent_sha256, ended, completion_code FROM participants WHERE participant = ?",
        )
        .bind(pid)
        .fetch_one(&mut conn)
        .await
        .unwrap();
        assert_eq!(
            consent,
            sha256_hex(CONSENT),
            "the hash of the text they agreed to"
        );
        assert_eq!(ended.as_deref(), Some("completed"));
        assert_eq!(code.as_deref(), Some("TUT-7Q2X"));
        let answers: Vec<(String, String)> = sqlx::query_as(
            "SELECT question, answer FROM answers WHERE run_id = ? ORDER BY question",
        )
        .bind(&run)
        .fetch_all(&mut conn)
        .await
        .unwrap();
        assert_eq!(
            answers,
            [
                ("negative_meant".into(), "undo it".into()),
                (
                    "strategy".into(),
                    "I rewarded what moved towards the cake.".into()
                ),
                ("understood".into(), "6".into()),
            ]
        );
        let runs = wait_complete(&db, Duration::from_secs(90)).await;
        assert!(runs.iter().any(|(r, _)| r == &run));
        let rows = sqlx::query("SELECT f.reward, f.guidance, f.end_training, c.step, f.step FROM feedback f LEFT JOIN credits c ON c.run_id = f.run_id AND c.source = f.source AND c.feedback_seq = f.seq WHERE f.run_id = ? AND f.source = 'human' ORDER BY f.seq")
            .bind(&run)
            .fetch_all(&mut conn)
            .await
            .unwrap();
        let rewards: Vec<(f64, Option<i64>, i64)> = rows
            .iter()
            .filter_map(|r| r.get::<Option<f64>, _>(0).map(|v| (v, r.get(3), r.get(4))))
            .collect();
        assert_eq!(
            rewards.len(),
            3,
            "{device}: the held, the negative and the keyboard's reward: {rewards:?}"
        );
        assert!(
            rewards[0].0 > 0.0 && rewards[1].0 < 0.0 && rewards[2].0 > 0.0,
            "{device}: {rewards:?}\n{seen}"
        );
        assert_eq!(
            (rewards[0].2, rewards[0].1),
            (pressed, Some(pressed - 1)),
            "{device}: the held reward answers the step on screen at the press, and is credited to the action that led to it: {rewards:?}"
        );
        assert!(
            rows.iter().any(|r| r.get::<Option<i64>, _>(1) == Some(0)),
            "the tap on the flour is guidance about object 0"
        );
        assert!(
            rows.iter().any(|r| r.get::<bool, _>(2)),
            "Test Sophie ended training"
        );
        let (success, actions): (Option<bool>, Option<i64>) =
            sqlx::query_as("SELECT test_success, test_actions FROM runs WHERE run_id = ?")
                .bind(&run)
                .fetch_one(&mut conn)
                .await
                .unwrap();
        assert!(success.is_some() && actions.unwrap() >= 1);
    }
    // The experimenter's view: both sessions listed, live and recorded; the replay of the
    // desktop participant's run, at the action their held reward was credited to.
    let key = study
        .log()
        .split("lab?key=")
        .nth(1)
        .map(|k| {
            k.chars()
                .take_while(|c| c.is_ascii_hexdigit())
                .collect::<String>()
        })
        .expect("the study prints the experimenter's address");
    let mut conn = open_db(&db).await;
    let (run, pressed): (String, i64) = sqlx::query_as(
        "SELECT p.run_id, f.step FROM participants p JOIN feedback f ON f.run_id = p.run_id \
         WHERE p.participant = 'PID-desk-1' AND f.reward > 0 ORDER BY f.seq LIMIT 1",
    )
    .fetch_one(&mut conn)
    .await
    .unwrap();
    let base = format!("http://127.0.0.1:{port}");
    let step = (pressed - 1).to_string();
    let seen = browse(
        "lab.mjs",
        &[&base, &key, &run, &step, shots.to_str().unwrap()],
        &study.log(),
    );
    assert_eq!(seen["wrong_key_status"], 403, "{seen}");
    for address in [&seen["address"], &seen["replay_address"]] {
        let a = address.as_str().unwrap_or_default();
        assert!(
            a.contains("/lab") && !a.contains(&key),
            "the key is still in the address {a}: {seen}"
        );
    }
    assert_eq!(seen["live"], 0, "both participants are done: {seen}");
    assert_eq!(seen["over"], 2, "{seen}");
    assert!(
        seen["over_text"].as_str().unwrap().contains("done"),
        "{seen}"
    );
    assert_eq!(seen["recorded"], 2, "{seen}");
    assert_eq!(seen["found"], 1, "the search finds the run: {seen}");
    assert!(
        seen["shown"].as_str().unwrap().starts_with("1 of 1 found"),
        "{seen}"
    );
    assert!(
        seen["chosen"].as_str().unwrap().starts_with("(chosen by "),
        "the replay says who chose the action: {seen}"
    );
    assert!(seen["title"].as_str().unwrap().contains(&run), "{seen}");
    let rewards = seen["rewards"].as_array().unwrap();
    assert!(
        rewards.iter().any(|r| r.as_str().unwrap().starts_with('+')
            && r.as_str()
                .unwrap()
                .contains(&format!("the action of step {step} was on screen"))),
        "the replay shows the held reward at the action it was credited to, numbered as the page and steps.step number it: {seen}"
    );
    assert_eq!(seen["missing_status"], 404, "{seen}");
    assert!(
        seen["missing_text"]
            .as_str()
            .unwrap()
            .contains("there is no run"),
        "{seen}"
    );
    let kept = std::env::temp_dir().join("tutelage-screenshots");
    std::fs::create_dir_all(&kept).unwrap();
    for f in std::fs::read_dir(&shots).unwrap() {
        let f = f.unwrap().path();
        assert!(
            std::fs::metadata(&f).unwrap().len() > 5_000,
            "{} is empty",
            f.display()
        );
        std::fs::copy(&f, kept.join(f.file_name().unwrap())).unwrap();
    }
    drop(study);
}

/// The Python teacher of deploy/python sends JSON feedback to a running real-time session: it is
/// recorded as a person's, each reward sent during the one-second wait is credited to the action
/// just taken, and actions come about once a second.
#[tokio::test(flavor = "multi_thread")]
async fn a_python_teacher_in_real_time() {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/python/teacher.py");
    let check = Command::new(python())
        .args(["-c", "import zenoh"])
        .output()
        .expect("python3 runs");
    assert!(
        check.status.success(),
        "the eclipse-zenoh package is missing: tests/run installs it into the project's .venv"
    );
    let dir = scratch("python");
    let text = STUDY
        .replace("name = \"pagetest\"", "name = \"py\"")
        .replace("wait_ms = 400", "wait_ms = 1000")
        .replace("max_training_actions = 2000", "max_training_actions = 7")
        .replace("max_test_actions = 30", "max_test_actions = 2");
    let file = study_file(&dir, "py.toml", &text);
    let db = dir.join("py.db");
    let (mut up, hub) = start_up(&db);
    let run = "py.undo.t000.r0";
    let mut teacher = Command::new(python())
        .arg(&script)
        .args([
            "--connect",
            &hub,
            "--run",
            run,
            "--reward",
            "0.5",
            "--every-negative",
            "3",
            "--delay",
            "0.3",
        ])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let mut exp = experiment_at(&file, &hub, &[]);
    assert!(exp.wait(Duration::from_secs(60)).success(), "{}", exp.log());
    // The teacher saw training end and left by itself.
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(s) = teacher.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(15) {
            let _ = teacher.kill();
            panic!("the Python teacher did not exit when the session's training ended");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert!(status.success(), "the Python teacher exited with {status}");
    up.terminate();

    let mut conn = open_db(&db).await;
    let fb: Vec<(i64, f64, Option<i64>)> = sqlx::query_as(
        "SELECT f.step, f.reward, c.step FROM feedback f LEFT JOIN credits c ON c.run_id = f.run_id AND c.source = f.source AND c.feedback_seq = f.seq WHERE f.run_id = ? AND f.source = 'human' ORDER BY f.seq",
    )
    .bind(run)
    .fetch_all(&mut conn)
    .await
    .unwrap();
    assert!(
        fb.len() >= 4,
        "the Python teacher's feedback was not recorded: {fb:?}"
    );
    // Nothing was sent during the test: every reward is about a training observation.
    let first_test: i64 =
        sqlx::query_scalar("SELECT MIN(step) FROM steps WHERE run_id = ? AND phase = 'test'")
            .bind(run)
            .fetch_one(&mut conn)
            .await
            .unwrap();
    assert!(
        fb.iter().all(|f| f.0 < first_test),
        "rewards during the test (from step {first_test}): {fb:?}"
    );
    assert!(fb.iter().any(|f| f.1 < 0.0) && fb.iter().any(|f| f.1 > 0.0));
    for (step, _, credited) in &fb {
        assert_eq!(
            *credited,
            Some(step - 1),
            "a reward about observation {step} belongs to the action before it"
        );
    }
    let times: Vec<i64> = sqlx::query_scalar("SELECT decided_us FROM steps WHERE run_id = ? AND phase = 'training' AND action IS NOT NULL ORDER BY step")
        .bind(run)
        .fetch_all(&mut conn)
        .await
        .unwrap();
    assert!(times.len() >= 6);
    for w in times.windows(2) {
        let gap = (w[1] - w[0]) as f64 / 1e6;
        assert!(
            (0.95..1.6).contains(&gap),
            "actions {gap:.3} s apart, not about one second: {times:?}"
        );
    }
}

/// The head of the answer to a GET of `path` on the study's page.
fn http_head(port: u16, path: &str) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out.split_once("\r\n\r\n")
        .map_or(out.clone(), |(h, _)| h.to_owned())
}

/// One HTTP/1.1 request to the study's page on loopback: (status code, body); a redirect's
/// target is given as its body. A body starting with `{` is sent as JSON, any other as a form.
fn http(port: u16, method: &str, path: &str, body: &str) -> (u16, String) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    let kind = if body.starts_with('{') {
        "application/json"
    } else {
        "application/x-www-form-urlencoded"
    };
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let code = out[9..12].parse().unwrap();
    let (head, body) = out.split_once("\r\n\r\n").unwrap_or((&out, ""));
    let location = head.lines().find_map(|l| {
        l.strip_prefix("location: ")
            .or(l.strip_prefix("Location: "))
    });
    (code, location.unwrap_or(body).to_owned())
}

/// A participant joins, rewards a few actions (a flood of rewards is limited to the rate people
/// send at, and counted) and closes the page: after the study's limit
/// without a heartbeat the run is stopped and recorded `abandoned`, with the reason, and
/// `compare` leaves it out and says so. The study is then restarted on the same database:
/// the next participant gets a new run id, and the first participant's rows are unchanged.
#[tokio::test(flavor = "multi_thread")]
async fn a_participant_who_leaves_is_abandoned_and_a_restarted_study_keeps_every_earlier_row() {
    let dir = scratch("abandon");
    let text = STUDY.replace("name = \"pagetest\"", "name = \"left\"");
    let file = study_file(&dir, "left.toml", &text);
    let db = dir.join("left.db");
    let snapshot = |db: std::path::PathBuf, run: String| async move {
        let mut conn = open_db(&db).await;
        let steps = steps(&mut conn, &run).await;
        let fb = feedback(&mut conn, &run).await;
        (steps, fb)
    };
    let mut first_run = String::new();
    let mut first_rows = None;
    for opening in 0..2 {
        let (mut study, port) = start_study(&file, &db, &["--abandon-after", "2"]);
        // Every page says it sends no referrer, is framed by nobody, and loads only from here.
        for path in ["/", "/teach", "/end?token=nobody"] {
            let head = http_head(port, path).to_ascii_lowercase();
            for header in [
                "referrer-policy: no-referrer",
                "x-frame-options: deny",
                "x-content-type-options: nosniff",
                "content-security-policy: default-src 'self'",
                "frame-ancestors 'none'",
            ] {
                assert!(head.contains(header), "{path}: no {header:?} in\n{head}");
            }
        }
        // Without consent nothing starts: a bare join, and a form without the box ticked.
        for body in ["", "participant=P-refused"] {
            let (code, page) = http(port, "POST", "/join", body);
            assert_eq!(code, 400, "{page}");
            assert!(page.contains("nothing was started"), "{page}");
        }
        let (code, to) = http(
            port,
            "POST",
            "/join",
            &format!("agree=yes&participant=P-{opening}"),
        );
        assert_eq!(code, 303, "{to}\n{}", study.log());
        let token = to.rsplit_once("token=").unwrap().1.to_owned();
        assert!(to.starts_with("/instructions?"), "{to}");
        let (code, to) = http(port, "POST", "/begin", &format!("token={token}"));
        assert_eq!(
            (code, to.as_str()),
            (303, format!("/teach?token={token}").as_str())
        );
        // A few rewards while the page is open (it asks for the state several times a second).
        for r in ["0.5", "-0.5", "0.8"] {
            tokio::time::sleep(Duration::from_millis(500)).await;
            let (code, _) = http(port, "GET", &format!("/api/state?token={token}"), "");
            assert_eq!(code, 200);
            let (code, body) = http(
                port,
                "POST",
                "/api/feedback",
                &format!(r#"{{"token":"{token}","reward":{r}}}"#),
            );
            assert_eq!(code, 204, "{body}");
        }
        // A flood from one page: refused beyond the rate people send at (counted, said so).
        let codes: Vec<u16> = (0..60)
            .map(|_| {
                let body = format!(r#"{{"token":"{token}","reward":0.1}}"#);
                http(port, "POST", "/api/feedback", &body).0
            })
            .collect();
        let accepted = codes.iter().filter(|c| **c == 204).count();
        assert!(codes.contains(&429), "a flood was not limited: {codes:?}");
        assert!(accepted <= 25, "{accepted} of a flood of 60 accepted");
        let (_, state) = http(port, "GET", &format!("/api/state?token={token}"), "");
        let refused = serde_json::from_str::<serde_json::Value>(&state).unwrap()["refused"]
            .as_u64()
            .unwrap();
        assert_eq!(refused as usize, 60 - accepted);
        let run = serde_json::from_str::<serde_json::Value>(&state).unwrap()["run"]
            .as_str()
            .unwrap()
            .to_owned();
        // The participant closes the page: no more heartbeats.
        let t0 = Instant::now();
        let (status, reason) = loop {
            let mut conn = open_db(&db).await;
            let row: Option<(String, Option<String>)> =
                sqlx::query_as("SELECT status, reason FROM runs WHERE run_id = ?")
                    .bind(&run)
                    .fetch_optional(&mut conn)
                    .await
                    .unwrap();
            if let Some((s, r)) = row.filter(|(s, _)| s != "running") {
                break (s, r);
            }
            assert!(t0.elapsed() < Duration::from_secs(30), "{}", study.log());
            tokio::time::sleep(Duration::from_millis(200)).await;
        };
        assert_eq!(status, "abandoned", "{}", study.log());
        assert!(reason.unwrap().contains("no heartbeat for 2 s"));
        // The participant's ending is a record of its own, committed after the run's.
        let t0 = Instant::now();
        let (pid, ended) = loop {
            let mut conn = open_db(&db).await;
            let row: (Option<String>, Option<String>) =
                sqlx::query_as("SELECT participant, ended FROM participants WHERE run_id = ?")
                    .bind(&run)
                    .fetch_one(&mut conn)
                    .await
                    .unwrap();
            if row.1.is_some() || t0.elapsed() > Duration::from_secs(10) {
                break row;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        let mut conn = open_db(&db).await;
        assert_eq!(pid, Some(format!("P-{opening}")));
        assert_eq!(ended.as_deref(), Some("abandoned"));
        let others: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM participants WHERE participant = 'P-refused' AND run_id != ?",
        )
        .bind(&run)
        .fetch_one(&mut conn)
        .await
        .unwrap();
        assert_eq!(others, 0, "a refused join recorded a participant");
        let (_, after) = http(port, "GET", &format!("/api/state?token={token}"), "");
        assert!(
            after.contains("no heartbeat"),
            "the page is not told: {after}"
        );
        assert!(study.terminate().success(), "{}", study.log());
        if opening == 0 {
            first_rows = Some(snapshot(db.clone(), run.clone()).await);
            assert!(
                !first_rows.as_ref().unwrap().1.is_empty(),
                "no feedback recorded"
            );
            first_run = run;
        } else {
            assert_ne!(
                run, first_run,
                "a restarted study reused a participant's id"
            );
            assert_eq!(
                snapshot(db.clone(), first_run.clone()).await,
                first_rows.clone().unwrap(),
                "the first participant's rows changed"
            );
        }
    }
    let (_, out, err) = tutelage_in(
        None,
        &[
            "compare",
            "--db",
            db.to_str().unwrap(),
            "--experiment",
            "left",
        ],
    );
    let text = out + &err;
    assert!(text.contains("2 abandoned"), "{text}");
}

/// The study's time limit: a participant who keeps teaching past it has their training ended
/// for them (the test follows), the page says so, and the record has when.
#[tokio::test(flavor = "multi_thread")]
async fn the_studys_time_limit_ends_training_and_is_recorded() {
    let dir = scratch("timelimit");
    let text = STUDY
        .replace("name = \"pagetest\"", "name = \"limit\"")
        .replace(
            "completion_code = \"TUT-7Q2X\"",
            "completion_code = \"TUT-7Q2X\"\ntime_limit_minutes = 0.05",
        );
    let file = study_file(&dir, "limit.toml", &text);
    let db = dir.join("limit.db");
    let (study, port) = start_study(&file, &db, &[]);
    let (code, to) = http(port, "POST", "/join", "agree=yes&participant=P-late");
    assert_eq!(code, 303, "{to}\n{}", study.log());
    let token = to.rsplit_once("token=").unwrap().1.to_owned();
    let (code, _) = http(port, "POST", "/begin", &format!("token={token}"));
    assert_eq!(code, 303);
    let t0 = Instant::now();
    let state = loop {
        let (code, body) = http(port, "GET", &format!("/api/state?token={token}"), "");
        assert_eq!(code, 200);
        let state: serde_json::Value = serde_json::from_str(&body).unwrap();
        if state["finished"] == true {
            break state;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(40),
            "training was not ended: {state}\n{}",
            study.log()
        );
        tokio::time::sleep(Duration::from_millis(300)).await;
    };
    assert_eq!(state["time_up"], true, "{state}");
    assert!(
        t0.elapsed() >= Duration::from_secs(3),
        "training ended before the 3 s limit: {state}"
    );
    let run = state["run"].as_str().unwrap().to_owned();
    wait_complete(&db, Duration::from_secs(30)).await;
    let mut conn = open_db(&db).await;
    let (consented, time_up): (i64, Option<i64>) =
        sqlx::query_as("SELECT consented_us, time_up_us FROM participants WHERE run_id = ?")
            .bind(&run)
            .fetch_one(&mut conn)
            .await
            .unwrap();
    let waited = time_up.expect("the time limit is recorded") - consented;
    assert!(waited >= 3_000_000, "time up {waited} µs after consent");
    let ends: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM feedback WHERE run_id = ? AND source = 'human' AND end_training",
    )
    .bind(&run)
    .fetch_one(&mut conn)
    .await
    .unwrap();
    assert_eq!(ends, 1, "one end of training, sent at the limit");
    drop(study);
}

/// The study's gateway killed (SIGKILL) mid-session and opened again on the same services and
/// database: the other participant's link gets their seat back — the same run, which played on
/// meanwhile — their feedback is numbered on from the last recorded, and the run ends complete
/// with every reward in order and one consent. Then a participant's learner killed (SIGKILL)
/// mid-session, then its environment: each time the page says it is reconnecting, fresh instances
/// rebuild the session from what the learner's decisions took, the session goes on, and its
/// record is the same up to the crash; in the end gap-free and complete.
#[tokio::test(flavor = "multi_thread")]
async fn a_restarted_gateway_gives_the_participants_link_back_its_session() {
    let dir = scratch("resume");
    let file = study_file(
        &dir,
        "resume.toml",
        &STUDY.replace("name = \"pagetest\"", "name = \"resume\""),
    );
    let db = dir.join("resume.db");
    let (up, hub) = start_up(&db);
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let open = || {
        let p = Proc::start(&[
            "study",
            file.to_str().unwrap(),
            "--listen",
            &listen,
            "--connect",
            &hub,
            "--db",
            db.to_str().unwrap(),
        ]);
        p.wait_for("open at http://", 1, Duration::from_secs(60));
        p
    };
    let state = |token: &str| {
        let (code, body) = http(port, "GET", &format!("/api/state?token={token}"), "");
        assert_eq!(code, 200, "{body}");
        serde_json::from_str::<serde_json::Value>(&body).unwrap()
    };
    let reward = |token: &str, r: f64, step: u64| {
        let (code, body) = http(
            port,
            "POST",
            "/api/feedback",
            &format!(r#"{{"token":"{token}","reward":{r},"step":{step}}}"#),
        );
        assert_eq!(code, 204, "{body}");
    };
    // "Test Sophie", then every run is complete.
    let test_sophie = |token: &str| {
        let (code, body) = http(
            port,
            "POST",
            "/api/test",
            &format!(r#"{{"token":"{token}"}}"#),
        );
        assert_eq!(code, 204, "{body}");
        wait_complete(&db, Duration::from_secs(60))
    };
    let mut study = open();
    let (code, to) = http(port, "POST", "/join", "agree=yes&participant=P-resume");
    assert_eq!(code, 303, "{to}");
    let token = to.rsplit_once("token=").unwrap().1.to_owned();
    http(port, "POST", "/begin", &format!("token={token}"));
    let step_of = |s: &serde_json::Value| s["step"].as_u64().unwrap_or(0);
    let wait_step = |token: &str, after: u64| {
        let t0 = Instant::now();
        loop {
            let s = state(token);
            if s["started"] == true && step_of(&s) > after {
                return s;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "no step after {after}: {s}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    let s = wait_step(&token, 0);
    let run = s["run"].as_str().unwrap().to_owned();
    reward(&token, 0.5, step_of(&s));
    let s = wait_step(&token, step_of(&s));
    reward(&token, -0.5, step_of(&s));
    let before = step_of(&s);
    // Once the second reward is on disk (a reward the gateway acknowledged in the last
    // milliseconds before a crash may not have left the process: the README says so).
    let t0 = Instant::now();
    while {
        let mut conn = open_db(&db).await;
        let n: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM feedback WHERE run_id = ? AND source = 'human'",
        )
        .bind(&run)
        .fetch_one(&mut conn)
        .await
        .unwrap();
        n < 2
    } {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the rewards are not recorded"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    study.kill();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let study = open();
    study.wait_for("sessions resumed", 1, Duration::from_secs(10));
    // The same link: the same run, which went on while the page was away.
    let s = wait_step(&token, before + 1);
    assert_eq!(s["run"], run.as_str(), "{s}");
    reward(&token, 0.7, step_of(&s));
    tokio::time::sleep(Duration::from_millis(600)).await;
    test_sophie(&token).await;
    // A second participant, whose learner dies under them (killed; `up` starts another): the
    // page says it is reconnecting, a fresh learner rebuilds the session from what the first
    // one's decisions took, and it goes on where the participant is.
    let (_, to) = http(port, "POST", "/join", "agree=yes&participant=P-fault");
    let doomed = to.rsplit_once("token=").unwrap().1.to_owned();
    http(port, "POST", "/begin", &format!("token={doomed}"));
    let s = wait_step(&doomed, 1);
    let fault_run = s["run"].as_str().unwrap().to_owned();
    reward(&doomed, 0.6, step_of(&s));
    let s = wait_step(&doomed, step_of(&s));
    reward(&doomed, -0.4, step_of(&s));
    let mut s = wait_step(&doomed, step_of(&s) + 1);
    // The learner dies, then (once the session went on) the environment, then the recorder.
    for service in ["learner", "environment", "recorder"] {
        let before = step_of(&s);
        // The steps recorded so far, as they were before the crash.
        let steps_of = |upto: u64| {
            let (db, run) = (db.clone(), fault_run.clone());
            async move {
                let mut conn = open_db(&db).await;
                sqlx::query_as::<_, (i64, Option<i64>, Option<String>, i64, Option<f64>)>(
                "SELECT step, action, chosen_by, decided_us, credited FROM steps WHERE run_id = ? AND step < ? ORDER BY step",
            )
            .bind(run)
            .bind(upto as i64)
            .fetch_all(&mut conn)
            .await
            .unwrap()
            }
        };
        let t0 = Instant::now();
        let recorded = loop {
            let rows = steps_of(before).await;
            if rows.len() as u64 == before {
                break rows;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "steps not recorded: {rows:?}"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        let pid = pid_of(&up.log(), service);
        unsafe { libc::kill(pid, libc::SIGKILL) };
        let killed = Instant::now();
        let (mut reconnecting, mut back) = (None, None);
        while back.is_none() {
            let s = state(&doomed);
            assert!(
                s["ended"].is_null(),
                "the session was stopped: {s}\n{}",
                study.log()
            );
            if s["reconnecting"] == true && reconnecting.is_none() {
                reconnecting = Some(killed.elapsed());
                // A reward while the page says it is reconnecting: no learner takes it, and no
                // recorder may be listening; the rebuilt session must take it and record it.
                let r = match service {
                    "learner" => 0.2,
                    "environment" => 0.1,
                    _ => 0.3,
                };
                reward(&doomed, r, step_of(&s));
            }
            if reconnecting.is_some() && s["reconnecting"] == false && step_of(&s) > before {
                back = Some((killed.elapsed(), s));
                break;
            }
            assert!(
                killed.elapsed() < Duration::from_secs(30),
                "the session did not go on: {s}\n{}\n{}",
                study.log(),
                up.log()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        let (back_after, now) = back.unwrap();
        eprintln!(
            "{service} killed: the page said reconnecting after {:?}, went on after {back_after:?}",
            reconnecting.unwrap()
        );
        let carried = format!("carried on by a fresh {service}");
        assert!(study.log().contains(&carried), "{}", study.log());
        // The rebuilt attempt's rows reach the file a little after the page (through the
        // recorder, a fresh one after its own crash).
        let t0 = Instant::now();
        let rebuilt = loop {
            let rows = steps_of(before).await;
            if rows.len() == recorded.len() || t0.elapsed() > Duration::from_secs(10) {
                break rows;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        assert_eq!(
            rebuilt, recorded,
            "the steps before the {service}'s crash, rebuilt"
        );
        s = wait_step(&doomed, step_of(&now) + 1);
        up.wait_for(
            &format!("the {service} is running again"),
            1,
            Duration::from_secs(30),
        );
    }
    reward(&doomed, 0.8, step_of(&s));
    wait_step(&doomed, step_of(&s) + 1);
    test_sophie(&doomed).await;
    // The recorder dies again once the session is over and recorded, before the questionnaire:
    // the answers and the completion go to the one `up` starts next.
    let pid = pid_of(&up.log(), "recorder");
    unsafe { libc::kill(pid, libc::SIGKILL) };
    up.wait_for("the recorder is running again", 2, Duration::from_secs(30));
    // The end page and its code only after the questionnaire: going there first leads to it.
    let (code, to) = http(port, "GET", &format!("/end?token={doomed}"), "");
    assert_eq!(
        (code, to.as_str()),
        (303, format!("/questions?token={doomed}").as_str())
    );
    let (code, to) = http(
        port,
        "POST",
        "/answers",
        &format!("token={doomed}&q_understood=5&q_negative_meant=undo+it"),
    );
    assert_eq!(code, 303, "{to}");
    let (code, page) = http(port, "GET", &format!("/end?token={doomed}"), "");
    assert_eq!(code, 200, "{page}");
    drop(study);
    drop(up);
    let mut conn = open_db(&db).await;
    let fb: Vec<(i64, Option<f64>, bool)> = sqlx::query_as(
        "SELECT seq, reward, end_training FROM feedback WHERE run_id = ? AND source = 'human' ORDER BY seq",
    )
    .bind(&run)
    .fetch_all(&mut conn)
    .await
    .unwrap();
    assert_eq!(
        fb,
        [
            (1, Some(0.5), false),
            (2, Some(-0.5), false),
            (3, Some(0.7), false),
            (4, None, true)
        ],
        "every message of the participant, numbered on across the restart"
    );
    let (status, n): (String, i64) = sqlx::query_as(
        "SELECT status, (SELECT COUNT(*) FROM participants WHERE participant = 'P-resume') FROM runs WHERE run_id = ?",
    )
    .bind(&run)
    .fetch_one(&mut conn)
    .await
    .unwrap();
    assert_eq!((status.as_str(), n), ("complete", 1));
    let (status, attempt, ended): (String, i64, Option<String>) = sqlx::query_as(
        "SELECT r.status, r.attempt, p.ended FROM runs r JOIN participants p ON p.run_id = r.run_id WHERE p.participant = 'P-fault'",
    )
    .fetch_one(&mut conn)
    .await
    .unwrap();
    assert_eq!(
        (status.as_str(), attempt, ended.as_deref()),
        ("complete", 4, Some("completed")),
        "the session carried on three times is complete (gap-free), as its fourth attempt, and \
         the participant's completion is recorded by the recorder that took it over"
    );
    let fb: Vec<(i64, Option<f64>)> = sqlx::query_as(
        "SELECT seq, reward FROM feedback WHERE run_id = ? AND source = 'human' AND reward IS NOT NULL ORDER BY seq",
    )
    .bind(&fault_run)
    .fetch_all(&mut conn)
    .await
    .unwrap();
    assert_eq!(
        fb,
        [
            (1, Some(0.6)),
            (2, Some(-0.4)),
            (3, Some(0.2)),
            (4, Some(0.1)),
            (5, Some(0.3)),
            (6, Some(0.8))
        ],
        "every reward: before each crash, while reconnecting, after"
    );
    let answers: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM answers WHERE run_id = ?")
        .bind(&fault_run)
        .fetch_one(&mut conn)
        .await
        .unwrap();
    assert_eq!(answers, 2, "the answers, recorded by the fresh recorder");
    let credited: Vec<i64> = sqlx::query_scalar(
        "SELECT DISTINCT feedback_seq FROM credits WHERE run_id = ? AND source = 'human' ORDER BY feedback_seq",
    )
    .bind(&fault_run)
    .fetch_all(&mut conn)
    .await
    .unwrap();
    assert_eq!(
        credited,
        [1, 2, 3, 4, 5, 6],
        "each reward credited in the rebuilt record"
    );
    let steps: Vec<i64> =
        sqlx::query_scalar("SELECT step FROM steps WHERE run_id = ? ORDER BY step")
            .bind(&fault_run)
            .fetch_all(&mut conn)
            .await
            .unwrap();
    assert!(
        steps.iter().copied().eq(0..steps.len() as i64),
        "the steps are gap-free: {steps:?}"
    );
}

/// A study that started its own services, killed (SIGKILL: its services stop with it) while a
/// participant teaches, and opened again on its database: nobody plays that run any more and the
/// new gateway did not hear its decisions, so the run is recorded `aborted` with why; the same
/// link says the session stopped and leads on, and the participant's answers and completion are
/// recorded by the new recorder (they were refused for ever: `/end` 409, `/answers` 503).
#[tokio::test(flavor = "multi_thread")]
async fn a_study_with_its_own_services_killed_and_opened_again_lets_its_participant_finish() {
    let dir = scratch("reopen");
    let file = study_file(
        &dir,
        "reopen.toml",
        &STUDY.replace("name = \"pagetest\"", "name = \"reopen\""),
    );
    let db = dir.join("reopen.db");
    let (mut study, port) = start_study(&file, &db, &[]);
    let (code, to) = http(port, "POST", "/join", "agree=yes&participant=P-reopen");
    assert_eq!(code, 303, "{to}");
    let token = to.rsplit_once("token=").unwrap().1.to_owned();
    http(port, "POST", "/begin", &format!("token={token}"));
    let state = |port: u16| {
        let (code, body) = http(port, "GET", &format!("/api/state?token={token}"), "");
        assert_eq!(code, 200, "{body}");
        serde_json::from_str::<serde_json::Value>(&body).unwrap()
    };
    let t0 = Instant::now();
    let run = loop {
        let s = state(port);
        if s["step"].as_u64().unwrap_or(0) > 1 {
            let (code, body) = http(
                port,
                "POST",
                "/api/feedback",
                &format!(r#"{{"token":"{token}","reward":0.5,"step":{}}}"#, s["step"]),
            );
            assert_eq!(code, 204, "{body}");
            break s["run"].as_str().unwrap().to_owned();
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "no step: {s}");
        std::thread::sleep(Duration::from_millis(100));
    };
    // Once the reward is on disk (one acknowledged in the last milliseconds before a SIGKILL may
    // not have left the process: the README says so).
    let recorded = |db: std::path::PathBuf, run: String| async move {
        let mut conn = open_db(&db).await;
        sqlx::query_scalar::<_, i64>(
            "SELECT COUNT(*) FROM feedback WHERE run_id = ? AND source = 'human'",
        )
        .bind(run)
        .fetch_one(&mut conn)
        .await
        .unwrap()
    };
    let t0 = Instant::now();
    while recorded(db.clone(), run.clone()).await < 1 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the reward is not recorded"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    study.kill();
    // Its services stop with it (SIGTERM from the kernel: the recorder commits what it has and
    // lets the file go); a study opened on a file still written is refused, with why.
    let t0 = Instant::now();
    while std::fs::File::open(&db).unwrap().try_lock().is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the old recorder holds the file"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let (study, port) = start_study(&file, &db, &[]);
    study.wait_for("sessions resumed", 1, Duration::from_secs(10));
    let s = state(port);
    assert!(
        s["ended"]
            .as_str()
            .is_some_and(|e| e.contains("stopped while the study was closed")),
        "{s}\n{}",
        study.log()
    );
    assert_eq!(s["next"], "/questions", "{s}");
    let (code, to) = http(port, "GET", &format!("/end?token={token}"), "");
    assert_eq!(
        (code, to.as_str()),
        (303, format!("/questions?token={token}").as_str()),
        "the questionnaire first"
    );
    let (code, to) = http(
        port,
        "POST",
        "/answers",
        &format!("token={token}&q_understood=4&q_negative_meant=undo+it"),
    );
    assert_eq!(code, 303, "{to}\n{}", study.log());
    let (code, page) = http(port, "GET", &format!("/end?token={token}"), "");
    assert_eq!(code, 200, "{page}");
    assert!(page.contains("TUT-7Q2X"), "{page}");
    let mut conn = open_db(&db).await;
    let t0 = Instant::now();
    let (status, reason) = loop {
        let (status, reason): (String, Option<String>) =
            sqlx::query_as("SELECT status, reason FROM runs WHERE run_id = ?")
                .bind(&run)
                .fetch_one(&mut conn)
                .await
                .unwrap();
        if status != "running" || t0.elapsed() > Duration::from_secs(10) {
            break (status, reason);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(status, "aborted", "{}", study.log());
    assert!(
        reason
            .as_deref()
            .is_some_and(|r| r.contains("while the study was closed")),
        "{reason:?}"
    );
    let (ended, code, answers): (Option<String>, Option<String>, i64) = sqlx::query_as(
        "SELECT ended, completion_code, (SELECT COUNT(*) FROM answers a WHERE a.run_id = p.run_id) \
         FROM participants p WHERE run_id = ?",
    )
    .bind(&run)
    .fetch_one(&mut conn)
    .await
    .unwrap();
    assert_eq!(
        (ended.as_deref(), code.as_deref(), answers),
        (Some("completed"), Some("TUT-7Q2X"), 2)
    );
    assert_eq!(
        recorded(db.clone(), run.clone()).await,
        1,
        "the reward kept"
    );
}

/// The pages under a flood of connections, on the experimenter's view of a database (the same
/// listener serves the study's pages): a request head trickled a byte a second is cut off (a
/// connection that trickles is not kept for ever: each byte used to restart the wait), and
/// beyond its share one address gets no more connections while the page still answers others.
#[test]
fn a_trickled_request_is_cut_off_and_one_address_cannot_take_every_connection() {
    use std::io::{Read, Write};
    let dir = scratch("flood-pages");
    simulated_db(&dir, "f", 1);
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let lab = Proc::start_in(&dir, &["lab", "--db", "f.db", "--listen", &listen]);
    lab.wait_for("experimenter's view", 1, Duration::from_secs(30));

    // A head that never ends, a byte a second: closed by the server (read gives 0 bytes, or an
    // error), not kept.
    let trickle = std::thread::spawn(move || {
        let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
        s.write_all(b"GET /lab HTTP/1.1\r\n").unwrap();
        let mut buf = [0u8; 256];
        for i in 0..120 {
            match s.read(&mut buf) {
                // Closed, or answered (a timeout's 408): either way the wait is over.
                Ok(_) => return Some(i),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(_) => return Some(i),
            }
            if s.write_all(format!("X-{i}: y\r\n").as_bytes()).is_err() {
                return Some(i);
            }
        }
        None
    });

    // One address holds connections open: beyond its share they are closed at once.
    let held: Vec<std::net::TcpStream> = (0..tutelage_gateway::listen::MAX_PER_ADDRESS + 8)
        .map(|_| std::net::TcpStream::connect(("127.0.0.1", port)).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    let closed = held
        .iter()
        .filter(|s| {
            let mut s = *s;
            s.set_read_timeout(Some(Duration::from_millis(200)))
                .unwrap();
            let mut buf = [0u8; 1];
            matches!(s.read(&mut buf), Ok(0))
        })
        .count();
    assert!(
        closed >= 8,
        "{closed} of {} connections from one address closed; at most {} may stay",
        held.len(),
        tutelage_gateway::listen::MAX_PER_ADDRESS
    );
    drop(held);
    std::thread::sleep(Duration::from_millis(300));
    let head = http_head(port, "/lab");
    assert!(
        head.starts_with("HTTP/1.1"),
        "the page no longer answers: {head}"
    );

    let cut = trickle.join().unwrap();
    assert!(
        cut.is_some(),
        "a head trickled for 120 s was never cut off\n{}",
        lab.log()
    );
}

/// The study as it ships holds placeholders (the consent text, the completion code): opened
/// as it is, it is refused with each one's line and what to change, and nothing starts; with
/// `--demo` it opens, and says that participants would see them.
#[test]
fn the_shipped_study_is_refused_for_its_placeholders_unless_tried_with_demo() {
    let dir = scratch("placeholders");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let shipped = root.join("deploy/experiments/study.toml");
    let db = dir.join("demo.db");
    let listen = format!("127.0.0.1:{}", free_port());
    let args = |demo: bool| {
        let mut a = vec![
            "study".to_owned(),
            shipped.display().to_string(),
            "--listen".into(),
            listen.clone(),
            "--connect".into(),
            free_endpoint(),
            "--db".into(),
            db.display().to_string(),
        ];
        if demo {
            a.push("--demo".into());
        }
        a
    };
    let refused = args(false);
    let (code, _, err) = tutelage_in(
        None,
        &refused.iter().map(String::as_str).collect::<Vec<_>>(),
    );
    assert_eq!(code, Some(1), "{err}");
    for said in [
        "is refused",
        "the consent text \"study/consent.txt\" is still the shipped placeholder",
        "completion_code is still the shipped placeholder (\"CHANGE-ME\")",
        "add --demo",
    ] {
        assert!(err.contains(said), "not said: {said:?}\n{err}");
    }
    assert!(!db.exists(), "something started");
    let demo = args(true);
    let mut study = Proc::start(&demo.iter().map(String::as_str).collect::<Vec<_>>());
    study.wait_for("open at http://", 1, Duration::from_secs(60));
    assert!(study.log().contains("--demo:"), "{}", study.log());
    assert!(study.terminate().success(), "{}", study.log());
}

/// A person teaches FrozenLake (a Gymnasium task) in a real browser, on a desktop and on a
/// 375×667 phone, through the study's flow: the page shows the task's own frame with the agent
/// marked, the frame changes as the agent moves, the reward buttons are on screen without
/// scrolling, and each reward pressed is recorded and credited to the action on screen.
#[tokio::test(flavor = "multi_thread")]
async fn a_participant_teaches_a_gymnasium_task_in_a_real_browser_on_a_desktop_and_a_phone() {
    let (study, port, db, shots) = browser_study("gym-browser", "lake", &gym_study());
    for (device, pid) in [("desktop", "PID-lake-1"), ("phone", "PID-lake-2")] {
        let seen = teach_a_gymnasium_task(&study, port, &shots, device, pid, &[]);
        let first = seen["first_frame"].as_str().unwrap();
        assert!(
            first.contains("<mark>")
                && first
                    .replace("<mark>", "")
                    .replace("</mark>", "")
                    .contains("SFFF\nFHFH\nFFFH\nHFFG"),
            "{device}: the lake's own frame, the agent marked: {seen}"
        );
        assert_eq!(
            seen["marked"], 1,
            "{device}: the agent's cell is marked: {seen}"
        );
        assert_eq!(seen["frame_changed"], true, "{device}: {seen}");
        assert_eq!(seen["frame_on_screen"], true, "{device}: {seen}");
        assert_eq!(seen["good_on_screen"], true, "{device}: {seen}");
        assert!(
            seen["score"].as_str().unwrap().contains("actions"),
            "{seen}"
        );
        let run = complete_run_of(&db, pid).await;
        let mut conn = open_db(&db).await;
        let rewards: Vec<(f64, i64, Option<i64>)> = sqlx::query_as(
            "SELECT f.reward, f.step, c.step FROM feedback f LEFT JOIN credits c ON c.run_id = f.run_id \
             AND c.source = f.source AND c.feedback_seq = f.seq \
             WHERE f.run_id = ? AND f.source = 'human' AND f.reward IS NOT NULL ORDER BY f.seq",
        )
        .bind(&run)
        .fetch_all(&mut conn)
        .await
        .unwrap();
        assert_eq!(rewards.len(), 2, "{device}: Good and Bad: {rewards:?}");
        // Each press carries the person's reaction time: how long after the step it answers
        // appeared on the page (the script presses within seconds of each step).
        let delays: Vec<Option<i64>> = sqlx::query_scalar(
            "SELECT delay_us FROM feedback WHERE run_id = ? AND source = 'human' AND reward IS NOT NULL ORDER BY seq",
        )
        .bind(&run)
        .fetch_all(&mut conn)
        .await
        .unwrap();
        assert!(
            delays
                .iter()
                .all(|d| d.is_some_and(|d| (0..60_000_000).contains(&d))),
            "{device}: reaction times recorded: {delays:?}"
        );
        // Pointing is offered only where the world declares objects: a Gymnasium task has none.
        assert_eq!(seen["pointed_text"], "", "{device}: {seen}");
        let pointed: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM feedback WHERE run_id = ? AND guidance IS NOT NULL",
        )
        .bind(&run)
        .fetch_one(&mut conn)
        .await
        .unwrap();
        assert_eq!(
            pointed, 0,
            "{device}: guidance sent in a world without objects"
        );
        assert!(
            rewards[0].0 > 0.0 && rewards[1].0 < 0.0,
            "{device}: {rewards:?}"
        );
        for ((_, shown, credited), pressed) in
            rewards.iter().zip([&seen["good_step"], &seen["bad_step"]])
        {
            let pressed = pressed.as_i64().unwrap();
            assert!(
                *shown == pressed || *shown == pressed + 1,
                "{device}: the reward answers the step on screen ({pressed}): {rewards:?}"
            );
            assert_eq!(
                *credited,
                Some(shown - 1),
                "{device}: credited to the action that led to the step on screen: {rewards:?}"
            );
        }
        // The experimenter's replay of the session shows the task's frames, rebuilt from the
        // recorded states, the agent marked at every step.
        let frames = replay_frames(&study, port, &run);
        assert!(
            frames.len() > 2 && frames.iter().all(|f| f.contains("<mark>")),
            "{frames:?}"
        );
        assert!(
            frames.windows(2).any(|w| w[0] != w[1]),
            "the frames follow the agent"
        );
    }
}

/// A participant teaches a MiniGrid task, which has no text frame, by its own pictures (its
/// `rgb_array` frames as PNG) in Chromium, on a desktop and a 375×667 phone: the picture is
/// drawn, follows the agent, fits the screen with the buttons; both rewards are recorded; the
/// experimenter's replay shows the pictures again, rebuilt from the recorded states.
#[tokio::test(flavor = "multi_thread")]
async fn a_participant_teaches_a_minigrid_task_by_its_pictures_on_a_desktop_and_a_phone() {
    let text = gymnasium_study(
        "gridstudy",
        "id = \"minigrid:MiniGrid-Empty-5x5-v0\", undo = \"left:right\"",
    );
    let (study, port, db, shots) = browser_study("grid-browser", "grid", &text);
    for (device, pid) in [("desktop", "PID-grid-1"), ("phone", "PID-grid-2")] {
        let seen = teach_a_gymnasium_task(&study, port, &shots, device, pid, &["picture"]);
        assert_eq!(
            seen["picture_width"], 160,
            "{device}: the task's own picture, five tiles of 32 pixels, decoded: {seen}"
        );
        for key in ["frame_changed", "frame_on_screen", "good_on_screen"] {
            assert_eq!(seen[key], true, "{device}: {key}: {seen}");
        }
        let run = complete_run_of(&db, pid).await;
        let mut conn = open_db(&db).await;
        let rewards: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM feedback WHERE run_id = ? AND source = 'human' AND reward IS NOT NULL",
        )
        .bind(&run)
        .fetch_one(&mut conn)
        .await
        .unwrap();
        assert_eq!(rewards, 2, "{device}: Good and Bad");
        let frames = replay_frames(&study, port, &run);
        assert!(
            frames.len() > 2
                && frames
                    .iter()
                    .all(|f| f.starts_with("<img class=\"picture\"")
                        && f.contains("data:image/png;base64,")),
            "{device}: the replay's frames are pictures: {}",
            frames.first().map_or("", |f| &f[..f.len().min(120)])
        );
        assert!(
            frames.windows(2).any(|w| w[0] != w[1]),
            "the pictures follow the agent"
        );
    }
}
