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
    pub strategy: std::borrow::Cow<'static, str>,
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
    /// The teacher's delay, when known (`Feedback::delay_us`).
    pub delay_us: Option<u64>,
}

#[derive(Debug, Default)]
struct Partial {
    phase: Option<Phase>,
    episode: u32,
    state: Option<StateIndex>,
    command: Option<Command>,
    strategy: std::borrow::Cow<'static, str>,
    next_state: Option<StateIndex>,
    outcome: Option<Outcome>,
    env_reward: Option<f64>,
    teacher_reward: Option<f64>,
    credited: Option<f64>,
    decided_us: u64,
    belief: Option<(String, f64)>,
}

/// A run's rows under construction, by step: dense from step 0 (steps arrive nearly in order),
/// with a sparse map for a step far beyond the dense ones, so that a corrupt or forged step
/// number costs one entry and not memory up to it.
#[derive(Debug, Default)]
struct Rows {
    dense: Vec<Partial>,
    /// Steps at least `dense.len()`: their keys are always beyond the dense rows.
    sparse: BTreeMap<u64, Partial>,
}

/// How far beyond the dense rows a step may be and still extend them.
const REACH: u64 = 4096;

impl Rows {
    fn entry(&mut self, k: u64) -> &mut Partial {
        let n = self.dense.len() as u64;
        if k >= n && k < n + REACH {
            self.dense.resize_with(k as usize + 1, Partial::default);
            // Sparse rows the dense ones now cover move in (their slots are fresh).
            while let Some(e) = self.sparse.first_entry() {
                if *e.key() > k {
                    break;
                }
                let (key, row) = e.remove_entry();
                self.dense[key as usize] = row;
            }
        }
        if k < self.dense.len() as u64 {
            &mut self.dense[k as usize]
        } else {
            self.sparse.entry(k).or_default()
        }
    }

    fn get(&self, k: u64) -> Option<&Partial> {
        if k < self.dense.len() as u64 {
            self.dense.get(k as usize)
        } else {
            self.sparse.get(&k)
        }
    }

    /// The rows of steps `from..to`, in order.
    fn range(&self, from: u64, to: u64) -> impl Iterator<Item = (u64, &Partial)> {
        let n = self.dense.len() as u64;
        let dense = (from.min(n)..to.min(n)).map(|k| (k, &self.dense[k as usize]));
        dense.chain(
            self.sparse
                .range(from.max(n)..to.max(from.max(n)))
                .map(|(k, r)| (*k, r)),
        )
    }
}

/// Sequence numbers seen from one publisher, to prove a run gap-free. They start at 1 and
/// nearly always arrive in order, so what is kept is the prefix seen without a gap and the
/// few seen beyond it.
#[derive(Debug, Default, Clone)]
pub struct SeqTracker {
    /// Every number in `1..next` has been seen.
    next: u64,
    /// Numbers seen beyond `next`.
    beyond: std::collections::BTreeSet<u64>,
    seen: usize,
}

/// How far beyond the next expected sequence number a message may be: a publisher's batches
/// arrive in order, so only a forged number is farther (it would make the run a `gap`).
pub const SEQ_WINDOW: u64 = 1 << 16;

/// What a sequence number is to its publisher's tracker.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Seen {
    New,
    /// Seen before: the message was delivered twice (a recovery, a replay).
    Again,
    /// More than [`SEQ_WINDOW`] beyond the next expected one (or 0): refused.
    OutOfWindow,
    /// Seen before, saying something else (times aside): one of the two is forged or corrupt.
    /// The first is kept, and the run's record can no longer be proven whole.
    Contested,
}

impl SeqTracker {
    /// Takes a sequence number: whether it is new, a duplicate, or refused.
    pub fn see(&mut self, seq: u64) -> Seen {
        let next = self.next.max(1);
        if seq == 0 || seq > next.saturating_add(SEQ_WINDOW) {
            return Seen::OutOfWindow;
        }
        if seq < next || self.beyond.contains(&seq) {
            return Seen::Again;
        }
        self.seen += 1;
        if seq == next {
            self.next = next + 1;
            while self.beyond.remove(&self.next) {
                self.next += 1;
            }
        } else {
            self.beyond.insert(seq);
        }
        Seen::New
    }

