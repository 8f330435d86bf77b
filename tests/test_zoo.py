"""train.py and the RL Zoo: training flags, TensorBoard, enjoy, plots, Optuna tuning (sqlite and PostgreSQL)."""

import copy
import importlib.util
import math
import os
import pickle
import signal
import stat
import subprocess
import sys
import time
import warnings
from pathlib import Path
from urllib.parse import urlsplit

import gymnasium as gym
import numpy as np
import optuna
import pytest
import yaml
from optuna.distributions import CategoricalDistribution, FloatDistribution
from optuna.trial import FixedTrial
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_mapprop import AsyncMAPProp, MAPProp
from sb3_mapprop.zoo import (
    N_ENVS_CHOICES,
    RETRY_CLAIM_PREFIX,
    convert_mapprop_params,
    rdb_storage,
    redact,
    sample_mapprop_params,
    write_report,
)

ROOT = Path(__file__).resolve().parent.parent
TRAIN = [sys.executable, str(ROOT / "train.py")]
POSTGRES_URL = os.environ.get("MAPPROP_TEST_POSTGRES_URL")


def run(args, cwd, timeout=300, env=None):
    proc = subprocess.run([*TRAIN, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout + proc.stderr


# the sampler's search space: first-layer values and per-layer ratios on log scales, the rest categorical
SEARCH_SPACE = {
    "var1": FloatDistribution(1e-3, 0.3, log=True),
    "var_ratio": FloatDistribution(1.0, 10.0, log=True),
    "critic_var1": FloatDistribution(1e-3, 0.3, log=True),
    "critic_var_ratio": FloatDistribution(1.0, 10.0, log=True),
    "lr": FloatDistribution(1e-3, 5e-2, log=True),
    "lr_decay": FloatDistribution(1e-4, 1e-1, log=True),
    "lr_decay_out": FloatDistribution(1e-4, 1.0, log=True),
    "critic_lr_mult": FloatDistribution(0.5, 4.0, log=True),
    "n_settle_steps": CategoricalDistribution([5, 10, 20, 40]),
    "temperature": FloatDistribution(0.5, 8.0, log=True),
    "gae_lambda": CategoricalDistribution([0.8, 0.9, 0.95, 0.97, 0.99]),
    "gamma": CategoricalDistribution([0.95, 0.98, 0.99, 0.995]),
    "n_envs": CategoricalDistribution(N_ENVS_CHOICES),
}
PASSED_THROUGH = ("n_settle_steps", "temperature", "gae_lambda", "gamma")


def expected_kwargs(p):
    """What MAPProp must get for the sampled values ``p``, written out: variances grow by the ratio past
    the first layer, rates shrink by lr_decay to the second layer and by lr_decay_out from it to the output, the
    critic's rates are the actor's times the multiplier."""
    v, r, cv, cr = p["var1"], p["var_ratio"], p["critic_var1"], p["critic_var_ratio"]
    d, o, m = p["lr_decay"], p["lr_decay_out"], p["critic_lr_mult"]
    return {
        "learning_rate": p["lr"],
        "actor_variances": [v, v * r, v * r],
        "critic_variances": [cv, cv * cr, cv * cr],
        "actor_lr_scales": [1.0, d, d * o],
        "critic_lr_scales": [m, m * d, m * d * o],
        **{key: p[key] for key in PASSED_THROUGH},
    }


@pytest.mark.filterwarnings("error")  # FixedTrial warns about a value outside its declared range
def test_sampler_kwargs_follow_the_sampled_values():
    values = {"var1": 0.02, "var_ratio": 3.0, "critic_var1": 0.005, "critic_var_ratio": 7.0, "lr": 0.01,
              "lr_decay": 0.05, "lr_decay_out": 0.2, "critic_lr_mult": 2.5, "n_settle_steps": 10, "temperature": 2.0,
              "gae_lambda": 0.9, "gamma": 0.98, "n_envs": 2}  # fmt: skip
    kwargs = sample_mapprop_params(FixedTrial(values), n_actions=0, n_envs=1, additional_args={})
    assert set(kwargs) == set(expected_kwargs(values))  # the raw draws and n_envs (read by the zoo) do not reach MAPProp
    assert kwargs["actor_variances"] == pytest.approx([0.02, 0.06, 0.06])
    assert kwargs["critic_variances"] == pytest.approx([0.005, 0.035, 0.035])
    assert kwargs["actor_lr_scales"] == pytest.approx([1.0, 0.05, 0.01])
    assert kwargs["critic_lr_scales"] == pytest.approx([2.5, 0.125, 0.025])
    assert kwargs["learning_rate"] == 0.01
    assert {k: kwargs[k] for k in PASSED_THROUGH} == {k: values[k] for k in PASSED_THROUGH}

    # the kwargs build a MAPProp that uses them: per-layer rates, settle steps (half the variance), head
    model = MAPProp("MlpPolicy", "CartPole-v1", **kwargs)
    assert model.layer_learning_rates("actor") == pytest.approx([0.01, 5e-4, 1e-4])
    assert model.layer_learning_rates("critic") == pytest.approx([0.025, 1.25e-3, 2.5e-4])
    assert model.policy.actor.hidden_variances == pytest.approx([0.02, 0.06])
    assert model.policy.critic.hidden_variances == pytest.approx([0.005, 0.035])
    assert model.policy.critic.head.variance == pytest.approx(0.035)
    assert model.settle_step_sizes("critic") == pytest.approx([0.0025, 0.0175])
    assert model.policy.actor.head.temperature == 2.0
    # n_steps is not sampled: online it changes nothing learned, and the default rollout length applies
    assert (model.n_settle_steps, model.gamma, model.gae_lambda, model.n_steps) == (10, 0.98, 0.9, 64)


@pytest.mark.filterwarnings("error")
def test_sampler_with_box_actions_draws_the_gaussian_variance_and_the_widths_not_the_temperature():
    values = {"var1": 0.02, "var_ratio": 3.0, "critic_var1": 0.005, "critic_var_ratio": 7.0, "lr": 0.01,
              "lr_decay": 0.05, "lr_decay_out": 0.2, "critic_lr_mult": 2.5, "n_settle_steps": 10, "out_var": 0.25,
              "net_arch": "64-64", "output_variance_lr_scale": 0.3, "critic_rule": "reference", "gae_lambda": 0.9,
              "gamma": 0.9, "n_envs": 1}  # fmt: skip
    kwargs = sample_mapprop_params(FixedTrial(values), n_actions=1, n_envs=1, additional_args={})
    assert "temperature" not in kwargs
    assert kwargs["gamma"] == 0.9  # the wider choice of Box actions (FixedTrial warns, an error here, off its choices)
    assert kwargs["actor_variances"] == pytest.approx([0.02, 0.06, 0.25])  # the head's own variance
    assert kwargs["critic_variances"] == pytest.approx([0.005, 0.035, 0.035])
    assert kwargs["policy_kwargs"] == {"net_arch": [64, 64]}
    model = MAPProp("MlpPolicy", "Pendulum-v1", **kwargs)
    assert model.policy.actor.head.variance == pytest.approx(0.25)
    assert model.output_variance_lr_scale == 0.3  # the head's variance learned from there
    assert model.critic_rule == "reference"
    assert model.policy.actor.hidden_sizes == model.policy.critic.hidden_sizes == [64, 64]
    # the stored trial converts back to what it ran (``--trial-id``, the best-trial entry)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1))
    trial = study.ask()
    drawn = sample_mapprop_params(trial, n_actions=3, n_envs=1, additional_args={})
    study.tell(trial, 0.0)
    assert set(study.trials[0].params) == (set(SEARCH_SPACE) - {"temperature"}) | {
        "out_var",
        "net_arch",
        "output_variance_lr_scale",
        "critic_rule",
    }
    assert convert_mapprop_params(study.trials[0].params) == drawn


def test_a_study_with_trials_that_drew_n_steps_goes_on_with_the_sampler():
    """Studies whose trials drew n_steps (0.1.0's sampler): TPE goes on from their trials (a parameter absent
    from later trials is allowed), and the new trials do not draw it."""
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(n_startup_trials=2, seed=0), direction="maximize")
    for value in range(4):  # trials as 0.1.0's sampler made them
        trial = study.ask()
        sample_mapprop_params(trial, n_actions=0, n_envs=1, additional_args={})
        trial.suggest_categorical("n_steps", [1, 2, 4, 8])
        study.tell(trial, float(value))
    for _ in range(3):
        trial = study.ask()
        kwargs = sample_mapprop_params(trial, n_actions=0, n_envs=1, additional_args={})
        study.tell(trial, 1.0)
        assert "n_steps" not in trial.params and "n_steps" not in kwargs
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)


