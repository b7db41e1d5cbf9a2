//! COACH (MacGlashan et al., ICML 2017): feedback read as the advantage of the action under the
//! learner's current policy, in an actor-critic update with an eligibility trace.

use crate::agent::{Agent, Inbound, Learned, LearnerError};
use crate::feedback_learners::{argmax, candidates, one_reading, one_strategy, rewards, Taken};
use rand::Rng;
use std::collections::HashMap;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{
    ActionId, Command, Credit, ObjectId, Observation, Phase, RunSpec, StateIndex,
};

/// COACH's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoachParams {
    /// The actor's step size.
    pub alpha: f64,
    /// The eligibility trace's decay λ.
    pub lambda: f64,
    /// The softmax temperature of the policy over the preferences.
    pub temperature: f64,
}

impl CoachParams {
    pub fn from_spec(spec: &PluginSpec) -> Result<Self, ParamError> {
        let mut r = spec.params.reader(CoachLearner::NAME);
        let p = CoachParams {
            alpha: r.take("alpha", 0.05, 0.0, 10.0)?,
            lambda: r.take("lambda", 0.95, 0.0, 1.0)?,
            temperature: r.take("temperature", 1.0, 1e-6, 1e6)?,
        };
        r.finish()?;
        Ok(p)
    }
}

/// COACH (`coach`): a softmax policy over preferences θ(s, a); after each action the trace
/// e ← λe + ∇θ log π(a | s) (for a tabular softmax with temperature τ, (1[b = a] − π(b | s)) / τ
/// on θ(s, b)), and the feedback f credited to it moves the policy: θ ← θ + α f e. The feedback
/// is read as the advantage of the action under the current policy; the trace carries it back
/// to the actions before.
pub struct CoachLearner {
    params: CoachParams,
    theta: HashMap<StateIndex, Vec<(ActionId, f64)>>,
    trace: HashMap<(StateIndex, ActionId), f64>,
    rng: crate::agent::LearnerRng,
    /// The latest training action and the actions it was chosen among, until the observation
    /// after it has been learned from.
    pending: Option<(Taken, Vec<ActionId>)>,
}

impl CoachLearner {
    pub const NAME: &'static str = "coach";

    pub fn new(spec: &RunSpec) -> Result<Self, ParamError> {
        one_strategy(Self::NAME, &spec.strategy)?;
        Ok(CoachLearner {
            params: CoachParams::from_spec(&spec.learner)?,
            theta: HashMap::new(),
            trace: HashMap::new(),
            rng: crate::agent::LearnerRng::new(spec.seed),
            pending: None,
        })
    }

    pub fn theta(&self, s: StateIndex, a: ActionId) -> f64 {
        self.theta
            .get(&s)
            .and_then(|r| r.iter().find(|(b, _)| *b == a))
            .map_or(0.0, |(_, t)| *t)
    }

    /// π(· | s) over `among`.
    pub fn policy(&self, s: StateIndex, among: &[ActionId]) -> Vec<f64> {
        let tau = self.params.temperature;
        let prefs: Vec<f64> = among.iter().map(|a| self.theta(s, *a) / tau).collect();
        let m = prefs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = prefs.iter().map(|p| (p - m).exp()).collect();
        let z: f64 = e.iter().sum();
        e.iter().map(|x| x / z).collect()
    }

    /// One step of COACH: the trace of action `a` in `s` (among `actions`), then feedback `f`.
    pub fn step(&mut self, s: StateIndex, a: ActionId, actions: &[ActionId], f: f64) {
        let p = self.params;
        for e in self.trace.values_mut() {
            *e *= p.lambda;
        }
        let pi = self.policy(s, actions);
        for (b, pb) in actions.iter().zip(&pi) {
            let grad = (f64::from(u8::from(*b == a)) - pb) / p.temperature;
            *self.trace.entry((s, *b)).or_insert(0.0) += grad;
        }
        self.trace.retain(|_, e| e.abs() > 1e-9);
        if f != 0.0 {
            for ((ts, tb), e) in &self.trace {
                let row = self.theta.entry(*ts).or_default();
                match row.iter_mut().find(|(x, _)| x == tb) {
                    Some(v) => v.1 += p.alpha * f * e,
                    None => row.push((*tb, p.alpha * f * e)),
                }
            }
        }
    }
}

