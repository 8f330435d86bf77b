"""Small helpers of the SB3 glue: per-layer list validation and a windowed explained variance."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from stable_baselines3.common.utils import explained_variance


def non_finite_values(array: np.ndarray) -> list[float] | None:
    """The first few non-finite values of a float array (for an error message), None where it is finite or not float."""
    array = np.asarray(array)
    if array.dtype.kind != "f" or np.isfinite(array).all():
        return None
    flat = array.ravel()
    return flat[~np.isfinite(flat)][:3].tolist()


def check_positive_list(name: str, values: Sequence[float], length: int, minimum: float = 0.0) -> list[float]:
    """Validate a per-layer list: ``length`` numbers, all finite and > ``minimum``.

    :param name: the parameter's name, for the error message
    :param values: the list
    :param length: the number of layers it must cover
    :param minimum: the values must be above it
    :return: the values as floats
    """
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence | np.ndarray):
        raise ValueError(f"{name} must be a list of {length} numbers (one per layer, output last), got {values!r}")
    floats = []
    for v in values:
        # a numeric string is taken: PyYAML reads "1e-6" (no dot) as a string, as in RL-Zoo files
        if isinstance(v, str):
            try:
                v = float(v)
            except ValueError:
                raise ValueError(f"{name} must be a list of numbers, got {list(values)}") from None
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"{name} must be a list of numbers, got {list(values)}")
        floats.append(float(v))
    if len(floats) != length:
        raise ValueError(f"{name} must have {length} entries (one per layer, output last), got {len(floats)}: {floats}")
    if not all(np.isfinite(v) and v > minimum for v in floats):
        raise ValueError(f"{name} must be finite and > {minimum}, got {floats}")
    return floats


def _number(name: str, value: object, what: str) -> object:
    """A numeric string as its number (PyYAML reads ``1e3``, without a dot, as a string, as in RL-Zoo files and
    ``-params``); anything else as it is."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            raise ValueError(f"{name} must be {what}, got {value!r}") from None
    return value


def check_integer(name: str, value: object, minimum: int) -> int:
    """An integer hyperparameter (not a bool, not a float with a fraction, not inf or NaN) of at least ``minimum``;
    a numeric string is taken."""
    what = f"an integer >= {minimum}"
    value = _number(name, value, what)
    if (
        isinstance(value, (bool, np.bool_))
        or not isinstance(value, (int, float, np.integer, np.floating))
        or not np.isfinite(value)
        or value != int(value)
        or int(value) < minimum
    ):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return int(value)


def check_real(name: str, value: object, low: float = -np.inf, high: float = np.inf) -> float:
    """A finite real hyperparameter in ``[low, high]``; a numeric string is taken."""
    bounds = f" in [{low}, {high}]" if np.isfinite(high) else f" >= {low}" if np.isfinite(low) else ""
    value = _number(name, value, f"a finite number{bounds}")
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a finite number{bounds}, got {value!r}")
    if not (np.isfinite(value) and low <= value <= high):
        raise ValueError(f"{name} must be a finite number{bounds}, got {value!r}")
    return float(value)


def refuse_unsupported(owner: str, kwargs: dict[str, object], reasons: dict[str, str]) -> None:
    """A clear error for keyword arguments ``owner`` does not take, all of them in one message: the reason for
    known ones (other algorithms' or policies' arguments) in a ``ValueError``, Python's ``TypeError`` where
    every one is unknown.

    :param owner: the class name, for the message
    :param kwargs: the arguments left over
    :param reasons: why each known argument has no meaning here (or what to use instead)
    """
    known = [key for key in kwargs if key in reasons]
    unknown = sorted(key for key in kwargs if key not in reasons)
    if not known:
        if unknown:
            raise TypeError(f"{owner} got unexpected keyword arguments {unknown}")
        return
    if len(known) == 1 and not unknown:
        raise ValueError(f"{owner} does not take {known[0]}: {reasons[known[0]]}")
    # one line per argument: a reason may itself hold a semicolon
    lines = [f"  {key}: {reasons[key]}" for key in known] + [f"  {key}: not an argument of {owner}" for key in unknown]
    raise ValueError(f"{owner} does not take {', '.join(known + unknown)}:\n" + "\n".join(lines))


class WindowedExplainedVariance:
    """
    Explained variance of predicted values over the last ``window`` (value, return) pairs: a rollout of
    one step has no variance to explain. Recomputed once a tenth of the window is new.

    :param window: number of pairs kept (at least the size of one rollout)
    """

    def __init__(self, window: int) -> None:
        self._reset(int(window))

    def _reset(self, window: int) -> None:
        self.window = window
        self._pairs = np.zeros((2, self.window), dtype=np.float32)
        self._filled = 0
        self._pos = 0
        self._fresh = self.window
        self.value = float("nan")

    def update(self, values: np.ndarray, returns: np.ndarray) -> float:
        """Add a rollout's values and returns; :return: the explained variance over the window."""
        n = values.size
        if n > self.window:  # a rollout larger than the window: grow it, as before
            self._reset(n)
        if n == 1:  # the per-step default: skip the fancy indexing
            self._pairs[0, self._pos] = values.flat[0]
            self._pairs[1, self._pos] = returns.flat[0]
        else:
            idx = (self._pos + np.arange(n)) % self.window
            self._pairs[0, idx] = values.reshape(-1)
            self._pairs[1, idx] = returns.reshape(-1)
        self._pos = (self._pos + n) % self.window
        self._filled = min(self.window, self._filled + n)
        self._fresh += n
        if self._fresh >= self.window // 10:
            predicted, targets = self._pairs[:, : self._filled]
            self.value = float(explained_variance(predicted, targets))
            self._fresh = 0
        return self.value
