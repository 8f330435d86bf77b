"""Where the arithmetic of sampling, settling and the local updates runs: one interface, two implementations.

:class:`KernelBackend` runs it as compiled numba calls on numpy views of the CPU float32 parameters
(the per-step algorithm is dispatch-bound in torch); :class:`TorchBackend` runs the torch mathematics
of :mod:`sb3_mapprop.common.coagent` on any device and for every output head. :func:`make_backend` picks one
when the policy is built; nothing else asks which one is in use. Both draw their noise from the
policy's numpy generator in the same layout, so given the same seed they sample the same values.
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop.common import async_kernel, kernel
from sb3_mapprop.async_mapprop.state import UnitState
from sb3_mapprop.common.coagent import (
    AsyncSettings,
    CategoricalHead,
    CoagentNetwork,
    GaussianHead,
    MultiCategoricalHead,
    critic_coefficients,
    output_change,
    per_sample_weight_gradients,
    potential_scale,
    trace_scale,
    unit_momentum,
    weight_gradients,
)
from sb3_mapprop.common.optim import flat_zeros_like, online_step_bundled, online_td_step_bundled, online_update_step
from sb3_mapprop.common.traces import EligibilityTraces

if TYPE_CHECKING:
    from sb3_mapprop.common.policies import MAPPropPolicy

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
    features: np.ndarray | None = None  # the networks' input, where the backend computed it as numpy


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


class OnlineBatch(NamedTuple):
    """
    What Algorithm 2's update of one env step learns from (one row per env).

    :param delta: the TD error ``delta_t``
    :param decay: the traces' decay, ``gamma * lambda`` or 0 where an episode started
    """

    actions: np.ndarray
    actor_hidden: np.ndarray
    critic_hidden: np.ndarray
    critic_output: np.ndarray
    values: np.ndarray
    delta: np.ndarray
    decay: np.ndarray


class OnlineResult(NamedTuple):
    """What an online update reports: the settle residuals (batch means) and the gradients' squared norms."""

    actor_residual: float
    critic_residual: float
    squares: np.ndarray


def concat(hiddens: list[th.Tensor], n: int) -> np.ndarray:
    """Hidden layers side by side as one numpy array (empty for a network without hidden layers)."""
    return th.cat(hiddens, dim=1).cpu().numpy() if hiddens else np.zeros((n, 0), dtype=np.float32)


def batch_mean(values: np.ndarray) -> float:
    """The mean of a small array; for one sample (the per-step algorithm) without numpy's reduction machinery."""
    return float(values[0]) if values.size == 1 else float(values.mean())


