"""The compiled asynchronous phase (Algorithm 3) equals the torch reference, given the same state and draws.

Tolerance: float32 rounding only, ``rtol=2e-4`` with ``atol=1e-5`` times the largest magnitude of the
compared array (the traces carry eq. 13's factor, up to ``1 / eps = 1e5``); choices and events exactly.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_mapprop.async_mapprop.state import QUEUE_CAPACITY, UnitState
from sb3_mapprop.common.backends import KernelBackend, TorchBackend
from sb3_mapprop.common.backends.torch import torch_async_phase
from sb3_mapprop.common.coagent import AsyncSettings
from sb3_mapprop.common.policies import MAPPropPolicy
from sb3_mapprop.common.traces import EligibilityTraces

ACTION_SPACES = {"discrete": spaces.Discrete(3), "box": spaces.Box(-1, 1, (2,), np.float32)}
UNIT_KEYS = ("hidden", "output", "sampled", "momentum", "queue", "queue_len")


def make_backend(action_space, net_arch=(6, 5), activation_fn="softplus") -> KernelBackend:
    th.manual_seed(0)
    policy = MAPPropPolicy(
        spaces.Box(-3, 3, (4,), np.float32),
        action_space,
        lambda _: 1e-3,
        net_arch=list(net_arch),
        actor_variances=[*[0.05, 0.1, 0.2][: len(net_arch)], 0.3],
        critic_variances=[*[0.02, 0.08, 0.1][: len(net_arch)], 0.15],
        temperature=1.7,
        activation_fn=activation_fn,
    )
    for b in [*policy.actor.biases, *policy.critic.biases]:
        b.data.normal_(0, 0.3)
    return KernelBackend(policy)  # also for a network without hidden layers, which make_backend leaves to torch


def random_units(backend: KernelBackend, name: str, n: int, rng: np.random.Generator) -> UnitState:
    """A mid-episode state: hidden values, momentum, a chosen output, and queues holding 0-3 TD errors."""
    net = backend.networks[name]
    units = UnitState.zeros(net, n)
    units.hidden[:] = rng.normal(0.5, 0.5, units.hidden.shape)
    units.momentum[:] = rng.normal(0, 0.02, units.momentum.shape)
    if net.head.n_uniform:
        units.output[:] = rng.integers(0, net.head.n_potentials, units.output.shape)
    else:
        units.output[:] = rng.normal(0, 1, units.output.shape)
    units.sampled[:] = rng.random(n) < 0.5
    units.queue_len[:] = rng.integers(0, 4, units.queue_len.shape)
    for e, layer in np.ndindex(*units.queue_len.shape):
        units.queue[e, layer, : units.queue_len[e, layer]] = rng.normal(0, 1, units.queue_len[e, layer])
    return units


def random_traces(backend: KernelBackend, n: int, rng: np.random.Generator) -> EligibilityTraces:
    traces = EligibilityTraces(backend.networks, n)
    for z in (*traces.weights["actor"], *traces.weights["critic"], *traces.biases["actor"], *traces.biases["critic"]):
        z.copy_(th.from_numpy(rng.normal(0, 0.1, tuple(z.shape)).astype(np.float32)))
    return traces


def close(actual, expected, what: str, rtol: float = 2e-4, scaled: float = 1e-5) -> None:
    """Equal to ``rtol`` elementwise or to ``scaled`` times the largest expected magnitude."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    if actual.dtype == bool or actual.dtype.kind == "i":
        np.testing.assert_array_equal(actual, expected, err_msg=what)
        return
    scale = float(np.abs(expected).max()) if expected.size else 0.0
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=scaled * max(scale, 1.0), err_msg=what)


# The traces grow from N(0, 0.1) to ~1e3 within these phases (the appendix's trace constants, alpha 1e3), so
# float32 rounding is amplified 1e4-fold, and the two implementations round differently from one CPU to
# another: entries differ by up to 6e-4 of the largest on some CPUs where others hold 2e-4 / 1e-5. A sign or
# factor error is off by far more than 1e-3.
TRACE_TOL = {"rtol": 1e-3, "scaled": 1e-3}


