//! The teacher service's core for a simulated teacher: observations in, feedback out.
//!
//! In lockstep it answers every training observation exactly once, with a reward, guidance,
//! both, or an explicit silence, and ends training once the agent has reached the goal the
//! configured number of times. Test-phase observations get no answer.

use crate::model::{OracleTeacher, TeacherParams};
use crate::oracle::Knowledge;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::time::Duration;
use tutelage_schemas::seed::derive;
use tutelage_schemas::spec::ParamError;
use tutelage_schemas::{Feedback, FeedbackSource, Observation, Outcome, Phase, RunId, RunSpec};

/// A feedback message and, for real-time pacing, how long after the observation to send it.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    pub feedback: Feedback,
    pub delay: Duration,
}

pub struct TeacherCore {
    run: RunId,
    teacher: OracleTeacher,
    rng: ChaCha8Rng,
    seq: u64,
    goals: u32,
    /// Leo's workspace: the teacher of the dialog instead of the oracle.
    workspace: Option<crate::workspace::Dialog>,
}

impl TeacherCore {
    pub fn new(spec: &RunSpec) -> Result<Self, ParamError> {
        if spec.teacher.name == "workspace" {
            let dialog = crate::workspace::Dialog::new(spec)?;
            let mut core = TeacherCore::new(&RunSpec {
                teacher: tutelage_schemas::PluginSpec::named("oracle"),
                ..spec.clone()
            })?;
            core.workspace = Some(dialog);
            return Ok(core);
        }
        let params = TeacherParams::from_spec(&spec.teacher)?;
        let knowledge = Knowledge::of(&spec.environment)?;
        Ok(TeacherCore {
            run: spec.run.clone(),
            teacher: OracleTeacher::new(params, knowledge),
            rng: ChaCha8Rng::seed_from_u64(derive(spec.seed, "teacher")),
            seq: 0,
            goals: 0,
            workspace: None,
        })
    }

    pub fn teacher(&self) -> &OracleTeacher {
        &self.teacher
    }

    /// The answer to `obs`, or `None` when it needs none (test phase, session over).
    pub fn on_observation(&mut self, obs: &Observation) -> Option<Answer> {
        if !obs.expects_feedback() {
            return None;
        }
        if let Some(d) = &mut self.workspace {
            let (reward, guidance, end_training) = d.answer(obs);
            return Some(self.answer(
                obs,
                reward,
                guidance,
                end_training,
                Duration::from_millis(300),
            ));
        }
        let reward = obs
            .transition
            .filter(|t| t.phase == Phase::Training)
            .and_then(|t| {
                if t.outcome == Outcome::Goal {
                    self.goals += 1;
                }
                self.teacher.reward(&t, &mut self.rng)
            });
        let end_training = self.goals >= self.teacher.params.goals_to_finish;
        let guidance = if end_training {
            None
        } else {
            self.teacher.guidance(obs, &mut self.rng)
        };
        let delay = self.teacher.delay(&mut self.rng);
        Some(self.answer(obs, reward, guidance, end_training, delay))
    }

    /// The next feedback message of this teacher, answering `obs`.
    fn answer(
        &mut self,
        obs: &Observation,
        reward: Option<f64>,
        guidance: Option<tutelage_schemas::ObjectId>,
        end_training: bool,
        delay: Duration,
    ) -> Answer {
        self.seq += 1;
        Answer {
            feedback: Feedback {
                run: self.run.clone(),
                seq: self.seq,
                step: obs.step,
                reward,
                guidance,
                end_training,
                source: FeedbackSource::Simulated,
                sent_at_us: 0,
            },
            delay,
        }
    }
}
