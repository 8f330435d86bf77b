"""A lean CPU kernel for tiny batches: the same mathematics as :mod:`sb3_mapprop.common.coagent`, compiled.

The paper's online algorithm updates after every environment step (batch 1). There the cost of the
torch version is not arithmetic (about 0.4 MFLOP per step for two [64, 32] networks at N = 20) but the
dispatch of hundreds of tiny tensor operations. These numba functions run a whole settle, a whole
forward sample, or a whole trace update as one compiled call, on numpy views that share memory with
the torch parameters, so the torch optimizer and ``state_dict`` still see the same weights.

Only the softplus/relu hidden units with a softmax or linear Gaussian head are compiled; every other
configuration uses the torch path. ``tests/test_kernel.py`` holds the two implementations equal.

Layout: the hidden values of a sample are concatenated, ``h[:, offs[l]:offs[l+1]]`` is ``H^{l+1}``;
potentials and unit signals of all layers (output last) likewise with ``uoffs``.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, types
from numba.experimental import structref

HEAD_CATEGORICAL = 0
HEAD_GAUSSIAN = 1
ACT_SOFTPLUS = 0
ACT_RELU = 1

# Everything below is float32: every literal is one of these constants (a bare Python float is a
# float64 in numba and would promote the arithmetic it touches). The fast-math flags allow FMA
# contraction and fast reciprocals, not reassociation, so the range reductions below stay as written
# (the axpy loops vectorise without it).
_FM = {"nnan", "ninf", "nsz", "arcp", "contract", "afn"}
_FM_SUM = _FM | {"reassoc"}  # for reductions only: lets a sum vectorise (in another order)


def _with_slp(dispatcher):
    """Compile ``dispatcher`` (and what it compiles inside) with LLVM's SLP vectoriser, which numba leaves
    off by default (``NUMBA_SLP_VECTORIZE``): it turns the unrolled register blocks of :func:`_vm4` /
    :func:`_vm1` into vector instructions (4x there). Only this dispatcher's compilations see the
    setting; the global is restored after each."""
    compile_ = dispatcher.compile

    def compile_with_slp(sig):
        old = numba.config.SLP_VECTORIZE
        numba.config.SLP_VECTORIZE = 1
        try:
            return compile_(sig)
        finally:
            numba.config.SLP_VECTORIZE = old

    dispatcher.compile = compile_with_slp
    return dispatcher


def _kernel(fn=None, *, fastmath=_FM, inline="never"):
    """``njit`` (cached, float32 fast math without reassociation, numpy's error model: no division
    checks in the loops) with the SLP vectoriser on."""
    if fn is None:
        return lambda f: _kernel(f, fastmath=fastmath, inline=inline)
    return _with_slp(njit(cache=True, fastmath=fastmath, error_model="numpy", inline=inline)(fn))


@structref.register
class ArgBundleType(types.StructRef):
    """The numba type of an :class:`ArgBundle`: one per type of the tuple it holds."""

    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class ArgBundle(structref.StructRefProxy):
    """
    A compiled call's constant arguments (a nested tuple of arrays and scalars, ``items``), held as one object.

    numba converts each array argument on every call (about 0.1 us each): the per-step update's ~100 arrays
    cost about 10 us a call as arguments, one bundle of them about 1 us. The arrays are referenced, not
    copied, so in-place changes (an optimizer step, a rate refreshed) are seen. Made by :func:`make_bundle`.
    """


structref.define_proxy(ArgBundle, ArgBundleType, ["items"])


@njit(cache=True)
def make_bundle(items):
    """An :class:`ArgBundle` of ``items`` (compiled and cached per type, unlike the proxy's own constructor)."""
    return ArgBundle(items)


_F0 = np.float32(0.0)
_F1 = np.float32(1.0)
_HALF = np.float32(0.5)
# exp: Cody-Waite reduction by ln 2 and Cephes' expf polynomial (about 1 ulp on [-ln2/2, ln2/2])
_LOG2E = np.float32(1.4426950408889634)
_LN2_HI = np.float32(0.693359375)
_LN2_LO = np.float32(-2.12194440e-4)
_EXP_MIN = np.float32(-87.0)  # e^-87 = 1.6e-38 is still a normal float32: no denormals downstream
_E5 = np.float32(1.9875691500e-4)
_E4 = np.float32(1.3981999507e-3)
_E3 = np.float32(8.3334519073e-3)
_E2 = np.float32(4.1665795894e-2)
_E1 = np.float32(1.6666665459e-1)
_E0 = np.float32(5.0000001201e-1)
# log(1 + f), f in [sqrt(1/2) - 1, sqrt(2) - 1]: Cephes' logf polynomial
_SQRT2_M1 = np.float32(0.41421356)
_LN2 = np.float32(0.6931471805599453)
_L8 = np.float32(7.0376836292e-2)
_L7 = np.float32(-1.1514610310e-1)
_L6 = np.float32(1.1676998740e-1)
_L5 = np.float32(-1.2420140846e-1)
_L4 = np.float32(1.4249322787e-1)
_L3 = np.float32(-1.6668057665e-1)
_L2 = np.float32(2.0000714765e-1)
_L1 = np.float32(-2.4999993993e-1)
_L0 = np.float32(3.3333331174e-1)
# Arguments the compiled callers pass as constants: numpy scalars, not Python literals, so that the callee
# is typed (and compiled, minutes cold) once for these and the Python-side calls' int64 / float64 / bool.
# Every callee converts them with np.float32 first, so the arithmetic is unchanged.
_ZERO = np.int64(0)
_GAUSSIAN = np.int64(HEAD_GAUSSIAN)
_ONE = np.float64(1.0)
_NO = np.bool_(False)


@_kernel(inline="always")
def _exp_nonpos(x):
    """e^x for x <= 0 in float32 without a libm call (so a loop over it vectorises); e^-87 below -87."""
    x = max(x, _EXP_MIN)
    n = np.floor(x * _LOG2E + _HALF)
    r = x - n * _LN2_HI - n * _LN2_LO
    p = (((((_E5 * r + _E4) * r + _E3) * r + _E2) * r + _E1) * r + _E0) * r * r + r + _F1
    scale = np.int32((np.int32(n) + 127) << 23).view(np.float32)  # 2^n, n in [-126, 0]
    return p * scale


@_kernel(inline="always")
def _log1p_unit(e):
    """log(1 + e) for 0 <= e <= 1 in float32 (1 + e in (1, 2]: no exponent to extract)."""
    big = e > _SQRT2_M1
    f = (e - _F1) * _HALF if big else e  # (1 + e) / 2 - 1
    z = f * f
    y = ((((((((_L8 * f + _L7) * f + _L6) * f + _L5) * f + _L4) * f + _L3) * f + _L2) * f + _L1) * f + _L0) * f * z
    r = f + (y - _HALF * z)
    return r + _LN2 if big else r


@_kernel(inline="always")
def _softplus(p):
    """softplus(p) and sigmoid(p) from one exponential, ``e = exp(-|p|)``: ``max(p, 0) + log1p(e)`` and
    ``1 / (1 + e)`` (``e / (1 + e)`` for p <= 0); branch-free."""
    e = _exp_nonpos(-abs(p))
    s = _F1 / (_F1 + e)
    return max(p, _F0) + _log1p_unit(e), (s if p > _F0 else e * s)


@_kernel(inline="always")
def _relu(p):
    return max(p, _F0), (_F1 if p > _F0 else _F0)


@_kernel(inline="always")
def _softplus16(p_row, m_row, s_row, k0):
    """``_softplus_at`` on 16 consecutive columns: all loads, then the arithmetic, then all stores (the
    views may alias for all LLVM knows, so only this order lets the SLP vectoriser combine them)."""
    p0, p1, p2, p3, p4, p5, p6, p7, p8, p9, p10, p11, p12, p13, p14, p15 = (
        p_row[k0 + 0],
        p_row[k0 + 1],
        p_row[k0 + 2],
        p_row[k0 + 3],
        p_row[k0 + 4],
        p_row[k0 + 5],
        p_row[k0 + 6],
        p_row[k0 + 7],
        p_row[k0 + 8],
        p_row[k0 + 9],
        p_row[k0 + 10],
        p_row[k0 + 11],
        p_row[k0 + 12],
        p_row[k0 + 13],
        p_row[k0 + 14],
        p_row[k0 + 15],
    )
    m0, s0 = _softplus(p0)
    m1, s1 = _softplus(p1)
    m2, s2 = _softplus(p2)
    m3, s3 = _softplus(p3)
    m4, s4 = _softplus(p4)
    m5, s5 = _softplus(p5)
    m6, s6 = _softplus(p6)
    m7, s7 = _softplus(p7)
    m8, s8 = _softplus(p8)
    m9, s9 = _softplus(p9)
    m10, s10 = _softplus(p10)
    m11, s11 = _softplus(p11)
    m12, s12 = _softplus(p12)
    m13, s13 = _softplus(p13)
    m14, s14 = _softplus(p14)
    m15, s15 = _softplus(p15)
    m_row[k0 + 0] = m0
    m_row[k0 + 1] = m1
    m_row[k0 + 2] = m2
    m_row[k0 + 3] = m3
    m_row[k0 + 4] = m4
    m_row[k0 + 5] = m5
    m_row[k0 + 6] = m6
    m_row[k0 + 7] = m7
    m_row[k0 + 8] = m8
    m_row[k0 + 9] = m9
    m_row[k0 + 10] = m10
    m_row[k0 + 11] = m11
    m_row[k0 + 12] = m12
    m_row[k0 + 13] = m13
    m_row[k0 + 14] = m14
    m_row[k0 + 15] = m15
    s_row[k0 + 0] = s0
    s_row[k0 + 1] = s1
    s_row[k0 + 2] = s2
    s_row[k0 + 3] = s3
    s_row[k0 + 4] = s4
    s_row[k0 + 5] = s5
    s_row[k0 + 6] = s6
    s_row[k0 + 7] = s7
    s_row[k0 + 8] = s8
    s_row[k0 + 9] = s9
    s_row[k0 + 10] = s10
    s_row[k0 + 11] = s11
    s_row[k0 + 12] = s12
    s_row[k0 + 13] = s13
    s_row[k0 + 14] = s14
    s_row[k0 + 15] = s15


@_kernel(inline="always")
def _relu16(p_row, m_row, s_row, k0):
    """``_relu_at`` on 16 consecutive columns (see ``_softplus16``)."""
    p0, p1, p2, p3, p4, p5, p6, p7, p8, p9, p10, p11, p12, p13, p14, p15 = (
        p_row[k0 + 0],
        p_row[k0 + 1],
        p_row[k0 + 2],
        p_row[k0 + 3],
        p_row[k0 + 4],
        p_row[k0 + 5],
        p_row[k0 + 6],
        p_row[k0 + 7],
        p_row[k0 + 8],
        p_row[k0 + 9],
        p_row[k0 + 10],
        p_row[k0 + 11],
        p_row[k0 + 12],
        p_row[k0 + 13],
        p_row[k0 + 14],
        p_row[k0 + 15],
    )
    m0, s0 = _relu(p0)
    m1, s1 = _relu(p1)
    m2, s2 = _relu(p2)
    m3, s3 = _relu(p3)
    m4, s4 = _relu(p4)
    m5, s5 = _relu(p5)
    m6, s6 = _relu(p6)
    m7, s7 = _relu(p7)
    m8, s8 = _relu(p8)
    m9, s9 = _relu(p9)
    m10, s10 = _relu(p10)
    m11, s11 = _relu(p11)
    m12, s12 = _relu(p12)
    m13, s13 = _relu(p13)
    m14, s14 = _relu(p14)
    m15, s15 = _relu(p15)
    m_row[k0 + 0] = m0
    m_row[k0 + 1] = m1
    m_row[k0 + 2] = m2
    m_row[k0 + 3] = m3
    m_row[k0 + 4] = m4
    m_row[k0 + 5] = m5
    m_row[k0 + 6] = m6
    m_row[k0 + 7] = m7
    m_row[k0 + 8] = m8
    m_row[k0 + 9] = m9
    m_row[k0 + 10] = m10
    m_row[k0 + 11] = m11
    m_row[k0 + 12] = m12
    m_row[k0 + 13] = m13
    m_row[k0 + 14] = m14
    m_row[k0 + 15] = m15
    s_row[k0 + 0] = s0
    s_row[k0 + 1] = s1
    s_row[k0 + 2] = s2
    s_row[k0 + 3] = s3
    s_row[k0 + 4] = s4
    s_row[k0 + 5] = s5
    s_row[k0 + 6] = s6
    s_row[k0 + 7] = s7
    s_row[k0 + 8] = s8
    s_row[k0 + 9] = s9
    s_row[k0 + 10] = s10
    s_row[k0 + 11] = s11
    s_row[k0 + 12] = s12
    s_row[k0 + 13] = s13
    s_row[k0 + 14] = s14
    s_row[k0 + 15] = s15


@_kernel
def _activate(pot, mean, slope, start, stop, act):
    """``mean = g(pot)`` and ``slope = g'(pot)`` on columns ``start:stop``, 16 columns at a time on row
    views (see ``_softplus16``), the rest one by one.

    A compiled call of its own, not inlined: its two 16-wide blocks expanded at each of its three call
    sites cost most of a cold start's compilation (minutes); one call per layer and settle step is not
    measurable (``benchmarks.ab_learn``)."""
    n_batch = pot.shape[0]
    width = stop - start
    w16 = width - width % 16
    for n in range(n_batch):
        p_row = pot[n, start:stop]
        m_row = mean[n, start:stop]
        s_row = slope[n, start:stop]
        if act == ACT_SOFTPLUS:
            for k0 in range(0, w16, 16):
                _softplus16(p_row, m_row, s_row, k0)
            for k in range(w16, width):
                m_row[k], s_row[k] = _softplus(p_row[k])
        else:
            for k0 in range(0, w16, 16):
                _relu16(p_row, m_row, s_row, k0)
            for k in range(w16, width):
                m_row[k], s_row[k] = _relu(p_row[k])


@_kernel
def _vm4(A, ac, k, M, out, oc, n0):
    """Rows n0..n0+3: ``out[n, oc:oc+m] += A[n, ac:ac+k] @ M`` (M is (k, m)), blocks of 4 x 16 (then 8)
    accumulators held in locals, so in registers, each row of M loaded once for four samples; the SLP
    vectoriser turns each group of lines into vector operations; leftover columns by a plain loop. The
    sample rows are viewed once and indexed unsigned (see :func:`_vm1`)."""
    m = M.shape[1]
    c0 = 0
    while c0 + 16 <= m:
        o0 = out[n0 + 0, oc + c0 : oc + c0 + 16]
        o1 = out[n0 + 1, oc + c0 : oc + c0 + 16]
        o2 = out[n0 + 2, oc + c0 : oc + c0 + 16]
        o3 = out[n0 + 3, oc + c0 : oc + c0 + 16]
        a0_0, a0_1, a0_2, a0_3, a0_4, a0_5, a0_6, a0_7, a0_8, a0_9, a0_10, a0_11, a0_12, a0_13, a0_14, a0_15 = (
            o0[0],
            o0[1],
            o0[2],
            o0[3],
            o0[4],
            o0[5],
            o0[6],
            o0[7],
            o0[8],
            o0[9],
            o0[10],
            o0[11],
            o0[12],
            o0[13],
            o0[14],
            o0[15],
        )
        a1_0, a1_1, a1_2, a1_3, a1_4, a1_5, a1_6, a1_7, a1_8, a1_9, a1_10, a1_11, a1_12, a1_13, a1_14, a1_15 = (
            o1[0],
            o1[1],
            o1[2],
            o1[3],
            o1[4],
            o1[5],
            o1[6],
            o1[7],
            o1[8],
            o1[9],
            o1[10],
            o1[11],
            o1[12],
            o1[13],
            o1[14],
            o1[15],
        )
        a2_0, a2_1, a2_2, a2_3, a2_4, a2_5, a2_6, a2_7, a2_8, a2_9, a2_10, a2_11, a2_12, a2_13, a2_14, a2_15 = (
            o2[0],
            o2[1],
            o2[2],
            o2[3],
            o2[4],
            o2[5],
            o2[6],
            o2[7],
            o2[8],
            o2[9],
            o2[10],
            o2[11],
            o2[12],
            o2[13],
            o2[14],
            o2[15],
        )
        a3_0, a3_1, a3_2, a3_3, a3_4, a3_5, a3_6, a3_7, a3_8, a3_9, a3_10, a3_11, a3_12, a3_13, a3_14, a3_15 = (
            o3[0],
            o3[1],
            o3[2],
            o3[3],
            o3[4],
            o3[5],
            o3[6],
            o3[7],
            o3[8],
            o3[9],
            o3[10],
            o3[11],
            o3[12],
            o3[13],
            o3[14],
            o3[15],
        )
        A0 = A[n0 + 0, ac : ac + k]
        A1 = A[n0 + 1, ac : ac + k]
        A2 = A[n0 + 2, ac : ac + k]
        A3 = A[n0 + 3, ac : ac + k]
        for i in range(np.uint64(k)):
            row = M[i, c0 : c0 + 16]
            x0 = A0[i]
            x1 = A1[i]
            x2 = A2[i]
            x3 = A3[i]
            a0_0 += x0 * row[0]
            a0_1 += x0 * row[1]
            a0_2 += x0 * row[2]
            a0_3 += x0 * row[3]
            a0_4 += x0 * row[4]
            a0_5 += x0 * row[5]
            a0_6 += x0 * row[6]
            a0_7 += x0 * row[7]
            a0_8 += x0 * row[8]
            a0_9 += x0 * row[9]
            a0_10 += x0 * row[10]
            a0_11 += x0 * row[11]
            a0_12 += x0 * row[12]
            a0_13 += x0 * row[13]
            a0_14 += x0 * row[14]
            a0_15 += x0 * row[15]
            a1_0 += x1 * row[0]
            a1_1 += x1 * row[1]
            a1_2 += x1 * row[2]
            a1_3 += x1 * row[3]
            a1_4 += x1 * row[4]
            a1_5 += x1 * row[5]
            a1_6 += x1 * row[6]
            a1_7 += x1 * row[7]
            a1_8 += x1 * row[8]
            a1_9 += x1 * row[9]
            a1_10 += x1 * row[10]
            a1_11 += x1 * row[11]
            a1_12 += x1 * row[12]
            a1_13 += x1 * row[13]
            a1_14 += x1 * row[14]
            a1_15 += x1 * row[15]
            a2_0 += x2 * row[0]
            a2_1 += x2 * row[1]
            a2_2 += x2 * row[2]
            a2_3 += x2 * row[3]
            a2_4 += x2 * row[4]
            a2_5 += x2 * row[5]
            a2_6 += x2 * row[6]
            a2_7 += x2 * row[7]
            a2_8 += x2 * row[8]
            a2_9 += x2 * row[9]
            a2_10 += x2 * row[10]
            a2_11 += x2 * row[11]
            a2_12 += x2 * row[12]
            a2_13 += x2 * row[13]
            a2_14 += x2 * row[14]
            a2_15 += x2 * row[15]
            a3_0 += x3 * row[0]
            a3_1 += x3 * row[1]
            a3_2 += x3 * row[2]
            a3_3 += x3 * row[3]
            a3_4 += x3 * row[4]
            a3_5 += x3 * row[5]
            a3_6 += x3 * row[6]
            a3_7 += x3 * row[7]
            a3_8 += x3 * row[8]
            a3_9 += x3 * row[9]
            a3_10 += x3 * row[10]
            a3_11 += x3 * row[11]
            a3_12 += x3 * row[12]
            a3_13 += x3 * row[13]
            a3_14 += x3 * row[14]
            a3_15 += x3 * row[15]
        o0[0] = a0_0
        o0[1] = a0_1
        o0[2] = a0_2
        o0[3] = a0_3
        o0[4] = a0_4
        o0[5] = a0_5
        o0[6] = a0_6
        o0[7] = a0_7
        o0[8] = a0_8
        o0[9] = a0_9
        o0[10] = a0_10
        o0[11] = a0_11
        o0[12] = a0_12
        o0[13] = a0_13
        o0[14] = a0_14
        o0[15] = a0_15
        o1[0] = a1_0
        o1[1] = a1_1
        o1[2] = a1_2
        o1[3] = a1_3
        o1[4] = a1_4
        o1[5] = a1_5
        o1[6] = a1_6
        o1[7] = a1_7
        o1[8] = a1_8
        o1[9] = a1_9
        o1[10] = a1_10
        o1[11] = a1_11
        o1[12] = a1_12
        o1[13] = a1_13
        o1[14] = a1_14
        o1[15] = a1_15
        o2[0] = a2_0
        o2[1] = a2_1
        o2[2] = a2_2
        o2[3] = a2_3
        o2[4] = a2_4
        o2[5] = a2_5
        o2[6] = a2_6
        o2[7] = a2_7
        o2[8] = a2_8
        o2[9] = a2_9
        o2[10] = a2_10
        o2[11] = a2_11
        o2[12] = a2_12
        o2[13] = a2_13
        o2[14] = a2_14
        o2[15] = a2_15
        o3[0] = a3_0
        o3[1] = a3_1
        o3[2] = a3_2
        o3[3] = a3_3
        o3[4] = a3_4
        o3[5] = a3_5
        o3[6] = a3_6
        o3[7] = a3_7
        o3[8] = a3_8
        o3[9] = a3_9
        o3[10] = a3_10
        o3[11] = a3_11
        o3[12] = a3_12
        o3[13] = a3_13
        o3[14] = a3_14
        o3[15] = a3_15
        c0 += 16
    if c0 + 8 <= m:
        o0 = out[n0 + 0, oc + c0 : oc + c0 + 8]
        o1 = out[n0 + 1, oc + c0 : oc + c0 + 8]
        o2 = out[n0 + 2, oc + c0 : oc + c0 + 8]
        o3 = out[n0 + 3, oc + c0 : oc + c0 + 8]
        a0_0, a0_1, a0_2, a0_3, a0_4, a0_5, a0_6, a0_7 = o0[0], o0[1], o0[2], o0[3], o0[4], o0[5], o0[6], o0[7]
        a1_0, a1_1, a1_2, a1_3, a1_4, a1_5, a1_6, a1_7 = o1[0], o1[1], o1[2], o1[3], o1[4], o1[5], o1[6], o1[7]
        a2_0, a2_1, a2_2, a2_3, a2_4, a2_5, a2_6, a2_7 = o2[0], o2[1], o2[2], o2[3], o2[4], o2[5], o2[6], o2[7]
        a3_0, a3_1, a3_2, a3_3, a3_4, a3_5, a3_6, a3_7 = o3[0], o3[1], o3[2], o3[3], o3[4], o3[5], o3[6], o3[7]
        A0 = A[n0 + 0, ac : ac + k]
        A1 = A[n0 + 1, ac : ac + k]
        A2 = A[n0 + 2, ac : ac + k]
        A3 = A[n0 + 3, ac : ac + k]
        for i in range(np.uint64(k)):
            row = M[i, c0 : c0 + 8]
            x0 = A0[i]
            x1 = A1[i]
            x2 = A2[i]
            x3 = A3[i]
            a0_0 += x0 * row[0]
            a0_1 += x0 * row[1]
            a0_2 += x0 * row[2]
            a0_3 += x0 * row[3]
            a0_4 += x0 * row[4]
            a0_5 += x0 * row[5]
            a0_6 += x0 * row[6]
            a0_7 += x0 * row[7]
            a1_0 += x1 * row[0]
            a1_1 += x1 * row[1]
            a1_2 += x1 * row[2]
            a1_3 += x1 * row[3]
            a1_4 += x1 * row[4]
            a1_5 += x1 * row[5]
            a1_6 += x1 * row[6]
            a1_7 += x1 * row[7]
            a2_0 += x2 * row[0]
            a2_1 += x2 * row[1]
            a2_2 += x2 * row[2]
            a2_3 += x2 * row[3]
            a2_4 += x2 * row[4]
            a2_5 += x2 * row[5]
            a2_6 += x2 * row[6]
            a2_7 += x2 * row[7]
            a3_0 += x3 * row[0]
            a3_1 += x3 * row[1]
            a3_2 += x3 * row[2]
            a3_3 += x3 * row[3]
            a3_4 += x3 * row[4]
            a3_5 += x3 * row[5]
            a3_6 += x3 * row[6]
            a3_7 += x3 * row[7]
        o0[0] = a0_0
        o0[1] = a0_1
        o0[2] = a0_2
        o0[3] = a0_3
        o0[4] = a0_4
        o0[5] = a0_5
        o0[6] = a0_6
        o0[7] = a0_7
        o1[0] = a1_0
        o1[1] = a1_1
        o1[2] = a1_2
        o1[3] = a1_3
        o1[4] = a1_4
        o1[5] = a1_5
        o1[6] = a1_6
        o1[7] = a1_7
        o2[0] = a2_0
        o2[1] = a2_1
        o2[2] = a2_2
        o2[3] = a2_3
        o2[4] = a2_4
        o2[5] = a2_5
        o2[6] = a2_6
        o2[7] = a2_7
        o3[0] = a3_0
        o3[1] = a3_1
        o3[2] = a3_2
        o3[3] = a3_3
        o3[4] = a3_4
        o3[5] = a3_5
        o3[6] = a3_6
        o3[7] = a3_7
        c0 += 8
    for r in range(4):
        for i in range(k):
            x = A[n0 + r, ac + i]
            for c in range(c0, m):
                out[n0 + r, oc + c] += x * M[i, c]


@_kernel
def _vm1(A, ac, k, M, out, oc, n0):
    """Row n0: ``out[n0, oc:oc+m] += A[n0, ac:ac+k] @ M``, blocks of 32, 16, 8 accumulators in locals.

    Indexed with unsigned integers (``np.uint64``), without a row view per input: numba wraps a negative
    signed index (a compare and a select per access) and a slice normalises its bounds, work that cost
    more than the multiply-adds here. The same arithmetic in the same order."""
    m = M.shape[1]
    c0 = 0
    n = np.uint64(n0)
    a = A[n0, ac : ac + k]
    while c0 + 32 <= m:
        cb = np.uint64(oc + c0)
        mb = np.uint64(c0)
        a0_0 = out[n, cb + np.uint64(0)]
        a0_1 = out[n, cb + np.uint64(1)]
        a0_2 = out[n, cb + np.uint64(2)]
        a0_3 = out[n, cb + np.uint64(3)]
        a0_4 = out[n, cb + np.uint64(4)]
        a0_5 = out[n, cb + np.uint64(5)]
        a0_6 = out[n, cb + np.uint64(6)]
        a0_7 = out[n, cb + np.uint64(7)]
        a0_8 = out[n, cb + np.uint64(8)]
        a0_9 = out[n, cb + np.uint64(9)]
        a0_10 = out[n, cb + np.uint64(10)]
        a0_11 = out[n, cb + np.uint64(11)]
        a0_12 = out[n, cb + np.uint64(12)]
        a0_13 = out[n, cb + np.uint64(13)]
        a0_14 = out[n, cb + np.uint64(14)]
        a0_15 = out[n, cb + np.uint64(15)]
        a0_16 = out[n, cb + np.uint64(16)]
        a0_17 = out[n, cb + np.uint64(17)]
        a0_18 = out[n, cb + np.uint64(18)]
        a0_19 = out[n, cb + np.uint64(19)]
        a0_20 = out[n, cb + np.uint64(20)]
        a0_21 = out[n, cb + np.uint64(21)]
        a0_22 = out[n, cb + np.uint64(22)]
        a0_23 = out[n, cb + np.uint64(23)]
        a0_24 = out[n, cb + np.uint64(24)]
        a0_25 = out[n, cb + np.uint64(25)]
        a0_26 = out[n, cb + np.uint64(26)]
        a0_27 = out[n, cb + np.uint64(27)]
        a0_28 = out[n, cb + np.uint64(28)]
        a0_29 = out[n, cb + np.uint64(29)]
        a0_30 = out[n, cb + np.uint64(30)]
        a0_31 = out[n, cb + np.uint64(31)]
        for i in range(np.uint64(k)):
            x0 = a[i]
            a0_0 += x0 * M[i, mb + np.uint64(0)]
            a0_1 += x0 * M[i, mb + np.uint64(1)]
            a0_2 += x0 * M[i, mb + np.uint64(2)]
            a0_3 += x0 * M[i, mb + np.uint64(3)]
            a0_4 += x0 * M[i, mb + np.uint64(4)]
            a0_5 += x0 * M[i, mb + np.uint64(5)]
            a0_6 += x0 * M[i, mb + np.uint64(6)]
            a0_7 += x0 * M[i, mb + np.uint64(7)]
            a0_8 += x0 * M[i, mb + np.uint64(8)]
            a0_9 += x0 * M[i, mb + np.uint64(9)]
            a0_10 += x0 * M[i, mb + np.uint64(10)]
            a0_11 += x0 * M[i, mb + np.uint64(11)]
            a0_12 += x0 * M[i, mb + np.uint64(12)]
            a0_13 += x0 * M[i, mb + np.uint64(13)]
            a0_14 += x0 * M[i, mb + np.uint64(14)]
            a0_15 += x0 * M[i, mb + np.uint64(15)]
            a0_16 += x0 * M[i, mb + np.uint64(16)]
            a0_17 += x0 * M[i, mb + np.uint64(17)]
            a0_18 += x0 * M[i, mb + np.uint64(18)]
            a0_19 += x0 * M[i, mb + np.uint64(19)]
            a0_20 += x0 * M[i, mb + np.uint64(20)]
            a0_21 += x0 * M[i, mb + np.uint64(21)]
            a0_22 += x0 * M[i, mb + np.uint64(22)]
            a0_23 += x0 * M[i, mb + np.uint64(23)]
            a0_24 += x0 * M[i, mb + np.uint64(24)]
            a0_25 += x0 * M[i, mb + np.uint64(25)]
            a0_26 += x0 * M[i, mb + np.uint64(26)]
            a0_27 += x0 * M[i, mb + np.uint64(27)]
            a0_28 += x0 * M[i, mb + np.uint64(28)]
            a0_29 += x0 * M[i, mb + np.uint64(29)]
            a0_30 += x0 * M[i, mb + np.uint64(30)]
            a0_31 += x0 * M[i, mb + np.uint64(31)]
        out[n, cb + np.uint64(0)] = a0_0
        out[n, cb + np.uint64(1)] = a0_1
        out[n, cb + np.uint64(2)] = a0_2
        out[n, cb + np.uint64(3)] = a0_3
        out[n, cb + np.uint64(4)] = a0_4
        out[n, cb + np.uint64(5)] = a0_5
        out[n, cb + np.uint64(6)] = a0_6
        out[n, cb + np.uint64(7)] = a0_7
        out[n, cb + np.uint64(8)] = a0_8
        out[n, cb + np.uint64(9)] = a0_9
        out[n, cb + np.uint64(10)] = a0_10
        out[n, cb + np.uint64(11)] = a0_11
        out[n, cb + np.uint64(12)] = a0_12
        out[n, cb + np.uint64(13)] = a0_13
        out[n, cb + np.uint64(14)] = a0_14
        out[n, cb + np.uint64(15)] = a0_15
        out[n, cb + np.uint64(16)] = a0_16
        out[n, cb + np.uint64(17)] = a0_17
        out[n, cb + np.uint64(18)] = a0_18
        out[n, cb + np.uint64(19)] = a0_19
        out[n, cb + np.uint64(20)] = a0_20
        out[n, cb + np.uint64(21)] = a0_21
        out[n, cb + np.uint64(22)] = a0_22
        out[n, cb + np.uint64(23)] = a0_23
        out[n, cb + np.uint64(24)] = a0_24
        out[n, cb + np.uint64(25)] = a0_25
        out[n, cb + np.uint64(26)] = a0_26
        out[n, cb + np.uint64(27)] = a0_27
        out[n, cb + np.uint64(28)] = a0_28
        out[n, cb + np.uint64(29)] = a0_29
        out[n, cb + np.uint64(30)] = a0_30
        out[n, cb + np.uint64(31)] = a0_31
        c0 += 32
    if c0 + 16 <= m:
        cb = np.uint64(oc + c0)
        mb = np.uint64(c0)
        a0_0 = out[n, cb + np.uint64(0)]
        a0_1 = out[n, cb + np.uint64(1)]
        a0_2 = out[n, cb + np.uint64(2)]
        a0_3 = out[n, cb + np.uint64(3)]
        a0_4 = out[n, cb + np.uint64(4)]
        a0_5 = out[n, cb + np.uint64(5)]
        a0_6 = out[n, cb + np.uint64(6)]
        a0_7 = out[n, cb + np.uint64(7)]
        a0_8 = out[n, cb + np.uint64(8)]
        a0_9 = out[n, cb + np.uint64(9)]
        a0_10 = out[n, cb + np.uint64(10)]
        a0_11 = out[n, cb + np.uint64(11)]
        a0_12 = out[n, cb + np.uint64(12)]
        a0_13 = out[n, cb + np.uint64(13)]
        a0_14 = out[n, cb + np.uint64(14)]
        a0_15 = out[n, cb + np.uint64(15)]
        for i in range(np.uint64(k)):
            x0 = a[i]
            a0_0 += x0 * M[i, mb + np.uint64(0)]
            a0_1 += x0 * M[i, mb + np.uint64(1)]
            a0_2 += x0 * M[i, mb + np.uint64(2)]
            a0_3 += x0 * M[i, mb + np.uint64(3)]
            a0_4 += x0 * M[i, mb + np.uint64(4)]
            a0_5 += x0 * M[i, mb + np.uint64(5)]
            a0_6 += x0 * M[i, mb + np.uint64(6)]
            a0_7 += x0 * M[i, mb + np.uint64(7)]
            a0_8 += x0 * M[i, mb + np.uint64(8)]
            a0_9 += x0 * M[i, mb + np.uint64(9)]
            a0_10 += x0 * M[i, mb + np.uint64(10)]
            a0_11 += x0 * M[i, mb + np.uint64(11)]
            a0_12 += x0 * M[i, mb + np.uint64(12)]
            a0_13 += x0 * M[i, mb + np.uint64(13)]
            a0_14 += x0 * M[i, mb + np.uint64(14)]
            a0_15 += x0 * M[i, mb + np.uint64(15)]
        out[n, cb + np.uint64(0)] = a0_0
        out[n, cb + np.uint64(1)] = a0_1
        out[n, cb + np.uint64(2)] = a0_2
        out[n, cb + np.uint64(3)] = a0_3
        out[n, cb + np.uint64(4)] = a0_4
        out[n, cb + np.uint64(5)] = a0_5
        out[n, cb + np.uint64(6)] = a0_6
        out[n, cb + np.uint64(7)] = a0_7
        out[n, cb + np.uint64(8)] = a0_8
        out[n, cb + np.uint64(9)] = a0_9
        out[n, cb + np.uint64(10)] = a0_10
        out[n, cb + np.uint64(11)] = a0_11
        out[n, cb + np.uint64(12)] = a0_12
        out[n, cb + np.uint64(13)] = a0_13
        out[n, cb + np.uint64(14)] = a0_14
        out[n, cb + np.uint64(15)] = a0_15
        c0 += 16
    if c0 + 8 <= m:
        cb = np.uint64(oc + c0)
        mb = np.uint64(c0)
        a0_0 = out[n, cb + np.uint64(0)]
        a0_1 = out[n, cb + np.uint64(1)]
        a0_2 = out[n, cb + np.uint64(2)]
        a0_3 = out[n, cb + np.uint64(3)]
        a0_4 = out[n, cb + np.uint64(4)]
        a0_5 = out[n, cb + np.uint64(5)]
        a0_6 = out[n, cb + np.uint64(6)]
        a0_7 = out[n, cb + np.uint64(7)]
        for i in range(np.uint64(k)):
            x0 = a[i]
            a0_0 += x0 * M[i, mb + np.uint64(0)]
            a0_1 += x0 * M[i, mb + np.uint64(1)]
            a0_2 += x0 * M[i, mb + np.uint64(2)]
            a0_3 += x0 * M[i, mb + np.uint64(3)]
            a0_4 += x0 * M[i, mb + np.uint64(4)]
            a0_5 += x0 * M[i, mb + np.uint64(5)]
            a0_6 += x0 * M[i, mb + np.uint64(6)]
            a0_7 += x0 * M[i, mb + np.uint64(7)]
        out[n, cb + np.uint64(0)] = a0_0
        out[n, cb + np.uint64(1)] = a0_1
        out[n, cb + np.uint64(2)] = a0_2
        out[n, cb + np.uint64(3)] = a0_3
        out[n, cb + np.uint64(4)] = a0_4
        out[n, cb + np.uint64(5)] = a0_5
        out[n, cb + np.uint64(6)] = a0_6
        out[n, cb + np.uint64(7)] = a0_7
        c0 += 8
    for i in range(k):
        x = a[i]
        for c in range(c0, m):
            out[n0, oc + c] += x * M[i, c]


@_kernel(fastmath=_FM_SUM, inline="always")
def _dots(A, ac, k, MT, out, oc, n_batch):
    """``out[n, oc:oc+m] += A[n, ac:ac+k] @ MT.T`` as m dot products (for narrow outputs, m < 8)."""
    m = MT.shape[0]
    for n in range(n_batch):
        for c in range(m):
            acc = np.float32(0.0)
            for i in range(k):
                acc += A[n, ac + i] * MT[c, i]
            out[n, oc + c] += acc


@_kernel(inline="always")
def _product(A, ac, k, M, MT, out, oc, n_batch):
    """``out[:, oc:oc+m] += A[:, ac:ac+k] @ M`` for M (k, m), given also ``MT = M.T`` (C-contiguous):
    register blocks of 4 samples x 16 columns (a matrix-matrix product for batch > 1), 1 x 32 for a
    single sample; dot products for m < 8."""
    m = M.shape[1]
    if m < 8:
        _dots(A, ac, k, MT, out, oc, n_batch)
        return
    n4 = n_batch - n_batch % 4
    for n0 in range(0, n4, 4):
        _vm4(A, ac, k, M, out, oc, n0)
    for n0 in range(n4, n_batch):
        _vm1(A, ac, k, M, out, oc, n0)


@_kernel(inline="always")
def _affine(src, src_col, W, WT, b, out, col):
    """``out[:, col:col+fan_out] = src[:, src_col:src_col+fan_in] @ W + b``."""
    n_batch = src.shape[0]
    fan_in, fan_out = W.shape
    for n in range(n_batch):
        for j in range(fan_out):
            out[n, col + j] = b[j]
    _product(src, src_col, fan_in, W, WT, out, col, n_batch)


@_kernel
def _transposed(Ws, feedback):
    """C-contiguous transposes of the weights: the feedback products (``feedback``: settling) and a narrow
    (< 8 units) layer's potential read them; the others are left empty (layer 1's unless it is narrow: it
    feeds nothing back; every wide layer's for a forward pass alone)."""
    out = []
    for layer in range(len(Ws)):
        W = Ws[layer]
        if W.shape[1] >= 8 and (layer == 0 or not feedback):  # nothing would read this transpose
            out.append(np.empty((0, 0), dtype=np.float32))
        else:
            fan_in, fan_out = W.shape
            WT = np.empty((fan_out, fan_in), dtype=np.float32)
            for i in range(fan_in):
                for j in range(fan_out):
                    WT[j, i] = W[i, j]
            out.append(WT)
    return out


@_kernel(inline="always")
def _head_probs(pot, start, stop, inv_t, probs):
    """``probs[:, :stop-start] = softmax(pot[:, start:stop] / T)``."""
    n_batch = pot.shape[0]
    for n in range(n_batch):
        m = pot[n, start]
        for k in range(start, stop):
            m = max(m, pot[n, k])
        total = _F0
        for k in range(start, stop):
            e = _exp_nonpos((pot[n, k] - m) * inv_t)
            probs[n, k - start] = e
            total += e
        r = _F1 / total
        for k in range(start, stop):
            probs[n, k - start] *= r


@_kernel
def _signals(
    Ws, WTs, bs, h, offs, uoffs, inv_var, act, head, action_idx, action_val, inv_t, inv_out_var, pot, mean, slope, sig, probs
):
    """Unit signals of every layer (see coagent.CoagentNetwork.unit_signals) at the current ``h``; layer
    1's potential, mean and slope are taken as they are (they depend only on the observation)."""
    n_layers = len(Ws)
    n_hidden = n_layers - 1
    n_batch = h.shape[0]
    for layer in range(1, n_layers):
        _affine(h, offs[layer - 1], Ws[layer], WTs[layer], bs[layer], pot, uoffs[layer])
        if layer < n_hidden:
            _activate(pot, mean, slope, uoffs[layer], uoffs[layer + 1], act)
    for layer in range(n_hidden):
        iv = inv_var[layer]
        # unsigned columns: with signed ones numba's negative-index wrap kept this loop from vectorising
        lo, hi = np.uint64(offs[layer]), np.uint64(offs[layer + 1])
        for n in range(n_batch):
            for k in range(lo, hi):
                sig[n, k] = (h[n, k] - mean[n, k]) * slope[n, k] * iv
    start = uoffs[n_hidden]
    stop = uoffs[n_hidden + 1]
    if head == HEAD_CATEGORICAL:
        _head_probs(pot, start, stop, inv_t, probs)
        for n in range(n_batch):
            a = action_idx[n]
            for k in range(start, stop):
                onehot = _F1 if k - start == a else _F0
                sig[n, k] = (onehot - probs[n, k - start]) * inv_t
    else:
        for n in range(n_batch):
            for k in range(start, stop):
                sig[n, k] = (action_val[n, k - start] - pot[n, k]) * inv_out_var


@_kernel(inline="always")
def _hidden_gradient(h, Ws, WTs, offs, uoffs, inv_var, mean, sig, layer, grad):
    """eq. 9 for hidden layer ``l`` into ``grad[:, offs[l]:offs[l+1]]``:
    ``(g(pot) - H^l) / sigma_l^2 + signal^{l+1} (W^{l+1})^T`` (the product on the transposed copy)."""
    n_batch = h.shape[0]
    iv = inv_var[layer]
    lo, hi = np.uint64(offs[layer]), np.uint64(offs[layer + 1])
    for n in range(n_batch):
        for k in range(lo, hi):
            grad[n, k] = (mean[n, k] - h[n, k]) * iv
    up = uoffs[layer + 1]
    _product(sig, up, uoffs[layer + 2] - up, WTs[layer + 1], Ws[layer + 1], grad, offs[layer], n_batch)


@_kernel
def settle(
    x, Ws, bs, h, offs, uoffs, variances, steps, act, head, action_idx, action_val, temperature, out_var, n_steps, noise
):
    """
    N synchronous steps of eq. 8/9 on ``h`` (modified in place), output clamped; float32 throughout.

    Layer 1's potential, mean and slope are computed once (its input, the observation, is fixed); the
    feedback products run on transposed copies of the weights (made once per call); every product
    is register-blocked over samples and units (matrix-matrix for batch > 1).

    :param noise: ``(n_steps, batch, n_hidden_units)`` noise added after each step, or an empty array
    :return: ``(pot, sig, residual)``: potentials and unit signals of every layer at the settled
        values, and the per-sample norm of ``grad_H log Pr(H | S, A)`` there
    """
    n_batch = x.shape[0]
    n_layers = len(Ws)
    n_hidden = n_layers - 1
    n_units = uoffs[n_layers]
    n_h = offs[n_hidden]
    inv_t = _F1 / np.float32(temperature)
    inv_out_var = _F1 / np.float32(out_var)
    inv_var = np.empty(n_hidden, dtype=np.float32)
    for layer in range(n_hidden):
        inv_var[layer] = _F1 / np.float32(variances[layer])
    pot = np.zeros((n_batch, n_units), dtype=np.float32)
    mean = np.zeros((n_batch, n_h), dtype=np.float32)
    slope = np.zeros((n_batch, n_h), dtype=np.float32)
    sig = np.zeros((n_batch, n_units), dtype=np.float32)
    probs = np.empty((n_batch, n_units - n_h), dtype=np.float32)
    grad = np.empty((n_batch, n_h), dtype=np.float32)
    WTs = _transposed(Ws, True)
    _affine(x, _ZERO, Ws[0], WTs[0], bs[0], pot, _ZERO)
    _activate(pot, mean, slope, _ZERO, offs[1], act)
    _signals(
        Ws,
        WTs,
        bs,
        h,
        offs,
        uoffs,
        inv_var,
        act,
        head,
        action_idx,
        action_val,
        inv_t,
        inv_out_var,
        pot,
        mean,
        slope,
        sig,
        probs,
    )
    for step in range(n_steps):
        # synchronous: each layer's gradient reads only the signals and means of the last _signals call
        for layer in range(n_hidden):
            _hidden_gradient(h, Ws, WTs, offs, uoffs, inv_var, mean, sig, layer, grad)
            alpha = np.float32(steps[layer])
            lo, hi = np.uint64(offs[layer]), np.uint64(offs[layer + 1])
            for n in range(n_batch):
                for k in range(lo, hi):
                    h[n, k] += alpha * grad[n, k]
        if noise.shape[0] > 0:
            for n in range(n_batch):
                for k in range(n_h):
                    h[n, k] += noise[step, n, k]
        _signals(
            Ws,
            WTs,
            bs,
            h,
            offs,
            uoffs,
            inv_var,
            act,
            head,
            action_idx,
            action_val,
            inv_t,
            inv_out_var,
            pot,
            mean,
            slope,
            sig,
            probs,
        )
    for layer in range(n_hidden):
        _hidden_gradient(h, Ws, WTs, offs, uoffs, inv_var, mean, sig, layer, grad)
    residual = np.empty(n_batch, dtype=np.float32)
    for n in range(n_batch):
        acc = _F0
        for k in range(n_h):
            acc += grad[n, k] * grad[n, k]
        residual[n] = np.sqrt(acc)
    return pot, sig, residual


@_kernel
def _choose(probs, out_pot, uniform, deterministic, action_idx, action_val):
    """A softmax head's action per sample: the mode, or the inverse CDF at the uniform draw."""
    n_batch, n_out = probs.shape
    for n in range(n_batch):
        if deterministic:
            best = 0
            for k in range(n_out):
                if out_pot[n, k] > out_pot[n, best]:
                    best = k
            action_idx[n] = best
        else:
            cum = _F0
            chosen = n_out - 1
            for k in range(n_out):
                cum += probs[n, k]
                if uniform[n] < cum:
                    chosen = k
                    break
            action_idx[n] = chosen
        for k in range(n_out):
            action_val[n, k] = probs[n, k]


@_kernel
def sample(x, Ws, bs, offs, uoffs, stds, act, head, temperature, out_std, normal, uniform, deterministic):
    """
    Feed-forward sampling (Algorithm 2, line 10) with externally drawn noise; float32 throughout.

    :param normal: ``(batch, n_hidden_units + n_outputs)`` standard normal draws
    :param uniform: ``(batch,)`` uniform draws for a categorical head
    :return: ``(h, output_potential, action_idx, action_val)``
    """
    n_batch = x.shape[0]
    n_units = uoffs[len(uoffs) - 1]
    n_hidden = len(Ws) - 1
    n_h = offs[len(offs) - 1]
    pot = np.empty((n_batch, n_units), dtype=np.float32)
    mean = np.zeros((n_batch, n_h), dtype=np.float32)
    slope = np.zeros((n_batch, n_h), dtype=np.float32)
    h = np.empty((n_batch, n_h), dtype=np.float32)
    WTs = _transposed(Ws, False)
    for layer in range(n_hidden):
        if layer == 0:
            _affine(x, _ZERO, Ws[0], WTs[0], bs[0], pot, uoffs[0])
        else:
            _affine(h, offs[layer - 1], Ws[layer], WTs[layer], bs[layer], pot, uoffs[layer])
        _activate(pot, mean, slope, uoffs[layer], uoffs[layer + 1], act)
        sd = np.float32(stds[layer])
        for n in range(n_batch):
            if deterministic:
                for k in range(offs[layer], offs[layer + 1]):
                    h[n, k] = mean[n, k]
            else:
                for k in range(offs[layer], offs[layer + 1]):
                    h[n, k] = mean[n, k] + sd * normal[n, k]
    _affine(h, offs[n_hidden - 1], Ws[n_hidden], WTs[n_hidden], bs[n_hidden], pot, uoffs[n_hidden])
    start = uoffs[n_hidden]
    n_out = n_units - start
    out_pot = pot[:, start:].copy()
    action_idx = np.zeros(n_batch, dtype=np.int64)
    action_val = np.empty((n_batch, n_out), dtype=np.float32)
    if head == HEAD_CATEGORICAL:
        probs = np.empty((n_batch, n_out), dtype=np.float32)
        _head_probs(pot, start, n_units, _F1 / np.float32(temperature), probs)
        _choose(probs, out_pot, uniform, deterministic, action_idx, action_val)
    else:
        osd = np.float32(out_std)
        for n in range(n_batch):
            for k in range(n_out):
                action_val[n, k] = out_pot[n, k] if deterministic else out_pot[n, k] + osd * normal[n, n_h + k]
    return h, out_pot, action_idx, action_val


@_kernel
def trace_step(x, h, offs, uoffs, sig, coef, decay, delta, Zw, Zb, Gw, Gb):
    """
    One step of Algorithm 2's trace phase and the update it implies, for every layer (float32).

    ``z <- decay * z + H^{l-1} (outer) (coef * signal^l)`` per env, then the ascent direction
    ``mean_env(delta * z)`` is written into ``Gw``/``Gb`` negated (a torch optimizer descends).

    :param coef: per-env factor on the gradient (1 for the actor; the critic rule's factor)
    :param decay: per-env ``gamma * lambda``, or 0 where an episode starts
    :param delta: per-env TD error
    """
    n_layers = len(Zw)
    n_env = x.shape[0]
    inv_env = _F1 / np.float32(n_env)
    width = 1
    for layer in range(n_layers):
        width = max(width, Zb[layer].shape[1])
    s = np.empty(width, dtype=np.float32)
    for layer in range(n_layers):
        zw = Zw[layer]
        zb = Zb[layer]
        gw = Gw[layer]
        gb = Gb[layer]
        fan_in = zw.shape[1]
        fan_out = zw.shape[2]
        u0 = uoffs[layer]
        for e in range(n_env):
            d = np.float32(decay[e])
            c = np.float32(coef[e])
            w = -np.float32(delta[e]) * inv_env
            for j in range(fan_out):
                s[j] = c * sig[e, u0 + j]
            if e == 0:  # the first env writes the gradient, the others add to it
                for j in range(fan_out):
                    z = d * zb[e, j] + s[j]
                    zb[e, j] = z
                    gb[j] = w * z
            else:
                for j in range(fan_out):
                    z = d * zb[e, j] + s[j]
                    zb[e, j] = z
                    gb[j] += w * z
            for i in range(fan_in):
                xi = x[e, i] if layer == 0 else h[e, offs[layer - 1] + i]
                if e == 0:
                    for j in range(fan_out):
                        z = d * zw[e, i, j] + xi * s[j]
                        zw[e, i, j] = z
                        gw[i, j] = w * z
                else:
                    for j in range(fan_out):
                        z = d * zw[e, i, j] + xi * s[j]
                        zw[e, i, j] = z
                        gw[i, j] += w * z


@_kernel
def online_update(
    x, delta, decay, n_steps, reference_rule, eps, noise, flat_grads,
    a_Ws, a_bs, a_h, a_offs, a_uoffs, a_var, a_steps, a_act, a_head, a_idx, a_val, a_temp, a_out_var,
    a_Zw, a_Zb, a_Gw, a_Gb,
    c_Ws, c_bs, c_h, c_offs, c_uoffs, c_var, c_steps, c_act, c_out, c_before, c_out_var,
    c_Zw, c_Zb, c_Gw, c_Gb,
):  # fmt: skip
    """
    One online update (Algorithm 2, lines 12-19) of actor and critic in one call, for the per-step
    algorithm, where Python's glue between the calls costs as much as a settle: :func:`settle` of
    both (``a_h``/``c_h`` in place, outputs clamped), the critic's factor
    (:func:`sb3_mapprop.common.coagent.critic_coefficients`, same arithmetic), :func:`trace_step` of both,
    and the gradients' :func:`squared_norms`. The critic has a Gaussian head with one output.

    :param reference_rule: the critic's ``"reference"`` factor (else ``"paper"``'s ``A - A_bar``)
    :return: ``(actor residual, critic residual, squared norms)``: the residuals are batch means
    """
    n = x.shape[0]
    _, a_sig, a_res = settle(
        x, a_Ws, a_bs, a_h, a_offs, a_uoffs, a_var, a_steps, a_act, a_head, a_idx, a_val, a_temp, a_out_var, n_steps,
        noise,
    )  # fmt: skip
    c_idx = np.zeros(n, dtype=np.int64)  # unread: a Gaussian head
    c_val = np.empty((n, 1), dtype=np.float32)
    for e in range(n):
        c_val[e, 0] = c_out[e]
    c_pot, c_sig, c_res = settle(
        x, c_Ws, c_bs, c_h, c_offs, c_uoffs, c_var, c_steps, c_act, _GAUSSIAN, c_idx, c_val, _ONE, c_out_var,
        n_steps, noise,
    )  # fmt: skip
    coef = np.empty(n, dtype=np.float32)
    out_col = c_uoffs[len(c_Ws) - 1]
    for e in range(n):
        if reference_rule:
            diff = c_out[e] - c_pot[e, out_col]
            size = abs(diff)
            if size < eps:
                size = size + (eps - size)  # numpy's float32 arithmetic there
            sign = 1.0 if diff >= _F0 else -1.0
            coef[e] = np.float32(1.0 / (sign * np.float64(size)))  # numpy's int * float32 promotes to float64
        else:
            coef[e] = c_out[e] - c_before[e]
    ones = np.ones(n, dtype=np.float32)
    trace_step(x, a_h, a_offs, a_uoffs, a_sig, ones, decay, delta, a_Zw, a_Zb, a_Gw, a_Gb)
    trace_step(x, c_h, c_offs, c_uoffs, c_sig, coef, decay, delta, c_Zw, c_Zb, c_Gw, c_Gb)
    a_mean = 0.0
    c_mean = 0.0
    for e in range(n):
        a_mean += np.float64(a_res[e])
        c_mean += np.float64(c_res[e])
    return a_mean / n, c_mean / n, squared_norms(flat_grads)


@_kernel
def sample_pair(
    x, a_Ws, a_bs, a_offs, a_uoffs, a_stds, a_act, a_head, a_temperature, a_out_std, a_out_var, a_normal, a_uniform,
    c_Ws, c_bs, c_offs, c_uoffs, c_stds, c_act, c_out_std, c_normal, c_uniform,
):  # fmt: skip
    """
    The forward samples of actor and critic (:func:`sample`) as one call, with what the rollouts store
    from them: ``log pi(A | H^{L-1})`` of the sampled action and the critic's output potential (the value).
    One call instead of two, and no numpy reductions on one-sample arrays, per env step.

    :param a_out_var: the actor's output variance (a Gaussian head's; unused by a softmax head)
    :param c_out_std: the critic's output standard deviation
    :param c_uniform: the critic's uniform draws (drawn for the generator's order, unused: its head is Gaussian)
    :return: ``(actor h, actor output potential, action indices, action values, log-probabilities,
        critic h, values, critic output)``
    """
    a_h, a_pot, a_idx, a_val = sample(
        x, a_Ws, a_bs, a_offs, a_uoffs, a_stds, a_act, a_head, a_temperature, a_out_std, a_normal, a_uniform, _NO
    )
    c_h, c_pot, _, c_val = sample(
        x, c_Ws, c_bs, c_offs, c_uoffs, c_stds, c_act, _GAUSSIAN, _ONE, c_out_std, c_normal, c_uniform, _NO
    )
    n_batch = x.shape[0]
    log_probs = np.empty(n_batch, dtype=np.float32)
    if a_head == HEAD_CATEGORICAL:  # a_val holds the softmax probabilities
        for n in range(n_batch):
            log_probs[n] = np.log(a_val[n, a_idx[n]] + np.float32(1e-30))
    else:  # coagent.gaussian_log_prob's float32 arithmetic
        var = np.float32(a_out_var)
        norm = np.float32(0.5 * np.log(2.0 * np.pi * a_out_var))
        for n in range(n_batch):
            total = _F0
            for k in range(a_val.shape[1]):
                d = a_val[n, k] - a_pot[n, k]
                total += (-_HALF * (d * d)) / var - norm
            log_probs[n] = total
    values = np.empty(n_batch, dtype=np.float32)
    critic_output = np.empty(n_batch, dtype=np.float32)
    for n in range(n_batch):
        values[n] = c_pot[n, 0]
        critic_output[n] = c_val[n, 0]
    return a_h, a_pot, a_idx, a_val, log_probs, c_h, values, critic_output


@njit(cache=True)
def sample_pair_into(bundle, x, out):
    """
    :func:`sample_pair` with its noise drawn here and its constant arguments in one :class:`ArgBundle`: the
    policy's ``numpy.random.Generator`` first, then ``sample_pair``'s arguments in order without ``x`` and the
    draws. The draws are made in the order and with the methods of ``KernelBackend``'s Python (actor normal,
    actor uniform, critic normal, critic uniform; float32), from the same generator state, so the values are
    the same. The results go into ``out``: ``(actor h, action indices, action values, log-probabilities,
    critic h, values, critic output)`` (the actor's output potential is not kept).
    """
    rng = bundle.items[0]
    a_Ws, a_bs, a_offs, a_uoffs, a_stds, a_act, a_head, a_temp, a_out_std, a_out_var = bundle.items[1:11]
    c_Ws, c_bs, c_offs, c_uoffs, c_stds, c_act, c_out_std = bundle.items[11:]
    n = x.shape[0]
    a_normal = rng.standard_normal((n, a_uoffs[len(a_uoffs) - 1]), np.float32)
    a_uniform = rng.random(n, np.float32)
    c_normal = rng.standard_normal((n, c_uoffs[len(c_uoffs) - 1]), np.float32)
    c_uniform = rng.random(n, np.float32)
    a_h, _, a_idx, a_val, log_probs, c_h, values, critic_output = sample_pair(
        x, a_Ws, a_bs, a_offs, a_uoffs, a_stds, a_act, a_head, a_temp, a_out_std, a_out_var, a_normal, a_uniform,
        c_Ws, c_bs, c_offs, c_uoffs, c_stds, c_act, c_out_std, c_normal, c_uniform,
    )  # fmt: skip
    out[0][:] = a_h
    out[1][:] = a_idx
    out[2][:] = a_val
    out[3][:] = log_probs
    out[4][:] = c_h
    out[5][:] = values
    out[6][:] = critic_output


class KernelNetwork:
    """
    Numpy views of a :class:`~sb3_mapprop.common.coagent.CoagentNetwork`'s parameters, and the calls above.

    The views share memory with the torch parameters (CPU only), so an optimizer step or a
    ``load_state_dict`` is seen here without copying.

    :param net: the network; use :func:`supports` first
    """

    def __init__(self, net) -> None:
        from sb3_mapprop.common.coagent import CategoricalHead

        self.net = net
        self.Ws = tuple(w.detach().numpy() for w in net.weights)
        self.bs = tuple(b.detach().numpy() for b in net.biases)
        sizes = list(net.hidden_sizes)
        self.offs = np.cumsum([0, *sizes]).astype(np.int64)
        self.uoffs = np.cumsum([0, *sizes, net.head.n_potentials]).astype(np.int64)
        self.variances = np.asarray(net.hidden_variances, dtype=np.float32)
        self.stds = np.sqrt(self.variances)
        self.act = ACT_SOFTPLUS if net.activation_fn == "softplus" else ACT_RELU
        if isinstance(net.head, CategoricalHead):
            self.head, self.temperature, self.out_var = HEAD_CATEGORICAL, float(net.head.temperature), 1.0
        else:
            self.head, self.temperature, self.out_var = HEAD_GAUSSIAN, 1.0, float(net.head.variance)
        self._first = net.weights[0]  # ParameterList indexing is slow; this is checked every step
        self._ptr = self._first.data_ptr()
        # per-call constants, made once (each numpy call is about a microsecond at batch 1)
        self._out_std = float(np.sqrt(self.out_var))
        self._no_noise = np.zeros((0, 1, 1), dtype=np.float32)
        self._dummy_val = np.zeros((1, 1), dtype=np.float32)
        self._dummy_idx: dict[int, np.ndarray] = {}
        self._steps_key: tuple | None = None
        self._steps = np.zeros(0, dtype=np.float32)

    @staticmethod
    def supports(net) -> bool:
        """Whether the kernel implements this network (CPU float32, softmax or Gaussian head)."""
        import torch

        from sb3_mapprop.common.coagent import CategoricalHead, GaussianHead

        return (
            isinstance(net.head, (CategoricalHead, GaussianHead))
            and len(net.hidden_sizes) > 0
            and all(p.device.type == "cpu" and p.dtype == torch.float32 for p in net.parameters())
        )

    def is_current(self) -> bool:
        """False once the parameters were replaced (not merely updated in place)."""
        return self._first.data_ptr() == self._ptr

    def split(self, h: np.ndarray) -> list[np.ndarray]:
        """The concatenated hidden values as a list of layers."""
        return [h[:, a:b] for a, b in zip(self.offs[:-1], self.offs[1:], strict=True)]

    def concat(self, hiddens) -> np.ndarray:
        return np.ascontiguousarray(np.concatenate(hiddens, axis=1), dtype=np.float32)

    def sample(self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False):
        """:return: ``(h, output_potential, action_idx, action_val)`` as in :func:`sample`."""
        n = obs.shape[0]
        normal = rng.standard_normal((n, int(self.uoffs[-1])), dtype=np.float32)
        uniform = rng.random(n, dtype=np.float32)
        return sample(
            obs,
            self.Ws,
            self.bs,
            self.offs,
            self.uoffs,
            self.stds,
            self.act,
            self.head,
            self.temperature,
            self._out_std,
            normal,
            uniform,
            deterministic,
        )

    def clamped(self, output, n: int) -> tuple[np.ndarray, np.ndarray]:
        """:func:`settle`'s ``(action_idx, action_val)`` for a clamped ``output`` of ``n`` samples (the one
        the head does not read is a placeholder)."""
        if self.head == HEAD_CATEGORICAL:
            return np.asarray(output, dtype=np.int64).reshape(n), self._dummy_val
        if n not in self._dummy_idx:
            self._dummy_idx[n] = np.zeros(n, dtype=np.int64)
        return self._dummy_idx[n], np.asarray(output, dtype=np.float32).reshape(n, -1)

    def step_array(self, step_sizes) -> np.ndarray:
        """The settle step sizes as float32, converted only when they changed."""
        key = tuple(step_sizes)
        if key != self._steps_key:
            self._steps_key, self._steps = key, np.asarray(step_sizes, dtype=np.float32)
        return self._steps

    def settle(self, obs, h, output, n_steps: int, step_sizes, noise_std: float = 0.0, rng=None):
        """
        Settle ``h`` in place with ``output`` clamped (action indices for a softmax head, values otherwise).

        :return: ``(pot, sig, residual)`` as in :func:`settle`
        """
        n = obs.shape[0]
        idx, val = self.clamped(output, n)
        if noise_std > 0:
            noise = (noise_std * rng.standard_normal((n_steps, n, int(self.offs[-1])))).astype(np.float32)
        else:
            noise = self._no_noise
        steps = self.step_array(step_sizes)
        return settle(
            obs,
            self.Ws,
            self.bs,
            h,
            self.offs,
            self.uoffs,
            self.variances,
            steps,
            self.act,
            self.head,
            idx,
            val,
            self.temperature,
            self.out_var,
            n_steps,
            noise,
        )


@njit(cache=True)
def all_finite(a, b):
    """Whether every entry of the float arrays ``a`` and ``b`` is finite (one compiled call for an env step's
    observations and rewards, where two numpy sums cost several microseconds)."""
    for v in a.ravel():
        if not np.isfinite(v):
            return False
    for v in b.ravel():
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True, fastmath={"reassoc", "contract"}, error_model="numpy")
def _sum_squares_f32(flat):
    acc = np.float32(0.0)
    for i in range(flat.size):
        acc += flat[i] * flat[i]
    return acc


@njit(cache=True)
def _sum_squares_f64(flat):
    acc = 0.0
    for i in range(flat.size):
        acc += np.float64(flat[i]) * np.float64(flat[i])
    return acc


@njit(cache=True)
def squared_norms(arrays):
    """Sum of squares of each array (non-finite when any entry is).

    Summed in float32 (reassociated, so the loop vectorises; NaN and inf still propagate); a sum that
    is not finite is redone in float64, so a float32 overflow of finite entries (|x| > 1.8e19) is not
    mistaken for a non-finite gradient."""
    out = np.empty(len(arrays), dtype=np.float64)
    for a in range(len(arrays)):
        flat = arrays[a].ravel()
        acc = _sum_squares_f32(flat)
        out[a] = acc if np.isfinite(acc) else _sum_squares_f64(flat)
    return out
