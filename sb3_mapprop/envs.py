"""The paper's single-step tasks (sections 5.1 and 5.2) as Gymnasium environments."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class MultiplexerEnv(gym.Env):
    """
    The k-bit multiplexer: ``k`` address bits and ``2^k`` data bits as inputs (each -1 or +1); the
    right output is the data bit the address points to. Action 0 means -1, action 1 means +1; the
    reward is +1 for the right output, -1 otherwise. One step per episode.

    :param k: number of address bits (k = 5 gives the paper's 37 inputs)
    """

    def __init__(self, k: int = 5) -> None:
        if int(k) != k or k < 1:
            raise ValueError(f"k must be an integer >= 1, got {k}")
        self.k = int(k)
        self.observation_space = spaces.Box(-1.0, 1.0, (self.k + 2**self.k,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self._obs = np.zeros(self.observation_space.shape, dtype=np.float32)

    def answer(self, obs: np.ndarray) -> int:
        """The right action (0 or 1) for an observation."""
        address = int(sum(1 << i for i, bit in enumerate(obs[: self.k]) if bit > 0))
        return int(obs[self.k + address] > 0)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._obs = self.np_random.choice(np.array([-1.0, 1.0], dtype=np.float32), size=self.observation_space.shape)
        return self._obs.copy(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        if not self.action_space.contains(int(action)):
            raise ValueError(f"action must be 0 or 1, got {action}")
        reward = 1.0 if int(action) == self.answer(self._obs) else -1.0
        return self._obs.copy(), reward, True, False, {}


class ScalarRegressionEnv(gym.Env):
    """
    Scalar regression as a one-step task: input ``S ~ N(0, I_8)``, target ``A*(S)`` from a fixed random
    one-hidden-layer ReLU network, reward ``-(A - A*(S))^2``. ``info["target"]`` holds ``A*(S)``.

    :param input_dim: dimension of S
    :param hidden: width of the target network's hidden layer
    :param target_seed: seed of the target network's weights (the same seed, the same task)
    """

    def __init__(self, input_dim: int = 8, hidden: int = 16, target_seed: int = 0) -> None:
        rng = np.random.default_rng(target_seed)
        self.w1 = rng.standard_normal((input_dim, hidden)) / np.sqrt(input_dim)
        self.b1 = rng.standard_normal(hidden) * 0.1
        self.w2 = rng.standard_normal(hidden) / np.sqrt(hidden)
        self.observation_space = spaces.Box(-np.inf, np.inf, (input_dim,), dtype=np.float32)
        self.action_space = spaces.Box(-np.inf, np.inf, (1,), dtype=np.float32)
        self._obs = np.zeros(input_dim, dtype=np.float32)

    def target(self, obs: np.ndarray) -> np.ndarray:
        """``A*(S)`` for one observation or a batch."""
        return np.maximum(obs @ self.w1 + self.b1, 0.0) @ self.w2

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._obs = self.np_random.standard_normal(self.observation_space.shape).astype(np.float32)
        return self._obs.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        target = float(self.target(self._obs))
        reward = -float((np.asarray(action, dtype=np.float64).reshape(-1)[0] - target) ** 2)
        return self._obs.copy(), reward, True, False, {"target": target}


def register_envs() -> None:
    """Register the tasks with Gymnasium (done on ``import sb3_mapprop``)."""
    for env_id, entry in (
        ("sb3_mapprop/Multiplexer-v0", "sb3_mapprop.envs:MultiplexerEnv"),
        ("sb3_mapprop/ScalarRegression-v0", "sb3_mapprop.envs:ScalarRegressionEnv"),
    ):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry)
