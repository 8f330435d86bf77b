"""Environment steps per second of MAPProp against SB3's A2C and PPO (same envs, n_steps and hidden
sizes [64, 32], N = 20), every pair timed in the same process, alternating, repeated: the figure to read is
the ratio. The table is printed and written to ``benchmarks/results/speed/<env>.json``.

    python -m benchmarks.speed                          # CartPole-v1
    python -m benchmarks.speed --n-steps-online 64      # also online MAPProp in rollouts of 64 steps
    python -m benchmarks.speed --cold-start --algos mapprop async   # the first learn on a new install
    python -m benchmarks.speed --env Hopper-v4 --zoo mapprop_hopper ppo a2c   # variants with their zoo settings

``--cold-start``: the first ``learn`` in a process whose numba cache is empty (what a new install pays
once), then in a second process loading that cache, and the compiled functions the time goes to (their
own compile time, callees excluded); written to ``benchmarks/results/compile_time/<env>.json``.

Online, ``n_steps`` only sets the rollout length (every step is learned from as it is taken), so the
``--n-steps-online`` rows are the same algorithm as n_steps 1, paying SB3's per-rollout cost once per
rollout; they are compared with the baselines at n_steps 1.
    python -m benchmarks.kernel_speed          # the kernels alone, GFLOP/s against sgemm
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.common import host, write_json_atomic
from sb3_mapprop import AsyncMAPProp, MAPProp

RESULTS = Path(__file__).resolve().parent / "results"
BASELINES = {"a2c": A2C, "ppo": PPO}

TORCH = {"use_fast_kernel": False}
CASES = [
    # (label, n_envs, MAPProp n_steps, the baselines' n_steps, algorithm, its kwargs)
    ("1 env, n_steps 1, MAPProp online", 1, 1, 1, MAPProp, {}),
    ("8 envs, n_steps 5, MAPProp online", 8, 5, 5, MAPProp, {}),
    ("1 env, n_steps 1, MAPProp online, torch backend", 1, 1, 1, MAPProp, {"policy_kwargs": TORCH}),
    ("1 env, n_steps 1, AsyncMAPProp (Algorithm 3)", 1, 1, 1, AsyncMAPProp, {}),
]


def online_cases(n_steps_online: list[int]) -> list[tuple]:
    """1 env, online MAPProp with rollouts of n steps (the same algorithm as n_steps 1) against the baselines at n_steps 1."""
    return [(f"1 env, MAPProp online n_steps {n} vs n_steps 1", 1, n, 1, MAPProp, {}) for n in n_steps_online]


def steps_per_second(model, steps: int) -> float:
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def alternating_rates(
    models: dict, units: dict[str, int], warm_ups: dict[str, int], probes: dict[str, int], seconds: float, repeats: int
) -> dict[str, list[float]]:
    """Steps/s of each model, timed in turn ``repeats`` times after a warm-up (and the kernels' compilation) of
    ``warm_ups`` steps: each measurement is ``probes`` steps to size it, then about ``seconds`` of whole ``units``
    (learn() runs whole rollouts)."""
    rates: dict[str, list[float]] = {name: [] for name in models}
    for name, model in models.items():
        model.learn(warm_ups[name])
    for _ in range(repeats):
        for name, model in models.items():
            probe = steps_per_second(model, probes[name])
            unit = units[name]
            rates[name].append(steps_per_second(model, max(unit, int(probe * seconds) // unit * unit)))
    return rates


def summary(rates: dict[str, list[float]], first: str, others: list[str]) -> dict:
    """Each model's median steps/s, and per other model the median and range of ``first``'s per-repeat ratio to it."""
    row: dict = {f"{k}_steps_per_s": float(np.median(v)) for k, v in rates.items()}
    for name in others:
        ratio = np.array(rates[first]) / np.array(rates[name])
        row[f"ratio_{name}"], row[f"ratio_{name}_range"] = float(np.median(ratio)), [float(ratio.min()), float(ratio.max())]
    return row


def versus_baselines(env_id: str, seconds: float, repeats: int, n_steps_online: list[int]) -> list[dict]:
    rows = []
    print("| case | MAPProp steps/s | A2C steps/s | PPO steps/s | MAPProp / A2C | MAPProp / PPO |")
    print("|---|---|---|---|---|---|")
    for label, n_envs, n_steps, peer_steps, algo, kwargs in CASES + online_cases(n_steps_online):
        models = {"mapprop": algo("MlpPolicy", make_vec_env(env_id, n_envs=n_envs, seed=0), n_steps=n_steps, seed=0,
                                     n_settle_steps=20, **kwargs)}  # fmt: skip
        for name, cls in BASELINES.items():  # PPO's minibatch: one per rollout, as A2C
            extra = {"batch_size": n_envs * peer_steps, "n_epochs": 1, "normalize_advantage": False} if cls is PPO else {}
            models[name] = cls("MlpPolicy", make_vec_env(env_id, n_envs=n_envs, seed=0), n_steps=peer_steps, seed=0,
                               device="cpu", policy_kwargs={"net_arch": [64, 32]}, **extra)  # fmt: skip
        unit = n_envs * math.lcm(n_steps, peer_steps)  # learn() runs whole rollouts of each
        chunk = unit * max(1, 20 * n_envs * peer_steps // unit)
        rates = alternating_rates(models, {name: unit for name in models}, {name: chunk for name in models},
                                  {name: chunk for name in models}, seconds, repeats)  # fmt: skip
        row = {"case": label, **summary(rates, "mapprop", list(BASELINES))}
        rows.append(row)
        print(f"| {label} | " + " | ".join(f"{row[f'{k}_steps_per_s']:.0f}" for k in models)
              + " | " + " | ".join(f"{row[f'ratio_{k}']:.2f}" for k in BASELINES) + " |", flush=True)  # fmt: skip
    return rows


def zoo_settings(env_id: str, variants: list[str], seconds: float, repeats: int) -> list[dict]:
    """Steps/s of each variant of benchmarks/variants/reproduce.yml with its RL Zoo settings on ``env_id``
    (the zoo's envs, normalisation, network sizes and rollouts, as ``benchmarks.reproduce`` runs them), timed
    alternating in this process on one torch thread; the first variant's (MAPProp's) per-repeat ratio to each
    of the others is recorded."""
    import contextlib

    from benchmarks.reproduce import STEPS, zoo_model

    with contextlib.ExitStack() as stack:
        models = {name: stack.enter_context(zoo_model(env_id, name, 0, STEPS.get(env_id, 1_000_000)))[1] for name in variants}
        units = {name: model.n_envs * getattr(model, "n_steps", 1) for name, model in models.items()}
        rates = alternating_rates(models, units, {k: u * max(1, 2000 // u) for k, u in units.items()},
                                  {k: u * max(1, 1000 // u) for k, u in units.items()}, seconds, repeats)  # fmt: skip
    row = {"env": env_id, **summary(rates, variants[0], variants[1:])}
    print(f"| {env_id} | " + " | ".join(f"{row[f'{k}_steps_per_s']:.0f}" for k in variants)
          + " | " + " | ".join(f"{row[f'ratio_{k}']:.2f}" for k in variants[1:]) + " |", flush=True)  # fmt: skip
    return [row]


ALGOS = {"mapprop": MAPProp, "async": AsyncMAPProp}


def first_learn(env_id: str, algos: list[str], steps: int) -> dict:
    """Seconds of each algorithm's first ``learn`` in this process, and each compiled function's own compile time."""
    from numba.core import event

    own: dict[str, float] = defaultdict(float)
    stack: list[list] = []  # [name, start, time spent in nested compilations]

    class Listener(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            stack.append([ev.data["dispatcher"].py_func.__qualname__, time.perf_counter(), 0.0])

        def on_end(self, ev: event.Event) -> None:
            name, start, nested = stack.pop()
            took = time.perf_counter() - start
            own[name] += took - nested
            if stack:
                stack[-1][2] += took

    seconds = {}
    with event.install_listener("numba:compile", Listener()):
        for name in algos:
            start = time.perf_counter()
            ALGOS[name]("MlpPolicy", env_id, seed=0).learn(steps)
            seconds[name] = time.perf_counter() - start
    return {"seconds": seconds, "compile_s_by_function": dict(own)}


def cold_start(env_id: str, algos: list[str], steps: int) -> dict:
    command = [sys.executable, "-m", "benchmarks.speed", "--first-learn", "--env", env_id, "--steps", str(steps)]
    command += ["--algos", *algos]
    with tempfile.TemporaryDirectory() as cache:  # empty: every kernel compiles, then the second run loads them
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        cold, warm = (
            json.loads(subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
            for _ in range(2)
        )
    for name in algos:
        cold_s, warm_s = cold["seconds"][name], warm["seconds"][name]
        print(f"{env_id} {name}: first learn({steps}) {cold_s:.1f} s cold, {warm_s:.2f} s cached")
    total = sum(cold["compile_s_by_function"].values())
    print(f"compile time {total:.1f} s; by function (own time):")
    for fn, took in sorted(cold["compile_s_by_function"].items(), key=lambda kv: -kv[1])[:10]:
        print(f"  {took:7.1f} s  {100 * took / total:5.1f}%  {fn}")
    return {"env": env_id, "steps": steps, "cold": cold, "warm": warm, "host": host()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--seconds", type=float, default=5.0, help="rough time per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--n-steps-online", type=int, nargs="*", default=[], metavar="N",
        help="also 1-env online MAPProp with rollouts of N steps (the same algorithm)",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, default=None, help="default: benchmarks/results/{speed,compile_time}/<env>.json")
    parser.add_argument("--cold-start", action="store_true", help="time the first learn with an empty numba cache")
    parser.add_argument("--algos", nargs="+", default=["mapprop"], choices=list(ALGOS), help="with --cold-start, in order")
    parser.add_argument("--steps", type=int, default=200, help="with --cold-start: steps of each first learn")
    parser.add_argument(
        "--zoo", nargs="+", default=None, metavar="VARIANT",
        help="time these variants of benchmarks/variants/reproduce.yml with their zoo settings on --env instead "
        "(MAPProp's first; the ratios are to it), written to benchmarks/results/speed/zoo_<env>.json",
    )  # fmt: skip
    parser.add_argument("--first-learn", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.zoo:
        th.set_num_threads(1)
        print(f"torch {th.__version__}, {args.env}, the zoo's settings, {args.repeats} alternating repeats")
        columns = [f"{v} steps/s" for v in args.zoo] + [f"{args.zoo[0]} / {v}" for v in args.zoo[1:]]
        print(f"| env | {' | '.join(columns)} |")
        print("|---" * (2 * len(args.zoo)) + "|")
        rows = zoo_settings(args.env, args.zoo, args.seconds, args.repeats)
        meta = {"env": args.env, "variants": args.zoo, "repeats": args.repeats, "seconds": args.seconds,
                "torch": th.__version__, "host": host()}  # fmt: skip
        write_json_atomic(args.out or RESULTS / "speed" / f"zoo_{args.env}.json", {**meta, "rows": rows})
        return
    if args.first_learn:  # the child of --cold-start
        print(json.dumps(first_learn(args.env, args.algos, args.steps)))
        return
    if args.cold_start:
        out = args.out or RESULTS / "compile_time" / f"{args.env}.json"
        write_json_atomic(out, cold_start(args.env, args.algos, args.steps))
        return
    th.set_num_threads(1)
    print(f"torch {th.__version__}, {args.env}, N = 20, hidden [64, 32], {args.repeats} alternating repeats")
    rows = versus_baselines(args.env, args.seconds, args.repeats, args.n_steps_online)
    meta = {"env": args.env, "repeats": args.repeats, "seconds": args.seconds, "torch": th.__version__, "host": host()}
    write_json_atomic(args.out or RESULTS / "speed" / f"{args.env}.json", {**meta, "rows": rows})


if __name__ == "__main__":
    main()
