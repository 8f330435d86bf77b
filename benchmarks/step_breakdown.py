"""Where an online env step's time goes: ``MAPProp.learn`` and the plain loop (``benchmarks.plain_loop``),
each with timers around its calls, CartPole-v1 with the YAML's settings in one env; and what the
compiled update call pays for its arguments alone.

    python -m benchmarks.step_breakdown --steps 6400 --repeats 2

Per step, microseconds; a timed call includes the calls timed inside it (``_apply_update`` includes
``online_step``). The timers add about a microsecond per call. The last lines time a no-op compiled
function taking the fused update's arguments (numba converts every array and scalar of every call),
building those arguments, and ``KernelAdam.step_arguments``.
"""

from __future__ import annotations

import argparse
import collections
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from numba import njit

from benchmarks.plain_loop import make_model, plain_loop
from sb3_mapprop.common.backends import OnlineBatch, OnlineStepper

totals: collections.Counter[str] = collections.Counter()


def timed(obj: Any, name: str, key: str) -> None:
    """Wrap ``obj.name`` with a timer adding to ``totals[key]``."""
    inner = getattr(obj, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            totals[key] += time.perf_counter() - start

    setattr(obj, name, wrapper)


def per_step(label: str, run: Callable[[], None], steps: int) -> None:
    totals.clear()
    start = time.perf_counter()
    run()
    print(f"{label}: {1e6 * (time.perf_counter() - start) / steps:.1f} us per step")
    for key, seconds in sorted(totals.items()):
        print(f"  {key:24s} {1e6 * seconds / steps:7.1f}")


@njit(cache=False)
def _no_op(online_args, adam_args):
    return online_args[0].shape[0] + adam_args[6].shape[0]


def argument_costs(repeats: int = 20000) -> None:
    model = make_model("CartPole-v1", 0, n_steps=64)
    model.learn(640)
    backend, optimizer = model.policy.backend, model.policy.optimizer
    obs = np.zeros((1, 4), np.float32)
    s = backend.sample(obs)
    zero = np.zeros(1, np.float32)
    batch = OnlineBatch(s.actions, s.actor_hidden, s.critic_hidden, s.critic_output, s.values, zero, zero)
    sizes = {name: model.settle_step_sizes(name) for name in ("actor", "critic")}

    def build() -> tuple:
        return backend._online_args(backend.features(obs), batch, 20, sizes, model.critic_rule, model.traces)

    args, adam = build(), optimizer.step_arguments()
    _no_op(args, adam)
    for label, fn in (
        ("no-op call with the fused update's arguments", lambda: _no_op(args, adam)),
        ("building the update's arguments", build),
        ("KernelAdam.step_arguments", optimizer.step_arguments),
    ):
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        print(f"{label}: {1e6 * (time.perf_counter() - start) / repeats:.2f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=6400)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    th.set_num_threads(1)
    make_model("CartPole-v1", 0, n_steps=64).learn(640)  # load the compiled kernels
    plain_loop(make_model("CartPole-v1", 0), gym.make("CartPole-v1"), 640, 0)
    # the online update's compiled call, as MAPProp.learn (step_stored) and the plain loop (step) make it
    timed(OnlineStepper, "step_stored", "OnlineStepper.step_stored")
    timed(OnlineStepper, "step", "OnlineStepper.step")
    for _ in range(args.repeats):
        model = make_model("CartPole-v1", 0, n_steps=64)
        timed(model.env, "step", "env.step (VecEnv)")
        timed(model.policy, "sample", "policy.sample")
        timed(model.rollout_buffer, "add_sample", "buffer add_sample")
        timed(model.rollout_buffer, "td_error", "buffer td_error")
        timed(model, "_update_learning_rate", "learning rates")
        timed(model, "_online_update", "_online_update")
        timed(model, "_apply_update", "_apply_update")
        timed(model.policy.backend, "online_step", "online_step")
        timed(model.policy.optimizer, "step_arguments", "step_arguments")
        per_step("MAPProp.learn, n_steps 64", lambda model=model: model.learn(args.steps), args.steps)
        plain = make_model("CartPole-v1", 0)
        env = gym.make("CartPole-v1")
        timed(env, "step", "env.step (gymnasium)")
        timed(plain.policy.backend, "sample", "backend.sample")
        timed(plain.policy.backend, "online_step", "online_step")
        per_step("plain loop", lambda plain=plain, env=env: plain_loop(plain, env, args.steps, 0), args.steps)
    argument_costs()


if __name__ == "__main__":
    main()
