"""A Gymnasium task that fails, for the tests: the corridor of corridor.py, whose floor gives way
at the 17th step of some runs (which ones is drawn from the run's first reset seed, so it is the
same runs in any process). `Doomed` is that draw and the count of steps, which stuck.py shares."""
import gymnasium as gym

from corridor import Corridor


class Doomed(Corridor):
    def __init__(self, length=6):
        super().__init__(length)
        self.steps = 0
        self.doomed = None

    def reset(self, seed=None, options=None):
        obs, info = super().reset(seed=seed)
        if self.doomed is None:
            self.doomed = bool(self.np_random.random() < 0.5)
        return obs, info

    def at_the_fatal_step(self):
        self.steps += 1
        return self.doomed and self.steps == 17


class Collapsing(Doomed):
    def step(self, a):
        if self.at_the_fatal_step():
            raise ValueError("the floor gave way at step 17")
        return super().step(a)


gym.register("Collapsing-v0", entry_point=Collapsing, max_episode_steps=50)
