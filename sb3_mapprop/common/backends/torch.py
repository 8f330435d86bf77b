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
