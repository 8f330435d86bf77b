"""The kernels' on-disk cache follows every source a compiled function is built from (``sb3_mapprop.common.jit``).

numba's own cache checks only the file that defines a function: a kernel calling into another file kept
running the old callee after that file changed. Here a package of two small modules, a caller and its
callees in another file, is run in fresh processes before and after the callees change.
"""

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

import sb3_mapprop.common.jit as jit

ROOT = Path(__file__).resolve().parents[1]

CALLEE = """
from sb3_mapprop.common.jit import njit


@njit(cache=True, inline="always")
def inlined():
    return {inlined}


@njit(cache=True)
def linked():
    return {linked}
"""

CALLER = """
from sb3_mapprop.common import callee
from sb3_mapprop.common.jit import njit


@njit(cache=True)
def total():
    return callee.inlined() + callee.linked()
"""


def make_package(root: Path, inlined: int, linked: int) -> None:
    common = root / "sb3_mapprop" / "common"
    common.mkdir(parents=True, exist_ok=True)
    (root / "sb3_mapprop" / "__init__.py").write_text("")
    (common / "__init__.py").write_text("")
    shutil.copyfile(jit.__file__, common / "jit.py")
    (common / "callee.py").write_text(CALLEE.format(inlined=inlined, linked=linked))
    (common / "caller.py").write_text(CALLER)


def run_total(root: Path) -> tuple[int, str]:
    """``caller.total()`` in a fresh process that imports the package at ``root``, and its stderr."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env["PYTHONPATH"] = str(root)
    done = subprocess.run(
        [sys.executable, "-c", "from sb3_mapprop.common.caller import total; print(total())"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return int(done.stdout.split()[-1]), done.stderr


def cache_dirs(root: Path, stem: str) -> list[str]:
    pycache = root / "sb3_mapprop" / "common" / "__pycache__"
    return sorted(p.name for p in pycache.glob(f"numba-{stem}-*"))


def test_a_callee_changed_in_another_file_is_seen_by_a_fresh_process(tmp_path):
    make_package(tmp_path, inlined=1, linked=10)
    value, err = run_total(tmp_path)
    assert value == 11
    assert err.count(jit.NOTICE) == 1  # once, although three functions compiled
    first = cache_dirs(tmp_path, "caller")
    assert len(first) == 1 and list((tmp_path / "sb3_mapprop/common/__pycache__" / first[0]).glob("*.nbi"))

    value, err = run_total(tmp_path)
    assert value == 11
    assert jit.NOTICE not in err  # loaded from the cache: nothing compiled

    make_package(tmp_path, inlined=2, linked=20)  # the caller's file is unchanged
    value, err = run_total(tmp_path)
    assert value == 22
    assert jit.NOTICE in err
    assert len(cache_dirs(tmp_path, "caller")) == 2  # the first one is kept while recent

    make_package(tmp_path, inlined=1, linked=10)  # back to the first sources: their cache is still valid
    value, err = run_total(tmp_path)
    assert value == 11
    assert jit.NOTICE not in err


def test_directories_of_other_sources_are_pruned_once_unused(tmp_path):
    make_package(tmp_path, inlined=1, linked=10)
    pycache = tmp_path / "sb3_mapprop" / "common" / "__pycache__"
    old, recent, other = (pycache / name for name in ("numba-caller-0old", "numba-caller-0recent", "numba-other-0old"))
    for d in (old, recent, other):
        d.mkdir(parents=True)
    hours_ago = time.time() - 2 * 3600
    for d in (old, other):
        os.utime(d, (hours_ago, hours_ago))
    assert run_total(tmp_path)[0] == 11
    assert not old.exists()  # this module's, unused for hours
    assert recent.exists()  # maybe in use by a running process
    assert other.exists()  # another module's


def test_every_compiled_function_of_the_package_uses_the_keyed_cache():
    from numba.core.dispatcher import Dispatcher

    from sb3_mapprop.common import async_kernel, buffers, kernel, optim

    checked = 0
    for module in (async_kernel, buffers, kernel, optim):
        for name, value in vars(module).items():
            if isinstance(value, Dispatcher) and value.py_func.__module__ == module.__name__:
                assert isinstance(value._cache, jit.KernelCache), f"{module.__name__}.{name}"
                checked += 1
    assert checked > 40
    # and nothing in the package compiles with numba's own decorators
    for path in (ROOT / "sb3_mapprop").rglob("*.py"):
        if path.name != "jit.py":
            text = path.read_text()
            assert not re.search(r"from numba import .*\bn?jit\b|numba\.n?jit\b", text), path


@pytest.mark.parametrize("module", ["kernel", "async_kernel", "optim", "buffers"])
def test_a_kernel_modules_key_covers_its_callees(module):
    import importlib

    mod = importlib.import_module(f"sb3_mapprop.common.{module}")
    reached = set(jit._reachable(mod))
    expected = {
        "kernel": {"sb3_mapprop.common.kernel", "sb3_mapprop.common.jit"},
        "async_kernel": {"sb3_mapprop.common.async_kernel", "sb3_mapprop.common.kernel", "sb3_mapprop.common.jit"},
        "optim": {"sb3_mapprop.common.optim", "sb3_mapprop.common.kernel", "sb3_mapprop.common.buffers"},
        "buffers": {"sb3_mapprop.common.buffers", "sb3_mapprop.common.jit"},
    }[module]
    assert expected <= reached