impl Agent for CoachLearner {
    fn learn(&mut self, obs: &Observation, feedback: &[Inbound]) -> Result<Learned, LearnerError> {
        let mut credits = Vec::new();
        let mut f = None;
        // The feedback since the latest training action is about it (and, through the trace,
        // about the actions before it).
        if let Some((t, actions)) = self.pending.take() {
            for (r, _, source, seq) in rewards(feedback) {
                f = Some(f.unwrap_or(0.0) + r);
                credits.push(Credit {
                    source,
                    feedback_seq: seq,
                    step: t.step,
                    reward: r,
                });
            }
            self.step(
                t.state,
                t.action,
                &actions,
                f.unwrap_or(0.0).clamp(-1.0, 1.0),
            );
        }
        if obs.transition.is_some_and(|t| t.outcome.ends_episode()) {
            // A new episode: the trace does not reach across the reset.
            self.trace.clear();
        }
        Ok(Learned {
            credited: f,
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
        let action = if obs.phase == Phase::Test {
            let th = &self.theta;
            argmax(
                &among,
                |a| {
                    th.get(&s)
                        .and_then(|r| r.iter().find(|(b, _)| *b == a))
                        .map_or(0.0, |(_, t)| *t)
                },
                self.rng.at(obs.phase),
            )
        } else {
            let pi = self.policy(s, &among);
            let mut u: f64 = self.rng.at(obs.phase).gen();
            let mut pick = *among.last().expect("not empty");
            for (a, p) in among.iter().zip(&pi) {
                if u < *p {
                    pick = *a;
                    break;
                }
                u -= p;
            }
            pick
        };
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
            let all: Vec<ActionId> = obs.actions.iter().map(|a| a.id).collect();
            let t = Taken::of(obs, action, now_us);
            self.pending = Some((t, all));
        }
        Ok(())
    }

    one_reading!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::feedback_learners::test_support::*;

    /// MacGlashan et al.'s update, worked by hand for two actions at θ = 0 (π = ½ each) and
    /// τ = 1: after A with feedback 1, α = 1, λ = 0.5, the trace is (+½, −½), so θ(A) = ½ and
    /// θ(B) = −½. Then B with no feedback: the trace decays to (¼, −¼) and adds ∇ log π(B) =
    /// (−π(A), 1 − π(B)) with π(A) = e^½ / (e^½ + e^−½); feedback −1 then moves θ by −e.
    #[test]
    fn coach_moves_the_policy_by_the_feedback_along_the_eligibility_trace() {
        let mut c = CoachLearner::new(&spec(
            PluginSpec::named("coach")
                .with("alpha", 1.0)
                .with("lambda", 0.5)
                .with("temperature", 1.0),
        ))
        .unwrap();
        c.step(S, A, &[A, B], 1.0);
        assert!((c.theta(S, A) - 0.5).abs() < 1e-12 && (c.theta(S, B) + 0.5).abs() < 1e-12);
        let pa = 0.5f64.exp() / (0.5f64.exp() + (-0.5f64).exp());
        c.step(S, B, &[A, B], -1.0);
        let (ea, eb) = (0.25 - pa, -0.25 + pa);
        assert!(
            (c.theta(S, A) - (0.5 - ea)).abs() < 1e-12,
            "{}",
            c.theta(S, A)
        );
        assert!((c.theta(S, B) - (-0.5 - eb)).abs() < 1e-12);
        // Without feedback the policy does not move.
        let before = (c.theta(S, A), c.theta(S, B));
        c.step(S, A, &[A, B], 0.0);
        assert_eq!(before, (c.theta(S, A), c.theta(S, B)));
    }
}
