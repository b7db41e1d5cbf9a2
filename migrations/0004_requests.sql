-- What a decision without an action asked for: 'end_training' (the teacher ended training) or
-- 'ask_guidance' (the refine strategy paused to ask the teacher which object to use).
ALTER TABLE steps ADD COLUMN request TEXT CHECK (request IN ('end_training', 'ask_guidance'));

DROP VIEW step_rewards;
CREATE VIEW step_rewards AS
SELECT s.*, c.teacher_reward
FROM steps s
LEFT JOIN (SELECT run_id, step, SUM(reward) AS teacher_reward FROM credits GROUP BY run_id, step) c
       ON c.run_id = s.run_id AND c.step = s.step;
