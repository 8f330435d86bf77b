"""Rewrites of three kernel loops tried against the kernels as they are, each timed in one process (alternating,
best of the repeats) with an identical-output check: unsigned indices in the trace step and in Adam's loop (the
change that made the settle's element-wise loops vectorise), and the weights' transposes written row by row.

    python -m benchmarks.kernel_variants

None of them was kept (docs/results.md, "Speed: the compiled kernels alone"): they are here so the next attempt
starts from the measurement, not from the idea.
"""

from __future__ import annotations

import argparse
import re
import time
from collections.abc import Callable

import numpy as np
from numba import njit

from sb3_mapprop.common import kernel, optim
from sb3_mapprop.common.kernel import _F1, _FM

SIZES = ((4, 64), (64, 32), (32, 2))  # CartPole's actor: 4 inputs, hidden [64, 32], 2 actions


@njit(cache=True, fastmath=_FM, error_model="numpy")
def trace_step_unsigned(x, h, offs, uoffs, sig, coef, decay, delta, Zw, Zb, Gw, Gb):
    """:func:`sb3_mapprop.common.kernel.trace_step` with every index unsigned (the same arithmetic in the same order)."""
    n_layers = len(Zw)
    n_env = x.shape[0]
    inv_env = _F1 / np.float32(n_env)
    width = 1
    for layer in range(n_layers):
        width = max(width, Zb[layer].shape[1])
    s = np.empty(width, dtype=np.float32)
    for layer in range(n_layers):
        zw, zb, gw, gb = Zw[layer], Zb[layer], Gw[layer], Gb[layer]
        fan_in, fan_out = np.uint64(zw.shape[1]), np.uint64(zw.shape[2])
        u0 = np.uint64(uoffs[layer])
        for e0 in range(n_env):
            e = np.uint64(e0)
            d = np.float32(decay[e])
            c = np.float32(coef[e])
            w = -np.float32(delta[e]) * inv_env
            for j in range(fan_out):
                s[j] = c * sig[e, u0 + j]
            for j in range(fan_out):
                z = d * zb[e, j] + s[j]
                zb[e, j] = z
                gb[j] = w * z if e0 == 0 else gb[j] + w * z
            for i in range(fan_in):
                xi = x[e, i] if layer == 0 else h[e, np.uint64(offs[layer - 1]) + i]
                if e0 == 0:
                    for j in range(fan_out):
                        z = d * zw[e, i, j] + xi * s[j]
                        zw[e, i, j] = z
                        gw[i, j] = w * z
                else:
                    for j in range(fan_out):
                        z = d * zw[e, i, j] + xi * s[j]
                        zw[e, i, j] = z
                        gw[i, j] += w * z


@njit(cache=True, fastmath={"nsz", "contract"}, error_model="numpy")
def adam_unsigned(p, g, m, v, beta1, beta2, step_size, bias2_sqrt, eps):
    """:func:`sb3_mapprop.common.optim._adam_f32` with an unsigned index."""
    one_m_b1 = np.float32(1.0 - beta1)
    b2 = np.float32(beta2)
    one_m_b2 = np.float32(1.0 - beta2)
    neg_step = np.float32(-step_size)
    b2s = np.float32(bias2_sqrt)
    e = np.float32(eps)
    zero = np.float32(0.0)
    for j in range(p.size):
        i = np.uint64(j)
        gi = g[i]
        mi = m[i] + (gi - m[i]) * one_m_b1
        g2 = gi * gi if abs(gi) > optim._TINY_GRAD else zero
        vi = v[i] * b2 + one_m_b2 * g2
        mi = mi if abs(mi) > optim._TINY else zero
        vi = vi if vi > optim._TINY else zero
        m[i] = mi
        v[i] = vi
        p[i] += neg_step * mi / (np.sqrt(vi) / b2s + e)


@njit(cache=True, fastmath=_FM, error_model="numpy")
def transposed_columns(Ws, feedback):
    """:func:`sb3_mapprop.common.kernel._transposed` writing each transpose row by row (unsigned indices)."""
    out = []
    for layer in range(len(Ws)):
        W = Ws[layer]
        if W.shape[1] >= 8 and (layer == 0 or not feedback):
            out.append(np.empty((0, 0), dtype=np.float32))
        else:
            fan_in, fan_out = W.shape
            WT = np.empty((fan_out, fan_in), dtype=np.float32)
            for j in range(np.uint64(fan_out)):
                for i in range(np.uint64(fan_in)):
                    WT[j, i] = W[i, j]
            out.append(WT)
    return out


