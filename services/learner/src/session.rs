//! A run's learner session: when a decision may be taken, as a state machine with timers as
//! data (the shape of quinn-proto's `handle_*` / `poll_timeout` / `poll_*`).
//!
//! Lockstep: decision `k` is taken once observation `k` and the simulated teacher's answer to
//! it have both arrived, in whatever order; the learner credits by the lockstep clock's times
//! (`lockstep.rs`), not the machine's. Real time: decision `k` is taken `wait_ms` after
//! decision `k - 1` (Algorithm 1, line 7), with whatever feedback arrived by then; the
//! credit-assignment rule decides which action each reward is about. Observations that arrive
//! early wait for their turn; a duplicate observation, or a second lockstep answer to the same
//! observation, is refused. The driver (the learner service, or the in-memory runner on its
//! virtual clock) feeds messages in with the time they arrived, publishes what
//! [`LearnerSession::poll_output`] gives, and calls [`LearnerSession::handle_timeout`] at
//! [`LearnerSession::poll_timeout`]. No clock is read here.

use crate::agent::{Inbound, Learner, LearnerError};
use crate::lockstep::LockstepClock;
use std::collections::VecDeque;
use tutelage_schemas::spec::PluginSpec;
use tutelage_schemas::{
    Decision, Failed, Feedback, FeedbackSource, Observation, Pacing, Phase, Resume, RunSpec,
    StrategyChanged,
};

/// What the session asks its driver to publish, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    StrategyChanged(StrategyChanged),
    Decision(Decision),
    /// The session is over (the environment finished it): the driver ends the run's log.
    Finished,
    /// The learner refused an observation (its log line); the session waits.
    Refused(LearnerError),
    /// The learner's plugin failed ([`LearnerError::Failed`]): the session is over, and this
    /// message in the run's log says why (the recorder ends the attempt `aborted` with it).
    Failed(Failed),
}

/// A message the session turned away (the driver counts and logs it).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refused {
    #[error("duplicate observation {0}")]
    DuplicateObservation(u64),
    #[error("duplicate answer to observation {0}")]
    DuplicateAnswer(u64),
    #[error("the session is over")]
    Finished,
    #[error("a person's feedback {0} again (a replay)")]
    DuplicateFeedback(u64),
    #[error("{0} feedback messages already wait for one decision: more is a flood, not teaching")]
    Flood(usize),
    #[error("feedback from a {got:?} teacher in a run taught by a {expected:?} one")]
    WrongSource {
        got: FeedbackSource,
        expected: FeedbackSource,
    },
}

/// The longest wait between two actions of a person's test episode (ms): slow enough to be
/// watched, quick enough that a 100-action test takes under a minute.
pub const TEST_WAIT_MS: u32 = 500;

/// The most feedback messages that may wait for one decision: in lockstep one does; a person
/// sends a few a second (the gateway allows 10); what comes beyond is refused, so that the
/// decision's credits stay within what a message may carry.
pub const MAX_PENDING_FEEDBACK: usize = 64;

pub struct LearnerSession {
    learner: Learner,
    pacing: Pacing,
    /// Who teaches the run: feedback from another kind of teacher is not its teacher's.
    teacher: FeedbackSource,
    /// Observations not yet answered (at most a few: a plain vector, which keeps its
    /// allocation from step to step).
    observations: Vec<Observation>,
    /// Feedback not yet consumed, with its arrival time.
    feedback: Vec<Inbound>,
    /// The sequence numbers of a person's feedback taken so far: a replay is credited once.
    human_seqs: std::collections::HashSet<u64>,
    /// The feedback handed to the next decision (kept to reuse its allocation).
    consumed: Vec<Inbound>,
    /// Real time: the earliest moment (µs) of the next decision.
    not_before: Option<u64>,
    /// A resumed session ([`Resume`]): when each replayed decision was first taken, from step 0;
    /// decision `k` below its length is taken as soon as its observation is in, at that time.
    replayed_us: Vec<u64>,
    /// What each replayed decision took, by step.
    replayed_took: std::collections::HashMap<u64, Vec<Inbound>>,
    out: VecDeque<Output>,
    finished: bool,
    /// Lockstep: the times the learner credits by ([`LockstepClock`]).
    clock: LockstepClock,
}

