//! Gymnasium environments as Tutelage worlds: `[environment] name = "gymnasium"` with
//! `params = { id = "FrozenLake-v1", … }`.
//!
//! A world is made of two parts, as every world is here. Its description — states, actions
//! with names and undos, and its transition table — is a [`GymModel`], read once from
//! `env.unwrapped.P` (the toy-text environments' model) and kept in Rust: the teacher's
//! oracle searches it and the recorder names actions from it. Its episodes are played by
//! Gymnasium itself ([`GymEngine`]): `reset(seed=…)` with the run's episode seed and `step`
//! with the environment's own random stream, so a slippery FrozenLake is a pure function of
//! the run's seed in any process.
//!
//! Parameters: `id` (required), `actions` (names, comma-separated, one per action; default
//! the action's index), `undo` (pairs of names that reverse each other, `"left:right,
//! up:down"`), `time_limit_s` (how long one `reset` or `step` may take before it is interrupted,
//! default 30); every other parameter is passed to `gymnasium.make` as a keyword argument (a
//! whole number as an `int`). Discrete action and observation spaces only; an environment
//! without a transition table is refused for now (a state index for other observations, and
//! an oracle without a table, are the next step).
//!
//! Outcomes: a step that terminates the episode is the goal when its reward is the highest
//! reward of any terminating step in the table (FrozenLake's 1 against a hole's 0; Taxi's and
//! CliffWalking's only terminal step), else a disaster; a step cut by the environment's time
//! limit is truncated; anything else goes on (CliffWalking's cliff, −100 and back to the
//! start, does not end an episode in Gymnasium and is not a disaster here).

use crate::interpreter::{describe, kwargs_dict, last_line, limited, with_python};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyModule, PyTuple};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};
use tutelage_environment::{EnvError, Environment, Model, Step};
use tutelage_schemas::spec::{Param, ParamError, PluginSpec};
use tutelage_schemas::{ActionId, AvailableAction, Outcome, StateIndex};

/// The plugin's name in experiment files.
pub const NAME: &str = "gymnasium";

/// One outcome of an action in the table: probability, next state, reward, terminated.
type Branch = (f64, u32, f64, bool);

/// A Gymnasium environment's description, read from its transition table.
pub struct GymModel {
    id: String,
    kwargs: Vec<(String, Param)>,
    states: u32,
    /// Gymnasium's `Discrete(n, start)`: observation `start + i` is state `i`.
    obs_start: i64,
    names: Vec<String>,
    undo: Vec<Option<ActionId>>,
    /// `table[s][a]`: the outcomes of `a` in `s`.
    table: Vec<Vec<Vec<Branch>>>,
    goal_reward: f64,
    deterministic: bool,
    starts: Vec<StateIndex>,
    /// An instance made with `render_mode="ansi"`, if the environment has that mode: a
    /// state's text frame for the teaching page ([`Model::render`]).
    frames: Option<Py<PyAny>>,
    /// An explored task's states by their hash (`env.unwrapped.hash()`): its engine knows
    /// a state by it, not by the observation.
    by_hash: Option<Arc<HashMap<String, u32>>>,
    /// An explored task's pictures of its states ([`Model::picture`]).
    pictures: Option<Pictures>,
    /// How long one `reset` or `step` may take (`time_limit_s`).
    time_limit: std::time::Duration,
}

/// The `rgb_array` frames of an explored task (MiniGrid's), as PNG: a state is drawn by playing
/// the actions that first reached it from the start, on a copy of the task just reset, once,
/// then kept. So a picture costs nothing until a person's page or the replay shows its state,
/// and two integers a state until then.
struct Pictures {
    /// The task just reset (seed 1: the start every seed shares, or it would not be explored).
    start: Py<PyAny>,
    /// `draw(start, path)`, defined beside the exploration: a state's frame as
    /// (width, height, channels, bytes).
    draw: Py<PyAny>,
    /// Each state's parent and the action from it, by the exploration's first way there.
    parent: Vec<Option<(u32, u16)>>,
    drawn: Mutex<HashMap<u32, Option<Arc<Vec<u8>>>>>,
}

impl Pictures {
    fn draw(&self, s: u32) -> Option<Arc<Vec<u8>>> {
        if let Some(p) = self.drawn.lock().unwrap_or_else(|e| e.into_inner()).get(&s) {
            return p.clone();
        }
        let mut path = Vec::new();
        let mut at = s;
        while let Some(Some((from, a))) = self.parent.get(at as usize) {
            path.push(*a);
            at = *from;
        }
        path.reverse();
        let picture = with_python(|py| -> Option<Vec<u8>> {
            let limit =
                std::time::Duration::from_secs_f64(crate::interpreter::DEFAULT_CALL_LIMIT_S);
            let (w, h, channels, bytes): (u32, u32, usize, Vec<u8>) = limited(py, limit, || {
                self.draw
                    .bind(py)
                    .call1((self.start.bind(py), path))
                    .and_then(|t| t.extract())
            })
            .ok()?;
            png_of(w, h, channels, &bytes)
        })
        .map(Arc::new);
        self.drawn
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(s, picture.clone());
        picture
    }
}

