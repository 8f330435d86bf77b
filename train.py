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

The zoo's own parser reads the command line, with train.py's flags added to it (``-a`` for ``--algo``,
``--no-progress``, ``--stochastic-eval``): ``--algo=ppo``, ``--conf my.yml`` and every other form argparse
accepts mean what they mean to argparse, and bad input ends in its usage message.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import importlib.util
import sys
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from unittest import mock

from sb3_mapprop import zoo
from sb3_mapprop.zoo import ALGO_NAME, ALGO_NAMES, register

HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"
HYPERPARAMS = HYPERPARAMS_DIR / "mapprop.yml"


def _has_progress_bar() -> bool:
    return all(importlib.util.find_spec(name) is not None for name in ("tqdm", "rich"))


def _add_train_flags(parser: argparse.ArgumentParser) -> None:
    """train.py's flags, on the zoo's training parser (so that argparse reads them with the zoo's own)."""
    import rl_zoo3.train

    group = parser.add_argument_group("train.py")
    group.add_argument("-a", dest="algo", choices=list(rl_zoo3.train.ALGOS), help="the same as --algo")
    group.add_argument("--no-progress", action="store_true", help="no progress bar (on by default with tqdm and rich)")
    group.add_argument(
        "--stochastic-eval", action="store_true", help="evaluations and the tuning objective sample their actions"
    )
    parser.set_defaults(algo=None)  # None: no algorithm given (train.py's default is mapprop, not the zoo's ppo)


class _ParserBuilt(Exception):
    def __init__(self, parser: argparse.ArgumentParser) -> None:
        super().__init__("the zoo's parser is built")
        self.parser = parser


@contextlib.contextmanager
def zoo_parser(
    module: types.ModuleType,
    extend: Callable[[argparse.ArgumentParser], None],
    finish: Callable[[argparse.Namespace], None] | None = None,
    capture: bool = False,
) -> Iterator[None]:
    """
    While active, the parser that ``module`` (``rl_zoo3.train``, ``rl_zoo3.enjoy``) builds inside its function
    gets ``extend``'s options when it parses, so argparse reads train.py's flags with the zoo's own; ``finish``
    then sees (and may change) what was parsed. With ``capture``, the module's own ``parse_args()`` (on
    ``sys.argv``) raises :class:`_ParserBuilt` instead.
    """

    class Parser(argparse.ArgumentParser):
        _extended = False

        def parse_known_args(self, args=None, namespace=None):  # type: ignore[no-untyped-def, override]
            if not self._extended:  # the zoo adds its options after building the parser: add ours when it parses
                self._extended = True
                extend(self)
            if capture and args is None:
                raise _ParserBuilt(self)
            parsed, extras = super().parse_known_args(args, namespace)
            if finish is not None:
                finish(parsed)
            return parsed, extras

    shim = types.ModuleType("argparse")  # argparse, with the module's ArgumentParser replaced
    shim.__dict__.update(vars(argparse))
    shim.ArgumentParser = Parser  # type: ignore[attr-defined]
    with mock.patch.object(module, "argparse", shim):
        yield


def zoo_train_parser() -> argparse.ArgumentParser:
    """``rl_zoo3.train.train()``'s parser, with train.py's flags: the zoo builds it inside that function, so the
    function runs up to its ``parse_args`` call."""
    import rl_zoo3.train

    with zoo_parser(rl_zoo3.train, _add_train_flags, capture=True):
        try:
            rl_zoo3.train.train()
        except _ParserBuilt as built:
            return built.parser
    raise RuntimeError("rl_zoo3.train.train() did not parse its arguments with argparse")


