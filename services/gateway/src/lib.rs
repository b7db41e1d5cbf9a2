//! The web gateway: people teach running agents from a browser.
//!
//! It is the human side of the teacher service: a Zenoh participant that reads the
//! observations of the runs it serves and publishes people's feedback (rewards, guidance, the
//! end of training) as `Feedback` messages from a `human` source. The pages and their script
//! are embedded in the binary; the texts a participant reads are the lab's ([`flow`]). Two ways
//! to use it:
//!
//! - `tutelage study FILE --listen ADDR`: a participant opens the address (with their id from
//!   the recruitment platform in the link), reads the lab's consent text and agrees — the
//!   agreement is committed to the database before anything starts — reads the instructions,
//!   teaches a fresh run of a condition chosen by balanced randomization, sees how Sophie's
//!   test went, answers the questionnaire and gets the completion code. A token only they hold
//!   names their seat. A page that stops sending its heartbeat is a participant who left.
//! - `tutelage teach --run R --listen ADDR`: the teaching page for one run started elsewhere,
//!   for a remote teacher whose Zenoh user may only publish that run's feedback.
//!
//! The teaching page gets each observation pushed over a WebSocket (`/ws`) the moment it
//! arrives, and sends with each reward the step it was showing, so that the reward goes to the
//! action the person saw (credit rule `shown-action`).
//!
//! The files:
//!
//! - this one: the gateway's state (the runs it serves, by their participant's token and by
//!   run), the runs' views fed from the bus ([`Gateway::follow`]), feedback sent on a page's
//!   behalf, the routes, and the server;
//! - `study.rs`: a study's participants — balanced randomization, joining, beginning, their
//!   records, their seats given back when the study opens again, the end of their part;
//! - `watch.rs`: the seats' driver (the moment, what was heard of each run and who is live,
//!   handed to each seat; what it decides, done);
//! - `pages.rs`: the HTTP handlers and the WebSocket push;
//! - [`flow`] the study's texts and pages; [`view`] what a page is shown of a run; [`lab`] the
//!   experimenter's view; [`listen`] the pages' server loop.
//!
//! What is decided for a seat (when its run starts, when the participant has left or their time
//! is up, what a dead player means, how a session is carried on or given back) is
//! `tutelage_orchestrate::seats`, a state machine with no I/O tested on a virtual clock; the
//! files here hand it what happens and do what it says.

pub mod flow;
pub mod lab;
pub mod listen;
mod pages;
mod study;
pub mod view;
mod watch;
pub use listen::{bind, PageListener, IDLE};
pub use study::Study;
pub use tutelage_orchestrate::seats::{Seat, Stage};

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Form, Query, State};
use axum::http::StatusCode;
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use flow::Texts;
use rand::{Rng, SeedableRng};
use serde::Deserialize;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tutelage_bus::{Bus, BusError};
use tutelage_orchestrate::seats;
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::{
    codec, Feedback, FeedbackSource, ObjectId, Observation, ParticipantEvent, ParticipantRecord,
    RunId, Service,
};
use view::RunView;

const TEACH_PAGE: &str = include_str!("teach.html");
const KITCHEN_JS: &str = include_str!("kitchen.js");

/// The kitchen's drawing, shared by the teaching page and the replay.
pub(crate) async fn kitchen_js() -> Response {
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/javascript; charset=utf-8",
        )],
        KITCHEN_JS,
    )
        .into_response()
}

/// The gateway's shared state.
pub struct Gateway {
    pub bus: Bus,
    /// The runs served, by the SHA-256 of their participant's token (as the record keeps it, so
    /// that a restarted gateway serves the same links).
    runs: Mutex<HashMap<String, Arc<Mutex<RunView>>>>,
    /// The token of the one run a remote teacher's gateway serves.
    one_run: Mutex<Option<String>>,
    by_run: Mutex<HashMap<RunId, Arc<Mutex<RunView>>>>,
    study: Option<Mutex<Study>>,
    /// What a study's participant reads (with `study`).
    texts: Option<Texts>,
    /// A participant whose page has sent no heartbeat for this long has left: their run is
    /// stopped and recorded `abandoned`. `None`: never (a remote teacher's page).
    abandon_after: Option<Duration>,
    /// New participants: at most [`JOIN_RATE`] a second, in bursts of [`JOIN_BURST`].
    joins: Mutex<view::Bucket>,
    /// The WebSockets open on each participant's token (at most [`MAX_SOCKETS`]).
    sockets: Arc<Mutex<HashMap<String, usize>>>,
    /// The gateway's clock: the seats' moments are microseconds since this.
    epoch: Instant,
}

