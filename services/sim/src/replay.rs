//! Replay of a recorded teacher, in the manner of TAMER's LogTrainer: the feedback of a
//! recorded session (a person's or a simulated teacher's) fed to a new learner with another
//! interpretation, along the recorded trajectory, and the learner then tested on its own.
//!
//! The new learner takes the recorded actions (`Agent::take`), not its own: it sees exactly
//! what the recorded learner saw and the rewards the teacher gave for it. What this can show is
//! what an interpretation makes of the same feedback on the same experience. What it cannot: how
//! the teacher would have taught *this* learner — a person reacted to the agent on their screen,
//! and a different learner would have acted, and been rewarded, differently.

use tutelage_environment::{make_model, EnvError};
use tutelage_learner::{make_agent, Inbound, LearnerError, LockstepClock};
use tutelage_schemas::{
    ActionId, Command, Feedback, FeedbackSource, ObjectId, Observation, Outcome, Pacing, Phase,
    RunSpec, SessionStatus, StateIndex, Transition,
};

/// One recorded training decision that took an action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedStep {
    pub step: u64,
    pub state: StateIndex,
    pub action: ActionId,
    pub next_state: StateIndex,
    pub outcome: Outcome,
    pub env_reward: f64,
    /// When the recorded learner decided (0 for sessions played in memory).
    pub decided_us: u64,
}

