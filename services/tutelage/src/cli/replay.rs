//! `tutelage replay`: a recorded session's feedback fed to a learner with another
//! interpretation, along the recorded trajectory, and that learner tested on its own
//! (`tutelage_sim::replay` says what this can and cannot show).

use super::analysis::open_existing;
use super::strategy::parse_param;
use super::{runtime, Execute};
use anyhow::{Context, Result};
use std::path::PathBuf;
use tutelage_schemas::spec::{Params, PluginSpec, SessionProtocol};
use tutelage_schemas::{ActionId, FeedbackSource, ObjectId, Outcome, Pacing, RunSpec, StateIndex};
use tutelage_sim::replay::{replay, RecordedFeedback, RecordedStep};

/// Replay a recorded session's feedback into a learner with another interpretation (TAMER's
/// LogTrainer), then test that learner; the database is only read.
#[derive(clap::Args)]
pub struct Replay {
    /// The recorded run (a complete one, taught by a person or a simulated teacher).
    run: String,
    #[arg(long, default_value = "tutelage.db")]
    db: PathBuf,
    /// The learner to replay into (default: the recorded run's).
    #[arg(long)]
    learner: Option<String>,
    /// A learner parameter, name=value (repeatable).
    #[arg(long = "learner-param", value_parser = parse_param)]
    learner_params: Vec<(String, f64)>,
    /// Its strategy (default: the recorded one for the same learner, else the learner's own).
    #[arg(long)]
    strategy: Option<String>,
    /// A strategy parameter, name=value (repeatable).
    #[arg(long = "param", value_parser = parse_param)]
    params: Vec<(String, f64)>,
}

fn plugin(name: String, json: &str) -> Result<PluginSpec> {
    let params: Params =
        serde_json::from_str(json).with_context(|| format!("the parameters of {name}: {json}"))?;
    Ok(PluginSpec { name, params })
}

impl Execute for Replay {
    fn execute(self) -> Result<()> {
        runtime()?.block_on(async {
            let mut db = open_existing(&self.db).await?;
            let head = tutelage_store::run_head(&mut db, &self.run)
                .await?
                .with_context(|| format!("{} has no run {}", self.db.display(), self.run))?;
            let status = &head.status;
            anyhow::ensure!(
                status == "complete",
                "run {} is {status}: only a complete session is replayed",
                self.run
            );
            let test = format!(
                "{}/{}",
                head.test_success.unwrap_or(0),
                head.test_actions.unwrap_or(0)
            );
            let (learner, learner_p) = (head.learner.clone(), head.learner_params.as_str());
            let (strategy, strategy_p) = (head.strategy.clone(), head.strategy_params.as_str());
            let recorded_learner = learner.clone();
            let learner_name = self.learner.clone().unwrap_or(learner);
            let mut learner_spec = if learner_name == recorded_learner {
                plugin(learner_name.clone(), learner_p)?
            } else {
                PluginSpec::named(&learner_name)
            };
            for (k, v) in &self.learner_params {
                learner_spec.params.0.insert(k.clone(), (*v).into());
            }
            let mut strategy_spec = match &self.strategy {
                Some(s) => PluginSpec::named(s),
                None if learner_name == recorded_learner => plugin(strategy.clone(), strategy_p)?,
                None => PluginSpec::named(
                    tutelage_learner::strategies_for(&learner_name)?
                        .first()
                        .copied()
                        .unwrap_or("symmetric"),
                ),
            };
            for (k, v) in &self.params {
                strategy_spec.params.0.insert(k.clone(), (*v).into());
            }
            let spec = RunSpec {
                seed: head.seed as u64,
                // The recorded pacing and credit rule: a learner that credits by time does so
                // on the clock the run had (the lockstep clock, or the recorded arrivals).
                protocol: SessionProtocol {
                    max_test_actions: head.max_test_actions as u32,
                    pacing: match (head.pacing.as_str(), head.wait_ms) {
                        ("realtime", Some(w)) => Pacing::RealTime { wait_ms: w as u32 },
                        _ => Pacing::Lockstep,
                    },
                    credit: plugin(head.credit_rule.clone(), &head.credit_params)?,
                    ..SessionProtocol::default()
                },
                ..RunSpec::lone(
                    "replay",
                    plugin(head.environment.clone(), &head.environment_params)?,
                    learner_spec.clone(),
                    strategy_spec.clone(),
                    PluginSpec::named("replay"),
                )
            };
            let mut steps = Vec::new();
            for r in tutelage_store::steps(&mut db, &self.run).await? {
                let Some(action) = r.action.filter(|_| r.phase == "training") else {
                    continue;
                };
                let next = r.next_state.with_context(|| {
                    format!("step {} of {} has no next state", r.step, self.run)
                })?;
                steps.push(RecordedStep {
                    step: r.step as u64,
                    state: StateIndex(r.state as u32),
                    action: ActionId(action as u16),
                    next_state: StateIndex(next as u32),
                    outcome: match r.outcome.as_deref() {
                        Some("goal") => Outcome::Goal,
                        Some("disaster") => Outcome::Disaster,
                        Some("truncated") => Outcome::Truncated,
                        _ => Outcome::Continue,
                    },
                    env_reward: r.env_reward.unwrap_or(0.0),
                    decided_us: r.decided_us as u64,
                });
            }
            let feedback: Vec<RecordedFeedback> = tutelage_store::teaching(&mut db, &self.run)
                .await?
                .into_iter()
                .map(|f| RecordedFeedback {
                    source: if f.source == "human" {
                        FeedbackSource::Human
                    } else {
                        FeedbackSource::Simulated
                    },
                    seq: f.seq as u64,
                    step: f.shown.unwrap_or(0) as u64,
                    reward: f.reward,
                    guidance: f.guidance.map(|g| ObjectId(g as u8)),
                    received_us: f.received_us as u64,
                    delay_us: f.delay_us.map(|d| d as u64),
                    credited_step: f.credited_step.map(|c| c as u64),
                })
                .collect();
            let r = replay(&spec, &steps, &feedback)
                .with_context(|| format!("replaying {} into {learner_name}", self.run))?;
            println!(
                "{}: {} training actions and {} rewards replayed into {} ({})",
                self.run, r.steps, r.rewards, learner_name, strategy_spec.name
            );
            println!(
                "  test: recorded learner ({recorded_learner}, {strategy}) {test} (baked/actions); replayed learner {}/{}",
                u8::from(r.test_success),
                r.test_actions
            );
            println!(
                "  The replayed learner took the recorded actions, not its own: the teacher reacted to the recorded agent."
            );
            Ok(())
        })
    }
}
