//! A study's seats and what is decided for them, without I/O: a participant's place in the flow
//! and the run they teach ([`Seat`]); the start of their run, once, when they begin
//! ([`Seat::begin`]); when they have left (their page sent no heartbeat for the abandon time)
//! and when their time is up (the study's time limit ends training: [`Watch::judge`]); what to
//! do when an instance that plays their run dies ([`Seat::lost`]) and how their session is
//! carried on by a fresh one ([`Seat::carry_on`]); a seat given back when the study is opened
//! again on its database ([`Seat::restore`]); and balanced randomization's rule
//! ([`least_filled`]). Times are microseconds on the caller's clock. The gateway reads the
//! clock, the bus and the database, asks here, and does what the answer says (the control
//! messages are built here, with the rest of the orchestration's); so every rule is tested here
//! on made-up moments, apart from the processes and pages that the tests of the whole study
//! drive.

use crate::{abort, resume, start};
use std::collections::HashMap;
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

/// One seat as the watch sees it at one moment.
#[derive(Debug, Clone, Copy)]
pub struct SeatNow {
    pub stage: Stage,
    /// Since the page's last heartbeat.
    pub since_heartbeat: Duration,
    /// Since the participant began teaching, if they did.
    pub teaching_for: Option<Duration>,
    /// The session is over (the run ended).
    pub session_over: bool,
    /// The session is in its training phase.
    pub training: bool,
    /// The time limit already ended training.
    pub time_up: bool,
    /// The attempt that plays the run, and the step it is at.
    pub attempt: u32,
    pub step: u64,
}

/// What is to be done for a seat.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verdict {
    /// The participant left: their part is over, recorded `abandoned` with `reason`; the
    /// attempt that still plays (if one does) is to be aborted.
    Abandoned {
        playing: Option<u32>,
        reason: String,
    },
    /// Training ends now, at `step`.
    TimeUp { step: u64 },
}

impl Watch {
    /// The verdict on `seat` now, if there is one. Leaving comes first: a participant gone at
    /// their time limit has left.
    pub fn judge(&self, seat: &SeatNow) -> Option<Verdict> {
        if seat.stage == Stage::Done {
            return None;
        }
        if let Some(limit) = self.abandon_after.filter(|l| seat.since_heartbeat >= *l) {
            let playing =
                (seat.stage == Stage::Teaching && !seat.session_over).then_some(seat.attempt);
            return Some(Verdict::Abandoned {
                playing,
                reason: format!(
                    "the participant's page sent no heartbeat for {} s (at step {})",
                    limit.as_secs(),
                    seat.step
                ),
            });
        }
        match (self.time_limit, seat.teaching_for) {
            (Some(limit), Some(teaching))
                if seat.stage == Stage::Teaching
                    && seat.training
                    && !seat.time_up
                    && teaching >= limit =>
            {
                Some(Verdict::TimeUp { step: seat.step })
            }
            _ => None,
        }
    }
}

/// A study participant's seat: their run, who plays it, where they are in the flow.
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
}

/// The control sequence numbers the seats' messages use, one per kind, so that a service tells
/// them apart from the submitter's.
const BEGIN_SEQ: u64 = 1;
const ABANDON_SEQ: u64 = 2;
const LOST_SEQ: u64 = 3;
const CARRY_ON_SEQ: u64 = 4;
const NOT_BACK_SEQ: u64 = 5;
const RESTORE_SEQ: u64 = 6;

/// A player of a seat's run died: what the gateway does.
#[derive(Debug, Clone, PartialEq)]
pub struct Lost {
    /// The attempt's end, to send at once.
    pub abort: ControlMsg,
    pub reason: String,
    /// The session was still playing: the page says it is reconnecting, and the session is to
    /// be carried on ([`Seat::carry_on`]). Otherwise only its record may be missing, and the
    /// fresh recorder gets it whole from the replayed attempt.
    pub reconnecting: bool,
}

/// A seat given back by [`Seat::restore`].
#[derive(Debug, Clone)]
pub struct Restored {
    pub seat: Seat,
    /// Its run had lost a player while the study was closed: the abort to send and why. The
    /// participant goes on to the questionnaire.
    pub aborted: Option<(ControlMsg, String)>,
}

impl Seat {
    /// A participant who has just consented, to teach `spec` on `assignment`.
    pub fn new(spec: RunSpec, assignment: HashMap<Service, String>) -> Seat {
        Seat {
            spec,
            assignment,
            stage: Stage::Instructions,
            began_us: None,
            attempt: 1,
            answered: false,
        }
    }

    /// The recorder instance that records the run, and so the participant's rows.
    pub fn recorder(&self) -> &str {
        &self.assignment[&Service::Recorder]
    }

