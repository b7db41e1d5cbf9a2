-- A simulated teacher's delay, the time between the observation it answered and its reaction
-- (µs; NULL when not known, as for a person's feedback and for runs recorded before it was kept).
-- In lockstep the learner credits a reward by it (TAMER's delay window, the `delay-window`
-- rule), so a replay of a lockstep session needs it to credit as the run did.
ALTER TABLE feedback ADD COLUMN delay_us INTEGER;
