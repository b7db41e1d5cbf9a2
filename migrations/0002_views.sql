-- The paper's per-session measures (Table I) and the teacher's feedback profile, as views, so
-- that every number `tutelage compare` prints can be had with plain SQL. Only complete runs count.

-- The measures of each complete session as the recorder computed them when the run completed:
-- a cache of `session_measures` below (a test checks that the two agree on every session), so
-- that a comparison over thousands of sessions reads one small table.
CREATE TABLE sessions (
    run_id                TEXT PRIMARY KEY REFERENCES runs(run_id),
    experiment            TEXT NOT NULL,
    condition             TEXT NOT NULL,
    unique_states         INTEGER NOT NULL,
    failures              INTEGER NOT NULL,
    failures_before_goal  INTEGER NOT NULL,
    actions_to_goal       INTEGER,
    actions               INTEGER NOT NULL,
    goals                 INTEGER NOT NULL,
    test_success          INTEGER NOT NULL,
    test_actions          INTEGER NOT NULL,
    positive_share_q1     REAL
);
CREATE INDEX sessions_by_condition ON sessions (experiment, condition);

-- One row per complete session.
CREATE VIEW session_measures AS
WITH tr AS (
    SELECT run_id, step, state, outcome FROM steps WHERE phase = 'training' AND action IS NOT NULL
),
fg AS (
    SELECT run_id, MIN(step) AS first_goal FROM tr WHERE outcome = 'goal' GROUP BY run_id
),
agg AS (
    SELECT tr.run_id,
           COUNT(DISTINCT tr.state)                                                          AS unique_states,
           SUM(tr.outcome = 'disaster')                                                      AS failures,
           SUM(tr.outcome = 'disaster' AND (fg.first_goal IS NULL OR tr.step < fg.first_goal)) AS failures_before_goal,
           CASE WHEN fg.first_goal IS NULL THEN NULL ELSE SUM(tr.step <= fg.first_goal) END  AS actions_to_goal,
           COUNT(*)                                                                          AS actions,
           SUM(tr.outcome = 'goal')                                                          AS goals
    FROM tr LEFT JOIN fg ON fg.run_id = tr.run_id
    GROUP BY tr.run_id
),
fb AS (
    SELECT c.run_id,
           AVG(c.reward > 0)                                                    AS positive_share,
           AVG(CASE WHEN c.step < (a.actions + 3) / 4 THEN c.reward > 0 END)    AS positive_share_q1,
           SUM(CASE WHEN c.step < (a.actions + 3) / 4 THEN c.reward > 0 END)    AS positive_q1,
           SUM(CASE WHEN c.step < (a.actions + 3) / 4 THEN c.reward < 0 END)    AS negative_q1,
           COUNT(DISTINCT c.step)                                               AS rewarded_steps,
           SUM(c.credited_at > c.step + 1)                                      AS credited_late
    FROM credits c JOIN agg a ON a.run_id = c.run_id
    GROUP BY c.run_id
),
gd AS (
    SELECT run_id, SUM(guidance IS NOT NULL) AS guidance_events FROM feedback GROUP BY run_id
)
SELECT r.run_id, r.experiment, r.condition, r.strategy, r.teacher_index, r.seed,
       a.unique_states, a.failures, a.failures_before_goal, a.actions_to_goal, a.actions, a.goals,
       r.test_success, r.test_actions,
       fb.positive_share, fb.positive_share_q1,
       COALESCE(fb.positive_q1, 0) AS positive_q1, COALESCE(fb.negative_q1, 0) AS negative_q1,
       1.0 - COALESCE(fb.rewarded_steps, 0) * 1.0 / a.actions AS silent_share,
       COALESCE(gd.guidance_events, 0) AS guidance_events,
       COALESCE(fb.credited_late, 0) AS credited_late,
       (SELECT COUNT(*) FROM strategy_changes s WHERE s.run_id = r.run_id) AS strategy_changes,
       json_extract(r.teacher_params, '$.positive_bias')        AS positive_bias,
       json_extract(r.teacher_params, '$.feedback_probability') AS feedback_probability,
       json_extract(r.teacher_params, '$.error_rate')           AS error_rate
FROM runs r JOIN agg a ON a.run_id = r.run_id
LEFT JOIN fb ON fb.run_id = r.run_id
LEFT JOIN gd ON gd.run_id = r.run_id
WHERE r.status = 'complete';

-- Leonardo's task learning: per complete session in a world with a goal parameter, the step at
-- which the learner's best hypothesis first was the true goal, and what it took to get there:
-- demonstrations (episodes in which the teacher guided: the first teaching and every
-- refinement) and feedback turns (the teacher's yes/no answers), both up to that step.
CREATE VIEW workspace_sessions AS
WITH conv AS (
    SELECT s.run_id, MIN(s.step) AS step
    FROM runs r JOIN steps s ON s.run_id = r.run_id
    WHERE r.goal IS NOT NULL AND s.belief = r.goal
    GROUP BY s.run_id
)
SELECT r.run_id, r.experiment, r.condition, r.goal, conv.step AS converged_step,
       (SELECT COUNT(DISTINCT st.episode) FROM feedback f JOIN steps st ON st.run_id = f.run_id AND st.step = f.step
        WHERE f.run_id = r.run_id AND f.guidance IS NOT NULL AND (conv.step IS NULL OR f.step <= conv.step)) AS demonstrations,
       (SELECT COUNT(*) FROM feedback f
        WHERE f.run_id = r.run_id AND f.reward IS NOT NULL AND (conv.step IS NULL OR f.step <= conv.step)) AS turns
FROM runs r LEFT JOIN conv ON conv.run_id = r.run_id
WHERE r.goal IS NOT NULL AND r.status = 'complete';

-- One row per session and measure: the kitchen's measures from the `sessions` table, Leo's from
-- `workspace_sessions` (converged sessions only): the shape `tutelage compare` reads. A session
-- that never reached the goal has no 'actions_to_goal' row.
CREATE VIEW measure_values AS
          SELECT run_id, experiment, condition, 'unique_states'        AS measure, unique_states        AS value FROM sessions
UNION ALL SELECT run_id, experiment, condition, 'failures',                       failures                       FROM sessions
UNION ALL SELECT run_id, experiment, condition, 'failures_before_goal',           failures_before_goal           FROM sessions
UNION ALL SELECT run_id, experiment, condition, 'actions_to_goal',                actions_to_goal                FROM sessions WHERE actions_to_goal IS NOT NULL
UNION ALL SELECT run_id, experiment, condition, 'actions',                        actions                        FROM sessions
UNION ALL SELECT run_id, experiment, condition, 'test_actions',                   test_actions                   FROM sessions
UNION ALL SELECT run_id, experiment, condition, 'demonstrations',                 demonstrations                 FROM workspace_sessions WHERE converged_step IS NOT NULL
UNION ALL SELECT run_id, experiment, condition, 'turns',                          turns                          FROM workspace_sessions WHERE converged_step IS NOT NULL;

-- Per condition and measure: the count, the mean and the sample variance (sd = its square root).
CREATE VIEW condition_measures AS
SELECT experiment, condition, measure,
       COUNT(*) AS n,
       AVG(value) AS mean,
       (SUM(value * value) - SUM(value) * SUM(value) * 1.0 / COUNT(*)) / (COUNT(*) - 1) AS variance
FROM measure_values
GROUP BY experiment, condition, measure;