    /// The participant has read the instructions, at `now_us`: the message that starts their
    /// run, the first time only (a page pressed twice starts nothing more).
    pub fn begin(&mut self, now_us: u64) -> Option<ControlMsg> {
        if self.stage != Stage::Instructions {
            return None;
        }
        self.stage = Stage::Teaching;
        self.began_us = Some(now_us);
        let assignment = &self.assignment;
        Some(start(&self.spec, BEGIN_SEQ, self.attempt, |s| {
            assignment.get(&s).cloned().unwrap_or_default()
        }))
    }

    /// How long the participant has taught, at `now_us`, if they began.
    pub fn teaching_for(&self, now_us: u64) -> Option<Duration> {
        self.began_us
            .map(|b| Duration::from_micros(now_us.saturating_sub(b)))
    }

    /// The abort of the attempt that plays, when the participant has left ([`Verdict`]).
    pub fn abandon(&self, attempt: u32, reason: String) -> ControlMsg {
        abort(&self.spec.run, ABANDON_SEQ, attempt, reason, true)
    }

    /// `service`'s `instance` died. `finished`: the session was played to its end (only its
    /// record may still be missing, which only the recorder holds); `stopped`: it was ended
    /// already. Whether that concerns this seat, and what to do.
    pub fn lost(
        &self,
        service: Service,
        instance: &str,
        finished: bool,
        stopped: bool,
    ) -> Option<Lost> {
        if self.stage != Stage::Teaching
            || stopped
            || (finished && service != Service::Recorder)
            || self.assignment.get(&service).map(String::as_str) != Some(instance)
        {
            return None;
        }
        let reason = format!("its {} ({instance}) stopped", service.as_str());
        Some(Lost {
            abort: abort(
                &self.spec.run,
                LOST_SEQ,
                self.attempt,
                reason.clone(),
                false,
            ),
            reason,
            reconnecting: !finished,
        })
    }

    /// The session is carried on after `service` died (`reason`): with a `fresh` instance and
    /// what the earlier attempt's learner took (`resume`), the next attempt's start; without
    /// either, why it cannot be (the run stays aborted, the participant goes on).
    pub fn carry_on(
        &mut self,
        service: Service,
        fresh: Option<String>,
        taken: Option<Resume>,
        reason: &str,
    ) -> Result<ControlMsg, String> {
        let (Some(instance), Some(taken)) = (fresh, taken) else {
            return Err(format!("{reason}, and no fresh {} came", service.as_str()));
        };
        self.assignment.insert(service, instance);
        self.attempt += 1;
        let assignment = &self.assignment;
        Ok(resume(&self.spec, CARRY_ON_SEQ, self.attempt, taken, |s| {
            assignment.get(&s).cloned().unwrap_or_default()
        }))
    }

