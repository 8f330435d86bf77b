"""The paper's single-step tasks and MAP-propagation regression on arrays."""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.env_util import make_vec_env

import sb3_mapprop  # noqa: F401  (registers the environments)
from sb3_mapprop.envs import MultiplexerEnv, ScalarRegressionEnv
from sb3_mapprop.regression import MAPPropRegressor


def test_multiplexer_spaces_and_rewards():
    env = gym.make("sb3_mapprop/Multiplexer-v0", k=5)
    assert env.observation_space.shape == (37,) and env.action_space.n == 2
    base: MultiplexerEnv = env.unwrapped
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        assert set(np.unique(obs)) <= {-1.0, 1.0}
        address = int(sum(2**i for i in range(5) if obs[i] > 0))
        right = int(obs[5 + address] > 0)
        assert base.answer(obs) == right
        _, reward, terminated, truncated, _ = env.step(right)
        assert reward == 1.0 and terminated and not truncated
        env.reset(seed=seed)
        assert env.step(1 - right)[1] == -1.0
    with pytest.raises(ValueError, match="k must be"):
        MultiplexerEnv(k=0)
    assert MultiplexerEnv.metadata["render_modes"] == [] and ScalarRegressionEnv.metadata["render_modes"] == []


def test_scalar_regression_rewards_and_fixed_target():
    env = gym.make("sb3_mapprop/ScalarRegression-v0")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (8,)
    _, reward, terminated, _, info = env.step(np.array([0.5], dtype=np.float32))
    assert terminated and reward == pytest.approx(-((0.5 - info["target"]) ** 2))
    other = ScalarRegressionEnv(target_seed=0)
    assert other.target(obs) == pytest.approx(info["target"])
    assert ScalarRegressionEnv(target_seed=1).target(obs) != pytest.approx(info["target"])


def test_single_step_envs_vectorise():
    for env_id in ("sb3_mapprop/Multiplexer-v0", "sb3_mapprop/ScalarRegression-v0"):
        venv = make_vec_env(env_id, n_envs=4, seed=0)
        obs = venv.reset()
        _, rewards, dones, _ = venv.step(np.array([venv.action_space.sample() for _ in range(4)]))
        assert obs.shape[0] == 4 and dones.all() and rewards.shape == (4,)


@pytest.mark.parametrize("rule", ["paper", "reference"])
def test_regression_learns_a_tiny_target(rule):
    env = ScalarRegressionEnv(input_dim=3, hidden=4, target_seed=0)
    rng = np.random.default_rng(0)
    X_test = rng.standard_normal((512, 3)).astype(np.float32)
    y_test = env.target(X_test)
    reg = MAPPropRegressor(3, (16,), variances=(0.01, 0.03), learning_rates=(1e-2, 1e-3), n_settle_steps=10, rule=rule, seed=0)
    before = np.mean((reg.predict(X_test) - y_test) ** 2)
    for _ in range(600):
        X = rng.standard_normal((32, 3)).astype(np.float32)
        reg.fit_batch(X, env.target(X))
    after = np.mean((reg.predict(X_test) - y_test) ** 2)
    assert after < 0.3 * before and after < 0.5 * np.var(y_test)


def reinforce_update(net, x, y, n_settle_steps, step_sizes):
    """One "MAP Prop (RL)" update written out: sample every layer (in the network's draw order), settle the
    hidden values with the output clamped, and REINFORCE every layer with the reward ``-(A - A*)^2``:
    the batch mean of ``reward * grad_W log pi_l``, here by autograd of the log-likelihood."""
    with torch.no_grad():
        h, hiddens = x, []
        for layer, variance in enumerate(net.hidden_variances):
            mean = torch.nn.functional.softplus(h @ net.weights[layer] + net.biases[layer])
            h = mean + variance**0.5 * torch.randn_like(mean)
            hiddens.append(h)
        mean_out = (h @ net.weights[-1] + net.biases[-1])[:, 0]
        output = mean_out + net.head.variance**0.5 * torch.randn_like(mean_out.reshape(-1, 1))[:, 0]
        settled = net.settle(x, hiddens, output, n_settle_steps, step_sizes).hiddens
    reward = -((output - y) ** 2)
    logp = sum(net.log_prob_layers(x, settled, output))
    grads = torch.autograd.grad((reward * logp).mean(), [*net.weights, *net.biases])
    return list(grads), float(((mean_out - y) ** 2).mean())


