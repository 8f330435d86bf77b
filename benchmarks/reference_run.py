"""The authors' own code trained on a gymnasium task, resumable: an anchor measured here.

Runs the training loop of the authors' ``main_rl.py`` (``stephen-chung-mh/map_prop``, not part of this
repository; pass the directory of a checkout with ``--reference``) with their ``Network`` class, their
Adam, their ``batch_envs`` environment driver and the hyperparameters of their config file (LunarLander:
``config/config_ll.ini``), in numpy float64 as they wrote it. Their code targets the old gym API; a
small shim gives ``batch_envs`` a gymnasium env behind the old interface (``reset()`` returns the
observation; ``step()`` returns ``done = terminated or truncated`` and
``info["TimeLimit.truncated"] = truncated and not terminated``, as old gym's ``TimeLimit`` did).
``np.float`` / ``np.int``, which numpy removed, are supplied to their modules only. Nothing of their
arithmetic is changed.

Seeding (their script seeds nothing): numpy's global generator, which all their draws use, is seeded with
``--seed``; episode ``k`` (counted from 0) starts with ``env.reset(seed=seed * 100003 + k)``.

Resuming: every ``--save-every`` episodes (and at the end) the script writes, atomically (temp file, then
rename), ``OUT/{ENV}_seed{S}.pkl`` (both networks with their Adam moments and traces, the loop's variables, the
step counter, numpy's generator state; the env is not saved, because a checkpoint is taken right after an
episode ended, and their driver resets the env on its next step) and ``OUT/{ENV}_seed{S}.json`` (returns and
lengths so far). Run the same command again, with the same or a larger ``--episodes``, and it continues
from the checkpoint; a resumed run gives the same episodes as one run straight through. The checkpoint
holds their classes, so it loads only with a ``--reference`` checkout of their code. BLAS threads are
set to 1 before numpy loads: their products are 1 x 64, and extra threads only contend for cores.

    python -m benchmarks.reference_run --reference ../map_prop --seed 0
    nice -n 19 nohup python -m benchmarks.reference_run --reference ../map_prop --seed 0 > ref0.log 2>&1 &

``--profile N`` runs N steps from a fresh start under cProfile, prints the top entries and writes nothing;
``--report`` prints the JSON's blocks of 100 episodes as a markdown table and trains nothing.
"""

from __future__ import annotations

import os

# numpy's BLAS must not start a thread per core for these 1 x 64 products (set before numpy is imported)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import configparser  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import pickle  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

CONFIGS = {"LunarLander-v3": "config_ll.ini", "CartPole-v1": "config_cp.ini", "Acrobot-v1": "config_ab.ini"}
OUT = Path(__file__).parent / "results" / "reference_run"
SEED_STRIDE = 100003


class OldGymEnv:
    """A gymnasium env behind the old gym API that the authors' ``batch_envs`` calls."""

    def __init__(self, env_id: str, seed: int, episode: int = 0) -> None:
        self.env = gym.make(env_id)
        self.action_space = self.env.action_space
        self.seed, self.episode = seed, episode

    def reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=self.seed * SEED_STRIDE + self.episode)
        self.episode += 1
        return obs

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info, **{"TimeLimit.truncated": bool(truncated and not terminated)})
        return obs, float(reward), bool(terminated or truncated), info


class _Numpy(types.ModuleType):
    """numpy with the aliases their code uses (``np.float``, ``np.int``), for their modules only."""

    def __init__(self) -> None:
        super().__init__("numpy")
        # numpy's names copied in, so that an attribute look-up costs what ``np.x`` costs
        self.__dict__.update({k: v for k, v in vars(np).items() if not k.startswith("__")})
        self.float = float
        self.int = int

    def __getattr__(self, name: str):  # numpy's lazily loaded names
        return getattr(np, name)


def load_reference(directory: Path, make_env):
    """Import their ``util`` and ``mapprop`` with a ``gym`` shim whose ``make`` is ``make_env``."""
    if not (directory / "mapprop.py").is_file() or not (directory / "util.py").is_file():
        raise FileNotFoundError(
            f"--reference must be a checkout of stephen-chung-mh/map_prop (with mapprop.py and util.py), got {directory}"
        )
    shim = types.ModuleType("gym")
    shim.make = make_env
    shim.spaces = gym.spaces
    sys.modules["gym"] = shim
    sys.modules.setdefault("matplotlib", types.ModuleType("matplotlib"))  # util imports pyplot for plot()
    sys.modules.setdefault("matplotlib.pyplot", types.ModuleType("matplotlib.pyplot"))
    sys.path.insert(0, str(directory))
    util = importlib.import_module("util")
    ref = importlib.import_module("mapprop")
    util.np = ref.np = _Numpy()
    return ref, util


