"""The docs' result tables, generated from the stored result files in ``benchmarks/results/``.

Each table is one file in ``docs/tables/`` that a page includes; nothing in it is typed by hand.

    python -m benchmarks.docs_tables            # write docs/tables/*.md
    python -m benchmarks.docs_tables --check    # exit 1 if a table in docs/tables/ differs from the results
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import PAPER_ALGOS, paper_metric

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
TABLES = ROOT / "docs" / "tables"
TASKS = ["CartPole-v1", "Acrobot-v1", "LunarLander-v3", "MountainCarContinuous-v0"]
MAX_STEPS = {"MountainCarContinuous-v0": 999, "LunarLander-v3": 1000}


def runs(task: str, algo: str, results: Path = RESULTS) -> list[dict[str, Any]]:
    """The finished runs of one task and algorithm (``results/<task>/<algo>_seed<k>.json``), in seed order."""
    found = [json.loads(p.read_text()) for p in (results / task).glob(f"{algo}_seed*.json")]
    return sorted((r for r in found if r["complete"] and r["algo"] == algo), key=lambda r: r["seed"])


def rl_table(rows: list[tuple[str, str]], results: Path = RESULTS, per_run: bool = False) -> list[str]:
    """The paper's metric (mean over runs of each run's mean return over all its episodes, population std)
    for each (task, algorithm) that has runs."""
    head = "| task | algorithm | runs | mean return over all episodes, mean (std) |"
    head += " per run (seed order) |" if per_run else ""
    lines = [head + " final-100 mean | env steps per run |", "|---" * (6 + per_run) + "|"]
    for task, algo in rows:
        done = runs(task, algo, results)
        if not done:
            continue
        mean, std = paper_metric([r["returns"] for r in done])
        cells = [task, algo, str(len(done)), f"{mean:.2f} ({std:.2f})"]
        if per_run:
            cells.append(", ".join(f"{np.mean(r['returns']):.1f}" for r in done))
        cells += [f"{np.mean([np.mean(r['returns'][-100:]) for r in done]):.2f}", f"{np.mean([r['steps'] for r in done]):.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def goal_table(algos: list[str], results: Path = RESULTS, task: str = "MountainCarContinuous-v0") -> list[str]:
    """Which runs reached the goal (an episode that ended before the time limit), first when, and how often."""
    limit = MAX_STEPS[task]
    lines = ["| algorithm | runs that reached it | first episode at the goal, per run | share of episodes at the goal |",
             "|---|---|---|---|"]  # fmt: skip
    for algo in algos:
        done = runs(task, algo, results)
        if done:
            firsts = [next((i + 1 for i, n in enumerate(r["lengths"]) if n < limit), None) for r in done]
            share = np.mean([np.mean(np.array(r["lengths"]) < limit) for r in done])
            lines.append(
                f"| {algo} | {sum(f is not None for f in firsts)} of {len(done)} | "
                f"{', '.join('never' if f is None else str(f) for f in firsts)} | {share:.0%} |"
            )
    return lines


def time_limit_table(algos: list[str], results: Path = RESULTS, task: str = "LunarLander-v3", last: int = 1000) -> list[str]:
    """How many of each run's last ``last`` episodes ran to the time limit (a lander that hovers)."""
    lines = ["| algorithm | per run (seed order) | mean |", "|---|---|---|"]
    for algo in algos:
        done = runs(task, algo, results)
        if done:
            shares = [float(np.mean(np.array(r["lengths"][-last:]) >= MAX_STEPS[task])) for r in done]
            lines.append(f"| {algo} | {', '.join(f'{s:.0%}' for s in shares)} | {np.mean(shares):.0%} |")
    return lines


def load(folder: Path, pattern: str = "*.json") -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted(folder.glob(pattern))]


