"""The torch backend: the mathematics of :mod:`sb3_mapprop.common.coagent` on any device, dtype and output
head. It is the reference the compiled backend is tested against."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop.common.backends.base import Backend, PolicySample, SettledBatch, concat
from sb3_mapprop.common.coagent import (
    AsyncSettings,
    CategoricalHead,
    CoagentNetwork,
    GaussianHead,
    MultiCategoricalHead,
    output_change,
    per_sample_weight_gradients,
    potential_scale,
    trace_scale,
    unit_momentum,
)
from sb3_mapprop.common.traces import EligibilityTraces

if TYPE_CHECKING:
    from sb3_mapprop.async_mapprop.state import UnitState


class TorchBackend(Backend):
    """The torch mathematics of :mod:`sb3_mapprop.common.coagent`: any device, dtype and output head (the reference)."""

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
            output_mean=a_pot.cpu().numpy().astype(np.float32),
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
        traces: EligibilityTraces,
        decay: np.ndarray,
    ) -> None:
        net = self.networks[name]
        state = settled.state
        inputs = net.layer_inputs(x, state.hiddens)
        # Algorithm 2, lines 17-18: z <- decay z + coef grad_W log pi_l (eq. 3/5, 17), then the TD error times z
        coef_t = self._tensor(np.asarray(coef, dtype=np.float32)).reshape(-1, 1)
        traces.accumulate(name, per_sample_weight_gradients(inputs, [s * coef_t for s in state.signals]), self._tensor(decay))
        updates = traces.ascent_direction(name, self._tensor(np.asarray(signal, dtype=np.float32)))
        for layer, (dw, db) in enumerate(updates):
            net.weights[layer].grad.copy_(-dw)  # type: ignore[union-attr]
            net.biases[layer].grad.copy_(-db)  # type: ignore[union-attr]

    def squared_norms(self) -> np.ndarray:
        norms = th._foreach_norm([p.grad for p in self.params])  # type: ignore[misc]
        return th.stack(norms).cpu().double().numpy() ** 2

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

    def zero_gradients(self) -> None:
        """Zero every parameter's gradient (the asynchronous mode adds its TD-error updates into them)."""
        for p in self.params:
            p.grad.zero_()  # type: ignore[union-attr]


def _head_action(net: CoagentNetwork, values: th.Tensor) -> th.Tensor:
    """The output's stored value (float, ``(n, values)``) as the head takes it."""
    if isinstance(net.head, CategoricalHead):
        return values[:, 0].long()
    if isinstance(net.head, MultiCategoricalHead):
        return values.long()
    return values


