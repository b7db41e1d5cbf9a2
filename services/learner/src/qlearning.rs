//! The Q-learner (`q-learning`): Algorithm 1's tabular agent, whose response to feedback is a
//! pluggable strategy.
//!
//! Learning from an observation: each teacher reward is credited to the action the
//! credit-assignment rule names — the latest action's rewards join the environment's reward in
//! the regular update (the sum clamped to [−1, 1]); a reward about an older action gets an
//! update of its own, on that action's stored transition. Choosing: the teacher's guidance
//! first, then the strategy's override, then the softmax policy; in the test phase the greedy
//! policy, with no learning. The shell around it ([`crate::Learner`]) does the rest.

use crate::agent::{Agent, Inbound, Learned, LearnerError};
use crate::credit::Crediting;
use crate::qtable::{QParams, QTable, Update};
use crate::strategy::{make_strategy, Choice, Cycle, FeedbackStrategy};
use tutelage_schemas::spec::PluginSpec;
use tutelage_schemas::{ActionId, ChosenBy, Command, ObjectId, Observation, Phase, RunSpec};

pub struct QLearner {
    params: QParams,
    q: QTable,
    strategy: Box<dyn FeedbackStrategy>,
    /// The run's credit rule, with the recent training actions and their transitions.
    crediting: Crediting<Update>,
    rng: crate::agent::LearnerRng,
    /// The previous decision's action and its objects, when it was one (until the next
    /// observation is learned).
    last_action: Option<(ActionId, u32)>,
    /// What the latest observation taught, for the choice that follows it.
    cycle: (Option<f64>, Option<(ActionId, u32)>),
    /// The actions on offer, or those guidance points at (kept to reuse the allocation).
    ids: Vec<ActionId>,
}

impl QLearner {
    pub const NAME: &'static str = "q-learning";

    pub fn new(spec: &RunSpec) -> Result<Self, LearnerError> {
        Ok(QLearner {
            params: QParams::from_spec(&spec.learner)?,
            q: QTable::default(),
            strategy: make_strategy(&spec.strategy)?,
            crediting: Crediting::new(&spec.protocol.credit)?,
            rng: crate::agent::LearnerRng::new(spec.seed),
            last_action: None,
            cycle: (None, None),
            ids: Vec::new(),
        })
    }

    pub fn q(&self) -> &QTable {
        &self.q
    }
}

