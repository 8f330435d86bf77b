"""Checkpoints survive a crash: AtomicCheckpointCallback and train.py's --save-freq, killed for real mid-write."""

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_mapprop import MAPProp
from sb3_mapprop.callbacks import TEMP_SUFFIX, AtomicCheckpointCallback, atomic_save, remove_stale_partials

ROOT = Path(__file__).resolve().parent.parent
# a small, fast MAPProp: one hidden layer of 8 units (per-layer lists have len(net_arch) + 1 entries), N = 2
SMALL = ["-params", "n_settle_steps:2", "policy_kwargs:dict(net_arch=[8])", "actor_variances:[0.03,0.1]",
         "critic_variances:[0.03,0.1]", "actor_lr_scales:[1.0,0.001]", "actor_lr_scales_end:[0.1,0.0001]",
         "critic_lr_scales:[2.0,0.002]", "critic_lr_scales_end:[0.2,0.0002]"]  # fmt: skip


def _checkpoints(folder: Path) -> list[Path]:
    return sorted(folder.glob("**/rl_model_*_steps.zip"))


@pytest.mark.parametrize("round_", range(3))
def test_train_py_save_freq_checkpoints_all_load_after_kill_9(tmp_path, round_):
    """train.py --save-freq 1, killed with SIGKILL at a random moment once checkpoints exist: every .zip loads."""
    cmd = [sys.executable, str(ROOT / "train.py"), "--env", "CartPole-v1", "-n", "1000000", "--save-freq", "1",
           "--eval-freq", "-1", "--log-interval", "-2", "--no-progress", "-f", "logs", "--seed", str(round_),
           *SMALL]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while len(_checkpoints(tmp_path)) < 10:
            assert proc.poll() is None, proc.stderr.read()[-3000:] if proc.stderr else ""
            assert time.time() < deadline, "no checkpoints written"
            time.sleep(0.02)
        time.sleep(random.Random(round_).uniform(0.0, 0.05))  # somewhere in a save or a step
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    files = _checkpoints(tmp_path)
    assert len(files) >= 10
    for path in files:
        model = MAPProp.load(path, device="cpu")  # an unreadable (partial) zip raises here
        assert model.policy is not None, path
    # what a killed save leaves is hidden and matches no checkpoint pattern
    run_dir = files[0].parent
    assert all(p.name.endswith(".zip") or p.name.endswith(TEMP_SUFFIX) or p.is_dir() or p.suffix == ".csv"
               for p in run_dir.iterdir()), sorted(run_dir.iterdir())  # fmt: skip


def test_same_files_as_sb3_checkpoint_callback_and_vecnormalize_atomic(tmp_path):
    def run(cls, folder):
        env = VecNormalize(make_vec_env("CartPole-v1", n_envs=2, seed=0))
        model = MAPProp("MlpPolicy", env, n_steps=2, n_settle_steps=2, seed=0)
        model.learn(20, callback=cls(save_freq=3, save_path=str(folder), name_prefix="ck", save_vecnormalize=True))
        return sorted(p.name for p in folder.iterdir())

    plain = run(CheckpointCallback, tmp_path / "plain")
    atomic = run(AtomicCheckpointCallback, tmp_path / "atomic")
    assert atomic == plain
    assert any(n.startswith("ck_vecnormalize_") for n in atomic) and any(n.endswith("_steps.zip") for n in atomic)
    for name in atomic:
        if name.endswith(".zip"):
            MAPProp.load(tmp_path / "atomic" / name, device="cpu")
        else:
            VecNormalize.load(str(tmp_path / "atomic" / name), make_vec_env("CartPole-v1", n_envs=2))


def test_atomic_save_keeps_the_old_file_when_the_write_fails_and_cleans_up(tmp_path):
    target = tmp_path / "model.zip"
    target.write_bytes(b"old")

    def failing_save(path):
        Path(path).write_bytes(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_save(failing_save, str(target))
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]

    atomic_save(lambda path: Path(path).write_bytes(b"new"), str(target))
    assert target.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]


def test_stale_partials_of_dead_processes_are_removed(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".rl_model_5_steps.zip.{dead_pid}{TEMP_SUFFIX}"
    mine = tmp_path / f".rl_model_6_steps.zip.{os.getpid()}{TEMP_SUFFIX}"
    other = tmp_path / "notes.partial"
    for p in (stale, mine, other):
        p.write_bytes(b"x")
    assert remove_stale_partials(str(tmp_path)) == [stale.name]
    assert not stale.exists() and mine.exists() and other.exists()
