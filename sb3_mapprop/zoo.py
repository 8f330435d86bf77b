"""Registration of MAPProp with the RL Zoo (rl_zoo3) and its Optuna hyperparameter sampler.

rl_zoo3 has no plugin hook, so :func:`register` adds MAPProp to the tables its trainer reads
(``ALGOS``, ``HYPERPARAMS_SAMPLER``, ``HYPERPARAMS_CONVERTER``) and swaps in an
:class:`~rl_zoo3.exp_manager.ExperimentManager` subclass that makes tuning robust:

* a trial whose update diverges (:class:`~sb3_mapprop.NonFiniteUpdateError`) is pruned, any other
  error fails the trial; both keep their reason in the trial's ``user_attrs`` and the study goes on;
* a database storage (``sqlite://``, ``postgresql://``, ``mysql://``) gets Optuna's heartbeat, so a
  trial whose worker was killed is marked failed and retried by a live worker;
* with ``-optimize`` and no ``--storage``, trials go to a local sqlite file (no server needed), so
  none is lost when the process stops;
* no storage password reaches the disk or the console: it is redacted (``postgresql://user:***@host/db``)
  in ``args.yml``, ``command.txt``, the study's ``command`` attribute, the zoo's warnings and the report;
  the report files (``report_*.csv`` / ``.pkl``) are private to the user (mode 0600) and uniquely named
  (pid and a counter), so workers finishing in the same second do not overwrite each other's; the
  report's pickle holds an in-memory copy of the study, which loads without a database;
* ``--save-freq`` checkpoints and the final model are written atomically (temporary file, fsync,
  ``os.replace``): a process killed mid-write leaves no unreadable ``.zip``;
* ``mapprop``'s default ``--log-interval`` prints SB3's table about every 2,000 env steps, and training ends
  with a one-line summary (episodes, evaluation returns, where the model was saved);
* ``-optimize`` creates no run folder (a study saves no model; ``enjoy`` would pick the empty folder as the
  latest run), and the best trial is also printed as the hyperparameter file entry it ran
  (:func:`best_trial_entry`), not only under the sampler's names.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import re
import sys
import time
import warnings
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
import optuna
from optuna.storages import RDBStorage

from sb3_mapprop.async_mapprop import AsyncMAPProp
from sb3_mapprop.mapprop import MAPProp

try:  # Optuna >= 4.9; RetryFailedTrialCallback and failed_trial_callback are deprecated there
    from optuna.storages import RetryHeartbeatStaleTrialCallback as _RetryCallback

    _RETRY_KWARG = "heartbeat_stale_trial_callback"
except ImportError:  # pragma: no cover - older Optuna
    from optuna.storages import RetryFailedTrialCallback as _RetryCallback

    _RETRY_KWARG = "failed_trial_callback"

if TYPE_CHECKING:
    from rl_zoo3.exp_manager import ExperimentManager

ALGO_NAME = "mapprop"
# the asynchronous variant (AsyncMAPProp), its own hyperparameter file hyperparams/mapprop_async.yml
ASYNC_ALGO_NAME = "mapprop_async"
# settings found here to beat the paper's (hyperparams/mapprop_tuned.yml), each entry marked with its measurement
TUNED_ALGO_NAME = "mapprop_tuned"
ALGO_NAMES = (ALGO_NAME, ASYNC_ALGO_NAME, TUNED_ALGO_NAME)
# Seconds; a killed worker's trial is marked failed once its heartbeat is older than the grace period.
# The environment variables exist so tests need not wait long.
HEARTBEAT_INTERVAL = int(os.environ.get("MAPPROP_OPTUNA_HEARTBEAT_INTERVAL", "10"))
HEARTBEAT_GRACE = int(os.environ.get("MAPPROP_OPTUNA_HEARTBEAT_GRACE", "30"))
N_ENVS_CHOICES = [1, 2, 4]
# Box action spaces (the zoo passes their dimension as n_actions, 0 for the others) also draw the hidden sizes
NET_ARCH_CHOICES = {"64-32": [64, 32], "64-64": [64, 64], "128-128": [128, 128]}
GAMMA_CHOICES = [0.95, 0.98, 0.99, 0.995]
# learn the Gaussian head's variance (MAPProp's output_variance_lr_scale; 0 keeps it fixed at out_var)
LEARNED_VARIANCE_CHOICES = [0.0, 0.3, 1.0, 3.0]
# Box actions: the critic's rule too (which one learns better differs between the MuJoCo tasks)
CRITIC_RULE_CHOICES = ["paper", "reference"]
# Box actions: also the short horizon the zoo gives Pendulum-v1 (0.9) and the long one of its MuJoCo PPO (0.999)
BOX_GAMMA_CHOICES = [0.9, 0.95, 0.98, 0.99, 0.995, 0.999]
# about how many env steps between two of SB3's log tables in `train.py` (mapprop's default --log-interval)
LOG_EVERY_STEPS = 2000
# evaluations (the EvalCallback, and the trials' objective when tuning) sample their actions instead of
# taking the mean: MAPProp's policy is a network of stochastic units, and on a task whose mean action is
# a poor policy (MountainCarContinuous: the car stays still) a deterministic objective steers a study to it.
# Set by train.py's ``--stochastic-eval``.
STOCHASTIC_EVAL = False
# the study system attribute that records that a stale trial was retried (at most one retry per trial)
RETRY_CLAIM_PREFIX = "mapprop:retried:"

# scheme://user:password@ -> scheme://user:***@ (the password runs to the token's last "@")
_URL_PASSWORD = re.compile(r"(?P<head>\b[A-Za-z][A-Za-z0-9+.\-]*://[^:/@\s]*):(?P<password>\S*)@")


def redact(value: Any) -> Any:
    """
    ``value`` with the password of every URL in it replaced by ``***`` (strings, and lists, tuples and dicts
    of them, recursively); anything else is returned unchanged.

    >>> redact("--storage postgresql://user:pw@host/db")
    '--storage postgresql://user:***@host/db'
    """
    if isinstance(value, str):
        return _URL_PASSWORD.sub(r"\g<head>:***@", value)
    if type(value) in (list, tuple):
        return type(value)(redact(v) for v in value)
    if isinstance(value, dict):
        return {k: redact(v) for k, v in value.items()}
    return value


@contextlib.contextmanager
def redacted_argv() -> Iterator[None]:
    """While active, ``sys.argv`` and ``sys.orig_argv`` (which the zoo writes to disk) carry no password."""
    argv, orig_argv = sys.argv, getattr(sys, "orig_argv", None)
    sys.argv = redact(argv)
    if orig_argv is not None:
        sys.orig_argv = redact(orig_argv)
    try:
        yield
    finally:
        sys.argv = argv
        if orig_argv is not None:
            sys.orig_argv = orig_argv


def _open_private(path: str) -> int:
    """A new file, readable by the user only (0600), that did not exist before (``O_EXCL``)."""
    return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)


def write_report(study: optuna.Study, log_path: str) -> str:
    """
    The zoo's tuning report, safe to share a folder: ``{log_path}_{pid}[-{k}].csv`` (the trials) and ``.pkl``
    (an in-memory copy of the study: it unpickles without the database, and holds no storage URL). Both are
    created mode 0600 and never overwrite a file (the counter ``k`` grows until the names are free).

    :return: the path the two files share, without extension
    """
    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.WARNING)  # no "A new study created in memory" line
    try:
        snapshot = optuna.create_study(directions=study.directions, study_name=study.study_name)
    finally:
        optuna.logging.set_verbosity(verbosity)
    for key, value in study.user_attrs.items():
        snapshot.set_user_attr(key, redact(value))
    snapshot.add_trials(study.get_trials(deepcopy=False))
    csv = study.trials_dataframe().to_csv()
    os.makedirs(os.path.dirname(log_path) or ".", exist_ok=True)
    base = f"{log_path}_{os.getpid()}"
    for k in range(1000):
        path = base if k == 0 else f"{base}-{k}"
        try:
            fd = _open_private(f"{path}.pkl")
        except FileExistsError:
            continue
        with os.fdopen(fd, "wb") as f:
            pickle.dump(snapshot, f)
        with os.fdopen(_open_private(f"{path}.csv"), "w") as f:
            f.write(redact(csv))
        return path
    raise FileExistsError(f"no free report name for {base}")


def sample_mapprop_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sample what matters for MAP propagation: per-layer variances and learning rates, N, T, lambda,
    gamma and n_envs. Variances grow and rates shrink with depth (the paper's finding), so
    both are sampled as a first-layer value and ratios between layers (the rates: one to the second
    layer, one from it to the output layer). ``n_steps`` is not sampled: the online mode learns the same
    from every rollout length (it sets only when callbacks and logs run), so the entry's own or the
    default (64 steps online) applies.

    With Box actions (``n_actions > 0``, the zoo's convention) the Gaussian head's variance, the exploration
    noise, is drawn on its own (``out_var``, its start where it is learned: ``output_variance_lr_scale``, one of
    :data:`LEARNED_VARIANCE_CHOICES`), and so are the hidden sizes (``net_arch``, one of
    :data:`NET_ARCH_CHOICES`) and the critic's rule (``critic_rule``, one of :data:`CRITIC_RULE_CHOICES`;
    trials of studies made before it ran the default, ``"paper"``); gamma has a wider choice
    (:data:`BOX_GAMMA_CHOICES`); the softmax temperature, which a Gaussian head ignores, is not drawn.

    :param trial: the Optuna trial
    :param n_actions: the action dimension of a Box action space, 0 for the others
    :param n_envs: the number of envs (drawn by the experiment manager)
    :param additional_args: the zoo's extra arguments (unused)
    :return: MAPProp's keyword arguments
    """
    var1 = trial.suggest_float("var1", 1e-3, 0.3, log=True)
    var_ratio = trial.suggest_float("var_ratio", 1.0, 10.0, log=True)
    critic_var1 = trial.suggest_float("critic_var1", 1e-3, 0.3, log=True)
    critic_var_ratio = trial.suggest_float("critic_var_ratio", 1.0, 10.0, log=True)
    lr = trial.suggest_float("lr", 1e-3, 5e-2, log=True)
    lr_decay = trial.suggest_float("lr_decay", 1e-4, 1e-1, log=True)
    # the output layer's rate relative to the second layer's (the YAML's [1, 1e-3, 1e-4] has 0.1 there)
    lr_decay_out = trial.suggest_float("lr_decay_out", 1e-4, 1.0, log=True)
    critic_lr_mult = trial.suggest_float("critic_lr_mult", 0.5, 4.0, log=True)
    box = n_actions > 0
    if box:
        head = {
            "out_var": trial.suggest_float("out_var", 1e-2, 1.0, log=True),
            "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCH_CHOICES)),
            "output_variance_lr_scale": trial.suggest_categorical("output_variance_lr_scale", LEARNED_VARIANCE_CHOICES),
            "critic_rule": trial.suggest_categorical("critic_rule", CRITIC_RULE_CHOICES),
        }
    else:
        head = {"temperature": trial.suggest_float("temperature", 0.5, 8.0, log=True)}
    return convert_mapprop_params(
        {
            **head,
            "var1": var1,
            "var_ratio": var_ratio,
            "critic_var1": critic_var1,
            "critic_var_ratio": critic_var_ratio,
            "lr": lr,
            "lr_decay": lr_decay,
            "lr_decay_out": lr_decay_out,
            "critic_lr_mult": critic_lr_mult,
            "n_settle_steps": trial.suggest_categorical("n_settle_steps", [5, 10, 20, 40]),
            "gae_lambda": trial.suggest_categorical("gae_lambda", [0.8, 0.9, 0.95, 0.97, 0.99]),
            "gamma": trial.suggest_categorical("gamma", BOX_GAMMA_CHOICES if box else GAMMA_CHOICES),
            "n_envs": trial.suggest_categorical("n_envs", N_ENVS_CHOICES),
        }
    )


