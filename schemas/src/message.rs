//! The messages services exchange, one type per kind of message.
//!
//! Every message carries its run id and the publisher's sequence number for that run, so a
//! receiver can tell which run it belongs to and the recorder can prove a run gap-free.
//! A session is a chain: the environment publishes an [`Observation`]; in lockstep the teacher
//! answers every training observation with one [`Feedback`] (perhaps an explicit silence); the
//! learner answers with a [`Decision`]; the environment steps and publishes the next
//! observation, until one says the session is [`SessionStatus::Finished`].

use crate::ids::{ActionId, ObjectId, RunId, Service, StateIndex};
use crate::spec::{PluginSpec, RunSpec};
use serde::{Deserialize, Serialize};

/// Which part of the study's session an observation or a step belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Phase {
    /// The teacher gives feedback and the learner learns.
    Training,
    /// One episode on the greedy policy: no feedback, no learning. Its result is the score.
    Test,
}

impl Phase {
    /// Its name in the database and on the teaching page.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Training => "training",
            Phase::Test => "test",
        }
    }
}

/// How an action ended, from the environment's point of view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Outcome {
    /// The episode goes on.
    Continue,
    /// The task is done (the cake is in the oven): the episode ends as a success.
    Goal,
    /// A disaster: the episode ends as a failure and the world is reset.
    Disaster,
    /// The episode was cut short by a step limit (not a terminal state: learners bootstrap).
    Truncated,
}

impl Outcome {
    /// Whether the episode ended in a terminal state (Gymnasium's `terminated`).
    pub fn terminated(self) -> bool {
        matches!(self, Outcome::Goal | Outcome::Disaster)
    }
    /// Whether the episode ended, for whatever reason.
    pub fn ends_episode(self) -> bool {
        self != Outcome::Continue
    }
}

/// Who chose an action: the reason is recorded with every step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ChosenBy {
    /// The learner's own softmax over Q.
    Policy,
    /// The strategy's UNDO of the last action (Algorithm 1, line 3).
    Undo,
    /// A softmax restricted to the actions on the object the teacher pointed at.
    Guidance,
    /// The greedy policy of the test episode.
    Greedy,
}

impl ChosenBy {
    pub fn as_str(self) -> &'static str {
        match self {
            ChosenBy::Policy => "policy",
            ChosenBy::Undo => "undo",
            ChosenBy::Guidance => "guidance",
            ChosenBy::Greedy => "greedy",
        }
    }
}

/// An action available in the current state, with the objects it involves
/// (bit `i` set for object `i`), so that guidance about an object can be followed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct AvailableAction {
    pub id: ActionId,
    pub objects: u32,
}

impl AvailableAction {
    pub fn involves(&self, o: ObjectId) -> bool {
        o.0 < 32 && self.objects & (1 << o.0) != 0
    }
}

/// The step that led to an observation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// The phase in which the action was taken.
    pub phase: Phase,
    pub from: StateIndex,
    pub action: ActionId,
    /// The state the action led to. After a terminal outcome this is the terminal state,
    /// while the observation's `state` is the reset world.
    pub to: StateIndex,
    /// The reward the environment itself gives (goal, disaster, step cost).
    pub env_reward: f64,
    pub outcome: Outcome,
}

/// Whether the session goes on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum SessionStatus {
    Running,
    /// The test episode is over: its success and its number of actions are the score.
    Finished {
        test_success: bool,
        test_actions: u32,
    },
}

/// The environment's view of the world before decision `step`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub run: RunId,
    pub seq: u64,
    /// The index of the decision this observation asks for; the transition inside it is the
    /// result of decision `step - 1`.
    pub step: u64,
    /// The phase of the next decision.
    pub phase: Phase,
    /// Episodes are numbered from 0 across the whole session (training, then the test).
    pub episode: u32,
    pub state: StateIndex,
    pub actions: Vec<AvailableAction>,
    /// The action that would undo the last one, when the last action is reversible and its
    /// reverse is available here (the environment owns the undo table).
    pub undo: Option<ActionId>,
    pub transition: Option<Transition>,
    pub status: SessionStatus,
    /// The learner asked for guidance at the previous decision and nothing has happened since:
    /// the teacher may answer with guidance (the `refine` strategy).
    pub asking: bool,
}

impl Observation {
    /// Whether a lockstep teacher answers this observation (and the learner waits for it):
    /// every training observation of a running session, and no other.
    pub fn expects_feedback(&self) -> bool {
        self.phase == Phase::Training && self.status == SessionStatus::Running
    }
}

/// Where a feedback message came from: recorded, and used by the learner to know whether
/// it must wait for a lockstep answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum FeedbackSource {
    /// A simulated teacher model answering in lockstep.
    Simulated,
    /// A person, through the web gateway or another client.
    Human,
}