impl Agent for QLearner {
    fn strategy_name(&self) -> &'static str {
        self.strategy.name()
    }

    fn strategy_spec(&self) -> PluginSpec {
        self.strategy.spec()
    }

    fn replace_strategy(&mut self, spec: &PluginSpec) -> Result<(), LearnerError> {
        self.strategy = make_strategy(spec)?;
        Ok(())
    }

    fn learn(&mut self, obs: &Observation, feedback: &[Inbound]) -> Result<Learned, LearnerError> {
        for f in feedback {
            self.strategy.on_feedback(&f.feedback);
        }
        let training = obs.transition.filter(|t| t.phase == Phase::Training);
        let latest = training.map(|_| obs.step - 1);
        let assigned = self.crediting.assign(feedback, latest);
        // A reward about an older action: an update of its own, on that action's transition.
        for (u, r) in &assigned.older {
            let u = Update {
                reward: *r,
                teacher_reward: Some(*r),
                env_reward: None,
                ..*u
            };
            self.strategy.update(&mut self.q, &u, &self.params);
        }
        let teacher = assigned.latest;
        let mut credited = None;
        if let (Some(t), Some(k)) = (training, latest) {
            let reward = (t.env_reward + teacher.unwrap_or(0.0)).clamp(-1.0, 1.0);
            if !t.outcome.ends_episode() {
                self.q.ensure(obs.state, &obs.actions);
            }
            let u = Update {
                from: t.from,
                action: t.action,
                reward,
                teacher_reward: teacher,
                env_reward: Some(t.env_reward),
                to: t.to,
                terminal: t.outcome.terminated(),
            };
            self.strategy.update(&mut self.q, &u, &self.params);
            self.crediting.keep(
                k,
                Update {
                    reward: 0.0,
                    teacher_reward: None,
                    ..u
                },
            );
            credited = Some(reward);
        }
        self.cycle = (credited, self.last_action.take());
        Ok(Learned {
            credited,
            credits: assigned.credits,
        })
    }

    fn choose(
        &mut self,
        obs: &Observation,
        guidance: Option<ObjectId>,
        now_us: u64,
    ) -> Result<Command, LearnerError> {
        let ids = &mut self.ids;
        ids.clear();
        let choice = if obs.phase == Phase::Test {
            ids.extend(obs.actions.iter().map(|a| a.id));
            let a = match self.strategy.test_weights(obs.state, ids) {
                Some(w) => self.q.greedy_weighted(
                    obs.state,
                    ids,
                    self.params.temperature,
                    &w,
                    self.rng.at(obs.phase),
                ),
                None => self.q.greedy(obs.state, ids, self.rng.at(obs.phase)),
            };
            Choice::Act(a, ChosenBy::Greedy)
        } else {
            self.q.ensure(obs.state, &obs.actions);
            if let Some(o) = guidance {
                ids.extend(obs.actions.iter().filter(|a| a.involves(o)).map(|a| a.id));
            }
            let (last_reward, last) = self.cycle;
            let cycle = Cycle {
                obs,
                last_reward,
                last_action: last.map(|(a, _)| a),
                last_objects: last.map_or(0, |(_, o)| o),
            };
            if !ids.is_empty() {
                let a = self.q.softmax(
                    obs.state,
                    ids,
                    self.params.temperature,
                    self.rng.at(obs.phase),
                );
                Choice::Act(a, ChosenBy::Guidance)
            } else if let Some(choice) = self.strategy.choose(&cycle) {
                choice
            } else {
                ids.extend(obs.actions.iter().map(|a| a.id));
                let weights = self.strategy.shape(&cycle, ids);
                let a = self.q.softmax_weighted(
                    obs.state,
                    ids,
                    self.params.temperature,
                    weights.as_deref(),
                    self.rng.at(obs.phase),
                );
                Choice::Act(a, ChosenBy::Policy)
            }
        };
        Ok(match choice {
            Choice::AskGuidance => Command::AskGuidance,
            Choice::Act(action, chosen_by) => {
                self.took(obs, action, now_us);
                Command::Act { action, chosen_by }
            }
        })
    }

    fn take(
        &mut self,
        obs: &Observation,
        action: ActionId,
        now_us: u64,
    ) -> Result<(), LearnerError> {
        if obs.phase == Phase::Training {
            self.q.ensure(obs.state, &obs.actions);
        }
        self.took(obs, action, now_us);
        Ok(())
    }
}

