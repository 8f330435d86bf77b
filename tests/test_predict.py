"""Prediction and sampling: deterministic means, stochastic samples, log-probabilities, seeding."""

import numpy as np
import pytest
import torch

from sb3_mapprop import MAPProp


def test_deterministic_predict_is_repeatable_and_stochastic_is_not():
    model = MAPProp("MlpPolicy", "Pendulum-v1", seed=0)
    obs = np.zeros((1, 3), dtype=np.float32)
    det = {float(model.predict(obs, deterministic=True)[0].item()) for _ in range(5)}
    sto = {float(model.predict(obs, deterministic=False)[0].item()) for _ in range(5)}
    assert len(det) == 1 and len(sto) > 1


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_policy_sample_log_prob_is_the_output_layers(env_id):
    """log_probs are log pi_L(A | H^{L-1}) at the stored hidden sample, on the kernel path too."""
    model = MAPProp("MlpPolicy", env_id, seed=0)
    obs = np.random.default_rng(0).standard_normal((5, *model.observation_space.shape)).astype(np.float32)
    sample = model.policy.sample(obs)
    actor = model.policy.actor
    last = torch.as_tensor(sample.actor_hidden[:, -actor.hidden_sizes[-1] :])
    with torch.no_grad():
        want = actor.head.log_prob(actor.potential(actor.n_layers - 1, last), torch.as_tensor(sample.actions))
    np.testing.assert_allclose(sample.log_probs, want.numpy(), atol=1e-5)


def test_set_random_seed_reseeds_the_policy_sampler():
    model = MAPProp("MlpPolicy", "CartPole-v1", seed=0)
    obs = np.zeros((1, 4), dtype=np.float32)
    model.set_random_seed(3)
    first = [model.policy.sample(obs).actor_hidden for _ in range(3)]
    model.set_random_seed(3)
    again = [model.policy.sample(obs).actor_hidden for _ in range(3)]
    model.set_random_seed(4)
    other = model.policy.sample(obs).actor_hidden
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not np.array_equal(first[0], other)
