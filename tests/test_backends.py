"""The compiled-CPU backend and the torch backend compute the same thing, given the same noise."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import Logger

from sb3_mapprop import AsyncMAPProp, MAPProp, NonFiniteUpdateError
from sb3_mapprop.common.backends import (
    Backend,
    CompiledOnlineLearner,
    KernelBackend,
    OnlineBatch,
    OnlineLearner,
    OnlineSettings,
    PolicySample,
    RatePlan,
    TorchBackend,
    make_backend,
)
from sb3_mapprop.common.buffers import MAPPropRolloutBuffer
from sb3_mapprop.common.coagent import critic_coefficients
from sb3_mapprop.common.optim import KernelAdam
from sb3_mapprop.common.policies import MAPPropPolicy
from sb3_mapprop.common.traces import EligibilityTraces

ACTION_SPACES = {
    "discrete": spaces.Discrete(3),
    "box": spaces.Box(-1, 1, (2,), np.float32),
    "box_per_unit": spaces.Box(-1, 1, (2,), np.float32),  # its Gaussian head has a variance per unit
}
PER_UNIT_VARIANCE = np.array([0.05, 1.2], dtype=np.float32)


def make_policy(action_space, net_arch=(6, 5), activation_fn="softplus") -> MAPPropPolicy:
    th.manual_seed(0)
    policy = MAPPropPolicy(
        spaces.Box(-3, 3, (4,), np.float32),
        action_space,
        lambda _: 1e-3,
        net_arch=list(net_arch),
        actor_variances=[*[0.05, 0.1, 0.2][: len(net_arch)], 0.3],
        critic_variances=[*[0.02, 0.08, 0.1][: len(net_arch)], 0.15],
        temperature=1.7,
        activation_fn=activation_fn,
    )
    for b in [*policy.actor.biases, *policy.critic.biases]:
        b.data.normal_(0, 0.3)
    if action_space is ACTION_SPACES["box_per_unit"]:
        policy.backend.set_output_variance(PER_UNIT_VARIANCE)
    policy.reseed(5)
    return policy


def both(policy: MAPPropPolicy) -> tuple[KernelBackend, TorchBackend]:
    kernel_backend, torch_backend = KernelBackend(policy), TorchBackend(policy)
    return kernel_backend, torch_backend


def grads(policy: MAPPropPolicy) -> list[np.ndarray]:
    return [p.grad.numpy().copy() for group in policy.optimizer.param_groups for p in group["params"]]


def test_make_backend_picks_the_kernel_where_it_applies():
    assert isinstance(make_policy(ACTION_SPACES["discrete"]).backend, KernelBackend)
    slow = make_policy(ACTION_SPACES["discrete"])
    slow.use_fast_kernel = False
    assert isinstance(make_backend(slow), TorchBackend)
    assert isinstance(make_policy(spaces.MultiBinary(3)).backend, TorchBackend)
    assert isinstance(make_policy(ACTION_SPACES["box"], net_arch=()).backend, KernelBackend)  # a linear network


@pytest.mark.parametrize("head", sorted(ACTION_SPACES))
@pytest.mark.parametrize("batch", [1, 7])
@pytest.mark.parametrize("net_arch", [(6, 5), ()])
def test_same_samples_from_the_same_draws(head, batch, net_arch):
    policy = make_policy(ACTION_SPACES[head], net_arch)
    kb, tb = both(policy)
    obs = np.random.default_rng(0).uniform(-2, 2, (batch, 4)).astype(np.float32)
    start = copy.deepcopy(policy._rng.bit_generator.state)
    a = kb.sample(obs)
    after_kernel = copy.deepcopy(policy._rng.bit_generator.state)
    policy._rng.bit_generator.state = start
    b = tb.sample(obs)
    assert policy._rng.bit_generator.state == after_kernel  # the same number of draws, in the same layout
    for field in ("actions", "values", "log_probs", "actor_hidden", "critic_hidden", "critic_output", "output_mean"):
        np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=1e-5, atol=1e-5, err_msg=field)
    assert a.actions.shape == b.actions.shape


@pytest.mark.parametrize("head", sorted(ACTION_SPACES))
def test_sample_next_is_sample_in_two_sets_of_arrays_taken_in_turn(head):
    """The rollouts' sample: :meth:`KernelBackend.sample`'s values and draws, written into two sets of arrays
    used in turn, so a sample stays intact while the next one is taken."""
    policy = make_policy(ACTION_SPACES[head])
    kb = KernelBackend(policy)
    fields = ("actions", "values", "log_probs", "actor_hidden", "critic_hidden", "critic_output")
    observations = [np.random.default_rng(i).uniform(-2, 2, (3, 4)).astype(np.float32) for i in range(3)]
    policy.reseed(3)
    fresh = [kb.sample(obs) for obs in observations]
    policy.reseed(3)
    first, second = kb.sample_next(observations[0]), kb.sample_next(observations[1])
    for f in fields:  # the second sample did not touch the first's arrays
        np.testing.assert_array_equal(getattr(first, f), getattr(fresh[0], f), err_msg=f)
        np.testing.assert_array_equal(getattr(second, f), getattr(fresh[1], f), err_msg=f)
    third = kb.sample_next(observations[2])
    for f in fields:
        np.testing.assert_array_equal(getattr(third, f), getattr(fresh[2], f), err_msg=f)
        assert np.shares_memory(getattr(third, f), getattr(first, f)), f  # the first's arrays, reused
        assert not np.shares_memory(getattr(third, f), getattr(second, f)), f


class _Wrapped:
    """A generator-like stand-in for the policy's generator (as a replay that records the draws uses)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng, self.calls = rng, 0

    def standard_normal(self, *args):
        self.calls += 1
        return self.rng.standard_normal(*args)

    def random(self, *args):
        self.calls += 1
        return self.rng.random(*args)


