"""Tune MAPProp on the paper's metric itself: each trial trains the task's full episode budget (as
``benchmarks.reproduce``: the zoo's ExperimentManager over ``hyperparams/mapprop.yml``, the trial's values
overriding the YAML's) on a few seeds, and scores the mean over them of the mean return over all episodes.

The zoo's own tuner (``train.py -optimize``) scores a trial by an evaluation at the end of a shorter
budget; on these tasks that picked settings that learn fast once and fail on other seeds
(docs/reproduction.md, "Tuning on the paper's metric"). Here the values come from the same sampler
(:func:`sb3_mapprop.zoo.sample_mapprop_params`) and Optuna's TPE sampler and median pruner (a trial is
pruned after a seed whose metric is below the median of the other trials' at that seed). The study lives
in an sqlite file: run the command again, or in a second process, and it goes on / shares the work.

    python -m benchmarks.tune_paper_metric --task Acrobot-v1 --trials 30 --seeds 100 101 --enqueue-yaml
    python -m benchmarks.tune_paper_metric --task Acrobot-v1 --report
    python -m benchmarks.tune_paper_metric --task MountainCarContinuous-v0 --rescale-obs --output-variance \\
        --study-name mapprop-mc-rescale --seeds 100 101 102 --enqueue-yaml
    python -m benchmarks.tune_paper_metric --task Acrobot-v1 --around-yaml --study-name mapprop-Acrobot-v1-local \\
        --seeds 100 101 102 103 --enqueue-yaml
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


def yaml_entry(task: str, base: str = "mapprop") -> dict:
    """``hyperparams/BASE.yml``'s entry for ``task`` (``mapprop``: the paper's settings)."""
    import yaml

    return yaml.safe_load((ROOT / "hyperparams" / f"{base}.yml").read_text())[task]


RESCALE_OBS = {"gymnasium.wrappers.RescaleObservation": {"min_obs": -1.0, "max_obs": 1.0}}


def rescaled_wrappers(task: str) -> list:
    """The YAML's env wrappers for ``task`` followed by a rescaling of the observations to [-1, 1] from the
    observation space's bounds (a fixed map)."""
    hp = yaml_entry(task)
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


# the YAML's values scaled in local studies (``--around-yaml``): factor ranges, log-uniform
LOCAL_FACTORS = {
    "actor_lr_x": (0.25, 4.0),
    "critic_lr_x": (0.25, 8.0),
    "actor_var_x": (0.25, 4.0),
    "critic_var_x": (0.25, 4.0),
    "temperature_x": (0.5, 2.0),
    "anneal_x": (0.25, 4.0),
}
LOCAL_CHOICES = {"gamma": [0.98, 0.99, 0.995], "gae_lambda": [0.9, 0.95, 0.97, 0.99]}


def _local_factors(hp: dict) -> list[str]:
    """The factors that apply to a YAML entry (no temperature for a Gaussian head, no horizon without annealing)."""
    absent = {"temperature_x": "temperature" not in hp, "anneal_x": "lr_anneal_steps" not in hp}
    return [name for name in LOCAL_FACTORS if not absent.get(name, False)]


def _scaled(values: list[float], factor: float) -> list[float]:
    return [float(v) * factor for v in values]


def local_overrides(trial: optuna.Trial, task: str, base: str = "mapprop") -> dict:
    """The YAML's entry for ``task`` with each group of settings scaled by a sampled factor (rates of each
    net, variances of each net, temperature, annealing horizon) and gamma / lambda from a few values around
    it: a search near settings known to work, where the global sampler's space is mostly settings that fail.
    Every factor 1 (and the YAML's gamma and lambda) is the YAML itself.

    :param base: the hyperparameter file (``hyperparams/BASE.yml``) whose entry is scaled
    """
    hp = yaml_entry(task, base)
    x = {name: trial.suggest_float(name, *LOCAL_FACTORS[name], log=True) for name in _local_factors(hp)}
    out: dict[str, Any] = {name: trial.suggest_categorical(name, choices) for name, choices in LOCAL_CHOICES.items()}
    # learning_rate multiplies both nets' scales: the critic's scales carry its factor over the actor's
    out["learning_rate"] = float(hp["learning_rate"]) * x["actor_lr_x"]
    for key in ("critic_lr_scales", "critic_lr_scales_end"):
        if key in hp:
            out[key] = _scaled(hp[key], x["critic_lr_x"] / x["actor_lr_x"])
    out["actor_variances"] = _scaled(hp["actor_variances"], x["actor_var_x"])
    out["critic_variances"] = _scaled(hp["critic_variances"], x["critic_var_x"])
    if "temperature_x" in x:
        out["temperature"] = float(hp["temperature"]) * x["temperature_x"]
    if "anneal_x" in x:
        out["lr_anneal_steps"] = round(hp["lr_anneal_steps"] * x["anneal_x"])
    return out


