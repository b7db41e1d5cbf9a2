//! The recorder's core: messages in, rows to write out, with no database inside.
//!
//! It keeps each run's [`RunRecord`] while the run is live, hands the writer every step row as
//! soon as it is final (so the database follows the run closely), and decides when a run is
//! complete: the session finished, every publisher's sequence is gap-free and every service
//! said its log of the run has ended. A finished session with a gap is reported as such after
//! a grace period, never marked complete.

use crate::assemble::{FeedbackRow, RunRecord, Seen, StepRow, SEQ_WINDOW};
use crate::measures::measures;
use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use tutelage_environment::{make_model, Model};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::spec::ParamError;
use tutelage_schemas::{
    Credit, Decision, Feedback, Logged, Observation, Outcome, Phase, RunId, RunSpec, RunState,
    RunStatus, Service, StrategyChanged,
};

/// How long a finished session may wait for stragglers before a gap is reported: its last
/// messages, and the end of every log. A run is never completed without them (a service paused
/// for a while sends its tail when it resumes; one that died sent it nowhere).
pub const GAP_GRACE_US: u64 = 10_000_000;

/// How long after the session finished a run that is not whole asks the services again for
/// what they kept of its log ([`RecorderCore::overdue`]).
pub const ASK_AGAIN_US: u64 = 2_000_000;

/// One row for the store to write.
#[derive(Debug, Clone, PartialEq)]
pub enum Row {
    Experiment {
        name: String,
        /// The plan's fingerprint ([`RunSpec::plan`]).
        plan: String,
        /// The experiment's baseline condition ([`RunSpec::baseline`]).
        baseline: String,
        at_us: u64,
    },
    Run {
        spec: RunSpec,
        /// The attempt this row starts ([`tutelage_schemas::Assignment::attempt`]): a higher
        /// attempt than the database holds replaces the earlier attempt's rows.
        attempt: u32,
        /// Which instance of each service plays it (`None` in memory).
        assignment: Option<tutelage_schemas::Assignment>,
        /// The task's goal in words, for worlds whose goal is a parameter.
        goal: Option<String>,
        started_us: u64,
    },
    Step {
        run: RunId,
        step: StepRow,
        action_name: Option<String>,
    },
    Episode {
        run: RunId,
        episode: u32,
        phase: Phase,
        outcome: String,
        first_step: u64,
        last_step: u64,
        actions: u64,
    },
    Feedback {
        run: RunId,
        feedback: FeedbackRow,
        received_us: u64,
    },
    Credit {
        run: RunId,
        credit: Credit,
        credited_at: u64,
    },
    StrategyChange {
        run: RunId,
        change: StrategyChanged,
        received_us: u64,
    },
    Finished {
        run: RunId,
        attempt: u32,
        state: RunState,
        finished_us: u64,
    },
    Rejected {
        key: String,
        reason: String,
        received_us: u64,
    },
}

struct Live {
    attempt: u32,
    record: RunRecord,
    model: Arc<dyn Model>,
    /// Steps `0..written` are handed to the store.
    written: u64,
    finished_seen_us: Option<u64>,
    gap_reported: bool,
    /// The services whose log of this run has not ended yet: a message may still come.
    logs_open: HashSet<Service>,
    /// How many messages each service whose log ended says it published.
    tails: HashMap<Service, u64>,
    /// The services were asked again for their kept logs of this run ([`RecorderCore::overdue`]).
    asked_again: bool,
    /// Messages delivered more than once (a recovery, a replay), taken once.
    duplicates: u64,
}

pub struct RecorderCore {
    live: HashMap<RunId, Live>,
    done: HashMap<RunId, RunStatus>,
    /// Runs finished here whose rows the store has not yet confirmed committed: still
    /// `running` to whoever asks (so "complete" always means "in the database").
    uncommitted: HashSet<RunId>,
    /// Each experiment's plan, as the database holds it ([`RecorderCore::know_experiment`]) or
    /// as its first run brought it.
    experiments: HashMap<String, String>,
}

/// Why a run is not recorded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StartError {
    #[error(transparent)]
    Param(#[from] ParamError),
    #[error(
        "the experiment {name:?} in this database was run from another plan (fingerprint \
         {recorded}, this run's {offered}): give the changed experiment a name of its own \
         (`name = ...` in its file), use another database, or run it with `tutelage experiment \
         --replace` to remove the old one; nothing was written"
    )]
    OtherPlan {
        name: String,
        recorded: String,
        offered: String,
    },
}

impl Default for RecorderCore {
    fn default() -> Self {
        Self::new()
    }
}

impl RecorderCore {
    pub fn new() -> Self {
        RecorderCore {
            live: HashMap::new(),
            done: HashMap::new(),
            uncommitted: HashSet::new(),
            experiments: HashMap::new(),
        }
    }

