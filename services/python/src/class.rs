//! A lab's Python class as a plugin: named in an experiment file (`class = "module:Class"` or
//! `"path/file.py:Class"`), imported once per process, made once per run with the run's seed
//! and the table's other parameters as keyword arguments (all but `time_limit_s`, how long one
//! call into it may take: `crate::interpreter::limited`). The learner ([`crate::learner`]) and
//! the teacher ([`crate::teacher`]) plugins are both made this way.

use crate::interpreter::{describe, kwargs_dict, last_line};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};
use tutelage_schemas::spec::{Param, ParamError, PluginSpec};
use tutelage_schemas::Observation;

/// A class and its keyword arguments, read from a plugin's table.
pub struct ClassSpec {
    pub class: String,
    pub kwargs: Vec<(String, Param)>,
    /// How long one call into it may take (`time_limit_s`, Tutelage's, not passed on).
    pub time_limit: std::time::Duration,
}

/// The class and keyword arguments of `plugin`'s table; `what` names it in the refusal (`the
/// learner's`), `example` is a class to show.
pub fn read(
    plugin: &str,
    spec: &PluginSpec,
    what: &str,
    example: &str,
) -> Result<ClassSpec, ParamError> {
    let mut r = spec.params.reader(plugin);
    let Some(class) = r.take_text("class")? else {
        return Err(r.refuse(format!(
            "needs {what} class, as in params = {{ class = \"{example}\" }} (a module or a .py \
             file, a colon, the class)"
        )));
    };
    let time_limit = crate::interpreter::take_time_limit(&mut r)?;
    let kwargs = r.take_rest();
    r.finish()?;
    if kwargs.iter().any(|(k, _)| k == "seed") {
        return Err(spec.params.reader(plugin).refuse(
            "`seed` is the run's, given to the class by Tutelage: remove it from the parameters",
        ));
    }
    Ok(ClassSpec {
        class,
        kwargs,
        time_limit,
    })
}

/// The class `path` names, imported once per process, with every method of `methods` (`kind`
/// names the plugin in the refusal: "a learner").
pub fn load(py: Python<'_>, path: &str, methods: &[&str], kind: &str) -> Result<Py<PyAny>, String> {
    static CLASSES: OnceLock<Mutex<HashMap<String, Py<PyAny>>>> = OnceLock::new();
    let cache = CLASSES.get_or_init(Default::default);
    if let Some(c) = cache.lock().unwrap_or_else(|e| e.into_inner()).get(path) {
        return Ok(c.clone_ref(py));
    }
    let Some((module, class)) = path.rsplit_once(':') else {
        return Err(format!(
            "class = {path:?} names no class: write the module or file, a colon, and the class, \
             as in \"qlearner.py:QLearner\""
        ));
    };
    let named = module;
    let module = if module.ends_with(".py") {
        let file = std::path::Path::new(module);
        if !file.is_file() {
            let here = std::env::current_dir().unwrap_or_default();
            return Err(format!(
                "there is no file {module} (looked for it from {})",
                here.display()
            ));
        }
        let name = file
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("plugin");
        let util = py.import("importlib.util").map_err(|e| last_line(&e))?;
        let loaded: PyResult<Bound<'_, PyAny>> = (|| {
            let sys = py.import("sys")?;
            // The file's own modules beside it are found, as when it is run as a script.
            let dir = file.parent().map(|d| d.to_string_lossy().into_owned());
            let path = sys.getattr("path")?;
            if let Some(dir) = dir.filter(|d| !d.is_empty()) {
                if !path.contains(&dir)? {
                    path.call_method1("append", (dir,))?;
                }
            }
            let spec = util.call_method1("spec_from_file_location", (name, module))?;
            let m = util.call_method1("module_from_spec", (&spec,))?;
            sys.getattr("modules")?.set_item(name, &m)?;
            spec.getattr("loader")?.call_method1("exec_module", (&m,))?;
            Ok(m)
        })();
        loaded.map_err(|e| format!("{module}: {}", last_line(&e)))?
    } else {
        py.import(module)
            .map_err(
                |e| match e.is_instance_of::<pyo3::exceptions::PyModuleNotFoundError>(py) {
                    true => format!(
                        "there is no Python module {module:?} in {} or the working directory",
                        describe(module)
                    ),
                    false => format!("{module}: {}", last_line(&e)),
                },
            )?
            .into_any()
    };
    let c = module
        .getattr(class)
        .map_err(|_| format!("{named} has no class {class:?}"))?;
    for method in methods {
        if !c.hasattr(*method).unwrap_or(false) {
            return Err(format!(
                "{path} has no method `{method}` ({kind} has {})",
                methods.join(", ")
            ));
        }
    }
    let c = c.unbind();
    cache
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .insert(path.to_owned(), c.clone_ref(py));
    Ok(c)
}

/// An instance of `class`: `Class(seed=seed, **kwargs)`.
pub fn instance(
    py: Python<'_>,
    class: &Py<PyAny>,
    c: &ClassSpec,
    seed: u64,
) -> Result<Py<PyAny>, String> {
    let kw = kwargs_dict(py, c.kwargs.iter().map(|(k, v)| (k, v))).map_err(|e| last_line(&e))?;
    kw.set_item("seed", seed).map_err(|e| last_line(&e))?;
    class
        .bind(py)
        .call((), Some(&kw))
        .map(Bound::unbind)
        .map_err(|e| format!("{}(…): {}", c.class, last_line(&e)))
}

/// One run's instance of a class, made at its first use (so that a class that raises in its
/// `__init__` ends the run's attempt like any other failure, not the service's start of it).
pub struct Made {
    pub spec: ClassSpec,
    seed: u64,
    methods: &'static [&'static str],
    kind: &'static str,
    object: Option<Py<PyAny>>,
}

impl Made {
    /// `spec`'s class, to be made with `seed`; it must have `methods` (`kind` names the plugin
    /// in the refusal).
    pub fn new(
        spec: ClassSpec,
        seed: u64,
        methods: &'static [&'static str],
        kind: &'static str,
    ) -> Self {
        Made {
            spec,
            seed,
            methods,
            kind,
            object: None,
        }
    }

    /// The instance, made now if it was not yet; `fresh` is run once, on the new instance.
    pub fn get<'py>(
        &mut self,
        py: Python<'py>,
        fresh: impl FnOnce(&Bound<'py, PyAny>) -> Result<(), String>,
    ) -> Result<Bound<'py, PyAny>, String> {
        if let Some(o) = &self.object {
            return Ok(o.bind(py).clone());
        }
        let class = load(py, &self.spec.class, self.methods, self.kind)?;
        let o = instance(py, &class, &self.spec, self.seed)?.into_bound(py);
        fresh(&o)?;
        self.object = Some(o.clone().unbind());
        Ok(o)
    }

    /// The instance, if it was made.
    pub fn made(&self) -> Option<&Py<PyAny>> {
        self.object.as_ref()
    }
}

/// A plugin's refusal, in the registry's words.
pub fn refused(plugin: &str, why: impl Into<String>) -> ParamError {
    ParamError::Refused {
        plugin: plugin.to_owned(),
        why: why.into(),
    }
}

/// What every plugin's class is told of an observation: `state`, `actions` (the ids on offer),
/// `step` and `episode`; each plugin adds its own.
pub fn observation<'py>(py: Python<'py>, obs: &Observation) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("state", obs.state.0)?;
    d.set_item(
        "actions",
        PyList::new(py, obs.actions.iter().map(|a| a.id.0))?,
    )?;
    d.set_item("step", obs.step)?;
    d.set_item("episode", obs.episode)?;
    Ok(d)
}
