//! Simulated teachers written in Python: `[teacher] model = "python"` with
//! `params = { class = "value_teacher.py:ValueTeacher", … }` and, as for every teacher model,
//! each teacher's own values drawn from `population` ranges.
//!
//! The teacher's core is the native one (`tutelage_teacher::TeacherCore`): which observations
//! are answered, and once, the feedback's numbering, the real-time delay as data. The class is
//! made once per run, as `Class(seed=…, **params)` with the run's teacher seed and its table's
//! parameters (the shared ones and the teacher's drawn ones), and has one method:
//!
//! - `answer(obs)`: for each training observation of a running session. `obs` is a dict:
//!   `state`, `actions` (ids on offer), `step`, `episode`, `asking` (the learner asked for
//!   guidance), and `transition` (what the last action did: `state`, `action`, `next_state`,
//!   `reward`, `outcome` one of `continue`, `goal`, `disaster`, `truncated`; or `None`). It returns
//!   `None` (silence), a reward (a number in [−1, 1]), or a dict with any of `reward`, `guidance`
//!   (an object's index), `end_training` (yes or no) and `delay` (seconds, for real-time
//!   pacing).
//!
//! An exception, or an answer that is none of these (a reward of 3, NaN, a negative delay), ends
//! the run's attempt `aborted` with what went wrong; no feedback is sent from it.

use crate::class::{instance, ClassSpec, Made};
use crate::interpreter::{last_line, limited, with_python};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::time::Duration;
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{ObjectId, Observation, Outcome, RunSpec};
use tutelage_teacher::{Registered, Reply, TeacherModel};

/// The plugin's name in experiment files.
pub const NAME: &str = "python";

/// The longest delay a teacher may ask for, in seconds.
const MAX_DELAY_S: f64 = 60.0;

/// The registry's entry for Python teachers.
pub fn registered() -> Registered {
    Registered {
        name: NAME,
        make,
        check,
    }
}

fn read(spec: &PluginSpec) -> Result<ClassSpec, ParamError> {
    crate::class::read(NAME, spec, "the teacher's", "value_teacher.py:ValueTeacher")
}

/// The method a teacher's class has.
const METHODS: &[&str] = &["answer"];

fn load_class(py: Python<'_>, path: &str) -> Result<Py<PyAny>, String> {
    crate::class::load(py, path, METHODS, "a teacher")
}

/// The class must load and be made (seed 0) with this teacher's parameters: a bad one is refused
/// at the `[teacher]` line, before anything runs.
fn check(spec: &PluginSpec) -> Result<(), ParamError> {
    let c = read(spec)?;
    with_python(|py| {
        let class = load_class(py, &c.class)?;
        instance(py, &class, &c, 0).map(drop)
    })
    .map_err(|why| crate::class::refused(NAME, why))
}

fn make(spec: &RunSpec) -> Result<Box<dyn TeacherModel>, ParamError> {
    let seed = tutelage_schemas::seed::derive(spec.seed, "teacher");
    Ok(Box::new(PyTeacher {
        made: Made::new(read(&spec.teacher)?, seed, METHODS, "a teacher"),
    }))
}

/// One run's Python teacher.
pub struct PyTeacher {
    /// The instance, made at the first observation.
    made: Made,
}

fn outcome(o: Outcome) -> &'static str {
    match o {
        Outcome::Continue => "continue",
        Outcome::Goal => "goal",
        Outcome::Disaster => "disaster",
        Outcome::Truncated => "truncated",
    }
}

fn obs_dict<'py>(py: Python<'py>, obs: &Observation) -> PyResult<Bound<'py, PyDict>> {
    let d = crate::class::observation(py, obs)?;
    d.set_item("asking", obs.asking)?;
    match &obs.transition {
        Some(t) => {
            let td = PyDict::new(py);
            td.set_item("state", t.from.0)?;
            td.set_item("action", t.action.0)?;
            td.set_item("next_state", t.to.0)?;
            td.set_item("reward", t.env_reward)?;
            td.set_item("outcome", outcome(t.outcome))?;
            d.set_item("transition", td)?;
        }
        None => d.set_item("transition", py.None())?,
    }
    Ok(d)
}

/// A reward as the record takes it: a number in [−1, 1].
fn reward(v: &Bound<'_, PyAny>) -> Result<Option<f64>, String> {
    if v.is_none() {
        return Ok(None);
    }
    let r: f64 = v
        .extract()
        .map_err(|_| format!("answer gave the reward {v}, not a number"))?;
    if !(r.is_finite() && (-1.0..=1.0).contains(&r)) {
        return Err(format!(
            "answer gave the reward {r}, not a number in [-1, 1]"
        ));
    }
    Ok(Some(r))
}