    pub fn is_live(&self, run: &RunId) -> bool {
        self.live.contains_key(run)
    }

    /// Whether this recorder has the run, live or done.
    pub fn knows(&self, run: &RunId) -> bool {
        self.live.contains_key(run) || self.done.contains_key(run)
    }

    pub fn live_runs(&self) -> usize {
        self.live.len()
    }

    /// An experiment the database already holds, with the plan it was run from (empty for one
    /// recorded before plans were: any plan is accepted for it).
    pub fn know_experiment(&mut self, name: &str, plan: &str) {
        self.experiments.insert(name.to_owned(), plan.to_owned());
    }

    /// Starts recording a run, or refuses it (nothing is written): its experiment's name is
    /// bound to another plan.
    pub fn start(
        &mut self,
        spec: &RunSpec,
        assignment: Option<&tutelage_schemas::Assignment>,
        now_us: u64,
    ) -> Result<Vec<Row>, StartError> {
        let model = make_model(&spec.environment)?;
        let attempt = assignment.map_or(1, |a| a.attempt);
        let mut rows = Vec::new();
        match self.experiments.get(&spec.experiment) {
            Some(plan) if !plan.is_empty() && *plan != spec.plan => {
                let e = StartError::OtherPlan {
                    name: spec.experiment.clone(),
                    recorded: plan.clone(),
                    offered: spec.plan.clone(),
                };
                // Whoever asks about the run hears why it is not recorded.
                self.done.insert(
                    spec.run.clone(),
                    RunStatus {
                        run: spec.run.clone(),
                        attempt,
                        state: RunState::Refused {
                            reason: e.to_string(),
                        },
                        steps: 0,
                    },
                );
                return Err(e);
            }
            Some(_) => {}
            None => {
                self.experiments
                    .insert(spec.experiment.clone(), spec.plan.clone());
                rows.push(Row::Experiment {
                    name: spec.experiment.clone(),
                    plan: spec.plan.clone(),
                    baseline: spec.baseline.clone(),
                    at_us: now_us,
                });
            }
        }
        rows.push(Row::Run {
            spec: spec.clone(),
            attempt,
            assignment: assignment.cloned(),
            goal: model.goal_description(),
            started_us: now_us,
        });
        self.done.remove(&spec.run);
        self.live.insert(
            spec.run.clone(),
            Live {
                attempt,
                record: RunRecord::default(),
                model,
                written: 0,
                finished_seen_us: None,
                gap_reported: false,
                logs_open: HashSet::new(),
                tails: HashMap::new(),
                asked_again: false,
                duplicates: 0,
            },
        );
        Ok(rows)
    }

    /// The run is complete only once each of `services` has ended its log
    /// ([`RecorderCore::log_ended`]) and every message it says it published is in.
    pub fn expect_logs(&mut self, run: &RunId, services: &[Service]) {
        if let Some(live) = self.live.get_mut(run) {
            live.logs_open = services.iter().copied().collect();
        }
    }

    /// `service` will send nothing more about `run`, and it published `published` messages of
    /// its own numbering.
    pub fn log_ended(&mut self, run: &RunId, service: Service, published: u64) {
        if let Some(live) = self.live.get_mut(run) {
            live.logs_open.remove(&service);
            let top = live.tails.entry(service).or_default();
            *top = (*top).max(published);
        }
    }

    /// The runs whose session finished [`ASK_AGAIN_US`] ago and that are not whole yet, each
    /// once, with their attempt: the adapter asks the services again for their kept logs.
    pub fn overdue(&mut self, now_us: u64) -> Vec<(RunId, u32)> {
        let mut out = Vec::new();
        for (run, live) in self.live.iter_mut() {
            let late = live
                .finished_seen_us
                .is_some_and(|t| now_us.saturating_sub(t) > ASK_AGAIN_US);
            if late && !live.asked_again {
                live.asked_again = true;
                out.push((run.clone(), live.attempt));
            }
        }
        out
    }

    /// A message from a service's log (or the in-memory runner), received at `at_us`: the
    /// rows it completes.
    pub fn logged(&mut self, m: &Logged, at_us: u64) -> Vec<Row> {
        match m {
            Logged::Observation(o) => self.observation(o, at_us),
            Logged::Decision(d) => self.decision(d),
            Logged::Feedback(f) => self.feedback(f, at_us),
            Logged::StrategyChanged(c) => self.strategy_changed(c, at_us),
            Logged::Failed(_) => {
                // The attempt ends at the next poll, `aborted` with the reason.
                if let Some(live) = self.live.get_mut(m.run()) {
                    live.record.logged(m);
                }
                Vec::new()
            }
        }
    }