impl QLearner {
    /// Remembers `action`, chosen or taken in `obs` at `now_us`: for the strategy's next cycle
    /// and, in training, for rewards that arrive late.
    fn took(&mut self, obs: &Observation, action: ActionId, now_us: u64) {
        let objects = obs
            .actions
            .iter()
            .find(|a| a.id == action)
            .map_or(0, |a| a.objects);
        self.last_action = Some((action, objects));
        if obs.phase == Phase::Training {
            self.crediting.took(obs.step, now_us);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Learner;
    use tutelage_schemas::{Feedback, Observation, RunId, SessionStatus};

    fn q_learner(spec: &RunSpec) -> Result<Learner<QLearner>, LearnerError> {
        Ok(Learner::from_agent(
            spec,
            Box::new(QLearner::new(spec)?),
            crate::registry::check_strategy,
        ))
    }

    /// Decides `o` and returns the action taken (the test fails if it is not an action).
    fn act(l: &mut Learner<QLearner>, o: &Observation, fb: &[Inbound], now_us: u64) -> ActionId {
        match l.decide(o, fb, now_us).unwrap().0.unwrap().command {
            Command::Act { action, .. } => action,
            other => panic!("expected an action, got {other:?}"),
        }
    }

    /// A training transition.
    fn moved(
        from: StateIndex,
        action: ActionId,
        to: StateIndex,
        env_reward: f64,
        outcome: Outcome,
    ) -> Transition {
        Transition {
            phase: Phase::Training,
            from,
            action,
            to,
            env_reward,
            outcome,
        }
    }

    use tutelage_schemas::{AvailableAction, FeedbackSource, Outcome, StateIndex, Transition};

    fn spec(strategy: PluginSpec) -> RunSpec {
        let named = PluginSpec::named;
        RunSpec::lone(
            "r",
            named("kitchen"),
            named("q-learning"),
            strategy,
            named("oracle"),
        )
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
            delay_us: None,
        }
    }

    /// Plays decision 0, then answers observation 1 (the result of `action`) with `r`.
    fn second_choice(
        strategy: &str,
        action_outcome: Outcome,
        undo: Option<ActionId>,
        r: Option<f64>,
    ) -> Command {
        let mut l = q_learner(&spec(PluginSpec::named(strategy))).unwrap();
        let o0 = obs(0, None, None);
        let (d0, _) = l.decide(&o0, &[inb(reward(0, None))], 0).unwrap();
        let Command::Act { action, .. } = d0.unwrap().command else {
            panic!()
        };
        let t = moved(o0.state, action, StateIndex(11), 0.0, action_outcome);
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
        let mut l = q_learner(&spec(PluginSpec::named("undo").with("threshold", -0.9))).unwrap();
        let o0 = obs(0, None, None);
        let action = act(&mut l, &o0, &[inb(reward(0, None))], 0);
        let t = moved(o0.state, action, StateIndex(11), 0.0, Outcome::Continue);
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
        assert!(q_learner(&spec(PluginSpec::named("undo").with("treshold", -0.9))).is_err());
    }

    #[test]
    fn feedback_is_credited_with_the_environment_reward_and_clamped() {
        let mut l = q_learner(&spec(PluginSpec::named("symmetric"))).unwrap();
        let o0 = obs(0, None, None);
        let action = act(&mut l, &o0, &[inb(reward(0, None))], 0);
        let t = moved(o0.state, action, StateIndex(11), -1.0, Outcome::Disaster);
        let mut o1 = obs(1, Some(t), None);
        o1.state = StateIndex(10);
        let d = l
            .decide(&o1, &[inb(reward(1, Some(-0.7)))], 0)
            .unwrap()
            .0
            .unwrap();
        assert_eq!(d.credited, Some(-1.0));
        // Terminal: Q = 0 + 0.3 * (-1 - 0), no bootstrap.
        assert!((l.agent().q().get(o0.state, action) + 0.3).abs() < 1e-12);
    }

    #[test]
    fn replacing_the_strategy_keeps_q_and_takes_effect_at_the_next_decision() {
        let mut l = q_learner(&spec(PluginSpec::named("symmetric"))).unwrap();
        let o0 = obs(0, None, None);
        let action = act(&mut l, &o0, &[inb(reward(0, None))], 0);
        let t = moved(o0.state, action, StateIndex(11), 0.0, Outcome::Continue);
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
        assert!((l.agent().q().get(o0.state, action) + 0.27).abs() < 1e-12);
    }

    #[test]
    fn a_late_reward_is_credited_to_the_action_it_was_about() {
        let mut s = spec(PluginSpec::named("symmetric"));
        s.protocol.credit = PluginSpec::named("delay-window");
        let mut l = q_learner(&s).unwrap();
        let o0 = obs(0, None, None);
        // Action 0 at t = 0 s, action 1 at t = 1 s.
        let Command::Act { action: a0, .. } = l.decide(&o0, &[], 0).unwrap().0.unwrap().command
        else {
            panic!()
        };
        let t0 = moved(o0.state, a0, StateIndex(11), 0.0, Outcome::Continue);
        let o1 = obs(1, Some(t0), None);
        let Command::Act { action: a1, .. } =
            l.decide(&o1, &[], 1_000_000).unwrap().0.unwrap().command
        else {
            panic!()
        };
        let t1 = moved(o1.state, a1, StateIndex(12), 0.0, Outcome::Continue);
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
        let t2 = moved(StateIndex(12), a2, StateIndex(13), 0.0, Outcome::Continue);
        let before = l.agent().q().get(o1.state, a1);
        let about_1 = Inbound {
            feedback: reward(3, Some(1.0)),
            received_us: 1_750_000,
        };
        let mut o3 = obs(3, Some(t2), None);
        o3.state = StateIndex(13);
        let d = l.decide(&o3, &[about_1], 1_900_000).unwrap().0.unwrap();
        // 0.75 s after action 1, 0.55 s after action 2: the latest in the window is action 2.
        assert_eq!(d.credits[0].step, 2);
        assert_eq!(l.agent().q().get(o1.state, a1), before);
        let about_1 = Inbound {
            feedback: reward(4, Some(1.0)),
            received_us: 2_650_000,
        };
        // 0.75 s after action 3 (1.9 s)... make action 3 at 1.9 s the only one in the window.
        let Command::Act { action: a3, .. } = d.command else {
            panic!()
        };
        let t3 = moved(StateIndex(13), a3, StateIndex(14), 0.0, Outcome::Continue);
        let mut o4 = obs(4, Some(t3), None);
        o4.state = StateIndex(14);
        let (d, _) = l.decide(&o4, &[], 2_500_000).unwrap();
        let Command::Act { action: a4, .. } = d.unwrap().command else {
            panic!()
        };
        let t4 = moved(StateIndex(14), a4, StateIndex(15), 0.0, Outcome::Continue);
        let before = l.agent().q().get(StateIndex(13), a3);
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
        assert!(l.agent().q().get(StateIndex(13), a3) > before);
    }

    /// Decision 0, then observation 1 (the result of decision 0) answered with `r`, under `refine`.
    fn refine_after(r: f64) -> (Learner<QLearner>, Observation, Command) {
        let mut l = q_learner(&spec(PluginSpec::named("refine"))).unwrap();
        let o0 = obs(0, None, None);
        let action = act(&mut l, &o0, &[inb(reward(0, None))], 0);
        let t = moved(o0.state, action, StateIndex(11), 0.0, Outcome::Continue);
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
        let mut l = q_learner(&spec(PluginSpec::named("symmetric"))).unwrap();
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

    /// Griffith et al.'s policy shaping, worked by hand with C = 0.8. Two "right" labels and
    /// one "wrong" for A give Δ_A = 1: among A and OTHER, Pr_F(A) = 0.8 / (0.8 + 0.2) = 0.8;
    /// among three actions the unlabelled two are lowered too, 0.8 / (0.8 + 0.2 + 0.2) = 2/3 (a
    /// label on one action is evidence against the others). Δ_A = −2: among two,
    /// 0.8^−2 / (0.8^−2 + 0.2^−2) = 1/17. The value function learns from the world's reward
    /// alone.
    #[test]
    fn policy_shaping_reads_feedback_as_labels_and_leaves_q_to_the_world() {
        let mut ps = crate::strategy::PolicyShaping::new(0.8);
        let mut q = QTable::default();
        let p = QParams::default();
        let u = |r: f64, env: Option<f64>| Update {
            from: StateIndex(1),
            action: A,
            reward: r,
            teacher_reward: Some(r),
            env_reward: env,
            to: StateIndex(2),
            terminal: false,
        };
        for r in [0.6, 0.9, -0.4] {
            ps.update(&mut q, &u(r, Some(0.0)), &p);
        }
        let close = |got: Vec<f64>, want: &[f64]| {
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() < 1e-12, "{got:?} against {want:?}");
            }
        };
        close(ps.optimal_among(StateIndex(1), &[A, OTHER]), &[0.8, 0.2]);
        close(
            ps.optimal_among(StateIndex(1), &[A, OTHER, ActionId(9)]),
            &[2.0 / 3.0, 1.0 / 6.0, 1.0 / 6.0],
        );
        assert_eq!(q.get(StateIndex(1), A), 0.0, "feedback is no reward");
        for _ in 0..3 {
            ps.update(&mut q, &u(-0.5, None), &p);
        }
        close(
            ps.optimal_among(StateIndex(1), &[A, OTHER]),
            &[1.0 / 17.0, 16.0 / 17.0],
        );
        close(ps.optimal_among(StateIndex(3), &[A, OTHER]), &[0.5, 0.5]);
        // Many labels stay finite (in logarithms).
        for _ in 0..5_000 {
            ps.update(&mut q, &u(1.0, None), &p);
        }
        let far = ps.optimal_among(StateIndex(1), &[A, OTHER]);
        assert!(
            far[0] > 0.999_999 && far.iter().all(|x| x.is_finite()),
            "{far:?}"
        );
        // The world's reward does reach Q.
        ps.update(&mut q, &u(0.3, Some(1.0)), &p);
        assert!((q.get(StateIndex(1), A) - 0.3).abs() < 1e-12);
        // And the policy follows the labels: an action labelled wrong 20 times is never taken.
        let mut l = q_learner(&spec(PluginSpec::named("policy-shaping"))).unwrap();
        let o = obs(0, None, None);
        let picks: Vec<ActionId> = (0..200)
            .map(|k| {
                let mut o = o.clone();
                o.step = k;
                o.seq = k + 1;
                o.state = StateIndex(10);
                let fb = if k == 0 {
                    vec![]
                } else {
                    vec![inb(reward(k, Some(-1.0)))]
                };
                let t = (k > 0)
                    .then(|| moved(StateIndex(10), A, StateIndex(10), 0.0, Outcome::Continue));
                o.transition = t;
                act(&mut l, &o, &fb, 0)
            })
            .collect();
        // Each negative label is about the action just taken; A is labelled wrong whenever taken.
        let late_a = picks[100..].iter().filter(|a| **a == A).count();
        assert!(
            late_a < 10,
            "{late_a} of 100 late picks are the action labelled wrong"
        );
    }

