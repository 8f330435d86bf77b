# MAPProp hyperparameters, RL-Zoo format. Taken from the paper (Table 3) and the authors' reference
# code (stephen-chung-mh/map_prop): gamma 0.98, N 20, batch 1 (one env, online traces).
# The online mode learns from every env step as it is taken (Algorithm 2), whatever n_steps is: n_steps 64
# only sets how often the rollout callbacks and the logs run (the weights are those of n_steps 1, bit for
# bit), and pays SB3's per-rollout cost once per 64 steps instead of every step.
# n_envs: the paper ran one env. CartPole solves fastest in seconds with 4 (docs/performance.md, wall-clock
# time to solve); every env steps once per update, and lr_anneal_steps counts steps per env. Acrobot's
# 2 envs were not reliably faster and learn less per episode: it keeps one. benchmarks/reproduce.py
# runs the paper's single env.
# Per-layer learning rates are learning_rate * *_lr_scales, annealed linearly to *_lr_scales_end
# over lr_anneal_steps steps per env (the reference's end_t), then constant.
# n_timesteps is an upper bound; benchmarks/reproduce.py stops at the paper's episode budgets.

CartPole-v1:
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  n_envs: 4
  n_steps: 64
  gamma: 0.98
  gae_lambda: 0.95
  n_settle_steps: 20
  critic_rule: reference
  temperature: 2.0
  actor_variances: [0.03, 0.1, 0.1]
  critic_variances: [0.03, 0.1, 0.1]
  learning_rate: !!float 1e-2
  actor_lr_scales: [1.0, 1.0e-3, 1.0e-4]
  actor_lr_scales_end: [0.1, 1.0e-4, 1.0e-6]
  critic_lr_scales: [2.0, 2.0e-3, 2.0e-4]
  critic_lr_scales_end: [0.2, 2.0e-4, 2.0e-5]
  lr_anneal_steps: 50000

Acrobot-v1:
  n_timesteps: !!float 2.5e5
  policy: 'MlpPolicy'
  n_envs: 1
  n_steps: 64
  gamma: 0.98
  gae_lambda: 0.97
  n_settle_steps: 20
  critic_rule: reference
  temperature: 4.0
  actor_variances: [0.03, 0.1, 0.1]
  critic_variances: [0.06, 0.2, 0.2]
  learning_rate: !!float 1e-2
  actor_lr_scales: [1.0, 1.0e-3, 1.0e-4]
  actor_lr_scales_end: [0.1, 1.0e-4, 1.0e-6]
  critic_lr_scales: [2.0, 2.0e-3, 2.0e-4]
  critic_lr_scales_end: [0.2, 2.0e-4, 2.0e-5]
  lr_anneal_steps: 100000

LunarLander-v3:
  n_timesteps: !!float 2.5e6
  policy: 'MlpPolicy'
  n_envs: 1
  n_steps: 64
  gamma: 0.98
  gae_lambda: 0.97
  n_settle_steps: 20
  critic_rule: reference
  temperature: 8.0
  actor_variances: [0.06, 0.2, 0.2]
  critic_variances: [0.003, 0.01, 0.01]
  learning_rate: !!float 1e-2
  actor_lr_scales: [0.4, 4.0e-4, 4.0e-6]
  critic_lr_scales: [1.0, 1.0e-3, 1.0e-5]

MountainCarContinuous-v0:
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  n_envs: 1
  n_steps: 64
  gamma: 0.98
  gae_lambda: 0.97
  n_settle_steps: 20
  critic_rule: reference
  actor_variances: [0.03, 0.1, 0.5]
  critic_variances: [0.003, 0.01, 0.05]
  learning_rate: !!float 1e-2
  actor_lr_scales: [0.4, 4.0e-4, 4.0e-6]
  critic_lr_scales: [1.0, 1.0e-3, 1.0e-4]
  env_wrapper:
    # the reference bounds the reward to +-5 (paper, appendix B)
    - gymnasium.wrappers.ClipReward:
        min_reward: -5.0
        max_reward: 5.0
    # Better setting, marked: the reference code's action map clip(2a + 1, -1, 1), a quirk that is not
    # in the paper. The agent acts in [-1, 0] (SB3 clips to it) and the env gets 2a + 1, so the
    # initial policy pushes right. Measured ahead of the paper's plain clipping (docs/reproduction.md,
    # `mapprop` against `mapprop_identity`); drop this wrapper for the paper's handling.
    - gymnasium.wrappers.RescaleAction:
        min_action: -1.0
        max_action: 0.0

# Not in the paper: MountainCarContinuous's variances and rates, untuned, for a quick Box-action run.
Pendulum-v1:
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  n_envs: 1
  n_steps: 64
  actor_variances: [0.03, 0.1, 0.5]
  critic_variances: [0.003, 0.01, 0.05]
  learning_rate: !!float 1e-2
  actor_lr_scales: [0.4, 4.0e-4, 4.0e-6]
  critic_lr_scales: [1.0, 1.0e-3, 1.0e-4]

# MuJoCo locomotion (1M env steps in benchmarks/reproduce.py): the library's defaults with the zoo's normalisation
# of observations and rewards, the base entries of the tuning studies (docs: continuous control)
Hopper-v4:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  normalize: true

HalfCheetah-v4:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  normalize: true