/// The most WebSockets open on one participant's token: a page and a reload or two; 1,000 on one
/// token were accepted and kept 129 KB each.
pub const MAX_SOCKETS: usize = 4;

/// How many participants may join a second, and at once: a lab's participants arrive minutes
/// apart; a script that opens runs in a loop is refused.
pub const JOIN_RATE: f64 = 1.0;
pub const JOIN_BURST: f64 = 5.0;

/// What a person says through a page (or the study, for them: the time limit ends training).
#[derive(Debug, Clone, Copy, Default, Deserialize)]
pub(crate) struct Said {
    #[serde(default)]
    pub reward: Option<f64>,
    #[serde(default)]
    pub guidance: Option<u8>,
    /// "Test Sophie": training ends (the page sends `test`).
    #[serde(default, rename = "test")]
    pub end_training: bool,
    /// The observation the page showed when the person pressed (the latest the gateway has when
    /// the page does not say).
    #[serde(default)]
    pub step: Option<u64>,
    /// How long after that observation appeared on the page the person pressed (ms): their
    /// reaction time, recorded in `feedback.delay_us`.
    #[serde(default)]
    pub delay_ms: Option<u32>,
}

/// How long the gateway waits for the recorder to commit a participant's record.
const RECORD_WAIT: Duration = Duration::from_secs(5);

#[derive(Debug, thiserror::Error)]
pub enum GatewayError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("listening on {0}: {1}")]
    Listen(String, std::io::Error),
}

