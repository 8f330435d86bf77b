"""Save and load: every piece of state comes back, a resumed run continues exactly, old files load."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_mapprop import AsyncMAPProp, MAPProp

DATA = Path(__file__).parent / "data"

NON_DEFAULT = dict(
    n_steps=3,
    gamma=0.95,
    gae_lambda=0.9,
    n_settle_steps=7,
    critic_rule="reference",
    temperature=1.3,
    actor_variances=(0.05, 0.15, 0.2),
    critic_variances=(0.02, 0.07, 0.09),
    actor_lr_scales=(0.9, 2e-3, 3e-4),
    critic_lr_scales=(1.5, 1e-3, 1e-4),
    actor_lr_scales_end=(0.2, 1e-4, 1e-5),
    critic_lr_scales_end=(0.3, 1e-4, 1e-5),
    lr_anneal_steps=1000,
    actor_settle_lr=(0.02, 0.04),
    critic_settle_lr=(0.01, 0.03),
    settle_noise=0.01,
    noise_sample_freq=3,
    learning_rate=2e-2,
    policy_kwargs={"net_arch": [16, 8], "optimizer_kwargs": {"eps": 1e-7}},
)


def test_every_setting_and_state_survives_save_and_load(tmp_path):
    model = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), seed=1, **NON_DEFAULT)
    model.learn(60)
    model.save(tmp_path / "m.zip")
    loaded = MAPProp.load(tmp_path / "m.zip")
    for key, value in NON_DEFAULT.items():
        if key != "policy_kwargs":
            got = getattr(loaded, key)
            assert (list(got) if isinstance(value, tuple) else got) == (list(value) if isinstance(value, tuple) else value), (
                key
            )
    assert loaded.policy.net_arch == [16, 8] and loaded.policy.optimizer.defaults["eps"] == 1e-7
    assert loaded.num_timesteps == model.num_timesteps == 60
    for a, b in zip(model.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True):
        assert th.equal(a, b)
    saved_opt, loaded_opt = model.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    assert saved_opt["param_groups"] == loaded_opt["param_groups"]
    for index, state in saved_opt["state"].items():
        for key, value in state.items():
            assert th.equal(value, loaded_opt["state"][index][key]), (index, key)
    for name in ("actor", "critic"):
        for a, b in zip(
            model.traces.weights[name] + model.traces.biases[name],
            loaded.traces.weights[name] + loaded.traces.biases[name],
            strict=True,
        ):
            assert th.equal(a, b) and a.abs().sum() > 0
    assert model.policy._rng.bit_generator.state == loaded.policy._rng.bit_generator.state
    assert loaded.layer_learning_rates("actor") == model.layer_learning_rates("actor")


def test_resume_continues_exactly_like_the_uninterrupted_run(tmp_path):
    """save -> load -> learn equals learning on: weights, Adam state, traces, sampler, pending sample."""
    model = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=1, seed=0), seed=0, n_steps=1)
    model.learn(150)
    model.save(tmp_path / "m.zip")
    env_copy = copy.deepcopy(model.get_env())
    resumed = MAPProp.load(tmp_path / "m.zip", env=env_copy, force_reset=False)
    model.learn(200, reset_num_timesteps=False)
    resumed.learn(200, reset_num_timesteps=False)
    for a, b in zip(model.policy.parameters(), resumed.policy.parameters(), strict=True):
        assert th.equal(a, b)


def test_a_model_saved_by_version_0_1_0_loads_and_learns():
    model = MAPProp.load(DATA / "mapprop_0.1.0_cartpole.zip", env=make_vec_env("CartPole-v1", n_envs=2, seed=0))
    assert (model.critic_rule, model.temperature, model.n_settle_steps, model.n_steps) == ("reference", 1.5, 7, 2)
    obs = th.as_tensor(np.linspace(-0.5, 0.5, 20, dtype=np.float32).reshape(5, 4))
    with th.no_grad():
        _, _, a_pot = model.policy.actor.sample(obs, deterministic=True)
        _, _, c_pot = model.policy.critic.sample(obs, deterministic=True)
    np.testing.assert_allclose(
        th.cat([a_pot, c_pot], 1).numpy(), np.load(DATA / "mapprop_0.1.0_cartpole_potentials.npy"), rtol=1e-6
    )
    model.learn(20, reset_num_timesteps=False)
    assert model.num_timesteps == 320


def test_an_asynchronous_model_saved_by_version_0_1_0_loads_with_async_mapprop_and_learns():
    """MAPProp(mode="async") of 0.1.0 loads as AsyncMAPProp: its chain from a fresh state gives the same hidden
    values as before the save (deterministic), and it learns on; MAPProp refuses it, naming the class."""
    path = DATA / "mapprop_0.1.0_async_cartpole.zip"
    model = AsyncMAPProp.load(path, env=make_vec_env("CartPole-v1", n_envs=1, seed=0))
    assert (model.n_settle_steps, model.policy.actor.hidden_sizes) == (3, [8, 4])
    obs = np.array([[0.01, -0.02, 0.03, 0.04]], dtype=np.float32)
    _, state = model.predict(obs, None, np.ones(1, dtype=bool), deterministic=True)
    np.testing.assert_allclose(np.concatenate(state, 1), np.load(DATA / "mapprop_0.1.0_async_cartpole_state.npy"), rtol=1e-6)
    model.learn(10, reset_num_timesteps=False)
    assert model.num_timesteps == 40
    with pytest.raises(ValueError, match=r"use sb3_mapprop.AsyncMAPProp"):
        MAPProp.load(path)


def test_a_batched_model_saved_by_version_0_1_0_is_refused_with_the_reason():
    with pytest.raises(ValueError, match=r"mode='gae'.* was removed in 0.2.0"):
        MAPProp.load(DATA / "mapprop_0.1.0_gae_cartpole.zip")
    with pytest.raises(ValueError, match=r"load it with sb3_mapprop.MAPProp"):
        AsyncMAPProp.load(DATA / "mapprop_0.1.0_gae_cartpole.zip")


def test_save_load_same_deterministic_predictions(tmp_path):
    model = MAPProp("MlpPolicy", "CartPole-v1", n_steps=2, seed=0).learn(100)
    path = tmp_path / "mapprop"
    model.save(path)
    loaded = MAPProp.load(path, device="cpu")
    obs = np.random.default_rng(0).standard_normal((16, 4)).astype(np.float32)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    opt_a, opt_b = model.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    for key, state in opt_a["state"].items():
        assert th.equal(state["exp_avg"], opt_b["state"][key]["exp_avg"])
    assert [g["lr"] for g in opt_a["param_groups"]] == [g["lr"] for g in opt_b["param_groups"]]
    # training continues after loading
    loaded.set_env(make_vec_env("CartPole-v1", n_envs=1))
    loaded.learn(20)
