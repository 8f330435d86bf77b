"""MAPProp: MAP propagation with online eligibility traces (Algorithm 2), as an SB3 on-policy algorithm."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop.common import defaults
from sb3_mapprop.common.backends import OnlineSettings, PolicySample, RatePlan
from sb3_mapprop.common.base_class import UNSUPPORTED, BaseMAPProp, check_env_output, explain_refusal
from sb3_mapprop.common.errors import NonFiniteUpdateError
from sb3_mapprop.common.buffers import MAPPropRolloutBuffer
from sb3_mapprop.common.coagent import log_variance_score
from sb3_mapprop.common.policies import MAPPropPolicy
from sb3_mapprop.common.utils import check_integer, check_real, refuse_unsupported

SelfMAPProp = TypeVar("SelfMAPProp", bound="MAPProp")

CRITIC_RULES = ("paper", "reference")
# a mean settle residual above this, over RESIDUAL_WINDOW updates, warns once per run
RESIDUAL_WARNING = 0.25
RESIDUAL_WINDOW = 1000
# where a learned output variance is kept: a floor against collapse (a small output variance makes the top
# hidden layer's settling stiff: its feedback term is divided by it), a ceiling against runaway noise
OUTPUT_VARIANCE_RANGE = (1e-2, 10.0)
# what each update's statistics are, in the order the learners sum them
STATS = (
    "actor_update_norm", "critic_update_norm", "settle_residual_actor", "settle_residual_critic", "advantage", "n_updates"
)  # fmt: skip
REMOVED_MODES = {
    "gae": "the batched mode (mode='gae') was removed in 0.2.0: it learned far worse than the online mode "
    "(docs: the algorithm page's notes); MAPProp learns online, per env step",
    "async": "the asynchronous variant is its own class since 0.2.0: use sb3_mapprop.AsyncMAPProp "
    "(RL Zoo: --algo mapprop_async)",
}


def check_mode(owner: str, mode: object, allowed: str) -> None:
    """The former ``mode`` argument: its one remaining value is accepted with a warning, the others refused."""
    if mode == allowed:
        warnings.warn(f"{owner} has no mode argument since 0.2.0 (it is always {allowed!r}); drop it", DeprecationWarning)
        return
    reason = REMOVED_MODES.get(str(mode), f"mode must be {allowed!r} (or left out), got {mode!r}")
    raise ValueError(reason)


class LearnedVariance(th.nn.Module):
    """The log of a learned output variance, a module so that SB3's parameters (save, load, checkpoints) hold it.

    :param variance: the starting variance (its mean, where one was learned per unit)
    :param n: how many are learned: 1 (shared by the head's units) or one per unit
    """

    def __init__(self, variance: float, n: int = 1) -> None:
        super().__init__()
        self.log_variance = th.nn.Parameter(th.full((n,), float(np.log(variance)), dtype=th.float32))


class MAPProp(BaseMAPProp):
    """
    MAP propagation (Chung, "An Alternative to Backpropagation in Reinforcement Learning").

    Actor and critic are networks of stochastic Gaussian units. No gradient is backpropagated:
    for every step the hidden values are settled by MAP gradient ascent with the output clamped
    (eq. 8/9), then every layer applies its own local REINFORCE update (eq. 3/5, 17).

    Credit over time is the paper's Algorithm 2: per-env eligibility traces for every layer, decayed by
    ``gamma * gae_lambda`` and cleared at episode starts, persist across rollouts; every env step makes one
    optimizer step by ``TD error * trace`` averaged over the envs, inside the rollout, as soon as the next
    observation's forward sample gives the TD error. With one env it is exactly the paper's per-step
    algorithm for any ``n_steps``: the rollout length only sets how often callbacks' ``on_rollout_end``
    and the log table come (the same weights, bit for bit). The asynchronous variant (Algorithm 3) is
    :class:`~sb3_mapprop.AsyncMAPProp`.

    Episodes cut by a time limit are bootstrapped with the critic's value of the final observation,
    as in SB3 (the reference code instead sets the TD error to 0 there).

    :param policy: ``"MlpPolicy"`` or a :class:`~sb3_mapprop.MAPPropPolicy` subclass
    :param env: the environment, or its registered id
    :param learning_rate: base learning rate, a float or an SB3 schedule of the remaining progress;
        each layer's rate is this times its scale (``actor_lr_scales``, ``critic_lr_scales``)
    :param n_steps: steps per env per rollout. Learning is per step whatever it is; a longer rollout pays
        SB3's per-rollout cost (callbacks, logging) less often
    :param gamma: discount factor
    :param gae_lambda: lambda, the eligibility traces' decay
    :param n_settle_steps: N, MAP gradient-ascent steps before each update; 0 is REINFORCE on every unit
    :param actor_settle_lr: step size of each actor hidden layer's settling, default ``0.5 * variance``
    :param critic_settle_lr: the same for the critic
    :param settle_noise: std of noise added at each settling step (stochastic gradient ascent)
    :param actor_variances: sigma^2 of each actor layer, output last (ignored by a softmax output); None:
        0.03 for the first hidden layer, 0.1 for every further layer (the reference's CartPole values)
    :param critic_variances: sigma^2 of each critic layer, output last; None: as for the actor
    :param temperature: T of the actor's softmax ``softmax(z / T)``
    :param noise_sample_freq: draw the actor's sampling noise afresh every this many steps and reuse it in
        between (exploration correlated in time, as gSDE's ``sde_sample_freq``); 1, the paper's, every step
    :param actor_lr_scales: per actor layer, its rate as a multiple of ``learning_rate``; None: 1 for the
        first layer, 1e-3 for further hidden layers, 1e-4 for the output (Adam's step is about the rate, and
        the upper layers of these networks want far smaller steps: a plain A2C-style ``learning_rate=7e-4``
        leaves them nearly still, hence the base rate of 1e-2)
    :param critic_lr_scales: the same for the critic; None: twice the actor's
    :param actor_lr_scales_end: per-layer scales reached after ``lr_anneal_steps`` env steps
        (linear from ``actor_lr_scales``, then constant); None keeps them constant
    :param critic_lr_scales_end: the same for the critic
    :param lr_anneal_steps: steps per env of the linear annealing (the reference's ``end_t``, which counts
        its updates at batch 1): with n envs it ends after ``n * lr_anneal_steps`` env steps
    :param output_variance_lr_scale: learn the Gaussian head's variance (Box actions): its log is updated once
        per rollout by the same local REINFORCE rule with traces as every weight (eq. 3,
        :func:`~sb3_mapprop.common.coagent.log_variance_score`), with Adam at ``learning_rate`` times this scale,
        starting from the last entry of ``actor_variances`` and kept in ``OUTPUT_VARIANCE_RANGE``; 0 (the paper's)
        keeps it fixed
    :param output_variance_per_action: learn one variance per action dimension (as SB3's diagonal Gaussian
        learns a ``log_std`` per dimension) instead of one shared by them; needs ``output_variance_lr_scale > 0``
    :param critic_rule: ``"paper"`` (eq. 17, the gradient times ``A - A_bar``; the default) or
        ``"reference"`` (the authors' code: semi-gradient TD on the output mean)
    :param stats_window_size: window of the rollout statistics
    :param tensorboard_log: TensorBoard log folder
    :param policy_kwargs: extra policy arguments (``net_arch``, ``activation_fn``, ``optimizer_kwargs``...)
    :param verbose: 0 quiet, 1 info, 2 debug
    :param seed: random seed
    :param device: torch device; the networks are tiny and the fast kernel is CPU-only, so ``"cpu"``
    :param _init_setup_model: build the networks at construction
    """

    # the forward sample of the next observation: Algorithm 2 takes the next step with it
    _pending: tuple[VecEnvObs, PolicySample] | None
    _run_attributes: ClassVar[tuple[str, ...]] = (
        *BaseMAPProp._run_attributes, "_online_sums", "_residual_sums", "_online_settings", "_rollout_first_variance",
        "_output_means",
    )  # fmt: skip

    def __init__(
        self,
        policy: str | type[MAPPropPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-2,
        n_steps: int = defaults.ONLINE_N_STEPS,
        gamma: float = 0.98,
        gae_lambda: float = 0.95,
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
        output_variance_lr_scale: float = 0.0,
        output_variance_per_action: bool = False,
        critic_rule: str = "paper",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
        **unsupported: Any,
    ) -> None:
        if "mode" in unsupported:
            check_mode("MAPProp", unsupported.pop("mode"), "online")
        refuse_unsupported("MAPProp", unsupported, UNSUPPORTED)
        super().__init__(
            policy, env, learning_rate, n_steps, gamma, gae_lambda, n_settle_steps, actor_settle_lr, critic_settle_lr,
            actor_variances, critic_variances, temperature, actor_lr_scales, critic_lr_scales, actor_lr_scales_end,
            critic_lr_scales_end, lr_anneal_steps, stats_window_size, tensorboard_log, policy_kwargs, verbose, seed, device,
        )  # fmt: skip
        self.settle_noise = settle_noise
        self.noise_sample_freq = noise_sample_freq
        self.critic_rule = critic_rule
        self.output_variance_lr_scale = output_variance_lr_scale
        self.output_variance_per_action = output_variance_per_action
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        if self.__dict__.get("mode", "online") != "online":  # a zip saved by 0.1.0 in another mode
            mode = self.__dict__["mode"]
            raise ValueError(f"this model was saved with mode={mode!r}: {REMOVED_MODES.get(mode, 'not loadable')}")
        super()._setup_model()
        self._online_sums = dict.fromkeys(STATS, 0.0)
        self._online_settings = self._settings()
        self._setup_output_variance()

    def _setup_output_variance(self) -> None:
        """The learned output variance's parameter, its Adam and its per-env trace (kept with a saved model,
        fresh where the number of envs changed)."""
        if not self.output_variance_lr_scale > 0:
            return
        variance = self.policy.actor.head.variance  # type: ignore[attr-defined]
        n_learned = int(np.prod(self.action_space.shape)) if self.output_variance_per_action else 1  # type: ignore[arg-type]
        self.output_variance = LearnedVariance(float(np.mean(variance)), n_learned)
        self.output_variance_optimizer = th.optim.Adam(self.output_variance.parameters(), lr=self.lr_schedule(1.0))
        trace = getattr(self, "output_variance_trace", None)
        if not (isinstance(trace, np.ndarray) and trace.shape == (self.n_envs, n_learned)):
            self.output_variance_trace = np.zeros((self.n_envs, n_learned))
        n_units = int(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        self._output_means = np.zeros((self.n_steps, self.n_envs, n_units), dtype=np.float32)
        if self._pending is None or not hasattr(self, "_pending_variance"):
            self._pending_variance = variance

    def _first_sample_variance(self, obs: VecEnvObs) -> float | np.ndarray:
        """The variance the rollout's first sample is drawn with: the pending sample's, drawn before the last
        variance step, where it is reused."""
        if self._pending is not None and self._pending[0] is obs:
            return self._pending_variance
        return self.policy.actor.head.variance  # type: ignore[attr-defined]

    def _validate_hyperparameters(self) -> None:
        super()._validate_hyperparameters()
        if self.critic_rule not in CRITIC_RULES:
            raise ValueError(f"critic_rule must be one of {CRITIC_RULES}, got {self.critic_rule!r}")
        self.settle_noise = check_real("settle_noise", self.settle_noise, low=0.0)
        self.noise_sample_freq = check_integer("noise_sample_freq", self.noise_sample_freq, 1)
        self.output_variance_lr_scale = check_real("output_variance_lr_scale", self.output_variance_lr_scale, low=0.0)
        if self.output_variance_lr_scale > 0 and not isinstance(self.action_space, spaces.Box):
            raise ValueError(
                "output_variance_lr_scale > 0 learns a Gaussian head's variance: it needs a Box action space, "
                f"got {self.action_space} (leave it at 0)"
            )
        if not isinstance(self.output_variance_per_action, bool | np.bool_):
            raise TypeError(f"output_variance_per_action must be True or False, got {self.output_variance_per_action!r}")
        self.output_variance_per_action = bool(self.output_variance_per_action)
        if self.output_variance_per_action and not self.output_variance_lr_scale > 0:
            raise ValueError(
                "output_variance_per_action=True learns a variance per action dimension: it needs "
                f"output_variance_lr_scale > 0, got {self.output_variance_lr_scale}"
            )

    def _policy_kwargs(self) -> dict[str, Any]:
        if "noise_sample_freq" in self.policy_kwargs:
            raise ValueError("pass noise_sample_freq to MAPProp, not in policy_kwargs")
        return {**super()._policy_kwargs(), "noise_sample_freq": self.noise_sample_freq}

    def _restore_run_state(self) -> None:
        """The traces, the sampler's state and the pending forward sample: loaded with a saved model, fresh otherwise."""
        super()._restore_run_state()
        pending = getattr(self, "_pending", None)
        # the pending sample is reused for the observation it was drawn for (compared by identity)
        if pending is not None and isinstance(self._last_obs, np.ndarray) and np.array_equal(pending[0], self._last_obs):
            self._pending = (self._last_obs, pending[1])
        else:
            self._pending = None

    def _settings(self) -> OnlineSettings:
        """Algorithm 2's constants, read once per ``learn`` (a callback that changes them is seen from the next one)."""
        sizes = {name: self.settle_step_sizes(name) for name in ("actor", "critic")}
        return OnlineSettings(self.n_settle_steps, sizes, self.critic_rule, self.settle_noise, self.gamma, self.gae_lambda)

    def _setup_learn(self, *args: Any, **kwargs: Any) -> tuple[int, BaseCallback]:
        total_timesteps, callback = super()._setup_learn(*args, **kwargs)
        self._online_settings = self._settings()
        return total_timesteps, callback

    def _rate_plan(self) -> RatePlan:
        """How the rates move in the coming rollout: fixed (a constant schedule, the annealing over), planned (a
        constant schedule, the scales still annealing: each step's rates follow from the anneal fraction), or
        set per step from the schedule."""
        fixed = self._rates_fixed()
        planned = None
        if not fixed and self._constant_schedule() and self.n_steps > 2:
            self._update_learning_rate()  # the groups' scales for these scales
            groups = self.policy.optimizer.param_groups
            first = [scale for group, scale in zip(groups, self._group_scales[0], strict=True) for _ in group["params"]]
            last = [scale for group, scale in zip(groups, self._group_scales[1], strict=True) for _ in group["params"]]
            planned = (self.lr_schedule(self._current_progress_remaining), first, last)
        return RatePlan(self._update_learning_rate, fixed, planned, self._anneal_fraction)

    # ---------------------------------------------------------------- rollouts
    def _sample_for(self, obs: VecEnvObs) -> PolicySample:
        # Algorithm 2 samples H_t once, before the update made with delta_{t-1}: reuse that sample.
        if self._pending is not None and self._pending[0] is obs:
            return self._pending[1]
        return self.policy.sample(obs)

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, n_rollout_steps: int
    ) -> bool:
        """Act and learn: every step is learned from as soon as the next observation's forward sample gives its
        TD error (Algorithm 2 for any ``n_steps``: the rollout's length only sets when callbacks and logs see it)."""
        assert self._last_obs is not None and self._last_episode_starts is not None, "No previous observation was provided"
        assert isinstance(rollout_buffer, MAPPropRolloutBuffer)
        obs: VecEnvObs = self._last_obs
        episode_starts: np.ndarray = self._last_episode_starts
        self.policy.set_training_mode(False)
        rollout_buffer.reset()
        callback.on_rollout_start()
        space = self.action_space
        bounds = (space.low, space.high) if isinstance(space, spaces.Box) else None
        learner = self.policy.backend.online_learner(self._online_settings, self.traces, self._rate_plan())
        if self.output_variance_lr_scale > 0:
            self._rollout_first_variance = self._first_sample_variance(obs)
        try:
            for step in range(n_rollout_steps):
                sample = self._sample_for(obs)
                actions = sample.actions
                if self.output_variance_lr_scale > 0:
                    self._output_means[step] = sample.output_mean  # what the variance's factor needs, with the action
                new_obs, rewards, dones, infos = env.step(actions if bounds is None else np.clip(actions, *bounds))
                check_env_output(new_obs, rewards)
                self.num_timesteps += env.num_envs
                callback.update_locals(locals())
                if not callback.on_step():
                    return False
                self._update_info_buffer(infos, dones)
                self._bootstrap_truncated(rewards, dones, infos)
                rollout_buffer.add_sample(
                    obs, actions, rewards, episode_starts, sample.values, sample.log_probs, sample.actor_hidden,
                    sample.critic_hidden, sample.critic_output,
                )  # fmt: skip
                # the forward sample at S_{t+1}, drawn before the update with delta_t (and reused to act there)
                next_sample = self.policy.backend.sample_next(new_obs)
                self._pending = (new_obs, next_sample)
                # the rates SB3's learn loop would set before a train() after this step
                self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
                try:
                    learner.step(obs, sample, rollout_buffer, next_sample.values, dones)
                except NonFiniteUpdateError as error:
                    raise explain_refusal(error, obs, rewards) from error
                obs, episode_starts = new_obs, dones
                self._last_obs, self._last_episode_starts = self.policy.check_obs(new_obs), dones
        finally:
            for key, value in zip(STATS, learner.end().tolist(), strict=True):
                self._online_sums[key] += value
        rollout_buffer.returns_from_td_errors()  # every step's TD error is in the buffer already
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    # ------------------------------------------------------------------- train
    def train(self) -> None:
        """The rollout learned from every step as it was stored; what is left is its statistics, folded into
        the log when it is dumped (or every ``RESIDUAL_WINDOW`` updates)."""
        buf = self.rollout_buffer
        self._n_updates += buf.buffer_size
        self._explained_variance.update(buf.values, buf.returns)
        if self.output_variance_lr_scale > 0:
            self._learn_output_variance()
        if self._online_sums["n_updates"] >= RESIDUAL_WINDOW:
            self._fold_sums()

    def _learn_output_variance(self) -> None:
        """One Adam step on the head's log variance(s) from the rollout: ``delta_t * z_t`` averaged over steps and
        envs, ``z_t = gamma * lambda * z_{t-1} + score_t`` (cleared at episode starts), as Algorithm 2's traces."""
        buf = self.rollout_buffer
        variance = self.policy.actor.head.variance  # type: ignore[attr-defined]
        drawn_with = np.broadcast_to(variance, (buf.buffer_size, 1, self._output_means.shape[2])).copy()
        drawn_with[0] = self._rollout_first_variance
        actions = buf.actions.reshape(self._output_means.shape)
        scores = log_variance_score(actions, self._output_means, drawn_with, self.output_variance_per_action)
        trace, decay = self.output_variance_trace, self.gamma * self.gae_lambda
        ascent = np.zeros(trace.shape[1])
        for step in range(buf.buffer_size):
            trace = decay * trace * (1.0 - buf.episode_starts[step])[:, None] + scores[step]
            ascent += np.mean(buf.advantages[step][:, None] * trace, axis=0)
        if not np.all(np.isfinite(ascent)):  # the weights' own step guard refuses such an update too: keep the variance
            return
        self.output_variance_trace = trace
        optimizer = self.output_variance_optimizer
        for group in optimizer.param_groups:
            group["lr"] = self.lr_schedule(self._current_progress_remaining) * self.output_variance_lr_scale
        self.output_variance.log_variance.grad = th.as_tensor(-ascent / buf.buffer_size, dtype=th.float32)
        optimizer.step()
        self._pending_variance = variance  # the next rollout's first sample is drawn already
        self._use_output_variance()

    def _use_output_variance(self) -> None:
        """The learned variance, kept in its range, in the head, the kernels and ``actor_variances``."""
        low, high = np.log(OUTPUT_VARIANCE_RANGE)
        log_variance = self.output_variance.log_variance
        with th.no_grad():
            log_variance.clamp_(float(low), float(high))
        learned = th.exp(log_variance).detach().numpy()
        variance: float | np.ndarray = learned.astype(np.float32) if self.output_variance_per_action else float(learned[0])
        self.actor_variances[-1] = float(np.mean(variance))  # type: ignore[index]  # the policy's list too (the mean, per unit)
        self.policy.backend.set_output_variance(variance)

    def set_parameters(
        self, load_path_or_dict: str | dict[str, Any], exact_match: bool = True, device: th.device | str = "auto"
    ) -> None:
        super().set_parameters(load_path_or_dict, exact_match, device)  # type: ignore[arg-type]
        if self.output_variance_lr_scale > 0:
            self._use_output_variance()

    def _fold_sums(self) -> None:
        """Means of the updates summed since the last fold, as the train log."""
        sums, self._online_sums = dict(self._online_sums), dict.fromkeys(STATS, 0.0)
        n_updates = int(sums.pop("n_updates"))
        if n_updates == 0:
            return
        advantages = sums.pop("advantage")
        self._train_log = {f"train/{key}": value / n_updates for key, value in sums.items()}
        self._train_log["train/explained_variance"] = self._explained_variance.value
        self._train_log["train/mean_advantage"] = advantages / n_updates
        if self.output_variance_lr_scale > 0:
            self._train_log["train/output_variance"] = float(np.mean(self.policy.actor.head.variance))  # type: ignore[attr-defined]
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

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        if self.output_variance_lr_scale > 0:
            return [*state_dicts, "output_variance", "output_variance_optimizer"], variables
        return state_dicts, variables

    def _record_train_log(self) -> None:
        self._fold_sums()
        super()._record_train_log()
