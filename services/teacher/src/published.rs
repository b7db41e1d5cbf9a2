//! The simulated teachers of the literature since the paper, each with its paper's parameters,
//! beside the oracle: Griffith et al.'s oracle for policy shaping (likelihood L, consistency C),
//! the trainer of Loftin et al.'s SABL (a strategy of reward, punishment and silence), and a
//! COACH-style teacher whose feedback depends on the learner's current policy (MacGlashan et
//! al.). `docs/teachers.md` gives each model's source and which defaults were checked there.
//!
//! All three judge an action by the true distances of the world (`Knowledge`): "right" is an
//! optimal action, one after which the goal is as near as any action could make it. Their
//! rewards are ±1 (COACH's: the advantage, clamped to [−1, 1]); none of them guides.

use crate::oracle::{Knowledge, NEVER};
use crate::teacher::{Reply, TeacherModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;
use std::sync::Arc;
use tutelage_schemas::spec::{ParamError, ParamReader, PluginSpec};
use tutelage_schemas::{ActionId, Observation, Outcome, Phase, RunSpec, StateIndex, Transition};

/// The parameters every model here shares: training ends after `goals_to_finish` goals, and a
/// real-time answer comes after a normal delay (`delay_mean_s`, `delay_sd_s`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Common {
    pub goals_to_finish: u32,
    pub delay_mean_s: f64,
    pub delay_sd_s: f64,
}

impl Common {
    fn take(r: &mut ParamReader<'_>) -> Result<Self, ParamError> {
        Ok(Common {
            goals_to_finish: r.take_u32("goals_to_finish", 2, 1, 1_000_000)?,
            delay_mean_s: r.take("delay_mean_s", 0.6, 0.0, 60.0)?,
            delay_sd_s: r.take("delay_sd_s", 0.2, 0.0, 60.0)?,
        })
    }

    fn with(&self, spec: PluginSpec) -> PluginSpec {
        spec.with("goals_to_finish", f64::from(self.goals_to_finish))
            .with("delay_mean_s", self.delay_mean_s)
            .with("delay_sd_s", self.delay_sd_s)
    }
}

/// What every model here keeps during a run: the world's distances, the run's random stream
/// and the goals seen.
struct Session {
    common: Common,
    knowledge: Arc<Knowledge>,
    rng: ChaCha8Rng,
    goals: u32,
}

impl Session {
    fn new(spec: &RunSpec, common: Common) -> Result<Self, ParamError> {
        Ok(Session {
            common,
            knowledge: Knowledge::of(&spec.environment)?,
            rng: ChaCha8Rng::seed_from_u64(tutelage_schemas::seed::derive(spec.seed, "teacher")),
            goals: 0,
        })
    }

    /// The training transition `obs` reports, counting goals.
    fn saw(&mut self, obs: &Observation) -> Option<Transition> {
        let t = obs.transition.filter(|t| t.phase == Phase::Training)?;
        if t.outcome == Outcome::Goal {
            self.goals += 1;
        }
        Some(t)
    }

    fn reply(&mut self, reward: Option<f64>) -> Reply {
        let c = self.common;
        let delay = crate::model::normal_delay(&mut self.rng, c.delay_mean_s, c.delay_sd_s);
        Reply {
            reward,
            guidance: None,
            end_training: self.goals >= c.goals_to_finish,
            delay,
        }
    }

    fn optimal(&self, t: &Transition) -> bool {
        self.knowledge.is_optimal(t.from, t.action)
    }
}

/// Griffith et al. 2013's simulated oracle (`griffith`): after each action, with probability
/// `likelihood` (L) it gives feedback; the feedback is right with probability `consistency`
/// (C): +1 for an optimal action, −1 for any other, the opposite when wrong.
pub struct Griffith {
    session: Session,
    params: GriffithParams,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GriffithParams {
    pub likelihood: f64,
    pub consistency: f64,
    pub common: Common,
}

impl GriffithParams {
    pub fn from_spec(spec: &PluginSpec) -> Result<Self, ParamError> {
        let mut r = spec.params.reader(Griffith::NAME);
        let p = GriffithParams {
            likelihood: r.take("likelihood", 0.5, 0.0, 1.0)?,
            consistency: r.take("consistency", 0.8, 0.0, 1.0)?,
            common: Common::take(&mut r)?,
        };
        r.finish()?;
        Ok(p)
    }

    pub fn to_spec(&self) -> PluginSpec {
        self.common.with(
            PluginSpec::named(Griffith::NAME)
                .with("likelihood", self.likelihood)
                .with("consistency", self.consistency),
        )
    }
}

impl Griffith {
    pub const NAME: &'static str = "griffith";

