"""A rollout buffer that also keeps the hidden values sampled when each action was taken."""

from __future__ import annotations

from collections.abc import Generator
from typing import NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.vec_env import VecNormalize


class MAPPropRolloutBufferSamples(NamedTuple):
    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    actor_hidden: th.Tensor
    critic_hidden: th.Tensor
    critic_output: th.Tensor


class MAPPropRolloutBuffer(RolloutBuffer):
    """
    SB3's rollout buffer plus, per step and env, the settling's starting point: the actor's and the
    critic's hidden values (all hidden layers concatenated) and the critic's sampled output.

    :param buffer_size: steps per env
    :param observation_space: Observation space
    :param action_space: Action space
    :param device: PyTorch device
    :param gae_lambda: GAE lambda (0 gives the one-step TD errors the online mode uses)
    :param gamma: Discount factor
    :param n_envs: Number of parallel environments
    :param actor_hidden_dim: total width of the actor's hidden layers
    :param critic_hidden_dim: total width of the critic's hidden layers
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 1,
        gamma: float = 0.99,
        n_envs: int = 1,
        actor_hidden_dim: int = 96,
        critic_hidden_dim: int = 96,
    ) -> None:
        self.actor_hidden_dim = actor_hidden_dim
        self.critic_hidden_dim = critic_hidden_dim
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)

    def reset(self) -> None:
        self.actor_hidden = np.zeros((self.buffer_size, self.n_envs, self.actor_hidden_dim), dtype=np.float32)
        self.critic_hidden = np.zeros((self.buffer_size, self.n_envs, self.critic_hidden_dim), dtype=np.float32)
        self.critic_output = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        super().reset()

    def add_sample(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        episode_start: np.ndarray,
        value: np.ndarray,
        log_prob: np.ndarray,
        actor_hidden: np.ndarray,
        critic_hidden: np.ndarray,
        critic_output: np.ndarray,
    ) -> None:
        """Like ``add``, with numpy values and log-probs, plus the hidden samples."""
        self.actor_hidden[self.pos] = actor_hidden
        self.critic_hidden[self.pos] = critic_hidden
        self.critic_output[self.pos] = critic_output
        if isinstance(self.observation_space, spaces.Discrete):
            obs = obs.reshape((self.n_envs, *self.obs_shape))
        self.observations[self.pos] = obs
        self.actions[self.pos] = action.reshape((self.n_envs, self.action_dim))
        self.rewards[self.pos] = reward
        self.episode_starts[self.pos] = episode_start
        self.values[self.pos] = value.reshape(-1)
        self.log_probs[self.pos] = log_prob.reshape(-1)
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True

    def get(self, batch_size: int | None = None) -> Generator[MAPPropRolloutBufferSamples, None, None]:  # type: ignore[override]
        assert self.full, ""
        if not self.generator_ready:
            for name in ("actor_hidden", "critic_hidden", "critic_output"):
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
        yield from super().get(batch_size)  # type: ignore[misc]

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> MAPPropRolloutBufferSamples:  # type: ignore[override]
        base = super()._get_samples(batch_inds, env)
        extra = (self.actor_hidden[batch_inds], self.critic_hidden[batch_inds], self.critic_output[batch_inds].flatten())
        return MAPPropRolloutBufferSamples(*base, *map(self.to_torch, extra))
