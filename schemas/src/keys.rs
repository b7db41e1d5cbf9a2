//! Every key expression Tutelage uses, built here and nowhere else.
//!
//! Per-run traffic lives under `tutelage/run/{run}/…`, one key per kind of message, so a
//! router's access-control rules can allow a remote teacher to publish `feedback` and read
//! `obs` of its own run and nothing else, and each service's user to publish only what its
//! service says. The two kinds that several services publish (`ready`, `log`) carry the
//! publishing service as a last chunk (`…/log/learner`), so that a rule can keep each service
//! to its own key and the receiver can check that a message is the key's service's.
//! `docs/protocol.md` lists them all.

use crate::ids::RunId;
use crate::message::Service;

pub const ROOT: &str = "tutelage";

/// The kinds of per-run message, each on its own key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// Environment → everyone: [`crate::Observation`].
    Obs,
    /// Teacher (simulated or human) → learner: [`crate::Feedback`]. The recorder subscribes
    /// to it only for a person's run; a simulated teacher's feedback reaches it in the log.
    Feedback,
    /// Learner → environment: [`crate::Decision`] (the recorder has it from the log).
    Decision,
    /// Submitter → services: [`crate::ControlMsg`].
    Control,
    /// Learner → anyone watching a run: [`crate::StrategyChanged`] (the recorder has it from
    /// the log).
    Event,
    /// Services → environment: [`crate::Ready`].
    Ready,
    /// Recorder → submitter: [`crate::RunStatus`].
    Status,
    /// Environment, learner, teacher → recorder: [`crate::LogBatch`].
    Log,
}

impl Topic {
    pub const ALL: [Topic; 8] = [
        Topic::Obs,
        Topic::Feedback,
        Topic::Decision,
        Topic::Control,
        Topic::Event,
        Topic::Ready,
        Topic::Status,
        Topic::Log,
    ];

    /// Whether the topic's keys end in the publishing service (`…/{topic}/{service}`).
    pub fn by_service(self) -> bool {
        matches!(self, Topic::Ready | Topic::Log)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Topic::Obs => "obs",
            Topic::Feedback => "feedback",
            Topic::Decision => "decision",
            Topic::Control => "control",
            Topic::Event => "event",
            Topic::Ready => "ready",
            Topic::Status => "status",
            Topic::Log => "log",
        }
    }
}

impl crate::Logged {
    /// The topic the message is published on.
    pub fn topic(&self) -> Topic {
        match self {
            crate::Logged::Observation(_) => Topic::Obs,
            crate::Logged::Feedback(_) => Topic::Feedback,
            crate::Logged::Decision(_) => Topic::Decision,
            crate::Logged::StrategyChanged(_) => Topic::Event,
        }
    }
}

/// The key of one run's topic: `tutelage/run/{run}/{topic}`; for a topic keyed by service,
/// every service's: `tutelage/run/{run}/{topic}/*` (to subscribe or query; a service
/// publishes on [`run_from`]).
pub fn run(run: &RunId, topic: Topic) -> String {
    let mut key = run_prefix(run);
    key.push_str(topic.as_str());
    if topic.by_service() {
        key.push_str("/*");
    }
    key
}

/// The key on which `service` publishes a topic keyed by service:
/// `tutelage/run/{run}/{topic}/{service}`.
pub fn run_from(run: &RunId, topic: Topic, service: Service) -> String {
    debug_assert!(topic.by_service(), "{topic:?} is not keyed by service");
    let mut key = run_prefix(run);
    key.push_str(topic.as_str());
    key.push('/');
    key.push_str(service.as_str());
    key
}

/// The prefix of every key of one run: `tutelage/run/{run}/`.
pub fn run_prefix(run: &RunId) -> String {
    format!("{ROOT}/run/{run}/")
}

/// The topic across all runs: `tutelage/run/*/{topic}` (and `/*` for a topic keyed by
/// service).
pub fn all_runs(topic: Topic) -> String {
    let all = if topic.by_service() { "/*" } else { "" };
    format!("{ROOT}/run/*/{}{all}", topic.as_str())
}

/// Control for every run of a condition: `tutelage/condition/{experiment}/{condition}/control`.
pub fn condition_control(experiment: &str, condition: &str) -> String {
    format!("{ROOT}/condition/{experiment}/{condition}/control")
}

/// Condition control across all conditions.
pub fn all_condition_control() -> String {
    format!("{ROOT}/condition/*/*/control")
}

/// A service instance's liveliness token: `tutelage/alive/{service}/{instance}`.
pub fn alive(service: Service, instance: &str) -> String {
    format!("{ROOT}/alive/{}/{instance}", service.as_str())
}