    pub fn new(spec: &RunSpec) -> Result<Self, ParamError> {
        let params = GriffithParams::from_spec(&spec.teacher)?;
        Ok(Griffith {
            session: Session::new(spec, params.common)?,
            params,
        })
    }
}

impl TeacherModel for Griffith {
    fn answer(&mut self, obs: &Observation) -> Result<Reply, String> {
        Ok({
            let reward = self.session.saw(obs).and_then(|t| {
                let s = &mut self.session;
                if !s.rng.gen_bool(self.params.likelihood) {
                    return None;
                }
                let right = s.rng.gen_bool(self.params.consistency);
                Some(if s.optimal(&t) == right { 1.0 } else { -1.0 })
            });
            self.session.reply(reward)
        })
    }
}

/// The trainer of Loftin et al.'s SABL (`sabl`): it judges the action right (optimal) or wrong,
/// errs with probability `epsilon`, and then stays silent instead of rewarding with probability
/// `mu_plus` and instead of punishing with probability `mu_minus`. The four strategies of the
/// paper are settings of the two: balanced (both low), reward-focused (`mu_minus` high: silence
/// means "wrong"), punishment-focused (`mu_plus` high: silence means "right"), inactive (both
/// high).
pub struct Sabl {
    session: Session,
    params: SablParams,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SablParams {
    pub epsilon: f64,
    pub mu_plus: f64,
    pub mu_minus: f64,
    pub common: Common,
}

impl SablParams {
    pub fn from_spec(spec: &PluginSpec) -> Result<Self, ParamError> {
        let mut r = spec.params.reader(Sabl::NAME);
        let p = SablParams {
            epsilon: r.take("epsilon", 0.05, 0.0, 1.0)?,
            mu_plus: r.take("mu_plus", 0.1, 0.0, 1.0)?,
            mu_minus: r.take("mu_minus", 0.1, 0.0, 1.0)?,
            common: Common::take(&mut r)?,
        };
        r.finish()?;
        Ok(p)
    }

    pub fn to_spec(&self) -> PluginSpec {
        self.common.with(
            PluginSpec::named(Sabl::NAME)
                .with("epsilon", self.epsilon)
                .with("mu_plus", self.mu_plus)
                .with("mu_minus", self.mu_minus),
        )
    }
}

impl Sabl {
    pub const NAME: &'static str = "sabl";

    pub fn new(spec: &RunSpec) -> Result<Self, ParamError> {
        let params = SablParams::from_spec(&spec.teacher)?;
        Ok(Sabl {
            session: Session::new(spec, params.common)?,
            params,
        })
    }

    /// The probabilities of a reward and of a punishment for an action judged `right` (the
    /// rest is silence): (1−ε)(1−μ+) and ε(1−μ−) when right, ε(1−μ+) and (1−ε)(1−μ−) when not.
    pub fn probabilities(&self, right: bool) -> (f64, f64) {
        let SablParams {
            epsilon: e,
            mu_plus: p,
            mu_minus: m,
            ..
        } = self.params;
        if right {
            ((1.0 - e) * (1.0 - p), e * (1.0 - m))
        } else {
            (e * (1.0 - p), (1.0 - e) * (1.0 - m))
        }
    }
}

impl TeacherModel for Sabl {
    fn answer(&mut self, obs: &Observation) -> Result<Reply, String> {
        Ok({
            let reward = self.session.saw(obs).and_then(|t| {
                let right = self.session.optimal(&t);
                // The judgment errs with ε; then the strategy's silence.
                let s = &mut self.session;
                let says_right = right != s.rng.gen_bool(self.params.epsilon);
                if says_right {
                    (!s.rng.gen_bool(self.params.mu_plus)).then_some(1.0)
                } else {
                    (!s.rng.gen_bool(self.params.mu_minus)).then_some(-1.0)
                }
            });
            self.session.reply(reward)
        })
    }
}

/// A COACH-style teacher (`coach`), after MacGlashan et al. 2017: its feedback is the advantage
/// of the action over what the learner usually does in that state, as the paper found people's
/// feedback to be. The value of an action is minus the actions it leaves to the goal (a
/// disaster costs the way back from the start); the learner's policy in a state is estimated
/// from the choices seen there: it starts uniform (a weight of one per action), and each choice
/// adds one to its action after every weight is multiplied by `memory`, so old choices and the
/// prior fade. With probability `feedback_probability` it answers: the advantage, clamped to
/// [−1, 1], or silence when its size is below `threshold`. So it praises an improvement,
/// punishes a lapse, and falls silent once the learner does the right thing reliably
/// (diminishing returns).
pub struct Coach {
    session: Session,
    params: CoachParams,
    /// Per state, the weight of each action among the learner's choices there.
    habits: HashMap<StateIndex, HashMap<ActionId, f64>>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoachParams {
    pub feedback_probability: f64,
    pub threshold: f64,
    pub memory: f64,
    pub common: Common,
}

impl CoachParams {
    pub fn from_spec(spec: &PluginSpec) -> Result<Self, ParamError> {
        let mut r = spec.params.reader(Coach::NAME);
        let p = CoachParams {
            feedback_probability: r.take("feedback_probability", 1.0, 0.0, 1.0)?,
            threshold: r.take("threshold", 0.1, 0.0, 100.0)?,
            memory: r.take("memory", 0.9, 0.0, 1.0)?,
            common: Common::take(&mut r)?,
        };
        r.finish()?;
        Ok(p)
    }

