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
//! The files: this one holds the gateway's state, its watches and its handlers, which ask
//! `tutelage_orchestrate::seats` what to do for a participant's seat (when their run starts,
//! when they have left or their time is up, what a dead player means, how their session is
//! carried on or given back: no I/O there, tested on made-up moments) and do it; [`flow`] the study's texts and pages; [`view`] what a page is shown of a run; [`lab`] the
//! experimenter's view; [`listen`] the pages' server loop.

pub mod flow;
pub mod lab;
pub mod listen;
pub mod view;
pub use listen::{bind, PageListener, IDLE};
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

/// A study: the experiment whose conditions participants are assigned to.
pub struct Study {
    pub experiment: tutelage_schemas::experiment::Experiment,
    /// Participants per condition so far.
    counts: HashMap<String, u32>,
    rng: rand_chacha::ChaCha8Rng,
    next: u32,
    /// When the study was opened (seconds since 1970): part of every participant's run id, so
    /// that a study restarted on the same database never reuses an id.
    opened: u64,
}

impl Study {
    pub fn new(experiment: tutelage_schemas::experiment::Experiment) -> Self {
        let rng = rand_chacha::ChaCha8Rng::seed_from_u64(tutelage_schemas::seed::derive(
            experiment.seed,
            "study",
        ));
        Study {
            experiment,
            counts: HashMap::new(),
            rng,
            next: 0,
            opened: tutelage_bus::now_us() / 1_000_000,
        }
    }

    /// Balanced randomization: a condition among those with the fewest participants so far.
    pub fn assign(&mut self) -> (String, u32) {
        let names: Vec<String> = self
            .experiment
            .conditions
            .iter()
            .map(|c| c.name.clone())
            .collect();
        let open = seats::least_filled(&names, &self.counts);
        let pick = open[self.rng.gen_range(0..open.len())].to_owned();
        *self.counts.entry(pick.clone()).or_default() += 1;
        self.next += 1;
        (pick, self.next - 1)
    }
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

/// How long a person's session waits for a fresh environment or learner after its own died
/// (`tutelage up` starts one again within a second).
const RESUME_WAIT: Duration = Duration::from_secs(20);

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

/// Why a recorder did not commit a participant's record.
enum Asked {
    /// It answered that it will not (it says why): asking another would not help.
    Refused(String),
    /// Nothing answered: it is gone, or stuck.
    Absent(String),
}

/// What the heartbeat watch decided for one seat, done once its lock is released.
enum Due {
    /// The run, the abort of the attempt that plays (if one does), why.
    Abandon(RunId, Option<tutelage_schemas::ControlMsg>, String),
    TimeUp(RunId, u64),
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

    /// Every second until the bus closes: participants who left (no heartbeat for
    /// `abandon_after`) are recorded `abandoned` and their run, if it plays, is stopped with
    /// the reason; a participant whose study's time limit has passed has their training ended.
    pub async fn watch_seats(self: Arc<Self>) -> Result<(), BusError> {
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        let time_limit = self
            .texts
            .as_ref()
            .and_then(|t| t.flow.time_limit_s)
            .map(|s| Duration::from_secs(s.into()));
        let watch = seats::Watch {
            abandon_after: self.abandon_after,
            time_limit,
        };
        loop {
            tick.tick().await;
            let views: Vec<Arc<Mutex<RunView>>> =
                self.by_run.lock().unwrap().values().cloned().collect();
            let mut due = Vec::new();
            for view in views {
                let mut v = view.lock().unwrap();
                let (since_heartbeat, session_over, step) =
                    (v.seen.elapsed(), v.is_over(), v.step());
                let (training, time_up) = (v.in_training(), v.time_up);
                let run = v.run.clone();
                let Some(seat) = v.seat.as_mut() else {
                    continue;
                };
                let now = seats::SeatNow {
                    stage: seat.stage,
                    since_heartbeat,
                    teaching_for: seat.teaching_for(self.now_us()),
                    session_over,
                    training,
                    time_up,
                    attempt: seat.attempt,
                    step,
                };
                match watch.judge(&now) {
                    Some(seats::Verdict::Abandoned { playing, reason }) => {
                        seat.stage = Stage::Done;
                        let abort = playing.map(|a| seat.abandon(a, reason.clone()));
                        v.ended = Some(reason.clone());
                        v.changed();
                        due.push(Due::Abandon(run, abort, reason));
                    }
                    Some(seats::Verdict::TimeUp { step }) => {
                        v.time_up = true;
                        v.changed();
                        due.push(Due::TimeUp(run, step));
                    }
                    None => {}
                }
            }
            for d in due {
                match d {
                    Due::Abandon(run, abort, reason) => {
                        tracing::warn!(run = %run, reason = %reason, "participant left");
                        if let Some(msg) = abort {
                            self.bus.put(&keys::run(&run, Topic::Control), &msg)?;
                        }
                        let ended = ParticipantEvent::Ended {
                            how: "abandoned".into(),
                            completion_code: None,
                        };
                        if let Err(e) = self.record(&run, ended).await {
                            tracing::error!(run = %run, "recording that the participant left: {e}");
                        }
                    }
                    Due::TimeUp(run, step) => {
                        tracing::info!(run = %run, step, "the study's time limit: training ends");
                        if let Err((_, e)) =
                            self.send_from(&run, None, None, true, Some(step)).await
                        {
                            tracing::error!(run = %run, "ending training at the time limit: {e}");
                        }
                        if let Err(e) = self.record(&run, ParticipantEvent::TimeUp).await {
                            tracing::error!(run = %run, "recording the time limit: {e}");
                        }
                    }
                }
            }
        }
    }

