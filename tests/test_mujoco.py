"""Continuous control: MAPProp on a MuJoCo task, and the reproduce command's step budgets, final
evaluation and resumption (tiny budgets on Pendulum-v1, which needs no MuJoCo)."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from benchmarks import common, reproduce


def _mujoco_env(env_id: str) -> gym.Env:
    pytest.importorskip("mujoco", reason="MuJoCo is not installed (pip install -e .[mujoco])")
    try:
        return gym.make(env_id)
    except Exception as e:  # no GL / a broken build: say why instead of failing
        pytest.skip(f"{env_id} cannot load: {type(e).__name__}: {e}")


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # the v4 tasks under gymnasium 1.x
def test_mapprop_trains_a_few_hundred_steps_on_mujoco():
    from sb3_mapprop import MAPProp

    env = _mujoco_env("Hopper-v4")
    model = MAPProp("MlpPolicy", env, seed=0).learn(300)
    assert model.num_timesteps >= 300
    action, _ = model.predict(env.observation_space.sample(), deterministic=True)
    assert action.shape == env.action_space.shape and np.all(np.isfinite(action))


def _read(path):
    return json.loads(path.read_text())


def test_step_budget_run_stops_at_its_budget_and_evaluates_the_final_model(tmp_path, monkeypatch):
    from stable_baselines3.common.vec_env import VecNormalize

    seen = {}
    evaluate = reproduce.evaluate_final

    def recording_evaluate(model, env):
        train = model.get_vec_normalize_env()
        same = np.array_equal(env.obs_rms.mean, train.obs_rms.mean) and env.obs_rms is not train.obs_rms
        seen.update(training=env.training, norm_reward=env.norm_reward, is_norm=isinstance(env, VecNormalize), same=same)
        return evaluate(model, env)

    monkeypatch.setattr(reproduce, "evaluate_final", recording_evaluate)
    # the zoo's A2C on Pendulum-v1: 8 envs, rollouts of 8 steps, VecNormalize (observations and rewards)
    line = reproduce.run_one("Pendulum-v1", "a2c", 0, str(tmp_path), episodes=1000)
    path = reproduce.result_path(tmp_path, "Pendulum-v1", "a2c", 0)
    r = _read(path)
    assert r["complete"] and r["budget_steps"] == 1000 and 1000 <= r["steps"] < 1000 + 64
    assert len(r["returns"]) == len(r["lengths"]) == 8 * (r["steps"] // 8 // 200)  # every finished episode
    assert len(r["final_eval_returns"]) == reproduce.EVAL_EPISODES >= 10
    assert r["final_eval"] == pytest.approx(np.mean(r["final_eval_returns"]))
    assert seen["is_norm"] and not seen["training"] and not seen["norm_reward"] and seen["same"]
    assert r["wall_s"] > 0 and line.startswith("Pendulum-v1 a2c seed 0: final eval ")
    assert reproduce.load_checkpoint(path) is None


def test_ars_records_its_training_episodes(tmp_path):
    # the zoo's ARS on Pendulum-v1: 4 directions, each run forwards and backwards, one 200-step episode each
    reproduce.run_one("Pendulum-v1", "ars", 0, str(tmp_path), episodes=3000)
    r = _read(reproduce.result_path(tmp_path, "Pendulum-v1", "ars", 0))
    assert r["complete"] and r["steps"] == 3200  # two iterations of 8 episodes
    assert r["lengths"] == [200] * 16 and all(x < 0 for x in r["returns"])


class _Stop(Exception):
    pass


@pytest.mark.parametrize("algo", ["a2c", "ars"])
def test_step_budget_run_resumes_from_its_checkpoint(tmp_path, monkeypatch, algo):
    monkeypatch.setattr(reproduce, "STEP_CHECKPOINT_EVERY", 1000)
    on_step = common.EpisodeLog._on_step

    def killed(self):
        if self.num_timesteps >= 1700:
            raise _Stop
        return on_step(self)

    monkeypatch.setattr(common.EpisodeLog, "_on_step", killed)
    with pytest.raises(_Stop):
        reproduce.run_one("Pendulum-v1", algo, 0, str(tmp_path), episodes=3000)
    path = reproduce.result_path(tmp_path, "Pendulum-v1", algo, 0)
    partial, state = _read(path), reproduce.load_checkpoint(path)
    assert not partial["complete"] and not reproduce.is_complete(path)
    assert state["num_timesteps"] == partial["steps"] >= 1000 and "norm" in state
    params = th.load(path.parent / "checkpoints" / state["model"])

    learn_starts = []
    monkeypatch.setattr(common.EpisodeLog, "_on_step", on_step)
    training_start = common.EpisodeLog._on_training_start

    def recording_start(self):
        norm = self.model.get_vec_normalize_env()
        weights = {k: v.clone() for k, v in self.model.policy.state_dict().items()}
        learn_starts.append((self.num_timesteps, weights, norm.obs_rms.count))
        training_start(self)

    monkeypatch.setattr(common.EpisodeLog, "_on_training_start", recording_start)
    reproduce.run_one("Pendulum-v1", algo, 0, str(tmp_path), episodes=3000)
    r = _read(path)
    assert r["complete"] and r["resumed_at"] == [state["num_timesteps"]] and r["steps"] >= 3000
    assert r["returns"][: len(state["returns"])] == state["returns"] and r["wall_s"] >= partial["wall_s"]
    ((steps, weights, count),) = learn_starts
    assert steps == state["num_timesteps"] and count >= steps  # the normalisation statistics came back too
    assert all(th.equal(weights[k], v) for k, v in params["policy"].items())
    assert reproduce.load_checkpoint(path) is None and not list((path.parent / "checkpoints").iterdir())
    assert reproduce.is_complete(path, 3000)  # the command skips it
    assert not reproduce.is_complete(path, reproduce.STEPS["Pendulum-v1"])  # and redoes it at another budget


def test_plan_runs_the_variants_files_runs_task_by_task_then_seed_by_seed():
    plan = reproduce.plan(reproduce.VARIANTS, ["Pendulum-v1"], ["ars", "a2c", "ppo"])
    assert plan == [("Pendulum-v1", a, s) for s in (0, 1) for a in ("ars", "a2c", "ppo")]
    assert reproduce.plan(reproduce.VARIANTS, ["Hopper-v4"], ["ppo"], seeds=[7]) == [("Hopper-v4", "ppo", 7)]
    assert reproduce.plan(reproduce.VARIANTS, algos=["mapprop_defaults_norm"]) == []  # no stored runs


def test_ars_resumes_from_the_restored_weights(tmp_path, monkeypatch):
    """ARS steps from its own vector of the policy's weights: a resumed run must start from the checkpoint's."""
    from sb3_contrib import ARS

    monkeypatch.setattr(reproduce, "STEP_CHECKPOINT_EVERY", 1000)
    path = reproduce.result_path(tmp_path, "Pendulum-v1", "ars", 0)
    model = ARS("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[16]), zero_policy=False, seed=5)
    log = common.EpisodeLog(returns=[-1.0], lengths=[200])
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    norm = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_reward=False)
    model.num_timesteps = 1600
    reproduce.save_checkpoint(model, log, path, wall_s=1.0, resumed_at=[], norm=norm)
    starts = []
    learn = ARS.learn

    def recording_learn(self, *args, **kwargs):
        starts.append(self.weights.clone())
        return learn(self, *args, **kwargs)

    monkeypatch.setattr(ARS, "learn", recording_learn)
    reproduce.run_one("Pendulum-v1", "ars", 0, str(tmp_path), episodes=2000)
    assert th.equal(starts[0], model.weights)


def test_variants_file_entry_and_overrides(tmp_path):
    """A variants file of one's own: an override of the zoo's entry, and a whole entry for a task the
    algorithm's file lacks (MAPProp at its defaults with the zoo's normalisation)."""
    variants = tmp_path / "variants.yml"
    variants.write_text(
        "a2c_short:\n  algo: a2c\n  hyperparams: {n_steps: 5}\n  runs: {Pendulum-v1: 1}\n"
        "mapprop_defaults:\n  algo: mapprop\n  entry: {policy: MlpPolicy, normalize: true}\n"
    )
    loaded = reproduce.load_variants(variants)
    assert reproduce.plan(loaded) == [("Pendulum-v1", "a2c_short", 0)]
    reproduce.run_one("Pendulum-v1", "a2c_short", 0, str(tmp_path), episodes=400, variants=variants)
    assert _read(reproduce.result_path(tmp_path, "Pendulum-v1", "a2c_short", 0))["steps"] == 400  # 8 envs x 5 steps
    assert reproduce.step_budget("Pendulum-v1", "mapprop_defaults", variants) == reproduce.STEPS["Pendulum-v1"]
    assert reproduce.step_budget("Pendulum-v1", "mapprop_defaults", variants, steps=300) == 300
    assert reproduce.step_budget("Swimmer-v4", "mapprop_defaults_norm_100k") == 100_000  # its own budget
    reproduce.run_one("Pendulum-v1", "mapprop_defaults", 0, str(tmp_path), episodes=300, variants=variants)
    r = _read(reproduce.result_path(tmp_path, "Pendulum-v1", "mapprop_defaults", 0))
    assert r["complete"] and r["steps"] >= 300 and np.isfinite(r["final_eval"])
    with pytest.raises(ValueError, match="knows no"):
        variants.write_text("x:\n  algo: a2c\n  hyperparam: {}\n")
        reproduce.load_variants(variants)


def test_mujoco_table_and_curves(tmp_path):
    def write(algo, seed, final_eval, wall_s, budget=1_000_000):
        reproduce.write_json_atomic(
            reproduce.result_path(tmp_path, "Swimmer-v4", algo, seed),
            dict(task="Swimmer-v4", algo=algo, seed=seed, budget_steps=budget, steps=budget, returns=[1.0, 3.0],
                 lengths=[budget // 2, budget // 2], wall_s=wall_s, complete=True, final_eval=final_eval),
        )  # fmt: skip

    for seed, value in ((0, 10.0), (1, 20.0)):
        write("ars", seed, value, 4.0)
        write("ppo", seed, 2 * value, 8.0)
    write("mapprop_defaults_norm", 0, 5.0, 2.0)
    write("mapprop", 0, 7.0, 2.0)  # the best MAPProp variant at the whole budget stands for it
    write("mapprop_norm_out100_100k", 0, 9.0, 1.0, budget=100_000)  # better, but a shorter budget: an attempt
    table = reproduce.report(tmp_path, tmp_path / "figures")
    row = "| Swimmer-v4 | 7.0 ± 0.0 (1) mapprop | 15.0 ± 5.0 (2) | - | 30.0 ± 10.0 (2) | 1,000,000 | 0, 1 | 2 / 4 / - / 8 |"
    assert row in table
    assert (tmp_path / "figures" / "rl_Swimmer-v4.png").stat().st_size > 0
    # the figure shows the standing variant and the peers, not every attempt
    lines = reproduce.curve_algos(reproduce.load_results(tmp_path), "Swimmer-v4", list(reproduce.ALGOS))
    assert lines == {"MAPProp mapprop": "mapprop", "ARS": "ars", "PPO": "ppo"}
    bare = reproduce.mujoco_table(reproduce.load_results(tmp_path), list(reproduce.ALGOS), caption=False)
    assert bare[0].startswith("| task | MAPProp | ARS | A2C | PPO |") and len(bare) == 3
    assert reproduce.mujoco_table({}, list(reproduce.ALGOS)) == []
    # every MAPProp variant is an attempt, with its budget, speed and what the variants file says it changes
    attempts = reproduce.mujoco_attempts_table(reproduce.load_results(tmp_path), list(reproduce.ALGOS))
    about = reproduce.VARIANTS["mapprop_norm_out100_100k"]["about"]
    assert f"| Swimmer-v4 | `mapprop_norm_out100_100k` | 100,000 | 9.0 ± 0.0 (1) | 0 | 100,000 | {about} |" in attempts
    assert len(attempts) == 2 + 3 and not any("`ars`" in line or "`ppo`" in line for line in attempts)
    # a variant run on 3 seeds stands for MAPProp before a better one on fewer
    for seed in (0, 1, 2):
        write("mapprop_hopper_t25", seed, 6.0, 2.0)
    rows = reproduce.mujoco_table(reproduce.load_results(tmp_path), list(reproduce.ALGOS), caption=False)
    assert rows[2].startswith("| Swimmer-v4 | 6.0 ± 0.0 (3) mapprop_hopper_t25 |")


def test_variants_file_refuses_a_key_it_does_not_know(tmp_path):
    path = tmp_path / "variants.yml"
    path.write_text("mine:\n  algo: mapprop\n  abuot: a typo\n")
    with pytest.raises(ValueError, match=r"variant mine needs an algo and knows no \['abuot'\]"):
        reproduce.load_variants(path)


def test_every_stored_result_has_its_variant():
    """Each result file is reproduced by `--algos <its name>` with the default variants file."""
    for task in reproduce.TASKS:
        for path in (reproduce.DEFAULT_RESULTS / task).glob("*_seed*.json"):
            algo, seed = path.stem.rsplit("_seed", 1)
            assert algo in reproduce.VARIANTS, path
            assert int(seed) < reproduce.VARIANTS[algo]["runs"][task], path


@pytest.mark.parametrize("task", list(reproduce.STEPS))
def test_the_tuned_continuous_control_entries_are_the_measured_variants(task):
    """hyperparams/mapprop_tuned.yml's entry is the variant whose runs the docs' table reports for it."""
    import yaml

    table = reproduce.load_results(reproduce.DEFAULT_RESULTS, [task])
    variant = reproduce.standing_variant(table, task, reproduce.variant_names(table))
    entry = yaml.safe_load((reproduce.ROOT / "hyperparams" / "mapprop_tuned.yml").read_text())[task]
    assert entry.pop("n_timesteps") == reproduce.STEPS[task]
    assert entry == reproduce.VARIANTS[variant]["entry"]
    assert reproduce.VARIANTS[variant]["runs"][task] >= 3  # the reproduction on 3 seeds the study did not use
