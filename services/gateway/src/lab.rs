//! The experimenter's view: the study's live sessions, and the replay of any recorded session.
//!
//! Served by `tutelage study` beside the participants' pages (its address and key are printed
//! when the study opens) and on its own by `tutelage lab --db F`, for any database, human or
//! simulated sessions alike. Every request carries the key: the pages show participants' ids
//! and sessions, which only the lab may see. The replay reads the database read-only and draws
//! each recorded step with the teaching page's own kitchen, each reward shown at the action it
//! was credited to, with the step its teacher had on screen.

use super::view::kitchen;
use super::Gateway;
use axum::extract::{Query, State};
use axum::http::HeaderMap;
use axum::http::StatusCode;
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use tutelage_schemas::StateIndex;

const LAB_PAGE: &str = include_str!("lab.html");
const REPLAY_PAGE: &str = include_str!("replay.html");

/// The experimenter's view: its key, the database it reads, the live gateway it lists.
pub struct Lab {
    pub key: String,
    pub db: PathBuf,
    pub live: Option<Arc<Gateway>>,
}

impl Lab {
    pub fn new(db: PathBuf, live: Option<Arc<Gateway>>) -> Arc<Lab> {
        Arc::new(Lab {
            key: super::token(),
            db,
            live,
        })
    }

    /// The view's pages (the kitchen's script comes from the gateway's router, or from
    /// [`serve_alone`]).
    pub fn router(self: Arc<Self>) -> Router {
        Router::new()
            .route(
                "/lab",
                get(
                    |q: Query<KeyQuery>, h: HeaderMap, s: State<Arc<Lab>>| async move {
                        page(&s, &q, &h, "/lab", LAB_PAGE)
                    },
                ),
            )
            .route(
                "/lab/replay",
                get(
                    |q: Query<KeyQuery>, h: HeaderMap, s: State<Arc<Lab>>| async move {
                        page(&s, &q, &h, "/lab/replay", REPLAY_PAGE)
                    },
                ),
            )
            .route("/lab/api/live", get(live))
            .route("/lab/api/runs", get(runs))
            .route("/lab/api/replay", get(replay))
            .with_state(self)
    }
}

#[derive(Deserialize)]
struct KeyQuery {
    #[serde(default)]
    key: String,
    run: Option<String>,
}

/// Whether the key given is the lab's, in time that does not depend on where they differ (a
/// `!=` on the strings stops at the first differing byte, which a patient client can time):
/// the SHA-256 digests of both are compared in full.
fn key_matches(given: &str, expected: &str) -> bool {
    use sha2::{Digest, Sha256};
    let (a, b) = (Sha256::digest(given), Sha256::digest(expected));
    a.iter()
        .zip(b.iter())
        .fold(0u8, |acc, (x, y)| acc | (x ^ y))
        == 0
}

fn forbidden() -> Response {
    (
        StatusCode::FORBIDDEN,
        "the experimenter's view needs its key: the address `tutelage study` (or `tutelage lab`) printed",
    )
        .into_response()
}

/// The cookie that carries the lab's key after the first visit, so that the key is in no
/// address after it (addresses end up in histories, logs and screenshots).
const COOKIE: &str = "tutelage_lab";

