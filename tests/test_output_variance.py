"""A learned output variance (``output_variance_lr_scale > 0``): its rule, both backends, save and load, refusals."""

from __future__ import annotations

import copy
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_mapprop import MAPProp
from sb3_mapprop.common.coagent import gaussian_log_prob, log_variance_score
from sb3_mapprop.mapprop.mapprop import OUTPUT_VARIANCE_RANGE

LEARNED = dict(n_steps=8, seed=0, actor_variances=[0.05, 0.1, 0.5], output_variance_lr_scale=1.0)


def pendulum_model(**kwargs) -> MAPProp:
    return MAPProp("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2, seed=0), **{**LEARNED, **kwargs})


def test_the_score_is_the_derivative_of_the_log_density_by_the_log_variance():
    gen = th.Generator().manual_seed(0)
    mean, action = th.randn(5, 3, generator=gen, dtype=th.float64), th.randn(5, 3, generator=gen, dtype=th.float64)
    log_var = th.tensor(np.log(0.3), dtype=th.float64, requires_grad=True)
    log_prob = th.distributions.Normal(mean, th.exp(0.5 * log_var)).log_prob(action).sum(-1)
    (grad,) = th.autograd.grad(log_prob.sum(), log_var)
    score = log_variance_score(action.numpy(), mean.numpy(), 0.3)
    assert score.shape == (5, 1)
    assert np.isclose(score.sum(), grad.item(), rtol=1e-9)
    # what the kernels store is the head's own log-probability
    np.testing.assert_allclose(gaussian_log_prob(action, mean, 0.3).numpy(), log_prob.detach().numpy(), rtol=1e-12)
    assert not np.allclose(score, 0.0)


def test_the_per_unit_score_is_the_derivative_by_each_units_log_variance():
    gen = th.Generator().manual_seed(1)
    mean, action = th.randn(5, 3, generator=gen, dtype=th.float64), th.randn(5, 3, generator=gen, dtype=th.float64)
    variance = np.array([0.1, 0.3, 2.0])
    log_var = th.tensor(np.log(variance), dtype=th.float64, requires_grad=True)
    log_prob = th.distributions.Normal(mean, th.exp(0.5 * log_var)).log_prob(action).sum(-1)
    (grad,) = th.autograd.grad(log_prob.sum(), log_var)
    score = log_variance_score(action.numpy(), mean.numpy(), variance, per_unit=True)
    assert score.shape == (5, 3)
    np.testing.assert_allclose(score.sum(0), grad.numpy(), rtol=1e-9)
    # the head's log-probability with a variance per unit, for torch tensors and numpy arrays
    expected, per_unit = log_prob.detach().numpy(), variance.astype(np.float32)
    np.testing.assert_allclose(gaussian_log_prob(action.float(), mean.float(), per_unit).numpy(), expected, rtol=1e-5)
    np.testing.assert_allclose(gaussian_log_prob(action.numpy(), mean.numpy(), per_unit), expected, rtol=1e-5)


class QuadraticCost(gym.Env):
    """One-step episodes, a fixed observation, reward ``-|A|^2``: any exploration noise costs reward."""

    observation_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    action_space = spaces.Box(-10.0, 10.0, (2,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.full(3, 0.5, dtype=np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.full(3, 0.5, dtype=np.float32), -float(np.sum(np.square(action))), True, False, {}


def test_the_variance_shrinks_where_any_noise_costs_reward():
    """Noise only lowers the reward, so REINFORCE on the log variance must lower the variance."""
    model = MAPProp("MlpPolicy", QuadraticCost(), **{**LEARNED, "actor_variances": [0.05, 0.1, 1.0]})
    model.learn(2000)
    variance = model.policy.actor.head.variance
    assert variance < 0.5
    assert model.policy.backend.kernels["actor"].out_var == pytest.approx(variance)  # type: ignore[attr-defined]
    assert model.actor_variances[-1] == variance == model.policy.actor_variances[-1]


def test_the_compiled_and_torch_backends_learn_the_same_variance():
    fast, reference = pendulum_model(), pendulum_model(policy_kwargs={"use_fast_kernel": False})
    fast.learn(128)
    reference.learn(128)
    assert fast.policy.actor.head.variance != 0.5
    # float32 rounding of two implementations, amplified by Adam
    assert fast.policy.actor.head.variance == pytest.approx(reference.policy.actor.head.variance, rel=1e-2)


def test_the_learned_variance_and_its_adam_survive_save_and_load_and_resume_exactly(tmp_path):
    model = pendulum_model()
    model.learn(160)
    model.save(tmp_path / "m.zip")
    resumed = MAPProp.load(tmp_path / "m.zip", env=copy.deepcopy(model.get_env()), force_reset=False)
    assert resumed.policy.actor.head.variance == model.policy.actor.head.variance
    assert resumed.output_variance_optimizer.state_dict() == model.output_variance_optimizer.state_dict()
    np.testing.assert_array_equal(resumed.output_variance_trace, model.output_variance_trace)
    model.learn(160, reset_num_timesteps=False)
    resumed.learn(160, reset_num_timesteps=False)
    assert resumed.policy.actor.head.variance == model.policy.actor.head.variance
    for a, b in zip(model.policy.parameters(), resumed.policy.parameters(), strict=True):
        assert th.equal(a, b)


class EveryRollout(BaseCallback):
    """Calls ``fn`` at every rollout's start."""

    def __init__(self, fn: Callable[[], object]) -> None:
        super().__init__()
        self.fn = fn

    def _on_rollout_start(self) -> None:
        self.fn()

    def _on_step(self) -> bool:
        return True


def test_the_variance_is_logged_and_kept_in_its_range(tmp_path):
    # Adam steps of about 0.5 down to the floor; small hidden variances keep the settling stable there
    kwargs = {**LEARNED, "output_variance_lr_scale": 50.0, "actor_variances": [0.01, 0.01, 1.0]}
    model = MAPProp("MlpPolicy", QuadraticCost(), **kwargs)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    seen: list[float] = []
    model.learn(400, callback=EveryRollout(lambda: seen.append(model.policy.actor.head.variance)), log_interval=10)
    assert min(seen) == pytest.approx(OUTPUT_VARIANCE_RANGE[0])  # reached, not passed
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert "train/output_variance" in header


def test_a_fixed_variance_stays_fixed_and_saves_nothing_more():
    model = pendulum_model(output_variance_lr_scale=0.0)
    model.learn(64)
    assert model.policy.actor.head.variance == 0.5
    assert set(model.get_parameters()) == {"policy", "policy.optimizer"}


def test_the_parameters_carry_the_variance_to_another_model():
    """What the benchmarks' checkpoints use: ``get_parameters`` into ``set_parameters`` of a fresh model."""
    model, other = pendulum_model(), pendulum_model(seed=1)
    model.learn(128)
    other.set_parameters(model.get_parameters())
    assert other.policy.actor.head.variance == model.policy.actor.head.variance != 0.5
    assert other.policy.backend.kernels["actor"].out_var == model.policy.actor.head.variance  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("env_id", "scale", "message"),
    [("CartPole-v1", 1.0, "needs a Box action space"), ("Pendulum-v1", -1.0, "output_variance_lr_scale must be")],
)
def test_a_learned_variance_is_refused_where_it_has_no_meaning(env_id, scale, message):
    with pytest.raises(ValueError, match=message):
        MAPProp("MlpPolicy", env_id, output_variance_lr_scale=scale)


def test_a_non_finite_variance_step_is_skipped():
    model = pendulum_model()
    model.learn(64)
    variance, trace = model.policy.actor.head.variance, model.output_variance_trace.copy()
    model.rollout_buffer.advantages[3] = np.nan
    model._learn_output_variance()
    assert model.policy.actor.head.variance == variance
    np.testing.assert_array_equal(model.output_variance_trace, trace)


class FirstDimensionCost(QuadraticCost):
    """As :class:`QuadraticCost`, but only the first action dimension costs: reward ``-A_0^2``."""

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.full(3, 0.5, dtype=np.float32), -float(action[0] ** 2), True, False, {}


PER_ACTION = {**LEARNED, "actor_variances": [0.05, 0.1, 1.0], "output_variance_per_action": True}


def test_a_variance_per_action_dimension_shrinks_only_where_its_noise_costs():
    model = MAPProp("MlpPolicy", FirstDimensionCost(), **PER_ACTION)
    model.learn(2000)
    variance = model.policy.actor.head.variance
    assert variance.shape == (2,)
    assert variance[0] < 0.5 < variance[1]
    np.testing.assert_allclose(model.policy.backend.kernels["actor"].out_var, variance)  # type: ignore[attr-defined]
    assert model.actor_variances[-1] == pytest.approx(float(np.mean(variance)))


def test_a_shared_variance_learns_as_one_where_a_per_action_one_would_not():
    """The same task with one variance: both dimensions' noise is one, so it falls with the first's cost."""
    model = MAPProp("MlpPolicy", FirstDimensionCost(), **{**PER_ACTION, "output_variance_per_action": False})
    model.learn(2000)
    assert np.ndim(model.policy.actor.head.variance) == 0
    assert model.policy.actor.head.variance < 1.0


class TrackTarget(gym.Env):
    """Eight-step episodes with random observations; reward ``-|A - S_{:2}|^2``: a task with 2 action dimensions."""

    observation_space = spaces.Box(-3.0, 3.0, (3,), dtype=np.float32)
    action_space = spaces.Box(-3.0, 3.0, (2,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t, self.obs = 0, self.np_random.normal(size=3).astype(np.float32)
        return self.obs, {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward = -float(np.sum(np.square(action - self.obs[:2])))
        self.t, self.obs = self.t + 1, self.np_random.normal(size=3).astype(np.float32)
        return self.obs, reward, False, self.t == 8, {}


def tracking_model(**kwargs) -> MAPProp:
    env = make_vec_env(TrackTarget, n_envs=2, seed=0)
    return MAPProp("MlpPolicy", env, **{**LEARNED, "output_variance_per_action": True, **kwargs})


def test_the_compiled_and_torch_backends_learn_the_same_variances_per_action():
    fast, reference = tracking_model(), tracking_model(policy_kwargs={"use_fast_kernel": False})
    assert type(fast.policy.backend).__name__ != type(reference.policy.backend).__name__
    fast.learn(128)
    reference.learn(128)
    variance = fast.policy.actor.head.variance
    assert variance.shape == (2,) and variance[0] != variance[1]
    # float32 rounding of two implementations, amplified by Adam
    np.testing.assert_allclose(variance, reference.policy.actor.head.variance, rtol=1e-2)


def test_the_variances_per_action_survive_save_and_load_and_resume_exactly(tmp_path):
    model = tracking_model()
    model.learn(160)
    model.save(tmp_path / "m.zip")
    resumed = MAPProp.load(tmp_path / "m.zip", env=copy.deepcopy(model.get_env()), force_reset=False)
    np.testing.assert_array_equal(resumed.policy.actor.head.variance, model.policy.actor.head.variance)
    np.testing.assert_array_equal(resumed.output_variance_trace, model.output_variance_trace)
    model.learn(160, reset_num_timesteps=False)
    resumed.learn(160, reset_num_timesteps=False)
    np.testing.assert_array_equal(resumed.policy.actor.head.variance, model.policy.actor.head.variance)
    for a, b in zip(model.policy.parameters(), resumed.policy.parameters(), strict=True):
        assert th.equal(a, b)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"output_variance_lr_scale": 0.0}, ValueError, "output_variance_per_action=True .* output_variance_lr_scale > 0"),
        ({"output_variance_per_action": "yes"}, TypeError, "output_variance_per_action must be True or False"),
    ],
)
def test_a_variance_per_action_is_refused_without_learning_or_a_boolean(kwargs, error, message):
    with pytest.raises(error, match=message):
        tracking_model(**kwargs)
