//! The learner service's core: one run's agent, from observations and feedback to decisions.
//!
//! Per decision it (1) credits the reward of the previous action — the environment's reward
//! plus the teacher's, clamped to [−1, 1] — through the strategy's update, (2) applies a
//! pending strategy change (the step boundary of hot-swapping), (3) chooses: the teacher's
//! guidance first, then the strategy's override, then the softmax policy; in the test phase
//! the greedy policy, with no learning.

use crate::qtable::{QParams, QTable, Update};
use crate::strategy::{make_strategy, Cycle, FeedbackStrategy};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tutelage_schemas::seed::derive;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{
    ActionId, ChosenBy, Command, Decision, Feedback, Observation, Phase, RunId, RunSpec, SessionStatus, StrategyChanged,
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

pub struct LearnerCore {
    run: RunId,
    params: QParams,
    q: QTable,
    strategy: Box<dyn FeedbackStrategy>,
    /// A strategy change waiting for the next step boundary.
    pending: Option<Box<dyn FeedbackStrategy>>,
    rng: ChaCha8Rng,
    seq: u64,
    /// The next observation expected.
    next_step: u64,
    /// The previous decision's action, when it was one.
    last_action: Option<ActionId>,
}

impl LearnerCore {
    pub fn new(spec: &RunSpec) -> Result<Self, LearnerError> {
        Ok(LearnerCore {
            run: spec.run.clone(),
            params: QParams::from_spec(&spec.learner)?,
            q: QTable::default(),
            strategy: make_strategy(&spec.strategy)?,
            pending: None,
            rng: ChaCha8Rng::seed_from_u64(derive(spec.seed, "learner")),
            seq: 0,
            next_step: 0,
            last_action: None,
        })
    }

    pub fn q(&self) -> &QTable {
        &self.q
    }

    pub fn strategy_name(&self) -> &'static str {
        self.strategy.name()
    }

    /// Queues a strategy change for the next decision. The spec is validated now, so a bad
    /// change is refused at once and the running strategy stays.
    pub fn set_strategy(&mut self, spec: &PluginSpec) -> Result<(), LearnerError> {
        self.pending = Some(make_strategy(spec)?);
        Ok(())
    }

    /// Answers an observation, with the teacher's feedback for it, if any. Returns the
    /// decision (none once the session is finished) and the strategy change that took effect.
    pub fn decide(
        &mut self,
        obs: &Observation,
        feedback: Option<&Feedback>,
    ) -> Result<(Option<Decision>, Option<StrategyChanged>), LearnerError> {
        if obs.step != self.next_step {
            return Err(LearnerError::OutOfOrder { expected: self.next_step, got: obs.step });
        }
        self.next_step += 1;
        if let Some(f) = feedback {
            self.strategy.on_feedback(f);
        }
        // 1. Credit the previous action.
        let mut credited = None;
        if let Some(t) = obs.transition.filter(|t| t.phase == Phase::Training) {
            let teacher = feedback.and_then(|f| f.reward).unwrap_or(0.0);
            let reward = (t.env_reward + teacher).clamp(-1.0, 1.0);
            if !t.outcome.ends_episode() {
                self.q.ensure(obs.state, &obs.actions);
            }
            let u = Update { from: t.from, action: t.action, reward, to: t.to, terminal: t.outcome.terminated() };
            self.strategy.update(&mut self.q, &u, &self.params);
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
        let command = if feedback.is_some_and(|f| f.end_training) && obs.phase == Phase::Training {
            Command::EndTraining
        } else {
            let ids: Vec<ActionId> = obs.actions.iter().map(|a| a.id).collect();
            if ids.is_empty() {
                return Err(LearnerError::NoAction(obs.step));
            }
            let (action, chosen_by) = if obs.phase == Phase::Test {
                (self.q.greedy(obs.state, &ids, &mut self.rng), ChosenBy::Greedy)
            } else {
                self.q.ensure(obs.state, &obs.actions);
                let guided: Vec<ActionId> = feedback
                    .and_then(|f| f.guidance)
                    .map(|o| obs.actions.iter().filter(|a| a.involves(o)).map(|a| a.id).collect())
                    .unwrap_or_default();
                let cycle = Cycle { obs, last_reward: credited, last_action };
                if !guided.is_empty() {
                    (self.q.softmax(obs.state, &guided, self.params.temperature, &mut self.rng), ChosenBy::Guidance)
                } else if let Some(choice) = self.strategy.choose(&cycle) {
                    choice
                } else {
                    (self.q.softmax(obs.state, &ids, self.params.temperature, &mut self.rng), ChosenBy::Policy)
                }
            };
            self.last_action = Some(action);
            Command::Act { action, chosen_by }
        };
        self.seq += 1;
        let decision = Decision {
            run: self.run.clone(),
            seq: self.seq,
            step: obs.step,
            command,
            strategy: self.strategy.name().to_owned(),
            credited,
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
            actions: [OTHER, A, UNDO_A].iter().map(|&id| AvailableAction { id, objects: 0 }).collect(),
            undo,
            transition,
            status: SessionStatus::Running,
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
    fn second_choice(strategy: &str, action_outcome: Outcome, undo: Option<ActionId>, r: Option<f64>) -> Command {
        let mut l = LearnerCore::new(&spec(PluginSpec::named(strategy))).unwrap();
        let o0 = obs(0, None, None);
        let (d0, _) = l.decide(&o0, Some(&reward(0, None))).unwrap();
        let Command::Act { action, .. } = d0.unwrap().command else { panic!() };
        let t = Transition { phase: Phase::Training, from: o0.state, action, to: StateIndex(11), env_reward: 0.0, outcome: action_outcome };
        let (d1, _) = l.decide(&obs(1, Some(t), undo), Some(&reward(1, r))).unwrap();
        d1.unwrap().command
    }

    #[test]
    fn algorithm_1_undoes_after_a_negative_reward_for_a_reversible_action() {
        for _ in 0..20 {
            assert_eq!(
                second_choice("undo", Outcome::Continue, Some(UNDO_A), Some(-0.5)),
                Command::Act { action: UNDO_A, chosen_by: ChosenBy::Undo }
            );
        }
    }

    #[test]
    fn algorithm_1_does_not_undo_otherwise() {
        let not_undo = |c: Command| matches!(c, Command::Act { chosen_by: ChosenBy::Policy, .. });
        // At the threshold or above it, the policy chooses.
        assert!(not_undo(second_choice("undo", Outcome::Continue, Some(UNDO_A), Some(-0.25))));
        assert!(not_undo(second_choice("undo", Outcome::Continue, Some(UNDO_A), Some(0.8))));
        assert!(not_undo(second_choice("undo", Outcome::Continue, Some(UNDO_A), None)));
        // After USE the environment offers no undo.
        assert!(not_undo(second_choice("undo", Outcome::Continue, None, Some(-1.0))));
        // The symmetric baseline never overrides.
        assert!(not_undo(second_choice("symmetric", Outcome::Continue, Some(UNDO_A), Some(-1.0))));
    }

    #[test]
    fn the_undo_threshold_is_a_parameter() {
        let mut l = LearnerCore::new(&spec(PluginSpec::named("undo").with("threshold", -0.9))).unwrap();
        let o0 = obs(0, None, None);
        let Command::Act { action, .. } = l.decide(&o0, Some(&reward(0, None))).unwrap().0.unwrap().command else { panic!() };
        let t = Transition { phase: Phase::Training, from: o0.state, action, to: StateIndex(11), env_reward: 0.0, outcome: Outcome::Continue };
        let c = l.decide(&obs(1, Some(t), Some(UNDO_A)), Some(&reward(1, Some(-0.5)))).unwrap().0.unwrap().command;
        assert!(matches!(c, Command::Act { chosen_by: ChosenBy::Policy, .. }), "-0.5 is above -0.9");
        assert!(LearnerCore::new(&spec(PluginSpec::named("undo").with("treshold", -0.9))).is_err());
    }

    #[test]
    fn feedback_is_credited_with_the_environment_reward_and_clamped() {
        let mut l = LearnerCore::new(&spec(PluginSpec::named("symmetric"))).unwrap();
        let o0 = obs(0, None, None);
        let Command::Act { action, .. } = l.decide(&o0, Some(&reward(0, None))).unwrap().0.unwrap().command else { panic!() };
        let t = Transition { phase: Phase::Training, from: o0.state, action, to: StateIndex(11), env_reward: -1.0, outcome: Outcome::Disaster };
        let mut o1 = obs(1, Some(t), None);
        o1.state = StateIndex(10);
        let d = l.decide(&o1, Some(&reward(1, Some(-0.7)))).unwrap().0.unwrap();
        assert_eq!(d.credited, Some(-1.0));
        // Terminal: Q = 0 + 0.3 * (-1 - 0), no bootstrap.
        assert!((l.q().get(o0.state, action) + 0.3).abs() < 1e-12);
    }

    #[test]
    fn replacing_the_strategy_keeps_q_and_takes_effect_at_the_next_decision() {
        let mut l = LearnerCore::new(&spec(PluginSpec::named("symmetric"))).unwrap();
        let o0 = obs(0, None, None);
        let Command::Act { action, .. } = l.decide(&o0, Some(&reward(0, None))).unwrap().0.unwrap().command else { panic!() };
        let t = Transition { phase: Phase::Training, from: o0.state, action, to: StateIndex(11), env_reward: 0.0, outcome: Outcome::Continue };
        let o1 = obs(1, Some(t), Some(UNDO_A));
        assert!(l.set_strategy(&PluginSpec::named("nope")).is_err());
        l.set_strategy(&PluginSpec::named("undo")).unwrap();
        assert_eq!(l.strategy_name(), "symmetric", "not before the step boundary");
        let (d, changed) = l.decide(&o1, Some(&reward(1, Some(-0.9)))).unwrap();
        let changed = changed.expect("the change is reported");
        assert_eq!((changed.step, changed.from.as_str(), changed.to.name.as_str()), (1, "symmetric", "undo"));
        let d = d.unwrap();
        assert_eq!(d.strategy, "undo");
        assert_eq!(d.command, Command::Act { action: UNDO_A, chosen_by: ChosenBy::Undo });
        // The update of the step before the swap is in the table.
        assert!((l.q().get(o0.state, action) + 0.27).abs() < 1e-12);
    }

    #[test]
    fn guidance_restricts_the_choice_to_the_objects_actions() {
        let mut l = LearnerCore::new(&spec(PluginSpec::named("symmetric"))).unwrap();
        let mut o0 = obs(0, None, None);
        o0.actions[1].objects = 0b100;
        let mut f = reward(0, None);
        f.guidance = Some(tutelage_schemas::ObjectId(2));
        let d = l.decide(&o0, Some(&f)).unwrap().0.unwrap();
        assert_eq!(d.command, Command::Act { action: A, chosen_by: ChosenBy::Guidance });
    }
}
