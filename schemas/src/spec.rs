//! What a run is made of: plugin choices with their parameters, and the session protocol.
//!
//! A [`RunSpec`] travels on the bus when a run is started, and is stored by the recorder, so
//! it holds only plain data. Plugins are named (the registries in each service crate turn a
//! name into an implementation) and parameterised by a flat map of values: numbers for the
//! native plugins, and also text and yes/no for plugins that pass their parameters on (a
//! Gymnasium environment's id and keyword arguments). A flat map is easy to store (as a JSON
//! object), print and validate.

use crate::ids::RunId;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A plugin's parameters by name. Plugins read them through a [`ParamReader`], which lets
/// [`ParamReader::finish`] refuse names the plugin does not know (a typo is an error, not a
/// silently ignored setting).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Params(pub BTreeMap<String, Param>);

/// One parameter's value. In JSON and TOML it is written as itself (`0.3`, `"FrozenLake-v1"`,
/// `false`); on the bus (bincode) as a tagged value.
#[derive(Debug, Clone, PartialEq)]
pub enum Param {
    Number(f64),
    Text(String),
    Flag(bool),
}

impl Param {
    pub fn number(&self) -> Option<f64> {
        match self {
            Param::Number(v) => Some(*v),
            _ => None,
        }
    }
}

impl From<f64> for Param {
    fn from(v: f64) -> Self {
        Param::Number(v)
    }
}

impl std::fmt::Display for Param {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Param::Number(v) => write!(f, "{v}"),
            Param::Text(t) => write!(f, "{t:?}"),
            Param::Flag(b) => write!(f, "{b}"),
        }
    }
}

/// The tagged form, for formats that are not self-describing (bincode).
#[derive(Serialize, Deserialize)]
enum Tagged {
    Number(f64),
    Text(String),
    Flag(bool),
}

impl Serialize for Param {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        if s.is_human_readable() {
            match self {
                Param::Number(v) => s.serialize_f64(*v),
                Param::Text(t) => s.serialize_str(t),
                Param::Flag(b) => s.serialize_bool(*b),
            }
        } else {
            match self {
                Param::Number(v) => Tagged::Number(*v),
                Param::Text(t) => Tagged::Text(t.clone()),
                Param::Flag(b) => Tagged::Flag(*b),
            }
            .serialize(s)
        }
    }
}

impl<'de> Deserialize<'de> for Param {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        if !d.is_human_readable() {
            return Ok(match Tagged::deserialize(d)? {
                Tagged::Number(v) => Param::Number(v),
                Tagged::Text(t) => Param::Text(t),
                Tagged::Flag(b) => Param::Flag(b),
            });
        }
        struct Plain;
        impl serde::de::Visitor<'_> for Plain {
            type Value = Param;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number, a text in quotes, or true or false")
            }
            fn visit_f64<E>(self, v: f64) -> Result<Param, E> {
                Ok(Param::Number(v))
            }
            fn visit_i64<E>(self, v: i64) -> Result<Param, E> {
                Ok(Param::Number(v as f64))
            }
            fn visit_u64<E>(self, v: u64) -> Result<Param, E> {
                Ok(Param::Number(v as f64))
            }
            fn visit_bool<E>(self, v: bool) -> Result<Param, E> {
                Ok(Param::Flag(v))
            }
            fn visit_str<E>(self, v: &str) -> Result<Param, E> {
                Ok(Param::Text(v.to_owned()))
            }
            fn visit_string<E>(self, v: String) -> Result<Param, E> {
                Ok(Param::Text(v))
            }
        }
        d.deserialize_any(Plain)
    }
}

