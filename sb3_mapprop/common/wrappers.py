"""Gymnasium wrappers for training MAPProp (and any other agent) on the continuous-control tasks."""

from __future__ import annotations

import functools
import operator

import gymnasium as gym
from gymnasium.wrappers import TransformReward

from sb3_mapprop.common.utils import check_real


class RewardOffset(TransformReward):
    """
    Add a constant to every reward: sb3-contrib ARS's ``alive_bonus_offset`` as a wrapper, for any algorithm.
    With ``offset=-1`` it takes away Hopper's and Walker2d's alive bonus of 1 per step, whose return of
    about 1000 for standing still through the episode is a trap for policy-gradient learners; the RL Zoo's
    ARS trains with it on both.

    Wrap it outside SB3's ``Monitor`` (``make_vec_env(..., wrapper_class=RewardOffset, wrapper_kwargs=...)``,
    or the RL Zoo's ``env_wrapper``, do so) so that the episode returns logged and those of
    ``evaluate_policy`` stay the task's own.

    :param env: the environment
    :param offset: the constant added to each reward
    """

    def __init__(self, env: gym.Env, offset: float = -1.0) -> None:
        self.offset = check_real("offset", offset)
        # a partial, not a lambda: the wrapped env pickles (SubprocVecEnv)
        super().__init__(env, functools.partial(operator.add, self.offset))
