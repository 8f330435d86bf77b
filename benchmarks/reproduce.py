"""Reproduce the paper's RL results (Table 1, Fig. 2): MAPProp against its N = 0 REINFORCE
baseline and SB3's A2C and PPO with the RL Zoo's tuned hyperparameters, at the paper's episode budgets;
and continuous control beyond the paper (Pendulum-v1, Swimmer, Hopper, HalfCheetah, Walker2d) against
the zoo's tuned ARS, A2C and PPO at a budget of 1M env steps, the final model evaluated deterministically.

Every run goes through the RL Zoo's ExperimentManager (so the zoo's env wrappers, normalisation and
schedules apply). The runs are named by the variants file (``--variants``, default
benchmarks/variants/reproduce.yml: each name's zoo algorithm, its overrides and its stored runs).
Finished runs are kept in ``--results`` and skipped when the command is run again, so it can be
interrupted and resumed.

    python -m benchmarks.reproduce                 # every stored run of the variants file, the missing ones
    python -m benchmarks.reproduce --tasks CartPole-v1 Acrobot-v1 --algos mapprop a2c ppo --seeds 0 1 2 3 4
    python -m benchmarks.reproduce --algos ars a2c ppo --tasks Hopper-v4 --seeds 0 1
    python -m benchmarks.reproduce --report        # tables (markdown) and learning-curve PNGs
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import multiprocessing as mp
import pickle
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from benchmarks.common import PAPER_ALGOS, EpisodeBudget, EpisodeLog, host, paper_metric, write_json_atomic

ROOT = Path(__file__).resolve().parent.parent
EPISODES = {"CartPole-v1": 1000, "Acrobot-v1": 500, "LunarLander-v3": 2500, "MountainCarContinuous-v0": 500}
# continuous control beyond the paper: a budget in env steps, the final model evaluated deterministically
STEPS = {"Pendulum-v1": 1_000_000, "Swimmer-v4": 1_000_000, "Hopper-v4": 1_000_000, "HalfCheetah-v4": 1_000_000,
         "Walker2d-v4": 1_000_000}  # fmt: skip
TASKS = [*EPISODES, *STEPS]
EVAL_EPISODES = 10
EVAL_SEED_OFFSET = 10_000  # evaluation episodes start from other seeds than the training envs'
STEP_CHECKPOINT_EVERY = 100_000  # env steps between two checkpoints of a step-budget run
DEFAULT_VARIANTS = ROOT / "benchmarks" / "variants" / "reproduce.yml"


def load_variants(path: Path | str = DEFAULT_VARIANTS) -> dict[str, dict[str, Any]]:
    """A variants file: name -> ``algo`` (the zoo's algorithm), ``hyperparams`` (overrides of its entry),
    ``entry`` (optional, the whole entry instead), ``runs`` (task -> number of stored seeds) and ``steps``
    (optional, the budget on the continuous-control tasks instead of ``STEPS``), ``about`` (optional, what the
    variant changes, one line for the docs' tables).
    Keys starting with ``_`` hold YAML anchors, not variants."""
    import yaml

    variants = yaml.safe_load(Path(path).read_text())
    for name, v in list(variants.items()):
        if name.startswith("_"):
            del variants[name]
            continue
        unknown = set(v) - {"algo", "hyperparams", "entry", "runs", "steps", "about"}
        if "algo" not in v or unknown:
            raise ValueError(f"{path}: variant {name} needs an algo and knows no {sorted(unknown)}")
        unknown_tasks = set(v.get("runs", {})) - set(TASKS)
        if unknown_tasks:
            raise ValueError(f"{path}: variant {name} has runs on unknown tasks {sorted(unknown_tasks)}")
    return variants


VARIANTS = load_variants()
# name: (zoo algo, hyperparameter overrides), the default file's variants (benchmarks.tune_paper_metric adds its own)
ALGOS: dict[str, tuple[str, dict[str, Any]]] = {n: (v["algo"], v.get("hyperparams", {})) for n, v in VARIANTS.items()}
DEFAULT_RESULTS = ROOT / "benchmarks" / "results"


def result_path(results: Path, task: str, algo: str, seed: int) -> Path:
    return results / task / f"{algo}_seed{seed}.json"


def variant(algo: str, variants: str | Path | None = None) -> tuple[str, dict[str, Any], dict[str, Any] | None]:
    """A variant's zoo algorithm, hyperparameter overrides and whole entry (None: the zoo file's), from
    ``variants`` or, by default, from ``ALGOS`` (which other tools extend)."""
    if variants is not None and Path(variants).resolve() != DEFAULT_VARIANTS.resolve():
        v = load_variants(variants)[algo]
        return v["algo"], v.get("hyperparams", {}), v.get("entry")
    zoo_algo, overrides = ALGOS[algo]
    return zoo_algo, overrides, VARIANTS.get(algo, {}).get("entry")


def step_budget(task: str, algo: str, variants: str | Path | None = None, steps: int | None = None) -> int:
    """A continuous-control run's budget in env steps: ``steps``, else the variant's own, else the task's."""
    own = (VARIANTS if variants is None else load_variants(variants)).get(algo, {}).get("steps")
    return steps or own or STEPS[task]


def zoo_config(zoo_algo: str, task: str, entry: dict[str, Any] | None, folder: str, n_timesteps: int) -> str | None:
    """The hyperparameters file the zoo reads: a variant's own entry (written to ``folder``), MAPProp's
    file in hyperparams/, or None for the zoo's own files."""
    if entry is not None:
        import yaml

        path = Path(folder) / "variant_entry.yml"
        path.write_text(yaml.safe_dump({task: {"n_timesteps": n_timesteps, **entry}}))
        return str(path)
    return str(ROOT / "hyperparams" / f"{zoo_algo}.yml") if zoo_algo.startswith("mapprop") else None


def run_one(
    task: str, algo: str, seed: int, results: str, episodes: int | None = None, variants: str | Path | None = None
) -> str:
    """Train one run to its episode budget and write its result file; returns a line about the run.
    On a continuous-control task (``STEPS``) ``episodes`` is the budget in env steps (``run_steps``).

    A single-env run without observation normalisation (every MAPProp run) also keeps a model
    checkpoint every 100 episodes and, when started again after being cut short, goes on from it.
    """
    if task in STEPS:
        return run_steps(task, algo, seed, results, steps=episodes, variants=variants)
    import torch as th

    from sb3_mapprop.zoo import register

    th.set_num_threads(1)
    register()
    import rl_zoo3.train

    zoo_algo, overrides, entry = variant(algo, variants)
    path = result_path(Path(results), task, algo, seed)
    state = load_checkpoint(path)

    def save(budget: EpisodeBudget, steps: int | None = None) -> None:
        # partial results every 100 episodes, so a run cut short still tells how far it got
        write_json_atomic(
            path,
            dict(task=task, algo=algo, seed=seed, budget=budget.n_episodes, returns=budget.returns, lengths=budget.lengths,
                 steps=int(steps if steps is not None else sum(budget.lengths)), wall_s=time.time() - start,
                 complete=len(budget.returns) >= budget.n_episodes, resumed_at=resumed_at, host=host()),
        )  # fmt: skip

    def checkpoint(budget: EpisodeBudget) -> None:
        if model.n_envs == 1 and model.get_vec_normalize_env() is None:
            save_checkpoint(model, budget, path, time.time() - start, resumed_at)

    resumed_at = [] if state is None else [*state.get("resumed_at", []), len(state["returns"])]
    budget = EpisodeBudget(
        episodes or EPISODES[task], on_progress=save, every=CHECKPOINT_EVERY, on_checkpoint=checkpoint,
        returns=None if state is None else state["returns"], lengths=None if state is None else state["lengths"],
    )  # fmt: skip
    max_steps = gym.spec(task).max_episode_steps or 1000
    with tempfile.TemporaryDirectory() as log_folder, tempfile.TemporaryDirectory() as config_folder:
        args = argparse.Namespace(algo=zoo_algo, env=task, seed=seed)
        config = zoo_config(zoo_algo, task, entry, config_folder, EPISODES[task] * max_steps)
        # the paper's single env (the YAML runs more on CartPole and Acrobot, faster in seconds), in rollouts of
        # one step: the checkpoint (taken at a rollout start) is then at the episode's end; the online mode's
        # weights are those of any n_steps (the YAML's 64)
        hyperparams = {"n_envs": 1, "n_steps": 1, **overrides} if zoo_algo == "mapprop" else dict(overrides)
        manager = rl_zoo3.train.ExperimentManager(
            args, zoo_algo, task, log_folder, n_timesteps=0, eval_freq=-1, seed=seed, verbose=0, device="cpu",
            config=config, hyperparams=hyperparams, log_interval=-2,
        )  # fmt: skip
        model, _ = manager.setup_experiment()
        if state is not None:
            model.set_parameters(th.load(path.parent / CHECKPOINTS / state["model"]), exact_match=True, device="cpu")
            model.num_timesteps = state["num_timesteps"]
            # fresh noise and fresh episodes, not a replay of the first ones
            model.set_random_seed(seed + 1000 * len(state["returns"]))
        # The budget is in episodes. The zoo's schedules (lin_...) keep the horizon they were tuned for,
        # the zoo's n_timesteps; past it they stay at their final value while the run goes on to the budget.
        horizon = manager.n_timesteps
        model._update_current_progress_remaining = lambda num, total: setattr(  # type: ignore[method-assign]
            model, "_current_progress_remaining", max(0.0, 1.0 - num / horizon)
        )
        manager.n_timesteps = max(manager.n_timesteps, budget.n_episodes * max_steps)
        manager.callbacks.append(budget)
        start = time.time() - (0.0 if state is None else state["wall_s"])
        try:
            # not manager.learn: a resumed run must keep its step count (learning-rate annealing)
            model.learn(manager.n_timesteps, callback=manager.callbacks, log_interval=None, reset_num_timesteps=state is None)
        finally:
            model.env.close()  # type: ignore[union-attr]
    save(budget, model.num_timesteps)
    if len(budget.returns) >= budget.n_episodes:
        remove_checkpoint(path)
    return run_summary(path)


@contextlib.contextmanager
def zoo_model(task: str, algo: str, seed: int, budget: int, variants: str | Path | None = None) -> Iterator[tuple[Any, Any]]:
    """The RL Zoo's ExperimentManager and the model it builds for a variant on a task (its env wrappers,
    normalisation and schedules over ``budget`` env steps), on one torch thread."""
    import torch as th

    th.set_num_threads(1)
    zoo_algo, overrides, entry = variant(algo, variants)
    if zoo_algo.startswith("mapprop"):
        from sb3_mapprop.zoo import register

        register()
    import rl_zoo3.train

    with tempfile.TemporaryDirectory() as log_folder, tempfile.TemporaryDirectory() as config_folder:
        args = argparse.Namespace(algo=zoo_algo, env=task, seed=seed)
        config = zoo_config(zoo_algo, task, entry, config_folder, budget)
        # n_timesteps: the zoo's schedules span the budget
        manager = rl_zoo3.train.ExperimentManager(
            args, zoo_algo, task, log_folder, n_timesteps=budget, eval_freq=-1, seed=seed, verbose=0, device="cpu",
            config=config, hyperparams=dict(overrides), log_interval=-2,
        )  # fmt: skip
        model, _ = manager.setup_experiment()
        yield manager, model


def run_steps(
    task: str, algo: str, seed: int, results: str, steps: int | None = None, variants: str | Path | None = None
) -> str:
    """Train one run to its budget in env steps, evaluate the final model and write its result file.

    Every run keeps a checkpoint (weights, optimizer state, normalisation statistics) every
    ``STEP_CHECKPOINT_EVERY`` steps and, when started again after being cut short, goes on from it
    with fresh episodes.
    """
    import torch as th
    from stable_baselines3.common.vec_env import VecNormalize

    budget = step_budget(task, algo, variants, steps)
    path = result_path(Path(results), task, algo, seed)
    state = load_checkpoint(path)
    resumed_at = [] if state is None else [*state.get("resumed_at", []), state["num_timesteps"]]

    def checkpoint(log: EpisodeLog) -> None:
        save_checkpoint(model, log, path, time.time() - start, resumed_at, norm=model.get_vec_normalize_env())
        write_json_atomic(path, record(log, complete=False))

    def record(log: EpisodeLog, complete: bool, **extra: Any) -> dict[str, Any]:
        return dict(task=task, algo=algo, seed=seed, budget_steps=budget, steps=int(model.num_timesteps), returns=log.returns,
                    lengths=log.lengths, wall_s=time.time() - start, complete=complete, resumed_at=resumed_at, host=host(),
                    **extra)  # fmt: skip

    log = EpisodeLog(checkpoint, every=STEP_CHECKPOINT_EVERY, returns=None if state is None else state["returns"],
                     lengths=None if state is None else state["lengths"])  # fmt: skip
    with zoo_model(task, algo, seed, budget, variants) as (manager, model):
        if state is not None:
            model.set_parameters(th.load(path.parent / CHECKPOINTS / state["model"]), exact_match=True, device="cpu")
            if hasattr(model, "weights"):  # ARS steps from its own copy of the policy's weights
                model.weights = th.nn.utils.parameters_to_vector(model.policy.parameters()).detach()
            norm = model.get_vec_normalize_env()
            if norm is not None:
                with open(path.parent / CHECKPOINTS / state["norm"], "rb") as f:
                    norm.obs_rms, norm.ret_rms = pickle.load(f)
            model.num_timesteps = state["num_timesteps"]
            model.set_random_seed(seed + 1000 * len(resumed_at))  # fresh noise and episodes, not a replay
        model._update_current_progress_remaining = lambda num, total: setattr(  # type: ignore[method-assign]
            model, "_current_progress_remaining", max(0.0, 1.0 - num / budget)
        )
        manager.callbacks.append(log)
        start = time.time() - (0.0 if state is None else state["wall_s"])
        try:
            # not manager.learn: a resumed run keeps its step count (the schedules)
            model.learn(budget - model.num_timesteps, callback=manager.callbacks, log_interval=None,
                        reset_num_timesteps=state is None)  # fmt: skip
            train_wall_s = time.time() - start
            # the final model, deterministic, the training envs' normalisation statistics frozen
            manager.seed = seed + EVAL_SEED_OFFSET
            eval_env = manager.create_envs(1, eval_env=True, no_log=True)
            norm = model.get_vec_normalize_env()
            if norm is not None:
                assert isinstance(eval_env, VecNormalize), "the eval env has no normalisation to take the statistics"
                eval_env.obs_rms, eval_env.ret_rms = copy.deepcopy((norm.obs_rms, norm.ret_rms))
                eval_env.training, eval_env.norm_reward = False, False
            eval_start = time.time()
            eval_returns = evaluate_final(model, eval_env)
            eval_env.close()
        finally:
            model.env.close()  # type: ignore[union-attr]
    result = record(log, complete=True, final_eval=float(np.mean(eval_returns)), final_eval_std=float(np.std(eval_returns)),
                    final_eval_returns=eval_returns, eval_wall_s=time.time() - eval_start)  # fmt: skip
    result["wall_s"] = train_wall_s
    write_json_atomic(path, result)
    remove_checkpoint(path)
    return run_summary(path)


def evaluate_final(model: Any, env: Any) -> list[float]:
    """The returns of ``EVAL_EPISODES`` deterministic episodes of the model on ``env``."""
    from stable_baselines3.common.evaluation import evaluate_policy

    returns, _ = evaluate_policy(model, env, n_eval_episodes=EVAL_EPISODES, deterministic=True, return_episode_rewards=True)
    return [float(r) for r in returns]


def run_summary(path: Path) -> str:
    """One run's paper metric (the mean of all its episode returns), final-100 mean, steps and wall time."""
    import json

    r = json.loads(path.read_text())
    if "budget_steps" in r:
        last = np.mean(r["returns"][-100:]) if r["returns"] else np.nan
        return (
            f"{r['task']} {r['algo']} seed {r['seed']}: final eval {r.get('final_eval', float('nan')):.2f}, "
            f"{len(r['returns'])} training episodes (last 100: {last:.2f}), {r['steps']} env steps, "
            f"{r['wall_s']:.0f} s ({r['steps'] / max(r['wall_s'], 1e-9):.0f} steps/s) -> {path}"
        )
    state = "" if r["complete"] else f" (cut short: {len(r['returns'])} of {r['budget']} episodes)"
    return (
        f"{r['task']} {r['algo']} seed {r['seed']}: mean return {np.mean(r['returns']):.2f}, "
        f"final-100 mean {np.mean(r['returns'][-100:]):.2f}, {r['steps']} env steps, {r['wall_s']:.0f} s{state} -> {path}"
    )


CHECKPOINTS = "checkpoints"
CHECKPOINT_EVERY = 100  # episodes between two partial results (and checkpoints)


def _checkpoint_meta(path: Path) -> Path:
    return path.parent / CHECKPOINTS / f"{path.stem}.json"


def save_checkpoint(
    model: Any, budget: EpisodeBudget | EpisodeLog, path: Path, wall_s: float, resumed_at: list[int], norm: Any = None
) -> None:
    """Save the model's parameters (weights and optimizer state) and the episodes run so far, both atomically.

    The metadata file names the model file it goes with, so a crash between the two writes leaves the
    previous, consistent pair. Taken at an episode boundary with one env, where the eligibility
    traces are empty, so a resumed run loses nothing but the random streams.
    """
    import torch as th

    folder = path.parent / CHECKPOINTS
    folder.mkdir(parents=True, exist_ok=True)
    tag = f"ep{len(budget.returns)}" if isinstance(budget, EpisodeBudget) else f"t{model.num_timesteps}"
    name = f"{path.stem}_{tag}.pt"
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
    with open(fd, "wb") as f:
        # the parameters only: the model object holds its envs (open Monitor files), which do not pickle
        th.save(model.get_parameters(), f)
    Path(tmp).replace(folder / name)
    meta = dict(model=name, returns=budget.returns, lengths=budget.lengths, num_timesteps=int(model.num_timesteps),
                wall_s=wall_s, resumed_at=resumed_at)  # fmt: skip
    if norm is not None:
        meta["norm"] = f"{path.stem}_{tag}_norm.pkl"
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        with open(fd, "wb") as f:
            pickle.dump((norm.obs_rms, norm.ret_rms), f)
        Path(tmp).replace(folder / meta["norm"])
    old = load_checkpoint(path)
    write_json_atomic(_checkpoint_meta(path), meta)
    if old is not None:
        for key in ("model", "norm"):
            if key in old and old[key] != meta.get(key):
                (folder / old[key]).unlink(missing_ok=True)


def load_checkpoint(path: Path) -> dict[str, Any] | None:
    """The checkpoint of an unfinished run, or None."""
    import json

    meta = _checkpoint_meta(path)
    if not meta.exists():
        return None
    state = json.loads(meta.read_text())
    return state if (meta.parent / state["model"]).exists() else None


def remove_checkpoint(path: Path) -> None:
    state = load_checkpoint(path)
    if state is not None:
        for key in ("model", "norm"):
            if key in state:
                (path.parent / CHECKPOINTS / state[key]).unlink(missing_ok=True)
    _checkpoint_meta(path).unlink(missing_ok=True)


def is_complete(path: Path, budget_steps: int | None = None) -> bool:
    """A finished run's file; partial files (a run cut short), and with ``budget_steps`` a run at another
    step budget, are redone."""
    import json

    if budget_steps is not None and path.exists():
        r = json.loads(path.read_text())
        return r.get("complete", False) and r.get("budget_steps") == budget_steps

    return path.exists() and json.loads(path.read_text()).get("complete", False)


def _run_star(job: tuple) -> str:
    try:
        return run_one(*job)
    except Exception as e:  # one failed run must not stop the others
        return f"FAILED {job}: {type(e).__name__}: {e}"


def load_results(results: Path, tasks: list[str] | None = None) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Every result file under ``results/<task>/``, by (task, algo)."""
    import json

    table: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for path in sorted(p for task in tasks or TASKS for p in (results / task).glob("*.json")):
        data = json.loads(path.read_text())
        table.setdefault((data["task"], data["algo"]), []).append(data)
    return table


Table = dict[tuple[str, str], list[dict[str, Any]]]


def variant_names(table: Table, variants: str | Path | None = None) -> list[str]:
    """The variants file's names in its order, then any other algorithm with stored results."""
    names = list(ALGOS) if variants is None else list(load_variants(variants))
    return names + sorted({algo for _, algo in table} - set(names))


def report(results: Path, figures: Path, variants: str | Path | None = None) -> str:
    """Markdown tables (the paper's metric per task and algorithm; continuous control against the peers)
    and one learning-curve PNG per task."""
    table = load_results(results)
    names = variant_names(table, variants)
    lines = paper_table(table, names)
    paper_curves(table, names, figures)
    lines += goal_table(table, algos=names)
    lines += time_limit_table(table, algos=names)
    continuous = mujoco_table(table, names)
    if continuous:
        lines += ["", *continuous]
        mujoco_curves(table, names, figures)
    partial = partial_runs(table, names)
    if partial:
        lines += ["", "Runs cut short (not in the tables):", *[f"* {p}" for p in partial]]
    return "\n".join(lines)


def paper_table(table: Table, names: list[str]) -> list[str]:
    """The paper's metric (mean return over all episodes) per task and algorithm, the paper's tasks."""
    lines = [
        "| task | algorithm | runs | mean return over all episodes, mean (std) | per run (seed order) | final-100 mean "
        "| env steps per run | wall s per run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task in EPISODES:
        for algo in names:
            runs = complete_runs(table, task, algo)
            if not runs:
                continue
            mean, std = paper_metric([r["returns"] for r in runs])
            final = np.mean([np.mean(r["returns"][-100:]) for r in runs])
            per_run = ", ".join(f"{np.mean(r['returns']):.1f}" for r in runs)
            lines.append(
                f"| {task} | {algo} | {len(runs)} | {mean:.2f} ({std:.2f}) | {per_run} | {final:.2f} | "
                f"{np.mean([r['steps'] for r in runs]):.0f} | {np.mean([r['wall_s'] for r in runs]):.0f} |"
            )
    return lines


def partial_runs(table: Table, names: list[str]) -> list[str]:
    """One line per run cut short (a partial result file)."""
    lines = []
    for task in TASKS:
        for algo in names:
            for r in table.get((task, algo), []):
                if r["complete"] or not r["returns"]:
                    continue
                budget = (
                    f"{r['steps']} of {r['budget_steps']} steps"
                    if "budget_steps" in r
                    else f"{len(r['returns'])} of {r.get('budget', EPISODES.get(task))} episodes, {r['steps']} steps"
                )
                lines.append(
                    f"{task} {algo} seed {r['seed']}: {budget}, mean return {np.mean(r['returns']):.2f}, "
                    f"last 100 {np.mean(r['returns'][-100:]):.2f}"
                )
    return lines


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def paper_curves(table: Table, names: list[str], figures: Path) -> list[Path]:
    """One PNG per paper task: the running mean of the last 100 episode returns, mean and std over runs, of
    the paper's comparison (``PAPER_ALGOS``; the other variants are in the tables)."""
    plt = _pyplot()
    figures.mkdir(parents=True, exist_ok=True)
    written = []
    for task in EPISODES:
        fig, ax = plt.subplots(figsize=(6, 4))
        plotted = False
        for algo in names:
            runs = complete_runs(table, task, algo) if algo in PAPER_ALGOS else []
            if not runs:
                continue
            n = min(len(r["returns"]) for r in runs)
            curves = np.array([running_mean(r["returns"][:n], 100) for r in runs])
            x = np.arange(1, n + 1)
            ax.plot(x, curves.mean(0), label=f"{algo} ({len(runs)} runs)")
            ax.fill_between(x, curves.mean(0) - curves.std(0), curves.mean(0) + curves.std(0), alpha=0.2)
            plotted = True
        if plotted:
            ax.set_xlabel("episode")
            ax.set_ylabel("return, running mean of last 100 episodes")
            ax.set_title(task)
            ax.legend()
            fig.tight_layout()
            fig.savefig(figures / f"rl_{task}.png", dpi=100)
            written.append(figures / f"rl_{task}.png")
        plt.close(fig)
    return written


PEERS = {"ARS": "ars", "A2C": "a2c", "PPO": "ppo"}


def _final_eval_cell(runs: list[dict[str, Any]]) -> str:
    evals = [r["final_eval"] for r in runs]
    return f"{np.mean(evals):.1f} ± {np.std(evals):.1f} ({len(runs)})"


def standing_variant(table: Table, task: str, names: list[str]) -> str | None:
    """MAPProp's best variant at the task's whole budget (shorter runs are attempts: mujoco_attempts_table),
    one with 3 runs or more before any with fewer (one lucky seed does not stand for the algorithm)."""
    scored = [(min(len(runs), 3), np.mean([r["final_eval"] for r in runs]), algo) for algo in names
              if algo.startswith("mapprop")
              for runs in [whole_budget_runs(table, task, algo)] if runs]  # fmt: skip
    return max(scored)[2] if scored else None


def columns(table: Table, task: str, names: list[str]) -> dict[str, str | None]:
    """A continuous-control task's columns, name to algo: MAPProp's standing variant (None without one),
    then the peers."""
    return {"MAPProp": standing_variant(table, task, names), **PEERS}


def mujoco_table(table: Table, names: list[str], caption: bool = True) -> list[str]:
    """Continuous control: the final model's deterministic return (mean ± std over seeds, number of runs) of
    MAPProp's best variant and the peers at the step budget, the caption first; empty when no run has finished."""
    rows = []
    for task in STEPS:
        cols = columns(table, task, names)
        done = {col: complete_runs(table, task, algo) if algo else [] for col, algo in cols.items()}
        if not any(done.values()):
            continue
        runs = [r for rs in done.values() for r in rs]
        cells = {col: _final_eval_cell(rs) for col, rs in done.items() if rs}
        if "MAPProp" in cells:
            cells["MAPProp"] += f" {cols['MAPProp']}"
        seeds = sorted({r["seed"] for r in runs})
        budgets = sorted({r["budget_steps"] for r in runs})
        wall = " / ".join(f"{np.mean([r['wall_s'] for r in rs]):.0f}" if rs else "-" for rs in done.values())
        rows.append(
            f"| {task} | {cells.get('MAPProp', '-')} | {cells.get('ARS', '-')} | {cells.get('A2C', '-')} | "
            f"{cells.get('PPO', '-')} | {' / '.join(f'{b:,}' for b in budgets)} | {', '.join(map(str, seeds))} | {wall} |"
        )
    if not rows:
        return []
    head = [
        "Continuous control: the final model's return over "
        f"{EVAL_EPISODES} deterministic episodes (normalisation statistics frozen), mean ± std over runs (runs)",
        "",
    ]
    return [
        *(head if caption else []),
        "| task | MAPProp | ARS | A2C | PPO | budget (env steps) | seeds | wall s per run (MAPProp / ARS / A2C / PPO) |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
    ]


def mujoco_attempts_table(table: Table, names: list[str]) -> list[str]:
    """Every MAPProp variant run on a continuous-control task, in the variants file's order: its budget, runs,
    the final model's deterministic return (mean ± std over runs), steps/s and the variant's description."""
    rows = []
    for task in STEPS:
        for algo in names:
            runs = complete_runs(table, task, algo) if algo.startswith("mapprop") else []
            if not runs:
                continue
            speed = np.mean([r["steps"] / r["wall_s"] for r in runs])
            about = VARIANTS.get(algo, {}).get("about", "")
            rows.append(f"| {task} | `{algo}` | {runs[0]['budget_steps']:,} | {_final_eval_cell(runs)} | "
                        f"{', '.join(str(r['seed']) for r in runs)} | {speed:,.0f} | {about} |")  # fmt: skip
    if not rows:
        return []
    return ["| task | variant | budget (env steps) | final eval | seeds | steps/s | what it changes |",
            "|---|---|---|---|---|---|---|", *rows]  # fmt: skip


def curve_algos(table: Table, task: str, names: list[str]) -> dict[str, str]:
    """The lines of a task's learning-curve figure, label to algo: MAPProp's standing variant and the peers
    with runs at the whole budget (every other variant is in the attempts table, not on the figure)."""
    return {(f"MAPProp {algo}" if col == "MAPProp" else col): algo
            for col, algo in columns(table, task, names).items() if algo and whole_budget_runs(table, task, algo)}  # fmt: skip


def mujoco_curves(table: Table, names: list[str], figures: Path, points: int = 200) -> list[Path]:
    """One PNG per continuous-control task: the running mean of the last 100 training episode returns against
    env steps, mean and std over runs (ARS's episodes are those of its perturbed policies), of MAPProp's
    standing variant and the peers (:func:`curve_algos`)."""
    plt = _pyplot()
    figures.mkdir(parents=True, exist_ok=True)
    written = []
    for task in STEPS:
        fig, ax = plt.subplots(figsize=(6, 4))
        plotted = False
        for label, algo in curve_algos(table, task, names).items():
            runs = [r for r in whole_budget_runs(table, task, algo) if r["returns"]]
            if not runs:
                continue
            end = min(int(np.sum(r["lengths"])) for r in runs)
            x = np.linspace(0, end, points)
            curves = np.array([np.interp(x, np.cumsum(r["lengths"]), running_mean(r["returns"], 100)) for r in runs])
            ax.plot(x, curves.mean(0), label=f"{label} ({len(runs)} runs)")
            ax.fill_between(x, curves.mean(0) - curves.std(0), curves.mean(0) + curves.std(0), alpha=0.2)
            plotted = True
        if plotted:
            ax.set_xlabel("env steps")
            ax.set_ylabel("return, running mean of last 100 episodes")
            ax.set_title(task)
            ax.legend(fontsize="small")
            fig.tight_layout()
            fig.savefig(figures / f"rl_{task}.png", dpi=100)
            written.append(figures / f"rl_{task}.png")
        plt.close(fig)
    return written


def first_goal_episode(lengths: list[int], max_steps: int) -> int | None:
    """The number (from 1) of a run's first episode that ended before the time limit, None if none did."""
    return next((i + 1 for i, n in enumerate(lengths) if n < max_steps), None)


def goal_table(table: Table, task: str = "MountainCarContinuous-v0", algos: list[str] | None = None) -> list[str]:
    """MountainCarContinuous: which runs reached the goal (an episode ending before the time limit), and when."""
    max_steps = gym.spec(task).max_episode_steps
    lines = ["", f"{task}: episodes that reached the goal (ended before {max_steps} steps)", "",
             "| algorithm | runs that reached it | first episode at the goal, per run | share of episodes at the goal |",
             "|---|---|---|---|"]  # fmt: skip
    rows = []
    for algo in algos or ALGOS:
        runs = complete_runs(table, task, algo)
        if not runs:
            continue
        firsts = [first_goal_episode(r["lengths"], max_steps) for r in runs]
        share = np.mean([np.mean(np.array(r["lengths"]) < max_steps) for r in runs])
        rows.append(
            f"| {algo} | {sum(f is not None for f in firsts)} of {len(runs)} | "
            f"{', '.join('never' if f is None else str(f) for f in firsts)} | {share:.0%} |"
        )
    return lines + rows if rows else []


def time_limit_table(
    table: Table, task: str = "LunarLander-v3", last: int = 1000, algos: list[str] | None = None
) -> list[str]:
    """LunarLander: how many of each run's last ``last`` episodes ran into the time limit (a lander that
    hovers or keeps firing on the ground instead of coming to rest)."""
    max_steps = gym.spec(task).max_episode_steps
    lines = ["", f"{task}: share of the last {last} episodes that ran to the time limit ({max_steps} steps)", "",
             "| algorithm | per run (seed order) | mean |", "|---|---|---|"]  # fmt: skip
    rows = []
    for algo in algos or ALGOS:
        runs = complete_runs(table, task, algo)
        if runs:
            shares = [float(np.mean(np.array(r["lengths"][-last:]) >= max_steps)) for r in runs]
            rows.append(f"| {algo} | {', '.join(f'{s:.0%}' for s in shares)} | {np.mean(shares):.0%} |")
    return lines + rows if rows else []


def complete_runs(table: Table, task: str, algo: str) -> list[dict[str, Any]]:
    """The finished runs of one task and algorithm, in seed order."""
    return sorted((r for r in table.get((task, algo), []) if r["complete"]), key=lambda r: r["seed"])


def whole_budget_runs(table: Table, task: str, algo: str) -> list[dict[str, Any]]:
    """The finished runs of a continuous-control task at its whole step budget (not the shorter attempts)."""
    return [r for r in complete_runs(table, task, algo) if r["budget_steps"] >= STEPS[task]]


def running_mean(values: list[float], window: int) -> np.ndarray:
    """Mean of the last ``window`` values at each episode (fewer at the start)."""
    cumsum = np.cumsum(np.insert(np.asarray(values, dtype=np.float64), 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(0, idx - window)
    return (cumsum[idx] - cumsum[lo]) / (idx - lo)


def plan(
    variants: dict[str, dict[str, Any]],
    tasks: list[str] | None = None,
    algos: list[str] | None = None,
    seeds: list[int] | None = None,
) -> list[tuple[str, str, int]]:
    """The (task, variant, seed) runs to do, task by task, then seed by seed: with ``seeds``, every selected
    variant on every selected task; without, the runs the variants file lists. ``tasks`` defaults to those
    the selected variants have runs on, ``algos`` to every variant."""
    algos = algos or list(variants)
    tasks = tasks or [t for t in TASKS if any(t in variants[a].get("runs", {}) for a in algos)]
    jobs = []
    for task in tasks:
        counts = {a: len(seeds) if seeds is not None else variants[a].get("runs", {}).get(task, 0) for a in algos}
        for i in range(max(counts.values(), default=0)):
            jobs += [(task, a, seeds[i] if seeds is not None else i) for a in algos if i < counts[a]]
    return jobs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--variants",
        type=Path,
        default=DEFAULT_VARIANTS,
        help="the variants file (YAML: name, zoo algorithm, overrides, stored runs); default %(default)s",
    )
    parser.add_argument(
        "--tasks",
        nargs="+",
        default=None,
        choices=TASKS,
        metavar="TASK",
        help=f"default: those the variants have runs on; one of {', '.join(TASKS)}",
    )
    parser.add_argument(
        "--algos", nargs="+", default=None, metavar="VARIANT", help="variant names of the variants file (default: all of them)"
    )
    parser.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        default=None,
        help="run every selected variant on every selected task with these seeds (default: the variants file's runs)",
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=None, help="override the paper's budget (smoke tests)")
    parser.add_argument("--steps", type=int, default=None, help="override the step budget of the continuous-control tasks")
    parser.add_argument("--results", type=Path, default=DEFAULT_RESULTS)
    parser.add_argument("--report", action="store_true", help="print the tables and write the plots, run nothing")
    parser.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures")
    args = parser.parse_args()  # fmt: skip
    variants = load_variants(args.variants)
    unknown = sorted(set(args.algos or []) - set(variants))
    if unknown:
        parser.error(f"no variant {', '.join(unknown)} in {args.variants}")
    if args.report:
        print(report(args.results, args.figures, args.variants))
        return
    jobs = [
        (task, algo, seed, str(args.results), args.steps if task in STEPS else args.episodes, str(args.variants))
        for task, algo, seed in plan(variants, args.tasks, args.algos, args.seeds)
        if not is_complete(
            result_path(args.results, task, algo, seed),
            step_budget(task, algo, args.variants, args.steps) if task in STEPS else None,
        )
    ]
    print(f"{len(jobs)} runs to do", flush=True)
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        for line in pool.imap_unordered(_run_star, jobs):
            print(line, flush=True)


if __name__ == "__main__":
    main()