def test_sampler_in_a_real_study_draws_the_declared_space_and_converts_like_trial_loading():
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0), direction="maximize")
    for _ in range(40):
        trial = study.ask()
        # the ExperimentManager draws n_envs first, with its own call: the sampler's must be the same distribution
        n_envs = trial.suggest_categorical("n_envs", N_ENVS_CHOICES)
        kwargs = sample_mapprop_params(trial, n_actions=0, n_envs=n_envs, additional_args={})
        study.tell(trial, 0.0)
        frozen = study.trials[-1]
        assert frozen.distributions == SEARCH_SPACE
        for name, value in frozen.params.items():
            assert SEARCH_SPACE[name]._contains(SEARCH_SPACE[name].to_internal_repr(value)), (name, value)
        expected = expected_kwargs(frozen.params)
        assert set(kwargs) == set(expected)
        for key, value in expected.items():
            assert kwargs[key] == pytest.approx(value), key
        # `--trial-id` / best-trial loading converts the stored params: it must rebuild what the trial ran
        assert convert_mapprop_params(frozen.params) == kwargs
    draws = [t.params for t in study.trials]
    assert len({d["var_ratio"] for d in draws}) == len(draws)  # sampled, not fixed
    for name, dist in SEARCH_SPACE.items():  # 40 random draws cover the spread of every range
        if isinstance(dist, FloatDistribution):
            lo, hi = np.log(dist.low), np.log(dist.high)
            logs = np.log([d[name] for d in draws])
            assert logs.min() < lo + 0.25 * (hi - lo) and logs.max() > hi - 0.25 * (hi - lo), name


