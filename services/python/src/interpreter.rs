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
//!
//! Every call into a plugin runs under a time limit ([`limited`]): a watchdog thread raises a
//! `TimeoutError` in a call past it, so a plugin that loops for ever ends its run's attempt
//! instead of hanging its service.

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
    KEPT.with(|_| ());
    Python::attach(f)
}

thread_local! {
    /// This thread's Python thread state, kept between calls. Without it, each attachment of
    /// a thread the interpreter did not start makes a thread state and each detachment deletes
    /// it again: a service's worker thread calling a Gymnasium environment's `step` paid that
    /// at every step.
    static KEPT: Kept = Kept::new();
}

/// A thread state made once for this thread and kept, the interpreter's lock released.
struct Kept(Option<(pyo3::ffi::PyGILState_STATE, *mut pyo3::ffi::PyThreadState)>);

impl Kept {
    fn new() -> Kept {
        // SAFETY: the interpreter is started (`with_python` started it first). A thread that
        // already holds the lock (a call made from inside Python) keeps nothing: releasing the
        // lock there would pull it from under the caller.
        unsafe {
            if pyo3::ffi::PyGILState_Check() != 0 {
                return Kept(None);
            }
            let state = pyo3::ffi::PyGILState_Ensure();
            let thread = pyo3::ffi::PyEval_SaveThread();
            Kept(Some((state, thread)))
        }
    }
}

impl Drop for Kept {
    fn drop(&mut self) {
        if let Some((state, thread)) = self.0.take() {
            // SAFETY: the pair made in `new`, undone in order on the thread that made it.
            unsafe {
                if pyo3::ffi::Py_IsInitialized() != 0 {
                    pyo3::ffi::PyEval_RestoreThread(thread);
                    pyo3::ffi::PyGILState_Release(state);
                }
            }
        }
    }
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
pub fn kwargs_dict<'py, 'a>(
    py: Python<'py>,
    params: impl IntoIterator<Item = (&'a String, &'a Param)>,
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

/// How long one call into a plugin (a step, a learner's `act`, a teacher's `answer`) may take
/// before it is interrupted, unless its table says otherwise (`time_limit_s`). A plugin's
/// construction and imports are not limited (a PyTorch import takes seconds).
pub const DEFAULT_CALL_LIMIT_S: f64 = 30.0;

/// A plugin's `time_limit_s`, read from its table: seconds, from a millisecond to an hour.
pub fn take_time_limit(
    r: &mut tutelage_schemas::spec::ParamReader<'_>,
) -> Result<std::time::Duration, tutelage_schemas::spec::ParamError> {
    let s = r.take("time_limit_s", DEFAULT_CALL_LIMIT_S, 0.001, 3600.0)?;
    Ok(std::time::Duration::from_secs_f64(s))
}

/// The calls into plugins under way: by call, the interpreter's id of its thread, when it must
/// be over, and whether it was interrupted.
type Calls = std::sync::Mutex<
    std::collections::HashMap<u64, (std::os::raw::c_ulong, std::time::Instant, bool)>,
>;

fn calls() -> &'static Calls {
    static CALLS: OnceLock<Calls> = OnceLock::new();
    static WATCHDOG: OnceLock<()> = OnceLock::new();
    WATCHDOG.get_or_init(|| {
        std::thread::Builder::new()
            .name("python-watchdog".into())
            .spawn(watchdog)
            .expect("a thread for the watchdog");
    });
    CALLS.get_or_init(Default::default)
}

/// Every 50 ms: a call past its time gets a `TimeoutError` raised in it (between two of its
/// bytecodes; the interpreter lets go of its lock every few milliseconds, so the watchdog gets
/// it even from a loop that never ends).
fn watchdog() {
    loop {
        std::thread::sleep(std::time::Duration::from_millis(50));
        let now = std::time::Instant::now();
        let late = calls()
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .values()
            .any(|(_, by, fired)| !fired && *by <= now);
        if !late {
            continue;
        }
        Python::attach(|_py| {
            // Under the interpreter's lock, so that no call ends between the check and the raise.
            let mut c = calls().lock().unwrap_or_else(|e| e.into_inner());
            for (thread, by, fired) in c.values_mut() {
                if !*fired && *by <= now {
                    *fired = true;
                    // SAFETY: the lock is held; the thread id is one the interpreter gave.
                    unsafe {
                        pyo3::ffi::PyThreadState_SetAsyncExc(
                            *thread as std::os::raw::c_long,
                            pyo3::ffi::PyExc_TimeoutError,
                        );
                    }
                }
            }
        });
    }
}

/// Runs one call into a plugin under its time limit: its error as its last line, or, when it
/// ran out of time, that it did (whatever it then returned).
pub fn limited<T>(
    py: Python<'_>,
    limit: std::time::Duration,
    f: impl FnOnce() -> PyResult<T>,
) -> Result<T, String> {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let _ = py;
    let id = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    // SAFETY: called with the interpreter attached (`py`).
    let thread = unsafe { pyo3::ffi::PyThread_get_thread_ident() };
    calls()
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .insert(id, (thread, std::time::Instant::now() + limit, false));
    let out = f();
    let fired = calls()
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .remove(&id)
        .is_some_and(|(_, _, fired)| fired);
    if fired {
        // A raise that had not yet landed would land in whatever this thread runs next.
        // SAFETY: the interpreter is attached; NULL clears this thread's pending exception.
        unsafe {
            pyo3::ffi::PyThreadState_SetAsyncExc(
                thread as std::os::raw::c_long,
                std::ptr::null_mut(),
            );
        }
        return Err(format!(
            "it took longer than {} s and was interrupted (the plugin's time_limit_s)",
            limit.as_secs_f64()
        ));
    }
    out.map_err(|e| last_line(&e))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A call that never ends is interrupted at its limit, and the interpreter goes on: the
    /// next call on the same thread runs, with nothing left pending from the interruption.
    #[test]
    fn a_call_past_its_limit_is_interrupted_and_the_next_one_runs() {
        let limit = std::time::Duration::from_millis(300);
        let started = std::time::Instant::now();
        let e = with_python(|py| limited(py, limit, || py.run(c"while True: pass", None, None)))
            .unwrap_err();
        assert!(e.contains("longer than 0.3 s"), "{e}");
        // Not a speed target: only that it did not run on (it would run forever).
        assert!(started.elapsed() < std::time::Duration::from_secs(60));
        let v: i64 = with_python(|py| {
            limited(py, limit, || {
                py.eval(c"sum(range(10))", None, None)?.extract()
            })
        })
        .unwrap();
        assert_eq!(v, 45);
        let e = with_python(|py| limited(py, limit, || py.run(c"1 / 0", None, None))).unwrap_err();
        assert_eq!(e, "ZeroDivisionError: division by zero");
    }
}
