//! Every key expression Tutelage uses, built here and nowhere else.
//!
//! Per-run traffic lives under `tutelage/run/{run}/…`, one key per kind of message, and every
//! kind a service publishes ends in the publishing **instance** (`…/obs/{instance}`, and for
//! the two kinds several services publish, `…/log/{service}/{instance}`). An instance joined
//! through a router with a user of its own is named after that user, and the router's rules let
//! each user publish only keys that end in its own name: who said a message is then part of its
//! key, enforced by the router, and every receiver checks it against the run's assignment (a
//! run's observations are taken only from the environment the assignment names, its log only
//! from the instances it names). A person's feedback travels on a key of its own
//! (`…/person`), which only the lab's gateway and the run's own remote teacher may publish; the
//! lab's control messages on `…/control`. `docs/protocol.md` lists them all.

use crate::ids::RunId;
use crate::ids::Service;
use crate::message::Assignment;

pub const ROOT: &str = "tutelage";

/// The kinds of per-run message, each on its own key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// Environment → everyone: [`crate::Observation`].
    Obs,
    /// A simulated teacher → learner: [`crate::Feedback`] (the recorder has it from the log).
    Feedback,
    /// A person (through the gateway, the teaching page or another client of the run's remote
    /// teacher) → learner and recorder: [`crate::Feedback`] with source `Human`.
    Person,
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
    pub const ALL: [Topic; 9] = [
        Topic::Obs,
        Topic::Feedback,
        Topic::Person,
        Topic::Decision,
        Topic::Control,
        Topic::Event,
        Topic::Ready,
        Topic::Status,
        Topic::Log,
    ];

    /// Whether the topic's keys name the publishing service before its instance
    /// (`…/{topic}/{service}/{instance}`).
    pub fn by_service(self) -> bool {
        matches!(self, Topic::Ready | Topic::Log)
    }

    /// Whether the topic's keys end in the publishing instance: all but the lab's control and
    /// a person's feedback.
    pub fn by_instance(self) -> bool {
        !matches!(self, Topic::Control | Topic::Person)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Topic::Obs => "obs",
            Topic::Feedback => "feedback",
            Topic::Person => "person",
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
            crate::Logged::Feedback(f) if f.source == crate::FeedbackSource::Human => Topic::Person,
            crate::Logged::Feedback(_) => Topic::Feedback,
            crate::Logged::Decision(_) => Topic::Decision,
            crate::Logged::StrategyChanged(_) | crate::Logged::Failed(_) => Topic::Event,
        }
    }
}

/// The key of one run's topic to subscribe to or query: `tutelage/run/{run}/{topic}`, with
/// `/*` for every publishing instance (`/*/*` for a topic keyed by service).
pub fn run(run: &RunId, topic: Topic) -> String {
    let mut key = run_prefix(run);
    key.push_str(topic.as_str());
    key.push_str(wildcards(topic));
    key
}

fn wildcards(topic: Topic) -> &'static str {
    if topic.by_service() {
        "/*/*"
    } else if topic.by_instance() {
        "/*"
    } else {
        ""
    }
}

/// The key on which `instance` publishes a topic keyed by instance:
/// `tutelage/run/{run}/{topic}/{instance}` (for a topic without a publisher's chunk, the
/// topic's one key).
pub fn run_by(run: &RunId, topic: Topic, instance: &str) -> String {
    debug_assert!(!topic.by_service(), "{topic:?} is keyed by service");
    let mut key = run_prefix(run);
    key.push_str(topic.as_str());
    if topic.by_instance() {
        key.push('/');
        key.push_str(instance);
    }
    key
}

/// The key on which `instance` publishes a topic keyed by service, as `service`:
/// `tutelage/run/{run}/{topic}/{service}/{instance}`.
pub fn run_from(run: &RunId, topic: Topic, service: Service, instance: &str) -> String {
    debug_assert!(topic.by_service(), "{topic:?} is not keyed by service");
    let mut key = run_prefix(run);
    key.push_str(topic.as_str());
    key.push('/');
    key.push_str(service.as_str());
    key.push('/');
    key.push_str(instance);
    key
}

/// The prefix of every key of one run: `tutelage/run/{run}/`.
pub fn run_prefix(run: &RunId) -> String {
    format!("{ROOT}/run/{run}/")
}

/// The topic across all runs and publishers: `tutelage/run/*/{topic}` (with `/*` or `/*/*`).
pub fn all_runs(topic: Topic) -> String {
    format!("{ROOT}/run/*/{}{}", topic.as_str(), wildcards(topic))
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

/// The run of a participant query's key.
pub fn parse_participant_query(key: &str) -> Option<&str> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix("/recorder/")?;
    let (_, run) = rest.split_once("/participant/")?;
    (!run.is_empty() && !run.contains('/')).then_some(run)
}

/// A benchmark's key, `tutelage/bench/{name}` (the ping-pong and the bare relay of `tutelage
/// bench bus`): outside every run's keys, so no service ever sees it.
pub fn bench(name: &str) -> String {
    format!("{ROOT}/bench/{name}")
}

/// A per-run key, taken apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunKey<'a> {
    pub run: &'a str,
    pub topic: Topic,
    /// The publishing service, for a topic keyed by service.
    pub service: Option<Service>,
    /// The publishing instance, for a topic keyed by instance.
    pub instance: Option<&'a str>,
}