def test_train_with_zoo_flags_then_tensorboard_enjoy_and_plot(tmp_path):
    out = run(
        [
            "--env",
            "CartPole-v1",
            "-n",
            "600",
            "--seed",
            "3",
            "-f",
            "logs",
            "--tensorboard-log",
            "tb",
            "--eval-freq",
            "300",
            "--eval-episodes",
            "2",
            "--save-freq",
            "300",
            "-P",
            "--log-interval",
            "2",
            "-params",
            "n_settle_steps:5",
            "--env-kwargs",
            "sutton_barto_reward:False",
        ],
        tmp_path,
    )  # fmt: skip  (--log-interval 2: every 2 rollouts of the YAML's 64 steps; the default would log nothing in 600 steps)
    assert "n_settle_steps" in out
    run_dir = tmp_path / "logs" / "mapprop" / "CartPole-v1_1"
    assert (run_dir / "CartPole-v1.zip").exists() and (run_dir / "evaluations.npz").exists()
    assert list(run_dir.glob("rl_model_*_steps.zip"))
    config = (run_dir / "CartPole-v1" / "config.yml").read_text()
    assert "n_settle_steps" in config and "actor_variances" in config

    # TensorBoard: SB3's scalars and MAPProp's own train/ keys, read back with tensorboard's reader
    events = next((tmp_path / "tb" / "CartPole-v1").glob("MAPProp_*"))
    acc = EventAccumulator(str(events))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    expected = {"rollout/ep_rew_mean", "time/fps", "train/actor_update_norm", "train/critic_update_norm",
                "train/mean_advantage", "train/explained_variance", "train/learning_rate",
                "train/settle_residual_actor", "train/settle_residual_critic"}  # fmt: skip
    assert expected <= tags, expected - tags
    for tag in expected - {"train/explained_variance"}:
        assert all(math.isfinite(e.value) for e in acc.Scalars(tag)), tag

    out = run(["enjoy", "--env", "CartPole-v1", "-f", "logs", "--no-render", "-n", "200"], tmp_path)
    assert "Mean reward" in out or "Atari Episode Score" in out or "Episode Reward" in out
    run(["plot", "-a", "mapprop", "-e", "CartPole-v1", "-f", "logs", "-x", "episodes", "--output", "curve.png"], tmp_path)
    assert (tmp_path / "curve.png").stat().st_size > 1000


