"""Reproduce the paper's RL results (Table 1, Fig. 2): MAPProp against its N = 0 REINFORCE
baseline and SB3's A2C and PPO with the RL Zoo's tuned hyperparameters, at the paper's episode budgets.

Every run goes through the RL Zoo's ExperimentManager (so the zoo's env wrappers, normalisation and
schedules apply) and stops at the episode budget. Finished runs are kept in ``--results`` and skipped
when the command is run again, so it can be interrupted and resumed.

    python -m benchmarks.reproduce --tasks CartPole-v1 Acrobot-v1 --algos mapprop a2c ppo --seeds 0 1 2 3 4
    python -m benchmarks.reproduce --report   # table (markdown) and learning-curve PNGs
"""

from __future__ import annotations

import argparse
import copy
import multiprocessing as mp
import pickle
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from benchmarks.common import EpisodeBudget, EpisodeLog, host, paper_metric, write_json_atomic

ROOT = Path(__file__).resolve().parent.parent
EPISODES = {"CartPole-v1": 1000, "Acrobot-v1": 500, "LunarLander-v3": 2500, "MountainCarContinuous-v0": 500}
# continuous control beyond the paper: a budget in env steps, the final model evaluated deterministically
STEPS = {"Pendulum-v1": 1_000_000, "Swimmer-v4": 1_000_000, "Hopper-v4": 1_000_000, "HalfCheetah-v4": 1_000_000,
         "Walker2d-v4": 1_000_000}  # fmt: skip
