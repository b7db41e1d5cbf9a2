//! Environment plugins by name: the one place that turns an experiment file's
//! `environment = "kitchen"` into a model.

use crate::kitchen::Kitchen;
use crate::model::Model;
use std::sync::Arc;
use tutelage_schemas::spec::{ParamError, PluginSpec};

/// The names the registry knows.
pub const MODELS: &[&str] = &["kitchen", "workspace"];

pub fn make_model(spec: &PluginSpec) -> Result<Arc<dyn Model>, ParamError> {
    match spec.name.as_str() {
        "kitchen" => Ok(Arc::new(Kitchen::from_params(&spec.params)?)),
        "workspace" => Ok(Arc::new(crate::workspace::Workspace::from_params(
            &spec.params,
        )?)),
        other => Err(ParamError::UnknownPlugin {
            kind: "environment",
            name: other.to_owned(),
            known: MODELS.join(", "),
        }),
    }
}