/// Why a plugin's parameters were refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamError {
    #[error("{plugin}: unknown parameter {name:?} (known: {known})")]
    Unknown {
        plugin: String,
        name: String,
        known: String,
    },
    #[error("{plugin}: parameter {name} = {value} is out of range: {why}")]
    OutOfRange {
        plugin: String,
        name: String,
        value: f64,
        why: String,
    },
    #[error("{plugin}: parameter {name} = {value} must be {wanted}")]
    Kind {
        plugin: String,
        name: String,
        value: String,
        wanted: &'static str,
    },
    /// The plugin could not be made for a reason of its own (a Python package missing, an
    /// environment id Gymnasium does not know, an action space that is not discrete).
    #[error("{plugin}: {why}")]
    Refused { plugin: String, why: String },
    #[error("unknown {kind} plugin {name:?} (known: {known})")]
    UnknownPlugin {
        kind: &'static str,
        name: String,
        known: String,
    },
    #[error(
        "strategy {strategy:?} is the {owner} learner's reading of feedback, and this run's \
         learner is {learner}: they share no value function, so a running {learner} cannot \
         switch to it; play it as a condition with learner = \"{owner}\" (its strategies: {known})"
    )]
    OtherLearner {
        strategy: String,
        owner: String,
        learner: String,
        known: String,
    },
}

/// Reads a plugin's parameters, remembering which names it asked for.
pub struct ParamReader<'a> {
    plugin: &'a str,
    params: &'a Params,
    asked: Vec<&'static str>,
    all_asked: bool,
}

impl Params {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with(mut self, name: &str, value: impl Into<Param>) -> Self {
        self.0.insert(name.to_owned(), value.into());
        self
    }

    /// Numbers only, as the experiment file's condition parameters are.
    pub fn numbers(map: BTreeMap<String, f64>) -> Self {
        Params(
            map.into_iter()
                .map(|(k, v)| (k, Param::Number(v)))
                .collect(),
        )
    }

    /// The number `name`, if it is given and is a number.
    pub fn number(&self, name: &str) -> Option<f64> {
        self.0.get(name).and_then(Param::number)
    }

    pub fn reader<'a>(&'a self, plugin: &'a str) -> ParamReader<'a> {
        ParamReader {
            plugin,
            params: self,
            asked: Vec::new(),
            all_asked: false,
        }
    }
}

impl<'a> ParamReader<'a> {
    /// The value of `name`, or `default`; it must be finite and lie in `lo..=hi`.
    pub fn take(
        &mut self,
        name: &'static str,
        default: f64,
        lo: f64,
        hi: f64,
    ) -> Result<f64, ParamError> {
        self.asked.push(name);
        let value = match self.params.0.get(name) {
            None => default,
            Some(Param::Number(v)) => *v,
            Some(other) => return Err(self.kind(name, other, "a number")),
        };
        if !value.is_finite() || value < lo || value > hi {
            return Err(ParamError::OutOfRange {
                plugin: self.plugin.to_owned(),
                name: name.to_owned(),
                value,
                why: format!("must lie in [{lo}, {hi}]"),
            });
        }
        Ok(value)
    }

    /// Like [`ParamReader::take`] for a whole number.
    pub fn take_u32(
        &mut self,
        name: &'static str,
        default: u32,
        lo: u32,
        hi: u32,
    ) -> Result<u32, ParamError> {
        let v = self.take(name, f64::from(default), f64::from(lo), f64::from(hi))?;
        if v.fract() != 0.0 {
            return Err(ParamError::OutOfRange {
                plugin: self.plugin.to_owned(),
                name: name.to_owned(),
                value: v,
                why: "must be a whole number".into(),
            });
        }
        Ok(v as u32)
    }

    /// The text `name`, if given.
    pub fn take_text(&mut self, name: &'static str) -> Result<Option<String>, ParamError> {
        self.asked.push(name);
        match self.params.0.get(name) {
            None => Ok(None),
            Some(Param::Text(t)) => Ok(Some(t.clone())),
            Some(other) => Err(self.kind(name, other, "a text in quotes")),
        }
    }

    /// Every parameter not asked for so far, which the reader hands on as they are (a
    /// Gymnasium environment's keyword arguments); [`ParamReader::finish`] then refuses none.
    pub fn take_rest(&mut self) -> Vec<(String, Param)> {
        let rest: Vec<(String, Param)> = self
            .params
            .0
            .iter()
            .filter(|(k, _)| !self.asked.contains(&k.as_str()))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        self.all_asked = true;
        rest
    }

    fn kind(&self, name: &str, value: &Param, wanted: &'static str) -> ParamError {
        ParamError::Kind {
            plugin: self.plugin.to_owned(),
            name: name.to_owned(),
            value: value.to_string(),
            wanted,
        }
    }