impl LearnerSession {
    pub fn new(spec: &RunSpec) -> Result<Self, LearnerError> {
        Self::resume(spec, None)
    }

    /// A session that carries on a person's earlier attempt (`resume`): from the same seed, it
    /// takes the decisions the earlier one took, each with the feedback that decision took and at
    /// the time it was taken, as fast as the environment answers, so that it decides the same;
    /// then it goes on in real time, first with what the person sent that no decision took yet.
    pub fn resume(spec: &RunSpec, resume: Option<&Resume>) -> Result<Self, LearnerError> {
        let mut s = Self::fresh(spec)?;
        let Some(r) = resume else {
            return Ok(s);
        };
        s.replayed_us = r.decided_us.clone();
        for (f, received_us, at) in &r.feedback {
            s.human_seqs.insert(f.seq);
            let inbound = Inbound {
                feedback: f.clone(),
                received_us: *received_us,
            };
            match at {
                Some(k) if (*k as usize) < s.replayed_us.len() => {
                    s.replayed_took.entry(*k).or_default().push(inbound)
                }
                _ => s.feedback.push(inbound),
            }
        }
        Ok(s)
    }

    fn fresh(spec: &RunSpec) -> Result<Self, LearnerError> {
        Ok(LearnerSession {
            learner: crate::registry::learner(spec)?,
            pacing: spec.protocol.pacing,
            teacher: if spec.taught_by_a_person() {
                FeedbackSource::Human
            } else {
                FeedbackSource::Simulated
            },
            observations: Vec::new(),
            feedback: Vec::new(),
            human_seqs: Default::default(),
            consumed: Vec::new(),
            not_before: None,
            replayed_us: Vec::new(),
            replayed_took: Default::default(),
            out: VecDeque::new(),
            finished: false,
            clock: LockstepClock::default(),
        })
    }

    pub fn learner(&self) -> &Learner {
        &self.learner
    }

    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// Queues a strategy change for the next decision (refused at once if this learner does
    /// not understand it).
    pub fn set_strategy(&mut self, spec: &PluginSpec) -> Result<(), LearnerError> {
        self.learner.set_strategy(spec)
    }

    /// An observation from the environment, arrived at `now_us`.
    pub fn handle_observation(&mut self, obs: Observation, now_us: u64) -> Result<(), Refused> {
        if self.finished {
            return Err(Refused::Finished);
        }
        if obs.step < self.learner.next_step()
            || self.observations.iter().any(|o| o.step == obs.step)
        {
            return Err(Refused::DuplicateObservation(obs.step));
        }
        self.observations.push(obs);
        self.advance(now_us);
        Ok(())
    }

    /// A feedback message (simulated or a person's), arrived at `received_us`.
    pub fn handle_feedback(&mut self, f: Feedback, received_us: u64) -> Result<(), Refused> {
        if self.finished {
            return Err(Refused::Finished);
        }
        if f.source != self.teacher {
            return Err(Refused::WrongSource {
                got: f.source,
                expected: self.teacher,
            });
        }
        if self.pacing == Pacing::Lockstep
            && f.source == FeedbackSource::Simulated
            && (f.step < self.learner.next_step()
                || self
                    .feedback
                    .iter()
                    .any(|g| g.feedback.source == f.source && g.feedback.step == f.step))
        {
            return Err(Refused::DuplicateAnswer(f.step));
        }
        if f.source == FeedbackSource::Human && !self.human_seqs.insert(f.seq) {
            return Err(Refused::DuplicateFeedback(f.seq));
        }
        if self.feedback.len() >= MAX_PENDING_FEEDBACK {
            return Err(Refused::Flood(self.feedback.len()));
        }
        self.feedback.push(Inbound {
            feedback: f,
            received_us,
        });
        self.advance(received_us);
        Ok(())
    }