/// A teacher's message: a reward about the past, guidance about the future, or both, or an
/// explicit silence (both absent), and possibly the end of training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feedback {
    pub run: RunId,
    pub seq: u64,
    /// The observation this answers: in lockstep, exactly the observation of decision `step`,
    /// so its reward is about decision `step - 1`. From a person it is the last observation the
    /// client had seen, a hint the credit-assignment rule may use.
    pub step: u64,
    /// A reward in [-1, 1]; `None` with no guidance is an explicit silence.
    pub reward: Option<f64>,
    /// An object the teacher points at: the next action should involve it.
    pub guidance: Option<ObjectId>,
    /// The teacher ends training: the test episode follows.
    pub end_training: bool,
    pub source: FeedbackSource,
    /// Wall-clock time of sending, microseconds since the Unix epoch (0 when not known).
    pub sent_at_us: u64,
    /// How long after the observation it answers the teacher reacted, µs, when known: a
    /// simulated teacher's delay, drawn by its model, or a person's reaction time as the
    /// teaching page measured it (from the step appearing to the press). In real time a
    /// simulated teacher's service waits it before sending; in lockstep it is the only time the
    /// answer has, and the learner's lockstep clock credits by it. A person's is a record only
    /// (their feedback is credited by when it came, or by the step shown).
    pub delay_us: Option<u64>,
}

impl Feedback {
    pub fn is_silence(&self) -> bool {
        self.reward.is_none() && self.guidance.is_none() && !self.end_training
    }

    /// The teacher's delay ([`Feedback::delay_us`]; none when not known).
    pub fn delay(&self) -> std::time::Duration {
        std::time::Duration::from_micros(self.delay_us.unwrap_or(0))
    }
}

/// The learner's answer to an observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub run: RunId,
    pub seq: u64,
    /// The observation this answers.
    pub step: u64,
    pub command: Command,
    /// The feedback strategy active when the decision was taken.
    pub strategy: std::borrow::Cow<'static, str>,
    /// The total reward the learner credited to decision `step - 1` (environment reward plus
    /// teacher reward, clamped to [-1, 1]), or `None` when it learned nothing from it.
    pub credited: Option<f64>,
    /// The feedback events whose rewards were credited at this decision, and to which step.
    pub credits: Vec<Credit>,
    /// When the decision was taken, µs on the learner's clock (0 in memory).
    pub decided_us: u64,
    /// A task learner's best goal hypothesis after this decision, and its likelihood.
    pub belief: Option<(String, f64)>,
    /// A person's feedback messages this decision took, with when each reached the learner
    /// (empty for a simulated teacher's): what a fresh learner needs to decide the same again
    /// ([`Resume`]).
    pub took: Vec<Took>,
}

/// A person's feedback message, as a decision took it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Took {
    pub seq: u64,
    /// When it reached the learner, µs on the learner's clock.
    pub received_us: u64,
}

/// A person's session carried on by fresh instances after its environment or learner died: what
/// the earlier attempt's learner decided and took, so that the new attempt's learner, from the
/// same seed, decides the same up to where the person is (and its rows are the same), then goes on
/// with them in real time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Resume {
    /// When each decision of the earlier attempt was taken (µs on its learner's clock), from step
    /// 0: decision `k` of the new attempt is taken with that time.
    pub decided_us: Vec<u64>,
    /// Every message the person sent, with when the learner received it and the decision that
    /// took it (`None`: not taken yet; the first decision after the replayed ones takes it).
    pub feedback: Vec<(Feedback, u64, Option<u64>)>,
}

/// One feedback event's reward, credited to one decision.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Credit {
    /// The feedback message, by its source and sequence number.
    pub source: FeedbackSource,
    pub feedback_seq: u64,
    /// The decision the reward was credited to.
    pub step: u64,
    pub reward: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Command {
    /// Take this action.
    Act {
        action: ActionId,
        chosen_by: ChosenBy,
    },
    /// The teacher ended training: start the test episode.
    EndTraining,
    /// Pause and ask the teacher for guidance; the world does not change.
    AskGuidance,
}

/// Which instance of each service plays an attempt at a run: the instance ids of their
/// liveliness tokens; and, for a person's session carried on after a crash, where it resumes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Assignment {
    /// The attempt, from 1. A run whose player died is played again from its seed as the next
    /// attempt; a `Start` with the same attempt and another recorder hands the recording of a
    /// run in flight to that recorder (`docs/protocol.md`, Attempts).
    pub attempt: u32,
    pub environment: String,
    pub learner: String,
    pub teacher: String,
    pub recorder: String,
    /// A person's session carried on from an earlier attempt (`None`: from the start).
    pub resume: Option<Box<Resume>>,
}

