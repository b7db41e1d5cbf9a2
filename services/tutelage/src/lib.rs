//! The `tutelage` binary's library: the command line, experiment planning, the in-memory
//! runner and the reports. The service cores live in their own crates; this crate wires
//! them together.

pub mod bench;
pub mod cli;
pub mod gateway;
pub mod process;
pub mod record;
pub mod serve;
pub mod submit;
pub mod up;

pub use tutelage_schemas::spec::HUMAN;
