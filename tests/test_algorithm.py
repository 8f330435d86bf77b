"""MAPProp's updates against an independent re-implementation of the paper's algorithms.

The reference below shares only the pure math of ``coagent.py`` (sampling and settling, themselves held
to autograd in ``test_coagent.py``); it has its own loop, TD errors, truncation bootstrap, traces, and
takes every layer's local gradient by autograd. Plain SGD makes the magnitudes count (Adam's first
step is about ``lr * sign(g)``), several rollouts check that traces persist across them, and toy envs
put episode ends (terminal and truncated) inside the run.
"""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_mapprop import MAPProp
from sb3_mapprop.common.coagent import critic_coefficients

GAMMA, LAMBDA = 0.9, 0.8


class ToyEnv(gym.Env):
    """Observations that depend on the step and the actions; terminates after ``terminate_at`` steps."""

    def __init__(self, terminate_at: int, box: bool, seed: int) -> None:
        self.observation_space = spaces.Box(-5, 5, (3,), np.float32)
        self.action_space = spaces.Box(-1, 1, (1,), np.float32) if box else spaces.Discrete(2)
        self.terminate_at = terminate_at
        self.offset = 0.1 * seed

    def _obs(self) -> np.ndarray:
        return np.array([np.sin(self.t + self.offset), self.acc, 0.1 * self.t], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.acc = 0, 0.0
        return self._obs(), {}

    def step(self, action):
        a = float(np.asarray(action).reshape(-1)[0])
        self.t += 1
        self.acc = 0.5 * self.acc + a - 0.5
        return self._obs(), 1.0 - abs(self.acc), self.t >= self.terminate_at, False, {}


def make_env(n_envs: int, box: bool) -> DummyVecEnv:
    # env 0 terminates at step 3; the others run into a time limit at step 4 (truncated, bootstrapped)
    fns = [lambda: gym.wrappers.TimeLimit(ToyEnv(3, box, 0), max_episode_steps=10)]
    fns += [lambda i=i: gym.wrappers.TimeLimit(ToyEnv(100, box, i), max_episode_steps=4) for i in range(1, n_envs)]
    return DummyVecEnv(fns)


def sgd_model(env, learning_rate: float = 0.05, **kwargs) -> MAPProp:
    return MAPProp(
        "MlpPolicy",
        env,
        seed=0,
        gamma=GAMMA,
        gae_lambda=LAMBDA,
        n_settle_steps=5,
        learning_rate=learning_rate,
        actor_lr_scales=(1.0, 0.5, 0.5),
        critic_lr_scales=(1.0, 0.5, 0.5),
        temperature=1.5,
        actor_variances=(0.05, 0.1, 0.2),
        critic_variances=(0.05, 0.1, 0.2),
        policy_kwargs={
            "net_arch": [6, 5],
            "optimizer_class": th.optim.SGD,
            "optimizer_kwargs": {},
            "use_fast_kernel": kwargs.pop("fast", True),
        },
        **kwargs,
    )


class Reference:
    """The networks of a model, copied, and the paper's per-step rules applied to them by hand."""

    def __init__(self, model: MAPProp) -> None:
        self.actor = copy.deepcopy(model.policy.actor)
        self.critic = copy.deepcopy(model.policy.critic)
        self.rng = copy.deepcopy(model.policy._rng)
        self.model = model
        self.nets = {"actor": self.actor, "critic": self.critic}
        self.lrs = {name: model.layer_learning_rates(name) for name in self.nets}
        self.box = isinstance(model.action_space, spaces.Box)

    def sample(self, obs: np.ndarray):
        """Forward samples of both networks with the noise layout the backends use."""
        x = th.as_tensor(obs, dtype=th.float32)
        out = {}
        for name, net in self.nets.items():
            width = sum(net.hidden_sizes) + net.head.n_potentials
            normal = th.as_tensor(self.rng.standard_normal((len(obs), width), dtype=np.float32))
            uniform = th.as_tensor(self.rng.random(len(obs), dtype=np.float32))
            with th.no_grad():
                out[name] = net.sample(x, normal=normal, uniform=uniform)
        return out

    def local_gradients(self, name: str, x: th.Tensor, hiddens, output) -> list[tuple[th.Tensor, th.Tensor]]:
        """grad_W log pi_l of every layer at the settled values, one sample, by autograd."""
        net = self.nets[name]
        with th.no_grad():
            settled = net.settle(x, hiddens, output, self.model.n_settle_steps, self.model.settle_step_sizes(name))
        with th.enable_grad():
            logps = net.log_prob_layers(x, settled.hiddens, output)
            grads = [th.autograd.grad(lp.sum(), [net.weights[i], net.biases[i]]) for i, lp in enumerate(logps)]
        return grads, settled.output_potential[0, 0]

    def ascend(self, name: str, directions) -> None:
        with th.no_grad():
            for layer, (dw, db) in enumerate(directions):
                self.nets[name].weights[layer] += self.lrs[name][layer] * dw
                self.nets[name].biases[layer] += self.lrs[name][layer] * db


def run_online_reference(model: MAPProp, env: DummyVecEnv, n_env_steps: int, critic_rule: str) -> Reference:
    """Algorithm 2 with n_envs envs, step by step: act with the forward sample at S_t (drawn after the
    previous update's env step, before that update), step the env, sample at S_{t+1}, then settle step t
    with A_t clamped, accumulate the traces and ascend along delta_t * trace; traces per env. The
    rollout length does not appear: it only sets when callbacks and logs see the run."""
    ref = Reference(model)
    n_envs = env.num_envs
    traces = {
        name: [
            [(th.zeros_like(w), th.zeros_like(b)) for w, b in zip(net.weights, net.biases, strict=True)] for _ in range(n_envs)
        ]
        for name, net in ref.nets.items()
    }
    obs = env.reset()
    starts = np.ones(n_envs, dtype=bool)
    sample = ref.sample(obs)
    for _ in range(n_env_steps):
        _, action, _a_pot = sample["actor"]
        env_action = np.clip(action.numpy(), -1, 1) if ref.box else action.numpy()
        new_obs, rewards, dones, infos = env.step(env_action)
        rewards = rewards.astype(np.float32)
        for i in range(n_envs):
            if dones[i] and infos[i].get("TimeLimit.truncated", False):
                rewards[i] += GAMMA * ref.sample(infos[i]["terminal_observation"][None])["critic"][2][0, 0].item()
        next_sample = ref.sample(new_obs)
        next_value, next_nonterminal = next_sample["critic"][2][:, 0], 1.0 - dones.astype(np.float32)
        value = sample["critic"][2][:, 0]
        delta = th.as_tensor(rewards) + GAMMA * next_value * th.as_tensor(next_nonterminal) - value
        for name in ref.nets:
            hiddens, output, _ = sample[name]
            directions = None
            for i in range(n_envs):
                x = th.as_tensor(obs[i : i + 1])
                out_i = output[i : i + 1]
                grads, settled_mean = ref.local_gradients(name, x, [h[i : i + 1] for h in hiddens], out_i)
                coef = 1.0
                if name == "critic":
                    coef = float(critic_coefficients(critic_rule, out_i[0, 0], value[i], settled_mean))
                decay = 0.0 if starts[i] else GAMMA * LAMBDA
                traces[name][i] = [
                    (decay * zw + coef * gw, decay * zb + coef * gb)
                    for (zw, zb), (gw, gb) in zip(traces[name][i], grads, strict=True)
                ]
                step = [(delta[i] * zw / n_envs, delta[i] * zb / n_envs) for zw, zb in traces[name][i]]
                directions = (
                    step if directions is None else [(a + c, b + d) for (a, b), (c, d) in zip(directions, step, strict=True)]
                )
            ref.ascend(name, directions)
        obs, starts, sample = new_obs, dones, next_sample
    return ref


def assert_same_weights(model: MAPProp, ref: Reference, initial: dict, rel: float = 1e-2) -> None:
    """Every layer equal to the reference within ``rel`` of the size of its own change."""
    for name in ("actor", "critic"):
        net, ref_net, start = getattr(model.policy, name), ref.nets[name], initial[name]
        for layer in range(net.n_layers):
            for got, want, before in (
                (net.weights[layer], ref_net.weights[layer], start[layer][0]),
                (net.biases[layer], ref_net.biases[layer], start[layer][1]),
            ):
                moved = (want - before).abs().max().item()
                assert moved > 1e-5, f"{name} layer {layer + 1} did not move: the test would see nothing"
                err = (got - want).abs().max().item()
                assert err < rel * moved, f"{name} layer {layer + 1}: differs by {err:.2e}, moved {moved:.2e}"


def snapshot(model: MAPProp) -> dict:
    return {
        name: [(w.detach().clone(), b.detach().clone()) for w, b in zip(net.weights, net.biases, strict=True)]
        for name, net in (("actor", model.policy.actor), ("critic", model.policy.critic))
    }


@pytest.mark.parametrize("fast", [True, False], ids=["kernel", "torch"])
@pytest.mark.parametrize("n_envs", [1, 4])
@pytest.mark.parametrize("critic_rule", ["paper", "reference"])
@pytest.mark.parametrize("box", [False, True], ids=["discrete", "box"])
def test_online_mode_equals_algorithm_2(fast, n_envs, critic_rule, box):
    # 4 rollouts of 2 steps, 8 steps per env: a terminal at step 3, truncations at steps 4 and 8; every step
    # is learned from at once, so the steps of a rollout act with weights its earlier steps updated
    n_steps, n_rollouts = 2, 4
    # the reference rule's critic coefficient 1 / (A - A_bar) makes plain SGD erratic: where a sampled A lands
    # near A_bar the step is huge, and the run (the reference's alike) diverges. Which runs do depends on the
    # rate (at 0.05: 4 box envs; at 0.02: 1 box env); at 0.04 none of these 16 does
    model = sgd_model(make_env(n_envs, box), learning_rate=0.04, n_steps=n_steps, critic_rule=critic_rule, fast=fast)
    initial = snapshot(model)
    ref = run_online_reference(model, make_env(n_envs, box), n_steps * n_rollouts, critic_rule)
    model.learn(n_envs * n_steps * n_rollouts)
    assert_same_weights(model, ref, initial)
