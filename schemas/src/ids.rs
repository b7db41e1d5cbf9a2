//! Small identifiers that appear in every message.
//!
//! They are newtypes so that a state index can never be passed where an action is expected,
//! and so that the run id's character set (it becomes part of key expressions) is checked in
//! one place.

use serde::{Deserialize, Serialize};
use std::fmt;

/// The canonical index of a world state, dense in `0..state_space` for tabular learners.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct StateIndex(pub u32);

/// An action of the run's environment, dense in `0..action_count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct ActionId(pub u16);

/// An object of the run's environment (a kitchen object, a button), the target of guidance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct ObjectId(pub u8);

/// A run's identifier. It is a segment of key expressions, so it is restricted to
/// `[A-Za-z0-9_.-]`, 1 to 64 characters; [`RunId::new`] is the only way to make one.
/// Serialised as its string (written by hand: serde's `into` would clone it for every message).
/// Shared, not copied: every message of a run carries it, and a clone is a reference count.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Deserialize)]
#[serde(try_from = "String")]
pub struct RunId(std::sync::Arc<str>);

impl Serialize for RunId {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.0)
    }
}

/// Why a string is not a run id.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("run id {0:?} must be 1 to 64 characters of A-Z, a-z, 0-9, '_', '.', '-'")]
pub struct BadRunId(pub String);

impl RunId {
    pub const MAX_LEN: usize = 64;

    pub fn new(s: impl Into<String>) -> Result<Self, BadRunId> {
        let s = s.into();
        let ok = !s.is_empty()
            && s.len() <= Self::MAX_LEN
            && s.bytes()
                .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'.' | b'-'));
        if ok {
            Ok(RunId(s.into()))
        } else {
            Err(BadRunId(s))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for RunId {
    type Error = BadRunId;
    fn try_from(s: String) -> Result<Self, BadRunId> {
        RunId::new(s)
    }
}

impl From<RunId> for String {
    fn from(r: RunId) -> String {
        r.0.to_string()
    }
}

impl fmt::Display for RunId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_ids_are_key_safe() {
        assert!(RunId::new("table1.undo-t001_s7").is_ok());
        for bad in ["", "a/b", "a*", "$x", "a b", &"x".repeat(65)] {
            assert!(RunId::new(bad).is_err(), "{bad:?} accepted");
        }
    }
}

/// The four kinds of service, and the worker, which plays the environment, the learner and the
/// teacher of a whole simulated run in one process (it is not one of [`Service::ALL`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Service {
    Environment,
    Learner,
    Teacher,
    Recorder,
    Worker,
}

impl Service {
    pub const ALL: [Service; 4] = [
        Service::Environment,
        Service::Learner,
        Service::Teacher,
        Service::Recorder,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Service::Environment => "environment",
            Service::Learner => "learner",
            Service::Teacher => "teacher",
            Service::Recorder => "recorder",
            Service::Worker => "worker",
        }
    }

    pub fn parse(s: &str) -> Option<Service> {
        Service::ALL
            .into_iter()
            .chain([Service::Worker])
            .find(|k| k.as_str() == s)
    }
}
