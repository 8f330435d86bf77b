"""The paper's single-step experiments (Fig. 1): multiplexer and scalar regression.

Multiplexer (k = 5, batch 128), Algorithm 1 with G = reward:
  map        MAP propagation, N = 20
  reinforce  REINFORCE on every unit (N = 0)
  backprop   hidden units trained through the re-parameterisation trick, output by REINFORCE
Scalar regression (batch 128):
  map_eq16   MAP propagation with eq. 16 (MAPPropRegressor, the critic's rule)
  map_rl     MAP propagation with the reward -(A - A*)^2 as RL signal
  backprop   the same stochastic network, L2 loss by backprop through the re-parameterised units

    python -m benchmarks.single_step --task multiplexer --samples 2000000 --seeds 0 1 2
    python -m benchmarks.single_step --task regression --samples 1000000 --seeds 0 1 2
    python -m benchmarks.single_step --report
    python -m benchmarks.single_step --task regression --settings table2 --samples 1000000 --log-every 250 \
        --results benchmarks/results/single_step/table2
    python -m benchmarks.single_step --settings table2 --settle-check 0.05 0.04 0.03 0.025
    python -m benchmarks.single_step --variance 0 256000 1024000   # the update against the true gradient
    python -m benchmarks.single_step --theorem2                     # Theorem 2's action chain
Results go to benchmarks/results/single_step/ (one file per run, kept and skipped on rerun).

``--variance``: a MAP training run on the multiplexer paused at the given sample counts; at each, every
estimator's (N = 0, 1, 5, 20) mean update against the true gradient (backprop through the
re-parameterised network, exact over the two actions) and its per-sample variance.

``--theorem2``: on a tiny network (2 inputs, 4 hidden Gaussian units, a softmax over 3 actions) and two
fixed states, the total-variation distance to the feed-forward sampler's ``P(A | S)`` of: the exact
chain of eq. 10 (``H`` drawn from ``Pr(H | S, A = a)`` by importance resampling of forward samples, then
``A ~ pi_L(H)``), which by Theorem 2 matches it up to sampling error; the MAP chain of eq. 11 as
Algorithm 3's units run it (one output sample per tick); the actions ``predict`` returns at the state
with its state carried; and the mean-field policy (hidden units at their means), for scale.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces

from benchmarks.common import write_json_atomic
from sb3_mapprop.async_mapprop.state import UnitState
from sb3_mapprop.common.coagent import AsyncSettings, CategoricalHead, CoagentNetwork, GaussianHead, weight_gradients
from sb3_mapprop.common.defaults import ADAM_EPS, settle_step_sizes
from sb3_mapprop import AsyncMAPPropPolicy
from sb3_mapprop.envs import MultiplexerEnv, ScalarRegressionEnv
from sb3_mapprop.common.kernel import KernelNetwork
from sb3_mapprop.common.optim import KernelAdam
from sb3_mapprop.diagnostics import compare, map_updates, true_gradient_discrete
from sb3_mapprop.regression import MAPPropRegressor

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "single_step"
BATCH = 128
# the reference code's settings (NOTES.md)
MUX = dict(variances=[0.3, 1.0, 1.0], lrs=[4e-2, 4e-5, 4e-6], temperature=1.0)
REG = dict(variances=[0.0075, 0.025, 0.025], lrs=[6e-2, 6e-5, 6e-6])
# the regression's settings: the reference code's (batch 128, alpha_h = 0.5 sigma^2) or the paper's Table 2
# (batch 16, alpha_h = 5e-2 = sigma^2 on both hidden layers); backprop keeps its one Adam rate
REG_SETTINGS = {
    "reference": dict(batch=BATCH, variances=REG["variances"], lrs=REG["lrs"], step_sizes=None),
    "table2": dict(batch=16, variances=[5e-2, 5e-2, 5e-2], lrs=[5e-2, 5e-6, 5e-8], step_sizes=[5e-2, 5e-2]),
    # Table 2 with alpha_h = 0.5 sigma^2 (the appendix's RL rule and the reference code's), where settling
    # converges; then one more setting changed
    "table2_half_step": dict(batch=16, variances=[5e-2] * 3, lrs=[5e-2, 5e-6, 5e-8], step_sizes=[2.5e-2, 2.5e-2]),
    "table2_half_step_batch128": dict(batch=128, variances=[5e-2] * 3, lrs=[5e-2, 5e-6, 5e-8], step_sizes=[2.5e-2, 2.5e-2]),
    "table2_half_step_upper_lrs_x100": dict(
        batch=16, variances=[5e-2] * 3, lrs=[5e-2, 5e-4, 5e-6], step_sizes=[2.5e-2, 2.5e-2]
    ),
    "table2_half_step_lr1_5e-3": dict(batch=16, variances=[5e-2] * 3, lrs=[5e-3, 5e-6, 5e-8], step_sizes=[2.5e-2, 2.5e-2]),
}
BACKPROP_LR = 1e-3  # one Adam rate for every layer (not tuned)
METHODS = {"multiplexer": ["map", "reinforce", "backprop"], "regression": ["map_eq16", "map_rl", "backprop"]}


def multiplexer_batch(env: MultiplexerEnv, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    obs = rng.choice(np.array([-1.0, 1.0], dtype=np.float32), size=(BATCH, env.observation_space.shape[0]))
    answers = np.array([env.answer(o) for o in obs])
    return obs, answers


def make_optimizer(net: CoagentNetwork, lrs: list[float]) -> KernelAdam:
    groups = [{"params": [w, b], "lr": lr} for w, b, lr in zip(net.weights, net.biases, lrs, strict=True)]
    for p in net.parameters():
        p.grad = th.zeros_like(p)
    return KernelAdam(groups, eps=ADAM_EPS)


def reparam_forward(net: CoagentNetwork, x: th.Tensor) -> th.Tensor:
    """Output potential with every hidden unit ``g(pot) + sigma * eps`` differentiable in the weights."""
    h = x
    for layer, variance in enumerate(net.hidden_variances):
        mean = th.nn.functional.softplus(net.potential(layer, h))
        h = mean + variance**0.5 * th.randn_like(mean)
    return net.potential(net.n_layers - 1, h)


def run_multiplexer(method: str, seed: int, samples: int, log_every: int, hook=None, hook_at=()) -> dict:
    """Train on the multiplexer; ``hook(net, samples_seen)`` is called before the batches listed in ``hook_at``."""
    th.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = MultiplexerEnv(5)
    net = CoagentNetwork(37, [64, 32], CategoricalHead(2, MUX["temperature"]), MUX["variances"][:2])
    n_steps = 0 if method == "reinforce" else 20
    steps = settle_step_sizes(MUX["variances"][:2])
    if method == "backprop":
        for p in net.parameters():
            p.grad = None
        optimizer: th.optim.Optimizer = th.optim.Adam(net.parameters(), lr=BACKPROP_LR)
    else:
        optimizer = make_optimizer(net, MUX["lrs"])
        kernel = KernelNetwork(net)
    curve, window = [], []
    for batch in range(samples // BATCH):
        if hook is not None and batch * BATCH in hook_at:
            hook(net, batch * BATCH)
        obs, answers = multiplexer_batch(env, rng)
        if method == "backprop":
            potential = reparam_forward(net, th.from_numpy(obs))
            with th.no_grad():
                actions = net.head.sample(potential)
            reward = th.from_numpy((actions.numpy() == answers) * 2.0 - 1.0).float()
            loss = -(reward * net.head.log_prob(potential, actions)).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        else:
            h, _, actions, _ = kernel.sample(obs, rng)
            reward = th.from_numpy((actions == answers) * 2.0 - 1.0).float()
            _, sig, _ = kernel.settle(obs, h, actions, n_steps, steps)
            hiddens = [th.from_numpy(a.copy()) for a in kernel.split(h)]
            signals = [th.from_numpy(sig[:, i:j].copy()) for i, j in itertools.pairwise(kernel.uoffs)]
            updates = weight_gradients(net.layer_inputs(th.from_numpy(obs), hiddens), signals, reward)
            with th.no_grad():
                for (dw, db), w, b in zip(updates, net.weights, net.biases, strict=True):
                    w.grad.copy_(-dw)  # type: ignore[union-attr]
                    b.grad.copy_(-db)  # type: ignore[union-attr]
            optimizer.step()
        window.append(float(reward.mean()))
        if (batch + 1) % log_every == 0:
            curve.append(((batch + 1) * BATCH, float(np.mean(window))))
            window = []
    return {"curve": curve}


def run_regression(method: str, seed: int, samples: int, log_every: int, settings: str = "reference") -> dict:
    cfg = REG_SETTINGS[settings]
    batch_size, variances = cfg["batch"], cfg["variances"]
    env = ScalarRegressionEnv(8, 16, target_seed=0)
    rng = np.random.default_rng(seed)
    X_test = rng.standard_normal((4096, 8)).astype(np.float32)
    y_test = env.target(X_test)
    if method == "backprop":
        th.manual_seed(seed)
        net = CoagentNetwork(8, [64, 32], GaussianHead(1, variances[2]), variances[:2])
        optimizer = th.optim.Adam(net.parameters(), lr=BACKPROP_LR)
    else:
        signal = "eq16" if method == "map_eq16" else "reward"
        reg = MAPPropRegressor(8, (64, 32), variances, cfg["lrs"], 20, signal=signal, seed=seed)
        if cfg["step_sizes"] is not None:
            reg.step_sizes = list(cfg["step_sizes"])
    curve, residuals = [], []
    for batch in range(samples // batch_size):
        X = rng.standard_normal((batch_size, 8)).astype(np.float32)
        y = env.target(X).astype(np.float32)
        if method == "backprop":
            loss = ((reparam_forward(net, th.from_numpy(X))[:, 0] - th.from_numpy(y)) ** 2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        else:
            reg.fit_batch(X, y)
        if (batch + 1) % log_every == 0:
            if method == "backprop":
                with th.no_grad():
                    _, pred, _ = net.sample(th.from_numpy(X_test), deterministic=True)
                pred = pred[:, 0].numpy()
            else:
                pred = reg.predict(X_test)
                residuals.append(((batch + 1) * batch_size, *settle_residuals(reg, X_test[:256])))
            curve.append(((batch + 1) * batch_size, float(np.mean((pred - y_test) ** 2))))
    out = {"curve": curve, "target_variance": float(np.var(y_test)), "settings": settings, "batch": batch_size}
    if residuals:
        out["settle_residual"] = residuals  # (samples, mean |grad_H| after N steps, before settling)
    return out


@th.no_grad()
def settle_residuals(reg: MAPPropRegressor, X: np.ndarray) -> tuple[float, float]:
    """Mean norm of grad_H log Pr(H | S, A) after the regressor's N settling steps and before any, on a
    forward sample of ``X`` (output clamped to its sample): whether settling converges."""
    x = th.from_numpy(X)
    hiddens, output, _ = reg.net.sample(x)
    after = reg.net.settle(x, hiddens, output[:, 0], reg.n_settle_steps, reg.step_sizes).residual
    before = reg.net.settle(x, hiddens, output[:, 0], 0, reg.step_sizes).residual
    return float(after.mean()), float(before.mean())


def settle_check(settings: str, seeds: list[int], step_sizes: list[float]) -> str:
    """At initialisation, mean |grad_H log Pr(H | S, A)| before settling and after N = 20 steps, for
    each settling step size alpha_h (the same on both hidden layers), with ``settings``' other values."""
    cfg = REG_SETTINGS[settings]
    X = np.random.default_rng(0).standard_normal((256, 8)).astype(np.float32)
    lines = [f"| alpha_h | {' | '.join(f'seed {s}: after / before' for s in seeds)} |", "|---" * (len(seeds) + 1) + "|"]
    for alpha in step_sizes:
        cells = []
        for seed in seeds:
            reg = MAPPropRegressor(8, (64, 32), cfg["variances"], cfg["lrs"], 20, seed=seed)
            reg.step_sizes = [alpha, alpha]
            after, before = settle_residuals(reg, X)
            cells.append(f"{after:.3g} / {before:.3g}")
        lines.append(f"| {alpha:g} | {' | '.join(cells)} |")
    return "\n".join(lines)


