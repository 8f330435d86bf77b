"""Where the arithmetic of sampling, settling and the local updates runs: one interface, two implementations.

:class:`KernelBackend` runs it as compiled numba calls on numpy views of the CPU float32 parameters
(the per-step algorithm is dispatch-bound in torch); :class:`TorchBackend` runs the torch mathematics
of :mod:`sb3_mapprop.coagent` on any device and for every output head. :func:`make_backend` picks one
when the policy is built; nothing else asks which one is in use. Both draw their noise from the
policy's numpy generator in the same layout, so given the same seed they sample the same values.
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop import kernel
from sb3_mapprop.coagent import CoagentNetwork, gaussian_log_prob, per_sample_weight_gradients, weight_gradients
from sb3_mapprop.optim import flat_zeros_like
from sb3_mapprop.traces import EligibilityTraces

if TYPE_CHECKING:
    from sb3_mapprop.policies import MAPPropPolicy

NETWORKS = ("actor", "critic")


@dataclass
class PolicySample:
    """One forward sample of both networks, as numpy arrays (what the rollout buffer stores)."""

    actions: np.ndarray
    values: np.ndarray
    log_probs: np.ndarray
    actor_hidden: np.ndarray
    critic_hidden: np.ndarray
    critic_output: np.ndarray


@dataclass
class SettledBatch:
    """
    A batch of one network after settling.

    :param state: the settled values in the backend's own layout (passed back to :meth:`Backend.write_gradients`)
    :param output_mean: the output layer's first potential at the settled values, ``(batch,)`` (the
        critic's settled ``A_bar``)
    :param residual: mean over the batch of ``||grad_H log Pr(H | S, A)||`` at the settled values
    """

    state: Any
    output_mean: np.ndarray
    residual: float


def concat(hiddens: list[th.Tensor], n: int) -> np.ndarray:
    """Hidden layers side by side as one numpy array (empty for a network without hidden layers)."""
    return th.cat(hiddens, dim=1).cpu().numpy() if hiddens else np.zeros((n, 0), dtype=np.float32)


def batch_mean(values: np.ndarray) -> float:
    """The mean of a small array; for one sample (the per-step algorithm) without numpy's reduction machinery."""
    return float(values[0]) if values.size == 1 else float(values.mean())


class Backend(ABC):
    """
    The arithmetic MAPProp needs, on the policy's networks and the optimizer's gradient buffers.

    :param policy: the policy whose networks it computes with
    """

    def __init__(self, policy: MAPPropPolicy) -> None:
        self.policy = policy
        self.networks: dict[str, CoagentNetwork] = {"actor": policy.actor, "critic": policy.critic}
        self.params = [p for group in policy.optimizer.param_groups for p in group["params"]]
        if all(p.grad is None for p in self.params):
            # views into one buffer: the compiled Adam step reads them as one array
            for p, grad in zip(self.params, flat_zeros_like(self.params), strict=True):
                p.grad = grad
        for p in self.params:
            if p.grad is None:
                p.grad = th.zeros_like(p)

    @property
    def rng(self) -> np.random.Generator:
        return self.policy._rng

    def draws(self, name: str, n: int) -> tuple[np.ndarray, np.ndarray]:
        """One network's forward-sample noise, the kernel's layout: standard normal draws for every
        hidden unit and output potential, then uniform draws (one per sample, or per discrete unit of
        a multi-unit head)."""
        net = self.networks[name]
        width = sum(net.hidden_sizes) + net.head.n_potentials
        n_uniform = net.head.n_uniform
        normal = self.rng.standard_normal((n, width), dtype=np.float32)
        return normal, self.rng.random(n if n_uniform <= 1 else (n, n_uniform), dtype=np.float32)

    def settle_noise(self, n_steps: int, n: int, name: str, noise_std: float) -> np.ndarray | None:
        """Noise added at each settling step, ``(n_steps, batch, hidden units)``, or None without noise."""
        if noise_std <= 0:
            return None
        width = sum(self.networks[name].hidden_sizes)
        return (noise_std * self.rng.standard_normal((n_steps, n, width))).astype(np.float32)

    @abstractmethod
    def features(self, obs: VecEnvObs) -> Any:
        """The networks' input ``H^0`` for a batch of raw observations."""

    @abstractmethod
    def sample(self, obs: VecEnvObs) -> PolicySample:
        """A forward sample of actor and critic (Algorithm 2, line 10) for observations as the VecEnv gives them."""

    @abstractmethod
    def settle(
        self,
        name: str,
        x: Any,
        hidden: np.ndarray,
        output: np.ndarray,
        n_steps: int,
        step_sizes: list[float],
        noise_std: float,
    ) -> SettledBatch:
        """MAP gradient ascent (eq. 8/9) on a copy of ``hidden``, the output clamped at ``output``."""

    @abstractmethod
    def write_gradients(
        self,
        name: str,
        x: Any,
        settled: SettledBatch,
        coef: np.ndarray,
        signal: np.ndarray,
        traces: EligibilityTraces | None = None,
        decay: np.ndarray | None = None,
    ) -> None:
        """
        Write the negated ascent direction of ``name``'s layers into the optimizer's gradients.

        Without traces (batch update): ``mean_batch(signal * coef * grad_W log pi_l)`` (eq. 3/5, 17).
        With traces (Algorithm 2): ``z <- decay * z + coef * grad_W log pi_l``, then ``mean_env(signal * z)``.

        :param coef: per-sample factor on the local gradient (1 for the actor; the critic rule's factor)
        :param signal: per-sample reinforcement: TD error, advantage, or the critic's target error
        """

    @abstractmethod
    def squared_norms(self) -> np.ndarray:
        """Sum of squares of every parameter's gradient, optimizer order (non-finite where any entry is)."""


