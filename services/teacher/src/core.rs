//! The teacher service's core for a simulated teacher: observations in, feedback out.
//!
//! It answers every training observation of a running session exactly once, with a reward,
//! guidance, both, or an explicit silence (what lockstep waits for), through the run's teacher
//! model from the registry; test-phase observations get no answer. The delay of a real-time
//! answer is data: the driver (the service, or the in-memory runner's virtual clock) waits it.

use crate::registry::{make_teacher, TeacherModel};
use std::time::Duration;
use tutelage_schemas::spec::ParamError;
use tutelage_schemas::{Feedback, FeedbackSource, Observation, RunId, RunSpec};

/// A feedback message and, for real-time pacing, how long after the observation to send it.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    pub feedback: Feedback,
    pub delay: Duration,
}

pub struct TeacherCore {
    run: RunId,
    model: Box<dyn TeacherModel>,
    seq: u64,
}

impl TeacherCore {
    pub fn new(spec: &RunSpec) -> Result<Self, ParamError> {
        Ok(TeacherCore {
            run: spec.run.clone(),
            model: make_teacher(spec)?,
            seq: 0,
        })
    }

    /// The answer to `obs`, or `None` when it needs none (test phase, session over).
    pub fn on_observation(&mut self, obs: &Observation) -> Option<Answer> {
        if !obs.expects_feedback() {
            return None;
        }
        let r = self.model.answer(obs);
        self.seq += 1;
        Some(Answer {
            feedback: Feedback {
                run: self.run.clone(),
                seq: self.seq,
                step: obs.step,
                reward: r.reward,
                guidance: r.guidance,
                end_training: r.end_training,
                source: FeedbackSource::Simulated,
                sent_at_us: 0,
            },
            delay: r.delay,
        })
    }
}
