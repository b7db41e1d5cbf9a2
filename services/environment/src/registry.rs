//! Environment plugins by name: the one place that turns an experiment file's
//! `environment = "kitchen"` into a model.
//!
//! The native worlds are listed here. A world whose code lives outside this crate (the
//! Gymnasium environments, which need an embedded Python) is [`register`]ed by the binary at
//! start, so this crate stays free of Python and every caller of [`make_model`] — the plan's
//! checks, the services, the in-memory runner — finds it the same way.

use crate::kitchen::Kitchen;
use crate::model::Model;
use std::sync::Arc;
use tutelage_schemas::spec::{Added, ParamError, PluginSpec};

/// The names of the native worlds.
pub const MODELS: &[&str] = &["kitchen", "workspace"];

/// Makes a registered world from its experiment file's `[environment]` table.
pub type Factory = fn(&PluginSpec) -> Result<Arc<dyn Model>, ParamError>;

static REGISTERED: Added<Factory> = Added::new();

/// Adds a world made outside this crate; registering a name again replaces its factory.
pub fn register(name: &'static str, factory: Factory) {
    REGISTERED.add(name, factory);
}

pub fn make_model(spec: &PluginSpec) -> Result<Arc<dyn Model>, ParamError> {
    match spec.name.as_str() {
        "kitchen" => Ok(Arc::new(Kitchen::from_params(&spec.params)?)),
        "workspace" => Ok(Arc::new(crate::workspace::Workspace::from_params(
            &spec.params,
        )?)),
        other => match REGISTERED.get(other) {
            Some(factory) => factory(spec),
            None => Err(ParamError::UnknownPlugin {
                kind: "environment",
                name: other.to_owned(),
                known: MODELS
                    .iter()
                    .copied()
                    .chain(REGISTERED.names())
                    .collect::<Vec<_>>()
                    .join(", "),
            }),
        },
    }
}
