"""Short learning check: mean return over the first N CartPole-v1 episodes, MAPProp next to A2C.

python -m benchmarks.learning_check --algo mapprop --seeds 0 1 --episodes 1000 [--kwargs '{"critic_rule": "paper"}']
python -m benchmarks.learning_check --algo a2c --seeds 0 1 2 --episodes 1000
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch as th
import yaml
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.common import EpisodeBudget
from sb3_mapprop import MAPProp

ZOO_A2C_CARTPOLE = dict(n_envs=8, policy="MlpPolicy", ent_coef=0.0)  # rl_zoo3 hyperparams/a2c.yml


def run(algo: str, seed: int, episodes: int, env_id: str, kwargs: dict) -> dict:
    th.set_num_threads(1)
    budget = EpisodeBudget(episodes)
    start = time.time()
    if algo == "a2c":
        env = make_vec_env(env_id, n_envs=ZOO_A2C_CARTPOLE["n_envs"], seed=seed)
        model = A2C("MlpPolicy", env, ent_coef=0.0, seed=seed, device="cpu", **kwargs)
    else:
        n_envs = kwargs.pop("n_envs", 1)
        env = make_vec_env(env_id, n_envs=n_envs, seed=seed)
        model = MAPProp("MlpPolicy", env, seed=seed, **kwargs)
    model.learn(10**8, callback=budget)
    wall = time.time() - start
    r = budget.returns
    return dict(
        algo=algo,
        seed=seed,
        episodes=len(r),
        mean_return=float(np.mean(r)),
        last100=float(np.mean(r[-100:])),
        steps=int(model.num_timesteps),
        wall_s=wall,
        steps_per_s=model.num_timesteps / wall,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--algo", choices=["mapprop", "a2c"], default="mapprop")
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--kwargs", type=yaml.safe_load, default={})
    args = parser.parse_args()
    for seed in args.seeds:
        print(json.dumps(run(args.algo, seed, args.episodes, args.env, dict(args.kwargs))), flush=True)


if __name__ == "__main__":
    main()
