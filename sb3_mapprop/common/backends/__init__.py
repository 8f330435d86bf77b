"""Where the arithmetic runs: one interface (:class:`Backend`), the torch reference (:class:`TorchBackend`) and
the compiled CPU kernels (:class:`KernelBackend`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from sb3_mapprop.common.backends.base import (
    NETWORKS,
    Backend,
    HeldNoise,
    OnlineBatch,
    OnlineLearner,
    OnlineResult,
    OnlineSettings,
    PolicySample,
    RatePlan,
    SettledBatch,
)
from sb3_mapprop.common.backends.compiled import CompiledOnlineLearner, KernelBackend
from sb3_mapprop.common.backends.torch import TorchBackend

if TYPE_CHECKING:
    from sb3_mapprop.common.backends.base import CoagentPolicy

__all__ = [
    "NETWORKS",
    "Backend",
    "CompiledOnlineLearner",
    "HeldNoise",
    "KernelBackend",
    "OnlineBatch",
    "OnlineLearner",
    "OnlineResult",
    "OnlineSettings",
    "PolicySample",
    "RatePlan",
    "SettledBatch",
    "TorchBackend",
    "make_backend",
]


def make_backend(policy: CoagentPolicy) -> Backend:
    """The compiled backend where the policy allows it (``use_fast_kernel``, CPU float32, softmax or
    Gaussian head), the torch one otherwise."""
    if policy.use_fast_kernel and KernelBackend.supports(policy):
        return KernelBackend(policy)
    return TorchBackend(policy)
