//! `bench python`: what a Gymnasium environment stepped in Python costs Tutelage, across the
//! four processes (beside the native kitchen, run for run) and in one process (beside a bare
//! Python loop of the same environment's `step`).

use super::bus::Lockstep;
use super::*;
use tutelage_schemas::spec::{Param, PluginSpec};

/// The environment the benchmark steps: a slippery FrozenLake (random transitions, so every
/// step goes through Gymnasium's own random stream).
const LAKE: &str = "name = \"gymnasium\"\nparams = { id = \"FrozenLake-v1\", actions = \"left, down, right, up\", undo = \"left:right, up:down\" }";

/// `rounds` times in turn: one lockstep run of `actions` training actions in the kitchen and
/// one in FrozenLake, on the same four services; then in memory, FrozenLake through the
/// in-memory runner and the same number of steps in a bare Python loop, with the same Python
/// learner on both sides and (for what the machinery costs) without one. Medians compared.
pub async fn python(actions: u32, rounds: u32) -> Result<()> {
    let dir = crate::process::scratch_dir("bench")?;
    let kitchen = bench_experiment("benchkitchen", 1, actions);
    let lake = bench_experiment_in("benchlake", 1, actions, LAKE);
    let mut lockstep = Lockstep::start_with(&[kitchen, lake.clone()], &dir).await?;
    lockstep.run_of(0).await?; // warm-up
    lockstep.run_of(1).await?;
    println!("bench python: {rounds} rounds of (one lockstep run of {actions} training actions in the kitchen, one in FrozenLake), on the four services");
    println!(
        "  µs per step while playing; in brackets, µs of CPU per step of all tutelage processes"
    );
    println!("  round      kitchen (CPU)    FrozenLake (CPU)    ratio");
    let mut ratios = Vec::new();
    let (mut kitchens, mut lakes) = (Vec::new(), Vec::new());
    for round in 1..=rounds {
        let ((ks, _, k), kcpu) = with_cpu(lockstep.run_of(0)).await?;
        let ((ls, _, l), lcpu) = with_cpu(lockstep.run_of(1)).await?;
        println!(
            "  {round:>5}   {k:>8.1} ({:>5.0})   {l:>9.1} ({:>5.0})   {:>6.2}",
            kcpu / ks as f64,
            lcpu / ls as f64,
            l / k
        );
        ratios.push(l / k);
        kitchens.push(k);
        lakes.push(l);
    }
    lockstep.stop().await;
    let (_, runs) = plan::load(&lake)?;
    let (steps, per_step) = in_memory(&runs[0], rounds)?;
    let spec = PluginSpec::named("gymnasium")
        .with("id", Param::Text("FrozenLake-v1".into()))
        .with("actions", Param::Text("left, down, right, up".into()));
    let bare_step = median(
        (0..rounds)
            .map(|_| tutelage_python::gymnasium::bare_loop_seconds(&spec, steps, None))
            .collect::<Result<Vec<f64>, _>>()?,
    ) / f64::from(steps)
        * 1e6;
    // The measure: the same learner on both sides, a Q-learner written in Python
    // (deploy/python/qlearner.py) inside Tutelage's shell with the oracle and the record,
    // against a bare loop of env.step, act and learn.
    let class = qlearner_class()?;
    let learning =
        format!("{LAKE}\n[learner]\nname = \"python\"\nparams = {{ class = {class:?} }}");
    // The environment's table, then the learner's (bench_experiment_in writes the first).
    let learning = bench_experiment_in("benchlakelearner", 1, actions, &learning);
    let (_, learning_runs) = plan::load(&learning)?;
    let (learned_steps, with_learner) = in_memory(&learning_runs[0], rounds)?;
    let bare_learner = median(
        (0..rounds)
            .map(|_| {
                tutelage_python::gymnasium::bare_loop_seconds(&spec, learned_steps, Some(&class))
            })
            .collect::<Result<Vec<f64>, _>>()?,
    ) / f64::from(learned_steps)
        * 1e6;
    println!("medians:");
    println!(
        "  across the four processes: the kitchen {:.1} µs per step, FrozenLake {:.1} µs; FrozenLake / kitchen {:.2} (target: at most 1.5)",
        median(kitchens),
        median(lakes),
        median(ratios)
    );
    println!(
        "  in one process, {learned_steps} steps with the same learner (deploy/python/qlearner.py): the in-memory runner {with_learner:.2} µs per step (the learner in Tutelage's shell, the oracle, the record), a bare Python loop of step(), act() and learn() {bare_learner:.2} µs; Tutelage's overhead {:+.0}% (target: at most +25%)",
        (with_learner / bare_learner - 1.0) * 100.0
    );
    println!(
        "  in one process, {steps} steps without a Python learner: the in-memory runner {per_step:.2} µs per step (the native learner, the oracle, the record), a bare Python loop of step() alone {bare_step:.2} µs: {:+.0}%, what Tutelage's machinery costs beside a loop that does nothing else",
        (per_step / bare_step - 1.0) * 100.0
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// `spec` played in the in-memory runner: once to read the task's table and build the
/// teachers' knowledge (once per process), then `rounds` times; its steps and the median µs per
/// step.
fn in_memory(spec: &RunSpec, rounds: u32) -> Result<(u32, f64)> {
    run_session(spec)?;
    let mut times = Vec::new();
    let mut steps = 0;
    for _ in 0..rounds {
        let t0 = Instant::now();
        steps = run_session(spec)?.record.steps().len() as u32;
        times.push(t0.elapsed().as_secs_f64());
    }
    Ok((steps, median(times) / f64::from(steps.max(1)) * 1e6))
}

/// `deploy/python/qlearner.py:QLearner` in the working directory (the repository's root), else
/// where this binary was built from.
fn qlearner_class() -> Result<String> {
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    [std::env::current_dir()?, built]
        .iter()
        .map(|root| root.join("deploy/python/qlearner.py"))
        .find(|f| f.is_file())
        .map(|f| format!("{}:QLearner", f.display()))
        .ok_or_else(|| {
            anyhow::anyhow!(
                "bench python needs deploy/python/qlearner.py: run it from the repository's root"
            )
        })
}
