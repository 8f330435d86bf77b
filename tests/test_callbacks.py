"""SB3 tooling: callbacks, VecNormalize, evaluation, checkpoints, the progress bar."""

import numpy as np
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecNormalize

from sb3_mapprop import MAPProp


def test_sb3_tooling(tmp_path):
    env = VecNormalize(make_vec_env("CartPole-v1", n_envs=2, seed=0))
    eval_env = VecNormalize(make_vec_env("CartPole-v1", n_envs=1, seed=1), training=False)
    callbacks = [
        EvalCallback(eval_env, eval_freq=50, n_eval_episodes=2, log_path=str(tmp_path)),
        CheckpointCallback(save_freq=50, save_path=str(tmp_path / "ckpt")),
    ]
    model = MAPProp("MlpPolicy", env, n_steps=5, seed=0).learn(200, callback=callbacks, progress_bar=True)
    assert (tmp_path / "evaluations.npz").exists()
    assert list((tmp_path / "ckpt").glob("*.zip"))
    mean, _std = evaluate_policy(model, model.get_env(), n_eval_episodes=3)
    assert np.isfinite(mean) and mean > 0
