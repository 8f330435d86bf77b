"""Gradient diagnostics: MAP propagation's update against the re-parameterised true gradient."""

import torch
from stable_baselines3.common.env_util import make_vec_env

from sb3_mapprop import MAPProp
from sb3_mapprop.callbacks import GradientDiagnosticsCallback
from sb3_mapprop.coagent import CategoricalHead, CoagentNetwork
from sb3_mapprop.diagnostics import compare, map_updates, true_gradient_discrete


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
    model = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), n_steps=16, mode="gae", seed=0)
    model.learn(64, callback=GradientDiagnosticsCallback(every=1, n_draws=8))
    logged = model.logger.name_to_value
    assert -1.0 <= logged["diagnostics/cosine"] <= 1.0
    assert {"diagnostics/cosine_layer1", "diagnostics/cosine_layer3", "diagnostics/update_variance"} <= set(logged)
