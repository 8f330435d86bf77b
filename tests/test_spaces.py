"""Every observation and action space SB3's MlpPolicy takes; the refused ones say why and what to use."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env

from sb3_mapprop import MAPProp


class SpaceEnv(gym.Env):
    """Random observations of a given space; reward for matching the first observation component."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space | None = None) -> None:
        self.observation_space = observation_space
        self.action_space = action_space or spaces.Discrete(2)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        return self.observation_space.sample(), float(np.sum(action)), False, self.t >= 8, {}


OBSERVATION_SPACES = {
    "Discrete": spaces.Discrete(5),
    "MultiDiscrete": spaces.MultiDiscrete([3, 4]),
    "MultiBinary": spaces.MultiBinary(4),
    "Box": spaces.Box(-1, 1, (3,), np.float32),
    "Box2d": spaces.Box(-1, 1, (2, 3), np.float32),
}


@pytest.mark.parametrize("name", sorted(OBSERVATION_SPACES))
def test_observation_spaces_learn_and_predict(name):
    space = OBSERVATION_SPACES[name]
    model = MAPProp("MlpPolicy", make_vec_env(lambda: SpaceEnv(space), n_envs=2, seed=0), n_steps=4, seed=0)
    start = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(40)
    assert any(not np.array_equal(a, b.detach()) for a, b in zip(start, model.policy.parameters(), strict=True))
    obs = space.sample()
    action, _ = model.predict(obs, deterministic=True)
    assert model.action_space.contains(action)
    # the one-hot input: a Discrete(5) observation is 5 inputs, MultiDiscrete([3, 4]) 7
    expected = {"Discrete": 5, "MultiDiscrete": 7, "MultiBinary": 4, "Box": 3, "Box2d": 6}[name]
    assert model.policy.actor.weights[0].shape[0] == expected


def test_frozen_lake_discrete_observations():
    model = MAPProp("MlpPolicy", "FrozenLake-v1", seed=0, n_steps=2).learn(64)
    action, _ = model.predict(0, deterministic=True)
    assert 0 <= int(action) < 4


def test_cnn_policy_is_refused_with_the_reason():
    with pytest.raises(ValueError, match="backpropagation"):
        MAPProp("CnnPolicy", SpaceEnv(spaces.Box(0, 255, (36, 36, 1), np.uint8)))


DICT_SPACE = spaces.Dict({"a": spaces.Box(-1, 1, (2,), np.float32), "b": spaces.Discrete(3), "c": spaces.MultiBinary(2)})


def test_dict_observations_with_multi_input_policy(tmp_path):
    """Each key flattened (discrete ones one-hot) and concatenated, no trainable extractor; save/load too."""
    with pytest.raises(ValueError, match="MultiInputPolicy"):
        MAPProp("MlpPolicy", SpaceEnv(DICT_SPACE))
    env = make_vec_env(lambda: SpaceEnv(DICT_SPACE), n_envs=2, seed=0)
    model = MAPProp("MultiInputPolicy", env, n_steps=4, seed=0)
    assert model.policy.actor.weights[0].shape[0] == 2 + 3 + 2
    start = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(40)
    assert any(not np.array_equal(a, b.detach()) for a, b in zip(start, model.policy.parameters(), strict=True))
    obs = {key: np.stack([space.sample() for _ in range(3)]) for key, space in DICT_SPACE.spaces.items()}
    model.save(tmp_path / "m.zip")
    loaded = MAPProp.load(tmp_path / "m.zip")
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


def test_goal_env_learns_with_multi_input_policy():
    from stable_baselines3.common.envs import BitFlippingEnv

    model = MAPProp("MultiInputPolicy", BitFlippingEnv(n_bits=4), n_steps=8, seed=0).learn(300)
    assert model.policy.actor.weights[0].shape[0] == 12


def test_image_keys_in_dict_observations_are_refused_with_the_reason():
    space = spaces.Dict({"img": spaces.Box(0, 255, (36, 36, 1), np.uint8), "v": spaces.Box(-1, 1, (2,), np.float32)})
    with pytest.raises(ValueError, match="image keys \\['img'\\]"):
        MAPProp("MultiInputPolicy", SpaceEnv(space))
    model = MAPProp("MlpPolicy", gym.wrappers.FlattenObservation(SpaceEnv(DICT_SPACE)), seed=0).learn(20)
    assert model.policy.actor.weights[0].shape[0] == 7


def test_multidiscrete_action_space_with_a_2d_nvec_is_refused():
    with pytest.raises(ValueError, match="1-d nvec"):
        MAPProp("MlpPolicy", SpaceEnv(spaces.Box(-1, 1, (3,), np.float32), spaces.MultiDiscrete([[2, 3], [2, 2]])))
