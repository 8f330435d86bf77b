"""The reproduction script: the paper's metric, the episode budget, a short run and its resumption."""

import json

import numpy as np
import pytest
import torch as th

from benchmarks import reproduce
from benchmarks.common import EpisodeBudget, paper_metric
from sb3_mapprop import MAPProp


def test_paper_metric_is_mean_of_run_means_with_population_std():
    mean, std = paper_metric([[1.0, 2.0, 3.0], [3.0, 4.0, 5.0, 6.0, 2.0]])
    assert mean == pytest.approx(3.0)
    assert std == pytest.approx(1.0)  # ddof 0: run means 2 and 4


def test_episode_budget_rejects_mismatched_history():
    with pytest.raises(ValueError, match="returns and lengths"):
        EpisodeBudget(10, returns=[1.0, 2.0], lengths=[5])


def _read(path):
    return json.loads(path.read_text())


def test_run_keeps_checkpoints_and_its_budget(tmp_path, monkeypatch):
    monkeypatch.setattr(reproduce, "CHECKPOINT_EVERY", 5)
    kept = []
    monkeypatch.setattr(reproduce, "remove_checkpoint", kept.append)  # keep the last one to inspect
    path = reproduce.result_path(tmp_path, "CartPole-v1", "mapprop_n0", 0)
    line = reproduce.run_one("CartPole-v1", "mapprop_n0", 0, str(tmp_path), episodes=12)
    result = _read(path)
    assert line.startswith(f"CartPole-v1 mapprop_n0 seed 0: mean return {np.mean(result['returns']):.2f}, ")
    assert result["complete"] and len(result["returns"]) == 12 and result["resumed_at"] == []
    assert result["steps"] == sum(result["lengths"])
    state = reproduce.load_checkpoint(path)
    assert kept == [path] and state is not None
    assert state["returns"] == result["returns"][:10]  # taken at episode 10, after that episode's update
    assert state["num_timesteps"] == sum(result["lengths"][:10])
    params = th.load(tmp_path / "CartPole-v1" / "checkpoints" / state["model"])
    model = MAPProp("MlpPolicy", "CartPole-v1", n_settle_steps=0)
    model.set_parameters(params, exact_match=True)
    assert th.equal(model.policy.actor.weights[0], params["policy"]["actor.weights.0"])
    assert params["policy.optimizer"]["state"]  # Adam's moments came along


def test_run_resumes_from_checkpoint(tmp_path, monkeypatch):
    path = reproduce.result_path(tmp_path, "CartPole-v1", "mapprop_n0", 0)
    model = MAPProp("MlpPolicy", "CartPole-v1", n_settle_steps=0, seed=1)
    model.num_timesteps = 200
    done = EpisodeBudget(15, returns=[10.0] * 10, lengths=[20] * 10)
    reproduce.save_checkpoint(model, done, path, wall_s=5.0, resumed_at=[])
    started_from = []
    learn = MAPProp.learn

    def recording_learn(self, *args, **kwargs):
        started_from.append((self.policy.actor.weights[0].detach().clone(), self.num_timesteps))
        return learn(self, *args, **kwargs)

    monkeypatch.setattr(MAPProp, "learn", recording_learn)
    reproduce.run_one("CartPole-v1", "mapprop_n0", 0, str(tmp_path), episodes=15)
    result = _read(path)
    assert result["complete"] and result["returns"][:10] == [10.0] * 10 and len(result["returns"]) == 15
    assert result["resumed_at"] == [10]
    assert result["steps"] == 200 + sum(result["lengths"][10:])  # the step count went on from the checkpoint
    assert result["wall_s"] >= 5.0
    assert reproduce.load_checkpoint(path) is None and not list((path.parent / "checkpoints").glob("*.pt"))
    ((weights, steps),) = started_from
    assert th.equal(weights, model.policy.actor.weights[0]) and steps == 200


