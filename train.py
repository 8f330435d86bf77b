"""Train, tune, evaluate and plot with the RL Zoo's own scripts, MAPProp registered as ``--algo mapprop``.

    python train.py --env CartPole-v1                      # MAPProp, defaults from hyperparams/mapprop.yml
    python train.py --algo mapprop_async --env CartPole-v1 # asynchronous MAPProp, hyperparams/mapprop_async.yml
    python train.py --algo mapprop_tuned --env MountainCarContinuous-v0  # hyperparams/mapprop_tuned.yml
    python train.py --algo ppo --env CartPole-v1           # the zoo's baselines, from the same script
    python train.py --env CartPole-v1 -optimize -n 20000 --n-trials 10 --n-jobs 2 --sampler tpe --pruner median
    python train.py enjoy --env CartPole-v1 -f logs/ --no-render -n 1000       # rl_zoo3.enjoy
    python train.py plot -a mapprop -e CartPole-v1 -f logs/ --output curve.png # rl_zoo3 plot_train

Training shows a progress bar by default (``--no-progress`` turns it off; it needs tqdm and rich), MAPProp prints
SB3's table about every 2,000 env steps (``--log-interval N`` overrides) and ends with a summary line.
``--stochastic-eval`` makes evaluations, and the trials' objective when tuning, sample their actions.
"""

import importlib.util
import sys
from pathlib import Path

from sb3_mapprop import zoo
from sb3_mapprop.zoo import ALGO_NAME, ALGO_NAMES, register

HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"
HYPERPARAMS = HYPERPARAMS_DIR / "mapprop.yml"


def _with_default_algo(args: list[str]) -> list[str]:
    return args if "--algo" in args or "-a" in args else ["--algo", ALGO_NAME, *args]


def _has_progress_bar() -> bool:
    return all(importlib.util.find_spec(name) is not None for name in ("tqdm", "rich"))


def train_args(args: list[str]) -> list[str]:
    """The zoo's arguments for ``args``: ``--algo mapprop``, its hyperparameter file, and a progress bar by default."""
    args = _with_default_algo(args)
    algo = args[args.index("--algo") + 1] if "--algo" in args else args[args.index("-a") + 1]
    if algo in ALGO_NAMES and "--conf-file" not in args and "-conf" not in args:
        args += ["--conf-file", str(HYPERPARAMS_DIR / f"{algo}.yml")]
    if "--stochastic-eval" in args:  # not a zoo flag: evaluations (and tuning objectives) sample their actions
        args = [a for a in args if a != "--stochastic-eval"]
        zoo.STOCHASTIC_EVAL = True
    if "--no-progress" in args:
        args = [a for a in args if a != "--no-progress"]
    elif not {"-P", "--progress", "-optimize", "--optimize-hyperparameters"} & set(args) and _has_progress_bar():
        args += ["--progress"]
    return args


def train(args: list[str]) -> None:
    import rl_zoo3.train

    args = train_args(args)
    sys.argv = [sys.argv[0], *args]
    rl_zoo3.train.train()


def enjoy(args: list[str]) -> None:
    import rl_zoo3.enjoy

    sys.argv = [sys.argv[0], *_with_default_algo(args)]
    rl_zoo3.enjoy.enjoy()


def plot(args: list[str]) -> None:
    """rl_zoo3's plot_train; ``--output FILE`` saves the figure instead of showing it."""
    import matplotlib

    output = None
    if "--output" in args:
        i = args.index("--output")
        output = args[i + 1]
        del args[i : i + 2]
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rl_zoo3.plots.plot_train import plot_train

    sys.argv = [sys.argv[0], *args]
    plot_train()
    if output is not None:
        plt.savefig(output)


def main() -> None:
    register()
    command, args = (sys.argv[1], sys.argv[2:]) if sys.argv[1:2] in (["enjoy"], ["plot"]) else ("train", sys.argv[1:])
    {"train": train, "enjoy": enjoy, "plot": plot}[command](args)


if __name__ == "__main__":
    main()