TASKS = [*EPISODES, *STEPS]
EVAL_EPISODES = 10
EVAL_SEED_OFFSET = 10_000  # evaluation episodes start from other seeds than the training envs'
STEP_CHECKPOINT_EVERY = 100_000  # env steps between two checkpoints of a step-budget run
# MountainCarContinuous-v0's wrappers in both YAMLs (reward clipping, the reference's action map), then the
# observations rescaled to [-1, 1] from the space's bounds (a fixed map, no running statistics)
MC_RESCALED = [
    {"gymnasium.wrappers.ClipReward": {"min_reward": -5.0, "max_reward": 5.0}},
    {"gymnasium.wrappers.RescaleAction": {"min_action": -1.0, "max_action": 0.0}},
    {"gymnasium.wrappers.RescaleObservation": {"min_obs": -1.0, "max_obs": 1.0}},
]
ALGOS = {
    # name: (zoo algo, hyperparameter overrides)
    "mapprop": ("mapprop", {}),
    "mapprop_n0": ("mapprop", {"n_settle_steps": 0}),
    # MountainCarContinuous only: the paper's action handling (actions clipped to [-1, 1]) instead of
    # the YAML's reference-code map clip(2a + 1, -1, 1)
    "mapprop_identity": (
        "mapprop",
        {
            "env_wrapper": [
                {"gymnasium.wrappers.ClipReward": {"min_reward": -5.0, "max_reward": 5.0}},
            ]
        },
    ),
    # the YAML's settings with Adam's steps accumulated in float64 master weights (the reference runs in float64)
    "mapprop_f64": ("mapprop", {"policy_kwargs": "dict(optimizer_kwargs=dict(eps=1e-9, master_weights=True))"}),
    # LunarLander-v3: a longer horizon than the reference's gamma 0.98 (the zoo's A2C / PPO use 0.99 / 0.999), against
    # the runs that hover until the time limit
    "mapprop_gamma99": ("mapprop", {"gamma": 0.99}),
    # the same with the softmax temperature 4 instead of 8: the output layer barely learns (rate 4e-8), so at T 8 the
    # policy stays too random to come to rest on the pad (runs that hover until the time limit)
    "mapprop_gamma99_t4": ("mapprop", {"gamma": 0.99, "temperature": 4.0}),
    # gamma 0.995: a longer horizon still (the landing bonus from where a hovering lander is weighs more); also
    # run on Acrobot-v1 (-1 a step until the goal: the same question of horizon)
    "mapprop_gamma995": ("mapprop", {"gamma": 0.995}),
    # LunarLander-v3: the zoo's PPO horizon (0.999), the next step of 0.98 -> 0.99 -> 0.995
    "mapprop_gamma999": ("mapprop", {"gamma": 0.999}),
    # LunarLander-v3: gamma 0.995 with a lower softmax temperature. The actor's upper layers barely learn (rates
    # 4e-6 and 4e-8), so T bounds how deterministic the policy can become; a run that hovers is one whose lander
    # reaches the pad and keeps firing its engines, never coming to rest for the +100. T 4, and the paper's
    # Table 3 value T 2 (the reference code uses 8)
    "mapprop_gamma995_t4": ("mapprop", {"gamma": 0.995, "temperature": 4.0}),
    "mapprop_gamma995_t2": ("mapprop", {"gamma": 0.995, "temperature": 2.0}),
    "mapprop_gamma995_t3": ("mapprop", {"gamma": 0.995, "temperature": 3.0}),
    # the same at T 4 with the actor's variances halved: less noise in the hidden layers, the other source of the
    # policy's randomness near the pad (a hovering lander keeps firing its engines)
    "mapprop_gamma995_t4_avar_half": (
        "mapprop",
        {"gamma": 0.995, "temperature": 4.0, "actor_variances": [0.03, 0.1, 0.1]},
    ),
    # LunarLander-v3: gamma 0.995 and T 4 with the actor's output layer learning (the reference's rate for it is
    # 4e-8, so its weights stay near their initial values): 10x, 100x and 1000x that rate
    "mapprop_gamma995_t4_out10": (
        "mapprop",
        {"gamma": 0.995, "temperature": 4.0, "actor_lr_scales": [0.4, 4.0e-4, 4.0e-5]},
    ),
    "mapprop_gamma995_t4_out100": (
        "mapprop",
        {"gamma": 0.995, "temperature": 4.0, "actor_lr_scales": [0.4, 4.0e-4, 4.0e-4]},
    ),
    "mapprop_gamma995_t4_out1000": (
        "mapprop",
        {"gamma": 0.995, "temperature": 4.0, "actor_lr_scales": [0.4, 4.0e-4, 4.0e-3]},
    ),
    # the tuned entry's settings with the actor's noise held over 8 steps (noise_sample_freq)
    "mapprop_gamma995_t4_nsf8": ("mapprop", {"gamma": 0.995, "temperature": 4.0, "noise_sample_freq": 8}),
    # Acrobot-v1: the softmax temperature either side of the YAML's 4
    "mapprop_t2": ("mapprop", {"temperature": 2.0}),
    "mapprop_t6": ("mapprop", {"temperature": 6.0}),
    # Acrobot-v1: the critic's rates 4x (the best cell of the sensitivity sweep, 3 seeds)
    "mapprop_critic_x4": (
        "mapprop",
        {"critic_lr_scales": [8.0, 8.0e-3, 8.0e-4], "critic_lr_scales_end": [0.8, 8.0e-4, 8.0e-5]},
    ),
    # CartPole-v1: the best trial (11) of the local study around the YAML (tune_paper_metric --around-yaml, 300
    # episodes on seeds 100-103), values rounded to 3 digits: the CartPole entry of hyperparams/mapprop_tuned.yml,
    # run as the paper's runs are (one-step rollouts, the online mode's weights are those of any n_steps)
    "mapprop_local_cartpole_t11": ("mapprop_tuned", {"n_envs": 1, "n_steps": 1}),
    # CartPole-v1: the tuned entry with what its local studies did not vary: N (the settling steps) halved and
    # doubled, and hidden layers twice as wide
    "mapprop_tuned_n10": ("mapprop_tuned", {"n_settle_steps": 10}),
    "mapprop_tuned_n40": ("mapprop_tuned", {"n_settle_steps": 40}),
    "mapprop_tuned_wide": ("mapprop_tuned", {"policy_kwargs": "dict(net_arch=[128, 64])"}),
    # MountainCarContinuous-v0: the best trial (6) of the local study around hyperparams/mapprop_tuned.yml's entry
    # (tune_paper_metric --around-yaml --yaml mapprop_tuned, 500 episodes on seeds 100-103), rounded to 3 digits:
    # actor rates 1.96x, critic rates 3.46x, actor variances 0.74x, critic variances 1.45x, gamma 0.99, lambda 0.9
    "mapprop_local_mc_t6": (
        "mapprop_tuned",
        {
            "gamma": 0.99,
            "gae_lambda": 0.9,
            "learning_rate": 0.0196,
            "critic_lr_scales": [1.77, 1.77e-3, 1.77e-4],
            "actor_variances": [0.0221, 0.0737, 0.368],
            "critic_variances": [0.00436, 0.0145, 0.0726],
        },
    ),
    # MountainCarContinuous-v0: hyperparams/mapprop_tuned.yml's entry with a longer horizon (the goal's bonus from
    # where the car starts, over 100 steps away, weighs 0.13 at gamma 0.98, 0.37 at 0.99, 0.61 at 0.995)
    "mapprop_tuned_g99": ("mapprop_tuned", {"gamma": 0.99}),
    "mapprop_tuned_g995": ("mapprop_tuned", {"gamma": 0.995}),
    # MountainCarContinuous-v0: hyperparams/mapprop_tuned.yml's entry with the goal's bonus clipped to 10 or 20
    # instead of 5 (the reference clips every reward to +-5: the +100 at the goal counts as 5, against action
    # costs of up to 0.1 a step), and with the zoo's running reward normalisation in place of the clip. The
    # Monitor records the env's own rewards, so the metric is unchanged.
    "mapprop_tuned_goal10": (
        "mapprop_tuned",
        {"env_wrapper": [{"gymnasium.wrappers.ClipReward": {"min_reward": -5.0, "max_reward": 10.0}}, *MC_RESCALED[1:]]},
    ),
    "mapprop_tuned_goal20": (
        "mapprop_tuned",
        {"env_wrapper": [{"gymnasium.wrappers.ClipReward": {"min_reward": -5.0, "max_reward": 20.0}}, *MC_RESCALED[1:]]},
    ),
    # the same with the action costs clipped away (every reward below 0 counts as 0: the agent learns from the
    # goal's bonus alone, so keeping still earns nothing)
    "mapprop_tuned_nocost": (
        "mapprop_tuned",
        {"env_wrapper": [{"gymnasium.wrappers.ClipReward": {"min_reward": 0.0, "max_reward": 5.0}}, *MC_RESCALED[1:]]},
    ),
    # the same entry with 2 and 4 envs: more tries at once before the goal is first found
    "mapprop_tuned_2envs": ("mapprop_tuned", {"n_envs": 2}),
    "mapprop_tuned_4envs": ("mapprop_tuned", {"n_envs": 4}),
    "mapprop_tuned_3envs": ("mapprop_tuned", {"n_envs": 3}),
    # 2 envs with the goal's bonus clipped to 20 (its runs' last 100 episodes were the highest in one env)
    "mapprop_tuned_2envs_goal20": (
        "mapprop_tuned",
        {
            "n_envs": 2,
            "env_wrapper": [{"gymnasium.wrappers.ClipReward": {"min_reward": -5.0, "max_reward": 20.0}}, *MC_RESCALED[1:]],
        },
    ),
    # the same with a cost for every step (benchmarks.wrappers.StepPenalty, after the clip): the critic starts
    # optimistic, and keeping still is not free
    "mapprop_tuned_pen01": (
        "mapprop_tuned",
        {"env_wrapper": [*MC_RESCALED, {"benchmarks.wrappers.StepPenalty": {"penalty": 0.1}}]},
    ),
    "mapprop_tuned_pen05": (
        "mapprop_tuned",
        {"env_wrapper": [*MC_RESCALED, {"benchmarks.wrappers.StepPenalty": {"penalty": 0.5}}]},
    ),
    # probes of the first episodes (benchmarks/mc_discovery.py): the entry with learning all but off, with the
    # actor's output variance 1 and 2 instead of 0.5, and with every rate 4x
    "mapprop_tuned_frozen": ("mapprop_tuned", {"learning_rate": 1.0e-12}),
    "mapprop_tuned_var1": ("mapprop_tuned", {"actor_variances": [0.03, 0.1, 1.0]}),
    "mapprop_tuned_var2": ("mapprop_tuned", {"actor_variances": [0.03, 0.1, 2.0]}),
    "mapprop_tuned_lr4": ("mapprop_tuned", {"learning_rate": 4.0e-2}),
    # the actor's sampling noise held over 8, 16 and 32 steps (noise_sample_freq; gSDE's sde_sample_freq plays the
    # same part for the zoo's A2C and PPO here)
    "mapprop_tuned_nsf1": ("mapprop_tuned", {"noise_sample_freq": 1}),
    "mapprop_tuned_nsf4": ("mapprop_tuned", {"noise_sample_freq": 4}),
    "mapprop_tuned_nsf8": ("mapprop_tuned", {"noise_sample_freq": 8}),
    "mapprop_tuned_nsf16": ("mapprop_tuned", {"noise_sample_freq": 16}),
    "mapprop_tuned_nsf32": ("mapprop_tuned", {"noise_sample_freq": 32}),
    "mapprop_tuned_normrew": (
        "mapprop_tuned",
        {"env_wrapper": MC_RESCALED[1:], "normalize": "dict(norm_obs=False, norm_reward=True)"},
    ),
    # asynchronous MAP propagation (Algorithm 3) with hyperparams/mapprop_async.yml (the paper's Table 4)
    "mapprop_async": ("mapprop_async", {}),
    # the same with the random schedule (each hidden layer updates at a tick with probability 0.5)
    "mapprop_async_random": ("mapprop_async", {"async_schedule": "random"}),
    # CartPole-v1 only: every rate annealed to a tenth as the paper's text says (the YAML anneals the
    # actor's output layer to 1/100, the reference code's end value); with the random schedule; and with
    # the critic's output variance of the synchronous settings (0.1; Table 4 has 0.5)
    "mapprop_async_tenth": ("mapprop_async", {"actor_lr_scales_end": [0.1, 1.0e-4, 1.0e-5]}),
    "mapprop_async_random_tenth": (
        "mapprop_async",
        {"async_schedule": "random", "actor_lr_scales_end": [0.1, 1.0e-4, 1.0e-5]},
    ),
    "mapprop_async_cvar": (
        "mapprop_async",
        {"critic_variances": [0.03, 0.1, 0.1], "actor_lr_scales_end": [0.1, 1.0e-4, 1.0e-5]},
    ),
    # LunarLander-v3: the reference code's temperature for this task (8; Table 3 and 4 print 2), with
    # which the synchronous mode runs (hyperparams/mapprop.yml), and Table 4's lambda
    "mapprop_async_table4lam_t8": ("mapprop_async", {"temperature": 8.0, "gae_lambda": 0.997}),
    # Table 4's lambda, 0.997 per tick (the YAML's is 0.999239: per env step of 2 N' = 40 updates the traces
    # then decay as the synchronous mode's do, 0.97; 0.997 gives 0.887)
    "mapprop_async_table4lam": ("mapprop_async", {"gae_lambda": 0.997}),
    # CartPole-v1 and Acrobot-v1 with LunarLander's marked lambda (0.999239 per tick: 0.97 per env step, the
    # synchronous mode's credit horizon; their YAML entries keep Table 4's 0.997)
    "mapprop_async_steplam": ("mapprop_async", {"gae_lambda": 0.999239}),
    # MountainCarContinuous-v0: Table 4's output variance for the actor (1; the YAML has Table 3's 0.5)
    "mapprop_async_table4var": ("mapprop_async", {"actor_variances": [0.06, 0.2, 1.0]}),
    # observations normalised by the zoo's VecNormalize (MountainCar's velocity is within +-0.07)
    "mapprop_norm": ("mapprop", {"normalize": "dict(norm_obs=True, norm_reward=False)"}),
    "mapprop_async_table4var_norm": (
        "mapprop_async",
        {"normalize": "dict(norm_obs=True, norm_reward=False)", "actor_variances": [0.06, 0.2, 1.0]},
    ),
    # MountainCarContinuous-v0: the observations rescaled to [-1, 1] from the space's bounds (a fixed map,
    # no running statistics), after the YAML's reward clipping and action map
    "mapprop_rescale": ("mapprop", {"env_wrapper": MC_RESCALED}),
    # the same in the asynchronous mode (hyperparams/mapprop_async.yml's wrappers are the same), with the YAML's
    # output variance and with Table 4's
    "mapprop_async_rescale": ("mapprop_async", {"env_wrapper": MC_RESCALED}),
    "mapprop_async_table4var_rescale": ("mapprop_async", {"env_wrapper": MC_RESCALED, "actor_variances": [0.06, 0.2, 1.0]}),
    # the same for a task whose YAML entry has no wrappers (Acrobot-v1, LunarLander-v3)
    "mapprop_obs_rescale": (
        "mapprop",
        {"env_wrapper": [{"gymnasium.wrappers.RescaleObservation": {"min_obs": -1.0, "max_obs": 1.0}}]},
    ),
    # the YAML's env counts on CartPole (4) and Acrobot (2), which solve these fastest in seconds
    "mapprop_4envs": ("mapprop", {"n_envs": 4}),
    "mapprop_2envs": ("mapprop", {"n_envs": 2}),
    # MountainCarContinuous-v0: the best of 30 trials of MAPProp's own sampler (60k steps per trial,
    # stochastic evaluation, study mapprop-mc-60k-stochastic in benchmarks/results/tuning/mc/optuna.db)
    "mapprop_tuned_mc": (
        "mapprop",
        {
            "n_envs": 4,
            "n_settle_steps": 10,
            "gamma": 0.995,
            "gae_lambda": 0.95,
            "learning_rate": 0.00714,
            "actor_variances": [0.0186, 0.0810, 0.0810],
            "critic_variances": [0.0820, 0.238, 0.238],
            "actor_lr_scales": [1.0, 1.26e-4, 1.59e-8],
            "critic_lr_scales": [1.55, 1.95e-4, 2.46e-8],
        },
    ),
    # the best trials of MAPProp's sampler (stochastic evaluation; benchmarks/results/tuning/*/optuna.db),
    # over the YAML's entry (its lr_scales_end and lr_anneal_steps stay): Acrobot trial 20 of 30 (40k steps
    # per trial), CartPole trials 0 and 9 of 30 (60k steps per trial; the two first of the ties at 500)
    "mapprop_tuned_acrobot": (
        "mapprop",
        {
            "n_envs": 2,
            "n_steps": 8,
            "n_settle_steps": 40,
            "temperature": 0.996,
            "gae_lambda": 0.9,
            "gamma": 0.99,
            "learning_rate": 0.00551,
            "actor_variances": [0.0044, 0.0436, 0.0436],
            "critic_variances": [0.00276, 0.0195, 0.0195],
            "actor_lr_scales": [1.0, 0.0381, 0.00145],
            "critic_lr_scales": [0.943, 0.036, 0.00137],
        },
    ),
    "mapprop_tuned_cartpole_t0": (
        "mapprop",
        {
            "n_envs": 1,
            "n_steps": 2,
            "n_settle_steps": 5,
            "temperature": 0.919,
            "gae_lambda": 0.8,
            "gamma": 0.98,
            "learning_rate": 0.0253,
            "actor_variances": [0.124, 0.125, 0.125],
            "critic_variances": [0.002, 0.00937, 0.00937],
            "actor_lr_scales": [1.0, 0.000257, 6.61e-08],
            "critic_lr_scales": [1.65, 0.000425, 1.09e-07],
        },
    ),
    "mapprop_tuned_cartpole_t9": (
        "mapprop",
        {
            "n_envs": 2,
            "n_steps": 8,
            "n_settle_steps": 10,
            "temperature": 1.46,
            "gae_lambda": 0.97,
            "gamma": 0.98,
            "learning_rate": 0.00502,
            "actor_variances": [0.00427, 0.0322, 0.0322],
            "critic_variances": [0.012, 0.0642, 0.0642],
            "actor_lr_scales": [1.0, 0.000374, 1.4e-07],
            "critic_lr_scales": [2.17, 0.000811, 3.03e-07],
        },
    ),
    # Acrobot-v1: the best of 20 trials of benchmarks/tune_paper_metric.py (the paper's metric on seeds 100
    # and 101; study mapprop-Acrobot-v1-paper-metric-2, whose first trial was the YAML: -107.58 there)
    "mapprop_tuned_acrobot_pm": (
        "mapprop",
        {
            "n_settle_steps": 20,
            "temperature": 2.99,
            "gae_lambda": 0.97,
            "gamma": 0.995,
            "learning_rate": 0.016,
            "actor_variances": [0.0957, 0.324, 0.324],
            "critic_variances": [0.0776, 0.331, 0.331],
            "actor_lr_scales": [1.0, 0.00762, 0.000643],
            "critic_lr_scales": [1.36, 0.0103, 0.000873],
        },
    ),
    # MountainCarContinuous-v0, observations rescaled: trial 5 of benchmarks/tune_paper_metric.py's study
    # mapprop-mc-rescale (seeds 100-102: 89.31), values rounded to 3 digits
    "mapprop_tuned_mc_rescale": (
        "mapprop",
        {
            "env_wrapper": MC_RESCALED,
            "n_settle_steps": 20,
            "gae_lambda": 0.99,
            "gamma": 0.995,
            "learning_rate": 0.00931,
            "actor_variances": [0.273, 0.481, 1.51],
            "critic_variances": [0.0185, 0.0562, 0.0562],
            "actor_lr_scales": [1.0, 0.000165, 4.27e-05],
            "critic_lr_scales": [1.18, 0.000195, 5.06e-05],
        },
    ),
    # the same study's three best trials after 31 trials (24, 16, 19: 89.67, 89.57, 89.45 on seeds 100-102),
    # values rounded to 3 digits (temperature and n_steps left out: a Gaussian head has no temperature, and the
    # online mode's n_steps does not change its updates)
    "mapprop_tuned_mc_t24": (
        "mapprop",
        {
            "env_wrapper": MC_RESCALED,
            "n_settle_steps": 20,
            "gae_lambda": 0.99,
            "gamma": 0.995,
            "learning_rate": 0.00702,
            "actor_variances": [0.0736, 0.1, 1.11],
            "critic_variances": [0.0128, 0.0268, 0.0268],
            "actor_lr_scales": [1.0, 0.000154, 2.57e-05],
            "critic_lr_scales": [0.722, 0.000111, 1.85e-05],
        },
    ),
    "mapprop_tuned_mc_t16": (
        "mapprop",
        {
            "env_wrapper": MC_RESCALED,
            "n_settle_steps": 20,
            "gae_lambda": 0.99,
            "gamma": 0.995,
            "learning_rate": 0.00575,
            "actor_variances": [0.143, 0.203, 0.851],
            "critic_variances": [0.00809, 0.0128, 0.0128],
            "actor_lr_scales": [1.0, 0.000237, 2.08e-05],
            "critic_lr_scales": [1.23, 0.000293, 2.56e-05],
        },
    ),
    "mapprop_tuned_mc_t19": (
        "mapprop",
        {
            "env_wrapper": MC_RESCALED,
            "n_settle_steps": 20,
            "gae_lambda": 0.9,
            "gamma": 0.995,
            "learning_rate": 0.0186,
            "actor_variances": [0.235, 0.292, 1.17],
            "critic_variances": [0.0041, 0.00638, 0.00638],
            "actor_lr_scales": [1.0, 0.000137, 6.67e-06],
            "critic_lr_scales": [1.26, 0.000172, 8.38e-06],
        },
    ),
    # hyperparams/mapprop_tuned.yml: settings found here to beat the paper's
    "mapprop_tuned": ("mapprop_tuned", {}),
    "a2c": ("a2c", {}),
    "ppo": ("ppo", {}),
    "ars": ("ars", {}),
}
# MountainCarContinuous-v0's variants of hyperparams/mapprop_tuned.yml's entry, run before the entry held the actor's
# noise over 16 steps: they keep the fresh noise of every step they were run with (mapprop_tuned_nsf1 is that entry)
MC_FRESH_NOISE = [
    "mapprop_local_mc_t6", "mapprop_tuned_g99", "mapprop_tuned_g995", "mapprop_tuned_goal10", "mapprop_tuned_goal20",
    "mapprop_tuned_nocost", "mapprop_tuned_normrew", "mapprop_tuned_2envs", "mapprop_tuned_3envs",
    "mapprop_tuned_4envs", "mapprop_tuned_2envs_goal20", "mapprop_tuned_pen01", "mapprop_tuned_pen05",
    "mapprop_tuned_frozen", "mapprop_tuned_var1", "mapprop_tuned_var2", "mapprop_tuned_lr4",
]  # fmt: skip
for _name in MC_FRESH_NOISE:
    ALGOS[_name][1].setdefault("noise_sample_freq", 1)
