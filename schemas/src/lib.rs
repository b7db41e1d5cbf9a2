//! The one vocabulary every Tutelage service speaks.
//!
//! Services never share memory, only messages: this crate holds those messages
//! ([`message`]), the identifiers inside them ([`ids`]), plugin specifications ([`spec`]),
//! the key expressions they travel on ([`keys`]), the wire codec ([`codec`]) and the
//! validation every inbound message passes ([`validate`]). Keeping them in one crate is what
//! lets the same core run behind an in-memory bus or behind Zenoh.

pub mod codec;
pub mod experiment;
pub mod ids;
pub mod keys;
pub mod message;
pub mod seed;
pub mod spec;
pub mod validate;

pub use ids::{ActionId, ObjectId, RunId, Service, StateIndex};
pub use message::*;
pub use spec::{Pacing, Params, PluginSpec, RunSpec, SessionProtocol};