def single_step_table(folders: dict[str, str]) -> list[str]:
    """Final value (the multiplexer's mean reward, the regression's test MSE) per method, mean (std) over
    seeds, for each labelled folder of ``results/single_step/``."""
    lines = ["| runs of | task | method | runs | samples | final value, mean (std) |", "|---|---|---|---|---|---|"]
    for label, sub in folders.items():
        runs_ = [r for r in load(RESULTS / "single_step" / sub) if "curve" in r]
        for task, method in dict.fromkeys((r["task"], r["method"]) for r in runs_):
            done = [r for r in runs_ if (r["task"], r["method"]) == (task, method)]
            final = np.array([r["curve"][-1][1] for r in done])
            value = f"{final[0]:.4g}" if len(done) == 1 else f"{final.mean():.4g} ({final.std():.2g})"
            lines.append(f"| {label} | {task} | {method} | {len(done)} | {done[0]['curve'][-1][0]} | {value} |")
    return lines


def variance_table(seed: int = 0) -> list[str]:
    data = json.loads((RESULTS / "single_step" / f"variance_seed{seed}.json").read_text())
    lines = ["| training samples | N | cosine, all layers | cosine, layer 1 / 2 / 3 | per-sample variance |",
             "|---|---|---|---|---|"]  # fmt: skip
    for point, by_n in data["points"].items():
        for n, st in by_n.items():
            layers = " / ".join(f"{c:.3f}" for c in st["layer_cosines"])
            lines.append(f"| {int(point):,} | {n} | {st['cosine']:.3f} | {layers} | {st['variance']:.3g} |")
    return lines


