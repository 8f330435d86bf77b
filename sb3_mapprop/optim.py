"""Adam with a compiled step for many tiny CPU tensors (same state and results as torch.optim.Adam),
optionally accumulating its steps in float64 master weights."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from numba import njit


# moments below this are flushed to zero: with zero gradients exp_avg decays by beta1 per step into
# denormals within a few hundred steps (and exp_avg_sq more slowly), where every multiply takes a
# microcode assist (6x slower steps measured); what they would add to a step is below lr * 1e-21
_TINY = np.float32(1e-30)
_TINY_GRAD = np.float32(1e-15)  # below this g * g (< 1e-30) would itself be denormal-bound: taken as 0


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
    for i in range(p.size):
        gi = g[i]
        mi = m[i] + (gi - m[i]) * one_m_b1
        g2 = gi * gi if abs(gi) > _TINY_GRAD else zero
        vi = v[i] * b2 + one_m_b2 * g2
        mi = mi if abs(mi) > _TINY else zero
        vi = vi if vi > _TINY else zero
        if not np.isfinite(p[i] + neg_step * mi / (np.sqrt(vi) / b2s + e)):
            return False
    return True


@njit(cache=True, fastmath={"nsz", "contract"}, error_model="numpy")
def _adam_master_finite(w, g, m, v, beta1, beta2, step_size, bias2_sqrt, eps):
    """Whether :func:`_adam_master` would leave every weight finite in float32 (nothing written)."""
    one_m_b1 = np.float32(1.0 - beta1)
    b2 = np.float32(beta2)
    one_m_b2 = np.float32(1.0 - beta2)
    zero = np.float32(0.0)
    for i in range(w.size):
        gi = g[i]
        mi = m[i] + (gi - m[i]) * one_m_b1
        g2 = gi * gi if abs(gi) > _TINY_GRAD else zero
        vi = v[i] * b2 + one_m_b2 * g2
        mi = mi if abs(mi) > _TINY else zero
        vi = vi if vi > _TINY else zero
        if not np.isfinite(np.float32(w[i] - step_size * np.float64(mi) / (np.sqrt(np.float64(vi)) / bias2_sqrt + eps))):
            return False
    return True


@njit(cache=True)
def adam_step_finite(params, grads, exp_avgs, exp_avg_sqs, steps, lrs, beta1, beta2, eps, masters):
    """Index of the first parameter that :func:`adam_step` with the same arguments would make non-finite,
    or -1; nothing is written (a step is checked before it is taken, at the cost of its arithmetic)."""
    for a in range(len(params)):
        step = np.float64(steps[a][0]) + 1.0
        bias1 = 1.0 - beta1**step
        bias2_sqrt = np.sqrt(1.0 - beta2**step)
        step_size = lrs[a] / bias1
        p = params[a].ravel()
        w = masters[a].ravel()
        if masters[a].itemsize == 8:
            # a master changed from outside is taken over from its parameter first (as adam_step does)
            source = w.copy()
            for i in range(p.size):
                if np.float32(source[i]) != p[i]:
                    source[i] = p[i]
            ok = _adam_master_finite(
                source, grads[a].ravel(), exp_avgs[a].ravel(), exp_avg_sqs[a].ravel(), beta1, beta2, step_size, bias2_sqrt, eps
            )
        else:
            ok = _adam_f32_finite(
                p, grads[a].ravel(), exp_avgs[a].ravel(), exp_avg_sqs[a].ravel(), beta1, beta2, step_size, bias2_sqrt, eps
            )
        if not ok:
            return a
    return -1


@njit(cache=True)
def adam_step(params, grads, exp_avgs, exp_avg_sqs, steps, lrs, beta1, beta2, eps, masters):
    """torch.optim.Adam's update (no weight decay, amsgrad or maximize) over many arrays in one call;
    ``steps`` are the per-parameter step counters (1-element views), incremented here.

    ``masters`` are where the steps accumulate: float64 copies of the parameters, rounded into
    ``params`` after each step (the reference's rates of 1e-8 on weights near 0.3 are below half a
    float32 ulp, so in place most of those steps would round to nothing), or ``params`` themselves
    for torch's in-place float32 update. A master whose parameter was changed from outside (a
    loaded state dict) takes the parameter's value first.

    The in-place update is float32 throughout like torch's (the bias corrections and the step size are
    Python floats there too, computed here in float64 from the float32 step count); moments below
    1e-30 are flushed to zero so that zero gradients do not run into denormal arithmetic.
    """
    for a in range(len(params)):
        steps[a][0] += 1.0
        step = np.float64(steps[a][0])
        bias1 = 1.0 - beta1**step
        bias2_sqrt = np.sqrt(1.0 - beta2**step)
        p = params[a].ravel()
        w = masters[a].ravel()
        step_size = lrs[a] / bias1
        if masters[a].itemsize == 8:
            _adam_master(
                p, w, grads[a].ravel(), exp_avgs[a].ravel(), exp_avg_sqs[a].ravel(), beta1, beta2, step_size, bias2_sqrt, eps
            )
        else:
            _adam_f32(
                p, grads[a].ravel(), exp_avgs[a].ravel(), exp_avg_sqs[a].ravel(), beta1, beta2, step_size, bias2_sqrt, eps
            )


class KernelAdam(th.optim.Adam):
    """
    ``torch.optim.Adam`` whose step over all groups is one compiled call when every parameter is a
    float32 CPU tensor and no weight decay, amsgrad or maximize is asked for; otherwise it is exactly
    the parent's step. Its state dict is Adam's, so checkpoints load in either.

    The per-step online algorithm makes one optimizer step per environment step over 12 tiny
    tensors; torch's own step costs about 1 ms there (0.45 ms fused), this one a few microseconds.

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
        self._views: tuple | None = None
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

    def _prepare(self) -> tuple | None:
        params = [p for g in self.param_groups for p in g["params"]]
        first = self.state.get(params[0], {})
        if self._views is not None and first.get("exp_avg") is self._views[6] and params[0].grad is self._views[7]:
            return self._views
        if not self._can_use_kernel():
            return None
        states = [self._init_state(p) for p in params]
        # flat views: the compiled step takes a homogeneous tuple of 1-d arrays
        self._views = (
            tuple(p.detach().numpy().reshape(-1) for p in params),
            tuple(p.grad.numpy().reshape(-1) for p in params),  # type: ignore[union-attr]
            tuple(s["exp_avg"].numpy().reshape(-1) for s in states),
            tuple(s["exp_avg_sq"].numpy().reshape(-1) for s in states),
            tuple(s["step"].numpy().reshape(1) for s in states),
            # where the steps accumulate: the float64 masters, or the parameters themselves
            tuple(
                (s["master"] if self.master_weights else p.detach()).numpy().reshape(-1)
                for p, s in zip(params, states, strict=True)
            ),
            states[0]["exp_avg"],
            params[0].grad,
        )
        return self._views

    @th.no_grad()
    def step(self, closure: Any = None) -> Any:  # type: ignore[override]
        if closure is not None and self.master_weights:
            with th.enable_grad():
                loss = closure()
            self._master_step_torch()
            return loss
        views = self._prepare() if closure is None else None
        beta1, beta2 = self.param_groups[0]["betas"]
        eps = self.param_groups[0]["eps"]
        if views is None or any(g["betas"] != (beta1, beta2) or g["eps"] != eps for g in self.param_groups):
            self._views = None
            if self.master_weights:
                self._master_step_torch()
                return None
            return super().step(closure)
        params, grads, exp_avgs, exp_avg_sqs, steps, masters, _, _ = views
        adam_step(params, grads, exp_avgs, exp_avg_sqs, steps, self._learning_rates(), beta1, beta2, eps, masters)
        return None

    def _learning_rates(self) -> np.ndarray:
        """Every parameter's rate, rebuilt only when a group's rate changed."""
        rates = tuple(g["lr"] for g in self.param_groups)
        if rates != getattr(self, "_rates_key", None):
            self._rates = np.array([g["lr"] for g in self.param_groups for _ in g["params"]], dtype=np.float64)
            self._rates_key = rates
        return self._rates

    def has_step_hooks(self) -> bool:
        """Whether any optimizer step hook (this optimizer's or torch's global ones) is registered."""
        from torch.optim import optimizer as torch_optimizer

        return bool(
            self._optimizer_step_pre_hooks
            or self._optimizer_step_post_hooks
            or torch_optimizer._global_optimizer_pre_hooks
            or torch_optimizer._global_optimizer_post_hooks
        )

    def step_unhooked(self) -> None:
        """
        :meth:`step` without torch's per-step profiler record and hook dispatch, which at batch 1 cost
        more than the compiled update itself. The caller holds ``torch.no_grad`` and has checked
        :meth:`has_step_hooks`; anything the compiled step does not cover goes through :meth:`step`.
        """
        views = self._prepare()
        group = self.param_groups[0]
        if views is None or any(g["betas"] != group["betas"] or g["eps"] != group["eps"] for g in self.param_groups):
            self.step()
            return
        params, grads, exp_avgs, exp_avg_sqs, steps, masters = views[:6]
        beta1, beta2 = group["betas"]
        adam_step(params, grads, exp_avgs, exp_avg_sqs, steps, self._learning_rates(), beta1, beta2, group["eps"], masters)

    def checked_step(self) -> int:
        """
        :meth:`step_unhooked`, taken only if every resulting parameter is finite (checked first, with the
        same arithmetic, so nothing needs undoing).

        :return: -1 when the step was taken, else the index (optimizer order) of the first parameter it
            would have made non-finite; None-like fallbacks (no compiled path) raise ``LookupError``
        """
        views = self._prepare()
        group = self.param_groups[0]
        if views is None or any(g["betas"] != group["betas"] or g["eps"] != group["eps"] for g in self.param_groups):
            raise LookupError("no compiled step for these parameters")
        params, grads, exp_avgs, exp_avg_sqs, steps, masters = views[:6]
        beta1, beta2 = group["betas"]
        rates = self._learning_rates()
        bad = adam_step_finite(params, grads, exp_avgs, exp_avg_sqs, steps, rates, beta1, beta2, group["eps"], masters)
        if bad < 0:
            adam_step(params, grads, exp_avgs, exp_avg_sqs, steps, rates, beta1, beta2, group["eps"], masters)
        return int(bad)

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
    compiled step is checked before it is taken (:meth:`KernelAdam.checked_step`, a few microseconds);
    any other step is snapshotted with torch and undone (slower, the same guarantee).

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
