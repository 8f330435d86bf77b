"""cProfile of ``MAPProp.learn`` on one env with the YAML's settings (the per-step path): the functions
that take the most time of their own, per env step.

    python -m benchmarks.profile_learn --env CartPole-v1 --steps 6400 --n-steps 64 --top 30

The profiler's own cost inflates every Python call (roughly doubling the per-step time); read the
ranking and the shares, and time gains with ``benchmarks.speed`` or ``benchmarks.step_breakdown``.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats

import torch as th

from benchmarks.plain_loop import make_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--steps", type=int, default=6400)
    parser.add_argument("--n-steps", type=int, default=64)
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    make_model(args.env, args.seed, args.n_steps).learn(500)  # compile and warm up outside the profile
    model = make_model(args.env, args.seed, args.n_steps)
    profiler = cProfile.Profile()
    profiler.enable()
    model.learn(args.steps)
    profiler.disable()
    stats = pstats.Stats(profiler)
    rows = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)  # type: ignore[attr-defined]
    total = sum(v[2] for _, v in rows)
    print(f"{args.env}, {args.steps} steps, n_steps {args.n_steps}: {1e6 * total / args.steps:.1f} us per step (profiled)")
    print(f"{'own us/step':>12} {'calls/step':>10}  function")
    for (path, line, name), (_, ncalls, tottime, _, _) in rows[: args.top]:
        print(f"{1e6 * tottime / args.steps:12.2f} {ncalls / args.steps:10.2f}  {name} ({path.split('/')[-1]}:{line})")


if __name__ == "__main__":
    main()
