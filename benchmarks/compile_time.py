"""Cold-start cost: how long the first ``learn`` takes on a machine whose numba cache is empty, and which
compiled functions that time goes to (their own compile time, callees excluded, and how many type
signatures each was compiled for).

    python -m benchmarks.compile_time --env CartPole-v1 --mode online gae async --steps 200

Every run uses a fresh, empty cache directory (``NUMBA_CACHE_DIR``, set before numba is imported), so the
figures are what a new install pays once; a second process then times the same runs loading that cache.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict


def _run(envs: list[str], modes: list[str], steps: int) -> dict:
    """The measured part (in a child process whose cache directory is already set)."""
    from numba.core import event

    from sb3_mapprop import MAPProp

    own: dict[str, float] = defaultdict(float)
    signatures: dict[str, set[str]] = defaultdict(set)
    stack: list[list] = []  # [name, start, time spent in nested compilations]

    class _Listener(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            stack.append([ev.data["dispatcher"].py_func.__qualname__, time.perf_counter(), 0.0])

        def on_end(self, ev: event.Event) -> None:
            name, start, nested = stack.pop()
            took = time.perf_counter() - start
            own[name] += took - nested
            signatures[name].add(str(ev.data["args"]))
            if stack:
                stack[-1][2] += took

    passes: dict[str, float] = defaultdict(float)
    open_passes: list[tuple[str, float]] = []

    class _Passes(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            open_passes.append((ev.data["name"], time.perf_counter()))

        def on_end(self, ev: event.Event) -> None:
            name, start = open_passes.pop()
            passes[name.split(" [")[0]] += time.perf_counter() - start

    seconds = {}
    with event.install_listener("numba:compile", _Listener()), event.install_listener("numba:run_pass", _Passes()):
        for env in envs:
            for mode in modes:
                start = time.perf_counter()
                MAPProp("MlpPolicy", env, mode=mode, seed=0).learn(steps)
                seconds[f"{env} {mode}"] = time.perf_counter() - start
    return {
        "seconds": seconds,
        "own": dict(own),
        "signatures": {k: len(v) for k, v in signatures.items()},
        "passes": dict(passes),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", nargs="+", default=["CartPole-v1"])
    parser.add_argument("--mode", nargs="+", default=["online"], help="MAPProp's modes, run in this order")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--top", type=int, default=20)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(_run(args.env, args.mode, args.steps)))
        return
    command = [sys.executable, "-m", "benchmarks.compile_time", "--child", "--steps", str(args.steps)]
    command += ["--env", *args.env, "--mode", *args.mode]
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        results = []
        for _ in ("cold", "warm"):
            out = subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout
            results.append(json.loads(out.strip().splitlines()[-1]))
    cold, warm = results
    for name in cold["seconds"]:
        cold_s, warm_s = cold["seconds"][name], warm["seconds"][name]
        print(f"{name}: first learn({args.steps}) {cold_s:.1f} s cold, {warm_s:.2f} s from the cache")
    total = sum(cold["own"].values())
    print(f"compile time {total:.1f} s; by function (own time, callees excluded):")
    for fn, took in sorted(cold["own"].items(), key=lambda kv: -kv[1])[: args.top]:
        print(f"  {took:7.1f} s  {100 * took / total:5.1f}%  {cold['signatures'][fn]} sig  {fn}")
    print("by compiler pass (nested passes counted in each):")
    for name, took in sorted(cold["passes"].items(), key=lambda kv: -kv[1])[:8]:
        print(f"  {took:7.1f} s  {name}")


if __name__ == "__main__":
    main()
