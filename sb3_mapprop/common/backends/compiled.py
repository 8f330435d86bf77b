"""The compiled backend: the numba kernels of :mod:`sb3_mapprop.common.kernel` and
:mod:`sb3_mapprop.common.async_kernel` on numpy views of the CPU float32 parameters, with the online update
and its Adam step as one compiled call (:class:`CompiledOnlineLearner`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop.common import async_kernel, kernel
from sb3_mapprop.common.backends.base import (
    Backend,
    batch_mean,
    CoagentPolicy,
    OnlineBatch,
    OnlineLearner,
    OnlineResult,
    OnlineSettings,
    PolicySample,
    RatePlan,
    SettledBatch,
)
from sb3_mapprop.common.coagent import AsyncSettings
from sb3_mapprop.common.errors import refuse_step
from sb3_mapprop.common.optim import KernelAdam, online_td_step_bundled
from sb3_mapprop.common.traces import EligibilityTraces

if TYPE_CHECKING:
    from sb3_mapprop.async_mapprop.state import UnitState


class KernelBackend(Backend):
    """The compiled CPU kernels of :mod:`sb3_mapprop.common.kernel` on numpy views of float32 CPU parameters."""

    def __init__(self, policy: CoagentPolicy) -> None:
        super().__init__(policy)
        self.kernels = {name: kernel.KernelNetwork(net) for name, net in self.networks.items()}
        self._grads = [p.grad.numpy() for p in self.params]  # type: ignore[union-attr]
        self._flat_grads = tuple(g.reshape(-1) for g in self._grads)
        self._offsets = {"actor": 0, "critic": 2 * policy.actor.n_layers}
        self._learner: CompiledOnlineLearner | None = None  # the last online_learner, kept across rollouts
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
    def supports(policy: CoagentPolicy) -> bool:
        return all(kernel.KernelNetwork.supports(net) for net in (policy.actor, policy.critic))

    def features(self, obs: VecEnvObs) -> np.ndarray:
        return self.policy.features_numpy(obs)

    def sample(self, obs: VecEnvObs) -> PolicySample:
        x = self.features(obs)
        return self._sample_into(x, self._sample_outputs(x.shape[0]))

    def sample_next(self, obs: VecEnvObs) -> PolicySample:
        """:meth:`sample` into one of two sets of arrays kept per batch size, taken in turn, instead of new
        arrays from every compiled call (docs: performance)."""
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
            np.empty(n, np.float32), np.empty((n, n_out), np.float32),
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
        # the noise is drawn inside the compiled call, not by four numpy generator calls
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
        a_h, a_pot, a_idx, a_val, log_probs, c_h, values, critic_output = kernel.sample_pair(
            x, *actor, draws[0], draws[1], *critic, draws[2], draws[3]
        )
        for out, value in zip(outputs, (a_h, a_idx, a_val, log_probs, c_h, values, critic_output, a_pot), strict=True):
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
        a_h, a_idx, a_val, log_probs, c_h, values, critic_output, a_pot = outputs
        a = self.kernels["actor"]
        if a.head == kernel.HEAD_CATEGORICAL:
            actions = a_idx
        else:
            actions = a_val.reshape((-1, *self.policy.action_space.shape))  # type: ignore[arg-type, misc]
        return PolicySample(actions, values, log_probs, a_h, c_h, critic_output, x, a_pot)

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
        traces: EligibilityTraces,
        decay: np.ndarray,
    ) -> None:
        h, sig = settled.state
        k = self.kernels[name]
        grads_w, grads_b = self._layer_grads[name]
        zw, zb = traces.numpy_views(name)
        kernel.trace_step(x, h, k.offs, k.uoffs, sig, coef, decay, signal, zw, zb, grads_w, grads_b)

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
                (1.0 / k.out_var).astype(np.float32),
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
        network = (k.Ws, k.bs, k.offs, k.uoffs, inv_var, steps, k.act, k.head, inv_t, k._out_std, inv_out_var)
        unit_arrays = (units.hidden, units.output, units.sampled, units.momentum, units.queue, units.queue_len)
        phase = (
            clamped, deterministic, name == "critic", settings.beta, settings.alpha, settings.eps, decay,
            settings.n_ticks, settings.update_prob,
        )  # fmt: skip
        draws = tuple(empty if d is None else d for d in (normal, uniform, schedule))
        learning = (traces is not None, zw, zb, gw, gb, events, n_envs)
        return async_kernel.async_phase(x, network, unit_arrays, phase, draws, learning)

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

    def set_output_variance(self, variance: float | np.ndarray) -> None:
        super().set_output_variance(variance)
        actor = self.kernels["actor"]
        actor.out_var = kernel.output_variances(variance, actor.out_var.shape[0])
        actor._out_std = np.sqrt(actor.out_var)
        # the compiled calls' argument bundles hold the old variance: gathered again on their next use
        self._sample_bundle = None
        self._learner = None
        self._async_consts.clear()

    def online_learner(self, settings: OnlineSettings, traces: EligibilityTraces, rates: RatePlan) -> OnlineLearner:
        """:meth:`Backend.online_learner`: the update and its checked Adam step as one compiled call
        (:class:`CompiledOnlineLearner`) where the optimizer is :class:`KernelAdam` without step hooks and the
        settling has no noise; the generic learner otherwise. The compiled learner is kept across rollouts
        while it was gathered from the same objects."""
        optimizer = self.policy.optimizer
        if not isinstance(optimizer, KernelAdam) or optimizer.has_step_hooks() or settings.settle_noise > 0:
            return super().online_learner(settings, traces, rates)
        kept = self._learner
        if kept is None or not kept.gathered_from(settings, traces):
            kept = self._learner = CompiledOnlineLearner(self, settings, traces)
        kept.begin(rates)
        return kept

    def network_constants(self, name: str, step_sizes: np.ndarray, traces: EligibilityTraces) -> tuple:
        """One network's constants for :func:`sb3_mapprop.common.kernel.online_update` (its ``actor`` or
        ``critic`` tuple): weights, layout, variances, settle step sizes, activation, head, temperature, output
        variance, traces and gradients.

        :param step_sizes: the settle step sizes as the kernel's array (``KernelNetwork.step_array``)
        """
        k = self.kernels[name]
        zw, zb = traces.numpy_views(name)
        gw, gb = self._layer_grads[name]
        return (k.Ws, k.bs, k.offs, k.uoffs, k.variances, step_sizes, k.act, k.head, k.temperature, k.out_var, zw, zb, gw, gb)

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
        settings = (n_steps, critic_rule == "reference", np.float32(1e-6), a._no_noise, self._flat_grads)
        actor = self.network_constants("actor", a.step_array(step_sizes["actor"]), traces)
        critic = self.network_constants("critic", c.step_array(step_sizes["critic"]), traces)
        c_out = np.asarray(batch.critic_output, dtype=np.float32).reshape(n)
        return x, batch.delta, batch.decay, settings, actor, a_h, a_idx, a_val, critic, c_h, c_out, batch.values

    def zero_gradients(self) -> None:
        for g in self._flat_grads:
            g.fill(0.0)


def _same_objects(a: tuple, b: tuple) -> bool:
    """Whether two tuples hold the same objects, item for item (the tuple itself first: the common case)."""
    return a is b or (len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True)))


class CompiledOnlineLearner(OnlineLearner):
    """
    :class:`OnlineLearner`'s update of one env step and its checked Adam step as one compiled call
    (:func:`sb3_mapprop.common.optim.online_td_step_bundled`), the same arithmetic. The arguments that stay the
    same within a rollout (weights, traces, gradients, layouts, settle step sizes, the optimizer's arrays) are
    gathered once into a bundle: per step only the sample and the next values are new. The rates are set once
    for the rollout, or by the compiled step from the anneal fraction (:attr:`RatePlan.planned`), or per step.
    A step the compiled call cannot take (before the optimizer's first step, which makes its state) goes
    through the generic update.
    """

    def __init__(self, backend: KernelBackend, settings: OnlineSettings, traces: EligibilityTraces) -> None:
        super().__init__(backend, settings, traces)
        a, c = backend.kernels["actor"], backend.kernels["critic"]
        assert c.head == kernel.HEAD_GAUSSIAN, "the critic's head is a Gaussian value"
        self._actor, self._critic = a, c
        # what it was gathered from, held (so the ids stay theirs) for gathered_from
        self._sources = self._sources_of(settings, traces)
        self._key = (settings.n_settle_steps, settings.critic_rule, *map(id, self._sources))
        _, _, a_steps, c_steps = self._sources
        reference = settings.critic_rule == "reference"
        self._constants = (settings.n_settle_steps, reference, np.float32(1e-6), a._no_noise, backend._flat_grads)
        self._networks = (
            backend.network_constants("actor", a_steps, traces),
            backend.network_constants("critic", c_steps, traces),
        )
        self._categorical = a.head == kernel.HEAD_CATEGORICAL
        self._dummy_idx = np.zeros(1, dtype=np.int64)
        self._decay = np.zeros(1, dtype=np.float32)
        self.compiled_stats = np.zeros(6, dtype=np.float64)
        self.fixed_rates = self.planned_rates = False
        self.adam_args: tuple | None = None
        self.adam_state: Any = None  # the optimizer's state dict they were gathered from
        self._bundled: kernel.ArgBundle | None = None  # the constants and adam_args as one compiled-call argument
        self._bundled_adam: tuple | None = None
        # the rates as a function of the anneal fraction, for the rollout: (base, first, last)
        self._rate_plan = (np.zeros(1), np.zeros(0), np.zeros(0))

    def _sources_of(self, settings: OnlineSettings, traces: EligibilityTraces) -> tuple:
        """The objects it gathers from: the traces' views and the settle step sizes' arrays (new arrays when
        their values changed)."""
        a, c = self._actor, self._critic
        return (
            traces.numpy_views("actor"), traces.numpy_views("critic"),
            a.step_array(settings.step_sizes["actor"]), c.step_array(settings.step_sizes["critic"]),
        )  # fmt: skip

    def gathered_from(self, settings: OnlineSettings, traces: EligibilityTraces) -> bool:
        """Whether these settings and the objects they give are the ones it was gathered from."""
        same = (settings.n_settle_steps, settings.critic_rule, *map(id, self._sources_of(settings, traces))) == self._key
        if same:
            self.settings = settings  # gamma and lambda are passed per step
        return same

    def begin(self, rates: RatePlan) -> None:
        super().begin(rates)
        self.compiled_stats.fill(0.0)
        self.fixed_rates = self.planned_rates = False
        self.adam_args = self.adam_state = None
        if rates.fixed:
            rates.update()  # once, for the rollout
            self.fixed_rates = True
        elif rates.planned is not None:
            self._plan(*rates.planned)

    def _plan(self, base: float, first: list[float], last: list[float]) -> None:
        """Let the compiled step set the rates itself for the rollout (:attr:`RatePlan.planned`): the same float64
        arithmetic as the algorithm's rate update, read once for the rollout."""
        base_arr, first_arr, last_arr = self._rate_plan
        if first_arr.shape[0] != len(first):
            self._rate_plan = base_arr, first_arr, last_arr = np.zeros(1), np.zeros(len(first)), np.zeros(len(first))
            self._bundled = None  # the bundle holds the plan's arrays
        base_arr[0] = base
        first_arr[:] = first
        last_arr[:] = last
        self.planned_rates = True

    def _adam_arguments(self) -> tuple | None:
        """The optimizer step's arguments, gathered once per rollout: afterwards only the rates are refreshed (in
        place), unless they are fixed or planned; gathered again if the optimizer's state was replaced
        (``load_state_dict``). Betas and eps are read once per rollout, as the settle step sizes are."""
        optimizer = self.policy.optimizer
        assert isinstance(optimizer, KernelAdam)
        if self.adam_args is None or self.adam_state is not optimizer.state:
            self.adam_args = optimizer.step_arguments()
            self.adam_state = optimizer.state
        elif not (self.fixed_rates or self.planned_rates):
            optimizer.refresh_rates()
        return self.adam_args

    def _bundle(self, adam_args: tuple) -> kernel.ArgBundle:
        """The constant arguments with ``adam_args`` as one :class:`~sb3_mapprop.common.kernel.ArgBundle`, made again
        only when ``adam_args`` holds other objects (they are gathered every rollout, mostly the same ones)."""
        kept = self._bundled_adam
        if self._bundled is None or kept is None or not _same_objects(kept, adam_args):
            self._bundled = kernel.make_bundle((self._constants, *self._networks, adam_args, self.n_actor, self._rate_plan))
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

    def step(self, obs: VecEnvObs, sample: PolicySample, buffer: Any, next_values: np.ndarray, next_dones: np.ndarray) -> None:
        assert self.rates is not None
        if not (self.fixed_rates or self.planned_rates):
            self.rates.update()
        adam_args = self._adam_arguments()
        if adam_args is None or not (isinstance(next_values, np.ndarray) and next_values.dtype == np.float32):
            if self.planned_rates:  # the generic step reads the groups' rates
                self.rates.update()
            self._learn(obs, sample, buffer, next_values, next_dones)
            return
        x = sample.features if sample.features is not None else self.backend.features(obs)
        n, t, settings = x.shape[0], buffer.pos - 1, self.settings
        if self._decay.shape[0] != n:
            self._decay = np.zeros(n, dtype=np.float32)
        frac = self.rates.anneal_fraction() if self.planned_rates else -1.0
        a_h, a_idx, a_val, c_h, c_out, c_before = self._step_values(sample)
        # the TD error is written to the buffer's advantages (as its td_error), the traces' decay to self._decay
        squares, bad = online_td_step_bundled(
            self._bundle(adam_args), x, buffer.advantages[t], self._decay, a_h, a_idx, a_val, c_h, c_out, c_before,
            self.compiled_stats, buffer.rewards, buffer.values, buffer.episode_starts, t, next_values, next_dones,
            np.float32(settings.gamma), np.float32(settings.gamma * settings.gae_lambda), frac,
        )  # fmt: skip
        if bad == -2:
            refuse_step(self.policy, self.traces, int(np.flatnonzero(~np.isfinite(squares))[0]), "update")
        elif bad >= 0:
            refuse_step(self.policy, self.traces, int(bad), "weights")

    def end(self) -> np.ndarray:
        if self.planned_rates:
            # the compiled steps set the rates: the optimizer's groups are brought up to them (the same values)
            assert self.rates is not None
            self.rates.update()
            optimizer = self.policy.optimizer
            assert isinstance(optimizer, KernelAdam)
            optimizer.rates_written()
        stats = super().end() + self.compiled_stats
        self.compiled_stats.fill(0.0)
        return stats
