//! What the services and the commands read of a database: whether the file holds a run (and for
//! good), and the recorded sessions the experimenter's view and `tutelage replay` show, as named
//! rows.

use crate::*;
use sqlx::{QueryBuilder, Sqlite, SqliteConnection};
use tutelage_schemas::RunState;

/// What the file holds of a run that must not be recorded again: a complete run, or a person's
/// run in any final state (a person's session cannot be played again from its seed; it may
/// only be carried on, as a later attempt, by the study that holds their feedback).
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    /// The plan of the experiment it was recorded under.
    pub plan: String,
    /// Its recorded state, as the recorder announced it (`attempt` the recorded attempt).
    pub status: tutelage_schemas::RunStatus,
    /// A person taught it.
    pub person: bool,
    /// The experiment it was recorded under.
    pub experiment: String,
}

/// Which of `runs` the file holds at all, in one query: the recorder asks this of the runs whose
/// `Start`s came together, and [`recorded`] only of those (a query per `Start` was half the
/// time its main task spent on `Start`s in a sweep).
pub async fn known(
    c: &mut SqliteConnection,
    runs: &[&str],
) -> Result<std::collections::HashSet<String>, StoreError> {
    let mut found = std::collections::HashSet::new();
    for chunk in runs.chunks(512) {
        let mut q = QueryBuilder::<Sqlite>::new("SELECT run_id FROM runs WHERE run_id IN (");
        let mut list = q.separated(", ");
        for r in chunk {
            list.push_bind(*r);
        }
        q.push(")");
        let rows: Vec<(String,)> = q.build_query_as().fetch_all(&mut *c).await?;
        found.extend(rows.into_iter().map(|(r,)| r));
    }
    Ok(found)
}

/// The run `run` if it is recorded for good (see [`Recorded`]); `None` for a run the file does not
/// hold, one still running, or a simulated run's gap or abort (those may be played again).
pub async fn recorded(
    c: &mut SqliteConnection,
    run: &tutelage_schemas::RunId,
) -> Result<Option<Recorded>, StoreError> {
    Ok(in_file(c, run).await?.filter(|r| r.for_good()))
}

impl Recorded {
    /// Whether the run must not be recorded again: complete, or a person's run ended.
    pub fn for_good(&self) -> bool {
        match self.status.state {
            RunState::Complete { .. } => true,
            RunState::Running | RunState::Unknown => false,
            _ => self.person,
        }
    }
}

row! {
    /// A run's row as [`in_file`] reads it.
    struct FileHead {
        plan: String,
        attempt: i64,
        status: String,
        reason: Option<String>,
        gap: Option<String>,
        teacher_model: String,
        steps: i64,
        experiment: String,
    }
}

row! {
    /// A complete run's measures as the recorder stored them (`sessions`).
    struct SessionRow {
        unique_states: i64,
        failures: i64,
        failures_before_goal: i64,
        actions_to_goal: Option<i64>,
        actions: i64,
        goals: i64,
        test_success: bool,
        test_actions: i64,
        positive_share_q1: Option<f64>,
        positive_share: Option<f64>,
    }
}

/// What the file holds of `run`, whatever its state (`running`: an attempt that is being
/// recorded, or one cut short by an interruption; its `attempt` is the file's).
pub async fn in_file(
    c: &mut SqliteConnection,
    run: &tutelage_schemas::RunId,
) -> Result<Option<Recorded>, StoreError> {
    let head: Option<FileHead> = sqlx::query_as(
        "SELECT e.plan, r.attempt, r.status, r.reason, r.gap, r.teacher_model, \
         (SELECT COUNT(*) FROM steps s WHERE s.run_id = r.run_id) AS steps, r.experiment \
         FROM runs r JOIN experiments e ON e.name = r.experiment WHERE r.run_id = ?",
    )
    .bind(run.as_str())
    .fetch_optional(&mut *c)
    .await?;
    let Some(FileHead {
        plan,
        attempt,
        status,
        reason,
        gap,
        teacher_model: teacher,
        steps,
        experiment,
    }) = head
    else {
        return Ok(None);
    };
    let reason = reason.unwrap_or_default();
    let state = match status.as_str() {
        "complete" => {
            let m: Option<SessionRow> = sqlx::query_as(
                "SELECT unique_states, failures, failures_before_goal, actions_to_goal, actions, \
                 goals, test_success, test_actions, positive_share_q1, positive_share \
                 FROM sessions WHERE run_id = ?",
            )
            .bind(run.as_str())
            .fetch_optional(&mut *c)
            .await?;
            let Some(m) = m else { return Ok(None) };
            let n = |v: i64| u32::try_from(v).unwrap_or(u32::MAX);
            RunState::Complete {
                measures: tutelage_schemas::Measures {
                    unique_states: n(m.unique_states),
                    failures: n(m.failures),
                    failures_before_goal: n(m.failures_before_goal),
                    actions_to_goal: m.actions_to_goal.map(n),
                    actions: n(m.actions),
                    goals: n(m.goals),
                    test_success: m.test_success,
                    test_actions: n(m.test_actions),
                    first_quarter_positive: m.positive_share_q1,
                    positive_share: m.positive_share,
                },
            }
        }
        "gap" => RunState::Gap {
            missing: gap.unwrap_or_default(),
        },
        "aborted" => RunState::Aborted { reason },
        "abandoned" => RunState::Abandoned { reason },
        _ => RunState::Running,
    };
    Ok(Some(Recorded {
        person: teacher == tutelage_schemas::spec::HUMAN,
        experiment,
        plan,
        status: tutelage_schemas::RunStatus {
            run: run.clone(),
            attempt: u32::try_from(attempt).unwrap_or(0),
            state,
            steps: u64::try_from(steps).unwrap_or(0),
        },
    }))
}

