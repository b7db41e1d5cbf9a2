//! The architecture's invariants that can be checked by reading the tree (ARCHITECTURE.md,
//! "Invariants"): which crate may depend on what, where clap and axum live, that no core reads a
//! clock, that key expressions are only built in `schemas::keys`, messages decoded only through
//! the bus, SQL written only in the store and the analysis, and no procedural macro of sqlx's
//! (which builds sqlx a second time). A package of its own with no
//! dependencies: `cargo test -p tutelage-layout` checks all of it in seconds.
#![cfg(test)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Each workspace crate's directory and the names in its `[dependencies]` table (not its
/// dev-dependencies: a test may use what the crate may not).
fn crates() -> BTreeMap<String, (PathBuf, Vec<String>)> {
    let mut out = BTreeMap::new();
    let mut dirs = vec![root().join("schemas")];
    for e in std::fs::read_dir(root().join("services")).unwrap() {
        dirs.push(e.unwrap().path());
    }
    for dir in dirs {
        let Ok(text) = std::fs::read_to_string(dir.join("Cargo.toml")) else {
            continue;
        };
        let name = text
            .lines()
            .find_map(|l| l.strip_prefix("name = \""))
            .and_then(|l| l.strip_suffix('"'))
            .unwrap()
            .to_owned();
        let mut deps = Vec::new();
        let mut inside = false;
        for line in text.lines() {
            let line = line.trim();
            if line.starts_with('[') {
                inside = line == "[dependencies]";
            } else if inside && !line.is_empty() && !line.starts_with('#') {
                let dep = line.split(['.', '=', ' ']).next().unwrap();
                deps.push(dep.to_owned());
            }
        }
        out.insert(name, (dir, deps));
    }
    out
}

/// Every `.rs` file below `dir`.
fn sources(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    out
}

fn who_depends_on(dep: &str) -> Vec<String> {
    crates()
        .into_iter()
        .filter(|(_, (_, deps))| deps.iter().any(|d| d == dep))
        .map(|(name, _)| name)
        .collect()
}

#[test]
fn only_the_bus_and_the_binary_know_zenoh() {
    assert_eq!(who_depends_on("zenoh"), ["tutelage", "tutelage-bus"]);
}

#[test]
fn only_the_store_the_analysis_and_the_binary_know_sqlite() {
    assert_eq!(
        who_depends_on("sqlx"),
        ["tutelage", "tutelage-analysis", "tutelage-store"]
    );
}

#[test]
fn the_command_line_and_system_calls_are_the_binarys_and_the_web_the_gateways() {
    for dep in ["clap", "libc", "anyhow"] {
        assert_eq!(who_depends_on(dep), ["tutelage"], "{dep}");
    }
    for dep in ["axum", "hyper", "hyper-util", "tower"] {
        assert_eq!(who_depends_on(dep), ["tutelage-gateway"], "{dep}");
    }
    // And inside the binary, clap is the command line's.
    let cli = root().join("services/tutelage/src/cli");
    for f in sources(&root().join("services/tutelage/src")) {
        if !f.starts_with(&cli) {
            let text = std::fs::read_to_string(&f).unwrap();
            assert!(!text.contains("clap::"), "{} uses clap", f.display());
        }
    }
}

#[test]
fn the_python_sdk_is_the_schemas_compiled_and_nothing_else() {
    let text = std::fs::read_to_string(root().join("bindings/python/Cargo.toml")).unwrap();
    let deps: Vec<&str> = text
        .split("[dependencies]")
        .nth(1)
        .unwrap()
        .split("\n[")
        .next()
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.trim().starts_with('#'))
        .map(|l| l.split([' ', '=']).next().unwrap())
        .collect();
    assert_eq!(deps, ["tutelage-schemas", "pyo3", "serde", "serde_json"]);
    // The Python part holds no wire format of its own: no struct, no varint, no key written out.
    let py = std::fs::read_to_string(root().join("bindings/python/python/tutelage/__init__.py"))
        .unwrap();
    for written in ["struct", "varint", "\"tutelage/"] {
        assert!(!py.contains(written), "the Python package writes {written}");
    }
}

#[test]
fn python_is_the_python_crates() {
    // The binary names pyo3 only so that its build script can find the interpreter's library.
    assert_eq!(who_depends_on("pyo3"), ["tutelage", "tutelage-python"]);
    for f in sources(&root().join("services/tutelage/src")) {
        let text = std::fs::read_to_string(&f).unwrap();
        assert!(!text.contains("pyo3::"), "{} uses pyo3", f.display());
    }
}

#[test]
fn the_cores_and_the_simulation_hold_no_runtime_and_read_no_clock() {
    let cores = [
        "tutelage-schemas",
        "tutelage-environment",
        "tutelage-learner",
        "tutelage-teacher",
        "tutelage-recorder",
        "tutelage-orchestrate",
        "tutelage-sim",
    ];
    let all = crates();
    for name in cores {
        let (dir, deps) = &all[name];
        for dep in ["tokio", "zenoh", "sqlx", "axum"] {
            assert!(!deps.iter().any(|d| d == dep), "{name} depends on {dep}");
        }
        for f in sources(&dir.join("src")) {
            let text = std::fs::read_to_string(&f).unwrap();
            for clock in ["SystemTime::now", "Instant::now", "std::fs::", "std::net::"] {
                // Tests may read files (the experiment files they check).
                let code = text.split("#[cfg(test)]").next().unwrap();
                assert!(!code.contains(clock), "{} uses {clock}", f.display());
            }
        }
    }
}

