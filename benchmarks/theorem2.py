"""Theorem 2 numerically: the Markov chain on actions whose stationary distribution is ``P(A | S)``.

On a tiny coagent network (2 inputs, one hidden layer of 4 Gaussian units, a softmax over 3 actions)
and fixed states, three action distributions are compared with the feed-forward sampler's
``P(A | S)`` (estimated from many forward samples):

* the exact chain of eq. 10: from ``A_k = a``, draw ``H`` from ``Pr(H | S, A = a)`` (importance
  resampling of a separate pool of forward samples, weights ``pi_L(h, a)``), then ``A_{k+1} ~ pi_L(H)``;
  by Theorem 2 its histogram after burn-in matches ``P(A | S)`` up to sampling error;
* the chain with the MAP approximation of eq. 11 as Algorithm 3 runs it (``MAPProp(mode="async")``'s
  units): per tick the output is sampled and every hidden unit makes one eq. 8 update;
* what the asynchronous policy acts with: ``predict`` called again and again at the same state with
  its state carried (N' ticks sampled, N' clamped per call).

Each row prints the total-variation distance to ``P(A | S)``; the last column is the distance of the
mean-field policy (hidden units at their means), to show what a distance means here.

    python -m benchmarks.theorem2
"""

from __future__ import annotations

import argparse

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_mapprop.async_mapprop.state import UnitState
from sb3_mapprop.common.coagent import AsyncSettings
from sb3_mapprop.common.policies import MAPPropPolicy

N_ACTIONS = 3
STATES = (np.array([0.5, -1.0], dtype=np.float32), np.array([1.0, 1.0], dtype=np.float32))
HIDDEN_VARIANCE = 1.0


def tiny_policy(seed: int = 0, use_fast_kernel: bool = True) -> MAPPropPolicy:
    """The test network: weights and noise large enough that the hidden units' noise changes the action's
    distribution (the mean-field policy is 0.1-0.2 away in total variation)."""
    th.manual_seed(seed)
    policy = MAPPropPolicy(
        spaces.Box(-2.0, 2.0, (2,), np.float32),
        spaces.Discrete(N_ACTIONS),
        lambda _: 1e-3,
        net_arch=[4],
        actor_variances=[HIDDEN_VARIANCE, 1.0],
        temperature=1.0,
        use_fast_kernel=use_fast_kernel,
        async_settings=AsyncSettings(n_ticks=20),
    )
    generator = th.Generator().manual_seed(seed)
    with th.no_grad():
        policy.actor.weights[0].copy_(th.randn(policy.actor.weights[0].shape, generator=generator))
        policy.actor.biases[0].copy_(0.5 * th.randn(policy.actor.biases[0].shape, generator=generator))
        policy.actor.weights[1].copy_(1.5 * th.randn(policy.actor.weights[1].shape, generator=generator))
    return policy


def total_variation(p: np.ndarray, q: np.ndarray) -> float:
    return 0.5 * float(np.abs(p - q).sum())


def histogram(actions: np.ndarray) -> np.ndarray:
    return np.bincount(actions, minlength=N_ACTIONS) / len(actions)


