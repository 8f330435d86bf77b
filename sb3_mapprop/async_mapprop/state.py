"""The state of asynchronous MAP propagation (Algorithm 3): per env, what the units carry from tick to tick.

In Algorithm 3 the hidden units never stop: they keep updating by eq. 8 while the output is sampled
and while it is clamped, so their values, the momentum of those values (eq. 12), the traces (eq. 13)
and the TD errors waiting in each layer's queue persist across time steps within an episode, and
are reset to zero at its start (line 18). This module holds that state as numpy arrays, one row per
env; the arithmetic of a phase is the backends' (:meth:`sb3_mapprop.common.backends.Backend.async_phase`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sb3_mapprop.common.coagent import CoagentNetwork, output_units

# TD errors one hidden layer can hold before it next updates; on overflow the newest two are summed
QUEUE_CAPACITY = 16


@dataclass
class UnitState:
    """
    One network's units, ``n`` envs.

    :param hidden: ``H^1 .. H^{L-1}`` side by side, ``(n, sum(hidden_sizes))``
    :param output: the output's current value ``A``, ``(n, output values)`` (a categorical choice as its index)
    :param sampled: per env, whether the output has been sampled since the episode started
    :param momentum: ``g^l`` of every hidden unit then of every output unit, eq. 12
    :param queue: per env and hidden layer, the TD errors not yet applied (oldest first)
    :param queue_len: how many each queue holds
    """

    hidden: np.ndarray
    output: np.ndarray
    sampled: np.ndarray
    momentum: np.ndarray
    queue: np.ndarray
    queue_len: np.ndarray

    @classmethod
    def zeros(cls, net: CoagentNetwork, n: int) -> UnitState:
        """Line 18: zero unit values, zero momentum, empty queues."""
        width = sum(net.hidden_sizes)
        n_out = output_units(net.head)  # one value per unit: a categorical choice as its index
        n_hidden = len(net.hidden_sizes)
        return cls(
            hidden=np.zeros((n, width), dtype=np.float32),
            output=np.zeros((n, n_out), dtype=np.float32),
            sampled=np.zeros(n, dtype=bool),
            momentum=np.zeros((n, width + output_units(net.head)), dtype=np.float32),
            queue=np.zeros((n, n_hidden, QUEUE_CAPACITY), dtype=np.float32),
            queue_len=np.zeros((n, n_hidden), dtype=np.int64),
        )

    def reset(self, envs: np.ndarray) -> None:
        """Zero the given envs' units (an episode starts there)."""
        for array in (self.hidden, self.output, self.momentum, self.queue, self.queue_len):
            array[envs] = 0
        self.sampled[envs] = False

    def push(self, deltas: np.ndarray, envs: np.ndarray) -> None:
        """Algorithm 3, line 29: ``delta`` into every hidden layer's queue, for the given envs."""
        for e in np.flatnonzero(envs):
            for layer in range(self.queue.shape[1]):
                k = self.queue_len[e, layer]
                if k == QUEUE_CAPACITY:  # a layer that has not updated for many steps: keep the sum
                    self.queue[e, layer, k - 1] += deltas[e]
                else:
                    self.queue[e, layer, k] = deltas[e]
                    self.queue_len[e, layer] = k + 1


@dataclass
class AsyncRun:
    """
    What the algorithm carries between env steps besides the units: the critic's ``A_bar`` of the
    last step (section 3.3's ``A_bar'``), the reward it led to, and whether a TD error is due.

    :param units: the actor's and the critic's :class:`UnitState`
    :param previous_mean: per env, the critic's ``A_bar`` when the last action was chosen
    :param pending: per env, whether the last step's TD error is still to be delivered (not at an episode start)
    :param reward: per env, the last step's reward
    """

    units: dict[str, UnitState]
    previous_mean: np.ndarray
    pending: np.ndarray
    reward: np.ndarray

    @classmethod
    def zeros(cls, networks: dict[str, CoagentNetwork], n: int) -> AsyncRun:
        return cls(
            units={name: UnitState.zeros(net, n) for name, net in networks.items()},
            previous_mean=np.zeros(n, dtype=np.float32),
            pending=np.zeros(n, dtype=bool),
            reward=np.zeros(n, dtype=np.float32),
        )

    def fits(self, networks: dict[str, CoagentNetwork], n: int) -> bool:
        """Whether this state belongs to these networks and ``n`` envs (a loaded model's, else it starts afresh)."""
        fresh = AsyncRun.zeros(networks, n)
        return all(
            getattr(self.units[name], key).shape == getattr(fresh.units[name], key).shape
            for name in networks
            for key in ("hidden", "output", "momentum", "queue")
        ) and set(self.units) == set(networks)

    def reset(self, envs: np.ndarray) -> None:
        """An episode starts in the given envs (boolean mask)."""
        idx = np.flatnonzero(envs)
        for units in self.units.values():
            units.reset(idx)
        self.previous_mean[idx] = 0.0
        self.pending[idx] = False
        self.reward[idx] = 0.0