def time_to_solve_table(folder: Path | str) -> list[str]:
    """Median seconds, steps and episodes to solve per task and algorithm, and MAPProp's seconds over the
    fastest of A2C and PPO."""
    rows = load(RESULTS / folder)
    lines = ["| task | algorithm | envs | runs | solved | median seconds | median steps | median episodes "
             "| seconds / fastest of A2C, PPO |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for task in dict.fromkeys(r["task"] for r in rows):
        by_algo: dict[str, list[dict[str, Any]]] = {}
        for r in rows:
            if r["task"] == task:
                by_algo.setdefault(r["algo"], []).append(r)
        median = {a: float(np.median([r["seconds"] for r in rs])) for a, rs in by_algo.items()}
        fastest = min(v for a, v in median.items() if a in ("a2c", "ppo"))
        for algo, rs in sorted(by_algo.items(), key=lambda kv: (not kv[0].startswith("mapprop"), kv[0])):
            ratio = f"{median[algo] / fastest:.2f}" if algo.startswith("mapprop") else ""
            lines.append(
                f"| {task} | {algo} | {rs[0]['n_envs']} | {len(rs)} | {sum(r['solved'] for r in rs)} | {median[algo]:.1f} "
                f"| {np.median([r['steps'] for r in rs]):.0f} | {np.median([r['episodes'] for r in rs]):.0f} | {ratio} |"
            )
    return lines


def reference_run_table(task: str = "LunarLander-v3", block: int = 500) -> list[str]:
    """The authors' code (``results/reference_run/``) beside this package's ``mapprop`` runs, by blocks of
    episodes: mean return, and for ours the mean (min, max) over runs."""
    ref = json.loads((RESULTS / "reference_run" / f"{task}_seed0.json").read_text())
    ours = runs(task, "mapprop")
    lines = [f"| episodes | the authors' code, seed 0 | mapprop, {len(ours)} runs, mean (min, max) |", "|---|---|---|"]
    for start in range(0, len(ref["returns"]), block):
        means = [np.mean(r["returns"][start : start + block]) for r in ours]
        cell = f"{np.mean(means):.1f} ({min(means):.1f}, {max(means):.1f})"
        lines.append(f"| {start + 1}-{start + block} | {np.mean(ref['returns'][start : start + block]):.1f} | {cell} |")
    mean, std = paper_metric([r["returns"] for r in ours])
    lines.append(f"| all (the paper's metric) | {np.mean(ref['returns']):.2f} | {mean:.2f} (std {std:.2f}) |")
    return lines


def tuning_table() -> list[str]:
    """Every study in ``results/tuning/``: the zoo's tuner (``train.py -optimize``: an evaluation at the end of
    a short budget) and ``benchmarks.tune_paper_metric`` (the paper's metric over the full episode budget)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    lines = ["| task | study | scored by | trials (complete, pruned) | best trial: score (per seed) | trial 0 |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for db in sorted((RESULTS / "tuning").glob("**/*.db")):
        url = f"sqlite:///{db}"
        zoo = db.parent.parent.name == "zoo"
        for summary in optuna.get_all_study_summaries(url):
            trials = optuna.load_study(study_name=summary.study_name, storage=url).trials
            states = [t.state.name for t in trials]
            done = [t for t in trials if t.state.name == "COMPLETE"]
            best = max(done, key=lambda t: t.value or -np.inf)
            per_seed = ", ".join(f"{v:.1f}" for v in best.user_attrs.get("per_seed", []))
            first = f"{trials[0].value:.2f}" if trials[0].state.name == "COMPLETE" else trials[0].state.name.lower()
            lines.append(
                f"| {db.parent.name} | {summary.study_name} | {'end evaluation' if zoo else 'paper metric'} "
                f"| {len(trials)} ({states.count('COMPLETE')}, {states.count('PRUNED')}) | {best.number}: {best.value:.2f}"
                f"{f' ({per_seed})' if per_seed else ''} | {first} |"
            )
    return lines


def speed_table(env: str = "CartPole-v1") -> list[str]:
    """``benchmarks.speed``'s stored table: steps per second and the ratios (with their range over repeats)."""
    data = json.loads((RESULTS / "speed" / f"{env}.json").read_text())
    lines = [
        "| case | MAPProp steps/s | A2C steps/s | PPO steps/s | MAPProp / A2C | MAPProp / PPO |",
        "|---|---|---|---|---|---|",
    ]
    for row in data["rows"]:
        ratios = [
            f"{row[f'ratio_{algo}']:.2f} ({row[f'ratio_{algo}_range'][0]:.2f}-{row[f'ratio_{algo}_range'][1]:.2f})"
            for algo in ("a2c", "ppo")
        ]
        speeds = " | ".join(f"{row[f'{algo}_steps_per_s']:.0f}" for algo in ("mapprop", "a2c", "ppo"))
        lines.append(f"| {row['case']} | {speeds} | {' | '.join(ratios)} |")
    return lines


def zoo_speed_table() -> list[str]:
    """``benchmarks.speed --zoo``'s stored rows, one per task: each variant's steps/s with its zoo settings and
    MAPProp's ratio to each peer (median, range over the alternating repeats)."""
    lines = []
    for path in sorted((RESULTS / "speed").glob("zoo_*.json")):
        data = json.loads(path.read_text())
        first, peers = data["variants"][0], data["variants"][1:]
        if not lines:
            lines = [
                f"| task (MAPProp's variant) | MAPProp steps/s | {' | '.join(f'{v} steps/s' for v in peers)} | "
                f"{' | '.join(f'MAPProp / {v}' for v in peers)} |",
                "|---" * (1 + len(data["variants"]) + len(peers)) + "|",
            ]
        for row in data["rows"]:
            speeds = " | ".join(f"{row[f'{v}_steps_per_s']:,.0f}" for v in data["variants"])
            ratios = " | ".join(
                f"{row[f'ratio_{v}']:.2f} ({row[f'ratio_{v}_range'][0]:.2f}-{row[f'ratio_{v}_range'][1]:.2f})" for v in peers
            )
            lines.append(f"| {row['env']} ({first}) | {speeds} | {ratios} |")
    return lines


def continuous_control_table() -> list[str]:
    from benchmarks import reproduce

    return reproduce.mujoco_table(reproduce.load_results(RESULTS), list(reproduce.ALGOS), caption=False)


def continuous_control_attempts() -> list[str]:
    from benchmarks import reproduce

    return reproduce.mujoco_attempts_table(reproduce.load_results(RESULTS), list(reproduce.ALGOS))


TUNED = [
    ("CartPole-v1", "mapprop_local_cartpole_t11"),
    ("LunarLander-v3", "mapprop_gamma995_t4"),
    ("MountainCarContinuous-v0", "mapprop_tuned"),
]
# the best trials of the zoo's tuner (an evaluation at the end of a short budget), then of the paper-metric tuner
ZOO_TUNED = [
    ("CartPole-v1", "mapprop_tuned_cartpole_t0"),
    ("CartPole-v1", "mapprop_tuned_cartpole_t9"),
    ("Acrobot-v1", "mapprop_tuned_acrobot"),
    ("MountainCarContinuous-v0", "mapprop_tuned_mc"),
    ("Acrobot-v1", "mapprop_tuned_acrobot_pm"),
]
# Table 4's settings where hyperparams/mapprop_async.yml differs
ASYNC_TABLE4 = [
    ("CartPole-v1", "mapprop_async_tenth"),
    ("LunarLander-v3", "mapprop_async_table4lam"),
    ("MountainCarContinuous-v0", "mapprop_async_table4var"),
]
SETTINGS = [
    ("CartPole-v1", "mapprop_4envs"),
    ("Acrobot-v1", "mapprop_2envs"),
    ("LunarLander-v3", "mapprop_f64"),
    ("MountainCarContinuous-v0", "mapprop_identity"),
]
GENERATORS: dict[str, Callable[[], list[str]]] = {
    "rl_results": lambda: rl_table([(t, a) for t in TASKS for a in PAPER_ALGOS]),
    "rl_per_run": lambda: rl_table([(t, a) for t in TASKS for a in PAPER_ALGOS], per_run=True),
    "rl_settings": lambda: rl_table(SETTINGS, per_run=True),
    "rl_tuned": lambda: rl_table(
        [*TUNED, *(("MountainCarContinuous-v0", f"mapprop_tuned_nsf{k}") for k in (1, 8, 16, 32))], per_run=True
    ),
    "rl_goal": lambda: goal_table(["mapprop", "mapprop_identity", "mapprop_tuned", "mapprop_async", "a2c", "ppo"]),
    "rl_time_limit": lambda: time_limit_table(["mapprop", "mapprop_gamma995_t4", "mapprop_async", "a2c", "ppo"]),
    "single_step": lambda: single_step_table({"Fig. 1, 1M samples": ".", "Fig. 1, 2M samples": "multiplexer_2m"}),
    "single_step_table2": lambda: single_step_table(
        {
            "Table 2": "table2",
            "Table 2, 100k samples": "table2_100k",
            "Table 2, alpha_h = 2.5e-2": "table2_half_step",
            "the same, batch 128": "table2_diag/table2_half_step_batch128",
            "the same, first layer's rate 5e-3": "table2_diag/table2_half_step_lr1_5e-3",
            "the same, upper rates 100x": "table2_diag/table2_half_step_upper_lrs_x100",
        }
    ),
    "single_step_variance": variance_table,
    "time_to_solve": lambda: time_to_solve_table("time_to_solve"),
    "time_to_solve_env_counts": lambda: time_to_solve_table("time_to_solve_env_counts"),
    "reference_run": reference_run_table,
    "tuning_studies": tuning_table,
    "rl_zoo_tuned": lambda: rl_table(ZOO_TUNED, per_run=True),
    "async_table4": lambda: rl_table(ASYNC_TABLE4, per_run=True),
    "continuous_control": continuous_control_table,
    "continuous_control_attempts": continuous_control_attempts,
    "continuous_control_speed": zoo_speed_table,
    "speed": speed_table,
    "async_results": lambda: rl_table(
        [*((t, "mapprop_async") for t in TASKS), ("MountainCarContinuous-v0", "mapprop_async_rescale")], per_run=True
    ),
}


def render(name: str) -> str:
    return "\n".join(GENERATORS[name]()) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="compare, write nothing")
    args = parser.parse_args()
    stale = []
    for name in GENERATORS:
        path = TABLES / f"{name}.md"
        text = render(name)
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(str(path.relative_to(ROOT)))
        else:
            TABLES.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    stale += [str(p.relative_to(ROOT)) for p in sorted(TABLES.glob("*.md")) if p.stem not in GENERATORS]  # no source
    if stale:
        print("out of date (run python -m benchmarks.docs_tables):", *stale, sep="\n  ")
        sys.exit(1)


if __name__ == "__main__":
    main()
