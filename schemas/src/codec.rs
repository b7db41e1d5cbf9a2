//! The wire format: one version byte, then the message in bincode (serde).
//!
//! Service-to-service messages are always bincode. Feedback from outside clients (a browser
//! gateway, a Python script) may also be JSON; the two are told apart by the sample's Zenoh
//! encoding (`application/octet-stream` or `application/json`), which adapters pass as
//! [`Format`]. Every decode goes through [`decode`], which also validates ([`crate::validate`]).

use crate::ids::{ObjectId, RunId};
use crate::message::{Feedback, FeedbackSource};
use crate::validate::{Invalid, Validate};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// The version of the binary wire format. A message with another version is refused.
pub const WIRE_VERSION: u8 = 7;

/// The largest payload any service accepts.
pub const MAX_PAYLOAD: usize = 256 * 1024;

/// How a payload is encoded, from the sample's Zenoh encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Bincode,
    Json,
}

/// Bincode's standard configuration, with a limit on what a decode may claim: a length prefix
/// larger than the payload limit is refused before anything is allocated (without it, ten
/// bytes claiming a terabyte-long string abort the process).
fn config() -> bincode::config::Configuration<
    bincode::config::LittleEndian,
    bincode::config::Varint,
    bincode::config::Limit<MAX_PAYLOAD>,
> {
    bincode::config::standard().with_limit::<MAX_PAYLOAD>()
}

/// Encodes a message: the version byte, then bincode.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    // Sized for a step's message, so that encoding one does not reallocate.
    let mut out = Vec::with_capacity(256);
    out.push(WIRE_VERSION);
    bincode::serde::encode_into_std_write(msg, &mut out, config())
        .expect("writing to a Vec cannot fail");
    out
}

/// Encodes a logged message as it goes on its own key (the inner message, not the enum).
pub fn encode_logged(m: &crate::message::Logged) -> Vec<u8> {
    use crate::message::Logged;
    match m {
        Logged::Observation(m) => encode(m),
        Logged::Feedback(m) => encode(m),
        Logged::Decision(m) => encode(m),
        Logged::StrategyChanged(m) => encode(m),
        Logged::Failed(m) => encode(m),
    }
}

/// Decodes and validates a binary message.
pub fn decode<T: DeserializeOwned + Validate>(bytes: &[u8]) -> Result<T, Invalid> {
    if bytes.len() > MAX_PAYLOAD {
        return Err(Invalid::TooLarge {
            what: "payload",
            len: bytes.len(),
            max: MAX_PAYLOAD,
        });
    }
    let (&version, body) = bytes.split_first().ok_or(Invalid::Empty)?;
    if version != WIRE_VERSION {
        return Err(Invalid::WireVersion {
            got: version,
            expected: WIRE_VERSION,
        });
    }
    let (msg, used): (T, usize) = bincode::serde::decode_from_slice(body, config())
        .map_err(|e| Invalid::Malformed(e.to_string()))?;
    if used != body.len() {
        return Err(Invalid::Malformed(format!(
            "{} trailing bytes",
            body.len() - used
        )));
    }
    msg.validate()?;
    Ok(msg)
}

/// Feedback as outside clients send it in JSON. Only `run` and `seq` are required:
/// `{"run": "table1.undo.t000.r0", "seq": 1, "reward": 0.5}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JsonFeedback {
    pub run: RunId,
    /// The client's own sequence number, from 1.
    pub seq: u64,
    /// The last observation step the client had seen (0 if none).
    #[serde(default)]
    pub step: u64,
    #[serde(default)]
    pub reward: Option<f64>,
    /// An object id (see `docs/protocol.md` for the kitchen's).
    #[serde(default)]
    pub guidance: Option<u8>,
    #[serde(default)]
    pub end_training: bool,
    #[serde(default)]
    pub sent_at_us: u64,
}

impl From<JsonFeedback> for Feedback {
    fn from(j: JsonFeedback) -> Feedback {
        Feedback {
            run: j.run,
            seq: j.seq,
            step: j.step,
            reward: j.reward,
            guidance: j.guidance.map(ObjectId),
            end_training: j.end_training,
            source: FeedbackSource::Human,
            sent_at_us: j.sent_at_us,
            delay_us: None,
        }
    }
}

