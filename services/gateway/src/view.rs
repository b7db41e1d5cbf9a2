//! What the teaching page shows of a run: the latest observation, decoded into the kitchen's
//! terms (another world is shown by its own text frame, [`frame_html`]), the last action (the one a reward pressed now goes to), the rhythm of the actions,
//! each episode's outcome, and the test's result once it is over. Every change is announced
//! on a watch channel, which each open page's WebSocket follows.

use serde_json::{json, Value};
use std::sync::Arc;
use tutelage_environment::kitchen::{
    KitchenState, Place, BOWL_CONTENTS, LOC_NAMES, OBJECTS, TRAY_CONTENTS,
};
use tutelage_environment::{make_model, Model};
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{
    Decision, Feedback, Observation, Outcome, Resume, RunId, SessionStatus, Took,
};

pub struct RunView {
    pub run: RunId,
    /// The study participant's seat (`None` for a remote teacher's page).
    pub seat: Option<super::Seat>,
    /// The wait after each action (ms): when the next one comes.
    wait_ms: u32,
    /// Bumped at every change the page should see.
    version: tokio::sync::watch::Sender<u64>,
    model: Arc<dyn Model>,
    latest: Option<Observation>,
    last_action: Option<String>,
    episodes: Vec<(u32, &'static str)>,
    /// Sequence numbers of this gateway's feedback for the run.
    pub seq: u64,
    sent: u64,
    updated_us: u64,
    /// When this gateway last sent the run's teacher's feedback.
    last_feedback: Option<std::time::Instant>,
    /// When the page last asked for the state (its heartbeat: it asks several times a second).
    pub seen: std::time::Instant,
    /// Why the session was ended before it finished (the person left, a player died), if it was.
    pub ended: Option<String>,
    /// It was ended by a fault, not by the participant: they go on to the questionnaire.
    pub stopped_by_fault: bool,
    /// Its environment or learner died and fresh ones are rebuilding it: the page says so until
    /// the session goes past the step it showed.
    pub reconnecting: bool,
    /// The learner's decisions heard (study runs): when each was taken and the person's
    /// messages it took, by step — with [`RunView::sent_feedback`], what a fresh learner needs
    /// to take the same decisions again ([`RunView::resume`]).
    decided: std::collections::BTreeMap<u64, (u64, Vec<Took>)>,
    /// Every feedback message this gateway sent for the run.
    sent_feedback: Vec<Feedback>,
    /// Its strategy was changed while it played (`strategy set`): a replay from the decisions
    /// alone would not decide the same, so the session cannot be rebuilt.
    pub strategy_changed: bool,
    /// The participant's messages: at most [`FEEDBACK_RATE`] a second, in bursts of
    /// [`FEEDBACK_BURST`]; what is over is refused and counted.
    pub bucket: Bucket,
    pub refused: u64,
}

/// The most feedback messages a second a page may send (a person drags or clicks a few times
/// a second), and the largest burst.
pub const FEEDBACK_RATE: f64 = 10.0;
pub const FEEDBACK_BURST: f64 = 20.0;

/// How many steps behind the latest a page's "step I showed" may be: a page shows each
/// observation within milliseconds, so a reward about a step older than this is a page that
/// lags far behind (or a forgery), and is refused.
pub const SHOWN_WINDOW: u64 = 10;

/// A token bucket: `rate` tokens a second, up to `burst`. Hand-written rather than `governor`:
/// one counter per participant behind the view's own lock, no keyed store, no waiting.
#[derive(Debug, Clone)]
pub struct Bucket {
    tokens: f64,
    at: std::time::Instant,
    rate: f64,
    burst: f64,
}

impl Bucket {
    pub fn new(rate: f64, burst: f64) -> Self {
        Bucket {
            tokens: burst,
            at: std::time::Instant::now(),
            rate,
            burst,
        }
    }

    /// Takes a token if there is one.
    pub fn take(&mut self) -> bool {
        self.take_at(std::time::Instant::now())
    }

