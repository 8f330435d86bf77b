"""A fingerprint of MAPProp's learning: episode returns and a hash of the final weights for a few short,
seeded runs (kernel and torch paths, one and several envs, both critic rules, MAPProp and AsyncMAPProp).

A refactor that claims to change nothing must print the same lines before and after:

    python -m benchmarks.fingerprint > before.txt   # on the old commit
    python -m benchmarks.fingerprint | diff before.txt -
"""

from __future__ import annotations

import argparse
import hashlib

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor

from benchmarks.common import mapprop_kwargs
from sb3_mapprop import AsyncMAPProp, MAPProp

CASES = [
    # (label, env, n_envs, steps, extra kwargs)
    ("cartpole yaml online kernel", "CartPole-v1", 1, 3000, {}),
    ("cartpole yaml online torch", "CartPole-v1", 1, 600, {"policy_kwargs": {"use_fast_kernel": False}}),
    ("cartpole online 4 envs n_steps 5 paper rule", "CartPole-v1", 4, 2000, {"n_steps": 5, "critic_rule": "paper"}),
    ("pendulum yaml-free online kernel", "Pendulum-v1", 1, 1000, {"yaml": False}),
    # AsyncMAPProp (Algorithm 3) at library defaults but N'
    ("async cartpole kernel", "CartPole-v1", 1, 800, {"async": True, "n_settle_steps": 5}),
    (
        "async cartpole torch 2 envs", "CartPole-v1", 2, 300,
        {"async": True, "n_settle_steps": 3, "policy_kwargs": {"use_fast_kernel": False}},
    ),
    (
        "async cartpole 3 envs random schedule, tick discount", "CartPole-v1", 3, 600,
        {"async": True, "n_settle_steps": 4, "async_schedule": "random", "async_trace_discount": "tick"},
    ),
    ("async pendulum kernel", "Pendulum-v1", 1, 400, {"async": True, "n_settle_steps": 3}),
]  # fmt: skip


def weights_hash(model: MAPProp | AsyncMAPProp) -> str:
    digest = hashlib.sha256()
    for p in model.policy.parameters():
        digest.update(p.detach().cpu().numpy().tobytes())
    return digest.hexdigest()[:16]


def run(env_id: str, n_envs: int, steps: int, extra: dict) -> tuple[list[float], str]:
    extra = dict(extra)
    algo = AsyncMAPProp if extra.pop("async", False) else MAPProp
    use_yaml = extra.pop("yaml", True) and env_id == "CartPole-v1" and algo is MAPProp
    kwargs = mapprop_kwargs("CartPole-v1") if use_yaml else {}
    if kwargs:  # the YAML's fingerprints were taken with one-step rollouts (the weights do not depend on it)
        kwargs["n_steps"] = 1
    kwargs.update(extra)
    env = make_vec_env(env_id, n_envs=n_envs, seed=0)
    model = algo("MlpPolicy", env, seed=0, **kwargs)
    model.learn(steps)
    returns = [float(r) for r in np.concatenate([m.get_episode_rewards() for m in env.envs if isinstance(m, Monitor)])]
    return returns, weights_hash(model)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.parse_args()
    th.set_num_threads(1)
    for label, env_id, n_envs, steps, extra in CASES:
        returns, digest = run(env_id, n_envs, steps, extra)
        print(f"{label}: {len(returns)} episodes, returns {[round(r, 3) for r in returns[:12]]}, weights {digest}")


if __name__ == "__main__":
    main()