    pub fn to_spec(&self) -> PluginSpec {
        self.common.with(
            PluginSpec::named(Coach::NAME)
                .with("feedback_probability", self.feedback_probability)
                .with("threshold", self.threshold)
                .with("memory", self.memory),
        )
    }
}

impl Coach {
    pub const NAME: &'static str = "coach";

    pub fn new(spec: &RunSpec) -> Result<Self, ParamError> {
        let params = CoachParams::from_spec(&spec.teacher)?;
        Ok(Coach {
            session: Session::new(spec, params.common)?,
            params,
            habits: HashMap::new(),
        })
    }

    /// Minus the actions to the goal after `a` in `s` (the action itself included).
    fn value(&self, s: StateIndex, a: ActionId) -> f64 {
        let k = &self.session.knowledge;
        let d = k.distance_after(s, a);
        let d = if d == NEVER {
            // A disaster resets the world: the way back is the whole task again.
            k.goal_distance(k.model.initial_state(0)) + 1.0
        } else {
            d
        };
        -(1.0 + d)
    }

    /// The advantage of `a` in `s` over the learner's estimated policy there (before this
    /// choice is counted).
    pub fn advantage(&self, s: StateIndex, a: ActionId) -> f64 {
        let actions = self.session.knowledge.model.available(s);
        let seen = self.habits.get(&s);
        let weight = |b: &ActionId| seen.map_or(1.0, |h| h.get(b).copied().unwrap_or(0.0));
        let total: f64 = actions.iter().map(weight).sum();
        let expected: f64 = actions
            .iter()
            .map(|b| weight(b) / total * self.value(s, *b))
            .sum();
        self.value(s, a) - expected
    }

