# Asynchronous MAP propagation (AsyncMAPProp, Algorithm 3), RL-Zoo format: the paper's Table 4.
# gamma 0.98, N' 20 ticks per phase, no batching (n_envs 1, n_steps 1), lambda 0.997 (the traces decay
# by lambda at every unit update, 2 N' times per env step, and by gamma once per env step: AsyncMAPProp's
# default async_trace_discount), the appendix's trace constants (async_beta 0.7, async_alpha 1e3,
# async_eps 1e-5: AsyncMAPProp's defaults). Per-layer rates are learning_rate * *_lr_scales; the paper anneals
# them linearly to a tenth over 50k (CartPole) and 100k (Acrobot) steps and not on LunarLander and
# MountainCar. Hidden layers [64, 32] (the default). Select with `--algo mapprop_async`.
# n_timesteps is an upper bound; benchmarks/reproduce.py stops at the paper's episode budgets.
# Marked changes from Table 4 (better settings, each with its measurement): CartPole's output-layer anneal,
# LunarLander's lambda, MountainCar's output variance.

CartPole-v1:
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  n_envs: 1
  n_steps: 1
  gamma: 0.98
  gae_lambda: 0.997
  n_settle_steps: 20
  temperature: 2.0
  actor_variances: [0.03, 0.1, 0.1]
  critic_variances: [0.03, 0.1, 0.5]
  learning_rate: !!float 1e-2
  actor_lr_scales: [1.0, 1.0e-3, 1.0e-4]
  # Better setting, marked: the actor's output layer anneals to 1/100 (the reference code's CartPole end
  # value), not to the tenth the paper's text gives every layer. With a tenth, 2 of 5 runs learned to 500
  # and then collapsed to about 140 after episode 600 (docs/reproduction.md: mapprop_async_tenth, 376.70
  # over 5 seeds); with 1/100 none did (mapprop_async, 421.53).
  actor_lr_scales_end: [0.1, 1.0e-4, 1.0e-6]
  critic_lr_scales: [2.0, 2.0e-3, 2.0e-4]
  critic_lr_scales_end: [0.2, 2.0e-4, 2.0e-5]
  lr_anneal_steps: 50000

Acrobot-v1:
  n_timesteps: !!float 2.5e5
  policy: 'MlpPolicy'
  n_envs: 1
  n_steps: 1
  gamma: 0.98
  gae_lambda: 0.997
  n_settle_steps: 20
  temperature: 1.0
  actor_variances: [0.03, 0.1, 0.1]
  critic_variances: [0.03, 0.1, 0.5]
  learning_rate: !!float 1e-2
  actor_lr_scales: [0.4, 4.0e-4, 4.0e-5]
  actor_lr_scales_end: [0.04, 4.0e-5, 4.0e-6]
  critic_lr_scales: [2.0, 2.0e-3, 2.0e-4]
  critic_lr_scales_end: [0.2, 2.0e-4, 2.0e-5]
  lr_anneal_steps: 100000

LunarLander-v3:
  n_timesteps: !!float 2.5e6
  policy: 'MlpPolicy'
  n_envs: 1
  n_steps: 1
  gamma: 0.98
  # Better setting, marked: lambda per tick such that the traces decay per env step (2 N' = 40 updates)
  # as the synchronous mode's do, 0.999239^40 = 0.97 (Table 4's 0.997 per tick gives 0.887 per step).
  # 10 seeds: 85.22 (docs/reproduction.md: mapprop_async); seeds 0-4: 76.27 against -13.79 with 0.997
  # (mapprop_async_table4lam).
  gae_lambda: 0.999239
  n_settle_steps: 20
  temperature: 2.0
  actor_variances: [0.06, 0.2, 0.2]
  critic_variances: [0.003, 0.01, 0.05]
  learning_rate: !!float 1e-2
  actor_lr_scales: [0.1, 1.0e-4, 1.0e-5]
  critic_lr_scales: [1.0, 1.0e-3, 1.0e-4]

MountainCarContinuous-v0:
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  n_envs: 1
  n_steps: 1
  gamma: 0.98
  gae_lambda: 0.997
  n_settle_steps: 20
  # Better setting, marked: the actor's output variance 0.5 (Table 3's, the synchronous settings), not
  # Table 4's 1. With 1, two runs of ten reached the goal early and then seldom for hundreds of episodes:
  # 31.53 over 10 seeds against 48.87 with 0.5 (docs/reproduction.md: mapprop_async_table4var, mapprop_async).
  actor_variances: [0.06, 0.2, 0.5]
  critic_variances: [0.003, 0.01, 0.05]
  learning_rate: !!float 1e-2
  actor_lr_scales: [0.2, 2.0e-4, 2.0e-5]
  critic_lr_scales: [1.0, 1.0e-3, 1.0e-4]
  env_wrapper:
    # the paper bounds the reward to +-5 (appendix B)
    - gymnasium.wrappers.ClipReward:
        min_reward: -5.0
        max_reward: 5.0
    # as in hyperparams/mapprop.yml: the reference code's action map clip(2a + 1, -1, 1) (the agent acts
    # in [-1, 0], the env gets 2a + 1); drop this wrapper for the paper's plain clipping
    - gymnasium.wrappers.RescaleAction:
        min_action: -1.0
        max_action: 0.0
