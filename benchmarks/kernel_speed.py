"""The compiled kernels alone (no environment, no SB3): time per call and per sample, and the settle's
arithmetic rate against a same-process single-thread sgemm.

    python -m benchmarks.kernel_speed            # CartPole shapes: obs 4, hidden [64, 32], N = 20
    python -m benchmarks.kernel_speed --obs-dim 11 --hidden 256 256    # Hopper-v4's input, wider layers

Networks: the CartPole actor (softmax head, 2 actions, T = 2) and critic (one Gaussian unit), both
hidden [64, 32] (or ``--hidden``; the whole-step row through MAPProp is CartPole's only), softplus,
variances (0.03, 0.1), settle steps 0.5 * variance.

FLOPs of a settle, counted from the matrix products only (2 per multiply-add; activations,
transcendentals, the softmax and the element-wise updates are not counted), per sample::

    2 |W^1|                                   layer 1's potential (its input, the observation, is fixed)
  + (N + 1) * 2 * sum_{l >= 2} |W^l|          the other potentials, at the start and after each step
  + (N + 1) * 2 * sum_{l >= 2} |W^l|          the feedback products signal^l (W^l)^T, each step and the residual

The sgemm reference is ``numpy`` float32 ``A @ B`` with A (32 x 64) and B (64 x 32) (and a larger
(256 x 256)^2 one), under ``threadpoolctl`` limited to one thread (if threadpoolctl is installed;
otherwise OPENBLAS_NUM_THREADS decides). OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE, where set, pick
OpenBLAS's kernel and blocking and so move the sgemm figure; they are printed.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

import numpy as np
import torch as th

from sb3_mapprop.common import kernel
from sb3_mapprop.common.coagent import CategoricalHead, CoagentNetwork, GaussianHead

N_SETTLE = 20


def networks(obs_dim: int = 4, hidden=(64, 32)):
    th.manual_seed(0)
    actor = CoagentNetwork(obs_dim, list(hidden), CategoricalHead(2, 2.0), [0.03, 0.1], "softplus")
    critic = CoagentNetwork(obs_dim, list(hidden), GaussianHead(1, 0.1), [0.03, 0.1], "softplus")
    for net in (actor, critic):
        for b in net.biases:
            b.data.normal_(0, 0.2)
    return actor, critic


def settle_flops(k: kernel.KernelNetwork, n_steps: int) -> int:
    first = k.Ws[0].size
    rest = sum(w.size for w in k.Ws[1:])
    return 2 * first + 2 * (n_steps + 1) * 2 * rest


def timeit(fn, min_time: float = 0.3, repeats: int = 5) -> float:
    """Best-of-``repeats`` seconds per call."""
    fn()
    n = 1
    while True:
        start = time.perf_counter()
        for _ in range(n):
            fn()
        elapsed = time.perf_counter() - start
        if elapsed > min_time / repeats:
            break
        n *= 2
    best = elapsed / n
    for _ in range(repeats - 1):
        start = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - start) / n)
    return best


def one_thread():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1)


def sgemm_gflops(m: int, k: int, n: int) -> float:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((m, k), dtype=np.float32)
    b = rng.standard_normal((k, n), dtype=np.float32)
    out = np.empty((m, n), dtype=np.float32)
    with one_thread():
        t = timeit(lambda: np.matmul(a, b, out=out))
    return 2 * m * k * n / t / 1e9


class Step:
    """The kernel calls of one online env step at a given batch: sample actor and critic, settle both,
    the trace step of both, squared norms of the 12 gradients, one Adam step over the 12 parameters."""

    def __init__(self, batch: int, seed: int = 0, kmod=kernel, omod=None, obs_dim: int = 4, hidden=(64, 32)) -> None:
        import sb3_mapprop.common.optim as optim

        omod = omod or optim
        self.K, self.O = kmod, omod
        self.actor, self.critic = networks(obs_dim, hidden)
        self.ka, self.kc = kmod.KernelNetwork(self.actor), kmod.KernelNetwork(self.critic)
        self.rng = np.random.default_rng(seed)
        self.obs = self.rng.standard_normal((batch, obs_dim)).astype(np.float32)
        # the algorithm's order: W^1, b^1, W^2, b^2, ... of the actor, then of the critic
        params = [p for net in (self.actor, self.critic) for w, b in zip(net.weights, net.biases, strict=True) for p in (w, b)]
        # as MAPProp's backend allocates them: views into one buffer where this checkout does so
        grads = omod.flat_zeros_like(params) if hasattr(omod, "flat_zeros_like") else [th.zeros_like(p) for p in params]
        for p, g in zip(params, grads, strict=True):
            p.grad = g
        self.opt = omod.KernelAdam([{"params": [p], "lr": 1e-3} for p in params], eps=1e-9)
        self._flat = None
        self.grads = tuple(p.grad.numpy() for p in params)
        self.flat_grads = tuple(g.reshape(-1) for g in self.grads)  # as the algorithm passes them
        self.traces = {
            id(k): (
                tuple(np.zeros((batch, *w.shape), np.float32) for w in k.Ws),
                tuple(np.zeros((batch, *b.shape), np.float32) for b in k.bs),
            )
            for k in (self.ka, self.kc)
        }
        self.steps = [0.5 * v for v in self.actor.hidden_variances]
        self.decay = np.full(batch, 0.93, np.float32)
        self.delta = self.rng.standard_normal(batch).astype(np.float32) * 0.1
        self.ones = np.ones(batch, np.float32)
        self.n_actor = 2 * len(self.ka.Ws)

    def sample(self):
        return self.ka.sample(self.obs, self.rng), self.kc.sample(self.obs, self.rng)

    def settle(self, k, h, out):
        return k.settle(self.obs, h, out, N_SETTLE, self.steps)

    def trace(self, k, h, sig, coef, offset):
        zw, zb = self.traces[id(k)]
        n = len(k.Ws)
        self.K.trace_step(self.obs, h, k.offs, k.uoffs, sig, coef, self.decay, self.delta, zw, zb,
                          tuple(self.grads[offset + 2 * layer] for layer in range(n)),
                          tuple(self.grads[offset + 2 * layer + 1] for layer in range(n)))  # fmt: skip

    def adam(self):
        """The compiled Adam step as MAPProp takes it (checked: kept only if every new weight is finite),
        on KernelAdam's state, without the Python of KernelAdam.checked_step."""
        if hasattr(self.O, "flat_numpy"):  # flat optimizer state: one call checks and steps
            if self._flat is None:
                self._flat = self.opt._prepare()
            self.opt._compiled_step(self._flat, check=True)
            return
        if self.opt._views is None:  # an older checkout: a tuple per state key, a dry run before the step
            self.opt.step()  # builds the views (and takes one step)
        params, grads, exp_avgs, exp_avg_sqs, steps, masters, _, _ = self.opt._views
        g = self.opt.param_groups[0]
        lrs = self._lrs if hasattr(self, "_lrs") else np.array([g["lr"] for g in self.opt.param_groups for _ in g["params"]])
        self._lrs = lrs
        args = (params, grads, exp_avgs, exp_avg_sqs, steps, lrs, g["betas"][0], g["betas"][1], g["eps"], masters)
        if self.O.adam_step_finite(*args) < 0:
            self.O.adam_step(*args)

    def full(self, wrapper: bool = False):
        (ha, _, ia, _), (hc, _potc, _, vc) = self.sample()
        _, sig_a, _ = self.settle(self.ka, ha, ia)
        _, sig_c, _ = self.settle(self.kc, hc, vc)
        self.trace(self.ka, ha, sig_a, self.ones, 0)
        self.trace(self.kc, hc, sig_c, self.ones, self.n_actor)
        self.K.squared_norms(self.flat_grads)
        if wrapper:
            self.opt.checked_step() if hasattr(self.opt, "checked_step") else self.opt.step()
        else:
            self.adam()


