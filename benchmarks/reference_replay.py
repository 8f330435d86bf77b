"""Step for step against the authors' code: MAPProp and the reference implementation fed the same data.

Runs MAPProp with ``hyperparams/mapprop.yml``'s settings on one env, recording every observation,
reward and random draw, then replays that trajectory through the authors' numpy code
(``stephen-chung-mh/map_prop``: its ``mapprop.py`` and ``util.py``, not part of this repository; pass
the directory of a checkout with ``--reference``), started from the same initial weights and given the
same noise. It prints how closely the two agree:

* the TD errors of the first 100 steps;
* the actions the authors' network would have chosen with the same uniform draw (their network is
  kept on our trajectory either way);
* one step taken by both from the *same* state (weights, Adam moments, traces copied from ours) at
  the ``--sync`` steps: the check that the per-step rules are the same;
* how far the weights have drifted apart after ``--steps`` steps, relative to how far they moved.

``--conventions ours`` gives the authors' code this package's conventions (no zero-TD-error Adam step
at an episode's start, no forward pass on the terminal state, exact Adam bias correction: theirs
switches it off from step 1000; and settling that starts from means computed with the current weights:
theirs takes the first settling step from the means and potentials of the forward pass, computed
before that step's update), so that what is left is arithmetic (float32 here, float64 there).
``--master-weights`` runs MAPProp with float64 master weights; ``--float64`` runs our side in float64 end
to end (policy ``.double()`` on the torch backend; rewards, buffers, draws and TD errors in float64), where the
two agree to about 1e-12 per step.

    python -m benchmarks.reference_replay --reference ../map_prop --steps 3000 --sync 500 1500 2400 \\
        --conventions ours --master-weights

Discrete action spaces only (the replay maps our categorical draw onto their sampler); episodes must
end before a time limit within ``--steps`` (a truncation bootstraps here and adds draws).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import itertools
import sys
import types
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from benchmarks.common import mapprop_kwargs
from sb3_mapprop import MAPProp
from sb3_mapprop.common.traces import EligibilityTraces

NETS = ("actor", "critic")


class RecordEnv(gym.Wrapper):
    """Keeps every reset observation and every transition our agent saw."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.log: list[dict[str, Any]] = []

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.log.append(dict(reset=obs.copy()))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.log.append(
            dict(action=int(action), obs=obs.copy(), reward=float(reward), end=terminated or truncated, truncated=truncated)
        )
        return obs, reward, terminated, truncated, info


