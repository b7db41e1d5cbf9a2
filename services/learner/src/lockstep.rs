//! The lockstep clock: the times a learner credits by in a lockstep run, made of the run's data.
//!
//! In lockstep the learner waits for the simulated teacher's answer to each observation, so the
//! machine's clock says nothing about when the teacher reacted (across processes it measures the
//! bus; in memory nothing at all). A learner that credits a reward by when it came — TAMER's delay
//! window, the `delay-window` rule — needs those times, so a lockstep run keeps a virtual clock
//! made only of what the run's messages carry:
//!
//! - decision `k` is taken [`LOCKSTEP_PACE_US`] after decision `k − 1` (the study's one-second
//!   wait, Algorithm 1's line 7), or when its answer arrived if that is later (lockstep never acts
//!   before the answer); decision 0 at 0;
//! - observation `k` is shown when decision `k − 1` was taken (the environment answers at once),
//!   and the answer to it arrives the teacher's delay later (`Feedback::delay_us`, drawn by the
//!   teacher's model); an answer whose delay is not known arrives when the decision is taken.
//!
//! That is the real-time pacing's timeline with a one-second wait, except that an answer slower
//! than the wait holds the learner back instead of coming after its next action. The same seed
//! gives the same times in one process or across several, and replay rebuilds them from the
//! record (the delays are in the `feedback` table). The decisions' recorded `decided_us` stay the
//! driver's clock: they measure the run, not the teaching.

use crate::agent::Inbound;
use tutelage_schemas::FeedbackSource;

/// The lockstep clock's wait between two decisions (µs).
pub const LOCKSTEP_PACE_US: u64 = 1_000_000;

/// A lockstep run's virtual clock (the module's opening says how it runs).
#[derive(Debug, Clone, Default)]
pub struct LockstepClock {
    /// When the last decision was taken, if one was.
    last_us: Option<u64>,
}

impl LockstepClock {
    /// Decision `k` is taken with `answers` (a simulated teacher's, to observation `k`): gives
    /// each its arrival time on this clock, in `received_us`, and returns the decision's time.
    /// A person's feedback keeps the time it came.
    pub fn decide(&mut self, answers: &mut [Inbound]) -> u64 {
        let shown = self.last_us.unwrap_or(0);
        let simulated = |f: &Inbound| f.feedback.source == FeedbackSource::Simulated;
        let arrival = |f: &Inbound| f.feedback.delay_us.map(|d| shown.saturating_add(d));
        let due = self.last_us.map_or(0, |t| t + LOCKSTEP_PACE_US);
        let now = answers
            .iter()
            .filter(|f| simulated(f))
            .filter_map(arrival)
            .fold(due, u64::max);
        for f in answers.iter_mut().filter(|f| simulated(f)) {
            f.received_us = arrival(f).unwrap_or(now);
        }
        self.last_us = Some(now);
        now
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tutelage_schemas::{Feedback, RunId};

    fn answer(step: u64, delay_ms: Option<u64>) -> Inbound {
        Inbound {
            feedback: Feedback {
                run: RunId::new("r").unwrap(),
                seq: step + 1,
                step,
                reward: Some(1.0),
                guidance: None,
                end_training: false,
                source: FeedbackSource::Simulated,
                sent_at_us: 0,
                delay_us: delay_ms.map(|d| d * 1000),
            },
            // The machine's clock, which the lockstep clock replaces.
            received_us: 987_654_321,
        }
    }

    #[test]
    fn decisions_a_pace_apart_and_answers_their_delay_after_the_observation() {
        let mut clock = LockstepClock::default();
        let mut first = [answer(0, Some(300))];
        // Decision 0 waits for its answer, 0.3 s after observation 0.
        assert_eq!(clock.decide(&mut first), 300_000);
        assert_eq!(first[0].received_us, 300_000);
        // Observation 1 was shown at 0.3 s; its answer 0.6 s later; decision 1 a pace after 0.
        let mut second = [answer(1, Some(600))];
        assert_eq!(clock.decide(&mut second), 1_300_000);
        assert_eq!(second[0].received_us, 900_000);
        // A slow answer (2.5 s) holds the decision back to its arrival.
        let mut third = [answer(2, Some(2_500))];
        assert_eq!(clock.decide(&mut third), 3_800_000);
        assert_eq!(third[0].received_us, 3_800_000);
        // No answer (a test step): a pace later.
        assert_eq!(clock.decide(&mut []), 4_800_000);
    }

    #[test]
    fn an_answer_of_unknown_delay_arrives_with_its_decision_and_a_persons_keeps_its_time() {
        let mut clock = LockstepClock::default();
        clock.decide(&mut []);
        let mut person = answer(1, Some(100));
        person.feedback.source = FeedbackSource::Human;
        let mut answers = [answer(1, None), person];
        assert_eq!(clock.decide(&mut answers), LOCKSTEP_PACE_US);
        assert_eq!(answers[0].received_us, LOCKSTEP_PACE_US);
        assert_eq!(answers[1].received_us, 987_654_321);
    }
}