DEFAULT_RESULTS = ROOT / "benchmarks" / "results"


def result_path(results: Path, task: str, algo: str, seed: int) -> Path:
    return results / task / f"{algo}_seed{seed}.json"


def run_one(task: str, algo: str, seed: int, results: str, episodes: int | None = None) -> str:
    """Train one run to its episode budget and write its result file; returns a line about the run.

    A single-env run without observation normalisation (every MAPProp run) also keeps a model
    checkpoint every 100 episodes and, when started again after being cut short, goes on from it.
    """
    if task in STEPS:
        return run_steps(task, algo, seed, results, steps=episodes)
    import torch as th

    from sb3_mapprop.zoo import register

    th.set_num_threads(1)
    register()
    import rl_zoo3.train

    zoo_algo, overrides = ALGOS[algo]
    path = result_path(Path(results), task, algo, seed)
    state = load_checkpoint(path)

    def save(budget: EpisodeBudget, steps: int | None = None) -> None:
        # partial results every 100 episodes, so a run cut short still tells how far it got
        write_json_atomic(
            path,
            dict(task=task, algo=algo, seed=seed, budget=budget.n_episodes, returns=budget.returns, lengths=budget.lengths,
                 steps=int(steps if steps is not None else sum(budget.lengths)), wall_s=time.time() - start,
                 complete=len(budget.returns) >= budget.n_episodes, resumed_at=resumed_at, host=host()),
        )  # fmt: skip

    def checkpoint(budget: EpisodeBudget) -> None:
        if model.n_envs == 1 and model.get_vec_normalize_env() is None:
            save_checkpoint(model, budget, path, time.time() - start, resumed_at)

    resumed_at = [] if state is None else [*state.get("resumed_at", []), len(state["returns"])]
    budget = EpisodeBudget(
        episodes or EPISODES[task], on_progress=save, every=CHECKPOINT_EVERY, on_checkpoint=checkpoint,
        returns=None if state is None else state["returns"], lengths=None if state is None else state["lengths"],
    )  # fmt: skip
    max_steps = gym.spec(task).max_episode_steps or 1000
    with tempfile.TemporaryDirectory() as log_folder:
        args = argparse.Namespace(algo=zoo_algo, env=task, seed=seed)
        config = str(ROOT / "hyperparams" / f"{zoo_algo}.yml") if zoo_algo.startswith("mapprop") else None
        # the paper's single env (the YAML runs more on CartPole and Acrobot, faster in seconds), in rollouts of
        # one step: the checkpoint (taken at a rollout start) is then at the episode's end; the online mode's
        # weights are those of any n_steps (the YAML's 64)
        hyperparams = {"n_envs": 1, "n_steps": 1, **overrides} if zoo_algo == "mapprop" else dict(overrides)
        manager = rl_zoo3.train.ExperimentManager(
            args, zoo_algo, task, log_folder, n_timesteps=0, eval_freq=-1, seed=seed, verbose=0, device="cpu",
            config=config, hyperparams=hyperparams, log_interval=-2,
        )  # fmt: skip
        model, _ = manager.setup_experiment()
        if state is not None:
            model.set_parameters(th.load(path.parent / CHECKPOINTS / state["model"]), exact_match=True, device="cpu")
            model.num_timesteps = state["num_timesteps"]
            # fresh noise and fresh episodes, not a replay of the first ones
            model.set_random_seed(seed + 1000 * len(state["returns"]))
        # The budget is in episodes. The zoo's schedules (lin_...) keep the horizon they were tuned for,
        # the zoo's n_timesteps; past it they stay at their final value while the run goes on to the budget.
        horizon = manager.n_timesteps
        model._update_current_progress_remaining = lambda num, total: setattr(  # type: ignore[method-assign]
            model, "_current_progress_remaining", max(0.0, 1.0 - num / horizon)
        )
        manager.n_timesteps = max(manager.n_timesteps, budget.n_episodes * max_steps)
        manager.callbacks.append(budget)
        start = time.time() - (0.0 if state is None else state["wall_s"])
        try:
            # not manager.learn: a resumed run must keep its step count (learning-rate annealing)
            model.learn(manager.n_timesteps, callback=manager.callbacks, log_interval=None, reset_num_timesteps=state is None)
        finally:
            model.env.close()  # type: ignore[union-attr]
    save(budget, model.num_timesteps)
    if len(budget.returns) >= budget.n_episodes:
        remove_checkpoint(path)
    return run_summary(path)