def test_the_asynchronous_variant_trains_evaluates_and_enjoys_through_the_zoo(tmp_path):
    """``--algo mapprop_async``: AsyncMAPProp, hyperparams/mapprop_async.yml (Table 4), the stateful policy in the zoo's
    EvalCallback and enjoy (both pass the state back), TensorBoard's train/ keys."""
    run(
        ["--algo", "mapprop_async", "--env", "CartPole-v1", "-n", "200", "--seed", "1", "-f", "logs",
         "--tensorboard-log", "tb", "--eval-freq", "100", "--eval-episodes", "2", "--log-interval", "50",
         "-params", "n_settle_steps:3"],
        tmp_path,
    )  # fmt: skip
    run_dir = tmp_path / "logs" / "mapprop_async" / "CartPole-v1_1"
    assert (run_dir / "evaluations.npz").exists()
    config = (run_dir / "CartPole-v1" / "config.yml").read_text()
    assert "0.997" in config  # Table 4's lambda
    model = AsyncMAPProp.load(run_dir / "CartPole-v1.zip")
    assert model.policy.is_stateful and model.n_settle_steps == 3
    acc = EventAccumulator(str(next((tmp_path / "tb" / "CartPole-v1").glob("MAPProp_*"))))
    acc.Reload()
    assert {"train/actor_update_norm", "train/mean_advantage", "rollout/ep_rew_mean"} <= set(acc.Tags()["scalars"])
    out = run(["enjoy", "--algo", "mapprop_async", "--env", "CartPole-v1", "-f", "logs", "--no-render", "-n", "50"], tmp_path)
    assert "Traceback" not in out


def test_the_tuned_settings_train_through_the_zoo(tmp_path):
    """``--algo mapprop_tuned``: hyperparams/mapprop_tuned.yml, its wrappers applied (observations rescaled)."""
    run(["--algo", "mapprop_tuned", "--env", "MountainCarContinuous-v0", "-n", "256", "-f", "logs", "--eval-freq", "-1"],
        tmp_path)  # fmt: skip
    run_dir = tmp_path / "logs" / "mapprop_tuned" / "MountainCarContinuous-v0_1"
    assert "RescaleObservation" in (run_dir / "MountainCarContinuous-v0" / "config.yml").read_text()
    model = MAPProp.load(run_dir / "MountainCarContinuous-v0.zip")
    assert model.num_timesteps == 256 and model.critic_rule == "reference"


# the zoo's own keys in a hyperparameter file entry (the rest are MAPProp's keyword arguments)
ZOO_KEYS = {"n_timesteps", "policy", "n_envs", "env_wrapper", "normalize"}


@pytest.mark.parametrize("name", ["mapprop.yml", "mapprop_tuned.yml"])
def test_every_yaml_entry_builds_the_model_it_says(name):
    """Each entry's settings are MAPProp's own keywords and reach the model (a typo'd key would fail here,
    not after a long run)."""

    import yaml

    for env_id, hp in yaml.safe_load((ROOT / "hyperparams" / name).read_text()).items():
        if env_id.startswith("LunarLander") and importlib.util.find_spec("Box2D") is None:
            continue
        if "mujoco" in str(gym.spec(env_id).entry_point) and importlib.util.find_spec("mujoco") is None:
            continue  # the mujoco extra is not installed
        model = MAPProp(hp["policy"], env_id, **{k: v for k, v in hp.items() if k not in ZOO_KEYS})
        for key in ("gamma", "gae_lambda", "n_steps", "n_settle_steps"):
            assert key not in hp or getattr(model, key) == hp[key], (env_id, key)
        if "actor_variances" in hp:
            assert model.policy.actor.hidden_variances == pytest.approx(hp["actor_variances"][:-1]), env_id
        if "critic_lr_scales" in hp and isinstance(hp.get("learning_rate"), float):
            expected = [hp["learning_rate"] * s for s in hp["critic_lr_scales"]]
            assert model.layer_learning_rates("critic") == pytest.approx(expected), env_id