/// All liveliness tokens.
pub fn all_alive() -> String {
    format!("{ROOT}/alive/**")
}

/// The recorder's queryable for run status: `tutelage/recorder/status/{run}`.
pub fn status_query(run: &RunId) -> String {
    format!("{ROOT}/recorder/status/{run}")
}

pub fn all_status_queries() -> String {
    format!("{ROOT}/recorder/status/*")
}

/// The queryable of recorder `instance` for a study participant's records:
/// `tutelage/recorder/{instance}/participant/{run}` (the one recorder that records the run).
pub fn participant_query(instance: &str, run: &RunId) -> String {
    format!("{ROOT}/recorder/{instance}/participant/{run}")
}

pub fn all_participant_queries(instance: &str) -> String {
    format!("{ROOT}/recorder/{instance}/participant/*")
}

/// A benchmark's key, `tutelage/bench/{name}` (the ping-pong and the bare relay of `tutelage
/// bench bus`): outside every run's keys, so no service ever sees it.
pub fn bench(name: &str) -> String {
    format!("{ROOT}/bench/{name}")
}

/// The parts of a per-run key, or `None` for a key that is not one (a topic keyed by service
/// without its service, or with one that does not exist, is not one).
pub fn parse_run_key(key: &str) -> Option<(&str, Topic)> {
    parse_run_key_from(key).map(|(run, topic, _)| (run, topic))
}

/// The parts of a per-run key, with the publishing service of a topic keyed by service.
pub fn parse_run_key_from(key: &str) -> Option<(&str, Topic, Option<Service>)> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix("/run/")?;
    let (run, rest) = rest.split_once('/')?;
    let (topic, service) = match rest.split_once('/') {
        Some((topic, service)) => (topic, Some(Service::parse(service)?)),
        None => (rest, None),
    };
    let topic = Topic::ALL.into_iter().find(|t| t.as_str() == topic)?;
    (topic.by_service() == service.is_some()).then_some((run, topic, service))
}

/// The run of a query of a run's logs (`tutelage/run/{run}/log/*`, as [`run`] makes it).
pub fn parse_log_query(key: &str) -> Option<&str> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix("/run/")?;
    let (run, tail) = rest.split_once('/')?;
    (tail == "log/*").then_some(run)
}

/// The experiment and condition of a condition-control key.
pub fn parse_condition_control(key: &str) -> Option<(&str, &str)> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix("/condition/")?;
    let (experiment, rest) = rest.split_once('/')?;
    let (condition, tail) = rest.split_once('/')?;
    (tail == "control").then_some((experiment, condition))
}

/// The run of a status query's key.
pub fn parse_status_query(key: &str) -> Option<&str> {
    key.strip_prefix(ROOT)?
        .strip_prefix("/recorder/status/")
        .filter(|r| !r.is_empty() && !r.contains('/'))
}

/// The service and instance of a liveliness key.
pub fn parse_alive(key: &str) -> Option<(Service, &str)> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix("/alive/")?;
    let (service, instance) = rest.split_once('/')?;
    Some((Service::parse(service)?, instance))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip() {
        let r = RunId::new("t1.undo.t001.r0").unwrap();
        for t in Topic::ALL {
            if t.by_service() {
                let k = run_from(&r, t, Service::Learner);
                assert_eq!(
                    parse_run_key_from(&k),
                    Some((r.as_str(), t, Some(Service::Learner)))
                );
                assert_eq!(
                    parse_run_key(&run(&r, t)),
                    None,
                    "a wildcard is no one's key"
                );
            } else {
                assert_eq!(parse_run_key(&run(&r, t)), Some((r.as_str(), t)));
            }
        }
        assert_eq!(parse_log_query(&run(&r, Topic::Log)), Some(r.as_str()));
        assert_eq!(parse_run_key("tutelage/run/x/nope"), None);
        assert_eq!(
            parse_run_key("tutelage/run/x/log"),
            None,
            "a log names its service"
        );
        assert_eq!(parse_run_key("tutelage/run/x/log/nobody"), None);
        assert_eq!(parse_run_key("tutelage/run/x/obs/learner"), None);
        assert_eq!(
            parse_condition_control(&condition_control("table1", "undo")),
            Some(("table1", "undo"))
        );
        assert_eq!(
            parse_condition_control("tutelage/condition/a/control"),
            None
        );
        assert_eq!(parse_status_query(&status_query(&r)), Some(r.as_str()));
        assert_eq!(parse_status_query("tutelage/recorder/status/a/b"), None);
        assert!(participant_query("rec1", &r).starts_with("tutelage/recorder/rec1/participant/"));
        assert_eq!(
            parse_alive(&alive(Service::Learner, "abc")),
            Some((Service::Learner, "abc"))
        );
    }
}
