//! Submitting an experiment to running services and waiting until it is recorded.
//!
//! Runs are assigned round-robin to the live instances of each service (so a second instance
//! takes a share), started a window at a time, and counted done only when the recorder
//! announces them complete: every step recorded, no sequence gap.

use std::collections::HashMap;
use std::time::{Duration, Instant};
use tutelage_bus::{discover, Bus, BusError};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::{
    Assignment, Control, ControlMsg, Measures, RunId, RunSpec, RunState, RunStatus, Service,
};

#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("no live {0} instance on the bus")]
    NoInstance(&'static str),
    #[error("no run finished for {secs} s; waiting for: {runs}")]
    Stalled { secs: u64, runs: String },
    #[error("{0} runs finished with sequence gaps (see the recorder's log): {1}")]
    Gaps(usize, String),
    #[error("the recorder refused run {run}: {reason}")]
    Refused { run: RunId, reason: String },
    #[error("run {run} is not playing ({why}); nothing was sent")]
    NotPlaying { run: RunId, why: String },
    #[error("{0:?} is not a valid experiment or condition name")]
    BadName(String),
}

/// The live instances of each service, from their liveliness tokens.
pub async fn instances(bus: &Bus) -> Result<HashMap<Service, Vec<String>>, SubmitError> {
    let found = discover(&bus.session, Duration::from_secs(1)).await?;
    for s in Service::ALL {
        if found.get(&s).is_none_or(|v| v.is_empty()) {
            return Err(SubmitError::NoInstance(s.as_str()));
        }
    }
    Ok(found)
}

/// The control message that starts `spec` on the instances `instance_of` names (a person's
/// run is given to no simulated teacher). Every way of starting a run builds it here.
pub fn start(spec: &RunSpec, seq: u64, instance_of: impl Fn(Service) -> String) -> ControlMsg {
    let assignment = Assignment {
        environment: instance_of(Service::Environment),
        learner: instance_of(Service::Learner),
        teacher: if spec.taught_by_a_person() {
            tutelage_schemas::spec::HUMAN.to_owned()
        } else {
            instance_of(Service::Teacher)
        },
        recorder: instance_of(Service::Recorder),
    };
    ControlMsg {
        run: spec.run.clone(),
        seq,
        control: Control::Start {
            spec: spec.clone(),
            assignment,
        },
    }
}

/// Waits up to `limit` until every service has a live instance on the bus.
pub async fn wait_for_instances(bus: &Bus, limit: Duration) -> Result<(), SubmitError> {
    tutelage_bus::wait_for_services(&bus.session, limit).await?;
    Ok(())
}

/// Plays every run on the services, `window` at a time; returns each run's measures.
pub async fn run_all(
    bus: &Bus,
    runs: &[RunSpec],
    window: usize,
    progress: bool,
    stall: Duration,
) -> Result<Vec<(RunSpec, Measures)>, SubmitError> {
    let found = instances(bus).await?;
    let pick = |s: Service, i: usize| {
        let v = &found[&s];
        v[i % v.len()].clone()
    };
    let (_sub, mut statuses) = bus.subscribe(&keys::all_runs(Topic::Status)).await?;
    let mut pending: HashMap<RunId, usize> = HashMap::new();
    let mut results: Vec<Option<Measures>> = vec![None; runs.len()];
    let mut gaps = Vec::new();
    let mut next = 0;
    let mut done = 0;
    let mut last_progress = Instant::now();
    let t0 = Instant::now();
    while done < runs.len() {
        while next < runs.len() && pending.len() < window.max(1) {
            let spec = &runs[next];
            let msg = start(spec, next as u64 + 1, |s| pick(s, next));
            bus.put(&keys::run(&spec.run, Topic::Control), &msg)?;
            pending.insert(spec.run.clone(), next);
            next += 1;
        }
        let raw = match tokio::time::timeout(Duration::from_secs(1), statuses.recv()).await {
            Ok(Some(raw)) => raw,
            Ok(None) => break,
            Err(_) => {
                if last_progress.elapsed() > stall {
                    let mut waiting: Vec<String> = pending.keys().map(|r| r.to_string()).collect();
                    waiting.sort();
                    return Err(SubmitError::Stalled {
                        secs: stall.as_secs(),
                        runs: waiting.join(", "),
                    });
                }
                continue;
            }
        };
        let Some(status) = bus.decode::<RunStatus>(&raw) else {
            continue;
        };
        let Some(i) = pending.remove(&status.run) else {
            continue;
        };
        match status.state {
            RunState::Complete { measures } => results[i] = Some(measures),
            RunState::Gap { missing } => gaps.push(format!("{} ({missing})", status.run)),
            // Every run of the plan would be refused alike: stop at the first.
            RunState::Refused { reason } => {
                return Err(SubmitError::Refused {
                    run: status.run,
                    reason,
                })
            }
            RunState::Running | RunState::Unknown => {
                pending.insert(status.run, i);
                continue;
            }
        }
        done += 1;
        last_progress = Instant::now();
        if progress && (done % 10 == 0 || done == runs.len()) {
            eprintln!(
                "  {done}/{} sessions recorded ({:.1} s)",
                runs.len(),
                t0.elapsed().as_secs_f64()
            );
        }
    }
    if !gaps.is_empty() {
        return Err(SubmitError::Gaps(gaps.len(), gaps.join("; ")));
    }
    Ok(runs
        .iter()
        .cloned()
        .zip(results)
        .filter_map(|(s, m)| m.map(|m| (s, m)))
        .collect())
}

/// Sends a strategy change to one run, or to every run of a condition.
pub async fn set_strategy(
    bus: &Bus,
    target: StrategyTarget,
    strategy: tutelage_schemas::PluginSpec,
) -> Result<(), SubmitError> {
    let (key, run) = match &target {
        StrategyTarget::Run(r) => {
            // A change for a run that is not playing would be heard by nobody.
            let why = match bus.run_status(r, Duration::from_secs(2)).await? {
                RunState::Running => None,
                RunState::Unknown => Some("no recorder on the bus knows it".to_owned()),
                RunState::Complete { .. } => Some("it is over and recorded".to_owned()),
                RunState::Gap { missing } => Some(format!("it is over, with a gap: {missing}")),
                RunState::Refused { reason } => Some(format!("the recorder refused it: {reason}")),
            };
            if let Some(why) = why {
                return Err(SubmitError::NotPlaying {
                    run: r.clone(),
                    why,
                });
            }
            (keys::run(r, Topic::Control), r.clone())
        }
        StrategyTarget::Condition {
            experiment,
            condition,
        } => (
            keys::condition_control(experiment, condition),
            RunId::new(format!("{experiment}.{condition}"))
                .map_err(|e| SubmitError::BadName(e.0))?,
        ),
    };
    let msg = ControlMsg {
        run,
        seq: 1,
        control: Control::SetStrategy { strategy },
    };
    bus.put(&key, &msg)?;
    Ok(())
}

pub enum StrategyTarget {
    Run(RunId),
    Condition {
        experiment: String,
        condition: String,
    },
}
