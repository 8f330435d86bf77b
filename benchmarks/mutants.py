"""Does the test suite catch bugs? Apply small deliberate bugs (mutants), one at a time, to a scratch copy
of the repository and run the tests on it; a mutant the tests let through is a gap in the suite.

    python -m benchmarks.mutants                    # every mutant, the whole suite (-x), about an hour on 2 cores
    python -m benchmarks.mutants --only 3 7         # some of them
    python -m benchmarks.mutants --tests tests/test_algorithm.py

The scratch copy holds the tracked files of the working tree (``git ls-files``), so uncommitted edits count.
Each mutant (``benchmarks/mutants.yml``) is a literal text replacement; one whose text is no longer found is
reported as stale (the code changed: update the file).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import yaml

ROOT = Path(__file__).resolve().parent.parent


class Mutant(NamedTuple):
    description: str
    path: str
    old: str
    new: str


MUTANTS_FILE = Path(__file__).with_name("mutants.yml")


def load_mutants(path: Path = MUTANTS_FILE) -> list[Mutant]:
    """The mutants of a YAML file: a list of ``description``, ``path``, ``old``, ``new``."""
    return [Mutant(**entry) for entry in yaml.safe_load(path.read_text())]


def scratch_copy(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for name in files:
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    # numba's compiled kernels, keyed by their sources (sb3_mapprop.common.jit): valid for the unchanged copies
    for cache in (ROOT / "sb3_mapprop").rglob("__pycache__"):
        shutil.copytree(cache, dest / cache.relative_to(ROOT), dirs_exist_ok=True)


def run_tests(workdir: Path, tests: list[str], timeout: float) -> tuple[bool, float]:
    """:return: whether the suite failed (the mutant was caught), and the seconds it took."""
    start = time.perf_counter()
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    try:
        result = subprocess.run(cmd, cwd=workdir, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return True, time.perf_counter() - start  # a hang counts as caught
    return result.returncode != 0, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mutants", type=Path, default=MUTANTS_FILE, help="the mutants' YAML file")
    parser.add_argument("--only", type=int, nargs="+", help="mutant numbers (1-based) to run")
    parser.add_argument("--tests", nargs="+", default=["tests"], help="pytest arguments (default: the whole suite)")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per mutant")
    args = parser.parse_args()
    chosen = [(i, m) for i, m in enumerate(load_mutants(args.mutants), 1) if not args.only or i in args.only]
    with tempfile.TemporaryDirectory(prefix="mapprop-mutants-") as tmp:
        work = Path(tmp)
        scratch_copy(work)
        caught_before, _ = run_tests(work, args.tests, args.timeout)
        if caught_before:
            sys.exit("the suite fails without any mutant; fix it first")
        caught = stale = 0
        for number, mutant in chosen:
            target = work / mutant.path
            original = target.read_text()
            if mutant.old not in original:
                stale += 1
                print(f"{number:2d} STALE   {mutant.description} ({mutant.path}: text not found)", flush=True)
                continue
            target.write_text(original.replace(mutant.old, mutant.new, 1))
            # a mutated kernel source gives another numba cache key: it recompiles
            failed, seconds = run_tests(work, args.tests, args.timeout)
            target.write_text(original)
            caught += failed
            print(f"{number:2d} {'caught ' if failed else 'MISSED '} {mutant.description} ({seconds:.0f} s)", flush=True)
        tried = len(chosen) - stale
        print(f"caught {caught} of {tried} mutants ({stale} stale)")


if __name__ == "__main__":
    main()