    /// Policy shaping's labels take part in the greedy test (Griffith et al. act by the combined
    /// policy): taught "right" for A and "wrong" for everything else in a state where the world
    /// pays nothing, so Q stays level, the test takes A every time. Before, the test was greedy
    /// on Q alone and chose among the level actions at random.
    #[test]
    fn policy_shaping_labels_choose_in_the_greedy_test() {
        let mut l = q_learner(&spec(PluginSpec::named("policy-shaping"))).unwrap();
        let mut last: Option<ActionId> = None;
        let mut k = 0;
        let mut next = |l: &mut Learner<QLearner>, phase: Phase, last: Option<ActionId>| {
            let mut o = obs(k, None, None);
            o.state = StateIndex(10);
            o.phase = phase;
            o.transition =
                last.map(|a| moved(StateIndex(10), a, StateIndex(10), 0.0, Outcome::Continue));
            let label = last.map(|a| if a == A { 1.0 } else { -1.0 });
            let fb = if phase == Phase::Training {
                vec![inb(reward(k, label))]
            } else {
                vec![]
            };
            k += 1;
            act(l, &o, &fb, 0)
        };
        for _ in 0..60 {
            last = Some(next(&mut l, Phase::Training, last));
        }
        let tests: Vec<ActionId> = (0..20).map(|_| next(&mut l, Phase::Test, None)).collect();
        assert!(tests.iter().all(|a| *a == A), "{tests:?}");
    }