    fn take_at(&mut self, now: std::time::Instant) -> bool {
        let dt = now.saturating_duration_since(self.at).as_secs_f64();
        self.tokens = (self.tokens + dt * self.rate).min(self.burst);
        self.at = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

impl RunView {
    pub fn new(run: RunId, environment: &PluginSpec, wait_ms: u32) -> Result<Self, ParamError> {
        Ok(RunView {
            run,
            seat: None,
            wait_ms,
            version: tokio::sync::watch::channel(0).0,
            model: make_model(environment)?,
            latest: None,
            last_action: None,
            episodes: Vec::new(),
            seq: 0,
            sent: 0,
            updated_us: 0,
            seen: std::time::Instant::now(),
            last_feedback: None,
            ended: None,
            stopped_by_fault: false,
            reconnecting: false,
            decided: Default::default(),
            sent_feedback: Vec::new(),
            strategy_changed: false,
            bucket: Bucket::new(FEEDBACK_RATE, FEEDBACK_BURST),
            refused: 0,
        })
    }

    /// The study's time limit ended training.
    pub fn time_up(&self) -> bool {
        self.seat.as_ref().is_some_and(|s| s.time_up())
    }

    /// The page asked for the session (its heartbeat), at `now_us` on the gateway's clock.
    pub fn heard_from_page(&mut self, now_us: u64) {
        self.seen = std::time::Instant::now();
        if let Some(seat) = self.seat.as_mut() {
            seat.handle_heartbeat(now_us);
        }
    }

    /// The session was ended by a fault (`reason`): the page says so, and the participant goes
    /// on to the questionnaire and their code.
    pub fn stop_for_fault(&mut self, reason: &str) {
        self.ended = Some(format!(
            "Sophie's program stopped ({reason}), so this session cannot go on. Thank you: please continue."
        ));
        self.stopped_by_fault = true;
        self.reconnecting = false;
    }

    /// The run as its seat is told it.
    pub fn heard(&self) -> tutelage_orchestrate::seats::Heard {
        let finished = self.ended.is_none() && self.is_over();
        tutelage_orchestrate::seats::Heard {
            step: self.step(),
            training: self.in_training(),
            finished,
            stopped: self.ended.is_some(),
            reconnecting: self.reconnecting,
        }
    }

    /// Whether the session is over: the test finished, or it was ended.
    pub fn is_over(&self) -> bool {
        self.ended.is_some()
            || self
                .latest
                .as_ref()
                .is_some_and(|o| matches!(o.status, SessionStatus::Finished { .. }))
    }

    /// Where the page goes once the session is over: the study's questionnaire and end (not
    /// for a participant who left).
    fn next(&self) -> Option<&'static str> {
        let left = self.ended.is_some() && !self.stopped_by_fault;
        self.seat.as_ref().filter(|_| !left).map(|_| "/questions")
    }

    /// A receiver that wakes at every change of what the page shows.
    pub fn changes(&self) -> tokio::sync::watch::Receiver<u64> {
        self.version.subscribe()
    }

    /// Announces a change to every open page.
    pub fn changed(&self) {
        self.version.send_modify(|v| *v += 1);
    }

    /// Whether the run is in its training phase (started, not yet tested or over).
    pub fn in_training(&self) -> bool {
        !self.is_over()
            && self
                .latest
                .as_ref()
                .is_some_and(|o| o.phase == tutelage_schemas::Phase::Training)
    }

    pub fn objects(&self) -> usize {
        self.model.object_names().len()
    }

    /// The step of the latest observation (0 before any).
    pub fn step(&self) -> u64 {
        self.latest.as_ref().map_or(0, |o| o.step)
    }

    pub fn observe(&mut self, o: &Observation) {
        if self.latest.as_ref().is_some_and(|l| l.step >= o.step) {
            return;
        }
        if let Some(t) = o.transition {
            self.last_action = Some(self.model.action_name(t.action));
            if t.outcome.ends_episode() || matches!(o.status, SessionStatus::Finished { .. }) {
                let outcome = match t.outcome {
                    Outcome::Goal => "cake",
                    Outcome::Disaster => "disaster",
                    _ => "ended",
                };
                let ep = self.latest.as_ref().map_or(0, |l| l.episode);
                self.episodes.push((ep, outcome));
            }
        }
        self.latest = Some(o.clone());
        self.updated_us = tutelage_bus::now_us();
        self.reconnecting = false;
        self.changed();
    }

    /// A decision of the run's learner (a replayed one is the same again; a later one of a new
    /// attempt replaces what an earlier attempt said of its step).
    pub fn decided(&mut self, d: &Decision) {
        self.decided.insert(d.step, (d.decided_us, d.took.clone()));
    }

    /// What a fresh learner needs to carry the session on from where the person is: every
    /// decision heard, from step 0, none missing, and every message the person sent, with the
    /// decision that took it. `None` when it cannot be rebuilt exactly: a decision not heard,
    /// or a strategy changed while it played.
    pub fn resume(&self) -> Option<Resume> {
        let n = self.decided.len() as u64;
        if self.strategy_changed || !self.decided.keys().copied().eq(0..n) {
            return None;
        }
        let mut took = std::collections::HashMap::new();
        for (step, (_, t)) in &self.decided {
            for t in t {
                took.insert(t.seq, (t.received_us, *step));
            }
        }
        Some(Resume {
            decided_us: self.decided.values().map(|(t, _)| *t).collect(),
            feedback: self
                .sent_feedback
                .iter()
                .map(|f| match took.get(&f.seq) {
                    Some((received, step)) => (f.clone(), *received, Some(*step)),
                    None => (f.clone(), f.sent_at_us, None),
                })
                .collect(),
        })
    }

    /// Counts a feedback message this gateway sent for the run.
    pub fn count_sent(&mut self, f: Feedback) {
        self.sent_feedback.push(f);
        self.sent += 1;
        self.last_feedback = Some(std::time::Instant::now());
        self.changed();
    }

    pub fn json(&self) -> Value {
        let Some(o) = &self.latest else {
            return json!({
                "run": self.run.as_str(), "started": false, "objects": OBJECTS,
                "ended": self.ended, "wait_ms": self.wait_ms,
                "next": self.next(),
            });
        };
        let (finished, score) = match o.status {
            SessionStatus::Finished {
                test_success,
                test_actions,
            } => {
                // How the test episode ended: the cake, a disaster, or out of actions.
                let how = match o.transition.map(|t| t.outcome) {
                    _ if test_success => "cake",
                    Some(Outcome::Disaster) => "disaster",
                    _ => "out of actions",
                };
                (
                    true,
                    json!({ "success": test_success, "actions": test_actions, "how": how }),
                )
            }
            SessionStatus::Running => (false, Value::Null),
        };
        let next = self.next();
        let world = self.model.name();
        let render = self.model.render(o.state);
        let mut out = if world == "kitchen" {
            kitchen(o.state)
        } else {
            let mut m = serde_json::Map::new();
            m.insert(
                "frame".into(),
                Value::String(world_frame(&*self.model, o.state)),
            );
            m
        };
        out.extend(json!({
            "world": world,
            "run": self.run.as_str(),
            "started": true,
            "step": o.step,
            "phase": o.phase.as_str(),
            "episode": o.episode,
            "last_action": self.last_action,
            "episodes": self.episodes.iter().map(|(e, o)| json!({ "episode": e, "outcome": o })).collect::<Vec<_>>(),
            "finished": finished,
            "asking": o.asking,
            "score": score,
            "sent": self.sent,
            "ended": self.ended,
            "reconnecting": self.reconnecting,
            "refused": self.refused,
            "updated_us": self.updated_us,
            "wait_ms": self.wait_ms,
            "time_up": self.time_up(),
            "next": next,
            "render": render,
        }).as_object().expect("an object").clone());
        Value::Object(out)
    }
}

impl RunView {
    /// One line of the experimenter's list of live sessions.
    pub fn summary(&self) -> Value {
        let seat = self.seat.as_ref();
        let stage = match seat.map(|s| s.stage) {
            None => "remote teacher",
            Some(super::Stage::Instructions) => "reading the instructions",
            Some(super::Stage::Teaching) if self.is_over() => "session over",
            Some(super::Stage::Teaching) => "teaching",
            Some(super::Stage::After) => "questionnaire",
            Some(super::Stage::Done) => "done",
        };
        let seen = self.seen.elapsed().as_secs_f64();
        json!({
            "run": self.run.as_str(),
            "condition": seat.map(|s| s.spec.condition.clone()),
            "stage": stage,
            "step": self.step(),
            "phase": self.latest.as_ref().map(|o| o.phase.as_str()),
            "episodes": self.episodes.len(),
            "sent": self.sent,
            "refused": self.refused,
            "last_feedback_s": self.last_feedback.map(|t| t.elapsed().as_secs_f64()),
            "seen_s": seen,
            "connected": seen < 3.0,
            "ended": self.ended,
            "reconnecting": self.reconnecting,
            "time_up": self.time_up(),
        })
    }
}

/// A world other than the kitchen as a page shows `s`: its own picture (a Gymnasium task's
/// `rgb_array` frame, a PNG inside a `data:` address) where it draws one and has no text
/// frame, else its text frame ([`frame_html`]). Only the gateway's own markup and base64 reach
/// the page.
pub fn world_frame(model: &dyn Model, s: tutelage_schemas::StateIndex) -> String {
    use base64::Engine;
    match model.picture(s) {
        Some(png) => format!(
            "<img class=\"picture\" alt=\"The world as it is now\" src=\"data:image/png;base64,{}\">",
            base64::engine::general_purpose::STANDARD.encode(png.as_slice())
        ),
        None => frame_html(&model.render(s)),
    }
}

/// A world's text frame (a Gymnasium environment's `ansi` render) as HTML for a `<pre>`: the
/// text escaped, a highlighted background (where the agent is) as `<mark>`, a coloured letter
/// as `<b>`, every other terminal code dropped. Nothing of the frame can be markup of its own.
pub fn frame_html(text: &str) -> String {
    let mut out = String::with_capacity(text.len() + 16);
    let mut open: Option<&str> = None;
    let mut rest = text;
    while let Some(i) = rest.find('\u{1b}') {
        escape_into(&mut out, &rest[..i]);
        rest = &rest[i + 1..];
        // A CSI sequence: '[', parameters, then a final letter.
        let Some(code) = rest.strip_prefix('[') else {
            continue;
        };
        let end = code
            .find(|c: char| c.is_ascii_alphabetic())
            .unwrap_or(code.len());
        let (params, after) = (&code[..end], code.get(end + 1..).unwrap_or(""));
        if code[end..].starts_with('m') {
            if let Some(tag) = open.take() {
                out.push_str("</");
                out.push_str(tag);
                out.push('>');
            }
            let first = params.split(';').next().unwrap_or("");
            let tag = match first.as_bytes() {
                [b'4', _] => Some("mark"),
                [b'3', _] | [b'9', _] => Some("b"),
                _ => None,
            };
            if let Some(tag) = tag {
                out.push('<');
                out.push_str(tag);
                out.push('>');
                open = Some(tag);
            }
        }
        rest = after;
    }
    escape_into(&mut out, rest);
    if let Some(tag) = open {
        out.push_str("</");
        out.push_str(tag);
        out.push('>');
    }
    out
}

fn escape_into(out: &mut String, text: &str) {
    for c in text.chars() {
        match c {
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '&' => out.push_str("&amp;"),
            '"' => out.push_str("&quot;"),
            c => out.push(c),
        }
    }
}

/// A kitchen state as the page draws it: where Sophie is, what she holds, where each object is
/// and what the bowl and the tray hold (the teaching page and the experimenter's replay).
pub fn kitchen(state: tutelage_schemas::StateIndex) -> serde_json::Map<String, Value> {
    let k = KitchenState::decode(state);
    let place = |p: Place| match p {
        Place::At(l) => LOC_NAMES[l as usize],
        Place::Held => "held",
    };
    let objects: serde_json::Map<String, Value> = OBJECTS
        .iter()
        .enumerate()
        .map(|(i, n)| ((*n).to_owned(), json!(place(k.place[i]))))
        .collect();
    json!({
        "started": true,
        "agent": LOC_NAMES[k.agent as usize],
        "held": k.held().map(|h| OBJECTS[h]),
        "objects": objects,
        "object_names": OBJECTS,
        "bowl": BOWL_CONTENTS[k.bowl as usize],
        "tray": TRAY_CONTENTS[k.tray as usize],
    })
    .as_object()
    .expect("an object")
    .clone()
}

#[cfg(test)]
mod tests {
    use super::Bucket;
    use std::time::{Duration, Instant};

