"""noise_sample_freq: the actor's sampling noise held over several samples (exploration correlated in time)."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_mapprop import AsyncMAPProp, MAPProp


@pytest.mark.parametrize("fast", [True, False])
def test_the_actors_noise_is_redrawn_every_freq_samples_and_the_critics_every_sample(fast):
    model = MAPProp(
        "MlpPolicy", "MountainCarContinuous-v0", noise_sample_freq=3, seed=0, policy_kwargs=dict(use_fast_kernel=fast)
    )
    assert type(model.policy.backend).__name__ == ("KernelBackend" if fast else "TorchBackend")
    obs = np.full((2, 2), 0.1, dtype=np.float32)
    samples = [model.policy.backend.sample(obs) for _ in range(7)]
    actor = [s.actor_hidden for s in samples]
    critic = [s.critic_hidden for s in samples]
    for block in ((0, 1, 2), (3, 4, 5)):
        for i in block[1:]:
            np.testing.assert_array_equal(actor[i], actor[block[0]])
    assert not np.array_equal(actor[3], actor[0]) and not np.array_equal(actor[6], actor[3])
    assert not np.array_equal(actor[0][0], actor[0][1])  # each env its own draw
    assert all(not np.array_equal(critic[i], critic[i + 1]) for i in range(6))


def test_a_freq_of_one_is_the_default_path_and_a_larger_one_learns_differently():
    def weights(**kwargs):
        model = MAPProp("MlpPolicy", "MountainCarContinuous-v0", n_steps=8, seed=3, **kwargs).learn(64)
        return [p.detach().clone() for p in model.policy.actor.parameters()]

    default, one, held = weights(), weights(noise_sample_freq=1), weights(noise_sample_freq=4)
    assert all(np.array_equal(a.numpy(), b.numpy()) for a, b in zip(default, one, strict=True))
    assert not all(np.array_equal(a.numpy(), b.numpy()) for a, b in zip(default, held, strict=True))


def test_the_kernel_and_torch_backends_hold_the_same_draws():
    def actions(fast: bool) -> np.ndarray:
        model = MAPProp(
            "MlpPolicy", "MountainCarContinuous-v0", noise_sample_freq=2, seed=5, policy_kwargs=dict(use_fast_kernel=fast)
        )
        obs = np.full((1, 2), -0.3, dtype=np.float32)
        return np.concatenate([model.policy.backend.sample(obs).actions.ravel() for _ in range(5)])

    np.testing.assert_allclose(actions(True), actions(False), rtol=1e-5, atol=1e-6)


def test_noise_sample_freq_survives_save_and_load(tmp_path):
    model = MAPProp("MlpPolicy", "MountainCarContinuous-v0", noise_sample_freq=8, seed=0)
    model.save(tmp_path / "m")
    loaded = MAPProp.load(tmp_path / "m")
    assert loaded.noise_sample_freq == 8 and loaded.policy.noise_sample_freq == 8


@pytest.mark.parametrize("value", [0, -1, 2.5, True])
def test_a_bad_noise_sample_freq_is_refused(value):
    with pytest.raises(ValueError, match="noise_sample_freq must be an integer >= 1"):
        MAPProp("MlpPolicy", "MountainCarContinuous-v0", noise_sample_freq=value)


def test_held_noise_is_refused_by_the_asynchronous_algorithm():
    with pytest.raises(ValueError, match="AsyncMAPProp does not take noise_sample_freq"):
        AsyncMAPProp("MlpPolicy", "CartPole-v1", noise_sample_freq=4)
    with pytest.raises(ValueError, match="noise_sample_freq is not supported by the asynchronous policy"):
        AsyncMAPProp("MlpPolicy", "CartPole-v1", policy_kwargs={"noise_sample_freq": 4})


def test_noise_sample_freq_goes_to_the_algorithm_not_policy_kwargs():
    with pytest.raises(ValueError, match="pass noise_sample_freq to MAPProp"):
        MAPProp("MlpPolicy", "CartPole-v1", policy_kwargs=dict(noise_sample_freq=4))
