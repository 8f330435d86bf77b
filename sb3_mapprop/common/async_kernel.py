"""Compiled CPU kernels of asynchronous MAP propagation (Algorithm 3): a whole phase of N' ticks as one call.

:func:`async_phase` is :func:`sb3_mapprop.common.backends.torch_async_phase` (the specification) in numba, on
numpy views: the :class:`~sb3_mapprop.async_mapprop.state.UnitState` arrays, the traces, the optimizer's
gradients and the parameters are all updated in place, float32 throughout. Envs are independent
except for the gradients they add to, so each env runs its N' ticks in turn. :func:`deliver` is
:meth:`sb3_mapprop.common.backends.Backend.async_deliver` likewise. ``tests/test_async_kernel.py`` holds
the two implementations equal.

Layout as in :mod:`sb3_mapprop.common.kernel`: ``h[:, offs[l]:offs[l+1]]`` is ``H^{l+1}``; the potentials and
unit signals of every layer (output last) are concatenated with ``uoffs``.
"""

from __future__ import annotations

import numpy as np

from sb3_mapprop.common.jit import njit
from sb3_mapprop.common.kernel import _exp_nonpos, _softplus, _transposed

HEAD_CATEGORICAL = 0  # as sb3_mapprop.common.kernel's codes
ACT_SOFTPLUS = 0

_F0 = np.float32(0.0)
_F1 = np.float32(1.0)
# contraction and fast reciprocals, no reassociation (so the element-wise loops vectorise, sums stay in order)
_FM = {"nnan", "ninf", "nsz", "arcp", "contract", "afn"}


def _jit(fn):
    return njit(cache=True, fastmath=_FM, error_model="numpy")(fn)


def _inline(fn):
    return njit(cache=True, fastmath=_FM, error_model="numpy", inline="always")(fn)


@_inline
def _activate(p, act):
    """``g(p)`` and ``g'(p)`` of a hidden unit (softplus or relu), float32 (the sync kernel's libm-free softplus)."""
    if act == ACT_SOFTPLUS:
        return _softplus(p)
    return max(p, _F0), (_F1 if p > _F0 else _F0)


@_inline
def _affine_row(src, a, W, b, pot, c):
    """``pot[c:c+fan_out] = src[a:a+fan_in] @ W + b`` for one sample (axpy over W's rows, on row views)."""
    fan_in, fan_out = W.shape
    out = pot[c : c + fan_out]
    for j in range(fan_out):
        out[j] = b[j]
    for i in range(fan_in):
        v = src[a + i]
        row = W[i]
        for j in range(fan_out):
            out[j] += v * row[j]


@_inline
def _upper_potentials(h, Ws, bs, offs, uoffs, act, pot, mean, slope):
    """Potentials of layers 2..L at ``h`` (layer 1's depends only on the observation), and the hidden ones' means."""
    n_hidden = len(Ws) - 1
    for layer in range(1, n_hidden + 1):
        _affine_row(h, offs[layer - 1], Ws[layer], bs[layer], pot, uoffs[layer])
        if layer < n_hidden:
            for k in range(offs[layer], offs[layer + 1]):
                mean[k], slope[k] = _activate(pot[k], act)


@_inline
def _hidden_signals(h, n_h, inv_var, offs, mean, slope, sig):
    """``(H^l - g(pot)) g'(pot) / sigma_l^2`` of every hidden unit."""
    layer = 0
    for k in range(n_h):
        while k >= offs[layer + 1]:
            layer += 1
        sig[k] = (h[k] - mean[k]) * slope[k] * inv_var[layer]


@_inline
def _softmax(pot, start, stop, inv_t, probs):
    m = pot[start]
    for k in range(start, stop):
        m = max(m, pot[k])
    total = _F0
    for k in range(start, stop):
        e = _exp_nonpos((pot[k] - m) * inv_t)
        probs[k - start] = e
        total += e
    r = _F1 / total
    for k in range(start, stop):
        probs[k - start] *= r


