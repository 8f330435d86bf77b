"""The mathematics: closed-form local gradients and settling, against autograd."""

import pytest
import torch

from sb3_mapprop.common.coagent import (
    BernoulliHead,
    CategoricalHead,
    CoagentNetwork,
    GaussianHead,
    MultiCategoricalHead,
    critic_coefficients,
    per_sample_weight_gradients,
    weight_gradients,
)

HEADS = {
    "categorical": (lambda: CategoricalHead(3, 2.0)),
    "multicategorical": (lambda: MultiCategoricalHead([2, 3], 1.5)),
    "bernoulli": (lambda: BernoulliHead(3, 0.7)),
    "gaussian": (lambda: GaussianHead(2, 1.0)),
}


def make_net(head_name: str, hidden=(5, 4), activation_fn="softplus", seed=0) -> CoagentNetwork:
    torch.manual_seed(seed)
    net = CoagentNetwork(6, list(hidden), HEADS[head_name](), [0.2, 0.5, 0.3][: len(hidden)], activation_fn).double()
    for b in net.biases:  # non-zero biases so the bias gradient is exercised
        b.data.normal_(0, 0.3)
    return net


def sample_state(net: CoagentNetwork, batch: int = 7):
    obs = torch.randn(batch, 6, dtype=torch.float64)
    with torch.no_grad():
        hiddens, output, _ = net.sample(obs)
    return obs, hiddens, output


@pytest.mark.parametrize("head", sorted(HEADS))
@pytest.mark.parametrize("hidden", [(5,), (5, 4), (5, 4, 3)])
def test_closed_form_gradient_equals_autograd(head, hidden):
    net = make_net(head, hidden)
    obs, hiddens, output = sample_state(net)
    signals, _, _ = net.unit_signals(obs, hiddens, output)
    closed = per_sample_weight_gradients(net.layer_inputs(obs, hiddens), signals)
    for layer, logp in enumerate(net.log_prob_layers(obs, hiddens, output)):
        gw, gb = torch.autograd.grad(logp.sum(), [net.weights[layer], net.biases[layer]])
        assert torch.allclose(closed[layer][0].sum(0), gw, atol=1e-5, rtol=0)
        assert torch.allclose(closed[layer][1].sum(0), gb, atol=1e-5, rtol=0)


@pytest.mark.parametrize("head", sorted(HEADS))
@pytest.mark.parametrize("activation_fn", ["softplus", "relu"])
def test_hidden_gradient_equals_autograd(head, activation_fn):
    """eq. 8/9: the settling direction is grad_H of log Pr(H, A | S) = sum of the layers' log-probs."""
    net = make_net(head, activation_fn=activation_fn)
    obs, hiddens, output = sample_state(net)
    hiddens = [h.clone().requires_grad_(True) for h in hiddens]
    signals, means, _ = net.unit_signals(obs, hiddens, output)
    closed = net.hidden_gradient(hiddens, signals, means)
    total = sum(lp.sum() for lp in net.log_prob_layers(obs, hiddens, output))
    auto = torch.autograd.grad(total, hiddens)
    for c, a in zip(closed, auto, strict=True):
        assert torch.allclose(c, a, atol=1e-5, rtol=0)


def test_weight_gradients_is_the_weighted_batch_mean():
    net = make_net("categorical")
    obs, hiddens, output = sample_state(net)
    coef = torch.randn(obs.shape[0], dtype=torch.float64)
    signals, _, _ = net.unit_signals(obs, hiddens, output)
    inputs = net.layer_inputs(obs, hiddens)
    batched = weight_gradients(inputs, signals, coef)
    per = per_sample_weight_gradients(inputs, signals)
    for (dw, db), (gw, gb) in zip(batched, per, strict=True):
        assert torch.allclose(dw, (coef[:, None, None] * gw).mean(0))
        assert torch.allclose(db, (coef[:, None] * gb).mean(0))


@pytest.mark.parametrize("head", sorted(HEADS))
def test_settling_increases_posterior_and_residual_shrinks(head):
    net = make_net(head)
    obs, hiddens, output = sample_state(net, batch=32)
    steps = [0.5 * v for v in net.hidden_variances]
    with torch.no_grad():
        start = sum(net.log_prob_layers(obs, hiddens, output))
        residuals = []
        for n in (0, 2, 10, 40):
            settled = net.settle(obs, hiddens, output, n, steps)
            residuals.append(float(settled.residual.mean()))
            if n == 10:
                after = sum(net.log_prob_layers(obs, settled.hiddens, output))
    assert (after > start).float().mean() > 0.95
    assert after.mean() > start.mean()
    assert residuals == sorted(residuals, reverse=True)
    assert residuals[-1] < 0.2 * residuals[0]


def test_zero_settle_steps_returns_the_samples():
    net = make_net("gaussian")
    obs, hiddens, output = sample_state(net)
    with torch.no_grad():
        settled = net.settle(obs, hiddens, output, 0, [0.1, 0.1])
    for a, b in zip(settled.hiddens, hiddens, strict=True):
        assert torch.equal(a, b)


def test_critic_coefficients():
    a = torch.tensor([1.0, 2.0, 0.5])
    before = torch.tensor([0.5, 2.5, 0.5])
    settled = torch.tensor([0.75, 2.25, 0.5])
    assert torch.allclose(critic_coefficients("paper", a, before, settled), a - before)
    ref = critic_coefficients("reference", a, before, settled, eps=1e-3)
    assert torch.allclose(ref[:2], 1.0 / (a - settled)[:2])
    assert ref[2] == pytest.approx(1e3)
    with pytest.raises(ValueError, match="critic_rule"):
        critic_coefficients("other", a, before, settled)


def test_glorot_init_and_zero_bias():
    net = CoagentNetwork(10, [64, 32], CategoricalHead(2, 1.0), [0.1, 0.1])
    for w, b in zip(net.weights, net.biases, strict=True):
        limit = (6.0 / sum(w.shape)) ** 0.5
        assert w.abs().max() <= limit
        assert w.abs().max() > 0.9 * limit
        assert torch.count_nonzero(b) == 0
