//! The goal-hypothesis learner as a learner plugin (`goal-hypothesis`), speaking the same
//! messages as the Q-learner, so that Leo's dialog runs in one process or across four.
//!
//! The dialog, in messages: the teacher's guidance names the button to press (a demonstration
//! step, or a step of a refinement); a decision that asks for guidance means "show me" (before
//! any example) or "I am done — was that right?" (after executing the best hypothesis). The
//! environment ends an episode when the task is done (standing in for the teacher's "that's
//! it"): the change from the episode's start becomes an example when it was a demonstration, a
//! success of Leo's own, or — with refinement — an attempt the teacher completed after a "no".
//! The strategy names the interpretation of "no": `refine` (the completion is a new example) or
//! `mark-wrong` (the hypothesis is only marked wrong). Every decision reports the best hypothesis.

use crate::agent::{Agent, Inbound, Learned, LearnerError};
use crate::hypothesis::GoalLearner;
use tutelage_environment::workspace::{describe, Goal};
use tutelage_schemas::spec::{ParamError, PluginSpec};
use tutelage_schemas::{
    ChosenBy, Command, ObjectId, Observation, Outcome, Phase, RunSpec, StateIndex,
};

pub const GOAL_STRATEGIES: &[&str] = &["refine", "mark-wrong"];

pub struct GoalAgent {
    learner: GoalLearner,
    refinement: bool,
    episode: Option<u32>,
    start: StateIndex,
    /// The teacher guided a step of this episode.
    led: bool,
    /// The teacher said "no" in this episode.
    negative: bool,
    /// The hypothesis Leo is executing.
    attempted: Option<Goal>,
}

/// A goal strategy: whether it is refinement.
pub(crate) fn goal_strategy(spec: &PluginSpec) -> Result<bool, ParamError> {
    spec.params.reader(&spec.name).finish()?;
    match spec.name.as_str() {
        "refine" => Ok(true),
        "mark-wrong" => Ok(false),
        other => Err(ParamError::UnknownPlugin {
            kind: "goal strategy",
            name: other.into(),
            known: GOAL_STRATEGIES.join(", "),
        }),
    }
}

impl GoalAgent {
    pub const NAME: &'static str = "goal-hypothesis";

    /// The learner takes no parameters.
    pub fn check_params(learner: &PluginSpec) -> Result<(), ParamError> {
        learner.params.reader(Self::NAME).finish()
    }

    pub fn new(spec: &RunSpec) -> Result<Self, LearnerError> {
        Self::check_params(&spec.learner)?;
        Ok(GoalAgent {
            learner: GoalLearner::default(),
            refinement: goal_strategy(&spec.strategy)?,
            episode: None,
            start: StateIndex(0),
            led: false,
            negative: false,
            attempted: None,
        })
    }
}