def run_steps(task: str, algo: str, seed: int, results: str, steps: int | None = None) -> str:
    """Train one run to its budget in env steps, evaluate the final model and write its result file.

    Every run keeps a checkpoint (weights, optimizer state, normalisation statistics) every
    ``STEP_CHECKPOINT_EVERY`` steps and, when started again after being cut short, goes on from it
    with fresh episodes.
    """
    import torch as th

    th.set_num_threads(1)
    zoo_algo, overrides = ALGOS[algo]
    if zoo_algo.startswith("mapprop"):
        from sb3_mapprop.zoo import register

        register()
    import rl_zoo3.train
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecNormalize

    budget = steps or STEPS[task]
    path = result_path(Path(results), task, algo, seed)
    state = load_checkpoint(path)
    resumed_at = [] if state is None else [*state.get("resumed_at", []), state["num_timesteps"]]

    def checkpoint(log: EpisodeLog) -> None:
        save_checkpoint(model, log, path, time.time() - start, resumed_at, norm=model.get_vec_normalize_env())
        write_json_atomic(path, record(log, complete=False))

    def record(log: EpisodeLog, complete: bool, **extra: Any) -> dict[str, Any]:
        return dict(task=task, algo=algo, seed=seed, budget_steps=budget, steps=int(model.num_timesteps), returns=log.returns,
                    lengths=log.lengths, wall_s=time.time() - start, complete=complete, resumed_at=resumed_at, host=host(),
                    **extra)  # fmt: skip

    log = EpisodeLog(checkpoint, every=STEP_CHECKPOINT_EVERY, returns=None if state is None else state["returns"],
                     lengths=None if state is None else state["lengths"])  # fmt: skip
    with tempfile.TemporaryDirectory() as log_folder:
        args = argparse.Namespace(algo=zoo_algo, env=task, seed=seed)
        config = str(ROOT / "hyperparams" / f"{zoo_algo}.yml") if zoo_algo.startswith("mapprop") else None
        # n_timesteps: the zoo's schedules span the budget
        manager = rl_zoo3.train.ExperimentManager(
            args, zoo_algo, task, log_folder, n_timesteps=budget, eval_freq=-1, seed=seed, verbose=0, device="cpu",
            config=config, hyperparams=dict(overrides), log_interval=-2,
        )  # fmt: skip
        model, _ = manager.setup_experiment()
        if state is not None:
            model.set_parameters(th.load(path.parent / CHECKPOINTS / state["model"]), exact_match=True, device="cpu")
            if hasattr(model, "weights"):  # ARS steps from its own copy of the policy's weights
                model.weights = th.nn.utils.parameters_to_vector(model.policy.parameters()).detach()
            norm = model.get_vec_normalize_env()
            if norm is not None:
                with open(path.parent / CHECKPOINTS / state["norm"], "rb") as f:
                    norm.obs_rms, norm.ret_rms = pickle.load(f)
            model.num_timesteps = state["num_timesteps"]
            model.set_random_seed(seed + 1000 * len(resumed_at))  # fresh noise and episodes, not a replay
        model._update_current_progress_remaining = lambda num, total: setattr(  # type: ignore[method-assign]
            model, "_current_progress_remaining", max(0.0, 1.0 - num / budget)
        )
        manager.callbacks.append(log)
        start = time.time() - (0.0 if state is None else state["wall_s"])
        try:
            # not manager.learn: a resumed run keeps its step count (the schedules)
            model.learn(budget - model.num_timesteps, callback=manager.callbacks, log_interval=None,
                        reset_num_timesteps=state is None)  # fmt: skip
            train_wall_s = time.time() - start
            # the final model, deterministic, the training envs' normalisation statistics frozen
            manager.seed = seed + EVAL_SEED_OFFSET
            eval_env = manager.create_envs(1, eval_env=True, no_log=True)
            norm = model.get_vec_normalize_env()
            if norm is not None:
                assert isinstance(eval_env, VecNormalize), "the eval env has no normalisation to take the statistics"
                eval_env.obs_rms, eval_env.ret_rms = copy.deepcopy((norm.obs_rms, norm.ret_rms))
                eval_env.training, eval_env.norm_reward = False, False
            eval_start = time.time()
            eval_returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=EVAL_EPISODES, deterministic=True,
                                              return_episode_rewards=True)  # fmt: skip
            eval_env.close()
        finally:
            model.env.close()  # type: ignore[union-attr]
    result = record(log, complete=True, final_eval=float(np.mean(eval_returns)), final_eval_std=float(np.std(eval_returns)),
                    final_eval_returns=[float(r) for r in eval_returns], eval_wall_s=time.time() - eval_start)  # fmt: skip
    result["wall_s"] = train_wall_s
    write_json_atomic(path, result)
    remove_checkpoint(path)
    return run_summary(path)


