"""A lean CPU kernel for tiny batches: the same mathematics as :mod:`sb3_mapprop.common.coagent`, compiled.

The paper's online algorithm updates after every environment step (batch 1). There the torch version is bound
by the dispatch of hundreds of tiny tensor operations, not by its arithmetic (docs: performance). These numba
functions run a whole settle, a whole forward sample, or a whole trace update as one compiled call, on numpy
views that share memory with the torch parameters, so the torch optimizer and ``state_dict`` still see the
same weights.

Only softplus/relu hidden units (or none: a linear network) with a softmax or linear Gaussian head are
compiled; every other configuration uses the torch path. ``tests/test_kernel.py`` holds the two implementations equal.

Layout: the hidden values of a sample are concatenated, ``h[:, offs[l]:offs[l+1]]`` is ``H^{l+1}``;
potentials and unit signals of all layers (output last) likewise with ``uoffs``.
"""

from __future__ import annotations

import linecache

import numba
import numpy as np
from numba import types
from numba.experimental import structref

from sb3_mapprop.common.jit import njit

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
    :func:`_vm1` into vector instructions. Only this dispatcher's compilations see the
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

    numba converts each array argument on every call: one bundle is converted instead of the per-step
    update's ~100 arrays. The arrays are referenced, not copied, so in-place changes (an optimizer step, a
    rate refreshed) are seen. Made by :func:`make_bundle`.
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
# is typed (and compiled) once for these and the Python-side calls' int64 / float64 / bool.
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


# The register blocks below are straight-line code, each accumulator a local (so a register): what the SLP
# vectoriser turns into vector instructions. They are written out from their shapes when the module is
# imported, then compiled like any kernel (same statements, in the same order, as written by hand).


def _generated(source: str, doc: str):
    """The function defined by ``source`` in this module's globals, documented ``doc`` (its source is
    registered with ``linecache``, so tracebacks and numba's errors show it)."""
    name = source.split("def ", 1)[1].split("(", 1)[0]
    filename = f"<{__name__}.{name}, generated>"
    linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
    namespace: dict = {}
    exec(compile(source, filename, "exec"), globals(), namespace)
    fn = namespace[name]
    fn.__doc__ = doc
    return fn


def _unit16_source(name: str, unit: str) -> str:
    cols = range(16)
    return "\n".join(
        [
            f"def {name}(p_row, m_row, s_row, k0):",
            f"    {', '.join(f'p{j}' for j in cols)} = ({', '.join(f'p_row[k0 + {j}]' for j in cols)})",
            *(f"    m{j}, s{j} = {unit}(p{j})" for j in cols),
            *(f"    m_row[k0 + {j}] = m{j}" for j in cols),
            *(f"    s_row[k0 + {j}] = s{j}" for j in cols),
        ]
    )


_softplus16 = _kernel(
    _generated(
        _unit16_source("_softplus16", "_softplus"),
        """``_softplus`` on the 16 columns ``k0:k0+16`` of row views: all loads, then the arithmetic, then all
        stores (the views may alias for all LLVM knows, so only this order lets the SLP vectoriser combine them).""",
    ),
    inline="always",
)
_relu16 = _kernel(
    _generated(_unit16_source("_relu16", "_relu"), """``_relu`` on 16 columns (see ``_softplus16``)."""),
    inline="always",
)


@_kernel
def _activate(pot, mean, slope, start, stop, act):
    """``mean = g(pot)`` and ``slope = g'(pot)`` on columns ``start:stop``, 16 columns at a time on row
    views (see ``_softplus16``), the rest one by one.

    A compiled call of its own, not inlined: its two 16-wide blocks expanded at each of its three call
    sites would be most of a cold start's compilation, and one call per layer and settle step is not
    measurable."""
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


def _vm4_block(width: int, keyword: str) -> list[str]:
    """:func:`_vm4`'s block of 4 rows x ``width`` columns (``keyword``: ``while`` repeats it)."""
    rows, cols = range(4), range(width)
    return [
        f"    {keyword} c0 + {width} <= m:",
        *(f"        o{r} = out[n0 + {r}, oc + c0 : oc + c0 + {width}]" for r in rows),
        *(f"        {', '.join(f'a{r}_{j}' for j in cols)} = ({', '.join(f'o{r}[{j}]' for j in cols)})" for r in rows),
        *(f"        A{r} = A[n0 + {r}, ac : ac + k]" for r in rows),
        "        for i in range(np.uint64(k)):",
        f"            row = M[i, c0 : c0 + {width}]",
        *(f"            x{r} = A{r}[i]" for r in rows),
        *(f"            a{r}_{j} += x{r} * row[{j}]" for r in rows for j in cols),
        *(f"        o{r}[{j}] = a{r}_{j}" for r in rows for j in cols),
        f"        c0 += {width}",
    ]