impl Agent for GoalAgent {
    fn strategy_name(&self) -> &'static str {
        if self.refinement {
            "refine"
        } else {
            "mark-wrong"
        }
    }

    fn strategy_spec(&self) -> PluginSpec {
        PluginSpec::named(self.strategy_name())
    }

    fn replace_strategy(&mut self, spec: &PluginSpec) -> Result<(), LearnerError> {
        self.refinement = goal_strategy(spec)?;
        Ok(())
    }

    fn belief(&self) -> Option<(String, f64)> {
        self.learner.best().map(|(h, p)| (describe(&h), p))
    }

    fn learn(&mut self, obs: &Observation, feedback: &[Inbound]) -> Result<Learned, LearnerError> {
        if obs.phase == Phase::Training
            && feedback
                .iter()
                .any(|f| f.feedback.reward.is_some_and(|r| r < 0.0))
        {
            self.negative = true;
            if !self.refinement {
                if let Some(h) = self.attempted.take() {
                    self.learner.mark_wrong(&h);
                }
            }
        }
        if let Some(t) = obs
            .transition
            .filter(|t| t.phase == Phase::Training && t.outcome == Outcome::Goal)
        {
            let demonstration = self.learner.examples() == 0;
            if demonstration || (self.negative && self.refinement) || (!self.negative && !self.led)
            {
                self.learner.add_example(self.start, t.to);
            }
        }
        if self.episode != Some(obs.episode) {
            self.episode = Some(obs.episode);
            self.start = obs.state;
            self.led = false;
            self.negative = false;
            self.attempted = None;
        }
        Ok(Learned::default())
    }

    fn take(
        &mut self,
        _obs: &Observation,
        _action: tutelage_schemas::ActionId,
        _now_us: u64,
    ) -> Result<(), LearnerError> {
        Err(LearnerError::CannotReplay(Self::NAME))
    }

    fn choose(
        &mut self,
        obs: &Observation,
        guidance: Option<ObjectId>,
        _now_us: u64,
    ) -> Result<Command, LearnerError> {
        if let Some(a) = guidance.and_then(|o| obs.actions.iter().find(|a| a.involves(o))) {
            self.led = true;
            return Ok(Command::Act {
                action: a.id,
                chosen_by: ChosenBy::Guidance,
            });
        }
        // The shell never asks a learner to choose among no action.
        let first = obs.actions[0].id;
        Ok(match self.learner.best() {
            None if obs.phase == Phase::Training => Command::AskGuidance,
            None => Command::Act {
                action: first,
                chosen_by: ChosenBy::Greedy,
            },
            Some((h, _)) => {
                let by = if obs.phase == Phase::Test {
                    ChosenBy::Greedy
                } else {
                    ChosenBy::Policy
                };
                self.attempted = Some(h);
                match GoalLearner::plan(&h, obs.state).first() {
                    Some(a) => Command::Act {
                        action: *a,
                        chosen_by: by,
                    },
                    None if obs.phase == Phase::Training => Command::AskGuidance,
                    None => Command::Act {
                        action: first,
                        chosen_by: by,
                    },
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Learner;
    use tutelage_environment::workspace::Workspace;
    use tutelage_environment::Model;
    use tutelage_schemas::spec::Params;
    use tutelage_schemas::{Feedback, FeedbackSource, SessionStatus, Transition};

    /// Leo's run on "the first on, the others off" under `strategy`, and its world.
    fn leo(strategy: &str) -> (RunSpec, Workspace) {
        let env = PluginSpec {
            name: "workspace".into(),
            params: Params::new().with("task", 1.0).with("start", 0.0),
        };
        let w = Workspace::from_params(&env.params).unwrap();
        let spec = RunSpec::lone(
            "leo",
            env,
            PluginSpec::named("goal-hypothesis"),
            PluginSpec::named(strategy),
            PluginSpec::named("workspace"),
        );
        (spec, w)
    }

    /// Plays one scripted dialog on "the first on, the others off" and returns Leo's beliefs.
    fn dialog(strategy: &str) -> (Learner<GoalAgent>, Vec<Option<(String, f64)>>) {
        let (spec, w) = leo(strategy);
        let mut leo = Learner::from_agent(
            &spec,
            Box::new(GoalAgent::new(&spec).unwrap()),
            crate::registry::check_strategy,
        );
        let mut state = StateIndex(0b000);
        let (mut step, mut episode) = (0, 0);
        let mut beliefs = Vec::new();
        // Each entry: (the teacher's reward, guidance) answering the observation; the world is
        // reset to `reset` when an episode ends.
        let script: &[(Option<f64>, Option<u8>, u32)] = &[
            (None, None, 0),          // Leo asks to be shown
            (None, Some(0), 0b110), // the teacher: press button 1 -> done; next: buttons 2 and 3 on
            (Some(1.0), None, 0),   // yes. Leo executes his guess "button 1 on": presses 1...
            (None, None, 0),        // ...and asks "was that right?"
            (Some(-1.0), Some(1), 0), // no: press button 2
            (None, Some(2), 0),     // press button 3 -> done: the refinement is complete
            (Some(1.0), None, 0),
        ];
        let mut pending: Option<Transition> = None;
        let mut asking = false;
        for (reward, guidance, reset) in script {
            let obs = Observation {
                run: spec.run.clone(),
                seq: step + 1,
                step,
                phase: Phase::Training,
                episode,
                state,
                actions: w.available_actions(state),
                undo: None,
                transition: pending.take(),
                status: SessionStatus::Running,
                asking,
            };
            let fb = Feedback {
                run: spec.run.clone(),
                seq: step + 1,
                step,
                reward: *reward,
                guidance: guidance.map(ObjectId),
                end_training: false,
                source: FeedbackSource::Simulated,
                sent_at_us: 0,
                delay_us: None,
            };
            let (d, _) = leo
                .decide(
                    &obs,
                    &[Inbound {
                        feedback: fb,
                        received_us: 0,
                    }],
                    0,
                )
                .unwrap();
            let d = d.unwrap();
            beliefs.push(d.belief.clone());
            step += 1;
            asking = false;
            match d.command {
                Command::Act { action, .. } => {
                    let (next, outcome, env_reward) = w.transition(state, action);
                    pending = Some(Transition {
                        phase: Phase::Training,
                        from: state,
                        action,
                        to: next,
                        env_reward,
                        outcome,
                    });
                    state = next;
                    if outcome == Outcome::Goal {
                        episode += 1;
                        state = StateIndex(*reset);
                    }
                }
                Command::AskGuidance => asking = true,
                Command::EndTraining => unreachable!(),
            }
        }
        (leo, beliefs)
    }

    #[test]
    fn a_negative_answer_with_refinement_ends_in_a_new_example_that_teaches_the_goal() {
        let (leo, beliefs) = dialog("refine");
        assert_eq!(
            leo.agent().learner.examples(),
            2,
            "the demonstration, and the refined attempt"
        );
        assert_eq!(
            beliefs[2].as_ref().unwrap().0,
            "1:on 2:- 3:-",
            "after one example, the most general guess"
        );
        assert_eq!(
            beliefs.last().unwrap().as_ref().unwrap(),
            &("1:on 2:off 3:off".to_owned(), 1.0)
        );
    }

    #[test]
    fn without_refinement_the_negative_answer_only_marks_the_guess_wrong() {
        let (leo, beliefs) = dialog("mark-wrong");
        assert_eq!(
            leo.agent().learner.examples(),
            1,
            "the completed attempt is not an example"
        );
        assert_ne!(
            beliefs.last().unwrap().as_ref().unwrap().0,
            "1:on 2:- 3:-",
            "the punished guess is gone"
        );
    }

    #[test]
    fn a_strategy_change_takes_effect_at_the_next_step_and_is_recorded() {
        let (spec, w) = leo("refine");
        let mut leo = crate::registry::learner(&spec).unwrap();
        let obs = |step: u64| Observation {
            run: spec.run.clone(),
            seq: step + 1,
            step,
            phase: Phase::Training,
            episode: 0,
            state: StateIndex(0),
            actions: w.available_actions(StateIndex(0)),
            undo: None,
            transition: None,
            status: SessionStatus::Running,
            asking: false,
        };
        let (d0, c0) = leo.decide(&obs(0), &[], 0).unwrap();
        assert_eq!((d0.unwrap().strategy.as_ref(), c0), ("refine", None));
        // The Q-learner's strategies are not this learner's: refused at once.
        assert!(leo.set_strategy(&PluginSpec::named("undo")).is_err());
        leo.set_strategy(&PluginSpec::named("mark-wrong")).unwrap();
        assert_eq!(
            leo.strategy_name(),
            "refine",
            "not before the step boundary"
        );
        let (d1, c1) = leo.decide(&obs(1), &[], 0).unwrap();
        let c1 = c1.expect("the change is reported");
        assert_eq!(
            (c1.step, c1.from.as_str(), c1.to.name.as_str()),
            (1, "refine", "mark-wrong")
        );
        assert_eq!(d1.unwrap().strategy, "mark-wrong");
    }
}