    pub fn observation(&mut self, o: &Observation, now_us: u64) -> Vec<Row> {
        let live = match Self::take_in(&mut self.live, &o.run, Topic::Obs, o.seq, now_us, |r| {
            r.observation(o)
        }) {
            Ok(live) => live,
            Err(rows) => return rows,
        };
        if live.record.finished.is_some() && live.finished_seen_us.is_none() {
            live.finished_seen_us = Some(now_us);
        }
        Self::ready_steps(&o.run, live)
    }

    pub fn decision(&mut self, d: &Decision) -> Vec<Row> {
        let live = match Self::take_in(&mut self.live, &d.run, Topic::Decision, d.seq, 0, |r| {
            r.decision(d)
        }) {
            Ok(live) => live,
            Err(rows) => return rows,
        };
        let mut rows: Vec<Row> = d
            .credits
            .iter()
            .map(|c| Row::Credit {
                run: d.run.clone(),
                credit: *c,
                credited_at: d.step,
            })
            .collect();
        rows.extend(Self::ready_steps(&d.run, live));
        rows
    }

    pub fn feedback(&mut self, f: &Feedback, now_us: u64) -> Vec<Row> {
        let live = match Self::take_in(
            &mut self.live,
            &f.run,
            Topic::Feedback,
            f.seq,
            now_us,
            |r| r.feedback(f),
        ) {
            Ok(live) => live,
            Err(rows) => return rows,
        };
        let row = live.record.feedback.last().expect("just pushed").clone();
        vec![Row::Feedback {
            run: f.run.clone(),
            feedback: row,
            received_us: now_us,
        }]
    }

    pub fn strategy_changed(&mut self, s: &StrategyChanged, now_us: u64) -> Vec<Row> {
        if let Err(rows) = Self::take_in(&mut self.live, &s.run, Topic::Event, s.seq, now_us, |r| {
            r.strategy_changed(s)
        }) {
            return rows;
        }
        vec![Row::StrategyChange {
            run: s.run.clone(),
            change: s.clone(),
            received_us: now_us,
        }]
    }

