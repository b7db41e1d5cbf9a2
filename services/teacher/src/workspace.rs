//! A simulated teacher for Leonardo's workspace: it knows the true goal, picks the situations
//! it teaches in, asks for the steps of a demonstration, answers the robot's attempts, and
//! leads the rest of the way after a negative answer.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tutelage_environment::workspace::{meets, on, Goal, BUTTONS};
use tutelage_schemas::{ActionId, StateIndex};

pub struct WorkspaceTeacher {
    pub goal: Goal,
    rng: ChaCha8Rng,
}

impl WorkspaceTeacher {
    pub fn new(goal: Goal, seed: u64) -> Self {
        WorkspaceTeacher {
            goal,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// A starting arrangement of the buttons in which the task is not yet done.
    pub fn situation(&mut self) -> StateIndex {
        loop {
            let s = StateIndex(self.rng.gen_range(0..1 << BUTTONS));
            if !meets(s, &self.goal) {
                return s;
            }
        }
    }

    /// The steps the teacher asks for to do the task from `s`: press every button the goal
    /// constrains and `s` has wrong.
    pub fn steps(&self, s: StateIndex) -> Vec<ActionId> {
        (0..BUTTONS)
            .filter(|&b| self.goal[b].is_some_and(|v| on(s, b) != v))
            .map(|b| ActionId(b as u16))
            .collect()
    }

    /// The answer to an attempt that ended in `s`: is the task done?
    pub fn judge(&self, s: StateIndex) -> bool {
        meets(s, &self.goal)
    }
}
