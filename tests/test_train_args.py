"""train.py's command line as argparse reads it: the zoo's parser sees every form argparse accepts."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HYPERPARAMS = ROOT / "hyperparams"


@pytest.fixture
def zoo_sees(monkeypatch, tmp_path, train_module):
    """Run train.py's ``train`` up to the zoo's ExperimentManager; return what the zoo was given."""
    import rl_zoo3.train

    from sb3_mapprop import zoo

    zoo.register()
    seen = {}

    class Recorder:
        _mapprop = True  # register() leaves a patched zoo as it is

        def __init__(self, args, algo, env_id, *positional, config=None, show_progress=False, **kwargs):
            seen.update(args=args, algo=algo, config=config, show_progress=show_progress)

        def setup_experiment(self):
            return None  # as when tuning: no model, then hyperparameters_optimization

        def hyperparameters_optimization(self):
            pass

    monkeypatch.setattr(rl_zoo3.train, "ExperimentManager", Recorder)
    monkeypatch.setattr(zoo, "STOCHASTIC_EVAL", False)
    monkeypatch.chdir(tmp_path)
    train = train_module

    def run(args):
        seen.clear()
        train.train(args)
        return seen

    return run


@pytest.mark.parametrize(
    "args, algo, config",
    [
        (["--env", "CartPole-v1", "--conf-file=my.yml"], "mapprop", "my.yml"),
        (["--env", "CartPole-v1", "--conf-file=my.yaml"], "mapprop", "my.yaml"),
        (["--env", "CartPole-v1", "--conf", "my.yml"], "mapprop", "my.yml"),  # argparse's abbreviation
        (["--env", "CartPole-v1", "-conf", "my.yml"], "mapprop", "my.yml"),
        (["--env", "CartPole-v1", "--algo=ppo"], "ppo", None),
        (["--alg", "ppo", "--env", "CartPole-v1"], "ppo", None),
        (["-a", "ppo", "--env", "CartPole-v1"], "ppo", None),
        (["--env", "CartPole-v1", "--algo=mapprop_tuned"], "mapprop_tuned", HYPERPARAMS / "mapprop_tuned.yml"),
        (["--al", "mapprop_async", "--env", "CartPole-v1"], "mapprop_async", HYPERPARAMS / "mapprop_async.yml"),
        (["--env", "CartPole-v1"], "mapprop", HYPERPARAMS / "mapprop.yml"),
        (["--algo", "ppo", "--env", "CartPole-v1", "--algo=mapprop"], "mapprop", HYPERPARAMS / "mapprop.yml"),
    ],
)
def test_algo_and_conf_file_in_every_form_argparse_reads(zoo_sees, tmp_path, args, algo, config):
    for name in ("my.yml", "my.yaml"):
        (tmp_path / name).write_text("CartPole-v1: {}\n")
    seen = zoo_sees(args)
    assert seen["algo"] == algo
    assert seen["config"] == (None if config is None else str(config))


def test_algo_without_a_value_is_argparses_usage_error(zoo_sees, capsys):
    with pytest.raises(SystemExit) as exit_info:
        zoo_sees(["--env", "CartPole-v1", "--algo"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "usage:" in err and "argument --algo: expected one argument" in err


def test_a_missing_conf_file_is_a_usage_error_naming_it(zoo_sees, capsys):
    with pytest.raises(SystemExit) as exit_info:
        zoo_sees(["--env", "CartPole-v1", "--conf", "mine.yml"])
    assert exit_info.value.code == 2
    assert "argument -conf/--conf-file: no such file: 'mine.yml'" in capsys.readouterr().err


def test_an_unknown_algorithm_is_refused_naming_the_choices(zoo_sees, capsys):
    with pytest.raises(SystemExit):
        zoo_sees(["--env", "CartPole-v1", "--algo=mapprob"])
    assert "invalid choice: 'mapprob'" in capsys.readouterr().err


@pytest.mark.skipif(not all(importlib.util.find_spec(m) for m in ("tqdm", "rich")), reason="no progress bar without them")
@pytest.mark.parametrize(
    "extra, progress",
    [
        ([], True),
        (["--no-progress"], False),
        (["-optimize"], False),  # trials print per trial
        (["--optimize-hyper"], False),  # the same, abbreviated
        (["-optimize", "-P"], True),
    ],
)
def test_progress_bar_default_follows_the_parsed_flags(zoo_sees, extra, progress):
    assert zoo_sees(["--env", "CartPole-v1", *extra])["show_progress"] is progress


def test_stochastic_eval_reaches_the_zoo_and_is_not_a_zoo_argument(zoo_sees):
    from sb3_mapprop import zoo

    seen = zoo_sees(["--env", "CartPole-v1", "--stochastic-eval", "--seed", "-1"])
    assert zoo.STOCHASTIC_EVAL and seen["algo"] == "mapprop"


def test_plot_output_reads_as_argparse_does(monkeypatch, tmp_path, capsys, train_module):
    import importlib
    import sys

    plot_module = importlib.import_module("rl_zoo3.plots.plot_train")  # the package's name is the function
    train = train_module
    with pytest.raises(SystemExit) as exit_info:  # no value: a usage error naming the flag, not an IndexError
        train.plot(["-a", "mapprop", "-e", "CartPole-v1", "--output"])
    assert exit_info.value.code == 2 and "argument --output: expected one argument" in capsys.readouterr().err

    seen = []
    monkeypatch.setattr(plot_module, "plot_train", lambda: seen.append(list(sys.argv[1:])))
    out = tmp_path / "curve.png"
    train.plot(["-a", "mapprop", "-e", "CartPole-v1", f"--output={out}"])
    assert seen == [["-a", "mapprop", "-e", "CartPole-v1"]] and out.exists()
