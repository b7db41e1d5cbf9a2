//! The learner service's core: one run's agent, from observations and feedback to decisions.
//!
//! Per decision it (1) credits the teacher's rewards: each to the action the credit-assignment
//! rule names — the latest action's rewards join the environment's reward in the regular
//! update (the sum clamped to [−1, 1]); a reward about an older action gets an update of its
//! own, on that action's stored transition; (2) applies a pending strategy change (the step
//! boundary of hot-swapping); (3) chooses: the teacher's guidance first, then the strategy's
//! override, then the softmax policy; in the test phase the greedy policy, with no learning.
//! Time is an input (microseconds), so the core stays free of clocks.

use crate::credit::{make_credit, CreditAssignment};
use crate::qtable::{QParams, QTable, Update};
use crate::strategy::{make_strategy, Choice, Cycle, FeedbackStrategy};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use tutelage_schemas::seed::derive;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{
    ActionId, ChosenBy, Command, Credit, Decision, Feedback, Observation, Phase, RunId, RunSpec,
    SessionStatus, StrategyChanged,
};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Param(#[from] ParamError),
    #[error("observation {got} arrived while {expected} was expected")]
    OutOfOrder { expected: u64, got: u64 },
    #[error("observation {0} offers no action")]
    NoAction(u64),
}

/// A feedback message as the learner received it.
#[derive(Debug, Clone, PartialEq)]
pub struct Inbound {
    pub feedback: Feedback,
    /// When it arrived, µs on the learner's clock (0 in lockstep, where time does not matter).
    pub received_us: u64,
}

/// How many past actions a late reward can still be credited to.
const HISTORY: usize = 64;

/// A learner plugin, as the service and the in-memory runner hold it.
pub trait Agent: Send {
    /// Answers an observation (see [`LearnerCore::decide`]).
    fn decide(
        &mut self,
        obs: &Observation,
        feedback: &[Inbound],
        now_us: u64,
    ) -> Result<(Option<Decision>, Option<StrategyChanged>), LearnerError>;
    /// Queues a strategy change for the next decision.
    fn set_strategy(&mut self, spec: &PluginSpec) -> Result<(), LearnerError>;
    /// The next observation expected.
    fn next_step(&self) -> u64;
}

/// The learner registry: the run's `learner` plugin.
pub fn make_agent(spec: &RunSpec) -> Result<Box<dyn Agent>, LearnerError> {
    match spec.learner.name.as_str() {
        "goal-hypothesis" => Ok(Box::new(crate::goal::GoalCore::new(spec)?)),
        _ => Ok(Box::new(LearnerCore::new(spec)?)),
    }
}

impl Agent for LearnerCore {
    fn decide(
        &mut self,
        obs: &Observation,
        feedback: &[Inbound],
        now_us: u64,
    ) -> Result<(Option<Decision>, Option<StrategyChanged>), LearnerError> {
        LearnerCore::decide(self, obs, feedback, now_us)
    }
    fn set_strategy(&mut self, spec: &PluginSpec) -> Result<(), LearnerError> {
        LearnerCore::set_strategy(self, spec)
    }
    fn next_step(&self) -> u64 {
        LearnerCore::next_step(self)
    }
}

pub struct LearnerCore {
    run: RunId,
    params: QParams,
    q: QTable,
    strategy: Box<dyn FeedbackStrategy>,
    /// A strategy change waiting for the next step boundary.
    pending: Option<Box<dyn FeedbackStrategy>>,
    credit: Box<dyn CreditAssignment>,
    rng: ChaCha8Rng,
    seq: u64,
    /// The next observation expected.
    next_step: u64,
    /// The previous decision's action, when it was one.
    last_action: Option<ActionId>,
    /// Recent actions: (step, taken at µs), oldest first.
    recent: VecDeque<(u64, u64)>,
    /// Transitions of recent training actions, for rewards credited late.
    transitions: VecDeque<(u64, Update)>,
}

impl LearnerCore {
    pub fn new(spec: &RunSpec) -> Result<Self, LearnerError> {
        Ok(LearnerCore {
            run: spec.run.clone(),
            params: QParams::from_spec(&spec.learner)?,
            q: QTable::default(),
            strategy: make_strategy(&spec.strategy)?,
            pending: None,
            credit: make_credit(&spec.protocol.credit)?,
            rng: ChaCha8Rng::seed_from_u64(derive(spec.seed, "learner")),
            seq: 0,
            next_step: 0,
            last_action: None,
            recent: VecDeque::new(),
            transitions: VecDeque::new(),
        })
    }

