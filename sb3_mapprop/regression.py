"""MAP-propagation regression on plain arrays (section 3.3, eq. 16): the rule the critic learns by.

reg = MAPPropRegressor(input_dim=8)
for X, y in batches:
    reg.fit_batch(X, y)
y_hat = reg.predict(X)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch as th

from sb3_mapprop.common.coagent import CoagentNetwork, GaussianHead, critic_weight_gradients, weight_gradients
from sb3_mapprop.common.defaults import ADAM_EPS, settle_step_sizes
from sb3_mapprop.common.optim import KernelAdam
from sb3_mapprop.common.policies import check_positive_list

SIGNALS = ("eq16", "reward")


class MAPPropRegressor:
    """
    A network of Gaussian units with a scalar Gaussian output, trained by MAP propagation.

    Each batch: sample the network, settle the hidden values with the output clamped to its sample,
    then apply the local rule. ``signal="eq16"`` uses ``(A* - A_bar)(A - A_bar)`` (eq. 16; the same
    function trains MAPProp's critic), ``signal="reward"`` treats ``-(A - A*)^2`` as a reward for
    REINFORCE on every unit (the paper's "MAP Prop (RL)").

    :param input_dim: number of inputs
    :param hidden_sizes: widths of the hidden layers
    :param variances: sigma^2 per layer, output last
    :param learning_rates: Adam step size per layer
    :param n_settle_steps: N
    :param signal: ``"eq16"`` or ``"reward"``
    :param rule: the critic rule, ``"paper"`` or ``"reference"`` (eq16 only)
    :param seed: torch seed for the initial weights and the sampling
    """

    def __init__(
        self,
        input_dim: int,
        hidden_sizes: Sequence[int] = (64, 32),
        variances: Sequence[float] = (0.0075, 0.025, 0.025),
        learning_rates: Sequence[float] = (6e-2, 6e-5, 6e-6),
        n_settle_steps: int = 20,
        signal: str = "eq16",
        rule: str = "paper",
        seed: int | None = None,
    ) -> None:
        if signal not in SIGNALS:
            raise ValueError(f"signal must be one of {SIGNALS}, got {signal!r}")
        if int(n_settle_steps) != n_settle_steps or n_settle_steps < 0:
            raise ValueError(f"n_settle_steps must be an integer >= 0, got {n_settle_steps}")
        variances = check_positive_list("variances", variances, len(hidden_sizes) + 1)
        learning_rates = check_positive_list("learning_rates", learning_rates, len(hidden_sizes) + 1)
        if seed is not None:
            th.manual_seed(seed)
        self.net = CoagentNetwork(input_dim, hidden_sizes, GaussianHead(1, variances[-1]), variances[:-1])
        self.n_settle_steps = int(n_settle_steps)
        self.step_sizes = settle_step_sizes(variances[:-1])
        self.signal = signal
        self.rule = rule
        groups = [
            {"params": [w, b], "lr": lr} for w, b, lr in zip(self.net.weights, self.net.biases, learning_rates, strict=True)
        ]
        self.optimizer = KernelAdam(groups, eps=ADAM_EPS)
        for p in self.net.parameters():
            p.grad = th.zeros_like(p)

    @th.no_grad()
    def fit_batch(self, X: np.ndarray, y: np.ndarray) -> float:
        """One update from a batch; returns the batch's mean squared error of the output mean."""
        x = th.as_tensor(np.asarray(X, dtype=np.float32))
        target = th.as_tensor(np.asarray(y, dtype=np.float32)).reshape(-1)
        if x.shape[0] != target.shape[0]:
            raise ValueError(f"X has {x.shape[0]} rows but y has {target.shape[0]}")
        hiddens, output, potential = self.net.sample(x)
        mean_before, output = potential[:, 0], output[:, 0]
        settled = self.net.settle(x, hiddens, output, self.n_settle_steps, self.step_sizes)
        if self.signal == "eq16":
            updates = critic_weight_gradients(self.net, x, settled, output, mean_before, target - mean_before, self.rule)
        else:
            reward = -((output - target) ** 2)
            updates = weight_gradients(self.net.layer_inputs(x, settled.hiddens), settled.signals, reward)
        for (dw, db), w, b in zip(updates, self.net.weights, self.net.biases, strict=True):
            w.grad.copy_(-dw)  # type: ignore[union-attr]
            b.grad.copy_(-db)  # type: ignore[union-attr]
        self.optimizer.step()
        return float(((mean_before - target) ** 2).mean())

    @th.no_grad()
    def predict(self, X: np.ndarray) -> np.ndarray:
        """The output mean with every hidden layer at its mean (no sampling)."""
        _, out, _ = self.net.sample(th.as_tensor(np.asarray(X, dtype=np.float32)), deterministic=True)
        return out[:, 0].numpy()
