# The experiment variants of benchmarks/reproduce.py, one per stored result set in benchmarks/results/<task>/.
#
#   <name>:
#     algo: the RL Zoo's algorithm name; a MAPProp name reads hyperparams/<algo>.yml, the others the zoo's own files
#     hyperparams: overrides of that file's entry for the task (the zoo's --hyperparams)
#     entry: (optional) the whole entry instead, for every task: keys left out keep the library's defaults
#     runs: the stored runs, task: number of seeds (seeds 0 to n - 1); `python -m benchmarks.reproduce` with no
#       --seeds runs these (skipping the finished ones)
#     steps: (optional) the budget in env steps on the continuous-control tasks (default 1M)
#     about: (optional) what the variant changes, one line for the docs' tables
#
# On the paper's tasks a MAPProp run uses the paper's single env in rollouts of one step (n_envs 1, n_steps 1)
# unless its hyperparams say otherwise.

# MountainCarContinuous-v0's wrappers in both YAMLs (reward clipping, the reference's action map), then the
# observations rescaled to [-1, 1] from the space's bounds (a fixed map, no running statistics)
_mc_rescaled: &mc_rescaled
  - gymnasium.wrappers.ClipReward: {min_reward: -5.0, max_reward: 5.0}
  - gymnasium.wrappers.RescaleAction: {min_action: -1.0, max_action: 0.0}
  - gymnasium.wrappers.RescaleObservation: {min_obs: -1.0, max_obs: 1.0}

# hyperparams/mapprop.yml, the paper's settings
mapprop:
  algo: mapprop
  runs: {CartPole-v1: 5, Acrobot-v1: 10, LunarLander-v3: 7, MountainCarContinuous-v0: 5}

# the paper's N = 0 baseline (no settling: REINFORCE with the same networks)
mapprop_n0:
  algo: mapprop
  hyperparams: {n_settle_steps: 0}
  runs: {CartPole-v1: 5, Acrobot-v1: 10, LunarLander-v3: 5}

# MountainCarContinuous-v0: the paper's action handling (actions clipped to [-1, 1]) instead of the YAML's
# reference-code map clip(2a + 1, -1, 1)
mapprop_identity:
  algo: mapprop
  hyperparams:
    env_wrapper:
      - gymnasium.wrappers.ClipReward: {min_reward: -5.0, max_reward: 5.0}
  runs: {MountainCarContinuous-v0: 5}

# Adam's steps accumulated in float64 master weights (the reference runs in float64)
mapprop_f64:
  algo: mapprop
  hyperparams: {policy_kwargs: "dict(optimizer_kwargs=dict(eps=1e-9, master_weights=True))"}
  runs: {LunarLander-v3: 3}

# LunarLander-v3: a longer horizon than the reference's gamma 0.98 and a lower softmax temperature (the actor's
# upper layers barely learn, so T bounds how deterministic the policy can become: a lander that hovers)
mapprop_gamma995_t4:
  algo: mapprop
  hyperparams: {gamma: 0.995, temperature: 4.0}
  runs: {LunarLander-v3: 10}

# the YAML's env counts on CartPole (4) and Acrobot (2)
mapprop_4envs:
  algo: mapprop
  hyperparams: {n_envs: 4}
  runs: {CartPole-v1: 5}
mapprop_2envs:
  algo: mapprop
  hyperparams: {n_envs: 2}
  runs: {Acrobot-v1: 5}

# the best trials of MAPProp's sampler (stochastic evaluation; benchmarks/results/tuning/*/optuna.db) over the
# YAML's entry (its lr_scales_end and lr_anneal_steps stay): Acrobot trial 20 of 30 (40k steps per trial),
# CartPole trials 0 and 9 of 30 (60k steps per trial; the two first of the ties at 500)
mapprop_tuned_acrobot:
  algo: mapprop
  hyperparams:
    n_envs: 2
    n_steps: 8
    n_settle_steps: 40
    temperature: 0.996
    gae_lambda: 0.9
    gamma: 0.99
    learning_rate: 0.00551
    actor_variances: [0.0044, 0.0436, 0.0436]
    critic_variances: [0.00276, 0.0195, 0.0195]
    actor_lr_scales: [1.0, 0.0381, 0.00145]
    critic_lr_scales: [0.943, 0.036, 0.00137]
  runs: {Acrobot-v1: 5}
mapprop_tuned_cartpole_t0:
  algo: mapprop
  hyperparams:
    n_envs: 1
    n_steps: 2
    n_settle_steps: 5
    temperature: 0.919
    gae_lambda: 0.8
    gamma: 0.98
    learning_rate: 0.0253
    actor_variances: [0.124, 0.125, 0.125]
    critic_variances: [0.002, 0.00937, 0.00937]
    actor_lr_scales: [1.0, 0.000257, 6.61e-08]
    critic_lr_scales: [1.65, 0.000425, 1.09e-07]
  runs: {CartPole-v1: 5}
mapprop_tuned_cartpole_t9:
  algo: mapprop
  hyperparams:
    n_envs: 2
    n_steps: 8
    n_settle_steps: 10
    temperature: 1.46
    gae_lambda: 0.97
    gamma: 0.98
    learning_rate: 0.00502
    actor_variances: [0.00427, 0.0322, 0.0322]
    critic_variances: [0.012, 0.0642, 0.0642]
    actor_lr_scales: [1.0, 0.000374, 1.4e-07]
    critic_lr_scales: [2.17, 0.000811, 3.03e-07]
  runs: {CartPole-v1: 5}

# Acrobot-v1: the best of 20 trials of benchmarks/tune_paper_metric.py (the paper's metric on seeds 100 and 101;
# study mapprop-Acrobot-v1-paper-metric-2, whose first trial was the YAML: -107.58 there)
mapprop_tuned_acrobot_pm:
  algo: mapprop
  hyperparams:
    n_settle_steps: 20
    temperature: 2.99
    gae_lambda: 0.97
    gamma: 0.995
    learning_rate: 0.016
    actor_variances: [0.0957, 0.324, 0.324]
    critic_variances: [0.0776, 0.331, 0.331]
    actor_lr_scales: [1.0, 0.00762, 0.000643]
    critic_lr_scales: [1.36, 0.0103, 0.000873]
  runs: {Acrobot-v1: 5}

# MountainCarContinuous-v0: the best of 30 trials of MAPProp's own sampler (60k steps per trial, stochastic
# evaluation, study mapprop-mc-60k-stochastic in benchmarks/results/tuning/mc/optuna.db)
mapprop_tuned_mc:
  algo: mapprop
  hyperparams:
    n_envs: 4
    n_settle_steps: 10
    gamma: 0.995
    gae_lambda: 0.95
    learning_rate: 0.00714
    actor_variances: [0.0186, 0.0810, 0.0810]
    critic_variances: [0.0820, 0.238, 0.238]
    actor_lr_scales: [1.0, 1.26e-04, 1.59e-08]
    critic_lr_scales: [1.55, 1.95e-04, 2.46e-08]
  runs: {MountainCarContinuous-v0: 5}

# hyperparams/mapprop_tuned.yml: settings found here to beat the paper's
mapprop_tuned:
  algo: mapprop_tuned
  runs: {MountainCarContinuous-v0: 10}

