//! Leonardo's goal-hypothesis learner (the paper, section IV-A).
//!
//! A task is learned as a goal: each example — the world before and after the steps the teacher
//! asked for — yields the hypotheses consistent with it: every condition that the world after
//! meets and that names every button that changed (what changed was meant; what stayed may or
//! may not matter). A hypothesis's likelihood is the share of examples consistent with it. Asked
//! to do the task, the learner executes its best hypothesis (most examples; among equals the one
//! with fewest conditions) and waits for feedback. Positive: the task is done and the example
//! counts for it. Negative, with refinement: the teacher leads the rest of the way and the whole
//! change becomes a new example. Negative without refinement: the hypothesis is only marked wrong.

use std::collections::BTreeSet;
use tutelage_environment::workspace::{on, Goal, BUTTONS};
use tutelage_schemas::{ActionId, StateIndex};

/// Every goal condition over the buttons: 3^BUTTONS of them.
fn all_goals() -> Vec<Goal> {
    let mut out = vec![[None; BUTTONS]];
    for b in 0..BUTTONS {
        out = out
            .into_iter()
            .flat_map(|g| {
                [None, Some(true), Some(false)].into_iter().map(move |v| {
                    let mut h = g;
                    h[b] = v;
                    h
                })
            })
            .collect();
    }
    out
}

/// Whether hypothesis `h` is consistent with the example `before → after`.
pub fn consistent(h: &Goal, before: StateIndex, after: StateIndex) -> bool {
    (0..BUTTONS).all(|b| {
        let changed = on(before, b) != on(after, b);
        match h[b] {
            Some(v) => on(after, b) == v,
            None => !changed,
        }
    })
}

#[derive(Debug, Clone, Default)]
pub struct GoalLearner {
    examples: Vec<(StateIndex, StateIndex)>,
    /// Hypotheses marked wrong by a negative answer (without refinement).
    wrong: BTreeSet<[i8; BUTTONS]>,
}

fn key(h: &Goal) -> [i8; BUTTONS] {
    h.map(|v| match v {
        None => 0,
        Some(true) => 1,
        Some(false) => -1,
    })
}

impl GoalLearner {
    pub fn examples(&self) -> usize {
        self.examples.len()
    }

    pub fn add_example(&mut self, before: StateIndex, after: StateIndex) {
        self.examples.push((before, after));
    }

    pub fn mark_wrong(&mut self, h: &Goal) {
        self.wrong.insert(key(h));
    }

    /// The hypotheses with at least one consistent example, with their likelihoods, best first.
    pub fn hypotheses(&self) -> Vec<(Goal, f64)> {
        let n = self.examples.len().max(1) as f64;
        let mut hs: Vec<(Goal, usize)> = all_goals()
            .into_iter()
            .filter(|h| !self.wrong.contains(&key(h)))
            .map(|h| {
                (
                    h,
                    self.examples
                        .iter()
                        .filter(|(b, a)| consistent(&h, *b, *a))
                        .count(),
                )
            })
            .filter(|(_, c)| *c > 0)
            .collect();
        hs.sort_by_key(|(h, c)| {
            (
                std::cmp::Reverse(*c),
                h.iter().filter(|v| v.is_some()).count(),
                key(h),
            )
        });
        hs.into_iter().map(|(h, c)| (h, c as f64 / n)).collect()
    }

    /// The best hypothesis and its likelihood (its confidence: low confidence is what makes
    /// Leo look tentative).
    pub fn best(&self) -> Option<(Goal, f64)> {
        self.hypotheses().into_iter().next()
    }

    /// The presses that make `h` true from `s`.
    pub fn plan(h: &Goal, s: StateIndex) -> Vec<ActionId> {
        (0..BUTTONS)
            .filter(|&b| h[b].is_some_and(|v| on(s, b) != v))
            .map(|b| ActionId(b as u16))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL_ON: Goal = [Some(true), Some(true), Some(true)];
    const FIRST_ONLY: Goal = [Some(true), Some(false), Some(false)];

    #[test]
    fn an_example_yields_every_consistent_hypothesis() {
        let mut l = GoalLearner::default();
        // From all off, the teacher asked for button 1 only.
        l.add_example(StateIndex(0b000), StateIndex(0b001));
        let hs: Vec<Goal> = l.hypotheses().into_iter().map(|(h, _)| h).collect();
        assert_eq!(
            hs.len(),
            4,
            "button 1 on, and buttons 2 and 3 off or either: {hs:?}"
        );
        assert_eq!(hs[0], [Some(true), None, None], "the most general first");
        assert!(hs.contains(&FIRST_ONLY));
        assert!(l.hypotheses().iter().all(|(_, p)| *p == 1.0));
    }

    #[test]
    fn likelihood_is_the_share_of_consistent_examples() {
        let mut l = GoalLearner::default();
        l.add_example(StateIndex(0b000), StateIndex(0b001));
        l.add_example(StateIndex(0b110), StateIndex(0b001));
        let best = l.best().unwrap();
        assert_eq!(
            best,
            (FIRST_ONLY, 1.0),
            "only 'first on, others off' explains both"
        );
        let general = l
            .hypotheses()
            .into_iter()
            .find(|(h, _)| *h == [Some(true), None, None])
            .unwrap();
        assert_eq!(
            general.1, 0.5,
            "button 1 alone explains the first example, not the second, where 2 and 3 changed"
        );
        l.add_example(StateIndex(0b000), StateIndex(0b111));
        let p = l
            .hypotheses()
            .into_iter()
            .find(|(h, _)| *h == ALL_ON)
            .unwrap()
            .1;
        assert!((p - 1.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn plans_press_what_the_hypothesis_needs() {
        assert_eq!(
            GoalLearner::plan(&FIRST_ONLY, StateIndex(0b110)),
            vec![ActionId(0), ActionId(1), ActionId(2)]
        );
        assert_eq!(
            GoalLearner::plan(&[None, Some(false), None], StateIndex(0b001)),
            vec![]
        );
    }

    #[test]
    fn a_wrong_hypothesis_is_not_chosen_again() {
        let mut l = GoalLearner::default();
        l.add_example(StateIndex(0b000), StateIndex(0b001));
        let (first, _) = l.best().unwrap();
        l.mark_wrong(&first);
        assert_ne!(l.best().unwrap().0, first);
    }
}
