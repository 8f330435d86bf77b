"""Shared pieces of the benchmarks: an episode budget, the paper's metric, result files."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback


class EpisodeBudget(BaseCallback):
    """
    Records every finished episode's return (from the Monitor wrapper) and stops training once
    ``n_episodes`` have finished.

    :param n_episodes: the episode budget
    :param on_progress: called with this callback every ``every`` finished episodes (partial results)
    :param every: episodes between two ``on_progress`` calls
    """

    def __init__(self, n_episodes: int, on_progress: Callable[["EpisodeBudget"], None] | None = None, every: int = 100) -> None:
        super().__init__()
        self.n_episodes = n_episodes
        self.on_progress = on_progress
        self.every = every
        self.returns: list[float] = []
        self.lengths: list[int] = []

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            episode = info.get("episode")
            if episode is not None and len(self.returns) < self.n_episodes:
                self.returns.append(float(episode["r"]))
                self.lengths.append(int(episode["l"]))
                if self.on_progress is not None and len(self.returns) % self.every == 0:
                    self.on_progress(self)
        return len(self.returns) < self.n_episodes


def paper_metric(runs: list[list[float]]) -> tuple[float, float]:
    """
    The paper's Table 1 metric: per run the mean of all its episode returns, then the mean and the
    population standard deviation (ddof 0) of those over runs.
    """
    per_run = np.array([np.mean(r) for r in runs], dtype=np.float64)
    return float(per_run.mean()), float(per_run.std(ddof=0))


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write a result file so that a crash never leaves half of one behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