    /// FrozenLake's and Taxi's own `ansi` frames: the agent's cell marked, colours bold,
    /// nothing of the text read as markup.
    #[test]
    fn a_text_frame_is_escaped_with_the_agent_marked() {
        let lake = "\nSFFF\nFH\u{1b}[41mF\u{1b}[0mH\nFFFH\nHFFG\n";
        assert_eq!(
            super::frame_html(lake),
            "\nSFFF\nFH<mark>F</mark>H\nFFFH\nHFFG\n"
        );
        let taxi = "|\u{1b}[34;1mR\u{1b}[0m: |\u{1b}[43m \u{1b}[0m: :G|";
        assert_eq!(super::frame_html(taxi), "|<b>R</b>: |<mark> </mark>: :G|");
        assert_eq!(
            super::frame_html("<script>&\u{1b}[2J\u{1b}[41mx"),
            "&lt;script&gt;&amp;<mark>x</mark>"
        );
    }

    /// What a fresh learner is given: every decision's time from step 0, each message the
    /// person sent with the decision that took it (or none yet); nothing when a decision was not
    /// heard or the strategy changed.
    #[test]
    fn a_resume_is_every_decision_heard_and_every_message_sent_or_nothing() {
        use tutelage_schemas::{
            Command, Decision, Feedback, FeedbackSource, PluginSpec, RunId, Took,
        };
        let run = RunId::new("s.undo.p000.s1").unwrap();
        let mut v = super::RunView::new(run.clone(), &PluginSpec::named("kitchen"), 500).unwrap();
        let decision = |step: u64, took: Vec<Took>| Decision {
            run: run.clone(),
            seq: step + 1,
            step,
            command: Command::EndTraining,
            strategy: "undo".into(),
            credited: None,
            credits: vec![],
            decided_us: 1_000 + step,
            belief: None,
            took,
        };
        let sent = |seq: u64| Feedback {
            run: run.clone(),
            seq,
            step: 0,
            reward: Some(0.5),
            guidance: None,
            end_training: false,
            source: FeedbackSource::Human,
            sent_at_us: 90 + seq,
            delay_us: None,
        };
        v.count_sent(sent(1));
        v.count_sent(sent(2));
        v.decided(&decision(0, vec![]));
        v.decided(&decision(
            1,
            vec![Took {
                seq: 1,
                received_us: 7,
            }],
        ));
        let r = v.resume().expect("every decision heard");
        assert_eq!(r.decided_us, [1_000, 1_001]);
        assert_eq!(r.feedback.len(), 2);
        assert_eq!(
            (r.feedback[0].1, r.feedback[0].2),
            (7, Some(1)),
            "taken at decision 1"
        );
        assert_eq!(
            (r.feedback[1].1, r.feedback[1].2),
            (92, None),
            "not taken yet"
        );
        // A decision not heard: it cannot be rebuilt exactly.
        v.decided(&decision(3, vec![]));
        assert!(v.resume().is_none());
        v.decided(&decision(2, vec![]));
        assert!(v.resume().is_some());
        v.strategy_changed = true;
        assert!(v.resume().is_none(), "a strategy changed under the person");
    }

    #[test]
    fn the_bucket_lets_a_burst_through_then_the_rate() {
        let t0 = Instant::now();
        let mut b = Bucket::new(10.0, 20.0);
        b.at = t0;
        let burst = (0..100).filter(|_| b.take_at(t0)).count();
        assert_eq!(burst, 20);
        let later = (0..100)
            .filter(|_| b.take_at(t0 + Duration::from_millis(500)))
            .count();
        assert_eq!(later, 5, "half a second at 10 a second");
    }
}
