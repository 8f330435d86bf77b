"""Defaults shared by the algorithm, the policy, the regressor and the diagnostics, named once.

They are the authors' reference settings for CartPole (../shared/paper/NOTES.md in the project's
design notes): hidden layers [64, 32], variances per layer output last, settle step ``0.5 * sigma^2``
(so the prior term of eq. 9 moves a unit half-way to its mean per step), Adam's eps 1e-9 (the upper
layers' rates are near 1e-6, where torch's default 1e-8 would dominate the step).
"""

from __future__ import annotations

from collections.abc import Sequence

NET_ARCH: tuple[int, ...] = (64, 32)
VARIANCES: tuple[float, ...] = (0.03, 0.1, 0.1)
ACTOR_LR_SCALES: tuple[float, ...] = (1.0, 1e-3, 1e-4)
CRITIC_LR_SCALES: tuple[float, ...] = (2.0, 2e-3, 2e-4)
SETTLE_STEP_FRACTION = 0.5
ADAM_EPS = 1e-9
# online rollout length when none is given: the weights are those of any n_steps (learning is per step), and
# 64-step rollouts pay SB3's per-rollout cost (callbacks, buffer, logging) once per 64 steps
ONLINE_N_STEPS = 64
# env steps over which train/explained_variance is computed (a one-step rollout has no variance)
EXPLAINED_VARIANCE_WINDOW = 1000


def variances(n_hidden: int) -> list[float]:
    """sigma^2 per layer, output last, for ``n_hidden`` hidden layers: the reference's first-layer value,
    then its upper-layer value for every further layer (``VARIANCES`` for two hidden layers)."""
    if n_hidden == 0:  # a single (output) layer
        return [VARIANCES[-1]]
    return [VARIANCES[0], *[VARIANCES[1]] * (n_hidden - 1), VARIANCES[-1]]


def lr_scales(n_hidden: int, critic: bool = False) -> list[float]:
    """Per-layer multiples of ``learning_rate`` for ``n_hidden`` hidden layers: 1 for the first layer,
    1e-3 for further hidden layers, 1e-4 for the output (the reference's pattern; twice that for the critic)."""
    base = CRITIC_LR_SCALES if critic else ACTOR_LR_SCALES
    if n_hidden == 0:  # the output layer is the first layer
        return [base[0]]
    return [base[0], *[base[1]] * (n_hidden - 1), base[-1]]


def settle_step_sizes(hidden_variances: Sequence[float]) -> list[float]:
    """alpha_h of each hidden layer: ``SETTLE_STEP_FRACTION * sigma_l^2``."""
    return [SETTLE_STEP_FRACTION * float(v) for v in hidden_variances]