impl RunKey<'_> {
    /// Whether the instance that published on this key is the one `assignment` names for what
    /// the key carries: a run's observations come from its environment, its decisions and
    /// events from its learner, a simulated teacher's feedback from its teacher, its statuses
    /// from its recorder, a log or a `Ready` from the instance assigned the service it names.
    /// The lab's control and a person's feedback name no instance (the router keeps those
    /// keys to the lab and the run's remote teacher).
    pub fn from_assigned(&self, assignment: &Assignment) -> bool {
        let service = match self.topic {
            Topic::Control | Topic::Person => return true,
            Topic::Obs => Service::Environment,
            Topic::Feedback => Service::Teacher,
            Topic::Decision | Topic::Event => Service::Learner,
            Topic::Status => Service::Recorder,
            Topic::Ready | Topic::Log => match self.service {
                Some(s) => s,
                None => return false,
            },
        };
        self.instance == Some(assignment.instance_of(service))
    }
}

/// A per-run key taken apart, or `None` for a key that is not one (a key of a topic that names
/// its publisher without one, or with a service that does not exist, is not one).
pub fn parse_run_key(key: &str) -> Option<RunKey<'_>> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix("/run/")?;
    let (run, rest) = rest.split_once('/')?;
    let (topic, rest) = match rest.split_once('/') {
        Some((topic, rest)) => (topic, Some(rest)),
        None => (rest, None),
    };
    let topic = Topic::ALL.into_iter().find(|t| t.as_str() == topic)?;
    let chunk = |s: &str| !s.is_empty() && !s.contains(['/', '*', '$', '?', '#']);
    let (service, instance) = match (topic.by_service(), topic.by_instance(), rest) {
        (true, _, Some(rest)) => {
            let (service, instance) = rest.split_once('/')?;
            (Some(Service::parse(service)?), Some(instance))
        }
        (false, true, Some(instance)) => (None, Some(instance)),
        (false, false, None) => (None, None),
        _ => return None,
    };
    if instance.is_some_and(|i| !chunk(i)) || run.is_empty() {
        return None;
    }
    Some(RunKey {
        run,
        topic,
        service,
        instance,
    })
}

/// The run of a query of a run's logs (`tutelage/run/{run}/log/*/*`, as [`run`] makes it).
pub fn parse_log_query(key: &str) -> Option<&str> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix("/run/")?;
    let (run, tail) = rest.split_once('/')?;
    (tail == "log/*/*").then_some(run)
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
            let key = if t.by_service() {
                run_from(&r, t, Service::Learner, "learner-1")
            } else {
                run_by(&r, t, "learner-1")
            };
            let k = parse_run_key(&key).unwrap_or_else(|| panic!("{key}"));
            assert_eq!((k.run, k.topic), (r.as_str(), t));
            assert_eq!(k.service, t.by_service().then_some(Service::Learner));
            assert_eq!(k.instance, t.by_instance().then_some("learner-1"));
            if t.by_instance() {
                assert_eq!(
                    parse_run_key(&run(&r, t)),
                    None,
                    "a wildcard is no one's key"
                );
            }
        }
        assert_eq!(parse_log_query(&run(&r, Topic::Log)), Some(r.as_str()));
        assert_eq!(parse_run_key("tutelage/run/x/nope/a"), None);
        assert_eq!(
            parse_run_key("tutelage/run/x/log/learner"),
            None,
            "a log names its instance"
        );
        assert_eq!(
            parse_run_key("tutelage/run/x/obs"),
            None,
            "an observation names its instance"
        );
        assert_eq!(parse_run_key("tutelage/run/x/log/nobody/a"), None);
        assert_eq!(parse_run_key("tutelage/run/x/person/someone"), None);
        assert_eq!(parse_run_key("tutelage/run/x/control/lab"), None);
        assert_eq!(parse_run_key("tutelage/run/x/obs/a/b"), None);
    }

    #[test]
    fn only_the_assigned_instance_speaks_for_a_run() {
        let r = RunId::new("t1.undo.t001.r0").unwrap();
        let a = Assignment {
            attempt: 1,
            environment: "env".into(),
            learner: "lea".into(),
            teacher: "tea".into(),
            recorder: "rec".into(),
            resume: None,
        };
        let assigned = |key: String| parse_run_key(&key).unwrap().from_assigned(&a);
        assert!(assigned(run_by(&r, Topic::Obs, "env")));
        assert!(
            !assigned(run_by(&r, Topic::Obs, "tea")),
            "the teacher passing for the environment"
        );
        assert!(assigned(run_by(&r, Topic::Feedback, "tea")));
        assert!(!assigned(run_by(&r, Topic::Feedback, "teacher-FORGED")));
        assert!(assigned(run_by(&r, Topic::Decision, "lea")));
        assert!(assigned(run_by(&r, Topic::Status, "rec")));
        assert!(!assigned(run_by(&r, Topic::Status, "lea")));
        assert!(assigned(run_from(&r, Topic::Log, Service::Teacher, "tea")));
        assert!(!assigned(run_from(
            &r,
            Topic::Log,
            Service::Teacher,
            "teacher-FORGED"
        )));
        assert!(!assigned(run_from(
            &r,
            Topic::Log,
            Service::Environment,
            "tea"
        )));
        assert!(assigned(run_from(
            &r,
            Topic::Ready,
            Service::Recorder,
            "rec"
        )));
        assert!(assigned(run_by(&r, Topic::Person, "")));
    }

    #[test]
    fn other_keys_round_trip() {
        let r = RunId::new("t1.undo.t001.r0").unwrap();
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