/// One recorded feedback message (a silence too: in lockstep every answer's delay times the
/// decision it came with).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedFeedback {
    pub source: FeedbackSource,
    pub seq: u64,
    /// The observation it answered (a person's: the last one they had seen).
    pub step: u64,
    pub reward: Option<f64>,
    pub guidance: Option<ObjectId>,
    pub received_us: u64,
    /// The teacher's delay, when recorded.
    pub delay_us: Option<u64>,
    /// The step the recorded learner credited its reward to, if it did.
    pub credited_step: Option<u64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Replayed {
    pub steps: usize,
    pub rewards: usize,
    pub test_success: bool,
    pub test_actions: u32,
}

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Environment(#[from] EnvError),
    #[error(transparent)]
    Param(#[from] tutelage_schemas::spec::ParamError),
    #[error(transparent)]
    Learner(#[from] LearnerError),
    #[error("the recorded session has no training action to replay")]
    Empty,
}

/// Feeds the recorded session (`steps` in order, `feedback`) to a new learner built for
/// `spec` (its learner and strategy are the new interpretation), then plays its test episode.
/// In lockstep, a simulated teacher's answer is delivered with the observation it answered and
/// timed by the lockstep clock from its recorded delay, as the live session did. Otherwise a
/// reward is delivered with the observation after the decision it was received after (by the
/// recorded clock; for a session played in memory, whose clock is not recorded, after the step
/// it was credited to), with its recorded arrival time. So a learner that credits by time
/// (TAMER) does so as it would have live.
pub fn replay(
    spec: &RunSpec,
    steps: &[RecordedStep],
    feedback: &[RecordedFeedback],
) -> Result<Replayed, ReplayError> {
    if steps.is_empty() {
        return Err(ReplayError::Empty);
    }
    let model = make_model(&spec.environment)?;
    let mut agent = make_agent(spec)?;
    let timed = steps.iter().any(|s| s.decided_us != 0);
    let lockstep = spec.protocol.pacing == Pacing::Lockstep;
    // The messages delivered with observation k (after decision k − 1), k = 0..=n.
    let n = steps.len();
    let mut delivered: Vec<Vec<Inbound>> = vec![Vec::new(); n + 1];
    let mut rewards = 0;
    for f in feedback {
        let k = if lockstep && f.source == FeedbackSource::Simulated {
            match steps.iter().position(|s| s.step >= f.step) {
                Some(i) => i,
                None if f.step > steps[n - 1].step => n,
                None => continue,
            }
        } else if timed {
            steps
                .iter()
                .filter(|s| s.decided_us < f.received_us)
                .count()
        } else {
            match f.credited_step {
                Some(c) => steps.iter().position(|s| s.step == c).map_or(n, |i| i + 1),
                None => continue,
            }
        };
        rewards += usize::from(f.reward.is_some());
        delivered[k].push(Inbound {
            feedback: Feedback {
                run: spec.run.clone(),
                seq: f.seq,
                step: k as u64,
                reward: f.reward,
                guidance: f.guidance,
                end_training: false,
                source: f.source,
                sent_at_us: 0,
                delay_us: f.delay_us,
            },
            received_us: f.received_us,
        });
    }
    let observe = |k: usize, state: StateIndex, before: Option<&RecordedStep>, phase: Phase| {
        let transition = before.map(|b| Transition {
            phase: Phase::Training,
            from: b.state,
            action: b.action,
            to: b.next_state,
            env_reward: b.env_reward,
            outcome: b.outcome,
        });
        let undo = before
            .filter(|b| !b.outcome.ends_episode())
            .and_then(|b| model.undo(b.action))
            .filter(|u| model.available(state).contains(u));
        Observation {
            run: spec.run.clone(),
            seq: k as u64 + 1,
            step: k as u64,
            phase,
            episode: 0,
            state,
            actions: model.available_actions(state),
            undo,
            transition,
            status: SessionStatus::Running,
            asking: false,
        }
    };
    let mut clock = LockstepClock::default();
    for (k, s) in steps.iter().enumerate() {
        let obs = observe(
            k,
            s.state,
            k.checked_sub(1).map(|i| &steps[i]),
            Phase::Training,
        );
        let now_us = if lockstep {
            clock.decide(&mut delivered[k])
        } else {
            s.decided_us
        };
        agent.learn(&obs, &delivered[k])?;
        agent.take(&obs, s.action, now_us)?;
    }
    if lockstep {
        clock.decide(&mut delivered[n]);
    }
    let last = &steps[n - 1];
    let after = if last.outcome.ends_episode() {
        model.initial_state(spec.seed)
    } else {
        last.next_state
    };
    agent.learn(
        &observe(n, after, Some(last), Phase::Training),
        &delivered[n],
    )?;
    // The test: the new learner alone, greedy, from the start.
    let (mut state, mut test_actions, mut test_success) =
        (model.initial_state(spec.seed), 0, false);
    for i in 0..spec.protocol.max_test_actions {
        let obs = observe(n + 1 + i as usize, state, None, Phase::Test);
        let Command::Act { action, .. } = agent.choose(&obs, None, 0)? else {
            break;
        };
        test_actions += 1;
        let (next, outcome, _) = model.transition(state, action);
        match outcome {
            Outcome::Goal => {
                test_success = true;
                break;
            }
            Outcome::Disaster => break,
            _ => state = next,
        }
    }
    Ok(Replayed {
        steps: n,
        rewards,
        test_success,
        test_actions,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runner::run_session;
    use tutelage_schemas::spec::PluginSpec;

    fn lone(learner: &str, strategy: &str) -> RunSpec {
        RunSpec::lone(
            "t",
            PluginSpec::named("kitchen"),
            PluginSpec::named(learner),
            PluginSpec::named(strategy),
            PluginSpec::named("oracle"),
        )
    }

    /// The recorded session, as the record holds it.
    fn recorded(spec: &RunSpec) -> (Vec<RecordedStep>, Vec<RecordedFeedback>, bool) {
        let r = run_session(spec).unwrap();
        let steps: Vec<RecordedStep> = r
            .record
            .steps()
            .iter()
            .filter(|s| s.phase == Phase::Training)
            .filter_map(|s| {
                Some(RecordedStep {
                    step: s.step,
                    state: s.state,
                    action: s.action?,
                    next_state: s.next_state?,
                    outcome: s.outcome?,
                    env_reward: s.env_reward?,
                    decided_us: 0,
                })
            })
            .collect();
        let feedback = r
            .record
            .feedback
            .iter()
            .map(|f| RecordedFeedback {
                source: f.source,
                seq: f.seq,
                step: f.step,
                reward: f.reward,
                guidance: f.guidance,
                received_us: 0,
                delay_us: f.delay_us,
                credited_step: r.record.credited_step(f.source, f.seq),
            })
            .collect();
        (steps, feedback, r.measures.test_success)
    }

    /// Every session of the paper's design (97 teachers, baseline and UNDO), replayed into its
    /// own learner and strategy, plays the recorded test again: the test's ties are broken by a
    /// stream of the seed's own, not by whatever training drew (before: 24 of 97 baseline
    /// sessions gave another test).
    #[test]
    fn every_session_of_the_papers_design_replays_to_its_recorded_test() {
        let (_, runs) = crate::plan::load(crate::plan::TABLE1).unwrap();
        assert_eq!(runs.len(), 194);
        let mut differ = Vec::new();
        for spec in &runs {
            let (steps, feedback, _) = recorded(spec);
            let mem = run_session(spec).unwrap();
            let again = replay(spec, &steps, &feedback).unwrap();
            if (again.test_success, again.test_actions)
                != (mem.measures.test_success, mem.measures.test_actions)
            {
                differ.push(format!(
                    "{}: {}/{} recorded, {}/{} replayed",
                    spec.run,
                    u8::from(mem.measures.test_success),
                    mem.measures.test_actions,
                    u8::from(again.test_success),
                    again.test_actions
                ));
            }
        }
        assert!(differ.is_empty(), "{} differ: {differ:#?}", differ.len());
    }

    /// Replaying a session into a learner of the same interpretation rebuilds the same value
    /// function, so its test is the recorded one; another interpretation learns something else
    /// from the same feedback.
    #[test]
    fn replay_into_the_same_learner_reproduces_its_test_and_another_reads_the_feedback_its_way() {
        let spec = lone("q-learning", "symmetric");
        let (steps, feedback, _) = recorded(&spec);
        assert!(steps.len() > 50 && feedback.iter().any(|f| f.reward.is_some()));
        let mem = run_session(&spec).unwrap();
        let same = replay(&spec, &steps, &feedback).unwrap();
        assert_eq!(same.steps, mem.measures.actions as usize);
        assert_eq!(
            (same.test_success, same.test_actions),
            (mem.measures.test_success, mem.measures.test_actions),
            "the same learner, the same experience: the same test"
        );
        let tamer = replay(&lone("tamer", "tamer"), &steps, &feedback).unwrap();
        assert_eq!(tamer.steps, same.steps);
        assert_eq!(tamer.rewards, same.rewards);
        // Nothing recorded: refused.
        assert!(matches!(replay(&spec, &[], &[]), Err(ReplayError::Empty)));
        // A learner that learns from a dialog cannot be replayed into.
        let leo = RunSpec::lone(
            "t",
            PluginSpec::named("kitchen"),
            PluginSpec::named("goal-hypothesis"),
            PluginSpec::named("refine"),
            PluginSpec::named("oracle"),
        );
        assert!(replay(&leo, &steps, &feedback).is_err());
    }

    /// TAMER's lockstep sessions, which credit each reward over the delay window by the
    /// teacher's recorded delay, replayed into TAMER: the same Ĥ, so the same test. Without the
    /// delays (as if the record had not kept them) the rewards fall elsewhere and some tests
    /// differ.
    #[test]
    fn a_lockstep_tamer_session_replays_to_its_recorded_test_from_the_recorded_delays() {
        let file = include_str!("../../../deploy/experiments/interpretations.toml");
        let (_, runs) = crate::plan::load(file).unwrap();
        let tamer: Vec<&RunSpec> = runs.iter().filter(|r| r.learner.name == "tamer").collect();
        assert_eq!(tamer.len(), 97);
        let mut without_delays = 0;
        for spec in tamer.iter().take(40) {
            let (steps, mut feedback, _) = recorded(spec);
            let mem = run_session(spec).unwrap();
            let again = replay(spec, &steps, &feedback).unwrap();
            assert_eq!(
                (again.test_success, again.test_actions),
                (mem.measures.test_success, mem.measures.test_actions),
                "{}",
                spec.run
            );
            feedback.iter_mut().for_each(|f| f.delay_us = None);
            let blind = replay(spec, &steps, &feedback).unwrap();
            without_delays += usize::from(
                (blind.test_success, blind.test_actions)
                    != (again.test_success, again.test_actions),
            );
        }
        assert!(
            without_delays > 0,
            "the delays made no difference to any test"
        );
    }
}
