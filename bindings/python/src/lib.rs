//! `tutelage._native`: the wire format and the key expressions for Python clients, from
//! `tutelage-schemas` itself, so that nothing of either is written again in Python (a client
//! such as `deploy/python/teacher.py` decodes an observation and encodes its feedback through
//! here). Messages cross as JSON text, which the package's Python part turns into dicts.

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use tutelage_schemas::codec::{self, Format};
use tutelage_schemas::keys::{self, Topic};
use tutelage_schemas::{
    ControlMsg, Decision, Feedback, FeedbackSource, LogBatch, Observation, RunId, RunStatus,
};

fn refused(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn json<T: serde::Serialize>(msg: &T) -> PyResult<String> {
    serde_json::to_string(msg).map_err(refused)
}

/// Decodes (and validates) a binary message of `kind` — `observation`, `feedback`,
/// `decision`, `control`, `run_status`, `log_batch` — into JSON text.
#[pyfunction]
fn decode(kind: &str, payload: &[u8]) -> PyResult<String> {
    match kind {
        "observation" => json(&codec::decode::<Observation>(payload).map_err(refused)?),
        "feedback" => json(&codec::decode_feedback(payload, Format::Bincode).map_err(refused)?),
        "decision" => json(&codec::decode::<Decision>(payload).map_err(refused)?),
        "control" => json(&codec::decode::<ControlMsg>(payload).map_err(refused)?),
        "run_status" => json(&codec::decode::<RunStatus>(payload).map_err(refused)?),
        "log_batch" => json(&codec::decode::<LogBatch>(payload).map_err(refused)?),
        other => Err(PyValueError::new_err(format!(
            "unknown kind of message {other:?} (known: observation, feedback, decision, control, run_status, log_batch)"
        ))),
    }
}

/// A person's feedback in the wire format, validated as the learner will validate it.
#[pyfunction]
#[pyo3(signature = (run, seq, step, reward=None, guidance=None, end_training=false, sent_at_us=0))]
fn encode_feedback(
    py: Python<'_>,
    run: &str,
    seq: u64,
    step: u64,
    reward: Option<f64>,
    guidance: Option<u8>,
    end_training: bool,
    sent_at_us: u64,
) -> PyResult<Py<PyBytes>> {
    let f = Feedback {
        run: RunId::new(run).map_err(refused)?,
        seq,
        step,
        reward,
        guidance: guidance.map(tutelage_schemas::ObjectId),
        end_training,
        source: FeedbackSource::Human,
        sent_at_us,
        delay_us: None,
    };
    let bytes = codec::encode(&f);
    // What goes out is what a receiver accepts: checked by the same decoder.
    codec::decode_feedback(&bytes, Format::Bincode).map_err(refused)?;
    Ok(PyBytes::new(py, &bytes).unbind())
}

/// The key a person's feedback for `run` is published on (only the study's gateway and the
/// run's remote-teacher user may publish there).
#[pyfunction]
fn person_key(run: &str) -> PyResult<String> {
    Ok(keys::run(&RunId::new(run).map_err(refused)?, Topic::Person))
}

/// The key expression of every observation of `run` (from whichever environment instance).
#[pyfunction]
fn observation_keys(run: &str) -> PyResult<String> {
    Ok(keys::run(&RunId::new(run).map_err(refused)?, Topic::Obs))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("WIRE_VERSION", codec::WIRE_VERSION)?;
    m.add_function(wrap_pyfunction!(decode, m)?)?;
    m.add_function(wrap_pyfunction!(encode_feedback, m)?)?;
    m.add_function(wrap_pyfunction!(person_key, m)?)?;
    m.add_function(wrap_pyfunction!(observation_keys, m)?)?;
    Ok(())
}