/// An `rgb_array` frame (`h` rows of `w` pixels of `channels` bytes) as a PNG.
fn png_of(w: u32, h: u32, channels: usize, bytes: &[u8]) -> Option<Vec<u8>> {
    let color = match channels {
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        _ => return None,
    };
    if bytes.len() != w as usize * h as usize * channels {
        return None;
    }
    let mut out = Vec::new();
    let mut e = png::Encoder::new(&mut out, w, h);
    e.set_color(color);
    e.set_depth(png::BitDepth::Eight);
    e.write_header().ok()?.write_image_data(bytes).ok()?;
    Some(out)
}

/// The registry's factory: the description of the environment `spec` names, read once per
/// distinct set of parameters and then shared.
pub fn make_model(spec: &PluginSpec) -> Result<Arc<dyn Model>, ParamError> {
    static CACHE: OnceLock<Mutex<HashMap<String, Arc<GymModel>>>> = OnceLock::new();
    let key = cache_key(spec);
    if let Some(m) = CACHE
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .get(&key)
    {
        return Ok(m.clone());
    }
    let m = Arc::new(GymModel::read(spec)?);
    CACHE
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .insert(key, m.clone());
    Ok(m)
}

fn cache_key(spec: &PluginSpec) -> String {
    spec.params
        .0
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect::<Vec<_>>()
        .join(";")
}

/// An instance of the environment that draws `ansi` frames, reset once, if `env` says it has
/// that mode (its `metadata["render_modes"]`) and its state is its `s` (as in the toy-text
/// tasks).
fn ansi_frames(
    py: Python<'_>,
    env: &Bound<'_, PyAny>,
    id: &str,
    kwargs: &[(String, Param)],
) -> Option<Py<PyAny>> {
    let modes: Vec<String> = env
        .getattr("metadata")
        .and_then(|m| m.get_item("render_modes"))
        .and_then(|m| m.extract())
        .unwrap_or_default();
    if !modes.iter().any(|m| m == "ansi") {
        return None;
    }
    let mut kw = kwargs.to_vec();
    kw.push(("render_mode".into(), Param::Text("ansi".into())));
    let env = make_env(py, id, &kw).ok()?;
    env.call_method0("reset").ok()?;
    env.getattr("unwrapped")
        .ok()?
        .hasattr("s")
        .ok()?
        .then(|| env.unbind())
}

/// Builds the environment in Python: `gymnasium.make(id, **kwargs)`.
fn make_env<'py>(
    py: Python<'py>,
    id: &str,
    kwargs: &[(String, Param)],
) -> PyResult<Bound<'py, PyAny>> {
    let gym = py.import("gymnasium")?;
    let kw = kwargs_dict(py, kwargs.iter().map(|(k, v)| (k, v)))?;
    gym.call_method("make", (id,), Some(&kw))
}

impl GymModel {
    fn limited_to(mut self, time_limit: std::time::Duration) -> Self {
        self.time_limit = time_limit;
        self
    }