def run_summary(path: Path) -> str:
    """One run's paper metric (the mean of all its episode returns), final-100 mean, steps and wall time."""
    import json

    r = json.loads(path.read_text())
    if "budget_steps" in r:
        return (
            f"{r['task']} {r['algo']} seed {r['seed']}: final eval {r.get('final_eval', float('nan')):.2f}, "
            f"{len(r['returns'])} training episodes (last 100: {np.mean(r['returns'][-100:]):.2f}), {r['steps']} env steps, "
            f"{r['wall_s']:.0f} s ({r['steps'] / max(r['wall_s'], 1e-9):.0f} steps/s) -> {path}"
        )
    state = "" if r["complete"] else f" (cut short: {len(r['returns'])} of {r['budget']} episodes)"
    return (
        f"{r['task']} {r['algo']} seed {r['seed']}: mean return {np.mean(r['returns']):.2f}, "
        f"final-100 mean {np.mean(r['returns'][-100:]):.2f}, {r['steps']} env steps, {r['wall_s']:.0f} s{state} -> {path}"
    )


CHECKPOINTS = "checkpoints"
CHECKPOINT_EVERY = 100  # episodes between two partial results (and checkpoints)


def _checkpoint_meta(path: Path) -> Path:
    return path.parent / CHECKPOINTS / f"{path.stem}.json"


