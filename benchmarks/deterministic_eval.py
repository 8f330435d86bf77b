"""What ``predict(deterministic=True)`` (means propagated, output mode) is worth against sampling.

Trains MAPProp with the CartPole-v1 settings of hyperparams/mapprop.yml for a few hundred episodes,
then evaluates the same model both ways with SB3's evaluate_policy.

    python -m benchmarks.deterministic_eval --episodes 150 --eval-episodes 50 --seeds 0 1
"""

from __future__ import annotations

import argparse
import json

import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from benchmarks.common import EpisodeBudget, mapprop_kwargs
from sb3_mapprop import MAPProp


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--episodes", type=int, default=150)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    args = parser.parse_args()
    th.set_num_threads(1)
    params = mapprop_kwargs(args.env)
    for seed in args.seeds:
        model = MAPProp("MlpPolicy", make_vec_env(args.env, n_envs=1, seed=seed), seed=seed, **params)
        model.learn(10**8, callback=EpisodeBudget(args.episodes))
        row = {"seed": seed, "train_episodes": args.episodes, "steps": model.num_timesteps}
        for deterministic in (True, False):
            env = make_vec_env(args.env, n_envs=1, seed=10_000 + seed)
            mean, std = evaluate_policy(model, env, n_eval_episodes=args.eval_episodes, deterministic=deterministic)
            row["deterministic" if deterministic else "stochastic"] = [round(mean, 2), round(std, 2)]
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