class RecordRng:
    """Wraps the policy's numpy generator and keeps every draw, in order."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.draws: list[np.ndarray] = []

    def standard_normal(self, *args, **kwargs):
        return self._keep(self.rng.standard_normal(*args, **kwargs))

    def random(self, *args, **kwargs):
        return self._keep(self.rng.random(*args, **kwargs))

    def _keep(self, x: np.ndarray) -> np.ndarray:
        self.draws.append(x.copy())
        return x


def weights(model: MAPProp, net: str) -> list[np.ndarray]:
    """Per layer, the weights Adam updates: the float64 master copy where there is one."""
    opt = model.policy.optimizer
    return [
        (opt.state[p]["master"] if "master" in opt.state.get(p, {}) else p.detach()).double().numpy().copy()
        for p in getattr(model.policy, net).weights
    ]


class Snapshots(BaseCallback):
    """After each update (at the next rollout's start): weights, rates, TD error, and at ``sync``
    steps the whole learning state."""

    def __init__(self, sync: set[int]) -> None:
        super().__init__()
        self.sync = sync
        self.weights: dict[int, dict[str, list[np.ndarray]]] = {}
        self.full: dict[int, dict[str, dict[str, Any]]] = {}
        self.deltas: list[float] = []
        self.rates: list[dict[str, list[float]]] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.deltas.append(float(self.model.rollout_buffer.advantages[0, 0]))
        self.rates.append({n: self.model.layer_learning_rates(n) for n in NETS})

    def _on_rollout_start(self) -> None:
        t = self.model.num_timesteps
        self.weights[t] = {n: weights(self.model, n) for n in NETS}
        if t in self.sync:
            self.full[t] = {n: self._state(n) for n in NETS}

    def _state(self, net: str) -> dict[str, Any]:
        network, opt = getattr(self.model.policy, net), self.model.policy.optimizer
        zw, zb = self.model.traces.numpy_views(net)

        def adam(p):
            s = opt.state[p]
            return s["exp_avg"].double().numpy().copy(), s["exp_avg_sq"].double().numpy().copy(), int(s["step"])

        return dict(
            w=weights(self.model, net),
            b=[p.detach().double().numpy().copy() for p in network.biases],
            zw=[z[0].astype(float) for z in zw],
            zb=[z[0].astype(float) for z in zb],
            adam_w=[adam(p) for p in network.weights],
            adam_b=[adam(p) for p in network.biases],
        )


class _Numpy64(types.ModuleType):
    """numpy, except that ``float32`` is ``float64``: for ``--float64``, swapped into the modules that allocate
    or cast the learning state to float32 (rewards, rollout buffers, draws, TD errors, trace decays)."""

    def __init__(self) -> None:
        super().__init__("numpy")
        self.float32 = np.float64

    def __getattr__(self, name: str):
        return getattr(np, name)


FLOAT32_MODULES = (
    "stable_baselines3.common.buffers",
    "stable_baselines3.common.vec_env.dummy_vec_env",  # its reward buffer
    "sb3_mapprop.common.buffers",
    "sb3_mapprop.common.backends.base",
    "sb3_mapprop.common.backends.torch",
    "sb3_mapprop.common.base_class",
    "sb3_mapprop.common.traces",
    "sb3_mapprop.common.policies",
)


@contextlib.contextmanager
def float64_everywhere():
    """Our side in float64 end to end while inside: every float32 of the learning path's modules becomes
    float64, and the policy's features are cast to float64 (the policy itself is cast with ``.double()``
    and runs on the torch backend). Everything is put back on exit."""
    from sb3_mapprop.common.policies import MAPPropPolicy

    modules = [importlib.import_module(name) for name in FLOAT32_MODULES]
    saved = [m.np for m in modules]
    features = MAPPropPolicy.features

    def features64(self, obs):  # SB3's preprocessing gives float32, which a double network's addmm refuses
        return features(self, obs).double()

    for m in modules:
        m.np = _Numpy64()
    MAPPropPolicy.features = features64  # type: ignore[method-assign]
    try:
        yield
    finally:
        for m, np_ in zip(modules, saved, strict=True):
            m.np = np_
        MAPPropPolicy.features = features  # type: ignore[method-assign]


def record(env_id: str, steps: int, seed: int, master_weights: bool, sync: set[int], float64: bool = False):
    """Train MAPProp for ``steps`` env steps with the YAML's settings, recording everything."""
    hp = mapprop_kwargs(env_id) | {"n_steps": 1}  # learn(steps) runs whole rollouts: stop at exactly steps
    if master_weights:
        hp["policy_kwargs"] = dict(optimizer_kwargs=dict(eps=1e-9, master_weights=True))
    if float64:
        hp["policy_kwargs"] = dict(hp.get("policy_kwargs", {}), use_fast_kernel=False)
    with float64_everywhere() if float64 else contextlib.nullcontext():
        return _record(env_id, steps, seed, sync, float64, hp)


