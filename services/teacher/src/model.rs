//! The oracle teacher: an all-knowing judge with a person's habits.
//!
//! It judges each action by the true distance to the goal (progress is good; standing still or
//! moving away is not), then distorts that judgment as people do: it is often silent, sometimes
//! wrong, encourages actions that did not deserve it (the positive bias the paper measured),
//! gives its strongest negatives to disasters and to moves that bring one within a step, and
//! may point at an object that the next right action involves. `docs/teachers.md` gives the
//! source of every default.

use crate::oracle::Knowledge;
use rand::Rng;
use std::collections::HashMap;
use std::sync::Arc;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{ActionId, ObjectId, Observation, Outcome, StateIndex, Transition};

/// The oracle teacher's parameters; all are plugin parameters of the same name.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeacherParams {
    /// Probability of giving a reward for an action at all (else: silence).
    pub feedback_probability: f64,
    /// Probability that a reward's sign is the opposite of the judgment (a mistake).
    pub error_rate: f64,
    /// Probability of rewarding positively an action that made no progress (encouragement).
    pub positive_bias: f64,
    /// Magnitudes |r| are uniform in [mean − spread, mean + spread], kept inside [0.05, 1].
    pub magnitude_mean: f64,
    pub magnitude_spread: f64,
    /// |r| of the negative reward for a disaster, or for a move that brings one within a step.
    pub strong_negative: f64,
    /// Probability, at each training observation, of pointing at an object the next right
    /// action involves.
    pub guidance_probability: f64,
    /// Probability of answering a learner's request for guidance (the `refine` strategy's
    /// pause) by pointing at an object; a teacher who never guides has 0.
    pub guidance_on_request: f64,
    /// Real-time pacing only: the delay between seeing an action and the reward arriving is
    /// normal with this mean and standard deviation (seconds), kept at 0.05 s or more.
    pub delay_mean_s: f64,
    pub delay_sd_s: f64,
    /// Probability that, after punishing an action, the teacher judges its reversal (a return
    /// to the state before it) as progress: the negative meant "go back" (the paper, IV).
    pub reversal_approval: f64,
    /// The teacher ends training once the agent has reached the goal this many times.
    pub goals_to_finish: u32,
    /// Encouragement fades with repetition: the k-th time the teacher sees the same action
    /// taken in the same state without progress, it encourages it with probability
    /// `positive_bias` × `repeat_decay`^k (1: never fades, the model before this habit).
    pub repeat_decay: f64,
    /// Informative silence: the probability of saying nothing about an action that made no
    /// progress, on top of `feedback_probability` (a reward-focused trainer's "not that").
    pub silence_idle: f64,
    /// Diminishing returns: the magnitude of a reward for progress is multiplied by this each
    /// time the teacher has seen the same action taken in the same state before (1: never).
    pub progress_decay: f64,
}

impl Default for TeacherParams {
    fn default() -> Self {
        TeacherParams {
            feedback_probability: 0.7,
            error_rate: 0.05,
            positive_bias: 0.55,
            magnitude_mean: 0.6,
            magnitude_spread: 0.2,
            strong_negative: 1.0,
            guidance_probability: 0.0,
            guidance_on_request: 0.8,
            delay_mean_s: 0.6,
            delay_sd_s: 0.2,
            reversal_approval: 1.0,
            goals_to_finish: 2,
            repeat_decay: 1.0,
            silence_idle: 0.0,
            progress_decay: 1.0,
        }
    }
}

impl TeacherParams {
    pub fn from_spec(spec: &PluginSpec) -> Result<Self, ParamError> {
        let d = TeacherParams::default();
        let mut r = spec.params.reader("oracle");
        let p = TeacherParams {
            feedback_probability: r.take(
                "feedback_probability",
                d.feedback_probability,
                0.0,
                1.0,
            )?,
            error_rate: r.take("error_rate", d.error_rate, 0.0, 1.0)?,
            positive_bias: r.take("positive_bias", d.positive_bias, 0.0, 1.0)?,
            magnitude_mean: r.take("magnitude_mean", d.magnitude_mean, 0.0, 1.0)?,
            magnitude_spread: r.take("magnitude_spread", d.magnitude_spread, 0.0, 1.0)?,
            strong_negative: r.take("strong_negative", d.strong_negative, 0.0, 1.0)?,
            guidance_probability: r.take(
                "guidance_probability",
                d.guidance_probability,
                0.0,
                1.0,
            )?,
            guidance_on_request: r.take("guidance_on_request", d.guidance_on_request, 0.0, 1.0)?,
            delay_mean_s: r.take("delay_mean_s", d.delay_mean_s, 0.0, 60.0)?,
            delay_sd_s: r.take("delay_sd_s", d.delay_sd_s, 0.0, 60.0)?,
            reversal_approval: r.take("reversal_approval", d.reversal_approval, 0.0, 1.0)?,
            goals_to_finish: r.take_u32("goals_to_finish", d.goals_to_finish, 1, 1_000_000)?,
            repeat_decay: r.take("repeat_decay", d.repeat_decay, 0.0, 1.0)?,
            silence_idle: r.take("silence_idle", d.silence_idle, 0.0, 1.0)?,
            progress_decay: r.take("progress_decay", d.progress_decay, 0.0, 1.0)?,
        };
        r.finish()?;
        Ok(p)
    }

