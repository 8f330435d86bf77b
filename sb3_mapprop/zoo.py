"""Registration of MAPProp with the RL Zoo (rl_zoo3) and its Optuna hyperparameter sampler.

rl_zoo3 has no plugin hook, so :func:`register` adds MAPProp to the tables its trainer reads
(``ALGOS``, ``HYPERPARAMS_SAMPLER``, ``HYPERPARAMS_CONVERTER``) and swaps in an
:class:`~rl_zoo3.exp_manager.ExperimentManager` subclass that makes tuning robust:

* a trial whose update diverges (:class:`~sb3_mapprop.NonFiniteUpdateError`) is pruned, any other
  error fails the trial; both keep their reason in the trial's ``user_attrs`` and the study goes on;
* a database storage (``sqlite://``, ``postgresql://``, ``mysql://``) gets Optuna's heartbeat, so a
  trial whose worker was killed is marked failed and retried by a live worker;
* with ``-optimize`` and no ``--storage``, trials go to a local sqlite file (no server needed), so
  none is lost when the process stops.
"""

from __future__ import annotations

import contextlib
import copy
import os
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any, ClassVar

import optuna
from optuna.storages import RDBStorage, RetryFailedTrialCallback

from sb3_mapprop.mapprop import MAPProp, NonFiniteUpdateError

if TYPE_CHECKING:
    from rl_zoo3.exp_manager import ExperimentManager

ALGO_NAME = "mapprop"
# Seconds; a killed worker's trial is marked failed once its heartbeat is older than the grace period.
# The environment variables exist so tests need not wait long.
HEARTBEAT_INTERVAL = int(os.environ.get("MAPPROP_OPTUNA_HEARTBEAT_INTERVAL", "10"))
HEARTBEAT_GRACE = int(os.environ.get("MAPPROP_OPTUNA_HEARTBEAT_GRACE", "30"))
N_ENVS_CHOICES = [1, 2, 4]


