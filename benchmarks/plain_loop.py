"""The in-process ceiling for MAPProp's per-step algorithm: the same backend and optimizer calls as
``MAPProp.learn`` with ``n_envs=1, n_steps=1``, driven by a plain loop over a gymnasium env (no VecEnv,
Monitor, rollout buffer, callbacks or logger). With the same seed it ends on bit-identical weights,
so the time difference is what SB3's machinery costs.

    python -m benchmarks.plain_loop --env CartPole-v1 --steps 3000
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from benchmarks.common import mapprop_kwargs
from sb3_mapprop import LeanDummyVecEnv, MAPProp
from sb3_mapprop.common.backends import OnlineBatch


def make_model(env_id: str, seed: int, n_steps: int = 1, vec_env_cls: type[DummyVecEnv] = LeanDummyVecEnv) -> MAPProp:
    """MAPProp with the YAML settings, one env (what the plain loop reproduces: online, any ``n_steps``
    is the same per-step algorithm; the rollout length only sets when callbacks and logs see it), in
    the VecEnv ``MAPProp("MlpPolicy", env)`` builds (or SB3's ``DummyVecEnv``)."""
    kwargs = mapprop_kwargs(env_id) if env_id in ("CartPole-v1", "Acrobot-v1") else {}
    kwargs.update(n_steps=n_steps)
    env = make_vec_env(env_id, n_envs=1, seed=seed, vec_env_cls=vec_env_cls)
    return MAPProp("MlpPolicy", env, seed=seed, **kwargs)


def plain_loop(model: MAPProp, env: gym.Env, steps: int, seed: int) -> None:
    """Algorithm 2 on ``model``'s networks, ``steps`` env steps (``model`` must be freshly built)."""
    backend, optimizer, traces = model.policy.backend, model.policy.optimizer, model.traces
    box = isinstance(env.action_space, gym.spaces.Box)
    gamma, decay_rate = model.gamma, np.float32(model.gamma * model.gae_lambda)
    step_sizes = {name: model.settle_step_sizes(name) for name in ("actor", "critic")}
    obs = env.reset(seed=seed)[0][None]
    start = np.ones(1, dtype=np.float32)
    sample = backend.sample(obs)
    stepper = backend.online_stepper(model.n_settle_steps, step_sizes, model.critic_rule, traces)
    # a constant rate with the scales annealing: the compiled step sets the rates (as MAPProp.learn's rollouts do)
    planned = model._constant_schedule() and not model._rates_fixed()
    if planned:
        model._plan_rates(stepper)
    with th.no_grad():
        for t in range(steps):
            action = np.clip(sample.actions, env.action_space.low, env.action_space.high)[0] if box else sample.actions[0]
            next_obs, reward, terminated, truncated, _ = env.step(action)
            rewards = np.array([reward], dtype=np.float32)
            done = terminated or truncated
            if truncated:
                rewards += gamma * backend.sample(next_obs[None]).values[0]
            if done:
                next_obs = env.reset()[0]
            next_sample = backend.sample_next(next_obs[None])  # as the rollouts take it (reused arrays)
            dones = np.array([done], dtype=np.float32)
            delta = rewards + gamma * next_sample.values * (1.0 - dones) - sample.values
            model.num_timesteps = t + 1
            model._current_progress_remaining = 1.0 - (t + 1) / steps
            if not planned:
                model._update_learning_rate()
            x = backend.features(obs)
            decay = (decay_rate * (1.0 - start)).astype(np.float32)
            args = optimizer.step_arguments()  # None before the first step made the optimizer's state
            if args is None:
                model._update_learning_rate()  # the optimizer's own step reads the groups' rates
                batch = OnlineBatch(
                    sample.actions, sample.actor_hidden, sample.critic_hidden, sample.critic_output, sample.values, delta,
                    decay,
                )  # fmt: skip
                backend.online_update(x, batch, model.n_settle_steps, step_sizes, model.critic_rule, traces)
                bad = optimizer.checked_step()
            else:
                _, bad = stepper.step(x, sample, delta, decay, args, model._anneal_fraction() if planned else -1.0)
            if bad != -1:
                raise FloatingPointError("non-finite update")
            obs, sample, start = next_obs[None], next_sample, dones


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    sb3 = make_model(args.env, args.seed)
    begin = time.perf_counter()
    sb3.learn(args.steps)
    sb3_s = time.perf_counter() - begin
    plain = make_model(args.env, args.seed)
    begin = time.perf_counter()
    plain_loop(plain, gym.make(args.env), args.steps, args.seed)
    plain_s = time.perf_counter() - begin
    same = all(th.equal(a, b) for a, b in zip(sb3.policy.parameters(), plain.policy.parameters(), strict=True))
    print(
        f"{args.env}, {args.steps} steps: MAPProp.learn {1e6 * sb3_s / args.steps:.0f} us/step, "
        f"plain loop {1e6 * plain_s / args.steps:.0f} us/step, ratio {plain_s / sb3_s:.2f}; identical weights: {same}"
    )


if __name__ == "__main__":
    main()