    /// The sequence numbers missing below the highest one seen (they start at 1), as
    /// inclusive ranges: as many as the numbers seen out of order at most, however large the
    /// numbers (a forged 2^40 is one range, not a list of a trillion).
    pub fn gaps(&self) -> Vec<(u64, u64)> {
        missing_ranges(self.next.max(1), self.beyond.iter().copied())
    }
    /// How many distinct messages were seen.
    pub fn count(&self) -> usize {
        self.seen
    }

    /// Whether `seq` has been seen.
    pub fn has(&self, seq: u64) -> bool {
        (1..self.next.max(1)).contains(&seq) || self.beyond.contains(&seq)
    }

    /// Whether exactly the numbers from 1 to `n` have been seen (a publisher said it sent `n`):
    /// none missing, and none beyond (a forged message numbered after the real ones).
    pub fn is_exactly(&self, n: u64) -> bool {
        self.next.max(1) == n + 1 && self.beyond.is_empty()
    }
}

/// The ranges (inclusive) of numbers from `from` up to the last of `present` that `present`
/// (ascending, each at least `from`) leaves out.
fn missing_ranges(from: u64, present: impl Iterator<Item = u64>) -> Vec<(u64, u64)> {
    let mut out = Vec::new();
    let mut cursor = from;
    for p in present {
        if p > cursor {
            out.push((cursor, p - 1));
        }
        cursor = cursor.max(p.saturating_add(1));
    }
    out
}

/// Ranges in words, the first few of them: `4, 6–7, 10–899999 (899,994 missing)`.
fn describe(ranges: &[(u64, u64)]) -> String {
    const SHOWN: usize = 8;
    let mut parts: Vec<String> = ranges
        .iter()
        .take(SHOWN)
        .map(|&(a, b)| {
            if a == b {
                a.to_string()
            } else {
                format!("{a}–{b}")
            }
        })
        .collect();
    if ranges.len() > SHOWN {
        parts.push(format!("and {} more ranges", ranges.len() - SHOWN));
    }
    let n: u128 = ranges.iter().map(|&(a, b)| u128::from(b - a) + 1).sum();
    format!("{} ({n} missing)", parts.join(", "))
}

/// The record of one run under construction.
#[derive(Debug, Default)]
pub struct RunRecord {
    rows: Rows,
    pub feedback: Vec<FeedbackRow>,
    pub strategy_changes: Vec<StrategyChanged>,
    /// Which step each feedback message's reward was credited to, from the learner's decisions.
    credits: BTreeMap<(FeedbackSource, u64), u64>,
    /// A person's messages the learner's decisions say they took ([`Decision::took`]).
    took: std::collections::BTreeSet<u64>,
    pub finished: Option<(bool, u32)>,
    /// The step of the observation that finished the session.
    final_step: Option<u64>,
    pub environment_seq: SeqTracker,
    pub learner_seq: SeqTracker,
    pub teacher_seq: SeqTracker,
    /// A person's feedback, by its client's numbers (never part of the gap check).
    pub human_seq: SeqTracker,
    /// Where each feedback message is in `feedback`, by (source, seq).
    feedback_at: std::collections::HashMap<(FeedbackSource, u64), usize>,
    /// Messages that came again under a sequence number already taken but said something else,
    /// as (publisher, seq).
    pub contested: Vec<(&'static str, u64)>,
    /// A service's plugin failed: the attempt cannot go on ([`tutelage_schemas::Failed`]), in
    /// words for the attempt's reason.
    pub failed: Option<String>,
}

impl RunRecord {
    /// An empty record with room for `steps` decisions, so that a session's growth does not
    /// copy its rows again and again.
    pub fn with_capacity(steps: usize) -> Self {
        let mut r = RunRecord::default();
        r.rows.dense.reserve(steps);
        r.feedback.reserve(steps);
        r
    }

