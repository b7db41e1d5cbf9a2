//! Validation of everything that arrives from the bus, with typed reasons.
//!
//! Decoding calls [`Validate::validate`], so a service never sees a message that breaks
//! these rules. Rules that need a service's state (is this run known here?) use the same
//! error type, [`Invalid`], so every rejection is counted and logged the same way.

use crate::ids::Service;
use crate::message::*;
use crate::spec::RunSpec;

/// Why an inbound message was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Invalid {
    #[error("empty payload")]
    Empty,
    #[error("wire version {got}, expected {expected}")]
    WireVersion { got: u8, expected: u8 },
    #[error("malformed: {0}")]
    Malformed(String),
    #[error("{what} too large: {len} > {max}")]
    TooLarge {
        what: &'static str,
        len: usize,
        max: usize,
    },
    #[error("reward {0} is not a finite number in [-1, 1]")]
    Reward(f64),
    #[error("unknown run {0}")]
    UnknownRun(String),
    #[error("message for run {msg} on the key of run {key}")]
    WrongKey { key: String, msg: String },
    #[error("a message that says it is the {msg}'s on the {key}'s key")]
    WrongPublisher { key: String, msg: String },
    #[error("{key} is not the instance this run's assignment names ({assigned})")]
    NotAssigned { key: String, assigned: String },
    #[error("unexpected encoding {0:?}")]
    Encoding(String),
    #[error("{0}")]
    Refused(String),
}

impl Invalid {
    /// The kind of refusal, without what varies from one message to the next (a run id, a
    /// value): what refusals are counted by, so that a flood of messages about a million
    /// different runs costs one counter, not a million.
    pub fn kind(&self) -> &'static str {
        match self {
            Invalid::Empty => "empty payload",
            Invalid::WireVersion { .. } => "wire version",
            Invalid::Malformed(_) => "malformed",
            Invalid::TooLarge { .. } => "too large",
            Invalid::Reward(_) => "reward out of range",
            Invalid::UnknownRun(_) => "unknown run",
            Invalid::WrongKey { .. } => "another run's key",
            Invalid::WrongPublisher { .. } => "another publisher's key",
            Invalid::NotAssigned { .. } => "not the run's assigned instance",
            Invalid::Encoding(_) => "unexpected encoding",
            Invalid::Refused(_) => "refused",
        }
    }
}

/// Limits on sizes, so one message cannot make a service allocate without bound.
pub const MAX_ACTIONS: usize = 256;
pub const MAX_NAME: usize = 64;
pub const MAX_PARAMS: usize = 64;
/// The longest text a parameter may hold (an environment id, a list of action names).
pub const MAX_TEXT_PARAM: usize = 1024;
/// The most messages one [`LogBatch`] may carry (a service sends a batch sooner).
pub const MAX_LOG_ENTRIES: usize = 1024;

/// A reward must be a finite number in [-1, 1].
pub fn reward(r: f64) -> Result<f64, Invalid> {
    if r.is_finite() && (-1.0..=1.0).contains(&r) {
        Ok(r)
    } else {
        Err(Invalid::Reward(r))
    }
}

fn name(what: &'static str, s: &str) -> Result<(), Invalid> {
    if s.len() > MAX_NAME {
        return Err(Invalid::TooLarge {
            what,
            len: s.len(),
            max: MAX_NAME,
        });
    }
    Ok(())
}

/// What every inbound message is checked against, whatever service receives it.
pub trait Validate {
    fn run(&self) -> &crate::RunId;
    fn validate(&self) -> Result<(), Invalid>;
    /// The service and instance that the message says published it, for the kinds that say so
    /// (they travel on keys that name both: [`crate::keys::Topic::by_service`]).
    fn publisher(&self) -> Option<(Service, &str)> {
        None
    }
    /// For feedback, where it says it came from (a person's travels on a key of its own).
    fn source(&self) -> Option<crate::FeedbackSource> {
        None
    }
}

impl Validate for Observation {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn validate(&self) -> Result<(), Invalid> {
        if self.actions.len() > MAX_ACTIONS {
            return Err(Invalid::TooLarge {
                what: "actions",
                len: self.actions.len(),
                max: MAX_ACTIONS,
            });
        }
        if let Some(t) = &self.transition {
            if !t.env_reward.is_finite() {
                return Err(Invalid::Reward(t.env_reward));
            }
        }
        Ok(())
    }
}

