"""The error a refused update raises, and the refusal itself (shared by every algorithm and backend)."""

from __future__ import annotations

from typing import Any


class NonFiniteUpdateError(FloatingPointError):
    """An update would have made a weight non-finite; it was refused and the weights are unchanged."""


def refuse_step(policy: Any, traces: Any, bad: int, what: str) -> None:
    """Refuse a step: its gradients (``what="update"``) or the weights it would give (``"weights"``) are not
    finite. Weights and optimizer state stay as they were; the gradients are zeroed and the traces cleared.

    :param policy: the :class:`~sb3_mapprop.common.policies.MAPPropPolicy` whose optimizer refused the step
    :param traces: its :class:`~sb3_mapprop.common.traces.EligibilityTraces`
    :param bad: the index (optimizer order) of the first parameter at fault
    :param what: ``"update"`` or ``"weights"``
    :raises NonFiniteUpdateError: always
    """
    group = policy.optimizer.param_groups[bad // 2]
    network, layer = group["network"], group["layer"] + 1
    for p in policy.parameters():
        if p.grad is not None:
            p.grad.zero_()
    traces.reset()
    found = "a non-finite update" if what == "update" else "an update that would make weights non-finite"
    raise NonFiniteUpdateError(
        f"refused {found} of the {network}'s layer {layer} (weights and optimizer state unchanged); "
        f"lower learning_rate or {network}_lr_scales[{layer - 1}], or the settle step sizes "
        f"({network}_settle_lr, default 0.5 * variance), or raise {network}_variances"
    )
