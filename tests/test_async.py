"""Asynchronous MAP propagation (AsyncMAPProp, Algorithm 3): Theorem 2, the stateful policy, save/load, schedules."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from benchmarks import single_step as theorem2
from benchmarks.common import mapprop_kwargs
from sb3_mapprop import AsyncMAPProp, MAPProp

ROOT = Path(__file__).resolve().parent.parent

SMALL = dict(n_settle_steps=5, gae_lambda=0.99, policy_kwargs={"net_arch": [8, 4]})


def params_of(model: AsyncMAPProp | MAPProp) -> list[th.Tensor]:
    return [p.detach().clone() for p in model.policy.parameters()]


# ------------------------------------------------------------------------------------------ Theorem 2
@pytest.mark.parametrize("index", [0, 1])
def test_the_exact_chain_of_theorem_2_samples_the_feedforward_distribution(index):
    """Eq. 10's chain (H drawn from Pr(H | S, A) by importance resampling) has P(A | S) as its stationary
    distribution: its histogram after burn-in is within total variation 0.04 of the forward sampler's
    (20k chain steps: the sampling error measured over seeds is 0.001-0.015). The mean-field policy is
    0.1-0.2 away, so the bound tells the marginal from an approximation that ignores the hidden noise."""
    policy = theorem2.tiny_policy()
    state = theorem2.STATES[index]
    target = theorem2.feedforward_distribution(policy, state, 200_000, seed=100 + index)
    chain = theorem2.exact_chain(policy, state, 20_000, pool=50_000, seed=200 + index)
    assert theorem2.total_variation(chain, target) < 0.04
    assert theorem2.total_variation(theorem2.mean_field_distribution(policy, state), target) > 0.1


def test_the_map_chain_the_algorithm_runs_stays_near_the_feedforward_distribution():
    """Eq. 11's MAP chain (Algorithm 3's sampled phase) only approximates P(A | S): measured 0.08-0.15 in
    total variation on this network (docs/reproduction.md); a loose sanity bound of 0.3."""
    policy = theorem2.tiny_policy()
    for index, state in enumerate(theorem2.STATES):
        target = theorem2.feedforward_distribution(policy, state, 100_000, seed=100 + index)
        ticks = theorem2.map_chain_ticks(policy, state, 3000, seed=300 + index)
        assert theorem2.total_variation(ticks, target) < 0.3
        assert min(ticks) > 0  # a chain, not a fixed point: every action keeps being visited


# ---------------------------------------------------------------------------------- the stateful policy
def test_predict_carries_the_hidden_values_and_resets_them_per_env_at_episode_start():
    model = AsyncMAPProp("MlpPolicy", "CartPole-v1", seed=0, **SMALL)
    obs = np.random.default_rng(0).standard_normal((2, 4)).astype(np.float32)
    _, fresh = model.predict(obs, None, np.ones(2, dtype=bool), deterministic=True)
    assert [h.shape for h in fresh] == [(2, 8), (2, 4)]
    _, carried = model.predict(obs, fresh, np.zeros(2, dtype=bool), deterministic=True)
    _, mixed = model.predict(obs, fresh, np.array([True, False]), deterministic=True)
    for f, c, m in zip(fresh, carried, mixed, strict=True):
        np.testing.assert_array_equal(m[0], f[0])  # env 0 started afresh: as from zero
        np.testing.assert_array_equal(m[1], c[1])  # env 1 carried its state
        assert not np.array_equal(c[0], f[0])  # carrying the state changes where the units end up
    with pytest.raises(ValueError, match="state must be the hidden values"):
        model.predict(obs, (np.zeros((2, 3)),))


def test_evaluate_policy_runs_the_stateful_policy():
    model = AsyncMAPProp("MlpPolicy", "CartPole-v1", seed=0, **SMALL)
    mean, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=2)
    assert mean > 0


def test_an_episode_end_resets_the_units_traces_and_queues_of_that_env_only():
    model = AsyncMAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), seed=0, **SMALL).learn(20)
    run = model._async_run
    assert run is not None and np.abs(run.units["actor"].hidden).sum(1).min() > 0
    before = params_of(model)
    model._end_step(np.ones(2, dtype=np.float32), np.array([True, False]))
    for name in ("actor", "critic"):
        units = run.units[name]
        assert not units.hidden[0].any() and not units.momentum[0].any() and not units.sampled[0]
        assert units.hidden[1].any() and units.momentum[1].any() and units.sampled[1]
        for z in model.traces.weights[name]:
            assert not z[0].any() and z[1].any()
    assert not run.pending[0] and run.pending[1]
    # the finished episode's last TD error reached the weights before the reset
    assert any(not th.equal(a, b) for a, b in zip(before, params_of(model), strict=True))


# ------------------------------------------------------------------------------------ save and resume
def test_save_load_gives_identical_predictions_from_the_same_state(tmp_path):
    model = AsyncMAPProp("MlpPolicy", "CartPole-v1", seed=0, **SMALL).learn(50)
    model.save(tmp_path / "m.zip")
    loaded = AsyncMAPProp.load(tmp_path / "m.zip")
    assert isinstance(loaded, AsyncMAPProp) and loaded.policy.async_settings == model.policy.async_settings
    obs = np.random.default_rng(1).standard_normal((3, 4)).astype(np.float32)
    _, state = model.predict(obs)
    for deterministic in (True, False):
        th.manual_seed(5)
        a1, s1 = model.predict(obs, state, deterministic=deterministic)
        th.manual_seed(5)
        a2, s2 = loaded.predict(obs, state, deterministic=deterministic)
        np.testing.assert_array_equal(a1, a2)
        for x, y in zip(s1, s2, strict=True):
            np.testing.assert_array_equal(x, y)
    policy_path = tmp_path / "policy.pt"
    model.policy.save(policy_path)
    alone = type(model.policy).load(policy_path)
    assert alone.is_stateful
    expected = model.predict(obs, state, deterministic=True)[1][0]
    np.testing.assert_array_equal(alone.predict(obs, state, deterministic=True)[1][0], expected)


def test_resume_continues_exactly_like_the_uninterrupted_run(tmp_path):
    """The units, their momenta, traces, queues and the pending TD error are saved with the model."""
    model = AsyncMAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=1, seed=0), seed=0, **SMALL)
    model.learn(40)
    model.save(tmp_path / "m.zip")
    resumed = AsyncMAPProp.load(tmp_path / "m.zip", env=copy.deepcopy(model.get_env()), force_reset=False)
    model.learn(40, reset_num_timesteps=False)
    resumed.learn(40, reset_num_timesteps=False)
    for a, b in zip(model.policy.parameters(), resumed.policy.parameters(), strict=True):
        assert th.equal(a, b)


# ------------------------------------------------------------------------------------------ schedules
def test_the_random_schedule_is_deterministic_under_a_seed_and_differs_from_the_paper_schedule():
    runs = [
        params_of(AsyncMAPProp("MlpPolicy", "CartPole-v1", seed=3, async_schedule=schedule, **SMALL).learn(30))
        for schedule in ("random", "random", "paper")
    ]
    assert all(th.equal(a, b) for a, b in zip(runs[0], runs[1], strict=True))
    assert any(not th.equal(a, b) for a, b in zip(runs[0], runs[2], strict=True))


def test_async_training_uses_no_backward(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("backward pass during training")

    monkeypatch.setattr(th.autograd, "backward", forbidden)
    monkeypatch.setattr(th.Tensor, "backward", forbidden)
    for kwargs in ({}, {"policy_kwargs": {"net_arch": [8, 4], "use_fast_kernel": False}}, {"async_schedule": "random"}):
        model = AsyncMAPProp("MlpPolicy", "CartPole-v1", seed=0, **{**SMALL, **kwargs})
        before = params_of(model)
        model.learn(30)
        assert any(not th.equal(a, b) for a, b in zip(before, params_of(model), strict=True))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"critic_rule": "reference"}, "AsyncMAPProp does not take critic_rule"),
        ({"settle_noise": 0.1}, "AsyncMAPProp does not take settle_noise"),
        ({"n_settle_steps": 0}, "n_settle_steps"),
        ({"async_schedule": "round-robin"}, "async_schedule must be one of"),
        ({"async_update_prob": 0.0}, "async_update_prob must be in"),
        ({"async_beta": 1.0}, "async_beta must be < 1"),
        ({"async_eps": 0.0}, "async_eps must be > 0"),
    ],
)
def test_bad_asynchronous_settings_are_refused_with_the_parameter_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AsyncMAPProp("MlpPolicy", "CartPole-v1", **{**SMALL, **kwargs})


def test_box_actions_and_several_envs_learn_without_error():
    model = AsyncMAPProp("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=3, seed=0), seed=0, **SMALL).learn(30)
    assert all(th.isfinite(p).all() for p in model.policy.parameters())
    action, state = model.predict(model.get_env().reset())
    assert action.shape == (3, 1) and state is not None and state[0].shape == (3, 8)


@pytest.mark.parametrize(
    ("where", "expected"), [("step", lambda g, lam, k: g * lam**k), ("tick", lambda g, lam, k: (g * lam) ** k)]
)
def test_the_traces_are_discounted_once_per_env_step_or_at_every_update(where, expected):
    """Traces decay by lambda at each of the 2 N' updates of an env step and by gamma once per step
    (``"step"``), or by gamma * lambda at every update (``"tick"``, eq. 13 as printed). What a trace held
    before the step is its only part that depends on where it was: the difference of two otherwise
    identical steps is that part times the decay."""
    gamma, lam, ticks = 0.9, 0.8, 3
    model = AsyncMAPProp(
        "MlpPolicy", "CartPole-v1", seed=0, learning_rate=0.0, async_trace_discount=where,
        **{**SMALL, "n_settle_steps": ticks, "gamma": gamma, "gae_lambda": lam},
    )  # fmt: skip
    model.learn(5)
    obs = model._last_obs
    start = copy.deepcopy((model._async_run, model.policy._rng.bit_generator.state))
    after = []
    for fill in (0.0, 1.0):
        model._async_run, state = copy.deepcopy(start)
        model.policy._rng.bit_generator.state = state
        for z in model.traces.weights["actor"] + model.traces.biases["actor"]:
            z.fill_(fill)
        model._act(obs)
        after.append([z.clone() for z in model.traces.weights["actor"] + model.traces.biases["actor"]])
    for without, with_ones in zip(*after, strict=True):
        th.testing.assert_close(
            with_ones - without, th.full_like(without, expected(gamma, lam, 2 * ticks)), rtol=1e-4, atol=1e-4
        )


def test_the_random_schedule_learns_cartpole_where_reinforce_on_every_unit_does_not():
    """No two layers synchronised (each updates with probability 0.5 per tick), hyperparams/mapprop_async.yml's
    CartPole settings with N' = 10, 12k steps: the last 20 episodes average 105-124 over seeds 0-2, against
    12-32 for REINFORCE on every unit (online mode, N = 0, hyperparams/mapprop.yml) at the same budget."""
    hp = yaml.safe_load((ROOT / "hyperparams" / "mapprop_async.yml").read_text())["CartPole-v1"]
    for key in ("n_timesteps", "policy", "n_envs"):
        hp.pop(key)
    env = make_vec_env("CartPole-v1", n_envs=1, seed=0)
    AsyncMAPProp("MlpPolicy", env, seed=0, **{**hp, "async_schedule": "random", "n_settle_steps": 10}).learn(12_000)
    reinforce_env = make_vec_env("CartPole-v1", n_envs=1, seed=0)
    MAPProp("MlpPolicy", reinforce_env, seed=0, **{**mapprop_kwargs("CartPole-v1"), "n_settle_steps": 0}).learn(12_000)
    asynchronous = np.mean(env.envs[0].get_episode_rewards()[-20:])  # type: ignore[attr-defined]
    reinforce = np.mean(reinforce_env.envs[0].get_episode_rewards()[-20:])  # type: ignore[attr-defined]
    assert asynchronous > 80 and asynchronous > 2 * reinforce, (asynchronous, reinforce)
