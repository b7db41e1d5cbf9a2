//! The `tutelage` binary's library: the command line, experiment planning, the in-memory
//! runner and the reports. The service cores live in their own crates; this crate wires
//! them together.

pub mod bench;
pub mod bus;
pub mod cli;
pub mod compare;
pub mod export;
pub mod gateway;
pub mod plot;
pub mod record;
pub mod report;
pub mod serve;
pub mod stats;
pub mod submit;
pub mod up;

pub use tutelage_schemas::spec::HUMAN;
