"""What every MAP-propagation algorithm shares on top of SB3's ``OnPolicyAlgorithm``: the per-layer settings
and their learning rates, the policy and buffer, seeding and save/load, the env-output checks, the logs."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop.common import defaults
from sb3_mapprop.common.backends import NETWORKS
from sb3_mapprop.common.buffers import MAPPropDictRolloutBuffer, MAPPropRolloutBuffer
from sb3_mapprop.common.compat import legacy_modules
from sb3_mapprop.common.errors import NonFiniteUpdateError
from sb3_mapprop.common.kernel import all_finite
from sb3_mapprop.common.policies import SUPPORTED_ACTION_SPACES, CnnPolicy, MAPPropPolicy, MultiInputPolicy
from sb3_mapprop.common.traces import EligibilityTraces
from sb3_mapprop.common.utils import (
    WindowedExplainedVariance,
    check_integer,
    check_positive_list,
    check_real,
    non_finite_values,
)
from sb3_mapprop.common.vec_env import wrap_env

SelfBaseMAPProp = TypeVar("SelfBaseMAPProp", bound="BaseMAPProp")

# env steps between two of SB3's log tables when learn's log_interval is not given (as train.py's)
LOG_EVERY = 2000
# a base learning rate below this warns: A2C's 7e-4 leaves the upper layers at ~1e-7 per step
LOW_BASE_RATE = 1e-3
# A2C/PPO arguments without a meaning here, and why
UNSUPPORTED = {
    "ent_coef": "exploration comes from the stochastic units (their variances and the softmax temperature)",
    "vf_coef": "actor and critic are separate networks with their own learning rates (critic_lr_scales)",
    "max_grad_norm": "there are no backpropagated gradients to clip; the local updates are checked for finiteness",
    "use_sde": "exploration comes from the stochastic units, not from state-dependent noise",
    "sde_sample_freq": "exploration comes from the stochastic units, not from state-dependent noise",
    "use_rms_prop": "the local updates are applied by Adam (policy_kwargs optimizer_class to change it)",
    "rms_prop_eps": "the local updates are applied by Adam (policy_kwargs optimizer_kwargs to change it)",
    "clip_range": "MAPProp is not PPO: no clipped surrogate objective",
    "clip_range_vf": "MAPProp is not PPO: no clipped value objective",
    "target_kl": "MAPProp is not PPO: no KL early stopping",
    "rollout_buffer_class": "MAPProp's rollout buffer also stores the sampled hidden values, the settling's start",
    "rollout_buffer_kwargs": "MAPProp's rollout buffer also stores the sampled hidden values, the settling's start",
    "normalize_advantage": "the batched mode (mode='gae') was removed: MAPProp learns online, per env step",
    "n_epochs": "the batched mode (mode='gae') was removed: MAPProp learns online, per env step",
    "batch_size": "the batched mode (mode='gae') was removed: MAPProp learns online, per env step",
}


def check_env_output(obs: VecEnvObs, rewards: np.ndarray) -> None:
    """Refuse non-finite observations or rewards before anything is stored or learned from them."""
    if isinstance(obs, np.ndarray) and obs.dtype.kind == "f" and rewards.dtype.kind == "f" and all_finite(obs, rewards):
        return  # the per-step case: one compiled check of both arrays
    arrays = [rewards, *(obs.values() if isinstance(obs, dict) else obs if isinstance(obs, tuple) else [obs])]
    for array in arrays:
        bad = non_finite_values(array)
        if bad is not None:
            _refuse_env_output("rewards" if array is rewards else "observations", bad)


def _refuse_env_output(what: str, bad: list[float]) -> None:
    raise ValueError(
        f"the environment returned non-finite {what} ({bad}...): the env is the cause, nothing was learned from them "
        "(check its dynamics, or wrap it, e.g. in VecCheckNan to find the step)"
    )


def check_terminal_observation(terminal: Any, env_index: int) -> None:
    """Refuse a non-finite final observation of a truncated episode before it is bootstrapped from."""
    for array in terminal.values() if isinstance(terminal, dict) else [terminal]:
        bad = non_finite_values(array)
        if bad is not None:
            _refuse_env_output(f"observations (the terminal_observation of env {env_index})", bad)


# inputs beyond this magnitude make a refused update the inputs' fault, not the learning rate's
OUT_OF_SCALE = 1e6


def explain_refusal(error: NonFiniteUpdateError, obs: VecEnvObs, rewards: np.ndarray) -> NonFiniteUpdateError:
    """A refused update whose observations or rewards are far out of scale: an error that says so (normalise
    them) instead of blaming the learning rate; ``error`` itself otherwise."""
    arrays = list(obs.values()) if isinstance(obs, dict) else [obs]
    largest = {
        "observations": max(float(np.abs(np.asarray(a, dtype=np.float64)).max(initial=0.0)) for a in arrays),
        "rewards": float(np.abs(np.asarray(rewards, dtype=np.float64)).max(initial=0.0)),
    }
    far = {what: value for what, value in largest.items() if value > OUT_OF_SCALE}
    if not far:
        return error
    found = ", ".join(f"{what} up to {value:.3g}" for what, value in far.items())
    return NonFiniteUpdateError(
        f"refused an update: the inputs are out of scale ({found}, beyond {OUT_OF_SCALE:g}), so the networks' values "
        "overflow whatever the learning rate; normalise them (SB3's VecNormalize, as the RL Zoo's normalize: true) "
        f"or rescale the env (weights and optimizer state unchanged). The refusal: {error}"
    )


def _equal_lists(a: list[Any], b: list[Any]) -> bool:
    """``a == b`` for lists of per-layer scales, False where an element is an array (whose ``==`` has no truth value)."""
    try:
        return bool(a == b)
    except ValueError:
        return False


class BaseMAPProp(OnPolicyAlgorithm):
    """
    The base of the MAP-propagation algorithms (:class:`~sb3_mapprop.MAPProp`, :class:`~sb3_mapprop.AsyncMAPProp`).
    Their parameters are documented on those classes.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MAPPropPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: MAPPropPolicy  # type: ignore[assignment]  # SB3 types OnPolicyAlgorithm.policy as an ActorCriticPolicy
    rollout_buffer: MAPPropRolloutBuffer
    # the attributes of this run that are rebuilt, not saved
    _run_attributes: ClassVar[tuple[str, ...]] = ("_explained_variance", "_rates_key", "_group_scales", "_train_log")

    def __init__(
        self,
        policy: str | type[MAPPropPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule,
        n_steps: int,
        gamma: float,
        gae_lambda: float,
        n_settle_steps: int,
        actor_settle_lr: Sequence[float] | None,
        critic_settle_lr: Sequence[float] | None,
        actor_variances: Sequence[float] | None,
        critic_variances: Sequence[float] | None,
        temperature: float,
        actor_lr_scales: Sequence[float] | None,
        critic_lr_scales: Sequence[float] | None,
        actor_lr_scales_end: Sequence[float] | None,
        critic_lr_scales_end: Sequence[float] | None,
        lr_anneal_steps: int,
        stats_window_size: int,
        tensorboard_log: str | None,
        policy_kwargs: dict[str, Any] | None,
        verbose: int,
        seed: int | None,
        device: th.device | str,
    ) -> None:
        super().__init__(
            policy,  # type: ignore[arg-type]  # any BasePolicy works; SB3 annotates ActorCriticPolicy
            env,
            learning_rate=learning_rate,
            n_steps=n_steps,
            gamma=gamma,
            gae_lambda=gae_lambda,
            ent_coef=0.0,
            vf_coef=0.0,
            max_grad_norm=float("inf"),
            use_sde=False,
            sde_sample_freq=-1,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            device=device,
            seed=seed,
            _init_setup_model=False,
            supported_action_spaces=SUPPORTED_ACTION_SPACES,
        )
        self.n_settle_steps = n_settle_steps
        self.actor_settle_lr = actor_settle_lr
        self.critic_settle_lr = critic_settle_lr
        self.actor_variances = None if actor_variances is None else list(actor_variances)
        self.critic_variances = None if critic_variances is None else list(critic_variances)
        self.temperature = temperature
        self.actor_lr_scales = None if actor_lr_scales is None else list(actor_lr_scales)
        self.critic_lr_scales = None if critic_lr_scales is None else list(critic_lr_scales)
        self.actor_lr_scales_end = None if actor_lr_scales_end is None else list(actor_lr_scales_end)
        self.critic_lr_scales_end = None if critic_lr_scales_end is None else list(critic_lr_scales_end)
        self.lr_anneal_steps = lr_anneal_steps

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """SB3's wrapping, with a :class:`~sb3_mapprop.common.vec_env.LeanDummyVecEnv` for an env that is not a
        VecEnv (the same steps with cheaper per-step copies; a VecEnv passed in is kept as it is)."""
        return OnPolicyAlgorithm._wrap_env(wrap_env(env, verbose, monitor_wrapper), verbose, monitor_wrapper)

    def _policy_kwargs(self) -> dict[str, Any]:
        """The policy's arguments: the user's ``policy_kwargs`` and the ones this algorithm sets itself."""
        kwargs = dict(self.policy_kwargs)
        own = dict(actor_variances=self.actor_variances, critic_variances=self.critic_variances, temperature=self.temperature)
        for key in own:
            if key in kwargs:
                raise ValueError(f"pass {key} to {type(self).__name__}, not in policy_kwargs")
        return {**kwargs, **own}

    def _setup_model(self) -> None:
        self._validate_hyperparameters()
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        kwargs = self._policy_kwargs()
        name = type(self).__name__
        if not (isinstance(self.policy_class, type) and issubclass(self.policy_class, MAPPropPolicy)):
            given = getattr(self.policy_class, "__name__", repr(self.policy_class))
            raise ValueError(
                f"{name} needs a MAPPropPolicy (networks of stochastic units, no backprop), got {given}; "
                "a model saved by another algorithm (A2C, PPO, ...) loads with that algorithm's class"
            )
        policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **kwargs)
        if not isinstance(policy, MAPPropPolicy):
            raise ValueError(f"{name} needs a MAPPropPolicy (networks of stochastic units), got {type(policy).__name__}")
        self.policy = policy.to(self.device)
        self._fill_layer_defaults()
        self._validate_layer_lists()
        buffer_class = MAPPropDictRolloutBuffer if isinstance(self.observation_space, spaces.Dict) else MAPPropRolloutBuffer
        self.rollout_buffer = buffer_class(
            self.n_steps,
            self.observation_space,
            self.action_space,
            device=self.device,
            gamma=self.gamma,
            gae_lambda=0.0,  # one-step TD errors: lambda lives in the traces
            n_envs=self.n_envs,
            actor_hidden_dim=sum(self.policy.actor.hidden_sizes),
            critic_hidden_dim=sum(self.policy.critic.hidden_sizes),
        )
        self._explained_variance = WindowedExplainedVariance(
            max(defaults.EXPLAINED_VARIANCE_WINDOW, self.n_steps * self.n_envs)
        )
        self._restore_run_state()

    def _restore_run_state(self) -> None:
        """The traces and the sampler's state: loaded with a saved model (so that learning continues exactly
        as it would have), fresh otherwise."""
        networks = {name: getattr(self.policy, name) for name in NETWORKS}
        loaded: EligibilityTraces | None = getattr(self, "traces", None)
        fresh = EligibilityTraces(networks, self.n_envs)
        if loaded is not None and all(
            z.shape == f.shape for name in NETWORKS for z, f in zip(loaded.weights[name], fresh.weights[name], strict=True)
        ):
            for name in NETWORKS:
                for mine, theirs in zip(
                    fresh.weights[name] + fresh.biases[name], loaded.weights[name] + loaded.biases[name], strict=True
                ):
                    mine.copy_(theirs)
        self.traces = fresh
        sampler_state = getattr(self, "_sampler_state", None)
        if sampler_state is not None:
            self.policy._rng.bit_generator.state = sampler_state

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """SB3's save, with the policy's sampler state, so a loaded model goes on drawing where it stopped.

        :param path: where to save (a path or a file object)
        :param exclude: attributes not to save, besides the default ones
        :param include: attributes to save that would otherwise be excluded
        """
        self._sampler_state = self.policy._rng.bit_generator.state
        super().save(path, exclude=exclude, include=include)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfBaseMAPProp], path: Any, env: GymEnv | None = None, device: th.device | str = "auto", **kwargs: Any
    ) -> SelfBaseMAPProp:
        """SB3's load, also for zips saved by sb3-mapprop 0.1.0 (whose pickles name its flat module layout).

        :param path: the saved zip (a path or a file object)
        :param env: the environment to learn with (SB3's ``env``)
        :param device: torch device
        :param kwargs: SB3's ``load`` arguments (``custom_objects``, ``force_reset``...)
        """
        with legacy_modules():
            model = super().load(path, env=env, device=device, **kwargs)
        last = model._last_obs
        n_last = None if last is None else len(next(iter(last.values())) if isinstance(last, dict) else last)
        if n_last is not None and n_last != model.n_envs:
            raise ValueError(
                f"the saved model's last observation is of {n_last} envs, the env given has n_envs={model.n_envs}: "
                "a run resumes (force_reset=False) only with as many envs; load with force_reset=True to start new episodes"
            )
        return model

    def _validate_hyperparameters(self) -> None:
        """Check (and normalise the types of) every shared scalar hyperparameter; an error names the parameter,
        the value and what is allowed. The per-layer lists are checked once the networks' depth is known."""
        if not callable(self.learning_rate):
            self.learning_rate = check_real("learning_rate", self.learning_rate, low=0.0)
        for name, minimum in (("n_steps", 1), ("n_settle_steps", 0), ("lr_anneal_steps", 0)):
            setattr(self, name, check_integer(name, getattr(self, name), minimum))
        self._stats_window_size = check_integer("stats_window_size", self._stats_window_size, 1)
        self.gamma = check_real("gamma", self.gamma, 0.0, 1.0)
        self.gae_lambda = check_real("gae_lambda", self.gae_lambda, 0.0, 1.0)
        self.temperature = check_real("temperature", self.temperature, low=0.0)
        if self.temperature <= 0:
            raise ValueError(f"temperature must be > 0 (the softmax divides by it), got {self.temperature}")

    def _setup_learn(self, *args: Any, **kwargs: Any) -> tuple[int, BaseCallback]:
        total_timesteps, callback = super()._setup_learn(*args, **kwargs)
        self.traces.follow({name: getattr(self.policy, name) for name in NETWORKS})  # the policy may have been moved
        if self._last_obs is not None:
            check_env_output(self._last_obs, np.zeros(1, dtype=np.float32))  # the first observation, from reset
        return total_timesteps, callback

    def set_random_seed(self, seed: int | None = None) -> None:
        """SB3's seeding (torch, numpy, random, action space, env), plus the policy's own sampler.

        :param seed: the seed; None leaves every generator as it is
        """
        super().set_random_seed(seed)
        if seed is not None and getattr(self, "policy", None) is not None:
            self.policy.reseed(seed)

    def _fill_layer_defaults(self) -> None:
        """Per-layer settings not given follow the networks' depth."""
        self.actor_variances, self.critic_variances = self.policy.actor_variances, self.policy.critic_variances
        for name in NETWORKS:
            if getattr(self, f"{name}_lr_scales") is None:
                n_hidden = len(getattr(self.policy, name).hidden_sizes)
                setattr(self, f"{name}_lr_scales", defaults.lr_scales(n_hidden, critic=name == "critic"))
        rate = self.learning_rate if not callable(self.learning_rate) else self.learning_rate(1.0)
        if 0 < rate < LOW_BASE_RATE:
            warnings.warn(
                f"learning_rate={rate:g} is {type(self).__name__}'s base rate, multiplied per layer by actor_lr_scales "
                f"{self.actor_lr_scales} and critic_lr_scales {self.critic_lr_scales}: the upper layers then move by "
                f"about {rate * min(self.actor_lr_scales or [1.0]):.1e} per step. An A2C-sized rate is too small here; "
                "the default is 1e-2 (or raise the upper layers' scales).",
                stacklevel=3,
            )

    def _validate_layer_lists(self) -> None:
        """The per-layer lists against the networks' depth, kept as validated floats."""
        for name in NETWORKS:
            n = getattr(self.policy, name).n_layers
            for key, length in ((f"{name}_lr_scales", n), (f"{name}_lr_scales_end", n), (f"{name}_settle_lr", n - 1)):
                if getattr(self, key) is not None:
                    setattr(self, key, check_positive_list(key, getattr(self, key), length))

    def settle_step_sizes(self, network: str) -> list[float]:
        """alpha_h of each hidden layer of ``"actor"`` or ``"critic"``: given, or 0.5 * its variance."""
        given = getattr(self, f"{network}_settle_lr")
        if given is not None:
            return [float(a) for a in given]
        return defaults.settle_step_sizes(getattr(self.policy, network).hidden_variances)

    # ------------------------------------------------------------ learning rates
    def _update_current_progress_remaining(self, num_timesteps: int, total_timesteps: int) -> None:
        """As SB3's, held at 0 past ``total_timesteps``: a ``learn`` runs whole rollouts, so its last one can go up
        to ``n_steps - 1`` steps per env past the total, and every one of those steps is an optimizer step,
        where a schedule such as ``lambda p: lr * p`` would give a negative rate (an ascent step)."""
        super()._update_current_progress_remaining(num_timesteps, total_timesteps)
        self._current_progress_remaining = max(0.0, self._current_progress_remaining)

    def _anneal_fraction(self) -> float:
        """How far the per-layer scales are annealed: steps per env over ``lr_anneal_steps`` (every env
        steps once per update, so n envs anneal over as many updates as one)."""
        if self.lr_anneal_steps <= 0:
            return 1.0
        return min(1.0, self.num_timesteps / self.n_envs / self.lr_anneal_steps)

    def layer_learning_rates(self, network: str) -> list[float]:
        """Current rate of each layer: ``learning_rate(progress) * scale``, the scale annealed linearly."""
        base = self.lr_schedule(self._current_progress_remaining)
        start = getattr(self, f"{network}_lr_scales")
        end = getattr(self, f"{network}_lr_scales_end") or start
        frac = self._anneal_fraction()
        return [base * (s + (e - s) * frac) for s, e in zip(start, end, strict=True)]

    def _update_learning_rate(self, optimizers: Any = None) -> None:
        base = self.lr_schedule(self._current_progress_remaining)
        frac = self._anneal_fraction()
        # the scale lists compared as they are against copies, so a list changed in place is seen too
        scales = [self.actor_lr_scales, self.actor_lr_scales_end, self.critic_lr_scales, self.critic_lr_scales_end]
        key = getattr(self, "_rates_key", None)
        same_scales = key is not None and _equal_lists(scales, key[2])
        if same_scales and base == key[0] and frac == key[1]:  # type: ignore[index]
            return  # nothing changed since the last update
        if not 0.0 <= base < math.inf:  # also NaN
            raise ValueError(
                f"the learning_rate schedule gave {base} at progress_remaining {self._current_progress_remaining:.4f}: "
                "a rate must be a finite number >= 0 (a negative one would step uphill)"
            )
        groups = self.policy.optimizer.param_groups
        if not same_scales:
            start = {name: getattr(self, f"{name}_lr_scales") for name in NETWORKS}
            end = {name: getattr(self, f"{name}_lr_scales_end") or start[name] for name in NETWORKS}
            self._group_scales = (
                [float(start[g["network"]][g["layer"]]) for g in groups],
                [float(end[g["network"]][g["layer"]]) for g in groups],
            )
        copies = key[2] if same_scales else [None if s is None else [float(v) for v in s] for s in scales]  # type: ignore[index]
        self._rates_key = (base, frac, copies)
        # layer_learning_rates' float64 arithmetic, in Python floats
        for group, first, last in zip(groups, *self._group_scales, strict=True):
            group["lr"] = base * (first + (last - first) * frac)

    def _constant_schedule(self) -> bool:
        schedule = self.lr_schedule
        if isinstance(schedule, FloatSchedule):
            schedule = schedule.value_schedule
        return isinstance(schedule, ConstantSchedule)

    def _rates_fixed(self) -> bool:
        """Whether no learning rate can change before the next rollout: a constant schedule and the
        per-layer scales' annealing over."""
        return self._constant_schedule() and self._anneal_fraction() >= 1.0

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), *self._run_attributes]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    # ---------------------------------------------------------------- rollouts
    def _bootstrap_truncated(self, rewards: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        """As SB3: an episode cut by a time limit gets ``gamma * V(final observation)`` added to its last reward
        (the critic's ``A_bar`` of a forward sample)."""
        for idx, done in enumerate(dones):
            if done and infos[idx].get("terminal_observation") is not None and infos[idx].get("TimeLimit.truncated", False):
                terminal = infos[idx]["terminal_observation"]
                check_terminal_observation(terminal, idx)
                if isinstance(terminal, dict):
                    terminal_obs: VecEnvObs = {key: np.expand_dims(value, 0) for key, value in terminal.items()}
                else:
                    terminal_obs = np.expand_dims(terminal, 0)
                rewards[idx] += self.gamma * self.policy.sample(terminal_obs).values[0]

    # --------------------------------------------------------------------- logs
    def dump_logs(self, iteration: int = 0) -> None:
        """SB3's rollout and time logs, with the statistics of the last updates (``train/``).

        :param iteration: number of rollouts so far
        """
        self._record_train_log()
        super().dump_logs(iteration)

    def _record_train_log(self) -> None:
        for key, value in getattr(self, "_train_log", {}).items():
            self.logger.record(key, value)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/learning_rate", self.lr_schedule(self._current_progress_remaining))

    def learn(
        self: SelfBaseMAPProp,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = None,
        tb_log_name: str = "MAPProp",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfBaseMAPProp:
        if log_interval is None:  # SB3's table about every LOG_EVERY env steps
            log_interval = max(1, round(LOG_EVERY / (self.n_steps * self.n_envs)))
        super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
        self._record_train_log()  # the last update's statistics, also where no dump came after it
        return self