def load_baseline(root: str):
    """``sb3_mapprop/common/kernel.py`` and ``optim.py`` (``sb3_mapprop/`` in older checkouts) of another
    checkout, imported under other names."""
    import importlib.util

    mods = []
    package = os.path.join(root, "sb3_mapprop", "common")
    if not os.path.isdir(package):  # the layout before sb3_mapprop.common
        package = os.path.join(root, "sb3_mapprop")
    for name in ("kernel", "optim"):
        spec = importlib.util.spec_from_file_location(f"baseline_{name}", os.path.join(package, f"{name}.py"))
        mod = importlib.util.module_from_spec(spec)
        # registered first: numba's cache records the module by name and imports it again when it loads
        # the compiled code (an unregistered module is cached as '<dynamic>', which a later run cannot load)
        sys.modules[spec.name] = mod  # type: ignore[union-attr]
        spec.loader.exec_module(mod)  # type: ignore[union-attr]
        mods.append(mod)
    return mods[0], mods[1]


def measure(
    batch: int, kmod, omod, min_time: float, obs_dim: int = 4, hidden=(64, 32)
) -> list[tuple[str, float, float | None]]:
    """Every row of the table for one kernel implementation: (label, seconds per call, GFLOP/s or None)."""
    s = Step(batch, kmod=kmod, omod=omod, obs_dim=obs_dim, hidden=hidden)
    cartpole = (obs_dim, tuple(hidden)) == (4, (64, 32))
    (ha, _, ia, _), (hc, _, _, vc) = s.sample()
    rows = []
    t = timeit(s.sample, min_time)
    rows.append(("sample actor + critic", t, None))
    for name, k, h, out in (("settle actor", s.ka, ha, ia), ("settle critic", s.kc, hc, vc)):
        work = h.copy()

        def run(k=k, h=h, out=out, work=work):
            work[:] = h
            s.settle(k, work, out)

        t = timeit(run, min_time)
        rows.append((f"{name} N={N_SETTLE}", t, settle_flops(k, N_SETTLE) * batch / t / 1e9))
    _, sig_a, _ = s.settle(s.ka, ha.copy(), ia)
    _, sig_c, _ = s.settle(s.kc, hc.copy(), vc)
    t = timeit(lambda: (s.trace(s.ka, ha, sig_a, s.ones, 0), s.trace(s.kc, hc, sig_c, s.ones, s.n_actor)), min_time)
    rows.append(("trace step actor + critic", t, None))
    t = timeit(lambda: kmod.squared_norms(s.flat_grads), min_time)
    rows.append(("squared norms (12 arrays)", t, None))
    saved = [w.copy() for w in (*s.ka.Ws, *s.ka.bs, *s.kc.Ws, *s.kc.bs)]
    for g in s.grads:
        g[...] = 0.0  # zero gradients: the moments decay towards denormals
    for _ in range(3000):  # let the moments decay towards denormals first
        s.adam()
    t = timeit(s.adam, min_time)
    rows.append(("Adam step kernel, checked (12 params, zero grads)", t, None))
    rng = np.random.default_rng(1)
    for g in s.grads:
        g[...] = rng.standard_normal(g.shape) * 1e-3
    t = timeit(s.adam, min_time)
    rows.append(("Adam step kernel, checked (12 params, random grads)", t, None))
    t = timeit(s.opt.checked_step if hasattr(s.opt, "checked_step") else s.opt.step, min_time)
    rows.append(("KernelAdam.checked_step (the kernel + its Python)", t, None))
    for w, v in zip((*s.ka.Ws, *s.ka.bs, *s.kc.Ws, *s.kc.bs), saved, strict=True):
        w[...] = v  # undo the random walk of the timed Adam steps (in place: the views stay)
    t = timeit(s.full, min_time)
    rows.append(("whole kernel step (sample, settle, trace, norms, checked Adam kernel)", t, None))
    t = timeit(lambda: s.full(wrapper=True), min_time)
    rows.append(("the same with KernelAdam.checked_step", t, None))
    if kmod is kernel and hasattr(kernel, "online_update") and cartpole:
        t = timeit(fused_step(batch), min_time)
        rows.append(("whole step as MAPProp takes it: sample, then update + checked Adam in one call", t, None))
    return rows