class HeldNoise:
    """
    The actor's forward-sample standard normals, drawn afresh every ``freq`` samples and reused in between
    (``noise_sample_freq``). A redraw takes the generator's draw where an every-sample draw would.

    :param freq: samples between two draws, >= 2
    """

    def __init__(self, freq: int) -> None:
        self.freq = freq
        self.count = 0
        self.normal: np.ndarray | None = None

    def fill(self, rng: np.random.Generator, out: np.ndarray) -> None:
        """Write this sample's draws into ``out`` (float32, one row per env)."""
        if self.normal is None or self.normal.shape != out.shape or self.count == self.freq:
            rng.standard_normal(None, np.float32, out)
            self.normal = out.copy()
            self.count = 0
        else:
            out[...] = self.normal
        self.count += 1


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
        self.held_noise = HeldNoise(policy.noise_sample_freq) if policy.noise_sample_freq > 1 else None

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
        if name == "actor" and self.held_noise is not None:
            normal = np.empty((n, width), dtype=np.float32)
            self.held_noise.fill(self.rng, normal)
        else:
            normal = self.rng.standard_normal((n, width), dtype=np.float32)
        return normal, self.rng.random(n if n_uniform <= 1 else (n, n_uniform), dtype=np.float32)

    def settle_noise(self, n_steps: int, n: int, name: str, noise_std: float) -> np.ndarray | None:
        """Noise added at each settling step, ``(n_steps, batch, hidden units)``, or None without noise."""
        if noise_std <= 0:
            return None
        width = sum(self.networks[name].hidden_sizes)
        return (noise_std * self.rng.standard_normal((n_steps, n, width))).astype(np.float32)

    def async_draws(
        self, name: str, n: int, settings: AsyncSettings, clamped: bool, deterministic: bool, rng: np.random.Generator
    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """One asynchronous phase's noise, the kernel's layout: the output's draws for every tick (standard
        normal ``(ticks, n, potentials)`` for a Gaussian head, uniform ``(ticks, n, uniform draws)`` for a
        discrete one; none when the output is clamped or its mode is taken), then the random schedule's
        uniform draws ``(ticks, n, hidden layers)``."""
        net = self.networks[name]
        ticks = settings.n_ticks
        normal = uniform = schedule = None
        if not (clamped or deterministic):
            if isinstance(net.head, GaussianHead):
                normal = rng.standard_normal((ticks, n, net.head.n_potentials), dtype=np.float32)
            else:
                uniform = rng.random((ticks, n, net.head.n_uniform), dtype=np.float32)
        if settings.schedule == "random" and net.hidden_sizes:
            schedule = rng.random((ticks, n, len(net.hidden_sizes)), dtype=np.float32)
        return normal, uniform, schedule

    def async_phase(
        self,
        name: str,
        x: Any,
        units: UnitState,
        settings: AsyncSettings,
        step_sizes: list[float],
        clamped: bool,
        decay: float,
        traces: EligibilityTraces | None,
        events: np.ndarray,
        deterministic: bool = False,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """
        N' ticks of Algorithm 3 for ``name`` (lines 21-25, or with ``clamped`` lines 32-35), in place on
        ``units``: each tick samples the output (or keeps it clamped), updates the output's momentum and
        trace, then runs HIDDEN_UNITS_UPDATE on every hidden layer the schedule picks (eq. 8, 12, 13 and
        a queued TD error applied to the layer's gradient).

        The critic's traces carry the factor ``A - A_bar`` (eq. 17). Without ``traces`` (acting only,
        ``predict``) no trace is kept and no TD error is applied. A TD error applied to a layer
        adds ``-delta z / n_envs`` to its parameters' gradients and marks it in ``events`` (the optimizer
        steps after the env step).

        :param rng: where the phase's noise comes from (the policy's generator by default)
        :return: the output layer's potential after the phase, ``(n, potentials)`` (the critic's ``A_bar`` first)
        """
        return torch_async_phase(
            self, name, x, units, settings, step_sizes, clamped, decay, traces, events, deterministic, rng or self.rng
        )

    def async_deliver(
        self,
        name: str,
        deltas: np.ndarray,
        envs: np.ndarray,
        traces: EligibilityTraces,
        events: np.ndarray,
        layers: str,
        units: UnitState | None = None,
    ) -> None:
        """
        A TD error reaching ``name``'s layers directly: ``layers="output"`` is line 30 (the output layer's
        ``W^L += alpha delta z^L``); ``"all"`` is the episode's last TD error, applied to every layer
        with its trace as it is (with the errors still queued in ``units``, which are emptied), since the
        units are reset before they would next update.

        :param deltas: per env, the TD error; only the envs in the boolean mask ``envs`` take it
        """
        net = self.networks[name]
        n = len(deltas)
        chosen = [net.n_layers - 1] if layers == "output" else list(range(net.n_layers))
        weight = np.where(envs, deltas, 0.0).astype(np.float32)
        for layer in chosen:
            per_env = weight.copy()
            if layers == "all" and units is not None and layer < net.n_layers - 1:
                queued = units.queue[:, layer, :].sum(-1)
                per_env = per_env + np.where(envs, queued, 0.0).astype(np.float32)
            if not per_env.any():
                continue
            zw, zb = traces.weights[name][layer], traces.biases[name][layer]
            scaled = th.as_tensor(per_env / n, device=zw.device, dtype=zw.dtype)
            net.weights[layer].grad.sub_(th.tensordot(scaled, zw, dims=1))  # type: ignore[union-attr]
            net.biases[layer].grad.sub_(th.tensordot(scaled, zb, dims=1))  # type: ignore[union-attr]
            events[layer] = True
        if layers == "all" and units is not None:
            idx = np.flatnonzero(envs)
            units.queue[idx] = 0.0
            units.queue_len[idx] = 0

    @abstractmethod
    def features(self, obs: VecEnvObs) -> Any:
        """The networks' input ``H^0`` for a batch of raw observations."""

    @abstractmethod
    def sample(self, obs: VecEnvObs) -> PolicySample:
        """A forward sample of actor and critic (Algorithm 2, line 10) for observations as the VecEnv gives them."""

    def sample_next(self, obs: VecEnvObs) -> PolicySample:
        """:meth:`sample` for a rollout's next step: the same values, in arrays the backend may reuse two
        calls later (the rollout stores a sample before it takes the one after next)."""
        return self.sample(obs)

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

    def online_update(
        self,
        x: Any,
        batch: OnlineBatch,
        n_steps: int,
        step_sizes: dict[str, list[float]],
        critic_rule: str,
        traces: EligibilityTraces,
        noise_std: float = 0.0,
    ) -> OnlineResult:
        """
        Algorithm 2's update of one env step for every env (lines 12-19): settle actor and critic with
        their outputs clamped, write every layer's gradient through the traces, and the squared norms.

        :param x: the networks' input at the step (:meth:`features`)
        :param batch: the step's forward sample and TD error
        :param n_steps: N, the settling steps
        :param step_sizes: alpha_h per hidden layer of each network
        :param critic_rule: the critic's factor (:func:`sb3_mapprop.common.coagent.critic_coefficients`)
        :param traces: the eligibility traces
        :param noise_std: the settle noise's std (``settle_noise``)
        """
        actor = self.settle("actor", x, batch.actor_hidden, batch.actions, n_steps, step_sizes["actor"], noise_std)
        critic = self.settle("critic", x, batch.critic_hidden, batch.critic_output, n_steps, step_sizes["critic"], noise_std)
        coef = critic_coefficients(critic_rule, batch.critic_output, batch.values, critic.output_mean)
        self.write_gradients("actor", x, actor, np.ones_like(batch.delta), batch.delta, traces, batch.decay)
        self.write_gradients("critic", x, critic, coef.astype(np.float32), batch.delta, traces, batch.decay)
        return OnlineResult(actor.residual, critic.residual, self.squared_norms())

    def zero_gradients(self) -> None:
        """Zero every parameter's gradient (the asynchronous mode adds its TD-error updates into them)."""
        for p in self.params:
            p.grad.zero_()  # type: ignore[union-attr]

    @abstractmethod
    def squared_norms(self) -> np.ndarray:
        """Sum of squares of every parameter's gradient, optimizer order (non-finite where any entry is)."""


class KernelBackend(Backend):
    """The compiled CPU kernels of :mod:`sb3_mapprop.common.kernel` on numpy views of float32 CPU parameters."""

    def __init__(self, policy: MAPPropPolicy) -> None:
        super().__init__(policy)
        self.kernels = {name: kernel.KernelNetwork(net) for name, net in self.networks.items()}
        self._grads = [p.grad.numpy() for p in self.params]  # type: ignore[union-attr]
        self._flat_grads = tuple(g.reshape(-1) for g in self._grads)
        self._offsets = {"actor": 0, "critic": 2 * policy.actor.n_layers}
        self._stepper: OnlineStepper | None = None  # the last online_stepper, kept across rollouts
        # per network, its layers' weight and bias gradients (optimizer order: W^1, b^1, W^2, ...)
        self._layer_grads = {
            name: (
                tuple(self._grads[self._offsets[name] + 2 * layer] for layer in range(len(k.Ws))),
                tuple(self._grads[self._offsets[name] + 2 * layer + 1] for layer in range(len(k.Ws))),
            )
            for name, k in self.kernels.items()
        }
        self._box = isinstance(policy.action_space, spaces.Box)
        self._async_views: dict[str, tuple] = {}
        self._async_consts: dict[tuple, tuple] = {}
        self._empty3 = np.zeros((0, 0, 0), dtype=np.float32)
        self._empty_len = np.zeros((0, 0), dtype=np.int64)
        self._sample_bundle: kernel.ArgBundle | None = None  # sample_pair_into's constant arguments
        self._bundled_rng: np.random.Generator | None = None  # the generator in it
        self._reused_outputs: dict[int, list[tuple[np.ndarray, ...]]] = {}  # sample_next's two sets per batch size

    @staticmethod
    def supports(policy: MAPPropPolicy) -> bool:
        return all(kernel.KernelNetwork.supports(net) for net in (policy.actor, policy.critic))

    def features(self, obs: VecEnvObs) -> np.ndarray:
        return self.policy.features_numpy(obs)

    def sample(self, obs: VecEnvObs) -> PolicySample:
        x = self.features(obs)
        return self._sample_into(x, self._sample_outputs(x.shape[0]))

    def sample_next(self, obs: VecEnvObs) -> PolicySample:
        """:meth:`sample` into one of two sets of arrays kept per batch size, taken in turn: returning new
        arrays from the compiled call cost as much as computing the sample."""
        x = self.features(obs)
        pair = self._reused_outputs.get(x.shape[0])
        if pair is None:
            pair = self._reused_outputs[x.shape[0]] = [self._sample_outputs(x.shape[0]), self._sample_outputs(x.shape[0])]
        outputs = pair[0]
        pair.reverse()
        return self._sample_into(x, outputs)

    def _sample_outputs(self, n: int) -> tuple[np.ndarray, ...]:
        """Arrays for :func:`sb3_mapprop.common.kernel.sample_pair_into`'s outputs at batch ``n``."""
        a, c = self.kernels["actor"], self.kernels["critic"]
        n_out = int(a.uoffs[-1] - a.offs[-1])
        return (
            np.empty((n, int(a.offs[-1])), np.float32), np.empty(n, np.int64), np.empty((n, n_out), np.float32),
            np.empty(n, np.float32), np.empty((n, int(c.offs[-1])), np.float32), np.empty(n, np.float32),
            np.empty(n, np.float32),
        )  # fmt: skip

    def _sample_into(self, x: np.ndarray, outputs: tuple[np.ndarray, ...]) -> PolicySample:
        rng = self.rng
        # a stand-in generator (a wrapper recording the draws), which numba cannot hold, or held noise
        if type(rng) is not np.random.Generator or self.held_noise is not None:
            self._sample_drawn_in_python(x, outputs, rng)
            return self._policy_sample(x, outputs)
        if self._sample_bundle is None or self._bundled_rng is not rng:  # a reseed makes a new generator
            actor, critic = self._sample_constants()
            self._sample_bundle = kernel.make_bundle((rng, *actor, *critic))
            self._bundled_rng = rng
        # the noise is drawn inside the compiled call (four numpy generator calls cost as much as the sample)
        kernel.sample_pair_into(self._sample_bundle, x, outputs)
        return self._policy_sample(x, outputs)

    def _sample_drawn_in_python(self, x: np.ndarray, outputs: tuple[np.ndarray, ...], rng: Any) -> None:
        """:func:`sb3_mapprop.common.kernel.sample_pair_into` with the noise drawn here from ``rng``, by the same calls in
        the same order (actor normal, actor uniform, critic normal, critic uniform; float32)."""
        a, c = self.kernels["actor"], self.kernels["critic"]
        n, f32 = x.shape[0], np.float32
        draws = [np.empty(shape, dtype=f32) for shape in ((n, int(a.uoffs[-1])), (n,), (n, int(c.uoffs[-1])), (n,))]
        if self.held_noise is not None:
            self.held_noise.fill(rng, draws[0])
        else:
            rng.standard_normal(None, f32, draws[0])
        rng.random(None, f32, draws[1])
        rng.standard_normal(None, f32, draws[2])
        rng.random(None, f32, draws[3])
        actor, critic = self._sample_constants()
        a_h, _, a_idx, a_val, log_probs, c_h, values, critic_output = kernel.sample_pair(
            x, *actor, draws[0], draws[1], *critic, draws[2], draws[3]
        )
        for out, value in zip(outputs, (a_h, a_idx, a_val, log_probs, c_h, values, critic_output), strict=True):
            out[...] = value

    def _sample_constants(self) -> tuple[tuple, tuple]:
        """:func:`sb3_mapprop.common.kernel.sample_pair`'s fixed arguments: the actor's (after ``x``, before its draws),
        then the critic's (before its draws); the compiled sample's bundle holds them after the generator."""
        a, c = self.kernels["actor"], self.kernels["critic"]
        return (
            (a.Ws, a.bs, a.offs, a.uoffs, a.stds, a.act, a.head, a.temperature, a._out_std, a.out_var),
            (c.Ws, c.bs, c.offs, c.uoffs, c.stds, c.act, c._out_std),
        )

    def _policy_sample(self, x: np.ndarray, outputs: tuple[np.ndarray, ...]) -> PolicySample:
        a_h, a_idx, a_val, log_probs, c_h, values, critic_output = outputs
        a = self.kernels["actor"]
        if a.head == kernel.HEAD_CATEGORICAL:
            actions = a_idx
        else:
            actions = a_val.reshape((-1, *self.policy.action_space.shape))  # type: ignore[arg-type, misc]
        return PolicySample(actions, values, log_probs, a_h, c_h, critic_output, x)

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

    def _async_arrays(self, name: str) -> tuple:
        """Per network, the gradient views and the stand-ins for absent traces (made once: never touched, of
        the traces' types, so a phase with and one without traces share one compilation)."""
        arrays = self._async_views.get(name)
        if arrays is None:
            offset = self._offsets[name]
            n_layers = len(self.kernels[name].Ws)
            arrays = self._async_views[name] = (
                tuple(self._grads[offset + 2 * layer] for layer in range(n_layers)),
                tuple(self._grads[offset + 2 * layer + 1] for layer in range(n_layers)),
                tuple(np.zeros((1, 1, 1), dtype=np.float32) for _ in range(n_layers)),
                tuple(np.zeros((1, 1), dtype=np.float32) for _ in range(n_layers)),
            )
        return arrays

    def _async_constants(self, name: str, step_sizes: list[float]) -> tuple:
        """Per network, the constants of every phase call (made again only when the step sizes change)."""
        key = (name, *step_sizes)
        constants = self._async_consts.get(key)
        if constants is None:
            k = self.kernels[name]
            constants = self._async_consts[key] = (
                (1.0 / k.variances).astype(np.float32),
                np.asarray(step_sizes, dtype=np.float32).reshape(-1),
                1.0 / k.temperature,
                1.0 / k.out_var,
            )
        return constants

    def async_phase(
        self,
        name: str,
        x: Any,
        units: UnitState,
        settings: AsyncSettings,
        step_sizes: list[float],
        clamped: bool,
        decay: float,
        traces: EligibilityTraces | None,
        events: np.ndarray,
        deterministic: bool = False,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """:meth:`Backend.async_phase` as one compiled call (:func:`sb3_mapprop.common.async_kernel.async_phase`)."""
        k = self.kernels[name]
        x = np.ascontiguousarray(x, dtype=np.float32)
        n = x.shape[0]
        normal, uniform, schedule = self.async_draws(name, n, settings, clamped, deterministic, rng or self.rng)
        inv_var, steps, inv_t, inv_out_var = self._async_constants(name, step_sizes)
        gw, gb, dummy_w, dummy_b = self._async_arrays(name)
        if traces is None:
            zw, zb, n_envs = dummy_w, dummy_b, n
        else:
            (zw, zb), n_envs = traces.numpy_views(name), traces.n_envs
        empty = self._empty3
        return async_kernel.async_phase(
            x,
            k.Ws,
            k.bs,
            k.offs,
            k.uoffs,
            inv_var,
            steps,
            k.act,
            k.head,
            inv_t,
            k._out_std,
            inv_out_var,
            units.hidden,
            units.output,
            units.sampled,
            units.momentum,
            units.queue,
            units.queue_len,
            clamped,
            deterministic,
            name == "critic",
            settings.beta,
            settings.alpha,
            settings.eps,
            decay,
            settings.n_ticks,
            empty if normal is None else normal,
            empty if uniform is None else uniform,
            empty if schedule is None else schedule,
            settings.update_prob,
            traces is not None,
            zw,
            zb,
            gw,
            gb,
            events,
            n_envs,
        )

    def async_deliver(
        self,
        name: str,
        deltas: np.ndarray,
        envs: np.ndarray,
        traces: EligibilityTraces,
        events: np.ndarray,
        layers: str,
        units: UnitState | None = None,
    ) -> None:
        """:meth:`Backend.async_deliver` as one compiled call (:func:`sb3_mapprop.common.async_kernel.deliver`)."""
        k = self.kernels[name]
        weight = np.where(envs, deltas, 0.0).astype(np.float32)
        gw, gb, _, _ = self._async_arrays(name)
        zw, zb = traces.numpy_views(name)
        with_queue = layers == "all" and units is not None
        queue, queue_len = (units.queue, units.queue_len) if units is not None else (self._empty3, self._empty_len)
        first = len(k.Ws) - 1 if layers == "output" else 0
        async_kernel.deliver(weight, zw, zb, gw, gb, events, first, queue, queue_len, envs, with_queue, traces.n_envs)

    def squared_norms(self) -> np.ndarray:
        return kernel.squared_norms(self._flat_grads)

    def online_update(
        self,
        x: Any,
        batch: OnlineBatch,
        n_steps: int,
        step_sizes: dict[str, list[float]],
        critic_rule: str,
        traces: EligibilityTraces,
        noise_std: float = 0.0,
    ) -> OnlineResult:
        """:meth:`Backend.online_update` as one compiled call (:func:`sb3_mapprop.common.kernel.online_update`)."""
        if noise_std > 0:  # the settle noise is drawn in Python
            return super().online_update(x, batch, n_steps, step_sizes, critic_rule, traces, noise_std)
        return OnlineResult(*kernel.online_update(*self._online_args(x, batch, n_steps, step_sizes, critic_rule, traces)))

    def online_step(
        self,
        x: np.ndarray,
        batch: OnlineBatch,
        n_steps: int,
        step_sizes: dict[str, list[float]],
        critic_rule: str,
        traces: EligibilityTraces,
        adam_args: tuple,
    ) -> tuple[OnlineResult, int]:
        """:meth:`online_update` and the checked Adam step in one compiled call
        (:func:`sb3_mapprop.common.optim.online_update_step`).

        :param adam_args: :meth:`sb3_mapprop.common.optim.KernelAdam.step_arguments`
        :return: the update's result, and -1 when the step was taken, -2 when a gradient was not finite
            (no step), else the index of the first parameter the step would have made non-finite (no step)
        """
        online_args = self._online_args(x, batch, n_steps, step_sizes, critic_rule, traces)
        a_res, c_res, squares, bad = online_update_step(online_args, adam_args)
        return OnlineResult(a_res, c_res, squares), int(bad)

    def online_stepper(
        self, n_steps: int, step_sizes: dict[str, list[float]], critic_rule: str, traces: EligibilityTraces
    ) -> OnlineStepper:
        """An :class:`OnlineStepper` over the current parameters, traces and gradients (for one rollout): the
        last one while it was gathered from the same objects (at n_steps 1, building it every rollout cost
        as much as the VecEnv's step), its statistics at zero and its optimizer arguments to be gathered."""
        kept = self._stepper
        if kept is not None and kept.gathered_from(n_steps, step_sizes, critic_rule, traces):
            kept.restart()
            return kept
        self._stepper = OnlineStepper(self, n_steps, step_sizes, critic_rule, traces)
        return self._stepper

    def _online_args(
        self,
        x: np.ndarray,
        batch: OnlineBatch,
        n_steps: int,
        step_sizes: dict[str, list[float]],
        critic_rule: str,
        traces: EligibilityTraces,
    ) -> tuple:
        """:func:`sb3_mapprop.common.kernel.online_update`'s arguments."""
        a, c = self.kernels["actor"], self.kernels["critic"]
        assert c.head == kernel.HEAD_GAUSSIAN, "the critic's head is a Gaussian value"
        n = x.shape[0]
        # settled in place: copies, the buffer keeps the sample
        a_h = np.array(batch.actor_hidden, dtype=np.float32, order="C")
        c_h = np.array(batch.critic_hidden, dtype=np.float32, order="C")
        a_idx, a_val = a.clamped(batch.actions, n)
        a_zw, a_zb = traces.numpy_views("actor")
        c_zw, c_zb = traces.numpy_views("critic")
        a_gw, a_gb = self._layer_grads["actor"]
        c_gw, c_gb = self._layer_grads["critic"]
        return (
            x, batch.delta, batch.decay, n_steps, critic_rule == "reference", np.float32(1e-6), a._no_noise,
            self._flat_grads,
            a.Ws, a.bs, a_h, a.offs, a.uoffs, a.variances, a.step_array(step_sizes["actor"]), a.act, a.head, a_idx,
            a_val, a.temperature, a.out_var, a_zw, a_zb, a_gw, a_gb,
            c.Ws, c.bs, c_h, c.offs, c.uoffs, c.variances, c.step_array(step_sizes["critic"]), c.act,
            np.asarray(batch.critic_output, dtype=np.float32).reshape(n), batch.values, c.out_var, c_zw, c_zb, c_gw, c_gb,
        )  # fmt: skip

    def zero_gradients(self) -> None:
        for g in self._flat_grads:
            g.fill(0.0)


def _same_objects(a: tuple, b: tuple) -> bool:
    """Whether two tuples hold the same objects, item for item (the tuple itself first: the common case)."""
    return a is b or (len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True)))


class OnlineStepper:
    """
    The online update of one env step and its checked Adam step as one compiled call, with the arguments
    that stay the same within a rollout (weights, traces, gradients, layouts, settle step sizes) gathered
    once: per step only the sample, the TD error and the traces' decay are new. The update's statistics
    accumulate in :attr:`stats` (:func:`sb3_mapprop.common.optim.online_update_step_logged`'s order).

    Made by :meth:`KernelBackend.online_stepper` for one rollout; the same arithmetic as
    :meth:`KernelBackend.online_step`.
    """

    def __init__(
        self,
        backend: KernelBackend,
        n_steps: int,
        step_sizes: dict[str, list[float]],
        critic_rule: str,
        traces: EligibilityTraces,
    ) -> None:
        a, c = backend.kernels["actor"], backend.kernels["critic"]
        assert c.head == kernel.HEAD_GAUSSIAN, "the critic's head is a Gaussian value"
        self._actor, self._critic = a, c
        # what it was gathered from, held (so the ids stay theirs) for gathered_from
        self._sources = self._sources_of(step_sizes, traces)
        self._key = (n_steps, critic_rule, *map(id, self._sources))
        (a_zw, a_zb), (c_zw, c_zb), a_steps, c_steps = self._sources
        a_gw, a_gb = backend._layer_grads["actor"]
        c_gw, c_gb = backend._layer_grads["critic"]
        self._head = (n_steps, critic_rule == "reference", np.float32(1e-6), a._no_noise, backend._flat_grads)
        self._actor_static = (a.Ws, a.bs)
        self._actor_layout = (a.offs, a.uoffs, a.variances, a_steps, a.act, a.head)
        self._actor_tail = (a.temperature, a.out_var, a_zw, a_zb, a_gw, a_gb)
        self._critic_static = (c.Ws, c.bs)
        self._critic_layout = (c.offs, c.uoffs, c.variances, c_steps, c.act)
        self._critic_tail = (c.out_var, c_zw, c_zb, c_gw, c_gb)
        self._categorical = a.head == kernel.HEAD_CATEGORICAL
        self._dummy_idx = np.zeros(1, dtype=np.int64)
        self._decay = np.zeros(1, dtype=np.float32)
        self.n_actor = 2 * len(a.Ws)
        self.stats = np.zeros(6, dtype=np.float64)
        # the optimizer step's arguments, gathered once per rollout by the algorithm (MAPProp._online_update),
        # and whether the learning rates cannot change within the rollout (then they are set once)
        self.fixed_rates = False
        self.adam_args: tuple | None = None
        self.adam_state: Any = None  # the optimizer's state dict they were gathered from
        self._bundled: kernel.ArgBundle | None = None  # the constants and adam_args as one compiled-call argument
        self._bundled_adam: tuple | None = None
        # the rates as a function of the anneal fraction, for the rollout (plan_rates): (base, first, last)
        self._rate_plan = (np.zeros(1), np.zeros(0), np.zeros(0))
        self.planned_rates = False

    def restart(self) -> None:
        """Ready for another rollout: statistics at zero, the optimizer's arguments and rates to be read again."""
        self.stats.fill(0.0)
        self.fixed_rates = self.planned_rates = False
        self.adam_args = self.adam_state = None

    def plan_rates(self, base: float, first: list[float], last: list[float]) -> None:
        """Let the compiled step set the rates itself for the rest of the rollout, each parameter's
        ``base * (first + (last - first) * frac)`` at the anneal fraction each step passes: the same float64
        arithmetic as ``MAPProp._update_learning_rate``, without its Python per step.

        :param first: each parameter's scale at the anneal's start, in the optimizer's order; ``last`` at its end
        """
        base_arr, first_arr, last_arr = self._rate_plan
        if first_arr.shape[0] != len(first):
            self._rate_plan = base_arr, first_arr, last_arr = np.zeros(1), np.zeros(len(first)), np.zeros(len(first))
            self._bundled = None  # the bundle holds the plan's arrays
        base_arr[0] = base
        first_arr[:] = first
        last_arr[:] = last
        self.planned_rates = True

    def _sources_of(self, step_sizes: dict[str, list[float]], traces: EligibilityTraces) -> tuple:
        """The objects a stepper gathers from: the traces' views and the settle step sizes' arrays (new
        arrays when their values changed)."""
        a, c = self._actor, self._critic
        return (
            traces.numpy_views("actor"), traces.numpy_views("critic"),
            a.step_array(step_sizes["actor"]), c.step_array(step_sizes["critic"]),
        )  # fmt: skip

    def gathered_from(
        self, n_steps: int, step_sizes: dict[str, list[float]], critic_rule: str, traces: EligibilityTraces
    ) -> bool:
        """Whether these settings and the objects they give are the ones this stepper was gathered from."""
        return (n_steps, critic_rule, *map(id, self._sources_of(step_sizes, traces))) == self._key

    def _bundle(self, adam_args: tuple) -> kernel.ArgBundle:
        """The constant arguments with ``adam_args`` as one :class:`~sb3_mapprop.common.kernel.ArgBundle`, made again only
        when ``adam_args`` holds other objects (they are gathered every rollout, mostly the same ones)."""
        kept = self._bundled_adam
        if self._bundled is None or kept is None or not _same_objects(kept, adam_args):
            self._bundled = kernel.make_bundle((
                self._head, self._actor_static, self._actor_layout, self._actor_tail, self._critic_static,
                self._critic_layout, self._critic_tail, adam_args, self.n_actor, self._rate_plan,
            ))  # fmt: skip
        self._bundled_adam = adam_args  # the same objects: later steps of the rollout pass this tuple
        return self._bundled

    def _step_values(self, sample: PolicySample) -> tuple[np.ndarray, ...]:
        """The update's per-step arguments from ``sample``: the hidden samples copied (settled in place), the
        clamped action (indices for a softmax head, values otherwise), the critic's output and value."""
        n = sample.actor_hidden.shape[0]
        if self._categorical:
            a_idx, a_val = sample.actions.reshape(n), self._actor._dummy_val
        else:
            if self._dummy_idx.shape[0] != n:
                self._dummy_idx = np.zeros(n, dtype=np.int64)
            a_idx, a_val = self._dummy_idx, np.asarray(sample.actions, dtype=np.float32).reshape(n, -1)
        return sample.actor_hidden.copy(), a_idx, a_val, sample.critic_hidden.copy(), sample.critic_output, sample.values

    def step(
        self, x: np.ndarray, sample: PolicySample, delta: np.ndarray, decay: np.ndarray, adam_args: tuple, frac: float = -1.0
    ) -> tuple[np.ndarray, int]:
        """One update from ``sample`` (taken at ``x``) with TD error ``delta``.

        :param frac: the anneal fraction the planned rates are set for first (:meth:`plan_rates`); -1: the
            rates in ``adam_args`` as they are
        :return: the gradients' squared norms and :meth:`KernelBackend.online_step`'s ``bad``
        """
        a_h, a_idx, a_val, c_h, c_out, c_before = self._step_values(sample)
        squares, bad = online_step_bundled(
            self._bundle(adam_args), x, delta, decay, a_h, a_idx, a_val, c_h, c_out, c_before, self.stats, frac
        )
        return squares, int(bad)

    def step_stored(
        self, x: np.ndarray, sample: PolicySample, buffer: Any, t: int, next_values: np.ndarray, next_dones: np.ndarray,
        gamma: float, decay_rate: float, adam_args: tuple, frac: float = -1.0,
    ) -> tuple[np.ndarray, int]:  # fmt: skip
        """:meth:`step` for stored step ``t`` of ``buffer`` (a ``MAPPropRolloutBuffer``), its TD error (written to
        the buffer's advantages, as ``td_error``) and the traces' decay (``decay_rate`` = ``gamma * lambda``, 0
        where an episode started) computed in the same compiled call; ``frac`` as :meth:`step`'s."""
        n = x.shape[0]
        if self._decay.shape[0] != n:
            self._decay = np.zeros(n, dtype=np.float32)
        a_h, a_idx, a_val, c_h, c_out, c_before = self._step_values(sample)
        squares, bad = online_td_step_bundled(
            self._bundle(adam_args), x, buffer.advantages[t], self._decay, a_h, a_idx, a_val, c_h, c_out, c_before,
            self.stats, buffer.rewards, buffer.values, buffer.episode_starts, t, next_values, next_dones, np.float32(gamma),
            np.float32(decay_rate), frac,
        )  # fmt: skip
        return squares, int(bad)


class TorchBackend(Backend):
    """The torch mathematics of :mod:`sb3_mapprop.common.coagent`: any device, dtype and output head."""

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


def _head_action(net: CoagentNetwork, values: th.Tensor) -> th.Tensor:
    """The output's stored value (float, ``(n, values)``) as the head takes it."""
    if isinstance(net.head, CategoricalHead):
        return values[:, 0].long()
    if isinstance(net.head, MultiCategoricalHead):
        return values.long()
    return values


@th.no_grad()
def torch_async_phase(
    backend: Backend,
    name: str,
    x: th.Tensor | np.ndarray,
    units: UnitState,
    settings: AsyncSettings,
    step_sizes: list[float],
    clamped: bool,
    decay: float,
    traces: EligibilityTraces | None,
    events: np.ndarray,
    deterministic: bool,
    rng: np.random.Generator,
) -> np.ndarray:
    """:meth:`Backend.async_phase` in torch, on the networks' device (the kernel's reference)."""
    net = backend.networks[name]
    param = net.weights[0]
    device, dtype = param.device, param.dtype
    tensor = lambda a: th.as_tensor(a, device=device, dtype=dtype)  # noqa: E731
    x = tensor(x)
    n = x.shape[0]
    n_hidden = len(net.hidden_sizes)
    last = net.n_layers - 1
    normal, uniform, schedule = backend.async_draws(name, n, settings, clamped, deterministic, rng)
    hiddens = list(th.split(tensor(units.hidden), net.hidden_sizes, dim=1)) if n_hidden else []
    values = tensor(units.output)
    momentum = tensor(units.momentum)
    g_hidden = list(th.split(momentum[:, : sum(net.hidden_sizes)], net.hidden_sizes, dim=1)) if n_hidden else []
    g_out = momentum[:, sum(net.hidden_sizes) :]
    sampled = th.as_tensor(units.sampled, device=device)
    queue = th.as_tensor(units.queue, device=device, dtype=dtype)
    queue_len = th.as_tensor(units.queue_len, device=device)
    critic = name == "critic"
    n_envs = n if traces is None else traces.n_envs

    def coefficient(potential: th.Tensor) -> th.Tensor:
        # eq. 17: the critic's local gradients carry (A - A_bar), A_bar the mean at the current H^{L-1}
        return (values[:, 0] - potential[:, 0]).reshape(-1, 1) if critic else th.ones((n, 1), device=device, dtype=dtype)

    for tick in range(settings.n_ticks):
        inputs = [x, *hiddens]
        potential = net.potential(last, inputs[-1])
        # lines 22-24 (sampled) or 33-34 (clamped): the output unit, its momentum and trace
        if not clamped:
            if deterministic:
                new = net.head.mode(potential)
            else:
                new = net.head.sample(
                    potential,
                    normal=None if normal is None else tensor(normal[tick]),
                    uniform=None if uniform is None else tensor(uniform[tick]),
                )
            new_values = new.to(dtype).reshape(n, -1)
            change = output_change(net.head, values, new_values)
            if not isinstance(net.head, GaussianHead):  # an episode's first choice is a change (from 0 for a Gaussian)
                change = th.where(sampled.reshape(-1, 1), change, th.ones_like(change))
            g_out = unit_momentum(g_out, change, settings.beta)
            values = new_values
            sampled = th.ones_like(sampled)
        else:
            g_out = settings.beta * g_out
        if traces is not None:
            scale = potential_scale(net.head, trace_scale(g_out, settings.eps, settings.alpha))
            signal = net.head.signal(potential, _head_action(net, values)) * scale * coefficient(potential)
            traces.weights[name][last].mul_(decay).add_(inputs[-1].unsqueeze(-1) * signal.unsqueeze(-2))
            traces.biases[name][last].mul_(decay).add_(signal)
        if not n_hidden:
            continue
        # line 25/35: one HIDDEN_UNITS_UPDATE of every hidden layer the schedule picks (lines 6-12)
        if schedule is None:
            active = th.ones((n, n_hidden), dtype=th.bool, device=device)
        else:
            active = th.as_tensor(schedule[tick] < settings.update_prob, device=device)
        action = _head_action(net, values)
        signals, means, _ = net.unit_signals(x, hiddens, action)
        grads = net.hidden_gradient(hiddens, signals, means)
        for layer in range(n_hidden):
            on = active[:, layer : layer + 1].to(dtype)
            change = step_sizes[layer] * grads[layer] * on  # eq. 8
            hiddens[layer] = hiddens[layer] + change
            moved = unit_momentum(g_hidden[layer], change, settings.beta)  # eq. 12
            g_hidden[layer] = th.where(on > 0, moved, g_hidden[layer])
        if traces is None:
            continue
        signals, _, potential = net.unit_signals(x, hiddens, action)
        coef = coefficient(potential)
        inputs = [x, *hiddens]
        for layer in range(n_hidden):
            on = active[:, layer]
            scale = trace_scale(g_hidden[layer], settings.eps, settings.alpha)  # eq. 13
            signal = signals[layer] * scale * coef
            zw, zb = traces.weights[name][layer], traces.biases[name][layer]
            keep = th.where(on, decay, 1.0).to(dtype)
            add = on.to(dtype).reshape(-1, 1)
            zw.mul_(keep.reshape(-1, 1, 1)).add_(inputs[layer].unsqueeze(-1) * (signal * add).unsqueeze(-2))
            zb.mul_(keep.reshape(-1, 1)).add_(signal * add)
            # lines 10-12: a queued TD error, applied with the trace as it is now
            pop = on & (queue_len[:, layer] > 0)
            if bool(pop.any()):
                delta = th.where(pop, queue[:, layer, 0], th.zeros((), device=device, dtype=dtype)) / n_envs
                net.weights[layer].grad.sub_(th.tensordot(delta, zw, dims=1))  # type: ignore[union-attr]
                net.biases[layer].grad.sub_(th.tensordot(delta, zb, dims=1))  # type: ignore[union-attr]
                events[layer] = True
                rows = th.nonzero(pop).reshape(-1)
                queue[rows, layer] = th.roll(queue[rows, layer], -1, dims=-1)
                queue[rows, layer, -1] = 0.0
                queue_len[rows, layer] -= 1
    potential = net.potential(last, hiddens[-1] if n_hidden else x)
    if n_hidden:
        units.hidden[:] = th.cat(hiddens, dim=1).cpu().numpy()
    units.output[:] = values.cpu().numpy()
    units.sampled[:] = sampled.cpu().numpy()
    units.momentum[:] = th.cat([*g_hidden, g_out], dim=1).cpu().numpy()
    units.queue[:] = queue.cpu().numpy()
    units.queue_len[:] = queue_len.cpu().numpy()
    return potential.cpu().numpy()


def make_backend(policy: MAPPropPolicy) -> Backend:
    """The compiled backend where the policy allows it (``use_fast_kernel``, CPU float32, softmax or
    Gaussian head), the torch one otherwise."""
    if policy.use_fast_kernel and KernelBackend.supports(policy):
        return KernelBackend(policy)
    return TorchBackend(policy)