    /// Watches the liveliness of the instances that play the study's runs, until the bus
    /// closes. When a participant's environment, learner or recorder dies, their attempt is
    /// aborted and the session carried on by fresh instances ([`Gateway::carry_on`]); the page
    /// says it is reconnecting meanwhile. A recorder that dies once the session is over, before
    /// the participant moved on, is replaced too: the run's record may not be committed yet,
    /// and the fresh recorder gets it whole from the replayed attempt (or answers that it is
    /// recorded). When no fresh instance comes, the run is aborted with the reason, the page
    /// says so, and the participant goes on to the questionnaire and their completion code.
    pub async fn watch_players(self: Arc<Self>) -> Result<(), BusError> {
        if self.study.is_none() {
            return Ok(());
        }
        let (_alive, mut presence) = self.bus.presence(false).await?;
        while let Some((service, instance, alive)) = presence.recv().await {
            if alive {
                continue;
            }
            let views: Vec<Arc<Mutex<RunView>>> =
                self.by_run.lock().unwrap().values().cloned().collect();
            for view in views {
                let mut v = view.lock().unwrap();
                // Played to its end: only its record may still be missing (the recorder's).
                let finished = v.is_over() && v.ended.is_none();
                let stopped = v.ended.is_some();
                let Some(lost) = v
                    .seat
                    .as_ref()
                    .and_then(|seat| seat.lost(service, &instance, finished, stopped))
                else {
                    continue;
                };
                let (run, reason) = (v.run.clone(), lost.reason);
                tracing::error!(run = %run, reason = %reason, "a participant's run lost a player");
                self.bus
                    .put(&keys::run(&run, Topic::Control), &lost.abort)?;
                if lost.reconnecting {
                    v.reconnecting = true;
                    v.changed();
                }
                drop(v);
                tokio::spawn(
                    self.clone()
                        .carry_on(view, service, instance.clone(), reason),
                );
            }
        }
        Ok(())
    }

    /// Carries a person's session on after its `service` instance `dead` died: once a fresh
    /// instance is live (within [`RESUME_WAIT`]), the next attempt starts on it from the same
    /// seed with what the learner's decisions took ([`RunView::resume`]), and replays the
    /// session up to where the person is: the same decisions at the same times, so the same
    /// rows. Then the session goes on with the person. Without a fresh instance, or without
    /// every decision heard, the run stays aborted ([`Gateway::stop_for_fault`]).
    async fn carry_on(
        self: Arc<Self>,
        view: Arc<Mutex<RunView>>,
        service: Service,
        dead: String,
        reason: String,
    ) {
        let deadline = Instant::now() + RESUME_WAIT;
        let fresh = loop {
            let found = tutelage_bus::discover(&self.bus.session, Duration::from_millis(500))
                .await
                .unwrap_or_default();
            if let Some(i) = found
                .get(&service)
                .and_then(|all| all.iter().find(|i| **i != dead))
            {
                break Some(i.clone());
            }
            if Instant::now() >= deadline {
                break None;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        };
        let (run, attempt) = {
            let mut v = view.lock().unwrap();
            let resume = v.resume();
            let Some(seat) = v.seat.as_mut() else {
                return;
            };
            let replayed = resume.as_ref().map_or(0, |r| r.decided_us.len());
            let msg = match seat.carry_on(service, fresh, resume, &reason) {
                Ok(msg) => msg,
                Err(why) => {
                    drop(v);
                    tracing::error!(run = %view.lock().unwrap().run, "a participant's session not carried on: {why}");
                    self.stop_for_fault(&view, &why);
                    return;
                }
            };
            let (run, attempt) = (seat.spec.run.clone(), seat.attempt);
            let instance = seat.assignment[&service].clone();
            if let Err(e) = self.bus.put(&keys::run(&run, Topic::Control), &msg) {
                drop(v);
                self.stop_for_fault(&view, &format!("{reason}, and the new start failed: {e}"));
                return;
            }
            tracing::info!(run = %run, attempt, replayed, fresh = %instance, "a participant's session carried on by a fresh {}", service.as_str());
            (run, attempt)
        };
        // The new attempt must reach where the person is; a session still reconnecting after
        // [`RESUME_WAIT`] is ended, not left hanging.
        let deadline = Instant::now() + RESUME_WAIT;
        while Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(200)).await;
            let v = view.lock().unwrap();
            // Back; over; or carried on again (another death): not this watch's to end.
            let later = v.seat.as_ref().is_some_and(|s| s.attempt != attempt);
            if !v.reconnecting || v.is_over() || later {
                return;
            }
        }
        let Some((msg, why)) = view
            .lock()
            .unwrap()
            .seat
            .as_ref()
            .map(|seat| seat.not_back(service, &reason))
        else {
            return;
        };
        tracing::error!(run = %run, attempt, "{why}");
        let _ = self.bus.put(&keys::run(&run, Topic::Control), &msg);
        self.stop_for_fault(&view, &why);
    }

