//! From messages to rows, independent of arrival order.
//!
//! A step row is decision `k`: the state it was taken in (observation `k`), the action and
//! who chose it (decision `k`), where it led (the transition in observation `k + 1`), the
//! teacher's reward for it (lockstep feedback answering observation `k + 1`) and the reward the
//! learner credited (decision `k + 1`). Each message fills its part of a row, so rows come out
//! the same whether messages arrive in order (in memory) or interleaved (over the bus).

use std::collections::BTreeMap;
use tutelage_schemas::{
    ActionId, ChosenBy, Command, Decision, Feedback, FeedbackSource, ObjectId, Observation,
    Outcome, Phase, SessionStatus, StateIndex, StrategyChanged,
};

/// One decision of a session.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRow {
    pub step: u64,
    pub phase: Phase,
    pub episode: u32,
    pub state: StateIndex,
    /// `None` for a decision that took no action (see `request`).
    pub action: Option<ActionId>,
    /// What a decision without an action asked for: `end_training` or `ask_guidance`.
    pub request: Option<&'static str>,
    pub chosen_by: Option<ChosenBy>,
    pub strategy: String,
    pub next_state: Option<StateIndex>,
    pub outcome: Option<Outcome>,
    pub env_reward: Option<f64>,
    /// The teachers' rewards credited to this action, summed (`None`: none was).
    pub teacher_reward: Option<f64>,
    /// The total reward the learner credited to this action.
    pub credited: Option<f64>,
    /// When the learner took the decision (µs; 0 in memory). A timestamp: not part of
    /// what must be identical across runs.
    pub decided_us: u64,
    /// A task learner's best hypothesis after the decision, with its likelihood.
    pub belief: Option<(String, f64)>,
}

/// One feedback message, as received.
#[derive(Debug, Clone, PartialEq)]
pub struct FeedbackRow {
    pub seq: u64,
    /// The observation the message answered.
    pub step: u64,
    pub reward: Option<f64>,
    pub guidance: Option<ObjectId>,
    pub end_training: bool,
    pub source: FeedbackSource,
    pub sent_at_us: u64,
}

#[derive(Debug, Default)]
struct Partial {
    phase: Option<Phase>,
    episode: u32,
    state: Option<StateIndex>,
    command: Option<Command>,
    strategy: String,
    next_state: Option<StateIndex>,
    outcome: Option<Outcome>,
    env_reward: Option<f64>,
    teacher_reward: Option<f64>,
    credited: Option<f64>,
    decided_us: u64,
    belief: Option<(String, f64)>,
}

/// Sequence numbers seen from one publisher, to prove a run gap-free.
#[derive(Debug, Default, Clone)]
pub struct SeqTracker {
    seen: Vec<u64>,
}

impl SeqTracker {
    pub fn see(&mut self, seq: u64) {
        self.seen.push(seq);
    }
    /// The sequence numbers missing below the highest one seen (they start at 1).
    pub fn gaps(&self) -> Vec<u64> {
        let mut s = self.seen.clone();
        s.sort_unstable();
        s.dedup();
        let max = s.last().copied().unwrap_or(0);
        (1..=max).filter(|n| s.binary_search(n).is_err()).collect()
    }
    pub fn count(&self) -> usize {
        self.seen.len()
    }
}

/// The record of one run under construction.
#[derive(Debug, Default)]
pub struct RunRecord {
    rows: BTreeMap<u64, Partial>,
    pub feedback: Vec<FeedbackRow>,
    pub strategy_changes: Vec<StrategyChanged>,
    /// Which step each feedback message's reward was credited to, from the learner's decisions.
    credits: BTreeMap<(FeedbackSource, u64), u64>,
    pub finished: Option<(bool, u32)>,
    /// The step of the observation that finished the session.
    final_step: Option<u64>,
    pub environment_seq: SeqTracker,
    pub learner_seq: SeqTracker,
    pub teacher_seq: SeqTracker,
}

impl RunRecord {
    /// Folds in any of a run's messages.
    pub fn logged(&mut self, m: &tutelage_schemas::Logged) {
        use tutelage_schemas::Logged;
        match m {
            Logged::Observation(o) => self.observation(o),
            Logged::Decision(d) => self.decision(d),
            Logged::Feedback(f) => self.feedback(f),
            Logged::StrategyChanged(c) => self.strategy_changed(c),
        }
    }

    pub fn observation(&mut self, o: &Observation) {
        self.environment_seq.see(o.seq);
        let row = self.rows.entry(o.step).or_default();
        row.phase = Some(o.phase);
        row.episode = o.episode;
        row.state = Some(o.state);
        if let Some(t) = o.transition {
            let prev = self.rows.entry(o.step.wrapping_sub(1)).or_default();
            prev.next_state = Some(t.to);
            prev.outcome = Some(t.outcome);
            prev.env_reward = Some(t.env_reward);
        }
        if let SessionStatus::Finished {
            test_success,
            test_actions,
        } = o.status
        {
            self.finished = Some((test_success, test_actions));
            self.final_step = Some(o.step);
        }
    }