    /// The moment (µs) at which [`Self::handle_timeout`] should be called, if any.
    pub fn poll_timeout(&self) -> Option<u64> {
        self.not_before
    }

    /// Takes every decision that is due at `now_us`.
    pub fn handle_timeout(&mut self, now_us: u64) {
        if self.not_before.is_some_and(|t| t <= now_us) {
            self.advance(now_us);
        }
    }

    /// The next message to publish.
    pub fn poll_output(&mut self) -> Option<Output> {
        self.out.pop_front()
    }

    /// Whether decision `next_step` can be taken at `now_us`; `Err(t)` when it must wait
    /// until `t`.
    fn ready(&self, now_us: u64) -> Result<bool, u64> {
        let k = self.learner.next_step();
        let Some(obs) = self.observations.iter().find(|o| o.step == k) else {
            return Ok(false);
        };
        if (k as usize) < self.replayed_us.len() {
            return Ok(true);
        }
        if !obs.expects_feedback() {
            // A person watches the test episode, so in real time it is paced too; a simulated
            // teacher's test plays at once.
            let watched = self.teacher == FeedbackSource::Human && obs.phase == Phase::Test;
            return match self.not_before {
                Some(t) if watched && t > now_us => Err(t),
                _ => Ok(true),
            };
        }
        match self.pacing {
            Pacing::Lockstep => Ok(self
                .feedback
                .iter()
                .any(|f| f.feedback.source == FeedbackSource::Simulated && f.feedback.step == k)),
            Pacing::RealTime { .. } => match self.not_before {
                Some(t) if t > now_us => Err(t),
                _ => Ok(true),
            },
        }
    }