    /// Ends a participant's session for a fault: the page says so, and they go on to the
    /// questionnaire and the code.
    fn stop_for_fault(&self, view: &Mutex<RunView>, reason: &str) {
        let mut v = view.lock().unwrap();
        if let Some(seat) = v.seat.as_mut() {
            seat.stage = Stage::After;
        }
        v.ended = Some(format!(
            "Sophie's program stopped ({reason}), so this session cannot go on. Thank you: please continue."
        ));
        v.stopped_by_fault = true;
        v.reconnecting = false;
        v.changed();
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

    /// Commits a participant's event in the database of the recorder that records their run:
    /// `Ok` once it is committed. When that recorder is gone (it died; a study opened again
    /// finds another), the event goes to a live recorder, which becomes the seat's; one that
    /// writes another database refuses it (it holds no consent of the run), so nothing is
    /// recorded in the wrong file. It waits up to [`RESUME_WAIT`] for a recorder to come
    /// (`tutelage up` starts one again within a second).
    async fn record(&self, run: &RunId, event: ParticipantEvent) -> Result<(), String> {
        let view = self.view_of(run).ok_or("no such participant")?;
        let (study, condition, mut recorder) = {
            let v = view.lock().unwrap();
            let seat = v.seat.as_ref().ok_or("not a study's participant")?;
            (
                seat.spec.experiment.clone(),
                seat.spec.condition.clone(),
                seat.recorder().to_owned(),
            )
        };
        let record = ParticipantRecord {
            run: run.clone(),
            study,
            condition,
            event,
            at_us: tutelage_bus::now_us(),
        };
        let deadline = Instant::now() + RESUME_WAIT;
        let mut gone = Vec::new();
        loop {
            match self.ask_recorder(&recorder, &record).await {
                Ok(()) => break,
                Err(Asked::Refused(why)) => return Err(why),
                Err(Asked::Absent(why)) => {
                    gone.push(recorder.clone());
                    let next = loop {
                        let found =
                            tutelage_bus::discover(&self.bus.session, Duration::from_millis(300))
                                .await
                                .unwrap_or_default();
                        let live = found.get(&Service::Recorder).into_iter().flatten();
                        if let Some(i) = live.into_iter().find(|i| !gone.contains(i)) {
                            break Some(i.clone());
                        }
                        if Instant::now() >= deadline {
                            break None;
                        }
                        tokio::time::sleep(Duration::from_millis(200)).await;
                    };
                    let Some(next) = next else {
                        return Err(why);
                    };
                    tracing::warn!(run = %run, gone = %recorder, to = %next, "the participant's recorder is gone ({why}): their record goes to a live one");
                    recorder = next;
                }
            }
        }
        let mut v = view.lock().unwrap();
        if let Some(seat) = v.seat.as_mut() {
            if seat.recorder() != recorder {
                seat.assignment.insert(Service::Recorder, recorder);
            }
        }
        Ok(())
    }

    /// Asks `recorder` to commit `record`.
    async fn ask_recorder(&self, recorder: &str, record: &ParticipantRecord) -> Result<(), Asked> {
        let asked = std::time::Instant::now();
        let replies = self
            .bus
            .session
            .get(keys::participant_query(recorder, &record.run))
            .payload(codec::encode(record))
            .timeout(RECORD_WAIT)
            .await
            .map_err(|e| Asked::Absent(e.to_string()))?;
        match replies.recv_async().await {
            Ok(reply) => match reply.result() {
                Ok(_) => Ok(()),
                Err(e) => Err(Asked::Refused(format!(
                    "the recorder refused it: {}",
                    e.payload().try_to_string().unwrap_or_default()
                ))),
            },
            // The query ends at once when nobody on the bus answers that key.
            Err(_) if asked.elapsed() < RECORD_WAIT => Err(Asked::Absent(format!(
                "the study's recorder ({recorder}) is not on the bus (nothing answered; it may have died)"
            ))),
            Err(_) => Err(Asked::Absent(format!(
                "the study's recorder ({recorder}) did not answer within {} s",
                RECORD_WAIT.as_secs()
            ))),
        }
    }

    /// A participant agreed (`agree`) with their id from the link: their consent is committed,
    /// a seat and a condition are theirs; their token. Without agreement, nothing happens.
    async fn join(&self, agree: bool, participant: Option<String>) -> Result<String, Refusal> {
        let Some(study) = self.study.as_ref() else {
            return Err(refused(
                StatusCode::NOT_FOUND,
                "No study here",
                "This address serves no study.",
            ));
        };
        if !agree {
            return Err(refused(
                StatusCode::BAD_REQUEST,
                "Consent is needed",
                "You did not tick the box that says you agree to take part, so nothing was started and nothing was recorded. Go back to read the text and tick the box if you agree.",
            ));
        }
        if participant
            .as_ref()
            .is_some_and(|p| p.len() > tutelage_schemas::validate::MAX_PARTICIPANT_ID)
        {
            return Err(refused(StatusCode::BAD_REQUEST, "The link is not right", "The participant id in this link is too long. Please use the link the study gave you."));
        }
        if !self.joins.lock().unwrap().take() {
            tracing::warn!("participants join faster than people do; refused");
            return Err(refused(StatusCode::TOO_MANY_REQUESTS, "Please wait a moment", format!(
                "Too many people are starting at once (at most {JOIN_BURST} together, then {JOIN_RATE} a second): please try again in a moment."
            )));
        }
        let unavailable = |e: String| {
            refused(StatusCode::SERVICE_UNAVAILABLE, "The study cannot start now", format!("The study cannot start at the moment ({e}). Nothing was recorded. Please tell the experimenter."))
        };
        let (spec, consent_sha256) = {
            let mut s = study.lock().unwrap();
            let (condition, n) = s.assign();
            let e = &s.experiment;
            let c = e
                .conditions
                .iter()
                .find(|c| c.name == condition)
                .expect("assigned a condition of the study");
            let spec = e
                .participant_spec(c, n, s.opened)
                .map_err(|e| unavailable(format!("the participant's run id: {e}")))?;
            let texts = self.texts.as_ref().expect("a study has its texts");
            (spec, texts.consent_sha256.clone())
        };
        let condition = spec.condition.clone();
        let uncount = || {
            if let Some(n) = study.lock().unwrap().counts.get_mut(condition.as_str()) {
                *n = n.saturating_sub(1);
            }
        };
        let found = match tutelage_bus::discover(&self.bus.session, Duration::from_secs(1)).await {
            Ok(f) => f,
            Err(e) => {
                uncount();
                return Err(unavailable(e.to_string()));
            }
        };
        // Every service that plays a person's run must be up (the teacher is the person).
        let mut assignment = HashMap::new();
        for &s in spec.participants() {
            let Some(instance) = found.get(&s).and_then(|v| v.first().cloned()) else {
                uncount();
                return Err(unavailable(format!("no {} is running", s.as_str())));
            };
            assignment.insert(s, instance);
        }
        let run = spec.run.clone();
        let wait_ms = spec.protocol.pacing.wait_ms();
        let environment = spec.environment.clone();
        let seat = Seat::new(spec, assignment);
        let t = self
            .serve_run(run.clone(), &environment, wait_ms, Some(seat))
            .map_err(|e| unavailable(e.to_string()))?;
        let token_sha256 = flow::sha256_hex(t.as_bytes());
        let consented = ParticipantEvent::Consented {
            participant,
            consent_sha256,
            token_sha256: token_sha256.clone(),
        };
        if let Err(e) = self.record(&run, consented).await {
            self.runs.lock().unwrap().remove(&token_sha256);
            self.by_run.lock().unwrap().remove(&run);
            // Not a participant: the balance counts only those who are.
            uncount();
            return Err(unavailable(format!(
                "the consent could not be recorded: {e}"
            )));
        }
        tracing::info!(run = %run, "participant consented");
        Ok(t)
    }

    /// A study opened again on its database: every participant whose part is not over gets
    /// their seat back behind the same link (the record keeps the hash of each link's secret),
    /// with the run's feedback numbered on from the last recorded; balanced randomization goes
    /// on from the participants recorded. Returns how many seats were restored.
    pub async fn restore(&self, db: &std::path::Path) -> Result<usize, String> {
        let Some(study) = self.study.as_ref() else {
            return Ok(0);
        };
        if !db.exists() {
            return Ok(0);
        }
        let mut conn = tutelage_store::open_read_only(db)
            .await
            .map_err(|e| e.to_string())?;
        let name = study.lock().unwrap().experiment.name.clone();
        let sql = |e: tutelage_store::StoreError| e.to_string();
        let counts = tutelage_store::condition_counts(&mut conn, &name)
            .await
            .map_err(sql)?;
        let open = tutelage_store::open_seats(&mut conn, &name)
            .await
            .map_err(sql)?;
        let found = tutelage_bus::discover(&self.bus.session, Duration::from_secs(1))
            .await
            .map_err(|e| e.to_string())?;
        let live = |s: Service| found.get(&s).cloned().unwrap_or_default();
        {
            let mut s = study.lock().unwrap();
            for (c, n) in &counts {
                s.counts.insert(c.clone(), *n as u32);
            }
        }
        let mut restored = 0;
        for seat in open {
            let tutelage_store::OpenSeat {
                run_id: run,
                token_sha256,
                status,
                environment_instance: environment,
                learner_instance: learner,
                recorder_instance: recorder,
                attempt,
                last_seq,
                answers: answered,
            } = seat;
            let spec = {
                let s = study.lock().unwrap();
                let e = &s.experiment;
                // The spec its join built, from the run id's condition, number and opening.
                let spec = e
                    .parse_participant_run_id(&run)
                    .and_then(|(c, n, opened)| e.participant_spec(c, n, opened).ok());
                let Some(spec) = spec else {
                    tracing::warn!(run = %run, "a participant's run id of another shape: not resumed");
                    continue;
                };
                spec
            };
            let run_id = spec.run.clone();
            let recorded = |s: Service| match s {
                Service::Environment => environment.clone(),
                Service::Learner => learner.clone(),
                Service::Recorder => recorder.clone(),
                _ => None,
            };
            let given = match Seat::restore(
                spec,
                status.as_deref(),
                attempt.map(|a| a as u32),
                answered > 0,
                recorded,
                live,
                self.now_us(),
            ) {
                Ok(r) => r,
                Err(why) => {
                    tracing::warn!(run = %run_id, "a participant's seat not given back: {why}");
                    continue;
                }
            };
            let seat = given.seat;
            let mut v = RunView::new(
                seat.spec.run.clone(),
                &seat.spec.environment,
                seat.spec.protocol.pacing.wait_ms(),
            )
            .map_err(|e| e.to_string())?;
            v.seq = last_seq.unwrap_or(0) as u64;
            if let Some((msg, reason)) = given.aborted {
                // Nobody plays the run any more and this gateway did not hear its decisions, so
                // it cannot be rebuilt: it is aborted (recorded by the live recorder), and the
                // participant goes on to the questionnaire and their code.
                tracing::warn!(run = %run_id, reason = %reason, "a participant's run lost its services: aborted");
                self.bus
                    .put(&keys::run(&run_id, Topic::Control), &msg)
                    .map_err(|e| e.to_string())?;
                v.ended = Some(format!(
                    "Sophie's program stopped ({reason}), so this session cannot go on. Thank you: please continue."
                ));
                v.stopped_by_fault = true;
            }
            v.seat = Some(seat);
            self.seat_view(&token_sha256, v);
            restored += 1;
        }
        Ok(restored)
    }

    /// The participant has read the instructions: their run starts (once, however often they
    /// press).
    fn begin(&self, token: &str) -> Result<(), Refusal> {
        let view = self.view_or_refuse(token)?;
        let mut v = view.lock().unwrap();
        let v = &mut *v;
        let Some(seat) = v.seat.as_mut() else {
            return Ok(());
        };
        let mut began = seat.clone();
        let Some(msg) = began.begin(self.now_us()) else {
            return Ok(());
        };
        self.bus
            .put(&keys::run(&seat.spec.run, Topic::Control), &msg)
            .map_err(|e| {
                refused(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "The study cannot start now",
                    e.to_string(),
                )
            })?;
        // Begun only once its start is sent: a start the bus refused can be pressed again.
        *seat = began;
        v.seen = Instant::now();
        tracing::info!(run = %seat.spec.run, condition = %seat.spec.condition, "participant began");
        Ok(())
    }

    /// Feedback from a page: `step` is the observation the page showed (the latest one the
    /// gateway has when the page does not say).
    async fn send(
        &self,
        token: &str,
        reward: Option<f64>,
        guidance: Option<u8>,
        end_training: bool,
        step: Option<u64>,
    ) -> Result<(), (StatusCode, String)> {
        let run = self
            .view(token)
            .ok_or((StatusCode::NOT_FOUND, "unknown token".to_owned()))?
            .lock()
            .unwrap()
            .run
            .clone();
        self.send_from(&run, reward, guidance, end_training, step)
            .await
    }

    async fn send_from(
        &self,
        run: &RunId,
        reward: Option<f64>,
        guidance: Option<u8>,
        end_training: bool,
        step: Option<u64>,
    ) -> Result<(), (StatusCode, String)> {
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
                delay_us: None,
            }
        };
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
                    if let Some(seat) = v.seat.as_mut().filter(|s| s.stage == Stage::Teaching) {
                        seat.stage = Stage::After;
                    }
                }
            }
        }
        Ok(())
    }

    pub fn router(self: Arc<Self>) -> Router {
        Router::new()
            .route("/", get(index))
            .route("/declined", get(|| async { Html(flow::declined()) }))
            .route("/join", post(join))
            .route("/instructions", get(instructions))
            .route("/begin", post(begin))
            .route("/teach", get(|| async { Html(TEACH_PAGE) }))
            .route("/kitchen.js", get(kitchen_js))
            .route("/questions", get(questions))
            .route("/answers", post(answers))
            .route("/end", get(end))
            .route("/ws", get(ws))
            .route("/api/state", get(state))
            .route("/api/alive", get(alive))
            .route("/api/feedback", post(feedback))
            .route("/api/test", post(test))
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

    /// The participant's part is over: the end page, recorded as completed (once).
    async fn complete(&self, token: &str) -> Result<String, Refusal> {
        let texts = self.texts.as_ref().ok_or_else(|| {
            refused(
                StatusCode::NOT_FOUND,
                "No study here",
                "This address serves no study.",
            )
        })?;
        let view = self.view_or_refuse(token)?;
        let run = {
            let mut v = view.lock().unwrap();
            let run = v.run.clone();
            match v.seat.as_mut().map(|s| s.stage) {
                // Done once the completion is committed: until then a reload asks again.
                Some(Stage::After) => Some(run),
                Some(Stage::Done) if v.ended.is_some() && !v.stopped_by_fault => {
                    return Err(refused(StatusCode::CONFLICT, "This session was stopped", "Your session was stopped because its page was closed for too long. Please write to the experimenter named in the consent text."));
                }
                Some(Stage::Done) => None,
                _ => {
                    return Err(refused(
                        StatusCode::CONFLICT,
                        "Not yet",
                        "Sophie's session is not over yet: please go back to the teaching page.",
                    ))
                }
            }
        };
        if let Some(run) = run {
            let ended = ParticipantEvent::Ended {
                how: "completed".into(),
                completion_code: texts.flow.completion_code.clone(),
            };
            if let Err(e) = self.record(&run, ended).await {
                tracing::error!(run = %run, "recording the participant's completion: {e}");
                return Err(refused(StatusCode::SERVICE_UNAVAILABLE, "Your completion was not saved yet", format!("That you finished could not be saved just now ({e}). Nothing you did is lost: please reload this page in a minute to get your completion code.")));
            }
            if let Some(seat) = view.lock().unwrap().seat.as_mut() {
                seat.stage = Stage::Done;
            }
            tracing::info!(run = %run, "participant completed");
        }
        Ok(flow::end(texts))
    }
}

