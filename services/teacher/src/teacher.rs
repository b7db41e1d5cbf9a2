//! What a simulated teacher is: the trait every model implements, and its answer. The models
//! import it from here and the registry imports the models, so nothing imports back.

use std::time::Duration;
use tutelage_schemas::{ObjectId, Observation};

/// A simulated teacher: it answers the observations that expect feedback.
pub trait TeacherModel: Send {
    /// The answer to a training observation of a running session. Only a model that can fail
    /// (a teacher written in Python) returns an error, its reason: the session ends there, and
    /// the attempt is `aborted` with it.
    fn answer(&mut self, obs: &Observation) -> Result<Reply, String>;
}

/// A teacher's answer to one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    pub reward: Option<f64>,
    pub guidance: Option<ObjectId>,
    pub end_training: bool,
    /// Real-time pacing only: how long after the observation the answer is sent.
    pub delay: Duration,
}
