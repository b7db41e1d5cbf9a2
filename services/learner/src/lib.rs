//! The learner: plugins that learn from a teacher's feedback, inside one shared shell.
//!
//! [`agent`] holds the plugin interface and the shell every learner shares ([`Learner`]: step
//! order, end of training, the step boundary of a strategy change, the decision's record);
//! [`registry`] maps names to learners and tells which strategies each understands.
//! [`qlearning`] is Algorithm 1's Q-learner, with its value function ([`qtable`]), its feedback
//! strategies ([`strategy`]: the symmetric baseline, UNDO, refine) and credit assignment for
//! real-time feedback ([`credit`]); [`goal`] is Leonardo's goal-hypothesis learner over the
//! hypothesis set of [`hypothesis`]. [`tamer`], [`coach`] and [`sabl`] learn from the
//! teacher's feedback alone, with what they share in [`feedback_learners`]. [`session`] is a run's session protocol around
//! the shell (pacing, early observations, duplicates, deadlines as data), driven alike by the
//! learner service and by the in-memory runner on its virtual clock.

pub mod agent;
pub mod coach;
pub mod credit;
pub mod feedback_learners;
pub mod goal;
pub mod hypothesis;
pub mod lockstep;
pub mod qlearning;
pub mod qtable;
pub mod registry;
pub mod sabl;
pub mod session;
pub mod strategy;
pub mod tamer;

pub use agent::{Agent, Inbound, Learned, Learner, LearnerError};
pub use credit::{make_credit, Assigned, CreditAssignment, Crediting, CREDIT_RULES};
pub use lockstep::{LockstepClock, LOCKSTEP_PACE_US};
pub use qtable::{QParams, QTable, Update};
pub use registry::{
    check_learner, check_strategy, check_strategy_for_any, make_agent, register, strategies_for,
    Registered, LEARNERS,
};
pub use session::{LearnerSession, Output, Refused};
pub use strategy::{make_strategy, Choice, Cycle, FeedbackStrategy, STRATEGIES};