def local_yaml_trial(task: str, base: str = "mapprop") -> dict:
    """The YAML's own settings in :func:`local_overrides`' parameters (every factor 1)."""
    hp = yaml_entry(task, base)
    return dict.fromkeys(_local_factors(hp), 1.0) | {"gamma": hp["gamma"], "gae_lambda": hp["gae_lambda"]}


def objective(
    task: str, seeds: list[int], episodes: int | None = None, around_yaml: bool = False, base: str = "mapprop", **sampling: Any
):
    """The study's objective; ``base`` is the hyperparameter file a local study (``around_yaml``) scales and
    every trial overrides."""

    def run(trial: optuna.Trial) -> float:
        overrides = local_overrides(trial, task, base) if around_yaml else trial_overrides(trial, **sampling)
        name = f"tune_trial{trial.number}"
        reproduce.ALGOS[name] = (base, overrides)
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
    hp = yaml_entry(task)
    actor, critic = hp["actor_variances"], hp["critic_variances"]
    scales, critic_scales = hp["actor_lr_scales"], hp["critic_lr_scales"]
    return ({"var_out": actor[-1]} if output_variance else {}) | {
        "var1": actor[0], "var_ratio": actor[1] / actor[0],
        "critic_var1": critic[0], "critic_var_ratio": critic[1] / critic[0],
        "lr": hp["learning_rate"], "lr_decay": scales[1] / scales[0], "lr_decay_out": scales[2] / scales[1],
        "critic_lr_mult": critic_scales[0] / scales[0],
        "n_settle_steps": hp["n_settle_steps"], "temperature": hp.get("temperature", 1.0),
        "gae_lambda": hp["gae_lambda"], "gamma": hp["gamma"], "n_envs": hp["n_envs"],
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
    # complete trials only: a pruned one keeps the metric of the seeds it ran (fewer, and lower)
    done = sorted((t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE), key=lambda t: -(t.value or 0.0))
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
    parser.add_argument("--around-yaml", action="store_true", help="scale the YAML's settings (local_overrides)")
    parser.add_argument(
        "--yaml",
        default="mapprop",
        choices=["mapprop", "mapprop_tuned"],
        help="the file --around-yaml scales (hyperparams/YAML.yml)",
    )
    args = parser.parse_args()
    if args.yaml != "mapprop" and not args.around_yaml:
        parser.error("--yaml picks the entry a local study scales: use it with --around-yaml")
    if args.around_yaml and (args.normalize or args.output_variance or args.rescale_obs):
        parser.error("--around-yaml scales the YAML's own settings: no --normalize, --output-variance or --rescale-obs")
    study = study_for(args.task, args.results, args.study_name)
    if args.enqueue_yaml:
        first = local_yaml_trial(args.task, args.yaml) if args.around_yaml else yaml_trial(args.task, args.output_variance)
        study.enqueue_trial(first, skip_if_exists=True)
    if not args.report:
        sampling = {
            "normalize": args.normalize,
            "output_variance": args.output_variance,
            "rescale_task": args.task if args.rescale_obs else None,
        }
        run = objective(args.task, args.seeds, args.episodes, args.around_yaml, args.yaml, **sampling)
        study.optimize(run, n_trials=args.trials)
    report(study, args.top)


if __name__ == "__main__":
    main()
