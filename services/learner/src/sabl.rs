//! SABL (Loftin et al., AAAI 2014 / JAAMAS 2015): a Bayesian learner of the right action per
//! state that reads silence as evidence, by the trainer's strategy it infers.

use crate::agent::{Agent, Inbound, Learned, LearnerError};
use crate::feedback_learners::{argmax, candidates, one_reading, one_strategy, rewards, Taken};
use std::collections::HashMap;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{
    ActionId, Command, Credit, ObjectId, Observation, Phase, RunSpec, StateIndex,
};

/// SABL's parameters: the trainer model it assumes, and whether it infers the strategy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SablParams {
    pub epsilon: f64,
    pub mu_plus: f64,
    pub mu_minus: f64,
    /// 1: re-estimate μ+ and μ− from the feedback so far (by maximum likelihood on a 0.05–0.95
    /// grid, every `infer_every` actions), as I-SABL does by EM; 0: keep them.
    pub infer: bool,
    pub infer_every: u32,
}

impl SablParams {
    pub fn from_spec(spec: &PluginSpec) -> Result<Self, ParamError> {
        let mut r = spec.params.reader(SablLearner::NAME);
        let p = SablParams {
            epsilon: r.take("epsilon", 0.05, 0.0, 0.49)?,
            mu_plus: r.take("mu_plus", 0.1, 0.0, 0.99)?,
            mu_minus: r.take("mu_minus", 0.1, 0.0, 0.99)?,
            infer: r.take_u32("infer", 1, 0, 1)? == 1,
            infer_every: r.take_u32("infer_every", 25, 1, 1_000_000)?,
        };
        r.finish()?;
        Ok(p)
    }
}

/// What one state–action has been told: rewards, punishments, silences.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Told {
    pub plus: u32,
    pub minus: u32,
    pub silent: u32,
}

/// SABL (`sabl`): for each state, a posterior over which action is the right one, under the
/// trainer model of Loftin et al.: an action judged right is rewarded with probability
/// (1−ε)(1−μ+) and punished with ε(1−μ−), one judged wrong rewarded with ε(1−μ+) and punished
/// with (1−ε)(1−μ−), silence otherwise — so silence is evidence too, read by the strategy
/// (μ+, μ−). It takes the most probable right action (ties at random: exploration).
pub struct SablLearner {
    params: SablParams,
    told: HashMap<StateIndex, HashMap<ActionId, Told>>,
    rng: crate::agent::LearnerRng,
    actions_taken: u32,
    /// The latest training action, until the observation after it has been learned from.
    pending: Option<Taken>,
}

impl SablLearner {
    pub const NAME: &'static str = "sabl";

    pub fn new(spec: &RunSpec) -> Result<Self, ParamError> {
        one_strategy(Self::NAME, &spec.strategy)?;
        Ok(SablLearner {
            params: SablParams::from_spec(&spec.learner)?,
            told: HashMap::new(),
            rng: crate::agent::LearnerRng::new(spec.seed),
            actions_taken: 0,
            pending: None,
        })
    }

    /// (P(+), P(−), P(silence)) for an action that is right or wrong, under (ε, μ+, μ−).
    fn likelihoods(e: f64, mp: f64, mm: f64, right: bool) -> (f64, f64, f64) {
        let (p, m) = if right {
            ((1.0 - e) * (1.0 - mp), e * (1.0 - mm))
        } else {
            (e * (1.0 - mp), (1.0 - e) * (1.0 - mm))
        };
        (p, m, (1.0 - p - m).max(1e-12))
    }

    /// The logs of (P(+), P(−), P(silence)) for a right and for a wrong action.
    fn log_table(&self, mp: f64, mm: f64) -> [[f64; 3]; 2] {
        let e = self.params.epsilon;
        let ln = |(p, m, z): (f64, f64, f64)| [p.max(1e-300).ln(), m.max(1e-300).ln(), z.ln()];
        [
            ln(Self::likelihoods(e, mp, mm, true)),
            ln(Self::likelihoods(e, mp, mm, false)),
        ]
    }

    /// log P(what `s` was told | a is the right action), for each a of `among`, with the
    /// log-likelihoods `logs` of `log_table`.
    fn log_likelihoods(&self, s: StateIndex, among: &[ActionId], logs: &[[f64; 3]; 2]) -> Vec<f64> {
        let told = self.told.get(&s);
        let term = |t: &Told, l: &[f64; 3]| {
            f64::from(t.plus) * l[0] + f64::from(t.minus) * l[1] + f64::from(t.silent) * l[2]
        };
        // Every action is wrong but the candidate: start from "all wrong" and correct one.
        let all_wrong: f64 = told.map_or(0.0, |m| m.values().map(|t| term(t, &logs[1])).sum());
        among
            .iter()
            .map(|a| {
                let t = told.and_then(|m| m.get(a)).copied().unwrap_or_default();
                all_wrong - term(&t, &logs[1]) + term(&t, &logs[0])
            })
            .collect()
    }

    /// The posterior probability that each of `among` is the right action in `s`.
    pub fn posterior(&self, s: StateIndex, among: &[ActionId]) -> Vec<f64> {
        let logs = self.log_table(self.params.mu_plus, self.params.mu_minus);
        let ll = self.log_likelihoods(s, among, &logs);
        let m = ll.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = ll.iter().map(|l| (l - m).exp()).collect();
        let z: f64 = e.iter().sum();
        e.iter().map(|x| x / z).collect()
    }

    /// Records what the latest action was told.
    pub fn tell(&mut self, s: StateIndex, a: ActionId, reward: Option<f64>) {
        let t = self.told.entry(s).or_default().entry(a).or_default();
        match reward {
            Some(r) if r > 0.0 => t.plus += 1,
            Some(r) if r < 0.0 => t.minus += 1,
            _ => t.silent += 1,
        }
    }