impl Validate for Feedback {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn source(&self) -> Option<crate::FeedbackSource> {
        Some(self.source)
    }
    fn validate(&self) -> Result<(), Invalid> {
        if let Some(r) = self.reward {
            reward(r)?;
        }
        match self.delay_us {
            Some(d) if d > MAX_DELAY_US => Err(Invalid::Refused(format!(
                "a teacher's delay of {} s: more than an hour is no reaction to what was shown",
                d / 1_000_000
            ))),
            _ => Ok(()),
        }
    }
}

/// The longest teacher's delay a feedback message may carry (µs): an hour.
pub const MAX_DELAY_US: u64 = 3_600_000_000;

impl Validate for Decision {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn validate(&self) -> Result<(), Invalid> {
        name("strategy name", &self.strategy)?;
        if let Some(c) = self.credited {
            reward(c)?;
        }
        if self.took.len() > MAX_ACTIONS {
            return Err(Invalid::TooLarge {
                what: "feedback taken",
                len: self.took.len(),
                max: MAX_ACTIONS,
            });
        }
        if self.credits.len() > MAX_ACTIONS {
            return Err(Invalid::TooLarge {
                what: "credits",
                len: self.credits.len(),
                max: MAX_ACTIONS,
            });
        }
        self.credits
            .iter()
            .try_for_each(|c| reward(c.reward).map(|_| ()))
    }
}

fn spec(s: &crate::spec::PluginSpec) -> Result<(), Invalid> {
    name("plugin name", &s.name)?;
    if s.params.0.len() > MAX_PARAMS {
        return Err(Invalid::TooLarge {
            what: "parameters",
            len: s.params.0.len(),
            max: MAX_PARAMS,
        });
    }
    s.params.0.iter().try_for_each(|(k, v)| {
        name("parameter name", k)?;
        match v {
            crate::spec::Param::Number(x) if !x.is_finite() => Err(Invalid::Refused(format!(
                "parameter {k} = {x} is not finite"
            ))),
            crate::spec::Param::Text(t) if t.len() > MAX_TEXT_PARAM => Err(Invalid::TooLarge {
                what: "parameter text",
                len: t.len(),
                max: MAX_TEXT_PARAM,
            }),
            _ => Ok(()),
        }
    })
}

fn run_spec(r: &RunSpec) -> Result<(), Invalid> {
    name("experiment name", &r.experiment)?;
    name("condition name", &r.condition)?;
    [&r.environment, &r.learner, &r.strategy, &r.teacher]
        .into_iter()
        .try_for_each(spec)
}

impl Validate for ControlMsg {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn validate(&self) -> Result<(), Invalid> {
        match &self.control {
            Control::Start {
                spec: s,
                assignment,
            } => {
                if s.run != self.run {
                    return Err(Invalid::WrongKey {
                        key: self.run.to_string(),
                        msg: s.run.to_string(),
                    });
                }
                for i in [
                    &assignment.environment,
                    &assignment.learner,
                    &assignment.teacher,
                    &assignment.recorder,
                ] {
                    name("instance id", i)?;
                }
                attempt(assignment.attempt)?;
                if let Some(r) = &assignment.resume {
                    resume(r, &self.run)?;
                }
                run_spec(s)
            }
            Control::SetStrategy { strategy } => spec(strategy),
            Control::Abort {
                attempt: a, reason, ..
            } => {
                attempt(*a)?;
                if reason.len() > MAX_REASON {
                    return Err(Invalid::TooLarge {
                        what: "reason",
                        len: reason.len(),
                        max: MAX_REASON,
                    });
                }
                Ok(())
            }
        }
    }
}

impl Validate for crate::message::Failed {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn validate(&self) -> Result<(), Invalid> {
        if self.reason.len() > MAX_TEXT_PARAM {
            return Err(Invalid::TooLarge {
                what: "failure reason",
                len: self.reason.len(),
                max: MAX_TEXT_PARAM,
            });
        }
        Ok(())
    }
}

impl Validate for StrategyChanged {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn validate(&self) -> Result<(), Invalid> {
        name("strategy name", &self.from)?;
        spec(&self.to)
    }
}