    fn read(spec: &PluginSpec) -> Result<GymModel, ParamError> {
        let mut r = spec.params.reader(NAME);
        let refuse = |r: &tutelage_schemas::spec::ParamReader, why: String| r.refuse(why);
        let Some(id) = r.take_text("id")? else {
            return Err(refuse(
                &r,
                "needs the environment's registry id, as in params = { id = \"FrozenLake-v1\" }"
                    .into(),
            ));
        };
        let names = r.take_text("actions")?;
        let undo = r.take_text("undo")?;
        let time_limit = crate::interpreter::take_time_limit(&mut r)?;
        let kwargs = r.take_rest();
        r.finish()?;
        let reader = spec.params.reader(NAME);
        with_python(|py| -> Result<GymModel, ParamError> {
            if py.import("gymnasium").is_err() {
                return Err(reader.refuse(format!(
                    "the Python package gymnasium is not installed for the interpreter Tutelage uses: it looks in {}",
                    describe("gymnasium")
                )));
            }
            let env = make_env(py, &id, &kwargs).map_err(|e| {
                reader.refuse(format!("gymnasium.make({id:?}) failed: {}", last_line(&e)))
            })?;
            let discrete = py
                .import("gymnasium.spaces")
                .and_then(|m| m.getattr("Discrete"))
                .map_err(|e| reader.refuse(last_line(&e)))?;
            let space = |name: &str| -> Result<(i64, i64), ParamError> {
                let s = env
                    .getattr(name)
                    .map_err(|e| reader.refuse(last_line(&e)))?;
                if !s.is_instance(&discrete).unwrap_or(false) {
                    return Err(reader.refuse(format!(
                        "{id}'s {} is {}, not Discrete: only environments with discrete actions and observations can be taught for now",
                        name.replace('_', " "),
                        s.str().map(|t| t.to_string()).unwrap_or_default()
                    )));
                }
                let n: i64 = s
                    .getattr("n")
                    .and_then(|v| v.extract())
                    .map_err(|e| reader.refuse(last_line(&e)))?;
                let start: i64 = s.getattr("start").and_then(|v| v.extract()).unwrap_or(0);
                Ok((n, start))
            };
            let (n_actions, _) = space("action_space")?;
            if !(1..=i64::from(u16::MAX)).contains(&n_actions) {
                return Err(reader.refuse(format!("{id} has {n_actions} actions: too many")));
            }
            let unwrapped = env
                .getattr("unwrapped")
                .map_err(|e| reader.refuse(last_line(&e)))?;
            let default_names = action_meanings(&unwrapped, n_actions);
            let has = |name: &str| unwrapped.hasattr(name).unwrap_or(false);
            if !has("P") && has("hash") {
                let explored = explore(py, &env, n_actions).map_err(|why| {
                    reader.refuse(format!("{id} has no transition table (env.unwrapped.P), and exploring it by its state hash failed: {why}"))
                })?;
                let _ = env.call_method0("close");
                return finish(reader, id, kwargs, names, undo, default_names, explored)
                    .map(|m| m.limited_to(time_limit));
            }
            let (n_states, obs_start) = space("observation_space")?;
            if !(1..=i64::from(u32::MAX >> 1)).contains(&n_states) {
                return Err(reader.refuse(format!("{id} has {n_states} observations: too many")));
            }
            let Ok(p) = unwrapped.getattr("P") else {
                return Err(reader.refuse(format!(
                    "{id} has neither a transition table (env.unwrapped.P, as the toy-text tasks have) nor a state hash to explore it by (env.unwrapped.hash(), as MiniGrid's tasks have)"
                )));
            };
            let bad = |what: String| reader.refuse(format!("{id}'s transition table: {what}"));
            let mut table = Vec::with_capacity(n_states as usize);
            for s in 0..n_states {
                let row = p
                    .get_item(s)
                    .map_err(|e| bad(format!("state {s}: {}", last_line(&e))))?;
                let mut actions = Vec::with_capacity(n_actions as usize);
                for a in 0..n_actions {
                    let outs = row
                        .get_item(a)
                        .map_err(|e| bad(format!("state {s} action {a}: {}", last_line(&e))))?;
                    let mut branches = Vec::new();
                    for o in outs.try_iter().map_err(|e| bad(last_line(&e)))? {
                        let o = o.map_err(|e| bad(last_line(&e)))?;
                        let (prob, next, reward, done): (f64, i64, f64, bool) = o
                            .extract()
                            .map_err(|e| bad(format!("state {s} action {a}: {}", last_line(&e))))?;
                        if !(0..n_states).contains(&next)
                            || !prob.is_finite()
                            || !reward.is_finite()
                        {
                            return Err(bad(format!(
                                "state {s} action {a} gives ({prob}, {next}, {reward})"
                            )));
                        }
                        if prob > 0.0 {
                            branches.push((prob, next as u32, reward, done));
                        }
                    }
                    if branches.is_empty() {
                        return Err(bad(format!("state {s} action {a} has no outcome")));
                    }
                    actions.push(branches);
                }
                table.push(actions);
            }
            let starts = match unwrapped.getattr("initial_state_distrib") {
                Ok(d) => {
                    let d: Vec<f64> = d
                        .call_method0("tolist")
                        .and_then(|l| l.extract())
                        .unwrap_or_default();
                    d.iter()
                        .enumerate()
                        .filter(|(_, p)| **p > 0.0)
                        .map(|(i, _)| StateIndex(i as u32))
                        .collect()
                }
                Err(_) => Vec::new(),
            };
            let starts = if starts.is_empty() {
                let (obs, _): (i64, Bound<PyAny>) = env
                    .call_method1("reset", ())
                    .and_then(|t| t.extract())
                    .map_err(|e| reader.refuse(format!("{id}.reset(): {}", last_line(&e))))?;
                vec![StateIndex((obs - obs_start) as u32)]
            } else {
                starts
            };
            let _ = env.call_method0("close");
            let frames = ansi_frames(py, &env, &id, &kwargs);
            let table = Explored {
                states: n_states as u32,
                obs_start,
                table,
                starts,
                by_hash: None,
                frames,
                pictures: None,
            };
            finish(reader, id, kwargs, names, undo, default_names, table)
                .map(|m| m.limited_to(time_limit))
        })
    }

    /// The id it was made with, for messages.
    pub fn id(&self) -> &str {
        &self.id
    }
}

/// A task's states and table, read from `P` or found by exploring.
struct Explored {
    states: u32,
    obs_start: i64,
    table: Vec<Vec<Vec<Branch>>>,
    starts: Vec<StateIndex>,
    /// For an explored task: each state's hash (`env.unwrapped.hash()`) and its index.
    by_hash: Option<Arc<HashMap<String, u32>>>,
    frames: Option<Py<PyAny>>,
    pictures: Option<Pictures>,
}