impl Assignment {
    /// The instance assigned `service`; for a worker, the one instance assigned the
    /// environment, the learner and the teacher (`""` when they are not one instance).
    pub fn instance_of(&self, service: Service) -> &str {
        match service {
            Service::Environment => &self.environment,
            Service::Learner => &self.learner,
            Service::Teacher => &self.teacher,
            Service::Recorder => &self.recorder,
            Service::Worker
                if self.learner == self.environment && self.teacher == self.environment =>
            {
                &self.environment
            }
            Service::Worker => "",
        }
    }
}

/// A message on a run's control key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Control {
    /// Start a run: each assigned instance takes its part of the spec.
    Start {
        spec: RunSpec,
        assignment: Assignment,
    },
    /// Replace the run's feedback strategy at the next step boundary, keeping the value function.
    SetStrategy { strategy: PluginSpec },
    /// End an attempt: its players drop it, and the recorder ends it as `aborted` (or, for a
    /// person who left, `abandoned`) with the reason. Only the attempt named is ended.
    Abort {
        attempt: u32,
        reason: String,
        /// The person teaching it left (no heartbeat from the page): `abandoned`, not `aborted`.
        abandoned: bool,
    },
}

/// A control message, addressed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlMsg {
    pub run: RunId,
    pub seq: u64,
    pub control: Control,
}

/// The learner reports a strategy change, with the decision at which it took effect.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrategyChanged {
    pub run: RunId,
    pub seq: u64,
    /// The first decision taken under the new strategy.
    pub step: u64,
    pub from: String,
    pub to: PluginSpec,
}

/// A service's plugin failed (a Python environment raised, or returned what is not a step):
/// the attempt cannot go on. Only logged, never published on a key of its own: the recorder
/// ends the attempt `aborted` with the reason, and the submitter plays the run again as its
/// fault policy says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Failed {
    pub run: RunId,
    /// In the failed service's own numbering (its log's tail counts it).
    pub seq: u64,
    pub service: Service,
    pub reason: String,
}

/// One message a service published for a run, as it is logged for the recorder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Logged {
    Observation(Observation),
    Feedback(Feedback),
    Decision(Decision),
    StrategyChanged(StrategyChanged),
    Failed(Failed),
}

impl From<Observation> for Logged {
    fn from(m: Observation) -> Logged {
        Logged::Observation(m)
    }
}

impl From<Feedback> for Logged {
    fn from(m: Feedback) -> Logged {
        Logged::Feedback(m)
    }
}

impl From<Decision> for Logged {
    fn from(m: Decision) -> Logged {
        Logged::Decision(m)
    }
}

impl From<StrategyChanged> for Logged {
    fn from(m: StrategyChanged) -> Logged {
        Logged::StrategyChanged(m)
    }
}

impl Logged {
    pub fn run(&self) -> &RunId {
        match self {
            Logged::Observation(m) => &m.run,
            Logged::Feedback(m) => &m.run,
            Logged::Decision(m) => &m.run,
            Logged::StrategyChanged(m) => &m.run,
            Logged::Failed(m) => &m.run,
        }
    }

    /// Its sequence number, in its publisher's numbering.
    pub fn seq(&self) -> u64 {
        match self {
            Logged::Observation(m) => m.seq,
            Logged::Feedback(m) => m.seq,
            Logged::Decision(m) => m.seq,
            Logged::StrategyChanged(m) => m.seq,
            Logged::Failed(m) => m.seq,
        }
    }

    /// The service that publishes this kind of message (a person's feedback aside).
    pub fn service(&self) -> Service {
        match self {
            Logged::Observation(_) => Service::Environment,
            Logged::Feedback(_) => Service::Teacher,
            Logged::Decision(_) | Logged::StrategyChanged(_) => Service::Learner,
            Logged::Failed(m) => m.service,
        }
    }
}

/// A service's log of one run for the recorder: the messages it published since its last
/// batch, in order, each with the time it went on the bus. The recorder learns a run from
/// these batches, not by subscribing to every message, so that it is never one more
/// destination on a step's critical path (see `docs/protocol.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogBatch {
    pub run: RunId,
    /// The attempt the messages belong to ([`Assignment::attempt`]).
    pub attempt: u32,
    pub service: Service,
    pub instance: String,
    /// (µs since the epoch when it was published, the message).
    pub entries: Vec<(u64, Logged)>,
    /// `Some(n)`: the service will publish nothing more for this run, and it published `n`
    /// messages of its own numbering (sequence numbers `1..=n`), so that the recorder can tell
    /// a whole log from one whose tail never came. The recorder completes a run once every
    /// service's log has ended and every number up to each `n` is in.
    pub last: Option<u64>,
}