def _vm4_source() -> str:
    return "\n".join(
        [
            "def _vm4(A, ac, k, M, out, oc, n0):",
            "    m = M.shape[1]",
            "    c0 = 0",
            *_vm4_block(16, "while"),
            *_vm4_block(8, "if"),
            "    for r in range(4):",
            "        for i in range(k):",
            "            x = A[n0 + r, ac + i]",
            "            for c in range(c0, m):",
            "                out[n0 + r, oc + c] += x * M[i, c]",
        ]
    )


def _vm1_block(width: int, keyword: str) -> list[str]:
    """:func:`_vm1`'s block of ``width`` columns."""
    cols = range(width)
    return [
        f"    {keyword} c0 + {width} <= m:",
        "        cb = np.uint64(oc + c0)",
        "        mb = np.uint64(c0)",
        *(f"        a0_{j} = out[n, cb + np.uint64({j})]" for j in cols),
        "        for i in range(np.uint64(k)):",
        "            x0 = a[i]",
        *(f"            a0_{j} += x0 * M[i, mb + np.uint64({j})]" for j in cols),
        *(f"        out[n, cb + np.uint64({j})] = a0_{j}" for j in cols),
        f"        c0 += {width}",
    ]


def _vm1_source() -> str:
    return "\n".join(
        [
            "def _vm1(A, ac, k, M, out, oc, n0):",
            "    m = M.shape[1]",
            "    c0 = 0",
            "    n = np.uint64(n0)",
            "    a = A[n0, ac : ac + k]",
            *_vm1_block(32, "while"),
            *_vm1_block(16, "if"),
            *_vm1_block(8, "if"),
            "    for i in range(k):",
            "        x = a[i]",
            "        for c in range(c0, m):",
            "            out[n0, oc + c] += x * M[i, c]",
        ]
    )


