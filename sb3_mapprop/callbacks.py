"""Callbacks: crash-safe checkpoints, an episode counter for the trainer's summary, and opt-in training
diagnostics for TensorBoard (does MAP propagation track the gradient on your task?)."""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Callable, Iterator

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback

from sb3_mapprop.common.coagent import GaussianHead, per_sample_weight_gradients
from sb3_mapprop.diagnostics import compare, true_gradient_from_actions
from sb3_mapprop.mapprop import MAPProp


class GradientDiagnosticsCallback(BaseCallback):
    """
    Every ``every`` rollouts, compares the actor's MAP-propagation update on the rollout with the policy
    gradient estimated by backprop through the re-parameterised network (``n_draws`` noise draws per
    state), both weighted by the rollout's advantages (TD errors in online mode). Logs
    ``diagnostics/cosine``, ``diagnostics/cosine_layer{l}`` and ``diagnostics/update_variance``.

    Costs autograd work on the rollout; training itself stays backprop-free.

    :param every: rollouts between two measurements
    :param n_draws: re-parameterised draws per state for the reference gradient
    """

    def __init__(self, every: int = 10, n_draws: int = 64, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.every = every
        self.n_draws = n_draws
        self._rollouts = 0

    def _init_callback(self) -> None:
        if not isinstance(self.model, MAPProp):
            raise TypeError(f"GradientDiagnosticsCallback needs a MAPProp model, got {type(self.model).__name__}")
        self.mapprop: MAPProp = self.model

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self._rollouts += 1
        if self._rollouts % self.every:
            return
        model = self.mapprop
        buf = model.rollout_buffer
        net = model.policy.actor
        obs = model.policy.features(model.policy.obs_to_tensor(buf.observations.reshape(-1, *buf.obs_shape))[0])
        actions = th.as_tensor(buf.actions.reshape(len(obs), -1), device=obs.device)
        if actions.shape[1] == 1 and not isinstance(net.head, GaussianHead):
            actions = actions[:, 0]
        signal = th.as_tensor(buf.advantages.reshape(-1), device=obs.device)
        hidden = th.as_tensor(buf.actor_hidden.reshape(len(obs), -1), device=obs.device)
        with th.no_grad():
            settled = net.settle(obs, list(th.split(hidden, net.hidden_sizes, 1)), actions, model.n_settle_steps,
                                 model.settle_step_sizes("actor"))  # fmt: skip
            per_sample = per_sample_weight_gradients(net.layer_inputs(obs, settled.hiddens), settled.signals)
        weight_updates = [signal.reshape(-1, 1, 1) * gw for gw, _ in per_sample]
        bias_updates = [signal.reshape(-1, 1) * gb for _, gb in per_sample]
        updates = weight_updates + bias_updates
        stats = compare(updates, true_gradient_from_actions(net, obs, actions, signal, self.n_draws))
        self.logger.record("diagnostics/cosine", stats.cosine)
        for layer, cos in enumerate(stats.layer_cosines):
            self.logger.record(f"diagnostics/cosine_layer{layer + 1}", cos)
        self.logger.record("diagnostics/update_variance", stats.variance)


TEMP_SUFFIX = ".partial"
_TEMP_NAME = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)" + re.escape(TEMP_SUFFIX) + "$")


def _fsync_dir(folder: str) -> None:
    with contextlib.suppress(OSError):  # not every platform or file system can open a directory
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
    """
    Yields a temporary path next to ``path`` to write to; when the block ends, the file is flushed to disk
    (fsync) and renamed over ``path`` (``os.replace``, atomic on POSIX and Windows), and the folder is synced.
    A crash at any point leaves either the old ``path`` or the complete new one, never a partial file:
    the temporary file (hidden, ``.NAME.PID.partial``) matches no ``*.zip`` / ``*.pkl`` pattern.
    On an exception the temporary file is removed and ``path`` is untouched.
    """
    folder, name = os.path.split(os.path.abspath(path))
    tmp = os.path.join(folder, f".{name}.{os.getpid()}{TEMP_SUFFIX}")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    _fsync_dir(folder)


def atomic_save(save: Callable[[str], object], path: str) -> None:
    """``save(path)`` done atomically (see :func:`atomic_path`); ``save`` must write exactly the path it gets."""
    with atomic_path(path) as tmp:
        save(tmp)


def remove_stale_partials(folder: str) -> list[str]:
    """Remove the temporary files of :func:`atomic_path` left in ``folder`` by processes that no longer run."""
    removed = []
    with contextlib.suppress(FileNotFoundError):
        for entry in os.listdir(folder):
            match = _TEMP_NAME.match(entry)
            if match is None or int(match["pid"]) == os.getpid() or _pid_alive(int(match["pid"])):
                continue
            with contextlib.suppress(OSError):
                os.remove(os.path.join(folder, entry))
                removed.append(entry)
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists (another user's) or cannot tell: keep its file
    return True


class AtomicCheckpointCallback(CheckpointCallback):
    """
    SB3's :class:`~stable_baselines3.common.callbacks.CheckpointCallback` (same arguments, same file names)
    whose files are written atomically: each checkpoint (model ``.zip``, replay buffer and ``VecNormalize``
    ``.pkl``) goes to a temporary file in the same folder, is fsynced and then renamed into place, so a
    process killed mid-write (``kill -9``, power loss) leaves only complete checkpoints behind. Temporary
    files of dead processes are removed when training starts.
    """

    def _init_callback(self) -> None:
        super()._init_callback()
        if self.save_path is not None:
            remove_stale_partials(self.save_path)

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            model_path = self._checkpoint_path(extension="zip")
            atomic_save(self.model.save, model_path)
            if self.verbose >= 2:
                print(f"Saving model checkpoint to {model_path}")

            replay_buffer = getattr(self.model, "replay_buffer", None)
            if self.save_replay_buffer and replay_buffer is not None:
                replay_buffer_path = self._checkpoint_path("replay_buffer_", extension="pkl")
                atomic_save(self.model.save_replay_buffer, replay_buffer_path)  # type: ignore[attr-defined]
                if self.verbose > 1:
                    print(f"Saving model replay buffer checkpoint to {replay_buffer_path}")

            vec_normalize = self.model.get_vec_normalize_env()
            if self.save_vecnormalize and vec_normalize is not None:
                vec_normalize_path = self._checkpoint_path("vecnormalize_", extension="pkl")
                atomic_save(vec_normalize.save, vec_normalize_path)
                if self.verbose >= 2:
                    print(f"Saving model VecNormalize to {vec_normalize_path}")
        return True


class EpisodeCounterCallback(BaseCallback):
    """Counts the episodes finished during training (any VecEnv, any algorithm), for the trainer's summary."""

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.episodes = 0

    def _on_step(self) -> bool:
        dones = self.locals.get("dones")
        if dones is not None:
            self.episodes += int(np.count_nonzero(dones))
        return True