@_inline
def _sample_output(pot, p0, probs, val, g, n_h, gaussian, deterministic, draws, tick, e, is_sampled, beta, keep, std):
    """Lines 22-23: a new output value (or the mode) at the current potential, and the output's momentum (eq. 12)."""
    n_pot = probs.shape[0]
    if gaussian:
        for k in range(n_pot):
            new = pot[p0 + k] if deterministic else pot[p0 + k] + std[k] * draws[tick, e, k]
            g[n_h + k] = beta * g[n_h + k] + keep * (new - val[k])
            val[k] = new
        return
    chosen = 0
    if deterministic:
        for k in range(n_pot):
            if pot[p0 + k] > pot[p0 + chosen]:
                chosen = k
    else:  # inverse CDF: how many cumulative probabilities are <= the draw
        cum = _F0
        u = draws[tick, e, 0]
        for k in range(n_pot):
            cum += probs[k]
            if cum <= u:
                chosen += 1
        chosen = min(chosen, n_pot - 1)
    new = np.float32(chosen)
    change = _F1 if (new != val[0] or not is_sampled) else _F0  # an episode's first choice is a change
    g[n_h] = beta * g[n_h] + keep * change
    val[0] = new


@_inline
def _output_signal(pot, p0, probs, val, gaussian, inv_t, inv_var, sig):
    """``d log pi_L(A | H^{L-1}) / d potential`` into ``sig[p0:]``."""
    n_pot = probs.shape[0]
    if gaussian:
        for k in range(n_pot):
            sig[p0 + k] = (val[k] - pot[p0 + k]) * inv_var[k]
    else:
        a = np.int64(val[0])
        for k in range(n_pot):
            sig[p0 + k] = ((_F1 if k == a else _F0) - probs[k]) * inv_t


@_inline
def _accumulate(zw, zb, src, a, s, width, decay):
    """``z <- decay z + H^{l-1} (outer) s`` (the layer's input ``src[a:a+fan_in]``), and the bias trace."""
    for k in range(width):
        zb[k] = decay * zb[k] + s[k]
    for i in range(zw.shape[0]):
        v = src[a + i]
        row = zw[i]
        for k in range(width):
            row[k] = decay * row[k] + v * s[k]


@_inline
def _hidden_gradients(h, WTs, offs, uoffs, inv_var, mean, sig, grad):
    """eq. 9 for every hidden layer from the current values: ``(g(pot) - H^l) / sigma_l^2 + signal^{l+1} (W^{l+1})^T``."""
    for layer in range(len(offs) - 1):
        a, b = offs[layer], offs[layer + 1]
        iv = inv_var[layer]
        for k in range(a, b):
            grad[k] = (mean[k] - h[k]) * iv
        WT = WTs[layer + 1]
        up = uoffs[layer + 1]
        out = grad[a:b]
        for j in range(WT.shape[0]):
            sj = sig[up + j]
            row = WT[j]
            for k in range(b - a):
                out[k] += sj * row[k]


@_inline
def _descend(gw, gb, zw, zb, d):
    """``G -= d z`` for a layer's weights and biases."""
    for k in range(gb.shape[0]):
        gb[k] -= d * zb[k]
    for i in range(gw.shape[0]):
        g_row, z_row = gw[i], zw[i]
        for k in range(gw.shape[1]):
            g_row[k] -= d * z_row[k]


@_inline
def _update_hidden(h, g, WTs, offs, uoffs, inv_var, steps, mean, sig, grad, active, beta, keep):
    """eq. 8 on every active hidden layer, all from the current values, and eq. 12's momentum."""
    _hidden_gradients(h, WTs, offs, uoffs, inv_var, mean, sig, grad)
    for layer in range(len(offs) - 1):
        if active[layer]:
            alpha_h = np.float32(steps[layer])
            for k in range(offs[layer], offs[layer + 1]):
                change = alpha_h * grad[k]
                h[k] = h[k] + change
                g[k] = beta * g[k] + keep * change


@_inline
def _hidden_traces(
    e, xe, h, g, offs, sig, s, active, coef, alpha, eps, decay, Zw, Zb, Gw, Gb, queue, queue_len, events, n_envs
):
    """Line 9 (eq. 13) on every active hidden layer at the new values, then lines 10-12 where its queue holds a TD error."""
    for layer in range(len(offs) - 1):
        if not active[layer]:
            continue
        a, b = offs[layer], offs[layer + 1]
        for k in range(a, b):
            s[k - a] = sig[k] * (_F1 / (eps + alpha * g[k] * g[k])) * coef
        zw, zb = Zw[layer][e], Zb[layer][e]
        _accumulate(zw, zb, xe if layer == 0 else h, 0 if layer == 0 else offs[layer - 1], s, b - a, decay)
        if queue_len[e, layer] > 0:
            _pop(queue, queue_len, e, layer, zw, zb, Gw[layer], Gb[layer], np.float32(n_envs))
            events[layer] = True


