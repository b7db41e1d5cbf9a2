//! Embeds the schema: every `migrations/NNNN_description.sql` is listed, in order, into
//! `$OUT_DIR/migrations.rs` as `(version, description, its text)`, which `open.rs` hands to
//! sqlx's migrator. (sqlx's `migrate!` macro did this, but a macro of sqlx's builds sqlx and
//! SQLite's C a second time, for the compiler: a fifth of a clean build.) A file that does not
//! follow the pattern, or two files of one version, stop the build with the file's name.

use std::path::PathBuf;

fn main() {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    let dir = manifest.join("../../migrations");
    println!("cargo:rerun-if-changed={}", dir.display());
    let mut found: Vec<(i64, String, PathBuf)> = Vec::new();
    for entry in std::fs::read_dir(&dir).expect("the migrations directory") {
        let path = entry.expect("a migration's entry").path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let Some(stem) = name.strip_suffix(".sql") else {
            continue;
        };
        let (version, description) = stem
            .split_once('_')
            .and_then(|(v, d)| Some((v.parse::<i64>().ok()?, d.replace('_', " "))))
            .unwrap_or_else(|| {
                panic!("migrations/{name}: a migration is named NNNN_description.sql")
            });
        if let Some((_, _, other)) = found.iter().find(|(v, _, _)| *v == version) {
            panic!("migrations/{name} and {} have one version", other.display());
        }
        found.push((version, description, path.canonicalize().unwrap()));
    }
    found.sort_by_key(|(v, _, _)| *v);
    let mut list = String::from("&[\n");
    for (version, description, path) in &found {
        list += &format!(
            "    ({version}, {description:?}, include_str!({:?})),\n",
            path.display().to_string()
        );
    }
    list += "]\n";
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets it")).join("migrations.rs");
    std::fs::write(out, list).expect("writing the list of migrations");
}