def _make_transpose_loop(fn):
    @njit
    def loop(Ws, n):  # inside compiled code: the list of transposes is not boxed for Python each call
        total = 0.0
        for _ in range(n):
            total += fn(Ws, True)[1][0, 0]
        return total

    return loop


def trace_args(n_env: int, seed: int = 0) -> tuple:
    rng = np.random.default_rng(seed)
    n_h = sum(b for _, b in SIZES[:-1])
    return (
        rng.standard_normal((n_env, SIZES[0][0])).astype(np.float32),
        rng.standard_normal((n_env, n_h)).astype(np.float32),
        np.array([0, 64, 96], np.int64),
        np.array([0, 64, 96, 98], np.int64),
        rng.standard_normal((n_env, 98)).astype(np.float32),
        np.ones(n_env, np.float32),
        np.full(n_env, 0.93, np.float32),
        rng.standard_normal(n_env).astype(np.float32),
        tuple(rng.standard_normal((n_env, a, b)).astype(np.float32) for a, b in SIZES),
        tuple(rng.standard_normal((n_env, b)).astype(np.float32) for _, b in SIZES),
        tuple(np.zeros((a, b), np.float32) for a, b in SIZES),
        tuple(np.zeros(b, np.float32) for _, b in SIZES),
    )


def adam_args(n: int = 2048) -> tuple:
    rng = np.random.default_rng(0)
    p, g, m = (rng.standard_normal(n).astype(np.float32) * s for s in (1.0, 1e-3, 1e-4))
    v = np.abs(rng.standard_normal(n).astype(np.float32)) * np.float32(1e-8)
    return p, g, m, v, 0.9, 0.999, 1e-5, 0.5, 1e-9


def best_us(fn: Callable[[], object], calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def compare(name: str, current: Callable[[], object], variant: Callable[[], object], calls: int, repeats: int) -> None:
    times: dict[str, list[float]] = {"current": [], "variant": []}
    for _ in range(repeats):
        times["current"].append(best_us(current, calls))
        times["variant"].append(best_us(variant, calls))
    a, b = min(times["current"]), min(times["variant"])
    print(f"| {name} | {a:.2f} | {b:.2f} | {a / b:.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print("| loop | current us | variant us | current / variant |")
    print("|---|---|---|---|")
    for n_env in (1, 8):
        a, b = trace_args(n_env), trace_args(n_env)
        for _ in range(30):
            kernel.trace_step(*a)
            trace_step_unsigned(*b)
        same = all(np.array_equal(x, y) for x, y in zip(a[8] + a[9] + a[10] + a[11], b[8] + b[9] + b[10] + b[11], strict=True))
        assert same, "the unsigned trace step gave other values"
        compare(f"trace step, one network, batch {n_env} (with the call)", lambda a=a: kernel.trace_step(*a),
                lambda b=b: trace_step_unsigned(*b), 5000, args.repeats)  # fmt: skip
    a, b = adam_args(), adam_args()
    for _ in range(50):
        optim._adam_f32(*a)
        adam_unsigned(*b)
    assert all(np.array_equal(x, y) for x, y in zip(a[:4], b[:4], strict=True)), "unsigned Adam gave other values"
    compare(
        "Adam, 2048 parameters (with the call)", lambda: optim._adam_f32(*a), lambda: adam_unsigned(*b), 20000, args.repeats
    )
    rng = np.random.default_rng(0)
    Ws = tuple(rng.standard_normal(shape).astype(np.float32) for shape in SIZES)
    assert all(np.array_equal(x, y) for x, y in zip(kernel._transposed(Ws, True), transposed_columns(Ws, True), strict=True))
    now, col = _make_transpose_loop(kernel._transposed), _make_transpose_loop(transposed_columns)
    now(Ws, 1)
    col(Ws, 1)
    compare(
        "the settle's transposes, 1000 in one call (us per 1000)",
        lambda: now(Ws, 1000),
        lambda: col(Ws, 1000),
        20,
        args.repeats,
    )
    fresh = njit(fastmath={"nsz", "contract"}, error_model="numpy")(optim._adam_f32.py_func)
    fresh(*adam_args())
    code = next(iter(fresh.inspect_asm().values()))
    n_ymm = len(re.findall("ymm", code))
    print(f"\nAdam's loop as it is: {code.count('vsqrtps')} vsqrtps, {n_ymm} ymm operands (vectorised already)")


if __name__ == "__main__":
    main()
