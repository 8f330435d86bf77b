"""Every option at a non-default value, through ``learn()``: it changes what is learned, and the compiled
learner, the generic learner and the torch backend agree on it. Every AsyncMAPProp parameter survives
save/load; its policy's returned state is the phases run directly."""

from __future__ import annotations

import copy
import functools

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_mapprop import AsyncMAPProp, MAPProp
from sb3_mapprop.async_mapprop.state import UnitState
from sb3_mapprop.common.backends import Backend, CompiledOnlineLearner, KernelBackend

BASE = {"n_steps": 4, "seed": 0, "policy_kwargs": {"net_arch": [8, 4]}}
OPTIONS = {
    "learning_rate": 3e-2,
    "gamma": 0.9,
    "gae_lambda": 0.5,
    "n_settle_steps": 4,
    "actor_settle_lr": [0.03, 0.02],
    "critic_settle_lr": [0.02, 0.01],
    "actor_variances": [0.05, 0.2, 0.1],
    "critic_variances": [0.05, 0.2, 0.3],
    "temperature": 1.2,
    "actor_lr_scales": [2.0, 1e-2, 1e-3],
    "critic_lr_scales": [1.0, 1e-2, 1e-3],
    "actor_lr_scales_end": [0.1, 1e-4, 1e-5],
    "critic_lr_scales_end": [0.1, 1e-4, 1e-5],
    "critic_rule": "reference",
    "noise_sample_freq": 3,
}
# options that act only together with another one
PAIRED = {"actor_lr_scales_end": {"lr_anneal_steps": 20}, "critic_lr_scales_end": {"lr_anneal_steps": 20}}


def learned(monkeypatch: pytest.MonkeyPatch | None, fast: bool, **kwargs) -> list[th.Tensor]:
    """The weights after 32 steps of CartPole (2 envs); with ``monkeypatch``, the compiled backend hands out
    the generic learner."""
    if monkeypatch is not None:
        monkeypatch.setattr(KernelBackend, "online_learner", Backend.online_learner)
    policy_kwargs = {**BASE["policy_kwargs"], "use_fast_kernel": fast}
    model = MAPProp(
        "MlpPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), **{**BASE, **kwargs, "policy_kwargs": policy_kwargs}
    )
    if monkeypatch is None and fast:
        learner = model.policy.backend.online_learner(model._online_settings, model.traces, model._rate_plan())
        assert isinstance(learner, CompiledOnlineLearner)  # the path under test is the compiled one
    model.learn(32)
    if monkeypatch is not None:
        monkeypatch.undo()
    return [p.detach().clone() for p in model.policy.parameters()]


@functools.cache
def default_run(fast: bool) -> list[th.Tensor]:
    """The weights at the defaults (the same for every option)."""
    return learned(None, fast)


@pytest.mark.parametrize("name", sorted(OPTIONS))
def test_an_option_at_a_non_default_value_is_learned_with_on_every_path(name, monkeypatch):
    kwargs = {name: OPTIONS[name], **PAIRED.get(name, {})}
    compiled, default = learned(None, True, **kwargs), default_run(True)
    assert any(not th.equal(a, b) for a, b in zip(compiled, default, strict=True)), f"{name} changed nothing"
    generic = learned(monkeypatch, True, **kwargs)
    assert all(th.equal(a, b) for a, b in zip(compiled, generic, strict=True)), "compiled and generic learners differ"
    torch_run, torch_default = learned(None, False, **kwargs), default_run(False)
    assert any(not th.equal(a, b) for a, b in zip(torch_run, torch_default, strict=True)), f"torch ignores {name}"
    for a, b in zip(compiled, torch_run, strict=True):  # float32 rounding of two implementations, amplified by Adam
        assert th.allclose(a, b, atol=5e-3, rtol=5e-3)


ASYNC_NON_DEFAULT = dict(
    learning_rate=2e-2,
    n_steps=2,
    gamma=0.95,
    gae_lambda=0.9,
    n_settle_steps=4,
    actor_settle_lr=(0.02, 0.04),
    critic_settle_lr=(0.01, 0.03),
    actor_variances=(0.05, 0.15, 0.2),
    critic_variances=(0.02, 0.07, 0.09),
    temperature=1.3,
    actor_lr_scales=(0.9, 2e-3, 3e-4),
    critic_lr_scales=(1.5, 1e-3, 1e-4),
    actor_lr_scales_end=(0.2, 1e-4, 1e-5),
    critic_lr_scales_end=(0.3, 1e-4, 1e-5),
    lr_anneal_steps=1000,
    async_beta=0.6,
    async_alpha=500.0,
    async_eps=1e-4,
    async_schedule="random",
    async_update_prob=0.7,
    async_trace_discount="tick",
)


def test_every_async_setting_survives_save_and_load(tmp_path):
    model = AsyncMAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), seed=1, **ASYNC_NON_DEFAULT)
    model.learn(20)
    model.save(tmp_path / "m.zip")
    loaded = AsyncMAPProp.load(tmp_path / "m.zip", env=copy.deepcopy(model.get_env()), force_reset=False)
    for key, value in ASYNC_NON_DEFAULT.items():
        got = getattr(loaded, key)
        assert (list(got) if isinstance(value, tuple) else got) == (list(value) if isinstance(value, tuple) else value), key
    assert loaded.policy.async_settings == model.policy.async_settings == model.async_settings()
    assert loaded.policy.async_step_sizes == [0.02, 0.04]
    model.learn(20, reset_num_timesteps=False)
    loaded.learn(20, reset_num_timesteps=False)
    assert all(th.equal(a, b) for a, b in zip(model.policy.parameters(), loaded.policy.parameters(), strict=True))


def test_the_async_policys_state_is_its_phases_run_directly():
    """``predict``'s returned hidden values are N' sampled ticks then N' clamped ticks of the backend's phase from
    the given state, with the same draws; the action is the output's value after them."""
    model = AsyncMAPProp("MlpPolicy", "Pendulum-v1", seed=0, n_settle_steps=3, policy_kwargs={"net_arch": [8, 4]})
    policy = model.policy
    obs = np.array([[0.5, -0.2, 0.3], [0.1, 0.9, -1.0]], dtype=np.float32)
    _, state = policy.predict(obs, None, np.ones(2, dtype=bool))
    th.manual_seed(7)
    actions, new_state = policy.predict(obs, state, np.zeros(2, dtype=bool))
    th.manual_seed(7)
    rng = np.random.default_rng(int(th.randint(0, 2**31 - 1, (1,)).item()))
    units = UnitState.zeros(policy.actor, 2)
    units.hidden[:] = np.concatenate(state, axis=1)
    events = np.zeros(policy.actor.n_layers, dtype=bool)
    for clamped in (False, True):
        policy.backend.async_phase(
            "actor", obs, units, policy.async_settings, list(policy.async_step_sizes), clamped, 0.0, None, events, rng=rng
        )
    np.testing.assert_array_equal(np.concatenate(new_state, axis=1), units.hidden)
    np.testing.assert_array_equal(actions, np.clip(policy.output_actions(units.output), -2.0, 2.0))
    assert not np.array_equal(units.hidden, np.concatenate(state, axis=1))  # the phases moved the units
