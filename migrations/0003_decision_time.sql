-- When each decision was taken (µs since the Unix epoch on the learner's clock; 0 for sessions
-- played in memory): the pace of real-time sessions, and the delay of people's feedback.
ALTER TABLE steps ADD COLUMN decided_us INTEGER NOT NULL DEFAULT 0;

-- The view lists the steps' columns, so it is made again to include the new one.
DROP VIEW step_rewards;
CREATE VIEW step_rewards AS
SELECT s.*, c.teacher_reward
FROM steps s
LEFT JOIN (SELECT run_id, step, SUM(reward) AS teacher_reward FROM credits GROUP BY run_id, step) c
       ON c.run_id = s.run_id AND c.step = s.step;