/// A service has taken its part of a run and subscribed to its keys: the environment waits
/// for the learner, the teacher and the recorder before it publishes the first observation.
/// A handshake, not part of the run's record: it carries no sequence number.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ready {
    pub run: RunId,
    /// The attempt the service has taken its part of.
    pub attempt: u32,
    pub service: Service,
    pub instance: String,
}

/// A submitter's question before it starts a run: what does your file hold of it? Sent as the
/// payload of a status query ([`crate::keys::status_query`]); a recorder that is not recording
/// the run answers from its file (without this payload it answers only of the runs it records).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordedQuery {
    pub run: RunId,
    /// The plan the run is submitted under ([`RunSpec::plan`]): a file that holds its experiment
    /// under another plan answers `Refused`.
    pub plan: String,
}

/// The recorder's answer to "is run R complete?".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunStatus {
    pub run: RunId,
    /// The attempt the state is about (0 when the recorder does not know the run; for an
    /// answer to a [`RecordedQuery`], the file's attempt, with `Unknown` for an attempt the
    /// file holds as running that this recorder is not recording: one cut short).
    pub attempt: u32,
    pub state: RunState,
    /// Steps written so far.
    pub steps: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum RunState {
    /// Not known to this recorder.
    Unknown,
    Running,
    /// Every message arrived; the session's rows are written.
    Complete {
        measures: Measures,
    },
    /// The session finished but sequence numbers are missing: the run is not complete.
    Gap {
        missing: String,
    },
    /// The recorder refused to record the run (its experiment's name is bound to another
    /// plan in the database); nothing of it was written.
    Refused {
        reason: String,
    },
    /// The attempt was ended before its session finished (a player disappeared, it stalled):
    /// its rows are not part of any comparison. A simulated run is then played again.
    Aborted {
        reason: String,
    },
    /// The person teaching it left: the page sent no heartbeat for the study's limit.
    Abandoned {
        reason: String,
    },
}

impl RunState {
    /// Whether nothing more will happen to the run (its record is what it is).
    pub fn is_final(&self) -> bool {
        !matches!(self, RunState::Unknown | RunState::Running)
    }

    /// Its name in the database's `runs.status` and in reports.
    pub fn as_str(&self) -> &'static str {
        match self {
            RunState::Unknown => "unknown",
            RunState::Running => "running",
            RunState::Complete { .. } => "complete",
            RunState::Gap { .. } => "gap",
            RunState::Refused { .. } => "refused",
            RunState::Aborted { .. } => "aborted",
            RunState::Abandoned { .. } => "abandoned",
        }
    }
}

/// The paper's per-session measures (Table I) over the training phase, and the test score.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measures {
    /// Distinct states in which the agent took a training action.
    pub unique_states: u32,
    /// Training episodes that ended in a disaster.
    pub failures: u32,
    /// Disasters before the first goal (all of them when the goal was never reached).
    pub failures_before_goal: u32,
    /// Actions up to and including the one that first reached the goal; `None` if never.
    pub actions_to_goal: Option<u32>,
    /// Training actions.
    pub actions: u32,
    pub goals: u32,
    /// The test episode: success, and its number of actions.
    pub test_success: bool,
    pub test_actions: u32,
    /// The share of positive rewards among the teacher's rewards credited to the first
    /// quarter of the training actions (the paper's Fig. 3).
    pub first_quarter_positive: Option<f64>,
    /// The share of positive rewards among all the teacher's credited rewards of the training
    /// phase (the paper's 69.8%, sd 9, is this share).
    pub positive_share: Option<f64>,
}

/// What a study records about its participant, beside the run: the gateway sends each event
/// to the recorder that records the run, as a query it answers once the row is committed
/// ([`crate::keys::participant_query`]), so that no run starts before its consent is on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParticipantRecord {
    pub run: RunId,
    /// The study's (experiment's) name and the condition the participant was assigned to.
    pub study: String,
    pub condition: String,
    pub event: ParticipantEvent,
    /// Microseconds since the Unix epoch, at the gateway.
    pub at_us: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ParticipantEvent {
    /// The participant agreed to the consent text whose SHA-256 is `consent_sha256`; their id
    /// from the recruitment platform's link, if it gave one.
    Consented {
        participant: Option<String>,
        consent_sha256: String,
        /// The SHA-256 of the participant's token (their link's secret), so that a restarted
        /// gateway can give their link back its seat without the token being on disk.
        token_sha256: String,
    },
    /// An answer to the questionnaire's question `question`.
    Answered { question: String, answer: String },
    /// The study's time limit ended the participant's training (the test followed).
    TimeUp,
    /// The participant's part ended: `completed` (the end page and its completion code were
    /// shown) or `abandoned` (the page stopped sending its heartbeat).
    Ended {
        how: String,
        completion_code: Option<String>,
    },
}