/// The answer `a` as a reply, or why it is none.
fn reply(a: &Bound<'_, PyAny>) -> Result<Reply, String> {
    let mut out = Reply {
        reward: None,
        guidance: None,
        end_training: false,
        delay: Duration::ZERO,
    };
    let Ok(d) = a.cast::<PyDict>() else {
        out.reward = reward(a)?;
        return Ok(out);
    };
    for (k, v) in d.iter() {
        let k: String = k
            .extract()
            .map_err(|_| format!("answer gave the key {k}"))?;
        match k.as_str() {
            "reward" => out.reward = reward(&v)?,
            "guidance" if v.is_none() => {}
            "guidance" => {
                let o: u8 = v
                    .extract()
                    .map_err(|_| format!("answer gave the guidance {v}, not an object's index"))?;
                out.guidance = Some(ObjectId(o));
            }
            "end_training" => {
                out.end_training = v
                    .extract()
                    .map_err(|_| format!("answer gave end_training = {v}, not True or False"))?
            }
            "delay" => {
                let s: f64 = v
                    .extract()
                    .map_err(|_| format!("answer gave the delay {v}, not seconds"))?;
                if !(s.is_finite() && (0.0..=MAX_DELAY_S).contains(&s)) {
                    return Err(format!(
                        "answer gave the delay {s} s, not one of 0 to {MAX_DELAY_S} s"
                    ));
                }
                out.delay = Duration::from_secs_f64(s);
            }
            other => {
                return Err(format!(
                    "answer gave {other:?} (an answer has reward, guidance, end_training, delay)"
                ))
            }
        }
    }
    Ok(out)
}

impl TeacherModel for PyTeacher {
    fn answer(&mut self, obs: &Observation) -> Result<Reply, String> {
        with_python(|py| {
            let o = self.made.get(py, |_| Ok(()))?;
            let d = obs_dict(py, obs).map_err(|e| last_line(&e))?;
            let a = limited(py, self.made.spec.time_limit, || {
                o.call_method1("answer", (d,))
            })
            .map_err(|e| format!("answer: {e}"))?;
            reply(&a)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tutelage_schemas::spec::Param;
    use tutelage_schemas::{AvailableAction, RunId, SessionStatus, StateIndex, Transition};

    const CLASSES: &str = r#"
class Kind:
    def __init__(self, seed, praise=0.5):
        self.praise = praise
    def answer(self, obs):
        t = obs["transition"]
        if t is None:
            return None
        return {"reward": self.praise if t["outcome"] != "disaster" else -1.0, "delay": 0.25, "guidance": 2}

class Loud(Kind):
    def answer(self, obs):
        return 3

class Late(Kind):
    def answer(self, obs):
        return {"reward": 0.5, "delay": -1}

class Chatty(Kind):
    def answer(self, obs):
        return {"reward": 0.5, "mood": "happy"}

class Broken(Kind):
    def answer(self, obs):
        raise KeyError("state")
"#;

    fn teacher(class: &str) -> PluginSpec {
        // Written once: the tests run side by side, and a file written again while another
        // test's interpreter reads it can be read empty.
        static FILE: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
        let file = FILE.get_or_init(|| {
            let dir =
                std::env::temp_dir().join(format!("tutelage-pyteacher-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let file = dir.join("lab_teachers.py");
            std::fs::write(&file, CLASSES).unwrap();
            file
        });
        PluginSpec::named(NAME).with("class", Param::Text(format!("{}:{class}", file.display())))
    }

    fn answer(spec: PluginSpec) -> Result<Reply, String> {
        let run = RunSpec::lone(
            "pt",
            PluginSpec::named("kitchen"),
            PluginSpec::named("q-learning"),
            PluginSpec::named("symmetric"),
            spec,
        );
        let mut t = make(&run).unwrap();
        t.answer(&Observation {
            run: RunId::new("pt").unwrap(),
            seq: 2,
            step: 1,
            phase: tutelage_schemas::Phase::Training,
            episode: 0,
            state: StateIndex(4),
            actions: vec![AvailableAction {
                id: tutelage_schemas::ActionId(0),
                objects: 0,
            }],
            undo: None,
            transition: Some(Transition {
                phase: tutelage_schemas::Phase::Training,
                from: StateIndex(3),
                action: tutelage_schemas::ActionId(1),
                to: StateIndex(4),
                env_reward: 0.0,
                outcome: Outcome::Continue,
            }),
            status: SessionStatus::Running,
            asking: false,
        })
    }

    #[test]
    fn a_python_teachers_answer_is_a_reply_or_the_reason_it_is_not() {
        let r = answer(teacher("Kind").with("praise", 0.75)).unwrap();
        assert_eq!(r.reward, Some(0.75));
        assert_eq!(r.guidance, Some(ObjectId(2)));
        assert_eq!(r.delay, Duration::from_millis(250));
        for (class, why) in [
            ("Loud", "the reward 3, not a number in [-1, 1]"),
            ("Late", "the delay -1 s"),
            ("Chatty", "answer gave \"mood\""),
            ("Broken", "answer: KeyError: 'state'"),
        ] {
            let e = answer(teacher(class)).unwrap_err();
            assert!(e.contains(why), "{class}: {e}");
        }
        assert!(check(&teacher("Kind").with("praise", 0.75)).is_ok());
        let e = check(&teacher("Kind").with("shout", 1.0))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unexpected keyword argument 'shout'"), "{e}");
        let e = check(&teacher("Nobody")).unwrap_err().to_string();
        assert!(e.contains("has no class \"Nobody\""), "{e}");
    }
}