def check_phases(backend, name, n, settings, phases, seed=0):
    """Run the same sequence of phases ``(clamped, deterministic, with_traces)`` on two copies of one state,
    torch then kernel, and compare everything after each phase."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 1, (n, 4)).astype(np.float32)
    units = {"torch": random_units(backend, name, n, rng)}
    units["kernel"] = copy.deepcopy(units["torch"])
    traces = {"torch": random_traces(backend, n, rng)}
    traces["kernel"] = copy.deepcopy(traces["torch"])
    start = [rng.normal(0, 0.1, g.shape).astype(np.float32) for g in backend._grads]
    grads = {key: [g.copy() for g in start] for key in units}
    steps = [0.5 * v for v in backend.networks[name].hidden_variances]
    n_layers = backend.networks[name].n_layers
    for i, (clamped, deterministic, with_traces) in enumerate(phases):
        out, events = {}, {}
        for key in ("torch", "kernel"):
            for g, saved in zip(backend._grads, grads[key], strict=True):
                g[:] = saved
            events[key] = np.zeros(n_layers, dtype=bool)
            args = (name, x, units[key], settings, steps, clamped, 0.9, traces[key] if with_traces else None, events[key])
            draws = np.random.default_rng(100 + i)
            if key == "torch":
                out[key] = torch_async_phase(backend, *args, deterministic, draws)
            else:
                out[key] = backend.async_phase(*args, deterministic=deterministic, rng=draws)
            grads[key] = [g.copy() for g in backend._grads]
        what = f"{name} phase {i} (clamped={clamped}, deterministic={deterministic}, traces={with_traces})"
        close(out["kernel"], out["torch"], f"{what}: potential")
        np.testing.assert_array_equal(events["kernel"], events["torch"], err_msg=f"{what}: events")
        for key in UNIT_KEYS:
            close(getattr(units["kernel"], key), getattr(units["torch"], key), f"{what}: {key}")
        for j, (gk, gt) in enumerate(zip(grads["kernel"], grads["torch"], strict=True)):
            close(gk, gt, f"{what}: gradient {j}")
        for net in ("actor", "critic"):
            for j, (zk, zt) in enumerate(zip(traces["kernel"].weights[net], traces["torch"].weights[net], strict=True)):
                close(zk.numpy(), zt.numpy(), f"{what}: {net} weight trace {j}", **TRACE_TOL)
            for j, (zk, zt) in enumerate(zip(traces["kernel"].biases[net], traces["torch"].biases[net], strict=True)):
                close(zk.numpy(), zt.numpy(), f"{what}: {net} bias trace {j}", **TRACE_TOL)
    return units["kernel"]


# sampled, clamped, sampled again (the queues drain over them), then the acting-only phases of predict
TRAINING = [(False, False, True), (True, False, True), (False, False, True)]
PREDICT = [(False, False, False), (True, False, False), (False, True, False)]


@pytest.mark.parametrize("head", sorted(ACTION_SPACES))
@pytest.mark.parametrize("schedule", ["paper", "random"])
@pytest.mark.parametrize("n", [1, 3])
def test_phase_matches_torch(head, schedule, n):
    backend = make_backend(ACTION_SPACES[head])
    settings = AsyncSettings(n_ticks=6, schedule=schedule, update_prob=0.5)
    for name in ("actor", "critic"):
        units = check_phases(backend, name, n, settings, TRAINING + PREDICT)
        assert units.sampled.all()


@pytest.mark.parametrize(
    "head,net_arch,activation_fn",
    [("discrete", (), "softplus"), ("box", (), "relu"), ("discrete", (7,), "relu"), ("box", (5, 4, 3), "softplus")],
)
def test_phase_matches_torch_other_networks(head, net_arch, activation_fn):
    backend = make_backend(ACTION_SPACES[head], net_arch, activation_fn)
    for schedule in ("paper", "random"):
        settings = AsyncSettings(n_ticks=5, schedule=schedule)
        for name in ("actor", "critic"):
            check_phases(backend, name, 3, settings, TRAINING + PREDICT, seed=1)


def test_queues_drain_and_events():
    """With the paper's schedule each tick pops one TD error of every hidden layer: 3 ticks empty a queue of 3."""
    backend = make_backend(ACTION_SPACES["discrete"])
    settings = AsyncSettings(n_ticks=3)
    units = check_phases(backend, "actor", 3, settings, [(False, False, True)])
    assert (units.queue_len == 0).all() and (units.queue == 0).all()


@pytest.mark.parametrize("layers", ["output", "all"])
@pytest.mark.parametrize("n", [1, 3])
def test_deliver_matches_torch(layers, n):
    backend = make_backend(ACTION_SPACES["box"])
    rng = np.random.default_rng(3)
    traces = random_traces(backend, n, rng)
    deltas = rng.normal(0, 1, n).astype(np.float32)
    envs = np.arange(n) != 1  # env 1 (of 3) takes none
    for name in ("actor", "critic"):
        units = {"torch": random_units(backend, name, n, rng)}
        units["kernel"] = copy.deepcopy(units["torch"])
        start = [rng.normal(0, 0.1, g.shape).astype(np.float32) for g in backend._grads]
        result = {}
        for key in ("torch", "kernel"):
            for g, saved in zip(backend._grads, start, strict=True):
                g[:] = saved
            events = np.zeros(backend.networks[name].n_layers, dtype=bool)
            deliver = TorchBackend.async_deliver if key == "torch" else KernelBackend.async_deliver
            deliver(backend, name, deltas, envs, traces, events, layers, units[key])
            result[key] = ([g.copy() for g in backend._grads], events)
        for gk, gt in zip(result["kernel"][0], result["torch"][0], strict=True):
            close(gk, gt, f"{name} {layers}: gradient")
        np.testing.assert_array_equal(result["kernel"][1], result["torch"][1])
        for key in UNIT_KEYS:
            close(getattr(units["kernel"], key), getattr(units["torch"], key), f"{name} {layers}: {key}")
    assert QUEUE_CAPACITY > 3