/// The action names, the undo pairs and the outcome rule on top of a task's table. From the
/// task's own `P`, a goal is the table's best terminal reward; an explored table's (one with
/// states by hash) terminal rewards depend on when the goal was reached (MiniGrid's shrink with
/// the steps taken), so there any terminating step with a positive reward is the goal.
#[allow(clippy::too_many_arguments)]
fn finish(
    reader: tutelage_schemas::spec::ParamReader<'_>,
    id: String,
    kwargs: Vec<(String, Param)>,
    names: Option<String>,
    undo: Option<String>,
    default_names: Vec<String>,
    t: Explored,
) -> Result<GymModel, ParamError> {
    let n_actions = default_names.len() as i64;
    let Explored {
        states,
        obs_start,
        table,
        starts,
        by_hash,
        frames,
        pictures,
    } = t;
    let names: Vec<String> = match names {
        Some(t) => {
            let v: Vec<String> = t.split(',').map(|s| s.trim().to_owned()).collect();
            if v.len() != n_actions as usize || v.iter().any(String::is_empty) {
                return Err(reader.refuse(format!(
                    "actions = {t:?} names {} actions; {id} has {n_actions}",
                    v.len()
                )));
            }
            v
        }
        None => default_names,
    };
    let mut undo_of = vec![None; n_actions as usize];
    if let Some(u) = undo {
        for pair in u.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let find = |n: &str| names.iter().position(|x| x == n.trim());
            let (Some(a), Some(b)) = pair
                .split_once(':')
                .map_or((None, None), |(a, b)| (find(a), find(b)))
            else {
                return Err(reader.refuse(format!(
                            "undo = {u:?}: {pair:?} must be two action names with a ':' between them (the actions: {})",
                            names.join(", ")
                        )));
            };
            undo_of[a] = Some(ActionId(b as u16));
            undo_of[b] = Some(ActionId(a as u16));
        }
    }
    let terminal = table
        .iter()
        .flatten()
        .flatten()
        .filter(|b| b.3)
        .map(|b| b.2);
    let goal_reward = if by_hash.is_none() {
        terminal.fold(f64::NEG_INFINITY, f64::max)
    } else {
        f64::MIN_POSITIVE
    };
    let deterministic = table.iter().flatten().all(|b| b.len() == 1);
    Ok(GymModel {
        id,
        kwargs,
        states,
        obs_start,
        names,
        undo: undo_of,
        table,
        goal_reward,
        deterministic,
        starts,
        frames,
        by_hash,
        pictures,
        time_limit: std::time::Duration::from_secs_f64(crate::interpreter::DEFAULT_CALL_LIMIT_S),
    })
}

/// The environment's own names for its actions (`get_action_meanings()`, or MiniGrid's
/// `actions` enumeration), else their indices.
fn action_meanings(unwrapped: &Bound<'_, PyAny>, n: i64) -> Vec<String> {
    let named: Option<Vec<String>> = unwrapped
        .call_method0("get_action_meanings")
        .and_then(|m| m.extract())
        .ok()
        .or_else(|| {
            let actions = unwrapped.getattr("actions").ok()?;
            let mut v = Vec::new();
            for a in actions.try_iter().ok()? {
                v.push(a.ok()?.getattr("name").ok()?.extract().ok()?);
            }
            Some(v)
        });
    match named {
        Some(v) if v.len() == n as usize => v,
        _ => (0..n).map(|a| a.to_string()).collect(),
    }
}

/// The most states an exploration may find.
const MAX_EXPLORED: u32 = 200_000;

/// The states of a deterministic task without a table, found breadth-first from its start by
/// stepping copies of it (`copy.deepcopy`) with every action, each state known by
/// `env.unwrapped.hash()`. A task whose start differs from seed to seed (a layout drawn at
/// each reset) is refused: no one index covers its episodes.
fn explore(py: Python<'_>, env: &Bound<'_, PyAny>, n_actions: i64) -> Result<Explored, String> {
    let code = c"
def explore(env, n_actions, limit):
    import copy
    from collections import deque
    env.reset(seed=1)
    key0 = env.unwrapped.hash()
    for seed in (2, 3):
        env.reset(seed=seed)
        if env.unwrapped.hash() != key0:
            raise ValueError('its start differs from one seed to another (a layout drawn at each reset), so no one index of its states covers its episodes')
    env.reset(seed=1)
    start = copy.deepcopy(env)
    index, keys, rows, parent = {key0: 0}, [key0], {}, [None]
    queue = deque([(0, copy.deepcopy(env))])
    while queue:
        i, e = queue.popleft()
        row = []
        for a in range(n_actions):
            c = copy.deepcopy(e)
            obs, r, term, trunc, info = c.step(a)
            k = c.unwrapped.hash()
            j = index.get(k)
            if j is None:
                j = len(keys)
                index[k] = j
                keys.append(k)
                parent.append((i, a))
                if len(keys) > limit:
                    raise ValueError(f'it has more than {limit} states')
                if not term:
                    queue.append((j, c))
            row.append((j, float(r), bool(term)))
        rows[i] = row
    return keys, [rows.get(i) for i in range(len(keys))], parent, start, draw

def draw(start, path):
    import copy
    e = copy.deepcopy(start)
    for a in path:
        e.step(a)
    u = e.unwrapped
    if hasattr(u, 'get_frame'):
        f = u.get_frame()
    else:
        u.render_mode = 'rgb_array'
        f = e.render()
    f = f.astype('uint8')
    return f.shape[1], f.shape[0], f.shape[2], f.tobytes()
";
    let module =
        PyModule::from_code(py, code, c"explore.py", c"explore").map_err(|e| last_line(&e))?;
    type Found = (
        Vec<String>,
        Vec<Option<Vec<(i64, f64, bool)>>>,
        Vec<Option<(u32, u16)>>,
        Py<PyAny>,
        Py<PyAny>,
    );
    let (keys, rows, parent, start, draw): Found = module
        .getattr("explore")
        .and_then(|f| f.call1((env, n_actions, MAX_EXPLORED)))
        .and_then(|out| out.extract())
        .map_err(|e| last_line(&e))?;
    let table = rows
        .into_iter()
        .enumerate()
        .map(|(i, row)| match row {
            Some(r) => r
                .into_iter()
                .map(|(j, reward, done)| vec![(1.0, j as u32, reward, done)])
                .collect(),
            // Met only as the end of an episode: never acted in.
            None => (0..n_actions)
                .map(|_| vec![(1.0, i as u32, 0.0, true)])
                .collect(),
        })
        .collect::<Vec<Vec<Vec<Branch>>>>();
    let by_hash: HashMap<String, u32> = keys
        .into_iter()
        .enumerate()
        .map(|(i, k)| (k, i as u32))
        .collect();
    Ok(Explored {
        states: table.len() as u32,
        obs_start: 0,
        table,
        starts: vec![StateIndex(0)],
        by_hash: Some(Arc::new(by_hash)),
        frames: None,
        pictures: Some(Pictures {
            start,
            draw,
            parent,
            drawn: Mutex::default(),
        }),
    })
}