    pub fn decision(&mut self, d: &Decision) {
        self.learner_seq.see(d.seq);
        let row = self.rows.entry(d.step).or_default();
        row.command = Some(d.command);
        row.strategy = d.strategy.clone();
        row.decided_us = d.decided_us;
        row.belief = d.belief.clone();
        if d.step > 0 {
            if let Some(c) = d.credited {
                self.rows.entry(d.step - 1).or_default().credited = Some(c);
            }
        }
        for c in &d.credits {
            let row = self.rows.entry(c.step).or_default();
            row.teacher_reward = Some(row.teacher_reward.unwrap_or(0.0) + c.reward);
            self.credits.insert((c.source, c.feedback_seq), c.step);
        }
    }

    pub fn feedback(&mut self, f: &Feedback) {
        if f.source == FeedbackSource::Simulated {
            self.teacher_seq.see(f.seq);
        }
        self.feedback.push(FeedbackRow {
            seq: f.seq,
            step: f.step,
            reward: f.reward,
            guidance: f.guidance,
            end_training: f.end_training,
            source: f.source,
            sent_at_us: f.sent_at_us,
        });
    }

    /// The step each feedback message's reward was credited to, by (source, seq).
    pub fn credited_step(&self, source: FeedbackSource, seq: u64) -> Option<u64> {
        self.credits.get(&(source, seq)).copied()
    }

    pub fn strategy_changed(&mut self, s: &StrategyChanged) {
        self.learner_seq.see(s.seq);
        self.strategy_changes.push(s.clone());
    }

    /// Whether every message of the finished session has arrived: the final observation is
    /// in, every decision before it is in, and no publisher's sequence has a gap.
    pub fn is_complete(&self) -> bool {
        let Some(last) = self.final_step else {
            return false;
        };
        self.environment_seq.gaps().is_empty()
            && self.learner_seq.gaps().is_empty()
            && self.teacher_seq.gaps().is_empty()
            && (0..last).all(|k| {
                self.rows
                    .get(&k)
                    .is_some_and(|r| r.command.is_some() && r.state.is_some())
            })
    }

    /// The number of leading steps whose rows are final: decision `k`'s row is final once
    /// decision `k + 1` has arrived (it carries the credit) or observation `k + 1` ended the
    /// session. Rewards credited late to older steps go to the credits, not to the rows.
    /// `known` is a prefix already known to be final, where the search starts.
    pub fn final_prefix(&self, known: u64) -> u64 {
        let mut k = known;
        loop {
            let here = self
                .rows
                .get(&k)
                .is_some_and(|r| r.command.is_some() && r.state.is_some());
            let next = self.rows.get(&(k + 1)).is_some_and(|r| {
                r.state.is_some() && (r.command.is_some() || self.final_step == Some(k + 1))
            });
            if !(here && next) {
                return k;
            }
            k += 1;
        }
    }

    /// The step of the observation that finished the session, once it has arrived.
    pub fn final_step(&self) -> Option<u64> {
        self.final_step
    }

    /// What is missing for the run to be complete, in words.
    pub fn missing(&self) -> String {
        let mut parts = Vec::new();
        for (name, t) in [
            ("environment", &self.environment_seq),
            ("learner", &self.learner_seq),
            ("teacher", &self.teacher_seq),
        ] {
            let g = t.gaps();
            if !g.is_empty() {
                parts.push(format!("{name} seq {g:?}"));
            }
        }
        if let Some(last) = self.final_step {
            let absent: Vec<u64> = (0..last)
                .filter(|k| {
                    !self
                        .rows
                        .get(k)
                        .is_some_and(|r| r.command.is_some() && r.state.is_some())
                })
                .collect();
            if !absent.is_empty() {
                parts.push(format!("steps {absent:?}"));
            }
        } else {
            parts.push("the final observation".into());
        }
        parts.join("; ")
    }

    /// The decisions of the session, in order (the final observation asks for none).
    pub fn steps(&self) -> Vec<StepRow> {
        self.steps_in(0, u64::MAX)
    }

    /// The decisions `from..to` that have all their parts.
    pub fn steps_in(&self, from: u64, to: u64) -> Vec<StepRow> {
        self.rows
            .range(from..to)
            .filter(|(k, _)| self.final_step.map_or(true, |f| **k < f))
            .filter_map(|(k, r)| {
                let (action, chosen_by, request) = match r.command? {
                    Command::Act { action, chosen_by } => (Some(action), Some(chosen_by), None),
                    Command::EndTraining => (None, None, Some("end_training")),
                    Command::AskGuidance => (None, None, Some("ask_guidance")),
                };
                Some(StepRow {
                    step: *k,
                    phase: r.phase?,
                    episode: r.episode,
                    state: r.state?,
                    action,
                    request,
                    chosen_by,
                    strategy: r.strategy.clone(),
                    next_state: r.next_state,
                    outcome: r.outcome,
                    env_reward: r.env_reward,
                    teacher_reward: r.teacher_reward,
                    credited: r.credited,
                    decided_us: r.decided_us,
                    belief: r.belief.clone(),
                })
            })
            .collect()
    }
}
