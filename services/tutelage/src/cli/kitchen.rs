//! `tutelage kitchen stats`: the facts of Sophie's Kitchen, computed from the model.

use super::Execute;
use anyhow::{Context, Result};
use tutelage_environment::graph::StateGraph;
use tutelage_environment::kitchen::Kitchen as Model;
use tutelage_environment::Model as _;
use tutelage_schemas::Outcome;

/// Facts about Sophie's Kitchen.
#[derive(clap::Args)]
pub struct Kitchen {
    #[command(subcommand)]
    what: What,
}

#[derive(clap::Subcommand)]
enum What {
    /// State counts, actions per state, and the shortest successful sequence.
    Stats,
}

impl Execute for Kitchen {
    fn execute(self) -> Result<()> {
        let What::Stats = self.what;
        let k = Model::default();
        let g = StateGraph::explore(&k);
        let counts: Vec<usize> = g.states.iter().map(|s| k.available(*s).len()).collect();
        let path = g
            .shortest_path(Outcome::Goal)
            .context("the goal is unreachable")?;
        println!("Sophie's Kitchen");
        println!("  state variables: agent location (3), flour (4), eggs (4), bowl (4), spoon (4), tray (4),");
        println!("                   bowl contents (5), tray contents (3)");
        println!(
            "  product of the variables' domains:          {}",
            k.state_space()
        );
        println!(
            "  reachable from the initial state (BFS):     {} non-terminal states",
            g.states.len()
        );
        println!(
            "  terminal states reached by one more action: {} goal, {} disaster",
            g.terminal_states(Outcome::Goal),
            g.terminal_states(Outcome::Disaster)
        );
        println!(
            "  actions per reachable state:                {} to {}",
            counts.iter().min().unwrap(),
            counts.iter().max().unwrap()
        );
        println!(
            "  shortest successful sequence:               {} actions",
            path.len()
        );
        for (i, a) in path.iter().enumerate() {
            println!("    {:>2}. {}", i + 1, k.action_name(*a));
        }
        Ok(())
    }
}