fn page_or_refusal(r: Result<String, Refusal>) -> Response {
    match r {
        Ok(html) => Html(html).into_response(),
        Err((code, html)) => (code, Html(html)).into_response(),
    }
}

async fn index(
    State(g): State<Arc<Gateway>>,
    Query(q): Query<HashMap<String, String>>,
) -> Response {
    if let Some(t) = &g.texts {
        let id = q.get(&t.flow.participant_param).map(String::as_str);
        Html(flow::consent(t, id)).into_response()
    } else {
        // A gateway for one run: the page of that run.
        match g.one_run.lock().unwrap().as_ref() {
            Some(t) => Redirect::to(&format!("/teach?token={t}")).into_response(),
            None => (StatusCode::NOT_FOUND, "no run is served here").into_response(),
        }
    }
}

#[derive(Deserialize)]
struct JoinForm {
    agree: Option<String>,
    participant: Option<String>,
}

async fn join(State(g): State<Arc<Gateway>>, body: axum::body::Bytes) -> Response {
    // A form (the consent page) or nothing at all (a script): without agreement, no run.
    let form: JoinForm = serde_urlencoded::from_bytes(&body).unwrap_or(JoinForm {
        agree: None,
        participant: None,
    });
    let agree = form.agree.as_deref() == Some("yes");
    let participant = form.participant.filter(|p| !p.is_empty());
    match g.join(agree, participant).await {
        Ok(t) => Redirect::to(&format!("/instructions?token={t}")).into_response(),
        Err((code, html)) => (code, Html(html)).into_response(),
    }
}