    /// The plugin refuses for a reason of its own.
    pub fn refuse(&self, why: impl Into<String>) -> ParamError {
        ParamError::Refused {
            plugin: self.plugin.to_owned(),
            why: why.into(),
        }
    }

    /// Refuses any parameter that was given but never asked for.
    pub fn finish(self) -> Result<(), ParamError> {
        if self.all_asked {
            return Ok(());
        }
        for name in self.params.0.keys() {
            if !self.asked.contains(&name.as_str()) {
                return Err(ParamError::Unknown {
                    plugin: self.plugin.to_owned(),
                    name: name.clone(),
                    known: self.asked.join(", "),
                });
            }
        }
        Ok(())
    }
}

/// A plugin chosen by name, with its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PluginSpec {
    pub name: String,
    #[serde(default)]
    pub params: Params,
}

impl PluginSpec {
    pub fn named(name: &str) -> Self {
        PluginSpec {
            name: name.to_owned(),
            params: Params::default(),
        }
    }
    pub fn with(mut self, name: &str, value: impl Into<Param>) -> Self {
        self.params.0.insert(name.to_owned(), value.into());
        self
    }
}

/// How the learner waits for the teacher after each action.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Pacing {
    /// The teacher answers every training observation (with feedback or an explicit silence)
    /// before the learner acts: deterministic, as fast as the bus allows. For simulated teachers.
    Lockstep,
    /// The learner waits `wait_ms` after each action (Algorithm 1, line 7) and acts on whatever
    /// feedback arrived; later feedback is credited by the credit-assignment rule. For people.
    RealTime { wait_ms: u32 },
}

impl Pacing {
    /// The wait after each action in milliseconds (0 in lockstep, which does not wait).
    pub fn wait_ms(&self) -> u32 {
        match self {
            Pacing::Lockstep => 0,
            Pacing::RealTime { wait_ms } => *wait_ms,
        }
    }
}

/// The study's session protocol: training until the teacher ends it or the cap is reached,
/// then one test episode on the greedy policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionProtocol {
    /// The environment ends training by itself after this many actions, whatever the teacher does.
    pub max_training_actions: u32,
    /// The test episode fails when it has not reached the goal after this many actions.
    pub max_test_actions: u32,
    pub pacing: Pacing,
    /// The credit-assignment rule for feedback in real time (`shown-action`, `last-action`,
    /// `delay-window`; an experiment with a human teacher that names none gets `shown-action`).
    /// In lockstep every reward answers one observation, so it is credited to the action that
    /// led there whatever the rule.
    pub credit: PluginSpec,
}

impl Default for SessionProtocol {
    fn default() -> Self {
        SessionProtocol {
            max_training_actions: 2000,
            max_test_actions: 100,
            pacing: Pacing::Lockstep,
            credit: PluginSpec::named("last-action"),
        }
    }
}

/// Everything needed to play one session, in any process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSpec {
    pub run: RunId,
    pub experiment: String,
    pub condition: String,
    /// The run's seed; every service derives its own stream from it ([`crate::seed::derive`]).
    pub seed: u64,
    /// Index of the teacher in the experiment's population (the same teacher across conditions).
    pub teacher_index: u32,
    pub environment: PluginSpec,
    pub learner: PluginSpec,
    pub strategy: PluginSpec,
    pub teacher: PluginSpec,
    pub protocol: SessionProtocol,
    /// The fingerprint of the experiment plan the run belongs to
    /// ([`crate::experiment::Experiment::plan_hash`]): an experiment in a database is bound
    /// to one plan, and a run of another plan under the same name is refused. Empty outside
    /// any experiment.
    pub plan: String,
    /// The experiment's baseline condition, the one `compare` sets the others against (its
    /// file's `baseline`). Empty outside any experiment.
    pub baseline: String,
}

/// The teacher model of a run taught by a person (through the gateway or any client): no
/// simulated teacher plays it, and the environment does not wait for one.
pub const HUMAN: &str = "human";

