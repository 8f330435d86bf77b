"""Shared pieces of the benchmarks: an episode budget, the paper's metric, result files."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from stable_baselines3.common.callbacks import BaseCallback

HYPERPARAMS = Path(__file__).resolve().parent.parent / "hyperparams" / "mapprop.yml"
# the algorithms of the paper's comparison: its table and its learning curves
PAPER_ALGOS = ("mapprop", "mapprop_n0", "a2c", "ppo")


def mapprop_kwargs(env_id: str) -> dict[str, Any]:
    """``hyperparams/mapprop.yml``'s entry for ``env_id`` as ``MAPProp`` keyword arguments (without the
    zoo-only keys: budget, policy name, env count, wrappers)."""
    hp = yaml.safe_load(HYPERPARAMS.read_text())[env_id]
    for key in ("n_timesteps", "policy", "n_envs", "env_wrapper"):
        hp.pop(key, None)
    return hp


class EpisodeBudget(BaseCallback):
    """
    Records every finished episode's return (from the Monitor wrapper) and stops training once
    ``n_episodes`` have finished.

    :param n_episodes: the episode budget
    :param on_progress: called with this callback every ``every`` finished episodes (partial results)
    :param every: episodes between two ``on_progress`` calls
    :param on_checkpoint: called with this callback at the first rollout start after an ``on_progress``
        call, once the update of the episode's last step is done (a clean point to save the model)
    :param returns: returns of episodes already run (a resumed run); they count towards the budget
    :param lengths: lengths of those episodes
    """

    def __init__(
        self,
        n_episodes: int,
        on_progress: Callable[[EpisodeBudget], None] | None = None,
        every: int = 100,
        on_checkpoint: Callable[[EpisodeBudget], None] | None = None,
        returns: list[float] | None = None,
        lengths: list[int] | None = None,
    ) -> None:
        super().__init__()
        self.n_episodes = n_episodes
        self.on_progress = on_progress
        self.every = every
        self.on_checkpoint = on_checkpoint
        self.returns: list[float] = list(returns or [])
        self.lengths: list[int] = list(lengths or [])
        if len(self.returns) != len(self.lengths):
            raise ValueError(f"returns and lengths must have the same length, got {len(self.returns)} and {len(self.lengths)}")
        self._checkpoint_due = False

    def _on_rollout_start(self) -> None:
        if self._checkpoint_due and self.on_checkpoint is not None:
            self.on_checkpoint(self)
        self._checkpoint_due = False

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            episode = info.get("episode")
            if episode is not None and len(self.returns) < self.n_episodes:
                self.returns.append(float(episode["r"]))
                self.lengths.append(int(episode["l"]))
                if len(self.returns) % self.every == 0:
                    self._checkpoint_due = True
                    if self.on_progress is not None:
                        self.on_progress(self)
        return len(self.returns) < self.n_episodes


def paper_metric(runs: list[list[float]]) -> tuple[float, float]:
    """
    The paper's Table 1 metric: per run the mean of all its episode returns, then the mean and the
    population standard deviation (ddof 0) of those over runs.
    """
    per_run = np.array([np.mean(r) for r in runs], dtype=np.float64)
    return float(per_run.mean()), float(per_run.std(ddof=0))


def host() -> str:
    """The CPU numba compiles the kernels for (with AVX-512 or not): float32 sums vectorise to its width,
    so runs of the same seed follow the same trajectory only on the same kind of CPU."""
    import llvmlite.binding as llvm

    avx512 = bool(llvm.get_host_cpu_features().get("avx512f", False))
    return f"{llvm.get_host_cpu_name()}{' avx512' if avx512 else ''}"


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write a result file so that a crash never leaves half of one behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


class EpisodeLog(BaseCallback):
    """
    Records every finished training episode's return and length (from the Monitor wrapper) of a run with a
    step budget (``learn``'s total_timesteps stops it), and offers a checkpoint every ``every`` env steps.

    :param on_checkpoint: called with this callback at the first rollout start at least ``every`` steps
        after the previous call (after the update: a clean point to save the model)
    :param every: env steps between two checkpoints
    :param returns: returns of episodes already run (a resumed run)
    :param lengths: lengths of those episodes
    """

    def __init__(
        self,
        on_checkpoint: Callable[[EpisodeLog], None] | None = None,
        every: int = 100_000,
        returns: list[float] | None = None,
        lengths: list[int] | None = None,
    ) -> None:
        super().__init__()
        self.on_checkpoint = on_checkpoint
        self.every = every
        self.returns: list[float] = list(returns or [])
        self.lengths: list[int] = list(lengths or [])
        if len(self.returns) != len(self.lengths):
            raise ValueError(f"returns and lengths must have the same length, got {len(self.returns)} and {len(self.lengths)}")
        self._next_checkpoint = 0

    def _on_training_start(self) -> None:
        self._next_checkpoint = self.num_timesteps + self.every

    def _on_rollout_start(self) -> None:
        if self.on_checkpoint is not None and self.num_timesteps >= self._next_checkpoint:
            self.on_checkpoint(self)
            self._next_checkpoint = self.num_timesteps + self.every

    def _on_step(self) -> bool:
        # ARS steps its envs inside evaluate_policy, which hands the callback no infos
        for info in self.locals.get("infos", ()):
            episode = info.get("episode")
            if episode is not None:
                self.returns.append(float(episode["r"]))
                self.lengths.append(int(episode["l"]))
        return True

    def _on_rollout_end(self) -> None:
        if "infos" not in self.locals:
            # ARS: one iteration's episodes (of its perturbed policies), the Monitor's returns
            for episode in self.model.ep_info_buffer:
                self.returns.append(float(episode["r"]))
                self.lengths.append(int(episode["l"]))