#[derive(Deserialize)]
struct TokenQuery {
    token: String,
}

async fn instructions(State(g): State<Arc<Gateway>>, Query(q): Query<TokenQuery>) -> Response {
    let r = g.view_or_refuse(&q.token).and_then(|_| {
        let t = g.texts.as_ref().ok_or_else(|| {
            refused(
                StatusCode::NOT_FOUND,
                "No study here",
                "This address serves no study.",
            )
        })?;
        Ok(flow::instructions(t, &q.token))
    });
    page_or_refusal(r)
}

async fn begin(State(g): State<Arc<Gateway>>, Form(q): Form<TokenQuery>) -> Response {
    match g.begin(&q.token) {
        Ok(()) => Redirect::to(&format!("/teach?token={}", q.token)).into_response(),
        Err((code, html)) => (code, Html(html)).into_response(),
    }
}

async fn questions(State(g): State<Arc<Gateway>>, Query(q): Query<TokenQuery>) -> Response {
    let Some(t) = g.texts.as_ref() else {
        return StatusCode::NOT_FOUND.into_response();
    };
    if t.flow.questions.is_empty() {
        return Redirect::to(&format!("/end?token={}", q.token)).into_response();
    }
    page_or_refusal(
        g.view_or_refuse(&q.token)
            .map(|_| flow::questions(t, &q.token, &[])),
    )
}

