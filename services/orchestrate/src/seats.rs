//! A study's seats as state machines, without I/O: a participant's place in the flow and the
//! run they teach ([`Seat`]). Like [`crate::submission::Submission`] (and quinn-proto's
//! connection), a seat is driven from outside: the gateway hands it what happened, with the
//! moment on its clock — the page's heartbeat ([`Seat::handle_heartbeat`]), the participant
//! beginning ([`Seat::begin`]), the session played to its end ([`Seat::handle_finished`]), a
//! player of the run gone ([`Seat::handle_lost`]), time passing ([`Seat::handle_timeout`], with
//! what the gateway heard of the run and who is live) — and takes what it decided: the control
//! messages to send ([`Seat::poll_transmit`]), what to do and show ([`Seat::poll_event`]: the
//! participant left, their time is up, the page is reconnecting, the session was carried on or
//! stopped), and when to come back ([`Seat::poll_timeout`]). So the study's rules of time — the
//! heartbeat's abandonment, the time limit, the wait for a fresh player and for the session
//! carried on to come back — are unit tests on a virtual clock here, apart from the processes
//! and pages that the tests of the whole study drive. A seat given back when the study is
//! opened again on its database ([`Seat::restore`]) and balanced randomization's rule
//! ([`least_filled`]) are here too.

use crate::{abort, resume, start};
use std::collections::{HashMap, VecDeque};
use std::time::Duration;
use tutelage_schemas::{ControlMsg, Resume, RunSpec, Service};

/// Where a study's participant is in the flow.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Consented; reading the instructions. No run yet.
    Instructions,
    /// Their run is playing.
    Teaching,
    /// The run is over; the questionnaire and the end page remain.
    After,
    /// Their part is over (completed or abandoned), and recorded so.
    Done,
}

/// The study's two rules of time.
#[derive(Debug, Clone, Copy)]
pub struct Watch {
    /// No heartbeat for this long: the participant has left. `None`: never (a remote
    /// teacher's page).
    pub abandon_after: Option<Duration>,
    /// Teaching this long ends training (`[study] time_limit_minutes`).
    pub time_limit: Option<Duration>,
}

/// How long a person's session waits for a fresh instance of a player that died, and then for
/// the session carried on by it to come back to where the person is (`tutelage up` starts a
/// service again within a second).
pub const RESUME_WAIT: Duration = Duration::from_secs(20);

/// What the gateway heard of a seat's run, when it hands the seat a moment.
#[derive(Debug, Clone, Copy, Default)]
pub struct Heard {
    /// The step of the latest observation.
    pub step: u64,
    /// The session is in its training phase.
    pub training: bool,
    /// The session was played to its end (its test finished).
    pub finished: bool,
    /// The session was ended before its end (the participant left, a fault).
    pub stopped: bool,
    /// The page says it is reconnecting: the session carried on has not yet come past the
    /// step the page showed.
    pub reconnecting: bool,
}

impl Heard {
    fn over(&self) -> bool {
        self.finished || self.stopped
    }
}

/// What a seat asks the gateway to do, besides sending its control messages.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SeatEvent {
    /// The participant left (their page fell silent): their part is over, to be recorded
    /// `abandoned`; the page shows `reason`.
    Abandoned { reason: String },
    /// The study's time limit ends training now, at `step`: the gateway ends it on the
    /// person's behalf and records it.
    TimeUp { step: u64 },
    /// A player of the run died (`reason`); its attempt is aborted. `reconnecting`: the session
    /// was still playing, and the page says it is reconnecting while it is carried on.
    Lost { reason: String, reconnecting: bool },
    /// The session was carried on by a fresh `instance` of `service`, as attempt `attempt`.
    CarriedOn {
        service: Service,
        instance: String,
        attempt: u32,
    },
    /// The session cannot go on (`reason`): the page says so, and the participant goes on to
    /// the questionnaire and their code.
    Stopped { reason: String },
}

/// A session being carried on after a player died.
#[derive(Debug, Clone)]
enum Carry {
    /// Waiting for a fresh instance of `service` (not `dead`), until `until_us`.
    Waiting {
        service: Service,
        dead: String,
        reason: String,
        until_us: u64,
    },
    /// Attempt `attempt` was started on a fresh instance; it must come back to where the
    /// person is by `until_us`.
    Returning {
        service: Service,
        reason: String,
        attempt: u32,
        until_us: u64,
    },
}

