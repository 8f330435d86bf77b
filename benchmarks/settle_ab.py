"""The compiled settle of this checkout against another checkout's, in one process: same networks and inputs,
whether the outputs are bit-identical, and the best microseconds per call of each, alternating.

    git worktree add /tmp/base HEAD~1
    python -m benchmarks.settle_ab --baseline /tmp/base --copy-dir /tmp/settle_ab

The other checkout's ``sb3_mapprop/common/kernel.py`` is copied into ``--copy-dir`` and imported from there as a
module of its own (numba caches its compiled code next to the copy, so a rerun with the same directory
skips the compilation). Networks: ``benchmarks.kernel_speed``'s CartPole actor and critic, N = 20.
"""

from __future__ import annotations

import argparse
import importlib
import shutil
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np
import torch as th

from benchmarks.kernel_speed import N_SETTLE, networks
from sb3_mapprop.common import kernel


def load_copy(root: str, copy_dir: str) -> ModuleType:
    """``root``'s ``sb3_mapprop/common/kernel.py`` as the module ``kernel_baseline`` (copied into ``copy_dir``)."""
    target = Path(copy_dir)
    target.mkdir(parents=True, exist_ok=True)
    source = Path(root) / "sb3_mapprop" / "kernel.py"
    copy = target / "kernel_baseline.py"
    if not copy.exists() or copy.read_bytes() != source.read_bytes():
        shutil.copyfile(source, copy)
    sys.path.insert(0, str(target))
    return importlib.import_module("kernel_baseline")


def best_us(mod: ModuleType, args: tuple, h: np.ndarray, work: np.ndarray, calls: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            work[:] = h
            mod.settle(*args)
        best = min(best, (time.perf_counter() - start) / calls)
    return 1e6 * best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", required=True, help="root of the other checkout")
    parser.add_argument("--copy-dir", default="/tmp/settle_ab")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    th.set_num_threads(1)
    base = load_copy(args.baseline, args.copy_dir)
    print("| network | batch | identical | baseline us | this us | baseline / this |")
    print("|---|---|---|---|---|---|")
    for name, net in zip(("actor", "critic"), networks(), strict=True):
        k = kernel.KernelNetwork(net)
        steps = (0.5 * k.variances).astype(np.float32)
        for batch in args.batches:
            x = np.random.default_rng(0).standard_normal((batch, 4)).astype(np.float32)
            h, _, idx, val = k.sample(x, np.random.default_rng(1))

            def call_args(hidden: np.ndarray, k=k, x=x, idx=idx, val=val, steps=steps) -> tuple:
                return (x, k.Ws, k.bs, hidden, k.offs, k.uoffs, k.variances, steps, k.act, k.head, idx, val,
                        k.temperature, k.out_var, N_SETTLE, k._no_noise)  # fmt: skip

            h_base, h_this = h.copy(), h.copy()
            out_base, out_this = base.settle(*call_args(h_base)), kernel.settle(*call_args(h_this))
            same = np.array_equal(h_base, h_this) and all(
                np.array_equal(a, b) for a, b in zip(out_base, out_this, strict=True)
            )
            times: dict[str, list[float]] = {"base": [], "this": []}
            for _ in range(2):  # alternating: baseline, this, baseline, this
                for label, mod in (("base", base), ("this", kernel)):
                    work = h.copy()
                    times[label].append(best_us(mod, call_args(work), h, work, args.calls, args.repeats))
            tb, tt = min(times["base"]), min(times["this"])
            print(f"| {name} | {batch} | {same} | {tb:.2f} | {tt:.2f} | {tb / tt:.2f} |")


if __name__ == "__main__":
    main()