class KernelBackend(Backend):
    """The compiled CPU kernels of :mod:`sb3_mapprop.kernel` on numpy views of float32 CPU parameters."""

    def __init__(self, policy: MAPPropPolicy) -> None:
        super().__init__(policy)
        self.kernels = {name: kernel.KernelNetwork(net) for name, net in self.networks.items()}
        self._grads = [p.grad.numpy() for p in self.params]  # type: ignore[union-attr]
        self._flat_grads = tuple(g.reshape(-1) for g in self._grads)
        self._offsets = {"actor": 0, "critic": 2 * policy.actor.n_layers}
        # per network, its layers' weight and bias gradients (optimizer order: W^1, b^1, W^2, ...)
        self._layer_grads = {
            name: (
                tuple(self._grads[self._offsets[name] + 2 * layer] for layer in range(len(k.Ws))),
                tuple(self._grads[self._offsets[name] + 2 * layer + 1] for layer in range(len(k.Ws))),
            )
            for name, k in self.kernels.items()
        }
        self._box = isinstance(policy.action_space, spaces.Box)

    @staticmethod
    def supports(policy: MAPPropPolicy) -> bool:
        return all(kernel.KernelNetwork.supports(net) for net in (policy.actor, policy.critic))

    def features(self, obs: VecEnvObs) -> np.ndarray:
        return self.policy.features_numpy(obs)

    def sample(self, obs: VecEnvObs) -> PolicySample:
        x = self.features(obs)
        actor, critic = self.kernels["actor"], self.kernels["critic"]
        a_h, a_pot, a_idx, a_val = actor.sample(x, self.rng)
        c_h, c_pot, _, c_val = critic.sample(x, self.rng)
        if actor.head == kernel.HEAD_CATEGORICAL:  # a_val holds the softmax probabilities
            actions = a_idx
            log_probs = np.log(a_val[np.arange(len(a_idx)), a_idx] + 1e-30)
        else:
            actions = a_val.reshape((-1, *self.policy.action_space.shape))  # type: ignore[misc]
            log_probs = gaussian_log_prob(a_val, a_pot, actor.out_var)  # type: ignore[arg-type]
        return PolicySample(actions, c_pot[:, 0].copy(), log_probs.astype(np.float32), a_h, c_h, c_val[:, 0].copy())

    def settle(
        self,
        name: str,
        x: np.ndarray,
        hidden: np.ndarray,
        output: np.ndarray,
        n_steps: int,
        step_sizes: list[float],
        noise_std: float,
    ) -> SettledBatch:
        h = np.array(hidden, dtype=np.float32, order="C")  # settled in place: a copy, the buffer keeps the sample
        k = self.kernels[name]
        pot, sig, residual = k.settle(x, h, output, n_steps, step_sizes, noise_std, self.rng)
        return SettledBatch((h, sig), pot[:, k.uoffs[-2]], batch_mean(residual))

    def write_gradients(
        self,
        name: str,
        x: np.ndarray,
        settled: SettledBatch,
        coef: np.ndarray,
        signal: np.ndarray,
        traces: EligibilityTraces | None = None,
        decay: np.ndarray | None = None,
    ) -> None:
        h, sig = settled.state
        k = self.kernels[name]
        grads_w, grads_b = self._layer_grads[name]
        if traces is not None:
            zw, zb = traces.numpy_views(name)
            kernel.trace_step(x, h, k.offs, k.uoffs, sig, coef, decay, signal, zw, zb, grads_w, grads_b)
            return
        # a batch update is a few small matrix products: torch's, on views of the kernel's arrays
        split = lambda a, offs: [th.from_numpy(a[:, i:j].copy()) for i, j in itertools.pairwise(offs)]  # noqa: E731
        inputs = [th.from_numpy(x), *split(h, k.offs)]
        updates = weight_gradients(inputs, split(sig, k.uoffs), th.from_numpy(np.asarray(signal * coef, dtype=np.float32)))
        for (dw, db), gw, gb in zip(updates, grads_w, grads_b, strict=True):
            np.negative(dw.numpy(), out=gw)
            np.negative(db.numpy(), out=gb)

    def squared_norms(self) -> np.ndarray:
        return kernel.squared_norms(self._flat_grads)


