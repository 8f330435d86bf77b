# MAPProp with settings beyond the paper's that measured better (hyperparams/mapprop.yml keeps the paper's),
# RL-Zoo format: `python train.py --algo mapprop_tuned --env MountainCarContinuous-v0` (or CartPole-v1,
# LunarLander-v3, Pendulum-v1, Swimmer-v4, Hopper-v4, HalfCheetah-v4, Walker2d-v4). Each entry says what it changes against hyperparams/mapprop.yml and
# what that measured (docs/reproduction.md, "Tuning on the paper's metric" and "Beyond the paper: continuous
# control").

MountainCarContinuous-v0:
  # Tuned: hyperparams/mapprop.yml's entry with the observations rescaled to [-1, 1] from the space's bounds
  # (the velocity is within +-0.07, the position within [-1.2, 0.6]: unscaled, the velocity barely reaches
  # the first layer). A fixed map; the zoo's running normalisation (`normalize`) learned as fast when it
  # learned, but 1 run in 5 never reached the goal. And the actor's sampling noise held over 16 steps
  # (noise_sample_freq, not in the paper): exploration correlated in time finds the goal in the first
  # episodes. 90.88 over seeds 0-9 and 91.03 over seeds 10-19, against 81.75 (seeds 0-9) with fresh noise
  # every step (docs/reproduction.md: mapprop_tuned against mapprop_tuned_nsf1).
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
  noise_sample_freq: 16
  env_wrapper:
    - gymnasium.wrappers.ClipReward:
        min_reward: -5.0
        max_reward: 5.0
    - gymnasium.wrappers.RescaleAction:
        min_action: -1.0
        max_action: 0.0
    - gymnasium.wrappers.RescaleObservation:
        min_obs: -1.0
        max_obs: 1.0

CartPole-v1:
  # Tuned: the best trial of a local study around hyperparams/mapprop.yml's entry (benchmarks/tune_paper_metric.py
  # --around-yaml: 300 episodes on seeds 100-103, 13 trials), values rounded to 3 digits: actor rates 1.77x,
  # critic rates 1.38x, critic variances 3.8x, actor variances 1.12x, temperature 1.19x, annealing over 32,500
  # steps instead of 50,000, lambda 0.97 instead of 0.95. One env (the paper's; hyperparams/mapprop.yml runs 4,
  # faster in seconds but lower on the per-episode metric).
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  n_envs: 1
  n_steps: 64
  gamma: 0.98
  gae_lambda: 0.97
  n_settle_steps: 20
  critic_rule: reference
  temperature: 2.38
  actor_variances: [0.0335, 0.112, 0.112]
  critic_variances: [0.114, 0.382, 0.382]
  learning_rate: !!float 1.77e-2
  actor_lr_scales: [1.0, 1.0e-3, 1.0e-4]
  actor_lr_scales_end: [0.1, 1.0e-4, 1.0e-6]
  critic_lr_scales: [1.57, 1.57e-3, 1.57e-4]
  critic_lr_scales_end: [0.157, 1.57e-4, 1.57e-5]
  lr_anneal_steps: 32500

LunarLander-v3:
  # Tuned: hyperparams/mapprop.yml's entry with gamma 0.995 instead of 0.98 (the landing bonus weighs more from
  # where a hovering lander is) and the softmax temperature 4 instead of 8 (the actor's upper layers barely learn,
  # so T bounds how deterministic the policy gets near the pad). Ten seeds, 2500 episodes: 136.93 (35.26), against
  # 126.28 (33.50) with gamma 0.995 at T 8, 115.34 (30.42) with gamma 0.99 and hyperparams/mapprop.yml's
  # 93.75 (30.88, 7 seeds). Four runs of ten still hover until the time limit in 51-59% of their last 1000 episodes.
  n_timesteps: !!float 2.5e6
  policy: 'MlpPolicy'
  n_envs: 1
  n_steps: 64
  gamma: 0.995
  gae_lambda: 0.97
  n_settle_steps: 20
  critic_rule: reference
  temperature: 4.0
  actor_variances: [0.06, 0.2, 0.2]
  critic_variances: [0.003, 0.01, 0.01]
  learning_rate: !!float 1e-2
  actor_lr_scales: [0.4, 4.0e-4, 4.0e-6]
  critic_lr_scales: [1.0, 1.0e-3, 1.0e-5]

Hopper-v4:
  # Tuned: trial 19 of MAPProp's sampler on Hopper-v4 (benchmarks/results/tuning/zoo/Hopper-v4/optuna.db,
  # mapprop-hopper-100k: 100k env steps a trial, scored by 5 deterministic episodes; 30 trials), from the library's
  # defaults with the zoo's normalisation: N 10, gamma 0.999, the Gaussian head's variance 0.52, here learned from
  # there (output_variance_lr_scale 1, not in the study), 4 envs instead of the trial's 2, and trained without the
  # alive bonus (RewardOffset -1, as the zoo's ARS trains here; logged and evaluated returns keep it). At 1M env
  # steps, seeds 0-2 (none used by the study), the final model over 10 deterministic episodes: 1501.1, 2491.6,
  # 1840.2 (mean 1944.3), against 1002.7, 1327.4, 1015.3 (mean 1115.1: standing still, about 1 a step) with the
  # bonus, and 2003.2, 121.1, 1012.3 (mean 1045.5) with the bonus and 2 envs (docs/reproduction.md, "Beyond the
  # paper: continuous control": mapprop_hopper_t19_learnvar_4envs_offset, mapprop_hopper_t19_learnvar_4envs,
  # mapprop_hopper_t19_learnvar).
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  normalize: true
  n_envs: 4
  n_settle_steps: 10
  gamma: 0.999
  gae_lambda: 0.95
  learning_rate: 0.00382093
  actor_variances: [0.0031253, 0.0086883, 0.522339]
  critic_variances: [0.0351622, 0.306265, 0.306265]
  actor_lr_scales: [1.0, 0.0310072, 0.00339534]
  critic_lr_scales: [0.920291, 0.0285357, 0.0031247]
  policy_kwargs: {net_arch: [64, 32]}
  output_variance_lr_scale: 1.0
  env_wrapper:
    - sb3_mapprop.common.wrappers.RewardOffset: {offset: -1.0}