def sample_mapprop_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sample what matters for MAP propagation: per-layer variances and learning rates, N, T, lambda,
    gamma, n_steps and n_envs. Variances grow and rates shrink with depth (the paper's finding), so
    both are sampled as a first-layer value and a ratio per layer.
    """
    var1 = trial.suggest_float("var1", 1e-3, 0.3, log=True)
    var_ratio = trial.suggest_float("var_ratio", 1.0, 10.0, log=True)
    critic_var1 = trial.suggest_float("critic_var1", 1e-3, 0.3, log=True)
    critic_var_ratio = trial.suggest_float("critic_var_ratio", 1.0, 10.0, log=True)
    lr = trial.suggest_float("lr", 1e-3, 5e-2, log=True)
    lr_decay = trial.suggest_float("lr_decay", 1e-4, 1e-1, log=True)
    critic_lr_mult = trial.suggest_float("critic_lr_mult", 0.5, 4.0, log=True)
    return convert_mapprop_params(
        {
            "var1": var1,
            "var_ratio": var_ratio,
            "critic_var1": critic_var1,
            "critic_var_ratio": critic_var_ratio,
            "lr": lr,
            "lr_decay": lr_decay,
            "critic_lr_mult": critic_lr_mult,
            "n_settle_steps": trial.suggest_categorical("n_settle_steps", [5, 10, 20, 40]),
            "temperature": trial.suggest_float("temperature", 0.5, 8.0, log=True),
            "gae_lambda": trial.suggest_categorical("gae_lambda", [0.8, 0.9, 0.95, 0.97, 0.99]),
            "gamma": trial.suggest_categorical("gamma", [0.95, 0.98, 0.99, 0.995]),
            "n_steps": trial.suggest_categorical("n_steps", [1, 2, 4, 8]),
            "n_envs": trial.suggest_categorical("n_envs", N_ENVS_CHOICES),
        }
    )


def convert_mapprop_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Turn the sampler's flat values into MAPProp keyword arguments (also used by ``--trial-id`` loading)."""
    params = dict(sampled_params)
    var1, ratio = params.pop("var1"), params.pop("var_ratio")
    cvar1, cratio = params.pop("critic_var1"), params.pop("critic_var_ratio")
    lr, decay, critic_mult = params.pop("lr"), params.pop("lr_decay"), params.pop("critic_lr_mult")
    params.pop("n_envs", None)  # n_envs is read by the zoo from the hyperparameters, not by MAPProp
    params.update(
        learning_rate=lr,
        actor_variances=[var1, var1 * ratio, var1 * ratio],
        critic_variances=[cvar1, cvar1 * cratio, cvar1 * cratio],
        actor_lr_scales=[1.0, decay, decay**2],
        critic_lr_scales=[critic_mult, critic_mult * decay, critic_mult * decay**2],
    )
    return params


def rdb_storage(url: str, attempts: int = 5) -> RDBStorage:
    """
    An RDBStorage with a heartbeat and a retry of trials whose worker died.

    Workers started together on a new database race to create its tables; the losers see an
    integrity error, so creation is retried (the tables exist by then).
    """
    from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError

    for attempt in range(attempts):
        try:
            return RDBStorage(
                url,
                heartbeat_interval=HEARTBEAT_INTERVAL,
                grace_period=HEARTBEAT_GRACE,
                failed_trial_callback=RetryFailedTrialCallback(max_retry=1),
            )
        except (IntegrityError, OperationalError, ProgrammingError):
            if attempt == attempts - 1:
                raise
            time.sleep(0.5 * (attempt + 1))
    raise AssertionError("unreachable")


@contextlib.contextmanager
def heartbeat_storage() -> Iterator[None]:
    """While active, ``optuna.create_study`` given a database URL uses an RDBStorage with a heartbeat."""
    original = optuna.create_study

    def create_study(*args: Any, storage: Any = None, **kwargs: Any) -> optuna.Study:
        if isinstance(storage, str) and storage.split(":", 1)[0].split("+", 1)[0] in ("sqlite", "postgresql", "mysql"):
            storage = rdb_storage(storage)
        return original(*args, storage=storage, **kwargs)

    optuna.create_study = create_study  # type: ignore[assignment]
    try:
        yield
    finally:
        optuna.create_study = original  # type: ignore[assignment]


def make_experiment_manager_class() -> type[ExperimentManager]:
    """The zoo's ExperimentManager with robust trials and heartbeat storages (imported lazily)."""
    from rl_zoo3.exp_manager import ExperimentManager

    class MAPPropExperimentManager(ExperimentManager):
        _mapprop: ClassVar[bool] = True  # marks the zoo as patched (register() runs once)

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            if self.optimize_hyperparameters and self.storage is None:
                os.makedirs(self.log_folder, exist_ok=True)
                self.storage = f"sqlite:///{os.path.abspath(os.path.join(self.log_folder, 'optuna.db'))}"
                if self.study_name is None:
                    self.study_name = f"{self.algo}-{self.env_name}"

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
                trial.set_user_attr("fail_reason", f"{type(e).__name__}: {e}")
                print(f"Trial {trial.number} failed: {type(e).__name__}: {e}")
                return float("nan")  # Optuna records a NaN objective as a failed trial and goes on

        def hyperparameters_optimization(self) -> None:
            with heartbeat_storage():
                try:
                    super().hyperparameters_optimization()
                except ValueError:
                    # the zoo's report needs a best trial; without one, list what happened instead
                    if self.storage is None:  # nothing stored to list
                        raise
                    study = optuna.load_study(study_name=self.study_name, storage=self.storage)
                    if any(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials):
                        raise
                    print(f"No trial of study {self.study_name!r} completed:")
                    for t in study.trials:
                        reason = t.user_attrs.get("pruned_reason") or t.user_attrs.get("fail_reason", "")
                        print(f"  trial {t.number}: {t.state.name} {reason}")

    return MAPPropExperimentManager


def register() -> None:
    """Make ``--algo mapprop`` known to rl_zoo3's trainer, tuner, enjoy and plot scripts."""
    import rl_zoo3
    import rl_zoo3.exp_manager
    import rl_zoo3.hyperparams_opt
    import rl_zoo3.train
    import rl_zoo3.utils

    for table in (rl_zoo3.utils.ALGOS, rl_zoo3.ALGOS, rl_zoo3.train.ALGOS, rl_zoo3.exp_manager.ALGOS):
        table[ALGO_NAME] = MAPProp
    rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER[ALGO_NAME] = sample_mapprop_params
    rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER[ALGO_NAME] = convert_mapprop_params
    if not getattr(rl_zoo3.train.ExperimentManager, "_mapprop", False):
        # rl_zoo3.train looks the class up by name when it runs, so rebinding the name is the hook
        rl_zoo3.train.ExperimentManager = make_experiment_manager_class()  # type: ignore[misc]