@pytest.mark.parametrize("head", sorted(ACTION_SPACES))
def test_a_generator_stand_in_gives_the_compiled_draws(head):
    """The compiled sample draws from the policy's numpy generator inside the call; any other generator-like
    object is drawn from in Python, by the same four calls, for the same values."""
    policy = make_policy(ACTION_SPACES[head])
    kb = KernelBackend(policy)
    obs = np.random.default_rng(1).uniform(-2, 2, (4, 4)).astype(np.float32)
    policy.reseed(8)
    inside = [kb.sample(obs) for _ in range(2)]
    policy._rng = wrapped = _Wrapped(np.random.default_rng(8))
    outside = [kb.sample(obs) for _ in range(2)]
    assert wrapped.calls == 8
    for a, b in zip(inside, outside, strict=True):
        for field in ("actions", "values", "log_probs", "actor_hidden", "critic_hidden", "critic_output"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


@pytest.mark.parametrize("head", sorted(ACTION_SPACES))
@pytest.mark.parametrize("batch", [1, 5])
@pytest.mark.parametrize("settle_noise", [0.0, 0.02])
@pytest.mark.parametrize(
    "net_arch, activation_fn", [((6, 5), "softplus"), ((7,), "relu"), ((5, 4, 3), "softplus"), ((), "softplus")]
)
def test_same_settling_traces_and_gradients(head, batch, settle_noise, net_arch, activation_fn):
    """Three online steps through the traces: every trace and gradient agrees to far below the size of one update."""
    policy = make_policy(ACTION_SPACES[head], net_arch, activation_fn)
    kb, tb = both(policy)
    results = {}
    for name, backend in (("kernel", kb), ("torch", tb)):
        policy.reseed(11)
        traces = EligibilityTraces({"actor": policy.actor, "critic": policy.critic}, batch)
        written, residuals = [], []
        for step in range(3):
            obs = np.random.default_rng(step).uniform(-2, 2, (batch, 4)).astype(np.float32)
            s = kb.sample(obs) if name == "kernel" else tb.sample(obs)
            x = backend.features(obs)
            decay = np.full(batch, 0.0 if step == 0 else 0.9, dtype=np.float32)
            delta = np.random.default_rng(10 + step).standard_normal(batch).astype(np.float32)
            actor = backend.settle(
                "actor", x, s.actor_hidden, s.actions, 10, [0.025, 0.05, 0.1][: len(net_arch)], settle_noise
            )
            critic = backend.settle(
                "critic", x, s.critic_hidden, s.critic_output, 10, [0.01, 0.04, 0.05][: len(net_arch)], settle_noise
            )
            coef = np.asarray(
                critic_coefficients("reference", s.critic_output, s.values, critic.output_mean), dtype=np.float32
            )
            backend.write_gradients("actor", x, actor, np.ones(batch, dtype=np.float32), delta, traces, decay)
            backend.write_gradients("critic", x, critic, coef, delta, traces, decay)
            written.append(grads(policy))
            residuals.append((actor.residual, critic.residual, critic.output_mean.copy()))
        norms = backend.squared_norms()
        results[name] = (written, residuals, [z.clone() for zs in traces.weights.values() for z in zs], norms)
    (kw, kr, kz, kn), (tw, tr, tz, tn) = results["kernel"], results["torch"]
    for step, (gk, gt) in enumerate(zip(kw, tw, strict=True)):
        for index, (a, b) in enumerate(zip(gk, gt, strict=True)):
            scale = max(np.abs(b).max(), 1e-6)
            assert np.abs(a - b).max() < 1e-3 * scale, f"step {step}, gradient {index}: {np.abs(a - b).max()} vs {scale}"
    for (ra, rc, mean_k), (ta, tc, mean_t) in zip(kr, tr, strict=True):
        assert ra == pytest.approx(ta, rel=1e-3, abs=1e-5) and rc == pytest.approx(tc, rel=1e-3, abs=1e-5)
        np.testing.assert_allclose(mean_k, mean_t, rtol=1e-5, atol=1e-5)
    for a, b in zip(kz, tz, strict=True):
        assert (a - b).abs().max() < 1e-3 * max(b.abs().max().item(), 1e-6)
    np.testing.assert_allclose(kn, tn, rtol=1e-3)


@pytest.mark.parametrize("head", sorted(ACTION_SPACES))
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("rule", ["paper", "reference"])
@pytest.mark.parametrize("net_arch", [(6, 5), (7,), ()])
def test_fused_online_update_equals_its_steps(head, batch, rule, net_arch):
    """The kernel's one-call online update (settle both, the critic's factor, both trace steps, norms) is
    the sequence of separate calls it replaces, bit for bit, over steps that carry the traces on."""
    policy = make_policy(ACTION_SPACES[head], net_arch)
    results = []
    for fused in (True, False):
        policy.reseed(3)
        kb = KernelBackend(policy)
        traces = EligibilityTraces({"actor": policy.actor, "critic": policy.critic}, batch)
        sizes = {"actor": [0.025, 0.05][: len(net_arch)], "critic": [0.01, 0.04][: len(net_arch)]}
        seen = []
        for step in range(3):
            obs = np.random.default_rng(step).uniform(-2, 2, (batch, 4)).astype(np.float32)
            s = kb.sample(obs)
            delta = np.random.default_rng(10 + step).standard_normal(batch).astype(np.float32)
            decay = np.full(batch, 0.0 if step == 0 else 0.9, dtype=np.float32)
            online = OnlineBatch(s.actions, s.actor_hidden, s.critic_hidden, s.critic_output, s.values, delta, decay)
            update = kb.online_update if fused else lambda *args: Backend.online_update(kb, *args)  # noqa: B023
            result = update(kb.features(obs), online, 10, sizes, rule, traces)
            seen.append((result, grads(policy), [z.clone() for zs in traces.weights.values() for z in zs]))
        results.append(seen)
    for (fused, grads_f, traces_f), (steps, grads_s, traces_s) in zip(*results, strict=True):
        assert fused.actor_residual == pytest.approx(steps.actor_residual, rel=1e-6)
        assert fused.critic_residual == pytest.approx(steps.critic_residual, rel=1e-6)
        np.testing.assert_array_equal(fused.squares, steps.squares)
        for a, b in zip(grads_f, grads_s, strict=True):
            np.testing.assert_array_equal(a, b)
        for a, b in zip(traces_f, traces_s, strict=True):
            assert th.equal(a, b)


def run_learner(policy: MAPPropPolicy, compiled: bool, batch: int, steps: int, rewards: float = 1.0) -> tuple:
    """``steps`` env steps learned by the compiled or the generic learner from the same samples: the parameters,
    Adam's state and the summed statistics."""
    kb = KernelBackend(policy)
    traces = EligibilityTraces({"actor": policy.actor, "critic": policy.critic}, batch)
    settings = OnlineSettings(10, {"actor": [0.025, 0.05], "critic": [0.01, 0.04]}, "reference", 0.0, 0.9, 0.95)
    learner = (CompiledOnlineLearner if compiled else OnlineLearner)(kb, settings, traces)
    learner.begin(RatePlan(lambda: None, True, None, lambda: 1.0))
    obs_space = spaces.Box(-3, 3, (4,), np.float32)
    buf = MAPPropRolloutBuffer(
        steps, obs_space, policy.action_space, gamma=0.9, gae_lambda=0.0, n_envs=batch,
        actor_hidden_dim=sum(policy.actor.hidden_sizes), critic_hidden_dim=sum(policy.critic.hidden_sizes),
    )  # fmt: skip
    policy.reseed(3)
    obs = np.random.default_rng(0).uniform(-2, 2, (batch, 4)).astype(np.float32)
    sample = kb.sample(obs)
    starts = np.ones(batch, dtype=np.float32)
    for step in range(steps):
        reward = np.full(batch, rewards, dtype=np.float32)
        buf.add_sample(
            obs, sample.actions, reward, starts, sample.values, sample.log_probs, sample.actor_hidden,
            sample.critic_hidden, sample.critic_output,
        )  # fmt: skip
        next_obs = np.random.default_rng(step + 1).uniform(-2, 2, (batch, 4)).astype(np.float32)
        next_sample = kb.sample(next_obs)
        dones = np.zeros(batch, dtype=bool)
        learner.step(obs, sample, buf, next_sample.values, dones)
        obs, sample, starts = next_obs, next_sample, dones.astype(np.float32)
    state = policy.optimizer.state_dict()["state"]
    tensors = [p.detach().clone() for p in policy.parameters()] + [t.clone() for v in state.values() for t in v.values()]
    return tensors, learner.end(), buf.advantages.copy()


@pytest.mark.parametrize("head", sorted(ACTION_SPACES))
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("master_weights", [False, True])
def test_the_compiled_learner_is_the_generic_update_then_the_checked_adam_step(head, batch, master_weights):
    """The update and its Adam step as one compiled call give the parameters, Adam state and TD errors of
    the generic learner (the backend's update, then the optimizer's checked step), bit for bit, and the same
    statistics (float32 precision: separately compiled entry points)."""
    results = []
    for compiled in (True, False):
        policy = make_policy(ACTION_SPACES[head])
        policy.optimizer = KernelAdam(policy.optimizer.param_groups, master_weights=master_weights, eps=1e-9)
        results.append(run_learner(policy, compiled, batch, 5))
    (tensors_a, stats_a, td_a), (tensors_b, stats_b, td_b) = results
    assert all(th.equal(a, b) for a, b in zip(tensors_a, tensors_b, strict=True))
    np.testing.assert_array_equal(td_a, td_b)
    assert stats_a[5] == stats_b[5] == 5
    np.testing.assert_allclose(stats_a, stats_b, rtol=1e-6)


@pytest.mark.parametrize("compiled", [True, False])
def test_a_learner_takes_no_step_on_a_non_finite_gradient(compiled):
    """An infinite reward makes the TD error and the gradients non-finite: refused, weights and Adam unchanged."""
    policy = make_policy(ACTION_SPACES["discrete"])
    run_learner(policy, compiled, 1, 2)  # Adam's state exists once a step was taken
    before = [p.detach().clone() for p in policy.parameters()]
    with pytest.raises(NonFiniteUpdateError, match="non-finite update"):
        run_learner(policy, compiled, 1, 1, rewards=float("inf"))
    assert all(th.equal(a, b) for a, b in zip(before, policy.parameters(), strict=True))
    assert all(float(v["step"]) == 2 for v in policy.optimizer.state_dict()["state"].values())


def test_squared_norms_flag_non_finite_gradients():
    policy = make_policy(ACTION_SPACES["discrete"])
    for backend in both(policy):
        policy.critic.weights[1].grad.zero_()
        policy.critic.weights[1].grad[0, 0] = float("nan")
        norms = backend.squared_norms()
        assert not np.isfinite(norms[2 * policy.actor.n_layers + 2]) and np.isfinite(norms[0])


def params_of(model):
    return [p.detach().clone() for p in model.policy.parameters()]


def test_torch_path_and_kernel_path_give_the_same_update():
    fast, slow = (
        # SGD keeps the update linear in the gradients, so float32 rounding is not amplified as by Adam
        MAPProp(
            "MlpPolicy",
            "CartPole-v1",
            n_steps=3,
            seed=3,
            policy_kwargs={"use_fast_kernel": kernel, "optimizer_class": th.optim.SGD, "optimizer_kwargs": {}},
        )
        for kernel in (True, False)
    )
    slow.policy.load_state_dict(fast.policy.state_dict())
    start = params_of(fast)
    fast.learn(3)  # one rollout of 3 steps, then its updates through the kernel
    for name in (
        "observations",
        "actions",
        "rewards",
        "episode_starts",
        "values",
        "advantages",
        "returns",
        "actor_hidden",
        "critic_hidden",
        "critic_output",
    ):
        setattr(slow.rollout_buffer, name, getattr(fast.rollout_buffer, name).copy())
    slow.rollout_buffer.full = True
    slow.set_logger(Logger(folder=None, output_formats=[]))
    # the online algorithm learned from each step as it was stored: the same updates, step by step
    buf = slow.rollout_buffer
    slow.num_timesteps, slow._total_timesteps = fast.num_timesteps, fast._total_timesteps
    learner = slow.policy.backend.online_learner(slow._online_settings, slow.traces, slow._rate_plan())
    for t in range(buf.buffer_size):
        buf.pos = t + 1
        last = t + 1 == buf.buffer_size
        next_values = fast._pending[1].values if last else buf.values[t + 1]
        next_dones = fast._last_episode_starts if last else buf.episode_starts[t + 1]
        taken = PolicySample(
            buf.actions[t], buf.values[t], buf.log_probs[t], buf.actor_hidden[t], buf.critic_hidden[t], buf.critic_output[t]
        )
        learner.step(buf.observations[t], taken, buf, next_values, next_dones)
    for a, b, s in zip(params_of(fast), params_of(slow), start, strict=True):
        assert not th.equal(a, s)
        assert th.allclose(a, b, atol=1e-6)


@pytest.mark.parametrize("algo", [MAPProp, AsyncMAPProp])
def test_a_policy_moved_to_float64_learns_on_the_torch_backend(algo):
    """``policy.double()`` after construction: float32 observations are cast to the networks' dtype and
    the traces follow the networks (they were allocated in float32)."""
    model = algo("MlpPolicy", "CartPole-v1", n_settle_steps=3, seed=0, policy_kwargs={"use_fast_kernel": False})
    model.policy.double()
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(12)
    after = list(model.policy.parameters())
    assert all(p.dtype == th.float64 and th.isfinite(p).all() for p in after)
    assert any(not th.equal(a, b) for a, b in zip(before, after, strict=True))
    assert all(z.dtype == th.float64 for z in model.traces.weights["actor"])
