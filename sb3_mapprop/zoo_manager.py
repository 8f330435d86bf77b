"""The RL Zoo's ``ExperimentManager`` for MAPProp: robust trials and heartbeat storages, atomic checkpoints, the
run's summary. This module imports rl_zoo3; :func:`sb3_mapprop.zoo.register` installs the class."""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
import warnings
from typing import Any, ClassVar

import numpy as np
import optuna
from optuna.study import MaxTrialsCallback
from optuna.trial import TrialState
from rl_zoo3.exp_manager import ExperimentManager
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback

from sb3_mapprop import zoo
from sb3_mapprop.callbacks import AtomicCheckpointCallback, EpisodeCounterCallback, atomic_save
from sb3_mapprop.common.errors import NonFiniteUpdateError
from sb3_mapprop.zoo import (
    ALGO_NAMES,
    N_ENVS_CHOICES,
    _is_database_url,
    best_trial_entry,
    log_interval_for,
    rdb_storage,
    redact,
    redacted_argv,
    write_report,
)


class MAPPropExperimentManager(ExperimentManager):
    _mapprop: ClassVar[bool] = True  # marks the zoo as patched (register() runs once)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # the zoo dumps these arguments to args.yml: no password there (self.storage keeps the real URL)
        if isinstance(self.args, argparse.Namespace):
            self.args = argparse.Namespace(**redact(vars(self.args)))
        self.episode_counter: EpisodeCounterCallback | None = None
        self.train_seconds = 0.0
        if zoo.STOCHASTIC_EVAL:
            self.deterministic_eval = False
        if self.optimize_hyperparameters and self.storage is None:
            os.makedirs(self.log_folder, exist_ok=True)
            self.storage = f"sqlite:///{os.path.abspath(os.path.join(self.log_folder, 'optuna.db'))}"
            if self.study_name is None:
                self.study_name = f"{self.algo}-{self.env_name}"

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        hyperparams, saved = super().read_hyperparameters()
        self._saved_hyperparams = dict(saved)  # the base of the best trial's printed entry
        return hyperparams, saved

    @property
    def _tuning_only(self) -> bool:
        return bool(self.optimize_hyperparameters) and not self.continue_training

    def create_log_folder(self) -> None:
        if not self._tuning_only:  # a study saves no model: no run folder for `enjoy` to pick as the latest
            super().create_log_folder()

    def create_envs(self, n_envs: int, eval_env: bool = False, no_log: bool = False) -> Any:
        # tuning: the env built to read the spaces writes no monitor file, which would create the run folder
        return super().create_envs(n_envs, eval_env=eval_env, no_log=no_log or self._tuning_only)

    def _save_config(self, saved_hyperparams: dict[str, Any]) -> None:
        with redacted_argv():  # command.txt is the command line
            super()._save_config(saved_hyperparams)

    def create_callbacks(self) -> None:
        super().create_callbacks()
        # --save-freq: the same checkpoints, written atomically
        self.callbacks = [
            AtomicCheckpointCallback(
                save_freq=cb.save_freq,
                save_path=cb.save_path,
                name_prefix=cb.name_prefix,
                save_replay_buffer=cb.save_replay_buffer,
                save_vecnormalize=cb.save_vecnormalize,
                verbose=cb.verbose,
            )
            if type(cb) is CheckpointCallback
            else cb
            for cb in self.callbacks
        ]
        if not self.optimize_hyperparameters:
            self.episode_counter = EpisodeCounterCallback()
            self.callbacks.append(self.episode_counter)  # last: the zoo ends callbacks[0], the progress bar

    def learn(self, model: BaseAlgorithm) -> None:
        if self.log_interval == -1 and self.algo in ALGO_NAMES:  # the zoo's "no change": SB3's 100 rollouts
            self.log_interval = log_interval_for(model.n_envs, getattr(model, "n_steps", 1))
        start = time.perf_counter()
        try:
            super().learn(model)
        finally:
            self.train_seconds = time.perf_counter() - start

    def save_trained_model(self, model: BaseAlgorithm) -> None:
        print(f"Saving to {self.save_path}")
        model_path = os.path.join(self.save_path, f"{self.env_name}.zip")
        atomic_save(model.save, model_path)
        if hasattr(model, "save_replay_buffer") and self.save_replay_buffer:
            print("Saving replay buffer")
            atomic_save(model.save_replay_buffer, os.path.join(self.save_path, "replay_buffer.pkl"))
        if self.normalize:
            vec_normalize = model.get_vec_normalize_env()
            assert vec_normalize is not None
            atomic_save(vec_normalize.save, os.path.join(self.params_path, "vecnormalize.pkl"))
        print(self.summary(model, model_path))

    def summary(self, model: BaseAlgorithm, model_path: str) -> str:
        """One line at the end of training: episodes, steps, time, evaluation returns, saved files."""
        episodes = "?" if self.episode_counter is None else str(self.episode_counter.episodes)
        minutes, seconds = divmod(round(self.train_seconds), 60)
        parts = [f"Done: {episodes} episodes, {model.num_timesteps} steps in {minutes}m{seconds:02d}s"]
        evals = [cb for cb in self.callbacks if isinstance(cb, EvalCallback) and np.isfinite(cb.best_mean_reward)]
        if evals:
            ev = evals[0]
            parts.append(
                f"evaluation return ({ev.n_eval_episodes} episodes): final {ev.last_mean_reward:.1f}, "
                f"best {ev.best_mean_reward:.1f}"
            )
        else:
            parts.append("no evaluation ran (--eval-freq)")
        saved = f"model saved to {model_path}"
        best = os.path.join(self.save_path, "best_model.zip")
        if evals and os.path.exists(best):
            saved += f", best model to {best}"
        parts.append(saved)
        return "; ".join(parts)

    def objective(self, trial: optuna.Trial) -> float:
        # n_envs decides the envs the zoo builds, so it is drawn before them, on a copy of the
        # manager (trials may run in threads); the sampler's later draw of it returns the same value
        manager = copy.copy(self)
        manager.n_envs = trial.suggest_categorical("n_envs", N_ENVS_CHOICES)
        try:
            return ExperimentManager.objective(manager, trial)
        except optuna.TrialPruned as e:
            if e.__cause__ is not None:
                trial.set_user_attr("pruned_reason", f"{type(e.__cause__).__name__}: {e.__cause__}")
            raise
        except NonFiniteUpdateError as e:
            trial.set_user_attr("pruned_reason", f"{type(e).__name__}: {e}")
            raise optuna.TrialPruned(str(e)) from e
        except Exception as e:  # a failed trial must not end the study
            trial.set_user_attr("fail_reason", redact(f"{type(e).__name__}: {e}"))
            print(redact(f"Trial {trial.number} failed: {type(e).__name__}: {e}"))
            return float("nan")  # Optuna records a NaN objective as a failed trial and goes on

    def _study_storage(self) -> Any:
        storage: Any = self.storage
        if _is_database_url(storage):
            return rdb_storage(storage)
        if isinstance(storage, str) and storage.endswith(".log"):
            os.makedirs(os.path.dirname(os.path.abspath(storage)), exist_ok=True)
            return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))  # type: ignore[attr-defined]
        return storage

    def hyperparameters_optimization(self) -> None:
        """
        rl_zoo3 2.9.2's tuning loop, with a heartbeat storage, no password in the study's ``command``
        attribute, the warnings or the report (:func:`write_report`: private, uniquely named), and a
        list of what happened instead of an error when no trial completed.
        """
        if self.verbose > 0:
            print("Optimizing hyperparameters")
        if self.storage is not None and self.study_name is None:
            warnings.warn(
                f"You passed a remote storage: {redact(self.storage)} but no `--study-name`."
                "The study name will be generated by Optuna, make sure to re-use the same study name "
                "when you want to do distributed hyperparameter optimization."
            )
        if self.tensorboard_log is not None:
            warnings.warn("Tensorboard log is deactivated when running hyperparameter optimization")
            self.tensorboard_log = None

        sampler = self._create_sampler(self.sampler)
        pruner = self._create_pruner(self.pruner)
        if self.verbose > 0:
            print(f"Sampler: {self.sampler} - Pruner: {self.pruner}")
        study = optuna.create_study(
            sampler=sampler,
            pruner=pruner,
            storage=self._study_storage(),
            study_name=self.study_name,
            load_if_exists=True,
            direction="maximize",
        )
        if "command" not in study.user_attrs:
            study.set_user_attr("command", redact(" ".join(getattr(sys, "orig_argv", sys.argv))))
            for key in sorted(self._hyperparams):
                study.set_user_attr(key, redact(str(self._hyperparams[key])))

        try:
            if self.max_total_trials is not None:
                # running trials count, otherwise there are max_total_trials + number of workers in total
                counted_states = [TrialState.COMPLETE, TrialState.RUNNING, TrialState.PRUNED]
                if len(study.get_trials(states=counted_states)) < self.max_total_trials:
                    study.optimize(
                        self.objective,
                        n_jobs=self.n_jobs,
                        callbacks=[MaxTrialsCallback(self.max_total_trials, states=counted_states)],
                        gc_after_trial=True,
                    )
            else:
                study.optimize(self.objective, n_jobs=self.n_jobs, n_trials=self.n_trials, gc_after_trial=True)
        except KeyboardInterrupt:
            pass

        print("Number of finished trials: ", len(study.trials))
        if not any(t.state == TrialState.COMPLETE for t in study.trials):
            print(f"No trial of study {study.study_name!r} completed:")
            for t in study.trials:
                reason = t.user_attrs.get("pruned_reason") or t.user_attrs.get("fail_reason", "")
                print(f"  trial {t.number}: {t.state.name} {reason}")
            return
        self._report(study)

    def _report(self, study: optuna.Study) -> None:
        """The zoo's printout of the best trial, the report files (:func:`write_report`) and the plots."""
        print("Best trial:")
        trial = study.best_trial
        print("Value: ", trial.value)
        print("Params: ")
        for key, value in trial.params.items():
            print(f"    {key}: {value}")
        print("User Attributes: ")
        for key, value in trial.user_attrs.items():
            print(f"    {key}: {value}")
        if self.algo in ALGO_NAMES:  # the sampler's names are not MAPProp's: the entry to paste
            print(f"As a hyperparameter file entry (hyperparams/{self.algo}.yml, or a file for --conf-file):")
            print(best_trial_entry(self.env_name.gym_id, getattr(self, "_saved_hyperparams", {}), trial.params))

        report_name = (
            f"report_{self.env_name}_{self.n_trials}-trials-{self.n_timesteps}-{self.sampler}-{self.pruner}_{int(time.time())}"
        )
        log_path = write_report(study, os.path.join(self.log_folder, self.algo, report_name))
        if self.verbose:
            print(f"Wrote report to {log_path}.csv and .pkl")

        if self.no_optim_plots:
            return
        try:
            from optuna.visualization import plot_optimization_history, plot_param_importances

            fig1 = plot_optimization_history(study)
            fig2 = plot_param_importances(study)
            fig1.show()
            fig2.show()
        except (ValueError, ImportError, RuntimeError):
            pass
