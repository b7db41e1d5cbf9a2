-- An experiment is bound to the plan it was run from: the fingerprint of its file's content
-- (Experiment::plan_hash). A run of another plan under the same name is refused by the
-- recorder. Experiments recorded before this migration have an empty plan (any is accepted).
ALTER TABLE experiments ADD COLUMN plan TEXT NOT NULL DEFAULT '';