    /// A message of `run` taken into its record (`take`): the run's live state when the message
    /// is new; else what it yields — nothing for a run not recorded here, [`Self::not_new`]'s
    /// rows for one the record did not take.
    fn take_in<'a>(
        live: &'a mut HashMap<RunId, Live>,
        run: &RunId,
        topic: Topic,
        seq: u64,
        now_us: u64,
        take: impl FnOnce(&mut RunRecord) -> Seen,
    ) -> Result<&'a mut Live, Vec<Row>> {
        let Some(live) = live.get_mut(run) else {
            return Err(Vec::new());
        };
        let seen = take(&mut live.record);
        match Self::not_new(live, seen, run, topic, seq, now_us) {
            Some(rows) => Err(rows),
            None => Ok(live),
        }
    }

    /// The rows for a message the record did not take: none for a duplicate (counted), a
    /// `Rejected` row for a sequence number out of the window. `None` for a new message.
    fn not_new(
        live: &mut Live,
        seen: Seen,
        run: &RunId,
        topic: Topic,
        seq: u64,
        now_us: u64,
    ) -> Option<Vec<Row>> {
        match seen {
            Seen::New => None,
            Seen::Again => {
                live.duplicates += 1;
                Some(Vec::new())
            }
            Seen::Contested => Some(vec![Row::Rejected {
                key: keys::run(run, topic),
                reason: format!(
                    "sequence number {seq} came again saying something else (times aside): one of the two is forged or corrupt; the first was kept and the run cannot be complete"
                ),
                received_us: now_us,
            }]),
            Seen::OutOfWindow => Some(vec![Row::Rejected {
                key: keys::run(run, topic),
                reason: format!(
                    "sequence number {seq} is out of its publisher's window (0, or more than {SEQ_WINDOW} beyond the next expected): a forged or corrupt message, not recorded"
                ),
                received_us: now_us,
            }]),
        }
    }

    fn ready_steps(run: &RunId, live: &mut Live) -> Vec<Row> {
        let upto = live.record.final_prefix(live.written);
        if upto <= live.written {
            return Vec::new();
        }
        let rows = Self::step_rows(run, live, live.written, upto);
        live.written = upto;
        rows
    }

    fn step_rows(run: &RunId, live: &Live, from: u64, to: u64) -> Vec<Row> {
        live.record
            .steps_in(from, to)
            .into_iter()
            .map(|step| Row::Step {
                run: run.clone(),
                action_name: step.action.map(|a| live.model.action_name(a)),
                step,
            })
            .collect()
    }

    /// Completes the runs that can be completed and reports gaps; returns the rows to write
    /// and the statuses to announce.
    pub fn poll(&mut self, now_us: u64) -> (Vec<Row>, Vec<RunStatus>) {
        let mut out = Polled {
            rows: Vec::new(),
            statuses: Vec::new(),
            now_us,
        };
        let mut completed = Vec::new();
        for (run, live) in self.live.iter_mut() {
            if let Some(reason) = &live.record.failed {
                // A player's plugin failed: the attempt ends here, its rows so far kept (as
                // for any aborted attempt, they are part of no comparison).
                let state = RunState::Aborted {
                    reason: reason.clone(),
                };
                out.end(run, live.attempt, state, live.written);
                completed.push(run.clone());
                continue;
            }
            let graced = live
                .finished_seen_us
                .is_some_and(|t| now_us.saturating_sub(t) > GAP_GRACE_US);
            // The cheap tests first: a run is polled after every drain of the inbound messages.
            if live.logs_open.is_empty() && tails_in(live) && live.record.is_complete() {
                if live.duplicates > 0 {
                    tracing::info!(run = %run, duplicates = live.duplicates, "messages delivered more than once were taken once");
                }
                let last = live
                    .record
                    .final_step()
                    .expect("complete runs are finished");
                out.rows
                    .extend(Self::step_rows(run, live, live.written, last));
                live.written = last;
                out.rows.extend(episodes(run, &live.record));
                let m = measures(&live.record).expect("complete runs are finished");
                let state = RunState::Complete { measures: m };
                out.end(run, live.attempt, state, last);
                completed.push(run.clone());
            } else if !live.gap_reported && graced {
                live.gap_reported = true;
                let state = RunState::Gap {
                    missing: missing(live),
                };
                out.end(run, live.attempt, state, live.written);
            }
        }
        for run in completed {
            self.live.remove(&run);
        }
        for s in &out.statuses {
            self.done.insert(s.run.clone(), s.clone());
            self.uncommitted.insert(s.run.clone());
        }
        (out.rows, out.statuses)
    }

    /// The attempt of `run` being recorded here, if it is live.
    pub fn attempt(&self, run: &RunId) -> Option<u32> {
        self.live.get(run).map(|l| l.attempt)
    }

    /// A run found recorded for good in the file (by an earlier recorder): its state is what
    /// whoever asks about it hears.
    pub fn recorded(&mut self, status: RunStatus) {
        if !self.live.contains_key(&status.run) {
            self.done.insert(status.run.clone(), status);
        }
    }

    /// Ends attempt `attempt` of a run before its session finished, as the submitter asks: the
    /// row that says so (if any) and the status that answers the request, which the submitter
    /// waits for before it plays the run again. A live attempt ends `aborted` (the rows already
    /// written stay; a retry's `Run` row replaces them). An attempt that ended here first (the
    /// session finished, say, while its player died) keeps its state, which is the answer once
    /// committed (`None` until then: the writer announces it). An attempt this recorder does not
    /// know is answered `aborted` too, so that the submitter never waits for nobody.
    pub fn abort(
        &mut self,
        run: &RunId,
        attempt: u32,
        reason: &str,
        abandoned: bool,
        now_us: u64,
    ) -> (Option<Row>, Option<RunStatus>) {
        if let Some(done) = self.done.get(run).filter(|d| d.attempt == attempt) {
            let answer = (!self.uncommitted.contains(run)).then(|| done.clone());
            return (None, answer);
        }
        let reason = reason.to_owned();
        let state = if abandoned {
            RunState::Abandoned { reason }
        } else {
            RunState::Aborted { reason }
        };
        let written = match self.live.get(run) {
            Some(l) if l.attempt == attempt => l.written,
            // Not this attempt's recorder (another attempt is recorded here): the answer only.
            Some(_) => {
                let status = RunStatus {
                    run: run.clone(),
                    attempt,
                    state,
                    steps: 0,
                };
                return (None, Some(status));
            }
            None => 0,
        };
        self.live.remove(run);
        let status = RunStatus {
            run: run.clone(),
            attempt,
            state: state.clone(),
            steps: written,
        };
        self.done.insert(run.clone(), status.clone());
        self.uncommitted.insert(run.clone());
        let row = Row::Finished {
            run: run.clone(),
            attempt,
            state,
            finished_us: now_us,
        };
        (Some(row), Some(status))
    }

    /// The store has committed everything up to and including `run`'s final status.
    pub fn committed(&mut self, run: &RunId) {
        self.uncommitted.remove(run);
    }

    /// What this recorder knows of `run`: a finished run is `running` until its rows are
    /// committed ([`Self::committed`]).
    pub fn status(&self, run: &RunId) -> RunStatus {
        if let Some(s) = self.done.get(run) {
            if self.uncommitted.contains(run) {
                return RunStatus {
                    run: run.clone(),
                    attempt: s.attempt,
                    state: RunState::Running,
                    steps: s.steps,
                };
            }
            return s.clone();
        }
        match self.live.get(run) {
            Some(l) => RunStatus {
                run: run.clone(),
                attempt: l.attempt,
                state: RunState::Running,
                steps: l.written,
            },
            None => RunStatus {
                run: run.clone(),
                attempt: 0,
                state: RunState::Unknown,
                steps: 0,
            },
        }
    }
}

