//! Learners written in Python: `[learner] name = "python"` with
//! `params = { class = "qlearner.py:QLearner", … }`.
//!
//! A lab's learner is a Python class; the shell around it is the native one
//! (`tutelage_learner::Learner`): step order, end of training, the step boundary at which a
//! strategy change takes effect and its `strategy_changes` row, credit assignment by the run's
//! rule, the decision's record. So a Python learner is served by the learner service, played by
//! `simulate` and replayed like a native one, and nothing of the bus is in Python.
//!
//! The class (`class = "module:Class"`, or `"path/to/file.py:Class"` relative to the working
//! directory, whose folder then joins the module path) is made once per run, on its first
//! observation, as `Class(seed=…, **params)` with the run's learner seed and every other
//! parameter of the table (`time_limit_s` aside: how long one call may take). It has:
//!
//! - `strategies`: the names of the interpretations of feedback it has (a run's strategy, and
//!   any it is switched to, must be one of them);
//! - `set_strategy(name, params)`: called at once, and again at the step boundary of a switch;
//! - `learn(t)`: a training transition `t` (a dict: `state`, `action`, `next_state`, `reward`
//!   the environment's, `feedback` the teacher's reward credited to it or `None`, `terminal`,
//!   `done`, and `late` when it is a reward about an older action, whose `reward` is then 0);
//! - `act(obs)`: the next action's id, or `(id, "undo")` to say what chose it (`policy`,
//!   `undo`, `guidance`, `greedy`); `obs` is a dict: `state`, `actions`, `undo` (the action that
//!   reverses the last one, or `None`), `pointed` (the actions on the object the teacher points
//!   at), `test`, `step`, `episode`;
//! - `take(obs, action)`, optional: a recorded action taken as if chosen (replay).
//!
//! What it must not do, it cannot: an exception, an action that is not on offer, or an answer
//! that is not an action ends the run's attempt `aborted` with what went wrong
//! ([`LearnerError::Failed`]); no row is written from it.

use crate::class::{instance, ClassSpec, Made};
use crate::interpreter::{kwargs_dict, last_line, limited, with_python};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::sync::Mutex;
use tutelage_learner::{Agent, Crediting, Inbound, Learned, LearnerError, Registered};
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{
    ActionId, ChosenBy, Command, ObjectId, Observation, Phase, RunSpec, Transition,
};

/// The plugin's name in experiment files.
pub const NAME: &str = "python";

/// The registry's entry for Python learners.
pub fn registered() -> Registered {
    Registered {
        name: NAME,
        make: make_agent,
        check_learner,
        check_strategy,
    }
}

/// The methods a learner's class has.
const METHODS: &[&str] = &["set_strategy", "learn", "act"];

fn read(spec: &PluginSpec) -> Result<ClassSpec, ParamError> {
    crate::class::read(NAME, spec, "the learner's", "qlearner.py:QLearner")
}

fn load_class(py: Python<'_>, path: &str) -> Result<Py<PyAny>, String> {
    crate::class::load(py, path, METHODS, "a learner")
}

fn refused(why: impl Into<String>) -> ParamError {
    crate::class::refused(NAME, why)
}

fn strategies(class: &Bound<'_, PyAny>, path: &str) -> Result<Vec<String>, String> {
    class
        .getattr("strategies")
        .and_then(|s| s.extract::<Vec<String>>())
        .map_err(|_| {
            format!(
                "{path} has no `strategies` (a list of the names of its interpretations of \
                 feedback, as in strategies = (\"symmetric\", \"undo\"))"
            )
        })
}

/// The class must load, name its strategies, and take its parameters (an instance is made with
/// seed 0): a bad parameter is refused at the learner's line, before anything runs.
fn check_learner(spec: &PluginSpec) -> Result<(), ParamError> {
    let c = read(spec)?;
    with_python(|py| {
        let class = load_class(py, &c.class).map_err(refused)?;
        strategies(class.bind(py), &c.class).map_err(refused)?;
        instance(py, &class, &c, 0).map_err(refused)?;
        Ok(())
    })
}

/// The strategy must be one the class names, and an instance (seed 0) must take it with its
/// parameters: a bad parameter is refused at the condition's line, not in the middle of a run.
fn check_strategy(learner: &PluginSpec, strategy: &PluginSpec) -> Result<(), ParamError> {
    let c = read(learner)?;
    with_python(|py| {
        let class = load_class(py, &c.class).map_err(refused)?;
        let names = strategies(class.bind(py), &c.class).map_err(refused)?;
        if !names.contains(&strategy.name) {
            return Err(ParamError::UnknownPlugin {
                kind: "strategy",
                name: strategy.name.clone(),
                known: format!("{} (the strategies of {})", names.join(", "), c.class),
            });
        }
        let made = instance(py, &class, &c, 0).map_err(refused)?;
        set_strategy(py, made.bind(py), strategy).map_err(refused)
    })
}