impl RunSpec {
    /// A lone session outside any experiment (experiment `e`, condition `c`, seed 1, the
    /// default protocol): what unit tests and tools start from.
    pub fn lone(
        run: &str,
        environment: PluginSpec,
        learner: PluginSpec,
        strategy: PluginSpec,
        teacher: PluginSpec,
    ) -> RunSpec {
        RunSpec {
            run: RunId::new(run).expect("a valid run id"),
            experiment: "e".into(),
            condition: "c".into(),
            seed: 1,
            teacher_index: 0,
            environment,
            learner,
            strategy,
            teacher,
            protocol: SessionProtocol::default(),
            plan: String::new(),
            baseline: String::new(),
        }
    }

    /// Whether a person teaches this run.
    pub fn taught_by_a_person(&self) -> bool {
        self.teacher.name == HUMAN
    }

    /// The services that play this run: every one, except the teacher when a person teaches
    /// (a person may join late, and the agent does not wait for one).
    pub fn participants(&self) -> &'static [crate::ids::Service] {
        use crate::ids::Service::*;
        if self.taught_by_a_person() {
            &[Environment, Learner, Recorder]
        } else {
            &[Environment, Learner, Teacher, Recorder]
        }
    }
}

/// The plugins of one kind added to their registry from outside its crate (a Python world,
/// learner or teacher, which needs the embedded interpreter the registry's crate does not
/// link), by name: the binary adds them at start, and every registry finds them the same way.
pub struct Added<T: Copy + 'static>(std::sync::RwLock<Vec<(&'static str, T)>>);

impl<T: Copy + 'static> Added<T> {
    pub const fn new() -> Self {
        Added(std::sync::RwLock::new(Vec::new()))
    }

    /// Adds `plugin` as `name`; adding a name again replaces it.
    pub fn add(&self, name: &'static str, plugin: T) {
        let mut r = self.0.write().unwrap_or_else(|e| e.into_inner());
        r.retain(|(n, _)| *n != name);
        r.push((name, plugin));
    }

    pub fn get(&self, name: &str) -> Option<T> {
        let r = self.0.read().unwrap_or_else(|e| e.into_inner());
        r.iter().find(|(n, _)| *n == name).map(|(_, p)| *p)
    }

    /// The names added, in the order they were.
    pub fn names(&self) -> Vec<&'static str> {
        let r = self.0.read().unwrap_or_else(|e| e.into_inner());
        r.iter().map(|(n, _)| *n).collect()
    }
}

impl<T: Copy + 'static> Default for Added<T> {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reader_refuses_unknown_and_out_of_range() {
        let p = Params::new().with("alpha", 0.5).with("alpah", 1.0);
        let mut r = p.reader("q-learning");
        assert_eq!(r.take("alpha", 0.3, 0.0, 1.0).unwrap(), 0.5);
        assert!(matches!(r.finish(), Err(ParamError::Unknown { name, .. }) if name == "alpah"));

        let p = Params::new().with("alpha", f64::NAN);
        assert!(p.reader("q").take("alpha", 0.3, 0.0, 1.0).is_err());
        let p = Params::new().with("goals", 1.5);
        assert!(p.reader("t").take_u32("goals", 2, 1, 10).is_err());
        let p = Params::new().with("alpha", Param::Text("high".into()));
        let e = p.reader("q").take("alpha", 0.3, 0.0, 1.0).unwrap_err();
        assert_eq!(
            e.to_string(),
            "q: parameter alpha = \"high\" must be a number"
        );
    }

    #[test]
    fn a_value_is_itself_in_json_and_tagged_on_the_bus() {
        let p = Params::new()
            .with("id", Param::Text("FrozenLake-v1".into()))
            .with("is_slippery", Param::Flag(false))
            .with("alpha", 0.25);
        let json = serde_json::to_string(&p).unwrap();
        assert_eq!(
            json,
            r#"{"alpha":0.25,"id":"FrozenLake-v1","is_slippery":false}"#
        );
        assert_eq!(serde_json::from_str::<Params>(&json).unwrap(), p);
        let bytes = bincode::serde::encode_to_vec(&p, bincode::config::standard()).unwrap();
        let (back, _): (Params, _) =
            bincode::serde::decode_from_slice(&bytes, bincode::config::standard()).unwrap();
        assert_eq!(back, p);
        let mut r = p.reader("gymnasium");
        assert_eq!(r.take_text("id").unwrap().as_deref(), Some("FrozenLake-v1"));
        assert_eq!(r.take_rest().len(), 2);
        assert!(r.finish().is_ok());
    }
}
