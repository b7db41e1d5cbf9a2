//! The in-memory runner: a whole experiment in one process, with no bus.
//!
//! It moves the same messages between the same cores as the Zenoh services do, in the only
//! order lockstep allows, and folds them into the same records. It is the reference the
//! multi-process run is compared against, and the fast path for large sweeps.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use tutelage_environment::{EnvError, EnvironmentCore};
use tutelage_learner::{make_agent, Inbound, LearnerError};
use tutelage_recorder::{measures, RunRecord};
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::Measures;
use tutelage_schemas::{Observation, RunSpec};
use tutelage_teacher::TeacherCore;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("run {run}: environment: {source}")]
    Environment { run: String, source: EnvError },
    #[error("run {run}: learner: {source}")]
    Learner { run: String, source: LearnerError },
    #[error("run {run}: teacher: {source}")]
    Teacher { run: String, source: ParamError },
    #[error("run {0}: the session ended without a test result")]
    Unfinished(String),
}

/// One finished session.
pub struct RunResult {
    pub spec: RunSpec,
    pub record: RunRecord,
    pub measures: Measures,
}

/// A message of a session, as the bus would carry it.
pub enum Message<'a> {
    Observation(&'a Observation),
    Feedback(&'a tutelage_schemas::Feedback),
    Decision(&'a tutelage_schemas::Decision),
    StrategyChanged(&'a tutelage_schemas::StrategyChanged),
}

/// Plays one session. `swap` is asked before every decision and may return a strategy to
/// hot-swap in, as a control message would.
pub fn run_session_with(
    spec: &RunSpec,
    swap: impl FnMut(&Observation) -> Option<PluginSpec>,
) -> Result<RunResult, RunError> {
    run_session_observed(spec, swap, |_| {})
}

/// Like [`run_session_with`], showing every message to `observe` as it is produced.
pub fn run_session_observed(
    spec: &RunSpec,
    mut swap: impl FnMut(&Observation) -> Option<PluginSpec>,
    mut observe: impl FnMut(Message<'_>),
) -> Result<RunResult, RunError> {
    let run = || spec.run.to_string();
    let mut env = EnvironmentCore::new(spec)
        .map_err(|source| RunError::Environment { run: run(), source })?;
    let mut learner =
        make_agent(spec).map_err(|source| RunError::Learner { run: run(), source })?;
    let mut teacher =
        TeacherCore::new(spec).map_err(|source| RunError::Teacher { run: run(), source })?;
    let mut record = RunRecord::default();
    let mut obs = env.start();
    loop {
        record.observation(&obs);
        observe(Message::Observation(&obs));
        let feedback = teacher.on_observation(&obs).map(|a| a.feedback);
        if let Some(f) = &feedback {
            record.feedback(f);
            observe(Message::Feedback(f));
        }
        if let Some(s) = swap(&obs) {
            learner
                .set_strategy(&s)
                .map_err(|source| RunError::Learner { run: run(), source })?;
        }
        let inbound: Vec<Inbound> = feedback
            .into_iter()
            .map(|feedback| Inbound {
                feedback,
                received_us: 0,
            })
            .collect();
        let (decision, changed) = learner
            .decide(&obs, &inbound, 0)
            .map_err(|source| RunError::Learner { run: run(), source })?;
        if let Some(c) = changed {
            record.strategy_changed(&c);
            observe(Message::StrategyChanged(&c));
        }
        let Some(d) = decision else { break };
        record.decision(&d);
        observe(Message::Decision(&d));
        obs = env
            .on_decision(&d)
            .map_err(|source| RunError::Environment { run: run(), source })?;
    }
    let measures = measures(&record).ok_or_else(|| RunError::Unfinished(run()))?;
    Ok(RunResult {
        spec: spec.clone(),
        record,
        measures,
    })
}

pub fn run_session(spec: &RunSpec) -> Result<RunResult, RunError> {
    run_session_with(spec, |_| None)
}

/// Plays every run in this process and writes them to the database at `db` exactly as the
/// recorder service would: the same core folds the same messages into the same rows.
pub async fn record(runs: &[RunSpec], db: &std::path::Path) -> Result<(), RecordError> {
    record_with(runs, db, |_, _| None).await
}

/// Like [`record`], with `swap(spec, observation)` as a hot-swap hook.
pub async fn record_with(
    runs: &[RunSpec],
    db: &std::path::Path,
    swap: impl Fn(&RunSpec, &Observation) -> Option<PluginSpec>,
) -> Result<(), RecordError> {
    use tutelage_recorder::{RecorderCore, SqliteStore, Store};
    let mut store = SqliteStore::open(db).await?;
    let mut core = RecorderCore::new();
    for spec in runs {
        let mut rows = core
            .start(spec, None, 0)
            .map_err(|source| RunError::Teacher {
                run: spec.run.to_string(),
                source,
            })?;
        run_session_observed(
            spec,
            |o| swap(spec, o),
            |m| {
                rows.extend(match m {
                    Message::Observation(o) => core.observation(o, 0),
                    Message::Feedback(f) => core.feedback(f, 0),
                    Message::Decision(d) => core.decision(d),
                    Message::StrategyChanged(c) => core.strategy_changed(c, 0),
                })
            },
        )?;
        rows.extend(core.poll(0).0);
        store.write(rows).await?;
    }
    store.close().await?;
    Ok(())
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Run(#[from] RunError),
    #[error(transparent)]
    Store(#[from] tutelage_recorder::StoreError),
}

/// Plays every run on `threads` threads, reporting progress on standard error when
/// `progress` is set. Results come back in the order of `runs`, whatever the threads did.
pub fn run_all(
    runs: &[RunSpec],
    threads: usize,
    progress: bool,
) -> Result<Vec<RunResult>, RunError> {
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<RunResult, RunError>>>> =
        Mutex::new((0..runs.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= runs.len() {
                    break;
                }
                let r = run_session(&runs[i]);
                results.lock().unwrap()[i] = Some(r);
                let n = done.fetch_add(1, Ordering::Relaxed) + 1;
                if progress && (n % 20 == 0 || n == runs.len()) {
                    eprintln!("  {n}/{} sessions", runs.len());
                }
            });
        }
    });
    results
        .into_inner()
        .unwrap()
        .into_iter()
        .map(|r| r.expect("every run was played"))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan;
    use tutelage_schemas::experiment::Experiment;
    use tutelage_schemas::ChosenBy;

    fn table1(teachers: u32, seed: u64) -> Vec<RunSpec> {
        let mut e = Experiment::parse(plan::TABLE1).unwrap();
        e.teachers = teachers;
        e.seed = seed;
        plan::plan(&e).unwrap()
    }

    #[test]
    fn same_seed_same_trajectory_different_seed_different_trajectory() {
        let a = table1(3, 7);
        let b = table1(3, 7);
        let c = table1(3, 8);
        for i in 0..a.len() {
            let (x, y, z) = (
                run_session(&a[i]).unwrap(),
                run_session(&b[i]).unwrap(),
                run_session(&c[i]).unwrap(),
            );
            assert_eq!(x.record.steps(), y.record.steps());
            assert_eq!(x.record.feedback, y.record.feedback);
            assert_ne!(x.record.steps(), z.record.steps());
        }
        // Threads do not change results.
        let one: Vec<_> = run_all(&a, 1, false)
            .unwrap()
            .into_iter()
            .map(|r| r.record.steps())
            .collect();
        let two: Vec<_> = run_all(&a, 2, false)
            .unwrap()
            .into_iter()
            .map(|r| r.record.steps())
            .collect();
        assert_eq!(one, two);
    }

    #[test]
    fn sessions_follow_the_protocol() {
        for r in run_all(&table1(4, 11), 2, false).unwrap() {
            let steps = r.record.steps();
            let m = &r.measures;
            assert!(m.actions <= 2000);
            assert!(m.test_actions >= 1 && m.test_actions <= 100);
            let test: Vec<_> = steps
                .iter()
                .filter(|s| s.phase == tutelage_schemas::Phase::Test)
                .collect();
            assert_eq!(test.len() as u32, m.test_actions);
            assert!(test
                .iter()
                .all(|s| s.chosen_by == Some(ChosenBy::Greedy) && s.teacher_reward.is_none()));
            // Training ends at the teacher's word (after enough goals) or at the cap.
            let goals_to_finish = r.spec.teacher.params.0["goals_to_finish"] as u32;
            assert!(m.goals == goals_to_finish || m.actions == 2000, "{m:?}");
            if r.spec.condition == "baseline" {
                assert!(steps.iter().all(|s| s.chosen_by != Some(ChosenBy::Undo)));
            }
        }
    }

    #[test]
    fn the_default_population_gives_about_seventy_percent_positive_rewards_in_the_first_quarter() {
        let runs: Vec<RunSpec> = table1(97, 7)
            .into_iter()
            .filter(|r| r.condition == "baseline")
            .collect();
        let results = run_all(&runs, 2, false).unwrap();
        let shares: Vec<f64> = results
            .iter()
            .filter_map(|r| r.measures.first_quarter_positive)
            .collect();
        let (mean, sd) = crate::report::mean_sd(&shares);
        assert!(
            (mean - 0.698).abs() <= 0.05,
            "mean positive share {mean:.3} (sd {sd:.3})"
        );
    }

    /// Leo's sessions of `deploy/experiments/workspace.toml` on `task` under `strategy`: for
    /// each, whether his best hypothesis ever was the true goal.
    fn leo(task: usize, strategy: &str, teachers: u32) -> Vec<bool> {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../deploy/experiments/workspace.toml"
        ))
        .unwrap()
        .replace("task = 2", &format!("task = {task}"));
        let mut e = Experiment::parse(&text).unwrap();
        e.teachers = teachers;
        let goal = tutelage_environment::workspace::describe(
            &tutelage_environment::workspace::TASKS[task].1,
        );
        plan::plan(&e)
            .unwrap()
            .iter()
            .filter(|r| r.strategy.name == strategy)
            .map(|r| {
                run_session(r)
                    .unwrap()
                    .record
                    .steps()
                    .iter()
                    .any(|s| s.belief.as_ref().is_some_and(|b| b.0 == goal))
            })
            .collect()
    }

    #[test]
    fn with_refinement_leo_learns_every_task() {
        for task in 0..tutelage_environment::workspace::TASKS.len() {
            assert!(leo(task, "refine", 40).iter().all(|c| *c), "task {task}");
        }
    }

    #[test]
    fn marking_wrong_alone_can_leave_leo_on_a_wrong_hypothesis_that_happens_to_succeed() {
        let converged = leo(2, "mark-wrong", 50);
        assert!(converged.iter().any(|c| !c), "every session converged");
        assert!(converged.iter().filter(|c| **c).count() > 25);
    }

    #[test]
    fn a_strategy_swapped_in_mid_run_takes_over_and_keeps_learning() {
        let spec = table1(1, 3)
            .into_iter()
            .find(|r| r.condition == "baseline")
            .unwrap();
        let r =
            run_session_with(&spec, |o| (o.step == 50).then(|| PluginSpec::named("undo"))).unwrap();
        let changes = &r.record.strategy_changes;
        assert_eq!(changes.len(), 1);
        assert_eq!(
            (
                changes[0].step,
                changes[0].from.as_str(),
                changes[0].to.name.as_str()
            ),
            (50, "symmetric", "undo")
        );
        let steps = r.record.steps();
        assert!(steps[..50]
            .iter()
            .all(|s| s.strategy == "symmetric" && s.chosen_by != Some(ChosenBy::Undo)));
        assert!(steps[50..].iter().all(|s| s.strategy == "undo"));
        assert!(steps[50..]
            .iter()
            .any(|s| s.chosen_by == Some(ChosenBy::Undo)));
        // Identical to the unswapped run up to the swap: nothing else changed.
        let plain = run_session(&spec).unwrap();
        assert_eq!(plain.record.steps()[..50], steps[..50]);
    }
}