/// A study participant's seat: their run, who plays it, where they are in the flow, and what
/// is due for them.
#[derive(Debug, Clone)]
pub struct Seat {
    pub spec: RunSpec,
    /// The instance of each service that plays the run (the recorder among them, always).
    pub assignment: HashMap<Service, String>,
    pub stage: Stage,
    /// When the participant began teaching (µs on the caller's clock).
    pub began_us: Option<u64>,
    /// The attempt playing (a session carried on after a crash is the next attempt).
    pub attempt: u32,
    /// The questionnaire's answers are recorded: only then is the end page (and its code) given.
    pub answered: bool,
    /// The page's last heartbeat.
    heartbeat_us: u64,
    /// The time limit ended training.
    time_up: bool,
    /// The latest moment handed to [`Seat::handle_timeout`]: what was due by then was dealt with.
    now_us: u64,
    carry: Option<Carry>,
    transmit: VecDeque<ControlMsg>,
    events: VecDeque<SeatEvent>,
}

/// The control sequence numbers the seats' messages use, one per kind, so that a service tells
/// them apart from the submitter's.
const BEGIN_SEQ: u64 = 1;
const ABANDON_SEQ: u64 = 2;
const LOST_SEQ: u64 = 3;
const CARRY_ON_SEQ: u64 = 4;
const NOT_BACK_SEQ: u64 = 5;
const RESTORE_SEQ: u64 = 6;

/// A seat given back by [`Seat::restore`].
#[derive(Debug, Clone)]
pub struct Restored {
    pub seat: Seat,
    /// Its run had lost a player while the study was closed: the abort to send and why. The
    /// participant goes on to the questionnaire.
    pub aborted: Option<(ControlMsg, String)>,
}

fn micros(d: Duration) -> u64 {
    d.as_micros() as u64
}

impl Seat {
    /// A participant who has just consented, at `now_us`, to teach `spec` on `assignment`.
    pub fn new(spec: RunSpec, assignment: HashMap<Service, String>, now_us: u64) -> Seat {
        Seat {
            spec,
            assignment,
            stage: Stage::Instructions,
            began_us: None,
            attempt: 1,
            answered: false,
            heartbeat_us: now_us,
            time_up: false,
            now_us,
            carry: None,
            transmit: VecDeque::new(),
            events: VecDeque::new(),
        }
    }

    /// The recorder instance that records the run, and so the participant's rows.
    pub fn recorder(&self) -> &str {
        &self.assignment[&Service::Recorder]
    }

    /// The study's time limit ended training.
    pub fn time_up(&self) -> bool {
        self.time_up
    }

    /// The participant has read the instructions, at `now_us`: the message that starts their
    /// run, the first time only (a page pressed twice starts nothing more). Returned rather
    /// than queued: the gateway keeps the seat as it was when the bus refuses it, so that the
    /// participant can press again.
    pub fn begin(&mut self, now_us: u64) -> Option<ControlMsg> {
        if self.stage != Stage::Instructions {
            return None;
        }
        self.stage = Stage::Teaching;
        self.began_us = Some(now_us);
        self.heartbeat_us = self.heartbeat_us.max(now_us);
        let assignment = &self.assignment;
        Some(start(&self.spec, BEGIN_SEQ, self.attempt, |s| {
            assignment.get(&s).cloned().unwrap_or_default()
        }))
    }

    /// The page asked for the session at `now_us`: the participant is there.
    pub fn handle_heartbeat(&mut self, now_us: u64) {
        self.heartbeat_us = self.heartbeat_us.max(now_us);
    }

    /// The session was played to its end: the questionnaire comes next.
    pub fn handle_finished(&mut self) {
        if self.stage == Stage::Teaching {
            self.stage = Stage::After;
        }
    }

    /// `service`'s `instance` died at `now_us`. When it played this seat's run (and the run
    /// still needs it: once the session was played to its end, only its recorder, which may
    /// not have committed the record yet), the attempt is aborted and the session is to be
    /// carried on by a fresh instance ([`Seat::handle_timeout`] waits for one).
    pub fn handle_lost(&mut self, now_us: u64, service: Service, instance: &str, heard: &Heard) {
        if self.stage != Stage::Teaching && !(self.stage == Stage::After && heard.finished)
            || heard.stopped
            || (heard.finished && service != Service::Recorder)
            || self.assignment.get(&service).map(String::as_str) != Some(instance)
        {
            return;
        }
        let reason = format!("its {} ({instance}) stopped", service.as_str());
        self.transmit.push_back(abort(
            &self.spec.run,
            LOST_SEQ,
            self.attempt,
            reason.clone(),
            false,
        ));
        self.events.push_back(SeatEvent::Lost {
            reason: reason.clone(),
            reconnecting: !heard.finished,
        });
        self.carry = Some(Carry::Waiting {
            service,
            dead: instance.to_owned(),
            reason,
            until_us: now_us + micros(RESUME_WAIT),
        });
    }