async fn answers(
    State(g): State<Arc<Gateway>>,
    Form(form): Form<HashMap<String, String>>,
) -> Response {
    let Some(t) = g.texts.as_ref() else {
        return StatusCode::NOT_FOUND.into_response();
    };
    let token = form.get("token").cloned().unwrap_or_default();
    let view = match g.view_or_refuse(&token) {
        Ok(v) => v,
        Err((code, html)) => return (code, Html(html)).into_response(),
    };
    let run = view.lock().unwrap().run.clone();
    match flow::check_answers(t, &form) {
        Err(missing) => (
            StatusCode::BAD_REQUEST,
            Html(flow::questions(t, &token, &missing)),
        )
            .into_response(),
        Ok(given) => {
            for (question, answer) in given {
                if let Err(e) = g
                    .record(&run, ParticipantEvent::Answered { question, answer })
                    .await
                {
                    tracing::error!(run = %run, "recording an answer: {e}");
                    return page_or_refusal(Err(refused(StatusCode::SERVICE_UNAVAILABLE, "Your answers were not saved", format!("Your answers could not be saved ({e}). Please press the browser's back button and send them again."))));
                }
            }
            if let Some(seat) = view.lock().unwrap().seat.as_mut() {
                seat.answered = true;
            }
            Redirect::to(&format!("/end?token={token}")).into_response()
        }
    }
}