/// Decodes feedback in either format (JSON feedback is always from a person).
pub fn decode_feedback(bytes: &[u8], format: Format) -> Result<Feedback, Invalid> {
    match format {
        Format::Bincode => decode(bytes),
        Format::Json => {
            if bytes.len() > MAX_PAYLOAD {
                return Err(Invalid::TooLarge {
                    what: "payload",
                    len: bytes.len(),
                    max: MAX_PAYLOAD,
                });
            }
            let j: JsonFeedback =
                serde_json::from_slice(bytes).map_err(|e| Invalid::Malformed(e.to_string()))?;
            let f = Feedback::from(j);
            f.validate()?;
            Ok(f)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::validate::Invalid;

    fn feedback(reward: Option<f64>) -> Feedback {
        Feedback {
            run: RunId::new("r1").unwrap(),
            seq: 3,
            step: 4,
            reward,
            guidance: None,
            end_training: false,
            source: FeedbackSource::Simulated,
            sent_at_us: 0,
            delay_us: None,
        }
    }

    #[test]
    fn round_trip() {
        let f = feedback(Some(0.5));
        assert_eq!(decode::<Feedback>(&encode(&f)).unwrap(), f);
    }

    #[test]
    fn bad_bytes_are_refused_with_a_reason() {
        assert_eq!(decode::<Feedback>(&[]), Err(Invalid::Empty));
        let mut v = encode(&feedback(None));
        v[0] = 9;
        assert_eq!(
            decode::<Feedback>(&v),
            Err(Invalid::WireVersion {
                got: 9,
                expected: WIRE_VERSION
            })
        );
        assert!(matches!(
            decode::<Feedback>(&[WIRE_VERSION, 0xff, 0xff, 0xff]),
            Err(Invalid::Malformed(_))
        ));
        let mut v = encode(&feedback(None));
        v.push(0);
        assert!(matches!(decode::<Feedback>(&v), Err(Invalid::Malformed(_))));
        assert!(matches!(
            decode::<Feedback>(&encode(&feedback(Some(f64::NAN)))),
            Err(Invalid::Reward(_))
        ));
        assert!(matches!(
            decode::<Feedback>(&encode(&feedback(Some(1.5)))),
            Err(Invalid::Reward(_))
        ));
        assert!(matches!(
            decode::<Feedback>(&vec![1; MAX_PAYLOAD + 1]),
            Err(Invalid::TooLarge { .. })
        ));
    }

    #[test]
    fn a_length_prefix_larger_than_the_payload_is_refused_without_allocating_it() {
        // The version byte, bincode's marker of a u64 length, then 2^40, 2^63 and u64::MAX:
        // a run id that claims to be that long. Each once aborted the process.
        for len in [1u64 << 40, 1u64 << 63, u64::MAX, MAX_PAYLOAD as u64 + 1] {
            let mut v = vec![WIRE_VERSION, 0xfd];
            v.extend_from_slice(&len.to_le_bytes());
            assert!(
                matches!(decode::<Feedback>(&v), Err(Invalid::Malformed(_))),
                "length {len}"
            );
            assert!(matches!(
                decode::<crate::message::LogBatch>(&v),
                Err(Invalid::Malformed(_))
            ));
        }
        // A claimed count of elements is refused the same way (a log batch's entries).
        let batch = crate::message::LogBatch {
            run: RunId::new("r1").unwrap(),
            attempt: 1,
            service: crate::ids::Service::Teacher,
            instance: "i".into(),
            entries: Vec::new(),
            last: None,
        };
        let good = encode(&batch);
        assert!(decode::<crate::message::LogBatch>(&good).is_ok());
        let (count, last) = (good.len() - 2, good.len() - 1);
        assert_eq!((good[count], good[last]), (0, 0));
        for n in [1u64 << 40, 1u64 << 63] {
            let mut v = good[..count].to_vec();
            v.push(0xfd);
            v.extend_from_slice(&n.to_le_bytes());
            v.push(0);
            assert!(matches!(
                decode::<crate::message::LogBatch>(&v),
                Err(Invalid::Malformed(_))
            ));
        }
    }

    #[test]
    fn json_feedback() {
        let f = decode_feedback(
            br#"{"run":"r1","seq":2,"reward":-0.5,"guidance":3}"#,
            Format::Json,
        )
        .unwrap();
        assert_eq!(
            (f.reward, f.guidance, f.source),
            (Some(-0.5), Some(ObjectId(3)), FeedbackSource::Human)
        );
        assert!(decode_feedback(br#"{"run":"r1","seq":2,"reward":2}"#, Format::Json).is_err());
        assert!(decode_feedback(br#"{"run":"a/b","seq":2}"#, Format::Json).is_err());
        assert!(decode_feedback(br#"{"run":"r1","seq":2,"rewrd":1}"#, Format::Json).is_err());
    }
}