    /// Takes every decision that can be taken now.
    fn advance(&mut self, now_us: u64) {
        while !self.finished {
            match self.ready(now_us) {
                Ok(true) => {}
                Ok(false) => return,
                Err(t) => {
                    self.not_before = Some(t);
                    return;
                }
            }
            self.not_before = None;
            let k = self.learner.next_step();
            let at = self
                .observations
                .iter()
                .position(|o| o.step == k)
                .expect("ready");
            let obs = self.observations.swap_remove(at);
            self.consumed.clear();
            // A replayed decision: what it took the first time, at the time it was taken.
            let now_us = match self.replayed_us.get(k as usize) {
                Some(&then) => {
                    self.consumed = self.replayed_took.remove(&k).unwrap_or_default();
                    then
                }
                None => {
                    // Lockstep: the answers to this observation and any earlier, unconsumed
                    // feedback; later answers wait for their own observation. Real time: all
                    // of it.
                    let lockstep = self.pacing == Pacing::Lockstep;
                    let mut i = 0;
                    while i < self.feedback.len() {
                        if lockstep && self.feedback[i].feedback.step > k {
                            i += 1;
                        } else {
                            self.consumed.push(self.feedback.remove(i));
                        }
                    }
                    now_us
                }
            };
            // Lockstep: the learner credits by the lockstep clock's times (the answers' arrival
            // by their teacher's delay); the decision's record keeps the driver's.
            let learner_us = match self.pacing {
                Pacing::Lockstep => self.clock.decide(&mut self.consumed),
                Pacing::RealTime { .. } => now_us,
            };
            match self.learner.decide(&obs, &self.consumed, learner_us) {
                Ok((mut decision, changed)) => {
                    if let Some(d) = decision.as_mut() {
                        d.decided_us = now_us;
                    }
                    if let Some(c) = changed {
                        self.out.push_back(Output::StrategyChanged(c));
                    }
                    match decision {
                        Some(d) => {
                            self.out.push_back(Output::Decision(d));
                            if let Pacing::RealTime { wait_ms } = self.pacing {
                                let wait = if obs.phase == Phase::Test {
                                    wait_ms.min(TEST_WAIT_MS)
                                } else {
                                    wait_ms
                                };
                                self.not_before = Some(now_us + u64::from(wait) * 1000);
                            }
                        }
                        None => {
                            self.finished = true;
                            self.observations.clear();
                            self.feedback.clear();
                            self.out.push_back(Output::Finished);
                        }
                    }
                }
                Err(LearnerError::Failed(why)) => {
                    self.finished = true;
                    self.observations.clear();
                    self.feedback.clear();
                    self.out.push_back(Output::Failed(self.learner.fail(why)));
                }
                Err(e) => {
                    self.out.push_back(Output::Refused(e));
                    return;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use tutelage_schemas::{ActionId, AvailableAction, Phase, RunId, SessionStatus, StateIndex};

    /// A lockstep run taught by a simulated teacher, a real-time one by a person.
    fn spec(pacing: Pacing) -> RunSpec {
        let named = PluginSpec::named;
        let teacher = match pacing {
            Pacing::Lockstep => "oracle",
            Pacing::RealTime { .. } => tutelage_schemas::spec::HUMAN,
        };
        let mut spec = RunSpec::lone(
            "r",
            named("kitchen"),
            named("q-learning"),
            named("symmetric"),
            named(teacher),
        );
        spec.protocol.pacing = pacing;
        spec
    }

    fn obs(step: u64) -> Observation {
        Observation {
            run: RunId::new("r").unwrap(),
            seq: step + 1,
            step,
            phase: Phase::Training,
            episode: 0,
            state: StateIndex(3),
            actions: vec![AvailableAction {
                id: ActionId(0),
                objects: 0,
            }],
            undo: None,
            transition: None,
            status: SessionStatus::Running,
            asking: false,
        }
    }

    fn answer(step: u64, source: FeedbackSource) -> Feedback {
        Feedback {
            run: RunId::new("r").unwrap(),
            seq: step + 1,
            step,
            reward: None,
            guidance: None,
            end_training: false,
            source,
            sent_at_us: 0,
            delay_us: None,
        }
    }

    fn decisions(s: &mut LearnerSession) -> Vec<u64> {
        std::iter::from_fn(|| s.poll_output())
            .filter_map(|o| match o {
                Output::Decision(d) => Some(d.step),
                _ => None,
            })
            .collect()
    }

    /// A lockstep TAMER session taught the same answers (a reward of 1 to every observation,
    /// each 0.6 s after it was shown), with its delay window 0.2–0.8 s and 1–9 s: the lockstep
    /// clock gives the rewards their times, so the window decides which actions they are about.
    /// With 0.2–0.8 s the answer to observation k is shared by actions k − 1 (2/3) and k − 2
    /// (1/3); with 1–9 s it falls before action k − 1 began, on the actions before it.
    fn tamer_lockstep_credits(window: (f64, f64)) -> Vec<(u64, u64, f64)> {
        let mut spec = spec(Pacing::Lockstep);
        spec.learner = PluginSpec::named("tamer")
            .with("min_delay_s", window.0)
            .with("max_delay_s", window.1);
        spec.strategy = PluginSpec::named("tamer");
        let mut s = LearnerSession::new(&spec).unwrap();
        let mut credits = Vec::new();
        for k in 0..12 {
            s.handle_observation(obs(k), 0).unwrap();
            let mut a = answer(k, FeedbackSource::Simulated);
            a.reward = Some(1.0);
            a.delay_us = Some(600_000);
            // The machine's clock, which must not matter in lockstep.
            s.handle_feedback(a, 1_000 * k).unwrap();
            while let Some(o) = s.poll_output() {
                if let Output::Decision(d) = o {
                    assert_eq!(
                        d.decided_us,
                        1_000 * k,
                        "the record keeps the driver's clock"
                    );
                    credits.extend(d.credits.iter().map(|c| (d.step, c.step, c.reward)));
                }
            }
        }
        credits
    }

    #[test]
    fn in_lockstep_tamers_window_decides_what_a_reward_is_credited_to() {
        let near = tamer_lockstep_credits((0.2, 0.8));
        let far = tamer_lockstep_credits((1.0, 9.0));
        assert_ne!(near, far, "a wider window changes what is credited");
        // Observation 5's answer, 0.2–0.8 s window: 2/3 to action 4, 1/3 to action 3.
        let at = |c: &[(u64, u64, f64)], k| -> Vec<(u64, f64)> {
            c.iter()
                .filter(|(d, ..)| *d == k)
                .map(|&(_, s, r)| (s, r))
                .collect()
        };
        let near5 = at(&near, 5);
        assert_eq!(near5.len(), 2, "{near5:?}");
        assert!(near5
            .iter()
            .any(|&(s, r)| s == 4 && (r - 2.0 / 3.0).abs() < 1e-9));
        assert!(near5
            .iter()
            .any(|&(s, r)| s == 3 && (r - 1.0 / 3.0).abs() < 1e-9));
        // 1–9 s, observation 11 (its window, 8 s wide, after the session began): nothing to
        // action 10, which began after the window's end; all of the reward to older actions.
        let far11 = at(&far, 11);
        assert!(
            !far11.is_empty() && far11.iter().all(|&(s, _)| s < 10),
            "{far11:?}"
        );
        assert!((far11.iter().map(|&(_, r)| r).sum::<f64>() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn lockstep_decides_once_the_observation_and_its_answer_are_both_in_whatever_their_order() {
        let mut s = LearnerSession::new(&spec(Pacing::Lockstep)).unwrap();
        // The answer to observation 1 before observation 1, and observation 1 before 0's answer.
        s.handle_observation(obs(0), 0).unwrap();
        s.handle_feedback(answer(1, FeedbackSource::Simulated), 0)
            .unwrap();
        s.handle_observation(obs(1), 0).unwrap();
        assert_eq!(decisions(&mut s), Vec::<u64>::new());
        s.handle_feedback(answer(0, FeedbackSource::Simulated), 0)
            .unwrap();
        assert_eq!(decisions(&mut s), vec![0, 1]);
        assert_eq!(s.poll_timeout(), None, "lockstep sets no timer");
        // Duplicates are refused, and change nothing.
        assert_eq!(
            s.handle_observation(obs(1), 0),
            Err(Refused::DuplicateObservation(1))
        );
        assert_eq!(
            s.handle_feedback(answer(1, FeedbackSource::Simulated), 0),
            Err(Refused::DuplicateAnswer(1))
        );
        // A person's feedback in a run a simulated teacher teaches is not its teacher's: refused,
        // and it changes nothing.
        s.handle_observation(obs(2), 0).unwrap();
        assert_eq!(
            s.handle_feedback(answer(2, FeedbackSource::Human), 0),
            Err(Refused::WrongSource {
                got: FeedbackSource::Human,
                expected: FeedbackSource::Simulated
            })
        );
        assert_eq!(decisions(&mut s), Vec::<u64>::new());
        s.handle_feedback(answer(2, FeedbackSource::Simulated), 0)
            .unwrap();
        let d: Vec<Output> = std::iter::from_fn(|| s.poll_output()).collect();
        let [Output::Decision(d)] = &d[..] else {
            panic!("{d:?}")
        };
        assert!(d.credits.is_empty(), "nothing of the refused feedback");
    }

    #[test]
    fn real_time_decides_wait_ms_after_the_previous_decision_with_what_arrived_by_then() {
        let mut s = LearnerSession::new(&spec(Pacing::RealTime { wait_ms: 1000 })).unwrap();
        s.handle_observation(obs(0), 5_000).unwrap();
        assert_eq!(
            decisions(&mut s),
            vec![0],
            "the first decision waits for nothing"
        );
        s.handle_observation(obs(1), 5_100).unwrap();
        assert_eq!(s.poll_timeout(), Some(1_005_000));
        s.handle_feedback(answer(0, FeedbackSource::Human), 400_000)
            .unwrap();
        s.handle_timeout(1_004_999);
        assert_eq!(decisions(&mut s), Vec::<u64>::new(), "not yet");
        s.handle_timeout(1_005_000);
        let out: Vec<Output> = std::iter::from_fn(|| s.poll_output()).collect();
        let [Output::Decision(d)] = &out[..] else {
            panic!("{out:?}")
        };
        assert_eq!((d.step, d.decided_us), (1, 1_005_000));
        assert_eq!(s.poll_timeout(), Some(2_005_000));
    }

    /// An observation with no action on offer is refused by the shell, with its step, whatever
    /// the learner: no learner is asked to choose among none, and the session goes on waiting.
    #[test]
    fn an_observation_offering_no_action_is_refused_for_every_learner() {
        for (learner, strategy) in [
            ("q-learning", "symmetric"),
            ("tamer", "tamer"),
            ("sabl", "sabl"),
            ("coach", "coach"),
            ("goal-hypothesis", "refine"),
        ] {
            let mut spec = spec(Pacing::RealTime { wait_ms: 1000 });
            spec.learner = PluginSpec::named(learner);
            spec.strategy = PluginSpec::named(strategy);
            let mut s = LearnerSession::new(&spec).unwrap();
            let mut o = obs(0);
            o.actions.clear();
            s.handle_observation(o, 5_000).unwrap();
            let out: Vec<Output> = std::iter::from_fn(|| s.poll_output()).collect();
            assert!(
                matches!(&out[..], [Output::Refused(LearnerError::NoAction(0))]),
                "{learner}: {out:?}"
            );
            assert!(!s.is_finished(), "{learner}");
        }
    }

    /// A person watches the test episode: in real time its actions come at most
    /// [`TEST_WAIT_MS`] apart (not all at once); a simulated teacher's test plays at once.
    #[test]
    fn a_persons_test_is_paced_to_be_watched_and_a_simulated_one_is_not() {
        let test_obs = |step: u64| {
            let mut o = obs(step);
            o.phase = Phase::Test;
            o
        };
        let mut s = LearnerSession::new(&spec(Pacing::RealTime { wait_ms: 2000 })).unwrap();
        s.handle_observation(test_obs(0), 0).unwrap();
        assert_eq!(decisions(&mut s), vec![0]);
        s.handle_observation(test_obs(1), 10).unwrap();
        assert_eq!(decisions(&mut s), Vec::<u64>::new(), "not at once");
        assert_eq!(s.poll_timeout(), Some(u64::from(TEST_WAIT_MS) * 1000));
        s.handle_timeout(u64::from(TEST_WAIT_MS) * 1000);
        assert_eq!(decisions(&mut s), vec![1]);

        let mut simulated = spec(Pacing::RealTime { wait_ms: 2000 });
        simulated.teacher = PluginSpec::named("oracle");
        let mut s = LearnerSession::new(&simulated).unwrap();
        s.handle_observation(test_obs(0), 0).unwrap();
        s.handle_observation(test_obs(1), 10).unwrap();
        assert_eq!(
            decisions(&mut s),
            vec![0, 1],
            "a simulated teacher's test at once"
        );
    }

    /// A person's replayed message is credited once, and a flood between two decisions is
    /// refused beyond [`MAX_PENDING_FEEDBACK`]: the next decision stays a valid message.
    #[test]
    fn a_replay_counts_once_and_a_flood_is_cut() {
        let mut s = LearnerSession::new(&spec(Pacing::RealTime { wait_ms: 1000 })).unwrap();
        s.handle_observation(obs(0), 0).unwrap();
        let mut f = answer(0, FeedbackSource::Human);
        f.reward = Some(0.5);
        s.handle_feedback(f.clone(), 10).unwrap();
        assert_eq!(s.handle_feedback(f, 11), Err(Refused::DuplicateFeedback(1)));
        let refused = (2..1000)
            .filter(|&q| {
                let mut g = answer(0, FeedbackSource::Human);
                g.seq = q;
                g.reward = Some(0.1);
                s.handle_feedback(g, 12).is_err()
            })
            .count();
        assert_eq!(refused, 998 - (MAX_PENDING_FEEDBACK - 1));
        s.handle_timeout(2_000_000);
        let d = std::iter::from_fn(|| s.poll_output())
            .find_map(|o| match o {
                Output::Decision(d) => Some(d),
                _ => None,
            })
            .expect("a decision");
        use tutelage_schemas::validate::Validate;
        d.validate().expect("the decision is a valid message");
    }

    /// A person's session resumed on a fresh learner from what its decisions took: the replayed
    /// decisions are the first ones, message for message (the same choices from the same seed,
    /// the same credits, the same times), and what no decision took yet goes to the next one.
    #[test]
    fn a_resumed_session_decides_again_exactly_what_the_first_decided() {
        let spec = spec(Pacing::RealTime { wait_ms: 1000 });
        let wide = |step: u64| Observation {
            actions: (0..6)
                .map(|a| AvailableAction {
                    id: ActionId(a),
                    objects: 0,
                })
                .collect(),
            ..obs(step)
        };
        let reward = |seq: u64, step: u64, r: f64| Feedback {
            reward: Some(r),
            seq,
            ..answer(step, FeedbackSource::Human)
        };
        let mut first = LearnerSession::new(&spec).unwrap();
        let (mut decided, mut sent) = (Vec::new(), Vec::new());
        for k in 0..12u64 {
            let t = 5_000 + k * 1_000_000;
            first.handle_observation(wide(k), t).unwrap();
            if k % 3 == 1 {
                let f = reward(
                    sent.len() as u64 + 1,
                    k,
                    if k % 2 == 0 { 0.5 } else { -0.7 },
                );
                sent.push(f.clone());
                first.handle_feedback(f, t + 300_000).unwrap();
            }
            first.handle_timeout(t + 1_000_000);
            decided.extend(
                std::iter::from_fn(|| first.poll_output()).filter_map(|o| match o {
                    Output::Decision(d) => Some(d),
                    _ => None,
                }),
            );
        }
        assert!(decided.len() >= 10, "{}", decided.len());
        // The learner dies after decision 7: what the decisions up to it took, and when.
        let kept = &decided[..8];
        let mut feedback: Vec<(Feedback, u64, Option<u64>)> = sent
            .iter()
            .filter_map(|f| {
                kept.iter().find_map(|d| {
                    d.took
                        .iter()
                        .find(|t| t.seq == f.seq)
                        .map(|t| (f.clone(), t.received_us, Some(d.step)))
                })
            })
            .collect();
        assert!(feedback.len() >= 2, "{feedback:?}");
        // And a reward the person sent that no decision took.
        let late = reward(99, 7, 0.9);
        feedback.push((late.clone(), 7_900_000, None));
        let resume = Resume {
            decided_us: kept.iter().map(|d| d.decided_us).collect(),
            feedback,
        };
        let mut second = LearnerSession::resume(&spec, Some(&resume)).unwrap();
        let mut again = Vec::new();
        for k in 0..9u64 {
            second.handle_observation(wide(k), 50_000_000 + k).unwrap();
            again.extend(
                std::iter::from_fn(|| second.poll_output()).filter_map(|o| match o {
                    Output::Decision(d) => Some(d),
                    _ => None,
                }),
            );
        }
        assert_eq!(&again[..8], kept, "the replayed decisions");
        // The next one is live: at once (its wait is long over), taking the reward no decision took.
        assert_eq!(again.len(), 9);
        assert_eq!(again[8].step, 8);
        assert_eq!(again[8].decided_us, 50_000_008);
        assert_eq!(
            again[8].took.iter().map(|t| t.seq).collect::<Vec<_>>(),
            vec![99]
        );
        // The page's copy of a message already taken is a replay.
        assert_eq!(
            second.handle_feedback(late, 50_000_009),
            Err(Refused::DuplicateFeedback(99))
        );
    }

    #[test]
    fn a_finished_session_says_so_once_and_refuses_what_comes_after() {
        let mut s = LearnerSession::new(&spec(Pacing::Lockstep)).unwrap();
        let mut last = obs(0);
        last.status = SessionStatus::Finished {
            test_success: true,
            test_actions: 1,
        };
        last.phase = Phase::Test;
        s.handle_observation(last, 0).unwrap();
        assert_eq!(s.poll_output(), Some(Output::Finished));
        assert_eq!(s.poll_output(), None);
        assert!(s.is_finished());
        assert_eq!(s.handle_observation(obs(1), 0), Err(Refused::Finished));
    }
}
