//! The in-memory runner: a whole experiment in one process, with no bus.
//!
//! It moves the same messages between the same cores and the same learner session protocol as
//! the Zenoh services do, on a virtual clock (lockstep and real time alike), and folds them
//! into the same records. It is the reference the multi-process run is compared against, and
//! the fast path for large sweeps.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use tutelage_environment::{EnvError, EnvironmentCore};
use tutelage_learner::{LearnerError, LearnerSession, Output};
use tutelage_recorder::{measures, RunRecord};
use tutelage_schemas::spec::PluginSpec;
use tutelage_schemas::{Feedback, Logged, Measures, Observation, Pacing, RunSpec};
use tutelage_teacher::TeacherCore;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("run {run}: environment: {source}")]
    Environment { run: String, source: EnvError },
    #[error("run {run}: learner: {source}")]
    Learner { run: String, source: LearnerError },
    #[error("run {run}: teacher: {reason}")]
    Teacher { run: String, reason: String },
    #[error("run {run}: recorder: {reason}")]
    Recorder { run: String, reason: String },
    #[error("run {0}: {1}")]
    Protocol(String, String),
    #[error("run {0}: the session ended without a test result")]
    Unfinished(String),
    /// A plugin failed while the session played (a Python environment raised): its messages
    /// up to the failure, and the failure itself, are what a recorder records as `aborted`.
    #[error("run {run}: {reason}")]
    Failed { run: String, reason: String },
}

/// One finished session.
pub struct RunResult {
    pub spec: RunSpec,
    pub record: RunRecord,
    pub measures: Measures,
}

/// What a caller may do while a session plays.
#[derive(Default)]
pub struct Hooks<'a> {
    /// Asked before the learner takes each observation; may return a strategy to hot-swap
    /// in, as a control message would.
    pub swap: Option<&'a mut dyn FnMut(&Observation) -> Option<PluginSpec>>,
    /// Shown every message as it is published, with the virtual time (µs) it was published.
    pub observe: Option<&'a mut dyn FnMut(&Logged, u64)>,
}

/// A message in flight to the learner, delivered at its time.
enum Delivery {
    Observation(Observation),
    /// The teacher's answer is published and reaches the learner at once.
    Feedback(Feedback),
}

/// Plays one session.
pub fn run_session(spec: &RunSpec) -> Result<RunResult, RunError> {
    play(spec, Hooks::default())
}

/// Every message of one session, in the order it was published (what the services' logs would
/// give a recorder).
pub fn messages(spec: &RunSpec) -> Result<Vec<Logged>, RunError> {
    let mut msgs = Vec::new();
    let played = play(
        spec,
        Hooks {
            swap: None,
            observe: Some(&mut |m, _| msgs.push(m.clone())),
        },
    );
    match played {
        // A failed plugin's session is recorded as far as it went, then `aborted`.
        Ok(_) | Err(RunError::Failed { .. }) => Ok(msgs),
        Err(e) => Err(e),
    }
}

/// Plays one session on a virtual clock, with the same cores and session protocols as the
/// services. Lockstep: every message is delivered at once, in the only order lockstep allows.
/// Real time: the teacher's answer is published its delay after the observation, and the
/// learner decides `wait_ms` after its previous decision; the clock jumps to the next delivery
/// or deadline, so a real-time run is a pure function of its seed too (transport takes no time
/// here; over the bus it takes tens of microseconds).
pub fn play(spec: &RunSpec, hooks: Hooks<'_>) -> Result<RunResult, RunError> {
    let run = || spec.run.to_string();
    let mut s = Session {
        env: EnvironmentCore::new(spec)
            .map_err(|source| RunError::Environment { run: run(), source })?,
        learner: LearnerSession::new(spec)
            .map_err(|source| RunError::Learner { run: run(), source })?,
        teacher: TeacherCore::new(spec).map_err(|e| RunError::Teacher {
            run: run(),
            reason: e.to_string(),
        })?,
        lockstep: spec.protocol.pacing == Pacing::Lockstep,
        record: RunRecord::with_capacity(
            (spec.protocol.max_training_actions + spec.protocol.max_test_actions) as usize + 2,
        ),
        now: 0,
        due: VecDeque::new(),
        later: BTreeMap::new(),
        sent: 0,
        hooks,
        stopped: false,
    };
    s.play().map_err(|e| e.of(run()))?;
    if let Some(reason) = s.record.failed.take() {
        return Err(RunError::Failed { run: run(), reason });
    }
    let measures = measures(&s.record).ok_or_else(|| RunError::Unfinished(run()))?;
    Ok(RunResult {
        spec: spec.clone(),
        record: s.record,
        measures,
    })
}

/// One session in play: the cores, the virtual clock and the messages in flight.
struct Session<'a> {
    env: EnvironmentCore,
    learner: LearnerSession,
    teacher: TeacherCore,
    lockstep: bool,
    record: RunRecord,
    /// The virtual clock, µs.
    now: u64,
    /// Deliveries due now, in order.
    due: VecDeque<Delivery>,
    /// Deliveries due later, by (time, order of sending).
    later: BTreeMap<(u64, u64), Delivery>,
    sent: u64,
    hooks: Hooks<'a>,
    /// A plugin failed and logged so: the session plays no further.
    stopped: bool,
}

