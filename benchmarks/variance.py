"""The claim behind MAP propagation, measured on the multiplexer: at a few points of MAP training,
each estimator's mean update against the true gradient (backprop through the re-parameterised
network, exact over the two actions) and its per-sample variance, for N = 0, 1, 5, 20.

    python -m benchmarks.variance --seed 0 --points 0 256000 1024000
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch as th

from benchmarks.common import write_json_atomic
from benchmarks.single_step import RESULTS, multiplexer_batch, run_multiplexer
from sb3_mapprop.diagnostics import compare, map_updates, true_gradient_discrete
from sb3_mapprop.envs import MultiplexerEnv

NS = (0, 1, 5, 20)


def measure(net, n_states: int, repeats: int, n_draws: int, seed: int) -> dict:
    env = MultiplexerEnv(5)
    rng = np.random.default_rng(1000 + seed)
    states = np.concatenate([multiplexer_batch(env, rng)[0] for _ in range(n_states // 128)])
    answers = th.tensor([env.answer(s) for s in states])
    rewards = th.stack([(answers == a).float() * 2 - 1 for a in (0, 1)], dim=1)  # R(s, a), (states, 2)
    states_t = th.from_numpy(states)
    true = true_gradient_discrete(net, states_t, rewards, n_draws=n_draws)
    obs = states_t.repeat(repeats, 1)
    table = rewards.repeat(repeats, 1)
    signal = lambda actions: table.gather(1, actions.long().reshape(-1, 1)).squeeze(1)  # noqa: E731
    out = {}
    for n in NS:
        stats = compare(map_updates(net, obs, signal, n), true)
        out[str(n)] = dict(cosine=stats.cosine, layer_cosines=stats.layer_cosines, variance=stats.variance)
        layers = np.round(stats.layer_cosines, 3)
        print(f"  N={n:2d} cosine {stats.cosine:.3f} layers {layers} variance {stats.variance:.3g}", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--points", type=int, nargs="+", default=[0, 256_000, 1_024_000])
    parser.add_argument("--states", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=32)
    parser.add_argument("--draws", type=int, default=512)
    args = parser.parse_args()
    th.set_num_threads(1)
    results: dict[str, dict] = {}

    def hook(net, samples_seen):
        print(f"after {samples_seen} training samples:", flush=True)
        results[str(samples_seen)] = measure(net, args.states, args.repeats, args.draws, args.seed)

    points = sorted(args.points)
    run_multiplexer("map", args.seed, points[-1] + 128, 10**9, hook=hook, hook_at=set(points))
    write_json_atomic(Path(RESULTS) / f"variance_seed{args.seed}.json", {"args": vars(args), "points": results})


if __name__ == "__main__":
    main()