/// Whether every message each ended log says its service published is in the record.
fn tails_in(live: &Live) -> bool {
    live.tails
        .iter()
        .all(|(service, n)| tracker(&live.record, *service).is_none_or(|t| t.is_exactly(*n)))
}

/// The sequence numbers of a service's own messages in a run's record.
fn tracker(record: &RunRecord, service: Service) -> Option<&crate::assemble::SeqTracker> {
    match service {
        Service::Environment => Some(&record.environment_seq),
        Service::Learner => Some(&record.learner_seq),
        Service::Teacher => Some(&record.teacher_seq),
        Service::Recorder | Service::Worker => None,
    }
}

/// What a finished run lacks, in words: the record's gaps, the logs that did not end, and the
/// last messages a log says were published that never came.
fn missing(live: &Live) -> String {
    let mut parts = Vec::new();
    if !live.record.is_complete() {
        parts.push(live.record.missing());
    }
    let mut open: Vec<&str> = live.logs_open.iter().map(|s| s.as_str()).collect();
    open.sort();
    if !open.is_empty() {
        parts.push(format!(
            "the {} log did not end within {} s of the session's end (its last messages may be missing)",
            open.join(" and "),
            GAP_GRACE_US / 1_000_000
        ));
    }
    let mut tails: Vec<(&Service, &u64)> = live.tails.iter().collect();
    tails.sort_by_key(|(s, _)| s.as_str());
    for (service, n) in tails {
        if let Some(t) = tracker(&live.record, *service).filter(|t| !t.is_exactly(*n)) {
            parts.push(format!(
                "the {} said it published {n} messages; {} arrived",
                service.as_str(),
                t.count()
            ));
        }
    }
    parts.join("; ")
}

/// The episodes of a finished session, from its steps.
fn episodes(run: &RunId, record: &RunRecord) -> Vec<Row> {
    let steps = record.steps();
    let mut rows = Vec::new();
    let mut i = 0;
    while i < steps.len() {
        let ep = steps[i].episode;
        let j = steps[i..]
            .iter()
            .position(|s| s.episode != ep)
            .map_or(steps.len(), |p| i + p);
        let last = &steps[j - 1];
        let outcome = match last.outcome {
            Some(Outcome::Goal) => "goal",
            Some(Outcome::Disaster) => "disaster",
            Some(Outcome::Truncated) => "truncated",
            _ => "ended",
        };
        rows.push(Row::Episode {
            run: run.clone(),
            episode: ep,
            phase: steps[i].phase,
            outcome: outcome.into(),
            first_step: steps[i].step,
            last_step: last.step,
            actions: steps[i..j].iter().filter(|s| s.action.is_some()).count() as u64,
        });
        i = j;
    }
    rows
}

/// What a [`RecorderCore::poll`] gives: the rows to write, and the statuses to announce once
/// they are committed.
struct Polled {
    rows: Vec<Row>,
    statuses: Vec<RunStatus>,
    now_us: u64,
}

