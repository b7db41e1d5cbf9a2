//! A simulated teacher for Leonardo's workspace (`workspace`): it knows the true goal, shows
//! the steps of a demonstration, answers the robot's attempts, and leads the rest of the way
//! after a negative answer. The environment picks the situations.

use tutelage_environment::workspace::{on, Goal, BUTTONS};
use tutelage_schemas::{ActionId, StateIndex};

pub struct WorkspaceTeacher {
    pub goal: Goal,
}

impl WorkspaceTeacher {
    pub fn new(goal: Goal) -> Self {
        WorkspaceTeacher { goal }
    }

    /// The steps the teacher asks for to do the task from `s`: press every button the goal
    /// constrains and `s` has wrong.
    pub fn steps(&self, s: StateIndex) -> Vec<ActionId> {
        (0..BUTTONS)
            .filter(|&b| self.goal[b].is_some_and(|v| on(s, b) != v))
            .map(|b| ActionId(b as u16))
            .collect()
    }
}

/// The workspace teacher in the dialog of the bus (see `tutelage_learner::goal`): it shows the
/// steps when Leo asks to be shown, says "no" and leads the rest when he asks "was that right?"
/// short of the goal, says "yes" when an episode ends with the task done, and ends training once
/// Leo has done the task on his own `goals_to_finish` times in a row.
pub struct Dialog {
    teacher: WorkspaceTeacher,
    goals_to_finish: u32,
    /// Real-time pacing only: how long after an observation the answer arrives.
    delay: std::time::Duration,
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
        let delay_s = r.take("delay_s", 0.3, 0.0, 60.0)?;
        r.finish()?;
        Ok(Dialog {
            teacher: WorkspaceTeacher::new(*w.goal()),
            goals_to_finish,
            delay: std::time::Duration::from_secs_f64(delay_s),
            demonstrated: false,
            leading: false,
            led_this_episode: false,
            unaided: 0,
        })
    }

    pub const NAME: &'static str = "workspace";
}

impl crate::teacher::TeacherModel for Dialog {
    fn answer(
        &mut self,
        obs: &tutelage_schemas::Observation,
    ) -> Result<crate::teacher::Reply, String> {
        Ok({
            let mut reward = None;
            if obs
                .transition
                .is_some_and(|t| t.outcome == tutelage_schemas::Outcome::Goal)
            {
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
            crate::teacher::Reply {
                reward,
                guidance,
                end_training: self.unaided >= self.goals_to_finish,
                delay: self.delay,
            }
        })
    }
}
