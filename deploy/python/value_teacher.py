"""A simulated teacher written in Python, served as a Tutelage teacher plugin.

It judges each action by a reference Q-function: value iteration over the transition table of
a Gymnasium toy-text task (`env.unwrapped.P`), the same task the experiment teaches. An action
whose value is the best in its state is rewarded (+1), any other punished (-1); like a person,
the teacher answers only some actions (`feedback_probability`), is sometimes wrong
(`error_rate`), and answers after `delay_s` seconds when the run is paced in real time. Each
teacher of an experiment draws its own values from the file's population ranges.

    [teacher]
    model = "python"
    params = { class = "deploy/python/value_teacher.py:ValueTeacher", env = "FrozenLake-v1", is_slippery = false }
    population = { feedback_probability = [0.6, 0.9], error_rate = [0.0, 0.1] }

Every other parameter (`is_slippery`, `map_name`, ...) goes to gymnasium.make, so the teacher
knows the task the learner is taught. docs/python.md gives the whole interface.
"""

import gymnasium as gym
import numpy as np


class ValueTeacher:
    def __init__(self, seed, env, gamma=0.95, feedback_probability=0.8, error_rate=0.05, delay_s=0.5, **env_kwargs):
        if not 0 <= feedback_probability <= 1 or not 0 <= error_rate <= 1:
            raise ValueError("feedback_probability and error_rate are probabilities, in [0, 1]")
        self.rng = np.random.default_rng(seed)
        self.feedback_probability, self.error_rate, self.delay_s = feedback_probability, error_rate, delay_s
        table = gym.make(env, **env_kwargs).unwrapped.P
        self.q = self.values(table, gamma)

    @staticmethod
    def values(table, gamma):
        """Q by value iteration over the table: {state: {action: [(p, next, reward, done)]}}."""
        states = sorted(table)
        v = {s: 0.0 for s in states}
        for _ in range(10_000):
            q = {s: {a: sum(p * (r + (0.0 if done else gamma * v[n])) for p, n, r, done in outs)
                     for a, outs in table[s].items()} for s in states}
            new = {s: max(q[s].values()) for s in states}
            if max(abs(new[s] - v[s]) for s in states) < 1e-10:
                return q
            v = new
        return q

    def answer(self, obs):
        t = obs["transition"]
        if t is None or self.rng.random() >= self.feedback_probability:
            return None
        q = self.q[t["state"]]
        right = q[t["action"]] >= max(q.values()) - 1e-9
        if self.rng.random() < self.error_rate:
            right = not right
        return {"reward": 1.0 if right else -1.0, "delay": self.delay_s}
