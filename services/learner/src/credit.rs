//! Credit assignment: which action a person's reward is about.
//!
//! People reward an action after they see it, and in real time the agent may have acted again
//! by then. A rule maps a reward to one of the recent actions. `shown-action` (the default for
//! a person's study) credits the action the person had on screen when they pressed: the page
//! sends the step of the observation it showed, and the reward goes to the action that led to
//! it. `last-action` credits the latest action whatever the page showed; `delay-window`
//! credits the latest action taken between `max_s` and `min_s` seconds before the reward
//! arrived (TAMER: 0.2–0.8 s). Each falls back to the latest action when the one it names is
//! no longer among the recent ones.

use crate::agent::Inbound;
use std::collections::VecDeque;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::Credit;

/// How many past training actions a reward can still be credited to.
pub const HISTORY: usize = 64;

pub trait CreditAssignment: Send {
    fn name(&self) -> &'static str;
    /// The step to credit a reward to: it answers observation `shown` (the one the teacher
    /// saw) and was received at `received_us`. `recent` lists the recent actions as (step,
    /// taken at µs), oldest first; it is never empty.
    fn assign(&self, shown: u64, received_us: u64, recent: &[(u64, u64)]) -> u64;
}

/// The action that led to the observation the teacher saw.
pub struct ShownAction;

impl CreditAssignment for ShownAction {
    fn name(&self) -> &'static str {
        "shown-action"
    }
    fn assign(&self, shown: u64, _received_us: u64, recent: &[(u64, u64)]) -> u64 {
        let about = shown.checked_sub(1);
        recent
            .iter()
            .find(|(k, _)| Some(*k) == about)
            .or(recent.last())
            .expect("never empty")
            .0
    }
}

pub struct LastAction;

impl CreditAssignment for LastAction {
    fn name(&self) -> &'static str {
        "last-action"
    }
    fn assign(&self, _shown: u64, _received_us: u64, recent: &[(u64, u64)]) -> u64 {
        recent.last().expect("never empty").0
    }
}

pub struct DelayWindow {
    pub min_s: f64,
    pub max_s: f64,
}

impl CreditAssignment for DelayWindow {
    fn name(&self) -> &'static str {
        "delay-window"
    }
    fn assign(&self, _shown: u64, received_us: u64, recent: &[(u64, u64)]) -> u64 {
        let (lo, hi) = ((self.max_s * 1e6) as u64, (self.min_s * 1e6) as u64);
        recent
            .iter()
            .rev()
            .find(|(_, at)| {
                let age = received_us.saturating_sub(*at);
                age >= hi && age <= lo
            })
            .or(recent.last())
            .expect("never empty")
            .0
    }
}

pub const CREDIT_RULES: &[&str] = &["shown-action", "last-action", "delay-window"];

pub fn make_credit(spec: &PluginSpec) -> Result<Box<dyn CreditAssignment>, ParamError> {
    let mut r = spec.params.reader(&spec.name);
    let rule: Box<dyn CreditAssignment> = match spec.name.as_str() {
        "shown-action" => Box::new(ShownAction),
        "last-action" => Box::new(LastAction),
        "delay-window" => {
            let min_s = r.take("min_s", 0.2, 0.0, 60.0)?;
            let max_s = r.take("max_s", 0.8, min_s, 60.0)?;
            Box::new(DelayWindow { min_s, max_s })
        }
        other => {
            return Err(ParamError::UnknownPlugin {
                kind: "credit",
                name: other.into(),
                known: CREDIT_RULES.join(", "),
            })
        }
    };
    r.finish()?;
    Ok(rule)
}

/// A learner's memory for crediting rewards: its recent training actions and, for each, what
/// it needs to learn from that action again (`T`: the Q-learner's stored update, a Python
/// learner's transition). The Q-learner and the Python learner share it; the rule is the run's.
pub struct Crediting<T> {
    rule: Box<dyn CreditAssignment>,
    /// Recent training actions: (step, taken at µs), oldest first.
    recent: VecDeque<(u64, u64)>,
    /// What each recent training action led to, by step, oldest first.
    kept: VecDeque<(u64, T)>,
}

