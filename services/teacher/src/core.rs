//! The teacher service's core for a simulated teacher: observations in, feedback out.
//!
//! It answers every training observation of a running session exactly once, with a reward,
//! guidance, both, or an explicit silence (what lockstep waits for), through the run's teacher
//! model from the registry; test-phase observations get no answer. The teacher's delay is data
//! in the answer (`Feedback::delay_us`): in real time the driver (the service, or the in-memory
//! runner's virtual clock) waits it; in lockstep the learner's lockstep clock credits by it.

use crate::registry::make_teacher;
use crate::teacher::TeacherModel;
use tutelage_schemas::spec::ParamError;
use tutelage_schemas::{Failed, Feedback, FeedbackSource, Observation, RunId, RunSpec, Service};

pub struct TeacherCore {
    run: RunId,
    model: Box<dyn TeacherModel>,
    seq: u64,
    /// The step of the last observation answered: an observation again (a duplicate, a
    /// replay) or an older one gets no second answer.
    answered: Option<u64>,
    /// The model failed: nothing more is answered.
    failed: bool,
}

impl TeacherCore {
    pub fn new(spec: &RunSpec) -> Result<Self, ParamError> {
        Ok(TeacherCore {
            run: spec.run.clone(),
            model: make_teacher(spec)?,
            seq: 0,
            answered: None,
            failed: false,
        })
    }

    /// The answer to `obs`, or `None` when it needs none (test phase, session over) or was
    /// answered already (an observation is answered once, in step order). `Err` when the
    /// model failed (a Python teacher raised): the message that ends the run's log, numbered
    /// after the last answer; the session gets no more answers.
    pub fn on_observation(&mut self, obs: &Observation) -> Result<Option<Feedback>, Failed> {
        if self.failed || !obs.expects_feedback() || self.answered.is_some_and(|s| obs.step <= s) {
            return Ok(None);
        }
        self.answered = Some(obs.step);
        self.seq += 1;
        let r = match self.model.answer(obs) {
            Ok(r) => r,
            Err(reason) => {
                self.failed = true;
                return Err(Failed {
                    run: self.run.clone(),
                    seq: self.seq,
                    service: Service::Teacher,
                    reason,
                });
            }
        };
        Ok(Some(Feedback {
            run: self.run.clone(),
            seq: self.seq,
            step: obs.step,
            reward: r.reward,
            guidance: r.guidance,
            end_training: r.end_training,
            source: FeedbackSource::Simulated,
            sent_at_us: 0,
            delay_us: Some(r.delay.as_micros() as u64),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tutelage_schemas::spec::PluginSpec;

    /// A duplicated or replayed observation is not answered again: the teacher's feedback
    /// (and so the learner's rewards) stay those of a clean run.
    #[test]
    fn an_observation_is_answered_once() {
        let spec = RunSpec::lone(
            "t",
            PluginSpec::named("kitchen"),
            PluginSpec::named("q-learning"),
            PluginSpec::named("undo"),
            PluginSpec::named("oracle"),
        );
        let msgs = two_observations(&spec);
        let mut core = TeacherCore::new(&spec).unwrap();
        let mut answer = |o| core.on_observation(o).unwrap();
        let first = answer(&msgs[0]).expect("answered");
        assert!(answer(&msgs[0]).is_none(), "answered twice");
        let second = answer(&msgs[1]).expect("the next is answered");
        assert_eq!(second.seq, first.seq + 1);
        assert!(answer(&msgs[0]).is_none(), "an older one answered");
    }

    /// Two training observations of a kitchen session, from its environment core.
    fn two_observations(spec: &RunSpec) -> Vec<Observation> {
        let mut env = tutelage_environment::EnvironmentCore::new(spec).unwrap();
        let mut out = Vec::new();
        let mut first = None;
        for s in spec.participants() {
            if let Some(o) = env.handle_ready(*s).unwrap() {
                first = Some(o);
            }
        }
        out.push(first.expect("the first observation"));
        let mut o = out[0].clone();
        o.step += 1;
        o.seq += 1;
        out.push(o);
        out
    }
}
