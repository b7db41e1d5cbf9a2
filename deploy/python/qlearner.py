"""A tabular Q-learner written in Python, served as a Tutelage learner plugin.

Algorithm 1 of Thomaz & Breazeal's asymmetric-feedback paper, as a lab would write it in
NumPy: a softmax policy over Q, one Q-learning update per training step on the sum of the
environment's reward and the teacher's (clamped to [-1, 1]), and two interpretations of
feedback, switchable while a run plays:

- ``symmetric``: a punishment is a reward like any other;
- ``undo``: after a step whose reward was below ``threshold``, the next action reverses the
  punished one when the world says how (``obs["undo"]``).

Name it in an experiment file:

    [learner]
    name = "python"
    params = { class = "deploy/python/qlearner.py:QLearner", alpha = 0.3, gamma = 0.75, temperature = 0.1 }

Tutelage makes one instance per run with the run's seed, so a run is a pure function of its
seed in one process or across several. docs/python.md gives the whole interface.
"""

import numpy as np


class QLearner:
    strategies = ("symmetric", "undo")

    def __init__(self, seed, alpha=0.3, gamma=0.75, temperature=0.1):
        if not 0 < alpha <= 1:
            raise ValueError(f"alpha = {alpha} must be in (0, 1]")
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma = {gamma} must be in [0, 1]")
        if temperature <= 0:
            raise ValueError(f"temperature = {temperature} must be above 0")
        self.rng = np.random.default_rng(seed)
        self.alpha, self.gamma, self.temperature = alpha, gamma, temperature
        self.q = {}  # state -> {action: value}
        self.strategy, self.threshold = "symmetric", -0.25
        self.last_reward = None  # the reward credited to the latest action

    def set_strategy(self, name, params):
        params = dict(params)
        self.threshold = float(params.pop("threshold", -0.25))
        if params:
            raise ValueError(f"{name} takes only threshold, not {', '.join(params)}")
        self.strategy = name

    def values(self, state, actions):
        row = self.q.setdefault(state, {})
        return np.array([row.setdefault(a, 0.0) for a in actions])

    def learn(self, t):
        r = t["feedback"] if t["late"] else t["reward"] + (t["feedback"] or 0.0)
        r = min(1.0, max(-1.0, r))
        row = self.q.setdefault(t["state"], {})
        old = row.get(t["action"], 0.0)
        ahead = 0.0 if t["terminal"] else max(self.q.get(t["next_state"], {}).values(), default=0.0)
        row[t["action"]] = old + self.alpha * (r + self.gamma * ahead - old)
        if not t["late"]:
            self.last_reward = r

    def softmax(self, state, actions):
        v = self.values(state, actions) / self.temperature
        p = np.exp(v - v.max())
        return int(actions[self.rng.choice(len(actions), p=p / p.sum())])

    def act(self, obs):
        actions = obs["actions"]
        if obs["test"]:
            v = self.values(obs["state"], actions)
            best = np.flatnonzero(v >= v.max() - 1e-12)
            return int(actions[self.rng.choice(best)]), "greedy"
        last, self.last_reward = self.last_reward, None
        if obs["pointed"]:
            return self.softmax(obs["state"], obs["pointed"]), "guidance"
        if self.strategy == "undo" and last is not None and last < self.threshold and obs["undo"] is not None:
            return obs["undo"], "undo"
        return self.softmax(obs["state"], actions), "policy"