/// The key a request gives: its `key` parameter, or else the lab's cookie.
fn given(q: &KeyQuery, headers: &HeaderMap) -> String {
    if !q.key.is_empty() {
        return q.key.clone();
    }
    headers
        .get_all(axum::http::header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .find_map(|c| {
            c.trim()
                .strip_prefix(COOKIE)?
                .strip_prefix('=')
                .map(str::to_owned)
        })
        .unwrap_or_default()
}

/// A page of the view. Reached with the key in its address (the one `tutelage study` printed),
/// it sets the key as a cookie (sent back to `/lab` only, never readable by the page's scripts)
/// and sends the browser to the same address without the key.
fn page(lab: &Lab, q: &KeyQuery, headers: &HeaderMap, path: &str, html: &'static str) -> Response {
    if !key_matches(&given(q, headers), &lab.key) {
        return forbidden();
    }
    if q.key.is_empty() {
        return Html(html).into_response();
    }
    let to = match &q.run {
        Some(run) => format!("{path}?run={}", url_escape(run)),
        None => path.to_owned(),
    };
    (
        StatusCode::SEE_OTHER,
        [
            (axum::http::header::LOCATION, to),
            (
                axum::http::header::SET_COOKIE,
                format!("{COOKIE}={}; Path=/lab; HttpOnly; SameSite=Strict", lab.key),
            ),
        ],
    )
        .into_response()
}

/// A run id in an address (run ids are `A-Z a-z 0-9 _ . -`; anything else is escaped).
fn url_escape(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'_' | b'.' | b'-' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// The study's live sessions: condition, where the participant is, progress, the last
/// feedback and the page's connection.
async fn live(State(lab): State<Arc<Lab>>, Query(q): Query<KeyQuery>, h: HeaderMap) -> Response {
    if !key_matches(&given(&q, &h), &lab.key) {
        return forbidden();
    }
    let Some(g) = &lab.live else {
        return Json(json!([])).into_response();
    };
    Json(g.live_sessions()).into_response()
}

async fn runs(State(lab): State<Arc<Lab>>, Query(q): Query<KeyQuery>, h: HeaderMap) -> Response {
    if !key_matches(&given(&q, &h), &lab.key) {
        return forbidden();
    }
    match recorded_runs(&lab).await {
        Ok(v) => Json(v).into_response(),
        Err(e) => (StatusCode::SERVICE_UNAVAILABLE, e).into_response(),
    }
}

async fn recorded_runs(lab: &Lab) -> Result<Value, String> {
    let mut conn = tutelage_store::open_read_only(&lab.db)
        .await
        .map_err(|e| e.to_string())?;
    let rows = tutelage_store::recorded_runs(&mut conn, 1000)
        .await
        .map_err(|e| e.to_string())?;
    Ok(Value::Array(
        rows.into_iter()
            .map(|r| {
                json!({
                    "run": r.run_id, "experiment": r.experiment, "condition": r.condition,
                    "teacher": r.teacher_model, "status": r.status,
                    "test_success": r.test_success.map(|s| s != 0), "test_actions": r.test_actions,
                    "steps": r.steps,
                })
            })
            .collect(),
    ))
}

async fn replay(State(lab): State<Arc<Lab>>, Query(q): Query<KeyQuery>, h: HeaderMap) -> Response {
    if !key_matches(&given(&q, &h), &lab.key) {
        return forbidden();
    }
    let Some(run) = q.run else {
        return (StatusCode::BAD_REQUEST, "name the run: ?run=RUN-ID").into_response();
    };
    match recorded_session(&lab, &run).await {
        Ok(Some(v)) => Json(v).into_response(),
        Ok(None) => (
            StatusCode::NOT_FOUND,
            format!("there is no run {run:?} in {}", lab.db.display()),
        )
            .into_response(),
        Err(e) => (StatusCode::SERVICE_UNAVAILABLE, e).into_response(),
    }
}

/// One recorded session, step by step: the kitchen before each decision, the action, its
/// outcome, and the rewards credited to it (with the step their teacher was shown).
async fn recorded_session(lab: &Lab, run: &str) -> Result<Option<Value>, String> {
    let mut conn = tutelage_store::open_read_only(&lab.db)
        .await
        .map_err(|e| e.to_string())?;
    let sql = |e: tutelage_store::StoreError| e.to_string();
    let Some(head) = tutelage_store::run_head(&mut conn, run)
        .await
        .map_err(sql)?
    else {
        return Ok(None);
    };
    let steps = tutelage_store::steps(&mut conn, run).await.map_err(sql)?;
    let credits = tutelage_store::credits(&mut conn, run).await.map_err(sql)?;
    let guidance: Vec<(i64, i64)> = tutelage_store::teaching(&mut conn, run)
        .await
        .map_err(sql)?
        .into_iter()
        .filter_map(|f| Some((f.shown?, f.guidance?)))
        .collect();
    let mut rewards: BTreeMap<i64, Vec<Value>> = BTreeMap::new();
    for c in credits {
        rewards.entry(c.step).or_default().push(
            json!({ "reward": c.reward, "shown": c.shown, "source": c.source, "seq": c.feedback_seq }),
        );
    }
    let objects = tutelage_environment::kitchen::OBJECTS;
    let kitchen_world = head.environment == "kitchen";
    // Another world is shown by its own frames (pictures or text), rebuilt from the recorded
    // states (when
    // its model can be made here: a Gymnasium task needs its Python package).
    let world = (!kitchen_world)
        .then(|| {
            let params = serde_json::from_str(&head.environment_params).ok()?;
            let spec = tutelage_schemas::spec::PluginSpec {
                name: head.environment.clone(),
                params,
            };
            tutelage_environment::make_model(&spec).ok()
        })
        .flatten();
    let frame = |s: i64| {
        world
            .as_ref()
            .map(|m| super::view::world_frame(&**m, StateIndex(s as u32)))
    };
    let steps: Vec<Value> = steps
        .into_iter()
        .map(|r| {
            let pointed: Vec<&str> = guidance
                .iter()
                .filter(|(s, _)| *s == r.step)
                .filter_map(|(_, g)| objects.get(*g as usize).copied())
                .collect();
            json!({
                "step": r.step, "phase": r.phase, "episode": r.episode,
                "kitchen": kitchen_world.then(|| kitchen(StateIndex(r.state as u32))),
                "after": r.next_state.filter(|_| kitchen_world).map(|n| kitchen(StateIndex(n as u32))),
                "frame": frame(r.state),
                "action": r.action_name, "outcome": r.outcome, "chosen_by": r.chosen_by,
                "rewards": rewards.remove(&r.step).unwrap_or_default(),
                "guidance": pointed,
            })
        })
        .collect();
    Ok(Some(json!({
        "run": run, "experiment": head.experiment, "condition": head.condition,
        "strategy": head.strategy, "teacher": head.teacher_model, "status": head.status,
        "test_success": head.test_success.map(|s| s != 0), "test_actions": head.test_actions,
        "drawn": kitchen_world, "steps": steps,
    })))
}

/// Serves the experimenter's view alone (`tutelage lab`) on a bound `listener`.
pub async fn serve_alone(
    lab: Arc<Lab>,
    listener: super::PageListener,
    limits: super::listen::Limits,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = super::safe_headers(lab.router().route("/kitchen.js", get(super::kitchen_js)));
    super::listen::serve(listener, app, limits, shutdown).await
}

#[cfg(test)]
mod tests {
    use super::key_matches;

    #[test]
    fn the_lab_key_matches_only_itself() {
        assert!(key_matches("s3cret-key", "s3cret-key"));
        assert!(!key_matches("s3cret-kez", "s3cret-key"));
        assert!(!key_matches("", "s3cret-key"));
        assert!(!key_matches("s3cret-key-and-more", "s3cret-key"));
    }
}