def convert_mapprop_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Turn the sampler's flat values into MAPProp keyword arguments (also used by ``--trial-id`` loading)."""
    params = dict(sampled_params)
    var1, ratio = params.pop("var1"), params.pop("var_ratio")
    cvar1, cratio = params.pop("critic_var1"), params.pop("critic_var_ratio")
    lr, decay, critic_mult = params.pop("lr"), params.pop("lr_decay"), params.pop("critic_lr_mult")
    decay_out = params.pop("lr_decay_out", decay)  # studies made before it existed: the output layer by lr_decay
    params.pop("n_envs", None)  # n_envs is read by the zoo from the hyperparameters, not by MAPProp
    out_var = params.pop("out_var", var1 * ratio)
    if "net_arch" in params:
        params["policy_kwargs"] = {"net_arch": list(NET_ARCH_CHOICES[params.pop("net_arch")])}
    params.update(
        learning_rate=lr,
        actor_variances=[var1, var1 * ratio, out_var],
        critic_variances=[cvar1, cvar1 * cratio, cvar1 * cratio],
        actor_lr_scales=[1.0, decay, decay * decay_out],
        critic_lr_scales=[critic_mult, critic_mult * decay, critic_mult * decay * decay_out],
    )
    return params


def best_trial_entry(env_id: str, base: dict[str, Any], params: dict[str, Any]) -> str:
    """
    The hyperparameter file entry a trial of :func:`sample_mapprop_params` ran, as YAML to paste into
    ``hyperparams/mapprop.yml`` or a ``--conf-file``: the study's base entry (the file's, with ``-params``)
    updated with the sampled values as MAPProp's keyword arguments (:func:`convert_mapprop_params`) and ``n_envs``.

    :param env_id: the entry's key
    :param base: the hyperparameters every trial started from (the zoo's saved hyperparameters)
    :param params: the trial's ``params`` (the sampler's names)
    """
    import yaml

    entry = {**base, **convert_mapprop_params(params)}
    if "n_envs" in params:
        entry["n_envs"] = params["n_envs"]
    plain = {key: value.item() if isinstance(value, np.generic) else value for key, value in entry.items()}
    return yaml.safe_dump({env_id: plain}, default_flow_style=None, sort_keys=True)


