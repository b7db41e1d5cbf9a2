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

/// The workspace teacher in the dialog of the bus (see `tutelage_learner::goal`): it shows the
/// steps when Leo asks to be shown, says "no" and leads the rest when he asks "was that right?"
/// short of the goal, says "yes" when an episode ends with the task done, and ends training once
/// Leo has done the task on his own `goals_to_finish` times in a row.
pub struct Dialog {
    teacher: WorkspaceTeacher,
    goals_to_finish: u32,
    demonstrated: bool,
    leading: bool,
    led_this_episode: bool,
    unaided: u32,
}

impl Dialog {
    pub fn new(
        spec: &tutelage_schemas::RunSpec,
    ) -> Result<Self, tutelage_schemas::spec::ParamError> {
        let w = tutelage_environment::workspace::Workspace::from_params(&spec.environment.params)?;
        let mut r = spec.teacher.params.reader("workspace");
        let goals_to_finish = r.take_u32("goals_to_finish", 3, 1, 1000)?;
        r.finish()?;
        Ok(Dialog {
            teacher: WorkspaceTeacher::new(
                *w.goal(),
                tutelage_schemas::seed::derive(spec.seed, "workspace-teacher"),
            ),
            goals_to_finish,
            demonstrated: false,
            leading: false,
            led_this_episode: false,
            unaided: 0,
        })
    }

    /// (reward, guidance, end of training) for a training observation.
    pub fn answer(
        &mut self,
        obs: &tutelage_schemas::Observation,
    ) -> (Option<f64>, Option<tutelage_schemas::ObjectId>, bool) {
        let mut reward = None;
        if let Some(t) = obs
            .transition
            .filter(|t| t.outcome == tutelage_schemas::Outcome::Goal)
        {
            let _ = t;
            reward = Some(1.0);
            self.unaided = if self.led_this_episode {
                0
            } else {
                self.unaided + 1
            };
            self.leading = false;
            self.led_this_episode = false;
        }
        if obs.asking && !self.leading {
            if self.demonstrated {
                reward = Some(-1.0);
            }
            self.demonstrated = true;
            self.leading = true;
        }
        let guidance = if self.leading {
            self.led_this_episode = true;
            self.teacher
                .steps(obs.state)
                .first()
                .map(|a| tutelage_schemas::ObjectId(a.0 as u8))
        } else {
            None
        };
        (reward, guidance, self.unaided >= self.goals_to_finish)
    }
}