def test_zoo_baseline_from_the_same_script(tmp_path):
    run(["--algo", "a2c", "--env", "CartPole-v1", "-n", "400", "-f", "logs", "--eval-freq", "-1"], tmp_path)
    assert (tmp_path / "logs" / "a2c" / "CartPole-v1_1" / "CartPole-v1.zip").exists()


def _study(storage, name):
    return optuna.load_study(study_name=name, storage=storage)


def test_optimize_local_sqlite_by_default(tmp_path):
    out = run(["--env", "CartPole-v1", "-optimize", "--n-trials", "3", "--n-jobs", "2", "--sampler", "tpe",
               "--pruner", "median", "-n", "400", "--n-evaluations", "2", "--eval-episodes", "2", "-f", "logs"],
              tmp_path)  # fmt: skip
    db = tmp_path / "logs" / "optuna.db"
    study = _study(f"sqlite:///{db}", "mapprop-CartPole-v1")
    assert len(study.trials) == 3
    assert all(t.state.is_finished() for t in study.trials)
    assert any(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)
    params = study.trials[0].params
    assert {"var1", "lr", "n_settle_steps", "temperature", "gae_lambda", "gamma", "n_envs"} <= set(params)
    assert "n_steps" not in params
    # the best trial also as the entry to paste: the file's CartPole-v1 entry with the trial's MAPProp arguments
    entry = yaml.safe_load(out.split("As a hyperparameter file entry")[1].split("\n", 1)[1].split("Wrote report")[0])
    base = yaml.safe_load((ROOT / "hyperparams" / "mapprop.yml").read_text())["CartPole-v1"]
    best = study.best_trial.params
    assert entry == {"CartPole-v1": {**base, **convert_mapprop_params(best), "n_envs": best["n_envs"]}}
    assert not list((tmp_path / "logs" / "mapprop").glob("CartPole-v1_*"))  # no run folder: tuning saves no model


def test_the_best_trial_prints_as_the_yaml_entry_it_ran():
    """The sampler's names (var1, var_ratio, lr_decay...) become MAPProp's keyword arguments in an entry that
    loads with PyYAML and builds the model the trial built."""
    from sb3_mapprop.zoo import best_trial_entry

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=3))
    trial = study.ask()
    kwargs = sample_mapprop_params(trial, n_actions=0, n_envs=1, additional_args={})
    study.tell(trial, 1.0)
    base = yaml.safe_load((ROOT / "hyperparams" / "mapprop.yml").read_text())["CartPole-v1"]
    text = best_trial_entry("CartPole-v1", base, study.best_trial.params)
    assert not {"var1", "var_ratio", "lr_decay", "critic_lr_mult"} & set(text.replace(":", " ").split())
    entry = yaml.safe_load(text)["CartPole-v1"]
    assert entry == {**base, **kwargs, "n_envs": study.best_trial.params["n_envs"]}
    model = MAPProp(entry["policy"], "CartPole-v1", **{k: v for k, v in entry.items() if k not in ZOO_KEYS})
    assert model.policy.actor.hidden_variances == pytest.approx(kwargs["actor_variances"][:-1])
    assert model.layer_learning_rates("critic") == pytest.approx(
        [kwargs["learning_rate"] * s for s in kwargs["critic_lr_scales"]]
    )


def test_optimize_leaves_no_run_folder_for_enjoy_to_pick(monkeypatch, tmp_path, train_module):
    """The study's setup (hyperparameters, an env for the spaces) runs for real; the trials do not."""
    import rl_zoo3.train

    from sb3_mapprop import zoo

    zoo.register()
    studies = []
    monkeypatch.setattr(rl_zoo3.train.ExperimentManager, "hyperparameters_optimization", lambda self: studies.append(1))
    monkeypatch.setattr(zoo, "STOCHASTIC_EVAL", False)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["train.py"])
    train_module.train(["--env", "CartPole-v1", "-optimize", "--n-trials", "1", "-f", "logs", "--no-progress"])
    assert studies == [1]
    assert not list((tmp_path / "logs").rglob("CartPole-v1_*")), sorted(map(str, (tmp_path / "logs").rglob("*")))