def _record(env_id: str, steps: int, seed: int, sync: set[int], float64: bool, hp: dict[str, Any]):
    envs: list[RecordEnv] = []

    def make() -> RecordEnv:
        envs.append(RecordEnv(gym.make(env_id)))
        return envs[-1]

    venv = DummyVecEnv([make])
    venv.seed(seed)
    model = MAPProp("MlpPolicy", venv, seed=seed, **hp)
    if float64:
        model.policy.double()
        model.traces = EligibilityTraces({n: getattr(model.policy, n) for n in NETS}, model.n_envs)  # float64 too
    if not isinstance(model.action_space, gym.spaces.Discrete):
        raise ValueError(f"--env must have a Discrete action space for the replay, got {model.action_space}")
    init = {
        n: (
            [w.detach().double().numpy().copy() for w in getattr(model.policy, n).weights],
            [b.detach().double().numpy().copy() for b in getattr(model.policy, n).biases],
        )
        for n in NETS
    }
    rng = RecordRng(model.policy._rng)
    model.policy._rng = rng
    snaps = Snapshots(sync)
    model.learn(total_timesteps=steps, callback=snaps)
    snaps.weights[model.num_timesteps] = {n: weights(model, n) for n in NETS}
    if any(e.get("truncated") for e in envs[0].log):
        raise RuntimeError("an episode was truncated inside --steps: the replay does not model the bootstrap's draws")
    return model, hp, init, envs[0].log, rng.draws, snaps


def load_reference(directory: Path):
    """Import the authors' ``mapprop`` and ``util`` from a checkout (their ``util`` imports gym, which the
    replay never calls)."""
    if not (directory / "mapprop.py").is_file() or not (directory / "util.py").is_file():
        raise FileNotFoundError(
            f"--reference must be a checkout of stephen-chung-mh/map_prop (with mapprop.py and util.py), got {directory}"
        )
    sys.modules.setdefault("gym", types.ModuleType("gym"))
    sys.path.insert(0, str(directory))
    return importlib.import_module("mapprop"), importlib.import_module("util")


