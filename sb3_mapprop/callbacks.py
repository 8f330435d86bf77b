"""Opt-in training diagnostics for TensorBoard: does MAP propagation track the gradient on your task?"""

from __future__ import annotations

import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_mapprop.coagent import GaussianHead, per_sample_weight_gradients
from sb3_mapprop.diagnostics import compare, true_gradient_from_actions
from sb3_mapprop.mapprop import MAPProp


class GradientDiagnosticsCallback(BaseCallback):
    """
    Every ``every`` rollouts, compares the actor's MAP-propagation update on the rollout with the policy
    gradient estimated by backprop through the re-parameterised network (``n_draws`` noise draws per
    state), both weighted by the rollout's advantages (TD errors in online mode). Logs
    ``diagnostics/cosine``, ``diagnostics/cosine_layer{l}`` and ``diagnostics/update_variance``.

    Costs autograd work on the rollout; training itself stays backprop-free.

    :param every: rollouts between two measurements
    :param n_draws: re-parameterised draws per state for the reference gradient
    """

    def __init__(self, every: int = 10, n_draws: int = 64, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.every = every
        self.n_draws = n_draws
        self._rollouts = 0

    def _init_callback(self) -> None:
        if not isinstance(self.model, MAPProp):
            raise TypeError(f"GradientDiagnosticsCallback needs a MAPProp model, got {type(self.model).__name__}")
        self.mapprop: MAPProp = self.model

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self._rollouts += 1
        if self._rollouts % self.every:
            return
        model = self.mapprop
        buf = model.rollout_buffer
        net = model.policy.actor
        obs = model.policy.features(model.policy.obs_to_tensor(buf.observations.reshape(-1, *buf.obs_shape))[0])
        actions = th.as_tensor(buf.actions.reshape(len(obs), -1), device=obs.device)
        if actions.shape[1] == 1 and not isinstance(net.head, GaussianHead):
            actions = actions[:, 0]
        signal = th.as_tensor(buf.advantages.reshape(-1), device=obs.device)
        hidden = th.as_tensor(buf.actor_hidden.reshape(len(obs), -1), device=obs.device)
        with th.no_grad():
            settled = net.settle(obs, list(th.split(hidden, net.hidden_sizes, 1)), actions, model.n_settle_steps,
                                 model.settle_step_sizes("actor"))  # fmt: skip
            per_sample = per_sample_weight_gradients(net.layer_inputs(obs, settled.hiddens), settled.signals)
        weight_updates = [signal.reshape(-1, 1, 1) * gw for gw, _ in per_sample]
        bias_updates = [signal.reshape(-1, 1) * gb for _, gb in per_sample]
        updates = weight_updates + bias_updates
        stats = compare(updates, true_gradient_from_actions(net, obs, actions, signal, self.n_draws))
        self.logger.record("diagnostics/cosine", stats.cosine)
        for layer, cos in enumerate(stats.layer_cosines):
            self.logger.record(f"diagnostics/cosine_layer{layer + 1}", cos)
        self.logger.record("diagnostics/update_variance", stats.variance)
