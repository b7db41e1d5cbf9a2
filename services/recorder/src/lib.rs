//! The recorder: every run's messages folded into rows, and the rows kept in SQLite.
//!
//! [`assemble`] turns a run's messages, in whatever order they arrive, into step rows and
//! feedback events, and knows when a run is complete (every publisher's sequence gap-free).
//! [`measures`] computes the paper's per-session measures from step rows (the SQL views
//! compute the same from the database).

pub mod assemble;
pub mod measures;

pub use assemble::{FeedbackRow, RunRecord, StepRow};
pub use measures::Measures;
