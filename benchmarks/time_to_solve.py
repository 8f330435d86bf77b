"""Wall-clock time to solve: seconds (and env steps) until the mean return of the last 20 episodes first
reaches the task's threshold, MAPProp with ``hyperparams/mapprop.yml`` against the RL Zoo's tuned PPO and
A2C, seeds interleaved in one process (one torch thread), so the machine's load is shared alike.

    python -m benchmarks.time_to_solve --tasks CartPole-v1 Acrobot-v1 --seeds 0 1 2 3 4
    python -m benchmarks.time_to_solve --report

Runs are kept in ``benchmarks/results/time_to_solve/`` and skipped when the command is run again. A run
that does not solve within the step cap counts as unsolved (its time is the cap's time).
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from benchmarks.common import host, write_json_atomic

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "time_to_solve"
TASKS = {"CartPole-v1": (475.0, 300_000), "Acrobot-v1": (-100.0, 300_000)}  # threshold, step cap
ALGOS = ("mapprop", "ppo", "a2c")
# variants: name -> (zoo algo, hyperparameter overrides); not run by default
VARIANTS = {
    "mapprop_8envs": ("mapprop", {"n_envs": 8}),
    "mapprop_4envs": ("mapprop", {"n_envs": 4}),
    "mapprop_2envs": ("mapprop", {"n_envs": 2}),
    "mapprop_1env": ("mapprop", {"n_envs": 1}),
}
WINDOW = 20


class SolveTimer(BaseCallback):
    """Stops training once the mean return of the last ``WINDOW`` episodes reaches ``threshold``."""

    def __init__(self, threshold: float) -> None:
        super().__init__()
        self.threshold = threshold
        self.returns: collections.deque[float] = collections.deque(maxlen=WINDOW)
        self.episodes = 0
        self.solved_at: tuple[float, int, int] | None = None

    def _on_training_start(self) -> None:
        self.start = time.perf_counter()

    def _on_step(self) -> bool:
        ended = False
        for info in self.locals["infos"]:
            if "episode" in info:
                self.returns.append(float(info["episode"]["r"]))
                self.episodes += 1
                ended = True
        # the mean moves only when an episode ends
        if ended and len(self.returns) == WINDOW and np.mean(self.returns) >= self.threshold:
            self.solved_at = (time.perf_counter() - self.start, self.num_timesteps, self.episodes)
            return False
        return True


def build(task: str, algo: str, seed: int, log_folder: str):
    """The model exactly as the zoo builds it from the hyperparameter files (wrappers, n_envs, schedules)."""
    import rl_zoo3.train

    from sb3_mapprop.zoo import register

    register()
    algo, overrides = VARIANTS.get(algo, (algo, {}))
    args = argparse.Namespace(algo=algo, env=task, seed=seed)
    config = str(ROOT / "hyperparams" / "mapprop.yml") if algo == "mapprop" else None
    manager = rl_zoo3.train.ExperimentManager(
        args,
        algo,
        task,
        log_folder,
        n_timesteps=0,
        eval_freq=-1,
        seed=seed,
        verbose=0,
        device="cpu",
        config=config,
        log_interval=-2,
        hyperparams=dict(overrides),
    )
    model, _ = manager.setup_experiment()
    return model, manager


def run_one(task: str, algo: str, seed: int) -> dict:
    threshold, cap = TASKS[task]
    with tempfile.TemporaryDirectory() as log_folder:
        model, manager = build(task, algo, seed, log_folder)
        timer = SolveTimer(threshold)
        begin = time.perf_counter()
        model.learn(cap, callback=[*manager.callbacks, timer], log_interval=None)
        wall = time.perf_counter() - begin
        model.env.close()
    solved = timer.solved_at is not None
    seconds, steps, episodes = timer.solved_at if solved else (wall, model.num_timesteps, timer.episodes)
    return dict(
        task=task,
        algo=algo,
        seed=seed,
        solved=solved,
        seconds=seconds,
        steps=steps,
        episodes=episodes,
        n_envs=model.n_envs,
        threshold=threshold,
        cap=cap,
    )


def warm_up(task: str) -> None:
    """Compile and load every algorithm once (numba kernels, torch) before any run is timed."""
    for algo in ALGOS:
        with tempfile.TemporaryDirectory() as log_folder:
            model, _ = build(task, algo, 0, log_folder)
            model.learn(200)
            model.env.close()


def report(results: Path) -> None:
    from benchmarks.docs_tables import time_to_solve_table

    print("\n".join(time_to_solve_table(results)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=[*ALGOS, *VARIANTS])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    if args.report:
        report(args.results)
        return
    import torch as th

    th.set_num_threads(1)
    for task in args.tasks:
        warm_up(task)
        for seed in args.seeds:  # interleaved: every algorithm's seed k before any seed k + 1
            for algo in args.algos:
                path = args.results / f"{task}_{algo}_seed{seed}.json"
                if path.exists():
                    continue
                result = {**run_one(task, algo, seed), "host": host()}
                write_json_atomic(path, result)
                print(json.dumps(result), flush=True)
    report(args.results)


if __name__ == "__main__":
    main()