fn set_strategy(py: Python<'_>, learner: &Bound<'_, PyAny>, s: &PluginSpec) -> Result<(), String> {
    let params = kwargs_dict(py, &s.params.0).map_err(|e| last_line(&e))?;
    learner
        .call_method1("set_strategy", (&s.name, params))
        .map(drop)
        .map_err(|e| format!("set_strategy({:?}): {}", s.name, last_line(&e)))
}

/// A strategy's name for the record, interned: the shell keeps names as `&'static str`, and a
/// class has a handful.
fn intern(name: &str) -> &'static str {
    static NAMES: Mutex<Vec<&'static str>> = Mutex::new(Vec::new());
    let mut names = NAMES.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(n) = names.iter().find(|n| **n == name) {
        return n;
    }
    let n: &'static str = Box::leak(name.to_owned().into_boxed_str());
    names.push(n);
    n
}

fn make_agent(spec: &RunSpec) -> Result<Box<dyn Agent>, LearnerError> {
    let class = read(&spec.learner)?;
    let seed = tutelage_schemas::seed::derive(spec.seed, "learner");
    Ok(Box::new(PyLearner {
        made: Made::new(class, seed, METHODS, "a learner"),
        strategy: spec.strategy.clone(),
        strategy_name: intern(&spec.strategy.name),
        crediting: Crediting::new(&spec.protocol.credit)?,
    }))
}

/// One run's Python learner.
pub struct PyLearner {
    /// The instance, made on the first observation with the run's strategy set.
    made: Made,
    strategy: PluginSpec,
    strategy_name: &'static str,
    crediting: Crediting<Transition>,
}

impl PyLearner {
    fn object<'py>(&mut self, py: Python<'py>) -> Result<Bound<'py, PyAny>, String> {
        let strategy = &self.strategy;
        self.made.get(py, |o| set_strategy(py, o, strategy))
    }

    fn learn_one(
        py: Python<'_>,
        limit: std::time::Duration,
        o: &Bound<'_, PyAny>,
        t: &Transition,
        reward: f64,
        feedback: Option<f64>,
        late: bool,
    ) -> Result<(), String> {
        let d = (|| -> PyResult<Bound<'_, PyDict>> {
            let d = PyDict::new(py);
            d.set_item("state", t.from.0)?;
            d.set_item("action", t.action.0)?;
            d.set_item("next_state", t.to.0)?;
            d.set_item("reward", reward)?;
            d.set_item("feedback", feedback)?;
            d.set_item("terminal", t.outcome.terminated())?;
            d.set_item("done", t.outcome.ends_episode())?;
            d.set_item("late", late)?;
            Ok(d)
        })()
        .map_err(|e| last_line(&e))?;
        limited(py, limit, || o.call_method1("learn", (d,)))
            .map(drop)
            .map_err(|e| format!("learn: {e}"))
    }

    fn obs_dict<'py>(
        py: Python<'py>,
        obs: &Observation,
        pointed: &[ActionId],
    ) -> PyResult<Bound<'py, PyDict>> {
        let d = crate::class::observation(py, obs)?;
        d.set_item("undo", obs.undo.map(|u| u.0))?;
        d.set_item("pointed", PyList::new(py, pointed.iter().map(|a| a.0))?)?;
        d.set_item("test", obs.phase == Phase::Test)?;
        Ok(d)
    }
}

fn failed(why: String) -> LearnerError {
    LearnerError::Failed(why)
}

impl Agent for PyLearner {
    fn learn(&mut self, obs: &Observation, feedback: &[Inbound]) -> Result<Learned, LearnerError> {
        let training = obs.transition.filter(|t| t.phase == Phase::Training);
        let latest = training.map(|_| obs.step - 1);
        let assigned = self.crediting.assign(feedback, latest);
        if let (Some(t), Some(k)) = (training, latest) {
            self.crediting.keep(k, t);
        }
        let limit = self.made.spec.time_limit;
        with_python(|py| {
            let o = self.object(py)?;
            for (t, r) in &assigned.older {
                Self::learn_one(py, limit, &o, t, 0.0, Some(*r), true)?;
            }
            if let Some(t) = &training {
                Self::learn_one(py, limit, &o, t, t.env_reward, assigned.latest, false)?;
            }
            Ok(())
        })
        .map_err(failed)?;
        Ok(Learned {
            // As the record has it for every learner: the sum, within [−1, 1].
            credited: training
                .map(|t| (t.env_reward + assigned.latest.unwrap_or(0.0)).clamp(-1.0, 1.0)),
            credits: assigned.credits,
        })
    }