# CartPole-v1: the best trial (11) of the local study around the YAML (tune_paper_metric --around-yaml, 300
# episodes on seeds 100-103), values rounded to 3 digits: the CartPole entry of hyperparams/mapprop_tuned.yml,
# run as the paper's runs are (one-step rollouts; the online mode's weights are those of any n_steps)
mapprop_local_cartpole_t11:
  algo: mapprop_tuned
  hyperparams: {n_envs: 1, n_steps: 1}
  runs: {CartPole-v1: 10}

# MountainCarContinuous-v0: the tuned entry with the actor's sampling noise held over 1 (fresh noise every
# step), 8, 16 (the entry's own value) and 32 steps (noise_sample_freq)
mapprop_tuned_nsf1:
  algo: mapprop_tuned
  hyperparams: {noise_sample_freq: 1}
  runs: {MountainCarContinuous-v0: 10}
mapprop_tuned_nsf8:
  algo: mapprop_tuned
  hyperparams: {noise_sample_freq: 8}
  runs: {MountainCarContinuous-v0: 20}
mapprop_tuned_nsf16:
  algo: mapprop_tuned
  hyperparams: {noise_sample_freq: 16}
  runs: {MountainCarContinuous-v0: 20}
mapprop_tuned_nsf32:
  algo: mapprop_tuned
  hyperparams: {noise_sample_freq: 32}
  runs: {MountainCarContinuous-v0: 10}

# asynchronous MAP propagation (Algorithm 3) with hyperparams/mapprop_async.yml (the paper's Table 4)
mapprop_async:
  algo: mapprop_async
  runs: {CartPole-v1: 5, Acrobot-v1: 10, LunarLander-v3: 10, MountainCarContinuous-v0: 10}

# CartPole-v1: every rate annealed to a tenth, as the paper's text says (the YAML anneals the actor's output
# layer to 1/100, the reference code's end value)
mapprop_async_tenth:
  algo: mapprop_async
  hyperparams: {actor_lr_scales_end: [0.1, 1.0e-4, 1.0e-5]}
  runs: {CartPole-v1: 5}

# LunarLander-v3: Table 4's lambda, 0.997 per tick (the YAML's 0.999239 per tick decays the traces per env step
# of 2 N' = 40 updates as the synchronous mode's do, 0.97; 0.997 gives 0.887)
mapprop_async_table4lam:
  algo: mapprop_async
  hyperparams: {gae_lambda: 0.997}
  runs: {LunarLander-v3: 5}

# MountainCarContinuous-v0: Table 4's output variance for the actor (1; the YAML has Table 3's 0.5)
mapprop_async_table4var:
  algo: mapprop_async
  hyperparams: {actor_variances: [0.06, 0.2, 1.0]}
  runs: {MountainCarContinuous-v0: 10}

# MountainCarContinuous-v0: the observations rescaled to [-1, 1] from the space's bounds, after the YAML's
# reward clipping and action map
mapprop_async_rescale:
  algo: mapprop_async
  hyperparams: {env_wrapper: *mc_rescaled}
  runs: {MountainCarContinuous-v0: 10}

# the RL Zoo's tuned peers (rl_zoo3's own hyperparams files); on the continuous-control tasks their
# n_timesteps is the step budget
a2c:
  algo: a2c
  runs: {CartPole-v1: 5, Acrobot-v1: 10, LunarLander-v3: 5, MountainCarContinuous-v0: 5,
         Pendulum-v1: 2, Swimmer-v4: 2, Hopper-v4: 2, HalfCheetah-v4: 2, Walker2d-v4: 2}
ppo:
  algo: ppo
  runs: {CartPole-v1: 5, Acrobot-v1: 10, LunarLander-v3: 5, MountainCarContinuous-v0: 5,
         Pendulum-v1: 2, Swimmer-v4: 2, Hopper-v4: 2, HalfCheetah-v4: 2, Walker2d-v4: 2}
# sb3-contrib's ARS, the backprop-free peer
ars:
  algo: ars
  runs: {Pendulum-v1: 2, Swimmer-v4: 2, Hopper-v4: 2, HalfCheetah-v4: 2, Walker2d-v4: 2}

# continuous control: the library's defaults with the zoo's normalisation of observations and rewards (the
# zoo's `normalize: true` of these tasks' A2C and PPO entries); a starting point, not tuned, at 1M steps and
# at 100k
mapprop_defaults_norm:
  algo: mapprop
  about: the library's defaults, the zoo's normalisation of observations and rewards
  entry: {policy: MlpPolicy, normalize: true}
mapprop_defaults_norm_100k:
  algo: mapprop
  about: the library's defaults, the zoo's normalisation of observations and rewards
  entry: {policy: MlpPolicy, normalize: true}
  steps: 100000
  runs: {Pendulum-v1: 1, Swimmer-v4: 1}
# one change each from mapprop_defaults_norm_100k: the output layers' rates 100x (the defaults' 1e-6 suits a
# softmax head, not a Gaussian one); the zoo's Pendulum gamma 0.9
mapprop_norm_out100_100k:
  algo: mapprop
  about: "output layers' rates 100x (actor [1, 1e-3, 1e-2], critic [2, 2e-3, 2e-2])"
  entry:
    policy: MlpPolicy
    normalize: true
    actor_lr_scales: [1.0, 1.0e-3, 1.0e-2]
    critic_lr_scales: [2.0, 2.0e-3, 2.0e-2]
  steps: 100000
  runs: {Pendulum-v1: 1, Swimmer-v4: 1}
