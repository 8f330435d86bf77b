"""The compiled CPU kernel equals the torch mathematics on random inputs."""

import numpy as np
import pytest
import torch

from sb3_mapprop import kernel
from sb3_mapprop.coagent import CategoricalHead, CoagentNetwork, GaussianHead, per_sample_weight_gradients

CASES = [
    ("categorical", (64, 32), "softplus"),
    ("categorical", (7,), "relu"),
    ("gaussian", (64, 32), "softplus"),
    ("gaussian", (5, 4, 3), "softplus"),
]


def make(head: str, hidden, act: str, seed: int = 0):
    torch.manual_seed(seed)
    h = CategoricalHead(3, 1.7) if head == "categorical" else GaussianHead(2, 0.2)
    net = CoagentNetwork(5, list(hidden), h, [0.03, 0.1, 0.2][: len(hidden)], act)
    for b in net.biases:
        b.data.normal_(0, 0.2)
    return net, kernel.KernelNetwork(net)


@pytest.mark.parametrize("head,hidden,act", CASES)
def test_settle_matches_torch(head, hidden, act):
    net, k = make(head, hidden, act)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((4, 5)).astype(np.float32)
    h, _, idx, val = k.sample(obs, rng)
    out = idx if head == "categorical" else val
    steps = [0.5 * v for v in net.hidden_variances]
    with torch.no_grad():
        ref = net.settle(torch.from_numpy(obs), [torch.from_numpy(x.copy()) for x in k.split(h)], torch.from_numpy(out), 20, steps)
    pot, sig, residual = k.settle(obs, h, out, 20, steps)
    np.testing.assert_allclose(h, torch.cat(ref.hiddens, 1).numpy(), atol=1e-5)
    np.testing.assert_allclose(sig, torch.cat(ref.signals, 1).numpy(), atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(pot[:, -net.head.n_potentials :], ref.output_potential.numpy(), atol=1e-5)
    np.testing.assert_allclose(residual, ref.residual.numpy(), atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("head,hidden,act", CASES)
def test_sample_matches_torch_given_the_same_noise(head, hidden, act):
    net, k = make(head, hidden, act)
    rng = np.random.default_rng(1)
    obs = rng.standard_normal((6, 5)).astype(np.float32)
    h, out_pot, idx, val = k.sample(obs, rng, deterministic=True)
    with torch.no_grad():
        hs, action, pot = net.sample(torch.from_numpy(obs), deterministic=True)
    np.testing.assert_allclose(h, torch.cat(hs, 1).numpy(), atol=1e-5)
    np.testing.assert_allclose(out_pot, pot.numpy(), atol=1e-5)
    if head == "categorical":
        np.testing.assert_array_equal(idx, action.numpy())
        np.testing.assert_allclose(val, net.head.probs(pot).numpy(), atol=1e-6)
    else:
        np.testing.assert_allclose(val, action.numpy(), atol=1e-5)


def test_sampling_statistics():
    net, k = make("categorical", (8,), "softplus")
    obs = np.zeros((20000, 5), dtype=np.float32)
    rng = np.random.default_rng(2)
    h, pot, idx, probs = k.sample(obs, rng)
    # hidden noise has the layer's variance; actions follow the softmax of the sampled potential
    mean = np.log1p(np.exp(net.biases[0].detach().numpy()))
    assert np.allclose((h - mean).var(0), net.hidden_variances[0], rtol=0.1)
    assert abs(np.mean(idx == 0) - probs[:, 0].mean()) < 0.02


def test_trace_step_matches_per_sample_gradients():
    net, k = make("gaussian", (4, 3), "softplus")
    rng = np.random.default_rng(3)
    n_env = 3
    obs = rng.standard_normal((n_env, 5)).astype(np.float32)
    h, _, _, val = k.sample(obs, rng)
    _, sig, _ = k.settle(obs, h, val, 5, [0.01, 0.05])
    coef = rng.standard_normal(n_env).astype(np.float32)
    decay = np.array([0.9, 0.0, 0.5], dtype=np.float32)
    delta = rng.standard_normal(n_env).astype(np.float32)
    zw0 = [rng.standard_normal((n_env, *w.shape)).astype(np.float32) for w in k.Ws]
    zb0 = [rng.standard_normal((n_env, *b.shape)).astype(np.float32) for b in k.bs]
    zw, zb = [z.copy() for z in zw0], [z.copy() for z in zb0]
    gw = [np.zeros_like(w) for w in k.Ws]
    gb = [np.zeros_like(b) for b in k.bs]
    kernel.trace_step(obs, h, k.offs, k.uoffs, sig, coef, decay, delta, tuple(zw), tuple(zb), tuple(gw), tuple(gb))
    inputs = net.layer_inputs(torch.from_numpy(obs), [torch.from_numpy(x.copy()) for x in k.split(h)])
    signals = [torch.from_numpy(s.copy()) for s in np.split(sig, k.uoffs[1:-1], axis=1)]
    for layer, (pw, pb) in enumerate(per_sample_weight_gradients(inputs, signals)):
        want_w = decay[:, None, None] * zw0[layer] + coef[:, None, None] * pw.numpy()
        want_b = decay[:, None] * zb0[layer] + coef[:, None] * pb.numpy()
        np.testing.assert_allclose(zw[layer], want_w, atol=1e-5)
        np.testing.assert_allclose(zb[layer], want_b, atol=1e-5)
        np.testing.assert_allclose(gw[layer], -np.tensordot(delta, want_w, axes=1) / n_env, atol=1e-5)
        np.testing.assert_allclose(gb[layer], -np.tensordot(delta, want_b, axes=1) / n_env, atol=1e-5)


def test_kernel_views_share_memory_with_parameters():
    net, k = make("categorical", (4,), "softplus")
    with torch.no_grad():
        net.weights[0].add_(1.0)
    np.testing.assert_array_equal(k.Ws[0], net.weights[0].detach().numpy())
    assert kernel.KernelNetwork.supports(net)
    assert not kernel.KernelNetwork.supports(net.double())
