"""LeanDummyVecEnv: the same steps as SB3's DummyVecEnv, each result an independent copy."""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import SimpleMultiObsEnv
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_mapprop import LeanDummyVecEnv, MAPProp


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, dict):  # Monitor's episode time "t" is wall-clock
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a if k != "t")
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    return type(a) is type(b) and a == b


@pytest.mark.parametrize(
    ("make", "n_envs"),
    [(lambda: gym.make("CartPole-v1"), 2), (lambda: SimpleMultiObsEnv(random_start=True), 1)],
    ids=["cartpole", "dict-obs"],
)
def test_same_steps_as_dummy_vec_env(make: Any, n_envs: int) -> None:
    actions = np.random.default_rng(0).integers(0, 2, size=(400, n_envs))

    def trajectory(cls: type[DummyVecEnv]) -> list[Any]:
        np.random.seed(5)  # SimpleMultiObsEnv draws from numpy's global generator
        env = make_vec_env(make, n_envs=n_envs, seed=3, vec_env_cls=cls)
        return [env.reset(), *(env.step(action) for action in actions)]

    ours, sb3 = trajectory(LeanDummyVecEnv), trajectory(DummyVecEnv)
    assert _equal(ours[0], sb3[0])
    for (obs_a, rew_a, done_a, info_a), (obs_b, rew_b, done_b, info_b) in zip(ours[1:], sb3[1:], strict=True):
        assert _equal(obs_a, obs_b) and _equal(rew_a, rew_b) and _equal(done_a, done_b)
        assert len(info_a) == len(info_b) and all(_equal(a, b) for a, b in zip(info_a, info_b, strict=True))
    # terminal observations and Monitor's episode dicts were compared too
    assert sum(int(step[2].sum()) for step in sb3[1:]) > 3


def test_results_are_independent_copies() -> None:
    env = make_vec_env("CartPole-v1", n_envs=1, seed=0, vec_env_cls=LeanDummyVecEnv)
    env.reset()
    obs, _, _, infos = env.step(np.array([0]))
    kept = obs.copy()
    obs[:] = 99.0
    infos[0]["TimeLimit.truncated"] = "changed"
    assert env.buf_infos[0]["TimeLimit.truncated"] is False
    assert not np.array_equal(env.buf_obs[None], obs) and np.array_equal(env.buf_obs[None], kept)
    next_obs, _, _, _ = env.step(np.array([0]))
    assert next_obs is not obs and not np.shares_memory(next_obs, env.buf_obs[None])


def test_mutable_info_values_are_deep_copied() -> None:
    env = make_vec_env("CartPole-v1", n_envs=1, seed=0, vec_env_cls=LeanDummyVecEnv)
    env.reset()
    env.step(np.array([0]))
    nested = {"inner": [1, 2]}
    env.buf_infos[0]["extra"] = nested
    copied = copy.deepcopy(env.buf_infos)
    assert copied[0]["extra"] == nested and copied[0]["extra"] is not nested
    assert copied[0]["extra"]["inner"] is not nested["inner"]


def test_mapprop_wraps_envs_in_it_and_keeps_a_vec_env() -> None:
    assert isinstance(MAPProp("MlpPolicy", "CartPole-v1", n_steps=4).env, LeanDummyVecEnv)
    assert isinstance(MAPProp("MlpPolicy", gym.make("Pendulum-v1"), n_steps=4).env, LeanDummyVecEnv)
    venv = make_vec_env("CartPole-v1", n_envs=2)
    model = MAPProp("MlpPolicy", venv, n_steps=4)
    assert model.env is venv and type(venv) is DummyVecEnv
    model.learn(64)  # Monitor's episode statistics still reach SB3's buffer through it
    lean = MAPProp("MlpPolicy", "CartPole-v1", n_steps=4, seed=0).learn(400)
    assert len(lean.ep_info_buffer) > 0
