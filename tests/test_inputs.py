"""Every input checked where it enters: hyperparameters (numeric strings taken, bad values named), the env's
final observations, predict's observations, a resumed env's size, schedules, inputs far out of scale."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger

from sb3_mapprop import AsyncMAPProp, MAPProp, NonFiniteUpdateError

SMALL = {"n_settle_steps": 3, "policy_kwargs": {"net_arch": [8, 4]}}


class ScaledEnv(gym.Env):
    """Two-dimensional observations and rewards of a chosen size; an episode is truncated after ``length`` steps,
    its final observation ``final`` (NaN: a broken env)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, obs_scale: float = 1.0, reward: float = 1.0, length: int = 50, final: float | None = None) -> None:
        self.obs_scale, self.reward, self.length, self.final = obs_scale, reward, length, final
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.full(2, self.obs_scale), {}

    def step(self, action):
        self.t += 1
        truncated = self.t >= self.length
        value = self.final if truncated and self.final is not None else self.obs_scale * (1 + 0.1 * self.t % 3)
        return np.full(2, value), self.reward, False, truncated, {}


@pytest.mark.parametrize("algo", [MAPProp, AsyncMAPProp])
def test_numeric_strings_from_yaml_are_taken(algo):
    """PyYAML reads ``1e-2`` (no dot) as a string: every numeric hyperparameter takes it."""
    model = algo(
        "MlpPolicy", "CartPole-v1", learning_rate="1e-2", n_steps="4", gamma="0.99", gae_lambda="0.9",
        n_settle_steps="3", temperature="2", lr_anneal_steps="1e3", stats_window_size="10",
    )  # fmt: skip
    assert (model.learning_rate, model.n_steps, model.gamma, model.n_settle_steps) == (0.01, 4, 0.99, 3)
    assert (model.temperature, model.lr_anneal_steps, model._stats_window_size) == (2.0, 1000, 10)
    model.learn(8)


SHARED = [
    "learning_rate",
    "n_steps",
    "gamma",
    "gae_lambda",
    "n_settle_steps",
    "temperature",
    "lr_anneal_steps",
    "stats_window_size",
]
OWN = {
    MAPProp: ["settle_noise", "noise_sample_freq"],
    AsyncMAPProp: ["async_beta", "async_alpha", "async_eps", "async_update_prob"],
}


@pytest.mark.parametrize("algo", [MAPProp, AsyncMAPProp])
@pytest.mark.parametrize("bad", [math.inf, math.nan, None, "abc", True, -1])
def test_every_numeric_hyperparameter_refuses_bad_values_naming_itself(algo, bad):
    for name in SHARED + OWN[algo]:
        if bad == -1 and name in ("gamma", "gae_lambda"):  # in range checks of their own below
            continue
        with pytest.raises(ValueError, match=name):
            algo("MlpPolicy", "CartPole-v1", **{name: bad})
    for name in ("gamma", "gae_lambda"):
        with pytest.raises(ValueError, match=rf"{name} must be a finite number in \[0.0, 1.0\]"):
            algo("MlpPolicy", "CartPole-v1", **{name: 1.5})


@pytest.mark.parametrize("algo", [MAPProp, AsyncMAPProp])
def test_a_non_finite_final_observation_of_a_truncated_episode_is_the_envs_fault(algo):
    env = make_vec_env(lambda: ScaledEnv(length=3, final=math.nan), n_envs=1)
    with pytest.raises(ValueError, match="non-finite observations \\(the terminal_observation of env 0"):
        algo("MlpPolicy", env, n_steps=1, seed=0, **SMALL).learn(10)


@pytest.mark.parametrize("algo", [MAPProp, AsyncMAPProp])
@pytest.mark.parametrize("deterministic", [False, True])
def test_predict_refuses_a_non_finite_observation(algo, deterministic):
    model = algo("MlpPolicy", "CartPole-v1", seed=0, **SMALL)
    with pytest.raises(ValueError, match="observation passed to predict is not finite"):
        model.predict(np.array([0.0, np.nan, 0.0, 0.0], dtype=np.float32), deterministic=deterministic)


