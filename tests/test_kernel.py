"""The compiled CPU kernel equals the torch mathematics on random inputs."""

import numpy as np
import pytest
import torch

from sb3_mapprop.common import kernel
from sb3_mapprop.common.coagent import CategoricalHead, CoagentNetwork, GaussianHead, activation, per_sample_weight_gradients

CASES = [
    ("categorical", (64, 32), "softplus"),
    ("categorical", (7,), "relu"),
    ("gaussian", (64, 32), "softplus"),
    ("gaussian", (5, 4, 3), "softplus"),
    ("gaussian", (), "softplus"),  # a linear network
    ("categorical", (), "relu"),
    # 56 and 24 units: the products' blocks of 32, 16 and 8 columns (and 8-wide remainders) all run
    ("categorical", (56, 24), "softplus"),
    # a Gaussian head with a variance per unit (a learned one per action dimension)
    ("gaussian_per_unit", (64, 32), "softplus"),
    ("gaussian_per_unit", (), "relu"),
]
PER_UNIT_VARIANCE = np.array([0.15, 1.5], dtype=np.float32)


def side_by_side(hiddens: list[torch.Tensor], like: np.ndarray) -> torch.Tensor:
    """The hidden layers concatenated, as the kernel lays them out (none: ``like``'s zero columns)."""
    return torch.cat(hiddens, 1) if hiddens else torch.zeros(like.shape)


def make(head: str, hidden, act: str, seed: int = 0):
    torch.manual_seed(seed)
    if head == "categorical":
        h = CategoricalHead(3, 1.7)
    else:
        h = GaussianHead(2, PER_UNIT_VARIANCE.copy() if head == "gaussian_per_unit" else 0.2)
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
        ref = net.settle(
            torch.from_numpy(obs), [torch.from_numpy(x.copy()) for x in k.split(h)], torch.from_numpy(out), 20, steps
        )
    pot, sig, residual = k.settle(obs, h, out, 20, steps)
    np.testing.assert_allclose(h, side_by_side(ref.hiddens, h).numpy(), atol=1e-5)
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
    np.testing.assert_allclose(h, side_by_side(hs, h).numpy(), atol=1e-5)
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
    h, _pot, idx, probs = k.sample(obs, rng)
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


