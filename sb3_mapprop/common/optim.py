"""Adam with a compiled step for many tiny CPU tensors (same state and results as torch.optim.Adam),
optionally accumulating its steps in float64 master weights."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch as th
from torch.optim import optimizer as torch_optimizer

from sb3_mapprop.common import kernel
from sb3_mapprop.common.buffers import _td_errors
from sb3_mapprop.common.jit import njit


# moments below this are flushed to zero: with zero gradients exp_avg decays by beta1 per step into
# denormals within a few hundred steps (and exp_avg_sq more slowly), where every multiply takes a
# microcode assist (docs: performance); what they would add to a step is below lr * 1e-21
_TINY = np.float32(1e-30)
_TINY_GRAD = np.float32(1e-15)  # below this g * g (< 1e-30) would itself be denormal-bound: taken as 0
_CHECK = np.bool_(True)  # not a literal True: adam_step is compiled once for this and Python's bool


@njit(cache=True, fastmath={"nsz", "contract"}, error_model="numpy")
def _adam_f32(p, g, m, v, beta1, beta2, step_size, bias2_sqrt, eps):
    """torch's float32 update, in place: every operand float32 as in torch's CPU kernels."""
    one_m_b1 = np.float32(1.0 - beta1)
    b2 = np.float32(beta2)
    one_m_b2 = np.float32(1.0 - beta2)
    neg_step = np.float32(-step_size)
    b2s = np.float32(bias2_sqrt)
    e = np.float32(eps)
    zero = np.float32(0.0)
    for i in range(p.size):
        gi = g[i]
        mi = m[i] + (gi - m[i]) * one_m_b1  # lerp_(grad, 1 - beta1)
        g2 = gi * gi if abs(gi) > _TINY_GRAD else zero
        vi = v[i] * b2 + one_m_b2 * g2  # mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        mi = mi if abs(mi) > _TINY else zero
        vi = vi if vi > _TINY else zero
        m[i] = mi
        v[i] = vi
        p[i] += neg_step * mi / (np.sqrt(vi) / b2s + e)  # addcdiv_(exp_avg, denom, value=-step_size)


@njit(cache=True, fastmath={"nsz", "contract"}, error_model="numpy")
def _adam_master(p, w, g, m, v, beta1, beta2, step_size, bias2_sqrt, eps):
    """The float64 master-weight update (KernelAdam._master_step_torch's math): moments in float32 as
    torch keeps them, the step taken in float64 on ``w`` and rounded into ``p``."""
    one_m_b1 = np.float32(1.0 - beta1)
    b2 = np.float32(beta2)
    one_m_b2 = np.float32(1.0 - beta2)
    zero = np.float32(0.0)
    for i in range(p.size):
        if np.float32(w[i]) != p[i]:  # changed from outside (a loaded state dict): take it over
            w[i] = p[i]
        gi = g[i]
        mi = m[i] + (gi - m[i]) * one_m_b1
        g2 = gi * gi if abs(gi) > _TINY_GRAD else zero
        vi = v[i] * b2 + one_m_b2 * g2
        mi = mi if abs(mi) > _TINY else zero
        vi = vi if vi > _TINY else zero
        m[i] = mi
        v[i] = vi
        w[i] -= step_size * np.float64(mi) / (np.sqrt(np.float64(vi)) / bias2_sqrt + eps)
        p[i] = w[i]


@njit(cache=True, fastmath={"nsz", "contract"}, error_model="numpy")
def _adam_f32_finite(p, g, m, v, beta1, beta2, step_size, bias2_sqrt, eps):
    """Whether :func:`_adam_f32` would leave every entry of ``p`` finite (same arithmetic, nothing written)."""
    one_m_b1 = np.float32(1.0 - beta1)
    b2 = np.float32(beta2)
    one_m_b2 = np.float32(1.0 - beta2)
    neg_step = np.float32(-step_size)
    b2s = np.float32(bias2_sqrt)
    e = np.float32(eps)
    zero = np.float32(0.0)
    ok = True
    for i in range(p.size):
        gi = g[i]
        mi = m[i] + (gi - m[i]) * one_m_b1
        g2 = gi * gi if abs(gi) > _TINY_GRAD else zero
        vi = v[i] * b2 + one_m_b2 * g2
        mi = mi if abs(mi) > _TINY else zero
        vi = vi if vi > _TINY else zero
        # accumulated, not an early return: a loop without exits vectorises
        ok &= np.isfinite(p[i] + neg_step * mi / (np.sqrt(vi) / b2s + e))
    return ok


@njit(cache=True, fastmath={"nsz", "contract"}, error_model="numpy")
def _adam_master_finite(w, g, m, v, beta1, beta2, step_size, bias2_sqrt, eps):
    """Whether :func:`_adam_master` would leave every weight finite in float32 (nothing written)."""
    one_m_b1 = np.float32(1.0 - beta1)
    b2 = np.float32(beta2)
    one_m_b2 = np.float32(1.0 - beta2)
    zero = np.float32(0.0)
    ok = True
    for i in range(w.size):
        gi = g[i]
        mi = m[i] + (gi - m[i]) * one_m_b1
        g2 = gi * gi if abs(gi) > _TINY_GRAD else zero
        vi = v[i] * b2 + one_m_b2 * g2
        mi = mi if abs(mi) > _TINY else zero
        vi = vi if vi > _TINY else zero
        ok &= np.isfinite(np.float32(w[i] - step_size * np.float64(mi) / (np.sqrt(np.float64(vi)) / bias2_sqrt + eps)))
    return ok


@njit(cache=True)
def adam_step(params, g, m, v, steps, lrs, offs, beta1, beta2, eps, masters, check):
    """
    torch.optim.Adam's update (no weight decay, amsgrad or maximize) over every parameter in one call.

    The optimizer's state is flat: ``g``, ``m``, ``v`` (gradients, exp_avg, exp_avg_sq) hold every
    parameter's entries back to back, parameter ``a`` at ``offs[a]:offs[a + 1]``; ``steps`` are the
    per-parameter step counters (incremented here) and ``lrs`` their rates. ``masters`` are where the
    steps accumulate: float64 copies of the parameters, flat like ``m`` (rounded into ``params`` after
    each step: the reference's rates of 1e-8 on weights near 0.3 are below half a float32 ulp, so in
    place most of those steps would round to nothing), or an empty array for torch's in-place float32
    update. A master whose parameter was changed from outside (a loaded state dict) takes the
    parameter's value first.

    With ``check`` the step is first computed without writing anything (the same arithmetic) and taken
    only if every resulting parameter is finite.

    The in-place update is float32 throughout like torch's (the bias corrections and the step size are
    Python floats there too, computed here in float64 from the float32 step count); moments below
    1e-30 are flushed to zero so that zero gradients do not run into denormal arithmetic.

    :return: -1 when the step was taken, else the index of the first parameter it would have made non-finite
    """
    master = masters.size > 0
    if check:
        for a in range(len(params)):
            step = np.float64(steps[a]) + 1.0
            bias1 = 1.0 - beta1**step
            bias2_sqrt = np.sqrt(1.0 - beta2**step)
            step_size = lrs[a] / bias1
            lo, hi = offs[a], offs[a + 1]
            p = params[a]
            if master:
                # a master changed from outside is taken over from its parameter first (as the step does)
                source = masters[lo:hi].copy()
                for i in range(p.size):
                    if np.float32(source[i]) != p[i]:
                        source[i] = p[i]
                ok = _adam_master_finite(source, g[lo:hi], m[lo:hi], v[lo:hi], beta1, beta2, step_size, bias2_sqrt, eps)
            else:
                ok = _adam_f32_finite(p, g[lo:hi], m[lo:hi], v[lo:hi], beta1, beta2, step_size, bias2_sqrt, eps)
            if not ok:
                return a
    for a in range(len(params)):
        steps[a] += 1.0
        step = np.float64(steps[a])
        bias1 = 1.0 - beta1**step
        bias2_sqrt = np.sqrt(1.0 - beta2**step)
        step_size = lrs[a] / bias1
        lo, hi = offs[a], offs[a + 1]
        if master:
            _adam_master(params[a], masters[lo:hi], g[lo:hi], m[lo:hi], v[lo:hi], beta1, beta2, step_size, bias2_sqrt, eps)
        else:
            _adam_f32(params[a], g[lo:hi], m[lo:hi], v[lo:hi], beta1, beta2, step_size, bias2_sqrt, eps)
    return -1


@njit(cache=True, inline="always")
def annealed_rates(lrs, plan, frac):
    """Every parameter's rate at anneal fraction ``frac`` (``frac < 0``: the rates are left as they are), as
    ``BaseMAPProp._update_learning_rate`` sets them: ``base * (first + (last - first) * frac)``, the same float64
    arithmetic (this function has no fast-math flags, so nothing is contracted or reordered).

    :param plan: ``(base, first, last)``: the base rate (one-element array) and each parameter's scales
    """
    if frac >= 0.0:
        base, first, last = plan
        for a in range(lrs.size):
            lrs[a] = base[0] * (first[a] + (last[a] - first[a]) * frac)


@njit(cache=True, inline="always")
def _add_stats(stats, squares, n_actor, a_res, c_res, delta):
    """An update's statistics added to ``stats``: the actor's and the critic's gradient norms (``sqrt`` of the sums
    of the first ``n_actor`` squared norms and of the rest), the two settle residuals, the mean TD error and the
    count, in that order (``OnlineLearner.stats``)."""
    a_sq = 0.0
    c_sq = 0.0
    for i in range(n_actor):
        a_sq += squares[i]
    for i in range(n_actor, len(squares)):
        c_sq += squares[i]
    mean = 0.0
    for e in range(delta.size):
        mean += np.float64(delta[e])
    stats[0] += np.sqrt(a_sq)
    stats[1] += np.sqrt(c_sq)
    stats[2] += a_res
    stats[3] += c_res
    stats[4] += mean / delta.size
    stats[5] += 1.0


@njit(cache=True)
def online_td_step_bundled(
    bundle, x, delta, decay, a_h, a_idx, a_val, c_h, c_out, c_before, stats, rewards, values, starts, t, next_values,
    next_dones, gamma, decay_rate, frac,
):  # fmt: skip
    """Algorithm 2's update of stored step ``t`` of a rollout buffer and its checked Adam step, in one call:

    1. the rates at anneal fraction ``frac`` (:func:`annealed_rates`; ``-1.0``: as they are);
    2. the step's TD error into ``delta`` (the buffer's ``advantages[t]``: ``MAPPropRolloutBuffer.td_error``'s
       arithmetic) and the traces' decay into ``decay`` (``decay_rate`` = ``gamma * lambda``, 0 where an episode
       started);
    3. :func:`sb3_mapprop.common.kernel.online_update` (settle both networks, traces, gradients, squared norms);
    4. where every gradient is finite, :func:`adam_step`, checked; its statistics added to ``stats``.

    :param bundle: the constant arguments (``CompiledOnlineLearner``'s :class:`~sb3_mapprop.common.kernel.ArgBundle`)
    :param rewards: the buffer's rewards, ``(n_steps, n_envs)``; ``values`` and ``starts`` (episode starts) likewise
    :return: ``(squared norms, bad)``: ``bad`` is -1 when the step was taken, -2 when a gradient was not finite
        (no step), else the index of the first parameter the step would have made non-finite (no step)
    """
    settings, actor, critic, adam_args, n_actor, plan = bundle.items
    annealed_rates(adam_args[5], plan, frac)
    _td_errors(rewards[t], values[t], next_values, next_dones, gamma, delta)
    for e in range(decay.size):
        decay[e] = decay_rate * (np.float32(1.0) - starts[t, e])
    a_res, c_res, squares = kernel.online_update(
        x, delta, decay, settings, actor, a_h, a_idx, a_val, critic, c_h, c_out, c_before
    )
    for value in squares:
        if not np.isfinite(value):
            return squares, -2
    params, g, m, v, steps, lrs, offs, beta1, beta2, eps, masters = adam_args
    bad = adam_step(params, g, m, v, steps, lrs, offs, beta1, beta2, eps, masters, _CHECK)
    if bad == -1:
        _add_stats(stats, squares, n_actor, a_res, c_res, delta)
    return squares, bad


@njit(cache=True)
def _gather(arrays, out):
    """``arrays`` back to back into ``out``."""
    k = 0
    for a in range(len(arrays)):
        src = arrays[a]
        for i in range(src.size):
            out[k + i] = src[i]
        k += src.size


def flat_numpy(tensors: list[th.Tensor]) -> np.ndarray | None:
    """One numpy array over ``tensors`` when they are contiguous views lying back to back, in this
    order, in one float32 CPU buffer (as :func:`flat_zeros_like` makes them); else None."""
    usable = (t is not None and t.device.type == "cpu" and t.dtype == th.float32 and t.is_contiguous() for t in tensors)
    if not tensors or not all(usable):
        return None
    start = tensors[0].data_ptr()
    position = start
    for t in tensors:
        if t.data_ptr() != position:
            return None
        position += 4 * t.numel()
    base = tensors[0]._base if tensors[0]._base is not None else tensors[0]
    if base.data_ptr() > start or base.data_ptr() + 4 * base.numel() < position or not base.is_contiguous():
        return None
    flat = base.detach().reshape(-1).numpy()
    offset = (start - base.data_ptr()) // 4
    return flat[offset : offset + (position - start) // 4]


def flat_zeros_like(tensors: list[th.Tensor], dtype: th.dtype | None = None) -> list[th.Tensor]:
    """Zero tensors shaped like ``tensors``, views back to back into one buffer."""
    flat = th.zeros(sum(t.numel() for t in tensors), dtype=dtype or tensors[0].dtype, device=tensors[0].device)
    out, k = [], 0
    for t in tensors:
        out.append(flat[k : k + t.numel()].view(t.shape))
        k += t.numel()
    return out


class _Flat(NamedTuple):
    """KernelAdam's compiled-step state: flat views of the optimizer state (shared with ``self.state``)."""

    params: tuple[np.ndarray, ...]
    grads: np.ndarray  # the gradients' own flat buffer, or ``gather`` filled before each step
    gather: tuple[np.ndarray, ...] | None  # the gradients, when they are not one flat buffer
    exp_avg: np.ndarray
    exp_avg_sq: np.ndarray
    steps: np.ndarray
    offs: np.ndarray
    masters: np.ndarray
    first_exp_avg: th.Tensor
    first_grad: th.Tensor


class KernelAdam(th.optim.Adam):
    """
    ``torch.optim.Adam`` whose step over all groups is one compiled call when every parameter is a
    float32 CPU tensor and no weight decay, amsgrad or maximize is asked for; otherwise it is exactly
    the parent's step. Its state dict is Adam's, so checkpoints load in either.

    The per-step online algorithm makes one optimizer step per environment step over 12 tiny
    tensors, where torch's step is dispatch, not arithmetic (docs: performance).

    With ``master_weights`` the steps accumulate in a float64 copy of every parameter (state key
    ``"master"``), rounded into the float32 parameter after each step. The reference code runs in
    float64 with rates down to 1e-8 on layers whose weights are near 0.3, where half a float32 ulp
    is 1.5e-8: updated in place, most of those steps round to nothing. A parameter changed from
    outside (a loaded state dict) is taken over by its master before the next step.

    :param params: parameters or parameter groups, as for ``torch.optim.Adam``
    :param master_weights: accumulate the steps in float64 master weights
    :param kwargs: ``torch.optim.Adam``'s arguments (lr, betas, eps, ...)
    """

    def __init__(self, params: Any, master_weights: bool = False, **kwargs: Any) -> None:
        super().__init__(params, **kwargs)
        self.master_weights = master_weights
        self._views: _Flat | None = None
        if master_weights:
            for group in self.param_groups:
                self._check_master_group(group)

    @staticmethod
    def _plain(group: dict[str, Any]) -> bool:
        """Adam without weight decay, amsgrad, maximize or differentiable: what the compiled step does."""
        return (
            group["weight_decay"] == 0
            and not group["amsgrad"]
            and not group["maximize"]
            and not group.get("differentiable", False)
        )

    @classmethod
    def _check_master_group(cls, group: dict[str, Any]) -> None:
        if not cls._plain(group):
            raise ValueError(
                "master_weights supports Adam without weight_decay, amsgrad, maximize or differentiable; "
                f"got weight_decay={group['weight_decay']}, amsgrad={group['amsgrad']}, maximize={group['maximize']}"
            )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        # torch casts every state tensor to its parameter's dtype: keep the float64 masters as they were
        masters = {k: v["master"].detach().clone() for k, v in state_dict["state"].items() if "master" in v}
        super().load_state_dict(state_dict)
        params = [p for g in self.param_groups for p in g["params"]]
        for index, master in masters.items():
            self.state[params[index]]["master"] = master.to(device=params[index].device, dtype=th.float64)
        self._views = None

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        super().add_param_group(param_group)
        if getattr(self, "master_weights", False):
            self._check_master_group(self.param_groups[-1])
        self._views = None

    def _can_use_kernel(self) -> bool:
        return all(
            self._plain(g)
            and all(p.device.type == "cpu" and p.dtype == th.float32 and p.grad is not None for p in g["params"])
            for g in self.param_groups
        )

    def _init_state(self, p: th.Tensor) -> dict[str, Any]:
        state = self.state[p]
        if len(state) == 0:
            state["step"] = th.tensor(0.0)
            state["exp_avg"] = th.zeros_like(p, memory_format=th.preserve_format)
            state["exp_avg_sq"] = th.zeros_like(p, memory_format=th.preserve_format)
        if self.master_weights and "master" not in state:
            state["master"] = p.detach().double().clone()
        return state

    def _prepare(self) -> _Flat | None:
        flat = self._views
        if flat is not None:  # the per-step case: same state, same gradient tensors
            first = self.param_groups[0]["params"][0]
            if first.grad is flat.first_grad and self.state.get(first, {}).get("exp_avg") is flat.first_exp_avg:
                return flat
        params = [p for g in self.param_groups for p in g["params"]]
        if flat is not None and self.state.get(params[0], {}).get("exp_avg") is flat.first_exp_avg:
            if self._can_use_kernel():  # new gradient tensors (the state stays)
                self._views = flat = flat._replace(first_grad=params[0].grad, **self._flat_grads(params, flat.grads.size))
                return flat
        if not self._can_use_kernel():
            return None
        states = [self._init_state(p) for p in params]
        sizes = [p.numel() for p in params]
        offs = np.cumsum([0, *sizes]).astype(np.int64)
        # the state tensors become views into flat buffers (values kept): one compiled call steps them all
        flats: dict[str, np.ndarray] = {}
        keys = ["exp_avg", "exp_avg_sq", *(["master"] if self.master_weights else [])]
        for key in keys:
            views = flat_zeros_like([p.detach() for p in params], th.float64 if key == "master" else th.float32)
            for s, view in zip(states, views, strict=True):
                view.copy_(s[key].reshape(view.shape))
                s[key] = view
            flats[key] = views[0]._base.numpy()  # type: ignore[union-attr]
        steps = th.tensor([float(s["step"]) for s in states], dtype=th.float32)
        for index, s in enumerate(states):
            s["step"] = steps[index]
        n = int(offs[-1])
        self._views = _Flat(
            params=tuple(p.detach().numpy().reshape(-1) for p in params),
            exp_avg=flats["exp_avg"],
            exp_avg_sq=flats["exp_avg_sq"],
            steps=steps.numpy(),
            offs=offs,
            masters=flats.get("master", np.zeros(0, dtype=np.float64)),
            first_exp_avg=states[0]["exp_avg"],
            first_grad=params[0].grad,  # type: ignore[arg-type]
            **self._flat_grads(params, n),
        )
        return self._views

    @staticmethod
    def _flat_grads(params: list[th.Tensor], n: int) -> dict[str, Any]:
        grads = flat_numpy([p.grad for p in params])  # type: ignore[misc]
        if grads is not None:
            return {"grads": grads, "gather": None}
        return {
            "grads": np.zeros(n, dtype=np.float32),
            "gather": tuple(p.grad.numpy().reshape(-1) for p in params),  # type: ignore[union-attr]
        }

    def _compiled_step(self, flat: _Flat, check: bool) -> int:
        """One compiled Adam step over every parameter (:func:`adam_step`); :return: as there."""
        if flat.gather is not None:
            _gather(flat.gather, flat.grads)
        group = self.param_groups[0]
        beta1, beta2 = group["betas"]
        return int(
            adam_step(
                flat.params, flat.grads, flat.exp_avg, flat.exp_avg_sq, flat.steps, self._learning_rates(), flat.offs,
                beta1, beta2, group["eps"], flat.masters, check,
            )
        )  # fmt: skip

    def _compiled(self) -> _Flat | None:
        """The flat state when the compiled step applies (every group with the same betas and eps)."""
        flat = self._prepare()
        if flat is None:
            return None
        group = self.param_groups[0]
        betas, eps = group["betas"], group["eps"]
        for other in self.param_groups:  # a plain loop, not any() over a generator: read every step
            if other["betas"] != betas or other["eps"] != eps:
                return None
        return flat

    @th.no_grad()
    def step(self, closure: Any = None) -> Any:  # type: ignore[override]
        if closure is not None and self.master_weights:
            with th.enable_grad():
                loss = closure()
            self._master_step_torch()
            return loss
        flat = self._compiled() if closure is None else None
        if flat is None:
            self._views = None
            if self.master_weights:
                self._master_step_torch()
                return None
            return super().step(closure)
        self._compiled_step(flat, check=False)
        return None

    def _learning_rates(self) -> np.ndarray:
        """Every parameter's rate, rewritten only when a group's rate changed; in place where the number of
        parameters is the same, so that :meth:`step_arguments` kept by a caller see the new rates."""
        rates = [g["lr"] for g in self.param_groups]
        if rates != getattr(self, "_rates_key", None):
            per_param = [g["lr"] for g in self.param_groups for _ in g["params"]]
            kept = getattr(self, "_rates", None)
            if kept is not None and kept.shape[0] == len(per_param):
                kept[:] = per_param
            else:
                self._rates = np.array(per_param, dtype=np.float64)
            self._rates_key: list[float] | None = rates
        return self._rates

    def rates_written(self) -> None:
        """The rate array :meth:`step_arguments` returned was written by a compiled step (the algorithm's
        planned rates): it is rewritten from the groups' ``lr`` at its next read."""
        self._rates_key = None

    def refresh_rates(self) -> None:
        """Bring the rates in the arguments :meth:`step_arguments` returned up to the groups' current ``lr``."""
        self._learning_rates()

    def has_step_hooks(self) -> bool:
        """Whether any optimizer step hook (this optimizer's or torch's global ones) is registered."""
        return bool(
            self._optimizer_step_pre_hooks
            or self._optimizer_step_post_hooks
            or torch_optimizer._global_optimizer_pre_hooks
            or torch_optimizer._global_optimizer_post_hooks
        )

    def step_unhooked(self) -> None:
        """
        :meth:`step` without torch's per-step profiler record and hook dispatch (at batch 1 they outweigh
        the compiled update). The caller holds ``torch.no_grad`` and has checked
        :meth:`has_step_hooks`; anything the compiled step does not cover goes through :meth:`step`.
        """
        flat = self._compiled()
        if flat is None:
            self.step()
            return
        self._compiled_step(flat, check=False)

    def step_arguments(self) -> tuple | None:
        """The arguments of :func:`adam_step` for this step (``check`` aside), for a caller that takes the
        step inside its own compiled call (:func:`online_td_step_bundled`); None where only :meth:`checked_step`
        applies (no compiled path, or gradients that are not one flat buffer), and before the first step
        (which makes the state: a step refused before it leaves the optimizer as it was)."""
        if self._views is None:
            return None
        flat = self._compiled()
        if flat is None or flat.gather is not None:
            return None
        group = self.param_groups[0]
        beta1, beta2 = group["betas"]
        return (
            flat.params, flat.grads, flat.exp_avg, flat.exp_avg_sq, flat.steps, self._learning_rates(), flat.offs,
            beta1, beta2, group["eps"], flat.masters,
        )  # fmt: skip

    def checked_step(self) -> int:
        """
        :meth:`step_unhooked`, taken only if every resulting parameter is finite (the new values are
        computed aside first, so nothing needs undoing).

        :return: -1 when the step was taken, else the index (optimizer order) of the first parameter it
            would have made non-finite; None-like fallbacks (no compiled path) raise ``LookupError``
        """
        flat = self._compiled()
        if flat is None:
            raise LookupError("no compiled step for these parameters")
        return self._compiled_step(flat, check=True)

    @th.no_grad()
    def _master_step_torch(self) -> None:
        """The master-weight update with torch ops, for any device and dtype (the kernel's math)."""
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self._init_state(p)
                master = state["master"]
                stale = master.to(p.dtype) != p
                master[stale] = p[stale].double()
                state["step"] += 1
                step = float(state["step"])
                state["exp_avg"].lerp_(p.grad, 1 - beta1)
                state["exp_avg_sq"].mul_(beta2).addcmul_(p.grad, p.grad, value=1 - beta2)
                denom = (state["exp_avg_sq"].double().sqrt() / math.sqrt(1 - beta2**step)).add_(group["eps"])
                master.addcdiv_(state["exp_avg"].double(), denom, value=-group["lr"] / (1 - beta1**step))
                p.copy_(master)


class StepGuard:
    """
    Takes an optimizer step and keeps it only if every resulting parameter is finite; otherwise the
    parameters and the optimizer's state stay (or are put back) as they were. :class:`KernelAdam`'s
    compiled step is checked before it is taken (:meth:`KernelAdam.checked_step`); any other step is
    snapshotted with torch and undone (the same guarantee).

    :param optimizer: the optimizer
    """

    def __init__(self, optimizer: th.optim.Optimizer) -> None:
        self.optimizer = optimizer
        self.params = [p for g in optimizer.param_groups for p in g["params"]]

    def step(self, step: Callable[[], Any]) -> int:
        """Run ``step``; :return: -1 if it was kept, else the index (optimizer order) of the first parameter
        it would have made non-finite (the step was undone)."""
        if isinstance(self.optimizer, KernelAdam) and step == self.optimizer.step_unhooked:
            try:
                return self.optimizer.checked_step()
            except LookupError:
                pass
        saved_params = [p.detach().clone() for p in self.params]
        saved_state = copy.deepcopy(self.optimizer.state_dict())
        step()
        for index, p in enumerate(self.params):
            if not bool(th.isfinite(p).all()):
                with th.no_grad():
                    for q, saved in zip(self.params, saved_params, strict=True):
                        q.copy_(saved)
                self.optimizer.load_state_dict(saved_state)
                return index
        return -1

    def step_layers(self, flags: np.ndarray) -> int:
        """:meth:`step` on the parameter groups (layers) whose flag is set: the others keep their weights and
        Adam's moments (torch's step skips a parameter without a gradient).

        :param flags: one bool per optimizer group
        :return: as :meth:`step`'s
        """
        optimizer = self.optimizer
        if flags.all():
            unhooked = isinstance(optimizer, KernelAdam) and not optimizer.has_step_hooks()
            return self.step(optimizer.step_unhooked if isinstance(optimizer, KernelAdam) and unhooked else optimizer.step)
        groups = optimizer.param_groups
        saved = [(p, p.grad) for group, on in zip(groups, flags, strict=True) if not on for p in group["params"]]
        for p, _ in saved:
            p.grad = None
        try:
            return self.step(optimizer.step)
        finally:
            for p, grad in saved:
                p.grad = grad