def test_report_writes_table_and_figure(tmp_path):
    for seed, returns in ((0, [1.0, 3.0]), (1, [5.0, 7.0])):
        reproduce.write_json_atomic(
            reproduce.result_path(tmp_path, "Acrobot-v1", "a2c", seed),
            dict(task="Acrobot-v1", algo="a2c", seed=seed, budget=2, returns=returns, lengths=[10, 10], steps=20,
                 wall_s=1.0, complete=True),
        )  # fmt: skip
    table = reproduce.report(tmp_path, tmp_path / "figures")
    assert "| Acrobot-v1 | a2c | 2 | 4.00 (2.00) | 2.0, 6.0 | 4.00 | 20 | 1 |" in table
    assert (tmp_path / "figures" / "rl_Acrobot-v1.png").stat().st_size > 0
    assert "reached the goal" not in table  # no MountainCar runs, no goal table
    # the curves are the paper's comparison only: another variant's runs draw no figure
    other = {("Acrobot-v1", "mapprop_async"): reproduce.load_results(tmp_path)[("Acrobot-v1", "a2c")]}
    assert reproduce.paper_curves(other, ["mapprop_async"], tmp_path / "other") == []


def test_goal_table_counts_episodes_ending_before_the_time_limit(tmp_path):
    for seed, lengths in ((0, [999, 999, 300, 999]), (1, [999, 999, 999, 999])):
        reproduce.write_json_atomic(
            reproduce.result_path(tmp_path, "MountainCarContinuous-v0", "a2c", seed),
            dict(task="MountainCarContinuous-v0", algo="a2c", seed=seed, budget=4, returns=[0.0] * 4, lengths=lengths,
                 steps=sum(lengths), wall_s=1.0, complete=True),
        )  # fmt: skip
    table = reproduce.report(tmp_path, tmp_path / "figures")
    assert "| a2c | 1 of 2 | 3, never | 12% |" in table


def test_time_limit_table_counts_the_last_episodes_at_the_limit(tmp_path):
    for seed, lengths in ((0, [1000, 200, 1000, 300, 1000]), (1, [1000, 1000, 100, 100, 100])):
        reproduce.write_json_atomic(
            reproduce.result_path(tmp_path, "LunarLander-v3", "mapprop", seed),
            dict(task="LunarLander-v3", algo="mapprop", seed=seed, budget=5, returns=[0.0] * 5, lengths=lengths,
                 steps=sum(lengths), wall_s=1.0, complete=True),
        )  # fmt: skip
    lines = reproduce.time_limit_table(reproduce.load_results(tmp_path), last=4)
    assert "| mapprop | 50%, 25% | 38% |" in lines
    assert reproduce.time_limit_table({}) == []


def test_reference_replay_records_what_the_replay_needs(tmp_path):
    """The replay hands the authors' code our draws 4 at a time (actor normal, actor uniform, critic
    normal, critic uniform): one forward sample per step plus the last observation's."""
    from benchmarks import reference_replay

    model, _, init, log, draws, snaps = reference_replay.record("CartPole-v1", 30, 0, False, {9, 10})
    assert "reset" in log[0]
    steps = [e for e in log if "action" in e]
    assert len(steps) == 30
    assert len(draws) == 4 * 31
    assert [d.shape for d in draws[:4]] == [(1, 64 + 32 + 2), (1,), (1, 64 + 32 + 1), (1,)]
    assert len(snaps.deltas) == 30 and set(snaps.full) == {9, 10}
    # the state after step 10 is what the model held then, and the weights moved from the initial ones
    assert not np.array_equal(snaps.full[10]["actor"]["w"][0], init["actor"][0][0])
    assert np.array_equal(snaps.weights[30]["critic"][1], model.policy.critic.weights[1].detach().double().numpy())
    with pytest.raises(FileNotFoundError, match="--reference"):
        reference_replay.load_reference(tmp_path)


def test_reference_replay_float64_records_in_float64_and_restores_numpy():
    """``--float64``: our side learns in float64 (weights, draws), and the float32 modules are put back."""
    from benchmarks import reference_replay
    from sb3_mapprop.common import buffers, policies

    model, _, _, _, draws, snaps = reference_replay.record("CartPole-v1", 12, 0, False, set(), float64=True)
    assert model.policy.actor.weights[0].dtype == th.float64
    assert draws[0].dtype == np.float64 and len(snaps.deltas) == 12
    assert buffers.np is np and policies.np is np
    assert policies.MAPPropPolicy.features.__name__ == "features"


def test_single_step_table2_settings_run_and_record_the_settle_residual():
    from benchmarks import single_step

    out = single_step.run_regression("map_eq16", 0, 160, 5, "table2")
    assert out["batch"] == 16 and len(out["curve"]) == 2 and len(out["settle_residual"]) == 2
    assert all(len(r) == 3 for r in out["settle_residual"])