impl Polled {
    /// How an attempt ends here: its final row (after its other rows), and the status
    /// announced once committed.
    fn end(&mut self, run: &RunId, attempt: u32, state: RunState, steps: u64) {
        self.rows.push(Row::Finished {
            run: run.clone(),
            attempt,
            state: state.clone(),
            finished_us: self.now_us,
        });
        self.statuses.push(RunStatus {
            run: run.clone(),
            attempt,
            state,
            steps,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    use tutelage_schemas::spec::{PluginSpec, SessionProtocol};

    /// A short session's messages, played in memory.
    fn session() -> (RunSpec, Vec<Logged>) {
        let named = PluginSpec::named;
        let mut spec = RunSpec::lone(
            "r",
            named("kitchen"),
            named("q-learning"),
            named("undo"),
            named("oracle"),
        );
        spec.seed = 3;
        spec.protocol = SessionProtocol {
            max_training_actions: 120,
            max_test_actions: 20,
            ..Default::default()
        };
        // The reference session of the in-memory runner, every message as it was published.
        let msgs = tutelage_sim::runner::messages(&spec).unwrap();
        (spec, msgs)
    }

    /// How many messages of its own `service` published among `msgs` (what its log's end says).
    fn published(msgs: &[Logged], service: Service) -> u64 {
        msgs.iter()
            .filter(|m| m.service() == service)
            .map(|m| m.seq())
            .max()
            .unwrap_or(0)
    }

    fn feed(core: &mut RecorderCore, msgs: &[Logged]) -> Vec<Row> {
        msgs.iter().flat_map(|m| core.logged(m, 1)).collect()
    }

    fn step_rows(rows: &[Row]) -> Vec<StepRow> {
        let mut v: Vec<StepRow> = rows
            .iter()
            .filter_map(|r| {
                if let Row::Step { step, .. } = r {
                    Some(step.clone())
                } else {
                    None
                }
            })
            .collect();
        v.sort_by_key(|s| s.step);
        v
    }

    #[test]
    fn arrival_order_does_not_change_the_rows_and_every_step_is_written_once() {
        let (spec, msgs) = session();
        let mut a = RecorderCore::new();
        a.start(&spec, None, 0).unwrap();
        let mut rows_a = feed(&mut a, &msgs);
        rows_a.extend(a.poll(10).0);
        let mut shuffled: Vec<&Logged> = msgs.iter().collect();
        shuffled.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(9));
        let mut b = RecorderCore::new();
        b.start(&spec, None, 0).unwrap();
        let mut rows_b = Vec::new();
        for m in shuffled {
            rows_b.extend(feed(&mut b, std::slice::from_ref(m)));
        }
        let (more, statuses) = b.poll(10);
        rows_b.extend(more);
        let (sa, sb) = (step_rows(&rows_a), step_rows(&rows_b));
        assert!(!sa.is_empty());
        assert_eq!(sa, sb);
        let mut steps: Vec<u64> = sb.iter().map(|s| s.step).collect();
        steps.dedup();
        assert_eq!(steps.len(), sb.len(), "a step was written twice");
        assert!(matches!(statuses[0].state, RunState::Complete { .. }));
    }

    #[test]
    fn a_missing_message_is_reported_as_a_gap_never_as_complete() {
        let (spec, mut msgs) = session();
        let i = msgs
            .iter()
            .position(|m| matches!(m, Logged::Decision(d) if d.step == 30))
            .unwrap();
        msgs.remove(i);
        let mut core = RecorderCore::new();
        core.start(&spec, None, 0).unwrap();
        feed(&mut core, &msgs);
        let (_, statuses) = core.poll(10);
        assert!(
            statuses.is_empty(),
            "not complete, and the grace period is not over"
        );
        let (rows, statuses) = core.poll(10 + GAP_GRACE_US + 1);
        let RunState::Gap { missing } = &statuses[0].state else {
            panic!("{:?}", statuses[0])
        };
        assert!(
            missing.contains("learner seq") && missing.contains("steps 30 (1 missing)"),
            "{missing}"
        );
        assert!(rows.iter().any(|r| matches!(
            r,
            Row::Finished {
                state: RunState::Gap { .. },
                ..
            }
        )));
        // Told as it is only once its rows are in the database.
        assert_eq!(core.status(&spec.run).state, RunState::Running);
        core.committed(&spec.run);
        assert!(matches!(core.status(&spec.run).state, RunState::Gap { .. }));
    }

    /// An abort is a request the recorder always answers: a live attempt ends aborted (with a
    /// row), an attempt that finished first keeps its state (answered once committed), one it
    /// does not know is answered aborted, so that the submitter never waits for nobody.
    #[test]
    fn an_abort_is_answered_with_how_the_attempt_ended() {
        let (spec, msgs) = session();
        let mut core = RecorderCore::new();
        core.start(&spec, None, 0).unwrap();
        feed(&mut core, &msgs[..10]);
        let (row, answer) = core.abort(&spec.run, 1, "the learner died", false, 5);
        assert!(matches!(
            row,
            Some(Row::Finished {
                state: RunState::Aborted { .. },
                attempt: 1,
                ..
            })
        ));
        assert!(matches!(answer.unwrap().state, RunState::Aborted { .. }));
        assert!(!core.is_live(&spec.run));

        // Finished before the abort came: complete, and said so once committed.
        let mut core = RecorderCore::new();
        core.start(&spec, None, 0).unwrap();
        feed(&mut core, &msgs);
        let (_, statuses) = core.poll(10);
        assert!(matches!(statuses[0].state, RunState::Complete { .. }));
        assert_eq!(
            core.abort(&spec.run, 1, "too late", false, 11),
            (None, None)
        );
        core.committed(&spec.run);
        let (row, answer) = core.abort(&spec.run, 1, "too late", false, 12);
        assert!(row.is_none());
        assert!(matches!(answer.unwrap().state, RunState::Complete { .. }));

        // Never heard of: answered aborted.
        let other = RunId::new("never.seen.t000.r0").unwrap();
        let (_, answer) = RecorderCore::new().abort(&other, 2, "gone", true, 1);
        let answer = answer.unwrap();
        assert_eq!(answer.attempt, 2);
        assert!(matches!(answer.state, RunState::Abandoned { .. }));
    }

    /// Every message delivered twice (a recovered run: the live batches and the services' kept
    /// logs) gives the same rows as once; a forged sequence number far ahead is refused with a
    /// `Rejected` row, and the run is still complete.
    #[test]
    fn duplicates_change_nothing_and_a_forged_far_sequence_number_is_refused() {
        let (spec, msgs) = session();
        let rows_of = |msgs: &[Logged]| {
            let mut core = RecorderCore::new();
            core.start(&spec, None, 0).unwrap();
            let mut rows = feed(&mut core, msgs);
            let (more, statuses) = core.poll(10);
            rows.extend(more);
            (rows, statuses)
        };
        let (once, _) = rows_of(&msgs);
        let twice: Vec<Logged> = msgs.iter().chain(&msgs).cloned().collect();
        let (rows, statuses) = rows_of(&twice);
        assert_eq!(rows, once, "a second delivery changed the rows");
        assert!(matches!(statuses[0].state, RunState::Complete { .. }));

        let mut forged = msgs.clone();
        let Some(Logged::Feedback(f)) = forged
            .iter()
            .find(|m| matches!(m, Logged::Feedback(_)))
            .cloned()
        else {
            panic!("no feedback")
        };
        forged.insert(
            3,
            Logged::Feedback(Feedback {
                seq: 900_001,
                reward: Some(1.0),
                ..f
            }),
        );
        let (rows, statuses) = rows_of(&forged);
        assert!(
            matches!(statuses[0].state, RunState::Complete { .. }),
            "{:?}",
            statuses[0]
        );
        let rejected: Vec<&Row> = rows
            .iter()
            .filter(|r| matches!(r, Row::Rejected { .. }))
            .collect();
        assert_eq!(rejected.len(), 1);
        let kept: Vec<&Row> = rows
            .iter()
            .filter(|r| !matches!(r, Row::Rejected { .. }))
            .collect();
        assert_eq!(
            kept,
            once.iter().collect::<Vec<_>>(),
            "the forged message reached the record"
        );
    }

    #[test]
    fn a_run_waits_for_every_expected_log_to_end() {
        let (spec, msgs) = session();
        let mut core = RecorderCore::new();
        core.start(&spec, None, 0).unwrap();
        core.expect_logs(&spec.run, &[Service::Environment, Service::Teacher]);
        let feedback_rows = |rows: &[Row]| {
            rows.iter()
                .filter(|r| matches!(r, Row::Feedback { .. }))
                .count()
        };
        // The teacher's last feedback is still on its way.
        let last_f = msgs
            .iter()
            .rposition(|m| matches!(m, Logged::Feedback(_)))
            .unwrap();
        let (early, late) = (&msgs[..last_f], &msgs[last_f..]);
        let mut rows = feed(&mut core, early);
        rows.extend(feed(&mut core, &late[1..]));
        let published = |service: Service| published(&msgs, service);
        core.log_ended(
            &spec.run,
            Service::Environment,
            published(Service::Environment),
        );
        let (more, statuses) = core.poll(10);
        rows.extend(more);
        assert!(
            statuses.is_empty(),
            "complete before the teacher's log ended"
        );
        rows.extend(feed(&mut core, &late[..1]));
        core.log_ended(&spec.run, Service::Teacher, published(Service::Teacher));
        let (more, statuses) = core.poll(20);
        rows.extend(more);
        assert!(matches!(statuses[0].state, RunState::Complete { .. }));
        let all = msgs
            .iter()
            .filter(|m| matches!(m, Logged::Feedback(_)))
            .count();
        assert_eq!(feedback_rows(&rows), all, "the late feedback was lost");
    }
    /// The tail of a log is part of the record: a run whose teacher's last messages never came
    /// is not complete, whether its log said how many it published (they are counted) or never
    /// ended at all (a paused or dead teacher); once the grace period is over it is a gap that
    /// says what is missing. Issue: the last 29 feedback rows missing from a run recorded
    /// `complete`.
    #[test]
    fn a_missing_tail_is_a_gap_never_complete() {
        let (spec, msgs) = session();
        let services = [Service::Environment, Service::Learner, Service::Teacher];
        let published = |service: Service| published(&msgs, service);
        let teacher_top = published(Service::Teacher);
        // Every message but the teacher's last three.
        let cut: Vec<Logged> = msgs
            .iter()
            .filter(|m| !(m.service() == Service::Teacher && m.seq() + 3 > teacher_top))
            .cloned()
            .collect();
        for ends in [true, false] {
            let mut core = RecorderCore::new();
            core.start(&spec, None, 0).unwrap();
            core.expect_logs(&spec.run, &services);
            feed(&mut core, &cut);
            for s in services {
                if ends || s != Service::Teacher {
                    core.log_ended(&spec.run, s, published(s));
                }
            }
            let (_, statuses) = core.poll(10);
            assert!(statuses.is_empty(), "complete without the teacher's tail");
            assert_eq!(core.overdue(10 + ASK_AGAIN_US + 1).len(), 1, "asked again");
            assert!(core.overdue(10 + ASK_AGAIN_US + 2).is_empty(), "once");
            let (_, statuses) = core.poll(10 + GAP_GRACE_US + 1);
            let RunState::Gap { missing } = &statuses[0].state else {
                panic!("{:?}", statuses[0])
            };
            if ends {
                assert!(
                    missing.contains(&format!("teacher said it published {teacher_top} messages")),
                    "{missing}"
                );
            } else {
                assert!(missing.contains("teacher log did not end"), "{missing}");
            }
        }
        // The tail comes late (the teacher resumed): complete, with every feedback row.
        let mut core = RecorderCore::new();
        core.start(&spec, None, 0).unwrap();
        core.expect_logs(&spec.run, &services);
        let mut rows = feed(&mut core, &cut);
        for s in services {
            core.log_ended(&spec.run, s, published(s));
        }
        assert!(core.poll(GAP_GRACE_US / 2).1.is_empty());
        rows.extend(feed(&mut core, &msgs));
        let (more, statuses) = core.poll(GAP_GRACE_US / 2 + 1);
        rows.extend(more);
        assert!(matches!(statuses[0].state, RunState::Complete { .. }));
        let feedback = rows
            .iter()
            .filter(|r| matches!(r, Row::Feedback { .. }))
            .count();
        assert_eq!(feedback as u64, teacher_top);
    }

    /// A feedback message the learner credited is part of the record: without it the run is a
    /// gap, even with no publisher's sequence broken (a person's reward the recorder never heard).
    #[test]
    fn feedback_the_learner_credited_must_be_in_the_record() {
        let (spec, msgs) = session();
        let credited = msgs
            .iter()
            .find_map(|m| match m {
                Logged::Decision(d) => d.credits.first().map(|c| c.feedback_seq),
                _ => None,
            })
            .expect("a credit");
        // The credited message and every later teacher message are gone: no gap in the
        // teacher's numbers that the record could see, only the learner's word.
        let cut: Vec<Logged> = msgs
            .iter()
            .filter(|m| !(matches!(m, Logged::Feedback(_)) && m.seq() >= credited))
            .cloned()
            .collect();
        let mut core = RecorderCore::new();
        core.start(&spec, None, 0).unwrap();
        feed(&mut core, &cut);
        assert!(
            core.poll(10).1.is_empty(),
            "complete without a credited reward"
        );
        let (_, statuses) = core.poll(10 + GAP_GRACE_US + 1);
        let RunState::Gap { missing } = &statuses[0].state else {
            panic!("{:?}", statuses[0])
        };
        assert!(
            missing.contains("the teacher's feedback the learner took"),
            "{missing}"
        );
    }
    /// A message that comes again under a sequence number already taken but says something
    /// else (a forged log batch that arrived first, a kept log answered by a forger) is never
    /// taken as a duplicate: it is refused with a `Rejected` row, the first is kept, and the run
    /// is a gap that says so. Issue: forged teacher batches rewrote every run's feedback, the
    /// real ones dropped as "delivered more than once", every run `complete`.
    #[test]
    fn a_second_message_under_a_taken_sequence_number_that_differs_makes_a_gap() {
        let (spec, msgs) = session();
        let forged: Vec<Logged> = msgs
            .iter()
            .filter_map(|m| match m {
                Logged::Feedback(f) => Some(Logged::Feedback(Feedback {
                    reward: Some(-1.0),
                    ..f.clone()
                })),
                _ => None,
            })
            .collect();
        let mut core = RecorderCore::new();
        core.start(&spec, None, 0).unwrap();
        let mut rows = feed(&mut core, &forged[..5]);
        rows.extend(feed(&mut core, &msgs));
        let refused = rows
            .iter()
            .filter(|r| matches!(r, Row::Rejected { reason, .. } if reason.contains("forged or corrupt")))
            .count();
        let differ = forged[..5]
            .iter()
            .zip(msgs.iter().filter(|m| matches!(m, Logged::Feedback(_))))
            .filter(|(f, m)| f != m)
            .count();
        assert!(differ > 0);
        assert_eq!(refused, differ, "each differing message is refused once");
        assert!(core.poll(10).1.is_empty(), "complete with forged feedback");
        let (_, statuses) = core.poll(10 + GAP_GRACE_US + 1);
        let RunState::Gap { missing } = &statuses[0].state else {
            panic!("{:?}", statuses[0])
        };
        assert!(missing.contains("said something else"), "{missing}");
    }
}
