"""The online algorithm (Algorithm 2): traces, one step against an independent computation, schedules."""

from pathlib import Path

import copy
import dataclasses
import itertools

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger

from sb3_mapprop import AsyncMAPProp, MAPProp
from sb3_mapprop.common.backends import Backend, CompiledOnlineLearner, KernelBackend


def learner_of(model):
    """The learner the next rollout of ``model`` gets from its backend."""
    return model.policy.backend.online_learner(model._online_settings, model.traces, model._rate_plan())


def unplanned(plan):
    """``MAPProp._rate_plan`` without the compiled step's planned rates (Python sets them every step)."""
    return lambda self: dataclasses.replace(plan(self), planned=None)


def use_the_generic_learner(monkeypatch):
    """The compiled backend hands out the generic learner (the backend's update, then the optimizer's step)."""
    monkeypatch.setattr(KernelBackend, "online_learner", Backend.online_learner)


def autograd_layer_grads(net, obs, hiddens, output):
    """grad_W log pi_l and grad_b log pi_l of each layer for one sample, by autograd (independent of the closed form)."""
    grads = []
    with torch.enable_grad():
        logps = net.log_prob_layers(obs, hiddens, output)
        for layer, logp in enumerate(logps):
            grads.append(torch.autograd.grad(logp.sum(), [net.weights[layer], net.biases[layer]]))
    return grads


def settled_values(model, name, obs, t):
    net = getattr(model.policy, name)
    buf = model.rollout_buffer
    hidden = torch.as_tensor(getattr(buf, f"{name}_hidden")[t])
    out = torch.as_tensor(buf.actions[t] if name == "actor" else buf.critic_output[t])
    with torch.no_grad():
        settled = net.settle(
            obs, list(torch.split(hidden, net.hidden_sizes, 1)), out, model.n_settle_steps, model.settle_step_sizes(name)
        )
    return net, settled, out


def fill_buffer(model, episode_starts, learn=False):
    """A rollout of chosen steps: random observations, the policy's own samples; with ``learn``, the
    online update after each step, as in a rollout (the TD errors are made up: rewards 1, next values 0)."""
    buf = model.rollout_buffer
    model._total_timesteps = len(episode_starts)
    learner = learner_of(model)
    buf.reset()
    rng = np.random.default_rng(0)
    for start in episode_starts:
        obs = rng.standard_normal((1, 4)).astype(np.float32)
        s = model.policy.sample(obs)
        buf.add_sample(
            obs,
            s.actions,
            np.ones(1, dtype=np.float32),
            np.array([start], dtype=np.float32),
            s.values,
            s.log_probs,
            s.actor_hidden,
            s.critic_hidden,
            s.critic_output,
        )
        if learn:
            model._update_current_progress_remaining(model.num_timesteps, model._total_timesteps)
            learner.step(obs, s, buf, np.zeros(1, dtype=np.float32), np.zeros(1, dtype=bool))
    learner.end()
    buf.compute_returns_and_advantage(torch.zeros(1), np.zeros(1))