impl Model for GymModel {
    fn name(&self) -> &'static str {
        NAME
    }
    fn state_space(&self) -> u32 {
        self.states
    }
    fn action_count(&self) -> u16 {
        self.names.len() as u16
    }
    fn initial_state(&self, _seed: u64) -> StateIndex {
        self.starts[0]
    }
    fn starts(&self) -> Vec<StateIndex> {
        self.starts.clone()
    }
    fn available(&self, _s: StateIndex) -> Vec<ActionId> {
        (0..self.names.len() as u16).map(ActionId).collect()
    }
    /// The most likely outcome (the only one in a deterministic world).
    fn transition(&self, s: StateIndex, a: ActionId) -> (StateIndex, Outcome, f64) {
        let branches = &self.table[s.0 as usize][a.0 as usize];
        let b = branches
            .iter()
            .fold(&branches[0], |best, b| if b.0 > best.0 { b } else { best });
        (
            StateIndex(b.1),
            outcome(self.goal_reward, b.2, b.3, false),
            b.2,
        )
    }
    fn outcomes(&self, s: StateIndex, a: ActionId) -> Vec<(f64, StateIndex, Outcome)> {
        self.table[s.0 as usize][a.0 as usize]
            .iter()
            .map(|b| {
                (
                    b.0,
                    StateIndex(b.1),
                    outcome(self.goal_reward, b.2, b.3, false),
                )
            })
            .collect()
    }
    fn undo(&self, a: ActionId) -> Option<ActionId> {
        self.undo.get(a.0 as usize).copied().flatten()
    }
    fn action_objects(&self, _a: ActionId) -> u32 {
        0
    }
    fn object_names(&self) -> &'static [&'static str] {
        &[]
    }
    fn action_name(&self, a: ActionId) -> String {
        self.names
            .get(a.0 as usize)
            .cloned()
            .unwrap_or_else(|| a.0.to_string())
    }
    /// The environment's own `ansi` frame of `s` (the toy-text tasks draw the state their
    /// `s` holds), or the state's number where it has none.
    fn render(&self, s: StateIndex) -> String {
        let plain = || format!("{} state {}", self.id, s.0);
        let Some(frames) = &self.frames else {
            return plain();
        };
        with_python(|py| {
            let env = frames.bind(py);
            let drawn = env.getattr("unwrapped").and_then(|u| {
                u.setattr("s", i64::from(s.0) + self.obs_start)?;
                env.call_method0("render")?.extract::<String>()
            });
            drawn.unwrap_or_else(|_| plain())
        })
    }
    /// An explored task's `rgb_array` frame of `s`, where it has no text frame.
    fn picture(&self, s: StateIndex) -> Option<Arc<Vec<u8>>> {
        self.pictures.as_ref()?.draw(s.0)
    }
    fn goal_description(&self) -> Option<String> {
        None
    }
    fn deterministic(&self) -> bool {
        self.deterministic
    }
    fn engine(&self) -> Option<Result<Box<dyn Environment>, EnvError>> {
        Some(GymEngine::new(self).map(|e| Box::new(e) as Box<dyn Environment>))
    }
}

