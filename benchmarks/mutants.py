"""Does the test suite catch bugs? Apply small deliberate bugs (mutants), one at a time, to a scratch copy
of the repository and run the tests on it; a mutant the tests let through is a gap in the suite.

    python -m benchmarks.mutants                    # every mutant, the whole suite (-x), ~15 min on 2 cores
    python -m benchmarks.mutants --only 3 7         # some of them
    python -m benchmarks.mutants --tests tests/test_algorithm.py

The scratch copy holds the tracked files of the working tree (``git ls-files``), so uncommitted edits count.
Each mutant is a literal text replacement; one whose text is no longer found is reported as stale (the
code changed: update the list).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parent.parent


class Mutant(NamedTuple):
    description: str
    path: str
    old: str
    new: str


MUTANTS = [
    # the compiled kernels
    Mutant(
        "kernel forward sample uses layer 1's noise std for every hidden layer",
        "sb3_mapprop/common/kernel.py",
        "sd = np.float32(stds[layer])",
        "sd = np.float32(stds[0])",
    ),
    Mutant(
        "kernel Gaussian output noise std set to the variance",
        "sb3_mapprop/common/kernel.py",
        "self._out_std = float(np.sqrt(self.out_var))",
        "self._out_std = float(self.out_var)",
    ),
    Mutant(
        "kernel trace step drops the mean over envs",
        "sb3_mapprop/common/kernel.py",
        "inv_env = _F1 / np.float32(n_env)",
        "inv_env = _F1",
    ),
    Mutant(
        "compiled step: traces reset at every rollout, not only at episode starts",
        "sb3_mapprop/common/optim.py",
        "decay[e] = decay_rate * (np.float32(1.0) - starts[t, e])",
        "decay[e] = decay_rate * (np.float32(1.0) - starts[t, e]) * (t > 0)",
    ),
    # options silently dropped on the compiled path (through learn)
    Mutant(
        "compiled learner ignores critic_rule",
        "sb3_mapprop/common/backends/compiled.py",
        'reference = settings.critic_rule == "reference"',
        "reference = False",
    ),
    Mutant(
        "compiled learner ignores n_settle_steps",
        "sb3_mapprop/common/backends/compiled.py",
        "self._constants = (settings.n_settle_steps, reference,",
        "self._constants = (20, reference,",
    ),
    Mutant(
        "compiled learner ignores gamma",
        "sb3_mapprop/common/backends/compiled.py",
        "np.float32(settings.gamma), np.float32(settings.gamma * settings.gae_lambda), frac,",
        "np.float32(0.98), np.float32(settings.gamma * settings.gae_lambda), frac,",
    ),
    Mutant(
        "compiled learner ignores gae_lambda",
        "sb3_mapprop/common/backends/compiled.py",
        "np.float32(settings.gamma * settings.gae_lambda), frac,",
        "np.float32(settings.gamma * 0.95), frac,",
    ),
    Mutant(
        "compiled learner ignores the critic's settle step sizes",
        "sb3_mapprop/common/backends/compiled.py",
        'c.step_array(settings.step_sizes["critic"])',
        "c.step_array([0.5 * v for v in c.variances[:-1]])",
    ),
    Mutant(
        "compiled learner keeps stale Adam arguments after load_state_dict",
        "sb3_mapprop/common/backends/compiled.py",
        "if self.adam_args is None or self.adam_state is not optimizer.state:",
        "if self.adam_args is None:",
    ),
    # the generic learner and the torch backend
    Mutant(
        "generic learner: the non-finite guard is off",
        "sb3_mapprop/common/backends/base.py",
        "if not math.isfinite(sum(listed)) and not np.isfinite(squares).all():",
        "if False:",
    ),
    Mutant(
        "torch backend's mean over envs dropped",
        "sb3_mapprop/common/traces.py",
        "scaled = delta / self.n_envs",
        "scaled = delta",
    ),
    Mutant(
        "torch backend ignores settle noise",
        "sb3_mapprop/common/backends/torch.py",
        "noise=None if noise is None else self._tensor(noise)",
        "noise=None",
    ),
    Mutant(
        "the paper's critic coefficient has the wrong sign",
        "sb3_mapprop/common/coagent.py",
        "return output - mean_before",
        "return mean_before - output",
    ),
    # the algorithm
    Mutant(
        "the pending forward sample H_t is not reused",
        "sb3_mapprop/mapprop/mapprop.py",
        "if self._pending is not None and self._pending[0] is obs:",
        "if False:",
    ),
    Mutant(
        "truncated episodes not bootstrapped",
        "sb3_mapprop/common/base_class.py",
        "rewards[idx] += self.gamma * self.policy.sample(terminal_obs).values[0]",
        "rewards[idx] += 0.0 * self.policy.sample(terminal_obs).values[0]",
    ),
    Mutant(
        "critic_rule left out of the save",
        "sb3_mapprop/mapprop/mapprop.py",
        '"_residual_sums", "_online_settings"',
        '"_residual_sums", "_online_settings", "critic_rule"',
    ),
    Mutant(
        "noise_sample_freq left out of the save",
        "sb3_mapprop/mapprop/mapprop.py",
        '"_residual_sums", "_online_settings"',
        '"_residual_sums", "_online_settings", "noise_sample_freq"',
    ),
    Mutant(
        "the sampler's state is not saved",
        "sb3_mapprop/common/base_class.py",
        "self._sampler_state = self.policy._rng.bit_generator.state",
        "self._sampler_state = None",
    ),
    Mutant(
        "learning-rate annealing never progresses",
        "sb3_mapprop/common/base_class.py",
        "return min(1.0, self.num_timesteps / self.n_envs / self.lr_anneal_steps)",
        "return min(0.0, self.num_timesteps / self.n_envs / self.lr_anneal_steps)",
    ),
    Mutant(
        "a schedule turning negative is not refused",
        "sb3_mapprop/common/base_class.py",
        "if not 0.0 <= base < math.inf:  # also NaN",
        "if False:",
    ),
    Mutant(
        "a truncated episode's final observation is not checked",
        "sb3_mapprop/common/base_class.py",
        "                check_terminal_observation(terminal, idx)\n",
        "",
    ),
    Mutant(
        "a numeric string is not converted",
        "sb3_mapprop/common/utils.py",
        "            return float(value)\n        except ValueError:",
        "            return value\n        except ValueError:",
    ),
    Mutant(
        "learn's log rate ignores the number of envs",
        "sb3_mapprop/common/base_class.py",
        "round(LOG_EVERY / (self.n_steps * self.n_envs))",
        "round(LOG_EVERY / self.n_steps)",
    ),
    Mutant(
        "default settle step a quarter of the variance, not a half",
        "sb3_mapprop/common/defaults.py",
        "SETTLE_STEP_FRACTION = 0.5",
        "SETTLE_STEP_FRACTION = 0.25",
    ),
    # the asynchronous algorithm
    Mutant(
        "async: the episode's last TD error reaches only the output layers",
        "sb3_mapprop/async_mapprop/async_mapprop.py",
        'backend.async_deliver(name, deltas, dones, self.traces, events[name], "all", run.units[name])',
        'backend.async_deliver(name, deltas, dones, self.traces, events[name], "output", run.units[name])',
    ),
    Mutant(
        "async: the units are not reset at an episode's end",
        "sb3_mapprop/async_mapprop/async_mapprop.py",
        "        run.reset(dones)\n        self.traces.reset(np.flatnonzero(dones))",
        "        self.traces.reset(np.flatnonzero(dones))",
    ),
    Mutant(
        "async: no fresh state when SB3 resets the env",
        "sb3_mapprop/async_mapprop/async_mapprop.py",
        "        self._reset_started(episode_starts)\n",
        "",
    ),
    Mutant(
        "async: the traces are discounted at every tick whatever async_trace_discount says",
        "sb3_mapprop/async_mapprop/async_mapprop.py",
        'if self.async_trace_discount == "step":',
        "if False:",
    ),
    Mutant(
        "async policy: predict skips the clamped phase",
        "sb3_mapprop/async_mapprop/policies.py",
        "for clamped in (False, True):",
        "for clamped in (False,):",
    ),
    # the rest of the package
    Mutant(
        "zoo sampler ignores its variance ratio",
        "sb3_mapprop/zoo.py",
        "actor_variances=[var1, var1 * ratio, var1 * ratio]",
        "actor_variances=[var1, var1, var1]",
    ),
    Mutant(
        "diagnostics callback's update sign flipped",
        "sb3_mapprop/callbacks.py",
        "weight_updates = [signal.reshape(-1, 1, 1) * gw",
        "weight_updates = [-signal.reshape(-1, 1, 1) * gw",
    ),
    Mutant(
        "regressor's reward signal has the wrong sign",
        "sb3_mapprop/regression.py",
        "reward = -((output - target) ** 2)",
        "reward = (output - target) ** 2",
    ),
]


def scratch_copy(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for name in files:
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    # numba's compiled kernels, keyed by their sources (sb3_mapprop.common.jit): valid for the unchanged copies
    for cache in (ROOT / "sb3_mapprop").rglob("__pycache__"):
        shutil.copytree(cache, dest / cache.relative_to(ROOT), dirs_exist_ok=True)


def run_tests(workdir: Path, tests: list[str], timeout: float) -> tuple[bool, float]:
    """:return: whether the suite failed (the mutant was caught), and the seconds it took."""
    start = time.perf_counter()
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    try:
        result = subprocess.run(cmd, cwd=workdir, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return True, time.perf_counter() - start  # a hang counts as caught
    return result.returncode != 0, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", type=int, nargs="+", help="mutant numbers (1-based) to run")
    parser.add_argument("--tests", nargs="+", default=["tests"], help="pytest arguments (default: the whole suite)")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per mutant")
    args = parser.parse_args()
    chosen = [(i, m) for i, m in enumerate(MUTANTS, 1) if not args.only or i in args.only]
    with tempfile.TemporaryDirectory(prefix="mapprop-mutants-") as tmp:
        work = Path(tmp)
        scratch_copy(work)
        caught_before, _ = run_tests(work, args.tests, args.timeout)
        if caught_before:
            sys.exit("the suite fails without any mutant; fix it first")
        caught = stale = 0
        for number, mutant in chosen:
            target = work / mutant.path
            original = target.read_text()
            if mutant.old not in original:
                stale += 1
                print(f"{number:2d} STALE   {mutant.description} ({mutant.path}: text not found)", flush=True)
                continue
            target.write_text(original.replace(mutant.old, mutant.new, 1))
            # a mutated kernel source gives another numba cache key: it recompiles
            failed, seconds = run_tests(work, args.tests, args.timeout)
            target.write_text(original)
            caught += failed
            print(f"{number:2d} {'caught ' if failed else 'MISSED '} {mutant.description} ({seconds:.0f} s)", flush=True)
        tried = len(chosen) - stale
        print(f"caught {caught} of {tried} mutants ({stale} stale)")


if __name__ == "__main__":
    main()