def save_checkpoint(
    model: Any, budget: EpisodeBudget | EpisodeLog, path: Path, wall_s: float, resumed_at: list[int], norm: Any = None
) -> None:
    """Save the model's parameters (weights and optimizer state) and the episodes run so far, both atomically.

    The metadata file names the model file it goes with, so a crash between the two writes leaves the
    previous, consistent pair. Taken at an episode boundary with one env, where the eligibility
    traces are empty, so a resumed run loses nothing but the random streams.
    """
    import torch as th

    folder = path.parent / CHECKPOINTS
    folder.mkdir(parents=True, exist_ok=True)
    tag = f"ep{len(budget.returns)}" if isinstance(budget, EpisodeBudget) else f"t{model.num_timesteps}"
    name = f"{path.stem}_{tag}.pt"
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
    with open(fd, "wb") as f:
        # the parameters only: the model object holds its envs (open Monitor files), which do not pickle
        th.save(model.get_parameters(), f)
    Path(tmp).replace(folder / name)
    meta = dict(model=name, returns=budget.returns, lengths=budget.lengths, num_timesteps=int(model.num_timesteps),
                wall_s=wall_s, resumed_at=resumed_at)  # fmt: skip
    if norm is not None:
        meta["norm"] = f"{path.stem}_{tag}_norm.pkl"
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        with open(fd, "wb") as f:
            pickle.dump((norm.obs_rms, norm.ret_rms), f)
        Path(tmp).replace(folder / meta["norm"])
    old = load_checkpoint(path)
    write_json_atomic(_checkpoint_meta(path), meta)
    if old is not None:
        for key in ("model", "norm"):
            if key in old and old[key] != meta.get(key):
                (folder / old[key]).unlink(missing_ok=True)


