"""Learning runs, every action space, vectorised envs, no backprop, bad input refused."""

import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_mapprop import AsyncMAPProp, MAPProp, NonFiniteUpdateError

TRAIN_KEYS = {
    "train/actor_update_norm",
    "train/critic_update_norm",
    "train/mean_advantage",
    "train/explained_variance",
    "train/learning_rate",
    "train/settle_residual_actor",
    "train/settle_residual_critic",
}


def params_of(model):
    return [p.detach().clone() for p in model.policy.parameters()]


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
@pytest.mark.parametrize("n_envs", [1, 4])
def test_short_learn(env_id, n_envs):
    env = make_vec_env(env_id, n_envs=n_envs, seed=0)
    model = MAPProp("MlpPolicy", env, n_steps=4, seed=0)
    before = params_of(model)
    model.learn(200)
    assert model.num_timesteps >= 200
    after = params_of(model)
    assert all(torch.isfinite(p).all() for p in after)
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert TRAIN_KEYS <= set(model.logger.name_to_value)


@pytest.mark.parametrize("action_space", ["MultiDiscrete", "MultiBinary"])
def test_other_action_spaces(action_space):
    space = gym.spaces.MultiDiscrete([2, 3]) if action_space == "MultiDiscrete" else gym.spaces.MultiBinary(3)

    class Env(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (3,))

        def __init__(self):
            self.action_space = space

        def reset(self, seed=None, options=None):
            super().reset(seed=seed)
            return self.observation_space.sample(), {}

        def step(self, action):
            return self.observation_space.sample(), float(np.sum(action)), False, False, {}

    model = MAPProp("MlpPolicy", Env(), n_steps=4, seed=0).learn(40)
    assert all(torch.isfinite(p).all() for p in model.policy.parameters())
    assert model.action_space.contains(model.predict(model.observation_space.sample())[0])


def test_train_uses_no_backward(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("backward pass during training")

    monkeypatch.setattr(torch.autograd, "backward", forbidden)
    monkeypatch.setattr(torch.Tensor, "backward", forbidden)
    for algo, kwargs in ((MAPProp, {}), (MAPProp, {"policy_kwargs": {"use_fast_kernel": False}}), (AsyncMAPProp, {})):
        model = algo("MlpPolicy", "CartPole-v1", n_steps=4, seed=0, **kwargs)
        before = params_of(model)
        model.learn(40)
        assert any(not torch.equal(a, b) for a, b in zip(before, params_of(model), strict=True))


def test_subproc_vec_env():
    env = make_vec_env("CartPole-v1", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        model = MAPProp("MlpPolicy", env, n_steps=4, seed=0).learn(64)
        assert model.num_timesteps >= 64
    finally:
        env.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"actor_variances": (0.03, 0.0, 0.1)}, "actor_variances"),
        ({"critic_variances": (0.03, -1.0, 0.1)}, "critic_variances"),
        ({"actor_variances": (0.03, 0.1)}, "actor_variances must have 3"),
        ({"critic_lr_scales": (1.0, 1e-3)}, "critic_lr_scales must have 3"),
        ({"actor_lr_scales_end": (1.0, 1e-3, 1e-4, 1e-5)}, "actor_lr_scales_end"),
        ({"actor_settle_lr": (0.1, 0.1, 0.1)}, "actor_settle_lr must have 2"),
        ({"n_settle_steps": -1}, "n_settle_steps"),
        ({"n_settle_steps": 1.5}, "n_settle_steps"),
        ({"temperature": 0.0}, "temperature"),
        ({"temperature": -2.0}, "temperature"),
        ({"mode": "offline"}, "mode"),
        ({"learning_rate": -1e-3}, "learning_rate"),
        ({"critic_rule": "mine"}, "critic_rule"),
        ({"n_steps": 0}, "n_steps"),
        ({"gae_lambda": 1.5}, "gae_lambda"),
        ({"policy_kwargs": {"net_arch": [8, 0]}}, "net_arch"),
        ({"policy_kwargs": {"activation_fn": "tanh"}}, "activation_fn"),
        ({"policy_kwargs": {"actor_variances": (1, 1, 1)}}, "pass actor_variances to MAPProp"),
    ],
)
def test_bad_hyperparameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MAPProp("MlpPolicy", "CartPole-v1", **kwargs)


def test_a2c_and_ppo_arguments_are_refused_all_in_one_message():
    """A script written for A2C or PPO learns every argument MAPProp does not take from one error, with the reason."""
    ppo = {"ent_coef": 0.01, "vf_coef": 0.5, "max_grad_norm": 0.5, "clip_range": 0.2, "target_kl": 0.02}
    with pytest.raises(ValueError) as info:
        MAPProp("MlpPolicy", "CartPole-v1", **ppo, n_setle_steps=3)
    message = str(info.value)
    assert message.startswith("MAPProp does not take ent_coef, vf_coef, max_grad_norm, clip_range, target_kl, n_setle_steps:")
    reasons = {"ent_coef": "stochastic units", "vf_coef": "separate networks", "max_grad_norm": "no backpropagated",
               "clip_range": "not PPO", "target_kl": "not PPO"}  # fmt: skip
    for key, reason in reasons.items():
        assert re.search(rf"^  {key}: .*{reason}", message, re.MULTILINE), key
    assert "\n  n_setle_steps: not an argument of MAPProp" in message
    # the policy's: ActorCriticPolicy's arguments, each with its counterpart
    with pytest.raises(ValueError, match=r"(?s)MAPPropPolicy does not take log_std_init, ortho_init:.*Glorot"):
        MAPProp("MlpPolicy", "Pendulum-v1", policy_kwargs={"log_std_init": 0.0, "ortho_init": False})


def test_unsupported_action_space_lists_supported():
    class DictActionEnv(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (2,))
        action_space = gym.spaces.Dict({"a": gym.spaces.Discrete(2)})

    with pytest.raises((ValueError, AssertionError), match="Box"):
        MAPProp("MlpPolicy", DictActionEnv())


@pytest.mark.parametrize("fast", [True, False])
def test_non_finite_update_is_refused_and_weights_kept(fast):
    # a settling step far above 2 * variance diverges: the hidden values, and the update, blow up
    model = MAPProp(
        "MlpPolicy", "CartPole-v1", n_steps=2, seed=0, actor_settle_lr=(1e8, 1e8), policy_kwargs={"use_fast_kernel": fast}
    )
    before = params_of(model)
    opt_before = {k: {n: t.clone() for n, t in v.items()} for k, v in model.policy.optimizer.state_dict()["state"].items()}
    with pytest.raises(NonFiniteUpdateError, match=r"actor's layer \d.*lower"):
        model.learn(4)
    for a, b in zip(before, params_of(model), strict=True):
        assert torch.equal(a, b)
    assert model.policy.optimizer.state_dict()["state"].keys() == opt_before.keys()