@pytest.mark.parametrize("second_start, decay", [(1.0, 0.0), (0.0, 0.98 * 0.95)])
def test_trace_bookkeeping_across_an_episode_boundary(second_start, decay):
    # learning rate 0: the weights stay put, so both steps' gradients are taken at the same weights
    model = MAPProp("MlpPolicy", "CartPole-v1", n_steps=2, learning_rate=0.0, seed=0, critic_rule="paper")
    model.set_logger(Logger(folder=None, output_formats=[]))
    fill_buffer(model, [1.0, second_start], learn=True)
    model.train()
    buf = model.rollout_buffer
    for name in ("actor", "critic"):
        per_step = []
        for t in range(2):
            obs = torch.as_tensor(buf.observations[t])
            net, settled, out = settled_values(model, name, obs, t)
            coef = 1.0 if name == "actor" else float(buf.critic_output[t, 0] - buf.values[t, 0])
            grads = autograd_layer_grads(net, obs, settled.hiddens, out)
            per_step.append([(coef * gw, coef * gb) for gw, gb in grads])
        zw, zb = model.traces.weights[name], model.traces.biases[name]
        for layer in range(net.n_layers):
            want_w = decay * per_step[0][layer][0] + per_step[1][layer][0]
            want_b = decay * per_step[0][layer][1] + per_step[1][layer][1]
            assert torch.allclose(zw[layer][0], want_w, atol=1e-4, rtol=1e-4)
            assert torch.allclose(zb[layer][0], want_b, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("critic_rule", ["paper", "reference"])
def test_one_step_equals_algorithm_2(critic_rule):
    """n_envs=1, n_steps=1: one environment step and one update of Algorithm 2, recomputed here."""
    model = MAPProp("MlpPolicy", "CartPole-v1", n_steps=1, seed=1, critic_rule=critic_rule)
    before = {
        name: [(w.detach().clone(), b.detach().clone()) for w, b in zip(net.weights, net.biases, strict=True)]
        for name, net in (("actor", model.policy.actor), ("critic", model.policy.critic))
    }
    model.learn(1)
    buf = model.rollout_buffer
    # TD error from the critic means of the forward passes at s and s'
    next_value = model._pending[1].values[0]
    done = model._last_episode_starts[0]
    delta = buf.rewards[0, 0] + model.gamma * next_value * (1.0 - done) - buf.values[0, 0]
    obs = torch.as_tensor(buf.observations[0])
    for name, scales in (("actor", model.actor_lr_scales), ("critic", model.critic_lr_scales)):
        net = getattr(model.policy, name)
        # Algorithm 2 settles with the weights before this step's update: a copy holding them
        net_old = type(net)(4, net.hidden_sizes, net.head, net.hidden_variances)
        for (w0, b0), w, b in zip(before[name], net_old.weights, net_old.biases, strict=True):
            w.data.copy_(w0)
            b.data.copy_(b0)
        hidden = torch.as_tensor(getattr(buf, f"{name}_hidden")[0])
        out = torch.as_tensor(buf.actions[0] if name == "actor" else buf.critic_output[0])
        with torch.no_grad():
            settled = net_old.settle(
                obs, list(torch.split(hidden, net.hidden_sizes, 1)), out, 20, [0.5 * v for v in net.hidden_variances]
            )
        if name == "actor":
            coef = 1.0
        elif critic_rule == "paper":
            coef = float(buf.critic_output[0, 0] - buf.values[0, 0])
        else:
            coef = 1.0 / float(buf.critic_output[0, 0] - settled.output_potential[0, 0])
        grads = autograd_layer_grads(net_old, obs, settled.hiddens, out)
        after = getattr(model.policy, name)
        for layer, (gw, gb) in enumerate(grads):
            lr = model.learning_rate * scales[layer]
            # Adam's first step moves each weight by lr * g / (|g| + eps), g the ascent direction delta * z
            for old, grad, new in (
                (before[name][layer][0], gw, after.weights[layer]),
                (before[name][layer][1], gb, after.biases[layer]),
            ):
                g = delta * coef * grad
                want = old + lr * g / (g.abs() + 1e-9)
                # where |g| is near Adam's eps, float32 rounding of g decides the step: only bound those
                clear = g.abs() > 1e-7
                assert torch.allclose(new.detach()[clear], want[clear], atol=1e-6, rtol=1e-5)
                assert ((new.detach() - old).abs() <= lr * 1.001 + 1e-7).all()  # float32 spacing near 0.3
                assert clear.float().mean() > 0.5


def test_lr_schedule_gives_the_reference_values():
    """The reference's CartPole actor rates: [1e-2, 1e-5, 1e-6] -> [1e-3, 1e-6, 1e-8] over 50k steps."""
    model = MAPProp(
        "MlpPolicy",
        "CartPole-v1",
        learning_rate=1e-2,
        actor_lr_scales=[1.0, 1e-3, 1e-4],
        actor_lr_scales_end=[0.1, 1e-4, 1e-6],
        lr_anneal_steps=50_000,
    )
    model._current_progress_remaining = 1.0
    for steps, want in (
        (0, [1e-2, 1e-5, 1e-6]),
        (25_000, [5.5e-3, 5.5e-6, 5.05e-7]),
        (50_000, [1e-3, 1e-6, 1e-8]),
        (80_000, [1e-3, 1e-6, 1e-8]),
    ):
        model.num_timesteps = steps
        assert np.allclose(model.layer_learning_rates("actor"), want, rtol=1e-9)
    # the optimizer's groups receive them
    model.set_logger(Logger(folder=None, output_formats=[]))
    model._update_learning_rate()
    assert [g["lr"] for g in model.policy.optimizer.param_groups if g["network"] == "actor"] == pytest.approx(
        [1e-3, 1e-6, 1e-8]
    )


def test_traces_persist_across_rollouts_and_clear_on_episode_start():
    model = MAPProp("MlpPolicy", "CartPole-v1", n_steps=1, seed=0)
    model.learn(3)
    z_after_3 = model.traces.weights["actor"][0][0].clone()
    assert z_after_3.abs().sum() > 0
    model.learn(1, reset_num_timesteps=False)
    assert not torch.equal(model.traces.weights["actor"][0][0], z_after_3)


def test_mountaincar_wrappers_from_the_yaml():
    """MountainCarContinuous's +-5 reward bound and the reference's action map, as the zoo builds them."""
    import yaml
    from rl_zoo3.utils import get_wrapper_class

    entry = yaml.safe_load((Path(__file__).parent.parent / "hyperparams" / "mapprop.yml").read_text())[
        "MountainCarContinuous-v0"
    ]
    env = get_wrapper_class(entry)(gym.make("MountainCarContinuous-v0"))
    assert env.action_space.low[0] == -1.0 and env.action_space.high[0] == 0.0
    plain = gym.make("MountainCarContinuous-v0")
    env.reset(seed=0)
    plain.reset(seed=0)
    for agent_action in (-1.0, -0.75, -0.5, -0.25, 0.0):  # the env gets 2a + 1
        _, reward, *_ = env.step(np.array([agent_action], dtype=np.float32))
        _, plain_reward, *_ = plain.step(np.array([2 * agent_action + 1], dtype=np.float32))
        np.testing.assert_allclose(env.unwrapped.state, plain.unwrapped.state, rtol=1e-6)
        assert reward == pytest.approx(plain_reward, rel=1e-5) and -5.0 <= reward <= 5.0
    env.unwrapped.state = np.array([0.44, 0.07])  # one push from the goal: raw reward is +100 - cost
    assert env.step(np.array([0.0], dtype=np.float32))[1] == 5.0


def test_annealing_counts_steps_per_env():
    """n envs anneal over as many updates as one env: lr_anneal_steps counts steps per env."""
    kwargs = dict(actor_lr_scales=(1.0, 1.0, 1.0), actor_lr_scales_end=(0.0 + 1e-9, 1.0, 1.0), lr_anneal_steps=100)
    one = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=1), **kwargs)
    four = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=4), **kwargs)
    one.num_timesteps, four.num_timesteps = 50, 200
    assert one.layer_learning_rates("actor") == four.layer_learning_rates("actor")
    assert one.layer_learning_rates("actor")[0] == pytest.approx(0.5 * 1e-2, rel=1e-6)