def test_local_tuning_is_the_yaml_at_factor_one_and_scales_each_group():
    import yaml
    from optuna.trial import FixedTrial

    from benchmarks import tune_paper_metric as tpm

    hp = yaml.safe_load((tpm.ROOT / "hyperparams" / "mapprop.yml").read_text())["Acrobot-v1"]
    at_one = tpm.local_overrides(FixedTrial(tpm.local_yaml_trial("Acrobot-v1")), "Acrobot-v1")
    for key, value in at_one.items():
        assert value == pytest.approx(hp[key]), key
    values = tpm.local_yaml_trial("Acrobot-v1") | {"critic_lr_x": 4.0, "actor_var_x": 0.5}
    scaled = tpm.local_overrides(FixedTrial(values), "Acrobot-v1")
    # the critic's effective rates (learning_rate x scale) 4x, the actor's unchanged
    critic_rate = scaled["learning_rate"] * np.array(scaled["critic_lr_scales"])
    assert critic_rate == pytest.approx(4 * hp["learning_rate"] * np.array(hp["critic_lr_scales"]))
    assert scaled["learning_rate"] == pytest.approx(hp["learning_rate"])
    assert scaled["actor_variances"] == pytest.approx([v / 2 for v in hp["actor_variances"]])
    assert scaled["critic_variances"] == pytest.approx(hp["critic_variances"])
    # LunarLander's rates are constant: no annealing horizon to scale
    assert "anneal_x" not in tpm.local_yaml_trial("LunarLander-v3")


def test_local_tuning_around_the_tuned_file_scales_its_entry_and_keeps_its_wrappers():
    import yaml
    from optuna.trial import FixedTrial

    from benchmarks import tune_paper_metric as tpm

    task = "MountainCarContinuous-v0"
    hp = yaml.safe_load((tpm.ROOT / "hyperparams" / "mapprop_tuned.yml").read_text())[task]
    paper = tpm.yaml_entry(task)
    assert hp["env_wrapper"] != paper["env_wrapper"]  # the tuned entry rescales the observations
    values = tpm.local_yaml_trial(task, "mapprop_tuned") | {"actor_var_x": 2.0}
    scaled = tpm.local_overrides(FixedTrial(values), task, "mapprop_tuned")
    assert scaled["actor_variances"] == pytest.approx([2 * v for v in hp["actor_variances"]])
    assert "env_wrapper" not in scaled  # the trial overrides the tuned entry, whose wrappers stay


def test_the_docs_tables_are_those_the_stored_result_files_give():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "benchmarks.docs_tables", "--check"], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_variance_check_compares_every_settling_depth_with_the_true_gradient():
    from benchmarks import single_step

    out = single_step.variance_run(0, [0], n_states=128, repeats=2, n_draws=4)
    assert out["args"]["points"] == [0] and set(out["points"]["0"]) == {"0", "1", "5", "20"}
    stats = out["points"]["0"]["20"]
    assert len(stats["layer_cosines"]) == 3 and -1 <= stats["cosine"] <= 1 and stats["variance"] > 0


def test_speed_times_mapprop_against_a2c_and_ppo_in_the_same_process(monkeypatch):
    from benchmarks import speed

    monkeypatch.setattr(speed, "CASES", speed.CASES[:1])
    (row,) = speed.versus_baselines("CartPole-v1", seconds=0.0, repeats=1, n_steps_online=[])
    assert row["case"].startswith("1 env") and row["ratio_a2c"] > 0 and row["ratio_ppo"] > 0
    assert row["ratio_a2c"] == pytest.approx(row["mapprop_steps_per_s"] / row["a2c_steps_per_s"])


def test_time_to_solve_stops_at_the_threshold_and_tables_the_medians(tmp_path):
    from benchmarks import docs_tables, time_to_solve

    timer = time_to_solve.SolveTimer(threshold=0.0)  # any 20 episodes solve it
    model = MAPProp("MlpPolicy", "CartPole-v1", n_settle_steps=0, seed=0)
    model.learn(20_000, callback=timer)
    seconds, steps, episodes = timer.solved_at
    assert episodes == time_to_solve.WINDOW and steps == model.num_timesteps < 20_000 and seconds > 0
    for algo, secs in (("mapprop", 1.0), ("mapprop", 3.0), ("a2c", 4.0), ("ppo", 8.0)):
        row = dict(task="CartPole-v1", algo=algo, seed=int(secs), solved=True, seconds=secs, steps=100, episodes=5, n_envs=1)
        reproduce.write_json_atomic(tmp_path / "tts" / f"CartPole-v1_{algo}_seed{int(secs)}.json", row)
    lines = docs_tables.time_to_solve_table(tmp_path / "tts")
    assert "| CartPole-v1 | mapprop | 1 | 2 | 2 | 2.0 | 100 | 5 | 0.50 |" in lines


