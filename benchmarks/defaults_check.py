"""Library defaults, no tuning: ``MAPProp("MlpPolicy", env)`` against ``A2C("MlpPolicy", env)`` and
``PPO("MlpPolicy", env)`` with nothing set, on tasks MAPProp's settings were not made for (Pendulum-v1,
MountainCar-v0) beside CartPole-v1 and Acrobot-v1, at the same budget of env steps.

Per run: the paper's metric (mean return over all training episodes), the mean of the last 20
training episodes, and SB3's ``evaluate_policy`` over 10 episodes after training. One file per run
in ``--results``, finished runs skipped when started again.

    python -m benchmarks.defaults_check --steps 100000 --seeds 0 1 2
    python -m benchmarks.defaults_check --report
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

from benchmarks.common import write_json_atomic

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "defaults_check"
TASKS = ("CartPole-v1", "Acrobot-v1", "Pendulum-v1", "MountainCar-v0")
ALGOS = ("mapprop", "a2c", "ppo")


def run_one(job: tuple) -> str:
    task, algo, seed, steps, results = job
    import torch as th
    from stable_baselines3 import A2C, PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    from sb3_mapprop import MAPProp

    th.set_num_threads(1)
    path = Path(results) / task / f"{algo}_seed{seed}.json"
    cls = {"mapprop": MAPProp, "a2c": A2C, "ppo": PPO}[algo]
    env = make_vec_env(task, n_envs=1, seed=seed)
    start = time.time()
    model = cls("MlpPolicy", env, seed=seed, device="cpu")
    model.learn(steps)
    wall = time.time() - start
    monitor = env.envs[0]
    returns = [float(r) for r in monitor.get_episode_rewards()]  # type: ignore[attr-defined]
    eval_mean, eval_std = evaluate_policy(model, make_vec_env(task, n_envs=1, seed=seed + 10_000), n_eval_episodes=10)
    write_json_atomic(
        path,
        dict(task=task, algo=algo, seed=seed, steps=steps, returns=returns, wall_s=wall, eval_mean=float(eval_mean),
             eval_std=float(eval_std), complete=True),
    )  # fmt: skip
    return (
        f"{task} {algo} seed {seed}: mean return {np.mean(returns):.1f} over {len(returns)} episodes, "
        f"eval {eval_mean:.1f}, {wall:.0f} s"
    )


def report(results: Path) -> str:
    lines = [
        "| task | algorithm | runs | mean return over training, mean (std) | last 20 episodes "
        "| evaluation (10 episodes) | wall s |",
        "|---|---|---|---|---|---|---|",
    ]
    for task in TASKS:
        for algo in ALGOS:
            runs = [json.loads(p.read_text()) for p in sorted((results / task).glob(f"{algo}_seed*.json"))]
            if not runs:
                continue
            metric = [np.mean(r["returns"]) if r["returns"] else np.nan for r in runs]
            last = [np.mean(r["returns"][-20:]) if r["returns"] else np.nan for r in runs]
            evals = [r["eval_mean"] for r in runs]
            lines.append(
                f"| {task} | {algo} | {len(runs)} | {np.mean(metric):.1f} ({np.std(metric):.1f}) | {np.mean(last):.1f} | "
                f"{np.mean(evals):.1f} ({np.std(evals):.1f}) | {np.mean([r['wall_s'] for r in runs]):.0f} |"
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    if args.report:
        print(report(args.results))
        return
    jobs = [
        (task, algo, seed, args.steps, str(args.results))
        for seed in args.seeds
        for task in args.tasks
        for algo in args.algos
        if not (args.results / task / f"{algo}_seed{seed}.json").exists()
    ]
    print(f"{len(jobs)} runs to do", flush=True)
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        for line in pool.imap_unordered(run_one, jobs):
            print(line, flush=True)
    print(report(args.results))


if __name__ == "__main__":
    main()