def test_enjoy_skips_a_later_run_folder_without_a_model(tmp_path, train_module):
    """Folders left by a stopped run (or by tuning before it made none): ``--exp-id 0`` means the latest with a model."""
    import argparse

    runs = tmp_path / "logs" / "mapprop"
    for exp_id in (1, 2, 3, 10):
        (runs / f"CartPole-v1_{exp_id}" / "CartPole-v1").mkdir(parents=True)
    (runs / "CartPole-v1_2" / "CartPole-v1.zip").write_bytes(b"")
    (runs / "CartPole-v1_3" / "best_model.zip").write_bytes(b"")
    train = train_module

    def latest(**flags):
        parsed = argparse.Namespace(env="CartPole-v1", folder=str(tmp_path / "logs"), algo="mapprop", exp_id=0,
                                    load_best=False, load_checkpoint=None, load_last_checkpoint=False)  # fmt: skip
        vars(parsed).update(flags)
        train.latest_run_with_a_model(parsed)
        return parsed.exp_id

    assert latest() == 2
    assert latest(load_best=True) == 3
    assert latest(exp_id=1) == 1  # a run the user named is left to the zoo
    assert latest(env="Pendulum-v1") == 0  # none with a model: the zoo's own "not found"


def test_diverging_trials_are_pruned_with_their_reason_and_the_study_goes_on(tmp_path):
    run(["--env", "CartPole-v1", "-optimize", "--n-trials", "2", "--sampler", "random", "--pruner", "none",
         "-n", "200", "--n-evaluations", "1", "--eval-episodes", "1", "-f", "logs",
         "-params", "actor_settle_lr:[100000000.0,100000000.0]"], tmp_path)  # fmt: skip
    study = _study(f"sqlite:///{tmp_path / 'logs' / 'optuna.db'}", "mapprop-CartPole-v1")
    assert len(study.trials) == 2
    for trial in study.trials:
        assert trial.state == optuna.trial.TrialState.PRUNED
        assert "non-finite" in trial.user_attrs["pruned_reason"]


@pytest.fixture
def postgres_url():
    if POSTGRES_URL is None:
        if os.environ.get("CI"):
            pytest.fail("MAPPROP_TEST_POSTGRES_URL must be set in CI (.ci/run starts PostgreSQL)")
        pytest.skip("no PostgreSQL server: set MAPPROP_TEST_POSTGRES_URL")
    return POSTGRES_URL