    /// Time passes: at `now_us`, with the run as `heard`, the instances `live` now, and what
    /// the run's learner took so far (`taken`, asked for only when a session is carried on).
    /// The participant who left is let go, a time limit ends training, a fresh instance carries
    /// the session on, and a session not carried on in time is stopped.
    pub fn handle_timeout(
        &mut self,
        now_us: u64,
        watch: &Watch,
        heard: &Heard,
        live: &HashMap<Service, Vec<String>>,
        taken: impl FnOnce() -> Option<Resume>,
    ) {
        self.now_us = self.now_us.max(now_us);
        if self.stage == Stage::Done {
            return;
        }
        let silent = now_us.saturating_sub(self.heartbeat_us);
        if let Some(limit) = watch.abandon_after.filter(|l| silent >= micros(*l)) {
            if self.stage == Stage::Teaching && !heard.over() {
                let reason = self.left(limit, heard.step);
                self.transmit.push_back(abort(
                    &self.spec.run,
                    ABANDON_SEQ,
                    self.attempt,
                    reason,
                    true,
                ));
            }
            self.stage = Stage::Done;
            self.carry = None;
            let reason = self.left(limit, heard.step);
            self.events.push_back(SeatEvent::Abandoned { reason });
            return;
        }
        if let (Some(limit), Some(began)) = (watch.time_limit, self.began_us) {
            if self.stage == Stage::Teaching
                && heard.training
                && !heard.over()
                && !self.time_up
                && now_us.saturating_sub(began) >= micros(limit)
            {
                self.time_up = true;
                self.events
                    .push_back(SeatEvent::TimeUp { step: heard.step });
            }
        }
        match self.carry.take() {
            None => {}
            Some(Carry::Waiting {
                service,
                dead,
                reason,
                until_us,
            }) => {
                let fresh = live
                    .get(&service)
                    .and_then(|all| all.iter().find(|i| **i != dead))
                    .cloned();
                match fresh {
                    Some(instance) => match taken() {
                        Some(taken) => self.carry_on(now_us, service, instance, taken, reason),
                        None => self.stop(format!(
                            "{reason}, and not every decision of the session was heard"
                        )),
                    },
                    None if now_us >= until_us => {
                        self.stop(format!("{reason}, and no fresh {} came", service.as_str()))
                    }
                    None => {
                        self.carry = Some(Carry::Waiting {
                            service,
                            dead,
                            reason,
                            until_us,
                        })
                    }
                }
            }
            Some(Carry::Returning {
                service,
                reason,
                attempt,
                until_us,
            }) => {
                if !heard.reconnecting || heard.over() {
                    return;
                }
                if now_us < until_us {
                    self.carry = Some(Carry::Returning {
                        service,
                        reason,
                        attempt,
                        until_us,
                    });
                    return;
                }
                let why = format!(
                    "{reason}, and the session rebuilt on a fresh {} did not come back",
                    service.as_str()
                );
                self.transmit.push_back(abort(
                    &self.spec.run,
                    NOT_BACK_SEQ,
                    attempt,
                    why.clone(),
                    false,
                ));
                self.stop(why);
            }
        }
    }

    /// The next control message to send.
    pub fn poll_transmit(&mut self) -> Option<ControlMsg> {
        self.transmit.pop_front()
    }

    /// The next thing to do or show.
    pub fn poll_event(&mut self) -> Option<SeatEvent> {
        self.events.pop_front()
    }

    /// The next moment something may be due ([`Seat::handle_timeout`]); `None`: nothing until
    /// something happens. A moment already handed over is not due again (a time limit that
    /// passed in the test phase ends nothing).
    pub fn poll_timeout(&self, watch: &Watch) -> Option<u64> {
        if self.stage == Stage::Done {
            return None;
        }
        let left = watch.abandon_after.map(|l| self.heartbeat_us + micros(l));
        let time_up = match (watch.time_limit, self.began_us) {
            (Some(limit), Some(began)) if self.stage == Stage::Teaching && !self.time_up => {
                Some(began + micros(limit))
            }
            _ => None,
        };
        let carry = self.carry.as_ref().map(|c| match c {
            Carry::Waiting { until_us, .. } | Carry::Returning { until_us, .. } => *until_us,
        });
        [left, time_up, carry]
            .into_iter()
            .flatten()
            .filter(|at| *at > self.now_us)
            .min()
    }