def test_default_rollout_length_is_64_online_and_1_asynchronous():
    """Online, n_steps only sets the rollouts' cadence (see the test below), so its default is a longer rollout;
    the asynchronous algorithm, whose learning-rate steps follow the rollouts, keeps one-step rollouts."""
    env = make_vec_env("CartPole-v1", n_envs=1)
    assert MAPProp("MlpPolicy", env).n_steps == 64
    assert AsyncMAPProp("MlpPolicy", env).n_steps == 1
    assert MAPProp("MlpPolicy", env, n_steps=5).n_steps == 5
    model = MAPProp("MlpPolicy", env, seed=0).learn(100)  # SB3's granularity: whole rollouts
    assert model.num_timesteps == 128 and model._n_updates == 128


def test_rollout_length_does_not_change_online_learning():
    """Online, every step is learned from as it is stored (Algorithm 2 exactly): rollouts of 16 steps end
    on the same weights, Adam state, traces and episodes as rollouts of 1, bit for bit."""
    kwargs = dict(seed=0, gamma=0.98, gae_lambda=0.95, critic_rule="reference", lr_anneal_steps=100,
                  actor_lr_scales_end=[0.1, 1e-4, 1e-6], learning_rate=lambda progress: 1e-2 * progress)  # fmt: skip
    models = [MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=1, seed=0), n_steps=n, **kwargs) for n in (1, 16)]
    for model in models:
        model.learn(320)  # a multiple of 16, several episodes
    one, sixteen = models
    assert one.num_timesteps == sixteen.num_timesteps == 320
    for a, b in zip(one.policy.parameters(), sixteen.policy.parameters(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(one.policy.optimizer.state.values(), sixteen.policy.optimizer.state.values(), strict=True):
        assert all(torch.equal(a[k], b[k]) for k in a)
    for name in ("actor", "critic"):
        for za, zb in zip(one.traces.weights[name], sixteen.traces.weights[name], strict=True):
            assert torch.equal(za, zb)
    assert one._n_updates == sixteen._n_updates == 320
    returns = [m.get_env().envs[0].get_episode_rewards() for m in models]
    assert len(returns[0]) >= 5 and returns[0] == returns[1]


@pytest.mark.parametrize("env_id, n_envs", [("CartPole-v1", 1), ("Pendulum-v1", 2)])
def test_the_per_rollout_stepper_learns_and_logs_as_the_general_update(monkeypatch, env_id, n_envs):
    """The compiled per-step path (its arguments gathered once per rollout, its statistics summed in the
    compiled call) ends on the weights and logs the statistics of the generic learner."""
    kwargs = dict(seed=0, n_steps=8, lr_anneal_steps=100, actor_lr_scales_end=[0.1, 1e-4, 1e-6])
    logs, models = [], []
    for stepper in (True, False):
        if not stepper:
            use_the_generic_learner(monkeypatch)
        model = MAPProp("MlpPolicy", make_vec_env(env_id, n_envs=n_envs, seed=0), **kwargs)
        model.learn(160)
        assert isinstance(learner_of(model), CompiledOnlineLearner) == stepper  # the path compared is taken
        model._record_train_log()
        logs.append(dict(model._train_log))
        models.append(model)
    for a, b in zip(models[0].policy.parameters(), models[1].policy.parameters(), strict=True):
        assert torch.equal(a, b)
    assert models[0]._n_updates == models[1]._n_updates == 160 // n_envs
    assert set(logs[0]) == set(logs[1]) and len(logs[0]) >= 6
    for key, value in logs[0].items():
        assert value == pytest.approx(logs[1][key], rel=1e-5), key


class _ReloadOptimizer(BaseCallback):
    """Replaces the optimizer's state by a copy of itself (``load_state_dict``) at one step of a rollout."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at:
            optimizer = self.model.policy.optimizer
            optimizer.load_state_dict(copy.deepcopy(optimizer.state_dict()))
        return True


def test_fixed_rates_gather_the_optimizer_step_once_per_rollout_and_again_after_a_reload(monkeypatch):
    """With a constant rate the stepper takes the optimizer step's arguments once per rollout; a callback
    replacing the optimizer's state mid-rollout makes it gather them again: the weights and Adam moments
    end as on the general update path (which reads the optimizer every step)."""
    models = []
    for stepper in (True, False):
        if not stepper:
            use_the_generic_learner(monkeypatch)
        model = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=1, seed=0), seed=0, n_steps=32)
        assert model._rates_fixed()
        model.learn(96, callback=_ReloadOptimizer(at=40))
        models.append(model)
    fast, general = models
    for a, b in zip(fast.policy.parameters(), general.policy.parameters(), strict=True):
        assert torch.equal(a, b)
        assert torch.equal(fast.policy.optimizer.state[a]["exp_avg"], general.policy.optimizer.state[b]["exp_avg"])


class _FirstRate(BaseCallback):
    """Records the first parameter group's rate at every step (``rates``)."""

    def __init__(self) -> None:
        super().__init__()
        self.rates: list[float] = []

    def _on_step(self) -> bool:
        self.rates.append(self.model.policy.optimizer.param_groups[0]["lr"])
        return True


def assert_groups_at_the_algorithms_rates(model):
    """Every optimizer group holds the rate ``MAPProp.layer_learning_rates`` gives its layer now."""
    expected = {name: model.layer_learning_rates(name) for name in ("actor", "critic")}
    groups = model.policy.optimizer.param_groups
    assert [g["lr"] for g in groups] == [expected[g["network"]][g["layer"]] for g in groups]


def test_annealed_scales_are_set_in_the_compiled_step_as_python_sets_them(monkeypatch):
    """A constant rate with the per-layer scales annealing: the compiled step sets the rates itself each step.
    The weights and Adam moments end bit for bit as when Python sets the rates every step, over an anneal
    that ends mid-rollout (and a callback that reloads the optimizer's state); afterwards the groups hold the
    rates of the last step and the optimizer's rate array matches them."""
    anneal = dict(
        actor_lr_scales_end=[0.1, 1e-4, 1e-5], critic_lr_scales_end=[0.2, 2e-4, 2e-5], lr_anneal_steps=150, n_steps=64
    )
    models = []
    for planned in (True, False):
        if not planned:
            monkeypatch.setattr(MAPProp, "_rate_plan", unplanned(MAPProp._rate_plan))
        model = MAPProp("MlpPolicy", make_vec_env("CartPole-v1", n_envs=1, seed=0), seed=0, **anneal)
        assert not model._rates_fixed()
        model.learn(128, callback=_ReloadOptimizer(at=40))
        stepper = model.policy.backend._learner
        assert stepper.planned_rates is planned
        model.learn(128, reset_num_timesteps=False)  # the anneal ends at step 150, in this rollout
        models.append(model)
    fast, general = models
    for a, b in zip(fast.policy.parameters(), general.policy.parameters(), strict=True):
        assert torch.equal(a, b)
        assert torch.equal(fast.policy.optimizer.state[a]["exp_avg_sq"], general.policy.optimizer.state[b]["exp_avg_sq"])
    groups = fast.policy.optimizer.param_groups
    assert [g["lr"] for g in groups] == [g["lr"] for g in general.policy.optimizer.param_groups]
    assert_groups_at_the_algorithms_rates(fast)
    assert fast._anneal_fraction() == 1.0  # the end scales
    rates = fast.policy.optimizer.step_arguments()[5]
    assert rates.tolist() == [g["lr"] for g in groups for _ in g["params"]]


def test_a_rate_schedule_still_sets_the_rates_every_step():
    """A schedule that moves with progress is not fixed: the rates follow it step by step, as before."""

    model = MAPProp("MlpPolicy", "CartPole-v1", seed=0, n_steps=50, learning_rate=lambda progress: 1e-3 * progress)
    assert not model._rates_fixed()
    recorder = _FirstRate()
    model.learn(100, callback=recorder)
    seen = recorder.rates
    # each step's update set the rate of its progress: a new rate at every step after the first update
    assert len(seen) == 100 and all(later < earlier for earlier, later in itertools.pairwise(seen[1:]))


def test_a_step_refused_on_the_planned_rate_path_changes_no_weight_and_leaves_the_groups_synced():
    """The compiled step that sets its own rates refuses a step that would make a weight non-finite as the other
    paths do: the weights stay those before that step, and the optimizer's groups are brought to the rates the
    algorithm computes (the rollout's ``finally``)."""
    from sb3_mapprop import NonFiniteUpdateError

    class Blow(BaseCallback):
        """At step 70 (the second rollout), the plan's base rate becomes one that overflows the first layer."""

        def _on_step(self) -> bool:
            if self.num_timesteps == 70:
                stepper = self.model.policy.backend._learner
                assert stepper.planned_rates
                stepper._rate_plan[0][0] = 1e39  # past float32: the step would make weights infinite
                saved.extend(p.detach().clone() for p in self.model.policy.parameters())
            return True

    saved: list[torch.Tensor] = []
    model = MAPProp(
        "MlpPolicy", "CartPole-v1", seed=0, n_steps=64, actor_lr_scales_end=[0.1, 1e-4, 1e-5], lr_anneal_steps=1000
    )
    with pytest.raises(NonFiniteUpdateError):
        model.learn(256, callback=Blow())
    assert model.num_timesteps == 70
    assert all(torch.equal(a, b) for a, b in zip(saved, model.policy.parameters(), strict=True))
    assert_groups_at_the_algorithms_rates(model)


def test_a_linear_schedule_never_gives_a_negative_rate_past_the_total():
    """learn(100) with 64-step rollouts runs 128 steps: the 28 past the total learn at the schedule's end value
    (progress held at 0), not at a negative rate."""

    model = MAPProp("MlpPolicy", "CartPole-v1", seed=0, n_steps=64, learning_rate=lambda progress: 1e-3 * progress)
    recorder = _FirstRate()
    model.learn(100, callback=recorder)
    seen = recorder.rates
    assert model.num_timesteps == 128 and len(seen) == 128
    assert min(seen) == 0.0 and seen[-1] == 0.0  # each step's rate is read at the next step's callback
    assert seen[99] > 0.0 and all(rate == 0.0 for rate in seen[101:])
    assert model._current_progress_remaining == 0.0


def test_the_compiled_learner_is_kept_across_rollouts_until_what_it_gathered_changes():
    """One compiled learner serves every rollout (its statistics back at zero each time) until the settle step
    sizes change."""
    model = MAPProp("MlpPolicy", "CartPole-v1", seed=0, n_steps=4)
    model.learn(8)
    first = learner_of(model)
    assert isinstance(first, CompiledOnlineLearner)
    first.compiled_stats[:] = 1.0
    assert learner_of(model) is first
    assert not first.compiled_stats.any()
    sizes = model._online_settings.step_sizes
    sizes["actor"] = [2 * s for s in sizes["actor"]]
    assert learner_of(model) is not first
