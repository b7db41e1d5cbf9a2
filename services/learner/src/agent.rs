//! The learner plugin interface ([`Agent`]) and the shell every learner shares ([`Learner`]).
//!
//! A learner plugin only learns and chooses. What is the same for every learner lives once,
//! here: the order of observations, the end of the session, the teacher's "that's enough"
//! (end of training), the step boundary at which a queued strategy change takes effect (and
//! its [`StrategyChanged`] record), sequence numbers and the assembly of the [`Decision`].
//! Time is an input (microseconds), so the shell stays free of clocks.

use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{
    ActionId, Command, Credit, Decision, Failed, Feedback, ObjectId, Observation, Phase, RunId,
    RunSpec, Service, SessionStatus, StrategyChanged,
};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Param(#[from] ParamError),
    #[error("observation {got} arrived while {expected} was expected")]
    OutOfOrder { expected: u64, got: u64 },
    #[error("observation {0} offers no action")]
    NoAction(u64),
    #[error(
        "the {0} learner cannot be replayed: it learns from a dialog, not from actions and rewards"
    )]
    CannotReplay(&'static str),
    /// The plugin itself failed (a Python learner raised, or answered with something that is
    /// not a choice): the session cannot go on, and its attempt ends `aborted` with this
    /// reason ([`Learner::fail`]).
    #[error("{0}")]
    Failed(String),
}

/// A feedback message as the learner received it.
#[derive(Debug, Clone, PartialEq)]
pub struct Inbound {
    pub feedback: Feedback,
    /// When it arrived, µs on the learner's clock (the virtual clock in memory).
    pub received_us: u64,
}

/// What learning from one observation gave, for the decision's record.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Learned {
    /// The total reward credited to the latest action (environment and teacher), if any.
    pub credited: Option<f64>,
    /// Each teacher reward and the step it was credited to.
    pub credits: Vec<Credit>,
}

/// A learner plugin: a value function or a hypothesis set, and its feedback strategy.
pub trait Agent: Send {
    /// Learns from an observation (the outcome of the previous action) and the feedback
    /// received for it. Only a plugin that can fail ([`LearnerError::Failed`]) returns an error.
    fn learn(&mut self, obs: &Observation, feedback: &[Inbound]) -> Result<Learned, LearnerError>;
    /// Chooses the next command of a running session, given the teacher's latest guidance.
    /// Ending training is the shell's (the teacher said so), and so is refusing an observation
    /// with no action on offer ([`LearnerError::NoAction`]); the agent acts or asks.
    fn choose(
        &mut self,
        obs: &Observation,
        guidance: Option<ObjectId>,
        now_us: u64,
    ) -> Result<Command, LearnerError>;
    /// Takes `action` in `obs` as if it had chosen it (replay of a recorded session, in TAMER's
    /// LogTrainer manner): what the agent remembers of its own choices, it remembers of this one.
    fn take(
        &mut self,
        obs: &Observation,
        action: ActionId,
        now_us: u64,
    ) -> Result<(), LearnerError>;
    /// The active strategy's name (the registry's, or a Python learner's own, interned).
    fn strategy_name(&self) -> &'static str;
    /// The active strategy's name and parameters, with defaults filled in.
    fn strategy_spec(&self) -> PluginSpec;
    /// Builds `spec` as this learner's strategy and makes it the active one.
    fn replace_strategy(&mut self, spec: &PluginSpec) -> Result<(), LearnerError>;
    /// What the agent believes the task is, with its confidence (Leo's best hypothesis).
    fn belief(&self) -> Option<(String, f64)> {
        None
    }
}

/// One run's learner: a plugin inside the shell that every learner shares (`A` is known in
/// the plugin's own tests, `dyn Agent` everywhere else).
pub struct Learner<A: Agent + ?Sized = dyn Agent> {
    run: RunId,
    learner: PluginSpec,
    agent: Box<A>,
    check: StrategyCheck,
    /// A strategy change waiting for the next step boundary (already checked).
    pending: Option<PluginSpec>,
    seq: u64,
    /// The next observation expected.
    next_step: u64,
}

/// Whether a learner (its name and parameters: a Python learner's class says which strategies
/// it has) understands a strategy: the registry's `check_strategy` (`registry.rs`), handed to
/// the shell by whoever builds it, so the shell needs no registry of its own.
pub type StrategyCheck = fn(&PluginSpec, &PluginSpec) -> Result<(), ParamError>;

impl<A: Agent + ?Sized> Learner<A> {
    /// The shell around an agent already built for `spec`; `check` refuses a strategy change
    /// the learner does not understand at once ([`Learner::set_strategy`]).
    pub fn from_agent(spec: &RunSpec, agent: Box<A>, check: StrategyCheck) -> Self {
        Learner {
            run: spec.run.clone(),
            learner: spec.learner.clone(),
            agent,
            check,
            pending: None,
            seq: 0,
            next_step: 0,
        }
    }