_vm4 = _kernel(
    _generated(
        _vm4_source(),
        """Rows n0..n0+3: ``out[n, oc:oc+m] += A[n, ac:ac+k] @ M`` (M is (k, m)), blocks of 4 x 16 (then 8)
        accumulators held in locals, so in registers, each row of M loaded once for four samples; the SLP
        vectoriser turns each group of lines into vector operations; leftover columns by a plain loop. The
        sample rows are viewed once and indexed unsigned (see :func:`_vm1`).""",
    )
)
_vm1 = _kernel(
    _generated(
        _vm1_source(),
        """Row n0: ``out[n0, oc:oc+m] += A[n0, ac:ac+k] @ M``, blocks of 32, 16, 8 accumulators in locals.

        Indexed with unsigned integers (``np.uint64``), without a row view per input: numba wraps a negative
        signed index (a compare and a select per access) and a slice normalises its bounds, work of the size
        of the multiply-adds here. The same arithmetic in the same order.""",
    )
)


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
                sig[n, k] = (action_val[n, k - start] - pot[n, k]) * inv_out_var[k - start]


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
    inv_out_var = np.empty(out_var.shape[0], dtype=np.float32)  # per output unit (a softmax head's unread)
    for k in range(out_var.shape[0]):
        inv_out_var[k] = _F1 / np.float32(out_var[k])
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
    if n_hidden > 0:  # without hidden layers the potential is the head's (a linear network)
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
    if n_hidden == 0:  # a linear network: the head reads the observation
        _affine(x, _ZERO, Ws[0], WTs[0], bs[0], pot, _ZERO)
    else:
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
        for n in range(n_batch):
            for k in range(n_out):
                action_val[n, k] = out_pot[n, k] if deterministic else out_pot[n, k] + out_std[k] * normal[n, n_h + k]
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
def online_update(x, delta, decay, settings, actor, a_h, a_idx, a_val, critic, c_h, c_out, c_before):
    """
    One online update (Algorithm 2, lines 12-19) of actor and critic in one call, for the per-step
    algorithm: :func:`settle` of both (``a_h``/``c_h`` in place, outputs clamped), the critic's factor
    (:func:`sb3_mapprop.common.coagent.critic_coefficients`, same arithmetic), :func:`trace_step` of both,
    and the gradients' :func:`squared_norms`. The critic has a Gaussian head with one output.

    :param x: the networks' input; ``delta`` the TD error and ``decay`` the traces' decay, per env
    :param settings: ``(n_steps, reference_rule, eps, noise, flat_grads)``: N, the critic's ``"reference"``
        factor (else ``"paper"``'s ``A - A_bar``) and its epsilon, the settle noise, every gradient flat
    :param actor: the actor's constants (``KernelBackend.network_constants``); ``critic`` the same for the critic
        (its ``head`` and ``temperature`` unread)
    :param a_h: the actor's hidden sample, settled in place; ``a_idx``/``a_val`` its clamped action (an index
        for a softmax head, values otherwise)
    :param c_h: the critic's hidden sample; ``c_out`` its sampled output, ``c_before`` its value at the sample
    :return: ``(actor residual, critic residual, squared norms)``: the residuals are batch means
    """
    n_steps, reference_rule, eps, noise, flat_grads = settings
    a_Ws, a_bs, a_offs, a_uoffs, a_var, a_steps, a_act, a_head, a_temp, a_out_var, a_Zw, a_Zb, a_Gw, a_Gb = actor
    c_Ws, c_bs, c_offs, c_uoffs, c_var, c_steps, c_act, _, _, c_out_var, c_Zw, c_Zb, c_Gw, c_Gb = critic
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

    :param a_out_std: the actor's output standard deviations, one per output unit (unused by a softmax head)
    :param a_out_var: their squares
    :param c_out_std: the critic's output standard deviation (one unit)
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
        n_out = a_val.shape[1]
        norm = np.empty(n_out, dtype=np.float32)
        for k in range(n_out):
            norm[k] = np.float32(0.5 * np.log(2.0 * np.pi * np.float64(a_out_var[k])))
        for n in range(n_batch):
            total = _F0
            for k in range(n_out):
                d = a_val[n, k] - a_pot[n, k]
                total += (-_HALF * (d * d)) / a_out_var[k] - norm[k]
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
    critic h, values, critic output, actor output potential)``.
    """
    rng = bundle.items[0]
    a_Ws, a_bs, a_offs, a_uoffs, a_stds, a_act, a_head, a_temp, a_out_std, a_out_var = bundle.items[1:11]
    c_Ws, c_bs, c_offs, c_uoffs, c_stds, c_act, c_out_std = bundle.items[11:]
    n = x.shape[0]
    a_normal = rng.standard_normal((n, a_uoffs[len(a_uoffs) - 1]), np.float32)
    a_uniform = rng.random(n, np.float32)
    c_normal = rng.standard_normal((n, c_uoffs[len(c_uoffs) - 1]), np.float32)
    c_uniform = rng.random(n, np.float32)
    a_h, a_pot, a_idx, a_val, log_probs, c_h, values, critic_output = sample_pair(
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
    out[7][:] = a_pot


def output_variances(variance, n_out: int) -> np.ndarray:
    """A Gaussian head's variance (one shared, or one per unit) as the kernels' float32 array, one per unit."""
    return np.ascontiguousarray(np.broadcast_to(np.asarray(variance, dtype=np.float32), (n_out,)))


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
            self.head, self.temperature, self.out_var = HEAD_CATEGORICAL, float(net.head.temperature), np.ones(1, np.float32)
        else:
            self.head, self.temperature = HEAD_GAUSSIAN, 1.0
            self.out_var = output_variances(net.head.variance, net.head.n_potentials)
        self._first = net.weights[0]  # held: checked every step, without ParameterList indexing
        self._ptr = self._first.data_ptr()
        # per-call constants, made once (at batch 1 a numpy call is of the size of a kernel's arithmetic)
        self._out_std = np.sqrt(self.out_var)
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

        return isinstance(net.head, (CategoricalHead, GaussianHead)) and all(
            p.device.type == "cpu" and p.dtype == torch.float32 for p in net.parameters()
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
    observations and rewards, instead of two numpy sums)."""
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
