# MAPProp with settings found here to do better than the paper's (hyperparams/mapprop.yml keeps those),
# RL-Zoo format: `python train.py --algo mapprop_tuned --env MountainCarContinuous-v0`. Each entry says what
# it changes against hyperparams/mapprop.yml and what that measured (docs/results.md, "Beyond the paper's
# settings"; `python -m benchmarks.reproduce --algos mapprop_tuned`).

MountainCarContinuous-v0:
  # Tuned: hyperparams/mapprop.yml's entry with the observations rescaled to [-1, 1] from the space's bounds
  # (the velocity is within +-0.07, the position within [-1.2, 0.6]: unscaled, the velocity barely reaches
  # the first layer). A fixed map; the zoo's running normalisation (`normalize`) learned as fast when it
  # learned, but 1 run in 5 never reached the goal.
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
    - gymnasium.wrappers.ClipReward:
        min_reward: -5.0
        max_reward: 5.0
    - gymnasium.wrappers.RescaleAction:
        min_action: -1.0
        max_action: 0.0
    - gymnasium.wrappers.RescaleObservation:
        min_obs: -1.0
        max_obs: 1.0