def _worker(storage, study_name, n_trials, n_timesteps, cwd, env):
    args = ["--env", "CartPole-v1", "-optimize", "--n-trials", str(n_trials), "--storage", storage,
            "--study-name", study_name, "-n", str(n_timesteps), "--n-evaluations", "1", "--eval-episodes", "1",
            "--sampler", "random", "--pruner", "none", "-f", "logs"]  # fmt: skip
    return subprocess.Popen([*TRAIN, *args], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_two_postgres_workers_share_a_study_and_survive_a_killed_worker(tmp_path, postgres_url):
    env = {**os.environ, "MAPPROP_OPTUNA_HEARTBEAT_INTERVAL": "1", "MAPPROP_OPTUNA_HEARTBEAT_GRACE": "3"}
    name = f"test-{os.getpid()}-{int(time.time())}"
    workers = [_worker(postgres_url, name, 2, 300, tmp_path, env) for _ in range(2)]
    for w in workers:
        out, _ = w.communicate(timeout=300)
        assert w.returncode == 0, out[-3000:]
    study = _study(postgres_url, name)
    assert len(study.trials) == 4
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)

    # a worker killed in the middle of a long trial
    victim = _worker(postgres_url, name, 1, 10**7, tmp_path, env)

    def running(study):
        return [t.number for t in study.trials if t.state == optuna.trial.TrialState.RUNNING]

    deadline = time.time() + 120
    while time.time() < deadline and not running(_study(postgres_url, name)):
        time.sleep(0.5)
    time.sleep(2)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    killed = running(_study(postgres_url, name))
    assert len(killed) == 1
    time.sleep(4)  # past the heartbeat grace period

    # a restarted worker marks the stale trial failed, retries it and continues the study
    restarted = _worker(postgres_url, name, 2, 300, tmp_path, env)
    out, _ = restarted.communicate(timeout=300)
    assert restarted.returncode == 0, out[-3000:]
    trials = _study(postgres_url, name).trials
    states = {t.number: t.state for t in trials}
    assert states[killed[0]] == optuna.trial.TrialState.FAIL
    assert len(trials) == 4 + 1 + 2
    assert sum(s == optuna.trial.TrialState.COMPLETE for s in states.values()) == 6
    retried = [t for t in trials if t.system_attrs.get("failed_trial") == killed[0]]
    assert len(retried) == 1 and retried[0].state == optuna.trial.TrialState.COMPLETE  # retried once, not per worker
    assert np.isfinite([t.value for t in trials if t.state == optuna.trial.TrialState.COMPLETE]).all()


# a small, fast MAPProp: one hidden layer of 8 units (per-layer lists have len(net_arch) + 1 entries), N = 2
SMALL = ["-params", "n_settle_steps:2", "policy_kwargs:dict(net_arch=[8])", "actor_variances:[0.03,0.1]",
         "critic_variances:[0.03,0.1]", "actor_lr_scales:[1.0,0.001]", "actor_lr_scales_end:[0.1,0.0001]",
         "critic_lr_scales:[2.0,0.002]", "critic_lr_scales_end:[0.2,0.0002]"]  # fmt: skip


def test_redact_hides_url_passwords_only():
    assert redact("postgresql://user:PASSWORD@host/db") == "postgresql://user:***@host/db"
    assert redact("postgresql+psycopg://u:p%40ss:w@h:5432/db?x=1") == "postgresql+psycopg://u:***@h:5432/db?x=1"
    assert redact("--storage=mysql://root:pw@127.0.0.1/o") == "--storage=mysql://root:***@127.0.0.1/o"
    assert redact("a postgresql://a:x@h/d b postgresql://b:y@h/d") == "a postgresql://a:***@h/d b postgresql://b:***@h/d"
    for unchanged in ("sqlite:///logs/optuna.db", "postgresql://host/db", "postgresql://user@host/db", "a:b@c", 3, None):
        assert redact(unchanged) == unchanged
    nested = {"storage": ["x", ("postgresql://u:s@h/d",)], "n": 1}
    assert redact(nested) == {"storage": ["x", ("postgresql://u:***@h/d",)], "n": 1}


def _files_containing(root, secret):
    return [p for p in Path(root).rglob("*") if p.is_file() and secret.encode() in p.read_bytes()]


def test_training_with_a_storage_url_writes_no_password(tmp_path):
    """args.yml and command.txt hold the command line, --storage included: the password is redacted there."""
    url = "postgresql://someone:s3cr3t-pw@127.0.0.1:1/nowhere"  # never connected to: training only records it
    out = run(["--env", "CartPole-v1", "-n", "100", "--eval-freq", "-1", "--storage", url, "--study-name", "x",
               "-f", "logs", *SMALL], tmp_path)  # fmt: skip
    params = tmp_path / "logs" / "mapprop" / "CartPole-v1_1" / "CartPole-v1"
    assert "postgresql://someone:***@127.0.0.1:1/nowhere" in (params / "args.yml").read_text()
    assert "--storage postgresql://someone:***@127.0.0.1:1/nowhere" in (params / "command.txt").read_text()
    assert _files_containing(tmp_path, "s3cr3t") == []
    assert "s3cr3t" not in out