    /// The trainer's strategy that best explains everything told so far (μ+, μ− on a grid),
    /// marginalising over the right action of each state seen.
    fn infer(&mut self) {
        let grid: Vec<f64> = (0..10).map(|i| 0.05 + 0.1 * f64::from(i)).collect();
        let states: Vec<(StateIndex, Vec<ActionId>)> = self
            .told
            .iter()
            .map(|(s, m)| (*s, m.keys().copied().collect()))
            .collect();
        let mut best = (f64::NEG_INFINITY, self.params.mu_plus, self.params.mu_minus);
        for &mp in &grid {
            for &mm in &grid {
                let logs = self.log_table(mp, mm);
                let total: f64 = states
                    .iter()
                    .map(|(s, among)| {
                        let ll = self.log_likelihoods(*s, among, &logs);
                        let m = ll.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                        m + ll.iter().map(|l| (l - m).exp()).sum::<f64>().ln()
                    })
                    .sum();
                if total > best.0 {
                    best = (total, mp, mm);
                }
            }
        }
        self.params.mu_plus = best.1;
        self.params.mu_minus = best.2;
    }
}

impl Agent for SablLearner {
    fn learn(&mut self, _obs: &Observation, feedback: &[Inbound]) -> Result<Learned, LearnerError> {
        // Each training action is told once: by the observation that follows it.
        let Some(t) = self.pending.take() else {
            return Ok(Learned::default());
        };
        let mut credits = Vec::new();
        let mut total = None;
        for (r, _, source, seq) in rewards(feedback) {
            total = Some(total.unwrap_or(0.0) + r);
            credits.push(Credit {
                source,
                feedback_seq: seq,
                step: t.step,
                reward: r,
            });
        }
        self.tell(t.state, t.action, total);
        if self.params.infer && self.actions_taken % self.params.infer_every == 0 {
            self.infer();
        }
        Ok(Learned {
            credited: total,
            credits,
        })
    }

    fn choose(
        &mut self,
        obs: &Observation,
        guidance: Option<ObjectId>,
        now_us: u64,
    ) -> Result<Command, LearnerError> {
        let s = obs.state;
        let (among, chosen_by) = candidates(obs, guidance);
        let post = self.posterior(s, &among);
        let action = argmax(
            &among,
            |a| among.iter().position(|b| *b == a).map_or(0.0, |i| post[i]),
            self.rng.at(obs.phase),
        );
        self.take(obs, action, now_us)?;
        Ok(Command::Act { action, chosen_by })
    }

    fn take(
        &mut self,
        obs: &Observation,
        action: ActionId,
        now_us: u64,
    ) -> Result<(), LearnerError> {
        if obs.phase == Phase::Training {
            self.pending = Some(Taken::of(obs, action, now_us));
            self.actions_taken += 1;
        }
        Ok(())
    }

    one_reading!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::feedback_learners::test_support::*;

    /// Loftin et al.'s likelihoods, worked by hand with ε = 0.05, μ+ = μ− = 0.1: one reward for
    /// A makes A right with probability 0.855 / (0.855 + 0.045) = 0.95. A reward-focused
    /// trainer (μ− = 0.9) who stays silent about A says it was wrong: P(silence | right) =
    /// 1 − 0.855 − 0.005 = 0.14 against P(silence | wrong) = 1 − 0.045 − 0.095 = 0.86.
    #[test]
    fn sabl_reads_rewards_and_silence_by_the_trainers_strategy() {
        let fixed = |mp: f64, mm: f64| {
            SablLearner::new(&spec(
                PluginSpec::named("sabl")
                    .with("mu_plus", mp)
                    .with("mu_minus", mm)
                    .with("infer", 0.0),
            ))
            .unwrap()
        };
        let mut s = fixed(0.1, 0.1);
        s.tell(S, A, Some(0.7));
        let p = s.posterior(S, &[A, B]);
        assert!((p[0] - 0.95).abs() < 1e-9, "{p:?}");
        let mut s = fixed(0.1, 0.9);
        s.tell(S, A, None);
        let p = s.posterior(S, &[A, B]);
        assert!((p[0] - 0.14 / (0.14 + 0.86)).abs() < 1e-9, "{p:?}");
        // And it acts on it: B, the one not judged wrong.
        let o = obs(0);
        assert!(matches!(
            s.choose(&o, None, 0).unwrap(),
            Command::Act { action: B, .. }
        ));
        // Through learn: the observation after the action tells it once (silence here).
        let mut s = fixed(0.1, 0.9);
        s.choose(&o, None, 0).unwrap();
        s.learn(&obs(1), &[reward(None, 1)]).unwrap();
        s.learn(&obs(2), &[]).unwrap();
        let told: u32 = s.told[&S]
            .values()
            .map(|t| t.plus + t.minus + t.silent)
            .sum();
        assert_eq!(told, 1, "told once");
    }

    #[test]
    fn sabl_infers_a_reward_focused_trainer_from_its_silences() {
        let mut s = SablLearner::new(&spec(PluginSpec::named("sabl"))).unwrap();
        // Many states: the right action (A) rewarded 9 times in 10, the wrong one (B) mostly met
        // with silence, seldom punished: μ+ low, μ− high.
        for k in 0..50u32 {
            let st = StateIndex(100 + k);
            for i in 0..10 {
                s.tell(st, A, (i < 9).then_some(1.0));
                s.tell(st, B, (i == 0).then_some(-1.0));
            }
        }
        s.infer();
        assert!(
            s.params.mu_plus < 0.2 && s.params.mu_minus > 0.8,
            "{:?}",
            s.params
        );
    }
}
