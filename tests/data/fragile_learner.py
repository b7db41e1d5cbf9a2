"""A Python learner that fails, for the tests: the Q-learner of deploy/python/qlearner.py, which
raises when it is asked for the action of step 17 in some runs (which ones is drawn from the
run's seed, apart from the learner's own stream, so it is the same runs in any process)."""
import numpy as np

from qlearner import QLearner


class Fragile(QLearner):
    def __init__(self, seed, **params):
        super().__init__(seed, **params)
        self.doomed = bool(np.random.default_rng([seed, 17]).random() < 0.5)

    def act(self, obs):
        if self.doomed and obs["step"] == 17:
            raise RuntimeError("the learner lost its table at step 17")
        return super().act(obs)
