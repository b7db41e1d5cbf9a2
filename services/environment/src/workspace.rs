//! Leonardo's workspace: three button toys, each on or off, and tasks as goal conditions.
//!
//! The same [`Model`] trait as the kitchen, unchanged: a state is the buttons' bits, an action
//! presses (toggles) one button. A task — the goal the teacher has in mind — is a condition on
//! some buttons (`task` parameter, see [`TASKS`]); reaching it ends the episode as a success.

use crate::model::Model;
use tutelage_schemas::spec::{ParamError, Params};
use tutelage_schemas::{ActionId, Outcome, StateIndex};

pub const BUTTONS: usize = 3;
const NAMES: [&str; BUTTONS] = ["button 1", "button 2", "button 3"];

/// A goal condition: for each button, on (`Some(true)`), off (`Some(false)`) or either (`None`).
pub type Goal = [Option<bool>; BUTTONS];

/// The tasks a teacher can have in mind, by their `task` parameter.
pub const TASKS: &[(&str, Goal)] = &[
    ("all on", [Some(true), Some(true), Some(true)]),
    (
        "the first on, the others off",
        [Some(true), Some(false), Some(false)],
    ),
    ("the first and the third on", [Some(true), None, Some(true)]),
    ("the second off", [None, Some(false), None]),
];

pub fn on(s: StateIndex, b: usize) -> bool {
    s.0 & (1 << b) != 0
}

/// A goal in words, the same for the learner's beliefs and the recorder: `1:on 2:- 3:off`.
pub fn describe(goal: &Goal) -> String {
    goal.iter()
        .enumerate()
        .map(|(b, g)| {
            format!(
                "{}:{}",
                b + 1,
                match g {
                    Some(true) => "on",
                    Some(false) => "off",
                    None => "-",
                }
            )
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// Whether `s` meets `goal`.
pub fn meets(s: StateIndex, goal: &Goal) -> bool {
    goal.iter()
        .enumerate()
        .all(|(b, g)| g.is_none_or(|v| on(s, b) == v))
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    pub task: usize,
    /// The buttons' state an episode starts in (bits); 8: a different arrangement each
    /// episode, drawn from the episode's seed among those where the task is not done.
    pub start: u32,
}

impl Workspace {
    pub fn from_params(p: &Params) -> Result<Self, ParamError> {
        let mut r = p.reader("workspace");
        let w = Workspace {
            task: r.take_u32("task", 0, 0, TASKS.len() as u32 - 1)? as usize,
            start: r.take_u32("start", 8, 0, 1 << BUTTONS)?,
        };
        r.finish()?;
        Ok(w)
    }

    pub fn goal(&self) -> &Goal {
        &TASKS[self.task].1
    }
}

impl Model for Workspace {
    fn name(&self) -> &'static str {
        "workspace"
    }
    fn state_space(&self) -> u32 {
        1 << BUTTONS
    }
    fn action_count(&self) -> u16 {
        BUTTONS as u16
    }
    fn initial_state(&self, seed: u64) -> StateIndex {
        if self.start < 1 << BUTTONS {
            return StateIndex(self.start);
        }
        let open: Vec<u32> = (0..1 << BUTTONS)
            .filter(|s| !meets(StateIndex(*s), self.goal()))
            .collect();
        StateIndex(open[(tutelage_schemas::seed::mix64(seed) % open.len() as u64) as usize])
    }
    fn goal_description(&self) -> Option<String> {
        Some(describe(self.goal()))
    }
    fn available(&self, _s: StateIndex) -> Vec<ActionId> {
        (0..BUTTONS as u16).map(ActionId).collect()
    }
    fn transition(&self, s: StateIndex, a: ActionId) -> (StateIndex, Outcome, f64) {
        let next = StateIndex(s.0 ^ (1 << a.0));
        let outcome = if meets(next, self.goal()) {
            Outcome::Goal
        } else {
            Outcome::Continue
        };
        (next, outcome, 0.0)
    }
    fn undo(&self, a: ActionId) -> Option<ActionId> {
        // Pressing a toggle again undoes it.
        Some(a)
    }
    fn action_objects(&self, a: ActionId) -> u32 {
        1 << a.0
    }
    fn object_names(&self) -> &'static [&'static str] {
        &NAMES
    }
    fn action_name(&self, a: ActionId) -> String {
        format!("PRESS {}", NAMES[a.0 as usize])
    }
    fn render(&self, s: StateIndex) -> String {
        (0..BUTTONS)
            .map(|b| format!("{} {}", NAMES[b], if on(s, b) { "on" } else { "off" }))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buttons_toggle_and_tasks_are_conditions() {
        let w =
            Workspace::from_params(&Params::new().with("task", 1.0).with("start", 0.0)).unwrap();
        let s0 = w.initial_state(0);
        assert_eq!(w.render(s0), "button 1 off, button 2 off, button 3 off");
        let (s1, o, _) = w.transition(s0, ActionId(0));
        assert_eq!(
            (on(s1, 0), o),
            (true, Outcome::Goal),
            "the first on, the others off"
        );
        let (s2, o, _) = w.transition(s1, ActionId(1));
        assert_eq!(o, Outcome::Continue);
        assert_eq!(w.transition(s2, ActionId(1)).0, s1, "pressing again undoes");
        assert_eq!(w.undo(ActionId(2)), Some(ActionId(2)));
        assert!(meets(StateIndex(0b101), &TASKS[2].1) && meets(StateIndex(0b111), &TASKS[2].1));
        assert!(!meets(StateIndex(0b011), &TASKS[2].1));
        assert!(Workspace::from_params(&Params::new().with("task", 9.0)).is_err());
        assert_eq!(w.available(s0).len(), 3);
    }
}