    pub fn to_spec(&self) -> PluginSpec {
        PluginSpec::named(Oracle::NAME)
            .with("feedback_probability", self.feedback_probability)
            .with("error_rate", self.error_rate)
            .with("positive_bias", self.positive_bias)
            .with("magnitude_mean", self.magnitude_mean)
            .with("magnitude_spread", self.magnitude_spread)
            .with("strong_negative", self.strong_negative)
            .with("guidance_probability", self.guidance_probability)
            .with("guidance_on_request", self.guidance_on_request)
            .with("delay_mean_s", self.delay_mean_s)
            .with("delay_sd_s", self.delay_sd_s)
            .with("reversal_approval", self.reversal_approval)
            .with("goals_to_finish", f64::from(self.goals_to_finish))
            .with("repeat_decay", self.repeat_decay)
            .with("silence_idle", self.silence_idle)
            .with("progress_decay", self.progress_decay)
    }
}

/// `x` × `decay`^`k`, exactly `x` when `decay` is 1.
fn fade(x: f64, decay: f64, k: u32) -> f64 {
    if decay == 1.0 {
        x
    } else {
        x * decay.powi(k.min(1_000) as i32)
    }
}

/// The oracle's verdict on one action, before any distortion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// It reached the goal.
    Goal,
    /// It moved closer to the goal.
    Progress,
    /// It returned to the state before an action the teacher punished, and the teacher
    /// approves (with probability `reversal_approval`).
    Reversal,
    /// It did not move closer to the goal.
    NoProgress,
    /// It brought a disaster within one action without making progress.
    Danger,
    /// It caused a disaster.
    Disaster,
}

pub struct OracleTeacher {
    pub params: TeacherParams,
    pub knowledge: Arc<Knowledge>,
    /// The last action the teacher rewarded negatively, while it is the latest one.
    punished: Option<Transition>,
    /// How many times the teacher has seen each action taken in each state (the habits that
    /// fade with repetition read it).
    seen: HashMap<(StateIndex, ActionId), u32>,
}

impl OracleTeacher {
    pub fn new(params: TeacherParams, knowledge: Arc<Knowledge>) -> Self {
        OracleTeacher {
            params,
            knowledge,
            punished: None,
            seen: HashMap::new(),
        }
    }

    /// The verdict on `t`, without distortion. `reversal` says whether a return to the state
    /// before a punished action counts as progress.
    pub fn verdict(&self, t: &Transition, reversal: bool) -> Verdict {
        let k = &self.knowledge;
        match t.outcome {
            Outcome::Goal => return Verdict::Goal,
            Outcome::Disaster => return Verdict::Disaster,
            _ => {}
        }
        if reversal && self.punished.is_some_and(|p| p.from == t.to) {
            return Verdict::Reversal;
        }
        let (d0, d1) = (k.goal_distance(t.from), k.goal_distance(t.to));
        if d1 < d0 {
            return Verdict::Progress;
        }
        let (x0, x1) = (k.disaster_distance(t.from), k.disaster_distance(t.to));
        if x1 == 1 && x0 > 1 {
            Verdict::Danger
        } else {
            Verdict::NoProgress
        }
    }

    fn magnitude(&self, rng: &mut impl Rng) -> f64 {
        let p = &self.params;
        let lo = (p.magnitude_mean - p.magnitude_spread).clamp(0.05, 1.0);
        let hi = (p.magnitude_mean + p.magnitude_spread).clamp(0.05, 1.0);
        if hi > lo {
            rng.gen_range(lo..=hi)
        } else {
            lo
        }
    }

