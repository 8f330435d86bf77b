"""Reward wrappers tried in the learning benchmarks (the zoo's ``env_wrapper`` takes them by module path).

The Monitor sits below every ``env_wrapper``, so the episode returns the benchmarks report are the env's own.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym


class StepPenalty(gym.RewardWrapper):
    """
    Subtract a constant from every reward: the learner's critic, which starts near 0, is then optimistic about
    states it has not seen, and keeping still is no longer free.

    :param env: the environment
    :param penalty: what each step costs, >= 0
    """

    def __init__(self, env: gym.Env, penalty: float = 0.1) -> None:
        if not penalty >= 0:
            raise ValueError(f"penalty must be >= 0, got {penalty}")
        super().__init__(env)
        self.penalty = float(penalty)

    def reward(self, reward: SupportsFloat) -> Any:
        return float(reward) - self.penalty