class RetryStaleTrialOnce:
    """
    Optuna's heartbeat-stale callback (``RetryHeartbeatStaleTrialCallback``: the stale trial is re-queued as
    a WAITING trial with the same parameters, ``system_attrs["failed_trial"]`` naming it), run at most once
    per stale trial across all workers.

    Optuna runs the callback in every worker that marked the trial failed, and on sqlite (no row locks) two
    workers, or two ``--n-jobs`` threads, can both do so: each would queue a retry of the same trial. Here
    a worker first claims the retry by inserting a study system attribute, which the table's unique
    ``(study_id, key)`` constraint lets only one insert succeed; the others skip it.
    """

    def __init__(self, max_retry: int | None = 1) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            self._retry = _RetryCallback(max_retry=max_retry)
        self.storage: RDBStorage | None = None

    def claim(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> bool:
        """True for the one caller that may retry ``trial`` (a unique insert); False for every other."""
        from optuna.storages._rdb import models
        from sqlalchemy.exc import IntegrityError

        assert self.storage is not None, "RetryStaleTrialOnce.storage must be set"
        study_id = self.storage.get_study_id_from_name(study.study_name)
        session = self.storage.scoped_session()
        try:
            key = f"{RETRY_CLAIM_PREFIX}{trial.number}"
            session.add(models.StudySystemAttributeModel(study_id=study_id, key=key, value_json="true"))
            session.commit()
            return True
        except IntegrityError:
            session.rollback()
            return False
        finally:
            session.close()

    def __call__(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        if self.claim(study, trial):
            self._retry(study, trial)


def rdb_storage(url: str, attempts: int = 5) -> RDBStorage:
    """
    An RDBStorage with a heartbeat and one retry of each trial whose worker died (:class:`RetryStaleTrialOnce`).

    Workers started together on a new database race to create its tables; the losers see an
    integrity error, so creation is retried (the tables exist by then).
    """
    from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError

    for attempt in range(attempts):
        try:
            retry = RetryStaleTrialOnce(max_retry=1)
            kwargs: dict[str, Any] = {_RETRY_KWARG: retry}
            with warnings.catch_warnings():  # the heartbeat is Optuna's way to detect dead workers, still "experimental"
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                storage = RDBStorage(url, heartbeat_interval=HEARTBEAT_INTERVAL, grace_period=HEARTBEAT_GRACE, **kwargs)
            retry.storage = storage
            return storage
        except (IntegrityError, OperationalError, ProgrammingError):
            if attempt == attempts - 1:
                raise
            time.sleep(0.5 * (attempt + 1))
    raise AssertionError("unreachable")


def _is_database_url(storage: Any) -> bool:
    return isinstance(storage, str) and storage.split(":", 1)[0].split("+", 1)[0] in ("sqlite", "postgresql", "mysql")


@contextlib.contextmanager
def heartbeat_storage() -> Iterator[None]:
    """While active, ``optuna.create_study`` given a database URL uses an RDBStorage with a heartbeat."""
    original = optuna.create_study

    def create_study(*args: Any, storage: Any = None, **kwargs: Any) -> optuna.Study:
        if _is_database_url(storage):
            storage = rdb_storage(storage)
        return original(*args, storage=storage, **kwargs)

    optuna.create_study = create_study  # type: ignore[assignment]
    try:
        yield
    finally:
        optuna.create_study = original  # type: ignore[assignment]


def log_interval_for(n_envs: int, n_steps: int, every: int = LOG_EVERY_STEPS) -> int:
    """SB3's ``log_interval`` (in rollouts of ``n_envs * n_steps`` env steps) for a table about every ``every`` steps."""
    return max(1, every // (n_envs * n_steps))


def make_experiment_manager_class() -> type[ExperimentManager]:
    """The zoo's ExperimentManager with robust trials and heartbeat storages (imported lazily: it imports rl_zoo3)."""
    from sb3_mapprop.zoo_manager import MAPPropExperimentManager

    return MAPPropExperimentManager


def register() -> None:
    """Make ``--algo mapprop`` known to rl_zoo3's trainer, tuner, enjoy and plot scripts."""
    import rl_zoo3
    import rl_zoo3.exp_manager
    import rl_zoo3.hyperparams_opt
    import rl_zoo3.train
    import rl_zoo3.utils

    for table in (rl_zoo3.utils.ALGOS, rl_zoo3.ALGOS, rl_zoo3.train.ALGOS, rl_zoo3.exp_manager.ALGOS):
        for name in ALGO_NAMES:
            table[name] = AsyncMAPProp if name == ASYNC_ALGO_NAME else MAPProp
    for name in ALGO_NAMES:
        rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER[name] = sample_mapprop_params
        rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER[name] = convert_mapprop_params
    if not getattr(rl_zoo3.train.ExperimentManager, "_mapprop", False):
        # rl_zoo3.train looks the class up by name when it runs, so rebinding the name is the hook
        rl_zoo3.train.ExperimentManager = make_experiment_manager_class()  # type: ignore[misc]