class Replay:
    """The authors' main loop (``main_rl.py``, batch 1), over our recorded trajectory and draws."""

    def __init__(self, ref, util, hp: dict[str, Any], init, n_actions: int, n_inputs: int, conventions: str) -> None:
        self.conventions = conventions
        self.gamma, lam = hp["gamma"], hp["gae_lambda"]
        self.decay = lam * self.gamma
        self.queue: list[np.ndarray] = []
        ref.np = _NumpyWithDraws(self.queue)  # their sampler draws through this: hand it our draws
        ref.multinomial_rvs = self._categorical
        if conventions == "ours":
            util.adam_optimizer.delta = _exact_adam_delta
        hidden = hp.get("policy_kwargs", {}).get("net_arch", [64, 32])
        var_c, var_a = hp["critic_variances"], hp["actor_variances"]
        self.critic = ref.Network(
            state_n=n_inputs,
            action_n=1,
            hidden=list(hidden),
            var=list(var_c),
            temp=None,
            hidden_l_type=ref.L_SOFTPLUS,
            output_l_type=ref.L_LINEAR,
        )
        self.actor = ref.Network(
            state_n=n_inputs,
            action_n=n_actions,
            hidden=list(hidden),
            var=list(var_a),
            temp=hp["temperature"],
            hidden_l_type=ref.L_SOFTPLUS,
            output_l_type=ref.L_DISCRETE,
        )
        self.steps_c = [0.5 * v for v in var_c]
        self.steps_a = [0.5 * v for v in var_a]
        for name, net in self.nets():
            for layer, w, b in zip(net.layers, *init[name], strict=True):
                layer._w, layer._b = w.copy(), b.copy()
        self.dummy_rng = np.random.default_rng(7)
        self.n_hidden = sum(hidden)

    def nets(self):
        return (("actor", self.actor), ("critic", self.critic))

    def _categorical(self, n, p):
        u = self.queue.pop(0)
        out = np.zeros(p.shape, dtype=int)
        out[0, min(int(np.searchsorted(np.cumsum(p[0]), u[0], side="right")), p.shape[1] - 1)] = 1
        return out

    def _feed(self, draws) -> None:
        """Queue one forward pass's noise in their order: actor layers, action, critic layers, value."""
        if draws is None:  # their extra forward pass on a terminal state: its sample is never used
            an = self.dummy_rng.standard_normal((1, self.n_hidden + self.actor.layers[-1].output_size))
            au = self.dummy_rng.random(1)
            cn = self.dummy_rng.standard_normal((1, self.n_hidden + 1))
        else:
            an, au, cn, _ = draws
        cuts = np.cumsum([0, *[layer.output_size for layer in self.actor.layers[:-1]]])
        for a, b in itertools.pairwise(cuts):
            self.queue.append(an[:, a:b].astype(float))
        self.queue.append(au)
        for a, b in itertools.pairwise(cuts):
            self.queue.append(cn[:, a:b].astype(float))
        self.queue.append(cn[:, self.n_hidden : self.n_hidden + 1].astype(float))

    def _learn(self, delta: np.ndarray, rates: dict[str, list[float]]) -> None:
        self.critic.learn(delta, lr=list(rates["critic"]))
        self.actor.learn(delta.copy(), lr=list(rates["actor"]))

    def _settle(self, prev_end: np.ndarray) -> None:
        if self.conventions == "ours":
            # their settling starts from the means and potentials of the forward pass, computed with the
            # weights before this step's update; ours (and the paper's eq. 8/9) from the current weights
            for _, net in self.nets():
                for layer in net.layers:
                    layer.compute_pot_mean(layer.inputs if layer.prev_layer is None else layer.prev_layer.values)
        self.critic.clear_trace(~prev_end)
        self.critic.map_grad_ascent(steps=20, state=None, gate=True, lambda_=self.decay, update_size=self.steps_c)
        self.actor.clear_trace(~prev_end)
        self.actor.map_grad_ascent(steps=20, state=None, gate=None, lambda_=self.decay, update_size=self.steps_a)

    def load_state(self, state: dict[str, dict[str, Any]]) -> None:
        """Take over our weights, Adam moments and traces (our Adam minimises -delta*z: flip the mean)."""
        for name, net in self.nets():
            s, opt = state[name], net.layers[0].optimizer
            for i, layer in enumerate(net.layers):
                layer._w, layer._b = s["w"][i].copy(), s["b"][i].copy()
                layer.w_trace, layer.b_trace = s["zw"][i][None].copy(), s["zb"][i][None].copy()
                for suffix, (m, v, t) in (("_w", s["adam_w"][i]), ("_b", s["adam_b"][i])):
                    opt._cache[layer.name + suffix] = [[-m], [v.copy()], t]

    def _forward(self, draws, state: np.ndarray, log, pos: int):
        self._feed(draws)
        action = self.actor.forward(state)
        value = self.critic.forward(state)[:, 0]
        mean = self.critic.layers[-1].mean[:, 0].copy()
        if draws is not None and pos < len(log):
            onehot = np.zeros_like(action)
            onehot[0, log[pos]["action"]] = 1
            self.actor.layers[-1].values = onehot  # stay on our trajectory
        return action, value, mean

    def run(self, log, draws, snaps: Snapshots, n_steps: int, sync: set[int]) -> dict[str, Any]:
        """Returns the TD errors, action disagreements and one-step comparisons at the ``sync`` steps."""
        draws = iter(zip(*[iter(draws)] * 4, strict=True))  # complete groups of 4, see _feed
        state = log[0]["reset"][None].astype(float)
        pos, learned, pending = 1, 0, None
        end = prev_end = trunc = np.array([False])
        value_old = mean_old = None
        reward = np.zeros(1)
        out: dict[str, Any] = dict(deltas=[], disagree=0, actions=0, one_step=[])
        base = None
        while True:
            dummy = bool(end[0])
            if dummy and self.conventions == "ours":
                # no forward pass on the terminal state; the last TD error waits for the next sample
                pending = reward - mean_old
                state = log[pos]["reset"][None].astype(float)
                pos += 1
                end, trunc, reward, prev_end = np.array([False]), np.array([False]), np.zeros(1), np.array([True])
                continue
            cur = None if dummy else next(draws)
            action, value_new, mean_new = self._forward(cur, state, log, pos)
            if not dummy and pos < len(log):
                out["actions"] += 1
                out["disagree"] += int(np.argmax(action)) != log[pos]["action"]
            todo = []
            if pending is not None:
                todo.append(pending)
                pending = None
            if value_old is not None and not prev_end[0]:
                delta = reward + self.gamma * mean_new * (~end).astype(float) - mean_old
                delta[trunc] = 0
                todo.append(delta)
            elif value_old is not None and self.conventions == "authors":
                self._learn(np.zeros(1), snaps.rates[max(learned - 1, 0)])  # their zero-TD-error Adam step
            for delta in todo:
                self._learn(delta, snaps.rates[learned])
                learned += 1
                out["deltas"].append(float(delta[0]))
                if base is not None:
                    out["one_step"].append(self._compare_step(base, snaps.weights[learned], learned - 1))
                    base = None
                if learned in sync and not dummy and len(todo) == 1:
                    # our sample of this state was drawn before this update: redo it with our previous
                    # weights and the same draws, then take over our state after the update
                    self.load_state(snaps.full[learned - 1])
                    _, value_new, mean_new = self._forward(cur, state, log, pos)
                    self.load_state(snaps.full[learned])
                    base = snaps.full[learned]
                if learned == n_steps:
                    return out
            self._settle(prev_end)
            value_old, mean_old, prev_end = value_new.copy(), mean_new.copy(), end.copy()
            if dummy:
                state = log[pos]["reset"][None].astype(float)
                pos += 1
                end, trunc, reward = np.array([False]), np.array([False]), np.zeros(1)
            else:
                e = log[pos]
                pos += 1
                reward, end, trunc = np.array([e["reward"]]), np.array([e["end"]]), np.array([e["truncated"]])
                state = e["obs"][None].astype(float)

    def _compare_step(self, base, ours_after, t: int) -> tuple[int, dict[str, list[float]]]:
        rel = {}
        for name, net in self.nets():
            rel[name] = []
            for i, layer in enumerate(net.layers):
                theirs = layer._w - base[name]["w"][i]
                ours = ours_after[name][i] - base[name]["w"][i]
                rel[name].append(float(np.abs(ours - theirs).sum() / np.abs(theirs).sum()))
        return t, rel

    def drift(self, ours_final, init) -> dict[str, list[float]]:
        return {
            name: [
                float(np.abs(ours_final[name][i] - layer._w).sum() / np.abs(layer._w - init[name][0][i]).sum())
                for i, layer in enumerate(net.layers)
            ]
            for name, net in self.nets()
        }


