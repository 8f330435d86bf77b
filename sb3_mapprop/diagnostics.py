"""How well MAP propagation's local updates track the true gradient (the paper's central claim).

For a batch of states, the *true* gradient of the expected signal is estimated by backprop through
the re-parameterised network (hidden units ``g(pot) + sigma * eps``) with many noise draws per state;
each estimator's per-sample updates (REINFORCE with the hidden values settled N steps) are compared
with it: the cosine of their mean, and their per-sample variance (trace of the covariance).

Pure torch (autograd is used here, for the reference gradient only; training never uses it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from sb3_mapprop.common.coagent import CoagentNetwork, activation, per_sample_weight_gradients
from sb3_mapprop.common.defaults import settle_step_sizes


@dataclass
class EstimatorStats:
    """
    :param cosine: cosine between the estimator's mean update and the true gradient, all layers together
    :param layer_cosines: the same, per layer
    :param variance: per-sample variance of the update (trace of its covariance), all layers
    :param bias_norm: norm of (mean update - true gradient)
    """

    cosine: float
    layer_cosines: list[float]
    variance: float
    bias_norm: float


def reparam_hidden(net: CoagentNetwork, obs: torch.Tensor, n_draws: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Output potentials for ``n_draws`` re-parameterised hidden samples per state: ``(n_draws, batch, k)``."""
    x = obs.unsqueeze(0).expand(n_draws, *obs.shape)
    h = x
    for layer, variance in enumerate(net.hidden_variances):
        mean, _ = activation(net.activation_fn, h @ net.weights[layer] + net.biases[layer])
        h = mean + variance**0.5 * torch.randn_like(mean)
    return h @ net.weights[-1] + net.biases[-1], x


def true_gradient_discrete(
    net: CoagentNetwork, obs: torch.Tensor, rewards_per_action: torch.Tensor, n_draws: int = 256
) -> list[torch.Tensor]:
    """
    ``grad_W E[R(S, A)]`` for a softmax head when the reward of every action is known (single-step
    tasks): the expectation over A is exact, the one over the hidden units re-parameterised.

    :param rewards_per_action: ``(batch, n_actions)``
    :return: the gradient of every parameter, in ``net.parameters()`` order (weights then biases)
    """
    params = [*net.weights, *net.biases]
    with torch.enable_grad():
        potential, _ = reparam_hidden(net, obs, n_draws)
        probs = net.head.probs(potential)  # type: ignore[attr-defined]
        objective = (probs * rewards_per_action.unsqueeze(0)).sum(-1).mean()
        grads = torch.autograd.grad(objective, params)
    return list(grads)


def true_gradient_from_actions(
    net: CoagentNetwork, obs: torch.Tensor, actions: torch.Tensor, signal: torch.Tensor, n_draws: int = 64
) -> list[torch.Tensor]:
    """
    ``grad_W mean(signal * log Pr(A | S))`` with the marginal ``Pr(A | S) = E_H[pi_L(A | H)]`` estimated
    by ``n_draws`` re-parameterised samples (any head; for RL rollouts where only the taken action's
    advantage is known).
    """
    params = [*net.weights, *net.biases]
    with torch.enable_grad():
        potential, _ = reparam_hidden(net, obs, n_draws)
        logp = torch.stack([net.head.log_prob(p, actions) for p in potential])  # (draws, batch)
        log_marginal = torch.logsumexp(logp, 0) - torch.log(torch.tensor(float(n_draws)))
        grads = torch.autograd.grad((signal * log_marginal).mean(), params)
    return list(grads)


def map_updates(
    net: CoagentNetwork,
    obs: torch.Tensor,
    signal_fn: Callable[[torch.Tensor], torch.Tensor],
    n_settle_steps: int,
    step_sizes: list[float] | None = None,
) -> list[torch.Tensor]:
    """
    Per-sample updates of MAP propagation with N settling steps (N = 0: REINFORCE on every unit):
    sample, settle with the output clamped, ``signal * grad_W log pi_l``.

    :param signal_fn: maps the sampled outputs to the per-sample signal (e.g. the reward)
    :return: per-sample updates of every parameter, ``(batch, *param.shape)``, weights then biases
    """
    steps = step_sizes or settle_step_sizes(net.hidden_variances)
    with torch.no_grad():
        hiddens, output, _ = net.sample(obs)
        signal = signal_fn(output)
        settled = net.settle(obs, hiddens, output, n_settle_steps, steps)
        per_sample = per_sample_weight_gradients(net.layer_inputs(obs, settled.hiddens), settled.signals)
    weights = [signal.reshape(-1, 1, 1) * gw for gw, _ in per_sample]
    biases = [signal.reshape(-1, 1) * gb for _, gb in per_sample]
    return [*weights, *biases]


def compare(per_sample: list[torch.Tensor], true_grad: list[torch.Tensor]) -> EstimatorStats:
    """Cosine of the mean update to the true gradient, per layer and overall, and the per-sample variance."""
    n_layers = len(per_sample) // 2
    means = [u.mean(0) for u in per_sample]
    flat_mean = torch.cat([m.reshape(-1) for m in means])
    flat_true = torch.cat([g.reshape(-1) for g in true_grad])
    cos = float(torch.nn.functional.cosine_similarity(flat_mean, flat_true, dim=0))
    layer_cos = []
    for layer in range(n_layers):
        m = torch.cat([means[layer].reshape(-1), means[n_layers + layer].reshape(-1)])
        g = torch.cat([true_grad[layer].reshape(-1), true_grad[n_layers + layer].reshape(-1)])
        layer_cos.append(float(torch.nn.functional.cosine_similarity(m, g, dim=0)))
    variance = float(sum(((u - m) ** 2).sum(tuple(range(1, u.dim()))).mean() for u, m in zip(per_sample, means, strict=True)))
    return EstimatorStats(cos, layer_cos, variance, float((flat_mean - flat_true).norm()))