    pub fn q(&self) -> &QTable {
        &self.q
    }

    pub fn strategy_name(&self) -> &'static str {
        self.strategy.name()
    }

    /// The next observation this learner expects.
    pub fn next_step(&self) -> u64 {
        self.next_step
    }

    /// Queues a strategy change for the next decision. The spec is validated now, so a bad
    /// change is refused at once and the running strategy stays.
    pub fn set_strategy(&mut self, spec: &PluginSpec) -> Result<(), LearnerError> {
        self.pending = Some(make_strategy(spec)?);
        Ok(())
    }

    /// Answers an observation given the feedback received for it (in lockstep: the teacher's
    /// one answer; in real time: everything received since the last decision), at `now_us`.
    /// Returns the decision (none once the session is finished) and the strategy change that
    /// took effect.
    pub fn decide(
        &mut self,
        obs: &Observation,
        feedback: &[Inbound],
        now_us: u64,
    ) -> Result<(Option<Decision>, Option<StrategyChanged>), LearnerError> {
        if obs.step != self.next_step {
            return Err(LearnerError::OutOfOrder {
                expected: self.next_step,
                got: obs.step,
            });
        }
        self.next_step += 1;
        for f in feedback {
            self.strategy.on_feedback(&f.feedback);
        }
        // 1. Credit the teacher's rewards, and the previous action.
        let training = obs.transition.filter(|t| t.phase == Phase::Training);
        let latest = training.map(|_| obs.step - 1);
        let mut credits = Vec::new();
        let mut teacher = 0.0;
        for f in feedback {
            let Some(r) = f.feedback.reward else { continue };
            if self.recent.is_empty() {
                continue;
            }
            let step = self
                .credit
                .assign(f.received_us, self.recent.make_contiguous());
            if Some(step) == latest {
                teacher += r;
            } else if let Some((_, u)) = self.transitions.iter().find(|(k, _)| *k == step) {
                let u = Update { reward: r, ..*u };
                self.strategy.update(&mut self.q, &u, &self.params);
            } else {
                continue;
            }
            credits.push(Credit {
                source: f.feedback.source,
                feedback_seq: f.feedback.seq,
                step,
                reward: r,
            });
        }
        let mut credited = None;
        if let (Some(t), Some(k)) = (training, latest) {
            let reward = (t.env_reward + teacher).clamp(-1.0, 1.0);
            if !t.outcome.ends_episode() {
                self.q.ensure(obs.state, &obs.actions);
            }
            let u = Update {
                from: t.from,
                action: t.action,
                reward,
                to: t.to,
                terminal: t.outcome.terminated(),
            };
            self.strategy.update(&mut self.q, &u, &self.params);
            self.transitions.push_back((k, Update { reward: 0.0, ..u }));
            if self.transitions.len() > HISTORY {
                self.transitions.pop_front();
            }
            credited = Some(reward);
        }
        let last_action = self.last_action.take();
        if matches!(obs.status, SessionStatus::Finished { .. }) {
            return Ok((None, None));
        }
        // 2. The step boundary: a queued strategy takes over here.
        let changed = self.pending.take().map(|new| {
            let from = std::mem::replace(&mut self.strategy, new);
            self.seq += 1;
            StrategyChanged {
                run: self.run.clone(),
                seq: self.seq,
                step: obs.step,
                from: from.name().to_owned(),
                to: self.strategy.spec(),
            }
        });
        // 3. Choose.
        let end = feedback.iter().any(|f| f.feedback.end_training);
        let guidance = feedback.iter().rev().find_map(|f| f.feedback.guidance);
        let command = if end && obs.phase == Phase::Training {
            Command::EndTraining
        } else {
            let ids: Vec<ActionId> = obs.actions.iter().map(|a| a.id).collect();
            if ids.is_empty() {
                return Err(LearnerError::NoAction(obs.step));
            }
            let choice = if obs.phase == Phase::Test {
                Choice::Act(
                    self.q.greedy(obs.state, &ids, &mut self.rng),
                    ChosenBy::Greedy,
                )
            } else {
                self.q.ensure(obs.state, &obs.actions);
                let guided: Vec<ActionId> = guidance
                    .map(|o| {
                        obs.actions
                            .iter()
                            .filter(|a| a.involves(o))
                            .map(|a| a.id)
                            .collect()
                    })
                    .unwrap_or_default();
                let cycle = Cycle {
                    obs,
                    last_reward: credited,
                    last_action,
                };
                if !guided.is_empty() {
                    let a =
                        self.q
                            .softmax(obs.state, &guided, self.params.temperature, &mut self.rng);
                    Choice::Act(a, ChosenBy::Guidance)
                } else if let Some(choice) = self.strategy.choose(&cycle) {
                    choice
                } else {
                    let a = self
                        .q
                        .softmax(obs.state, &ids, self.params.temperature, &mut self.rng);
                    Choice::Act(a, ChosenBy::Policy)
                }
            };
            match choice {
                Choice::AskGuidance => Command::AskGuidance,
                Choice::Act(action, chosen_by) => {
                    self.last_action = Some(action);
                    if obs.phase == Phase::Training {
                        self.recent.push_back((obs.step, now_us));
                        if self.recent.len() > HISTORY {
                            self.recent.pop_front();
                        }
                    }
                    Command::Act { action, chosen_by }
                }
            }
        };
        self.seq += 1;
        let decision = Decision {
            run: self.run.clone(),
            seq: self.seq,
            step: obs.step,
            command,
            strategy: self.strategy.name().to_owned(),
            credited,
            credits,
            decided_us: now_us,
            belief: None,
        };
        Ok((Some(decision), changed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tutelage_schemas::spec::SessionProtocol;
    use tutelage_schemas::{AvailableAction, FeedbackSource, Outcome, StateIndex, Transition};

    fn spec(strategy: PluginSpec) -> RunSpec {
        RunSpec {
            run: RunId::new("r").unwrap(),
            experiment: "e".into(),
            condition: "c".into(),
            seed: 1,
            teacher_index: 0,
            environment: PluginSpec::named("kitchen"),
            learner: PluginSpec::named("q-learning"),
            strategy,
            teacher: PluginSpec::named("oracle"),
            protocol: SessionProtocol::default(),
        }
    }

    const A: ActionId = ActionId(2);
    const UNDO_A: ActionId = ActionId(7);
    const OTHER: ActionId = ActionId(0);

    fn obs(step: u64, transition: Option<Transition>, undo: Option<ActionId>) -> Observation {
        Observation {
            run: RunId::new("r").unwrap(),
            seq: step + 1,
            step,
            phase: Phase::Training,
            episode: 0,
            state: StateIndex(10 + step as u32),
            actions: [OTHER, A, UNDO_A]
                .iter()
                .map(|&id| AvailableAction { id, objects: 0 })
                .collect(),
            undo,
            transition,
            status: SessionStatus::Running,
            asking: false,
        }
    }

    fn inb(feedback: Feedback) -> Inbound {
        Inbound {
            feedback,
            received_us: 0,
        }
    }

    fn reward(step: u64, r: Option<f64>) -> Feedback {
        Feedback {
            run: RunId::new("r").unwrap(),
            seq: step + 1,
            step,
            reward: r,
            guidance: None,
            end_training: false,
            source: FeedbackSource::Simulated,
            sent_at_us: 0,
        }
    }

    /// Plays decision 0, then answers observation 1 (the result of `action`) with `r`.
    fn second_choice(
        strategy: &str,
        action_outcome: Outcome,
        undo: Option<ActionId>,
        r: Option<f64>,
    ) -> Command {
        let mut l = LearnerCore::new(&spec(PluginSpec::named(strategy))).unwrap();
        let o0 = obs(0, None, None);
        let (d0, _) = l.decide(&o0, &[inb(reward(0, None))], 0).unwrap();
        let Command::Act { action, .. } = d0.unwrap().command else {
            panic!()
        };
        let t = Transition {
            phase: Phase::Training,
            from: o0.state,
            action,
            to: StateIndex(11),
            env_reward: 0.0,
            outcome: action_outcome,
        };
        let (d1, _) = l
            .decide(&obs(1, Some(t), undo), &[inb(reward(1, r))], 0)
            .unwrap();
        d1.unwrap().command
    }

    #[test]
    fn algorithm_1_undoes_after_a_negative_reward_for_a_reversible_action() {
        for _ in 0..20 {
            assert_eq!(
                second_choice("undo", Outcome::Continue, Some(UNDO_A), Some(-0.5)),
                Command::Act {
                    action: UNDO_A,
                    chosen_by: ChosenBy::Undo
                }
            );
        }
    }

    #[test]
    fn algorithm_1_does_not_undo_otherwise() {
        let not_undo = |c: Command| {
            matches!(
                c,
                Command::Act {
                    chosen_by: ChosenBy::Policy,
                    ..
                }
            )
        };
        // At the threshold or above it, the policy chooses.
        assert!(not_undo(second_choice(
            "undo",
            Outcome::Continue,
            Some(UNDO_A),
            Some(-0.25)
        )));
        assert!(not_undo(second_choice(
            "undo",
            Outcome::Continue,
            Some(UNDO_A),
            Some(0.8)
        )));
        assert!(not_undo(second_choice(
            "undo",
            Outcome::Continue,
            Some(UNDO_A),
            None
        )));
        // After USE the environment offers no undo.
        assert!(not_undo(second_choice(
            "undo",
            Outcome::Continue,
            None,
            Some(-1.0)
        )));
        // The symmetric baseline never overrides.
        assert!(not_undo(second_choice(
            "symmetric",
            Outcome::Continue,
            Some(UNDO_A),
            Some(-1.0)
        )));
    }

    #[test]
    fn the_undo_threshold_is_a_parameter() {
        let mut l =
            LearnerCore::new(&spec(PluginSpec::named("undo").with("threshold", -0.9))).unwrap();
        let o0 = obs(0, None, None);
        let Command::Act { action, .. } = l
            .decide(&o0, &[inb(reward(0, None))], 0)
            .unwrap()
            .0
            .unwrap()
            .command
        else {
            panic!()
        };
        let t = Transition {
            phase: Phase::Training,
            from: o0.state,
            action,
            to: StateIndex(11),
            env_reward: 0.0,
            outcome: Outcome::Continue,
        };
        let c = l
            .decide(
                &obs(1, Some(t), Some(UNDO_A)),
                &[inb(reward(1, Some(-0.5)))],
                0,
            )
            .unwrap()
            .0
            .unwrap()
            .command;
        assert!(
            matches!(
                c,
                Command::Act {
                    chosen_by: ChosenBy::Policy,
                    ..
                }
            ),
            "-0.5 is above -0.9"
        );
        assert!(LearnerCore::new(&spec(PluginSpec::named("undo").with("treshold", -0.9))).is_err());
    }

    #[test]
    fn feedback_is_credited_with_the_environment_reward_and_clamped() {
        let mut l = LearnerCore::new(&spec(PluginSpec::named("symmetric"))).unwrap();
        let o0 = obs(0, None, None);
        let Command::Act { action, .. } = l
            .decide(&o0, &[inb(reward(0, None))], 0)
            .unwrap()
            .0
            .unwrap()
            .command
        else {
            panic!()
        };
        let t = Transition {
            phase: Phase::Training,
            from: o0.state,
            action,
            to: StateIndex(11),
            env_reward: -1.0,
            outcome: Outcome::Disaster,
        };
        let mut o1 = obs(1, Some(t), None);
        o1.state = StateIndex(10);
        let d = l
            .decide(&o1, &[inb(reward(1, Some(-0.7)))], 0)
            .unwrap()
            .0
            .unwrap();
        assert_eq!(d.credited, Some(-1.0));
        // Terminal: Q = 0 + 0.3 * (-1 - 0), no bootstrap.
        assert!((l.q().get(o0.state, action) + 0.3).abs() < 1e-12);
    }

    #[test]
    fn replacing_the_strategy_keeps_q_and_takes_effect_at_the_next_decision() {
        let mut l = LearnerCore::new(&spec(PluginSpec::named("symmetric"))).unwrap();
        let o0 = obs(0, None, None);
        let Command::Act { action, .. } = l
            .decide(&o0, &[inb(reward(0, None))], 0)
            .unwrap()
            .0
            .unwrap()
            .command
        else {
            panic!()
        };
        let t = Transition {
            phase: Phase::Training,
            from: o0.state,
            action,
            to: StateIndex(11),
            env_reward: 0.0,
            outcome: Outcome::Continue,
        };
        let o1 = obs(1, Some(t), Some(UNDO_A));
        assert!(l.set_strategy(&PluginSpec::named("nope")).is_err());
        l.set_strategy(&PluginSpec::named("undo")).unwrap();
        assert_eq!(
            l.strategy_name(),
            "symmetric",
            "not before the step boundary"
        );
        let (d, changed) = l.decide(&o1, &[inb(reward(1, Some(-0.9)))], 0).unwrap();
        let changed = changed.expect("the change is reported");
        assert_eq!(
            (
                changed.step,
                changed.from.as_str(),
                changed.to.name.as_str()
            ),
            (1, "symmetric", "undo")
        );
        let d = d.unwrap();
        assert_eq!(d.strategy, "undo");
        assert_eq!(
            d.command,
            Command::Act {
                action: UNDO_A,
                chosen_by: ChosenBy::Undo
            }
        );
        // The update of the step before the swap is in the table.
        assert!((l.q().get(o0.state, action) + 0.27).abs() < 1e-12);
    }

    #[test]
    fn a_late_reward_is_credited_to_the_action_it_was_about() {
        let mut s = spec(PluginSpec::named("symmetric"));
        s.protocol.credit = PluginSpec::named("delay-window");
        let mut l = LearnerCore::new(&s).unwrap();
        let o0 = obs(0, None, None);
        // Action 0 at t = 0 s, action 1 at t = 1 s.
        let Command::Act { action: a0, .. } = l.decide(&o0, &[], 0).unwrap().0.unwrap().command
        else {
            panic!()
        };
        let t0 = Transition {
            phase: Phase::Training,
            from: o0.state,
            action: a0,
            to: StateIndex(11),
            env_reward: 0.0,
            outcome: Outcome::Continue,
        };
        let o1 = obs(1, Some(t0), None);
        let Command::Act { action: a1, .. } =
            l.decide(&o1, &[], 1_000_000).unwrap().0.unwrap().command
        else {
            panic!()
        };
        let t1 = Transition {
            phase: Phase::Training,
            from: o1.state,
            action: a1,
            to: StateIndex(12),
            env_reward: 0.0,
            outcome: Outcome::Continue,
        };
        // A reward arriving at 1.1 s is 1.1 s after action 0 and 0.1 s after action 1: with the
        // 0.2-0.8 s window neither fits, so the latest action gets it.
        let late = Inbound {
            feedback: reward(2, Some(-0.5)),
            received_us: 1_100_000,
        };
        let d = l
            .decide(&obs(2, Some(t1), None), &[late], 1_200_000)
            .unwrap()
            .0
            .unwrap();
        assert_eq!(d.credits[0].step, 1);
        assert_eq!(d.credited, Some(-0.5));
        // A reward arriving at 1.6 s is 0.6 s after action 1... and 0.4 s after action 2 (at 1.2 s):
        // the latest action in the window is action 2; at 1.9 s, 0.7 s after... action 2 only.
        let Command::Act { action: a2, .. } = d.command else {
            panic!()
        };
        let t2 = Transition {
            phase: Phase::Training,
            from: StateIndex(12),
            action: a2,
            to: StateIndex(13),
            env_reward: 0.0,
            outcome: Outcome::Continue,
        };
        let before = l.q().get(o1.state, a1);
        let about_1 = Inbound {
            feedback: reward(3, Some(1.0)),
            received_us: 1_750_000,
        };
        let mut o3 = obs(3, Some(t2), None);
        o3.state = StateIndex(13);
        let d = l.decide(&o3, &[about_1], 1_900_000).unwrap().0.unwrap();
        // 0.75 s after action 1, 0.55 s after action 2: the latest in the window is action 2.
        assert_eq!(d.credits[0].step, 2);
        assert_eq!(l.q().get(o1.state, a1), before);
        let about_1 = Inbound {
            feedback: reward(4, Some(1.0)),
            received_us: 2_650_000,
        };
        // 0.75 s after action 3 (1.9 s)... make action 3 at 1.9 s the only one in the window.
        let Command::Act { action: a3, .. } = d.command else {
            panic!()
        };
        let t3 = Transition {
            phase: Phase::Training,
            from: StateIndex(13),
            action: a3,
            to: StateIndex(14),
            env_reward: 0.0,
            outcome: Outcome::Continue,
        };
        let mut o4 = obs(4, Some(t3), None);
        o4.state = StateIndex(14);
        let (d, _) = l.decide(&o4, &[], 2_500_000).unwrap();
        let Command::Act { action: a4, .. } = d.unwrap().command else {
            panic!()
        };
        let t4 = Transition {
            phase: Phase::Training,
            from: StateIndex(14),
            action: a4,
            to: StateIndex(15),
            env_reward: 0.0,
            outcome: Outcome::Continue,
        };
        let before = l.q().get(StateIndex(13), a3);
        let mut o5 = obs(5, Some(t4), None);
        o5.state = StateIndex(15);
        let d = l.decide(&o5, &[about_1], 2_700_000).unwrap().0.unwrap();
        // 0.75 s after action 3, 0.15 s after action 4: action 3, an older one, gets a late update.
        assert_eq!(d.credits[0].step, 3);
        assert_eq!(
            d.credited,
            Some(0.0),
            "the latest action got no teacher reward"
        );
        assert!(l.q().get(StateIndex(13), a3) > before);
    }

    /// Decision 0, then observation 1 (the result of decision 0) answered with `r`, under `refine`.
    fn refine_after(r: f64) -> (LearnerCore, Observation, Command) {
        let mut l = LearnerCore::new(&spec(PluginSpec::named("refine"))).unwrap();
        let o0 = obs(0, None, None);
        let Command::Act { action, .. } = l
            .decide(&o0, &[inb(reward(0, None))], 0)
            .unwrap()
            .0
            .unwrap()
            .command
        else {
            panic!()
        };
        let t = Transition {
            phase: Phase::Training,
            from: o0.state,
            action,
            to: StateIndex(11),
            env_reward: 0.0,
            outcome: Outcome::Continue,
        };
        let o1 = obs(1, Some(t), Some(UNDO_A));
        let c = l
            .decide(&o1, &[inb(reward(1, Some(r)))], 0)
            .unwrap()
            .0
            .unwrap()
            .command;
        (l, o1, c)
    }

    #[test]
    fn refine_asks_for_guidance_after_a_negative_reward_and_follows_it() {
        let (_, _, c) = refine_after(0.6);
        assert!(
            matches!(
                c,
                Command::Act {
                    chosen_by: ChosenBy::Policy,
                    ..
                }
            ),
            "no request after a positive reward"
        );
        let (mut l, o1, c) = refine_after(-0.6);
        assert_eq!(c, Command::AskGuidance);
        // The environment shows the same world again, asking; the teacher points at object 2.
        let mut o2 = Observation {
            step: 2,
            transition: None,
            asking: true,
            ..o1
        };
        o2.actions[1].objects = 0b100;
        let mut f = reward(2, None);
        f.guidance = Some(tutelage_schemas::ObjectId(2));
        let c = l.decide(&o2, &[inb(f)], 0).unwrap().0.unwrap().command;
        assert_eq!(
            c,
            Command::Act {
                action: A,
                chosen_by: ChosenBy::Guidance
            }
        );
    }

    #[test]
    fn refine_falls_back_to_undo_when_no_guidance_comes() {
        let (mut l, o1, c) = refine_after(-0.6);
        assert_eq!(c, Command::AskGuidance);
        let o2 = Observation {
            step: 2,
            transition: None,
            asking: true,
            ..o1
        };
        let c = l
            .decide(&o2, &[inb(reward(2, None))], 0)
            .unwrap()
            .0
            .unwrap()
            .command;
        assert_eq!(
            c,
            Command::Act {
                action: UNDO_A,
                chosen_by: ChosenBy::Undo
            }
        );
    }

    #[test]
    fn guidance_restricts_the_choice_to_the_objects_actions() {
        let mut l = LearnerCore::new(&spec(PluginSpec::named("symmetric"))).unwrap();
        let mut o0 = obs(0, None, None);
        o0.actions[1].objects = 0b100;
        let mut f = reward(0, None);
        f.guidance = Some(tutelage_schemas::ObjectId(2));
        let d = l.decide(&o0, &[inb(f)], 0).unwrap().0.unwrap();
        assert_eq!(
            d.command,
            Command::Act {
                action: A,
                chosen_by: ChosenBy::Guidance
            }
        );
    }
}
