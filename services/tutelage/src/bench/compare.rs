//! `bench compare`: `tutelage compare` on a database of many sessions.

use super::*;

/// `tutelage compare` on a database of `sessions` sessions: the time of the comparison alone.
pub async fn compare(sessions: u32) -> Result<()> {
    let dir = crate::process::scratch_dir("bench-cmp")?;
    let db = dir.join("compare.db");
    let text = bench_experiment("benchcmp", sessions / 2, 200).replace(
        "[[condition]]",
        "[[condition]]\nname = \"baseline\"\nstrategy = \"symmetric\"\n[[condition]]",
    );
    let (_, runs) = plan::load(&text)?;
    let t0 = Instant::now();
    crate::record::record(&runs, &db).await?;
    println!(
        "bench compare: a database of {} sessions written in {:.1} s",
        runs.len(),
        t0.elapsed().as_secs_f64()
    );
    let mut best = f64::INFINITY;
    for rep in 1..=5 {
        let t = Instant::now();
        let mut store = tutelage_store::SqliteStore::open(&db).await?;
        let c = tutelage_analysis::compare::compare(store.connection(), None, None).await?;
        let _ = tutelage_analysis::compare::render(&c, tutelage_analysis::compare::Format::Table);
        store.close().await?;
        let secs = t.elapsed().as_secs_f64();
        best = best.min(secs);
        println!(
            "  compare rep {rep}: {:.1} ms ({} lines)",
            secs * 1e3,
            c.lines.len()
        );
    }
    println!(
        "  best: {:.1} ms for {} sessions (target: under 1 s)",
        best * 1e3,
        runs.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