/// Seconds for `steps` steps of the environment `spec` names in a bare Python loop, in this
/// process's interpreter: what Python alone costs, for `bench python` to compare Tutelage's steps
/// with. Without a learner, `step` with actions in turn and `reset` when an episode ends, nothing
/// else; with `learner` ("file.py:Class", whose `act` and `learn` take what a Tutelage learner's
/// do), its `act` and `learn` around each step too; never a teacher or a record.
pub fn bare_loop_seconds(
    spec: &PluginSpec,
    steps: u32,
    learner: Option<&str>,
) -> Result<f64, ParamError> {
    let m = GymModel::read(spec)?;
    let reader = spec.params.reader(NAME);
    with_python(|py| -> Result<f64, ParamError> {
        let refuse = |e: &PyErr| reader.refuse(last_line(e));
        let env = make_env(py, &m.id, &m.kwargs).map_err(|e| refuse(&e))?;
        let code = c"
def stepping(env, steps, n):
    import time
    env.reset(seed=1)
    t = time.perf_counter()
    for k in range(steps):
        obs, reward, terminated, truncated, info = env.step(k % n)
        if terminated or truncated:
            env.reset()
    return time.perf_counter() - t

def learning(env, steps, n, Learner):
    import time
    learner = Learner(seed=1)
    learner.set_strategy('undo', {'threshold': -0.25})
    obs, _ = env.reset(seed=1)
    state, episode, actions = int(obs), 0, list(range(n))
    t = time.perf_counter()
    for k in range(steps):
        a = learner.act({'state': state, 'actions': actions, 'step': k, 'episode': episode,
                         'undo': None, 'pointed': [], 'test': False})[0]
        obs, reward, terminated, truncated, info = env.step(a)
        learner.learn({'state': state, 'action': a, 'next_state': int(obs), 'reward': reward,
                       'feedback': None, 'terminal': terminated, 'done': terminated or truncated,
                       'late': False})
        state = int(obs)
        if terminated or truncated:
            obs, _ = env.reset()
            state, episode = int(obs), episode + 1
    return time.perf_counter() - t
";
        let module = PyModule::from_code(py, code, c"bare.py", c"bare").map_err(|e| refuse(&e))?;
        let n = m.names.len();
        let seconds = match learner {
            None => module
                .getattr("stepping")
                .and_then(|f| f.call1((env, steps, n))),
            Some(class) => {
                let class = crate::class::load(py, class, &["act", "learn"], "learner")
                    .map_err(|why| reader.refuse(why))?;
                module
                    .getattr("learning")
                    .and_then(|f| f.call1((env, steps, n, class)))
            }
        };
        seconds.and_then(|t| t.extract()).map_err(|e| refuse(&e))
    })
}

/// A step's outcome in Tutelage's terms (the module's opening says why).
fn outcome(goal_reward: f64, reward: f64, terminated: bool, truncated: bool) -> Outcome {
    match (terminated, truncated) {
        (true, _) if reward >= goal_reward => Outcome::Goal,
        (true, _) => Outcome::Disaster,
        (false, true) => Outcome::Truncated,
        (false, false) => Outcome::Continue,
    }
}

/// One run's Gymnasium environment, stepped by Gymnasium.
pub struct GymEngine {
    env: Py<PyAny>,
    /// `env.step`, looked up once.
    step: Py<PyAny>,
    model: ModelView,
    state: StateIndex,
}

/// What the engine needs of its description (kept apart so that the engine owns no Arc
/// cycle with the registry's cache).
struct ModelView {
    id: String,
    states: u32,
    obs_start: i64,
    actions: u16,
    goal_reward: f64,
    /// An explored task's states by their hash, and its `unwrapped.hash` (bound).
    by_hash: Option<(Arc<HashMap<String, u32>>, Py<PyAny>)>,
    time_limit: std::time::Duration,
}

impl GymEngine {
    fn new(m: &GymModel) -> Result<GymEngine, EnvError> {
        with_python(|py| {
            let env = make_env(py, &m.id, &m.kwargs).map_err(|e| {
                EnvError::Engine(format!("gymnasium.make({:?}): {}", m.id, last_line(&e)))
            })?;
            let step = env
                .getattr("step")
                .map_err(|e| EnvError::Engine(format!("{}.step: {}", m.id, last_line(&e))))?;
            let by_hash = match &m.by_hash {
                Some(index) => {
                    let hash = env
                        .getattr("unwrapped")
                        .and_then(|u| u.getattr("hash"))
                        .map_err(|e| {
                            EnvError::Engine(format!("{}.unwrapped.hash: {}", m.id, last_line(&e)))
                        })?;
                    Some((index.clone(), hash.unbind()))
                }
                None => None,
            };
            Ok(GymEngine {
                step: step.unbind(),
                env: env.unbind(),
                model: ModelView {
                    id: m.id.clone(),
                    states: m.states,
                    obs_start: m.obs_start,
                    actions: m.names.len() as u16,
                    goal_reward: m.goal_reward,
                    by_hash,
                    time_limit: m.time_limit,
                },
                state: m.starts[0],
            })
        })
    }

    fn state_of(&self, obs: &Bound<'_, PyAny>) -> Result<StateIndex, String> {
        if let Some((index, hash)) = &self.model.by_hash {
            let py = obs.py();
            let key: String = hash
                .bind(py)
                .call0()
                .and_then(|k| k.extract())
                .map_err(|e| last_line(&e))?;
            return index.get(&key).map(|s| StateIndex(*s)).ok_or_else(|| {
                format!("a state its exploration did not meet (hash {key}): is it deterministic?")
            });
        }
        let o: i64 = obs
            .extract()
            .map_err(|_| format!("an observation that is not a whole number: {obs}"))?;
        let s = o - self.model.obs_start;
        if !(0..i64::from(self.model.states)).contains(&s) {
            return Err(format!("observation {o} is outside its observation space"));
        }
        Ok(StateIndex(s as u32))
    }
}

