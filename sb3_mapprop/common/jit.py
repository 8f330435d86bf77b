"""``njit`` for this package's kernels: numba's on-disk cache keyed by every source the compiled code comes from,
and a notice when a compilation starts.

numba stamps a cached function with its own file only, while the machine code of a kernel includes every
numba function it calls (inlined, or linked in). A kernel calling into another file would keep running the
old callee after that file alone changed. Here a function's cache directory, and the stamp numba checks,
are a hash of its module's source and of every module of this package reachable from it (through the
module's globals: imported modules, kernels, classes), with the package's, numba's and Python's versions.
Any change among them gives another directory, so code compiled from other sources is never loaded.
Only this package's functions use this cache; numba's settings for everything else are untouched.

A constant imported by name (``from .kernel import _F0``) carries no module and is not followed: import
the module, or define the constant where it is used.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import sys
import time
import types
from importlib import metadata

import numba
from numba.core import caching
from numba.core.dispatcher import Dispatcher

_PACKAGE = __name__.partition(".")[0]
_PREFIX = "numba-"
# a directory of other sources is removed once nothing wrote to it for this long (a process still running
# those sources then recompiles what it had not loaded yet: numba recreates a directory it saves into)
_STALE_AFTER_S = 3600.0
NOTICE = (
    "sb3_mapprop: compiling the MAP-propagation kernels, once per install and network depth "
    "(about a minute, longer on a busy machine; cached on disk afterwards)..."
)
_noticed = False


def _version() -> str:
    try:
        return metadata.version(_PACKAGE.replace("_", "-"))
    except metadata.PackageNotFoundError:
        return "unknown"


def _home(obj) -> str | None:
    """The name of the package module that ``obj`` is or was defined in, else None."""
    name: object
    if isinstance(obj, types.ModuleType):
        name = obj.__name__
    elif isinstance(obj, Dispatcher):
        name = obj.py_func.__module__
    else:
        try:
            name = getattr(obj, "__module__", None)
        except Exception:  # an object whose attribute lookup itself fails: not ours
            return None
    if isinstance(name, str) and (name == _PACKAGE or name.startswith(_PACKAGE + ".")):
        return name
    return None


def _reachable(module: types.ModuleType) -> dict[str, str]:
    """``{module name: source file}`` of ``module`` and every package module reachable through globals."""
    found = {module.__name__: str(module.__file__)}
    todo = [module]
    while todo:
        for value in list(vars(todo.pop()).values()):
            name = _home(value)
            if name is None or name in found or name not in sys.modules:
                continue
            dep = sys.modules[name]
            path = getattr(dep, "__file__", None)
            if not isinstance(path, str):  # a namespace package: no code
                continue
            found[name] = path
            todo.append(dep)
    return found


def sources_key(py_func) -> str:
    """The hash naming ``py_func``'s cache: its module's reachable sources and the versions."""
    digest = hashlib.sha256()
    digest.update(f"{_version()} numba {numba.__version__} python {sys.version}".encode())
    for name, path in sorted(_reachable(sys.modules[py_func.__module__]).items()):
        stat = os.stat(path)
        digest.update(f"\0{name}\0".encode() + _file_hash(path, stat.st_mtime_ns, stat.st_size))
    return digest.hexdigest()[:20]


@functools.cache
def _file_hash(path: str, mtime_ns: int, size: int) -> bytes:  # keyed on the stat too: an edited file is read again
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).digest()


class _KeyedLocator(caching._CacheLocator):
    """numba's own locator's directory (``NUMBA_CACHE_DIR``, else ``__pycache__``, else the user's cache),
    with a subdirectory per module and sources key; the key is also the stamp numba checks."""

    def __init__(self, inner: caching._CacheLocator, module_file: str, key: str) -> None:
        self._inner = inner
        self._key = key
        self._base = inner.get_cache_path()
        self._stem = os.path.splitext(os.path.basename(module_file))[0]
        self._path = os.path.join(self._base, f"{_PREFIX}{self._stem}-{key}")

    def get_cache_path(self) -> str:
        return self._path

    def get_source_stamp(self) -> str:
        return self._key

    def get_disambiguator(self) -> str:
        return self._inner.get_disambiguator()

    def prune(self) -> None:
        """Remove this module's directories of other sources that nothing wrote to recently."""
        head = f"{_PREFIX}{self._stem}-"
        now = time.time()
        try:
            entries = list(os.scandir(self._base))
        except OSError:
            return
        for entry in entries:
            if not entry.name.startswith(head) or entry.path == self._path:
                continue
            try:
                if entry.is_dir() and now - entry.stat().st_mtime > _STALE_AFTER_S:
                    shutil.rmtree(entry.path, ignore_errors=True)
            except OSError:
                pass


class _KeyedImpl(caching.CompileResultCacheImpl):
    _inner_locators = (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator, caching.UserWideCacheLocator)

    def __init__(self, py_func) -> None:  # numba's CacheImpl.__init__, with the module's file and the keyed locator
        self._lineno = py_func.__code__.co_firstlineno
        module_file = getattr(sys.modules.get(py_func.__module__), "__file__", None)
        if module_file is None:
            raise RuntimeError(f"cannot cache {py_func.__qualname__!r}: its module {py_func.__module__!r} has no file")
        for cls in self._inner_locators:
            inner = cls.from_function(py_func, module_file)
            if inner is not None:
                break
        else:
            raise RuntimeError(f"cannot cache {py_func.__qualname__!r}: no writable cache directory for {module_file!r}")
        self._locator = _KeyedLocator(inner, module_file, sources_key(py_func))
        modname = os.path.splitext(os.path.basename(module_file))[0]
        self._filename_base = self.get_filename_base(f"{modname}.{py_func.__qualname__}", getattr(sys, "abiflags", ""))


class KernelCache(caching.FunctionCache):
    """numba's function cache in the keyed directory; a miss (a compilation follows) prints :data:`NOTICE`
    once per process and clears this module's directories of older sources."""

    _impl_class = _KeyedImpl

    def load_overload(self, sig, target_context):
        result = super().load_overload(sig, target_context)
        if result is None and self._enabled:
            _notice(self._impl.locator)
        return result


def _notice(locator: _KeyedLocator) -> None:
    global _noticed
    locator.prune()
    if not _noticed:
        _noticed = True
        print(NOTICE, file=sys.stderr, flush=True)


def njit(fn=None, *, cache: bool = False, **options):
    """``numba.njit`` with ``cache=True`` meaning :class:`KernelCache`."""
    if fn is None:
        return lambda f: njit(f, cache=cache, **options)
    dispatcher = numba.njit(**options)(fn)
    if cache:
        dispatcher._cache = KernelCache(dispatcher.py_func)
    return dispatcher
