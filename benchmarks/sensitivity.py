"""How sensitive MAPProp is to its hyperparameters, next to A2C's learning rate (the paper's limitation
"the difficulty in tuning hyperparameters", as a figure).

On one task (Acrobot-v1 by default, 500 episodes, 3 seeds) each group of ``hyperparams/mapprop.yml``'s
settings is scaled by 1/4, 1/2, 1, 2 and 4 with the others as they are: the actor's per-layer rates
(start and end of the annealing), the critic's, the actor's variances, the critic's variances (the
settle step sizes follow, 0.5 * variance). The RL Zoo's tuned A2C gets the same sweep of its learning
rate (7e-4 x scale). The metric is the paper's, the mean return over all episodes. Runs go through
``benchmarks.reproduce.run_one`` (the zoo's ExperimentManager), one result file per run, finished
runs skipped when started again.

    python -m benchmarks.sensitivity --workers 2
    python -m benchmarks.sensitivity --report
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import reproduce
from benchmarks.common import mapprop_kwargs

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "sensitivity"
SCALES = (0.25, 0.5, 1.0, 2.0, 4.0)
GROUPS = {
    "actor rates": ("actor_lr_scales", "actor_lr_scales_end"),
    "critic rates": ("critic_lr_scales", "critic_lr_scales_end"),
    "actor variances": ("actor_variances",),
    "critic variances": ("critic_variances",),
}
A2C_LEARNING_RATE = 7e-4  # SB3's default; the zoo's Acrobot and CartPole entries keep it


def variant_name(group: str, scale: float) -> str:
    return f"{group.replace(' ', '_')}_x{scale:g}"


def variants(task: str) -> list[tuple[str, str, dict[str, Any]]]:
    """(name, zoo algo, overrides) of every run of the sweep; scale 1 once per algorithm."""
    hp = mapprop_kwargs(task)
    out = [("mapprop_x1", "mapprop", {})]
    for group, keys in GROUPS.items():
        for scale in SCALES:
            if scale == 1.0:
                continue
            overrides = {key: [float(v) * scale for v in hp[key]] for key in keys if hp.get(key) is not None}
            out.append((variant_name(group, scale), "mapprop", overrides))
    for scale in SCALES:
        out.append((f"a2c_lr_x{scale:g}", "a2c", {"learning_rate": A2C_LEARNING_RATE * scale}))
    return out


def run_variant(job: tuple) -> str:
    """One run: the variant registered as a reproduce algorithm in this (spawned) process, then run_one."""
    task, name, zoo_algo, overrides, seed, results, episodes = job
    reproduce.ALGOS[name] = (zoo_algo, overrides)
    try:
        return reproduce.run_one(task, name, seed, results, episodes)
    except Exception as e:  # one failed run must not stop the others
        return f"FAILED {job}: {type(e).__name__}: {e}"


def report(task: str, results: Path) -> str:
    """Markdown: the paper's metric, mean (std) over seeds, per group and scale."""
    table: dict[str, list[float]] = {}
    for path in sorted((results / task).glob("*.json")):
        data = json.loads(path.read_text())
        if data.get("complete"):
            table.setdefault(data["algo"], []).append(float(np.mean(data["returns"])))
    base = table.get("mapprop_x1", [])

    def cell(values: list[float]) -> str:
        return f"{np.mean(values):.1f} ({np.std(values):.1f}), {len(values)}" if values else "-"

    lines = ["| scaled | " + " | ".join(f"x{s:g}" for s in SCALES) + " |", "|---" * (len(SCALES) + 1) + "|"]
    for group in GROUPS:
        row = [cell(base) if s == 1.0 else cell(table.get(variant_name(group, s), [])) for s in SCALES]
        lines.append(f"| MAPProp {group} | " + " | ".join(row) + " |")
    lines.append("| A2C (zoo) learning rate | " + " | ".join(cell(table.get(f"a2c_lr_x{s:g}", [])) for s in SCALES) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Acrobot-v1", choices=list(reproduce.EPISODES))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=None, help="episode budget (the paper's by default)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--report", action="store_true", help="print the table, run nothing")
    args = parser.parse_args()
    if args.report:
        print(report(args.task, args.results))
        return
    jobs = [
        (args.task, name, zoo_algo, overrides, seed, str(args.results), args.episodes)
        for seed in args.seeds
        for name, zoo_algo, overrides in variants(args.task)
        if not reproduce.is_complete(reproduce.result_path(args.results, args.task, name, seed))
    ]
    print(f"{len(jobs)} runs to do", flush=True)
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        for line in pool.imap_unordered(run_variant, jobs):
            print(line, flush=True)
    print(report(args.task, args.results))


if __name__ == "__main__":
    main()
