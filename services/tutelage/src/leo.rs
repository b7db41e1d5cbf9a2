//! Leonardo's task learning with refinement, against no refinement, in Leo's workspace.
//!
//! One session per task and seed: the teacher demonstrates the task once (it asks for each
//! step; Leo compares the world before and after), then Leo is asked to do the task in new
//! situations, executes his best hypothesis and waits for the answer. With refinement a negative
//! answer leads to the teacher walking him through the rest, and the whole change becomes a new
//! example; without it, the hypothesis is only marked wrong. Counted until Leo's best hypothesis
//! is the true goal: demonstrations (the first one and every refinement) and feedback turns.

use crate::stats::{mean, variance, welch, Tail};
use std::fmt::Write;
use tutelage_environment::workspace::{Goal, Workspace, TASKS};
use tutelage_environment::Model;
use tutelage_learner::hypothesis::GoalLearner;
use tutelage_schemas::spec::Params;
use tutelage_teacher::workspace::WorkspaceTeacher;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Session {
    pub task: usize,
    pub refinement: bool,
    pub demonstrations: u32,
    pub turns: u32,
    /// Whether the best hypothesis became the true goal within the cap on turns.
    pub converged: bool,
}

fn apply(
    w: &Workspace,
    mut s: tutelage_schemas::StateIndex,
    presses: &[tutelage_schemas::ActionId],
) -> tutelage_schemas::StateIndex {
    for a in presses {
        s = w.transition(s, *a).0;
    }
    s
}

pub fn session(task: usize, refinement: bool, seed: u64, max_turns: u32) -> Session {
    let w = Workspace::from_params(&Params::new().with("task", task as f64)).expect("a known task");
    let goal: Goal = *w.goal();
    let mut teacher = WorkspaceTeacher::new(goal, seed);
    let mut leo = GoalLearner::default();
    // The first demonstration: the teacher asks for each step.
    let s0 = teacher.situation();
    let s1 = apply(&w, s0, &teacher.steps(s0));
    leo.add_example(s0, s1);
    let (mut demonstrations, mut turns) = (1, 0);
    let converged = |leo: &GoalLearner| leo.best().is_some_and(|(h, _)| h == goal);
    while !converged(&leo) && turns < max_turns {
        let Some((h, _)) = leo.best() else { break };
        let start = teacher.situation();
        let end = apply(&w, start, &GoalLearner::plan(&h, start));
        turns += 1;
        if teacher.judge(end) {
            // Positive: the task is complete and the hypothesis gains the example.
            leo.add_example(start, end);
        } else if refinement {
            // Negative, with refinement: the teacher leads the rest; the whole change is an example.
            let done = apply(&w, end, &teacher.steps(end));
            leo.add_example(start, done);
            demonstrations += 1;
        } else {
            leo.mark_wrong(&h);
        }
    }
    Session {
        task,
        refinement,
        demonstrations,
        turns,
        converged: converged(&leo),
    }
}

/// Every task × condition × seed, and a table of the comparison.
pub fn compare(seeds: u32, seed: u64, max_turns: u32) -> (Vec<Session>, String) {
    let mut all = Vec::new();
    for task in 0..TASKS.len() {
        for refinement in [true, false] {
            for i in 0..seeds {
                all.push(session(
                    task,
                    refinement,
                    tutelage_schemas::seed::derive(seed, &format!("leo-{task}-{i}")),
                    max_turns,
                ));
            }
        }
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<30} {:>22} {:>22} {:>22} {:>22}",
        "task", "demos: refinement", "demos: none", "turns: refinement", "turns: none"
    );
    for (task, (name, _)) in TASKS.iter().enumerate() {
        let pick = |r: bool, f: fn(&Session) -> u32| -> Vec<f64> {
            all.iter()
                .filter(|s| s.task == task && s.refinement == r)
                .map(|s| f64::from(f(s)))
                .collect()
        };
        let cell = |v: &[f64], conv: usize| {
            format!(
                "{:.2} ({:.2}) {}/{}",
                mean(v),
                if v.len() > 1 { variance(v).sqrt() } else { 0.0 },
                conv,
                v.len()
            )
        };
        let conv = |r: bool| {
            all.iter()
                .filter(|s| s.task == task && s.refinement == r && s.converged)
                .count()
        };
        let (dr, dn) = (
            pick(true, |s| s.demonstrations),
            pick(false, |s| s.demonstrations),
        );
        let (tr, tn) = (pick(true, |s| s.turns), pick(false, |s| s.turns));
        let _ = writeln!(
            out,
            "{name:<30} {:>22} {:>22} {:>22} {:>22}",
            cell(&dr, conv(true)),
            cell(&dn, conv(false)),
            cell(&tr, conv(true)),
            cell(&tn, conv(false))
        );
        if let Some(w) = welch(&tr, &tn, Tail::Less) {
            let _ = writeln!(out, "{:<30} turns, refinement against none: Welch t = {:.2} (df {:.0}), one-tailed p = {:.2e}", "", w.t, w.df, w.p);
        }
    }
    out += "mean (sd) until Leo's best hypothesis is the true goal, then sessions converged / sessions; a demonstration is\nthe first teaching and every refinement, a turn an attempt the teacher answered.\n";
    (all, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn with_refinement_leo_converges_on_every_task() {
        for task in 0..TASKS.len() {
            for seed in 0..50 {
                let s = session(task, true, seed, 50);
                assert!(
                    s.converged,
                    "task {task} ({}), seed {seed}: {s:?}",
                    TASKS[task].0
                );
            }
        }
    }

    #[test]
    fn without_refinement_leo_can_settle_on_a_goal_too_specific_to_ever_fail() {
        // Marking wrong only what fails cannot remove a wrong hypothesis whose executions happen
        // to succeed: on "the first and the third on", the no-refinement condition gets stuck.
        let stuck: Vec<Session> = (0..100)
            .map(|seed| session(2, false, seed, 50))
            .filter(|s| !s.converged)
            .collect();
        assert!(!stuck.is_empty());
        for task in [0, 1, 3] {
            assert!(
                (0..50).all(|seed| session(task, false, seed, 50).converged),
                "task {task}"
            );
        }
    }

    #[test]
    fn a_negative_answer_with_refinement_ends_in_a_new_example() {
        // "The first on, the others off", taught from all off: Leo's first guess is "the first on".
        let w = Workspace::from_params(&Params::new().with("task", 1.0)).unwrap();
        let mut leo = GoalLearner::default();
        leo.add_example(
            tutelage_schemas::StateIndex(0b000),
            tutelage_schemas::StateIndex(0b001),
        );
        let (h, _) = leo.best().unwrap();
        assert_eq!(h, [Some(true), None, None]);
        // Asked from "2 and 3 on", he presses 1 only; the teacher says no and leads the rest.
        let teacher = WorkspaceTeacher::new(*w.goal(), 1);
        let start = tutelage_schemas::StateIndex(0b110);
        let end = apply(&w, start, &GoalLearner::plan(&h, start));
        assert!(!teacher.judge(end));
        let done = apply(&w, end, &teacher.steps(end));
        assert!(teacher.judge(done));
        leo.add_example(start, done);
        assert_eq!(leo.examples(), 2);
        assert_eq!(
            leo.best().unwrap().0,
            *w.goal(),
            "the whole change teaches the goal"
        );
    }
}