def fused_step(batch: int):
    """The online algorithm's two compiled calls per env step, through the backend (with their Python): the
    forward sample at the next observation (``sample_next``), then the learner's one call
    (``CompiledOnlineLearner.step``: the TD error, the update and the checked Adam step)."""
    from sb3_mapprop import MAPProp
    from sb3_mapprop.common.backends import KernelBackend, RatePlan
    from sb3_mapprop.common.buffers import MAPPropRolloutBuffer

    model = MAPProp("MlpPolicy", "CartPole-v1", n_settle_steps=N_SETTLE, temperature=2.0, seed=0,
                    actor_variances=[0.03, 0.1, 0.1], critic_variances=[0.03, 0.1, 0.1])  # fmt: skip
    policy, backend = model.policy, model.policy.backend
    assert isinstance(backend, KernelBackend)
    for group in policy.optimizer.param_groups:
        group["lr"] = 1e-7  # the timed steps repeat one update: keep the weights where they are
    traces = type(model.traces)({"actor": policy.actor, "critic": policy.critic}, batch)
    learner = backend.online_learner(model._online_settings, traces, RatePlan(lambda: None, True, None, lambda: 1.0))
    buf = MAPPropRolloutBuffer(
        1, model.observation_space, model.action_space, gamma=model.gamma, gae_lambda=0.0, n_envs=batch,
        actor_hidden_dim=sum(policy.actor.hidden_sizes), critic_hidden_dim=sum(policy.critic.hidden_sizes),
    )  # fmt: skip
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((batch, 4)).astype(np.float32)
    first = backend.sample(obs)
    rewards, starts, dones = np.ones(batch, np.float32), np.zeros(batch, np.float32), np.zeros(batch, bool)
    buf.add_sample(
        obs, first.actions, rewards, starts, first.values, first.log_probs, first.actor_hidden, first.critic_hidden,
        first.critic_output,
    )  # fmt: skip
    learner.step(obs, first, buf, first.values, dones)  # the first step makes the optimizer's flat state

    def run() -> None:
        backend.sample_next(obs)
        learner.step(obs, first, buf, first.values, dones)

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--min-time", type=float, default=0.3, help="rough seconds per measurement")
    parser.add_argument("--obs-dim", type=int, default=4, help="input size of both networks (Hopper-v4: 11)")
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 32], help="hidden sizes of both networks")
    parser.add_argument(
        "--baseline",
        help="another checkout's root (e.g. `git archive` of an older commit, unpacked): time its kernels too, in this "
        "process. Its rows read slow: unchanged code (sample, Adam) measured 1.4-1.7x slower this way; alternate "
        "separate runs (--rounds) to compare",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="with --baseline: measure baseline and new this many times each, alternating, and report each "
        "row's best and the range of the per-round speed-ups (the noise to read a difference against)",
    )
    args = parser.parse_args()
    th.set_num_threads(1)
    env = {k: os.environ[k] for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OPENBLAS_NUM_THREADS") if k in os.environ}
    print(f"numpy {np.__version__}, torch {th.__version__}, env {env or '{}'}; best of 5, us = microseconds")
    g_small, g_large = sgemm_gflops(32, 64, 32), sgemm_gflops(256, 256, 256)
    print(f"sgemm, 1 thread: (32x64)@(64x32) {g_small:.1f} GFLOP/s, (256x256)@(256x256) {g_large:.1f} GFLOP/s")
    print(f"networks: obs {args.obs_dim}, hidden {args.hidden}, N = {N_SETTLE}")
    steppers = {"new": (kernel, None)}
    if args.baseline:
        steppers = {"baseline": load_baseline(args.baseline), "new": (kernel, None)}
        print(
            f"baseline: sb3_mapprop/common/kernel.py and optim.py of {args.baseline}, "
            "timed in this process (batch by batch, baseline first)"
        )
    print()
    if args.baseline:
        print(
            "| batch | call | baseline us per call | new us per call | new us per sample | new GFLOP/s | speed-up "
            "| per-round range |"
        )
        print("|---|---|---|---|---|---|---|---|")
    else:
        print("| batch | call | us per call | us per sample | GFLOP/s |")
        print("|---|---|---|---|---|")
    for batch in args.batches:
        rounds = [
            {
                name: measure(batch, kmod, omod, args.min_time, args.obs_dim, args.hidden)
                for name, (kmod, omod) in steppers.items()
            }
            for _ in range(args.rounds if args.baseline else 1)
        ]
        results = {  # each row's best round (a row: label, seconds, GFLOP/s)
            name: [min(rows, key=lambda row: row[1]) for rows in zip(*(r[name] for r in rounds), strict=True)]
            for name in steppers
        }
        for i, (label, t, gf) in enumerate(results["new"]):
            per = "" if "Adam" in label or "norms" in label else f"{t / batch * 1e6:.1f}"
            gfs = "" if gf is None else f"{gf:.1f}"
            if args.baseline:
                # the whole step as MAPProp takes it is timed for this checkout only (it goes through the backend)
                base_rows = results["baseline"]
                tb = base_rows[i][1] if i < len(base_rows) else None
                before, ratio, spread = ("", "", "") if tb is None else (f"{tb * 1e6:.1f}", f"{tb / t:.2f}x", "")
                if tb is not None and len(rounds) > 1:
                    each = [r["baseline"][i][1] / r["new"][i][1] for r in rounds]
                    spread = f"{min(each):.2f}-{max(each):.2f}x"
                print(f"| {batch} | {label} | {before} | {t * 1e6:.1f} | {per} | {gfs} | {ratio} | {spread} |", flush=True)
            else:
                print(f"| {batch} | {label} | {t * 1e6:.1f} | {per} | {gfs} |", flush=True)
    print()
    print(
        f"settle FLOPs per sample (the actor, obs {args.obs_dim}, hidden {args.hidden}, N={N_SETTLE}): "
        f"{settle_flops(kernel.KernelNetwork(networks(args.obs_dim, args.hidden)[0]), N_SETTLE)}"
    )


if __name__ == "__main__":
    main()