    fn left(&self, limit: Duration, step: u64) -> String {
        format!(
            "the participant's page sent no heartbeat for {} s (at step {step})",
            limit.as_secs()
        )
    }

    /// The next attempt, on the fresh `instance` of `service`, replaying what was `taken`.
    fn carry_on(
        &mut self,
        now_us: u64,
        service: Service,
        instance: String,
        taken: Resume,
        reason: String,
    ) {
        self.assignment.insert(service, instance.clone());
        self.attempt += 1;
        let assignment = &self.assignment;
        self.transmit
            .push_back(resume(&self.spec, CARRY_ON_SEQ, self.attempt, taken, |s| {
                assignment.get(&s).cloned().unwrap_or_default()
            }));
        self.events.push_back(SeatEvent::CarriedOn {
            service,
            instance,
            attempt: self.attempt,
        });
        self.carry = Some(Carry::Returning {
            service,
            reason,
            attempt: self.attempt,
            until_us: now_us + micros(RESUME_WAIT),
        });
    }

    /// The session cannot go on: the participant goes on to the questionnaire.
    fn stop(&mut self, reason: String) {
        self.stage = Stage::After;
        self.carry = None;
        self.events.push_back(SeatEvent::Stopped { reason });
    }

    /// A seat given back when the study is opened again, at `now_us`: `status` is the run's in
    /// the record (none: not begun), `recorded` who played it, `live` who is live now. A run not
    /// begun is played by whoever is live when the participant begins; a run that was playing
    /// and lost a player while the study was closed cannot be rebuilt (nobody heard its
    /// decisions) and is aborted. `Err` when no recorder is live: the seat is not given back.
    #[allow(clippy::too_many_arguments)]
    pub fn restore(
        spec: RunSpec,
        status: Option<&str>,
        attempt: Option<u32>,
        answered: bool,
        recorded: impl Fn(Service) -> Option<String>,
        live: impl Fn(Service) -> Vec<String>,
        now_us: u64,
    ) -> Result<Restored, String> {
        let mut stage = match status {
            None => Stage::Instructions,
            Some("running") => Stage::Teaching,
            Some(_) => Stage::After,
        };
        let attempt = attempt.unwrap_or(1);
        let mut assignment = HashMap::new();
        let mut lost = Vec::new();
        for &s in spec.participants() {
            let playing = recorded(s).filter(|i| live(s).contains(i));
            if stage == Stage::Teaching && playing.is_none() {
                lost.push(s.as_str());
            }
            if let Some(i) = playing.or_else(|| live(s).first().cloned()) {
                assignment.insert(s, i);
            }
        }
        if !assignment.contains_key(&Service::Recorder) {
            return Err("no recorder is live for the participant's run".into());
        }
        let aborted = (!lost.is_empty()).then(|| {
            let reason = format!(
                "its {} stopped while the study was closed",
                lost.join(" and ")
            );
            stage = Stage::After;
            (
                abort(&spec.run, RESTORE_SEQ, attempt, reason.clone(), false),
                reason,
            )
        });
        let seat = Seat {
            stage,
            began_us: (stage == Stage::Teaching).then_some(now_us),
            attempt,
            answered,
            ..Seat::new(spec, assignment, now_us)
        };
        Ok(Restored { seat, aborted })
    }
}

