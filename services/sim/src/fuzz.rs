//! Mutation fuzzing of the codec and of every core's message handler.
//!
//! The corpus is the wire bytes of a real session's messages (observations, feedback,
//! decisions, strategy changes, its `Start`, a log batch). Each execution takes one, mutates it
//! (bits flipped, bytes set to boundary values, cut short, a varint length blown up to 2^40,
//! pieces of two messages spliced), decodes it as every kind of message, and hands whatever
//! decodes and validates to the core that would receive it — the learner's session, the
//! teacher's and the environment's cores, the recorder's — with the run id set to the core's,
//! so that hostile content reaches the handlers instead of being turned away by the run check.
//! Nothing may panic or allocate beyond the codec's limit. `cargo test` runs a bounded number of
//! executions; `tutelage bench fuzz` runs as many as asked and prints the figures.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tutelage_environment::EnvironmentCore;
use tutelage_learner::LearnerSession;
use tutelage_recorder::RecorderCore;
use tutelage_schemas::codec::{self, Format};
use tutelage_schemas::spec::PluginSpec;
use tutelage_schemas::{
    Assignment, Control, ControlMsg, Decision, LogBatch, Logged, Observation, Ready, RunSpec,
    RunStatus, Service, SessionProtocol,
};
use tutelage_teacher::TeacherCore;

/// What a fuzzing run did.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Stats {
    pub executions: u64,
    /// Mutated payloads that decoded as at least one kind of message.
    pub decoded: u64,
    /// Decoded messages handed to a core.
    pub handled: u64,
}

/// The session the corpus comes from, and the cores the mutants are handed to.
fn spec() -> RunSpec {
    let mut spec = RunSpec::lone(
        "fuzz.undo.t000.r0",
        PluginSpec::named("kitchen"),
        PluginSpec::named("q-learning"),
        PluginSpec::named("undo"),
        PluginSpec::named("oracle"),
    );
    spec.seed = 5;
    spec.protocol = SessionProtocol {
        max_training_actions: 60,
        max_test_actions: 10,
        ..Default::default()
    };
    spec
}

/// The wire bytes of a short session's messages, a `Start`, a `Ready` and a log batch.
fn corpus(spec: &RunSpec) -> Vec<Vec<u8>> {
    let msgs = crate::runner::messages(spec).expect("the fuzzing session plays");
    let mut out: Vec<Vec<u8>> = msgs.iter().map(codec::encode_logged).collect();
    let assignment = Assignment {
        attempt: 1,
        environment: "e".into(),
        learner: "l".into(),
        teacher: "t".into(),
        recorder: "r".into(),
        resume: None,
    };
    out.push(codec::encode(&ControlMsg {
        run: spec.run.clone(),
        seq: 1,
        control: Control::Start {
            spec: spec.clone(),
            assignment,
        },
    }));
    out.push(codec::encode(&Ready {
        run: spec.run.clone(),
        attempt: 1,
        service: Service::Learner,
        instance: "l".into(),
    }));
    out.push(codec::encode(&LogBatch {
        run: spec.run.clone(),
        attempt: 1,
        service: Service::Environment,
        instance: "e".into(),
        entries: msgs.iter().take(8).map(|m| (1, m.clone())).collect(),
        last: None,
    }));
    out
}

/// One mutation of `bytes` (with `other` for splices).
fn mutate(rng: &mut ChaCha8Rng, bytes: &[u8], other: &[u8]) -> Vec<u8> {
    let mut v = bytes.to_vec();
    for _ in 0..rng.gen_range(1..=4) {
        if v.is_empty() {
            v.push(rng.gen());
            continue;
        }
        let at = rng.gen_range(0..v.len());
        match rng.gen_range(0..6) {
            0 => v[at] ^= 1 << rng.gen_range(0..8),
            1 => v[at] = [0, 1, 0x7f, 0x80, 0xfb, 0xfc, 0xfd, 0xfe, 0xff][rng.gen_range(0..9)],
            2 => v.truncate(at),
            // bincode's varint marker for a u64, then 2^40: a claimed length of a terabyte.
            3 => {
                let tail = v.split_off(at);
                v.extend_from_slice(&[0xfd, 0, 0, 0, 0, 0, 1, 0, 0]);
                v.extend_from_slice(&tail[tail.len().min(1)..]);
            }
            4 => {
                let from = rng.gen_range(0..other.len().max(1));
                v.truncate(at);
                v.extend_from_slice(&other[from.min(other.len())..]);
            }
            _ => v.insert(at, rng.gen()),
        }
    }
    v
}

/// The cores one execution may reach, rebuilt now and then so that a mutant's effect on a
/// core's state is explored for a while and then starts afresh.
struct Cores {
    spec: RunSpec,
    learner: LearnerSession,
    teacher: TeacherCore,
    environment: EnvironmentCore,
    recorder: RecorderCore,
}

