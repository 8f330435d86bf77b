"""How soon MountainCarContinuous-v0 runs first reach the goal: for each variant of ``benchmarks.reproduce``, the
share of its runs (one per seed) that were at the goal by their first, third and fifth episode.

A run's episodes at the goal return about 89 and the ones before its first goal about -70, so the paper's metric
on this task is mostly decided here; a variant with learning off (``mapprop_tuned_frozen``) separates the initial
policy's exploration from learning within the first episodes.

    python -m benchmarks.reproduce --tasks MountainCarContinuous-v0 --algos mapprop_tuned mapprop_tuned_frozen \\
        --seeds $(seq 200 229) --episodes 5 --workers 1 --results benchmarks/results/mc_discovery
    python -m benchmarks.mc_discovery --results benchmarks/results/mc_discovery
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from benchmarks import reproduce

TASK = "MountainCarContinuous-v0"


def discovery_table(table: dict[tuple[str, str], list[dict[str, Any]]], by: tuple[int, ...] = (1, 3, 5)) -> list[str]:
    """Markdown rows: per variant, its runs and the share of them at the goal by each episode number in ``by``."""
    max_steps = gym.spec(TASK).max_episode_steps or 999
    head = " | ".join(f"by episode {k}" for k in by)
    lines = [f"| variant | runs | {head} | not by episode {by[-1]} |", "|---|---|" + "---|" * (len(by) + 1)]
    for (task, algo), runs in sorted(table.items()):
        if task != TASK:
            continue
        firsts = np.array([reproduce.first_goal_episode(r["lengths"], max_steps) or np.inf for r in runs], dtype=float)
        shares = " | ".join(f"{np.mean(firsts <= k):.0%}" for k in by)
        lines.append(f"| {algo} | {len(firsts)} | {shares} | {np.mean(firsts > by[-1]):.0%} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, required=True, help="the results folder of the short runs")
    args = parser.parse_args()
    print("\n".join(discovery_table(reproduce.load_results(args.results))))


if __name__ == "__main__":
    main()