async fn end(State(g): State<Arc<Gateway>>, Query(q): Query<TokenQuery>) -> Response {
    // The questionnaire comes before the code: a participant (or a script) who goes to the end
    // page with the questions unanswered is sent to them (the code was given after three
    // actions and no questionnaire, and the run counted).
    let questions = g
        .texts
        .as_ref()
        .is_some_and(|t| !t.flow.questions.is_empty());
    let unanswered = g.view(&q.token).is_some_and(|v| {
        v.lock()
            .unwrap()
            .seat
            .as_ref()
            .is_some_and(|s| s.stage == Stage::After && !s.answered)
    });
    if questions && unanswered {
        return Redirect::to(&format!("/questions?token={}", q.token)).into_response();
    }
    page_or_refusal(g.complete(&q.token).await)
}

async fn state(State(g): State<Arc<Gateway>>, Query(q): Query<TokenQuery>) -> Response {
    match g.view(&q.token) {
        Some(v) => {
            let mut v = v.lock().unwrap();
            v.seen = Instant::now();
            Json(v.json()).into_response()
        }
        None => (StatusCode::NOT_FOUND, "unknown token").into_response(),
    }
}

/// A page's heartbeat.
async fn alive(State(g): State<Arc<Gateway>>, Query(q): Query<TokenQuery>) -> Response {
    match g.view(&q.token) {
        Some(v) => {
            v.lock().unwrap().seen = Instant::now();
            StatusCode::NO_CONTENT.into_response()
        }
        None => (StatusCode::NOT_FOUND, "unknown token").into_response(),
    }
}

#[derive(Deserialize)]
struct FeedbackBody {
    token: String,
    reward: Option<f64>,
    guidance: Option<u8>,
    /// The observation the page showed when the person pressed.
    step: Option<u64>,
}

