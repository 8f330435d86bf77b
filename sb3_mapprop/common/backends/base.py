"""The backend interface: where the arithmetic of sampling, settling and the local updates runs.

Two implementations: :class:`~sb3_mapprop.common.backends.torch.TorchBackend`, the torch mathematics of
:mod:`sb3_mapprop.common.coagent` (the reference: any device, dtype and output head), and
:class:`~sb3_mapprop.common.backends.compiled.KernelBackend`, compiled numba kernels on numpy views of the
CPU float32 parameters. :func:`~sb3_mapprop.common.backends.make_backend` picks one when the policy is
built; the algorithms only call this interface. Both draw their noise from the policy's numpy generator in
the same layout, so given the same seed they sample the same values.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop.common.coagent import AsyncSettings, CoagentNetwork, GaussianHead, critic_coefficients
from sb3_mapprop.common.errors import refuse_step
from sb3_mapprop.common.optim import KernelAdam, StepGuard, flat_zeros_like
from sb3_mapprop.common.traces import EligibilityTraces

if TYPE_CHECKING:
    from sb3_mapprop.async_mapprop.state import UnitState

NETWORKS = ("actor", "critic")


class CoagentPolicy(Protocol):
    """What a backend uses of its policy (:class:`~sb3_mapprop.common.policies.MAPPropPolicy`)."""

    actor: CoagentNetwork
    critic: CoagentNetwork
    optimizer: th.optim.Optimizer
    action_space: spaces.Space
    noise_sample_freq: int
    use_fast_kernel: bool
    _rng: np.random.Generator

    @property
    def step_guard(self) -> StepGuard: ...

    def features_numpy(self, obs: VecEnvObs) -> np.ndarray: ...

    def features_tensor(self, obs: VecEnvObs) -> th.Tensor: ...

    def parameters(self) -> Any: ...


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
    output_mean: np.ndarray | None = None  # the actor's output potential (a Gaussian head's mean), where kept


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


@dataclass
class OnlineSettings:
    """
    Algorithm 2's constants for the updates of a ``learn`` call.

    :param n_settle_steps: N, the settling steps
    :param step_sizes: alpha_h per hidden layer of each network
    :param critic_rule: the critic's factor (:func:`sb3_mapprop.common.coagent.critic_coefficients`)
    :param settle_noise: the settle noise's std
    :param gamma: the discount
    :param gae_lambda: the traces' decay
    """

    n_settle_steps: int
    step_sizes: dict[str, list[float]]
    critic_rule: str
    settle_noise: float
    gamma: float
    gae_lambda: float


@dataclass
class RatePlan:
    """
    How the learning rates move within a rollout.

    :param update: sets every layer's rate from the schedule now (the optimizer's groups)
    :param fixed: no rate can change within the rollout: they are set once, before it
    :param planned: ``(base, first, last)`` where only the per-layer scales anneal: each parameter's rate at anneal
        fraction ``frac`` is ``base * (first + (last - first) * frac)`` (per parameter, optimizer order); else None
    :param anneal_fraction: the current anneal fraction
    """

    update: Callable[[], None]
    fixed: bool
    planned: tuple[float, list[float], list[float]] | None
    anneal_fraction: Callable[[], float]


class Backend(ABC):
    """
    The arithmetic MAPProp needs, on the policy's networks and the optimizer's gradient buffers.

    :param policy: the policy whose networks it computes with
    """

    def __init__(self, policy: CoagentPolicy) -> None:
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

    @abstractmethod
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

    @abstractmethod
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
        traces: EligibilityTraces,
        decay: np.ndarray,
    ) -> None:
        """
        Write the negated ascent direction of ``name``'s layers into the optimizer's gradients (Algorithm 2):
        ``z <- decay * z + coef * grad_W log pi_l`` (eq. 3/5, 17), then ``mean_env(signal * z)``.

        :param coef: per-sample factor on the local gradient (1 for the actor; the critic rule's factor)
        :param signal: per-sample reinforcement, the TD error
        :param traces: the eligibility traces
        :param decay: per env, the traces' decay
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

    def online_learner(self, settings: OnlineSettings, traces: EligibilityTraces, rates: RatePlan) -> OnlineLearner:
        """What learns from every env step of a rollout (Algorithm 2), ready for the rollout: the algorithm's
        one call per env step is its :meth:`OnlineLearner.step`.

        :param settings: the update's constants
        :param traces: the eligibility traces
        :param rates: how the learning rates move within the rollout
        """
        learner = OnlineLearner(self, settings, traces)
        learner.begin(rates)
        return learner

    def set_output_variance(self, variance: float | np.ndarray) -> None:
        """Give the actor's Gaussian head a new variance (a learned one), seen by every later sample and update.

        :param variance: sigma_L^2 > 0, one shared by the head's units or one per unit
        """
        head = self.policy.actor.head
        assert isinstance(head, GaussianHead), "only a Gaussian head has a variance"
        head.variance = float(variance) if np.ndim(variance) == 0 else np.asarray(variance, dtype=np.float32).copy()

    @abstractmethod
    def zero_gradients(self) -> None:
        """Zero every parameter's gradient (the asynchronous algorithm adds its TD-error updates into them)."""

    @abstractmethod
    def squared_norms(self) -> np.ndarray:
        """Sum of squares of every parameter's gradient, optimizer order (non-finite where any entry is)."""


class OnlineLearner:
    """
    Algorithm 2's update of one env step (lines 12-19), on any backend and optimizer: the TD error, then
    :meth:`Backend.online_update` (settle actor and critic with their outputs clamped, every layer's
    gradient through the traces), then the optimizer's step, kept only where every weight stays finite.
    :attr:`stats` sums each update's statistics (``MAPProp``'s ``STATS`` order).

    :param backend: the backend
    :param settings: the update's constants
    :param traces: the eligibility traces
    """

    def __init__(self, backend: Backend, settings: OnlineSettings, traces: EligibilityTraces) -> None:
        self.backend, self.settings, self.traces = backend, settings, traces
        self.policy = backend.policy
        self.n_actor = 2 * backend.networks["actor"].n_layers
        self.stats = np.zeros(6, dtype=np.float64)
        self.rates: RatePlan | None = None
        self._step: Callable[[], Any] = self.policy.optimizer.step

    def begin(self, rates: RatePlan) -> None:
        """Ready for a rollout whose rates move as ``rates`` says."""
        self.rates = rates
        optimizer = self.policy.optimizer
        # torch wraps every step in a profiler record and hook dispatch: skipped when no hook is registered
        unhooked = isinstance(optimizer, KernelAdam) and not optimizer.has_step_hooks()
        self._step = optimizer.step_unhooked if isinstance(optimizer, KernelAdam) and unhooked else optimizer.step

    def step(self, obs: VecEnvObs, sample: PolicySample, buffer: Any, next_values: np.ndarray, next_dones: np.ndarray) -> None:
        """Learn from the step just stored in ``buffer`` (a ``MAPPropRolloutBuffer``), taken at ``obs`` with
        ``sample``; ``next_values`` and ``next_dones`` are the next observation's critic value and episode ends.

        :raises NonFiniteUpdateError: where the update or the weights it gives are not finite (nothing changed)
        """
        assert self.rates is not None
        self.rates.update()
        self._learn(obs, sample, buffer, next_values, next_dones)

    def _learn(
        self, obs: VecEnvObs, sample: PolicySample, buffer: Any, next_values: np.ndarray, next_dones: np.ndarray
    ) -> None:
        settings, t = self.settings, buffer.pos - 1
        delta = buffer.td_error(t, next_values, next_dones)
        decay = (settings.gamma * settings.gae_lambda * (1.0 - buffer.episode_starts[t])).astype(np.float32)
        # the sample itself, not its copy in the buffer (the same values; the buffer's actions are floats)
        batch = OnlineBatch(
            sample.actions, sample.actor_hidden, sample.critic_hidden, sample.critic_output, sample.values, delta, decay
        )
        with th.no_grad():
            x = self.backend.features(obs)
            result = self.backend.online_update(
                x, batch, settings.n_settle_steps, settings.step_sizes, settings.critic_rule, self.traces,
                settings.settle_noise,
            )  # fmt: skip
            squares = result.squares
            listed = squares.tolist()
            if not math.isfinite(sum(listed)) and not np.isfinite(squares).all():
                refuse_step(self.policy, self.traces, int(np.flatnonzero(~np.isfinite(squares))[0]), "update")
            bad = self.policy.step_guard.step(self._step)
        if bad >= 0:
            refuse_step(self.policy, self.traces, bad, "weights")
        stats = self.stats
        stats[0] += math.sqrt(sum(listed[: self.n_actor]))
        stats[1] += math.sqrt(sum(listed[self.n_actor :]))
        stats[2] += result.actor_residual
        stats[3] += result.critic_residual
        stats[4] += float(delta[0]) if delta.size == 1 else float(delta.sum()) / delta.size
        stats[5] += 1

    def end(self) -> np.ndarray:
        """The rollout is over: :return: its updates' summed statistics (then zeroed)."""
        stats = self.stats.copy()
        self.stats.fill(0.0)
        return stats
