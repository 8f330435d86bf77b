"""A :class:`DummyVecEnv` whose per-step copies cost less, with the same results.

SB3's ``DummyVecEnv`` returns ``deepcopy`` of its observation buffer and of its info dicts every step, a
measurable part of an online step on CartPole-v1 (docs: performance). Numeric arrays and info dicts of
immutable values are copied directly here; anything else (an object array, a ``terminal_observation``,
Monitor's ``episode`` dict) still goes through ``deepcopy``, so what a caller receives is an independent copy
exactly as before. Its ``step_wait`` is SB3's loop with those copies taken directly (a single array
observation is its buffer's copy, without building an ``OrderedDict`` and ``dict_to_obs`` each step).
"""

from __future__ import annotations

import copy
from collections import OrderedDict
from typing import Any

import numpy as np
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn
from stable_baselines3.common.vec_env.patch_gym import _patch_env
from stable_baselines3.common.vec_env.util import dict_to_obs

_IMMUTABLE = frozenset({bool, int, float, complex, str, bytes, type(None)})


def _immutable(value: Any) -> bool:
    return type(value) in _IMMUTABLE or (isinstance(value, np.generic) and value.dtype != object)


class _InfoList(list):
    """``DummyVecEnv.buf_infos``: its ``deepcopy`` (taken every step) copies dicts of immutable values
    with ``dict``, the same result as ``deepcopy`` for them."""

    def __deepcopy__(self, memo: dict[int, Any]) -> list[dict[str, Any]]:
        if all(type(info) is dict and all(_immutable(v) for v in info.values()) for info in self):
            return [dict(info) for info in self]
        return [copy.deepcopy(info, memo) for info in self]


class LeanDummyVecEnv(DummyVecEnv):
    """
    ``DummyVecEnv`` with cheaper per-step copies (same observations, rewards, dones and infos, each an
    independent copy). MAPProp wraps an env it is given (not a VecEnv) in it; pass it as
    ``make_vec_env(..., vec_env_cls=LeanDummyVecEnv)`` to get it elsewhere.

    :param env_fns: a list of functions that return environments to vectorize
    """

    def __init__(self, env_fns: list[Any]) -> None:
        super().__init__(env_fns)
        self.buf_infos = _InfoList(self.buf_infos)
        # one numeric array observation (no Dict or Tuple space): the buffer's copy is the observation
        only = self.buf_obs[None] if self.keys == [None] else None  # type: ignore[index]
        self._single: np.ndarray | None = only if only is not None and only.dtype != object else None

    def step_wait(self) -> VecEnvStepReturn:
        """``DummyVecEnv.step_wait``, returning its buffers' copies without numpy's and ``deepcopy``'s
        per-call dispatch (``ndarray.copy``; :class:`_InfoList` copies the infos)."""
        for env_idx in range(self.num_envs):
            obs, self.buf_rews[env_idx], terminated, truncated, self.buf_infos[env_idx] = self.envs[env_idx].step(
                self.actions[env_idx]
            )
            self.buf_dones[env_idx] = terminated or truncated
            self.buf_infos[env_idx]["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[env_idx]:
                self.buf_infos[env_idx]["terminal_observation"] = obs
                obs, self.reset_infos[env_idx] = self.envs[env_idx].reset()
            self._save_obs(env_idx, obs)
        infos = self.buf_infos.__deepcopy__({}) if isinstance(self.buf_infos, _InfoList) else copy.deepcopy(self.buf_infos)
        return self._obs_from_buf(), self.buf_rews.copy(), self.buf_dones.copy(), infos

    def _save_obs(self, env_idx: int, obs: VecEnvObs) -> None:
        if self._single is not None:
            self._single[env_idx] = obs
        else:
            super()._save_obs(env_idx, obs)

    def _obs_from_buf(self) -> VecEnvObs:
        if self._single is not None:
            return self._single.copy()
        if any(buf.dtype == object for buf in self.buf_obs.values()):
            return super()._obs_from_buf()
        return dict_to_obs(self.observation_space, OrderedDict((key, buf.copy()) for key, buf in self.buf_obs.items()))


def wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
    """SB3's wrapping of an env that is not a VecEnv (gymnasium patch, ``Monitor``), in a
    :class:`LeanDummyVecEnv` instead of a ``DummyVecEnv``; a VecEnv is returned as it is."""
    if isinstance(env, VecEnv):
        return env
    env = _patch_env(env)
    if monitor_wrapper and not is_wrapped(env, Monitor):
        if verbose >= 1:
            print("Wrapping the env with a `Monitor` wrapper")
        env = Monitor(env)
    if verbose >= 1:
        print("Wrapping the env in a LeanDummyVecEnv.")
    return LeanDummyVecEnv([lambda: env])
