"""Gradient diagnostics: MAP propagation's update against the re-parameterised true gradient."""

import pytest
import torch
from stable_baselines3.common.env_util import make_vec_env

from sb3_mapprop import MAPProp
from sb3_mapprop.callbacks import GradientDiagnosticsCallback
from sb3_mapprop.common.coagent import CategoricalHead, CoagentNetwork
from sb3_mapprop.diagnostics import compare, map_updates, true_gradient_discrete, true_gradient_from_actions


def tiny_task(seed=0, n_states=16, repeats=400):
    torch.manual_seed(seed)
    net = CoagentNetwork(3, [6], CategoricalHead(2, 1.0), [0.01])
    states = torch.randn(n_states, 3)
    rewards = torch.randn(n_states, 2)  # R(s, a) known for both actions
    obs = states.repeat(repeats, 1)
    table = rewards.repeat(repeats, 1)
    return net, states, rewards, obs, table


def test_map_update_tracks_the_true_gradient_and_beats_reinforce():
    net, states, rewards, obs, table = tiny_task()
    true = true_gradient_discrete(net, states, rewards, n_draws=4000)
    signal = lambda actions: table.gather(1, actions.long().reshape(-1, 1)).squeeze(1)  # noqa: E731
    stats = {n: compare(map_updates(net, obs, signal, n), true) for n in (0, 40)}
    assert stats[40].cosine > 0.9
    assert min(stats[40].layer_cosines) > 0.85
    assert stats[40].variance < 0.5 * stats[0].variance
    assert stats[40].cosine > stats[0].cosine


def test_compare_on_known_vectors():
    true = [torch.tensor([[1.0, 0.0]]), torch.tensor([0.0])]
    per_sample = [torch.tensor([[[1.0, 1.0]], [[1.0, -1.0]]]), torch.tensor([[0.0], [0.0]])]
    stats = compare(per_sample, true)
    assert abs(stats.cosine - 1.0) < 1e-6
    assert abs(stats.variance - 1.0) < 1e-6  # each sample is 1 away from the mean in squared norm
    assert stats.bias_norm < 1e-6


def test_diagnostics_callback_logs_to_the_logger():
    model = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), n_steps=16, seed=0)
    model.learn(64, callback=GradientDiagnosticsCallback(every=1, n_draws=8))
    logged = model.logger.name_to_value
    assert -1.0 <= logged["diagnostics/cosine"] <= 1.0
    assert {"diagnostics/cosine_layer1", "diagnostics/cosine_layer3", "diagnostics/update_variance"} <= set(logged)


class CheckedDiagnostics(GradientDiagnosticsCallback):
    """Next to each measurement, the same quantities computed directly on the same rollout (before the
    update changes the weights): the MAP update by autograd of the advantage-weighted log-likelihood of
    every layer at the settled values (not the closed-form signals the callback uses), the reference
    gradient with the callback's random draws."""

    def __init__(self) -> None:
        super().__init__(every=1, n_draws=32)
        self.pairs: list[tuple[dict, dict]] = []

    def _on_rollout_end(self) -> None:
        rng = torch.get_rng_state()
        super()._on_rollout_end()
        logged = {k: v for k, v in self.logger.name_to_value.items() if k.startswith("diagnostics/")}
        after = torch.get_rng_state()
        torch.set_rng_state(rng)
        self.pairs.append((logged, direct_diagnostics(self.model, self.n_draws)))
        torch.set_rng_state(after)


def cosine(a, b):
    a, b = a.double(), b.double()
    return float(a @ b / (a.norm() * b.norm()))


def direct_diagnostics(model, n_draws):
    buf, net = model.rollout_buffer, model.policy.actor
    obs = torch.as_tensor(buf.observations.reshape(-1, buf.obs_shape[0]))
    actions = torch.as_tensor(buf.actions.reshape(-1))
    advantages = torch.as_tensor(buf.advantages.reshape(-1))
    hidden = torch.as_tensor(buf.actor_hidden.reshape(len(obs), -1))
    with torch.no_grad():
        settled = net.settle(obs, list(torch.split(hidden, net.hidden_sizes, 1)), actions, model.n_settle_steps,
                             model.settle_step_sizes("actor"))  # fmt: skip
    params = [*net.weights, *net.biases]
    n_layers = len(net.weights)
    per_sample = []
    for i in range(len(obs)):
        logp = sum(net.log_prob_layers(obs[i : i + 1], [h[i : i + 1] for h in settled.hiddens], actions[i : i + 1]))
        per_sample.append(torch.autograd.grad(advantages[i] * logp.sum(), params))
    update = [torch.stack(g).mean(0) for g in zip(*per_sample, strict=True)]
    variance = sum(float(sum(((g - m) ** 2).sum() for g, m in zip(sample, update, strict=True))) for sample in per_sample)
    true = true_gradient_from_actions(net, obs, actions, advantages, n_draws)
    flat = lambda tensors: torch.cat([t.reshape(-1) for t in tensors])  # noqa: E731
    out = {"diagnostics/cosine": cosine(flat(update), flat(true)), "diagnostics/update_variance": variance / len(obs)}
    for layer in range(n_layers):
        pair = (layer, n_layers + layer)
        out[f"diagnostics/cosine_layer{layer + 1}"] = cosine(flat([update[j] for j in pair]), flat([true[j] for j in pair]))
    return out


def test_diagnostics_callback_logs_the_cosine_of_the_rollouts_update():
    model = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), n_steps=16, seed=0)
    callback = CheckedDiagnostics()
    model.learn(96, callback=callback)
    assert len(callback.pairs) == 3
    for logged, direct in callback.pairs:
        assert set(logged) == set(direct)
        for key, value in direct.items():
            assert logged[key] == pytest.approx(value, rel=1e-3, abs=1e-4), key
    # the comparison can tell a sign: on these rollouts the update points along the gradient
    assert all(direct["diagnostics/cosine"] > 0.2 for _, direct in callback.pairs)
