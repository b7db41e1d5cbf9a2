//! Teachers: simulated teacher models, and the core that answers observations with feedback.
//!
//! [`oracle`] holds what a simulated teacher knows about a world (distances to the goal and to
//! disaster, computed once per world by breadth-first search). [`model`] is the oracle teacher
//! with the human-like distortions the study observed (silence, errors, a positive bias,
//! strong negatives, guidance about objects). [`population`] draws many such teachers under a
//! seed. [`published`] holds the simulated teachers of later papers (Griffith et al.'s oracle,
//! Loftin et al.'s SABL trainer, a COACH-style policy-dependent teacher). [`workspace`] is the teacher of Leo's workspace. [`registry`] maps names to models
//! (the [`teacher::TeacherModel`] trait, in its own file) and draws an experiment's population of a model;
//! [`TeacherCore`] speaks the bus messages.

pub mod core;
pub mod model;
pub mod oracle;
pub mod population;
pub mod published;
pub mod registry;
pub mod teacher;
pub mod workspace;

pub use crate::core::TeacherCore;
pub use model::{Oracle, OracleTeacher, TeacherParams};
pub use population::Population;
pub use registry::{make_teacher, population, register, Registered, TEACHERS};
pub use teacher::{Reply, TeacherModel};
