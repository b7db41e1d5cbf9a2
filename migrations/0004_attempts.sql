-- Run states and attempts (issue 12). A run ends in exactly one state: complete, gap, aborted
-- (an attempt ended before its session finished: a player died, it stalled) or abandoned (the
-- person teaching it left). A simulated run whose attempt was aborted is played again from its
-- seed as the next attempt: the `Run` row of the retry removes the earlier attempt's rows in
-- the same transaction, so `steps`, `feedback` and the other tables only ever hold the run's
-- current attempt, and `attempts` keeps the history (who played each attempt, how it ended).
--
-- SQLite cannot change a CHECK constraint in place: `runs` is rebuilt. The store applies the
-- migrations with foreign keys off (SQLite cannot turn them off inside the transaction a
-- migration runs in) and checks them afterwards; legacy_alter_table is on so that the rename
-- does not re-check the views, which name `runs`.
PRAGMA legacy_alter_table = ON;
CREATE TABLE runs_new (
    run_id               TEXT PRIMARY KEY,
    experiment           TEXT NOT NULL REFERENCES experiments(name),
    condition            TEXT NOT NULL,
    strategy             TEXT NOT NULL,
    strategy_params      TEXT NOT NULL,
    environment          TEXT NOT NULL,
    environment_params   TEXT NOT NULL,
    learner              TEXT NOT NULL,
    learner_params       TEXT NOT NULL,
    teacher_model        TEXT NOT NULL,
    teacher_params       TEXT NOT NULL,
    teacher_index        INTEGER NOT NULL,
    seed                 INTEGER NOT NULL,
    pacing               TEXT NOT NULL CHECK (pacing IN ('lockstep', 'realtime')),
    wait_ms              INTEGER,
    credit_rule          TEXT NOT NULL,
    max_training_actions INTEGER NOT NULL,
    max_test_actions     INTEGER NOT NULL,
    status               TEXT NOT NULL CHECK (status IN ('running', 'complete', 'gap', 'aborted', 'abandoned')),
    gap                  TEXT,
    test_success         INTEGER,
    test_actions         INTEGER,
    started_us           INTEGER NOT NULL,
    finished_us          INTEGER,
    environment_instance TEXT,
    learner_instance     TEXT,
    teacher_instance     TEXT,
    recorder_instance    TEXT,
    goal                 TEXT,
    attempt              INTEGER NOT NULL DEFAULT 1,  -- the attempt whose rows the tables hold
    reason               TEXT                         -- why it was aborted or abandoned
);
INSERT INTO runs_new (run_id, experiment, condition, strategy, strategy_params, environment,
    environment_params, learner, learner_params, teacher_model, teacher_params, teacher_index, seed,
    pacing, wait_ms, credit_rule, max_training_actions, max_test_actions, status, gap, test_success,
    test_actions, started_us, finished_us, environment_instance, learner_instance, teacher_instance,
    recorder_instance, goal)
SELECT run_id, experiment, condition, strategy, strategy_params, environment,
    environment_params, learner, learner_params, teacher_model, teacher_params, teacher_index, seed,
    pacing, wait_ms, credit_rule, max_training_actions, max_test_actions, status, gap, test_success,
    test_actions, started_us, finished_us, environment_instance, learner_instance, teacher_instance,
    recorder_instance, goal
FROM runs;
DROP TABLE runs;
ALTER TABLE runs_new RENAME TO runs;
CREATE INDEX runs_by_condition ON runs (experiment, condition);

-- Every attempt at every run: who played it and how it ended.
CREATE TABLE attempts (
    run_id               TEXT NOT NULL REFERENCES runs(run_id),
    attempt              INTEGER NOT NULL,
    status               TEXT NOT NULL CHECK (status IN ('running', 'complete', 'gap', 'aborted', 'abandoned')),
    reason               TEXT,
    started_us           INTEGER NOT NULL,
    finished_us          INTEGER,
    environment_instance TEXT,
    learner_instance     TEXT,
    teacher_instance     TEXT,
    recorder_instance    TEXT,
    PRIMARY KEY (run_id, attempt)
) WITHOUT ROWID;
INSERT INTO attempts (run_id, attempt, status, reason, started_us, finished_us, environment_instance,
    learner_instance, teacher_instance, recorder_instance)
SELECT run_id, 1, status, gap, started_us, finished_us, environment_instance, learner_instance,
    teacher_instance, recorder_instance
FROM runs;
PRAGMA legacy_alter_table = OFF;
