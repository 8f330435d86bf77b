"""How soon MountainCarContinuous-v0 runs first reach the goal: for each variant of ``benchmarks.reproduce``, the
share of runs (one per seed) whose first, second... episode ends at the goal, over a short episode budget.

The paper's metric on this task is decided by it (a run's episodes at the goal return about 89, the ones before
about -70), so this separates exploration (a variant with learning off) from learning within the first episodes.

    python -m benchmarks.reproduce --tasks MountainCarContinuous-v0 --algos mapprop_tuned mapprop_tuned_frozen \\
        --seeds $(seq 200 229) --episodes 5 --results benchmarks/results/mc_discovery
    python -m benchmarks.mc_discovery --results benchmarks/results/mc_discovery
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

TASK = "MountainCarContinuous-v0"
MAX_STEPS = 999


def first_goal(lengths: list[int]) -> int | None:
    """The index of a run's first episode that ended before the time limit (at the goal), None if none did."""
    return next((i for i, n in enumerate(lengths) if n < MAX_STEPS), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, required=True)
    args = parser.parse_args()
    firsts: dict[str, list[int | None]] = defaultdict(list)
    for path in sorted((args.results / TASK).glob("*_seed*.json")):
        run = json.loads(path.read_text())
        firsts[run["algo"]].append(first_goal(run["lengths"]))
    print("| variant | runs | at the goal in episode 1 | by episode 3 | by episode 5 | never in the budget |")
    print("|---|---|---|---|---|---|")
    for algo, values in sorted(firsts.items()):
        f = np.array([np.inf if v is None else v for v in values])
        shares = [f"{np.mean(f < k):.0%}" for k in (1, 3, 5)]
        print(f"| {algo} | {len(f)} | {' | '.join(shares)} | {np.mean(np.isinf(f)):.0%} |")


if __name__ == "__main__":
    main()