/// A session's failure, before it is told which run it was.
enum Failure {
    Environment(EnvError),
    Learner(LearnerError),
    Protocol(String),
}

impl Failure {
    fn of(self, run: String) -> RunError {
        match self {
            Failure::Environment(source) => RunError::Environment { run, source },
            Failure::Learner(source) => RunError::Learner { run, source },
            Failure::Protocol(reason) => RunError::Protocol(run, reason),
        }
    }
}

impl Session<'_> {
    fn play(&mut self) -> Result<(), Failure> {
        let first = match self.env.start() {
            Ok(o) => o,
            Err(e) => return self.failed(e),
        };
        self.observation(first);
        loop {
            if self.stopped {
                return Ok(());
            }
            match self.due.pop_front() {
                Some(d) => self.deliver(d)?,
                None => {
                    // The clock jumps to the next delivery, or to the learner's deadline if
                    // that comes first (a delivery at the deadline is delivered before it).
                    let deadline = self.learner.poll_timeout();
                    let next = self
                        .later
                        .first_key_value()
                        .map(|(&(t, _), _)| t)
                        .filter(|&t| deadline.is_none_or(|d| t <= d));
                    if let Some(t) = next {
                        self.now = self.now.max(t);
                        let (_, d) = self.later.pop_first().expect("just seen");
                        self.deliver(d)?;
                    } else if let Some(d) = deadline {
                        self.now = self.now.max(d);
                        self.learner.handle_timeout(self.now);
                    } else {
                        return Ok(());
                    }
                }
            }
            self.take_outputs()?;
        }
    }

    /// Records a published message and shows it to the observer.
    /// The environment refused to go on: an engine's failure ends the session with a message
    /// that says so (the recorder ends the attempt `aborted` with it); anything else is a
    /// protocol error of the cores, which no plugin can cause.
    fn failed(&mut self, e: EnvError) -> Result<(), Failure> {
        let f = self.env.fail_on(e).map_err(Failure::Environment)?;
        self.publish(Logged::Failed(f));
        self.stopped = true;
        Ok(())
    }

    fn publish(&mut self, m: Logged) -> Logged {
        let _ = self.record.logged(&m);
        if let Some(o) = self.hooks.observe.as_mut() {
            o(&m, self.now);
        }
        m
    }

    /// An observation goes out: the teacher hears it first (as on the bus, where it is the
    /// first subscriber), and its answer follows the observation to the learner — at once in
    /// lockstep, after the teacher's delay in real time.
    fn observation(&mut self, obs: Observation) {
        let Logged::Observation(obs) = self.publish(Logged::Observation(obs)) else {
            unreachable!()
        };
        let answer = match self.teacher.on_observation(&obs) {
            Ok(a) => a,
            // The teacher's model failed: recorded as far as it went, then `aborted`; the
            // session stops here (the learner waits for an answer that will not come).
            Err(f) => {
                self.publish(Logged::Failed(f));
                self.stopped = true;
                return;
            }
        };
        self.due.push_back(Delivery::Observation(obs));
        if let Some(mut f) = answer {
            if self.lockstep {
                self.due.push_back(Delivery::Feedback(f));
            } else {
                let at = self.now + f.delay().as_micros() as u64;
                f.sent_at_us = at;
                self.sent += 1;
                self.later.insert((at, self.sent), Delivery::Feedback(f));
            }
        }
    }

    fn deliver(&mut self, d: Delivery) -> Result<(), Failure> {
        match d {
            Delivery::Observation(obs) => {
                if let Some(s) = self.hooks.swap.as_mut().and_then(|swap| swap(&obs)) {
                    self.learner.set_strategy(&s).map_err(Failure::Learner)?;
                }
                self.learner
                    .handle_observation(obs, self.now)
                    .map_err(|e| Failure::Protocol(e.to_string()))
            }
            Delivery::Feedback(f) => {
                let Logged::Feedback(f) = self.publish(Logged::Feedback(f)) else {
                    unreachable!()
                };
                // A late answer to a finished session is published and heard by nobody.
                if self.learner.is_finished() {
                    return Ok(());
                }
                self.learner
                    .handle_feedback(f, self.now)
                    .map_err(|e| Failure::Protocol(e.to_string()))
            }
        }
    }

    /// Publishes what the learner decided, and the environment's answers to it.
    fn take_outputs(&mut self) -> Result<(), Failure> {
        while let Some(out) = self.learner.poll_output() {
            match out {
                Output::StrategyChanged(c) => {
                    self.publish(Logged::StrategyChanged(c));
                }
                Output::Decision(d) => {
                    let Logged::Decision(d) = self.publish(Logged::Decision(d)) else {
                        unreachable!()
                    };
                    let obs = match self.env.on_decision(&d) {
                        Ok(o) => o,
                        Err(e) => return self.failed(e),
                    };
                    self.observation(obs);
                }
                Output::Refused(e) => return Err(Failure::Learner(e)),
                // The learner's plugin failed: recorded as far as it went, then `aborted`.
                Output::Failed(f) => {
                    self.publish(Logged::Failed(f));
                    self.stopped = true;
                }
                Output::Finished => {}
            }
        }
        Ok(())
    }
}

