"""MAPProp: the SB3 glue around :mod:`sb3_mapprop.common.coagent` (collect, settle, local updates, logging)."""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop.common import defaults
from sb3_mapprop.async_mapprop.state import AsyncRun
from sb3_mapprop.common.backends import NETWORKS, KernelBackend, OnlineBatch, OnlineResult, OnlineStepper, PolicySample
from sb3_mapprop.common.compat import legacy_modules
from sb3_mapprop.common.buffers import MAPPropDictRolloutBuffer, MAPPropRolloutBuffer
from sb3_mapprop.common.coagent import (
    SCHEDULES,
    AsyncSettings,
    CategoricalHead,
    GaussianHead,
    async_td_error,
    critic_coefficients,
    gaussian_log_prob,
)
from sb3_mapprop.common.kernel import all_finite
from sb3_mapprop.common.optim import KernelAdam
from sb3_mapprop.common.policies import SUPPORTED_ACTION_SPACES, CnnPolicy, MAPPropPolicy, MultiInputPolicy
from sb3_mapprop.common.traces import EligibilityTraces
from sb3_mapprop.common.vec_env import wrap_env
from sb3_mapprop.common.utils import (
    WindowedExplainedVariance,
    check_integer,
    check_positive_list,
    check_real,
    refuse_unsupported,
)

SelfMAPProp = TypeVar("SelfMAPProp", bound="MAPProp")

MODES = ("online", "gae", "async")
CRITIC_RULES = ("paper", "reference")
# where the asynchronous mode's traces are discounted: once per env step, or at every unit update
TRACE_DISCOUNTS = ("step", "tick")


# GAE-mode settings and their defaults (online mode warns when one is changed)
GAE_ONLY = {"n_epochs": 1, "batch_size": None, "normalize_advantage": False}
# a mean settle residual above this, over RESIDUAL_WINDOW updates, warns once per run
RESIDUAL_WARNING = 0.25
RESIDUAL_WINDOW = 1000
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
}


def _equal_lists(a: list[Any], b: list[Any]) -> bool:
    """``a == b`` for lists of per-layer scales, False where an element is an array (whose ``==`` has no truth value)."""
    try:
        return bool(a == b)
    except ValueError:
        return False


def check_env_output(obs: VecEnvObs, rewards: np.ndarray) -> None:
    """Refuse non-finite observations or rewards before anything is stored or learned from them."""
    if isinstance(obs, np.ndarray) and obs.dtype.kind == "f" and rewards.dtype.kind == "f" and all_finite(obs, rewards):
        return  # the per-step case: one compiled check of both arrays
    arrays = [rewards, *(obs.values() if isinstance(obs, dict) else obs if isinstance(obs, tuple) else [obs])]
    for array in arrays:
        if array.dtype.kind == "f" and not math.isfinite(float(array.sum())) and not np.isfinite(array).all():
            what = "rewards" if array is rewards else "observations"
            raise ValueError(
                f"the environment returned non-finite {what} ({array.ravel()[~np.isfinite(array.ravel())][:3].tolist()}...): "
                "the env is the cause, nothing was learned from them (check its dynamics, or wrap it, e.g. in "
                "VecCheckNan to find the step)"
            )


class UpdateBatch(NamedTuple):
    """
    What one optimizer step learns from (numpy arrays, one row per sample).

    :param actor_signal: the actor's reinforcement: TD error (online) or advantage (gae)
    :param critic_signal: the critic's: TD error (online) or target error ``A* - A_bar`` (gae)
    :param decay: per env, the traces' decay (online); None for a batch update without traces
    """

    observations: VecEnvObs  # as the VecEnv (online) or the rollout buffer (gae) gives them
    actions: np.ndarray
    actor_hidden: np.ndarray
    critic_hidden: np.ndarray
    critic_output: np.ndarray
    values: np.ndarray
    actor_signal: np.ndarray
    critic_signal: np.ndarray
    decay: np.ndarray | None


class NonFiniteUpdateError(FloatingPointError):
    """An update would have made a weight non-finite; it was refused and the weights are unchanged."""