    /// The reward for `t`, or `None` for silence.
    pub fn reward(&mut self, t: &Transition, rng: &mut impl Rng) -> Option<f64> {
        let seen = self.seen.entry((t.from, t.action)).or_insert(0);
        let before = *seen;
        *seen = seen.saturating_add(1);
        let r = self.judge(t, before, rng);
        self.punished = (r.is_some_and(|r| r < 0.0) && !t.outcome.ends_episode()).then_some(*t);
        r
    }

    /// The judgment of `t`, seen `before` times already. The habits that default to "off"
    /// draw nothing from `rng` then, so a teacher without them gives the rewards it gave
    /// before they existed.
    fn judge(&self, t: &Transition, before: u32, rng: &mut impl Rng) -> Option<f64> {
        let p = &self.params;
        if !rng.gen_bool(p.feedback_probability) {
            return None;
        }
        let v = self.verdict(t, rng.gen_bool(p.reversal_approval));
        if matches!(v, Verdict::Disaster | Verdict::Danger) {
            return Some(-p.strong_negative);
        }
        let good = matches!(v, Verdict::Goal | Verdict::Progress | Verdict::Reversal);
        if !good && p.silence_idle > 0.0 && rng.gen_bool(p.silence_idle) {
            return None;
        }
        let deserved = good || rng.gen_bool(fade(p.positive_bias, p.repeat_decay, before));
        let positive = deserved != rng.gen_bool(p.error_rate);
        let mut m = self.magnitude(rng);
        if v == Verdict::Progress {
            m = (m * fade(1.0, p.progress_decay, before)).max(0.05);
        }
        Some(if positive { m } else { -m })
    }

    /// An object that one of the next right actions involves, with the guidance probability
    /// (or, when the learner asked, the probability of answering a request).
    pub fn guidance(&self, obs: &Observation, rng: &mut impl Rng) -> Option<ObjectId> {
        let p = if obs.asking {
            self.params.guidance_on_request
        } else {
            self.params.guidance_probability
        };
        if !rng.gen_bool(p) {
            return None;
        }
        let dist = |a| self.knowledge.distance_after(obs.state, a);
        let best = obs
            .actions
            .iter()
            .map(|a| dist(a.id))
            .min_by(f64::total_cmp)?;
        let objects: Vec<ObjectId> = obs
            .actions
            .iter()
            .filter(|a| a.objects != 0 && dist(a.id) == best)
            .flat_map(|a| {
                (0..32u8)
                    .filter(move |i| a.objects & (1 << i) != 0)
                    .map(ObjectId)
            })
            .collect();
        (!objects.is_empty()).then(|| objects[rng.gen_range(0..objects.len())])
    }

    /// The delay before a person's reward arrives, for real-time pacing.
    pub fn delay(&self, rng: &mut impl Rng) -> std::time::Duration {
        normal_delay(rng, self.params.delay_mean_s, self.params.delay_sd_s)
    }
}

/// A person's reaction time: normal with `mean` and `sd` seconds, at least 0.05 s.
pub fn normal_delay(rng: &mut impl Rng, mean: f64, sd: f64) -> std::time::Duration {
    // Box–Muller: one normal variate from two uniforms.
    let (u1, u2): (f64, f64) = (rng.gen_range(f64::EPSILON..1.0), rng.gen());
    let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
    std::time::Duration::from_secs_f64((mean + sd * z).max(0.05))
}

/// The oracle teacher as a teacher model (`oracle`): one run's oracle, its random stream and
/// the goals it has seen; it ends training after `goals_to_finish` goals.
pub struct Oracle {
    teacher: OracleTeacher,
    rng: rand_chacha::ChaCha8Rng,
    goals: u32,
}

impl Oracle {
    pub const NAME: &'static str = "oracle";

    pub fn new(spec: &tutelage_schemas::RunSpec) -> Result<Self, ParamError> {
        use rand::SeedableRng;
        let params = TeacherParams::from_spec(&spec.teacher)?;
        let knowledge = Knowledge::of(&spec.environment)?;
        Ok(Oracle {
            teacher: OracleTeacher::new(params, knowledge),
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(tutelage_schemas::seed::derive(
                spec.seed, "teacher",
            )),
            goals: 0,
        })
    }
}