impl Environment for GymEngine {
    fn reset(&mut self, seed: u64) -> Result<StateIndex, EnvError> {
        let s = with_python(|py| -> Result<StateIndex, String> {
            let kw = PyDict::new(py);
            kw.set_item("seed", seed).map_err(|e| last_line(&e))?;
            let env = self.env.bind(py);
            let out = limited(py, self.model.time_limit, || {
                env.call_method("reset", (), Some(&kw))
            })?;
            let obs = out.get_item(0).map_err(|e| last_line(&e))?;
            self.state_of(&obs)
        })
        .map_err(|why| EnvError::Engine(format!("{}.reset(seed={seed}): {why}", self.model.id)))?;
        self.state = s;
        Ok(s)
    }

    fn step(&mut self, a: ActionId) -> Result<Step, EnvError> {
        if a.0 >= self.model.actions {
            return Err(EnvError::Unavailable {
                action: a.0,
                state: self.state.0,
            });
        }
        let (state, reward, terminated, truncated) = with_python(|py| -> Result<_, String> {
            let step = self.step.bind(py);
            let out = limited(py, self.model.time_limit, || step.call1((a.0,)))?;
            let t = out
                .cast::<PyTuple>()
                .map_err(|_| format!("step returned {out}, not a tuple"))?;
            if t.len() != 5 {
                return Err(format!(
                    "step returned {} values, not (obs, reward, terminated, truncated, info)",
                    t.len()
                ));
            }
            let get = |i| t.get_item(i).map_err(|e| last_line(&e));
            let state = self.state_of(&get(0)?)?;
            let reward: f64 = get(1)?
                .extract()
                .map_err(|_| "a reward that is not a number".to_owned())?;
            if !reward.is_finite() {
                return Err(format!("a reward of {reward}"));
            }
            let terminated: bool = get(2)?.is_truthy().map_err(|e| last_line(&e))?;
            let truncated: bool = get(3)?.is_truthy().map_err(|e| last_line(&e))?;
            Ok((state, reward, terminated, truncated))
        })
        .map_err(|why| EnvError::Engine(format!("{}.step({}): {why}", self.model.id, a.0)))?;
        self.state = state;
        let outcome = outcome(self.model.goal_reward, reward, terminated, truncated);
        Ok(Step {
            state,
            reward,
            terminated,
            truncated: outcome == Outcome::Truncated,
            outcome,
        })
    }

    fn state(&self) -> StateIndex {
        self.state
    }

    fn available_actions(&self) -> Vec<AvailableAction> {
        (0..self.model.actions)
            .map(|a| AvailableAction {
                id: ActionId(a),
                objects: 0,
            })
            .collect()
    }

    fn render(&self) -> String {
        format!("{} state {}", self.model.id, self.state.0)
    }
}

impl Drop for GymEngine {
    fn drop(&mut self) {
        with_python(|py| {
            let _ = self.env.bind(py).call_method0("close");
        });
    }
}

#[cfg(test)]
mod tests {
    //! These need gymnasium in the project's `.venv` (`tests/run` installs it).
    use super::*;
    use tutelage_environment::episodes;

    fn spec(params: &[(&str, Param)]) -> PluginSpec {
        let mut s = PluginSpec::named(NAME);
        for (k, v) in params {
            s.params.0.insert((*k).to_owned(), v.clone());
        }
        s
    }

    fn text(t: &str) -> Param {
        Param::Text(t.into())
    }

    #[test]
    fn frozenlake_is_read_with_its_names_undo_goal_and_holes() {
        let m = make_model(&spec(&[
            ("id", text("FrozenLake-v1")),
            ("is_slippery", Param::Flag(false)),
            ("actions", text("left, down, right, up")),
            ("undo", text("left:right, up:down")),
        ]))
        .unwrap();
        assert_eq!((m.state_space(), m.action_count()), (16, 4));
        assert!(m.deterministic());
        assert_eq!(m.action_name(ActionId(2)), "right");
        assert_eq!(m.undo(ActionId(0)), Some(ActionId(2)));
        assert_eq!(m.undo(ActionId(3)), Some(ActionId(1)));
        // 4x4: S F F F / F H F H / F F F H / H F F G. Down from 0 is 4; right from 14 is the
        // goal; right from 4 is the hole at 5.
        assert_eq!(m.transition(StateIndex(0), ActionId(1)).0, StateIndex(4));
        assert_eq!(m.transition(StateIndex(14), ActionId(2)).1, Outcome::Goal);
        assert_eq!(
            m.transition(StateIndex(4), ActionId(2)).1,
            Outcome::Disaster
        );
        assert_eq!(
            m.transition(StateIndex(0), ActionId(0)).1,
            Outcome::Continue
        );
        assert_eq!(m.starts(), vec![StateIndex(0)]);
    }

    #[test]
    fn a_state_is_drawn_by_the_environments_own_text_frame() {
        let m = make_model(&spec(&[
            ("id", text("FrozenLake-v1")),
            ("is_slippery", Param::Flag(false)),
        ]))
        .unwrap();
        let mark = |cell: &str| format!("\u{1b}[41m{cell}\u{1b}[0m");
        assert!(
            m.render(StateIndex(0)).contains(&mark("S")),
            "{:?}",
            m.render(StateIndex(0))
        );
        let six = m.render(StateIndex(6));
        assert!(six.contains(&format!("FH{}H", mark("F"))), "{six:?}");
    }

