"""Tune MAPProp on the paper's metric itself: each trial trains the task's full episode budget (as
``benchmarks.reproduce``: the zoo's ExperimentManager over ``hyperparams/mapprop.yml``, the trial's values
overriding the YAML's) on a few seeds, and scores the mean over them of the mean return over all episodes.

The zoo's own tuner (``train.py -optimize``) scores a trial by an evaluation at the end of a shorter
budget; on these tasks that picked settings that learn fast once and fail on other seeds
(docs/results.md, "Tuning with MAPProp's own sampler"). Here the values come from the same sampler
(:func:`sb3_mapprop.zoo.sample_mapprop_params`) and Optuna's TPE sampler and median pruner (a trial is
pruned after a seed whose metric is below the median of the other trials' at that seed). The study lives
in an sqlite file: run the command again, or in a second process, and it goes on / shares the work.

    python -m benchmarks.tune_paper_metric --task Acrobot-v1 --trials 30 --seeds 100 101 --enqueue-yaml
    python -m benchmarks.tune_paper_metric --task Acrobot-v1 --report
    python -m benchmarks.tune_paper_metric --task MountainCarContinuous-v0 --rescale-obs --output-variance \\
        --study-name mapprop-mc-rescale --seeds 100 101 102 --enqueue-yaml
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import optuna

from benchmarks import reproduce

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "tuning"


NORMALIZE = "dict(norm_obs=True, norm_reward=False)"  # the zoo's VecNormalize of the observations only


RESCALE_OBS = {"gymnasium.wrappers.RescaleObservation": {"min_obs": -1.0, "max_obs": 1.0}}


def rescaled_wrappers(task: str) -> list:
    """The YAML's env wrappers for ``task`` followed by a rescaling of the observations to [-1, 1] from the
    observation space's bounds (a fixed map)."""
    import yaml

    hp = yaml.safe_load((ROOT / "hyperparams" / "mapprop.yml").read_text())[task]
    return [*hp.get("env_wrapper", []), RESCALE_OBS]


def trial_overrides(
    trial: optuna.Trial, normalize: bool = False, output_variance: bool = False, rescale_task: str | None = None
) -> dict:
    """MAPProp's sampler's values for ``trial``, as hyperparameter overrides of the YAML (n_envs included).

    :param normalize: every trial with the zoo's observation normalisation
    :param output_variance: also sample the actor's output variance (a Gaussian head's exploration noise;
        the sampler ties it to the second layer's)
    :param rescale_task: every trial with this task's observations rescaled (:func:`rescaled_wrappers`)
    """
    from sb3_mapprop.zoo import sample_mapprop_params

    params = sample_mapprop_params(trial, n_actions=0, n_envs=1, additional_args={})
    params["n_envs"] = trial.params["n_envs"]
    if output_variance:
        params["actor_variances"] = [*params["actor_variances"][:-1], trial.suggest_float("var_out", 0.05, 2.0, log=True)]
    if normalize:
        params["normalize"] = NORMALIZE
    if rescale_task is not None:
        params["env_wrapper"] = rescaled_wrappers(rescale_task)
    return params


def objective(task: str, seeds: list[int], episodes: int | None = None, **sampling: Any):
    def run(trial: optuna.Trial) -> float:
        overrides = trial_overrides(trial, **sampling)
        name = f"tune_trial{trial.number}"
        reproduce.ALGOS[name] = ("mapprop", overrides)
        metrics = []
        with tempfile.TemporaryDirectory() as results:
            for step, seed in enumerate(seeds):
                try:
                    reproduce.run_one(task, name, seed, results, episodes=episodes)
                except FloatingPointError as e:  # a refused update: the setting diverges
                    trial.set_user_attr("diverged", str(e)[:300])
                    raise optuna.TrialPruned() from e
                result = json.loads(reproduce.result_path(Path(results), task, name, seed).read_text())
                metrics.append(float(np.mean(result["returns"])))
                trial.report(float(np.mean(metrics)), step)
                if trial.should_prune():
                    raise optuna.TrialPruned()
        trial.set_user_attr("per_seed", metrics)
        trial.set_user_attr("overrides", json.dumps(overrides))
        return float(np.mean(metrics))

    return run


