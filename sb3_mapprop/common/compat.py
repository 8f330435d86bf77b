"""Loading zips saved by sb3-mapprop 0.1.0, whose pickled objects name the flat module layout."""

from __future__ import annotations

import contextlib
import importlib
import sys
from collections.abc import Iterator

# 0.1.0's module -> where it lives now
LEGACY_MODULES = {
    "sb3_mapprop.policies": "sb3_mapprop.common.policies",
    "sb3_mapprop.traces": "sb3_mapprop.common.traces",
    "sb3_mapprop.coagent": "sb3_mapprop.common.coagent",
    "sb3_mapprop.backends": "sb3_mapprop.common.backends",
    "sb3_mapprop.buffers": "sb3_mapprop.common.buffers",
    "sb3_mapprop.optim": "sb3_mapprop.common.optim",
    "sb3_mapprop.asynchronous": "sb3_mapprop.async_mapprop.state",
}


@contextlib.contextmanager
def legacy_modules() -> Iterator[None]:
    """While inside, 0.1.0's module names resolve to their new modules (for cloudpickle); removed on exit."""
    added = [name for name in LEGACY_MODULES if name not in sys.modules]
    for name in added:
        sys.modules[name] = importlib.import_module(LEGACY_MODULES[name])
    try:
        yield
    finally:
        for name in added:
            sys.modules.pop(name, None)
