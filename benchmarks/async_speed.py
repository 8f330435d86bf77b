"""Environment steps per second of MAPProp's asynchronous mode (Algorithm 3), compiled and in torch,
against the synchronous online mode (Algorithm 2), all in one process.

Each model learns ``--steps`` steps after a warm-up (kernel compilation); the rounds alternate between
the models and the median of ``--repeats`` rounds is reported. The figures to read are the ratios.

    python -m benchmarks.async_speed                 # CartPole-v1, 3000 steps, defaults (N = N' = 20)
    python -m benchmarks.async_speed --profile       # also cProfile one round of the compiled async mode
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time

import torch as th

from sb3_mapprop import MAPProp

CASES = [
    # (label, MAPProp kwargs, steps as a fraction of --steps)
    ("sync online (kernel)", {"mode": "online"}, 1.0),
    ("async (kernel)", {"mode": "async"}, 1.0),
    ("async (torch)", {"mode": "async", "policy_kwargs": {"use_fast_kernel": False}}, 0.1),
]


def steps_per_second(model: MAPProp, steps: int) -> float:
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--torch-steps", type=float, default=0.1, help="the torch path's steps as a fraction of --steps")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    th.set_num_threads(1)
    models = {}
    for label, kwargs, _ in CASES:
        models[label] = MAPProp("MlpPolicy", args.env, seed=0, **kwargs)
        models[label].learn(100)  # warm-up: compilation, first episodes
    rates: dict[str, list[float]] = {label: [] for label in models}
    for _ in range(args.repeats):
        for label, _, fraction in CASES:
            share = args.torch_steps if "torch" in label else fraction
            rates[label].append(steps_per_second(models[label], max(int(args.steps * share), 1)))
    median = {label: statistics.median(r) for label, r in rates.items()}
    sync = median["sync online (kernel)"]
    print(f"{args.env}, {args.steps} steps per round (torch path: {args.torch_steps:g} of that), median of {args.repeats}")
    print("| mode | steps/s | ratio to sync online |")
    print("|---|---|---|")
    for label, rate in median.items():
        print(f"| {label} | {rate:.0f} | {rate / sync:.3f} |")
    print(f"async kernel / async torch: {median['async (kernel)'] / median['async (torch)']:.1f}x")
    if args.profile:
        profiler = cProfile.Profile()
        profiler.enable()
        models["async (kernel)"].learn(args.steps, reset_num_timesteps=False)
        profiler.disable()
        pstats.Stats(profiler).sort_stats("tottime").print_stats(18)


if __name__ == "__main__":
    main()
