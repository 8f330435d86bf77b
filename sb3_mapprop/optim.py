"""Adam with a compiled step for many tiny CPU tensors (same state and results as torch.optim.Adam)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th

from sb3_mapprop import kernel


class KernelAdam(th.optim.Adam):
    """
    ``torch.optim.Adam`` whose step over all groups is one compiled call when every parameter is a
    float32 CPU tensor and no weight decay, amsgrad or maximize is asked for; otherwise it is exactly
    the parent's step. Its state dict is Adam's, so checkpoints load in either.

    The per-step online algorithm makes one optimizer step per environment step over 12 tiny
    tensors; torch's own step costs about 1 ms there (0.45 ms fused), this one a few microseconds.
    """

    def __init__(self, params: Any, **kwargs: Any) -> None:
        super().__init__(params, **kwargs)
        self._views: tuple | None = None

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._views = None

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        super().add_param_group(param_group)
        self._views = None

    def _can_use_kernel(self) -> bool:
        return all(
            g["weight_decay"] == 0 and not g["amsgrad"] and not g["maximize"] and not g.get("differentiable", False)
            and all(p.device.type == "cpu" and p.dtype == th.float32 and p.grad is not None for p in g["params"])
            for g in self.param_groups
        )  # fmt: skip

    def _prepare(self) -> tuple:
        params = [p for g in self.param_groups for p in g["params"]]
        first = self.state.get(params[0], {})
        if self._views is not None and first.get("exp_avg") is self._views[5] and params[0].grad is self._views[6]:
            return self._views
        if not self._can_use_kernel():
            return None
        for p in params:
            state = self.state[p]
            if len(state) == 0:
                state["step"] = th.tensor(0.0)
                state["exp_avg"] = th.zeros_like(p, memory_format=th.preserve_format)
                state["exp_avg_sq"] = th.zeros_like(p, memory_format=th.preserve_format)
        # flat views: the compiled step takes a homogeneous tuple of 1-d arrays
        self._views = (
            tuple(p.detach().numpy().reshape(-1) for p in params),
            tuple(p.grad.numpy().reshape(-1) for p in params),  # type: ignore[union-attr]
            tuple(self.state[p]["exp_avg"].numpy().reshape(-1) for p in params),
            tuple(self.state[p]["exp_avg_sq"].numpy().reshape(-1) for p in params),
            tuple(self.state[p]["step"].numpy().reshape(1) for p in params),
            self.state[params[0]]["exp_avg"],
            params[0].grad,
        )
        return self._views

    @th.no_grad()
    def step(self, closure: Any = None) -> Any:  # type: ignore[override]
        views = self._prepare() if closure is None else None
        if views is None:
            self._views = None
            return super().step(closure)
        params, grads, exp_avgs, exp_avg_sqs, steps, _, _ = views
        lrs = np.array([g["lr"] for g in self.param_groups for _ in g["params"]], dtype=np.float64)
        beta1, beta2 = self.param_groups[0]["betas"]
        if any(g["betas"] != (beta1, beta2) or g["eps"] != self.param_groups[0]["eps"] for g in self.param_groups):
            self._views = None
            return super().step(closure)
        kernel.adam_step(params, grads, exp_avgs, exp_avg_sqs, steps, lrs, beta1, beta2, self.param_groups[0]["eps"])
        return None