class MAPProp(OnPolicyAlgorithm):
    """
    MAP propagation (Chung, "An Alternative to Backpropagation in Reinforcement Learning").

    Actor and critic are networks of stochastic Gaussian units. No gradient is backpropagated:
    for every stored step the hidden values are settled by MAP gradient ascent with the output
    clamped (eq. 8/9), then every layer applies its own local REINFORCE update (eq. 3/5, 17).

    Two ways to assign credit over time (``mode``):

    * ``"online"`` (default): the paper's Algorithm 2. Per-env eligibility traces for every layer,
      decayed by ``gamma * gae_lambda`` and cleared at episode starts, persist across rollouts; every
      env step makes one optimizer step by ``TD error * trace`` averaged over the envs, inside the
      rollout, as soon as the next observation's forward sample gives the TD error. With one env it
      is exactly the paper's per-step algorithm for any ``n_steps``: the rollout length only sets how
      often callbacks' ``on_rollout_end`` and the log table come (the same weights, bit for bit).
    * ``"gae"``: SB3's GAE advantages over the rollout, ``n_epochs`` passes of (mini)batch updates.
    * ``"async"``: asynchronous MAP propagation (Algorithm 3, section 3.3's critic). The hidden units
      never stop: per env step, N' (``n_settle_steps``) ticks with the output sampled choose the action
      as a Markov chain (Theorem 2), then N' ticks with it clamped; every tick each hidden layer makes
      one eq. 8 update and accumulates its trace scaled by its values' momentum (eq. 12, 13); TD errors
      wait in each layer's queue until it next updates. Unit values, momenta, traces and queues persist
      within an episode, per env, and are reset at its start. Learning happens as the agent acts (in the
      rollout); the optimizer steps once per env step on the layers that received a TD error (the
      episode's last TD error reaches every layer before the reset). The policy is stateful
      (``predict(obs, state, episode_start)``).

    Episodes cut by a time limit are bootstrapped with the critic's value of the final observation,
    as in SB3 (the reference code instead sets the TD error to 0 there).

    :param policy: ``"MlpPolicy"`` or a :class:`MAPPropPolicy` subclass
    :param env: the environment, or its registered id
    :param learning_rate: base learning rate, a float or an SB3 schedule of the remaining progress;
        each layer's rate is this times its scale (``actor_lr_scales``, ``critic_lr_scales``)
    :param n_steps: steps per env per rollout. Online, learning is per step whatever it is, and a longer
        rollout pays SB3's per-rollout cost less often: the default there is 64 (with one
        env about 1.3x the steps per second of one-step rollouts, the same weights). The other modes
        default to 1 (their updates or learning-rate schedule follow the rollouts)
    :param gamma: discount factor
    :param gae_lambda: lambda: the eligibility-trace decay (online) or GAE's lambda (gae)
    :param mode: ``"online"`` (eligibility traces, Algorithm 2) or ``"gae"``
    :param n_settle_steps: N, MAP gradient-ascent steps before each update; 0 is REINFORCE on every unit
    :param actor_settle_lr: step size of each actor hidden layer's settling, default ``0.5 * variance``
    :param critic_settle_lr: the same for the critic
    :param settle_noise: std of noise added at each settling step (stochastic gradient ascent)
    :param actor_variances: sigma^2 of each actor layer, output last (ignored by a softmax output); None:
        0.03 for the first hidden layer, 0.1 for every further layer (the reference's CartPole values)
    :param critic_variances: sigma^2 of each critic layer, output last; None: as for the actor
    :param temperature: T of the actor's softmax ``softmax(z / T)``
    :param noise_sample_freq: draw the actor's sampling noise afresh every this many steps and reuse it in
        between (exploration correlated in time, as gSDE's ``sde_sample_freq``); 1, the paper's, every step.
        Online and gae modes
    :param actor_lr_scales: per actor layer, its rate as a multiple of ``learning_rate``; None: 1 for the
        first layer, 1e-3 for further hidden layers, 1e-4 for the output (Adam's step is about the rate, and
        the upper layers of these networks want far smaller steps: a plain A2C-style ``learning_rate=7e-4``
        leaves them nearly still, hence MAPProp's base rate of 1e-2)
    :param critic_lr_scales: the same for the critic; None: twice the actor's
    :param actor_lr_scales_end: per-layer scales reached after ``lr_anneal_steps`` env steps
        (linear from ``actor_lr_scales``, then constant); None keeps them constant
    :param critic_lr_scales_end: the same for the critic
    :param lr_anneal_steps: steps per env of the linear annealing (the reference's ``end_t``, which counts
        its updates at batch 1): with n envs it ends after ``n * lr_anneal_steps`` env steps
    :param async_beta: beta of eq. 12 (the unit-value momentum), mode ``"async"``
    :param async_alpha: alpha of eq. 13 (the trace scale ``1 / (eps + alpha g^2)``), mode ``"async"``
    :param async_eps: epsilon of eq. 13, mode ``"async"``
    :param async_schedule: ``"paper"`` (every hidden layer updates once per tick, the appendix's setting) or
        ``"random"`` (each hidden layer updates at a tick with probability ``async_update_prob``, independently
        of the other layers and envs), mode ``"async"``
    :param async_update_prob: the random schedule's probability per layer and tick
    :param async_trace_discount: where eq. 13's ``gamma`` applies: ``"step"`` (default) discounts the traces
        once per env step and decays them by ``lambda`` at every unit update (``gamma`` is the discount per
        time step of TD(lambda)); ``"tick"`` applies ``gamma * lambda`` at every update, as eq. 13 is printed,
        which discounts the traces by ``gamma^(2 N')`` per env step (0.45 for the paper's 0.98 and N' = 20)
    :param critic_rule: ``"paper"`` (eq. 17, the gradient times ``A - A_bar``; the default, it learned
        CartPole faster in docs/results.md) or ``"reference"`` (the authors' code: semi-gradient TD on
        the output mean)
    :param normalize_advantage: normalize the advantages of a batch (gae mode)
    :param n_epochs: passes over each rollout (gae mode)
    :param batch_size: minibatch size (gae mode); None uses the whole rollout
    :param stats_window_size: window of the rollout statistics
    :param tensorboard_log: TensorBoard log folder
    :param policy_kwargs: extra policy arguments (``net_arch``, ``activation_fn``, ``optimizer_kwargs``...)
    :param verbose: 0 quiet, 1 info, 2 debug
    :param seed: random seed
    :param device: torch device; the networks are tiny and the fast kernel is CPU-only, so ``"cpu"``
    :param _init_setup_model: build the networks at construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MAPPropPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: MAPPropPolicy  # type: ignore[assignment]  # SB3 types OnPolicyAlgorithm.policy as an ActorCriticPolicy
    rollout_buffer: MAPPropRolloutBuffer
    # the forward sample of the next observation: Algorithm 2 takes the next step with it
    _pending: tuple[VecEnvObs, PolicySample] | None
    # the asynchronous mode's units
    _async_run: AsyncRun | None
    # statistics of the updates made in the rollout since the last train() (online and async modes)
    _online_sums: dict[str, float]
    _async_sums: dict[str, float]

    def __init__(
        self,
        policy: str | type[MAPPropPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-2,
        n_steps: int | None = None,
        gamma: float = 0.98,
        gae_lambda: float = 0.95,
        mode: str = "online",
        n_settle_steps: int = 20,
        actor_settle_lr: Sequence[float] | None = None,
        critic_settle_lr: Sequence[float] | None = None,
        settle_noise: float = 0.0,
        actor_variances: Sequence[float] | None = None,
        critic_variances: Sequence[float] | None = None,
        temperature: float = 2.0,
        noise_sample_freq: int = 1,
        actor_lr_scales: Sequence[float] | None = None,
        critic_lr_scales: Sequence[float] | None = None,
        actor_lr_scales_end: Sequence[float] | None = None,
        critic_lr_scales_end: Sequence[float] | None = None,
        lr_anneal_steps: int = 0,
        async_beta: float = 0.7,
        async_alpha: float = 1e3,
        async_eps: float = 1e-5,
        async_schedule: str = "paper",
        async_update_prob: float = 0.5,
        async_trace_discount: str = "step",
        critic_rule: str = "paper",
        normalize_advantage: bool = False,
        n_epochs: int = 1,
        batch_size: int | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
        **unsupported: Any,
    ) -> None:
        refuse_unsupported("MAPProp", unsupported, UNSUPPORTED)
        if n_steps is None:
            n_steps = defaults.ONLINE_N_STEPS if mode == "online" else 1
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
        self.mode = mode
        self.n_settle_steps = n_settle_steps
        self.actor_settle_lr = actor_settle_lr
        self.critic_settle_lr = critic_settle_lr
        self.settle_noise = settle_noise
        self.actor_variances = None if actor_variances is None else list(actor_variances)
        self.critic_variances = None if critic_variances is None else list(critic_variances)
        self.temperature = temperature
        self.noise_sample_freq = noise_sample_freq
        self.actor_lr_scales = None if actor_lr_scales is None else list(actor_lr_scales)
        self.critic_lr_scales = None if critic_lr_scales is None else list(critic_lr_scales)
        self.actor_lr_scales_end = None if actor_lr_scales_end is None else list(actor_lr_scales_end)
        self.critic_lr_scales_end = None if critic_lr_scales_end is None else list(critic_lr_scales_end)
        self.lr_anneal_steps = lr_anneal_steps
        self.async_beta = async_beta
        self.async_alpha = async_alpha
        self.async_eps = async_eps
        self.async_schedule = async_schedule
        self.async_update_prob = async_update_prob
        self.async_trace_discount = async_trace_discount
        self.critic_rule = critic_rule
        self.normalize_advantage = normalize_advantage
        self.n_epochs = n_epochs
        self.batch_size = batch_size
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """SB3's wrapping, with a :class:`~sb3_mapprop.common.vec_env.LeanDummyVecEnv` for an env that is not a
        VecEnv (the same steps with cheaper per-step copies; a VecEnv passed in is kept as it is)."""
        return OnPolicyAlgorithm._wrap_env(wrap_env(env, verbose, monitor_wrapper), verbose, monitor_wrapper)

    def _setup_model(self) -> None:
        self._validate_hyperparameters()
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        kwargs = dict(self.policy_kwargs)
        for key in ("actor_variances", "critic_variances", "temperature", "noise_sample_freq"):
            if key in kwargs:
                raise ValueError(f"pass {key} to MAPProp, not in policy_kwargs")
        kwargs.update(
            actor_variances=self.actor_variances,
            critic_variances=self.critic_variances,
            temperature=self.temperature,
            noise_sample_freq=self.noise_sample_freq,
        )
        if self.mode == "async":
            for key in ("async_settings", "async_step_sizes"):
                if key in kwargs:
                    raise ValueError(f"{key} is set by MAPProp(mode='async') from its own arguments, not in policy_kwargs")
            kwargs.update(async_settings=self.async_settings(), async_step_sizes=self.actor_settle_lr)
        if not (isinstance(self.policy_class, type) and issubclass(self.policy_class, MAPPropPolicy)):
            name = getattr(self.policy_class, "__name__", repr(self.policy_class))
            raise ValueError(
                f"MAPProp needs a MAPPropPolicy (networks of stochastic units, no backprop), got {name}; "
                "a model saved by another algorithm (A2C, PPO, ...) loads with that algorithm's class"
            )
        policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **kwargs)
        if not isinstance(policy, MAPPropPolicy):
            raise ValueError(
                f"MAPProp needs a MAPPropPolicy (networks of stochastic units, no backprop), got {type(policy).__name__}"
            )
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
            # Online mode needs one-step TD errors; lambda lives in the traces instead.
            gae_lambda=self.gae_lambda if self.mode == "gae" else 0.0,
            n_envs=self.n_envs,
            actor_hidden_dim=sum(self.policy.actor.hidden_sizes),
            critic_hidden_dim=sum(self.policy.critic.hidden_sizes),
        )
        self._explained_variance = WindowedExplainedVariance(
            max(defaults.EXPLAINED_VARIANCE_WINDOW, self.n_steps * self.n_envs)
        )
        self._restore_run_state()
        self._online_sums, self._async_sums = self._new_sums(), self._new_async_sums()
        self._settle_sizes = {name: self.settle_step_sizes(name) for name in NETWORKS}
        self._no_grad: contextlib.AbstractContextManager = th.no_grad()
        self._fusable = False  # set for each learn() call

    def _restore_run_state(self) -> None:
        """Traces, the sampler's state and the pending forward sample: loaded with a saved model (so
        that learning continues exactly as it would have), fresh otherwise."""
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
        run: AsyncRun | None = getattr(self, "_async_run", None)
        if self.mode != "async":
            self._async_run = None
        elif run is None or not run.fits(networks, self.n_envs):
            self._async_run = AsyncRun.zeros(networks, self.n_envs)
        sampler_state = getattr(self, "_sampler_state", None)
        if sampler_state is not None:
            self.policy._rng.bit_generator.state = sampler_state
        pending = getattr(self, "_pending", None)
        # the pending sample is reused for the observation it was drawn for (compared by identity)
        if pending is not None and isinstance(self._last_obs, np.ndarray) and np.array_equal(pending[0], self._last_obs):
            self._pending = (self._last_obs, pending[1])
        else:
            self._pending = None

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """SB3's save, with the policy's sampler state, so a loaded model goes on drawing where it stopped.

        :param path: where to save (a path or a file object)
        :param exclude: attributes not to save, besides the default ones
        :param include: attributes to save that would otherwise be excluded
        """
        self._sampler_state = self.policy._rng.bit_generator.state
        super().save(path, exclude=exclude, include=include)

    def _validate_hyperparameters(self) -> None:
        """Check (and normalise the types of) every scalar hyperparameter; an error names the parameter,
        the value and what is allowed. The per-layer lists are checked once the networks' depth is known."""
        if not callable(self.learning_rate):
            self.learning_rate = check_real("learning_rate", self.learning_rate, low=0.0)
        for name, allowed in (("mode", MODES), ("critic_rule", CRITIC_RULES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name, minimum in (("n_steps", 1), ("n_settle_steps", 0), ("n_epochs", 1), ("lr_anneal_steps", 0)):
            setattr(self, name, check_integer(name, getattr(self, name), minimum))
        if self.batch_size is not None:
            self.batch_size = check_integer("batch_size", self.batch_size, 1)
        self.gamma = check_real("gamma", self.gamma, 0.0, 1.0)
        self.gae_lambda = check_real("gae_lambda", self.gae_lambda, 0.0, 1.0)
        self.settle_noise = check_real("settle_noise", self.settle_noise, low=0.0)
        if self.mode == "async":
            self._validate_async()
        if self.mode in ("online", "async"):
            ignored = [
                f"{name}={getattr(self, name)!r}" for name, default in GAE_ONLY.items() if getattr(self, name) != default
            ]
            if ignored:
                warnings.warn(f"{', '.join(ignored)} only apply to mode='gae'; {self.mode} mode ignores them", stacklevel=4)

    def _validate_async(self) -> None:
        """The asynchronous mode's own settings, and what it cannot take."""
        if self.critic_rule != "paper":
            raise ValueError(
                f"mode='async' trains the critic by section 3.3's rule (eq. 17 on every tick), so critic_rule must be "
                f"'paper', got {self.critic_rule!r}"
            )
        if self.settle_noise != 0:
            raise ValueError(
                "mode='async' updates the hidden units by eq. 8 without noise: settle_noise must be 0, "
                f"got {self.settle_noise}"
            )
        if self.n_settle_steps < 1:
            raise ValueError(f"mode='async' needs n_settle_steps (N', ticks per phase) >= 1, got {self.n_settle_steps}")
        self.async_beta = check_real("async_beta", self.async_beta, 0.0, 1.0)
        if self.async_beta == 1.0:
            raise ValueError("async_beta must be < 1 (with 1 the momentum of eq. 12 never moves)")
        self.async_alpha = check_real("async_alpha", self.async_alpha, low=0.0)
        self.async_eps = check_real("async_eps", self.async_eps, low=0.0)
        if self.async_eps <= 0:
            raise ValueError(f"async_eps must be > 0 (eq. 13 divides by eps + alpha g^2), got {self.async_eps}")
        if self.async_trace_discount not in TRACE_DISCOUNTS:
            raise ValueError(f"async_trace_discount must be one of {TRACE_DISCOUNTS}, got {self.async_trace_discount!r}")
        if self.async_schedule not in SCHEDULES:
            raise ValueError(f"async_schedule must be one of {SCHEDULES}, got {self.async_schedule!r}")
        self.async_update_prob = check_real("async_update_prob", self.async_update_prob, 0.0, 1.0)
        if self.async_update_prob <= 0:
            raise ValueError(f"async_update_prob must be in (0, 1], got {self.async_update_prob}")

    def async_settings(self) -> AsyncSettings:
        """Algorithm 3's constants from this model's arguments."""
        return AsyncSettings(
            n_ticks=self.n_settle_steps,
            beta=self.async_beta,
            alpha=self.async_alpha,
            eps=self.async_eps,
            schedule=self.async_schedule,
            update_prob=self.async_update_prob,
        )

    def _setup_learn(self, *args: Any, **kwargs: Any) -> tuple[int, BaseCallback]:
        total_timesteps, callback = super()._setup_learn(*args, **kwargs)
        self.traces.follow({name: getattr(self.policy, name) for name in NETWORKS})  # the policy may have been moved
        # constant within a learn() call; computed per rollout they cost more than a settle at n_steps 1
        self._settle_sizes = {name: self.settle_step_sizes(name) for name in NETWORKS}
        # the compiled backend's update is numpy only; torch's grad-mode switch costs as much as a sample per step
        kernel_path = isinstance(self.policy.backend, KernelBackend)
        self._no_grad = contextlib.nullcontext() if kernel_path else th.no_grad()
        # the online update and its optimizer step can be one compiled call (:meth:`_fused_step`)
        self._fusable = kernel_path and isinstance(self.policy.optimizer, KernelAdam) and self.settle_noise == 0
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
        """Per-layer settings not given follow the networks' depth (see the class docstring)."""
        self.actor_variances, self.critic_variances = self.policy.actor_variances, self.policy.critic_variances
        for name in NETWORKS:
            if getattr(self, f"{name}_lr_scales") is None:
                n_hidden = len(getattr(self.policy, name).hidden_sizes)
                setattr(self, f"{name}_lr_scales", defaults.lr_scales(n_hidden, critic=name == "critic"))
        rate = self.learning_rate if not callable(self.learning_rate) else self.learning_rate(1.0)
        if 0 < rate < LOW_BASE_RATE:
            warnings.warn(
                f"learning_rate={rate:g} is MAPProp's base rate, multiplied per layer by actor_lr_scales "
                f"{self.actor_lr_scales} and critic_lr_scales {self.critic_lr_scales}: the upper layers then move by "
                f"about {rate * min(self.actor_lr_scales or [1.0]):.1e} per step. An A2C-sized rate is too small here; "
                "MAPProp's default is 1e-2 (or raise the upper layers' scales).",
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

    def _update_current_progress_remaining(self, num_timesteps: int, total_timesteps: int) -> None:
        """As SB3's, held at 0 past ``total_timesteps``: a ``learn`` runs whole rollouts, so its last one can go up
        to ``n_steps - 1`` steps per env past the total, and online every one of those steps is an optimizer step,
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
        # the scale lists compared as they are (list == list runs in C) against copies, so a list changed in
        # place is seen too
        scales = [self.actor_lr_scales, self.actor_lr_scales_end, self.critic_lr_scales, self.critic_lr_scales_end]
        key = getattr(self, "_rates_key", None)
        same_scales = key is not None and _equal_lists(scales, key[2])
        if same_scales and base == key[0] and frac == key[1]:  # type: ignore[index]
            return  # the per-step default: nothing changed since the last update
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
        # layer_learning_rates' float64 arithmetic (Python floats: a dozen of them cost less than numpy's calls)
        for group, first, last in zip(groups, *self._group_scales, strict=True):
            group["lr"] = base * (first + (last - first) * frac)

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "_explained_variance",
            "_rates_key",
            "_group_scales",
            "_train_log",
            "_residual_sums",
            "_async_sums",
            "_online_sums",
            "_settle_sizes",
            "_no_grad",
            "_fusable",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    # ---------------------------------------------------------------- rollouts
    def _sample_for(self, obs: VecEnvObs) -> PolicySample:
        # Algorithm 2 samples H_t once, before the update made with delta_{t-1}: reuse that sample.
        if self._pending is not None and self._pending[0] is obs:
            return self._pending[1]
        return self.policy.sample(obs)

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, n_rollout_steps: int
    ) -> bool:
        assert self._last_obs is not None and self._last_episode_starts is not None, "No previous observation was provided"
        assert isinstance(rollout_buffer, MAPPropRolloutBuffer)
        if self.mode == "async":
            return self._collect_async(env, callback, rollout_buffer, n_rollout_steps)
        obs: VecEnvObs = self._last_obs
        episode_starts: np.ndarray = self._last_episode_starts
        self.policy.set_training_mode(False)
        n_steps = 0
        rollout_buffer.reset()
        callback.on_rollout_start()
        space = self.action_space
        bounds = (space.low, space.high) if isinstance(space, spaces.Box) else None
        # Online, every step is learned from as soon as the next observation's forward sample gives its TD
        # error (Algorithm 2 for any n_steps: the rollout's length only sets when callbacks and logs see it)
        online = self.mode == "online"
        tools = self._update_tools() if online else None
        stepper = self._online_stepper(tools) if tools is not None else None
        try:
            while n_steps < n_rollout_steps:
                sample = self._sample_for(obs)
                actions = sample.actions
                new_obs, rewards, dones, infos = env.step(actions if bounds is None else np.clip(actions, *bounds))
                check_env_output(new_obs, rewards)
                self.num_timesteps += env.num_envs
                callback.update_locals(locals())
                if not callback.on_step():
                    self._add_stepper_stats(stepper)
                    return False
                self._update_info_buffer(infos, dones)
                n_steps += 1
                self._bootstrap_truncated(rewards, dones, infos)
                rollout_buffer.add_sample(
                    obs,
                    actions,
                    rewards,
                    episode_starts,
                    sample.values,
                    sample.log_probs,
                    sample.actor_hidden,
                    sample.critic_hidden,
                    sample.critic_output,
                )
                if tools is not None:
                    # the forward sample at S_{t+1}, drawn before the update with delta_t (and reused to act there)
                    next_sample = self.policy.backend.sample_next(new_obs)
                    self._pending = (new_obs, next_sample)
                    self._online_update(rollout_buffer, obs, sample, next_sample.values, dones, tools, stepper)
                obs, episode_starts = new_obs, dones
                self._last_obs, self._last_episode_starts = self.policy.check_obs(new_obs), dones
        finally:
            # the compiled step set the rates itself (planned): the optimizer's groups are brought up to them
            self._end_planned_rates(stepper)
        if online:
            self._add_stepper_stats(stepper)
            # every step's TD error is in the buffer already (lambda 0: its advantage)
            rollout_buffer.returns_from_td_errors()
        else:
            # the next observation's forward sample bootstraps this rollout
            next_sample = self.policy.sample(obs)
            self._pending = None
            rollout_buffer.compute_returns_and_advantage(last_values=next_sample.values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _bootstrap_truncated(self, rewards: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        """As SB3: an episode cut by a time limit gets ``gamma * V(final observation)`` added to its last reward
        (the critic's ``A_bar`` of a forward sample)."""
        for idx, done in enumerate(dones):
            if done and infos[idx].get("terminal_observation") is not None and infos[idx].get("TimeLimit.truncated", False):
                terminal = infos[idx]["terminal_observation"]
                if isinstance(terminal, dict):
                    terminal_obs: VecEnvObs = {key: np.expand_dims(value, 0) for key, value in terminal.items()}
                else:
                    terminal_obs = np.expand_dims(terminal, 0)
                rewards[idx] += self.gamma * self.policy.sample(terminal_obs).values[0]

    # ------------------------------------------------------------ asynchronous
    def _collect_async(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: MAPPropRolloutBuffer, n_rollout_steps: int
    ) -> bool:
        """The asynchronous mode's rollout, in which it also learns: per env step the units choose the
        action, take the last TD error and settle on the action (:meth:`_async_act`), then the env steps
        (the buffer keeps what SB3's logging and callbacks read; it is not learned from again)."""
        assert self._last_obs is not None and self._last_episode_starts is not None
        obs: VecEnvObs = self._last_obs
        episode_starts: np.ndarray = self._last_episode_starts
        self.policy.set_training_mode(True)
        self._update_learning_rate()
        rollout_buffer.reset()
        callback.on_rollout_start()
        space = self.action_space
        bounds = (space.low, space.high) if isinstance(space, spaces.Box) else None
        for _ in range(n_rollout_steps):
            actions, values, log_probs = self._async_act(obs)
            new_obs, rewards, dones, infos = env.step(actions if bounds is None else np.clip(actions, *bounds))
            check_env_output(new_obs, rewards)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            self._bootstrap_truncated(rewards, dones, infos)
            run = self._async_run
            assert run is not None
            rollout_buffer.add_sample(
                obs, actions, rewards, episode_starts, values, log_probs,
                run.units["actor"].hidden, run.units["critic"].hidden, run.units["critic"].output[:, 0],
            )  # fmt: skip
            self._async_end_step(rewards, dones)
            obs, episode_starts = new_obs, dones
            self._last_obs, self._last_episode_starts = self.policy.check_obs(new_obs), dones
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _async_act(self, obs: VecEnvObs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Algorithm 3's lines 21-36 for actor and critic, every env at once: N' ticks with the outputs
        sampled; the last step's TD error (section 3.3: ``gamma A_bar + R - A_bar'``) pushed into every
        hidden layer's queue and applied to the output layers; N' ticks with the outputs clamped; one
        optimizer step on the layers that took a TD error.

        :return: the actions, the critic's ``A_bar`` and ``log pi_L(A | H^{L-1})`` at the clamped values
        """
        run, backend, settings = self._async_run, self.policy.backend, self.policy.async_settings
        assert run is not None and settings is not None
        x = backend.features(obs)
        if self.async_trace_discount == "step":
            decay = self.gae_lambda
            self.traces.scale(self.gamma)
        else:
            decay = self.gamma * self.gae_lambda
        events = {name: np.zeros(getattr(self.policy, name).n_layers, dtype=bool) for name in NETWORKS}
        sizes = {name: self.settle_step_sizes(name) for name in NETWORKS}
        backend.zero_gradients()
        phase = lambda name, clamped: backend.async_phase(  # noqa: E731
            name, x, run.units[name], settings, sizes[name], clamped, decay, self.traces, events[name]
        )
        for name in NETWORKS:
            potential = phase(name, False)
        mean = potential[:, 0].astype(np.float32)  # the critic's, run last
        due = run.pending
        if due.any():
            deltas = async_td_error(run.reward, mean, run.previous_mean, self.gamma).astype(np.float32)
            self._async_stats(deltas[due], run.previous_mean[due], (run.reward + self.gamma * mean)[due])
            for name in NETWORKS:
                run.units[name].push(deltas, due)
                backend.async_deliver(name, deltas, due, self.traces, events[name], "output")
        actor_potential = phase("actor", True)
        phase("critic", True)
        run.previous_mean = mean
        self._async_optimize(events)
        outputs = run.units["actor"].output
        return self.policy.output_actions(outputs), mean, self._async_log_probs(outputs, actor_potential)

    def _async_end_step(self, rewards: np.ndarray, dones: np.ndarray) -> None:
        """After the env step: keep the reward for the next TD error; where an episode ended, its last TD
        error (``R - A_bar'``, the final value bootstrapped for a time limit) reaches every layer, then
        the units, traces and queues start from zero (line 18)."""
        run = self._async_run
        assert run is not None
        run.reward = rewards.astype(np.float32)
        run.pending = ~dones
        if not dones.any():
            return
        backend = self.policy.backend
        backend.zero_gradients()
        events = {name: np.zeros(getattr(self.policy, name).n_layers, dtype=bool) for name in NETWORKS}
        deltas = (run.reward - run.previous_mean).astype(np.float32)
        self._async_stats(deltas[dones], run.previous_mean[dones], run.reward[dones])
        for name in NETWORKS:
            backend.async_deliver(name, deltas, dones, self.traces, events[name], "all", run.units[name])
        self._async_optimize(events)
        run.reset(dones)
        self.traces.reset(np.flatnonzero(dones))

    def _async_log_probs(self, values: np.ndarray, potential: np.ndarray) -> np.ndarray:
        """``log pi_L(A | H^{L-1})`` of the actor's output values at its output potential."""
        head = self.policy.actor.head
        if isinstance(head, GaussianHead):
            return np.asarray(gaussian_log_prob(values, potential, head.variance), dtype=np.float32)  # type: ignore[arg-type]
        if isinstance(head, CategoricalHead):
            logits = potential / head.temperature
            logits = logits - logits.max(-1, keepdims=True)
            logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
            return logp[np.arange(len(values)), values[:, 0].astype(np.int64)].astype(np.float32)
        return np.full(len(values), np.nan, dtype=np.float32)  # not computed for multi-unit discrete heads

    def _async_optimize(self, events: dict[str, np.ndarray]) -> None:
        """One optimizer step on the layers that took a TD error (all of them, but at an episode's first step)."""
        flags = np.concatenate([events[name] for name in NETWORKS])
        if not flags.any():
            return
        backend, optimizer, guard = self.policy.backend, self.policy.optimizer, self.policy.step_guard
        squares = backend.squared_norms()
        if not np.isfinite(squares).all():
            self._refuse(int(np.flatnonzero(~np.isfinite(squares))[0]), "update")
        if flags.all():
            unhooked = isinstance(optimizer, KernelAdam) and not optimizer.has_step_hooks()
            bad = guard.step(optimizer.step_unhooked if isinstance(optimizer, KernelAdam) and unhooked else optimizer.step)
        else:
            # only the layers that took a TD error step (Adam's moments of the others stay): torch's step skips
            # parameters without a gradient
            groups = optimizer.param_groups
            saved = [(p, p.grad) for group, on in zip(groups, flags, strict=True) if not on for p in group["params"]]
            for p, _ in saved:
                p.grad = None
            try:
                bad = guard.step(optimizer.step)
            finally:
                for p, grad in saved:
                    p.grad = grad
        if bad >= 0:
            self._refuse(bad, "weights")
        n_actor = 2 * self.policy.actor.n_layers
        sums = self._async_sums
        sums["actor_update_norm"] += math.sqrt(squares[:n_actor].sum())
        sums["critic_update_norm"] += math.sqrt(squares[n_actor:].sum())
        sums["n_updates"] += 1

    def _async_stats(self, deltas: np.ndarray, values: np.ndarray, returns: np.ndarray) -> None:
        self._explained_variance.update(values, returns)
        self._async_sums["mean_advantage"] += float(deltas.sum())
        self._async_sums["n_deltas"] += deltas.size

    @staticmethod
    def _new_async_sums() -> dict[str, float]:
        return dict.fromkeys(("actor_update_norm", "critic_update_norm", "n_updates", "mean_advantage", "n_deltas"), 0.0)

    def _train_async(self) -> None:
        """The asynchronous mode learned while acting; what is left is its statistics."""
        sums = self._async_sums
        n_updates = int(sums["n_updates"])
        self._n_updates += n_updates
        log = {f"train/{key}": sums[key] / max(n_updates, 1) for key in ("actor_update_norm", "critic_update_norm")}
        log["train/mean_advantage"] = sums["mean_advantage"] / max(sums["n_deltas"], 1)
        log["train/explained_variance"] = self._explained_variance.value
        self._train_log = log
        self._async_sums = self._new_async_sums()

    # ------------------------------------------------------------------- train
    def _update_batches(self) -> Iterator[UpdateBatch]:
        """What each optimizer step of the GAE mode learns from: ``n_epochs`` passes of minibatches with
        their advantages and the critic's target error (the online mode learns inside the rollout)."""
        buf = self.rollout_buffer
        for _ in range(self.n_epochs):
            for data in buf.get(self.batch_size):
                advantages = data.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                # eq. 16/17 with the lambda-return as the critic's target A*
                yield UpdateBatch(
                    data.observations,
                    data.actions,
                    data.actor_hidden,
                    data.critic_hidden,
                    data.critic_output,
                    data.old_values,
                    advantages,
                    data.returns - data.old_values,
                    None,
                )

    def _update_tools(self) -> tuple[Callable[[], Any], dict[str, list[float]]]:
        """The optimizer's step (torch wraps every step in a profiler record and hook dispatch: skipped
        when unused) and the settle step sizes, for the updates of one train() or rollout."""
        optimizer = self.policy.optimizer
        unhooked = isinstance(optimizer, KernelAdam) and not optimizer.has_step_hooks()
        step = optimizer.step_unhooked if isinstance(optimizer, KernelAdam) and unhooked else optimizer.step
        return step, self._settle_sizes

    def _apply_update(
        self,
        batch: UpdateBatch,
        step: Callable[[], Any],
        step_sizes: dict[str, list[float]],
        sums: dict[str, float],
    ) -> None:
        """One update: settle actor and critic with their outputs clamped, write every layer's local
        gradient (through the traces online), check, step; its statistics are added to ``sums``."""
        fused = self._fused_step(batch, step, step_sizes)
        if fused is None:
            actor_residual, critic_residual, squares = self._write_update(batch, step_sizes)
            listed = squares.tolist()  # a dozen floats: Python's sums beat numpy's per-call cost
            if not math.isfinite(sum(listed)) and not np.isfinite(squares).all():
                self._refuse(int(np.flatnonzero(~np.isfinite(squares))[0]), "update")
            bad = self.policy.step_guard.step(step)
        else:
            (actor_residual, critic_residual, squares), bad = fused
            listed = squares.tolist()
        self._refuse_bad_step(squares, bad)
        n_actor = 2 * self.policy.actor.n_layers
        sums["actor_update_norm"] += math.sqrt(sum(listed[:n_actor]))
        sums["critic_update_norm"] += math.sqrt(sum(listed[n_actor:]))
        sums["settle_residual_actor"] += actor_residual
        sums["settle_residual_critic"] += critic_residual
        signal = batch.actor_signal
        sums["advantage"] += float(signal[0]) if signal.size == 1 else float(signal.sum()) / signal.size
        sums["n_updates"] += 1

    def _fused_step(
        self, batch: UpdateBatch, step: Callable[[], Any], step_sizes: dict[str, list[float]]
    ) -> tuple[OnlineResult, int] | None:
        """The online update and its checked Adam step as one compiled call, where that applies (CPU kernels,
        :class:`KernelAdam` without step hooks, no settle noise); None elsewhere (:meth:`_apply_update`
        then takes them one by one, with the same result)."""
        if batch.decay is None or not self._fusable:
            return None
        backend, optimizer = self.policy.backend, self.policy.optimizer
        assert isinstance(backend, KernelBackend) and isinstance(optimizer, KernelAdam)
        if step != optimizer.step_unhooked:  # a step hook is registered: the optimizer's own step
            return None
        adam_args = optimizer.step_arguments()
        if adam_args is None:
            return None
        x = backend.features(batch.observations)
        online = self._online_batch(batch)
        return backend.online_step(x, online, self.n_settle_steps, step_sizes, self.critic_rule, self.traces, adam_args)

    @staticmethod
    def _online_batch(batch: UpdateBatch) -> OnlineBatch:
        """An online step's :class:`UpdateBatch` as the backend's :class:`OnlineBatch` (one TD error for actor and critic)."""
        assert batch.decay is not None
        return OnlineBatch(
            batch.actions, batch.actor_hidden, batch.critic_hidden, batch.critic_output, batch.values,
            batch.actor_signal, batch.decay,
        )  # fmt: skip

    def _write_update(self, batch: UpdateBatch, step_sizes: dict[str, list[float]]) -> tuple[float, float, np.ndarray]:
        """Settle actor and critic with their outputs clamped and write every layer's local gradient
        (through the traces online); :return: the settle residuals and the gradients' squared norms."""
        backend = self.policy.backend
        x = backend.features(batch.observations)
        if batch.decay is not None:  # online: one backend call (one compiled call on the CPU kernels)
            result = backend.online_update(
                x, self._online_batch(batch), self.n_settle_steps, step_sizes, self.critic_rule, self.traces, self.settle_noise
            )
            return result.actor_residual, result.critic_residual, result.squares
        actor = backend.settle(
            "actor", x, batch.actor_hidden, batch.actions, self.n_settle_steps, step_sizes["actor"], self.settle_noise
        )
        critic = backend.settle(
            "critic", x, batch.critic_hidden, batch.critic_output, self.n_settle_steps, step_sizes["critic"],
            self.settle_noise,
        )  # fmt: skip
        critic_coef = critic_coefficients(self.critic_rule, batch.critic_output, batch.values, critic.output_mean)
        ones = np.ones_like(batch.actor_signal)
        backend.write_gradients("actor", x, actor, ones, batch.actor_signal)
        backend.write_gradients("critic", x, critic, critic_coef.astype(np.float32), batch.critic_signal)
        return actor.residual, critic.residual, backend.squared_norms()

    @staticmethod
    def _new_sums() -> dict[str, float]:
        keys = ("actor_update_norm", "critic_update_norm", "settle_residual_actor", "settle_residual_critic")
        return dict.fromkeys((*keys, "advantage", "n_updates"), 0.0)

    def _online_stepper(self, tools: tuple[Callable[[], Any], dict[str, list[float]]]) -> OnlineStepper | None:
        """The compiled per-step update with this rollout's constant arguments gathered (:class:`OnlineStepper`),
        where the update and its step can be one call (:meth:`_fused_step`'s conditions); else None."""
        optimizer = self.policy.optimizer
        if not self._fusable or tools[0] != getattr(optimizer, "step_unhooked", None):
            return None
        backend = self.policy.backend
        assert isinstance(backend, KernelBackend)
        stepper = backend.online_stepper(self.n_settle_steps, tools[1], self.critic_rule, self.traces)
        if self._rates_fixed():
            self._update_learning_rate()  # once, for the rollout
            stepper.fixed_rates = True
        elif self._constant_schedule() and self.n_steps > 2:
            # planning costs two Python rate updates per rollout (before and after it): shorter rollouts set them
            # per step, as cheaply
            self._plan_rates(stepper)
        return stepper

    def _constant_schedule(self) -> bool:
        schedule = self.lr_schedule
        if isinstance(schedule, FloatSchedule):
            schedule = schedule.value_schedule
        return isinstance(schedule, ConstantSchedule)

    def _rates_fixed(self) -> bool:
        """Whether no learning rate can change before the next rollout: a constant schedule and the
        per-layer scales' annealing over (SB3 itself sets the rates once per rollout, in ``train()``)."""
        return self._constant_schedule() and self._anneal_fraction() >= 1.0

    def _plan_rates(self, stepper: OnlineStepper) -> None:
        """A constant schedule with the per-layer scales still annealing: the compiled step sets every rate from
        the anneal fraction it is passed, the arithmetic of :meth:`_update_learning_rate`, whose Python cost a
        few microseconds per step. The scales are read once, for the rollout (a callback that changes them is
        seen from the next rollout on, as SB3's rates are set once per rollout)."""
        self._update_learning_rate()  # the groups' scales (_group_scales) for these scales
        groups = self.policy.optimizer.param_groups
        first = [scale for group, scale in zip(groups, self._group_scales[0], strict=True) for _ in group["params"]]
        last = [scale for group, scale in zip(groups, self._group_scales[1], strict=True) for _ in group["params"]]
        stepper.plan_rates(self.lr_schedule(self._current_progress_remaining), first, last)

    def _end_planned_rates(self, stepper: OnlineStepper | None) -> None:
        """After a rollout whose compiled steps set the rates (:meth:`_plan_rates`): the optimizer's groups
        brought to the last step's rates (the same values), and its rate array marked as written from outside."""
        if stepper is not None and stepper.planned_rates:
            self._update_learning_rate()
            self.policy.optimizer.rates_written()  # type: ignore[attr-defined]

    def _stepper_adam_args(self, stepper: OnlineStepper) -> tuple | None:
        """The optimizer step's arguments, gathered once per rollout (per step they cost as much as the
        VecEnv's step): afterwards only the rates are refreshed (in place), unless they are fixed for the
        rollout; gathered again if the optimizer's state was replaced (``load_state_dict``). Betas and eps
        are read once per rollout, as the settle step sizes are."""
        optimizer = self.policy.optimizer
        if stepper.adam_args is None or stepper.adam_state is not optimizer.state:
            stepper.adam_args = optimizer.step_arguments()  # type: ignore[attr-defined]
            stepper.adam_state = optimizer.state
        elif not (stepper.fixed_rates or stepper.planned_rates):
            optimizer.refresh_rates()  # type: ignore[attr-defined]
        return stepper.adam_args

    def _add_stepper_stats(self, stepper: OnlineStepper | None) -> None:
        """The statistics a rollout's :class:`OnlineStepper` summed, added to the online updates' sums."""
        if stepper is not None:
            for key, value in zip(self._new_sums(), stepper.stats.tolist(), strict=True):
                self._online_sums[key] += value
            stepper.stats.fill(0.0)

    def _online_update(
        self,
        buf: MAPPropRolloutBuffer,
        obs: VecEnvObs,
        sample: PolicySample,
        next_values: np.ndarray,
        next_dones: np.ndarray,
        tools: tuple[Callable[[], Any], dict[str, list[float]]],
        stepper: OnlineStepper | None = None,
    ) -> None:
        """Algorithm 2's update with the TD error of the step just stored (taken at ``obs`` with ``sample``):
        settle it with its action and critic output clamped, accumulate the traces (decay 0 where an
        episode started), step."""
        t = buf.pos - 1
        # the rates SB3's learn loop would set before a train() after this step
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        planned = stepper is not None and stepper.planned_rates
        if stepper is None or not (stepper.fixed_rates or planned):
            self._update_learning_rate()
        adam_args = self._stepper_adam_args(stepper) if stepper is not None else None
        if adam_args is not None and isinstance(next_values, np.ndarray) and next_values.dtype == np.float32:
            assert stepper is not None
            x = sample.features if sample.features is not None else self.policy.backend.features(obs)
            decay_rate = self.gamma * self.gae_lambda
            frac = self._anneal_fraction() if planned else -1.0
            squares, bad = stepper.step_stored(
                x, sample, buf, t, next_values, next_dones, self.gamma, decay_rate, adam_args, frac
            )
            self._refuse_bad_step(squares, bad)
            return
        if planned:  # this step goes through the optimizer's own step, which reads the groups' rates
            self._update_learning_rate()
        delta = buf.td_error(t, next_values, next_dones)
        decay = (self.gamma * self.gae_lambda * (1.0 - buf.episode_starts[t])).astype(np.float32)
        # the sample itself, not its copy in the buffer (the same values; the buffer's actions are floats)
        batch = UpdateBatch(
            obs, sample.actions, sample.actor_hidden, sample.critic_hidden, sample.critic_output, sample.values,
            delta, delta, decay,
        )  # fmt: skip
        with self._no_grad:
            self._apply_update(batch, *tools, self._online_sums)

    def train(self) -> None:
        """GAE: one update per minibatch and epoch of :meth:`_update_batches`. Online, the rollout
        learned from every step as it was stored; what is left is its statistics (as async).
        No autograd anywhere (gradients are disabled)."""
        if self.mode == "async":
            self._train_async()
            return
        buf = self.rollout_buffer
        if self.mode == "online":
            # one update per stored step; the statistics are folded into the log when it is dumped (or every
            # RESIDUAL_WINDOW updates): per rollout of one step, folding them costs as much as the env step
            self._n_updates += buf.buffer_size
            self._explained_variance.update(buf.values, buf.returns)
            if self._online_sums["n_updates"] >= RESIDUAL_WINDOW:
                self._fold_online_sums()
            return
        self.policy.set_training_mode(True)
        self._update_learning_rate()
        tools = self._update_tools()
        sums = self._new_sums()
        with th.no_grad():
            for batch in self._update_batches():
                self._apply_update(batch, *tools, sums)
        self._n_updates += int(sums["n_updates"])
        self._explained_variance.update(buf.values, buf.returns)
        self._fold_sums(sums)

    def _fold_online_sums(self) -> None:
        """The online updates' statistics since the last fold into the train log."""
        if self._online_sums["n_updates"] > 0:
            sums, self._online_sums = self._online_sums, self._new_sums()
            self._fold_sums(sums)

    def _fold_sums(self, sums: dict[str, float]) -> None:
        """Means of the updates summed in ``sums`` as the train log (recorded when the logs are dumped:
        a logger.record per key and step costs more than a settle)."""
        sums = dict(sums)
        n_updates = int(sums.pop("n_updates"))
        advantages = sums.pop("advantage")
        self._train_log = {f"train/{key}": value / max(n_updates, 1) for key, value in sums.items()}
        self._train_log["train/explained_variance"] = self._explained_variance.value
        self._train_log["train/mean_advantage"] = advantages / max(n_updates, 1)
        self._watch_residual(sums["settle_residual_actor"], sums["settle_residual_critic"], n_updates)

    def _watch_residual(self, actor_sum: float, critic_sum: float, n_updates: int) -> None:
        """Warn once per run when the settling stays far from the MAP point (the residual stays large)."""
        total = getattr(self, "_residual_sums", (0.0, 0.0, 0))
        total = (total[0] + actor_sum, total[1] + critic_sum, total[2] + n_updates)
        if total[2] < RESIDUAL_WINDOW:
            self._residual_sums = total
            return
        self._residual_sums = (0.0, 0.0, 0)
        means = {"actor": total[0] / total[2], "critic": total[1] / total[2]}
        high = {name: value for name, value in means.items() if value > RESIDUAL_WARNING}
        if high and self.n_settle_steps > 0 and not getattr(self, "_residual_warned", False):
            self._residual_warned = True
            found = ", ".join(f"{name} {value:.2f}" for name, value in high.items())
            warnings.warn(
                f"the settle residual (norm of grad_H log Pr(H | S, A) after settling) stayed at {found} over the last "
                f"{total[2]} updates, above {RESIDUAL_WARNING}: the hidden values do not reach the MAP estimate. "
                f"Raise n_settle_steps (now {self.n_settle_steps}) or the settle step sizes (actor_settle_lr / "
                "critic_settle_lr, default 0.5 * variance)",
                stacklevel=2,
            )

    def dump_logs(self, iteration: int = 0) -> None:
        """SB3's rollout and time logs, with the statistics of the last update (``train/``).

        :param iteration: number of rollouts so far
        """
        self._record_train_log()
        super().dump_logs(iteration)

    def _record_train_log(self) -> None:
        if self.mode == "online":
            self._fold_online_sums()
        for key, value in getattr(self, "_train_log", {}).items():
            self.logger.record(key, value)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/learning_rate", self.lr_schedule(self._current_progress_remaining))

    def _refuse_bad_step(self, squares: np.ndarray, bad: int) -> None:
        """Refuse a step its checks rejected: ``bad`` -2 is a non-finite gradient (``squares``, the gradients'
        squared norms, say where), 0 or more the parameter the step would have made non-finite; -1 passes."""
        if bad == -2:
            self._refuse(int(np.flatnonzero(~np.isfinite(squares))[0]), "update")
        elif bad >= 0:
            self._refuse(bad, "weights")

    def _refuse(self, bad: int, what: str) -> None:
        """Refuse a step: its gradients (``what="update"``) or the weights it would give (``"weights"``) are
        not finite. Weights and optimizer state stay as they were; the traces are cleared."""
        group = self.policy.optimizer.param_groups[bad // 2]
        network, layer = group["network"], group["layer"] + 1
        for p in self.policy.parameters():
            if p.grad is not None:
                p.grad.zero_()
        self.traces.reset()
        found = "a non-finite update" if what == "update" else "an update that would make weights non-finite"
        raise NonFiniteUpdateError(
            f"refused {found} of the {network}'s layer {layer} (weights and optimizer state unchanged); "
            f"lower learning_rate or {network}_lr_scales[{layer - 1}], or the settle step sizes "
            f"({network}_settle_lr, default 0.5 * variance), or raise {network}_variances"
        )

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMAPProp], path: Any, env: GymEnv | None = None, device: th.device | str = "auto", **kwargs: Any
    ) -> SelfMAPProp:
        """SB3's load, also for zips saved by sb3-mapprop 0.1.0 (whose pickles name its flat module layout).

        :param path: the saved zip (a path or a file object)
        :param env: the environment to learn with (SB3's ``env``)
        :param device: torch device
        :param kwargs: SB3's ``load`` arguments (``custom_objects``, ``force_reset``...)
        """
        with legacy_modules():
            return super().load(path, env=env, device=device, **kwargs)

    def learn(
        self: SelfMAPProp,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 100,
        tb_log_name: str = "MAPProp",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMAPProp:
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
