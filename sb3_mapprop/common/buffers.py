"""A rollout buffer that also keeps the hidden values sampled when each action was taken."""

from __future__ import annotations

from collections.abc import Generator
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictRolloutBuffer, RolloutBuffer
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop.common.jit import njit

# what SB3's RolloutBuffer.get flattens, and the hidden values added here
_ARRAYS = ("actions", "values", "log_probs", "advantages", "returns")
_EXTRA = ("actor_hidden", "critic_hidden", "critic_output")


@njit(cache=True)
def _td_errors(rewards, values, next_values, next_dones, gamma, out):
    """``out = rewards + gamma * next_values * (1 - next_dones) - values`` in numpy's float32 order, plus 0
    as there (-0.0 becomes 0.0); one compiled call instead of numpy's five."""
    for e in range(out.size):
        next_non_terminal = np.float32(1.0) - np.float32(next_dones[e])
        out[e] = (rewards[e] + gamma * next_values[e] * next_non_terminal - values[e]) + np.float32(0.0)


class MAPPropRolloutBufferSamples(NamedTuple):
    """A minibatch as numpy arrays (the update runs on them; nothing is backpropagated)."""

    observations: Any  # an array, or a dict of arrays for Dict observations
    actions: np.ndarray
    old_values: np.ndarray
    old_log_prob: np.ndarray
    advantages: np.ndarray
    returns: np.ndarray
    actor_hidden: np.ndarray
    critic_hidden: np.ndarray
    critic_output: np.ndarray


