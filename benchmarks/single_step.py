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
        --results benchmarks/results/single_step_table2
    python -m benchmarks.single_step --settings table2 --settle-check 0.05 0.04 0.03 0.025
Results go to benchmarks/results/single_step/ (one file per run, kept and skipped on rerun).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch as th

from benchmarks.common import write_json_atomic
from sb3_mapprop.common.coagent import CategoricalHead, CoagentNetwork, GaussianHead, weight_gradients
from sb3_mapprop.common.defaults import ADAM_EPS, settle_step_sizes
from sb3_mapprop.envs import MultiplexerEnv, ScalarRegressionEnv
from sb3_mapprop.common.kernel import KernelNetwork
from sb3_mapprop.common.optim import KernelAdam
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

    lines = ["| task | method | runs | samples | final value, mean (std) |", "|---|---|---|---|---|"]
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
            final = y[:, -1]
            lines.append(f"| {task} | {method} | {len(runs)} | {x[-1]} | {final.mean():.4f} ({final.std():.4f}) |")
            ax.plot(x, y.mean(0), label=f"{method} ({len(runs)} runs)")
            ax.fill_between(x, y.mean(0) - y.std(0), y.mean(0) + y.std(0), alpha=0.2)
        ax.set_xlabel("training samples")
        ax.set_ylabel("mean reward" if task == "multiplexer" else "test MSE")
        if task == "regression":
            ax.set_yscale("log")
        ax.set_title(task)
        ax.legend()
        fig.tight_layout()
        fig.savefig(figures / f"single_step_{task}{'' if results == RESULTS else '_' + results.name}.png", dpi=100)
        plt.close(fig)
    return "\n".join(lines)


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
    args = parser.parse_args()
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