async fn feedback(State(g): State<Arc<Gateway>>, Json(b): Json<FeedbackBody>) -> Response {
    match g.send(&b.token, b.reward, b.guidance, false, b.step).await {
        Ok(()) => StatusCode::NO_CONTENT.into_response(),
        Err((code, e)) => (code, e).into_response(),
    }
}

#[derive(Deserialize)]
struct TestBody {
    token: String,
    step: Option<u64>,
}

async fn test(State(g): State<Arc<Gateway>>, Json(b): Json<TestBody>) -> Response {
    match g.send(&b.token, None, None, true, b.step).await {
        Ok(()) => StatusCode::NO_CONTENT.into_response(),
        Err((code, e)) => (code, e).into_response(),
    }
}

/// What a page sends over its WebSocket.
#[derive(Deserialize)]
struct FromPage {
    #[serde(default)]
    reward: Option<f64>,
    #[serde(default)]
    guidance: Option<u8>,
    #[serde(default)]
    test: bool,
    #[serde(default)]
    step: Option<u64>,
}

async fn ws(
    State(g): State<Arc<Gateway>>,
    Query(q): Query<TokenQuery>,
    upgrade: WebSocketUpgrade,
) -> Response {
    match g.view(&q.token) {
        Some(view) => {
            let Some(held) = SocketHeld::take(&g.sockets, &q.token) else {
                return listen::too_many("this page is already open in several windows: close one");
            };
            upgrade
                .max_message_size(4096)
                .on_upgrade(move |socket| async move {
                    push(g, q.token, view, socket).await;
                    drop(held);
                })
        }
        None => (StatusCode::NOT_FOUND, "unknown token").into_response(),
    }
}

/// One of a token's open WebSockets, counted while held.
struct SocketHeld(Arc<Mutex<HashMap<String, usize>>>, String);

impl SocketHeld {
    fn take(sockets: &Arc<Mutex<HashMap<String, usize>>>, token: &str) -> Option<SocketHeld> {
        let mut s = sockets.lock().unwrap();
        let n = s.entry(token.to_owned()).or_default();
        if *n >= MAX_SOCKETS {
            return None;
        }
        *n += 1;
        Some(SocketHeld(sockets.clone(), token.to_owned()))
    }
}

impl Drop for SocketHeld {
    fn drop(&mut self) {
        let mut s = self.0.lock().unwrap();
        if let Some(n) = s.get_mut(&self.1) {
            *n -= 1;
            if *n == 0 {
                s.remove(&self.1);
            }
        }
    }
}

/// One page's WebSocket: the state pushed at every change, the page's feedback taken. Every
/// message from the page (it sends one a second at least) is its heartbeat.
async fn push(g: Arc<Gateway>, token: String, view: Arc<Mutex<RunView>>, mut socket: WebSocket) {
    let mut changes = view.lock().unwrap().changes();
    changes.mark_changed();
    loop {
        tokio::select! {
            changed = changes.changed() => {
                if changed.is_err() {
                    break;
                }
                let json = view.lock().unwrap().json().to_string();
                if socket.send(Message::Text(json.into())).await.is_err() {
                    break;
                }
            }
            msg = socket.recv() => {
                let text = match msg {
                    Some(Ok(Message::Text(t))) => t,
                    Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Binary(_))) => continue,
                    _ => break,
                };
                view.lock().unwrap().seen = Instant::now();
                let Ok(m) = serde_json::from_str::<FromPage>(&text) else {
                    continue;
                };
                if m.reward.is_none() && m.guidance.is_none() && !m.test {
                    continue;
                }
                if let Err((_, e)) = g.send(&token, m.reward, m.guidance, m.test, m.step).await {
                    let refusal = serde_json::json!({ "refused": e }).to_string();
                    if socket.send(Message::Text(refusal.into())).await.is_err() {
                        break;
                    }
                }
            }
        }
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
    tokio::spawn(gateway.clone().watch_players());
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

    #[test]
    fn a_token_gets_at_most_its_share_of_websockets_and_a_closed_one_makes_room() {
        let sockets: Arc<Mutex<HashMap<String, usize>>> = Arc::default();
        let held: Vec<SocketHeld> = (0..MAX_SOCKETS)
            .map(|_| SocketHeld::take(&sockets, "tok").expect("within the share"))
            .collect();
        assert!(SocketHeld::take(&sockets, "tok").is_none(), "one too many");
        assert!(
            SocketHeld::take(&sockets, "other").is_some(),
            "another token's own"
        );
        drop(held);
        assert!(SocketHeld::take(&sockets, "tok").is_some());
        assert_eq!(
            sockets.lock().unwrap().len(),
            0,
            "nothing kept of closed sockets"
        );
    }
}