/// Balanced randomization's rule: the conditions with the fewest participants so far, in the
/// experiment's order; the caller draws one of them at random.
pub fn least_filled<'c>(conditions: &'c [String], counts: &HashMap<String, u32>) -> Vec<&'c str> {
    let count = |c: &String| counts.get(c).copied().unwrap_or(0);
    let least = conditions.iter().map(count).min().unwrap_or(0);
    conditions
        .iter()
        .filter(|c| count(c) == least)
        .map(String::as_str)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;
    use tutelage_schemas::spec::{PluginSpec, HUMAN};
    use tutelage_schemas::Control;

    const S: u64 = 1_000_000;

    const WATCH: Watch = Watch {
        abandon_after: Some(Duration::from_secs(60)),
        time_limit: Some(Duration::from_secs(600)),
    };

    fn person(run: &str) -> RunSpec {
        let mut spec = RunSpec::lone(
            run,
            PluginSpec::named("kitchen"),
            PluginSpec::named("q-learning"),
            PluginSpec::named("undo"),
            PluginSpec::named(HUMAN),
        );
        spec.protocol.pacing = tutelage_schemas::Pacing::RealTime { wait_ms: 1000 };
        spec
    }

    fn players() -> HashMap<Service, String> {
        [
            (Service::Environment, "env.a"),
            (Service::Learner, "learner.a"),
            (Service::Recorder, "recorder.a"),
        ]
        .into_iter()
        .map(|(s, i)| (s, i.to_owned()))
        .collect()
    }

    fn live(of: &[(Service, &str)]) -> HashMap<Service, Vec<String>> {
        let mut m: HashMap<Service, Vec<String>> = HashMap::new();
        for (s, i) in of {
            m.entry(*s).or_default().push((*i).to_owned());
        }
        m
    }

    /// Training at step 41, playing.
    const PLAYING: Heard = Heard {
        step: 41,
        training: true,
        finished: false,
        stopped: false,
        reconnecting: false,
    };

    fn taken() -> Resume {
        Resume {
            decided_us: vec![0, S],
            feedback: Vec::new(),
        }
    }

    /// A seat begun at `began` s, its page heard every second since.
    fn teaching(run: &str, began: u64) -> Seat {
        let mut seat = Seat::new(person(run), players(), 0);
        seat.begin(began * S).expect("begun");
        seat
    }

    fn tick(seat: &mut Seat, at: u64, heard: &Heard) {
        seat.handle_timeout(at, &WATCH, heard, &HashMap::new(), || {
            panic!("nothing to carry on")
        });
    }

    fn sent(seat: &mut Seat) -> Vec<ControlMsg> {
        std::iter::from_fn(|| seat.poll_transmit()).collect()
    }

    fn events(seat: &mut Seat) -> Vec<SeatEvent> {
        std::iter::from_fn(|| seat.poll_event()).collect()
    }

    fn attempt_of(msg: &ControlMsg) -> (u64, u32) {
        match &msg.control {
            Control::Start { assignment, .. } => (msg.seq, assignment.attempt),
            Control::Abort { attempt, .. } => (msg.seq, *attempt),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_run_starts_once_when_its_participant_begins_and_times_from_then() {
        let mut seat = Seat::new(person("s.undo.p000"), players(), 0);
        let msg = seat.begin(S).expect("the first press starts the run");
        let Control::Start { assignment, spec } = &msg.control else {
            panic!("{msg:?}")
        };
        assert_eq!(
            (assignment.attempt, assignment.teacher.as_str()),
            (1, HUMAN),
            "a person's run is given to no simulated teacher"
        );
        assert_eq!(
            (assignment.environment.as_str(), spec.run.as_str()),
            ("env.a", "s.undo.p000")
        );
        assert_eq!(seat.stage, Stage::Teaching);
        assert_eq!(seat.begin(2 * S), None, "a second press starts nothing");
        // Due next: the page's silence at 61 s (begun at 1 s), then the time limit at 601 s.
        assert_eq!(seat.poll_timeout(&WATCH), Some(61 * S));
        seat.handle_heartbeat(590 * S);
        assert_eq!(seat.poll_timeout(&WATCH), Some(601 * S));
    }

    #[test]
    fn a_participant_whose_page_falls_silent_has_left_and_their_attempt_is_stopped() {
        let mut seat = teaching("s.undo.p001", 0);
        seat.handle_heartbeat(10 * S);
        tick(&mut seat, 69 * S, &PLAYING);
        assert!(sent(&mut seat).is_empty() && events(&mut seat).is_empty());
        tick(&mut seat, 70 * S, &PLAYING);
        let stop = sent(&mut seat);
        assert_eq!(
            stop.iter().map(attempt_of).collect::<Vec<_>>(),
            [(ABANDON_SEQ, 1)]
        );
        assert!(matches!(
            stop[0].control,
            Control::Abort {
                abandoned: true,
                ..
            }
        ));
        assert_eq!(
            events(&mut seat),
            [SeatEvent::Abandoned {
                reason: "the participant's page sent no heartbeat for 60 s (at step 41)".into()
            }]
        );
        assert_eq!(seat.stage, Stage::Done);
        assert_eq!(seat.poll_timeout(&WATCH), None, "nothing more is due");
        tick(&mut seat, 900 * S, &PLAYING);
        assert!(sent(&mut seat).is_empty() && events(&mut seat).is_empty());

        // Gone on the questionnaire: nothing plays to stop.
        let mut after = teaching("s.undo.p002", 0);
        after.handle_finished();
        let over = Heard {
            finished: true,
            ..PLAYING
        };
        tick(&mut after, 60 * S, &over);
        assert!(sent(&mut after).is_empty());
        assert!(matches!(
            events(&mut after)[..],
            [SeatEvent::Abandoned { .. }]
        ));
        // Still reading the instructions: left, and no run to stop.
        let mut reading = Seat::new(person("s.undo.p003"), players(), 5 * S);
        tick(&mut reading, 65 * S, &Heard::default());
        assert!(sent(&mut reading).is_empty());
        assert_eq!(reading.stage, Stage::Done);
        // A remote teacher's page is never abandoned.
        let remote = Watch {
            abandon_after: None,
            time_limit: None,
        };
        let mut seat = teaching("s.undo.p004", 0);
        seat.handle_timeout(99_999 * S, &remote, &PLAYING, &HashMap::new(), || None);
        assert!(events(&mut seat).is_empty());
        assert_eq!(seat.poll_timeout(&remote), None);
    }

    #[test]
    fn the_time_limit_ends_training_once_and_only_in_training() {
        let mut seat = teaching("s.undo.p005", 5);
        seat.handle_heartbeat(604 * S);
        tick(&mut seat, 604 * S, &PLAYING);
        assert!(events(&mut seat).is_empty());
        tick(&mut seat, 605 * S, &PLAYING);
        assert_eq!(events(&mut seat), [SeatEvent::TimeUp { step: 41 }]);
        assert!(seat.time_up() && sent(&mut seat).is_empty());
        tick(&mut seat, 606 * S, &PLAYING);
        assert!(events(&mut seat).is_empty(), "ended twice");
        // In the test phase training is over already.
        let mut testing = teaching("s.undo.p006", 0);
        testing.handle_heartbeat(700 * S);
        let test = Heard {
            training: false,
            ..PLAYING
        };
        tick(&mut testing, 700 * S, &test);
        assert!(events(&mut testing).is_empty(), "ended in the test");
        assert_eq!(
            testing.poll_timeout(&WATCH),
            Some(760 * S),
            "a limit passed is not due again: only the heartbeat's silence is"
        );
        // Gone at the limit: left, first.
        let mut gone = teaching("s.undo.p007", 0);
        gone.handle_heartbeat(540 * S);
        tick(&mut gone, 600 * S, &PLAYING);
        assert!(matches!(
            events(&mut gone)[..],
            [SeatEvent::Abandoned { .. }]
        ));
    }

    #[test]
    fn a_dead_player_aborts_its_attempt_and_a_fresh_one_carries_the_session_on() {
        let mut seat = teaching("s.undo.p010", 0);
        // Another instance, or a service that does not play it: nothing.
        seat.handle_lost(10 * S, Service::Learner, "learner.b", &PLAYING);
        seat.handle_lost(10 * S, Service::Teacher, "teacher.a", &PLAYING);
        assert!(sent(&mut seat).is_empty() && events(&mut seat).is_empty());
        seat.handle_lost(10 * S, Service::Learner, "learner.a", &PLAYING);
        assert_eq!(
            sent(&mut seat).iter().map(attempt_of).collect::<Vec<_>>(),
            [(LOST_SEQ, 1)]
        );
        assert_eq!(
            events(&mut seat),
            [SeatEvent::Lost {
                reason: "its learner (learner.a) stopped".into(),
                reconnecting: true
            }]
        );
        assert_eq!(
            seat.poll_timeout(&WATCH),
            Some(30 * S),
            "the wait for a fresh learner"
        );
        let back = Heard {
            reconnecting: true,
            ..PLAYING
        };
        seat.handle_heartbeat(11 * S);
        // Only the dead one is live: waiting, and what the learner took is not asked for.
        let asked = Cell::new(0);
        let ask = || {
            asked.set(asked.get() + 1);
            Some(taken())
        };
        seat.handle_timeout(
            11 * S,
            &WATCH,
            &back,
            &live(&[(Service::Learner, "learner.a")]),
            ask,
        );
        assert_eq!(asked.get(), 0);
        assert!(sent(&mut seat).is_empty());
        // A fresh one: the next attempt on it, replaying what the first one's learner took.
        let ask = || {
            asked.set(asked.get() + 1);
            Some(taken())
        };
        let fresh = live(&[
            (Service::Learner, "learner.a"),
            (Service::Learner, "learner.b"),
        ]);
        seat.handle_timeout(12 * S, &WATCH, &back, &fresh, ask);
        assert_eq!(asked.get(), 1);
        let start = sent(&mut seat);
        let Control::Start { assignment, .. } = &start[0].control else {
            panic!("{start:?}")
        };
        assert_eq!(
            (
                start[0].seq,
                assignment.attempt,
                assignment.learner.as_str()
            ),
            (CARRY_ON_SEQ, 2, "learner.b")
        );
        assert_eq!(assignment.resume.as_deref(), Some(&taken()));
        assert_eq!(
            events(&mut seat),
            [SeatEvent::CarriedOn {
                service: Service::Learner,
                instance: "learner.b".into(),
                attempt: 2
            }]
        );
        assert_eq!(
            seat.poll_timeout(&WATCH),
            Some(32 * S),
            "the wait for it to come back"
        );
        // Back where the person is: nothing more is due for it.
        seat.handle_heartbeat(13 * S);
        tick(&mut seat, 13 * S, &PLAYING);
        assert!(sent(&mut seat).is_empty() && events(&mut seat).is_empty());
        assert_eq!(
            seat.poll_timeout(&WATCH),
            Some(73 * S),
            "only the heartbeat's"
        );
        assert_eq!((seat.stage, seat.attempt), (Stage::Teaching, 2));
    }

    #[test]
    fn a_session_not_carried_on_in_time_is_stopped_with_why() {
        let back = Heard {
            reconnecting: true,
            ..PLAYING
        };
        let keep_alive = |seat: &mut Seat, at: u64| seat.handle_heartbeat(at);
        // No fresh instance within the wait.
        let mut seat = teaching("s.undo.p011", 0);
        seat.handle_lost(10 * S, Service::Environment, "env.a", &PLAYING);
        sent(&mut seat);
        events(&mut seat);
        keep_alive(&mut seat, 29 * S);
        seat.handle_timeout(29 * S, &WATCH, &back, &HashMap::new(), || Some(taken()));
        assert!(events(&mut seat).is_empty());
        seat.handle_timeout(30 * S, &WATCH, &back, &HashMap::new(), || Some(taken()));
        assert_eq!(
            events(&mut seat),
            [SeatEvent::Stopped {
                reason: "its environment (env.a) stopped, and no fresh environment came".into()
            }]
        );
        assert_eq!(seat.stage, Stage::After, "on to the questionnaire");
        assert!(
            sent(&mut seat).is_empty(),
            "the attempt was aborted already"
        );
        // A fresh one, but not every decision heard: it cannot be rebuilt.
        let mut seat = teaching("s.undo.p012", 0);
        seat.handle_lost(10 * S, Service::Learner, "learner.a", &PLAYING);
        events(&mut seat);
        let fresh = live(&[(Service::Learner, "learner.b")]);
        seat.handle_timeout(11 * S, &WATCH, &back, &fresh, || None);
        assert_eq!(
            events(&mut seat),
            [SeatEvent::Stopped {
                reason: "its learner (learner.a) stopped, and not every decision of the session was heard".into()
            }]
        );
        // Carried on, and never back where the person is: its attempt ended too.
        let mut seat = teaching("s.undo.p013", 0);
        seat.handle_lost(10 * S, Service::Learner, "learner.a", &PLAYING);
        seat.handle_timeout(11 * S, &WATCH, &back, &fresh, || Some(taken()));
        sent(&mut seat);
        events(&mut seat);
        keep_alive(&mut seat, 31 * S);
        seat.handle_timeout(31 * S, &WATCH, &back, &fresh, || Some(taken()));
        let end = sent(&mut seat);
        assert_eq!(
            end.iter().map(attempt_of).collect::<Vec<_>>(),
            [(NOT_BACK_SEQ, 2)]
        );
        let [SeatEvent::Stopped { reason }] = &events(&mut seat)[..] else {
            panic!()
        };
        assert!(reason.ends_with("the session rebuilt on a fresh learner did not come back"));
        // A participant who left meanwhile is not carried on.
        let mut seat = teaching("s.undo.p014", 0);
        seat.handle_lost(10 * S, Service::Learner, "learner.a", &PLAYING);
        sent(&mut seat);
        events(&mut seat);
        seat.handle_timeout(61 * S, &WATCH, &back, &fresh, || Some(taken()));
        assert!(matches!(
            events(&mut seat)[..],
            [SeatEvent::Abandoned { .. }]
        ));
        assert_eq!(seat.attempt, 1);
    }

    #[test]
    fn a_recorder_gone_after_the_session_ended_is_replaced_and_nothing_else_matters_then() {
        let mut seat = teaching("s.undo.p015", 0);
        seat.handle_finished();
        let over = Heard {
            finished: true,
            ..PLAYING
        };
        // Played to its end: the learner and environment are not needed any more.
        seat.handle_lost(10 * S, Service::Learner, "learner.a", &over);
        assert!(sent(&mut seat).is_empty() && events(&mut seat).is_empty());
        // Its recorder may not have committed the last rows: replaced, the page not reconnecting.
        seat.handle_lost(10 * S, Service::Recorder, "recorder.a", &over);
        assert_eq!(
            sent(&mut seat).iter().map(attempt_of).collect::<Vec<_>>(),
            [(LOST_SEQ, 1)]
        );
        assert!(matches!(
            events(&mut seat)[..],
            [SeatEvent::Lost {
                reconnecting: false,
                ..
            }]
        ));
        seat.handle_heartbeat(11 * S);
        let fresh = live(&[(Service::Recorder, "recorder.b")]);
        seat.handle_timeout(11 * S, &WATCH, &over, &fresh, || Some(taken()));
        let start = sent(&mut seat);
        assert_eq!(
            start.iter().map(attempt_of).collect::<Vec<_>>(),
            [(CARRY_ON_SEQ, 2)]
        );
        assert_eq!(seat.recorder(), "recorder.b");
        assert_eq!(seat.stage, Stage::After);
        // Ended already (a fault, the participant left): nothing more.
        let stopped = Heard {
            stopped: true,
            ..PLAYING
        };
        let mut seat = teaching("s.undo.p016", 0);
        seat.handle_lost(10 * S, Service::Recorder, "recorder.a", &stopped);
        assert!(sent(&mut seat).is_empty() && events(&mut seat).is_empty());
    }

    #[test]
    fn a_seat_given_back_keeps_its_live_players_and_a_run_that_lost_one_is_aborted() {
        let live = |s: Service| match s {
            Service::Environment => vec!["env.a".to_owned()],
            Service::Learner => vec!["learner.b".to_owned()],
            Service::Recorder => vec!["recorder.a".to_owned()],
            _ => Vec::new(),
        };
        let recorded = |s: Service| players().get(&s).cloned();
        // Not begun: whoever is live plays it when the participant begins.
        let r = Seat::restore(person("s.undo.p003"), None, None, false, |_| None, live, 7).unwrap();
        assert_eq!(r.seat.stage, Stage::Instructions);
        assert!(r.aborted.is_none() && r.seat.began_us.is_none());
        assert_eq!(r.seat.assignment[&Service::Learner], "learner.b");
        // Playing, its learner gone while the study was closed: aborted, on to the questionnaire.
        let r = Seat::restore(
            person("s.undo.p004"),
            Some("running"),
            Some(2),
            false,
            recorded,
            live,
            7,
        )
        .unwrap();
        assert_eq!(r.seat.stage, Stage::After);
        let (msg, why) = r.aborted.expect("aborted");
        assert_eq!(
            (attempt_of(&msg), why.as_str()),
            (
                (RESTORE_SEQ, 2),
                "its learner stopped while the study was closed"
            )
        );
        // Playing, every player live: teaching again, timed from now.
        let all = |s: Service| players().get(&s).cloned().into_iter().collect();
        let r = Seat::restore(
            person("s.undo.p005"),
            Some("running"),
            None,
            true,
            recorded,
            all,
            9,
        )
        .unwrap();
        assert_eq!(
            (r.seat.stage, r.seat.began_us, r.seat.answered),
            (Stage::Teaching, Some(9), true)
        );
        assert!(r.aborted.is_none());
        // Over: the questionnaire remains.
        let r = Seat::restore(
            person("s.undo.p006"),
            Some("complete"),
            None,
            false,
            recorded,
            all,
            9,
        )
        .unwrap();
        assert_eq!(r.seat.stage, Stage::After);
        // No recorder live: not given back.
        assert!(Seat::restore(
            person("s.undo.p007"),
            None,
            None,
            false,
            |_| None,
            |_| Vec::new(),
            0
        )
        .is_err());
    }

    #[test]
    fn balanced_randomization_draws_among_the_least_filled_conditions() {
        let conditions = vec![
            "baseline".to_owned(),
            "undo".to_owned(),
            "refine".to_owned(),
        ];
        let mut counts = HashMap::new();
        assert_eq!(
            least_filled(&conditions, &counts),
            ["baseline", "undo", "refine"]
        );
        counts.insert("baseline".to_owned(), 2);
        counts.insert("undo".to_owned(), 1);
        assert_eq!(least_filled(&conditions, &counts), ["refine"]);
        counts.insert("refine".to_owned(), 1);
        assert_eq!(least_filled(&conditions, &counts), ["undo", "refine"]);
    }
}