@_inline
def _pop(queue, queue_len, e, layer, zw, zb, gw, gb, n_envs):
    """Lines 10-12: the oldest queued TD error of the layer, applied with its trace as it is (``G -= delta z / n_envs``)."""
    q = queue[e, layer]
    _descend(gw, gb, zw, zb, q[0] / n_envs)
    for k in range(q.shape[0] - 1):
        q[k] = q[k + 1]
    q[q.shape[0] - 1] = _F0
    queue_len[e, layer] -= 1


@_jit
def async_phase(x, network, units, phase, draws, learning):
    """
    N' ticks of Algorithm 3 on every env, in place (see :meth:`sb3_mapprop.common.backends.Backend.async_phase`).

    :param x: the network's input, ``(n, features)``
    :param network: ``(Ws, bs, offs, uoffs, inv_var, steps, act, head, inv_t, out_std, inv_out_var)``: the
        weights, layout, inverse variances, settle step sizes, activation, head and its constants
    :param units: ``(hidden, output, sampled, momentum, queue, queue_len)``, the :class:`UnitState` arrays
    :param phase: ``(clamped, deterministic, critic, beta, alpha, eps, decay, n_ticks, update_prob)``
    :param draws: ``(normal, uniform, schedule)``: ``(ticks, n, potentials)`` standard normal draws of a
        sampled Gaussian output, ``(ticks, n, 1)`` uniform draws of a sampled softmax output, ``(ticks, n,
        hidden layers)`` uniform draws of the random schedule; each empty where unused (the paper's schedule
        updates every layer at every tick)
    :param learning: ``(has_traces, Zw, Zb, Gw, Gb, events, n_envs)``: whether to keep the traces ``Zw``/``Zb``
        and apply queued TD errors to ``Gw``/``Gb`` (otherwise these are not touched), per layer whether a TD
        error was applied, and the traces' envs (a TD error adds ``-delta z / n_envs``)
    :return: the output layer's potential after the phase, ``(n, potentials)``
    """
    Ws, bs, offs, uoffs, inv_var, steps, act, head, inv_t, out_std, inv_out_var = network
    hidden, output, sampled, momentum, queue, queue_len = units
    clamped, deterministic, critic, beta, alpha, eps, decay, n_ticks, update_prob = phase
    normal, uniform, schedule = draws
    has_traces, Zw, Zb, Gw, Gb, events, n_envs = learning
    n = x.shape[0]
    n_hidden = len(Ws) - 1
    n_h = offs[n_hidden]
    p0 = uoffs[n_hidden]
    n_pot = uoffs[n_hidden + 1] - p0
    f_beta, f_keep = np.float32(beta), np.float32(1.0 - beta)
    f_alpha, f_eps, f_decay = np.float32(alpha), np.float32(eps), np.float32(decay)
    f_inv_t, f_inv_var, f_std = np.float32(inv_t), inv_out_var, out_std  # per output unit
    gaussian = head != HEAD_CATEGORICAL
    WTs = _transposed(Ws, True)
    pot = np.zeros(p0 + n_pot, dtype=np.float32)
    sig = np.zeros(p0 + n_pot, dtype=np.float32)
    mean = np.zeros(max(n_h, 1), dtype=np.float32)
    slope = np.zeros(max(n_h, 1), dtype=np.float32)
    grad = np.zeros(max(n_h, 1), dtype=np.float32)
    probs = np.zeros(n_pot, dtype=np.float32)
    s = np.zeros(max(n_h, n_pot), dtype=np.float32)
    active = np.ones(max(n_hidden, 1), dtype=np.bool_)
    result = np.empty((n, n_pot), dtype=np.float32)
    for e in range(n):
        xe, h, g, val = x[e], hidden[e], momentum[e], output[e]
        last_in = xe if n_hidden == 0 else h
        last_a = 0 if n_hidden == 0 else offs[n_hidden - 1]
        # layer 1's potential, mean and slope depend only on the observation
        _affine_row(xe, 0, Ws[0], bs[0], pot, 0)
        if n_hidden > 0:
            for k in range(offs[1]):
                mean[k], slope[k] = _activate(pot[k], act)
            _upper_potentials(h, Ws, bs, offs, uoffs, act, pot, mean, slope)
        is_sampled = sampled[e]
        for tick in range(n_ticks):
            # pot[p0:] is the output's potential at the current H^{L-1}; lines 22-24 (or 33-34 clamped)
            if not gaussian:
                _softmax(pot, p0, p0 + n_pot, f_inv_t, probs)
            if clamped:
                for k in range(output.shape[1]):
                    g[n_h + k] = f_beta * g[n_h + k]
            else:
                draws = normal if gaussian else uniform
                _sample_output(
                    pot, p0, probs, val, g, n_h, gaussian, deterministic, draws, tick, e, is_sampled, f_beta, f_keep, f_std
                )
                is_sampled = True
            _output_signal(pot, p0, probs, val, gaussian, f_inv_t, f_inv_var, sig)
            if has_traces:
                coef = (val[0] - pot[p0]) if critic else _F1  # eq. 17's (A - A_bar) for the critic
                for k in range(n_pot):  # eq. 13 on line 24 (a softmax is one unit: one momentum)
                    gk = g[n_h + k] if gaussian else g[n_h]
                    s[k] = sig[p0 + k] * (_F1 / (f_eps + f_alpha * gk * gk)) * coef
                _accumulate(Zw[n_hidden][e], Zb[n_hidden][e], last_in, last_a, s, n_pot, f_decay)
            if n_hidden == 0:
                continue
            # line 25/35: one HIDDEN_UNITS_UPDATE of every hidden layer the schedule picks, from the current values
            for layer in range(n_hidden):
                active[layer] = (schedule[tick, e, layer] < np.float32(update_prob)) if schedule.shape[0] > 0 else True
            _hidden_signals(h, n_h, inv_var, offs, mean, slope, sig)
            _update_hidden(h, g, WTs, offs, uoffs, inv_var, steps, mean, sig, grad, active, f_beta, f_keep)
            _upper_potentials(h, Ws, bs, offs, uoffs, act, pot, mean, slope)
            if has_traces:
                _hidden_signals(h, n_h, inv_var, offs, mean, slope, sig)
                coef = (val[0] - pot[p0]) if critic else _F1
                _hidden_traces(
                    e,
                    xe,
                    h,
                    g,
                    offs,
                    sig,
                    s,
                    active,
                    coef,
                    f_alpha,
                    f_eps,
                    f_decay,
                    Zw,
                    Zb,
                    Gw,
                    Gb,
                    queue,
                    queue_len,
                    events,
                    n_envs,
                )
        sampled[e] = is_sampled
        for k in range(n_pot):
            result[e, k] = pot[p0 + k]
    return result