    /// The paper's finding about people's positive rewards: after a reward for an action on an
    /// object, the next action is one on that object (not the undo of the rewarded one).
    #[test]
    fn positive_guidance_reads_a_reward_for_an_object_as_pointing_at_it() {
        let on = |id, objects| AvailableAction { id, objects };
        let mut l = q_learner(&spec(PluginSpec::named("positive-guidance"))).unwrap();
        let mut o0 = obs(0, None, None);
        o0.actions = vec![on(ActionId(2), 0b01)];
        let first = act(&mut l, &o0, &[], 0);
        assert_eq!(first, ActionId(2));
        let mut o1 = obs(
            1,
            Some(moved(
                o0.state,
                first,
                StateIndex(11),
                0.0,
                Outcome::Continue,
            )),
            Some(ActionId(7)),
        );
        o1.actions = vec![
            on(ActionId(0), 0),
            on(ActionId(7), 0b01),
            on(ActionId(20), 0b11),
            on(ActionId(21), 0b10),
        ];
        // The same learner (same seed) without the strategy, and with it after a punishment,
        // chooses another action: it is the reward that points.
        let second = |strategy: &str, r: f64| {
            let mut l = q_learner(&spec(PluginSpec::named(strategy))).unwrap();
            act(&mut l, &o0, &[], 0);
            act(&mut l, &o1, &[inb(reward(1, Some(r)))], 0)
        };
        assert_eq!(
            second("positive-guidance", 0.8),
            ActionId(20),
            "the object's next action, not its undo"
        );
        let free = second("symmetric", 0.8);
        assert_ne!(
            free,
            ActionId(20),
            "the policy alone would choose it anyway"
        );
        assert_eq!(second("positive-guidance", -0.8), second("symmetric", -0.8));
    }
}