class _AsyncPhase:
    """One phase of Algorithm 3 in torch for one network (:meth:`TorchBackend.async_phase`): the units as tensors,
    a tick at a time, written back to the :class:`UnitState` at the end."""

    def __init__(
        self,
        backend: Backend,
        name: str,
        x: th.Tensor | np.ndarray,
        units: UnitState,
        settings: AsyncSettings,
        traces: EligibilityTraces | None,
        events: np.ndarray,
    ) -> None:
        net = self.net = backend.networks[name]
        param = net.weights[0]
        self.device, self.dtype = param.device, param.dtype
        self.x = self.tensor(x)
        self.n = self.x.shape[0]
        self.n_hidden = len(net.hidden_sizes)
        self.last = net.n_layers - 1
        self.name, self.units, self.settings, self.traces, self.events = name, units, settings, traces, events
        width = sum(net.hidden_sizes)
        self.hiddens = list(th.split(self.tensor(units.hidden), net.hidden_sizes, dim=1)) if self.n_hidden else []
        self.values = self.tensor(units.output)
        momentum = self.tensor(units.momentum)
        self.g_hidden = list(th.split(momentum[:, :width], net.hidden_sizes, dim=1)) if self.n_hidden else []
        self.g_out = momentum[:, width:]
        self.sampled = th.as_tensor(units.sampled, device=self.device)
        self.queue = th.as_tensor(units.queue, device=self.device, dtype=self.dtype)
        self.queue_len = th.as_tensor(units.queue_len, device=self.device)
        self.critic = name == "critic"
        self.n_envs = self.n if traces is None else traces.n_envs

    def tensor(self, array: Any) -> th.Tensor:
        return th.as_tensor(array, device=self.device, dtype=self.dtype)

    def coefficient(self, potential: th.Tensor) -> th.Tensor:
        # eq. 17: the critic's local gradients carry (A - A_bar), A_bar the mean at the current H^{L-1}
        if self.critic:
            return (self.values[:, 0] - potential[:, 0]).reshape(-1, 1)
        return th.ones((self.n, 1), device=self.device, dtype=self.dtype)

    def output_tick(self, clamped: bool, deterministic: bool, normal: Any, uniform: Any, decay: float) -> None:
        """Lines 22-24 (sampled) or 33-34 (clamped): the output unit, its momentum (eq. 12) and trace (eq. 13)."""
        net, settings = self.net, self.settings
        inputs = [self.x, *self.hiddens]
        potential = net.potential(self.last, inputs[-1])
        if not clamped:
            if deterministic:
                new = net.head.mode(potential)
            else:
                new = net.head.sample(
                    potential,
                    normal=None if normal is None else self.tensor(normal),
                    uniform=None if uniform is None else self.tensor(uniform),
                )
            new_values = new.to(self.dtype).reshape(self.n, -1)
            change = output_change(net.head, self.values, new_values)
            if not isinstance(net.head, GaussianHead):  # an episode's first choice is a change (from 0 for a Gaussian)
                change = th.where(self.sampled.reshape(-1, 1), change, th.ones_like(change))
            self.g_out = unit_momentum(self.g_out, change, settings.beta)
            self.values = new_values
            self.sampled = th.ones_like(self.sampled)
        else:
            self.g_out = settings.beta * self.g_out
        if self.traces is not None:
            scale = potential_scale(net.head, trace_scale(self.g_out, settings.eps, settings.alpha))
            signal = net.head.signal(potential, _head_action(net, self.values)) * scale * self.coefficient(potential)
            self.traces.weights[self.name][self.last].mul_(decay).add_(inputs[-1].unsqueeze(-1) * signal.unsqueeze(-2))
            self.traces.biases[self.name][self.last].mul_(decay).add_(signal)

    def hidden_tick(self, active: th.Tensor, step_sizes: list[float], decay: float) -> None:
        """Line 25/35: one HIDDEN_UNITS_UPDATE (lines 6-12) of every hidden layer ``active`` picks: eq. 8's step,
        the momentum (eq. 12), then the traces (eq. 13) and a queued TD error."""
        net, settings = self.net, self.settings
        action = _head_action(net, self.values)
        signals, means, _ = net.unit_signals(self.x, self.hiddens, action)
        grads = net.hidden_gradient(self.hiddens, signals, means)
        for layer in range(self.n_hidden):
            on = active[:, layer : layer + 1].to(self.dtype)
            change = step_sizes[layer] * grads[layer] * on  # eq. 8
            self.hiddens[layer] = self.hiddens[layer] + change
            moved = unit_momentum(self.g_hidden[layer], change, settings.beta)  # eq. 12
            self.g_hidden[layer] = th.where(on > 0, moved, self.g_hidden[layer])
        if self.traces is None:
            return
        signals, _, potential = net.unit_signals(self.x, self.hiddens, action)
        coef = self.coefficient(potential)
        inputs = [self.x, *self.hiddens]
        for layer in range(self.n_hidden):
            on = active[:, layer]
            scale = trace_scale(self.g_hidden[layer], settings.eps, settings.alpha)  # eq. 13
            signal = signals[layer] * scale * coef
            zw, zb = self.traces.weights[self.name][layer], self.traces.biases[self.name][layer]
            keep = th.where(on, decay, 1.0).to(self.dtype)
            add = on.to(self.dtype).reshape(-1, 1)
            zw.mul_(keep.reshape(-1, 1, 1)).add_(inputs[layer].unsqueeze(-1) * (signal * add).unsqueeze(-2))
            zb.mul_(keep.reshape(-1, 1)).add_(signal * add)
            self.pop_queued(layer, on, zw, zb)

    def pop_queued(self, layer: int, on: th.Tensor, zw: th.Tensor, zb: th.Tensor) -> None:
        """Lines 10-12: a queued TD error, applied with the layer's trace as it is now."""
        queue, queue_len, net = self.queue, self.queue_len, self.net
        pop = on & (queue_len[:, layer] > 0)
        if not bool(pop.any()):
            return
        delta = th.where(pop, queue[:, layer, 0], th.zeros((), device=self.device, dtype=self.dtype)) / self.n_envs
        net.weights[layer].grad.sub_(th.tensordot(delta, zw, dims=1))  # type: ignore[union-attr]
        net.biases[layer].grad.sub_(th.tensordot(delta, zb, dims=1))  # type: ignore[union-attr]
        self.events[layer] = True
        rows = th.nonzero(pop).reshape(-1)
        queue[rows, layer] = th.roll(queue[rows, layer], -1, dims=-1)
        queue[rows, layer, -1] = 0.0
        queue_len[rows, layer] -= 1

    def finish(self) -> np.ndarray:
        """The units written back; :return: the output layer's potential."""
        units = self.units
        potential = self.net.potential(self.last, self.hiddens[-1] if self.n_hidden else self.x)
        if self.n_hidden:
            units.hidden[:] = th.cat(self.hiddens, dim=1).cpu().numpy()
        units.output[:] = self.values.cpu().numpy()
        units.sampled[:] = self.sampled.cpu().numpy()
        units.momentum[:] = th.cat([*self.g_hidden, self.g_out], dim=1).cpu().numpy()
        units.queue[:] = self.queue.cpu().numpy()
        units.queue_len[:] = self.queue_len.cpu().numpy()
        return potential.cpu().numpy()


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
    """:meth:`Backend.async_phase` in torch, on the networks' device (the kernel's reference): N' ticks of the
    output unit, then the hidden layers the schedule picks."""
    phase = _AsyncPhase(backend, name, x, units, settings, traces, events)
    normal, uniform, schedule = backend.async_draws(name, phase.n, settings, clamped, deterministic, rng)
    for tick in range(settings.n_ticks):
        phase.output_tick(
            clamped, deterministic, None if normal is None else normal[tick], None if uniform is None else uniform[tick],
            decay,
        )  # fmt: skip
        if not phase.n_hidden:
            continue
        if schedule is None:
            active = th.ones((phase.n, phase.n_hidden), dtype=th.bool, device=phase.device)
        else:
            active = th.as_tensor(schedule[tick] < settings.update_prob, device=phase.device)
        phase.hidden_tick(active, step_sizes, decay)
    return phase.finish()