#[test]
fn key_expressions_are_built_only_in_schemas_keys() {
    let keys = root().join("schemas/src/keys.rs");
    let mut files = sources(&root().join("services"));
    files.extend(sources(&root().join("schemas/src")));
    files.extend(sources(&root().join("tests")));
    for f in files {
        if f == keys || f.ends_with("tests/layout/lib.rs") {
            continue;
        }
        let text = std::fs::read_to_string(&f).unwrap();
        assert!(
            !text.contains("\"tutelage/"),
            "{} spells a key expression",
            f.display()
        );
    }
}

/// A write never replaces a recorded row: no statement of the sources says `OR REPLACE` (the
/// store inserts with `ON CONFLICT DO NOTHING` and refuses a different row; `docs/protocol.md`).
#[test]
fn no_statement_replaces_a_recorded_row() {
    for f in sources(&root().join("services")) {
        let text = std::fs::read_to_string(&f).unwrap().to_uppercase();
        assert!(
            !text.contains(&["OR", "REPLACE"].join(" ")),
            "{} may replace a recorded row",
            f.display()
        );
    }
}

/// The orchestration's decisions need nothing but the messages: no bus, no clock, no runtime.
#[test]
fn the_orchestration_depends_only_on_the_schemas() {
    let all = crates();
    assert_eq!(
        all["tutelage-orchestrate"].1,
        ["tutelage-schemas", "thiserror"]
    );
}

/// Code outside its tests, of every `.rs` file of the services (the part before `#[cfg(test)]`).
fn product_code() -> Vec<(PathBuf, String)> {
    sources(&root().join("services"))
        .into_iter()
        .map(|f| {
            let text = std::fs::read_to_string(&f).unwrap();
            let code = text.split("#[cfg(test)]").next().unwrap().to_owned();
            (f, code)
        })
        .collect()
}

/// Every inbound message is decoded through `Bus` (which counts and logs each refusal, and
/// checks a body against its key): no service calls the codec's decoding itself. The fuzzer
/// decodes mutated bytes as every kind on purpose.
#[test]
fn messages_are_decoded_only_through_the_bus() {
    let allowed = [
        root().join("services/bus"),
        root().join("services/sim/src/fuzz.rs"),
    ];
    for (f, code) in product_code() {
        if allowed.iter().any(|a| f.starts_with(a)) {
            continue;
        }
        assert!(
            !code.contains("codec::decode"),
            "{} decodes a message itself",
            f.display()
        );
    }
}

/// SQL is written in the store (which owns the schema) and the analysis (which reads its
/// views), nowhere else: the gateway, the commands and the adapters call the store. The
/// benchmarks read the record as a researcher's SQL would, to measure it, and are exempt.
#[test]
fn sql_is_written_only_in_the_store_and_the_analysis() {
    let allowed = [
        root().join("services/store"),
        root().join("services/analysis"),
        root().join("services/tutelage/src/bench"),
    ];
    for (f, code) in product_code() {
        if allowed.iter().any(|a| f.starts_with(a)) {
            continue;
        }
        for sql in ["SELECT ", "INSERT INTO", "DELETE FROM", "sqlx::query"] {
            assert!(!code.contains(sql), "{} writes SQL ({sql:?})", f.display());
        }
    }
}

/// The registries name the plugins; the plugins and the shells they run in do not name the
/// registries (no import circle): the learner's shell gets the strategy check as a function
/// from `registry::learner`, and the teacher's models import the trait from `teacher.rs`. The
/// cores above them (the learner's `session.rs`, the teacher's `core.rs`) build from it.
#[test]
fn plugins_do_not_import_their_registry() {
    for (f, code) in product_code() {
        let rel = f
            .strip_prefix(root())
            .unwrap()
            .to_string_lossy()
            .into_owned();
        let in_plugin_crate = ["services/learner/src/", "services/teacher/src/"]
            .iter()
            .any(|d| rel.starts_with(d));
        let above = ["registry.rs", "lib.rs", "session.rs", "core.rs"];
        if !in_plugin_crate || above.iter().any(|n| rel.ends_with(n)) {
            continue;
        }
        assert!(
            !code.contains("crate::registry"),
            "{rel} imports its crate's registry"
        );
    }
}

/// No procedural macro of sqlx's (`migrate!`, `query!`, `derive(FromRow)`): building one builds
/// sqlx, tokio and SQLite's C a second time, for the compiler, a fifth of a clean build. The
/// store embeds the migrations with its build script and reads named rows with its `row!`.
#[test]
fn sqlx_is_built_once_without_its_macros() {
    let manifest = std::fs::read_to_string(root().join("Cargo.toml")).unwrap();
    let sqlx = manifest
        .lines()
        .find(|l| l.starts_with("sqlx = "))
        .expect("sqlx pinned in the workspace");
    // Its default features include the macros.
    assert!(
        sqlx.contains("default-features = false"),
        "sqlx with its default features: {sqlx}"
    );
    for feature in ["\"macros\"", "\"derive\""] {
        assert!(!sqlx.contains(feature), "sqlx with {feature}: {sqlx}");
    }
    for (f, code) in product_code() {
        // Code, not the comments that say why it is not used.
        let code: Vec<&str> = code
            .lines()
            .filter(|l| !l.trim_start().starts_with("//"))
            .collect();
        for m in [
            "sqlx::migrate!",
            "sqlx::query!",
            "sqlx::query_as!",
            "sqlx::FromRow)",
        ] {
            assert!(
                !code.iter().any(|l| l.contains(m)),
                "{} uses {m}",
                f.display()
            );
        }
    }
}
