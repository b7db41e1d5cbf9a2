-- Tutelage's record of experiments: one row per run, per decision, per feedback message.
-- Applied by the recorder at start (sqlx migrations). Timestamps are microseconds since the
-- Unix epoch; *_params columns hold the plugin parameters as JSON objects.

CREATE TABLE experiments (
    name        TEXT PRIMARY KEY,
    created_us  INTEGER NOT NULL
);

CREATE TABLE runs (
    run_id               TEXT PRIMARY KEY,
    experiment           TEXT NOT NULL REFERENCES experiments(name),
    condition            TEXT NOT NULL,
    strategy             TEXT NOT NULL,   -- the strategy the run started with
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
    status               TEXT NOT NULL CHECK (status IN ('running', 'complete', 'gap')),
    gap                  TEXT,            -- the missing sequence numbers, when status = 'gap'
    test_success         INTEGER,         -- 0/1, once the test episode is over
    test_actions         INTEGER,
    started_us           INTEGER NOT NULL,
    finished_us          INTEGER,
    -- Which instance of each service played the run (their liveliness ids; NULL in memory).
    environment_instance TEXT,
    learner_instance     TEXT,
    teacher_instance     TEXT,
    recorder_instance    TEXT,
    goal                 TEXT             -- the task's goal in words, where the world has one (Leo's workspace)
);
CREATE INDEX runs_by_condition ON runs (experiment, condition);

-- One row per decision: the state it was taken in, the action, who chose it, where it led.
CREATE TABLE steps (
    run_id       TEXT NOT NULL REFERENCES runs(run_id),
    step         INTEGER NOT NULL,
    phase        TEXT NOT NULL CHECK (phase IN ('training', 'test')),
    episode      INTEGER NOT NULL,
    state        INTEGER NOT NULL,
    action       INTEGER,                 -- NULL for the decision that ended training
    action_name  TEXT,
    chosen_by    TEXT CHECK (chosen_by IN ('policy', 'undo', 'guidance', 'greedy')),
    strategy     TEXT NOT NULL,           -- the strategy active at this decision
    next_state   INTEGER,
    outcome      TEXT CHECK (outcome IN ('continue', 'goal', 'disaster', 'truncated')),
    env_reward   REAL,
    credited     REAL,                    -- the total reward of the regular Q update
    decided_us   INTEGER NOT NULL DEFAULT 0, -- when the learner decided (0 for sessions played in memory)
    -- What a decision without an action asked for: the end of training, or guidance (refine).
    request      TEXT CHECK (request IN ('end_training', 'ask_guidance')),
    belief       TEXT,                    -- a task learner's best goal hypothesis after the decision
    confidence   REAL,                    -- its likelihood
    PRIMARY KEY (run_id, step)
) WITHOUT ROWID;

CREATE TABLE episodes (
    run_id      TEXT NOT NULL REFERENCES runs(run_id),
    episode     INTEGER NOT NULL,
    phase       TEXT NOT NULL,
    outcome     TEXT NOT NULL,            -- goal, disaster, truncated, or 'ended' (training ended)
    first_step  INTEGER NOT NULL,
    last_step   INTEGER NOT NULL,
    actions     INTEGER NOT NULL,
    PRIMARY KEY (run_id, episode)
) WITHOUT ROWID;

-- Every feedback message as received, apart from the steps, so that a session can be
-- re-examined under another interpretation.
CREATE TABLE feedback (
    run_id         TEXT NOT NULL REFERENCES runs(run_id),
    source         TEXT NOT NULL CHECK (source IN ('simulated', 'human')),
    seq            INTEGER NOT NULL,
    step           INTEGER NOT NULL,      -- the observation it answered (or the client's last seen)
    reward         REAL,
    guidance       INTEGER,
    end_training   INTEGER NOT NULL,
    sent_us        INTEGER NOT NULL,
    received_us    INTEGER NOT NULL,
    PRIMARY KEY (run_id, source, seq)
) WITHOUT ROWID;

-- Which decision the learner credited each reward to.
CREATE TABLE credits (
    run_id        TEXT NOT NULL REFERENCES runs(run_id),
    source        TEXT NOT NULL,
    feedback_seq  INTEGER NOT NULL,
    step          INTEGER NOT NULL,
    reward        REAL NOT NULL,
    credited_at   INTEGER NOT NULL,       -- the decision at which the learner credited it
    PRIMARY KEY (run_id, source, feedback_seq, step)
) WITHOUT ROWID;

CREATE TABLE strategy_changes (
    run_id        TEXT NOT NULL REFERENCES runs(run_id),
    seq           INTEGER NOT NULL,
    step          INTEGER NOT NULL,       -- the first decision under the new strategy
    from_strategy TEXT NOT NULL,
    to_strategy   TEXT NOT NULL,
    to_params     TEXT NOT NULL,
    received_us   INTEGER NOT NULL,
    PRIMARY KEY (run_id, seq)
) WITHOUT ROWID;

-- Messages the recorder refused, with the reason.
CREATE TABLE rejected (
    id           INTEGER PRIMARY KEY,
    key          TEXT NOT NULL,
    reason       TEXT NOT NULL,
    received_us  INTEGER NOT NULL
);

CREATE INDEX credits_by_step ON credits (run_id, step);

-- Steps with the teachers' rewards credited to them (one grouped pass, not a subquery per step).
CREATE VIEW step_rewards AS
SELECT s.*, c.teacher_reward
FROM steps s
LEFT JOIN (SELECT run_id, step, SUM(reward) AS teacher_reward FROM credits GROUP BY run_id, step) c
       ON c.run_id = s.run_id AND c.step = s.step;