def read_config(directory: Path, env_id: str) -> dict[str, Any]:
    """Their config file, read as ``main_rl.py`` reads it."""
    config = configparser.ConfigParser(inline_comment_prefixes="#")
    if not config.read(directory / "config" / CONFIGS[env_id]):
        raise FileNotFoundError(directory / "config" / CONFIGS[env_id])
    c = config["USER"]
    cfg = {k: json.loads(c.get(k)) for k in ("hidden", "critic_var", "actor_var")}
    cfg |= {k: json.loads(c.get(k)) for k in ("critic_lr_st", "critic_lr_end", "actor_lr_st", "actor_lr_end")}
    cfg |= {k: c.getint(k) for k in ("max_eps", "batch_size", "critic_l_type", "actor_l_type")}
    cfg |= {k: c.getint(k) for k in ("map_grad_ascent_steps", "end_t")}
    cfg |= {k: c.getfloat(k) for k in ("gamma", "temp", "critic_update_adj", "actor_update_adj")}
    cfg |= {k: c.getfloat(k) for k in ("critic_lambda_", "actor_lambda_", "reward_lim")}
    cfg["env_name"] = c.get("env_name")
    if cfg["batch_size"] != 1:
        raise ValueError("only batch_size 1 is supported (seeding and resuming assume one env)")
    return cfg


def atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Run:
    """``main_rl.py``'s loop for one run, split so that it can stop and resume at an episode's end."""

    def __init__(self, ref, util, cfg: dict[str, Any], env_id: str, seed: int) -> None:
        self.ref, self.util, self.cfg, self.env_id, self.seed = ref, util, cfg, env_id, seed
        np.random.seed(seed)
        self.env = util.batch_envs(name=env_id, batch_size=1, rest_n=0, warm_n=0)
        self.dis_act = not isinstance(self.env.action_space, gym.spaces.Box)
        state_n = self.env.state.shape[1]
        self.critic_net = ref.Network(
            state_n=state_n,
            action_n=1,
            hidden=cfg["hidden"],
            var=cfg["critic_var"],
            temp=None,
            hidden_l_type=cfg["critic_l_type"],
            output_l_type=ref.L_LINEAR,
        )
        action_n = self.env.action_space.n if self.dis_act else self.env.action_space.shape[0]
        self.actor_net = ref.Network(
            state_n=state_n,
            action_n=action_n,
            hidden=cfg["hidden"],
            var=cfg["actor_var"],
            temp=cfg["temp"],
            hidden_l_type=cfg["actor_l_type"],
            output_l_type=ref.L_DISCRETE if self.dis_act else ref.L_LINEAR,
        )
        self.critic_update_size = [v * cfg["critic_update_adj"] for v in cfg["critic_var"]]
        self.actor_update_size = [v * cfg["actor_update_adj"] for v in cfg["actor_var"]]
        self.critic_lambda_ = cfg["critic_lambda_"] * cfg["gamma"]
        self.actor_lambda_ = cfg["actor_lambda_"] * cfg["gamma"]
        self.returns: list[float] = []
        self.lengths: list[int] = []
        self.c_eps_ret = np.zeros(1)
        self.c_eps_len = 0
        self.value_old = self.mean_value_old = None
        self.reward = self.info = None
        self.state = self.env.reset()
        self.isEnd = self.env.isEnd
        self.prev_isEnd = self.env.isEnd
        self.i = 0

    # --- checkpoint -------------------------------------------------------------------------------
    LOOP = ("returns", "lengths", "c_eps_ret", "c_eps_len", "value_old", "mean_value_old", "reward", "info")
    LOOP += ("state", "isEnd", "prev_isEnd", "i", "critic_net", "actor_net")

    def state_dict(self) -> dict[str, Any]:
        driver = {k: v for k, v in vars(self.env).items() if k != "_env"}
        return dict(
            loop={k: getattr(self, k) for k in self.LOOP},
            driver=driver,
            episode=self.env._env[0].episode,
            rng=np.random.get_state(),
            env_id=self.env_id,
            seed=self.seed,
        )

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        if (sd["env_id"], sd["seed"]) != (self.env_id, self.seed):
            raise ValueError(f"checkpoint is for {sd['env_id']} seed {sd['seed']}")
        env = self.env._env
        for k, v in sd["driver"].items():
            setattr(self.env, k, v)
        env[0].episode = sd["episode"]
        for k, v in sd["loop"].items():
            setattr(self, k, v)
        # their loop keeps references to the driver's arrays (state, isEnd are updated in place)
        self.state, self.isEnd = self.env._state, self.env._isEnd
        np.random.set_state(sd["rng"])

    # --- the loop -----------------------------------------------------------------------------------
    def run(self, episodes: int, on_episode=None, max_steps: int | None = None) -> None:
        """``main_rl.py``'s loop body, unchanged but for the bookkeeping, until ``episodes`` have ended."""
        cfg, util, env = self.cfg, self.util, self.env
        critic_net, actor_net, gamma = self.critic_net, self.actor_net, cfg["gamma"]
        steps = 0
        while len(self.returns) < episodes and (max_steps is None or steps < max_steps):
            state, i = self.state, self.i
            action = actor_net.forward(state)
            if not self.dis_act:
                action = action * (env.action_space.high[0] - env.action_space.low[0]) - env.action_space.low[0]
                action = np.clip(action, env.action_space.low, env.action_space.high)
            value_new = critic_net.forward(state)[:, 0]
            mean_value_new = critic_net.layers[-1].mean[:, 0]
            if self.value_old is not None:
                reward = self.reward
                if cfg["reward_lim"] > 0:
                    reward = np.clip(reward, -cfg["reward_lim"], +cfg["reward_lim"])
                targ_value = reward + gamma * mean_value_new * (~self.isEnd).astype(float)
                critic_reward = targ_value - self.mean_value_old
                critic_reward[self.prev_isEnd | self.info["truncatedEnd"]] = 0
                actor_reward = targ_value - self.mean_value_old
                actor_reward[self.prev_isEnd | self.info["truncatedEnd"]] = 0
                cur_critic_lr = util.linear_interpolat(
                    start=cfg["critic_lr_st"], end=cfg["critic_lr_end"], end_t=cfg["end_t"], cur_t=i
                )
                cur_actor_lr = util.linear_interpolat(
                    start=cfg["actor_lr_st"], end=cfg["actor_lr_end"], end_t=cfg["end_t"], cur_t=i
                )
                critic_net.learn(critic_reward, lr=cur_critic_lr)
                actor_net.learn(actor_reward, lr=cur_actor_lr)
            n = cfg["map_grad_ascent_steps"]
            critic_net.clear_trace(~self.prev_isEnd)
            critic_net.map_grad_ascent(
                steps=n, state=None, gate=True, lambda_=self.critic_lambda_, update_size=self.critic_update_size
            )
            actor_net.clear_trace(~self.prev_isEnd)
            actor_net.map_grad_ascent(
                steps=n, state=None, gate=None, lambda_=self.actor_lambda_, update_size=self.actor_update_size
            )
            self.value_old = np.copy(value_new)
            self.mean_value_old = np.copy(mean_value_new)
            self.prev_isEnd = np.copy(self.isEnd)
            self.state, self.reward, self.isEnd, self.info = env.step(util.from_one_hot(action) if self.dis_act else action)
            self.i = i + 1
            steps += 1
            self.c_eps_ret += self.reward
            if env.stateCode[0] == 0:  # a live step (not the driver's reset step)
                self.c_eps_len += 1
            if np.any(self.isEnd):
                self.returns.extend(self.c_eps_ret[self.isEnd].tolist())
                self.lengths.append(self.c_eps_len)
                self.c_eps_ret[self.isEnd] = 0.0
                self.c_eps_len = 0
                if on_episode is not None:
                    on_episode(self)


def summary(returns: list[float], lengths: list[int], limit: int, block: int = 100) -> list[dict[str, Any]]:
    rows = []
    for a in range(0, len(returns), block):
        r, n = returns[a : a + block], lengths[a : a + block]
        rows.append(
            dict(
                episodes=f"{a + 1}-{a + len(r)}",
                mean_return=float(np.mean(r)),
                at_time_limit=float(np.mean([x >= limit for x in n])),
                steps=int(np.sum(n)),
            )
        )
    return rows