def report(figures: Path, results: Path = RESULTS) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures.mkdir(parents=True, exist_ok=True)
    for task, methods in METHODS.items():
        fig, ax = plt.subplots(figsize=(6, 4))
        for method in methods:
            runs = [json.loads(p.read_text()) for p in sorted(results.glob(f"{task}_{method}_seed*.json"))]
            if not runs:
                continue
            n = min(len(r["curve"]) for r in runs)
            x = np.array([c[0] for c in runs[0]["curve"][:n]])
            y = np.array([[c[1] for c in r["curve"][:n]] for r in runs])
            ax.plot(x, y.mean(0), label=f"{method} ({len(runs)} runs)")
            ax.fill_between(x, y.mean(0) - y.std(0), y.mean(0) + y.std(0), alpha=0.2)
        if not ax.lines:  # no runs of this task in the folder
            plt.close(fig)
            continue
        ax.set_xlabel("training samples")
        ax.set_ylabel("mean reward" if task == "multiplexer" else "test MSE")
        if task == "regression":
            ax.set_yscale("log")
        ax.set_title(task)
        ax.legend()
        fig.tight_layout()
        name = task if results == RESULTS else results.name if results.name.startswith(task) else f"{task}_{results.name}"
        fig.savefig(figures / f"single_step_{name}.png", dpi=100)
        plt.close(fig)
    from benchmarks.docs_tables import single_step_table

    return "\n".join(single_step_table({results.name: results}))


