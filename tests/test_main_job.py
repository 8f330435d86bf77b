"""The README's main job as a new user sees it: a progress bar, a log table at a human rate, a summary at the end."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_mapprop.zoo import LOG_EVERY_STEPS, log_interval_for

ROOT = Path(__file__).resolve().parent.parent
TRAIN = [sys.executable, str(ROOT / "train.py")]
SMALL = ["-params", "n_envs:1", "n_settle_steps:2", "policy_kwargs:dict(net_arch=[8])", "actor_variances:[0.03,0.1]",
         "critic_variances:[0.03,0.1]", "actor_lr_scales:[1.0,0.001]", "actor_lr_scales_end:[0.1,0.0001]",
         "critic_lr_scales:[2.0,0.002]", "critic_lr_scales_end:[0.2,0.0002]"]  # fmt: skip


def run(args, cwd):
    proc = subprocess.run([*TRAIN, *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout + proc.stderr


def tables(out):
    """The steps at which SB3 printed its log table."""
    return [int(m) for m in re.findall(r"\|\s+total_timesteps\s+\|\s+(\d+)\s+\|", out)]


def test_progress_bar_by_default_and_user_flags_override(train_module):
    train = train_module
    assert "--progress" in train.train_args(["--env", "CartPole-v1"])
    assert "--progress" not in train.train_args(["--env", "CartPole-v1", "--no-progress"])
    assert "--no-progress" not in train.train_args(["--env", "CartPole-v1", "--no-progress"])  # not a zoo flag
    assert train.train_args(["--env", "CartPole-v1", "-P"]).count("-P") == 1
    assert "--progress" not in train.train_args(["--env", "CartPole-v1", "-P"])
    assert "--progress" not in train.train_args(["--env", "CartPole-v1", "-optimize"])  # trials print per trial
    args = train.train_args(["-a", "ppo", "--env", "CartPole-v1"])  # -a is --algo: no MAPProp config for ppo
    assert "--conf-file" not in args and "--algo" not in args


def test_stochastic_eval_flag_reaches_the_experiment_manager(monkeypatch, tmp_path, train_module):
    import argparse

    import rl_zoo3.train

    from sb3_mapprop import zoo

    train = train_module
    monkeypatch.setattr(zoo, "STOCHASTIC_EVAL", False)
    args = train.train_args(["--env", "MountainCarContinuous-v0", "--stochastic-eval"])
    assert "--stochastic-eval" not in args and zoo.STOCHASTIC_EVAL
    zoo.register()
    namespace = argparse.Namespace(algo="mapprop", env="MountainCarContinuous-v0", seed=0)
    manager = rl_zoo3.train.ExperimentManager(namespace, "mapprop", "MountainCarContinuous-v0", str(tmp_path), n_timesteps=10)
    assert manager.deterministic_eval is False
    monkeypatch.setattr(zoo, "STOCHASTIC_EVAL", False)
    manager = rl_zoo3.train.ExperimentManager(namespace, "mapprop", "MountainCarContinuous-v0", str(tmp_path), n_timesteps=10)
    assert manager.deterministic_eval is True


@pytest.mark.parametrize(("n_envs", "n_steps", "expected"), [(1, 1, 2000), (2, 1, 1000), (4, 8, 62), (1, 4096, 1)])
def test_log_interval_is_about_every_2000_env_steps(n_envs, n_steps, expected):
    assert LOG_EVERY_STEPS == 2000
    assert log_interval_for(n_envs, n_steps) == expected


def test_main_job_logs_every_2000_steps_with_progress_bar_and_summary(tmp_path):
    out = run(["--env", "CartPole-v1", "-n", "4480", "--eval-freq", "1500", "--eval-episodes", "2", "-f", "logs",
               "--seed", "0", *SMALL], tmp_path)  # fmt: skip
    # the log table about every 2000 steps: every 31 rollouts of the YAML's 64 steps (SB3's default, 100
    # rollouts, would print none), and the EvalCallback's own table after each evaluation
    every = log_interval_for(1, 64) * 64
    assert every == 1984
    assert tables(out) == [1500, every, 3000, 2 * every]  # 4480 steps: 70 whole rollouts
    assert "4,480/4,480" in out  # rich's progress bar, without -P
    summary = [line for line in out.splitlines() if line.startswith("Done: ")]
    assert len(summary) == 1, out[-2000:]
    match = re.fullmatch(
        r"Done: (\d+) episodes, 4480 steps in \d+m\d\ds; evaluation return \(2 episodes\): final (-?[\d.]+), "
        r"best (-?[\d.]+); model saved to (\S+), best model to (\S+)",
        summary[0],
    )
    assert match, summary[0]
    episodes, final, best = int(match[1]), float(match[2]), float(match[3])
    monitor = (tmp_path / "logs" / "mapprop" / "CartPole-v1_1" / "0.monitor.csv").read_text().splitlines()
    assert episodes == len(monitor) - 2  # the monitor's header lines
    evaluations = __import__("numpy").load(tmp_path / "logs" / "mapprop" / "CartPole-v1_1" / "evaluations.npz")
    means = evaluations["results"].mean(axis=1)
    assert (final, best) == (pytest.approx(means[-1], abs=0.05), pytest.approx(means.max(), abs=0.05))
    assert match[4] == "logs/mapprop/CartPole-v1_1/CartPole-v1.zip" and (tmp_path / match[4]).exists()
    assert (tmp_path / match[5]).exists()


def test_user_log_interval_and_no_progress_override(tmp_path):
    out = run(["--env", "CartPole-v1", "-n", "300", "--eval-freq", "-1", "--log-interval", "2", "--no-progress",
               "-f", "logs", *SMALL], tmp_path)  # fmt: skip
    assert tables(out) == [128, 256]  # every 2 rollouts of 64 steps (SB3's log_interval counts rollouts)
    assert "300/300" not in out
    assert "no evaluation ran" in next(line for line in out.splitlines() if line.startswith("Done: "))