class TorchBackend(Backend):
    """The torch mathematics of :mod:`sb3_mapprop.coagent`: any device, dtype and output head."""

    @property
    def device(self) -> th.device:
        return self.params[0].device

    def _tensor(self, array: np.ndarray) -> th.Tensor:
        tensor = th.as_tensor(array, device=self.device)
        return tensor.to(self.params[0].dtype) if tensor.is_floating_point() else tensor

    def features(self, obs: VecEnvObs) -> th.Tensor:
        return self.policy.features_tensor(obs)

    def sample(self, obs: VecEnvObs) -> PolicySample:
        n = len(next(iter(obs.values()))) if isinstance(obs, dict) else len(obs)
        a_normal, a_uniform = self.draws("actor", n)
        c_normal, _ = self.draws("critic", n)
        actor, critic = self.networks["actor"], self.networks["critic"]
        with th.no_grad():
            x = self.features(obs)
            a_hs, action, a_pot = actor.sample(x, normal=self._tensor(a_normal), uniform=self._tensor(a_uniform))
            c_hs, c_out, c_pot = critic.sample(x, normal=self._tensor(c_normal))
            log_probs = actor.head.log_prob(a_pot, action)
        actions = action.cpu().numpy()
        if isinstance(self.policy.action_space, spaces.Box):
            actions = actions.reshape((-1, *self.policy.action_space.shape))  # type: ignore[misc]
        return PolicySample(
            actions,
            c_pot[:, 0].cpu().numpy(),
            log_probs.cpu().numpy().astype(np.float32),
            concat(a_hs, n),
            concat(c_hs, n),
            c_out[:, 0].cpu().numpy(),
        )

    @th.no_grad()
    def settle(
        self,
        name: str,
        x: th.Tensor,
        hidden: np.ndarray,
        output: np.ndarray,
        n_steps: int,
        step_sizes: list[float],
        noise_std: float,
    ) -> SettledBatch:
        net = self.networks[name]
        hiddens = list(th.split(self._tensor(hidden), net.hidden_sizes, dim=1)) if net.hidden_sizes else []
        noise = self.settle_noise(n_steps, len(hidden), name, noise_std)
        settled = net.settle(
            x, hiddens, self._tensor(output), n_steps, step_sizes, noise=None if noise is None else self._tensor(noise)
        )
        return SettledBatch(settled, settled.output_potential[:, 0].cpu().numpy(), float(settled.residual.mean()))

    @th.no_grad()
    def write_gradients(
        self,
        name: str,
        x: th.Tensor,
        settled: SettledBatch,
        coef: np.ndarray,
        signal: np.ndarray,
        traces: EligibilityTraces | None = None,
        decay: np.ndarray | None = None,
    ) -> None:
        net = self.networks[name]
        state = settled.state
        inputs = net.layer_inputs(x, state.hiddens)
        if traces is None:
            updates = weight_gradients(inputs, state.signals, self._tensor(np.asarray(signal * coef, dtype=np.float32)))
        else:
            assert decay is not None, "traces need their decay"
            coef_t = self._tensor(np.asarray(coef, dtype=np.float32)).reshape(-1, 1)
            traces.accumulate(
                name, per_sample_weight_gradients(inputs, [s * coef_t for s in state.signals]), self._tensor(decay)
            )
            updates = traces.ascent_direction(name, self._tensor(np.asarray(signal, dtype=np.float32)))
        for layer, (dw, db) in enumerate(updates):
            net.weights[layer].grad.copy_(-dw)  # type: ignore[union-attr]
            net.biases[layer].grad.copy_(-db)  # type: ignore[union-attr]

    def squared_norms(self) -> np.ndarray:
        norms = th._foreach_norm([p.grad for p in self.params])  # type: ignore[misc]
        return th.stack(norms).cpu().double().numpy() ** 2


def make_backend(policy: MAPPropPolicy) -> Backend:
    """The compiled backend where the policy allows it (``use_fast_kernel``, CPU float32, softmax or
    Gaussian head), the torch one otherwise."""
    if policy.use_fast_kernel and KernelBackend.supports(policy):
        return KernelBackend(policy)
    return TorchBackend(policy)