def report(data: dict[str, Any], compare: list[Path] = ()) -> str:
    """Blocks of 100 episodes; with ``compare`` (result JSONs with ``returns``, e.g. this package's runs
    in ``benchmarks/results/LunarLander-v3/``) their mean return over the same blocks, across runs."""
    others = [json.loads(p.read_text())["returns"] for p in compare]
    extra = f" {len(others)} compared runs, mean (min, max) |" if others else ""
    lines = [
        f"| episodes | mean return | share at the time limit | env steps |{extra}",
        "|---|---|---|---|" + ("---|" if others else ""),
    ]
    n = data["episodes"]
    for a, b in zip(range(0, n, 100), data["blocks"], strict=True):
        row = f"| {b['episodes']} | {b['mean_return']:.1f} | {b['at_time_limit']:.0%} | {b['steps']} |"
        if others:
            means = [float(np.mean(r[a : min(a + 100, n)])) for r in others]
            row += f" {np.mean(means):.1f} ({min(means):.1f}, {max(means):.1f}) |"
        lines.append(row)
    lines.append(
        f"\n{data['env']} seed {data['seed']}: {data['episodes']} episodes, {data['steps']} steps, "
        f"mean return over all episodes so far {data['mean_return']:.2f}."
    )
    if others:
        means = [float(np.mean(r[:n])) for r in others]
        lines.append(
            f"The compared runs over their first {n} episodes: {np.mean(means):.2f} ({', '.join(f'{m:.1f}' for m in means)})"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference", type=Path, required=True, help="checkout of stephen-chung-mh/map_prop")
    parser.add_argument("--env", default="LunarLander-v3", choices=sorted(CONFIGS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=None, help="default: the config's max_eps")
    parser.add_argument("--save-every", type=int, default=25)
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--profile", type=int, default=0, help="profile this many steps from a fresh start")
    parser.add_argument("--report", action="store_true", help="print the results so far as a markdown table")
    parser.add_argument("--compare", type=Path, nargs="*", default=[], help="with --report: result JSONs to set beside")
    args = parser.parse_args()
    seed = args.seed
    ref, util = load_reference(args.reference, lambda name: OldGymEnv(args.env, seed))
    cfg = read_config(args.reference, args.env)
    episodes = args.episodes or cfg["max_eps"]
    run = Run(ref, util, cfg, args.env, seed)
    if args.profile:
        import cProfile
        import pstats

        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.runcall(run.run, 10**9, None, args.profile)
        dt = time.perf_counter() - t0
        print(f"{args.profile} steps in {dt:.2f} s under cProfile ({args.profile / dt:.1f} steps/s)")
        pstats.Stats(prof).sort_stats("tottime").print_stats(15)
        return
    args.out.mkdir(parents=True, exist_ok=True)
    ckpt, res = args.out / f"{args.env}_seed{seed}.pkl", args.out / f"{args.env}_seed{seed}.json"
    if args.report:
        print(report(json.loads(res.read_text()), args.compare))
        return
    if ckpt.exists():
        with open(ckpt, "rb") as f:
            run.load_state_dict(pickle.load(f))
        print(f"resumed from {ckpt}: {len(run.returns)} episodes, {run.i} steps", flush=True)
    limit = run.env._env[0].env.spec.max_episode_steps
    t0, i0 = time.perf_counter(), run.i

    def save(r: Run) -> None:
        atomic_write(ckpt, pickle.dumps(r.state_dict(), protocol=pickle.HIGHEST_PROTOCOL))
        data = dict(
            env=args.env,
            seed=seed,
            episodes=len(r.returns),
            steps=r.i,
            mean_return=float(np.mean(r.returns)),
            blocks=summary(r.returns, r.lengths, limit),
            returns=r.returns,
            lengths=r.lengths,
        )
        atomic_write(res, json.dumps(data, indent=1).encode())

    def on_episode(r: Run) -> None:
        n = len(r.returns)
        if n % args.save_every == 0 or n == episodes:
            save(r)
            rate = (r.i - i0) / (time.perf_counter() - t0)
            print(
                f"episode {n}: step {r.i}, mean of last 100 {np.mean(r.returns[-100:]):.1f}, "
                f"all {np.mean(r.returns):.1f}, {rate:.0f} steps/s",
                flush=True,
            )

    if len(run.returns) < episodes:
        run.run(episodes, on_episode)
    save(run)
    print(f"{len(run.returns)} episodes, {run.i} steps, mean return {np.mean(run.returns):.2f}")


if __name__ == "__main__":
    main()