Pendulum-v1:
  # Tuned: Hopper-v4's trial 19 (above, its variance fixed, its 2 envs) with the zoo's Pendulum gamma 0.9 and the actor's
  # noise held over 8 steps (noise_sample_freq, exploration correlated in time, as the zoo's gSDE for PPO and A2C
  # here); not tuned on Pendulum-v1. At 1M env steps, seeds 0-2: -138.3, -249.8, -144.3 (mean -177.5; the final
  # model over 10 deterministic episodes; docs/reproduction.md, mapprop_hopper_t19_gamma09_nsf8), against -126.1,
  # -694.3, -1034.3 with fresh noise every step (mapprop_hopper_t19_gamma09).
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  normalize: true
  n_envs: 2
  n_settle_steps: 10
  gamma: 0.9
  gae_lambda: 0.95
  learning_rate: 0.00382093
  actor_variances: [0.0031253, 0.0086883, 0.522339]
  critic_variances: [0.0351622, 0.306265, 0.306265]
  actor_lr_scales: [1.0, 0.0310072, 0.00339534]
  critic_lr_scales: [0.920291, 0.0285357, 0.0031247]
  policy_kwargs: {net_arch: [64, 32]}
  noise_sample_freq: 8

Swimmer-v4:
  # Measured, not tuned: the library's defaults with the zoo's normalisation and 4 envs (the zoo's PPO runs 4
  # here). At 1M env steps, seeds 0-2: 100.7, 28.5, -6.0 (mean 41.1; the final model over 10 deterministic
  # episodes; docs/reproduction.md, mapprop_norm_4envs), against 20.2, 34.1, 21.7 (mean 25.3) with one env
  # (mapprop_norm) and -19.5 with 8 (seed 0).
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  normalize: true
  n_envs: 4

HalfCheetah-v4:
  # Tuned on Hopper-v4, not here: Hopper-v4's trial 25 (mapprop-hopper-100k, as Hopper-v4's entry above): the
  # Gaussian head's variance 0.13, the upper layers' rates 1e-4 and 5e-6 of the first's; with 4 envs instead of
  # the trial's 2, N 20 instead of its 10 (with 10 the actor's settle residual stays near 1.4, with 20 near
  # 0.07), the authors' critic rule (critic_rule reference: semi-gradient TD on the critic's output mean) and
  # gamma 0.98 (the zoo's PPO HalfCheetah horizon) instead of its 0.999. At 1M env steps, seeds 0-2: 3907.7,
  # 3940.4, 3128.8 (mean 3659.0; the final model over 10 deterministic episodes; docs/reproduction.md,
  # mapprop_cheetah_refcritic_gamma098), against 2203.3, 4062.2, 4575.3 (mean 3613.6) with gamma 0.99
  # (mapprop_hopper_t25_4envs_gamma099_n20_refcritic) and 2117.3, 3116.1, 3611.6 (mean 2948.3) with the
  # paper's critic rule as well (mapprop_hopper_t25_4envs_gamma099_n20).
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  normalize: true
  n_envs: 4
  n_settle_steps: 20
  gamma: 0.98
  gae_lambda: 0.95
  learning_rate: 0.00113274
  actor_variances: [0.00470144, 0.00869859, 0.127855]
  critic_variances: [0.00977378, 0.0933193, 0.0933193]
  actor_lr_scales: [1.0, 0.000131587, 5.52517e-06]
  critic_lr_scales: [0.785438, 0.000103354, 4.33968e-06]
  policy_kwargs: {net_arch: [64, 32]}
  critic_rule: reference

Walker2d-v4:
  # Tuned on Hopper-v4, not here: Hopper-v4's trial 25 (as HalfCheetah-v4's entry, but gamma 0.999) with the
  # Gaussian head's variance learned (output_variance_lr_scale 1), 4 envs instead of the trial's 2 and relu
  # hidden units. At 1M env steps, seeds 0-2: 1004.7, 1009.2, 1920.1 (mean 1311.3; the final model over 10
  # deterministic episodes; docs/reproduction.md, mapprop_walker_relu), against 480.8, 1040.5, 660.3 (mean
  # 727.2) with softplus (mapprop_hopper_t25_learnvar_4envs) and 454.7, 102.7, 250.0 (mean 269.1) with softplus
  # and 2 envs (mapprop_hopper_t25_learnvar); gamma 0.99 gave 463.7 on seed 0 with softplus (480.8).
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  normalize: true
  n_envs: 4
  n_settle_steps: 10
  gamma: 0.999
  gae_lambda: 0.95
  learning_rate: 0.00113274
  actor_variances: [0.00470144, 0.00869859, 0.127855]
  critic_variances: [0.00977378, 0.0933193, 0.0933193]
  actor_lr_scales: [1.0, 0.000131587, 5.52517e-06]
  critic_lr_scales: [0.785438, 0.000103354, 4.33968e-06]
  policy_kwargs: {net_arch: [64, 32], activation_fn: relu}
  output_variance_lr_scale: 1.0