def train_args(args: list[str]) -> list[str]:
    """
    The zoo's arguments for ``args``: ``--algo mapprop`` unless an algorithm is given, the algorithm's file from
    hyperparams/ unless ``--conf-file`` is given, and a progress bar by default. The zoo's parser with train.py's
    flags reads ``args`` (bad input ends in its usage message); ``--stochastic-eval`` sets
    :data:`sb3_mapprop.zoo.STOCHASTIC_EVAL`.
    """
    register()  # the --algo choices include MAPProp's names
    parser = zoo_train_parser()
    parsed = parser.parse_args(args)
    conf = parsed.conf_file  # a .yml, .yaml or .py file, or else a module name for the zoo to import
    if conf is not None and conf.endswith((".yml", ".yaml", ".py")) and not Path(conf).is_file():
        parser.error(f"argument -conf/--conf-file: no such file: {conf!r}")
    # train.py's own flags done here; an abbreviated one stays, the run's parser reads it again
    args = [a for a in args if a not in ("--no-progress", "--stochastic-eval")]
    algo = parsed.algo
    if algo is None:
        algo, args = ALGO_NAME, ["--algo", ALGO_NAME, *args]
    if algo in ALGO_NAMES and parsed.conf_file is None:
        args += ["--conf-file", str(HYPERPARAMS_DIR / f"{algo}.yml")]
    if parsed.stochastic_eval:  # evaluations (and tuning objectives) sample their actions
        zoo.STOCHASTIC_EVAL = True
    if not (parsed.no_progress or parsed.progress or parsed.optimize_hyperparameters) and _has_progress_bar():
        args += ["--progress"]  # tuning prints per trial: no bar there unless asked for
    return args


def train(args: list[str]) -> None:
    import rl_zoo3.train

    args = train_args(args)
    sys.argv = [sys.argv[0], *args]
    with zoo_parser(rl_zoo3.train, _add_train_flags):
        rl_zoo3.train.train()


def _add_enjoy_flags(parser: argparse.ArgumentParser) -> None:
    import rl_zoo3.enjoy

    group = parser.add_argument_group("train.py")
    group.add_argument("-a", dest="algo", choices=list(rl_zoo3.enjoy.ALGOS), help="the same as --algo")
    parser.set_defaults(algo=ALGO_NAME)


def latest_run_with_a_model(parsed: argparse.Namespace) -> None:
    """
    ``--exp-id 0`` (the latest run): the latest run folder that holds the model enjoy would load
    (rl_zoo3's ``get_model_path``), so a newer folder without one (a stopped run) is skipped; unchanged if none does.
    """
    from rl_zoo3.utils import EnvironmentName, get_model_path

    if parsed.exp_id != 0:
        return
    env_name = EnvironmentName(parsed.env)
    runs = Path(parsed.folder, parsed.algo).glob(f"{glob.escape(env_name)}_*")
    ids = sorted((int(p.name.rsplit("_", 1)[1]) for p in runs if p.name.rsplit("_", 1)[1].isdigit()), reverse=True)
    for exp_id in ids:
        try:
            get_model_path(exp_id, parsed.folder, parsed.algo, env_name, parsed.load_best, parsed.load_checkpoint,
                           parsed.load_last_checkpoint)  # fmt: skip
        except (AssertionError, ValueError):  # the zoo's "not found" errors
            continue
        if exp_id != ids[0]:
            print(f"Loading the latest run with a model, id={exp_id} (later runs hold none)")
        parsed.exp_id = exp_id
        return


def enjoy(args: list[str]) -> None:
    import rl_zoo3.enjoy

    sys.argv = [sys.argv[0], *args]
    with zoo_parser(rl_zoo3.enjoy, _add_enjoy_flags, finish=latest_run_with_a_model):
        rl_zoo3.enjoy.enjoy()


def plot(args: list[str]) -> None:
    """rl_zoo3's plot_train; ``--output FILE`` saves the figure instead of showing it."""
    import matplotlib

    # --output by its full name (an abbreviation goes on to plot_train's parser, which refuses it by name)
    own = argparse.ArgumentParser(prog=f"{Path(sys.argv[0]).name} plot", add_help=False, allow_abbrev=False)
    own.add_argument("--output", help="save the figure to this file instead of showing it")
    flags, args = own.parse_known_args(args)
    if flags.output is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rl_zoo3.plots.plot_train import plot_train

    sys.argv = [sys.argv[0], *args]
    plot_train()
    if flags.output is not None:
        plt.savefig(flags.output)


def main() -> None:
    register()
    command, args = (sys.argv[1], sys.argv[2:]) if sys.argv[1:2] in (["enjoy"], ["plot"]) else ("train", sys.argv[1:])
    {"train": train, "enjoy": enjoy, "plot": plot}[command](args)


if __name__ == "__main__":
    main()
