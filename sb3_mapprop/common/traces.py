"""Eligibility traces of the online mode (Algorithm 2, lines 7 and 18-19): one per env, layer and network."""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch as th

from sb3_mapprop.common.coagent import CoagentNetwork


class EligibilityTraces:
    """
    ``z^l`` for every layer of every network, kept per env across rollouts.

    ``z <- decay * z + grad_W log pi_l`` (decay ``gamma * lambda``, 0 where an episode starts, which is
    the reset of Algorithm 2's line 7), and the ascent direction of a step is ``mean_env(delta * z)``.
    The tensors live on the networks' device; on the CPU the compiled kernel updates them in place
    through numpy views (:meth:`numpy_views`).

    :param networks: the networks by name (``"actor"``, ``"critic"``)
    :param n_envs: number of parallel envs
    """

    def __init__(self, networks: Mapping[str, CoagentNetwork], n_envs: int) -> None:
        self.n_envs = int(n_envs)
        self.weights: dict[str, list[th.Tensor]] = {}
        self.biases: dict[str, list[th.Tensor]] = {}
        for name, net in networks.items():
            self.weights[name] = [th.zeros((self.n_envs, *w.shape), device=w.device, dtype=w.dtype) for w in net.weights]
            self.biases[name] = [th.zeros((self.n_envs, *b.shape), device=b.device, dtype=b.dtype) for b in net.biases]
        self._views: dict[str, tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]] = {}

    def reset(self, envs: Sequence[int] | np.ndarray | None = None) -> None:
        """Zero the traces of the given envs (all when None)."""
        for tensors in (*self.weights.values(), *self.biases.values()):
            for z in tensors:
                if envs is None:
                    z.zero_()
                else:
                    z[th.as_tensor(np.asarray(envs), device=z.device)] = 0.0

    def follow(self, networks: Mapping[str, CoagentNetwork]) -> None:
        """Move the traces to their networks' device and dtype, keeping their values (after ``policy.to()``,
        ``.double()``...)."""
        for name, net in networks.items():
            for tensors, params in ((self.weights[name], net.weights), (self.biases[name], net.biases)):
                for i, (z, p) in enumerate(zip(tensors, params, strict=True)):
                    if z.dtype != p.dtype or z.device != p.device:
                        tensors[i] = z.to(device=p.device, dtype=p.dtype)
                        self._views.pop(name, None)

    def scale(self, factor: float) -> None:
        """``z <- factor * z`` for every trace (the asynchronous mode's discount, once per env step)."""
        th._foreach_mul_([*itertools.chain(*self.weights.values(), *self.biases.values())], factor)

    def accumulate(self, name: str, per_sample: Sequence[tuple[th.Tensor, th.Tensor]], decay: th.Tensor) -> None:
        """``z <- decay * z + g`` for every layer of ``name``; ``per_sample`` holds ``(gw, gb)`` per layer, per env.

        :param decay: per env, ``gamma * lambda`` or 0 at an episode start
        """
        for zw, zb, (gw, gb) in zip(self.weights[name], self.biases[name], per_sample, strict=True):
            zw.mul_(decay.reshape(-1, 1, 1)).add_(gw)
            zb.mul_(decay.reshape(-1, 1)).add_(gb)

    def ascent_direction(self, name: str, delta: th.Tensor) -> list[tuple[th.Tensor, th.Tensor]]:
        """``mean_env(delta * z)`` per layer of ``name``, weights and biases (Algorithm 2, line 19)."""
        scaled = delta / self.n_envs
        return [
            (th.tensordot(scaled, zw, dims=1), th.tensordot(scaled, zb, dims=1))
            for zw, zb in zip(self.weights[name], self.biases[name], strict=True)
        ]

    def numpy_views(self, name: str) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """Numpy arrays sharing memory with ``name``'s traces (CPU tensors only), for the compiled kernel."""
        if name not in self._views:
            self._views[name] = (
                tuple(z.numpy() for z in self.weights[name]),
                tuple(z.numpy() for z in self.biases[name]),
            )
        return self._views[name]

    def __getstate__(self) -> dict[str, Any]:
        # numpy views do not survive a pickle as views; they are rebuilt on first use
        state = dict(self.__dict__)
        state["_views"] = {}
        return state
