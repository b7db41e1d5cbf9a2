//! TAMER (Knox & Stone, K-CAP 2009): a model Ĥ of the teacher's reward function, each reward
//! credited over the delay window to the actions that were on screen, and a greedy choice on Ĥ.

use crate::agent::{Agent, Inbound, Learned, LearnerError};
use crate::feedback_learners::{
    argmax, candidates, one_reading, one_strategy, rewards, Recent, Taken,
};
use std::collections::HashMap;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{
    ActionId, Command, Credit, ObjectId, Observation, Phase, RunSpec, StateIndex,
};

/// TAMER's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TamerParams {
    /// The step size of Ĥ's update.
    pub alpha: f64,
    /// The delay window: a reward arriving at t is about what was on screen during
    /// [t − `max_delay_s`, t − `min_delay_s`], with a uniform density over it.
    pub min_delay_s: f64,
    pub max_delay_s: f64,
}

impl TamerParams {
    pub fn from_spec(spec: &PluginSpec) -> Result<Self, ParamError> {
        let mut r = spec.params.reader(Tamer::NAME);
        let p = TamerParams {
            alpha: r.take("alpha", 0.2, 0.0, 1.0)?,
            min_delay_s: r.take("min_delay_s", 0.2, 0.0, 60.0)?,
            max_delay_s: r.take("max_delay_s", 0.8, 0.0, 60.0)?,
        };
        r.finish()?;
        if p.max_delay_s <= p.min_delay_s {
            return Err(ParamError::OutOfRange {
                plugin: Tamer::NAME.into(),
                name: "max_delay_s".into(),
                value: p.max_delay_s,
                why: "the window's end must come after its start (min_delay_s)".into(),
            });
        }
        Ok(p)
    }
}

/// TAMER (`tamer`): learns Ĥ(s, a), a model of the teacher's reward, and acts greedily on it.
/// A reward h arriving at t gives each recent action i the credit c_i, the probability under
/// the delay density that the event the teacher reacted to happened while i was the latest
/// action; then, as TAMER's gradient step on the credit-weighted features,
/// Ĥ(s_i, a_i) ← Ĥ(s_i, a_i) + α c_i (h − Σ_j c_j Ĥ(s_j, a_j)). When no action falls in the
/// window, the latest action has all the credit. The times are the learner's: in real time its
/// clock's, in lockstep the lockstep clock's, where a reward arrives its teacher's drawn delay
/// after the observation it answers (`lockstep.rs`).
pub struct Tamer {
    params: TamerParams,
    h: HashMap<(StateIndex, ActionId), f64>,
    recent: Recent,
    rng: crate::agent::LearnerRng,
}

impl Tamer {
    pub const NAME: &'static str = "tamer";

    pub fn new(spec: &RunSpec) -> Result<Self, ParamError> {
        one_strategy(Self::NAME, &spec.strategy)?;
        Ok(Tamer {
            params: TamerParams::from_spec(&spec.learner)?,
            h: HashMap::new(),
            recent: Recent::default(),
            rng: crate::agent::LearnerRng::new(spec.seed),
        })
    }

    pub fn h(&self, s: StateIndex, a: ActionId) -> f64 {
        self.h.get(&(s, a)).copied().unwrap_or(0.0)
    }

    /// The credit of each recent action for a reward arriving at `t_us`.
    pub fn credits(&self, t_us: u64) -> Vec<(Taken, f64)> {
        let p = &self.params;
        let t = t_us as f64 / 1e6;
        let (lo, hi) = (t - p.max_delay_s, t - p.min_delay_s);
        let taken: Vec<Taken> = self.recent.0.iter().copied().collect();
        let mut out: Vec<(Taken, f64)> = taken
            .iter()
            .enumerate()
            .filter_map(|(i, a)| {
                let start = a.at_us as f64 / 1e6;
                let end = taken.get(i + 1).map_or(t, |b| b.at_us as f64 / 1e6);
                let overlap = (end.min(hi) - start.max(lo)).max(0.0);
                (overlap > 0.0).then(|| (*a, overlap / (hi - lo)))
            })
            .collect();
        if out.is_empty() {
            if let Some(a) = self.recent.latest() {
                out.push((a, 1.0));
            }
        }
        out
    }