mapprop_norm_gamma09_100k:
  algo: mapprop
  about: gamma 0.9 (the zoo's for Pendulum-v1)
  entry: {policy: MlpPolicy, normalize: true, gamma: 0.9}
  steps: 100000
  runs: {Pendulum-v1: 1}
# the two changes together, and gamma 0.9 alone at the full budget
mapprop_norm_gamma09_out100_100k:
  algo: mapprop
  about: gamma 0.9 and the output layers' rates 100x
  entry:
    policy: MlpPolicy
    normalize: true
    gamma: 0.9
    actor_lr_scales: [1.0, 1.0e-3, 1.0e-2]
    critic_lr_scales: [2.0, 2.0e-3, 2.0e-2]
  steps: 100000
  runs: {Pendulum-v1: 1}
mapprop_norm_gamma09:
  algo: mapprop
  about: gamma 0.9 (the zoo's for Pendulum-v1)
  entry: {policy: MlpPolicy, normalize: true, gamma: 0.9}
  runs: {Pendulum-v1: 1}

# the Hopper-v4 study (benchmarks/results/tuning/zoo/Hopper-v4/optuna.db, mapprop-hopper-100k): its trials
# as entries (the study's base: the library's defaults with the zoo's normalize), values rounded
mapprop_hopper_t1:
  algo: mapprop
  about: "trial 1 of the Hopper-v4 study (100k steps: 205.3): 2 envs, N 10, gamma 0.999, lambda 0.9, out_var 0.18"
  entry:
    policy: MlpPolicy
    normalize: true
    n_envs: 2
    n_settle_steps: 10
    gamma: 0.999
    gae_lambda: 0.9
    learning_rate: 0.00126427
    actor_variances: [0.00883324, 0.00960719, 0.182124]
    critic_variances: [0.160567, 1.53666, 1.53666]
    actor_lr_scales: [1.0, 0.0469502, 0.000953331]
    critic_lr_scales: [2.34151, 0.109934, 0.00223223]
    policy_kwargs: {net_arch: [64, 32]}
  runs: {Hopper-v4: 1}
_hopper_t19: &hopper_t19
  policy: MlpPolicy
  normalize: true
  n_envs: 2
  n_settle_steps: 10
  gamma: 0.999
  gae_lambda: 0.95
  learning_rate: 0.00382093
  actor_variances: [0.0031253, 0.0086883, 0.522339]
  critic_variances: [0.0351622, 0.306265, 0.306265]
  actor_lr_scales: [1.0, 0.0310072, 0.00339534]
  critic_lr_scales: [0.920291, 0.0285357, 0.0031247]
  policy_kwargs: {net_arch: [64, 32]}
mapprop_hopper_t19:
  algo: mapprop
  about: "trial 19 of the Hopper-v4 study (100k steps: 485.6): 2 envs, N 10, gamma 0.999, lambda 0.95, out_var 0.52"
  entry: *hopper_t19
  runs: {Hopper-v4: 3}
_hopper_t25: &hopper_t25
  policy: MlpPolicy
  normalize: true
  n_envs: 2
  n_settle_steps: 10
  gamma: 0.999
  gae_lambda: 0.95
  learning_rate: 0.00113274
  actor_variances: [0.00470144, 0.00869859, 0.127855]
  critic_variances: [0.00977378, 0.0933193, 0.0933193]
  actor_lr_scales: [1.0, 0.000131587, 5.52517e-06]
  critic_lr_scales: [0.785438, 0.000103354, 4.33968e-06]
  policy_kwargs: {net_arch: [64, 32]}
mapprop_hopper_t25:
  algo: mapprop
  about: "trial 25 of the Hopper-v4 study (100k steps: 1024.9): 2 envs, N 10, gamma 0.999, lambda 0.95, out_var 0.13, the upper layers' rates 1e-4 and 5e-6 of the first's; on the other tasks as it is"
  entry: *hopper_t25
  runs: {Hopper-v4: 3, Swimmer-v4: 1, HalfCheetah-v4: 3, Walker2d-v4: 1}
# Pendulum-v1: gamma 0.9 (the best lead at 100k) with the per-layer rates annealed linearly to a tenth over
# the first 500k steps (the 1M run of gamma 0.9 alone fell back from its 100k figure)
mapprop_norm_gamma09_anneal:
  algo: mapprop
  about: "gamma 0.9, the per-layer rates annealed to a tenth over 500k steps"
  entry:
    policy: MlpPolicy
    normalize: true
    gamma: 0.9
    actor_lr_scales_end: [0.1, 1.0e-4, 1.0e-5]
    critic_lr_scales_end: [0.2, 2.0e-4, 2.0e-5]
    lr_anneal_steps: 500000
  runs: {Pendulum-v1: 1}
# Pendulum-v1: Hopper-v4's trial 19 with the zoo's Pendulum gamma 0.9
mapprop_hopper_t19_gamma09:
  algo: mapprop
  about: "Hopper-v4's trial 19 with gamma 0.9"
  entry: {<<: *hopper_t19, gamma: 0.9}
  runs: {Pendulum-v1: 3}
# Pendulum-v1: the same with 4 envs (each update averages 4 envs' steps: less noise per update, a quarter
# of the updates)
mapprop_hopper_t19_gamma09_4envs:
  algo: mapprop
  about: "Hopper-v4's trial 19 with gamma 0.9 and 4 envs"
  entry: {<<: *hopper_t19, gamma: 0.9, n_envs: 4}
  runs: {Pendulum-v1: 1}
# Hopper-v4: trial 25 with the actor's noise held over 4 steps (exploration correlated in time, as on
# MountainCarContinuous-v0), on the seed where trial 25 stalled
mapprop_hopper_t25_nsf4:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the actor's noise held over 4 steps (noise_sample_freq 4)"
  entry: {<<: *hopper_t25, noise_sample_freq: 4}
  runs: {Hopper-v4: 2}  # seed 1 run (where trial 25 stalled); seed 0 not run
# Hopper-v4: trial 19 with the Gaussian head's variance learned (REINFORCE with traces on its log, Adam at the
# base rate), from trial 19's 0.52
mapprop_hopper_t19_learnvar:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned (output_variance_lr_scale 1)"
  entry: {<<: *hopper_t19, output_variance_lr_scale: 1.0}
  runs: {Hopper-v4: 3, HalfCheetah-v4: 3, Walker2d-v4: 3, Swimmer-v4: 3}
# Pendulum-v1: the same with the zoo's Pendulum gamma 0.9
mapprop_hopper_t19_gamma09_learnvar:
  algo: mapprop
  about: "Hopper-v4's trial 19 with gamma 0.9 and the output variance learned"
  entry: {<<: *hopper_t19, gamma: 0.9, output_variance_lr_scale: 1.0}
  runs: {Pendulum-v1: 3}
# Hopper-v4: the same with the rate decayed linearly to 0 over the budget (the zoo's lin_ schedule)
mapprop_hopper_t19_learnvar_lin:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and the rate decayed linearly to 0"
  entry: {<<: *hopper_t19, output_variance_lr_scale: 1.0, learning_rate: lin_0.00382093}
  runs: {Hopper-v4: 3}
# Swimmer-v4: the same with the zoo's Swimmer gamma 0.9999 (its reward, the forward speed, pays off late)
mapprop_hopper_t19_gamma09999_learnvar:
  algo: mapprop
  about: "Hopper-v4's trial 19 with gamma 0.9999 and the output variance learned"
  entry: {<<: *hopper_t19, gamma: 0.9999, output_variance_lr_scale: 1.0}
  runs: {Swimmer-v4: 3}
# Hopper-v4: trial 19 with the output variance learned at 0.4 of its base rate (smaller steps for every layer)
mapprop_hopper_t19_learnvar_lr15:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and the base rate 1.5e-3 (trial 19: 3.8e-3)"
  entry: {<<: *hopper_t19, output_variance_lr_scale: 1.0, learning_rate: 0.0015}
  runs: {Hopper-v4: 3}
# HalfCheetah-v4: trial 25 (its best there) with the output variance learned, from trial 25's 0.13
mapprop_hopper_t25_learnvar:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned (output_variance_lr_scale 1)"
  entry: {<<: *hopper_t25, output_variance_lr_scale: 1.0}
  runs: {HalfCheetah-v4: 3, Walker2d-v4: 3, Hopper-v4: 3}
# Pendulum-v1: trial 19 with gamma 0.9 and the actor's noise held over 8 steps (the zoo's PPO and A2C explore
# there with gSDE, noise correlated in time)
mapprop_hopper_t19_gamma09_nsf8:
  algo: mapprop
  about: "Hopper-v4's trial 19 with gamma 0.9 and the actor's noise held over 8 steps (noise_sample_freq 8)"
  entry: &pendulum_nsf8 {<<: *hopper_t19, gamma: 0.9, noise_sample_freq: 8}
  runs: {Pendulum-v1: 3}
# Hopper-v4: trial 19 with the output variance learned and the actor's noise held over 8 steps (what lifted
# Pendulum-v1), on the seed where the learned variance stayed low
mapprop_hopper_t19_learnvar_nsf8:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and the actor's noise held over 8 steps"
  entry: {<<: *hopper_t19, output_variance_lr_scale: 1.0, noise_sample_freq: 8}
  runs: {Hopper-v4: 2}  # seed 1 run; seed 0 not run
# Swimmer-v4: the library's defaults with the zoo's normalisation (34.6 at 100k steps) at the whole budget,
# and the same with the zoo's Swimmer gamma 0.9999
mapprop_norm:
  algo: mapprop
  about: the library's defaults, the zoo's normalisation of observations and rewards
  entry: {policy: MlpPolicy, normalize: true}
  runs: {Swimmer-v4: 3}
mapprop_norm_gamma09999:
  algo: mapprop
  about: "the library's defaults with the zoo's normalisation and gamma 0.9999"
  entry: {policy: MlpPolicy, normalize: true, gamma: 0.9999}
  runs: {Swimmer-v4: 1}
# Swimmer-v4: the same with 4 envs, as the zoo's PPO there (each update averages 4 envs' steps)
mapprop_norm_4envs:
  algo: mapprop
  about: "the library's defaults with the zoo's normalisation and 4 envs"
  entry: &swimmer_norm_4envs {policy: MlpPolicy, normalize: true, n_envs: 4}
  runs: {Swimmer-v4: 3}
# Hopper-v4: trial 19 with the variance learned and twice the widths (first on the seed that stayed low)
mapprop_hopper_t19_learnvar_wide:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and hidden sizes [128, 64]"
  entry: {<<: *hopper_t19, output_variance_lr_scale: 1.0, policy_kwargs: {net_arch: [128, 64]}}
  runs: {Hopper-v4: 3, Walker2d-v4: 3}
# Swimmer-v4: 8 envs, and 4 envs with the zoo's Swimmer gamma 0.9999
mapprop_norm_8envs:
  algo: mapprop
  about: "the library's defaults with the zoo's normalisation and 8 envs"
  entry: {policy: MlpPolicy, normalize: true, n_envs: 8}
  runs: {Swimmer-v4: 1}
mapprop_norm_4envs_gamma09999:
  algo: mapprop
  about: "the library's defaults with the zoo's normalisation, 4 envs and gamma 0.9999"
  entry: {policy: MlpPolicy, normalize: true, n_envs: 4, gamma: 0.9999}
  runs: {Swimmer-v4: 3}
# HalfCheetah-v4 (no early termination, as Swimmer-v4): trial 25 with 4 envs
mapprop_hopper_t25_4envs:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs"
  entry: {<<: *hopper_t25, n_envs: 4}
  runs: {HalfCheetah-v4: 3}
# Hopper-v4: trial 19 with the variance learned and 4 envs (what lifted Swimmer-v4 and HalfCheetah-v4)
mapprop_hopper_t19_learnvar_4envs:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 4 envs"
  entry: &hopper_t19_learnvar_4envs {<<: *hopper_t19, output_variance_lr_scale: 1.0, n_envs: 4}
  runs: {Hopper-v4: 3}
# Walker2d-v4: trial 25 with the variance learned and 4 envs
mapprop_hopper_t25_learnvar_4envs:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned and 4 envs"
  entry: &walker_t25_learnvar_4envs {<<: *hopper_t25, output_variance_lr_scale: 1.0, n_envs: 4}
  runs: {Walker2d-v4: 3}
# HalfCheetah-v4: trial 25 with 8 envs (4 envs doubled the 2 envs' figure)
mapprop_hopper_t25_8envs:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 8 envs"
  entry: {<<: *hopper_t25, n_envs: 8}
  runs: {HalfCheetah-v4: 3}
# Hopper-v4: trial 19 with the variance learned and 8 envs
mapprop_hopper_t19_learnvar_8envs:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 8 envs"
  entry: {<<: *hopper_t19, output_variance_lr_scale: 1.0, n_envs: 8}
  runs: {Hopper-v4: 1}
# HalfCheetah-v4: trial 25 with 4 envs and gamma 0.99 (no early termination and dense rewards: the zoo's
# HalfCheetah horizons are 0.98-0.99, trial 25's 0.999 is Hopper's)
mapprop_hopper_t25_4envs_gamma099:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs and gamma 0.99"
  entry: {<<: *hopper_t25, n_envs: 4, gamma: 0.99}
  runs: {HalfCheetah-v4: 3}
# Walker2d-v4: its standing variant with gamma 0.99 (the zoo's Walker2d horizon); HalfCheetah-v4: its standing
# variant with the variance learned
mapprop_hopper_t25_learnvar_4envs_gamma099:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned, 4 envs and gamma 0.99"
  entry: {<<: *hopper_t25, output_variance_lr_scale: 1.0, n_envs: 4, gamma: 0.99}
  runs: {Walker2d-v4: 1, HalfCheetah-v4: 3}
# HalfCheetah-v4: its standing variant with the zoo's PPO HalfCheetah gamma 0.98
mapprop_hopper_t25_4envs_gamma098:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs and gamma 0.98"
  entry: {<<: *hopper_t25, n_envs: 4, gamma: 0.98}
  runs: {HalfCheetah-v4: 3}
# HalfCheetah-v4: its standing variant with N 20, where the settling converges (trial 25's N 10 leaves the
# actor's settle residual near 1.4; N 20 takes it to 0.07)
mapprop_hopper_t25_4envs_gamma099_n20:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, gamma 0.99 and N 20"
  entry: &cheetah_n20 {<<: *hopper_t25, n_envs: 4, gamma: 0.99, n_settle_steps: 20}
  runs: {HalfCheetah-v4: 3}
# Hopper-v4 and Walker2d-v4: their standing variants with N 20 (N 10 leaves the actor's settle residual near
# 1.3 and 1.4; N 20 takes it to 0.05 and 0.10)
mapprop_hopper_t19_learnvar_4envs_n20:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned, 4 envs and N 20"
  entry: {<<: *hopper_t19, output_variance_lr_scale: 1.0, n_envs: 4, n_settle_steps: 20}
  runs: {Hopper-v4: 2}  # seed 2 not run
mapprop_hopper_t25_learnvar_4envs_n20:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned, 4 envs and N 20"
  entry: {<<: *hopper_t25, output_variance_lr_scale: 1.0, n_envs: 4, n_settle_steps: 20}
  runs: {Walker2d-v4: 2}  # seed 2 not run
# HalfCheetah-v4: trial 25 with 4 envs, the zoo's PPO gamma 0.98 and N 20
mapprop_hopper_t25_4envs_gamma098_n20:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, gamma 0.98 and N 20"
  entry: {<<: *hopper_t25, n_envs: 4, gamma: 0.98, n_settle_steps: 20}
  runs: {HalfCheetah-v4: 3}
# HalfCheetah-v4: trial 25 with the variance learned, 4 envs and the zoo's PPO gamma 0.98
mapprop_hopper_t25_learnvar_4envs_gamma098:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned, 4 envs and gamma 0.98"
  entry: {<<: *hopper_t25, output_variance_lr_scale: 1.0, n_envs: 4, gamma: 0.98}
  runs: {HalfCheetah-v4: 1}  # seeds 1-2 not run
# Hopper-v4: its standing variant with gamma 0.99 (the zoo's A2C horizon there)
mapprop_hopper_t19_learnvar_4envs_gamma099:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned, 4 envs and gamma 0.99"
  entry: {<<: *hopper_t19, output_variance_lr_scale: 1.0, n_envs: 4, gamma: 0.99}
  runs: {Hopper-v4: 1}  # seeds 1-2 not run
# HalfCheetah-v4: trial 25 with the variance learned, 4 envs, gamma 0.99 and N 20
mapprop_hopper_t25_learnvar_4envs_gamma099_n20:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned, 4 envs, gamma 0.99 and N 20"
  entry: {<<: *hopper_t25, output_variance_lr_scale: 1.0, n_envs: 4, gamma: 0.99, n_settle_steps: 20}
  runs: {HalfCheetah-v4: 1}  # seeds 1-2 not run
# HalfCheetah-v4: trial 25 with 4 envs, gamma 0.99 and N 40 (the actor's settle residual at 0.00)
mapprop_hopper_t25_4envs_gamma099_n40:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, gamma 0.99 and N 40"
  entry: {<<: *hopper_t25, n_envs: 4, gamma: 0.99, n_settle_steps: 40}
  runs: {HalfCheetah-v4: 3}
# HalfCheetah-v4: its standing variant with the Gaussian head's variance 0.03 (std 0.17; the zoo's PPO there
# starts its log std at -2, std 0.14) instead of trial 25's 0.13
mapprop_hopper_t25_4envs_gamma099_n20_outvar003:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, gamma 0.99, N 20 and the head's variance 0.03"
  entry: {<<: *cheetah_n20, actor_variances: [0.00470144, 0.00869859, 0.03]}
  runs: {HalfCheetah-v4: 3}
# HalfCheetah-v4: its standing variant with the traces' lambda 0.9 (the zoo's PPO there: 0.92) instead of 0.95
mapprop_hopper_t25_4envs_gamma099_n20_lambda09:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, gamma 0.99, N 20 and lambda 0.9"
  entry: {<<: *cheetah_n20, gae_lambda: 0.9}
  runs: {HalfCheetah-v4: 3}
# HalfCheetah-v4: the same with the head's variance 0.01 (std 0.1)
mapprop_hopper_t25_4envs_gamma099_n20_outvar001:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, gamma 0.99, N 20 and the head's variance 0.01"
  entry: {<<: *cheetah_n20, actor_variances: [0.00470144, 0.00869859, 0.01]}
  runs: {HalfCheetah-v4: 1}
# Walker2d-v4: its standing variant with the learned head's variance started at 0.03 instead of trial 25's 0.13
mapprop_hopper_t25_learnvar_4envs_outvar003:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned from 0.03 and 4 envs"
  entry: {<<: *hopper_t25, output_variance_lr_scale: 1.0, n_envs: 4, actor_variances: [0.00470144, 0.00869859, 0.03]}
  runs: {Walker2d-v4: 1}
# Swimmer-v4: HalfCheetah-v4's settings (trial 25, 4 envs, N 20, the head's variance 0.03) with the zoo's Swimmer
# gamma 0.9999
mapprop_hopper_t25_4envs_gamma09999_n20_outvar003:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, gamma 0.9999, N 20 and the head's variance 0.03"
  entry: {<<: *hopper_t25, n_envs: 4, gamma: 0.9999, n_settle_steps: 20, actor_variances: [0.00470144, 0.00869859, 0.03]}
  runs: {Swimmer-v4: 1}
# the HalfCheetah-v4 study (benchmarks/results/tuning/zoo/HalfCheetah-v4/optuna.db, mapprop-halfcheetah-100k):
# its best trial at 100k env steps, 6 figures kept
_cheetah_t25: &cheetah_t25
  policy: MlpPolicy
  normalize: true
  n_envs: 4
  n_settle_steps: 10
  gamma: 0.995
  gae_lambda: 0.95
  learning_rate: 0.00338419
  actor_variances: [0.0515934, 0.181937, 0.138914]
  critic_variances: [0.118867, 0.193167, 0.193167]
  actor_lr_scales: [1.0, 0.0350686, 0.00435551]
  critic_lr_scales: [1.90435, 0.066783, 0.00829444]
  output_variance_lr_scale: 3.0
  policy_kwargs: {net_arch: [128, 128]}
mapprop_cheetah_t25:
  algo: mapprop
  about: "trial 25 of the HalfCheetah-v4 study (100k steps: 1436.1): 4 envs, [128, 128], N 10, gamma 0.995, lambda 0.95, the variance learned from 0.14"
  entry: *cheetah_t25
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: the study's trial 25 with its head's variance held at 0.14 (learned, its training returns
# fell from about -300 to -1,500 between 100k and 250k steps)
mapprop_cheetah_t25_fixedvar:
  algo: mapprop
  about: "trial 25 of the HalfCheetah-v4 study with the head's variance held at its 0.14"
  entry: {<<: *cheetah_t25, output_variance_lr_scale: 0.0}
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: its standing variant with 8 envs (with N 10, 8 envs gave 806.9 against 4 envs' 1772.0)
mapprop_hopper_t25_8envs_gamma099_n20:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 8 envs, gamma 0.99 and N 20"
  entry: {<<: *cheetah_n20, n_envs: 8}
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: its standing variant with the authors' critic rule (semi-gradient TD on the output mean)
mapprop_hopper_t25_4envs_gamma099_n20_refcritic:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, gamma 0.99, N 20 and critic_rule reference"
  entry: &cheetah_ref {<<: *cheetah_n20, critic_rule: reference}
  runs: {HalfCheetah-v4: 3}
# HalfCheetah-v4: its standing variant with gamma 0.995
mapprop_hopper_t25_4envs_gamma0995_n20:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, gamma 0.995 and N 20"
  entry: {<<: *cheetah_n20, gamma: 0.995}
  runs: {HalfCheetah-v4: 1}
# Swimmer-v4: its standing variant with the actor's noise held over 64 steps (a gait's cycle; fresh noise every
# step is filtered out by the body). At 300k steps on seed 0: 30.3 with 64, 12.0 with 16 (a screen)
mapprop_norm_4envs_nsf64:
  algo: mapprop
  about: "the library's defaults with the zoo's normalisation, 4 envs and the actor's noise held over 64 steps"
  entry: {policy: MlpPolicy, normalize: true, n_envs: 4, noise_sample_freq: 64}
  runs: {Swimmer-v4: 2}  # seed 2 not run
# HalfCheetah-v4: its standing variant with the actor's noise held over 8 steps (what lifted Pendulum-v1)
mapprop_hopper_t25_4envs_gamma099_n20_nsf8:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, gamma 0.99, N 20 and the actor's noise held over 8 steps"
  entry: {<<: *cheetah_n20, noise_sample_freq: 8}
  runs: {HalfCheetah-v4: 1}
# Pendulum-v1: its standing variant with N 20
mapprop_hopper_t19_gamma09_nsf8_n20:
  algo: mapprop
  about: "Hopper-v4's trial 19 with gamma 0.9, the actor's noise held over 8 steps and N 20"
  entry: {<<: *pendulum_nsf8, n_settle_steps: 20}
  runs: {Pendulum-v1: 3}
# HalfCheetah-v4: the best trial so far of the study whose trials run 300k steps (mapprop-halfcheetah-300k)
_cheetah300k_t8: &cheetah300k_t8
  policy: MlpPolicy
  normalize: true
  n_envs: 4
  n_settle_steps: 10
  gamma: 0.995
  gae_lambda: 0.95
  learning_rate: 0.00210326
  actor_variances: [0.0358802, 0.0984573, 0.256354]
  critic_variances: [0.114353, 0.198629, 0.198629]
  actor_lr_scales: [1.0, 0.0136678, 0.00370577]
  critic_lr_scales: [1.599, 0.0218548, 0.00592552]
  policy_kwargs: {net_arch: [128, 128]}
mapprop_cheetah300k_t8:
  algo: mapprop
  about: "trial 8 of the HalfCheetah-v4 study at 300k steps (1512.5 there): 4 envs, [128, 128], N 10, gamma 0.995, lambda 0.95, the head's variance 0.26"
  entry: *cheetah300k_t8
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: the study's trial 15 (at 100k, 200k and 300k steps: 856.0, 996.3, 950.0), and with N 20
_cheetah300k_t15: &cheetah300k_t15
  policy: MlpPolicy
  normalize: true
  n_envs: 4
  n_settle_steps: 5
  gamma: 0.995
  gae_lambda: 0.95
  learning_rate: 0.00173694
  actor_variances: [0.0553421, 0.0645265, 0.0606165]
  critic_variances: [0.155208, 0.185234, 0.185234]
  actor_lr_scales: [1.0, 0.000911955, 0.000601059]
  critic_lr_scales: [2.68746, 0.00245084, 0.00161532]
  policy_kwargs: {net_arch: [128, 128]}
mapprop_cheetah300k_t15:
  algo: mapprop
  about: "trial 15 of the HalfCheetah-v4 study at 300k steps (950.0 there): 4 envs, [128, 128], N 5, gamma 0.995, lambda 0.95, the head's variance 0.06"
  entry: *cheetah300k_t15
  runs: {HalfCheetah-v4: 1}
mapprop_cheetah300k_t15_n20:
  algo: mapprop
  about: "trial 15 of the HalfCheetah-v4 study at 300k steps with N 20"
  entry: {<<: *cheetah300k_t15, n_settle_steps: 20}
  runs: {HalfCheetah-v4: 3}
# Hopper-v4 and Walker2d-v4: their standing variants with the authors' critic rule (as HalfCheetah-v4's
# mapprop_hopper_t25_4envs_gamma099_n20_refcritic)
mapprop_hopper_t19_learnvar_4envs_refcritic:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned, 4 envs and critic_rule reference"
  entry: {<<: *hopper_t19, output_variance_lr_scale: 1.0, n_envs: 4, critic_rule: reference}
  runs: {Hopper-v4: 1}
mapprop_hopper_t25_learnvar_4envs_refcritic:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned, 4 envs and critic_rule reference"
  entry: {<<: *hopper_t25, output_variance_lr_scale: 1.0, n_envs: 4, critic_rule: reference}
  runs: {Walker2d-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule) with the critic's output layer learning: its
# rate 1e-3 or 1e-2 of the first layer's instead of 4e-6 (under that rule the output layer's update is the
# semi-gradient TD step on its mean, not a REINFORCE estimate)
mapprop_cheetah_refcritic_cout1e3:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule) with the critic's output rate 1e-3 of its first layer's"
  entry: {<<: *cheetah_ref, critic_lr_scales: [0.785438, 0.000103354, 0.001]}
  runs: {HalfCheetah-v4: 1}
mapprop_cheetah_refcritic_cout1e2:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule) with the critic's output rate 1e-2 of its first layer's"
  entry: {<<: *cheetah_ref, critic_lr_scales: [0.785438, 0.000103354, 0.01]}
  runs: {HalfCheetah-v4: 1}
# Pendulum-v1 and Swimmer-v4: their standing variants with the authors' critic rule
mapprop_pendulum_nsf8_refcritic:
  algo: mapprop
  about: "Pendulum-v1's standing variant (Hopper-v4's trial 19, gamma 0.9, the noise held over 8 steps) with critic_rule reference"
  entry: {<<: *pendulum_nsf8, critic_rule: reference}
  runs: {Pendulum-v1: 3}
mapprop_norm_4envs_refcritic:
  algo: mapprop
  about: "the library's defaults with the zoo's normalisation, 4 envs and critic_rule reference"
  entry: {<<: *swimmer_norm_4envs, critic_rule: reference}
  runs: {Swimmer-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule) with the zoo's PPO gamma 0.98 (with eq. 17's
# rule 0.98 lifted seeds 0 and 1: 2984.1 and 3869.8 against 2117.3 and 3116.1)
mapprop_cheetah_refcritic_gamma098:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule) with gamma 0.98"
  entry: &cheetah_ref098 {<<: *cheetah_ref, gamma: 0.98}
  runs: {HalfCheetah-v4: 3}
# HalfCheetah-v4: the same with gamma 0.97 (0.98 lifted seed 0 from 2203.3 to 3907.7)
mapprop_cheetah_refcritic_gamma097:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule) with gamma 0.97"
  entry: {<<: *cheetah_ref, gamma: 0.97}
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with a wider critic, [128, 128]
# (the actor's stays [64, 32]; the zoo's PPO there has [256, 256] for both)
mapprop_cheetah_refcritic_gamma098_vf128:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the critic's hidden layers [128, 128]"
  entry: {<<: *cheetah_ref098, policy_kwargs: {net_arch: {pi: [64, 32], vf: [128, 128]}}}
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with the critic's output rate 1e-2
# of its first layer's (at gamma 0.99: 2285.9 on seed 0 against 2203.3)
mapprop_cheetah_refcritic_gamma098_cout1e2:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the critic's output rate 1e-2 of its first layer's"
  entry: {<<: *cheetah_ref098, critic_lr_scales: [0.785438, 0.000103354, 0.01]}
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with the base rate 1.5x, 1.7e-3
# (its training returns still rise at 1M steps)
mapprop_cheetah_refcritic_gamma098_lr17:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the base rate 1.7e-3 instead of 1.13e-3"
  entry: {<<: *cheetah_ref098, learning_rate: 0.0017}
  runs: {HalfCheetah-v4: 3}
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with N 40, or with the Gaussian
# head's variance learned
mapprop_cheetah_refcritic_gamma098_n40:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with N 40"
  entry: {<<: *cheetah_ref098, n_settle_steps: 40}
  runs: {HalfCheetah-v4: 1}
