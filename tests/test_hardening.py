"""What an A2C user passes, and what a hostile input does: clear refusals, nothing half-applied."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env

from sb3_mapprop import AsyncMAPProp, MAPProp, NonFiniteUpdateError
from sb3_mapprop.common.policies import MAPPropPolicy


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("ent_coef", 0.01, "stochastic units"),
        ("use_sde", True, "stochastic units"),
        ("vf_coef", 0.5, "separate networks"),
        ("max_grad_norm", 0.5, "no backpropagated"),
        ("clip_range", 0.2, "not PPO"),
    ],
)
def test_a2c_and_ppo_arguments_are_refused_with_the_reason(key, value, match):
    with pytest.raises(ValueError, match=f"does not take {key}: .*{match}"):
        MAPProp("MlpPolicy", "CartPole-v1", **{key: value})


def test_an_unknown_argument_is_a_type_error():
    with pytest.raises(TypeError, match="unexpected keyword arguments \\['n_setle_steps'\\]"):
        MAPProp("MlpPolicy", "CartPole-v1", n_setle_steps=3)


@pytest.mark.parametrize("kwargs", [{"n_epochs": 4}, {"batch_size": 32}, {"normalize_advantage": True}])
def test_the_removed_batched_modes_arguments_are_refused_with_the_reason(kwargs):
    with pytest.raises(ValueError, match=r"does not take .*the batched mode .* was removed"):
        MAPProp("MlpPolicy", "CartPole-v1", **kwargs)


def test_the_former_mode_argument():
    """``mode`` is gone: its own value warns, the batched mode is refused with its reason, the asynchronous
    one names its class (each algorithm the other way round too)."""
    with pytest.warns(DeprecationWarning, match="no mode argument"):
        MAPProp("MlpPolicy", "CartPole-v1", mode="online")
    with pytest.raises(ValueError, match=r"mode='gae'.* was removed in 0.2.0"):
        MAPProp("MlpPolicy", "CartPole-v1", mode="gae")
    with pytest.raises(ValueError, match=r"use sb3_mapprop.AsyncMAPProp"):
        MAPProp("MlpPolicy", "CartPole-v1", mode="async")
    with pytest.warns(DeprecationWarning, match="no mode argument"):
        AsyncMAPProp("MlpPolicy", "CartPole-v1", mode="async")
    with pytest.raises(ValueError, match="mode must be 'async'"):
        AsyncMAPProp("MlpPolicy", "CartPole-v1", mode="online")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_steps": True}, "n_steps must be an integer"),
        ({"n_settle_steps": 2.5}, "n_settle_steps must be an integer"),
        ({"gamma": "ninety"}, "gamma must be a finite number"),
        ({"actor_variances": (1e-50, 0.1, 0.1)}, "actor_variances must be finite and > 1e-30"),
        ({"policy_kwargs": {"net_arch": [64.5, 32]}}, "each a positive integer"),
        ({"policy_kwargs": {"net_arch": {"pi": [8, -1]}}}, "net_arch pi must list hidden layer widths"),
        ({"policy_kwargs": {"optimizer_kwargs": {"eps": 0.0}}}, "eps must be a finite number > 0"),
    ],
)
def test_bad_input_is_refused_up_front(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MAPProp("MlpPolicy", "CartPole-v1", **kwargs)


@pytest.mark.parametrize("net_arch", [[16], [8, 8, 8], {"pi": [12], "vf": [6, 5]}])
def test_per_layer_defaults_follow_the_depth(net_arch):
    model = MAPProp("MlpPolicy", "CartPole-v1", policy_kwargs={"net_arch": net_arch}, seed=0)
    n_pi = len(net_arch["pi"] if isinstance(net_arch, dict) else net_arch)
    assert model.actor_variances == [0.03, *[0.1] * (n_pi - 1), 0.1]
    assert model.actor_lr_scales == [1.0, *[1e-3] * (n_pi - 1), 1e-4]
    assert len(model.critic_lr_scales) == model.policy.critic.n_layers
    model.learn(50)


def test_legacy_net_arch_form_warns_and_works():
    with pytest.warns(UserWarning, match="dictionary and not a list"):
        model = MAPProp("MlpPolicy", "CartPole-v1", policy_kwargs={"net_arch": [{"pi": [8], "vf": [4]}]})
    assert model.policy.actor.hidden_sizes == [8] and model.policy.critic.hidden_sizes == [4]


def test_an_a2c_sized_learning_rate_warns():
    with pytest.warns(UserWarning, match=r"learning_rate=0.0007 is MAPProp's base rate"):
        MAPProp("MlpPolicy", "CartPole-v1", learning_rate=7e-4)


def test_loading_another_algorithms_file_says_so(tmp_path):
    A2C("MlpPolicy", "CartPole-v1").save(tmp_path / "a2c.zip")
    with pytest.raises(ValueError, match="saved by another algorithm"):
        MAPProp.load(tmp_path / "a2c.zip")


def test_policy_save_and_load_round_trip(tmp_path):
    model = MAPProp("MlpPolicy", "CartPole-v1", seed=0, temperature=1.3, policy_kwargs={"net_arch": [8, 6]}).learn(30)
    model.policy.save(tmp_path / "policy.pt")
    policy = MAPPropPolicy.load(tmp_path / "policy.pt")
    for a, b in zip(model.policy.state_dict().values(), policy.state_dict().values(), strict=True):
        assert th.equal(a, b)
    assert policy.temperature == 1.3 and policy.actor.hidden_sizes == [8, 6]
    obs = np.random.default_rng(0).standard_normal((4, 4)).astype(np.float32)
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


class BrokenEnv(gym.Env):
    observation_space = spaces.Box(-1, 1, (2,), np.float32)
    action_space = spaces.Discrete(2)

    def __init__(self, bad: str, at: int = 3) -> None:
        self.bad, self.at, self.t = bad, at, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        obs = np.full(2, np.nan if self.bad == "obs" and self.t >= self.at else 0.1, np.float32)
        reward = float("inf") if self.bad == "reward" and self.t >= self.at else 1.0
        return obs, reward, False, False, {}


@pytest.mark.parametrize("fast", [True, False], ids=["kernel", "torch"])
@pytest.mark.parametrize("bad", ["obs", "reward"])
def test_non_finite_env_output_names_the_env_and_changes_nothing(fast, bad):
    model = MAPProp("MlpPolicy", BrokenEnv(bad), n_steps=1, seed=0, policy_kwargs={"use_fast_kernel": fast})
    model.learn(2)
    before = [p.detach().clone() for p in model.policy.parameters()]
    adam = {k: v["exp_avg"].clone() for k, v in model.policy.optimizer.state_dict()["state"].items()}
    with pytest.raises(ValueError, match=f"environment returned non-finite {'observations' if bad == 'obs' else 'rewards'}"):
        model.learn(5, reset_num_timesteps=False)
    assert all(th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    assert all(th.equal(adam[k], v["exp_avg"]) for k, v in model.policy.optimizer.state_dict()["state"].items())


def test_a_large_settle_residual_warns_once_naming_the_remedy():
    model = MAPProp(
        "MlpPolicy",
        make_vec_env("CartPole-v1", n_envs=1, seed=0),
        n_settle_steps=1,
        seed=0,
        actor_settle_lr=(1e-4, 1e-4),
        critic_settle_lr=(1e-4, 1e-4),
    )
    with pytest.warns(UserWarning, match="Raise n_settle_steps") as record:
        model.learn(2100)
    assert sum("settle residual" in str(w.message) for w in record) == 1


def test_no_residual_warning_at_the_defaults():
    import warnings

    model = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=1, seed=0), seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        model.learn(1100)


@pytest.mark.parametrize("fast", [True, False], ids=["kernel", "torch"])
@pytest.mark.parametrize("master_weights", [False, True])
def test_a_step_that_would_make_weights_non_finite_is_refused_before_any_weight_changes(fast, master_weights):
    # finite gradients, but a rate so large that the first layer's Adam step overflows float32
    model = MAPProp(
        "MlpPolicy",
        "CartPole-v1",
        n_steps=1,
        seed=0,
        learning_rate=1e20,
        actor_lr_scales=(1e20, 1e-3, 1e-4),
        policy_kwargs={"use_fast_kernel": fast, "optimizer_kwargs": {"eps": 1e-9, "master_weights": master_weights}},
    )
    before = [p.detach().clone() for p in model.policy.parameters()]
    with pytest.raises(NonFiniteUpdateError, match="would make weights non-finite of the actor's layer 1"):
        model.learn(3)
    assert all(th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    state = model.policy.optimizer.state_dict()["state"]
    assert all(float(s["step"]) == 0 and not s["exp_avg"].any() for s in state.values())
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


def test_a_fixed_features_extractor_stays_in_eval_mode():
    """A BatchNorm extractor (fixed: nothing is trained by gradients) works at batch 1 and keeps its statistics."""
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class BatchNormExtractor(BaseFeaturesExtractor):
        def __init__(self, observation_space):
            super().__init__(observation_space, features_dim=observation_space.shape[0])
            self.bn = th.nn.BatchNorm1d(observation_space.shape[0]).requires_grad_(False)

        def forward(self, obs):
            return self.bn(obs)

    model = MAPProp(
        "MlpPolicy", "CartPole-v1", n_steps=1, seed=0, policy_kwargs={"features_extractor_class": BatchNormExtractor}
    )
    stats = model.policy.features_extractor.bn.running_mean.clone()
    model.learn(20)
    assert not model.policy.features_extractor.training
    assert th.equal(stats, model.policy.features_extractor.bn.running_mean)


@pytest.mark.parametrize("key, match", [("log_std_init", "last entry of actor_variances"), ("ortho_init", "Glorot")])
def test_actor_critic_policy_arguments_are_refused_with_the_counterpart(key, match):
    with pytest.raises(ValueError, match=f"does not take {key}: .*{match}"):
        MAPProp("MlpPolicy", "Pendulum-v1", policy_kwargs={key: 0.0})


def test_a_custom_rollout_buffer_is_refused_with_the_reason():
    with pytest.raises(ValueError, match=r"rollout_buffer_class: .*hidden values"):
        MAPProp("MlpPolicy", "CartPole-v1", rollout_buffer_class=None)


def test_evaluate_actions_explains_why_it_does_not_exist():
    model = MAPProp("MlpPolicy", "CartPole-v1")
    with pytest.raises(NotImplementedError, match="no closed form"):
        model.policy.evaluate_actions(th.zeros(1, 4), th.zeros(1))


@pytest.mark.parametrize("net_arch", [[], {"pi": [8]}, {"vf": [6]}])
def test_networks_without_hidden_layers_as_in_sb3(net_arch):
    """SB3's net_arch=[] (linear actor and critic) and a missing dict key (that network without hidden layers)."""
    model = MAPProp("MlpPolicy", "CartPole-v1", policy_kwargs={"net_arch": net_arch}, n_steps=4, seed=0)
    pi = net_arch.get("pi", []) if isinstance(net_arch, dict) else net_arch
    assert model.policy.actor.hidden_sizes == pi
    start = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(40)
    assert all(not th.equal(a, b) for a, b in zip(start, model.policy.parameters(), strict=True))


def test_per_layer_lists_take_yaml_style_numeric_strings_and_refuse_others():
    # PyYAML reads 1e-6 (no dot) as the string "1e-06"
    model = MAPProp("MlpPolicy", "CartPole-v1", actor_lr_scales_end=[0.1, "1e-04", "1e-06"], lr_anneal_steps=10)
    assert model.actor_lr_scales_end == [0.1, 1e-4, 1e-6]
    with pytest.raises(ValueError, match="actor_lr_scales must be a list of numbers"):
        MAPProp("MlpPolicy", "CartPole-v1", actor_lr_scales=[1.0, "fast", 1e-4])