@pytest.mark.parametrize("head,hidden,act", CASES)
@pytest.mark.parametrize("batch", [1, 9])
def test_settle_with_noise_matches_torch_given_the_same_noise(head, hidden, act, batch):
    # batch 9: two blocks of four samples and a single one go through the register-blocked products
    net, k = make(head, hidden, act)
    rng = np.random.default_rng(4)
    obs = rng.standard_normal((batch, 5)).astype(np.float32)
    h, _, idx, val = k.sample(obs, rng)
    out = idx if head == "categorical" else val
    steps = [0.5 * v for v in net.hidden_variances]
    n_steps, noise_std = 7, 0.05
    start = h.copy()
    pot, sig, residual = k.settle(obs, h, out, n_steps, steps, noise_std, np.random.default_rng(5))
    # the reference: coagent's settle loop with the kernel's noise draw added after each step
    noise = (noise_std * np.random.default_rng(5).standard_normal((n_steps, batch, int(k.offs[-1])))).astype(np.float32)
    x, out_t = torch.from_numpy(obs), torch.from_numpy(out)
    with torch.no_grad():
        hiddens = [torch.from_numpy(a.copy()) for a in k.split(start)]
        signals, means, out_pot = net.unit_signals(x, hiddens, out_t)
        for step in range(n_steps):
            grads = net.hidden_gradient(hiddens, signals, means)
            hiddens = [hh + a * g for hh, a, g in zip(hiddens, steps, grads, strict=True)]
            hiddens = [hh + torch.from_numpy(n) for hh, n in zip(hiddens, k.split(noise[step]), strict=True)]
            signals, means, out_pot = net.unit_signals(x, hiddens, out_t)
        grads = net.hidden_gradient(hiddens, signals, means)
        ref_residual = torch.sqrt(sum(((g**2).sum(-1) for g in grads), torch.zeros(batch)))
    np.testing.assert_allclose(h, side_by_side(hiddens, h).numpy(), atol=1e-5)
    np.testing.assert_allclose(sig, torch.cat(signals, 1).numpy(), atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(pot[:, -net.head.n_potentials :], out_pot.numpy(), atol=1e-5)
    np.testing.assert_allclose(residual, ref_residual.numpy(), atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("head,hidden,act", CASES)
@pytest.mark.parametrize("batch", [1, 6])
def test_stochastic_sample_matches_torch_given_the_same_draws(head, hidden, act, batch):
    net, k = make(head, hidden, act)
    obs = np.random.default_rng(6).standard_normal((batch, 5)).astype(np.float32)
    h, out_pot, idx, val = k.sample(obs, np.random.default_rng(7))
    rng = np.random.default_rng(7)  # the kernel's documented draws, in its order
    normal = rng.standard_normal((batch, int(k.uoffs[-1])), dtype=np.float32)
    uniform = rng.random(batch, dtype=np.float32)
    with torch.no_grad():
        x, hs = torch.from_numpy(obs), []
        for layer, (a, b) in enumerate(zip(k.offs[:-1], k.offs[1:], strict=True)):
            mean, _ = activation(act, net.potential(layer, x))
            x = mean + float(np.sqrt(net.hidden_variances[layer])) * torch.from_numpy(normal[:, a:b])
            hs.append(x)
        pot = net.potential(net.n_layers - 1, x)
    np.testing.assert_allclose(h, side_by_side(hs, h).numpy(), atol=1e-5)
    np.testing.assert_allclose(out_pot, pot.numpy(), atol=1e-5)
    if head == "categorical":
        probs = net.head.probs(pot).numpy()
        np.testing.assert_allclose(val, probs, atol=1e-6)
        want = np.minimum((uniform[:, None] >= np.cumsum(probs, 1)).sum(1), probs.shape[1] - 1)
        np.testing.assert_array_equal(idx, want)
    else:
        noise = normal[:, int(k.offs[-1]) :]
        np.testing.assert_allclose(val, pot.numpy() + np.sqrt(net.head.variance) * noise, atol=1e-5)


def test_float32_exp_and_log1p_are_accurate():
    x = -np.concatenate([np.linspace(0, 90, 20001), np.geomspace(1e-8, 1, 1000)]).astype(np.float32)
    got = np.array([kernel._exp_nonpos(v) for v in x[:3000]] + [kernel._exp_nonpos(v) for v in x[-1000:]], dtype=np.float64)
    want = np.exp(np.concatenate([x[:3000], x[-1000:]]).astype(np.float64))
    np.testing.assert_allclose(got, np.maximum(want, np.exp(-87.0)), rtol=3e-7)
    e = np.concatenate([np.linspace(0, 1, 5001), np.geomspace(1e-12, 1, 1000)]).astype(np.float32)
    got = np.array([kernel._log1p_unit(v) for v in e], dtype=np.float64)
    np.testing.assert_allclose(got, np.log1p(e.astype(np.float64)), rtol=3e-7, atol=1e-12)


def test_settle_is_float32_at_large_potentials():
    # far into either tail: softplus(p) = p (p > 0) or about 0, sigmoid 1 or 0, no overflow or NaN
    net, k = make("gaussian", (64, 32), "softplus")
    with torch.no_grad():
        net.weights[0].mul_(200.0)
    obs = np.random.default_rng(8).standard_normal((3, 5)).astype(np.float32)
    h, _, _, val = k.sample(obs, np.random.default_rng(9))
    with torch.no_grad():
        ref = net.settle(
            torch.from_numpy(obs), [torch.from_numpy(x.copy()) for x in k.split(h)], torch.from_numpy(val), 3, [0.01, 0.05]
        )
    pot, sig, residual = k.settle(obs, h, val, 3, [0.01, 0.05])
    assert pot.dtype == sig.dtype == residual.dtype == h.dtype == np.float32
    np.testing.assert_allclose(h, side_by_side(ref.hiddens, h).numpy(), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(sig, torch.cat(ref.signals, 1).numpy(), rtol=1e-4, atol=1e-3)


def test_squared_norms_overflow_and_non_finite():
    arrays = (
        np.full(7, 3.0, np.float32),
        np.array([3e19, 1.0], np.float32),
        np.array([np.nan, 1.0], np.float32),
        np.array([1.0, np.inf], np.float32),
    )
    got = kernel.squared_norms(arrays)
    np.testing.assert_allclose(got[:2], [63.0, 9e38 + 1.0], rtol=1e-6)  # float32 overflows: redone in float64
    assert np.isnan(got[2]) and np.isinf(got[3])


def test_adam_step_flushes_tiny_moments_and_still_equals_torch_adam():
    from sb3_mapprop.common.optim import KernelAdam

    torch.manual_seed(1)
    params_a = [torch.nn.Parameter(torch.randn(16, 8)), torch.nn.Parameter(torch.randn(8))]
    params_b = [torch.nn.Parameter(p.detach().clone()) for p in params_a]
    opt_a, opt_b = KernelAdam(params_a, lr=1e-3, eps=1e-9), torch.optim.Adam(params_b, lr=1e-3, eps=1e-9)
    for step in range(1200):
        for pa, pb in zip(params_a, params_b, strict=True):
            # a burst of gradients, then (for most entries) zeros: exp_avg decays into denormals in torch
            g = torch.randn_like(pa) * (1.0 if step < 5 else 0.0)
            g[..., 0] = 1e-3 * torch.randn(g[..., 0].shape)
            pa.grad, pb.grad = g.clone(), g.clone()
        opt_a.step()
        opt_b.step()
    for pa, pb in zip(params_a, params_b, strict=True):
        assert torch.allclose(pa, pb, atol=1e-6)
        m_a, m_b = opt_a.state[pa]["exp_avg"], opt_b.state[pb]["exp_avg"]
        tiny = torch.finfo(torch.float32).tiny
        assert (m_b.abs() < tiny).logical_and(m_b != 0).any()  # torch's moments went denormal
        assert not (m_a.abs() < tiny).logical_and(m_a != 0).any()  # ours were flushed to zero
        assert torch.allclose(m_a, m_b, atol=1e-30)
        assert torch.allclose(opt_a.state[pa]["exp_avg_sq"], opt_b.state[pb]["exp_avg_sq"], rtol=1e-5, atol=1e-30)


@pytest.mark.parametrize("n_batch", [1, 3, 4, 9])
def test_register_blocks_compute_the_product_at_every_width(n_batch):
    """The generated blocks (4 x 16 and 4 x 8 for groups of four samples; 32, 16, 8 for one) and their
    remainders add ``A[n, ac:ac+k] @ M`` into ``out[n, oc:oc+m]`` and write nothing else."""
    rng = np.random.default_rng(n_batch)
    k, ac, oc = 11, 2, 3
    for m in [1, 7, 8, 9, 15, 16, 17, 24, 31, 32, 33, 40, 47, 48, 56, 63, 64, 65]:
        A = rng.standard_normal((n_batch, ac + k + 1)).astype(np.float32)
        M = rng.standard_normal((k, m)).astype(np.float32)
        out = rng.standard_normal((n_batch, oc + m + 2)).astype(np.float32)
        want = out.astype(np.float64)
        want[:, oc : oc + m] += A[:, ac : ac + k].astype(np.float64) @ M.astype(np.float64)
        n4 = n_batch - n_batch % 4
        for n0 in range(0, n4, 4):
            kernel._vm4(A, ac, k, M, out, oc, n0)
        for n0 in range(n4, n_batch):
            kernel._vm1(A, ac, k, M, out, oc, n0)
        np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-5, err_msg=f"m={m}")