class _NumpyWithDraws(types.ModuleType):
    """numpy, except that ``random.normal`` returns the next queued draw."""

    def __init__(self, queue: list[np.ndarray]) -> None:
        super().__init__("numpy")
        self.random = types.SimpleNamespace(normal=lambda size=None: queue.pop(0), uniform=np.random.uniform)
        self.float = float  # their clear_trace uses np.float, which numpy 1.24 removed

    def __getattr__(self, name: str):
        return getattr(np, name)


def _exact_adam_delta(self, grads, name="w", learning_rate=None, gate=None):
    """The authors' Adam with exact bias correction at every step (theirs drops it from step 1000)."""
    if name not in self._cache:
        self._cache[name] = [[np.zeros_like(g) for g in grads], [np.zeros_like(g) for g in grads], 0]
    self._cache[name][2] += 1
    t = self._cache[name][2]
    out = []
    for n, g in enumerate(grads):
        m = self._cache[name][0][n] = self.beta_1 * self._cache[name][0][n] + (1 - self.beta_1) * g
        v = self._cache[name][1][n] = self.beta_2 * self._cache[name][1][n] + (1 - self.beta_2) * g * g
        out.append(learning_rate * (m / (1 - self.beta_1**t)) / (np.sqrt(v / (1 - self.beta_2**t)) + self.epsilon))
    return out