/// The experiments a database holds, by name.
pub async fn experiment_names(c: &mut SqliteConnection) -> Result<Vec<String>, StoreError> {
    Ok(
        sqlx::query_scalar("SELECT name FROM experiments ORDER BY 1")
            .fetch_all(c)
            .await?,
    )
}

row! {
    /// One line of the experimenter's list of recorded sessions.
    #[derive(Debug)]
    pub struct RunSummary {
        pub run_id: String,
        pub experiment: String,
        pub condition: String,
        pub teacher_model: String,
        pub status: String,
        pub test_success: Option<i64>,
        pub test_actions: Option<i64>,
        pub steps: i64,
    }
}

/// The `limit` sessions started last, newest first.
pub async fn recorded_runs(
    c: &mut SqliteConnection,
    limit: u32,
) -> Result<Vec<RunSummary>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT r.run_id, r.experiment, r.condition, r.teacher_model, r.status, r.test_success, r.test_actions, \
         (SELECT COUNT(*) FROM steps s WHERE s.run_id = r.run_id) AS steps \
         FROM runs r ORDER BY r.started_us DESC LIMIT ?",
    )
    .bind(limit)
    .fetch_all(c)
    .await?)
}

row! {
    /// A recorded run's row, as its replay heads it.
    #[derive(Debug)]
    pub struct RunHead {
        pub experiment: String,
        pub condition: String,
        pub strategy: String,
        pub strategy_params: String,
        pub teacher_model: String,
        pub status: String,
        pub test_success: Option<i64>,
        pub test_actions: Option<i64>,
        pub environment: String,
        pub environment_params: String,
        pub learner: String,
        pub learner_params: String,
        pub seed: i64,
        pub max_test_actions: i64,
        /// `lockstep` or `realtime`, and the real-time wait.
        pub pacing: String,
        pub wait_ms: Option<i64>,
        pub credit_rule: String,
        /// The rule's parameters (JSON).
        pub credit_params: String,
    }
}

pub async fn run_head(c: &mut SqliteConnection, run: &str) -> Result<Option<RunHead>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT experiment, condition, strategy, strategy_params, teacher_model, status, test_success, test_actions, \
         environment, environment_params, learner, learner_params, seed, max_test_actions, pacing, wait_ms, credit_rule, credit_params \
         FROM runs WHERE run_id = ?",
    )
    .bind(run)
    .fetch_optional(c)
    .await?)
}

row! {
    /// One recorded step, as the replay shows and `tutelage replay` feeds it.
    #[derive(Debug)]
    pub struct StepRow {
        pub step: i64,
        pub phase: String,
        pub episode: i64,
        pub state: i64,
        pub action: Option<i64>,
        pub action_name: Option<String>,
        pub next_state: Option<i64>,
        pub outcome: Option<String>,
        pub env_reward: Option<f64>,
        pub chosen_by: Option<String>,
        pub decided_us: i64,
    }
}

/// Every step of `run`, in order.
pub async fn steps(c: &mut SqliteConnection, run: &str) -> Result<Vec<StepRow>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT step, phase, episode, state, action, action_name, next_state, outcome, env_reward, chosen_by, decided_us \
         FROM steps WHERE run_id = ? ORDER BY step",
    )
    .bind(run)
    .fetch_all(c)
    .await?)
}

row! {
    /// A feedback message of the teacher's: when it came, what it said, the teacher's delay, the
    /// step it was credited to (the first, if several) and the step its teacher was shown.
    #[derive(Debug)]
    pub struct TeachingRow {
        pub source: String,
        pub seq: i64,
        pub reward: Option<f64>,
        pub guidance: Option<i64>,
        pub received_us: i64,
        /// The step the teacher was shown when they sent it.
        pub shown: Option<i64>,
        pub delay_us: Option<i64>,
        pub credited_step: Option<i64>,
    }
}

/// Every feedback message of `run` (silences too: in lockstep each answer's delay times the
/// decision it came with), in the order the learner received them.
pub async fn teaching(c: &mut SqliteConnection, run: &str) -> Result<Vec<TeachingRow>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT f.source, f.seq, f.reward, f.guidance, f.received_us, f.step AS shown, f.delay_us, \
         (SELECT MIN(c.step) FROM credits c WHERE c.run_id = f.run_id AND c.source = f.source AND c.feedback_seq = f.seq) AS credited_step \
         FROM feedback f WHERE f.run_id = ? ORDER BY f.received_us, f.seq",
    )
    .bind(run)
    .fetch_all(c)
    .await?)
}

row! {
    /// A reward credited to a step (a reward may be credited to several), with the step its
    /// teacher was shown.
    #[derive(Debug)]
    pub struct CreditRow {
        pub step: i64,
        pub reward: f64,
        pub shown: i64,
        pub source: String,
        pub feedback_seq: i64,
    }
}

pub async fn credits(c: &mut SqliteConnection, run: &str) -> Result<Vec<CreditRow>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT c.step, c.reward, f.step AS shown, c.source, c.feedback_seq FROM credits c JOIN feedback f \
         ON f.run_id = c.run_id AND f.source = c.source AND f.seq = c.feedback_seq WHERE c.run_id = ? ORDER BY c.feedback_seq",
    )
    .bind(run)
    .fetch_all(c)
    .await?)
}