pub(crate) fn token() -> String {
    let bytes: [u8; 16] = rand::thread_rng().gen();
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A page's answer: a status and a page in words a participant understands.
type Refusal = (StatusCode, String);

fn refused(code: StatusCode, title: &str, why: impl Into<String>) -> Refusal {
    (code, flow::refusal(title, &why.into()))
}

impl Gateway {
    /// A gateway for a study and what its participants read, or (`None`) for one remote
    /// teacher's run.
    pub fn new(
        bus: Bus,
        study: Option<(Study, Texts)>,
        abandon_after: Option<Duration>,
    ) -> Arc<Self> {
        let (study, texts) = study.unzip();
        Arc::new(Gateway {
            bus,
            runs: Mutex::default(),
            one_run: Mutex::default(),
            by_run: Mutex::default(),
            texts,
            study: study.map(Mutex::new),
            abandon_after,
            joins: Mutex::new(view::Bucket::new(JOIN_RATE, JOIN_BURST)),
            sockets: Arc::default(),
            epoch: Instant::now(),
        })
    }

    /// Now on the gateway's clock (µs), for the seats.
    fn now_us(&self) -> u64 {
        self.epoch.elapsed().as_micros() as u64
    }

    /// At most `rate` participants join a second, in bursts of five times as many.
    pub fn set_join_rate(&self, rate: f64) {
        *self.joins.lock().unwrap() = view::Bucket::new(rate, rate * JOIN_BURST / JOIN_RATE);
    }

    /// Serves `run` (started elsewhere) behind a new token, which is returned.
    pub fn serve_run(
        &self,
        run: RunId,
        environment: &tutelage_schemas::PluginSpec,
        wait_ms: u32,
        seat: Option<Seat>,
    ) -> Result<String, GatewayError> {
        let mut v =
            RunView::new(run.clone(), environment, wait_ms).map_err(|e| BusError::Config {
                key: "environment".into(),
                value: environment.name.clone(),
                error: e.to_string(),
            })?;
        v.seat = seat;
        let t = token();
        self.seat_view(&flow::sha256_hex(t.as_bytes()), v);
        if self.study.is_none() {
            *self.one_run.lock().unwrap() = Some(t.clone());
        }
        Ok(t)
    }

    /// Serves `v` behind the token whose hash is `token_sha256`.
    fn seat_view(&self, token_sha256: &str, v: RunView) {
        let run = v.run.clone();
        let view = Arc::new(Mutex::new(v));
        self.runs
            .lock()
            .unwrap()
            .insert(token_sha256.to_owned(), view.clone());
        self.by_run.lock().unwrap().insert(run, view);
    }

    fn view(&self, token: &str) -> Option<Arc<Mutex<RunView>>> {
        self.runs
            .lock()
            .unwrap()
            .get(&flow::sha256_hex(token.as_bytes()))
            .cloned()
    }

    fn view_of(&self, run: &RunId) -> Option<Arc<Mutex<RunView>>> {
        self.by_run.lock().unwrap().get(run).cloned()
    }

    fn view_or_refuse(&self, token: &str) -> Result<Arc<Mutex<RunView>>, Refusal> {
        self.view(token).ok_or_else(|| {
            refused(
                StatusCode::NOT_FOUND,
                "This link is not known",
                "This link does not belong to a session of this study (it may be from an earlier opening of the study). Please use the link you were given.",
            )
        })
    }

    /// Feedback from a page: `step` is the observation the page showed (the latest one the
    /// gateway has when the page does not say).
    async fn send(&self, token: &str, said: Said) -> Result<(), (StatusCode, String)> {
        let run = self
            .view(token)
            .ok_or((StatusCode::NOT_FOUND, "unknown token".to_owned()))?
            .lock()
            .unwrap()
            .run
            .clone();
        self.send_from(&run, said).await
    }

    /// What a person said about `run` as feedback on the bus, numbered on from the run's last.
    async fn send_from(&self, run: &RunId, said: Said) -> Result<(), (StatusCode, String)> {
        let Said {
            reward,
            guidance,
            end_training,
            step,
            delay_ms,
        } = said;
        let view = self
            .view_of(run)
            .ok_or((StatusCode::NOT_FOUND, "unknown run".to_owned()))?;
        if let Some(r) = reward {
            tutelage_schemas::validate::reward(r)
                .map_err(|e| (StatusCode::BAD_REQUEST, e.to_string()))?;
        }
        let f = {
            let mut v = view.lock().unwrap();
            if v.is_over() {
                return Err((StatusCode::CONFLICT, "the session is over".into()));
            }
            if guidance.is_some_and(|g| g as usize >= v.objects()) {
                return Err((StatusCode::BAD_REQUEST, "unknown object".into()));
            }
            let latest = v.step();
            let shown = step.unwrap_or(latest);
            if shown > latest || latest - shown > view::SHOWN_WINDOW {
                return Err((
                    StatusCode::BAD_REQUEST,
                    format!(
                        "step {shown} is not one the page can have shown (the latest is {latest})"
                    ),
                ));
            }
            if !v.bucket.take() {
                v.refused += 1;
                if v.refused.is_power_of_two() {
                    tracing::warn!(run = %v.run, refused = v.refused, "a page sends feedback faster than people do; refused");
                }
                v.changed();
                return Err((
                    StatusCode::TOO_MANY_REQUESTS,
                    format!(
                        "too many messages at once (at most {} a second): this one was not sent",
                        view::FEEDBACK_RATE
                    ),
                ));
            }
            v.seq += 1;
            Feedback {
                run: v.run.clone(),
                seq: v.seq,
                step: shown,
                reward,
                guidance: guidance.map(ObjectId),
                end_training,
                source: FeedbackSource::Human,
                sent_at_us: tutelage_bus::now_us(),
                // A page idle on one step for more than an hour says nothing of a reaction.
                delay_us: delay_ms
                    .map(|d| u64::from(d) * 1000)
                    .filter(|d| *d <= tutelage_schemas::validate::MAX_DELAY_US),
            }
        };
        tutelage_schemas::validate::Validate::validate(&f)
            .map_err(|e| (StatusCode::BAD_REQUEST, e.to_string()))?;
        self.bus
            .put(&keys::run(&f.run, Topic::Person), &f)
            .map_err(|e| (StatusCode::SERVICE_UNAVAILABLE, e.to_string()))?;
        view.lock().unwrap().count_sent(f);
        Ok(())
    }

    /// Follows the observations of the runs served, until the bus closes: of every run in a
    /// study, of its one run for a remote teacher (whose router allows no wider subscription).
    pub async fn follow(self: Arc<Self>) -> Result<(), BusError> {
        let key = match (&self.study, self.by_run.lock().unwrap().keys().next()) {
            (None, Some(run)) => keys::run(run, Topic::Obs),
            _ => keys::all_runs(Topic::Obs),
        };
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let _sub = self.bus.subscribe_into(&key, tx.clone()).await?;
        // A study also hears its runs' decisions (what a fresh learner would need) and their
        // strategy changes (after which it could not decide the same).
        let mut _steps = Vec::new();
        if self.study.is_some() {
            for topic in [Topic::Decision, Topic::Event] {
                _steps.push(
                    self.bus
                        .subscribe_into(&keys::all_runs(topic), tx.clone())
                        .await?,
                );
            }
        }
        while let Some(raw) = rx.recv().await {
            let Some(key) = keys::parse_run_key(&raw.key) else {
                continue;
            };
            let topic = key.topic;
            let Ok(run) = RunId::new(key.run) else {
                continue;
            };
            let Some(view) = self.view_of(&run) else {
                continue;
            };
            if topic == Topic::Decision {
                if let Some(d) = self.bus.decode::<tutelage_schemas::Decision>(&raw) {
                    view.lock().unwrap().decided(&d);
                }
                continue;
            }
            if topic == Topic::Event {
                if self
                    .bus
                    .decode::<tutelage_schemas::StrategyChanged>(&raw)
                    .is_some()
                {
                    view.lock().unwrap().strategy_changed = true;
                }
                continue;
            }
            if let Some(o) = self.bus.decode::<Observation>(&raw) {
                let mut v = view.lock().unwrap();
                v.observe(&o);
                if v.is_over() {
                    if let Some(seat) = v.seat.as_mut() {
                        seat.handle_finished();
                    }
                }
            }
        }
        Ok(())
    }

    pub fn router(self: Arc<Self>) -> Router {
        Router::new()
            .route("/", get(pages::index))
            .route("/declined", get(|| async { Html(flow::declined()) }))
            .route("/join", post(pages::join))
            .route("/instructions", get(pages::instructions))
            .route("/begin", post(pages::begin))
            .route("/teach", get(|| async { Html(TEACH_PAGE) }))
            .route("/kitchen.js", get(kitchen_js))
            .route("/questions", get(pages::questions))
            .route("/answers", post(pages::answers))
            .route("/end", get(pages::end))
            .route("/ws", get(pages::ws))
            .route("/api/state", get(pages::state))
            .route("/api/alive", get(pages::alive))
            .route("/api/feedback", post(pages::feedback))
            .route("/api/test", post(pages::test))
            .with_state(self)
    }

    /// The sessions served, as the experimenter's view lists them.
    pub fn live_sessions(&self) -> serde_json::Value {
        let views: Vec<Arc<Mutex<RunView>>> =
            self.by_run.lock().unwrap().values().cloned().collect();
        let mut out: Vec<serde_json::Value> =
            views.iter().map(|v| v.lock().unwrap().summary()).collect();
        out.sort_by(|a, b| a["run"].as_str().cmp(&b["run"].as_str()));
        serde_json::Value::Array(out)
    }
}

/// What every page and answer of the gateway says about itself: no `Referer` sent on from it
/// (the lab's key travels in its addresses), never shown inside another site's frame, its
/// types not guessed, and scripts, styles, images and connections only from the gateway itself.
/// The pages' own scripts and styles are inline, hence `'unsafe-inline'`; nothing else is.
const SAFE_HEADERS: [(&str, &str); 4] = [
    ("referrer-policy", "no-referrer"),
    ("x-frame-options", "DENY"),
    ("x-content-type-options", "nosniff"),
    (
        "content-security-policy",
        "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; \
         img-src 'self' data: blob:; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; \
         form-action 'self'",
    ),
];

/// `app` with [`SAFE_HEADERS`] on every response.
pub fn safe_headers(app: Router) -> Router {
    app.layer(axum::middleware::map_response(
        |mut r: Response| async move {
            for (name, value) in SAFE_HEADERS {
                r.headers_mut().insert(
                    axum::http::HeaderName::from_static(name),
                    axum::http::HeaderValue::from_static(value),
                );
            }
            r
        },
    ))
}

/// Serves the pages on a bound `listener` until `shutdown`, with the experimenter's view if
/// `lab` is given.
pub async fn serve(
    gateway: Arc<Gateway>,
    listener: PageListener,
    lab: Option<Arc<lab::Lab>>,
    limits: listen::Limits,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), GatewayError> {
    let listen = listener
        .local_addr()
        .map(|a| a.to_string())
        .unwrap_or_default();
    tracing::info!(%listen, "teaching page served");
    tokio::spawn(gateway.clone().follow());
    tokio::spawn(gateway.clone().watch_seats());
    let mut app = gateway.router();
    if let Some(lab) = lab {
        app = app.merge(lab.router());
    }
    let app = safe_headers(app);
    listen::serve(listener, app, limits, shutdown)
        .await
        .map_err(|e| GatewayError::Listen(listen, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The participant's pages answer as a browser would be answered, through the router alone
    /// (`tower`'s `oneshot`, no listener and no browser): the consent page renders the lab's
    /// text with the safe headers, a join without consent or without services starts nothing
    /// and says so, an unknown link is refused.
    #[tokio::test(flavor = "multi_thread")]
    async fn the_pages_answer_through_the_router_without_a_browser() {
        use axum::body::Body;
        use axum::http::Request;
        use tower::ServiceExt;
        let dir =
            std::env::temp_dir().join(format!("tutelage-gateway-pages-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("consent.txt"),
            "# Consent\nYou teach a robot. Write to <ethics@example.org> with questions.\n",
        )
        .unwrap();
        let text = "name = \"pages\"\nseed = 1\nteachers = 1\n[environment]\nname = \"kitchen\"\n\
                    [teacher]\nmodel = \"human\"\n[session]\nwait_ms = 500\n\
                    [study]\nconsent = \"consent.txt\"\nparticipant_param = \"PROLIFIC_PID\"\ncompletion_code = \"T-1\"\n\
                    [[condition]]\nname = \"undo\"\nstrategy = \"undo\"\n";
        let e = tutelage_schemas::experiment::Experiment::parse(text).unwrap();
        let texts = flow::Texts::load(e.study.as_ref().unwrap(), &dir).unwrap();
        let opts = tutelage_bus::BusConfig {
            listen: vec![tutelage_bus::free_loopback_endpoint().unwrap()],
            ..Default::default()
        };
        let bus = Bus::open(&opts, "gateway").await.unwrap();
        let g = Gateway::new(bus, Some((Study::new(e), texts)), None);
        let app = safe_headers(g.router());
        let ask = |method: &str, uri: &str, form: &str| {
            Request::builder()
                .method(method)
                .uri(uri)
                .header("content-type", "application/x-www-form-urlencoded")
                .body(Body::from(form.to_owned()))
                .unwrap()
        };
        let answer = |app: Router, req: Request<Body>| async move {
            let r = app.oneshot(req).await.unwrap();
            let (status, headers) = (r.status(), r.headers().clone());
            let body = axum::body::to_bytes(r.into_body(), 1 << 20).await.unwrap();
            (status, headers, String::from_utf8_lossy(&body).into_owned())
        };
        let (status, headers, page) =
            answer(app.clone(), ask("GET", "/?PROLIFIC_PID=p1", "")).await;
        assert_eq!(status, StatusCode::OK);
        assert!(
            page.contains("<a href=\"mailto:ethics@example.org\">"),
            "{page}"
        );
        assert_eq!(headers["referrer-policy"], "no-referrer");
        assert_eq!(headers["x-frame-options"], "DENY");
        let (status, _, page) = answer(app.clone(), ask("POST", "/join", "participant=p1")).await;
        assert_eq!(status, StatusCode::BAD_REQUEST);
        assert!(page.contains("nothing was started"), "{page}");
        let (status, _, page) = answer(
            app.clone(),
            ask("POST", "/join", "agree=yes&participant=p1"),
        )
        .await;
        assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE, "{page}");
        assert!(
            page.contains("no environment is running") && page.contains("Nothing was recorded"),
            "{page}"
        );
        let (status, _, page) = answer(app.clone(), ask("GET", "/end?token=nobody", "")).await;
        assert_eq!(status, StatusCode::NOT_FOUND);
        assert!(page.contains("This link is not known"), "{page}");
        let (status, _, _) = answer(app, ask("GET", "/api/state?token=nobody", "")).await;
        assert_eq!(status, StatusCode::NOT_FOUND);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