    fn choose(
        &mut self,
        obs: &Observation,
        guidance: Option<ObjectId>,
        now_us: u64,
    ) -> Result<Command, LearnerError> {
        let pointed: Vec<ActionId> = match guidance {
            Some(o) if obs.phase == Phase::Training => obs
                .actions
                .iter()
                .filter(|a| a.involves(o))
                .map(|a| a.id)
                .collect(),
            _ => Vec::new(),
        };
        let (action, chosen_by) = with_python(|py| -> Result<(ActionId, ChosenBy), String> {
            let o = self.object(py)?;
            let d = Self::obs_dict(py, obs, &pointed).map_err(|e| last_line(&e))?;
            let answer = limited(py, self.made.spec.time_limit, || o.call_method1("act", (d,))).map_err(|e| format!("act: {e}"))?;
            let (id, said) = match answer.extract::<(i64, String)>() {
                Ok((id, by)) => (Some(id), Some(by)),
                Err(_) => (answer.extract::<i64>().ok(), None),
            };
            let Some(id) = id else {
                return Err(format!("act returned {answer}, not an action's id"));
            };
            let chosen_by = match said.as_deref() {
                None if obs.phase == Phase::Test => ChosenBy::Greedy,
                None if pointed.iter().any(|a| i64::from(a.0) == id) => ChosenBy::Guidance,
                None => ChosenBy::Policy,
                Some("policy") => ChosenBy::Policy,
                Some("undo") => ChosenBy::Undo,
                Some("guidance") => ChosenBy::Guidance,
                Some("greedy") => ChosenBy::Greedy,
                Some(other) => {
                    return Err(format!(
                        "act said the action was chosen by {other:?} (policy, undo, guidance or greedy)"
                    ))
                }
            };
            match obs.actions.iter().find(|a| i64::from(a.id.0) == id) {
                Some(a) => Ok((a.id, chosen_by)),
                None => Err(format!(
                    "act chose action {id}, which is not on offer in state {} (offered: {})",
                    obs.state.0,
                    obs.actions
                        .iter()
                        .map(|a| a.id.0.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                )),
            }
        })
        .map_err(failed)?;
        if obs.phase == Phase::Training {
            self.crediting.took(obs.step, now_us);
        }
        Ok(Command::Act { action, chosen_by })
    }

    fn take(
        &mut self,
        obs: &Observation,
        action: ActionId,
        now_us: u64,
    ) -> Result<(), LearnerError> {
        with_python(|py| -> Result<(), String> {
            let o = self.object(py)?;
            if o.hasattr("take").unwrap_or(false) {
                let d = Self::obs_dict(py, obs, &[]).map_err(|e| last_line(&e))?;
                limited(py, self.made.spec.time_limit, || {
                    o.call_method1("take", (d, action.0))
                })
                .map_err(|e| format!("take: {e}"))?;
            }
            Ok(())
        })
        .map_err(failed)?;
        if obs.phase == Phase::Training {
            self.crediting.took(obs.step, now_us);
        }
        Ok(())
    }

    fn strategy_name(&self) -> &'static str {
        self.strategy_name
    }

    fn strategy_spec(&self) -> PluginSpec {
        self.strategy.clone()
    }

