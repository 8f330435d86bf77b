"""RewardOffset: the training reward shifted, the logged and evaluated returns the task's own."""

import argparse
import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_mapprop import MAPProp
from sb3_mapprop.common.wrappers import RewardOffset

HYPERPARAMS = Path(__file__).resolve().parent.parent / "hyperparams" / "mapprop.yml"
OFFSET = {"sb3_mapprop.common.wrappers.RewardOffset": {"offset": -1.0}}


def test_every_reward_is_offset():
    env = RewardOffset(gym.make("Pendulum-v1"), offset=2.5)
    plain = gym.make("Pendulum-v1")
    env.reset(seed=3)
    plain.reset(seed=3)
    for _ in range(5):
        action = np.array([0.4], dtype=np.float32)
        assert env.step(action)[1] == pytest.approx(plain.step(action)[1] + 2.5)
    # a partial, not a closure: the env goes to SubprocVecEnv's workers
    assert pickle.loads(pickle.dumps(env.func))(1.0) == 3.5


@pytest.mark.parametrize("offset", [float("nan"), float("inf"), "minus one", None])
def test_bad_offset_is_refused_by_name(offset):
    with pytest.raises(ValueError, match="offset must be a finite number, got"):
        RewardOffset(gym.make("CartPole-v1"), offset=offset)


def test_monitor_inside_keeps_the_tasks_returns_for_logs_and_evaluate_policy():
    # CartPole's +1 per step offset by -1: the agent learns from 0s, the Monitor records the lengths
    env = make_vec_env("CartPole-v1", n_envs=2, seed=0, wrapper_class=RewardOffset, wrapper_kwargs={"offset": -1.0})
    model = MAPProp("MlpPolicy", env, n_steps=8, n_settle_steps=2, seed=0).learn(160)
    assert np.all(model.rollout_buffer.rewards == 0.0)
    infos = list(model.ep_info_buffer)
    assert infos and all(info["r"] == info["l"] for info in infos)
    returns, lengths = evaluate_policy(model, env, n_eval_episodes=3, return_episode_rewards=True)
    assert returns == [float(n) for n in lengths] and min(lengths) > 0


def test_the_zoos_env_wrapper_puts_it_outside_the_monitor(tmp_path):
    import rl_zoo3.train

    from sb3_mapprop.zoo import register

    register()
    args = argparse.Namespace(algo="mapprop", env="CartPole-v1", seed=0)
    manager = rl_zoo3.train.ExperimentManager(
        args, "mapprop", "CartPole-v1", str(tmp_path), n_timesteps=64, seed=0, verbose=0, eval_freq=-1,
        config=str(HYPERPARAMS), hyperparams={"env_wrapper": [OFFSET], "n_envs": 1},
    )  # fmt: skip
    model, _ = manager.setup_experiment()
    try:
        wrapped = model.get_env().envs[0]
        assert isinstance(wrapped, RewardOffset) and wrapped.offset == -1.0
        assert type(wrapped.env).__name__ == "Monitor"
        model.learn(64)
        assert np.all(model.rollout_buffer.rewards == 0.0)
    finally:
        model.get_env().close()  # the Monitor's CSV file