# ------------------------------------------------------------------ the update against the true gradient
VARIANCE_NS = (0, 1, 5, 20)


def variance_at(net, n_states: int, repeats: int, n_draws: int, seed: int) -> dict:
    env = MultiplexerEnv(5)
    rng = np.random.default_rng(1000 + seed)
    states = np.concatenate([multiplexer_batch(env, rng)[0] for _ in range(n_states // 128)])
    answers = th.tensor([env.answer(s) for s in states])
    rewards = th.stack([(answers == a).float() * 2 - 1 for a in (0, 1)], dim=1)  # R(s, a), (states, 2)
    states_t = th.from_numpy(states)
    true = true_gradient_discrete(net, states_t, rewards, n_draws=n_draws)
    obs = states_t.repeat(repeats, 1)
    table = rewards.repeat(repeats, 1)
    signal = lambda actions: table.gather(1, actions.long().reshape(-1, 1)).squeeze(1)  # noqa: E731
    out = {}
    for n in VARIANCE_NS:
        stats = compare(map_updates(net, obs, signal, n), true)
        out[str(n)] = dict(cosine=stats.cosine, layer_cosines=stats.layer_cosines, variance=stats.variance)
        layers = np.round(stats.layer_cosines, 3)
        print(f"  N={n:2d} cosine {stats.cosine:.3f} layers {layers} variance {stats.variance:.3g}", flush=True)
    return out


def variance_run(seed: int, points: list[int], n_states: int = 256, repeats: int = 32, n_draws: int = 512) -> dict:
    results: dict[str, dict] = {}

    def hook(net, samples_seen):
        print(f"after {samples_seen} training samples:", flush=True)
        results[str(samples_seen)] = variance_at(net, n_states, repeats, n_draws, seed)

    run_multiplexer("map", seed, max(points) + BATCH, 10**9, hook=hook, hook_at=set(points))
    args = dict(seed=seed, points=sorted(points), states=n_states, repeats=repeats, draws=n_draws)
    return {"args": args, "points": results}


# ------------------------------------------------------------------------------------------ Theorem 2
N_ACTIONS = 3
STATES = (np.array([0.5, -1.0], dtype=np.float32), np.array([1.0, 1.0], dtype=np.float32))
HIDDEN_VARIANCE = 1.0


def tiny_policy(seed: int = 0, use_fast_kernel: bool = True) -> AsyncMAPPropPolicy:
    """The test network: weights and noise large enough that the hidden units' noise changes the action's
    distribution (the mean-field policy is 0.1-0.2 away in total variation)."""
    th.manual_seed(seed)
    policy = AsyncMAPPropPolicy(
        spaces.Box(-2.0, 2.0, (2,), np.float32),
        spaces.Discrete(N_ACTIONS),
        lambda _: 1e-3,
        net_arch=[4],
        actor_variances=[HIDDEN_VARIANCE, 1.0],
        temperature=1.0,
        use_fast_kernel=use_fast_kernel,
        async_settings=AsyncSettings(n_ticks=20),
    )
    generator = th.Generator().manual_seed(seed)
    with th.no_grad():
        policy.actor.weights[0].copy_(th.randn(policy.actor.weights[0].shape, generator=generator))
        policy.actor.biases[0].copy_(0.5 * th.randn(policy.actor.biases[0].shape, generator=generator))
        policy.actor.weights[1].copy_(1.5 * th.randn(policy.actor.weights[1].shape, generator=generator))
    return policy


def total_variation(p: np.ndarray, q: np.ndarray) -> float:
    return 0.5 * float(np.abs(p - q).sum())


def histogram(actions: np.ndarray) -> np.ndarray:
    return np.bincount(actions, minlength=N_ACTIONS) / len(actions)


def forward_probs(policy: AsyncMAPPropPolicy, state: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``pi_L(h_i, .)`` for ``n`` forward samples ``h_i ~ Pr(H | S)``, ``(n, actions)``."""
    th.manual_seed(seed)
    net = policy.actor
    with th.no_grad():
        _, _, potential = net.sample(th.as_tensor(np.tile(state, (n, 1))))
        return net.head.probs(potential).double().numpy()  # type: ignore[attr-defined]


def feedforward_distribution(policy: AsyncMAPPropPolicy, state: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``P(A | S)`` from ``n`` forward samples of the whole network (hidden units and action)."""
    th.manual_seed(seed)
    with th.no_grad():
        _, actions, _ = policy.actor.sample(th.as_tensor(np.tile(state, (n, 1))))
    return histogram(actions.numpy())


def mean_field_distribution(policy: AsyncMAPPropPolicy, state: np.ndarray) -> np.ndarray:
    """The softmax at the hidden units' means (no hidden noise): not ``P(A | S)``."""
    net = policy.actor
    with th.no_grad():
        _, _, potential = net.sample(th.as_tensor(state[None]), deterministic=True)
        return net.head.probs(potential)[0].double().numpy()  # type: ignore[attr-defined]


def exact_chain(
    policy: AsyncMAPPropPolicy, state: np.ndarray, n_steps: int, pool: int, seed: int, burn_in: int = 500
) -> np.ndarray:
    """The chain of eq. 10, ``E[pi_L(H, a') | S, A = a]`` by importance resampling; its histogram after burn-in."""
    probs = forward_probs(policy, state, pool, seed)
    rng = np.random.default_rng(seed)
    # Pr(H = h_i | S, A = a) over the pool is proportional to pi_L(h_i, a)
    cumulative = np.cumsum(probs, axis=0)
    cumulative /= cumulative[-1]
    action, visits = 0, []
    for step in range(n_steps + burn_in):
        i = int(np.searchsorted(cumulative[:, action], rng.random()))
        action = int(np.searchsorted(np.cumsum(probs[i]), rng.random() * probs[i].sum()))
        action = min(action, N_ACTIONS - 1)
        if step >= burn_in:
            visits.append(action)
    return histogram(np.array(visits))


def map_chain_ticks(policy: AsyncMAPPropPolicy, state: np.ndarray, n_ticks: int, seed: int, burn_in: int = 200) -> np.ndarray:
    """Algorithm 3's sampled phase run for ``n_ticks`` ticks at one state (eq. 11's chain): the histogram
    of the output's samples, one per tick, after burn-in."""
    rng = np.random.default_rng(seed)
    units = UnitState.zeros(policy.actor, 1)
    one_tick = AsyncSettings(n_ticks=1)
    events = np.zeros(policy.actor.n_layers, dtype=bool)
    steps = list(policy.async_step_sizes or [])
    x = state[None].astype(np.float32)
    visits = []
    for tick in range(n_ticks + burn_in):
        policy.backend.async_phase("actor", x, units, one_tick, steps, False, 0.0, None, events, rng=rng)
        if tick >= burn_in:
            visits.append(int(units.output[0, 0]))
    return histogram(np.array(visits))


def acting_distribution(
    policy: AsyncMAPPropPolicy, state: np.ndarray, n_calls: int, seed: int, burn_in: int = 20
) -> np.ndarray:
    """The actions ``predict`` returns when called again and again at one state, its state carried."""
    th.manual_seed(seed)
    hidden = None
    visits = []
    for call in range(n_calls + burn_in):
        action, hidden = policy.predict(state, hidden)
        if call >= burn_in:
            visits.append(int(action))
    return histogram(np.array(visits))


def theorem2_rows(
    n_forward: int = 400_000, n_chain: int = 40_000, pool: int = 100_000, n_ticks: int = 40_000, n_calls: int = 4_000
) -> list[dict[str, float]]:
    """Total-variation distances to ``P(A | S)`` for every state (see the module docstring)."""
    policy = tiny_policy()
    rows = []
    for index, state in enumerate(STATES):
        target = feedforward_distribution(policy, state, n_forward, seed=100 + index)
        rows.append(
            dict(
                state=index,
                p=target.round(4).tolist(),  # type: ignore[dict-item]
                exact_chain=total_variation(exact_chain(policy, state, n_chain, pool, seed=200 + index), target),
                map_chain=total_variation(map_chain_ticks(policy, state, n_ticks, seed=300 + index), target),
                acting=total_variation(acting_distribution(policy, state, n_calls, seed=400 + index), target),
                mean_field=total_variation(mean_field_distribution(policy, state), target),
            )
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", choices=list(METHODS), default="multiplexer")
    parser.add_argument("--methods", nargs="+", default=None)
    parser.add_argument("--samples", type=int, default=2_000_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--log-every", type=int, default=50, help="batches per curve point")
    parser.add_argument(
        "--settings",
        choices=list(REG_SETTINGS),
        default="reference",
        help="regression only: the reference code's settings (batch 128) or the paper's Table 2 (batch 16)",
    )
    parser.add_argument("--report", action="store_true")
    parser.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument(
        "--settle-check",
        type=float,
        nargs="+",
        default=None,
        metavar="ALPHA_H",
        help="regression: print the settling residual at initialisation for these alpha_h and exit",
    )
    parser.add_argument("--variance", type=int, nargs="+", metavar="SAMPLES", help="the variance check at these points")
    parser.add_argument("--theorem2", action="store_true", help="print Theorem 2's table and exit")
    args = parser.parse_args()
    if args.theorem2:
        print("| state | P(A given S), forward samples | exact chain (eq. 10) | MAP chain (eq. 11), per tick "
              "| predict, state carried | mean-field policy |\n|---|---|---|---|---|---|")  # fmt: skip
        for row in theorem2_rows():
            cells = [row["state"], row["p"], *(f"{row[k]:.4f}" for k in ("exact_chain", "map_chain", "acting", "mean_field"))]
            print("| " + " | ".join(map(str, cells)) + " |")
        return
    if args.variance:
        th.set_num_threads(1)
        seed = args.seeds[0]
        write_json_atomic(args.results / f"variance_seed{seed}.json", variance_run(seed, args.variance))
        return
    if args.settle_check:
        print(settle_check(args.settings, args.seeds, args.settle_check))
        return
    if args.report:
        print(report(args.figures, args.results))
        return
    th.set_num_threads(1)
    for seed in args.seeds:
        for method in args.methods or METHODS[args.task]:
            path = args.results / f"{args.task}_{method}_seed{seed}.json"
            if path.exists():
                continue
            start = time.time()
            if args.task == "multiplexer":
                result = run_multiplexer(method, seed, args.samples, args.log_every)
            else:
                result = run_regression(method, seed, args.samples, args.log_every, args.settings)
            result.update(task=args.task, method=method, seed=seed, samples=args.samples, wall_s=time.time() - start)
            write_json_atomic(path, result)
            final = result["curve"][-1][1]
            print(f"{args.task} {method} seed {seed}: final {final:.4f} in {result['wall_s']:.0f}s", flush=True)


if __name__ == "__main__":
    main()