def load_checkpoint(path: Path) -> dict[str, Any] | None:
    """The checkpoint of an unfinished run, or None."""
    import json

    meta = _checkpoint_meta(path)
    if not meta.exists():
        return None
    state = json.loads(meta.read_text())
    return state if (meta.parent / state["model"]).exists() else None


def remove_checkpoint(path: Path) -> None:
    state = load_checkpoint(path)
    if state is not None:
        for key in ("model", "norm"):
            if key in state:
                (path.parent / CHECKPOINTS / state[key]).unlink(missing_ok=True)
    _checkpoint_meta(path).unlink(missing_ok=True)


def is_complete(path: Path) -> bool:
    """A finished run's file; partial files (a run cut short) are redone."""
    import json

    return path.exists() and json.loads(path.read_text()).get("complete", False)


def _run_star(job: tuple) -> str:
    try:
        return run_one(*job)
    except Exception as e:  # one failed run must not stop the others
        return f"FAILED {job}: {type(e).__name__}: {e}"


def load_results(results: Path) -> dict[tuple[str, str], list[dict[str, Any]]]:
    import json

    table: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for path in sorted(p for task in EPISODES for p in (results / task).glob("*.json")):
        data = json.loads(path.read_text())
        table.setdefault((data["task"], data["algo"]), []).append(data)
    return table


