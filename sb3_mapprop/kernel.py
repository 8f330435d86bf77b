"""A lean CPU kernel for tiny batches: the same mathematics as :mod:`sb3_mapprop.coagent`, compiled.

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

import numpy as np
from numba import njit

HEAD_CATEGORICAL = 0
HEAD_GAUSSIAN = 1
ACT_SOFTPLUS = 0
ACT_RELU = 1


@njit(cache=True, fastmath=True)
def _potential(src, src_col, W, b, out, col):
    # out[:, col:col+fan_out] = src[:, src_col:src_col+fan_in] @ W + b; indexing whole C-contiguous
    # arrays (not slices) with the inner loop over contiguous j lets the compiler vectorise
    n_batch = src.shape[0]
    fan_in, fan_out = W.shape
    for n in range(n_batch):
        for j in range(fan_out):
            out[n, col + j] = b[j]
        for i in range(fan_in):
            xi = src[n, src_col + i]
            for j in range(fan_out):
                out[n, col + j] += xi * W[i, j]


@njit(cache=True)
def _activate(pot, mean, slope, start, stop, act):
    n_batch = pot.shape[0]
    for n in range(n_batch):
        for k in range(start, stop):
            p = pot[n, k]
            if act == ACT_SOFTPLUS:
                # softplus and sigmoid, stable for large |p|
                if p > 0:
                    e = np.exp(-p)
                    mean[n, k] = p + np.log1p(e)
                    slope[n, k] = 1.0 / (1.0 + e)
                else:
                    e = np.exp(p)
                    mean[n, k] = np.log1p(e)
                    slope[n, k] = e / (1.0 + e)
            else:
                mean[n, k] = p if p > 0 else 0.0
                slope[n, k] = 1.0 if p > 0 else 0.0


@njit(cache=True)
def _head_probs(pot, start, stop, temperature, probs):
    n_batch = pot.shape[0]
    for n in range(n_batch):
        m = pot[n, start]
        for k in range(start, stop):
            if pot[n, k] > m:
                m = pot[n, k]
        total = 0.0
        for k in range(start, stop):
            probs[n, k - start] = np.exp((pot[n, k] - m) / temperature)
            total += probs[n, k - start]
        for k in range(start, stop):
            probs[n, k - start] /= total


@njit(cache=True)
def _signals(x, Ws, bs, h, offs, uoffs, variances, act, head, action_idx, action_val, temperature, out_var,
             pot, mean, slope, sig, probs, skip_first):
    """Unit signals of every layer (see coagent.CoagentNetwork.unit_signals); layer 1's potential is
    skipped when ``skip_first`` because it depends only on the observation."""
    n_layers = len(Ws)
    n_hidden = n_layers - 1
    n_batch = x.shape[0]
    for l in range(n_layers):
        if l == 0:
            if not skip_first:
                _potential(x, 0, Ws[0], bs[0], pot, uoffs[0])
                _activate(pot, mean, slope, uoffs[0], uoffs[1], act)
        else:
            _potential(h, offs[l - 1], Ws[l], bs[l], pot, uoffs[l])
            if l < n_hidden:
                _activate(pot, mean, slope, uoffs[l], uoffs[l + 1], act)
        if l < n_hidden:
            inv_var = 1.0 / variances[l]
            for n in range(n_batch):
                for k in range(uoffs[l], uoffs[l + 1]):
                    sig[n, k] = (h[n, k] - mean[n, k]) * slope[n, k] * inv_var
    start = uoffs[n_hidden]
    stop = uoffs[n_hidden + 1]
    if head == HEAD_CATEGORICAL:
        _head_probs(pot, start, stop, temperature, probs)
        for n in range(n_batch):
            a = action_idx[n]
            for k in range(start, stop):
                onehot = 1.0 if k - start == a else 0.0
                sig[n, k] = (onehot - probs[n, k - start]) / temperature
    else:
        for n in range(n_batch):
            for k in range(start, stop):
                sig[n, k] = (action_val[n, k - start] - pot[n, k]) / out_var


@njit(cache=True, fastmath=True)
def _hidden_gradient(h, Ws, offs, uoffs, variances, mean, sig, grad):
    # eq. 9: (g(pot) - H^l) / sigma_l^2 + signal^{l+1} (W^{l+1})^T, for every hidden layer
    n_hidden = len(Ws) - 1
    n_batch = h.shape[0]
    for l in range(n_hidden):
        W_up = Ws[l + 1]
        fan_up = W_up.shape[1]
        inv_var = 1.0 / variances[l]
        up = uoffs[l + 1]
        for n in range(n_batch):
            for i in range(offs[l + 1] - offs[l]):
                k = offs[l] + i
                acc = (mean[n, k] - h[n, k]) * inv_var
                for j in range(fan_up):
                    acc += sig[n, up + j] * W_up[i, j]
                grad[n, k] = acc


@njit(cache=True)
def settle(x, Ws, bs, h, offs, uoffs, variances, steps, act, head, action_idx, action_val, temperature,
           out_var, n_steps, noise):
    """
    N synchronous steps of eq. 8/9 on ``h`` (modified in place), output clamped.

    :param noise: ``(n_steps, batch, n_hidden_units)`` noise added after each step, or an empty array
    :return: ``(pot, sig, residual)``: potentials and unit signals of every layer at the settled
        values, and the per-sample norm of ``grad_H log Pr(H | S, A)`` there
    """
    n_batch = x.shape[0]
    n_units = uoffs[len(uoffs) - 1]
    n_h = offs[len(offs) - 1]
    pot = np.empty((n_batch, n_units), dtype=np.float32)
    mean = np.zeros((n_batch, n_units), dtype=np.float32)
    slope = np.zeros((n_batch, n_units), dtype=np.float32)
    sig = np.empty((n_batch, n_units), dtype=np.float32)
    probs = np.empty((n_batch, n_units), dtype=np.float32)
    grad = np.empty((n_batch, n_h), dtype=np.float32)
    n_hidden = len(Ws) - 1
    _signals(x, Ws, bs, h, offs, uoffs, variances, act, head, action_idx, action_val, temperature, out_var,
             pot, mean, slope, sig, probs, False)
    for step in range(n_steps):
        _hidden_gradient(h, Ws, offs, uoffs, variances, mean, sig, grad)
        for l in range(n_hidden):
            alpha = steps[l]
            for n in range(n_batch):
                for k in range(offs[l], offs[l + 1]):
                    h[n, k] += alpha * grad[n, k]
        if noise.shape[0] > 0:
            for n in range(n_batch):
                for k in range(n_h):
                    h[n, k] += noise[step, n, k]
        _signals(x, Ws, bs, h, offs, uoffs, variances, act, head, action_idx, action_val, temperature,
                 out_var, pot, mean, slope, sig, probs, True)
    _hidden_gradient(h, Ws, offs, uoffs, variances, mean, sig, grad)
    residual = np.zeros(n_batch, dtype=np.float32)
    for n in range(n_batch):
        acc = 0.0
        for k in range(n_h):
            acc += grad[n, k] * grad[n, k]
        residual[n] = np.sqrt(acc)
    return pot, sig, residual


@njit(cache=True)
def sample(x, Ws, bs, offs, uoffs, stds, act, head, temperature, out_std, normal, uniform, deterministic):
    """
    Feed-forward sampling (Algorithm 2, line 10) with externally drawn noise.

    :param normal: ``(batch, n_hidden_units + n_outputs)`` standard normal draws
    :param uniform: ``(batch,)`` uniform draws for a categorical head
    :return: ``(h, output_potential, action_idx, action_val)``
    """
    n_batch = x.shape[0]
    n_units = uoffs[len(uoffs) - 1]
    n_hidden = len(Ws) - 1
    n_h = offs[len(offs) - 1]
    pot = np.empty((n_batch, n_units), dtype=np.float32)
    mean = np.zeros((n_batch, n_units), dtype=np.float32)
    slope = np.zeros((n_batch, n_units), dtype=np.float32)
    h = np.empty((n_batch, n_h), dtype=np.float32)
    for l in range(n_hidden):
        if l == 0:
            _potential(x, 0, Ws[0], bs[0], pot, uoffs[0])
        else:
            _potential(h, offs[l - 1], Ws[l], bs[l], pot, uoffs[l])
        _activate(pot, mean, slope, uoffs[l], uoffs[l + 1], act)
        for n in range(n_batch):
            for k in range(offs[l], offs[l + 1]):
                h[n, k] = mean[n, k] if deterministic else mean[n, k] + stds[l] * normal[n, k]
    _potential(h, offs[n_hidden - 1], Ws[n_hidden], bs[n_hidden], pot, uoffs[n_hidden])
    start = uoffs[n_hidden]
    n_out = n_units - start
    out_pot = pot[:, start:].copy()
    action_idx = np.zeros(n_batch, dtype=np.int64)
    action_val = np.empty((n_batch, n_out), dtype=np.float32)
    if head == HEAD_CATEGORICAL:
        probs = np.empty((n_batch, n_out), dtype=np.float32)
        _head_probs(pot, start, n_units, temperature, probs)
        for n in range(n_batch):
            if deterministic:
                best = 0
                for k in range(n_out):
                    if out_pot[n, k] > out_pot[n, best]:
                        best = k
                action_idx[n] = best
            else:
                cum = 0.0
                chosen = n_out - 1
                for k in range(n_out):
                    cum += probs[n, k]
                    if uniform[n] < cum:
                        chosen = k
                        break
                action_idx[n] = chosen
            for k in range(n_out):
                action_val[n, k] = probs[n, k]
    else:
        for n in range(n_batch):
            for k in range(n_out):
                action_val[n, k] = out_pot[n, k] if deterministic else out_pot[n, k] + out_std * normal[n, n_h + k]
    return h, out_pot, action_idx, action_val


@njit(cache=True, fastmath=True)
def trace_step(x, h, offs, uoffs, sig, coef, decay, delta, Zw, Zb, Gw, Gb):
    """
    One step of Algorithm 2's trace phase and the update it implies, for every layer.

    ``z <- decay * z + H^{l-1} (outer) (coef * signal^l)`` per env, then the ascent direction
    ``mean_env(delta * z)`` is written into ``Gw``/``Gb`` negated (a torch optimizer descends).

    :param coef: per-env factor on the gradient (1 for the actor; the critic rule's factor)
    :param decay: per-env ``gamma * lambda``, or 0 where an episode starts
    :param delta: per-env TD error
    """
    n_layers = len(Zw)
    n_env = x.shape[0]
    for l in range(n_layers):
        zw = Zw[l]
        zb = Zb[l]
        gw = Gw[l]
        gb = Gb[l]
        fan_in = zw.shape[1]
        fan_out = zw.shape[2]
        gw[:, :] = 0.0
        gb[:] = 0.0
        u0 = uoffs[l]
        for e in range(n_env):
            d = decay[e]
            c = coef[e]
            w = delta[e] / n_env
            for j in range(fan_out):
                s = c * sig[e, u0 + j]
                zb[e, j] = d * zb[e, j] + s
                gb[j] -= w * zb[e, j]
            for i in range(fan_in):
                xi = x[e, i] if l == 0 else h[e, offs[l - 1] + i]
                for j in range(fan_out):
                    z = d * zw[e, i, j] + xi * c * sig[e, u0 + j]
                    zw[e, i, j] = z
                    gw[i, j] -= w * z


class KernelNetwork:
    """
    Numpy views of a :class:`~sb3_mapprop.coagent.CoagentNetwork`'s parameters, and the calls above.

    The views share memory with the torch parameters (CPU only), so an optimizer step or a
    ``load_state_dict`` is seen here without copying.

    :param net: the network; use :func:`supports` first
    """

    def __init__(self, net) -> None:
        from sb3_mapprop.coagent import CategoricalHead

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

    @staticmethod
    def supports(net) -> bool:
        """Whether the kernel implements this network (CPU float32, softmax or Gaussian head)."""
        import torch

        from sb3_mapprop.coagent import CategoricalHead, GaussianHead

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
        return [h[:, a:b] for a, b in zip(self.offs[:-1], self.offs[1:])]

    def concat(self, hiddens) -> np.ndarray:
        return np.ascontiguousarray(np.concatenate(hiddens, axis=1), dtype=np.float32)

    def sample(self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False):
        """:return: ``(h, output_potential, action_idx, action_val)`` as in :func:`sample`."""
        n = obs.shape[0]
        normal = rng.standard_normal((n, int(self.uoffs[-1])), dtype=np.float32)
        uniform = rng.random(n, dtype=np.float32)
        return sample(obs, self.Ws, self.bs, self.offs, self.uoffs, self.stds, self.act, self.head,
                      self.temperature, np.sqrt(self.out_var), normal, uniform, deterministic)

    def settle(self, obs, h, output, n_steps: int, step_sizes, noise_std: float = 0.0, rng=None):
        """
        Settle ``h`` in place with ``output`` clamped (action indices for a softmax head, values otherwise).

        :return: ``(pot, sig, residual)`` as in :func:`settle`
        """
        n = obs.shape[0]
        if self.head == HEAD_CATEGORICAL:
            idx, val = np.asarray(output, dtype=np.int64).reshape(n), np.zeros((n, 1), dtype=np.float32)
        else:
            idx, val = np.zeros(n, dtype=np.int64), np.asarray(output, dtype=np.float32).reshape(n, -1)
        if noise_std > 0:
            noise = (noise_std * rng.standard_normal((n_steps, n, int(self.offs[-1])))).astype(np.float32)
        else:
            noise = np.zeros((0, 1, 1), dtype=np.float32)
        return settle(obs, self.Ws, self.bs, h, self.offs, self.uoffs, self.variances,
                      np.asarray(step_sizes, dtype=np.float32), self.act, self.head, idx, val,
                      self.temperature, self.out_var, n_steps, noise)


@njit(cache=True)
def squared_norms(arrays):
    """Sum of squares of each array (non-finite when any entry is)."""
    out = np.empty(len(arrays), dtype=np.float64)
    for a in range(len(arrays)):
        flat = arrays[a].ravel()
        acc = 0.0
        for i in range(flat.size):
            acc += flat[i] * flat[i]
        out[a] = acc
    return out