    /// Folds in any of a run's messages, once: a duplicate, or a sequence number out of the
    /// window, changes nothing (which of them it was is returned).
    pub fn logged(&mut self, m: &tutelage_schemas::Logged) -> Seen {
        use tutelage_schemas::Logged;
        match m {
            Logged::Observation(o) => self.observation(o),
            Logged::Decision(d) => self.decision(d),
            Logged::Feedback(f) => self.feedback(f),
            Logged::StrategyChanged(c) => self.strategy_changed(c),
            Logged::Failed(f) => {
                let seen = match f.service {
                    tutelage_schemas::Service::Environment => self.environment_seq.see(f.seq),
                    tutelage_schemas::Service::Learner => self.learner_seq.see(f.seq),
                    _ => self.teacher_seq.see(f.seq),
                };
                if seen == Seen::New && self.failed.is_none() {
                    self.failed = Some(format!("the {} failed: {}", f.service.as_str(), f.reason));
                }
                seen
            }
        }
    }

    pub fn observation(&mut self, o: &Observation) -> Seen {
        let seen = self.environment_seq.see(o.seq);
        if seen == Seen::Again {
            // The row of its step says what the first one said.
            let same = self.rows.get(o.step).is_some_and(|r| {
                r.state == Some(o.state) && r.phase == Some(o.phase) && r.episode == o.episode
            });
            return self.again(same, "environment", o.seq);
        }
        if seen != Seen::New {
            return seen;
        }
        let row = self.rows.entry(o.step);
        row.phase = Some(o.phase);
        row.episode = o.episode;
        row.state = Some(o.state);
        if let Some(t) = o.transition {
            let prev = self.rows.entry(o.step.wrapping_sub(1));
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
        Seen::New
    }

    pub fn decision(&mut self, d: &Decision) -> Seen {
        let seen = self.learner_seq.see(d.seq);
        if seen == Seen::Again {
            let same = self
                .rows
                .get(d.step)
                .is_some_and(|r| r.command == Some(d.command) && r.strategy == d.strategy);
            // A strategy change shares the learner's numbers: a decision under its number is
            // another message.
            let change = self.strategy_changes.iter().any(|c| c.seq == d.seq);
            return self.again(same && !change, "learner", d.seq);
        }
        if seen != Seen::New {
            return seen;
        }
        let row = self.rows.entry(d.step);
        row.command = Some(d.command);
        row.strategy = d.strategy.clone();
        row.decided_us = d.decided_us;
        row.belief = d.belief.clone();
        if d.step > 0 {
            if let Some(c) = d.credited {
                self.rows.entry(d.step - 1).credited = Some(c);
            }
        }
        for c in &d.credits {
            let row = self.rows.entry(c.step);
            row.teacher_reward = Some(row.teacher_reward.unwrap_or(0.0) + c.reward);
            self.credits.insert((c.source, c.feedback_seq), c.step);
        }
        self.took.extend(d.took.iter().map(|t| t.seq));
        Seen::New
    }

    pub fn feedback(&mut self, f: &Feedback) -> Seen {
        // A person's client numbers its messages too, though nobody can prove them gap-free.
        let seen = match f.source {
            FeedbackSource::Simulated => self.teacher_seq.see(f.seq),
            FeedbackSource::Human => self.human_seq.see(f.seq),
        };
        if seen == Seen::Again {
            let same = self
                .feedback_at
                .get(&(f.source, f.seq))
                .map(|&i| &self.feedback[i])
                .is_some_and(|r| {
                    r.step == f.step
                        && r.reward == f.reward
                        && r.guidance == f.guidance
                        && r.end_training == f.end_training
                });
            let who = match f.source {
                FeedbackSource::Simulated => "teacher",
                FeedbackSource::Human => "person",
            };
            return self.again(same, who, f.seq);
        }
        if seen != Seen::New {
            return seen;
        }
        self.feedback_at
            .insert((f.source, f.seq), self.feedback.len());
        self.feedback.push(FeedbackRow {
            seq: f.seq,
            step: f.step,
            reward: f.reward,
            guidance: f.guidance,
            end_training: f.end_training,
            source: f.source,
            sent_at_us: f.sent_at_us,
            delay_us: f.delay_us,
        });
        Seen::New
    }

    /// The step each feedback message's reward was credited to, by (source, seq).
    pub fn credited_step(&self, source: FeedbackSource, seq: u64) -> Option<u64> {
        self.credits.get(&(source, seq)).copied()
    }

    pub fn strategy_changed(&mut self, s: &StrategyChanged) -> Seen {
        let seen = self.learner_seq.see(s.seq);
        if seen == Seen::Again {
            let same = self
                .strategy_changes
                .iter()
                .any(|c| c.seq == s.seq && c.step == s.step && c.from == s.from && c.to == s.to);
            return self.again(same, "learner", s.seq);
        }
        if seen == Seen::New {
            self.strategy_changes.push(s.clone());
        }
        seen
    }

    /// A sequence number seen before: a duplicate if the message says what the first said,
    /// else contested (kept in [`Self::contested`]).
    fn again(&mut self, same: bool, publisher: &'static str, seq: u64) -> Seen {
        if same {
            Seen::Again
        } else {
            self.contested.push((publisher, seq));
            Seen::Contested
        }
    }

    /// The feedback messages the learner's decisions credited or took that the record does not
    /// hold, as (source, seq): the learner heard them, so they were sent, and a record without
    /// them is not whole (a person's acknowledged reward among them).
    pub fn unheard(&self) -> Vec<(FeedbackSource, u64)> {
        let heard = |source: FeedbackSource, seq: u64| match source {
            FeedbackSource::Simulated => self.teacher_seq.has(seq),
            FeedbackSource::Human => self.human_seq.has(seq),
        };
        let mut out: Vec<(FeedbackSource, u64)> = self
            .credits
            .keys()
            .copied()
            .chain(self.took.iter().map(|s| (FeedbackSource::Human, *s)))
            .filter(|(source, seq)| !heard(*source, *seq))
            .collect();
        out.sort();
        out.dedup();
        out
    }

    /// Whether every message of the finished session has arrived: the final observation is
    /// in, every decision before it is in, no publisher's sequence has a gap, and every
    /// feedback message the learner credited or took is in.
    pub fn is_complete(&self) -> bool {
        let Some(last) = self.final_step else {
            return false;
        };
        self.contested.is_empty()
            && self.environment_seq.gaps().is_empty()
            && self.learner_seq.gaps().is_empty()
            && self.teacher_seq.gaps().is_empty()
            && self.unheard().is_empty()
            && (0..last).all(|k| {
                self.rows
                    .get(k)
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
                .get(k)
                .is_some_and(|r| r.command.is_some() && r.state.is_some());
            let next = self.rows.get(k + 1).is_some_and(|r| {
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
                parts.push(format!("{name} seq {}", describe(&g)));
            }
        }
        if !self.contested.is_empty() {
            let shown: Vec<String> = self
                .contested
                .iter()
                .take(8)
                .map(|(p, q)| format!("{p} {q}"))
                .collect();
            parts.push(format!(
                "{} messages said something else under a sequence number already taken (forged or corrupt; the first was kept): {}",
                self.contested.len(),
                shown.join(", ")
            ));
        }
        let unheard = self.unheard();
        if !unheard.is_empty() {
            let seqs = |source| {
                unheard
                    .iter()
                    .filter(|(s, _)| *s == source)
                    .map(|(_, q)| (*q, *q))
                    .collect::<Vec<_>>()
            };
            for (source, who) in [
                (FeedbackSource::Simulated, "the teacher's"),
                (FeedbackSource::Human, "the person's"),
            ] {
                let r = seqs(source);
                if !r.is_empty() {
                    parts.push(format!(
                        "{who} feedback the learner took, seq {}",
                        describe(&r)
                    ));
                }
            }
        }
        if let Some(last) = self.final_step {
            // The steps before the last that have all their parts; the rest are missing.
            let whole = self
                .rows
                .range(0, last)
                .filter(|(_, r)| r.command.is_some() && r.state.is_some())
                .map(|(k, _)| k)
                .chain(std::iter::once(last));
            let absent = missing_ranges(0, whole);
            if !absent.is_empty() {
                parts.push(format!("steps {}", describe(&absent)));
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

    /// The number of decisions with all their parts (what [`Self::steps`] would hold).
    pub fn step_count(&self) -> usize {
        self.step_rows(0, u64::MAX).count()
    }

    /// The decisions `from..to` that have all their parts.
    pub fn steps_in(&self, from: u64, to: u64) -> Vec<StepRow> {
        self.step_rows(from, to).collect()
    }

    /// The decisions `from..to` that have all their parts, one at a time.
    pub fn step_rows(&self, from: u64, to: u64) -> impl Iterator<Item = StepRow> + '_ {
        self.rows
            .range(from, to)
            .filter(|(k, _)| self.final_step.map_or(true, |f| *k < f))
            .filter_map(|(k, r)| {
                let (action, chosen_by, request) = match r.command? {
                    Command::Act { action, chosen_by } => (Some(action), Some(chosen_by), None),
                    Command::EndTraining => (None, None, Some("end_training")),
                    Command::AskGuidance => (None, None, Some("ask_guidance")),
                };
                Some(StepRow {
                    step: k,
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
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_gaps_are_found_whatever_the_order() {
        let mut t = SeqTracker::default();
        assert!(t.gaps().is_empty());
        let seen: Vec<Seen> = [1, 2, 5, 3, 3, 8].into_iter().map(|q| t.see(q)).collect();
        assert_eq!(seen[4], Seen::Again, "a duplicate is told apart");
        assert_eq!(t.gaps(), vec![(4, 4), (6, 7)]);
        for q in [7, 4, 6] {
            t.see(q);
        }
        assert!(t.gaps().is_empty());
        assert_eq!(t.count(), 8, "each message counts once");
        let mut late = SeqTracker::default();
        late.see(2);
        assert_eq!(late.gaps(), vec![(1, 1)], "the first is missing");
        // A forged number far ahead is refused, and leaves no gap; within the window it is one
        // range, and its description stays short.
        let mut forged = SeqTracker::default();
        forged.see(1);
        assert_eq!(forged.see(1 << 40), Seen::OutOfWindow);
        assert_eq!(forged.see(900_001), Seen::OutOfWindow);
        assert_eq!(forged.see(0), Seen::OutOfWindow);
        assert!(forged.gaps().is_empty());
        assert_eq!(forged.see(SEQ_WINDOW), Seen::New);
        assert_eq!(forged.gaps(), vec![(2, SEQ_WINDOW - 1)]);
        let text = describe(&forged.gaps());
        assert!(text.len() < 60, "{text}");
        let many: Vec<(u64, u64)> = (0..1000).map(|i| (i * 3, i * 3)).collect();
        assert!(describe(&many).len() < 120);
    }

    #[test]
    fn rows_are_dense_near_the_front_and_a_far_step_costs_one_entry() {
        let mut rows = Rows::default();
        rows.entry(2).episode = 2;
        rows.entry(u64::MAX).episode = 9;
        rows.entry(5000).episode = 5;
        assert_eq!(
            rows.dense.len(),
            3,
            "a far step does not grow the dense rows"
        );
        assert_eq!(rows.sparse.len(), 2);
        // The dense rows reach the sparse one: it moves in, whatever it held.
        for k in 3..=5000 {
            rows.entry(k);
        }
        assert_eq!(rows.sparse.len(), 1);
        assert_eq!(rows.get(5000).unwrap().episode, 5);
        assert_eq!(rows.get(u64::MAX).unwrap().episode, 9);
        let in_order: Vec<u64> = rows.range(0, u64::MAX).map(|(k, _)| k).collect();
        assert_eq!(in_order.len(), 5001);
        assert!(in_order.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(rows.range(4999, 5001).count(), 2);
    }
}
