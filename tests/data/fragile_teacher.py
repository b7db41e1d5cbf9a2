"""A Python teacher that fails, for the tests: the value teacher of deploy/python/value_teacher.py,
which raises when it is asked about step 17 in some runs (which ones is drawn from the run's seed,
apart from the teacher's own stream, so it is the same runs in any process)."""
import numpy as np

from value_teacher import ValueTeacher


class Fragile(ValueTeacher):
    def __init__(self, seed, **params):
        super().__init__(seed, **params)
        self.doomed = bool(np.random.default_rng([seed, 17]).random() < 0.5)

    def answer(self, obs):
        if self.doomed and obs["step"] == 17:
            raise ZeroDivisionError("the teacher lost count at step 17")
        return super().answer(obs)