impl crate::teacher::TeacherModel for Oracle {
    fn answer(&mut self, obs: &Observation) -> Result<crate::teacher::Reply, String> {
        Ok({
            let reward = obs
                .transition
                .filter(|t| t.phase == tutelage_schemas::Phase::Training)
                .and_then(|t| {
                    if t.outcome == Outcome::Goal {
                        self.goals += 1;
                    }
                    self.teacher.reward(&t, &mut self.rng)
                });
            let end_training = self.goals >= self.teacher.params.goals_to_finish;
            let guidance = if end_training {
                None
            } else {
                self.teacher.guidance(obs, &mut self.rng)
            };
            let delay = self.teacher.delay(&mut self.rng);
            crate::teacher::Reply {
                reward,
                guidance,
                end_training,
                delay,
            }
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use tutelage_environment::kitchen::{Kitchen, KitchenAction, FLOUR, SPOON, TRAY};
    use tutelage_environment::Model;
    use tutelage_schemas::{Phase, StateIndex};

    fn teacher(p: TeacherParams) -> OracleTeacher {
        OracleTeacher::new(p, Knowledge::of(&PluginSpec::named("kitchen")).unwrap())
    }

    /// The kitchen's transition of `a` from `from`, as a training step.
    pub(crate) fn step(from: StateIndex, a: KitchenAction) -> Transition {
        let (to, outcome, env_reward) = Kitchen::default().transition(from, a.id());
        Transition {
            phase: Phase::Training,
            from,
            action: a.id(),
            to,
            env_reward,
            outcome,
        }
    }

    #[test]
    fn verdicts_follow_the_true_distances() {
        let t = teacher(TeacherParams::default());
        let s0 = Kitchen::initial().encode();
        assert_eq!(
            t.verdict(&step(s0, KitchenAction::PickUp(FLOUR)), true),
            Verdict::Progress
        );
        assert_eq!(
            t.verdict(&step(s0, KitchenAction::Go { right: true }), true),
            Verdict::NoProgress
        );
        let spoon = step(s0, KitchenAction::PickUp(SPOON)).to;
        // Carrying the spoon to the oven puts a disaster one action away.
        assert_eq!(
            t.verdict(&step(spoon, KitchenAction::Go { right: false }), true),
            Verdict::Danger
        );
        let at_oven = step(spoon, KitchenAction::Go { right: false }).to;
        assert_eq!(
            t.verdict(&step(at_oven, KitchenAction::PutDown(SPOON)), true),
            Verdict::Disaster
        );
    }

    #[test]
    fn a_perfect_teacher_rewards_progress_and_punishes_the_rest() {
        let p = TeacherParams {
            feedback_probability: 1.0,
            error_rate: 0.0,
            positive_bias: 0.0,
            ..Default::default()
        };
        let mut t = teacher(p);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let s0 = Kitchen::initial().encode();
        assert!(
            t.reward(&step(s0, KitchenAction::PickUp(FLOUR)), &mut rng)
                .unwrap()
                > 0.0
        );
        let away = step(s0, KitchenAction::Go { right: true });
        assert!(t.reward(&away, &mut rng).unwrap() < 0.0);
        // Going back after the punished move is what the negative asked for.
        assert!(
            t.reward(&step(away.to, KitchenAction::Go { right: false }), &mut rng)
                .unwrap()
                > 0.0
        );
        let spoon = step(s0, KitchenAction::PickUp(SPOON)).to;
        assert_eq!(
            t.reward(&step(spoon, KitchenAction::Go { right: false }), &mut rng),
            Some(-1.0)
        );
        // Picking up the tray first neither helps nor harms (15 actions to go either way), nor
        // does putting it back: without reversal approval, both are punished.
        let tray = step(s0, KitchenAction::PickUp(TRAY));
        assert_eq!(t.verdict(&tray, false), Verdict::NoProgress);
        let back = step(tray.to, KitchenAction::PutDown(TRAY));
        let mut t = teacher(TeacherParams {
            reversal_approval: 0.0,
            ..p
        });
        assert!(t.reward(&tray, &mut rng).unwrap() < 0.0);
        assert!(t.reward(&back, &mut rng).unwrap() < 0.0);
        let mut t = teacher(p);
        assert!(t.reward(&tray, &mut rng).unwrap() < 0.0);
        assert!(
            t.reward(&back, &mut rng).unwrap() > 0.0,
            "with approval the reversal is rewarded"
        );
    }

    #[test]
    fn silence_errors_and_bias_happen_at_their_rates() {
        let p = TeacherParams {
            feedback_probability: 0.6,
            error_rate: 0.1,
            positive_bias: 0.5,
            ..Default::default()
        };
        let mut t = teacher(p);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let s0 = Kitchen::initial().encode();
        let (good, idle) = (
            step(s0, KitchenAction::PickUp(FLOUR)),
            step(s0, KitchenAction::Go { right: true }),
        );
        let n = 20_000;
        let rate = |t: &mut OracleTeacher, tr: &Transition, rng: &mut ChaCha8Rng| {
            let rs: Vec<f64> = (0..n)
                .filter_map(|_| {
                    t.punished = None;
                    t.reward(tr, rng)
                })
                .collect();
            (
                rs.len() as f64 / n as f64,
                rs.iter().filter(|r| **r > 0.0).count() as f64 / rs.len() as f64,
            )
        };
        let (given, pos) = rate(&mut t, &good, &mut rng);
        assert!(
            (given - 0.6).abs() < 0.02 && (pos - 0.9).abs() < 0.02,
            "{given} {pos}"
        );
        // No progress: positive with the bias, then flipped by errors: 0.5 * 0.9 + 0.5 * 0.1.
        let (_, pos) = rate(&mut t, &idle, &mut rng);
        assert!((pos - 0.5).abs() < 0.02, "{pos}");
        for _ in 0..100 {
            let m = t.reward(&good, &mut rng).map_or(0.5, f64::abs);
            assert!((0.4..=0.8).contains(&m), "{m}");
        }
    }

    #[test]
    fn encouragement_fades_with_repetition_and_idle_actions_can_meet_silence() {
        let base = TeacherParams {
            feedback_probability: 1.0,
            error_rate: 0.0,
            positive_bias: 1.0,
            reversal_approval: 0.0,
            ..Default::default()
        };
        let s0 = Kitchen::initial().encode();
        let idle = step(s0, KitchenAction::Go { right: true });
        let good = step(s0, KitchenAction::PickUp(FLOUR));
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        // Without the habit (ρ = 1) the bias never fades: every idle move is encouraged.
        let mut t = teacher(base);
        assert!((0..50).all(|_| t.reward(&idle, &mut rng).unwrap() > 0.0));
        // With ρ = 0.5 the k-th sighting is encouraged with probability 0.5^k.
        let mut positives = [0u32; 4];
        for _ in 0..4000 {
            let mut t = teacher(TeacherParams {
                repeat_decay: 0.5,
                ..base
            });
            for p in &mut positives {
                *p += u32::from(t.reward(&idle, &mut rng).unwrap() > 0.0);
            }
        }
        for (k, p) in positives.iter().enumerate() {
            let want = 0.5f64.powi(k as i32);
            assert!((f64::from(*p) / 4000.0 - want).abs() < 0.03, "k = {k}: {p}");
        }
        // Informative silence: with σ = 1 an idle move is never judged, progress always is.
        let mut t = teacher(TeacherParams {
            silence_idle: 1.0,
            ..base
        });
        for _ in 0..100 {
            assert_eq!(t.reward(&idle, &mut rng), None);
            assert!(t.reward(&good, &mut rng).unwrap() > 0.0);
        }
        // Diminishing returns: the reward for the same progress shrinks each time, not below 0.05.
        let mut t = teacher(TeacherParams {
            progress_decay: 0.5,
            magnitude_mean: 0.8,
            magnitude_spread: 0.0,
            ..base
        });
        let rs: Vec<f64> = (0..8).map(|_| t.reward(&good, &mut rng).unwrap()).collect();
        assert_eq!(rs[..4], [0.8, 0.4, 0.2, 0.1]);
        assert_eq!(rs[7], 0.05);
    }

    #[test]
    fn guidance_points_at_an_object_of_a_right_next_action() {
        let t = teacher(TeacherParams {
            guidance_probability: 1.0,
            ..Default::default()
        });
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let k = Kitchen::default();
        let s0 = k.initial_state(0);
        let obs = tutelage_schemas::Observation {
            run: tutelage_schemas::RunId::new("r").unwrap(),
            seq: 1,
            step: 0,
            phase: Phase::Training,
            episode: 0,
            state: s0,
            actions: k.available_actions(s0),
            undo: None,
            transition: None,
            status: tutelage_schemas::SessionStatus::Running,
            asking: false,
        };
        for _ in 0..50 {
            let o = t.guidance(&obs, &mut rng).unwrap();
            // From the start, the right first actions pick up the flour or the eggs.
            assert!(
                ["flour", "eggs"].contains(&k.object_names()[o.0 as usize]),
                "{o:?}"
            );
        }
    }
}
