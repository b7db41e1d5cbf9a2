-- The experiment's baseline condition, as its file names it (`baseline = "..."`): the one
-- `compare` sets the others against when not told another. Empty for experiments recorded
-- before it was kept (compare then takes the condition named "baseline", else the one running
-- the symmetric strategy, else the first by name).
ALTER TABLE experiments ADD COLUMN baseline TEXT NOT NULL DEFAULT '';