    /// TAMER's update for one reward `h` with these credits.
    pub fn update(&mut self, h: f64, credits: &[(Taken, f64)]) {
        let predicted: f64 = credits
            .iter()
            .map(|(a, c)| c * self.h(a.state, a.action))
            .sum();
        let delta = h - predicted;
        for (a, c) in credits {
            *self.h.entry((a.state, a.action)).or_insert(0.0) += self.params.alpha * c * delta;
        }
    }
}

impl Agent for Tamer {
    fn learn(&mut self, _obs: &Observation, feedback: &[Inbound]) -> Result<Learned, LearnerError> {
        let mut credits = Vec::new();
        let mut total = None;
        let latest = self.recent.latest().map(|t| t.step);
        for (r, at, source, seq) in rewards(feedback) {
            let c = self.credits(at);
            self.update(r, &c);
            for (a, share) in &c {
                credits.push(Credit {
                    source,
                    feedback_seq: seq,
                    step: a.step,
                    reward: r * share,
                });
                if Some(a.step) == latest {
                    total = Some(total.unwrap_or(0.0) + r * share);
                }
            }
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
        let (among, chosen_by) = candidates(obs, guidance);
        let h = &self.h;
        let s = obs.state;
        let action = argmax(
            &among,
            |a| h.get(&(s, a)).copied().unwrap_or(0.0),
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
            self.recent.push(Taken::of(obs, action, now_us));
        }
        Ok(())
    }

    one_reading!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::feedback_learners::test_support::*;

    /// Knox & Stone's credit over the delay window, worked by hand: actions at 0 s and 0.5 s, a
    /// reward at 0.9 s, window [0.2, 0.8] s before it, so [0.1, 0.7]: the first action was the
    /// latest for 0.4 s of it (credit 2/3), the second for 0.2 s (1/3). With Ĥ = 0, α = 0.5 and
    /// h = 1, the error is 1: Ĥ(first) = 0.5 · 2/3, Ĥ(second) = 0.5 · 1/3.
    #[test]
    fn tamer_spreads_a_reward_over_the_delay_window_and_steps_on_the_credit_weighted_error() {
        let mut real_time = spec(PluginSpec::named("tamer").with("alpha", 0.5));
        real_time.protocol.pacing = tutelage_schemas::Pacing::RealTime { wait_ms: 300 };
        let mut t = Tamer::new(&real_time).unwrap();
        t.recent.push(taken(0, 0.0, A));
        t.recent.push(Taken {
            state: StateIndex(6),
            ..taken(1, 0.5, B)
        });
        let c = t.credits(900_000);
        assert_eq!(c.len(), 2);
        assert!(
            (c[0].1 - 2.0 / 3.0).abs() < 1e-9 && (c[1].1 - 1.0 / 3.0).abs() < 1e-9,
            "{c:?}"
        );
        t.update(1.0, &c);
        assert!((t.h(S, A) - 1.0 / 3.0).abs() < 1e-9);
        assert!((t.h(StateIndex(6), B) - 1.0 / 6.0).abs() < 1e-9);
        // The same reward again: the error is now 1 − (2/3 · 1/3 + 1/3 · 1/6) = 13/18.
        t.update(1.0, &c);
        let delta = 1.0 - (2.0 / 3.0 / 3.0 + 1.0 / 18.0);
        assert!((t.h(S, A) - (1.0 / 3.0 + 0.5 * 2.0 / 3.0 * delta)).abs() < 1e-9);
        // A reward long after every action (nothing in its window) goes to the latest one.
        assert_eq!(
            t.credits(60_000_000),
            vec![(t.recent.latest().unwrap(), 1.0)]
        );
        // Greedy on Ĥ.
        let o = obs(2);
        for _ in 0..20 {
            assert!(matches!(
                t.choose(&o, None, 2_000_000).unwrap(),
                Command::Act { action: A, .. }
            ));
        }
    }
}
