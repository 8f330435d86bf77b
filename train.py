"""Train, tune or compare with the RL Zoo's own trainer, MAPProp registered as ``--algo mapprop``.

    python train.py --env CartPole-v1                      # MAPProp, defaults from hyperparams/mapprop.yml
    python train.py --algo ppo --env CartPole-v1           # the zoo's baselines, from the same script
    python train.py --env CartPole-v1 -optimize --n-trials 20 --n-jobs 2 --sampler tpe --pruner median
"""

import sys
from pathlib import Path

from sb3_mapprop.zoo import ALGO_NAME, register


def main() -> None:
    register()
    import rl_zoo3.train

    args = sys.argv[1:]
    if "--algo" not in args:
        args = ["--algo", ALGO_NAME, *args]
    algo = args[args.index("--algo") + 1]
    if algo == ALGO_NAME and "--conf-file" not in args and "-conf" not in args:
        args += ["--conf-file", str(Path(__file__).resolve().parent / "hyperparams" / "mapprop.yml")]
    sys.argv = [sys.argv[0], *args]
    rl_zoo3.train.train()


if __name__ == "__main__":
    main()
