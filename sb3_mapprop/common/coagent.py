"""The mathematics of MAP propagation, in pure torch (no Stable-Baselines3 here).

A coagent network is a stack of stochastic layers (section 2 of the paper)::

    H^0 = S,   H^l ~ pi_l(H^{l-1}, . ; W^l) = N(g(H^{l-1} W^l + b^l), sigma_l^2)   for l < L,
    H^L = A ~ pi_L(H^{L-1}, . ; W^L)                                      (the output head).

Every rule the algorithm needs is written here with the number of the paper's equation:

* the local REINFORCE gradient ``grad_W log pi_l(H^{l-1}, H^l; W^l)`` in closed form (eq. 3 and 5),
  built from :meth:`CoagentNetwork.unit_signals` (``d log pi_l / d potential``) and the layer's input;
* the settling step, MAP gradient ascent on the hidden values with the output clamped (eq. 7, 8, 9);
* the critic's signal, eq. 16/17 ``(A* - A_bar)(A - A_bar)``, and the reference code's variant;
* eq. 3's factor for a Gaussian head's log variance, when it is learned (:func:`log_variance_score`), one
  shared by the head's units or one per unit.

Convention: ``potential`` is ``H^{l-1} W^l + b^l``; a layer's *unit signal* is the derivative of
``log pi_l`` with respect to its potential, so that ``grad_W log pi_l = (H^{l-1})^T signal`` and
``grad_b log pi_l = signal``. The same quantity, multiplied by ``(W^l)^T``, is the feedback term of
eq. 9 seen by the layer below.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

ACTIVATIONS = ("softplus", "relu")
# the few rules the CPU kernel path calls on numpy arrays are written with operators both share
ArrayT = TypeVar("ArrayT", torch.Tensor, np.ndarray)


def activation(name: str, potential: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """
    The hidden units' mean function g and its derivative g'.

    :param name: ``"softplus"`` (the paper's choice) or ``"relu"``
    :param potential: ``H^{l-1} W^l + b^l``
    :return: ``(g(potential), g'(potential))``
    """
    if name == "softplus":
        return F.softplus(potential), torch.sigmoid(potential)
    if name == "relu":
        return F.relu(potential), (potential > 0).to(potential.dtype)
    raise ValueError(f"activation must be one of {ACTIVATIONS}, got {name!r}")


class OutputHead:
    """
    The output layer's distribution ``pi_L(H^{L-1}, A; W^L)``, seen through its potential.

    :param n_potentials: width of the output layer's potential
    """

    #: uniform draws per sample that :meth:`sample` consumes
    n_uniform = 0

    def __init__(self, n_potentials: int) -> None:
        self.n_potentials = n_potentials

    def sample(
        self, potential: torch.Tensor, normal: torch.Tensor | None = None, uniform: torch.Tensor | None = None
    ) -> torch.Tensor:
        """
        Draw an output. Without ``normal``/``uniform`` torch's generator draws; given them (standard
        normal draws shaped like the potential, uniform draws shaped ``(batch, n_draws)``), the draw is
        a function of them, so two implementations fed the same noise agree.
        """
        raise NotImplementedError

    def mode(self, potential: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def signal(self, potential: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``d log pi_L(A | H^{L-1}) / d potential``, per sample, shape ``(batch, n_potentials)``."""
        raise NotImplementedError

    def log_prob(self, potential: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``log pi_L(A | H^{L-1})`` per sample, shape ``(batch,)``."""
        raise NotImplementedError


class CategoricalHead(OutputHead):
    """
    Softmax with temperature: ``Pr(A = a) = softmax(potential / T)_a`` (as in the reference code).

    :param n_actions: number of actions
    :param temperature: T > 0; higher is more random
    """

    def __init__(self, n_actions: int, temperature: float) -> None:
        super().__init__(n_actions)
        self.temperature = temperature
        self.n_uniform = 1

    def probs(self, potential: torch.Tensor) -> torch.Tensor:
        return torch.softmax(potential / self.temperature, dim=-1)

    def sample(
        self, potential: torch.Tensor, normal: torch.Tensor | None = None, uniform: torch.Tensor | None = None
    ) -> torch.Tensor:
        probs = self.probs(potential)
        if uniform is None:
            return torch.multinomial(probs, 1).squeeze(-1)
        # inverse CDF: the first action whose cumulative probability exceeds the uniform draw
        below = (probs.cumsum(-1) <= uniform.reshape(-1, 1)).sum(-1)
        return below.clamp(max=self.n_potentials - 1)

    def mode(self, potential: torch.Tensor) -> torch.Tensor:
        return potential.argmax(dim=-1)

    def signal(self, potential: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        onehot = F.one_hot(action.reshape(-1).long(), self.n_potentials).to(potential.dtype)
        return (onehot - self.probs(potential)) / self.temperature

    def log_prob(self, potential: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        logp = torch.log_softmax(potential / self.temperature, dim=-1)
        return logp.gather(-1, action.reshape(-1, 1).long()).squeeze(-1)


class MultiCategoricalHead(OutputHead):
    """
    Independent softmax groups, one per sub-action of a MultiDiscrete space.

    :param nvec: number of choices of each sub-action
    :param temperature: T > 0, shared by the groups
    """

    def __init__(self, nvec: Sequence[int], temperature: float) -> None:
        super().__init__(int(sum(nvec)))
        self.nvec = [int(n) for n in nvec]
        self.heads = [CategoricalHead(n, temperature) for n in self.nvec]
        self.n_uniform = len(self.nvec)

    def _split(self, potential: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return torch.split(potential, self.nvec, dim=-1)

    def sample(
        self, potential: torch.Tensor, normal: torch.Tensor | None = None, uniform: torch.Tensor | None = None
    ) -> torch.Tensor:
        parts = self._split(potential)
        draws = [None] * len(self.heads) if uniform is None else list(uniform.T)
        return torch.stack([h.sample(p, uniform=u) for h, p, u in zip(self.heads, parts, draws, strict=True)], dim=-1)

    def mode(self, potential: torch.Tensor) -> torch.Tensor:
        return torch.stack([p.argmax(dim=-1) for p in self._split(potential)], dim=-1)

    def signal(self, potential: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        parts = self._split(potential)
        return torch.cat([h.signal(p, action[..., i]) for i, (h, p) in enumerate(zip(self.heads, parts, strict=True))], dim=-1)

    def log_prob(self, potential: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        parts = self._split(potential)
        return sum(h.log_prob(p, action[..., i]) for i, (h, p) in enumerate(zip(self.heads, parts, strict=True)))  # type: ignore[return-value]


class BernoulliHead(OutputHead):
    """
    Independent Bernoulli-logistic units (MultiBinary): ``Pr(A_i = 1) = sigmoid(potential_i / T)``.

    :param n: number of binary units
    :param temperature: T > 0
    """

    def __init__(self, n: int, temperature: float) -> None:
        super().__init__(n)
        self.temperature = temperature
        self.n_uniform = n

    def sample(
        self, potential: torch.Tensor, normal: torch.Tensor | None = None, uniform: torch.Tensor | None = None
    ) -> torch.Tensor:
        probs = torch.sigmoid(potential / self.temperature)
        if uniform is None:
            return torch.bernoulli(probs)
        return (uniform.reshape(probs.shape) < probs).to(potential.dtype)

    def mode(self, potential: torch.Tensor) -> torch.Tensor:
        return (potential > 0).to(potential.dtype)

    def signal(self, potential: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return (action.to(potential.dtype) - torch.sigmoid(potential / self.temperature)) / self.temperature

    def log_prob(self, potential: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        logits = potential / self.temperature
        return -F.binary_cross_entropy_with_logits(logits, action.to(logits.dtype), reduction="none").sum(-1)


class GaussianHead(OutputHead):
    """
    Linear Gaussian units with a fixed variance: ``A ~ N(potential, sigma_L^2)`` (Box actions, the critic).

    :param dim: number of units
    :param variance: sigma_L^2 > 0, one shared by the units or one per unit (a float32 array of ``dim``)
    """

    def __init__(self, dim: int, variance: float | np.ndarray) -> None:
        super().__init__(dim)
        self.variance = variance

    def _variance_like(self, potential: torch.Tensor) -> float | torch.Tensor:
        if isinstance(self.variance, np.ndarray):
            return torch.as_tensor(self.variance, dtype=potential.dtype, device=potential.device)
        return self.variance

    def sample(
        self, potential: torch.Tensor, normal: torch.Tensor | None = None, uniform: torch.Tensor | None = None
    ) -> torch.Tensor:
        noise = torch.randn_like(potential) if normal is None else normal.reshape(potential.shape)
        variance = self._variance_like(potential)
        std = variance.sqrt() if isinstance(variance, torch.Tensor) else math.sqrt(variance)
        return potential + std * noise

    def mode(self, potential: torch.Tensor) -> torch.Tensor:
        return potential

    def signal(self, potential: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return (action.reshape(potential.shape).to(potential.dtype) - potential) / self._variance_like(potential)

    def log_prob(self, potential: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return gaussian_log_prob(action.reshape(potential.shape), potential, self.variance)


def gaussian_log_prob(value: torch.Tensor, mean: torch.Tensor, variance: float | np.ndarray) -> torch.Tensor:
    """``log N(value; mean, variance)`` summed over the last dimension (torch tensors or numpy arrays); the
    variance is one for every dimension or one per dimension."""
    if isinstance(variance, float | int):
        return (-0.5 * (value - mean) ** 2 / variance - 0.5 * math.log(2 * math.pi * variance)).sum(-1)
    per_unit = np.asarray(variance, dtype=np.float32)
    norm = (0.5 * np.log(2 * np.pi * per_unit.astype(np.float64))).astype(np.float32)
    if isinstance(value, torch.Tensor):
        var_t, norm_t = (torch.as_tensor(a, dtype=value.dtype, device=value.device) for a in (per_unit, norm))
        return (-0.5 * (value - mean) ** 2 / var_t - norm_t).sum(-1)
    return (-0.5 * (value - mean) ** 2 / per_unit - norm).sum(-1)


def log_variance_score(
    actions: np.ndarray, means: np.ndarray, variance: float | np.ndarray, per_unit: bool = False
) -> np.ndarray:
    """
    ``d log N(A; mean, sigma^2) / d log sigma^2`` of a Gaussian head: eq. 3's REINFORCE factor for its
    (learned) log variance, ``0.5 * ((A_j - mean_j)^2 / sigma_j^2 - 1)`` for each unit ``j``.

    :param actions: the sampled actions ``A``, ``(..., units)``
    :param means: the head's means (its potentials) they were drawn around, of the same shape
    :param variance: sigma^2 they were drawn with, one shared or one per unit
    :param per_unit: one factor per unit (a variance each), else their sum (one shared variance)
    :return: ``(..., units)`` per unit, else ``(..., 1)``
    """
    deviation = np.asarray(actions, dtype=np.float64) - np.asarray(means, dtype=np.float64)
    score = 0.5 * (deviation**2 / np.asarray(variance, dtype=np.float64) - 1.0)
    return score if per_unit else score.sum(-1, keepdims=True)


@dataclass
class Settled:
    """
    The state of a network after settling, everything the local updates need.

    :param hiddens: settled hidden values ``H^1 .. H^{L-1}``
    :param signals: unit signals of every layer at the settled values (eq. 3's gradient factor)
    :param output_potential: the output layer's potential at the settled ``H^{L-1}``
    :param residual: per sample, the norm of ``grad_H log Pr(H | S, A)`` at the settled values
    """

    hiddens: list[torch.Tensor]
    signals: list[torch.Tensor]
    output_potential: torch.Tensor
    residual: torch.Tensor


class CoagentNetwork(nn.Module):
    """
    A network of stochastic Gaussian units with an output head (section 2, section 5).

    :param input_dim: size of ``H^0 = S``
    :param hidden_sizes: widths of the hidden layers ``H^1 .. H^{L-1}``
    :param head: the output distribution
    :param hidden_variances: sigma_l^2 of each hidden layer
    :param activation_fn: the mean function g of the hidden units
    """

    def __init__(
        self,
        input_dim: int,
        hidden_sizes: Sequence[int],
        head: OutputHead,
        hidden_variances: Sequence[float],
        activation_fn: str = "softplus",
    ) -> None:
        super().__init__()
        if len(hidden_variances) != len(hidden_sizes):
            raise ValueError(f"hidden_variances has {len(hidden_variances)} entries for {len(hidden_sizes)} hidden layers")
        activation(activation_fn, torch.zeros(1))  # validates the name
        self.activation_fn = activation_fn
        self.head = head
        self.hidden_sizes = [int(h) for h in hidden_sizes]
        self.hidden_variances = [float(v) for v in hidden_variances]
        sizes = [int(input_dim), *self.hidden_sizes, head.n_potentials]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            # Glorot-uniform, zero bias: the reference code's initialisation.
            limit = math.sqrt(6.0 / (fan_in + fan_out))
            self.weights.append(nn.Parameter(torch.empty(fan_in, fan_out).uniform_(-limit, limit)))
            self.biases.append(nn.Parameter(torch.zeros(fan_out)))

    @property
    def n_layers(self) -> int:
        """L, the number of layers including the output layer."""
        return len(self.weights)

    def potential(self, layer: int, inputs: torch.Tensor) -> torch.Tensor:
        """``H^{l-1} W^l + b^l`` for the 0-based ``layer`` = l - 1."""
        return torch.addmm(self.biases[layer], inputs, self.weights[layer])

    def sample(
        self,
        obs: torch.Tensor,
        deterministic: bool = False,
        normal: torch.Tensor | None = None,
        uniform: torch.Tensor | None = None,
    ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        """
        Feed-forward sampling, layer by layer (Algorithm 2, line 10).

        :param obs: ``H^0``, shape ``(batch, input_dim)``
        :param deterministic: propagate the means and take the output's mode instead of sampling
        :param normal: standard normal draws ``(batch, sum(hidden_sizes) + n_potentials)``: the hidden
            layers' noise in order, then the output's; None draws from torch's generator
        :param uniform: uniform draws ``(batch, head.n_uniform)`` for a discrete head
        :return: hidden samples, the output sample, and the output potential
        """
        hiddens = []
        h = obs
        start = 0
        for layer, variance in enumerate(self.hidden_variances):
            mean, _ = activation(self.activation_fn, self.potential(layer, h))
            if deterministic:
                h = mean
            else:
                width = mean.shape[-1]
                noise = torch.randn_like(mean) if normal is None else normal[:, start : start + width]
                h = mean + math.sqrt(variance) * noise
                start += width
            hiddens.append(h)
        potential = self.potential(self.n_layers - 1, h)
        if deterministic:
            return hiddens, self.head.mode(potential), potential
        out_noise = None if normal is None else normal[:, start : start + potential.shape[-1]]
        return hiddens, self.head.sample(potential, normal=out_noise, uniform=uniform), potential

    def unit_signals(
        self, obs: torch.Tensor, hiddens: Sequence[torch.Tensor], output: torch.Tensor
    ) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
        """
        ``d log pi_l / d potential_l`` for every layer, at the given values.

        Hidden layer (Gaussian unit): ``(H^l - g(pot)) * g'(pot) / sigma_l^2``; output: the head's signal.

        :return: the signals, the hidden layers' means ``g(pot)``, and the output potential
        """
        signals, means = [], []
        inputs = obs
        for layer, (h, variance) in enumerate(zip(hiddens, self.hidden_variances, strict=True)):
            mean, slope = activation(self.activation_fn, self.potential(layer, inputs))
            signals.append((h - mean) * slope / variance)
            means.append(mean)
            inputs = h
        out_potential = self.potential(self.n_layers - 1, inputs)
        signals.append(self.head.signal(out_potential, output))
        return signals, means, out_potential

    def hidden_gradient(
        self, hiddens: Sequence[torch.Tensor], signals: Sequence[torch.Tensor], means: Sequence[torch.Tensor]
    ) -> list[torch.Tensor]:
        """
        ``grad_{H^l} log Pr(H | S, A)`` for each hidden layer, eq. 8 and 9:
        ``(g(W^l H^{l-1}) - H^l) / sigma_l^2 + signal^{l+1} (W^{l+1})^T``.
        """
        return [
            (mean - h) / variance + signals[layer + 1] @ self.weights[layer + 1].T
            for layer, (h, mean, variance) in enumerate(zip(hiddens, means, self.hidden_variances, strict=True))
        ]

    def settle(
        self,
        obs: torch.Tensor,
        hiddens: Sequence[torch.Tensor],
        output: torch.Tensor,
        n_steps: int,
        step_sizes: Sequence[float],
        noise_std: float = 0.0,
        noise: torch.Tensor | None = None,
    ) -> Settled:
        """
        MAP gradient ascent on the hidden values with the output clamped (eq. 7-9).

        Each step is synchronous: every hidden layer moves by ``step_size * grad`` computed from the
        current values of its neighbours. ``n_steps = 0`` returns the sampled values unchanged, so the
        local updates become plain REINFORCE on every unit (eq. 3).

        :param obs: ``H^0``
        :param hiddens: the starting values, those sampled when the action was taken
        :param output: the clamped output (the taken action, or the critic's sampled value)
        :param n_steps: N, number of steps
        :param step_sizes: alpha_h of each hidden layer
        :param noise_std: standard deviation of Gaussian noise added at each step (stochastic ascent)
        :param noise: the noise itself, ``(n_steps, batch, sum(hidden_sizes))`` (already scaled), instead
            of drawing ``noise_std`` * torch's normal draws
        """
        hiddens = list(hiddens)
        signals, means, out_potential = self.unit_signals(obs, hiddens, output)
        bounds = [0, *itertools.accumulate(self.hidden_sizes)]
        for step in range(n_steps):
            grads = self.hidden_gradient(hiddens, signals, means)
            hiddens = [h + alpha * g for h, alpha, g in zip(hiddens, step_sizes, grads, strict=True)]
            if noise is not None:
                hiddens = [h + noise[step, :, a:b] for h, a, b in zip(hiddens, bounds[:-1], bounds[1:], strict=True)]
            elif noise_std > 0:
                hiddens = [h + noise_std * torch.randn_like(h) for h in hiddens]
            signals, means, out_potential = self.unit_signals(obs, hiddens, output)
        grads = self.hidden_gradient(hiddens, signals, means)
        residual = torch.zeros(obs.shape[0], dtype=obs.dtype, device=obs.device)
        for g in grads:
            residual = residual + (g**2).sum(-1)
        return Settled(hiddens, signals, out_potential, torch.sqrt(residual))

    def layer_inputs(self, obs: torch.Tensor, hiddens: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """``H^{l-1}`` for every layer l: the observation, then the hidden values."""
        return [obs, *hiddens]

    def log_prob_layers(self, obs: torch.Tensor, hiddens: Sequence[torch.Tensor], output: torch.Tensor) -> list[torch.Tensor]:
        """``log pi_l(H^{l-1}, H^l; W^l)`` of every layer, per sample (differentiable; for tests and diagnostics)."""
        logps = []
        inputs = obs
        for layer, (h, variance) in enumerate(zip(hiddens, self.hidden_variances, strict=True)):
            mean, _ = activation(self.activation_fn, self.potential(layer, inputs))
            logps.append(gaussian_log_prob(h, mean, variance))
            inputs = h
        logps.append(self.head.log_prob(self.potential(self.n_layers - 1, inputs), output))
        return logps


def weight_gradients(
    inputs: Sequence[torch.Tensor], signals: Sequence[torch.Tensor], coefficients: torch.Tensor
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """
    The batch mean of ``coefficient * grad_W log pi_l`` for every layer (eq. 3 and 5, with the MAP
    estimate of eq. 6 when ``inputs``/``signals`` are taken at settled values).

    :param inputs: ``H^{l-1}`` per layer, each ``(batch, fan_in)``
    :param signals: unit signals per layer, each ``(batch, fan_out)``
    :param coefficients: per-sample reinforcement signal (return, advantage, TD error...), ``(batch,)``
    :return: ``(dW, db)`` for every layer
    """
    batch = coefficients.shape[0]
    weighted = [s * coefficients.reshape(-1, 1) for s in signals]
    return [(x.T @ w / batch, w.mean(0)) for x, w in zip(inputs, weighted, strict=True)]


def per_sample_weight_gradients(
    inputs: Sequence[torch.Tensor], signals: Sequence[torch.Tensor]
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``grad_W log pi_l`` and ``grad_b log pi_l`` of every sample (for eligibility traces), ``(batch, fan_in, fan_out)``."""
    return [(x.unsqueeze(-1) * s.unsqueeze(-2), s) for x, s in zip(inputs, signals, strict=True)]


def critic_coefficients(rule: str, output: ArrayT, mean_before: ArrayT, mean_settled: ArrayT, eps: float = 1e-6) -> ArrayT:
    """
    The factor the critic multiplies its local gradients by, besides the TD error.

    * ``"paper"``: eq. 16/17, ``(A - A_bar)`` with ``A_bar`` the output mean of the forward pass.
    * ``"reference"``: the authors' code, ``1 / (A - A_bar_settled)``; on the output layer this is a
      semi-gradient TD step on the mean. The denominator is kept at least ``eps`` in size.

    :param rule: ``"paper"`` or ``"reference"``
    :param output: the critic's sampled value A, ``(batch,)`` (torch or numpy, all three alike)
    :param mean_before: ``A_bar`` from the forward pass, ``(batch,)``
    :param mean_settled: ``A_bar`` after settling, ``(batch,)``
    """
    if rule == "paper":
        return output - mean_before
    if rule == "reference":
        # written with operators numpy and torch share, so the CPU kernel path calls it too
        diff = output - mean_settled
        size = abs(diff)
        size = size + (size < eps) * (eps - size)
        return 1.0 / (((diff >= 0) * 2 - 1) * size)
    raise ValueError(f"critic_rule must be 'paper' or 'reference', got {rule!r}")


def critic_weight_gradients(
    net: CoagentNetwork,
    obs: torch.Tensor,
    settled: Settled,
    output: torch.Tensor,
    mean_before: torch.Tensor,
    error: torch.Tensor,
    rule: str,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """
    The regression rule of a Gaussian-output network, eq. 16 (and eq. 17 for a critic):
    ``W += alpha * (A* - A_bar) * (A - A_bar) * grad_W log pi_l`` at the settled values, batch mean.

    :param net: the network (its output is a scalar Gaussian unit)
    :param obs: its input
    :param settled: the network settled with its output clamped to ``output``
    :param output: the sampled output A, ``(batch,)``
    :param mean_before: ``A_bar``, the output mean of the forward pass, ``(batch,)``
    :param error: ``A* - A_bar``: a regression target's error, or a TD error / advantage, ``(batch,)``
    :param rule: ``"paper"`` or ``"reference"``, see :func:`critic_coefficients`
    """
    coefs = error * critic_coefficients(rule, output, mean_before, settled.output_potential[:, 0])
    return weight_gradients(net.layer_inputs(obs, settled.hiddens), settled.signals, coefs)


# ------------------------------------------------------------- asynchronous MAP propagation (section 3.2)
SCHEDULES = ("paper", "random")


@dataclass(frozen=True)
class AsyncSettings:
    """
    The constants of Algorithm 3 (the appendix's values by default).

    :param n_ticks: N', hidden-unit updates per phase (output sampled, then clamped)
    :param beta: beta of the unit-value momentum, eq. 12
    :param alpha: alpha of the trace scale, eq. 13
    :param eps: epsilon of the trace scale, eq. 13
    :param schedule: ``"paper"``: every hidden layer updates once per tick (the appendix's "a single time
        of HIDDEN UNITS UPDATE(1) for all layers"); ``"random"``: at each tick each hidden layer updates
        with probability ``update_prob``, independently of the others and of the other envs
    :param update_prob: the random schedule's probability
    """

    n_ticks: int = 20
    beta: float = 0.7
    alpha: float = 1e3
    eps: float = 1e-5
    schedule: str = "paper"
    update_prob: float = 0.5


def unit_momentum(momentum: ArrayT, change: ArrayT, beta: float) -> ArrayT:
    """Eq. 12: ``g^l <- beta g^l + (1 - beta) Delta H^l``, the momentum of a unit's value."""
    return beta * momentum + (1.0 - beta) * change


def trace_scale(momentum: ArrayT, eps: float, alpha: float) -> ArrayT:
    """Eq. 13's factor ``1 / (eps + alpha g^l * g^l)``: a unit's trace grows mostly once its value has stopped moving."""
    return 1.0 / (eps + alpha * momentum * momentum)


def output_units(head: OutputHead) -> int:
    """How many units the output layer has for eq. 12's momentum: one per categorical choice (a
    softmax is one unit taking one of n values), one per Gaussian or Bernoulli dimension."""
    if isinstance(head, MultiCategoricalHead):
        return len(head.nvec)
    if isinstance(head, CategoricalHead):
        return 1
    return head.n_potentials


def output_change(head: OutputHead, previous: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """Algorithm 3, line 23's ``Delta A`` per output unit, ``(batch, output_units)``: 1 where a discrete
    unit changed its value (0 otherwise), the change itself for a continuous one."""
    if isinstance(head, GaussianHead):
        return (new - previous).reshape(new.shape[0], -1)
    return (new != previous).to(torch.float32).reshape(new.shape[0], -1)


def potential_scale(head: OutputHead, scale: torch.Tensor) -> torch.Tensor:
    """A per-output-unit factor spread over the output layer's potentials (a softmax unit's to all its choices)."""
    if isinstance(head, MultiCategoricalHead):
        return torch.repeat_interleave(scale, torch.as_tensor(head.nvec, device=scale.device), dim=-1)
    if isinstance(head, CategoricalHead):
        return scale.expand(-1, head.n_potentials)
    return scale


def async_td_error(reward: ArrayT, mean: ArrayT, previous_mean: ArrayT, gamma: float) -> ArrayT:
    """Section 3.3's asynchronous critic: ``delta <- gamma A_bar + R - A_bar'``, with ``A_bar = E[A | H^{L-1}]``
    now and ``A_bar'`` its value one time step before."""
    return gamma * mean + reward - previous_mean