@_inline
def _deliver_weights(weight, queue, envs, with_queue, layer, per_env):
    """Per env, the TD error a layer takes (with its queued ones where ``with_queue``); whether any is nonzero."""
    nonzero = False
    for e in range(weight.shape[0]):
        w = weight[e]
        if with_queue and envs[e]:
            total = _F0
            for k in range(queue.shape[2]):
                total += queue[e, layer, k]
            w = w + total
        per_env[e] = w
        nonzero = nonzero or w != _F0
    return nonzero


@_jit
def deliver(weight, Zw, Zb, Gw, Gb, events, first, queue, queue_len, envs, with_queue, n_envs):
    """
    :meth:`sb3_mapprop.common.backends.Backend.async_deliver` in place: for layers ``first..L-1``, ``G -= sum_env
    (w / n_envs) z`` with ``w`` the env's TD error (``weight``, 0 where it does not take one) plus, with
    ``with_queue`` and for a hidden layer, the sum of that layer's queue; a layer whose every ``w`` is 0 is
    skipped. With ``with_queue`` the chosen envs' queues are emptied afterwards.
    """
    n = weight.shape[0]
    n_hidden = len(Zw) - 1
    per_env = np.empty(n, dtype=np.float32)
    f_envs = np.float32(n_envs)
    for layer in range(first, n_hidden + 1):
        if not _deliver_weights(weight, queue, envs, with_queue and layer < n_hidden, layer, per_env):
            continue
        for e in range(n):
            d = per_env[e] / f_envs
            if d != _F0:
                _descend(Gw[layer], Gb[layer], Zw[layer][e], Zb[layer][e], d)
        events[layer] = True
    if with_queue:
        for e in range(n):
            if envs[e]:
                queue[e] = _F0
                queue_len[e] = 0
