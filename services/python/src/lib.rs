//! Python plugins inside the Rust services.
//!
//! The binary embeds CPython (pyo3) so that a world written in Python runs in the same
//! cores, adapters and processes as the native ones: the environment service steps it, the
//! teacher and the recorder read its description, and `simulate` plays it in memory; a
//! learner written in Python ([`learner`]) lives inside the native learner's shell the same
//! way. What is Python stays behind the crate's Rust types ([`gymnasium::GymModel`] is a
//! `tutelage_environment::Model`, [`learner::PyLearner`] a `tutelage_learner::Agent`), so
//! nothing else in the workspace knows about Python.
//!
//! [`register`] adds the Python worlds and learners to their registries; the binary calls it once
//! at start. The interpreter is started on first use, with the project's virtual environment
//! on its path ([`interpreter`]).

pub mod gymnasium;
pub mod interpreter;
pub mod learner;

/// Adds the Python worlds (`gymnasium`) to the environment registry and the Python learners
/// (`python`) to the learner registry.
pub fn register() {
    tutelage_environment::register(gymnasium::NAME, gymnasium::make_model);
    tutelage_learner::register(learner::registered());
}
