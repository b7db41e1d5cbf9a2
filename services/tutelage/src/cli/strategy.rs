//! `tutelage strategy set`: a running learner's feedback strategy, changed at its next step.

use super::bus_args::HubArgs;
use super::{close, runtime, Execute};
use crate::submit::{self, StrategyTarget};
use anyhow::{Context, Result};
use std::time::Duration;
use tutelage_schemas::{PluginSpec, RunId};

/// Change the feedback strategy of running learners.
#[derive(clap::Args)]
pub struct Strategy {
    #[command(subcommand)]
    what: What,
}

#[derive(clap::Subcommand)]
enum What {
    /// `tutelage strategy set --run R undo`, or `--experiment E --condition C undo`: the change
    /// takes effect at the run's next decision and keeps its value function.
    Set {
        #[arg(long, conflicts_with_all = ["experiment", "condition"])]
        run: Option<String>,
        #[arg(long, requires = "condition")]
        experiment: Option<String>,
        #[arg(long, requires = "experiment")]
        condition: Option<String>,
        strategy: String,
        /// The strategy is a Python learner's own (its class names it): sent without the
        /// native learners' check; the learner checks it, and its log says if it refused.
        #[arg(long)]
        python: bool,
        /// A strategy parameter, name=value (repeatable).
        #[arg(long = "param", value_parser = parse_param)]
        params: Vec<(String, f64)>,
        #[command(flatten)]
        hub: HubArgs,
    },
}

pub(super) fn parse_param(s: &str) -> Result<(String, f64), String> {
    let (k, v) = s.split_once('=').ok_or("expected name=value")?;
    Ok((k.to_owned(), v.parse().map_err(|e| format!("{v}: {e}"))?))
}

impl Execute for Strategy {
    fn execute(self) -> Result<()> {
        let What::Set {
            run,
            experiment,
            condition,
            strategy,
            python,
            params,
            hub,
        } = self.what;
        let mut spec = PluginSpec::named(&strategy);
        for (k, v) in params {
            spec = spec.with(&k, v);
        }
        if !python {
            tutelage_learner::check_strategy_for_any(&spec).context(
                "the strategy is refused (a Python learner's own strategy: add --python)",
            )?;
        }
        let target = match (run, experiment, condition) {
            (Some(r), _, _) => StrategyTarget::Run(RunId::new(r)?),
            (None, Some(experiment), Some(condition)) => StrategyTarget::Condition {
                experiment,
                condition,
            },
            _ => anyhow::bail!("name a run (--run) or a condition (--experiment and --condition)"),
        };
        runtime()?.block_on(async move {
            let bus = hub.open("cli").await?;
            submit::wait_for_instances(&bus, Duration::from_secs(10)).await?;
            submit::set_strategy(&bus, target, spec).await?;
            // Give the message time to leave before the session closes.
            tokio::time::sleep(Duration::from_millis(300)).await;
            close(&bus.session).await?;
            eprintln!("tutelage: strategy change sent");
            Ok(())
        })
    }
}
