//! The orchestration's decisions, with no I/O inside: which attempt of which run plays on which
//! instances, and what to do when a player or a recorder dies, a run stalls, an abort goes
//! unanswered or a file says a run was cut short ([`submission`]); a study's seats: when a
//! participant's run starts, when they have left or their time is up, what to do when a player
//! of their run dies and how their session is carried on or given back ([`seats`]); and the
//! control messages
//! that start, carry on and end an attempt, which every way of starting a run (the submitter,
//! the study's gateway, the benchmarks) builds here ([`start`], [`resume`], [`abort`]).
//!
//! Like quinn-proto's connection, [`submission::Submission`] is driven from outside: the
//! adapter hands it what happened (`handle_*`, with the time) and takes what it decided
//! (`poll_transmit`, `poll_note`, `poll_timeout`). So every fault policy is a unit test on a
//! virtual clock, and the adapter (`tutelage`'s `submit.rs`) only moves bytes.

pub mod seats;
pub mod submission;

use tutelage_schemas::{Assignment, Control, ControlMsg, RunId, RunSpec, Service};

/// The control message that starts attempt `attempt` of `spec` on the instances `instance_of`
/// names (a person's run is given to no simulated teacher).
pub fn start(
    spec: &RunSpec,
    seq: u64,
    attempt: u32,
    instance_of: impl Fn(Service) -> String,
) -> ControlMsg {
    let assignment = Assignment {
        attempt,
        environment: instance_of(Service::Environment),
        learner: instance_of(Service::Learner),
        teacher: if spec.taught_by_a_person() {
            tutelage_schemas::spec::HUMAN.to_owned()
        } else {
            instance_of(Service::Teacher)
        },
        recorder: instance_of(Service::Recorder),
        resume: None,
    };
    ControlMsg {
        run: spec.run.clone(),
        seq,
        control: Control::Start {
            spec: spec.clone(),
            assignment,
        },
    }
}

/// The control message that starts attempt `attempt` of a person's session carried on from an
/// earlier attempt by fresh instances (`resume`: what its learner took, `docs/protocol.md`).
pub fn resume(
    spec: &RunSpec,
    seq: u64,
    attempt: u32,
    resume: tutelage_schemas::Resume,
    instance_of: impl Fn(Service) -> String,
) -> ControlMsg {
    let mut msg = start(spec, seq, attempt, instance_of);
    if let Control::Start { assignment, .. } = &mut msg.control {
        assignment.resume = Some(Box::new(resume));
    }
    msg
}

/// The control message that ends attempt `attempt` of `run`.
pub fn abort(run: &RunId, seq: u64, attempt: u32, reason: String, abandoned: bool) -> ControlMsg {
    ControlMsg {
        run: run.clone(),
        seq,
        control: Control::Abort {
            attempt,
            reason,
            abandoned,
        },
    }
}
