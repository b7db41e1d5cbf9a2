//! The study's seats, judged without I/O: when a participant has left (their page sent no
//! heartbeat for the abandon time) and when their time is up (the study's time limit ends
//! training). The gateway's watch reads the clock and each seat once a second, asks
//! [`Watch::judge`], and does what the verdict says (the abort, the end of training, the
//! participant's record); so the rule is tested here on made-up moments, in microseconds,
//! apart from the processes and pages that the tests of the whole study drive.

use std::time::Duration;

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
}
