//! The embedded interpreter, started once, with the packages of the project's virtual
//! environment on its path.
//!
//! The interpreter is the one the binary was built against (its library found through an
//! rpath). Packages come from a virtual environment: `$VIRTUAL_ENV` when it is set (an
//! activated environment), else `.venv` in the current directory (the project's own, which
//! `tests/run` makes) or in the nearest directory above it that has one (so that a test run
//! from a crate's folder finds the project's). Its `site-packages` is added with
//! `site.addsitedir`, so `.pth` files work as in the environment's own Python. The current
//! directory comes last on the path, as for `python3 -c`: a lab's own module beside its
//! experiment file is found (`id = "my_tasks:Corridor-v0"` imports it), and `PYTHONPATH` works
//! as usual.

use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;
use std::sync::OnceLock;
use tutelage_schemas::spec::Param;

/// The virtual environment whose packages the interpreter sees, if one was found.
pub fn environment() -> Option<PathBuf> {
    if let Some(v) = std::env::var_os("VIRTUAL_ENV") {
        return Some(PathBuf::from(v));
    }
    let here = std::env::current_dir().ok()?;
    here.ancestors()
        .map(|d| d.join(".venv"))
        .find(|p| p.join("pyvenv.cfg").exists())
}

/// Runs `f` with the interpreter attached, starting it (and adding the environment's
/// packages) on first use.
pub fn with_python<T>(f: impl for<'py> FnOnce(Python<'py>) -> T) -> T {
    // Started outside any attachment: a thread that waits here holds no interpreter lock, so
    // the one starting it (whose imports let go of that lock) can finish.
    static STARTED: OnceLock<Result<(), String>> = OnceLock::new();
    let _ =
        STARTED.get_or_init(|| Python::attach(|py| add_environment(py).map_err(|e| e.to_string())));
    Python::attach(f)
}

fn add_environment(py: Python<'_>) -> PyResult<()> {
    let sys = py.import("sys")?;
    if let Ok(here) = std::env::current_dir() {
        sys.getattr("path")?
            .call_method1("append", (here.to_string_lossy().as_ref(),))?;
    }
    let Some(env) = environment() else {
        return Ok(());
    };
    let version = sys.getattr("version_info")?;
    let (major, minor): (u32, u32) = (
        version.getattr("major")?.extract()?,
        version.getattr("minor")?.extract()?,
    );
    let site_packages = env
        .join("lib")
        .join(format!("python{major}.{minor}"))
        .join("site-packages");
    if site_packages.is_dir() {
        py.import("site")?
            .call_method1("addsitedir", (site_packages.to_string_lossy().as_ref(),))?;
    }
    Ok(())
}

/// Adds `dir` to the interpreter's module path (after what is there): for a program that
/// plays a lab's module from elsewhere than its directory, as a test does.
pub fn add_to_path(dir: &std::path::Path) -> Result<(), String> {
    with_python(|py| {
        py.import("sys")
            .and_then(|s| s.getattr("path"))
            .and_then(|p| p.call_method1("append", (dir.to_string_lossy().as_ref(),)))
            .map(drop)
            .map_err(|e| last_line(&e))
    })
}

/// Where the interpreter looks for `package`, for messages that say what to install where.
pub fn describe(package: &str) -> String {
    match environment() {
        Some(env) => format!(
            "the virtual environment {} (install it with: {}/bin/pip install {package})",
            env.display(),
            env.display()
        ),
        None => "no virtual environment (make the project's with `python3 -m venv .venv`, \
                 or set VIRTUAL_ENV to one)"
            .to_owned(),
    }
}

/// The last line of a Python exception, as an attempt's reason or a refusal says it.
pub fn last_line(e: &PyErr) -> String {
    let text = e.to_string();
    text.lines().last().unwrap_or("").trim().to_owned()
}

/// An experiment file's parameters as Python keyword arguments: a whole number as an `int`
/// (Gymnasium's sizes and a learner's counts are ints), text as `str`, yes/no as `bool`.
pub fn kwargs_dict<'py>(
    py: Python<'py>,
    params: &[(String, Param)],
) -> PyResult<Bound<'py, PyDict>> {
    let kw = PyDict::new(py);
    for (k, v) in params {
        match v {
            Param::Number(x) if x.fract() == 0.0 && x.abs() < 9.0e15 => {
                kw.set_item(k, *x as i64)?
            }
            Param::Number(x) => kw.set_item(k, *x)?,
            Param::Text(t) => kw.set_item(k, t)?,
            Param::Flag(b) => kw.set_item(k, *b)?,
        }
    }
    Ok(kw)
}
