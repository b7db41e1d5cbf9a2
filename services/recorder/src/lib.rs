//! The recorder's core: every run's messages folded into rows, with no database inside.
//!
//! [`assemble`] turns a run's messages, in whatever order they arrive, into step rows and
//! feedback events, and knows when a run is complete (every publisher's sequence gap-free).
//! [`measures`] computes the paper's per-session measures from a record (the SQL views
//! compute the same from the database). [`core`] decides what to write and when a run is
//! complete. The crate `tutelage-store` writes the rows to SQLite.

pub mod assemble;
pub mod core;
pub mod measures;

pub use crate::core::{RecorderCore, Row, StartError};
pub use assemble::{FeedbackRow, RunRecord, StepRow};
pub use measures::measures;