def test_report_is_private_unique_redacted_and_loads_without_the_database(tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(storage=storage, study_name="s", direction="maximize")
    study.set_user_attr("command", "train.py -optimize --storage postgresql://u:hunter2@db/x")
    study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=3)
    base = str(tmp_path / "logs" / "mapprop" / "report_CartPole-v1_3-trials-100-tpe-median_1700000000")
    paths = [write_report(study, base) for _ in range(2)]  # two workers, the same second
    assert len(set(paths)) == 2
    for path in paths:
        for ext in (".csv", ".pkl"):
            assert stat.S_IMODE(os.stat(path + ext).st_mode) == 0o600, path + ext
    assert _files_containing(tmp_path / "logs", "hunter2") == []
    (tmp_path / "study.db").unlink()  # the report stands alone
    with open(paths[0] + ".pkl", "rb") as f:
        report = pickle.load(f)
    assert report.best_value == study.best_value and len(report.trials) == 3
    assert report.user_attrs["command"] == "train.py -optimize --storage postgresql://u:***@db/x"


def test_retry_callback_is_optunas_current_one_without_deprecation_warning(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error", FutureWarning)  # Optuna's deprecation warnings
        storage = rdb_storage(f"sqlite:///{tmp_path / 's.db'}")
    assert storage.get_heartbeat_stale_trial_callback() is not None


@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used with Study.optimize")
def test_a_stale_trial_is_retried_once_when_two_workers_both_fail_it(tmp_path):
    """sqlite has no row locks: two workers (or two --n-jobs threads) can both mark a stale trial failed and
    both run the retry callback; only one retry may be queued."""
    url = f"sqlite:///{tmp_path / 's.db'}"
    storages = [rdb_storage(url), rdb_storage(url)]  # two workers
    studies = [optuna.create_study(storage=storages[0], study_name="s")]
    studies.append(optuna.load_study(storage=storages[1], study_name="s"))
    trial = studies[0].ask()
    trial.suggest_float("x", 0.0, 1.0)
    storages[0].set_trial_state_values(trial._trial_id, optuna.trial.TrialState.FAIL)
    failed = storages[0].get_trial(trial._trial_id)
    for storage, study in zip(storages, studies, strict=True):
        storage.get_heartbeat_stale_trial_callback()(study, copy.deepcopy(failed))
    retries = [t for t in studies[1].get_trials() if t.system_attrs.get("failed_trial") == trial.number]
    assert len(retries) == 1, [t.system_attrs for t in retries]
    assert retries[0].state == optuna.trial.TrialState.WAITING and retries[0].params == failed.params
    claims = storages[0].get_study_system_attrs(storages[0].get_study_id_from_name("s"))
    assert claims[f"{RETRY_CLAIM_PREFIX}{trial.number}"] is True


def test_tuning_with_postgres_writes_no_password_anywhere(tmp_path, postgres_url):
    """A tiny tuning and a training from one of its trials, both with --storage URL: the password is in no file
    under the working folder, not in the output, not in the study's command; the reports are private."""
    password = urlsplit(postgres_url).password
    assert password
    secret = f":{password}@"  # the password as it appears in the URL (a bare "mapprop" is also the algo's name)
    name = f"redact-{os.getpid()}-{int(time.time())}"
    common = ["--env", "CartPole-v1", "--storage", postgres_url, "--study-name", name, "-f", "logs"]
    out = run([*common, "-optimize", "--n-trials", "2", "-n", "200", "--n-evaluations", "1", "--eval-episodes", "1",
               "--sampler", "random", "--pruner", "none", "--no-optim-plots"], tmp_path)  # fmt: skip
    out += run([*common, "--trial-id", "1", "-n", "100", "--eval-freq", "-1"], tmp_path)
    reports = sorted((tmp_path / "logs" / "mapprop").glob("report_*"))
    assert {p.suffix for p in reports} == {".csv", ".pkl"}
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in reports)
    written = {p.name for p in tmp_path.rglob("*")}
    assert {"args.yml", "command.txt", "config.yml", "CartPole-v1.zip"} <= written  # the training from trial 1
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert len(files) > 5
    assert [p for p in files if secret.encode() in p.read_bytes()] == []
    assert secret not in out
    assert secret not in _study(postgres_url, name).user_attrs["command"]