mapprop_cheetah_refcritic_gamma098_learnvar:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the output variance learned"
  entry: {<<: *cheetah_ref098, output_variance_lr_scale: 1.0}
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with its base rate annealed linearly
# to 0 over the budget (the zoo's lin_ schedule), from 1.5x / 2x the standing rate
mapprop_cheetah_refcritic_gamma098_lin17:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with its base rate annealed linearly from 1.7e-3 to 0"
  entry: {<<: *cheetah_ref098, learning_rate: lin_0.0017}
  runs: {HalfCheetah-v4: 2}  # seed 1 only (a screen against the standing variant's 3940.4)
mapprop_cheetah_refcritic_gamma098_lin23:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with its base rate annealed linearly from 2.27e-3 to 0"
  entry: {<<: *cheetah_ref098, learning_rate: lin_0.00226548}
  runs: {HalfCheetah-v4: 2}  # seed 1 only (a screen against the standing variant's 3940.4)
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with relu hidden units (the zoo's
# PPO there has relu), or with the actor's hidden layers [128, 64]
mapprop_cheetah_refcritic_gamma098_relu:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with relu hidden units"
  entry: {<<: *cheetah_ref098, policy_kwargs: {net_arch: [64, 32], activation_fn: relu}}
  runs: {HalfCheetah-v4: 3}
mapprop_cheetah_refcritic_gamma098_pi128:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the actor's hidden layers [128, 64]"
  entry: {<<: *cheetah_ref098, policy_kwargs: {net_arch: {pi: [128, 64], vf: [64, 32]}}}
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with the actor's output layer at
# 1e-4 of its first layer's rate (5.5e-6 in the standing variant), or its second hidden layer at 1.3e-3 (1.3e-4)
mapprop_cheetah_refcritic_gamma098_aout1e4:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the actor's output rate 1e-4 of its first layer's"
  entry: {<<: *cheetah_ref098, actor_lr_scales: [1.0, 0.000131587, 0.0001]}
  runs: {HalfCheetah-v4: 1}
mapprop_cheetah_refcritic_gamma098_ah1e3:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the actor's second hidden layer's rate 1.3e-3 of its first layer's"
  entry: {<<: *cheetah_ref098, actor_lr_scales: [1.0, 0.00131587, 5.52517e-06]}
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with the actor's hidden variances
# a third or three times the Hopper-v4 trial's (0.0047, 0.0087)
mapprop_cheetah_refcritic_gamma098_hvar03:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the actor's hidden variances a third"
  entry: {<<: *cheetah_ref098, actor_variances: [0.00156715, 0.00289953, 0.127855]}
  runs: {HalfCheetah-v4: 1}
mapprop_cheetah_refcritic_gamma098_hvar3:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the actor's hidden variances three times"
  entry: {<<: *cheetah_ref098, actor_variances: [0.0141043, 0.0260958, 0.127855]}
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with the critic's first layer at
# twice its rate, or the actor's second hidden layer at a tenth (1.3e-5 of the first layer's: raising it to
# 1.3e-3 gave 1836.9 on seed 0, the output layer's to 1e-4 460.9)
mapprop_cheetah_refcritic_gamma098_c1x2:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the critic's first layer at twice its rate"
  entry: {<<: *cheetah_ref098, critic_lr_scales: [1.570876, 0.000103354, 4.33968e-06]}
  runs: {HalfCheetah-v4: 1}
mapprop_cheetah_refcritic_gamma098_ah1e5:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the actor's second hidden layer's rate 1.3e-5 of its first layer's"
  entry: {<<: *cheetah_ref098, actor_lr_scales: [1.0, 0.0000131587, 5.52517e-06]}
  runs: {HalfCheetah-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with the actor's first layer alone
# at 1.5 times its rate (the base rate 1.5x, every layer's, gave 3437.5 over seeds 0-2)
mapprop_cheetah_refcritic_gamma098_a1x15:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the actor's first layer at 1.5 times its rate"
  entry: {<<: *cheetah_ref098, actor_lr_scales: [1.5, 0.000131587, 5.52517e-06]}
  runs: {HalfCheetah-v4: 1}
# Hopper-v4 and Walker2d-v4: their standing variants trained without the alive bonus (the reward offset by -1,
# as the zoo's ARS trains there: alive_bonus_offset -1); their returns, and the final evaluation, are the
# task's own. Hopper-v4's standing variant ends at about 1000, standing still through the episode
mapprop_hopper_t19_learnvar_4envs_offset:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 4 envs, trained with the reward offset by -1"
  entry: &hopper_offset {<<: *hopper_t19_learnvar_4envs, env_wrapper: [{sb3_mapprop.common.wrappers.RewardOffset: {offset: -1.0}}]}
  runs: {Hopper-v4: 3}
mapprop_walker_t25_learnvar_4envs_offset:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned and 4 envs, trained with the reward offset by -1"
  entry: {<<: *walker_t25_learnvar_4envs, env_wrapper: [{sb3_mapprop.common.wrappers.RewardOffset: {offset: -1.0}}]}
  runs: {Walker2d-v4: 3}
# Hopper-v4: trained without the alive bonus (as above) and relu hidden units
mapprop_hopper_offset_relu:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 4 envs, trained with the reward offset by -1, and relu hidden units"
  entry: {<<: *hopper_offset, policy_kwargs: {net_arch: [64, 32], activation_fn: relu}}
  runs: {Hopper-v4: 1}
# Hopper-v4: trained without the alive bonus, with trial 19's own 2 envs (seed 0 gave 2003.2 there with the
# alive bonus), or with gamma 0.99
mapprop_hopper_offset_2envs:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned, trained with the reward offset by -1 (2 envs)"
  entry: {<<: *hopper_offset, n_envs: 2}
  runs: {Hopper-v4: 1}
mapprop_hopper_offset_gamma099:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 4 envs, trained with the reward offset by -1, gamma 0.99"
  entry: {<<: *hopper_offset, gamma: 0.99}
  runs: {Hopper-v4: 1}
# Swimmer-v4: its standing variant with gamma 0.999, between the defaults' 0.98 and the zoo's 0.9999 (whose
# critic's value runs away)
mapprop_norm_4envs_gamma0999:
  algo: mapprop
  about: "the library's defaults with the zoo's normalisation, 4 envs and gamma 0.999"
  entry: {<<: *swimmer_norm_4envs, gamma: 0.999}
  runs: {Swimmer-v4: 1}
# HalfCheetah-v4: the standing variant (the authors' critic rule, gamma 0.98) with the critic's hidden variances
# a third or three times the Hopper-v4 trial's (0.0098, 0.093)
mapprop_cheetah_refcritic_gamma098_cvar03:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the critic's hidden variances a third"
  entry: {<<: *cheetah_ref098, critic_variances: [0.00325793, 0.0311064, 0.0933193]}
  runs: {HalfCheetah-v4: 1}
mapprop_cheetah_refcritic_gamma098_cvar3:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with the critic's hidden variances three times"
  entry: {<<: *cheetah_ref098, critic_variances: [0.0293213, 0.279958, 0.0933193]}
  runs: {HalfCheetah-v4: 1}
# Hopper-v4: its standing variant (no alive bonus) with N 20, or trained with half the alive bonus (the reward
# offset by -0.5: standing still pays 0.5 a step instead of 1 or 0)
mapprop_hopper_offset_n20:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 4 envs, trained with the reward offset by -1, N 20"
  entry: {<<: *hopper_offset, n_settle_steps: 20}
  runs: {Hopper-v4: 1}
mapprop_hopper_offset05:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 4 envs, trained with the reward offset by -0.5"
  entry: {<<: *hopper_t19_learnvar_4envs, env_wrapper: [{sb3_mapprop.common.wrappers.RewardOffset: {offset: -0.5}}]}
  runs: {Hopper-v4: 3}
# HalfCheetah-v4: the standing variant with 8 envs (each update averages 8 envs' steps) or gamma 0.985
mapprop_cheetah_refcritic_gamma098_8envs:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with 8 envs"
  entry: {<<: *cheetah_ref098, n_envs: 8}
  runs: {HalfCheetah-v4: 1}
mapprop_cheetah_refcritic_gamma0985:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule) with gamma 0.985"
  entry: {<<: *cheetah_ref, gamma: 0.985}
  runs: {HalfCheetah-v4: 1}
# Walker2d-v4: its standing variant with relu hidden units
mapprop_walker_relu:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned and 4 envs, relu hidden units"
  entry: {<<: *walker_t25_learnvar_4envs, policy_kwargs: {net_arch: [64, 32], activation_fn: relu}}
  runs: {Walker2d-v4: 3}
# Swimmer-v4 and Hopper-v4: a linear actor (no hidden layers: REINFORCE on one Gaussian layer, ARS's policy
# there), the critic as in the standing variants; Hopper-v4's one layer learns at the first layer's rate
mapprop_swimmer_linear:
  algo: mapprop
  about: "the library's defaults with the zoo's normalisation, 4 envs and a linear actor (net_arch pi [])"
  entry: &swimmer_linear {<<: *swimmer_norm_4envs, policy_kwargs: {net_arch: {pi: [], vf: [64, 32]}}}
  runs: {Swimmer-v4: 1}
mapprop_hopper_offset_linear:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 4 envs, trained with the reward offset by -1, a linear actor"
  entry: &hopper_linear {<<: *hopper_offset, policy_kwargs: {net_arch: {pi: [], vf: [64, 32]}}, actor_variances: [0.522339], actor_lr_scales: [1.0]}
  runs: {Hopper-v4: 1}
# Hopper-v4: the linear actor's layer at three times the rate (its training returns rose steadily to 1M steps)
mapprop_hopper_offset_linear_lr3:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 4 envs, trained with the reward offset by -1, a linear actor at 3 times the rate"
  entry: {<<: *hopper_linear, actor_lr_scales: [3.0]}
  runs: {Hopper-v4: 1}
# Swimmer-v4: its standing variant with the authors' critic rule (semi-gradient TD on the output mean, as A2C's
# and PPO's critics learn) at the zoo's Swimmer gamma 0.9999 (with eq. 17's rule the critic's value runs away)
mapprop_norm_4envs_refcritic_gamma09999:
  algo: mapprop
  about: "the library's defaults with the zoo's normalisation, 4 envs, critic_rule reference and gamma 0.9999"
  entry: {<<: *swimmer_norm_4envs, critic_rule: reference, gamma: 0.9999}
  runs: {Swimmer-v4: 1}
# Walker2d-v4: the standing variant (relu) trained with half the alive bonus (the reward offset by -0.5): its
# seeds 0 and 1 stand still through the episode (956.7-1081.2 over their evaluation episodes), and without
# the bonus (the offset -1) softplus units learned to fall at once
mapprop_walker_relu_offset05:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned and 4 envs, relu hidden units, trained with the reward offset by -0.5"
  entry: {<<: *walker_t25_learnvar_4envs, policy_kwargs: {net_arch: [64, 32], activation_fn: relu}, env_wrapper: [{sb3_mapprop.common.wrappers.RewardOffset: {offset: -0.5}}]}
  runs: {Walker2d-v4: 2}
# Walker2d-v4: the standing variant (relu) with the learned head's variance started at 0.5 (Hopper-v4's trial
# 19's 0.52) instead of 0.13: more exploration against standing still; Swimmer-v4: its standing variant with
# relu hidden units
mapprop_walker_relu_outvar05:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned from 0.5 and 4 envs, relu hidden units"
  entry: {<<: *walker_t25_learnvar_4envs, policy_kwargs: {net_arch: [64, 32], activation_fn: relu}, actor_variances: [0.00470144, 0.00869859, 0.5]}
  runs: {Walker2d-v4: 1}
mapprop_swimmer_relu:
  algo: mapprop
  about: "the library's defaults with the zoo's normalisation, 4 envs and relu hidden units"
  entry: {<<: *swimmer_norm_4envs, policy_kwargs: {net_arch: [64, 32], activation_fn: relu}}
  runs: {Swimmer-v4: 1}
# HalfCheetah-v4, Hopper-v4 and Walker2d-v4: their standing variants with lambda 0.98 (the zoo's PPO Swimmer
# lambda; 0.9 did worse than 0.95 on HalfCheetah-v4), and the critic's rates apart from the actor's: three times
# the standing variants' on Hopper-v4 and Walker2d-v4 (a critic that follows the returns faster)
mapprop_cheetah_lambda098:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with lambda 0.98"
  entry: {<<: *cheetah_ref098, gae_lambda: 0.98}
  runs: {HalfCheetah-v4: 1}
mapprop_hopper_offset_lambda098:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 4 envs, trained with the reward offset by -1, lambda 0.98"
  entry: {<<: *hopper_offset, gae_lambda: 0.98}
  runs: {Hopper-v4: 1}
mapprop_hopper_offset_critic3x:
  algo: mapprop
  about: "Hopper-v4's trial 19 with the output variance learned and 4 envs, trained with the reward offset by -1, the critic's rates three times"
  entry: {<<: *hopper_offset, critic_lr_scales: [2.760873, 0.0856071, 0.0093741]}
  runs: {Hopper-v4: 1}
mapprop_walker_relu_critic3x:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned and 4 envs, relu hidden units, the critic's rates three times"
  entry: {<<: *walker_t25_learnvar_4envs, policy_kwargs: {net_arch: [64, 32], activation_fn: relu}, critic_lr_scales: [2.356314, 0.000310062, 1.301904e-05]}
  runs: {Walker2d-v4: 1}
mapprop_walker_relu_lambda098:
  algo: mapprop
  about: "Hopper-v4's trial 25 with the output variance learned and 4 envs, relu hidden units, lambda 0.98"
  entry: {<<: *walker_t25_learnvar_4envs, policy_kwargs: {net_arch: [64, 32], activation_fn: relu}, gae_lambda: 0.98}
  runs: {Walker2d-v4: 1}
# HalfCheetah-v4, Walker2d-v4 and Hopper-v4: their standing variants with a variance learned per action
# dimension (output_variance_per_action, as SB3's diagonal Gaussian) instead of one shared by them
mapprop_cheetah_var_per_action:
  algo: mapprop
  about: "HalfCheetah-v4's standing variant (the authors' critic rule, gamma 0.98) with a variance learned per action dimension"
  entry: {<<: *cheetah_ref098, output_variance_lr_scale: 1.0, output_variance_per_action: true}
  runs: {HalfCheetah-v4: 1}
mapprop_walker_relu_var_per_action:
  algo: mapprop
  about: "Hopper-v4's trial 25 with 4 envs, relu hidden units and a variance learned per action dimension"
  entry: {<<: *walker_t25_learnvar_4envs, policy_kwargs: {net_arch: [64, 32], activation_fn: relu}, output_variance_per_action: true}
  runs: {Walker2d-v4: 3}
mapprop_hopper_offset_var_per_action:
  algo: mapprop
  about: "Hopper-v4's trial 19 with 4 envs, trained with the reward offset by -1, and a variance learned per action dimension"
  entry: {<<: *hopper_offset, output_variance_per_action: true}
  runs: {Hopper-v4: 1}