/// Plays every run on `threads` threads, reporting progress on standard error when
/// `progress` is set. Results come back in the order of `runs`, whatever the threads did.
pub fn run_all(
    runs: &[RunSpec],
    threads: usize,
    progress: bool,
) -> Result<Vec<RunResult>, RunError> {
    run_each(runs, threads, progress).into_iter().collect()
}

/// [`run_all`], with each run's own result: a run whose plugin failed does not hide the others'.
pub fn run_each(
    runs: &[RunSpec],
    threads: usize,
    progress: bool,
) -> Vec<Result<RunResult, RunError>> {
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
            let goals_to_finish = r.spec.teacher.params.number("goals_to_finish").unwrap() as u32;
            assert!(m.goals == goals_to_finish || m.actions == 2000, "{m:?}");
            if r.spec.condition == "baseline" {
                assert!(steps.iter().all(|s| s.chosen_by != Some(ChosenBy::Undo)));
            }
        }
    }

    /// The calibration `docs/teachers.md` promises, on seeds 7, 11 and 13: the baseline's five
    /// means within a factor of 1.5 of the paper's, the whole-session positive share within 5
    /// points of 69.8% with a spread across teachers of at least 5 points, and most teachers
    /// positive in the first quarter. UNDO's result was not used to choose the population; its
    /// five changes having the paper's sign is checked as an outcome.
    #[test]
    fn the_default_population_fits_the_papers_people_and_undo_moves_every_measure_their_way() {
        use tutelage_analysis::calibration::fit;
        use tutelage_analysis::paper::{POSITIVE_SHARE, TABLE1};
        for seed in [7, 11, 13] {
            let results = run_all(&table1(97, seed), 2, false).unwrap();
            let of = |c: &str| {
                fit(&results
                    .iter()
                    .filter(|r| r.spec.condition == c)
                    .map(|r| r.measures)
                    .collect::<Vec<_>>())
            };
            let (b, u) = (of("baseline"), of("undo"));
            for (i, r) in b.ratios().iter().enumerate() {
                assert!(
                    (1.0 / 1.5..=1.5).contains(r),
                    "seed {seed}: baseline {} is {r:.2} times the paper's",
                    TABLE1[i].label
                );
                assert!(
                    u.means[i] < b.means[i],
                    "seed {seed}: UNDO does not lower {}",
                    TABLE1[i].label
                );
            }
            assert!(
                (b.share - POSITIVE_SHARE.0).abs() <= 0.05 && b.share_sd >= 0.05,
                "seed {seed}: positive share {:.3} (sd {:.3})",
                b.share,
                b.share_sd
            );
            assert!(b.positive_first_quarter >= 0.75, "{b:?}");
        }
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

    /// Plays `spec` with `to` swapped in at step `at`; asserts that exactly that change from
    /// `from` was recorded there and that every step before it ran under `from`, every step
    /// after under `to`. Returns the steps.
    fn swapped(spec: &RunSpec, at: u64, from: &str, to: &str) -> Vec<tutelage_recorder::StepRow> {
        let r = play(
            spec,
            Hooks {
                swap: Some(&mut |o| (o.step == at).then(|| PluginSpec::named(to))),
                observe: None,
            },
        )
        .unwrap();
        let changes = &r.record.strategy_changes;
        assert_eq!(changes.len(), 1);
        assert_eq!(
            (
                changes[0].step,
                changes[0].from.as_str(),
                changes[0].to.name.as_str()
            ),
            (at, from, to)
        );
        let steps = r.record.steps();
        let at = at as usize;
        assert!(steps[..at].iter().all(|s| s.strategy == from));
        assert!(steps[at..].iter().all(|s| s.strategy == to));
        steps
    }

    #[test]
    fn a_strategy_swapped_in_mid_run_takes_over_and_keeps_learning() {
        let spec = table1(1, 3)
            .into_iter()
            .find(|r| r.condition == "baseline")
            .unwrap();
        let steps = swapped(&spec, 50, "symmetric", "undo");
        assert!(steps[..50]
            .iter()
            .all(|s| s.chosen_by != Some(ChosenBy::Undo)));
        assert!(steps[50..]
            .iter()
            .any(|s| s.chosen_by == Some(ChosenBy::Undo)));
        // Identical to the unswapped run up to the swap: nothing else changed.
        let plain = run_session(&spec).unwrap();
        assert_eq!(plain.record.steps()[..50], steps[..50]);
    }

    #[test]
    fn a_goal_learners_strategy_change_is_recorded_at_its_step_like_the_q_learners() {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../deploy/experiments/workspace.toml"
        ))
        .unwrap();
        let mut e = Experiment::parse(&text).unwrap();
        e.teachers = 1;
        let spec = plan::plan(&e)
            .unwrap()
            .into_iter()
            .find(|r| r.strategy.name == "refine")
            .unwrap();
        swapped(&spec, 3, "refine", "mark-wrong");
    }
}