/// The most decisions and messages a resumed session may replay (the payload limit bounds them
/// first: a session of a few thousand steps).
pub const MAX_RESUME: usize = 65_536;

fn resume(r: &Resume, run: &crate::RunId) -> Result<(), Invalid> {
    for (what, len) in [
        ("resumed decisions", r.decided_us.len()),
        ("resumed feedback", r.feedback.len()),
    ] {
        if len > MAX_RESUME {
            return Err(Invalid::TooLarge {
                what,
                len,
                max: MAX_RESUME,
            });
        }
    }
    for (f, _, at) in &r.feedback {
        if &f.run != run {
            return Err(Invalid::WrongKey {
                key: run.to_string(),
                msg: f.run.to_string(),
            });
        }
        if at.is_some_and(|k| k as usize >= r.decided_us.len()) {
            return Err(Invalid::Refused(format!(
                "resumed feedback {} taken at decision {:?}, beyond the {} replayed",
                f.seq,
                at,
                r.decided_us.len()
            )));
        }
        f.validate()?;
    }
    Ok(())
}

/// The longest reason an `Abort` may give.
pub const MAX_REASON: usize = 1024;
/// The most attempts at one run a message may name (a submitter gives up long before).
pub const MAX_ATTEMPT: u32 = 100;

fn attempt(a: u32) -> Result<(), Invalid> {
    if (1..=MAX_ATTEMPT).contains(&a) {
        Ok(())
    } else {
        Err(Invalid::Refused(format!(
            "attempt {a} is outside 1..={MAX_ATTEMPT}"
        )))
    }
}

impl Validate for LogBatch {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn validate(&self) -> Result<(), Invalid> {
        name("instance id", &self.instance)?;
        attempt(self.attempt)?;
        if matches!(
            self.service,
            crate::Service::Recorder | crate::Service::Worker
        ) {
            return Err(Invalid::Refused(format!(
                "a log batch is the environment's, the learner's or the teacher's, not the {}'s",
                self.service.as_str()
            )));
        }
        if self.entries.len() > MAX_LOG_ENTRIES {
            return Err(Invalid::TooLarge {
                what: "log entries",
                len: self.entries.len(),
                max: MAX_LOG_ENTRIES,
            });
        }
        for (_, m) in &self.entries {
            if m.run() != &self.run {
                return Err(Invalid::WrongKey {
                    key: self.run.to_string(),
                    msg: m.run().to_string(),
                });
            }
            let publisher = match m {
                Logged::Observation(_) => crate::Service::Environment,
                // A person's feedback is logged by the learner that took it (nobody else logs
                // it: the gateway is not a service).
                Logged::Feedback(f)
                    if f.source == crate::FeedbackSource::Human
                        && self.service == crate::Service::Learner =>
                {
                    crate::Service::Learner
                }
                Logged::Feedback(_) => crate::Service::Teacher,
                Logged::Decision(_) | Logged::StrategyChanged(_) => crate::Service::Learner,
                Logged::Failed(f) => f.service,
            };
            if publisher != self.service {
                return Err(Invalid::WrongPublisher {
                    key: self.service.as_str().into(),
                    msg: publisher.as_str().into(),
                });
            }
            match m {
                Logged::Observation(m) => m.validate(),
                Logged::Feedback(m) => m.validate(),
                Logged::Decision(m) => m.validate(),
                Logged::StrategyChanged(m) => m.validate(),
                Logged::Failed(m) => m.validate(),
            }?;
        }
        Ok(())
    }
    fn publisher(&self) -> Option<(Service, &str)> {
        Some((self.service, &self.instance))
    }
}

impl Validate for Ready {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn validate(&self) -> Result<(), Invalid> {
        name("instance id", &self.instance)
    }
    fn publisher(&self) -> Option<(Service, &str)> {
        Some((self.service, &self.instance))
    }
}

impl Validate for RecordedQuery {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn validate(&self) -> Result<(), Invalid> {
        name("plan", &self.plan)
    }
}

impl Validate for RunStatus {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn validate(&self) -> Result<(), Invalid> {
        Ok(())
    }
}

/// Checks that a message is about the run its key names.
pub fn of_run<T: Validate>(key_run: &str, msg: T) -> Result<T, Invalid> {
    if msg.run().as_str() != key_run {
        return Err(Invalid::WrongKey {
            key: key_run.to_owned(),
            msg: msg.run().to_string(),
        });
    }
    Ok(msg)
}