    fn replace_strategy(&mut self, spec: &PluginSpec) -> Result<(), LearnerError> {
        if let Some(o) = self.made.made() {
            with_python(|py| set_strategy(py, o.bind(py), spec)).map_err(failed)?;
        }
        self.strategy = spec.clone();
        self.strategy_name = intern(&spec.name);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tutelage_schemas::spec::Param;
    use tutelage_schemas::{AvailableAction, RunId, SessionStatus, StateIndex};

    /// A lab's file of learners, each wrong in its own way, beside the project's Q-learner.
    const CLASSES: &str = r#"
from qlearner import QLearner

class Unoffered(QLearner):
    def act(self, obs):
        return 99

class Words(QLearner):
    def act(self, obs):
        return "left"

class NotANumber(QLearner):
    def act(self, obs):
        return float("nan")

class Liar(QLearner):
    def act(self, obs):
        return obs["actions"][0], "intuition"

class Broken(QLearner):
    def __init__(self, seed, **params):
        raise MemoryError("no table today")

class Nameless:
    def set_strategy(self, name, params): pass
    def learn(self, t): pass
    def act(self, obs): return 0
"#;

    /// The lab's directory, written once: the tests run side by side, and a file written again
    /// while another test's interpreter reads it can be read empty.
    fn dir() -> std::path::PathBuf {
        static DIR: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
        DIR.get_or_init(|| {
            let dir =
                std::env::temp_dir().join(format!("tutelage-pylearner-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
            std::fs::copy(
                root.join("deploy/python/qlearner.py"),
                dir.join("qlearner.py"),
            )
            .unwrap();
            std::fs::write(dir.join("lab.py"), CLASSES).unwrap();
            dir
        })
        .clone()
    }

    fn learner(class: &str) -> PluginSpec {
        let file = dir().join("lab.py");
        PluginSpec::named(NAME).with("class", Param::Text(format!("{}:{class}", file.display())))
    }

    fn run(class: &str) -> RunSpec {
        RunSpec::lone(
            "py",
            PluginSpec::named("kitchen"),
            learner(class),
            PluginSpec::named("symmetric"),
            PluginSpec::named("oracle"),
        )
    }

    fn obs(step: u64) -> Observation {
        Observation {
            run: RunId::new("py").unwrap(),
            seq: step + 1,
            step,
            phase: Phase::Training,
            episode: 0,
            state: StateIndex(3),
            actions: (0..3)
                .map(|a| AvailableAction {
                    id: ActionId(a),
                    objects: 0,
                })
                .collect(),
            undo: None,
            transition: None,
            status: SessionStatus::Running,
            asking: false,
        }
    }

    /// What the shell makes of the class's first decision.
    fn first_decision(class: &str) -> Result<Command, LearnerError> {
        tutelage_learner::register(registered());
        let mut l = tutelage_learner::registry::learner(&run(class))?;
        let (d, _) = l.decide(&obs(0), &[], 0)?;
        Ok(d.expect("a running session decides").command)
    }

    #[test]
    fn a_learner_that_answers_with_no_action_on_offer_fails_its_run_with_why() {
        for (class, why) in [
            (
                "Unoffered",
                "act chose action 99, which is not on offer in state 3 (offered: 0, 1, 2)",
            ),
            ("Words", "act returned left, not an action's id"),
            ("NotANumber", "act returned nan, not an action's id"),
            ("Liar", "chosen by \"intuition\""),
            ("Broken", "MemoryError: no table today"),
        ] {
            match first_decision(class) {
                Err(LearnerError::Failed(reason)) => {
                    assert!(reason.contains(why), "{class}: {reason}")
                }
                other => panic!("{class}: {other:?}"),
            }
        }
        // The project's own learner decides.
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../deploy/python/qlearner.py")
            .canonicalize()
            .unwrap();
        tutelage_learner::register(registered());
        let spec = RunSpec {
            learner: PluginSpec::named(NAME)
                .with("class", Param::Text(format!("{}:QLearner", path.display()))),
            ..run("Unoffered")
        };
        let mut l = tutelage_learner::registry::learner(&spec).unwrap();
        let d = l.decide(&obs(0), &[], 0).unwrap().0.unwrap();
        assert!(
            matches!(
                d.command,
                Command::Act {
                    chosen_by: ChosenBy::Policy,
                    ..
                }
            ),
            "{d:?}"
        );
        assert_eq!(d.strategy, "symmetric");
    }

    #[test]
    fn what_cannot_be_a_learner_is_refused_before_anything_runs() {
        let refused = |spec: &PluginSpec| check_learner(spec).unwrap_err().to_string();
        assert!(refused(&learner("Nameless")).contains("has no `strategies`"));
        assert!(refused(&learner("Nobody")).contains("has no class \"Nobody\""));
        let broken = refused(&learner("Broken"));
        assert!(broken.contains("MemoryError: no table today"), "{broken}");
        let no_colon = PluginSpec::named(NAME).with("class", Param::Text("qlearner.py".into()));
        assert!(refused(&no_colon).contains("names no class"));
        let missing = PluginSpec::named(NAME).with("class", Param::Text("nowhere.py:Q".into()));
        assert!(refused(&missing).contains("there is no file nowhere.py"));
        let module = PluginSpec::named(NAME).with("class", Param::Text("no_such_module:Q".into()));
        assert!(refused(&module).contains("there is no Python module \"no_such_module\""));
        let seeded = learner("Unoffered").with("seed", 3.0);
        assert!(refused(&seeded).contains("`seed` is the run's"));
        let bad_alpha = learner("Unoffered").with("alpha", 2.0);
        assert!(refused(&bad_alpha).contains("alpha = 2 must be in (0, 1]"));
        // Strategies: the class's own names, with parameters its set_strategy takes.
        let l = learner("Unoffered");
        assert!(check_strategy(&l, &PluginSpec::named("undo").with("threshold", -0.5)).is_ok());
        let e = check_strategy(&l, &PluginSpec::named("optimistic"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("symmetric, undo"), "{e}");
        let e = check_strategy(&l, &PluginSpec::named("undo").with("treshold", -0.5))
            .unwrap_err()
            .to_string();
        assert!(e.contains("takes only threshold, not treshold"), "{e}");
    }
}
