//! The analysis: what the record says, read from the SQLite views and printed, drawn or
//! exported.
//!
//! [`stats`] holds the tests (Welch's t, Cohen's d, Mann–Whitney U) and the one mean and
//! standard deviation; [`compare`] is Table I for any experiment; [`summary`] the per-condition
//! lines printed after a run; [`plot`] the SVG figures; [`export`] the CSV files. It reads
//! only the views of `migrations/0002_views.sql` and the tables they name, and writes nothing
//! to the database.

pub mod compare;
pub mod export;
pub mod plot;
pub mod stats;
pub mod summary;