impl Cores {
    fn new(spec: &RunSpec) -> Cores {
        let mut recorder = RecorderCore::new();
        recorder
            .start(spec, None, 0)
            .expect("the recorder takes the spec");
        let mut environment = EnvironmentCore::new(spec).expect("the spec is valid");
        for s in spec.participants() {
            let _ = environment.handle_ready(*s);
        }
        Cores {
            spec: spec.clone(),
            learner: LearnerSession::new(spec).expect("the spec is valid"),
            teacher: TeacherCore::new(spec).expect("the spec is valid"),
            environment,
            recorder,
        }
    }

    /// Hands `bytes`, decoded as each kind of message it passes as, to its cores; how many
    /// kinds it passed as.
    fn take(&mut self, bytes: &[u8], now_us: u64) -> u64 {
        let run = self.spec.run.clone();
        let mut handled = 0;
        if let Ok(mut o) = codec::decode::<Observation>(bytes) {
            o.run = run.clone();
            let _ = self.teacher.on_observation(&o).ok();
            let _ = self.recorder.observation(&o, now_us);
            let _ = self.learner.handle_observation(o, now_us);
            handled += 1;
        }
        if let Ok(mut f) = codec::decode_feedback(bytes, Format::Bincode) {
            f.run = run.clone();
            let _ = self.recorder.feedback(&f, now_us);
            let _ = self.learner.handle_feedback(f, now_us);
            handled += 1;
        }
        if let Ok(mut d) = codec::decode::<Decision>(bytes) {
            d.run = run.clone();
            let _ = self.environment.on_decision(&d);
            let _ = self.recorder.decision(&d);
            handled += 1;
        }
        if let Ok(b) = codec::decode::<LogBatch>(bytes) {
            for (at, m) in &b.entries {
                let mut m = m.clone();
                set_run(&mut m, &run);
                let _ = self.recorder.logged(&m, *at);
            }
            handled += 1;
        }
        if let Ok(c) = codec::decode::<ControlMsg>(bytes) {
            if let Control::Start { spec, .. } = &c.control {
                // A hostile spec must be refused by the plugins, never crash them.
                let _ = EnvironmentCore::new(spec);
                let _ = LearnerSession::new(spec);
                let _ = TeacherCore::new(spec);
                let _ = RecorderCore::new().start(spec, None, now_us);
            }
            handled += 1;
        }
        for ok in [
            codec::decode::<Ready>(bytes).is_ok(),
            codec::decode::<RunStatus>(bytes).is_ok(),
        ] {
            handled += u64::from(ok);
        }
        if codec::decode_feedback(bytes, Format::Json).is_ok() {
            handled += 1;
        }
        self.learner.handle_timeout(now_us);
        while self.learner.poll_output().is_some() {}
        let _ = self.recorder.poll(now_us);
        handled
    }
}

fn set_run(m: &mut Logged, run: &tutelage_schemas::RunId) {
    match m {
        Logged::Observation(o) => o.run = run.clone(),
        Logged::Feedback(f) => f.run = run.clone(),
        Logged::Decision(d) => d.run = run.clone(),
        Logged::StrategyChanged(c) => c.run = run.clone(),
        Logged::Failed(f) => f.run = run.clone(),
    }
}

/// Runs `executions` mutations from `seed`. Panics (as a test fails) if any input makes the
/// codec or a core panic.
pub fn run(executions: u64, seed: u64) -> Stats {
    let spec = spec();
    let corpus = corpus(&spec);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut cores = Cores::new(&spec);
    let mut stats = Stats::default();
    for i in 0..executions {
        if i % 2_000 == 0 {
            cores = Cores::new(&spec);
        }
        let a = &corpus[rng.gen_range(0..corpus.len())];
        let b = &corpus[rng.gen_range(0..corpus.len())];
        let bytes = mutate(&mut rng, a, b);
        let handled = cores.take(&bytes, i * 1_000);
        stats.executions += 1;
        stats.decoded += u64::from(handled > 0);
        stats.handled += handled;
    }
    stats
}

#[cfg(test)]
mod tests {
    /// A bounded fuzzing run in every `cargo test` (the 1 M-execution run is
    /// `tutelage bench fuzz`): no mutant of a real session's messages makes the codec or a core
    /// panic, and enough of them decode that the cores are really exercised.
    #[test]
    fn no_mutated_message_crashes_the_codec_or_a_core() {
        let stats = super::run(40_000, 1);
        assert_eq!(stats.executions, 40_000);
        assert!(
            stats.decoded > 2_000,
            "too few mutants decode to exercise the cores: {stats:?}"
        );
    }
}