/// Where each teacher reward of a batch went ([`Crediting::assign`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Assigned<T> {
    /// The sum of the rewards credited to the latest action, if any was.
    pub latest: Option<f64>,
    /// Each reward credited to an older action, with what that action led to, in order.
    pub older: Vec<(T, f64)>,
    /// Every reward credited, for the decision's record.
    pub credits: Vec<Credit>,
}

impl<T: Copy> Crediting<T> {
    pub fn new(spec: &PluginSpec) -> Result<Self, ParamError> {
        Ok(Crediting {
            rule: make_credit(spec)?,
            recent: VecDeque::new(),
            kept: VecDeque::new(),
        })
    }

    /// A training action was taken at `step`, at `at_us`.
    pub fn took(&mut self, step: u64, at_us: u64) {
        self.recent.push_back((step, at_us));
        if self.recent.len() > HISTORY {
            self.recent.pop_front();
        }
    }

    /// What training action `step` led to, for a reward about it that comes later.
    pub fn keep(&mut self, step: u64, t: T) {
        self.kept.push_back((step, t));
        if self.kept.len() > HISTORY {
            self.kept.pop_front();
        }
    }

    /// Credits each teacher reward of `feedback` to the step the rule names: to `latest` (the
    /// action whose outcome this observation is), summed, or to an older action still kept. A
    /// reward before any action, or about an action no longer kept, is credited to nothing.
    pub fn assign(&mut self, feedback: &[Inbound], latest: Option<u64>) -> Assigned<T> {
        let mut out = Assigned {
            latest: None,
            older: Vec::new(),
            credits: Vec::new(),
        };
        for f in feedback {
            let Some(r) = f.feedback.reward else { continue };
            if self.recent.is_empty() {
                continue;
            }
            let step = self.rule.assign(
                f.feedback.step,
                f.received_us,
                self.recent.make_contiguous(),
            );
            if Some(step) == latest {
                out.latest = Some(out.latest.unwrap_or(0.0) + r);
            } else if let Some((_, t)) = self.kept.iter().find(|(k, _)| *k == step) {
                out.older.push((*t, r));
            } else {
                continue;
            }
            out.credits.push(Credit {
                source: f.feedback.source,
                feedback_seq: f.feedback.seq,
                step,
                reward: r,
            });
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rules() {
        let recent = [(3, 1_000_000), (4, 1_500_000), (5, 2_000_000)];
        assert_eq!(LastAction.assign(5, 2_100_000, &recent), 5);
        // The person saw observation 5, which step 4 led to: step 4, though 5 came since.
        assert_eq!(ShownAction.assign(5, 2_100_000, &recent), 4);
        assert_eq!(ShownAction.assign(6, 2_100_000, &recent), 5);
        // An observation older than the recent actions: the latest action.
        assert_eq!(ShownAction.assign(1, 2_100_000, &recent), 5);
        let w = DelayWindow {
            min_s: 0.2,
            max_s: 0.8,
        };
        // 0.65 s after step 4 and 0.15 s after step 5: step 4 is in the window.
        assert_eq!(w.assign(0, 2_150_000, &recent), 4);
        // 0.2 s after step 5: the latest action in the window.
        assert_eq!(w.assign(0, 2_200_000, &recent), 5);
        // Nothing in the window: the latest action.
        assert_eq!(w.assign(0, 2_050_000, &recent[2..]), 5);
        assert!(make_credit(
            &PluginSpec::named("delay-window")
                .with("min_s", 1.0)
                .with("max_s", 0.5)
        )
        .is_err());
        assert!(make_credit(&PluginSpec::named("psychic")).is_err());
    }
}