def fmt(values: list[float]) -> str:
    return ", ".join(f"{v:.1e}" for v in values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference", type=Path, required=True, help="checkout of stephen-chung-mh/map_prop")
    parser.add_argument("--env", default="LunarLander-v3")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--sync", type=int, nargs="*", default=[], help="steps at which to compare one step from the same state"
    )
    parser.add_argument("--conventions", choices=["authors", "ours"], default="authors")
    parser.add_argument("--master-weights", action="store_true")
    parser.add_argument(
        "--float64", action="store_true", help="run our side in float64 end to end (torch backend, policy.double())"
    )
    parser.add_argument(
        "--control", action="store_true", help="also replay the authors' code from weights moved by 1e-7 (without --sync)"
    )
    args = parser.parse_args()
    if args.steps < 2:
        parser.error(f"--steps must be >= 2, got {args.steps}")
    if any(not 1 < s < args.steps for s in args.sync):
        parser.error(f"--sync steps must lie in (1, --steps={args.steps}), got {args.sync}")
    ref, util = load_reference(args.reference)
    keep = {t for s in args.sync for t in (s - 1, s)}  # the state before and after each sync step
    model, hp, init, log, draws, snaps = record(args.env, args.steps, args.seed, args.master_weights, keep, args.float64)
    replay = Replay(ref, util, hp, init, model.action_space.n, model.observation_space.shape[0], args.conventions)
    out = replay.run(log, draws, snaps, args.steps, set(args.sync))
    n = min(100, len(out["deltas"]))
    ours, theirs = np.array(snaps.deltas[:n]), np.array(out["deltas"][:n])
    print(
        f"{args.env}, {args.steps} steps, {sum('reset' in e for e in log[1:])} episodes ended, "
        f"conventions {args.conventions}, master weights {args.master_weights}, float64 {args.float64}"
    )
    print(
        # relative to the mean size: a TD error near zero would make a per-step ratio meaningless
        f"TD errors, first {n} steps: max |ours - authors| / mean |authors| = "
        f"{np.max(np.abs(ours - theirs)) / np.mean(np.abs(theirs)):.1e}"
    )
    print(f"actions the authors' network would have chosen differently: {out['disagree']} of {out['actions']}")
    for t, rel in out["one_step"]:
        print(
            f"one step from the same state after step {t}: |dW ours - dW authors| / |dW authors|, "
            f"actor layers {fmt(rel['actor'])}; critic layers {fmt(rel['critic'])}"
        )
    since = f" (since step {max(args.sync)}, where both last had our state)" if args.sync else ""
    drift = replay.drift(snaps.weights[args.steps], init)
    print(
        f"after {args.steps} steps{since}, |W ours - W authors| / |W authors - W init|: "
        f"actor layers {fmt(drift['actor'])}; critic layers {fmt(drift['critic'])}"
    )
    if args.control and not args.sync:
        # how far the authors' code drifts from itself when its start is moved by float32-sized amounts
        twin = Replay(ref, util, hp, init, model.action_space.n, model.observation_space.shape[0], args.conventions)
        rng = np.random.default_rng(args.seed + 1)
        for _, net in twin.nets():
            for layer in net.layers:
                layer._w = layer._w * (1 + 1e-7 * rng.standard_normal(layer._w.shape))
        twin.run(log, draws, snaps, args.steps, set())
        final = {name: [layer._w for layer in net.layers] for name, net in replay.nets()}
        drift = twin.drift(final, init)
        print(
            f"control, the authors' code against itself started 1e-7 (relative) apart, after {args.steps} steps: "
            f"actor layers {fmt(drift['actor'])}; critic layers {fmt(drift['critic'])}"
        )


if __name__ == "__main__":
    main()