    #[test]
    fn a_slippery_lake_is_a_pure_function_of_its_seeds() {
        let m = make_model(&spec(&[("id", text("FrozenLake-v1"))])).unwrap();
        assert!(!m.deterministic());
        let play = |seed: u64| {
            let mut e = episodes(&m).unwrap();
            let mut visited = vec![e.reset(seed).unwrap()];
            for k in 0..60u16 {
                let st = e.step(ActionId(k % 4)).unwrap();
                visited.push(st.state);
                if st.outcome.ends_episode() {
                    visited.push(e.reset(seed + u64::from(k) + 1).unwrap());
                }
            }
            visited
        };
        assert_eq!(play(3), play(3), "the same seeds, the same episodes");
        assert_ne!(play(3), play(4), "another seed slips otherwise");
    }

    #[test]
    fn taxi_starts_anywhere_its_reset_may_put_it() {
        let m = make_model(&spec(&[("id", text("Taxi-v3"))])).unwrap();
        assert_eq!((m.state_space(), m.action_count()), (500, 6));
        assert_eq!(
            m.starts().len(),
            300,
            "5x5 taxi places x 4 passengers x 3 other destinations"
        );
        let mut e = episodes(&m).unwrap();
        let s = e.reset(11).unwrap();
        assert!(m.starts().contains(&s));
        assert_eq!(
            m.action_name(ActionId(4)),
            "4",
            "no names given: the indices"
        );
    }

    #[test]
    fn a_minigrid_task_without_a_table_is_explored_by_its_state_hash() {
        let m = make_model(&spec(&[
            ("id", text("minigrid:MiniGrid-Empty-5x5-v0")),
            ("undo", text("left:right")),
        ]))
        .unwrap();
        // Eight free cells of the three by three, four directions each, and the goal's cell
        // reached from the left or from above.
        assert_eq!(m.state_space(), 8 * 4 + 2);
        assert!(m.deterministic());
        let names: Vec<String> = (0..m.action_count())
            .map(|a| m.action_name(ActionId(a)))
            .collect();
        assert_eq!(
            names,
            ["left", "right", "forward", "pickup", "drop", "toggle", "done"]
        );
        assert_eq!(m.undo(ActionId(0)), Some(ActionId(1)));
        // Turning changes the state; the engine knows each state it reaches by its hash.
        let mut e = episodes(&m).unwrap();
        let s0 = e.reset(5).unwrap();
        let s1 = e.step(ActionId(0)).unwrap().state;
        assert_ne!(s0, s1);
        assert_eq!(m.transition(s0, ActionId(0)).0, s1);
        // Its pictures: the task's own rgb_array frame of each state, as PNG (five by five
        // tiles of 32 pixels), drawn by playing the way to the state; another state, another
        // picture; the same state, the same picture.
        let p0 = m.picture(s0).expect("a MiniGrid task draws itself");
        assert_eq!(&p0[..8], b"\x89PNG\r\n\x1a\n");
        let (w, h) = (
            u32::from_be_bytes(p0[16..20].try_into().unwrap()),
            u32::from_be_bytes(p0[20..24].try_into().unwrap()),
        );
        assert_eq!((w, h), (160, 160));
        let p1 = m.picture(s1).unwrap();
        assert!(p0 != p1, "the agent turned: another picture");
        assert!(m.picture(s1).unwrap() == p1, "drawn once, kept");
        // Forward twice from the start (facing the open room): two cells on.
        let far = m.transition(m.transition(s0, ActionId(2)).0, ActionId(2)).0;
        assert_ne!(far, s0);
        assert!(m.picture(far).unwrap() != p0);
        let why = make_model(&spec(&[("id", text("minigrid:MiniGrid-DoorKey-5x5-v0"))]))
            .err()
            .unwrap()
            .to_string();
        assert!(
            why.contains("its start differs from one seed to another"),
            "{why}"
        );
    }

    #[test]
    fn what_cannot_be_taught_is_refused_with_why() {
        let why = |params: &[(&str, Param)]| make_model(&spec(params)).err().unwrap().to_string();
        assert!(why(&[]).contains("needs the environment's registry id"));
        assert!(why(&[("id", text("FrozenLake-v9"))]).contains("doesn't exist"));
        assert!(why(&[("id", text("CartPole-v1"))]).contains("not Discrete"));
        assert!(
            why(&[("id", text("FrozenLake-v1")), ("actions", text("a, b"))])
                .contains("names 2 actions; FrozenLake-v1 has 4")
        );
        assert!(
            why(&[("id", text("FrozenLake-v1")), ("undo", text("left:right"))])
                .contains("must be two action names")
        );
        assert!(
            why(&[("id", text("FrozenLake-v1")), ("map_name", text("5x5"))])
                .contains("gymnasium.make(\"FrozenLake-v1\") failed")
        );
        assert!(why(&[("id", Param::Number(3.0))]).contains("must be a text"));
    }
}