@pytest.mark.parametrize("algo", [MAPProp, AsyncMAPProp])
def test_resuming_with_another_number_of_envs_is_refused_at_load(algo, tmp_path):
    model = algo("MlpPolicy", make_vec_env("CartPole-v1", n_envs=1, seed=0), n_steps=2, seed=0, **SMALL).learn(4)
    model.save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=r"n_envs=2: .*force_reset=True"):
        algo.load(tmp_path / "m.zip", env=make_vec_env("CartPole-v1", n_envs=2, seed=0), force_reset=False)
    algo.load(tmp_path / "m.zip", env=make_vec_env("CartPole-v1", n_envs=2, seed=0)).learn(4)  # new episodes: fine


@pytest.mark.parametrize("algo", [MAPProp, AsyncMAPProp])
def test_a_schedule_that_turns_negative_is_refused_before_it_steps_uphill(algo):
    model = algo("MlpPolicy", "CartPole-v1", n_steps=4, seed=0, learning_rate=lambda p: 1e-2 * (p - 0.5), **SMALL)
    with pytest.raises(ValueError, match="the learning_rate schedule gave -"):
        model.learn(64)
    assert model._current_progress_remaining < 0.5


@pytest.mark.parametrize("algo", [MAPProp, AsyncMAPProp])
@pytest.mark.parametrize("kwargs", [{"obs_scale": 1e18}, {"reward": 1e30}, {"obs_scale": 1e39}])
def test_inputs_far_out_of_scale_are_named_not_the_learning_rate(algo, kwargs):
    """Finite inputs far out of scale make the update overflow: the error names them and VecNormalize (1e39 does
    not fit in float32: the networks see inf). The refused step changed no weight."""
    model = algo("MlpPolicy", make_vec_env(lambda: ScaledEnv(**kwargs), n_envs=1), n_steps=1, seed=0, **SMALL)
    latest: list[th.Tensor] = []

    class Weights(BaseCallback):
        """The weights at every env step, before its update."""

        def _on_step(self) -> bool:
            latest[:] = [p.detach().clone() for p in self.model.policy.parameters()]
            return True

    with pytest.raises(NonFiniteUpdateError, match=r"out of scale .*VecNormalize"):
        model.learn(20, callback=Weights())
    assert latest and all(th.equal(a, b) for a, b in zip(latest, model.policy.parameters(), strict=True))


def test_async_units_and_traces_start_fresh_when_sb3_resets_the_env():
    """``learn`` with ``reset_num_timesteps`` resets the env mid-episode: the units, traces and the pending TD error
    of the cut episode do not carry into the new one."""
    model = AsyncMAPProp("MlpPolicy", "CartPole-v1", seed=0, **SMALL).learn(5)
    assert np.abs(model._async_run.units["actor"].hidden).sum() > 0 and model._async_run.pending.any()
    seen = []

    class Probe(BaseCallback):
        def _on_rollout_start(self) -> None:
            run = self.model._async_run
            traces = sum(float(z.abs().sum()) for zs in self.model.traces.weights.values() for z in zs)
            seen.append((run.units["actor"].hidden.copy(), run.units["critic"].momentum.copy(), traces, run.pending.copy()))

        def _on_step(self) -> bool:
            return True

    model.learn(1, callback=Probe())
    hidden, momentum, traces, pending = seen[0]
    assert not hidden.any() and not momentum.any() and traces == 0.0 and not pending.any()


class _Dumps(Logger):
    def __init__(self) -> None:
        super().__init__(folder=None, output_formats=[])
        self.dumps = 0

    def dump(self, step: int = 0) -> None:
        self.dumps += 1
        super().dump(step)


def test_learn_logs_about_every_2000_env_steps_unless_told():
    """From Python, 4 envs of 64-step rollouts: a table every 8 rollouts (2,048 steps), not SB3's 100 (25,600)."""
    model = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=4, seed=0), seed=0, **SMALL)
    model.set_logger(logger := _Dumps())
    model.learn(4096)
    assert logger.dumps == 2
    model.set_logger(logger := _Dumps())
    model.learn(4096, log_interval=4)
    assert logger.dumps == 4