class MAPPropRolloutBuffer(RolloutBuffer):
    """
    SB3's rollout buffer plus, per step and env, the settling's starting point: the actor's and the
    critic's hidden values (all hidden layers concatenated) and the critic's sampled output.

    The per-step algorithm runs a rollout of one step, so the buffer is reused, not reallocated, on
    ``reset`` (every entry is written before it is read), and returns and advantages are computed in
    numpy from numpy last values.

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
        self._allocated = False
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)

    def reset(self) -> None:
        if self._allocated and not self.generator_ready:
            # every entry is overwritten by add_sample / compute_returns_and_advantage before it is read
            self.pos = 0
            self.full = False
            return
        self.actor_hidden = np.zeros((self.buffer_size, self.n_envs, self.actor_hidden_dim), dtype=np.float32)
        self.critic_hidden = np.zeros((self.buffer_size, self.n_envs, self.critic_hidden_dim), dtype=np.float32)
        self.critic_output = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        super().reset()
        self._allocated = True

    def add_sample(
        self,
        obs: VecEnvObs,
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
        self._store_observation(obs)
        self.actions[self.pos] = action.reshape((self.n_envs, self.action_dim))
        self.rewards[self.pos] = reward
        self.episode_starts[self.pos] = episode_start
        self.values[self.pos] = value.reshape(-1)
        self.log_probs[self.pos] = log_prob.reshape(-1)
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True

    def _store_observation(self, obs: VecEnvObs) -> None:
        if not isinstance(obs, np.ndarray):
            raise TypeError(f"{type(self).__name__} stores array observations, got {type(obs).__name__}")
        if isinstance(self.observation_space, spaces.Discrete):
            obs = obs.reshape((self.n_envs, *self.obs_shape))
        self.observations[self.pos] = obs

    def _flatten_observations(self) -> None:
        self.observations = self.swap_and_flatten(self.observations)

    def observations_at(self, index: int | np.ndarray) -> Any:
        """The observations at a step (or flattened indices, once :meth:`get` has run)."""
        return self.observations[index]

    def td_error(self, step: int, next_values: np.ndarray, next_dones: np.ndarray) -> np.ndarray:
        """The one-step TD error of a stored step, written to ``advantages[step]``: the arithmetic of
        :meth:`compute_returns_and_advantage` with lambda 0 (what the online mode learns from at once).

        :param step: the stored step
        :param next_values: the critic's values of the observations after it, ``(n_envs,)``
        :param next_dones: whether that step ended each env's episode
        """
        if not isinstance(next_values, np.ndarray) or next_values.dtype != np.float32 or next_values.ndim != 1:
            next_values = np.asarray(next_values, dtype=np.float32).reshape(-1)
        out = self.advantages[step]
        _td_errors(self.rewards[step], self.values[step], next_values, next_dones, np.float32(self.gamma), out)
        return out

    def returns_from_td_errors(self) -> None:
        """Returns of a rollout whose advantages are its one-step TD errors, all written by :meth:`td_error`
        (the same values :meth:`compute_returns_and_advantage` gives with lambda 0, without its loop)."""
        np.add(self.advantages, self.values, out=self.returns)

    def compute_returns_and_advantage(self, last_values: th.Tensor | np.ndarray, dones: np.ndarray) -> None:
        """SB3's GAE (same arithmetic, same order), from numpy ``last_values`` without a torch round trip.

        :param last_values: the critic's values of the observations after the last step, ``(n_envs,)``
        :param dones: whether each env's last step ended its episode
        """
        if isinstance(last_values, th.Tensor):
            last_values = last_values.clone().cpu().numpy()
        last_values = np.asarray(last_values, dtype=np.float32).reshape(-1)
        last_gae_lam: np.ndarray | float = 0.0
        for step in reversed(range(self.buffer_size)):
            if step == self.buffer_size - 1:
                next_non_terminal = 1.0 - dones.astype(np.float32)
                next_values = last_values
            else:
                next_non_terminal = 1.0 - self.episode_starts[step + 1]
                next_values = self.values[step + 1]
            delta = self.rewards[step] + self.gamma * next_values * next_non_terminal - self.values[step]
            last_gae_lam = delta + self.gamma * self.gae_lambda * next_non_terminal * last_gae_lam
            self.advantages[step] = last_gae_lam
        np.add(self.advantages, self.values, out=self.returns)

    def get(self, batch_size: int | None = None) -> Generator[MAPPropRolloutBufferSamples, None, None]:  # type: ignore[override]
        """Minibatches of the whole rollout in a random order (SB3's order), as numpy arrays."""
        assert self.full, "the rollout is not complete"
        indices = np.random.permutation(self.buffer_size * self.n_envs)
        if not self.generator_ready:
            self._flatten_observations()
            for name in (*_ARRAYS, *_EXTRA):
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
            self.generator_ready = True
        if batch_size is None:
            batch_size = self.buffer_size * self.n_envs
        for start in range(0, self.buffer_size * self.n_envs, batch_size):
            yield self._get_samples(indices[start : start + batch_size])

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> MAPPropRolloutBufferSamples:  # type: ignore[override]
        return MAPPropRolloutBufferSamples(
            self.observations_at(batch_inds),
            self.actions[batch_inds],
            self.values[batch_inds].flatten(),
            self.log_probs[batch_inds].flatten(),
            self.advantages[batch_inds].flatten(),
            self.returns[batch_inds].flatten(),
            self.actor_hidden[batch_inds],
            self.critic_hidden[batch_inds],
            self.critic_output[batch_inds].flatten(),
        )


class MAPPropDictRolloutBuffer(MAPPropRolloutBuffer, DictRolloutBuffer):  # type: ignore[misc]  # numpy samples, not SB3's tensors
    """:class:`MAPPropRolloutBuffer` for Dict observations (one array per key, as SB3's DictRolloutBuffer)."""

    observations: dict[str, np.ndarray]  # type: ignore[assignment]

    def _store_observation(self, obs: VecEnvObs) -> None:
        if not isinstance(obs, dict):
            raise TypeError(f"{type(self).__name__} stores Dict observations, got {type(obs).__name__}")
        for key, value in obs.items():
            if isinstance(self.observation_space.spaces[key], spaces.Discrete):  # type: ignore[attr-defined]
                value = value.reshape((self.n_envs, *self.obs_shape[key]))  # type: ignore[index]
            self.observations[key][self.pos] = value

    def _flatten_observations(self) -> None:
        for key, value in self.observations.items():
            self.observations[key] = self.swap_and_flatten(value)

    def observations_at(self, index: int | np.ndarray) -> Any:
        return {key: value[index] for key, value in self.observations.items()}