    fn count(&mut self, s: StateIndex, a: ActionId) {
        let actions = self.session.knowledge.model.available(s);
        let h = self
            .habits
            .entry(s)
            .or_insert_with(|| actions.into_iter().map(|b| (b, 1.0)).collect());
        for w in h.values_mut() {
            *w *= self.params.memory;
        }
        *h.entry(a).or_insert(0.0) += 1.0;
    }
}

impl TeacherModel for Coach {
    fn answer(&mut self, obs: &Observation) -> Result<Reply, String> {
        Ok({
            let reward = self.session.saw(obs).and_then(|t| {
                let adv = self.advantage(t.from, t.action);
                self.count(t.from, t.action);
                if !self.session.rng.gen_bool(self.params.feedback_probability)
                    || adv.abs() < self.params.threshold
                {
                    return None;
                }
                Some(adv.clamp(-1.0, 1.0))
            });
            self.session.reply(reward)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tutelage_environment::kitchen::{Kitchen, KitchenAction, FLOUR, SPOON, TRAY};
    use tutelage_environment::Model;
    use tutelage_schemas::{RunId, SessionStatus};

    fn spec(teacher: PluginSpec) -> RunSpec {
        RunSpec::lone(
            "t",
            PluginSpec::named("kitchen"),
            PluginSpec::named("q-learning"),
            PluginSpec::named("symmetric"),
            teacher,
        )
    }

    /// The observation after `a` in `from`.
    fn after(from: StateIndex, a: KitchenAction) -> Observation {
        let k = Kitchen::default();
        let t = crate::model::tests::step(from, a);
        Observation {
            run: RunId::new("t").unwrap(),
            seq: 1,
            step: 1,
            phase: Phase::Training,
            episode: 0,
            state: t.to,
            actions: k.available_actions(t.to),
            undo: None,
            transition: Some(t),
            status: SessionStatus::Running,
            asking: false,
        }
    }

    fn s0() -> StateIndex {
        Kitchen::initial().encode()
    }

    #[test]
    fn griffiths_oracle_with_full_likelihood_and_consistency_never_errs_and_never_is_silent() {
        let t = PluginSpec::named("griffith")
            .with("likelihood", 1.0)
            .with("consistency", 1.0);
        let mut g = Griffith::new(&spec(t)).unwrap();
        for _ in 0..1000 {
            assert_eq!(
                g.answer(&after(s0(), KitchenAction::PickUp(FLOUR)))
                    .unwrap()
                    .reward,
                Some(1.0)
            );
            // The tray first: 15 actions remain either way, but picking up an ingredient
            // leaves 14, so the tray is not optimal.
            assert_eq!(
                g.answer(&after(s0(), KitchenAction::PickUp(TRAY)))
                    .unwrap()
                    .reward,
                Some(-1.0)
            );
        }
    }

    #[test]
    fn griffiths_oracle_gives_feedback_with_likelihood_l_and_is_right_with_consistency_c() {
        let t = PluginSpec::named("griffith")
            .with("likelihood", 0.3)
            .with("consistency", 0.7);
        let mut g = Griffith::new(&spec(t)).unwrap();
        let n = 20_000;
        let rs: Vec<f64> = (0..n)
            .filter_map(|_| {
                g.answer(&after(s0(), KitchenAction::PickUp(FLOUR)))
                    .unwrap()
                    .reward
            })
            .collect();
        let given = rs.len() as f64 / n as f64;
        let right = rs.iter().filter(|r| **r > 0.0).count() as f64 / rs.len() as f64;
        assert!(
            (given - 0.3).abs() < 0.015 && (right - 0.7).abs() < 0.02,
            "{given} {right}"
        );
    }

    #[test]
    fn sabl_trainers_follow_their_strategy_probabilities() {
        let n = 20_000;
        // Reward-focused: rarely punishes, so silence after a wrong action is the common case.
        for (mu_plus, mu_minus) in [(0.1, 0.1), (0.1, 0.9), (0.9, 0.1), (0.9, 0.9)] {
            let t = PluginSpec::named("sabl")
                .with("epsilon", 0.1)
                .with("mu_plus", mu_plus)
                .with("mu_minus", mu_minus);
            let mut s = Sabl::new(&spec(t)).unwrap();
            for (a, right) in [
                (KitchenAction::PickUp(FLOUR), true),
                (KitchenAction::PickUp(SPOON), false),
            ] {
                let (p, m) = s.probabilities(right);
                let rs: Vec<Option<f64>> = (0..n)
                    .map(|_| s.answer(&after(s0(), a)).unwrap().reward)
                    .collect();
                let share = |v: f64| rs.iter().filter(|r| **r == Some(v)).count() as f64 / n as f64;
                assert!(
                    (share(1.0) - p).abs() < 0.015 && (share(-1.0) - m).abs() < 0.015,
                    "μ+ {mu_plus} μ− {mu_minus} right {right}: {} vs {p}, {} vs {m}",
                    share(1.0),
                    share(-1.0)
                );
            }
        }
        // The published formulas: a balanced trainer with ε = 0.1, μ = 0.1 rewards a right
        // action with probability 0.81 and punishes it with 0.09.
        let s = Sabl::new(&spec(
            PluginSpec::named("sabl")
                .with("epsilon", 0.1)
                .with("mu_plus", 0.1)
                .with("mu_minus", 0.1),
        ))
        .unwrap();
        let (p, m) = s.probabilities(true);
        assert!((p - 0.81).abs() < 1e-12 && (m - 0.09).abs() < 1e-12);
    }

    #[test]
    fn coachs_teacher_praises_improvement_punishes_lapses_and_falls_silent_on_a_habit() {
        let mut c = Coach::new(&spec(PluginSpec::named("coach"))).unwrap();
        let right = KitchenAction::PickUp(FLOUR);
        let wrong = KitchenAction::Go { right: true };
        // Against a uniform prior the best action has a positive advantage, a poor one negative.
        assert!(c.advantage(s0(), right.id()) > 0.0);
        assert!(c.advantage(s0(), wrong.id()) < 0.0);
        let first = c.answer(&after(s0(), right)).unwrap().reward.unwrap();
        assert!(first > 0.0);
        // Diminishing returns: as picking up the flour becomes the learner's habit, the praise
        // for it shrinks to silence.
        let mut last = first;
        let mut silent_after = None;
        for i in 0..200 {
            match c.answer(&after(s0(), right)).unwrap().reward {
                Some(r) => {
                    assert!(
                        r > 0.0 && r <= last + 1e-12,
                        "praise grew: {r} after {last}"
                    );
                    last = r;
                }
                None => {
                    silent_after = Some(i);
                    break;
                }
            }
        }
        assert!(silent_after.is_some(), "never fell silent");
        // Against that habit, any other action is a lapse.
        assert!(
            c.answer(&after(s0(), KitchenAction::PickUp(TRAY)))
                .unwrap()
                .reward
                .unwrap()
                < 0.0
        );
    }
}
