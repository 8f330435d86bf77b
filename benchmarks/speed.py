"""Environment steps per second of MAPProp against SB3's A2C, same envs, n_steps and hidden sizes.

Both are timed in the same process, alternating, repeated; the figure to read is the ratio.

    python -m benchmarks.speed            # CartPole-v1, N = 20
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env

from sb3_mapprop import MAPProp

CASES = [
    # (label, n_envs, n_steps, MAPProp kwargs)
    ("8 envs, n_steps 5, MAPProp gae", 8, 5, {"mode": "gae"}),
    ("8 envs, n_steps 5, MAPProp online", 8, 5, {"mode": "online"}),
    ("1 env, n_steps 1, MAPProp online", 1, 1, {"mode": "online"}),
    (
        "1 env, n_steps 1, MAPProp online, torch path (no kernel)",
        1,
        1,
        {"mode": "online", "policy_kwargs": {"use_fast_kernel": False}},
    ),
]


def steps_per_second(model, steps: int) -> float:
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--seconds", type=float, default=5.0, help="rough time per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"torch {th.__version__}, {args.env}, N = 20, hidden [64, 32], {args.repeats} alternating repeats")
    print("| case | MAPProp steps/s | A2C steps/s | ratio MAPProp / A2C |")
    print("|---|---|---|---|")
    for label, n_envs, n_steps, kwargs in CASES:
        mapprop = MAPProp("MlpPolicy", make_vec_env(args.env, n_envs=n_envs, seed=0), n_steps=n_steps, seed=0,
                          n_settle_steps=20, **kwargs)  # fmt: skip
        a2c = A2C("MlpPolicy", make_vec_env(args.env, n_envs=n_envs, seed=0), n_steps=n_steps, seed=0, device="cpu",
                  policy_kwargs=dict(net_arch=[64, 32]))  # fmt: skip
        rates: dict[str, list[float]] = {"mapprop": [], "a2c": []}
        for model in (mapprop, a2c):  # warm-up (and kernel compilation)
            model.learn(n_envs * n_steps * 20)
        for _ in range(args.repeats):
            for name, model in (("mapprop", mapprop), ("a2c", a2c)):
                probe = steps_per_second(model, n_envs * n_steps * 20)
                steps = max(n_envs * n_steps, int(probe * args.seconds) // (n_envs * n_steps) * (n_envs * n_steps))
                rates[name].append(steps_per_second(model, steps))
        m, a = np.median(rates["mapprop"]), np.median(rates["a2c"])
        ratios = np.array(rates["mapprop"]) / np.array(rates["a2c"])
        spread = f"range {ratios.min():.2f}-{ratios.max():.2f}"
        print(f"| {label} | {m:.0f} | {a:.0f} | {np.median(ratios):.2f} ({spread}) |", flush=True)


if __name__ == "__main__":
    main()