/// Checks a message against the per-run key it came on: the run it names, and for the kinds
/// that name their publisher, the service and instance (a log that says it is the learner's on
/// the teacher's key, or instance B's on A's key, is refused); a person's feedback only on a
/// person's key, a simulated teacher's only on a teacher's.
pub fn on_key<T: Validate>(key: &crate::keys::RunKey<'_>, msg: T) -> Result<T, Invalid> {
    let msg = of_run(key.run, msg)?;
    if let (Some(service), Some((says, instance))) = (key.service, msg.publisher()) {
        if service != says || key.instance != Some(instance) {
            return Err(Invalid::WrongPublisher {
                key: format!("{} {}", service.as_str(), key.instance.unwrap_or("")),
                msg: format!("{} {instance}", says.as_str()),
            });
        }
    }
    let person = key.topic == crate::keys::Topic::Person;
    match msg.source() {
        Some(crate::FeedbackSource::Human) if !person => Err(Invalid::WrongPublisher {
            key: "teacher".into(),
            msg: "person".into(),
        }),
        Some(crate::FeedbackSource::Simulated) if person => Err(Invalid::WrongPublisher {
            key: "person".into(),
            msg: "simulated teacher".into(),
        }),
        _ => Ok(msg),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rewards() {
        assert!(reward(1.0).is_ok() && reward(-1.0).is_ok() && reward(0.0).is_ok());
        for bad in [f64::NAN, f64::INFINITY, -1.0001, 2.0] {
            assert!(reward(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_teachers_delay_of_more_than_an_hour_is_refused() {
        let mut f = Feedback {
            run: crate::RunId::new("r").unwrap(),
            seq: 1,
            step: 0,
            reward: None,
            guidance: None,
            end_training: false,
            source: crate::FeedbackSource::Simulated,
            sent_at_us: 0,
            delay_us: None,
        };
        for (delay, ok) in [
            (None, true),
            (Some(MAX_DELAY_US), true),
            (Some(u64::MAX), false),
        ] {
            f.delay_us = delay;
            assert_eq!(f.validate().is_ok(), ok, "{delay:?}");
        }
    }
}

/// The longest free-text answer a questionnaire records.
pub const MAX_ANSWER: usize = 4000;
/// The longest participant id a recruitment link may carry.
pub const MAX_PARTICIPANT_ID: usize = 128;
/// How a participant's part may end (`participants.ended`).
pub const ENDINGS: [&str; 2] = ["completed", "abandoned"];

impl Validate for ParticipantRecord {
    fn run(&self) -> &crate::RunId {
        &self.run
    }
    fn validate(&self) -> Result<(), Invalid> {
        name("study", &self.study)?;
        name("condition", &self.condition)?;
        let bound = |what, s: &str, max| {
            if s.len() > max {
                Err(Invalid::TooLarge {
                    what,
                    len: s.len(),
                    max,
                })
            } else {
                Ok(())
            }
        };
        match &self.event {
            ParticipantEvent::Consented {
                participant,
                consent_sha256,
                token_sha256,
            } => {
                bound(
                    "participant id",
                    participant.as_deref().unwrap_or(""),
                    MAX_PARTICIPANT_ID,
                )?;
                for h in [consent_sha256, token_sha256] {
                    if h.len() != 64 || !h.bytes().all(|b| b.is_ascii_hexdigit()) {
                        return Err(Invalid::Refused(
                            "a SHA-256 is 64 hexadecimal digits".into(),
                        ));
                    }
                }
                Ok(())
            }
            ParticipantEvent::Answered { question, answer } => {
                name("question id", question)?;
                bound("answer", answer, MAX_ANSWER)
            }
            ParticipantEvent::TimeUp => Ok(()),
            ParticipantEvent::Ended {
                how,
                completion_code,
            } => {
                if !ENDINGS.contains(&how.as_str()) {
                    return Err(Invalid::Refused(format!(
                        "a participant's part ends {}, not {how:?}",
                        ENDINGS.join(" or ")
                    )));
                }
                name("completion code", completion_code.as_deref().unwrap_or(""))
            }
        }
    }
}
