"""Environment steps per second of MAPProp against SB3's A2C (same envs, n_steps and hidden sizes),
and against the plain loop (the same backend calls without SB3: the in-process ceiling).

Every pair is timed in the same process, alternating, repeated; the figure to read is the ratio.

    python -m benchmarks.speed                 # CartPole-v1, N = 20, hidden [64, 32]
    python -m benchmarks.speed --n-steps-online 16 64   # also online MAPProp with longer rollouts

Online, ``n_steps`` only sets the rollout length (every step is learned from as it is taken), so the
``--n-steps-online`` rows are the same algorithm as n_steps 1 (the plain-loop table checks the weights),
paying SB3's per-rollout cost once per n_steps steps; they are compared with A2C at n_steps 1.
    python -m benchmarks.kernel_speed          # the kernels alone, GFLOP/s against sgemm
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from benchmarks.plain_loop import make_model, plain_loop
from sb3_mapprop import LeanDummyVecEnv, MAPProp

TORCH = {"use_fast_kernel": False}
CASES = [
    # (label, n_envs, MAPProp n_steps, A2C n_steps, MAPProp kwargs)
    ("1 env, n_steps 1, MAPProp online", 1, 1, 1, {"mode": "online"}),
    ("8 envs, n_steps 5, MAPProp online", 8, 5, 5, {"mode": "online"}),
    ("8 envs, n_steps 5, MAPProp gae", 8, 5, 5, {"mode": "gae"}),
    ("1 env, n_steps 1, MAPProp online, torch backend", 1, 1, 1, {"mode": "online", "policy_kwargs": TORCH}),
]


def online_cases(n_steps_online: list[int]) -> list[tuple[str, int, int, int, dict]]:
    """1 env, online MAPProp with rollouts of n steps (the same algorithm as n_steps 1) against A2C at n_steps 1."""
    return [(f"1 env, MAPProp online n_steps {n} vs A2C n_steps 1", 1, n, 1, {"mode": "online"}) for n in n_steps_online]


def steps_per_second(model, steps: int) -> float:
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def versus_a2c(env_id: str, seconds: float, repeats: int, n_steps_online: list[int]) -> None:
    print("| case | MAPProp steps/s | A2C steps/s | ratio MAPProp / A2C |")
    print("|---|---|---|---|")
    for label, n_envs, n_steps, a2c_steps, kwargs in CASES + online_cases(n_steps_online):
        mapprop = MAPProp("MlpPolicy", make_vec_env(env_id, n_envs=n_envs, seed=0), n_steps=n_steps, seed=0, n_settle_steps=20,
                          **kwargs)  # fmt: skip
        a2c = A2C("MlpPolicy", make_vec_env(env_id, n_envs=n_envs, seed=0), n_steps=a2c_steps, seed=0, device="cpu",
                  policy_kwargs={"net_arch": [64, 32]})  # fmt: skip
        unit = n_envs * math.lcm(n_steps, a2c_steps)  # learn() runs whole rollouts of both
        rates: dict[str, list[float]] = {"mapprop": [], "a2c": []}
        chunk = unit * max(1, 20 * n_envs * a2c_steps // unit)
        for model in (mapprop, a2c):  # warm-up (and kernel compilation)
            model.learn(chunk)
        for _ in range(repeats):
            for name, model in (("mapprop", mapprop), ("a2c", a2c)):
                probe = steps_per_second(model, chunk)
                steps = max(unit, int(probe * seconds) // unit * unit)
                rates[name].append(steps_per_second(model, steps))
        m, a = np.median(rates["mapprop"]), np.median(rates["a2c"])
        ratios = np.array(rates["mapprop"]) / np.array(rates["a2c"])
        print(
            f"| {label} | {m:.0f} | {a:.0f} | {np.median(ratios):.2f} (range {ratios.min():.2f}-{ratios.max():.2f}) |",
            flush=True,
        )


def versus_plain_loop(env_id: str, steps: int, repeats: int, n_steps_online: list[int]) -> None:
    """MAPProp.learn (online, 1 env, the YAML settings, rollouts of each n_steps; in the VecEnv MAPProp
    builds and in SB3's DummyVecEnv) against the plain loop, fresh models each repeat, interleaved; every
    run must end on the plain loop's weights."""
    all_steps = [1, *n_steps_online]
    steps = -(-steps // math.lcm(*all_steps)) * math.lcm(*all_steps)  # whole rollouts for every n_steps
    cases = [(n, cls) for n in all_steps for cls in (LeanDummyVecEnv, DummyVecEnv)]
    print(f"\n{steps} steps per run, 1 env, online, the YAML settings")
    header = "| env | n_steps | VecEnv | MAPProp.learn us/step | plain loop us/step | MAPProp / plain loop | same weights |"
    print(f"\n{header}")
    print("|---|---|---|---|---|---|---|")
    times: dict[Any, list[float]] = {key: [] for key in (*cases, "plain")}
    same = dict.fromkeys(cases, True)
    for _ in range(repeats + 1):  # the first round warms up
        plain = make_model(env_id, 0)
        start = time.perf_counter()
        plain_loop(plain, gym.make(env_id), steps, 0)
        times["plain"].append(time.perf_counter() - start)
        for case in cases:
            sb3 = make_model(env_id, 0, n_steps=case[0], vec_env_cls=case[1])
            start = time.perf_counter()
            sb3.learn(steps)
            times[case].append(time.perf_counter() - start)
            same[case] &= all(th.equal(a, b) for a, b in zip(sb3.policy.parameters(), plain.policy.parameters(), strict=True))
    plain_s = np.median(times["plain"][1:])
    for case in cases:
        sb3_s = np.median(times[case][1:])
        us = f"{1e6 * sb3_s / steps:.0f} | {1e6 * plain_s / steps:.0f}"
        print(f"| {env_id} | {case[0]} | {case[1].__name__} | {us} | {plain_s / sb3_s:.2f} | {same[case]} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--seconds", type=float, default=5.0, help="rough time per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--plain-steps", type=int, default=3000, help="rounded up to whole rollouts of every n_steps")
    parser.add_argument(
        "--n-steps-online", type=int, nargs="*", default=[], metavar="N",
        help="also 1-env online MAPProp with rollouts of N steps (the same algorithm), vs A2C and the plain loop",
    )  # fmt: skip
    parser.add_argument("--skip-a2c", action="store_true", help="only the plain-loop table")
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"torch {th.__version__}, {args.env}, N = 20, hidden [64, 32], {args.repeats} alternating repeats")
    if not args.skip_a2c:
        versus_a2c(args.env, args.seconds, args.repeats, args.n_steps_online)
    versus_plain_loop(args.env, args.plain_steps, args.repeats, args.n_steps_online)


if __name__ == "__main__":
    main()
