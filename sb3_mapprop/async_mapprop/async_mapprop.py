"""AsyncMAPProp: asynchronous MAP propagation (Algorithm 3, section 3.3's critic), as an SB3 on-policy algorithm."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop.async_mapprop.policies import AsyncMAPPropPolicy
from sb3_mapprop.async_mapprop.state import AsyncRun
from sb3_mapprop.common.backends import NETWORKS
from sb3_mapprop.common.base_class import UNSUPPORTED, BaseMAPProp, check_env_output, explain_refusal
from sb3_mapprop.common.buffers import MAPPropRolloutBuffer
from sb3_mapprop.common.coagent import (
    SCHEDULES,
    AsyncSettings,
    CategoricalHead,
    GaussianHead,
    async_td_error,
    gaussian_log_prob,
)
from sb3_mapprop.common.errors import NonFiniteUpdateError, refuse_step
from sb3_mapprop.common.policies import CnnPolicy, MAPPropPolicy, MultiInputPolicy
from sb3_mapprop.common.utils import check_real, refuse_unsupported
from sb3_mapprop.mapprop.mapprop import check_mode

# where the traces are discounted: once per env step, or at every unit update
TRACE_DISCOUNTS = ("step", "tick")
ASYNC_UNSUPPORTED = {
    **UNSUPPORTED,
    "critic_rule": "AsyncMAPProp trains the critic by section 3.3's rule (eq. 17 on every tick)",
    "settle_noise": "AsyncMAPProp updates the hidden units by eq. 8 without noise",
    "noise_sample_freq": "AsyncMAPProp's units draw their noise every tick",
}
STATS = ("actor_update_norm", "critic_update_norm", "n_updates", "mean_advantage", "n_deltas")


class AsyncMAPProp(BaseMAPProp):
    """
    Asynchronous MAP propagation (Chung, "An Alternative to Backpropagation in Reinforcement Learning",
    Algorithm 3 with section 3.3's critic).

    The hidden units never stop: per env step, N' (``n_settle_steps``) ticks with the output sampled choose the
    action as a Markov chain (Theorem 2), then N' ticks with it clamped; every tick each hidden layer makes one
    eq. 8 update and accumulates its trace scaled by its values' momentum (eq. 12, 13); TD errors wait in each
    layer's queue until it next updates. Unit values, momenta, traces and queues persist within an episode, per
    env, and are reset at its start. Learning happens as the agent acts (in the rollout); the optimizer steps
    once per env step on the layers that received a TD error (the episode's last TD error reaches every layer
    before the reset). The policy is stateful (``predict(obs, state, episode_start)``).

    :param policy: ``"MlpPolicy"`` or an :class:`~sb3_mapprop.async_mapprop.policies.AsyncMAPPropPolicy` subclass
    :param env: the environment, or its registered id
    :param learning_rate: base learning rate, a float or an SB3 schedule; each layer's rate is this times its scale
    :param n_steps: steps per env per rollout (learning is per step; the rollout sets when callbacks and logs run)
    :param gamma: discount factor
    :param gae_lambda: lambda, the traces' decay at every unit update
    :param n_settle_steps: N', ticks per phase (output sampled, then clamped), >= 1
    :param actor_settle_lr: step size of each actor hidden layer's eq. 8 update, default ``0.5 * variance``
    :param critic_settle_lr: the same for the critic
    :param actor_variances: sigma^2 of each actor layer, output last (ignored by a softmax output)
    :param critic_variances: sigma^2 of each critic layer, output last
    :param temperature: T of the actor's softmax ``softmax(z / T)``
    :param actor_lr_scales: per actor layer, its rate as a multiple of ``learning_rate`` (as MAPProp's)
    :param critic_lr_scales: the same for the critic; None: twice the actor's
    :param actor_lr_scales_end: per-layer scales reached after ``lr_anneal_steps`` env steps; None: constant
    :param critic_lr_scales_end: the same for the critic
    :param lr_anneal_steps: steps per env of the linear annealing
    :param async_beta: beta of eq. 12 (the unit-value momentum), in [0, 1)
    :param async_alpha: alpha of eq. 13 (the trace scale ``1 / (eps + alpha g^2)``)
    :param async_eps: epsilon of eq. 13, > 0
    :param async_schedule: ``"paper"`` (every hidden layer updates once per tick, the appendix's setting) or
        ``"random"`` (each hidden layer updates at a tick with probability ``async_update_prob``, independently
        of the other layers and envs)
    :param async_update_prob: the random schedule's probability per layer and tick
    :param async_trace_discount: where eq. 13's ``gamma`` applies: ``"step"`` (default) discounts the traces
        once per env step and decays them by ``lambda`` at every unit update (``gamma`` is the discount per
        time step of TD(lambda)); ``"tick"`` applies ``gamma * lambda`` at every update, as eq. 13 is printed,
        which discounts the traces by ``gamma^(2 N')`` per env step
    :param stats_window_size: window of the rollout statistics
    :param tensorboard_log: TensorBoard log folder
    :param policy_kwargs: extra policy arguments (``net_arch``, ``activation_fn``, ``optimizer_kwargs``...)
    :param verbose: 0 quiet, 1 info, 2 debug
    :param seed: random seed
    :param device: torch device
    :param _init_setup_model: build the networks at construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": AsyncMAPPropPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: AsyncMAPPropPolicy  # type: ignore[assignment]
    _async_run: AsyncRun
    _run_attributes: ClassVar[tuple[str, ...]] = (*BaseMAPProp._run_attributes, "_async_sums")

    def __init__(
        self,
        policy: str | type[AsyncMAPPropPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-2,
        n_steps: int = 1,
        gamma: float = 0.98,
        gae_lambda: float = 0.95,
        n_settle_steps: int = 20,
        actor_settle_lr: Sequence[float] | None = None,
        critic_settle_lr: Sequence[float] | None = None,
        actor_variances: Sequence[float] | None = None,
        critic_variances: Sequence[float] | None = None,
        temperature: float = 2.0,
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
            check_mode("AsyncMAPProp", unsupported.pop("mode"), "async")
        refuse_unsupported("AsyncMAPProp", unsupported, ASYNC_UNSUPPORTED)
        super().__init__(
            policy, env, learning_rate, n_steps, gamma, gae_lambda, n_settle_steps, actor_settle_lr, critic_settle_lr,
            actor_variances, critic_variances, temperature, actor_lr_scales, critic_lr_scales, actor_lr_scales_end,
            critic_lr_scales_end, lr_anneal_steps, stats_window_size, tensorboard_log, policy_kwargs, verbose, seed, device,
        )  # fmt: skip
        self.async_beta = async_beta
        self.async_alpha = async_alpha
        self.async_eps = async_eps
        self.async_schedule = async_schedule
        self.async_update_prob = async_update_prob
        self.async_trace_discount = async_trace_discount
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        if self.policy_class is MAPPropPolicy:  # a zip saved by 0.1.0 names the synchronous policy
            self.policy_class = AsyncMAPPropPolicy
        if self.__dict__.get("mode", "async") != "async":  # a zip saved by 0.1.0 in another mode
            raise ValueError(f"this model was saved with mode={self.__dict__['mode']!r}: load it with sb3_mapprop.MAPProp")
        super()._setup_model()
        self._async_sums = dict.fromkeys(STATS, 0.0)

    def _validate_hyperparameters(self) -> None:
        """The shared settings, then Algorithm 3's own."""
        super()._validate_hyperparameters()
        if self.n_settle_steps < 1:
            raise ValueError(f"AsyncMAPProp needs n_settle_steps (N', ticks per phase) >= 1, got {self.n_settle_steps}")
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

    def _policy_kwargs(self) -> dict[str, Any]:
        for key in ("async_settings", "async_step_sizes"):
            if key in self.policy_kwargs:
                raise ValueError(f"{key} is set by AsyncMAPProp from its own arguments, not in policy_kwargs")
        return {**super()._policy_kwargs(), "async_settings": self.async_settings(), "async_step_sizes": self.actor_settle_lr}

    def _restore_run_state(self) -> None:
        """The traces, the sampler's state and the units: loaded with a saved model, fresh otherwise."""
        super()._restore_run_state()
        networks = {name: getattr(self.policy, name) for name in NETWORKS}
        run: AsyncRun | None = getattr(self, "_async_run", None)
        if run is None or not run.fits(networks, self.n_envs):
            self._async_run = AsyncRun.zeros(networks, self.n_envs)

    # ---------------------------------------------------------------- rollouts
    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, n_rollout_steps: int
    ) -> bool:
        """The rollout, in which it also learns: per env step the units choose the action, take the last TD error
        and settle on the action (:meth:`_act`), then the env steps (the buffer keeps what SB3's logging and
        callbacks read; it is not learned from again)."""
        assert self._last_obs is not None and self._last_episode_starts is not None, "No previous observation was provided"
        assert isinstance(rollout_buffer, MAPPropRolloutBuffer)
        obs: VecEnvObs = self._last_obs
        episode_starts: np.ndarray = self._last_episode_starts
        self.policy.set_training_mode(True)
        self._update_learning_rate()
        self._reset_started(episode_starts)
        rollout_buffer.reset()
        callback.on_rollout_start()
        space = self.action_space
        bounds = (space.low, space.high) if isinstance(space, spaces.Box) else None
        for _ in range(n_rollout_steps):
            try:
                actions, values, log_probs = self._act(obs)
            except NonFiniteUpdateError as error:  # the update with the last step's reward
                raise explain_refusal(error, obs, self._async_run.reward) from error
            new_obs, rewards, dones, infos = env.step(actions if bounds is None else np.clip(actions, *bounds))
            check_env_output(new_obs, rewards)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            self._bootstrap_truncated(rewards, dones, infos)
            units = self._async_run.units
            rollout_buffer.add_sample(
                obs, actions, rewards, episode_starts, values, log_probs,
                units["actor"].hidden, units["critic"].hidden, units["critic"].output[:, 0],
            )  # fmt: skip
            try:
                self._end_step(rewards, dones)
            except NonFiniteUpdateError as error:
                raise explain_refusal(error, obs, rewards) from error
            obs, episode_starts = new_obs, dones
            self._last_obs, self._last_episode_starts = self.policy.check_obs(new_obs), dones
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _reset_started(self, episode_starts: np.ndarray) -> None:
        """Fresh units and traces where an episode starts: after an episode's end they are already, but SB3 also
        resets the env (``learn`` with ``reset_num_timesteps``, ``load`` with ``force_reset``), cutting an episode."""
        starts = np.asarray(episode_starts, dtype=bool)
        if starts.any():
            self._async_run.reset(starts)
            self.traces.reset(np.flatnonzero(starts))

    def _act(self, obs: VecEnvObs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Algorithm 3's lines 21-36 for actor and critic, every env at once: N' ticks with the outputs sampled;
        the last step's TD error (section 3.3: ``gamma A_bar + R - A_bar'``) pushed into every hidden layer's
        queue and applied to the output layers; N' ticks with the outputs clamped; one optimizer step on the
        layers that took a TD error.

        :return: the actions, the critic's ``A_bar`` and ``log pi_L(A | H^{L-1})`` at the clamped values
        """
        run, backend, settings = self._async_run, self.policy.backend, self.policy.async_settings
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
            self._stats(deltas[due], run.previous_mean[due], (run.reward + self.gamma * mean)[due])
            for name in NETWORKS:
                run.units[name].push(deltas, due)
                backend.async_deliver(name, deltas, due, self.traces, events[name], "output")
        actor_potential = phase("actor", True)
        phase("critic", True)
        run.previous_mean = mean
        self._optimize(events)
        outputs = run.units["actor"].output
        return self.policy.output_actions(outputs), mean, self._log_probs(outputs, actor_potential)

    def _end_step(self, rewards: np.ndarray, dones: np.ndarray) -> None:
        """After the env step: keep the reward for the next TD error; where an episode ended, its last TD
        error (``R - A_bar'``, the final value bootstrapped for a time limit) reaches every layer, then
        the units, traces and queues start from zero (line 18)."""
        run = self._async_run
        run.reward = rewards.astype(np.float32)
        run.pending = ~dones
        if not dones.any():
            return
        backend = self.policy.backend
        backend.zero_gradients()
        events = {name: np.zeros(getattr(self.policy, name).n_layers, dtype=bool) for name in NETWORKS}
        deltas = (run.reward - run.previous_mean).astype(np.float32)
        self._stats(deltas[dones], run.previous_mean[dones], run.reward[dones])
        for name in NETWORKS:
            backend.async_deliver(name, deltas, dones, self.traces, events[name], "all", run.units[name])
        self._optimize(events)
        run.reset(dones)
        self.traces.reset(np.flatnonzero(dones))

    def _log_probs(self, values: np.ndarray, potential: np.ndarray) -> np.ndarray:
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

    def _optimize(self, events: dict[str, np.ndarray]) -> None:
        """One optimizer step on the layers that took a TD error (all of them, but at an episode's first step)."""
        flags = np.concatenate([events[name] for name in NETWORKS])
        if not flags.any():
            return
        squares = self.policy.backend.squared_norms()
        if not np.isfinite(squares).all():
            refuse_step(self.policy, self.traces, int(np.flatnonzero(~np.isfinite(squares))[0]), "update")
        bad = self.policy.step_guard.step_layers(flags)
        if bad >= 0:
            refuse_step(self.policy, self.traces, bad, "weights")
        n_actor = 2 * self.policy.actor.n_layers
        sums = self._async_sums
        sums["actor_update_norm"] += math.sqrt(squares[:n_actor].sum())
        sums["critic_update_norm"] += math.sqrt(squares[n_actor:].sum())
        sums["n_updates"] += 1

    def _stats(self, deltas: np.ndarray, values: np.ndarray, returns: np.ndarray) -> None:
        self._explained_variance.update(values, returns)
        self._async_sums["mean_advantage"] += float(deltas.sum())
        self._async_sums["n_deltas"] += deltas.size

    # ------------------------------------------------------------------- train
    def train(self) -> None:
        """The rollout learned while acting; what is left is its statistics."""
        sums = self._async_sums
        n_updates = int(sums["n_updates"])
        self._n_updates += n_updates
        log = {f"train/{key}": sums[key] / max(n_updates, 1) for key in ("actor_update_norm", "critic_update_norm")}
        log["train/mean_advantage"] = sums["mean_advantage"] / max(sums["n_deltas"], 1)
        log["train/explained_variance"] = self._explained_variance.value
        self._train_log = log
        self._async_sums = dict.fromkeys(STATS, 0.0)