    /// The attempt carried on did not come back to where the person is in time: its end, and
    /// why.
    pub fn not_back(&self, service: Service, reason: &str) -> (ControlMsg, String) {
        let why = format!(
            "{reason}, and the session rebuilt on a fresh {} did not come back",
            service.as_str()
        );
        let msg = abort(
            &self.spec.run,
            NOT_BACK_SEQ,
            self.attempt,
            why.clone(),
            false,
        );
        (msg, why)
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
        Ok(Restored {
            seat: Seat {
                spec,
                assignment,
                stage,
                began_us: (stage == Stage::Teaching).then_some(now_us),
                attempt,
                answered,
            },
            aborted,
        })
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

    const WATCH: Watch = Watch {
        abandon_after: Some(Duration::from_secs(60)),
        time_limit: Some(Duration::from_secs(600)),
    };

    fn teaching(since_heartbeat: u64, teaching_for: u64) -> SeatNow {
        SeatNow {
            stage: Stage::Teaching,
            since_heartbeat: Duration::from_secs(since_heartbeat),
            teaching_for: Some(Duration::from_secs(teaching_for)),
            session_over: false,
            training: true,
            time_up: false,
            attempt: 2,
            step: 41,
        }
    }

    #[test]
    fn a_participant_whose_page_falls_silent_has_left_and_their_attempt_is_stopped() {
        assert_eq!(WATCH.judge(&teaching(59, 100)), None);
        assert_eq!(
            WATCH.judge(&teaching(60, 100)),
            Some(Verdict::Abandoned {
                playing: Some(2),
                reason: "the participant's page sent no heartbeat for 60 s (at step 41)".into()
            })
        );
        // Gone after the run ended (on the questionnaire): nothing plays to stop.
        let after = SeatNow {
            stage: Stage::After,
            session_over: true,
            ..teaching(90, 100)
        };
        assert!(matches!(
            WATCH.judge(&after),
            Some(Verdict::Abandoned { playing: None, .. })
        ));
        // Still reading the instructions: left, no run.
        let reading = SeatNow {
            stage: Stage::Instructions,
            teaching_for: None,
            ..teaching(61, 0)
        };
        assert!(matches!(
            WATCH.judge(&reading),
            Some(Verdict::Abandoned { playing: None, .. })
        ));
        // Done is done; a remote teacher's page is never abandoned.
        let done = SeatNow {
            stage: Stage::Done,
            ..teaching(999, 999)
        };
        assert_eq!(WATCH.judge(&done), None);
        let remote = Watch {
            abandon_after: None,
            ..WATCH
        };
        assert_eq!(remote.judge(&teaching(999, 100)), None);
    }

    #[test]
    fn the_time_limit_ends_training_once_and_only_in_training() {
        assert_eq!(WATCH.judge(&teaching(1, 599)), None);
        assert_eq!(
            WATCH.judge(&teaching(1, 600)),
            Some(Verdict::TimeUp { step: 41 })
        );
        let ended = SeatNow {
            time_up: true,
            ..teaching(1, 700)
        };
        assert_eq!(WATCH.judge(&ended), None, "ended twice");
        let testing = SeatNow {
            training: false,
            ..teaching(1, 700)
        };
        assert_eq!(WATCH.judge(&testing), None, "ended in the test");
        let no_limit = Watch {
            time_limit: None,
            ..WATCH
        };
        assert_eq!(no_limit.judge(&teaching(1, 100_000)), None);
        // Gone at the limit: left, first.
        assert!(matches!(
            WATCH.judge(&teaching(60, 600)),
            Some(Verdict::Abandoned { .. })
        ));
    }

    use tutelage_schemas::spec::{PluginSpec, HUMAN};
    use tutelage_schemas::{Control, Resume};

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

    fn attempt_of(msg: &ControlMsg) -> u32 {
        match &msg.control {
            Control::Start { assignment, .. } => assignment.attempt,
            Control::Abort { attempt, .. } => *attempt,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_run_starts_once_when_its_participant_begins_and_times_from_then() {
        let mut seat = Seat::new(person("s.undo.p000"), players());
        assert_eq!(seat.teaching_for(5), None);
        let msg = seat
            .begin(1_000_000)
            .expect("the first press starts the run");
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
        assert_eq!(seat.begin(2_000_000), None, "a second press starts nothing");
        assert_eq!(seat.teaching_for(61_000_000), Some(Duration::from_secs(60)));
    }

    #[test]
    fn a_dead_player_of_a_seats_run_aborts_its_attempt_and_others_change_nothing() {
        let mut seat = Seat::new(person("s.undo.p001"), players());
        // Not begun: nothing plays.
        assert_eq!(seat.lost(Service::Learner, "learner.a", false, false), None);
        seat.begin(0);
        // Another instance, or a service that does not play it.
        assert_eq!(seat.lost(Service::Learner, "learner.b", false, false), None);
        assert_eq!(seat.lost(Service::Teacher, "teacher.a", false, false), None);
        let lost = seat
            .lost(Service::Learner, "learner.a", false, false)
            .expect("its learner");
        assert!(lost.reconnecting);
        assert_eq!(lost.reason, "its learner (learner.a) stopped");
        assert_eq!(attempt_of(&lost.abort), 1);
        // Played to its end: only the recorder matters (the record may not be committed).
        assert_eq!(seat.lost(Service::Learner, "learner.a", true, false), None);
        let late = seat
            .lost(Service::Recorder, "recorder.a", true, false)
            .expect("its recorder after the end");
        assert!(
            !late.reconnecting,
            "nothing plays any more: the page does not reconnect"
        );
        // Ended already (a fault, the participant left): nothing more.
        assert_eq!(
            seat.lost(Service::Recorder, "recorder.a", false, true),
            None
        );
    }

    #[test]
    fn a_session_is_carried_on_by_a_fresh_instance_as_the_next_attempt_or_said_why_not() {
        let mut seat = Seat::new(person("s.undo.p002"), players());
        seat.begin(0);
        let taken = Resume {
            decided_us: vec![0, 1_000_000],
            feedback: Vec::new(),
        };
        let why = seat
            .carry_on(
                Service::Learner,
                None,
                Some(taken.clone()),
                "its learner stopped",
            )
            .unwrap_err();
        assert_eq!(why, "its learner stopped, and no fresh learner came");
        assert_eq!(seat.attempt, 1, "nothing carried on");
        let msg = seat
            .carry_on(
                Service::Learner,
                Some("learner.b".into()),
                Some(taken.clone()),
                "its learner stopped",
            )
            .unwrap();
        let Control::Start { assignment, .. } = &msg.control else {
            panic!("{msg:?}")
        };
        assert_eq!(
            (assignment.attempt, assignment.learner.as_str()),
            (2, "learner.b")
        );
        assert_eq!(assignment.resume.as_deref(), Some(&taken));
        assert_eq!(seat.assignment[&Service::Learner], "learner.b");
        // A second death is carried on as the third attempt; one that does not come back ends it.
        seat.carry_on(Service::Environment, Some("env.b".into()), Some(taken), "x")
            .unwrap();
        let (end, why) = seat.not_back(Service::Environment, "its environment stopped");
        assert_eq!(attempt_of(&end), 3);
        assert!(why.ends_with("the session rebuilt on a fresh environment did not come back"));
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
            (2, "its learner stopped while the study was closed")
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
