//! The learner: a tabular Q-learner whose response to feedback is a pluggable strategy.
//!
//! [`QTable`] is the value function and its two action-selection rules (the softmax of
//! Algorithm 1, line 5, and the greedy policy of the test). [`strategy`] holds the feedback
//! strategies (the symmetric baseline, UNDO) behind one trait and a registry by name.
//! [`LearnerCore`] turns observations and feedback into decisions, with no bus inside.

pub mod core;
pub mod credit;
pub mod goal;
pub mod hypothesis;
pub mod qtable;
pub mod strategy;

pub use crate::core::{make_agent, Agent, Inbound, LearnerCore, LearnerError};
pub use credit::{make_credit, CreditAssignment, CREDIT_RULES};
pub use qtable::{QParams, QTable, Update};
pub use strategy::{make_strategy, Choice, Cycle, FeedbackStrategy, STRATEGIES};
