"""A Gymnasium task that hangs, for the tests: the corridor of collapsing.py, whose 17th step
never returns in the runs whose floor would give way there (the same runs in any process). Its
time limit (time_limit_s) interrupts it."""
import gymnasium as gym

from collapsing import Doomed


class Stuck(Doomed):
    def step(self, a):
        if self.at_the_fatal_step():
            while True:
                pass
        return super().step(a)


gym.register("Stuck-v0", entry_point=Stuck, max_episode_steps=50)