def forward_probs(policy: MAPPropPolicy, state: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``pi_L(h_i, .)`` for ``n`` forward samples ``h_i ~ Pr(H | S)``, ``(n, actions)``."""
    th.manual_seed(seed)
    net = policy.actor
    with th.no_grad():
        _, _, potential = net.sample(th.as_tensor(np.tile(state, (n, 1))))
        return net.head.probs(potential).double().numpy()  # type: ignore[attr-defined]


def feedforward_distribution(policy: MAPPropPolicy, state: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``P(A | S)`` from ``n`` forward samples of the whole network (hidden units and action)."""
    th.manual_seed(seed)
    with th.no_grad():
        _, actions, _ = policy.actor.sample(th.as_tensor(np.tile(state, (n, 1))))
    return histogram(actions.numpy())


def mean_field_distribution(policy: MAPPropPolicy, state: np.ndarray) -> np.ndarray:
    """The softmax at the hidden units' means (no hidden noise): not ``P(A | S)``."""
    net = policy.actor
    with th.no_grad():
        _, _, potential = net.sample(th.as_tensor(state[None]), deterministic=True)
        return net.head.probs(potential)[0].double().numpy()  # type: ignore[attr-defined]


def exact_chain(
    policy: MAPPropPolicy, state: np.ndarray, n_steps: int, pool: int, seed: int, burn_in: int = 500
) -> np.ndarray:
    """The chain of eq. 10, ``E[pi_L(H, a') | S, A = a]`` by importance resampling; its histogram after burn-in."""
    probs = forward_probs(policy, state, pool, seed)
    rng = np.random.default_rng(seed)
    # Pr(H = h_i | S, A = a) over the pool is proportional to pi_L(h_i, a)
    cumulative = np.cumsum(probs, axis=0)
    cumulative /= cumulative[-1]
    action, visits = 0, []
    for step in range(n_steps + burn_in):
        i = int(np.searchsorted(cumulative[:, action], rng.random()))
        action = int(np.searchsorted(np.cumsum(probs[i]), rng.random() * probs[i].sum()))
        action = min(action, N_ACTIONS - 1)
        if step >= burn_in:
            visits.append(action)
    return histogram(np.array(visits))


def map_chain_ticks(policy: MAPPropPolicy, state: np.ndarray, n_ticks: int, seed: int, burn_in: int = 200) -> np.ndarray:
    """Algorithm 3's sampled phase run for ``n_ticks`` ticks at one state (eq. 11's chain): the histogram
    of the output's samples, one per tick, after burn-in."""
    rng = np.random.default_rng(seed)
    units = UnitState.zeros(policy.actor, 1)
    one_tick = AsyncSettings(n_ticks=1)
    events = np.zeros(policy.actor.n_layers, dtype=bool)
    steps = list(policy.async_step_sizes or [])
    x = state[None].astype(np.float32)
    visits = []
    for tick in range(n_ticks + burn_in):
        policy.backend.async_phase("actor", x, units, one_tick, steps, False, 0.0, None, events, rng=rng)
        if tick >= burn_in:
            visits.append(int(units.output[0, 0]))
    return histogram(np.array(visits))


def acting_distribution(policy: MAPPropPolicy, state: np.ndarray, n_calls: int, seed: int, burn_in: int = 20) -> np.ndarray:
    """The actions ``predict`` returns when called again and again at one state, its state carried."""
    th.manual_seed(seed)
    hidden = None
    visits = []
    for call in range(n_calls + burn_in):
        action, hidden = policy.predict(state, hidden)
        if call >= burn_in:
            visits.append(int(action))
    return histogram(np.array(visits))


def measure(
    n_forward: int = 400_000, n_chain: int = 40_000, pool: int = 100_000, n_ticks: int = 40_000, n_calls: int = 4_000
) -> list[dict[str, float]]:
    """Total-variation distances to ``P(A | S)`` for every state (see the module docstring)."""
    policy = tiny_policy()
    rows = []
    for index, state in enumerate(STATES):
        target = feedforward_distribution(policy, state, n_forward, seed=100 + index)
        rows.append(
            dict(
                state=index,
                p=target.round(4).tolist(),  # type: ignore[dict-item]
                exact_chain=total_variation(exact_chain(policy, state, n_chain, pool, seed=200 + index), target),
                map_chain=total_variation(map_chain_ticks(policy, state, n_ticks, seed=300 + index), target),
                acting=total_variation(acting_distribution(policy, state, n_calls, seed=400 + index), target),
                mean_field=total_variation(mean_field_distribution(policy, state), target),
            )
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--forward", type=int, default=400_000, help="forward samples for P(A | S)")
    parser.add_argument("--chain", type=int, default=40_000, help="steps of the exact chain")
    parser.add_argument("--ticks", type=int, default=40_000, help="ticks of the MAP chain")
    parser.add_argument("--calls", type=int, default=4_000, help="predict calls")
    args = parser.parse_args()
    columns = "exact chain (eq. 10) | MAP chain (eq. 11), per tick | predict, state carried | mean-field policy"
    print(f"| state | P(A given S), forward samples | {columns} |")
    print("|---|---|---|---|---|---|")
    for row in measure(args.forward, args.chain, n_ticks=args.ticks, n_calls=args.calls):
        print(
            f"| {row['state']} | {row['p']} | {row['exact_chain']:.4f} | {row['map_chain']:.4f} | {row['acting']:.4f} "
            f"| {row['mean_field']:.4f} |"
        )


if __name__ == "__main__":
    main()