    pub fn agent(&self) -> &A {
        &self.agent
    }

    /// The next observation this learner expects.
    pub fn next_step(&self) -> u64 {
        self.next_step
    }

    pub fn strategy_name(&self) -> &'static str {
        self.agent.strategy_name()
    }

    /// The message that ends the session because the plugin failed (`reason`), numbered after
    /// the last decision: the recorder ends the attempt `aborted` with it.
    pub fn fail(&mut self, reason: String) -> Failed {
        self.seq += 1;
        Failed {
            run: self.run.clone(),
            seq: self.seq,
            service: Service::Learner,
            reason,
        }
    }

    /// Queues a strategy change for the next decision. The spec is checked now against this
    /// learner's check, so a bad change is refused at once and the running strategy stays.
    pub fn set_strategy(&mut self, spec: &PluginSpec) -> Result<(), LearnerError> {
        (self.check)(&self.learner, spec)?;
        self.pending = Some(spec.clone());
        Ok(())
    }

    /// Answers an observation given the feedback received for it (in lockstep: the teacher's
    /// one answer; in real time: everything received since the last decision), at `now_us`.
    /// Returns the decision (none once the session is finished) and the strategy change that
    /// took effect at this step.
    pub fn decide(
        &mut self,
        obs: &Observation,
        feedback: &[Inbound],
        now_us: u64,
    ) -> Result<(Option<Decision>, Option<StrategyChanged>), LearnerError> {
        if obs.step != self.next_step {
            return Err(LearnerError::OutOfOrder {
                expected: self.next_step,
                got: obs.step,
            });
        }
        self.next_step += 1;
        let learned = self.agent.learn(obs, feedback)?;
        if matches!(obs.status, SessionStatus::Finished { .. }) {
            return Ok((None, None));
        }
        // The step boundary: a queued strategy takes over here.
        let changed = match self.pending.take() {
            Some(spec) => {
                let from = self.agent.strategy_name();
                self.agent.replace_strategy(&spec)?;
                self.seq += 1;
                Some(StrategyChanged {
                    run: self.run.clone(),
                    seq: self.seq,
                    step: obs.step,
                    from: from.to_owned(),
                    to: self.agent.strategy_spec(),
                })
            }
            None => None,
        };
        let end = feedback.iter().any(|f| f.feedback.end_training);
        let command = if end && obs.phase == Phase::Training {
            Command::EndTraining
        } else if obs.actions.is_empty() {
            // Checked here, once, for every learner: a learner chooses among actions on offer.
            return Err(LearnerError::NoAction(obs.step));
        } else {
            let guidance = feedback.iter().rev().find_map(|f| f.feedback.guidance);
            self.agent.choose(obs, guidance, now_us)?
        };
        self.seq += 1;
        let decision = Decision {
            run: self.run.clone(),
            seq: self.seq,
            step: obs.step,
            command,
            strategy: self.agent.strategy_name().into(),
            credited: learned.credited,
            credits: learned.credits,
            decided_us: now_us,
            belief: self.agent.belief(),
            took: feedback
                .iter()
                .filter(|f| f.feedback.source == tutelage_schemas::FeedbackSource::Human)
                .map(|f| tutelage_schemas::Took {
                    seq: f.feedback.seq,
                    received_us: f.received_us,
                })
                .collect(),
        };
        Ok((Some(decision), changed))
    }
}

/// A learner's random stream, with the test's apart from training's. Training draws (softmax
/// choices, ties) depend on every decision before; the test's ties are broken by a stream of
/// their own, started at the first test decision from the run's seed alone. So the test is a
/// function of what was learned and the seed, and a replay, which takes the recorded actions
/// instead of drawing them, plays the recorded test again.
pub struct LearnerRng {
    seed: u64,
    rng: rand_chacha::ChaCha8Rng,
    testing: bool,
}

impl LearnerRng {
    pub fn new(seed: u64) -> Self {
        use rand::SeedableRng;
        LearnerRng {
            seed,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(tutelage_schemas::seed::derive(
                seed, "learner",
            )),
            testing: false,
        }
    }

    /// The stream for a decision of `phase`.
    pub fn at(&mut self, phase: Phase) -> &mut rand_chacha::ChaCha8Rng {
        use rand::SeedableRng;
        if phase == Phase::Test && !self.testing {
            self.testing = true;
            self.rng = rand_chacha::ChaCha8Rng::seed_from_u64(tutelage_schemas::seed::derive(
                self.seed,
                "learner-test",
            ));
        }
        &mut self.rng
    }
}
