"""A probe of exploration noise held over several steps (``noise_sample_freq``, as gSDE's ``sde_sample_freq`` for
SB3's Gaussian policies) on MountainCarContinuous-v0 with ``hyperparams/mapprop_tuned.yml``'s entry: the actor's
standard-normal draws (its hidden units' and its output's noise) are drawn afresh every ``hold`` steps and reused in
between; the critic's are drawn every step. Runs go through ``benchmarks.reproduce.run_one`` in this process, one
variant ``mapprop_tuned_hold{k}`` per hold.

    python -m benchmarks.held_noise --holds 1 8 32 --seeds $(seq 200 229) --episodes 5
    python -m benchmarks.mc_discovery --results benchmarks/results/held_noise
    python -m benchmarks.held_noise --speed 20000     # us per env step, noise_sample_freq 1 against 16
"""

from __future__ import annotations

import argparse
from pathlib import Path
import numpy as np

from benchmarks import reproduce

TASK = "MountainCarContinuous-v0"
RESULTS = reproduce.ROOT / "benchmarks" / "results" / "held_noise"


def speed(steps: int, repeats: int = 3) -> None:
    """Microseconds per env step of ``learn(steps)`` on MountainCarContinuous-v0 (one env, the default online
    mode), ``noise_sample_freq`` 1 against 16, alternating in one process after a warm-up."""
    import time

    from sb3_mapprop import MAPProp

    timings: dict[int, list[float]] = {1: [], 16: []}
    for rep in range(repeats + 1):
        for freq in timings:
            model = MAPProp("MlpPolicy", TASK, noise_sample_freq=freq, seed=rep)
            start = time.perf_counter()
            model.learn(steps)
            if rep > 0:  # the first round compiles and warms up
                timings[freq].append(1e6 * (time.perf_counter() - start) / model.num_timesteps)
    for freq, values in timings.items():
        print(f"noise_sample_freq {freq}: {np.median(values):.1f} us per step (runs: {', '.join(f'{v:.1f}' for v in values)})")
    print(f"ratio, 16 over 1: {np.median(timings[16]) / np.median(timings[1]):.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--holds", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(200, 230)))
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--speed", type=int, metavar="STEPS", help="time learn(STEPS) instead, freq 1 against 16")
    args = parser.parse_args()
    if args.speed:
        speed(args.speed)
        return
    for hold in args.holds:
        name = f"mapprop_tuned_hold{hold}"
        reproduce.ALGOS[name] = ("mapprop_tuned", {"noise_sample_freq": hold})
        for seed in args.seeds:
            if reproduce.result_path(args.results, TASK, name, seed).exists():
                continue
            print(reproduce.run_one(TASK, name, seed, str(args.results), episodes=args.episodes), flush=True)


if __name__ == "__main__":
    main()
