"""How much of each layer's Adam step survives float32 rounding, with the YAML's per-layer rates.

Trains MAPProp with ``hyperparams/mapprop.yml``'s settings for ``--warmup`` steps, then for ``--steps``
more compares, per parameter tensor, the step Adam meant to take (recomputed in float64 from its
state) with the change the float32 weights actually made.

    python -m benchmarks.float32_rounding --env LunarLander-v3 --warmup 20000 --steps 3000
"""

from __future__ import annotations

import argparse

import numpy as np
import torch as th

from benchmarks.common import mapprop_kwargs
from sb3_mapprop import MAPProp


def measure(env: str, warmup: int, steps: int, seed: int) -> list[tuple[str, float, float, float, float]]:
    """Per parameter: (name, learning rate, summed |intended step|, summed |applied change|, share of
    element steps that changed nothing)."""
    hp = mapprop_kwargs(env) | {"n_steps": 1}  # learn(steps) runs whole rollouts: stop at exactly steps
    model = MAPProp("MlpPolicy", env, seed=seed, **hp).learn(warmup)
    opt = model.policy.optimizer
    groups = [g for g in opt.param_groups for _ in g["params"]]
    params = [p for g in opt.param_groups for p in g["params"]]
    names = [
        f"{g['network']} layer {g['layer'] + 1} {'weight' if i == 0 else 'bias'}"
        for g in opt.param_groups
        for i in range(len(g["params"]))
    ]
    intended, applied, lost, count = (np.zeros(len(params)) for _ in range(4))
    step = opt.step

    def recording_step(*args, **kwargs):
        before = [p.detach().double().clone() for p in params]
        out = step(*args, **kwargs)
        for i, (p, g) in enumerate(zip(params, groups, strict=True)):
            s = opt.state[p]
            t = float(s["step"])
            beta1, beta2 = g["betas"]
            first_moment = s["exp_avg"].double() / (1 - beta1**t)
            second_moment = s["exp_avg_sq"].double() / (1 - beta2**t)
            meant = g["lr"] * first_moment / (second_moment.sqrt() + g["eps"])
            made = p.detach().double() - before[i]
            intended[i] += meant.abs().sum().item()
            applied[i] += made.abs().sum().item()
            lost[i] += ((made == 0) & (meant != 0)).sum().item()
            count[i] += meant.numel()
        return out

    opt.step = recording_step  # type: ignore[method-assign]
    model.learn(steps, reset_num_timesteps=False)
    return [
        (name, group["lr"], meant, made, n_lost / n_elements)
        for name, group, meant, made, n_lost, n_elements in zip(names, groups, intended, applied, lost, count, strict=True)
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="LunarLander-v3")
    parser.add_argument("--warmup", type=int, default=20000)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    print("| parameter | lr | applied / intended (summed magnitudes) | element steps rounded to zero |")
    print("|---|---|---|---|")
    for name, lr, meant, made, lost in measure(args.env, args.warmup, args.steps, args.seed):
        print(f"| {name} | {lr:.0e} | {made / meant:.3f} | {lost:.1%} |")


if __name__ == "__main__":
    main()