def report(results: Path, figures: Path) -> str:
    """Markdown table of the paper's metric per task and algorithm, and one learning-curve PNG per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = load_results(results)
    lines = [
        "| task | algorithm | runs | mean return over all episodes, mean (std) | per run (seed order) | final-100 mean "
        "| env steps per run | wall s per run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    figures.mkdir(parents=True, exist_ok=True)
    partial: list[str] = []
    for task in EPISODES:
        fig, ax = plt.subplots(figsize=(6, 4))
        plotted = False
        for algo in ALGOS:
            runs = complete_runs(table, task, algo)
            partial.extend(
                f"{task} {algo} seed {r['seed']}: {len(r['returns'])} of {r.get('budget', EPISODES[task])} episodes, "
                f"mean return {np.mean(r['returns']):.2f}, last 100 {np.mean(r['returns'][-100:]):.2f}, {r['steps']} steps"
                for r in table.get((task, algo), [])
                if not r["complete"] and r["returns"]
            )
            if not runs:
                continue
            mean, std = paper_metric([r["returns"] for r in runs])
            final = np.mean([np.mean(r["returns"][-100:]) for r in runs])
            per_run = ", ".join(f"{np.mean(r['returns']):.1f}" for r in runs)
            lines.append(
                f"| {task} | {algo} | {len(runs)} | {mean:.2f} ({std:.2f}) | {per_run} | {final:.2f} | "
                f"{np.mean([r['steps'] for r in runs]):.0f} | {np.mean([r['wall_s'] for r in runs]):.0f} |"
            )
            n = min(len(r["returns"]) for r in runs)
            curves = np.array([running_mean(r["returns"][:n], 100) for r in runs])
            x = np.arange(1, n + 1)
            ax.plot(x, curves.mean(0), label=f"{algo} ({len(runs)} runs)")
            ax.fill_between(x, curves.mean(0) - curves.std(0), curves.mean(0) + curves.std(0), alpha=0.2)
            plotted = True
        if plotted:
            ax.set_xlabel("episode")
            ax.set_ylabel("return, running mean of last 100 episodes")
            ax.set_title(task)
            ax.legend()
            fig.tight_layout()
            fig.savefig(figures / f"rl_{task}.png", dpi=100)
        plt.close(fig)
    lines += goal_table(table)
    lines += time_limit_table(table)
    if partial:
        lines += ["", "Runs cut short (not in the table):", *[f"* {p}" for p in partial]]
    return "\n".join(lines)


def first_goal_episode(lengths: list[int], max_steps: int) -> int | None:
    """The number (from 1) of a run's first episode that ended before the time limit, None if none did."""
    return next((i + 1 for i, n in enumerate(lengths) if n < max_steps), None)


def goal_table(table: dict[tuple[str, str], list[dict[str, Any]]], task: str = "MountainCarContinuous-v0") -> list[str]:
    """MountainCarContinuous: which runs reached the goal (an episode ending before the time limit), and when."""
    max_steps = gym.spec(task).max_episode_steps
    lines = ["", f"{task}: episodes that reached the goal (ended before {max_steps} steps)", "",
             "| algorithm | runs that reached it | first episode at the goal, per run | share of episodes at the goal |",
             "|---|---|---|---|"]  # fmt: skip
    rows = []
    for algo in ALGOS:
        runs = complete_runs(table, task, algo)
        if not runs:
            continue
        firsts = [first_goal_episode(r["lengths"], max_steps) for r in runs]
        share = np.mean([np.mean(np.array(r["lengths"]) < max_steps) for r in runs])
        rows.append(
            f"| {algo} | {sum(f is not None for f in firsts)} of {len(runs)} | "
            f"{', '.join('never' if f is None else str(f) for f in firsts)} | {share:.0%} |"
        )
    return lines + rows if rows else []


def time_limit_table(
    table: dict[tuple[str, str], list[dict[str, Any]]], task: str = "LunarLander-v3", last: int = 1000
) -> list[str]:
    """LunarLander: how many of each run's last ``last`` episodes ran into the time limit (a lander that
    hovers or keeps firing on the ground instead of coming to rest)."""
    max_steps = gym.spec(task).max_episode_steps
    lines = ["", f"{task}: share of the last {last} episodes that ran to the time limit ({max_steps} steps)", "",
             "| algorithm | per run (seed order) | mean |", "|---|---|---|"]  # fmt: skip
    rows = []
    for algo in ALGOS:
        runs = complete_runs(table, task, algo)
        if runs:
            shares = [float(np.mean(np.array(r["lengths"][-last:]) >= max_steps)) for r in runs]
            rows.append(f"| {algo} | {', '.join(f'{s:.0%}' for s in shares)} | {np.mean(shares):.0%} |")
    return lines + rows if rows else []


def complete_runs(table: dict[tuple[str, str], list[dict[str, Any]]], task: str, algo: str) -> list[dict[str, Any]]:
    """The finished runs of one task and algorithm, in seed order."""
    return sorted((r for r in table.get((task, algo), []) if r["complete"]), key=lambda r: r["seed"])


def running_mean(values: list[float], window: int) -> np.ndarray:
    """Mean of the last ``window`` values at each episode (fewer at the start)."""
    cumsum = np.cumsum(np.insert(np.asarray(values, dtype=np.float64), 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(0, idx - window)
    return (cumsum[idx] - cumsum[lo]) / (idx - lo)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(EPISODES), choices=TASKS)
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=None, help="override the paper's budget (smoke tests)")
    parser.add_argument("--steps", type=int, default=None, help="override the step budget of the continuous-control tasks")
    parser.add_argument("--results", type=Path, default=DEFAULT_RESULTS)
    parser.add_argument("--report", action="store_true", help="print the table and write the plots, run nothing")
    parser.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures")
    args = parser.parse_args()
    if args.report:
        print(report(args.results, args.figures))
        return
    jobs = [
        (task, algo, seed, str(args.results), args.steps if task in STEPS else args.episodes)
        for task in args.tasks
        for seed in args.seeds
        for algo in args.algos
        if not is_complete(result_path(args.results, task, algo, seed))
    ]
    print(f"{len(jobs)} runs to do", flush=True)
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        for line in pool.imap_unordered(_run_star, jobs):
            print(line, flush=True)


if __name__ == "__main__":
    main()