def test_sb3_suite_runs_only_the_a2c_cases_with_mapprop_in_a2cs_place(tmp_path):
    from benchmarks import sb3_suite

    tests = tmp_path / "sb3_tests"
    tests.mkdir()
    (tests / "test_a.py").write_text(
        "import pytest\nfrom stable_baselines3 import A2C, PPO\n\n"
        "def test_plain():\n    assert A2C.__mro__[1].__name__ == 'MAPProp'\n\n"
        "@pytest.mark.parametrize('algo', [A2C, PPO])\ndef test_both(algo):\n    pass\n"
    )
    (tests / "test_b.py").write_text("import not_installed_here\nfrom stable_baselines3 import A2C\n\nALGO = A2C\n")
    (tests / "test_c.py").write_text("def test_other():\n    pass\n")
    files, skipped = sb3_suite.select_files(tests, None)
    assert [f.name for f in files] == ["test_a.py"] and "not_installed_here" in skipped["test_b.py"]
    folder = sb3_suite.prepare("mapprop", files, tests, tmp_path / "run", timeout=60)
    sb3_suite.run_variant("mapprop", folder, files, timeout=60)
    results = json.loads((folder / "report.json").read_text())["results"]
    assert sb3_suite.tally(results)["passed"] == 2 and len(results) == 2  # test_both[PPO] is not run


def test_kernel_speed_times_the_step_as_mapprop_takes_it():
    """The whole-step row of benchmarks.kernel_speed runs the learner's compiled call (its Adam state made)."""
    from benchmarks import kernel_speed

    run = kernel_speed.fused_step(2)
    run()
    run()


def test_kernel_speed_at_other_sizes_counts_the_flops_of_those_networks():
    """``--obs-dim`` / ``--hidden``: the timed networks have those shapes, the FLOP count follows them."""
    from benchmarks import kernel_speed

    s = kernel_speed.Step(2, obs_dim=11, hidden=(256, 256))
    assert [w.shape for w in s.ka.Ws] == [(11, 256), (256, 256), (256, 2)]
    n = kernel_speed.N_SETTLE
    assert kernel_speed.settle_flops(s.kc, n) == 2 * 11 * 256 + 2 * (n + 1) * 2 * (256 * 256 + 256)
    s.full()
    rows = kernel_speed.measure(1, kernel_speed.kernel, None, 0.01, obs_dim=11, hidden=(256, 256))
    labels = [label for label, _, _ in rows]
    assert "settle critic N=20" in labels and not any("as MAPProp takes it" in label for label in labels)
    assert all(t > 0 for _, t, _ in rows)


def test_speed_with_zoo_settings_times_each_variant_and_the_ratio_to_the_first(tmp_path):
    """``benchmarks.speed --zoo``: each variant built by the zoo (A2C's 8 envs on Pendulum-v1), timed in turn."""
    from benchmarks import speed

    rows = speed.zoo_settings("Pendulum-v1", ["mapprop_defaults_norm_100k", "a2c"], seconds=0.1, repeats=2)
    (row,) = rows
    assert row["mapprop_defaults_norm_100k_steps_per_s"] > 0 and row["a2c_steps_per_s"] > 0
    low, high = row["ratio_a2c_range"]
    assert low <= row["ratio_a2c"] <= high


def test_every_mutant_applies_to_the_current_code():
    """benchmarks.mutants' file names text that is in the code, once (a stale mutant measures nothing)."""
    from benchmarks.mutants import ROOT, load_mutants

    mutants = load_mutants()
    assert len(mutants) >= 30
    for mutant in mutants:
        # once: the tool replaces the first occurrence, which must be the code the mutant names
        assert (ROOT / mutant.path).read_text().count(mutant.old) == 1, mutant.description
        assert mutant.old != mutant.new


def test_fingerprint_runs_are_reproducible():
    """benchmarks.fingerprint's runs (MAPProp and AsyncMAPProp) give the same returns and weights twice."""
    from benchmarks import fingerprint

    for extra in ({"n_steps": 2}, {"async": True, "n_settle_steps": 2}):
        first = fingerprint.run("CartPole-v1", 2, 60, extra)
        assert fingerprint.run("CartPole-v1", 2, 60, extra) == first and len(first[1]) == 16
