"""Environment steps per second of MAPProp against SB3's A2C (same envs, n_steps and hidden sizes),
and against the plain loop (the same backend calls without SB3: the in-process ceiling).

Every pair is timed in the same process, alternating, repeated; the figure to read is the ratio.

    python -m benchmarks.speed                 # CartPole-v1, N = 20, hidden [64, 32]
    python -m benchmarks.kernel_speed          # the kernels alone, GFLOP/s against sgemm
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.plain_loop import make_model, plain_loop
from sb3_mapprop import MAPProp

CASES = [
    # (label, n_envs, n_steps, MAPProp kwargs)
    ("1 env, n_steps 1, MAPProp online", 1, 1, {"mode": "online"}),
    ("8 envs, n_steps 5, MAPProp online", 8, 5, {"mode": "online"}),
    ("8 envs, n_steps 5, MAPProp gae", 8, 5, {"mode": "gae"}),
    ("1 env, n_steps 1, MAPProp online, torch backend", 1, 1, {"mode": "online", "policy_kwargs": {"use_fast_kernel": False}}),
]


def steps_per_second(model, steps: int) -> float:
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def versus_a2c(env_id: str, seconds: float, repeats: int) -> None:
    print("| case | MAPProp steps/s | A2C steps/s | ratio MAPProp / A2C |")
    print("|---|---|---|---|")
    for label, n_envs, n_steps, kwargs in CASES:
        mapprop = MAPProp("MlpPolicy", make_vec_env(env_id, n_envs=n_envs, seed=0), n_steps=n_steps, seed=0, n_settle_steps=20,
                          **kwargs)  # fmt: skip
        a2c = A2C("MlpPolicy", make_vec_env(env_id, n_envs=n_envs, seed=0), n_steps=n_steps, seed=0, device="cpu",
                  policy_kwargs={"net_arch": [64, 32]})  # fmt: skip
        rates: dict[str, list[float]] = {"mapprop": [], "a2c": []}
        for model in (mapprop, a2c):  # warm-up (and kernel compilation)
            model.learn(n_envs * n_steps * 20)
        for _ in range(repeats):
            for name, model in (("mapprop", mapprop), ("a2c", a2c)):
                probe = steps_per_second(model, n_envs * n_steps * 20)
                steps = max(n_envs * n_steps, int(probe * seconds) // (n_envs * n_steps) * (n_envs * n_steps))
                rates[name].append(steps_per_second(model, steps))
        m, a = np.median(rates["mapprop"]), np.median(rates["a2c"])
        ratios = np.array(rates["mapprop"]) / np.array(rates["a2c"])
        print(
            f"| {label} | {m:.0f} | {a:.0f} | {np.median(ratios):.2f} (range {ratios.min():.2f}-{ratios.max():.2f}) |",
            flush=True,
        )


def versus_plain_loop(env_id: str, steps: int, repeats: int) -> None:
    """MAPProp.learn against the plain loop, the YAML settings, n_envs 1, n_steps 1, fresh models each repeat."""
    print("\n| env | MAPProp.learn us/step | plain loop us/step | steps/s MAPProp / plain loop | identical weights |")
    print("|---|---|---|---|---|")
    times: dict[str, list[float]] = {"sb3": [], "plain": []}
    same = True
    for _ in range(repeats + 1):  # the first pair warms up
        sb3 = make_model(env_id, 0)
        start = time.perf_counter()
        sb3.learn(steps)
        times["sb3"].append(time.perf_counter() - start)
        plain = make_model(env_id, 0)
        start = time.perf_counter()
        plain_loop(plain, gym.make(env_id), steps, 0)
        times["plain"].append(time.perf_counter() - start)
        same &= all(th.equal(a, b) for a, b in zip(sb3.policy.parameters(), plain.policy.parameters(), strict=True))
    sb3_s, plain_s = np.median(times["sb3"][1:]), np.median(times["plain"][1:])
    print(f"| {env_id} | {1e6 * sb3_s / steps:.0f} | {1e6 * plain_s / steps:.0f} | {plain_s / sb3_s:.2f} | {same} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--seconds", type=float, default=5.0, help="rough time per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--plain-steps", type=int, default=3000)
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"torch {th.__version__}, {args.env}, N = 20, hidden [64, 32], {args.repeats} alternating repeats")
    versus_a2c(args.env, args.seconds, args.repeats)
    versus_plain_loop(args.env, args.plain_steps, args.repeats)


if __name__ == "__main__":
    main()