@pytest.mark.parametrize("n_settle_steps", [0, 5])
def test_regression_reward_signal_is_reinforce_on_the_squared_error(n_settle_steps):
    rng = np.random.default_rng(1)
    X = rng.standard_normal((64, 3)).astype(np.float32)
    y = ScalarRegressionEnv(input_dim=3, hidden=4, target_seed=0).target(X).astype(np.float32)
    lrs = (1e-2, 1e-3)
    reg = MAPPropRegressor(3, (8,), variances=(0.05, 0.1), learning_rates=lrs, n_settle_steps=n_settle_steps,
                           signal="reward", seed=0)  # fmt: skip
    before = [p.detach().clone() for p in (*reg.net.weights, *reg.net.biases)]
    rng_state = torch.get_rng_state()
    mse = reg.fit_batch(X, y)
    torch.set_rng_state(rng_state)
    twin = copy_with_params(reg.net, before)  # the network as it was before the update
    expected, expected_mse = reinforce_update(twin, torch.from_numpy(X), torch.from_numpy(y), n_settle_steps, reg.step_sizes)
    assert mse == pytest.approx(expected_mse, rel=1e-5)
    n_layers = len(reg.net.weights)
    applied = [-p.grad for p in (*reg.net.weights, *reg.net.biases)]  # what the optimizer was asked to ascend
    for got, want in zip(applied, expected, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    # Adam's first step moves every weight by its rate along the update's sign (ascent on the reward)
    after = [p.detach() for p in (*reg.net.weights, *reg.net.biases)]
    for i, (old, new, want) in enumerate(zip(before, after, expected, strict=True)):
        big = want.abs() > 1e-4
        assert big.any()
        step = (new - old)[big]
        assert torch.equal(torch.sign(step), torch.sign(want[big]))
        assert step.abs() == pytest.approx(lrs[i % n_layers], rel=1e-2)


def copy_with_params(net, params):
    twin = copy.deepcopy(net)
    with torch.no_grad():
        for p, value in zip((*twin.weights, *twin.biases), params, strict=True):
            p.copy_(value)
    return twin


def test_regression_reward_signal_reduces_the_error():
    env = ScalarRegressionEnv(input_dim=3, hidden=4, target_seed=0)
    rng = np.random.default_rng(0)
    X_test = rng.standard_normal((512, 3)).astype(np.float32)
    y_test = env.target(X_test)
    reg = MAPPropRegressor(3, (16,), variances=(0.01, 0.03), learning_rates=(1e-2, 1e-3), n_settle_steps=10,
                           signal="reward", seed=0)  # fmt: skip
    before = np.mean((reg.predict(X_test) - y_test) ** 2)
    for _ in range(600):
        X = rng.standard_normal((32, 3)).astype(np.float32)
        reg.fit_batch(X, env.target(X))
    after = np.mean((reg.predict(X_test) - y_test) ** 2)
    assert after < 0.1 * before and after < 0.5 * np.var(y_test)


def test_regression_bad_input():
    with pytest.raises(ValueError, match="signal"):
        MAPPropRegressor(3, signal="l1")
    with pytest.raises(ValueError, match="variances must have 3"):
        MAPPropRegressor(3, variances=(0.1, 0.1))
    reg = MAPPropRegressor(3, (4,), variances=(0.1, 0.1), learning_rates=(1e-2, 1e-3))
    with pytest.raises(ValueError, match="rows"):
        reg.fit_batch(np.zeros((4, 3)), np.zeros(5))
