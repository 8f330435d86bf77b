"""``MAPProp.learn`` of this checkout against another checkout's, timed in one process, alternately: on a
machine whose speed drifts by tens of percent between runs, only times taken side by side compare.

The other checkout's ``sb3_mapprop`` is copied under the name ``sb3_mapprop_baseline`` (its imports
rewritten) and imported next to this one. Both train fresh models with the same settings and seed
(``benchmarks.plain_loop.make_model``: the YAML's CartPole or Acrobot settings, one env), ``--repeats``
times each, alternately; printed are the best and median microseconds per env step and whether the two
ended on identical weights.

    git worktree add /tmp/base HEAD~1
    python -m benchmarks.ab_learn --baseline /tmp/base --env CartPole-v1 --steps 3008 --repeats 7
"""

from __future__ import annotations

import argparse
import importlib
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import torch as th
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.common import mapprop_kwargs


def import_baseline(root: str, copy_dir: str | None = None) -> ModuleType:
    """``root``'s ``sb3_mapprop`` package, imported as ``sb3_mapprop_baseline``.

    :param copy_dir: where the copy goes; a file whose copy there is already the same is left untouched,
        so numba's cache there stays valid and a rerun skips the baseline's compilation (minutes)
    """
    parent = Path(copy_dir) if copy_dir else Path(tempfile.mkdtemp(prefix="ab_learn_"))
    target = parent / "sb3_mapprop_baseline"
    target.mkdir(parents=True, exist_ok=True)
    for source in (Path(root) / "sb3_mapprop").glob("*.py"):
        text = re.sub(r"\bsb3_mapprop\b", "sb3_mapprop_baseline", source.read_text())
        copy = target / source.name
        if not copy.exists() or copy.read_text() != text:
            copy.write_text(text)
    sys.path.insert(0, str(parent))
    return importlib.import_module("sb3_mapprop_baseline")


def build(package: ModuleType, env_id: str, seed: int, n_steps: int):
    kwargs = mapprop_kwargs(env_id) if env_id in ("CartPole-v1", "Acrobot-v1") else {}
    kwargs.update(n_steps=n_steps)
    env = make_vec_env(env_id, n_envs=1, seed=seed, vec_env_cls=package.LeanDummyVecEnv)
    return package.MAPProp("MlpPolicy", env, seed=seed, **kwargs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--baseline", required=True, help="root of the other checkout")
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--steps", type=int, default=3008)
    parser.add_argument("--n-steps", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--copy-dir", help="keep the baseline's copy (and its numba cache) here for reruns")
    args = parser.parse_args()
    th.set_num_threads(1)
    import sb3_mapprop

    packages = {"baseline": import_baseline(args.baseline, args.copy_dir), "this": sb3_mapprop}
    for package in packages.values():  # compile and warm up
        build(package, args.env, args.seed, args.n_steps).learn(300)
    times: dict[str, list[float]] = {name: [] for name in packages}
    models = {}
    for _ in range(args.repeats):
        for name, package in packages.items():
            model = build(package, args.env, args.seed, args.n_steps)
            start = time.perf_counter()
            model.learn(args.steps)
            times[name].append(1e6 * (time.perf_counter() - start) / args.steps)
            models[name] = model
    same = all(
        th.equal(a, b) for a, b in zip(models["baseline"].policy.parameters(), models["this"].policy.parameters(), strict=True)
    )
    print(f"{args.env}, {args.steps} steps, n_steps {args.n_steps}, {args.repeats} alternating repeats")
    print("| code | best us/step | median us/step |")
    print("|---|---|---|")
    for name, values in times.items():
        print(f"| {name} | {min(values):.1f} | {statistics.median(values):.1f} |")
    best = min(times["baseline"]) / min(times["this"])
    median = statistics.median(times["baseline"]) / statistics.median(times["this"])
    print(f"baseline / this: best {best:.3f}, median {median:.3f}; identical weights: {same}")


if __name__ == "__main__":
    main()
