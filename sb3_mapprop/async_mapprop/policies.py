"""The asynchronous algorithm's policy: the same networks, acting as Algorithm 3's Markov chain (stateful)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule

from sb3_mapprop.async_mapprop.state import UnitState
from sb3_mapprop.common import defaults
from sb3_mapprop.common.coagent import AsyncSettings
from sb3_mapprop.common.policies import MAPPropPolicy
from sb3_mapprop.common.utils import check_positive_list


class AsyncMAPPropPolicy(MAPPropPolicy):
    """
    :class:`~sb3_mapprop.MAPPropPolicy` whose ``predict`` runs the actor's units as a Markov chain (Algorithm 3):
    stateful, as sb3-contrib's recurrent policies. ``state`` holds the actor's hidden values (one array per
    hidden layer, one row per env); ``None`` or ``episode_start`` True starts from zero.

    :param observation_space: Observation space
    :param action_space: Action space
    :param lr_schedule: learning rate schedule
    :param async_settings: Algorithm 3's constants (set by :class:`~sb3_mapprop.AsyncMAPProp` from its arguments)
    :param async_step_sizes: alpha_h of each actor hidden layer for the chain; None: 0.5 * its variance
    :param kwargs: :class:`~sb3_mapprop.MAPPropPolicy`'s arguments
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        async_settings: AsyncSettings | None = None,
        async_step_sizes: Sequence[float] | None = None,
        **kwargs: Any,
    ) -> None:
        if kwargs.get("noise_sample_freq", 1) != 1:
            raise ValueError("noise_sample_freq is not supported by the asynchronous policy (its units draw every tick)")
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
        self.async_settings = async_settings or AsyncSettings()
        n_hidden = len(self.actor.hidden_sizes)
        self.async_step_sizes = (
            defaults.settle_step_sizes(self.actor_variances[:-1])
            if async_step_sizes is None
            else check_positive_list("async_step_sizes", async_step_sizes, n_hidden)
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(async_settings=self.async_settings, async_step_sizes=self.async_step_sizes)
        return data

    @property
    def is_stateful(self) -> bool:
        """:meth:`predict` carries the hidden values from call to call."""
        return True

    def _initial_units(self, n: int, state: tuple[np.ndarray, ...] | None, episode_start: np.ndarray | None) -> UnitState:
        """The actor's units for ``n`` envs from ``state`` (zero where None or where an episode starts)."""
        units = UnitState.zeros(self.actor, n)
        if state is not None:
            if len(state) != len(self.actor.hidden_sizes) or any(
                np.shape(h) != (n, w) for h, w in zip(state, self.actor.hidden_sizes, strict=True)
            ):
                raise ValueError(
                    f"state must be the hidden values {[(n, w) for w in self.actor.hidden_sizes]} that predict returned "
                    f"(one array per hidden layer), got shapes {[np.shape(h) for h in state]}"
                )
            if state:
                units.hidden[:] = np.concatenate(state, axis=1)
        if episode_start is not None:
            units.reset(np.flatnonzero(np.asarray(episode_start, dtype=bool).reshape(-1)[:n]))
        return units

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        The action for an observation: N' ticks with the output sampled (its mode with ``deterministic``), then
        N' with it clamped at the chosen action (Algorithm 3, no learning), from ``state``.

        :param observation: the observation(s)
        :param state: the hidden values the last call returned (None: zero)
        :param episode_start: per env, whether an episode starts (its state is reset)
        :param deterministic: take the output's mode instead of sampling it
        :return: the action(s) and the next state
        """
        self.check_finite_observation(observation)
        obs_tensor, vectorized = self.obs_to_tensor(observation)
        with th.no_grad():
            x = self.features(obs_tensor)
        n = x.shape[0]
        units = self._initial_units(n, state, episode_start)
        # draws from a generator seeded by torch's, so predicting never moves the training's noise stream
        rng = np.random.default_rng(int(th.randint(0, 2**31 - 1, (1,)).item()))
        events = np.zeros(self.actor.n_layers, dtype=bool)
        x_in = x.cpu().numpy().astype(np.float32)
        for clamped in (False, True):
            self.backend.async_phase(
                "actor", x_in, units, self.async_settings, list(self.async_step_sizes), clamped, 0.0, None, events,
                deterministic=deterministic, rng=rng,
            )  # fmt: skip
        actions = self.output_actions(units.output)
        if isinstance(self.action_space, spaces.Box):
            actions = np.clip(actions, self.action_space.low, self.action_space.high)
        if not vectorized:
            actions = actions.squeeze(axis=0)
        bounds = itertools.pairwise(np.cumsum([0, *self.actor.hidden_sizes]))
        return actions, tuple(units.hidden[:, a:b].copy() for a, b in bounds)