def yaml_trial(task: str, output_variance: bool = False) -> dict:
    """``hyperparams/mapprop.yml``'s entry for ``task`` in the sampler's parameters (to enqueue as a trial:
    the study then scores the YAML on its own seeds)."""
    import yaml

    hp = yaml.safe_load((ROOT / "hyperparams" / "mapprop.yml").read_text())[task]
    actor, critic = hp["actor_variances"], hp["critic_variances"]
    scales, critic_scales = hp["actor_lr_scales"], hp["critic_lr_scales"]
    return ({"var_out": actor[-1]} if output_variance else {}) | {
        "var1": actor[0], "var_ratio": actor[1] / actor[0],
        "critic_var1": critic[0], "critic_var_ratio": critic[1] / critic[0],
        "lr": hp["learning_rate"], "lr_decay": scales[1] / scales[0], "lr_decay_out": scales[2] / scales[1],
        "critic_lr_mult": critic_scales[0] / scales[0],
        "n_settle_steps": hp["n_settle_steps"], "temperature": hp.get("temperature", 1.0),
        "gae_lambda": hp["gae_lambda"], "gamma": hp["gamma"], "n_steps": 1, "n_envs": hp["n_envs"],
    }  # fmt: skip


def study_for(task: str, results: Path = RESULTS, name: str | None = None) -> optuna.Study:
    path = results / task / "paper_metric.db"
    path.parent.mkdir(parents=True, exist_ok=True)
    return optuna.create_study(
        study_name=name or f"mapprop-{task}-paper-metric-2",
        storage=f"sqlite:///{path}",
        direction="maximize",
        sampler=optuna.samplers.TPESampler(n_startup_trials=8),
        pruner=optuna.pruners.MedianPruner(n_startup_trials=5),
        load_if_exists=True,
    )


def report(study: optuna.Study, top: int) -> None:
    done = sorted((t for t in study.trials if t.value is not None), key=lambda t: -t.value)
    states = [t.state.name for t in study.trials]
    print(f"{len(states)} trials: {states.count('COMPLETE')} complete, {states.count('PRUNED')} pruned")
    print("| trial | metric (mean over seeds) | per seed | overrides |")
    print("|---|---|---|---|")
    for t in done[:top]:
        print(f"| {t.number} | {t.value:.2f} | {', '.join(f'{v:.1f}' for v in t.user_attrs['per_seed'])} | "
              f"`{t.user_attrs['overrides']}` |")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True, choices=list(reproduce.EPISODES))
    parser.add_argument("--trials", type=int, default=30, help="trials to run in this process")
    parser.add_argument("--seeds", type=int, nargs="+", default=[100, 101], help="seeds of every trial")
    parser.add_argument("--report", action="store_true", help="print the best trials, run nothing")
    parser.add_argument("--top", type=int, default=5)
    parser.add_argument("--episodes", type=int, help="episodes per run (default: the paper's budget)")
    parser.add_argument("--results", type=Path, default=RESULTS, help="where the study's sqlite file goes")
    parser.add_argument("--study-name", help="default mapprop-TASK-paper-metric-2 (the sampler with lr_decay_out)")
    parser.add_argument("--enqueue-yaml", action="store_true", help="first a trial of the YAML's own settings")
    parser.add_argument("--normalize", action="store_true", help="every trial with observation normalisation")
    parser.add_argument("--output-variance", action="store_true", help="also sample the actor's output variance")
    parser.add_argument("--rescale-obs", action="store_true", help="every trial with observations rescaled to [-1, 1]")
    args = parser.parse_args()
    study = study_for(args.task, args.results, args.study_name)
    if args.enqueue_yaml:
        study.enqueue_trial(yaml_trial(args.task, args.output_variance), skip_if_exists=True)
    if not args.report:
        sampling = {
            "normalize": args.normalize,
            "output_variance": args.output_variance,
            "rescale_task": args.task if args.rescale_obs else None,
        }
        study.optimize(objective(args.task, args.seeds, args.episodes, **sampling), n_trials=args.trials)
    report(study, args.top)


if __name__ == "__main__":
    main()
