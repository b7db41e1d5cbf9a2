//! Python plugins inside the Rust services.
//!
//! The binary embeds CPython (pyo3) so that a world written in Python runs in the same
//! cores, adapters and processes as the native ones: the environment service steps it, the
//! teacher and the recorder read its description, and `simulate` plays it in memory. A learner
//! ([`learner`]) or a simulated teacher ([`teacher`]) written in Python lives inside the native
//! learner's shell or the teacher's core the same way, made from a lab's class ([`class`]).
//! What is Python stays behind the crate's Rust types ([`gymnasium::GymModel`] is a
//! `tutelage_environment::Model`, [`learner::PyLearner`] a `tutelage_learner::Agent`,
//! [`teacher::PyTeacher`] a `tutelage_teacher::TeacherModel`), so nothing else in the
//! workspace knows about Python.
//!
//! [`register`] adds the Python worlds, learners and teachers to their registries; the binary
//! calls it once at start. The interpreter is started on first use, with the project's virtual environment
//! on its path ([`interpreter`]).

pub mod class;
pub mod gymnasium;
pub mod interpreter;
pub mod learner;
pub mod teacher;

/// Adds the Python worlds (`gymnasium`) to the environment registry, and the Python learners
/// and teachers (`python`) to theirs.
pub fn register() {
    tutelage_environment::register(gymnasium::NAME, gymnasium::make_model);
    tutelage_learner::register(learner::registered());
    tutelage_teacher::register(teacher::registered());
}
