"""MAPProp: the SB3 glue around :mod:`sb3_mapprop.coagent` (collect, settle, local updates, logging)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import explained_variance
from stable_baselines3.common.vec_env import VecEnv

from sb3_mapprop import kernel
from sb3_mapprop.buffers import MAPPropRolloutBuffer
from sb3_mapprop.coagent import (
    CoagentNetwork,
    Settled,
    critic_coefficients,
    critic_weight_gradients,
    per_sample_weight_gradients,
    weight_gradients,
)
from sb3_mapprop.policies import SUPPORTED_ACTION_SPACES, MAPPropPolicy, PolicySample, check_positive_list

SelfMAPProp = TypeVar("SelfMAPProp", bound="MAPProp")

MODES = ("online", "gae")
CRITIC_RULES = ("paper", "reference")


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
      stored step, in time order, makes one optimizer step by ``TD error * trace`` averaged over the
      envs. ``n_envs=1, n_steps=1`` is exactly the paper's per-step algorithm.
    * ``"gae"``: SB3's GAE advantages over the rollout, ``n_epochs`` passes of (mini)batch updates.

    Episodes cut by a time limit are bootstrapped with the critic's value of the final observation,
    as in SB3 (the reference code instead sets the TD error to 0 there).

    :param policy: ``"MlpPolicy"`` or a :class:`MAPPropPolicy` subclass
    :param env: the environment, or its registered id
    :param learning_rate: base learning rate, a float or an SB3 schedule of the remaining progress;
        each layer's rate is this times its scale (``actor_lr_scales``, ``critic_lr_scales``)
    :param n_steps: steps per env per rollout
    :param gamma: discount factor
    :param gae_lambda: lambda: the eligibility-trace decay (online) or GAE's lambda (gae)
    :param mode: ``"online"`` (eligibility traces, Algorithm 2) or ``"gae"``
    :param n_settle_steps: N, MAP gradient-ascent steps before each update; 0 is REINFORCE on every unit
    :param actor_settle_lr: step size of each actor hidden layer's settling, default ``0.5 * variance``
    :param critic_settle_lr: the same for the critic
    :param settle_noise: std of noise added at each settling step (stochastic gradient ascent)
    :param actor_variances: sigma^2 of each actor layer, output last (ignored by a softmax output)
    :param critic_variances: sigma^2 of each critic layer, output last
    :param temperature: T of the actor's softmax ``softmax(z / T)``
    :param actor_lr_scales: per actor layer, its rate as a multiple of ``learning_rate``
    :param critic_lr_scales: the same for the critic
    :param actor_lr_scales_end: per-layer scales reached after ``lr_anneal_steps`` env steps
        (linear from ``actor_lr_scales``, then constant); None keeps them constant
    :param critic_lr_scales_end: the same for the critic
    :param lr_anneal_steps: env steps of the linear annealing (the reference's ``end_t``)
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

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MAPPropPolicy}
    policy: MAPPropPolicy
    rollout_buffer: MAPPropRolloutBuffer

    def __init__(
        self,
        policy: str | type[MAPPropPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-2,
        n_steps: int = 1,
        gamma: float = 0.98,
        gae_lambda: float = 0.95,
        mode: str = "online",
        n_settle_steps: int = 20,
        actor_settle_lr: Sequence[float] | None = None,
        critic_settle_lr: Sequence[float] | None = None,
        settle_noise: float = 0.0,
        actor_variances: Sequence[float] = (0.03, 0.1, 0.1),
        critic_variances: Sequence[float] = (0.03, 0.1, 0.1),
        temperature: float = 2.0,
        actor_lr_scales: Sequence[float] = (1.0, 1e-3, 1e-4),
        critic_lr_scales: Sequence[float] = (2.0, 2e-3, 2e-4),
        actor_lr_scales_end: Sequence[float] | None = None,
        critic_lr_scales_end: Sequence[float] | None = None,
        lr_anneal_steps: int = 0,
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
    ) -> None:
        if not callable(learning_rate) and not (np.isfinite(learning_rate) and learning_rate >= 0):
            raise ValueError(f"learning_rate must be a schedule or a float >= 0, got {learning_rate}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if critic_rule not in CRITIC_RULES:
            raise ValueError(f"critic_rule must be one of {CRITIC_RULES}, got {critic_rule!r}")
        if isinstance(n_settle_steps, bool) or int(n_settle_steps) != n_settle_steps or n_settle_steps < 0:
            raise ValueError(f"n_settle_steps must be an integer >= 0, got {n_settle_steps}")
        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if not 0.0 <= gae_lambda <= 1.0:
            raise ValueError(f"gae_lambda must be in [0, 1], got {gae_lambda}")
        if not (np.isfinite(settle_noise) and settle_noise >= 0):
            raise ValueError(f"settle_noise must be >= 0, got {settle_noise}")
        if int(n_epochs) != n_epochs or n_epochs < 1:
            raise ValueError(f"n_epochs must be an integer >= 1, got {n_epochs}")
        if batch_size is not None and (int(batch_size) != batch_size or batch_size < 1):
            raise ValueError(f"batch_size must be None or an integer >= 1, got {batch_size}")
        if int(lr_anneal_steps) != lr_anneal_steps or lr_anneal_steps < 0:
            raise ValueError(f"lr_anneal_steps must be an integer >= 0, got {lr_anneal_steps}")
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            n_steps=int(n_steps),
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
        self.n_settle_steps = int(n_settle_steps)
        self.actor_settle_lr = actor_settle_lr
        self.critic_settle_lr = critic_settle_lr
        self.settle_noise = float(settle_noise)
        self.actor_variances = list(actor_variances)
        self.critic_variances = list(critic_variances)
        self.temperature = temperature
        self.actor_lr_scales = list(actor_lr_scales)
        self.critic_lr_scales = list(critic_lr_scales)
        self.actor_lr_scales_end = None if actor_lr_scales_end is None else list(actor_lr_scales_end)
        self.critic_lr_scales_end = None if critic_lr_scales_end is None else list(critic_lr_scales_end)
        self.lr_anneal_steps = int(lr_anneal_steps)
        self.critic_rule = critic_rule
        self.normalize_advantage = normalize_advantage
        self.n_epochs = int(n_epochs)
        self.batch_size = batch_size
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        kwargs = dict(self.policy_kwargs)
        for key in ("actor_variances", "critic_variances", "temperature"):
            if key in kwargs:
                raise ValueError(f"pass {key} to MAPProp, not in policy_kwargs")
        kwargs.update(
            actor_variances=self.actor_variances, critic_variances=self.critic_variances, temperature=self.temperature
        )
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **kwargs)  # type: ignore[assignment]
        self.policy = self.policy.to(self.device)
        actor, critic = self.policy.actor, self.policy.critic
        self._validate_layer_lists(actor, critic)
        self.rollout_buffer = MAPPropRolloutBuffer(
            self.n_steps,
            self.observation_space,  # type: ignore[arg-type]
            self.action_space,
            device=self.device,
            gamma=self.gamma,
            # Online mode needs one-step TD errors; lambda lives in the traces instead.
            gae_lambda=0.0 if self.mode == "online" else self.gae_lambda,
            n_envs=self.n_envs,
            actor_hidden_dim=sum(actor.hidden_sizes),
            critic_hidden_dim=sum(critic.hidden_sizes),
        )
        for p in self.policy.parameters():
            p.grad = th.zeros_like(p)
        params = self._ordered_params()
        on_cpu = all(p.device.type == "cpu" and p.dtype == th.float32 for p in params)
        # numpy views of the gradients: the kernel writes the local updates straight into them
        self._grads_np = [p.grad.numpy() for p in params] if on_cpu else None  # type: ignore[union-attr]
        self._flat_grads = tuple(g.reshape(-1) for g in self._grads_np) if on_cpu else None
        self._reset_traces()
        self._pending: tuple[np.ndarray, PolicySample] | None = None
        self._ev_window: np.ndarray | None = None

    def set_random_seed(self, seed: int | None = None) -> None:
        """SB3's seeding (torch, numpy, random, action space, env), plus the policy's own sampler.

        :param seed: the seed; None leaves every generator as it is
        """
        super().set_random_seed(seed)
        if seed is not None and getattr(self, "policy", None) is not None:
            self.policy.reseed(seed)

    def _validate_layer_lists(self, actor: CoagentNetwork, critic: CoagentNetwork) -> None:
        for name, net in (("actor", actor), ("critic", critic)):
            n = net.n_layers
            check_positive_list(f"{name}_lr_scales", getattr(self, f"{name}_lr_scales"), n)
            end = getattr(self, f"{name}_lr_scales_end")
            if end is not None:
                check_positive_list(f"{name}_lr_scales_end", end, n)
            settle_lr = getattr(self, f"{name}_settle_lr")
            if settle_lr is not None:
                check_positive_list(f"{name}_settle_lr", settle_lr, n - 1)

    def _ordered_params(self) -> list[th.Tensor]:
        return [p for group in self.policy.optimizer.param_groups for p in group["params"]]

    def _reset_traces(self) -> None:
        """Zero eligibility traces, per env, for every layer of both networks (Algorithm 2, line 7)."""
        self._traces = {
            name: (
                [th.zeros((self.n_envs, *w.shape), device=self.device) for w in net.weights],
                [th.zeros((self.n_envs, *b.shape), device=self.device) for b in net.biases],
            )
            for name, net in (("actor", self.policy.actor), ("critic", self.policy.critic))
        }
        cpu = th.device(self.device).type == "cpu"
        self._trace_views = {
            name: (tuple(z.numpy() for z in zw), tuple(z.numpy() for z in zb)) for name, (zw, zb) in self._traces.items()
        } if cpu else None  # fmt: skip

    def settle_step_sizes(self, network: str) -> list[float]:
        """alpha_h of each hidden layer of ``"actor"`` or ``"critic"``: given, or 0.5 * its variance."""
        given = getattr(self, f"{network}_settle_lr")
        if given is not None:
            return [float(a) for a in given]
        net: CoagentNetwork = getattr(self.policy, network)
        return [0.5 * v for v in net.hidden_variances]

    def layer_learning_rates(self, network: str) -> list[float]:
        """Current rate of each layer: ``learning_rate(progress) * scale``, the scale annealed linearly."""
        base = self.lr_schedule(self._current_progress_remaining)
        start = getattr(self, f"{network}_lr_scales")
        end = getattr(self, f"{network}_lr_scales_end") or start
        frac = min(1.0, self.num_timesteps / self.lr_anneal_steps) if self.lr_anneal_steps > 0 else 1.0
        return [base * (s + (e - s) * frac) for s, e in zip(start, end)]

    def _update_learning_rate(self, optimizers: Any = None) -> None:
        rates = {name: self.layer_learning_rates(name) for name in ("actor", "critic")}
        for group in self.policy.optimizer.param_groups:
            group["lr"] = rates[group["network"]][group["layer"]]
        self.logger.record("train/learning_rate", self.lr_schedule(self._current_progress_remaining))

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_traces", "_trace_views", "_pending", "_grads_np", "_flat_grads", "_ev_window"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    # ---------------------------------------------------------------- rollouts
    def _sample_for(self, obs: np.ndarray) -> PolicySample:
        # Algorithm 2 samples H_t once, before the update made with delta_{t-1}: reuse that sample.
        if self._pending is not None and self._pending[0] is obs:
            return self._pending[1]
        return self.policy.sample(obs)

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, n_rollout_steps: int
    ) -> bool:
        assert self._last_obs is not None, "No previous observation was provided"
        assert isinstance(rollout_buffer, MAPPropRolloutBuffer)
        self.policy.set_training_mode(False)
        n_steps = 0
        rollout_buffer.reset()
        callback.on_rollout_start()
        box = isinstance(self.action_space, spaces.Box)
        while n_steps < n_rollout_steps:
            sample = self._sample_for(self._last_obs)  # type: ignore[arg-type]
            actions = sample.actions
            clipped_actions = np.clip(actions, self.action_space.low, self.action_space.high) if box else actions  # type: ignore[attr-defined]
            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            for idx, done in enumerate(dones):
                if (
                    done
                    and infos[idx].get("terminal_observation") is not None
                    and infos[idx].get("TimeLimit.truncated", False)
                ):
                    terminal_obs = np.expand_dims(infos[idx]["terminal_observation"], 0)
                    rewards[idx] += self.gamma * self.policy.sample(terminal_obs).values[0]
            rollout_buffer.add_sample(
                self._last_obs,  # type: ignore[arg-type]
                actions,
                rewards,
                self._last_episode_starts,  # type: ignore[arg-type]
                sample.values,
                sample.log_probs,
                sample.actor_hidden,
                sample.critic_hidden,
                sample.critic_output,
            )
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones
        # The next observation's forward sample bootstraps this rollout; in online mode it is also
        # the next rollout's first step, taken with the weights the action was chosen under.
        next_sample = self.policy.sample(new_obs)  # type: ignore[arg-type]
        self._pending = (new_obs, next_sample) if self.mode == "online" else None  # type: ignore[assignment]
        rollout_buffer.compute_returns_and_advantage(last_values=th.as_tensor(next_sample.values), dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    # ------------------------------------------------------------------- train
    def train(self) -> None:
        """Settle and apply the local updates; no autograd anywhere (gradients are disabled)."""
        self.policy.set_training_mode(True)
        self._update_learning_rate()
        with th.no_grad():
            stats = self._train_online() if self.mode == "online" else self._train_gae()
        self._n_updates += stats.pop("n_updates")
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/explained_variance", self._explained_variance())
        for key, value in stats.items():
            self.logger.record(f"train/{key}", value)

    def _explained_variance(self, window: int = 1000) -> float:
        """Explained variance of the critic's values over the last ``window`` stored steps (a rollout
        of a single step has no variance to explain); recomputed once a tenth of the window is new."""
        buf = self.rollout_buffer
        n = buf.values.size
        size = max(window, n)
        if self._ev_window is None or self._ev_window.shape[1] != size:
            self._ev_window, self._ev_filled, self._ev_pos, self._ev_fresh = np.zeros((2, size), dtype=np.float32), 0, 0, size
            self._ev_value = float("nan")
        if n == 1:  # the per-step default: skip the fancy indexing
            self._ev_window[0, self._ev_pos] = buf.values.flat[0]
            self._ev_window[1, self._ev_pos] = buf.returns.flat[0]
        else:
            idx = (self._ev_pos + np.arange(n)) % size
            self._ev_window[0, idx] = buf.values.reshape(-1)
            self._ev_window[1, idx] = buf.returns.reshape(-1)
        self._ev_pos = (self._ev_pos + n) % size
        self._ev_filled = min(size, self._ev_filled + n)
        self._ev_fresh += n
        if self._ev_fresh >= size // 10:
            values, returns = self._ev_window[:, : self._ev_filled]
            self._ev_value = float(explained_variance(values, returns))
            self._ev_fresh = 0
        return self._ev_value

    def _apply_update(self, norms_out: dict[str, float]) -> None:
        """Validate the gradients the local rules wrote, then take one optimizer step."""
        if self._flat_grads is not None:
            squares = kernel.squared_norms(self._flat_grads)
        else:
            squares = th.stack(th._foreach_norm([p.grad for p in self._ordered_params()])).cpu().double().numpy() ** 2  # type: ignore[misc]
        if not np.isfinite(squares).all():
            self._refuse(squares)
        self.policy.optimizer.step()
        n_actor = 2 * self.policy.actor.n_layers
        norms_out["actor_update_norm"] += float(np.sqrt(squares[:n_actor].sum()))
        norms_out["critic_update_norm"] += float(np.sqrt(squares[n_actor:].sum()))

    def _refuse(self, squares: np.ndarray) -> None:
        bad = int(np.flatnonzero(~np.isfinite(squares))[0])
        group = self.policy.optimizer.param_groups[bad // 2]
        network, layer = group["network"], group["layer"] + 1
        for p in self._ordered_params():
            p.grad.zero_()  # type: ignore[union-attr]
        self._reset_traces()
        raise NonFiniteUpdateError(
            f"refused a non-finite update of the {network}'s layer {layer} (weights and optimizer state unchanged); "
            f"lower learning_rate or {network}_lr_scales[{layer - 1}], or the settle step sizes "
            f"({network}_settle_lr, default 0.5 * variance), or raise {network}_variances"
        )

    def _settle_numpy(self, k: kernel.KernelNetwork, network: str, x: np.ndarray, h: np.ndarray, out: np.ndarray):
        return k.settle(x, h, out, self.n_settle_steps, self.settle_step_sizes(network), self.settle_noise, self.policy._rng)

    def _train_online(self) -> dict[str, float]:
        buf = self.rollout_buffer
        kernels = self.policy.kernels()
        decay_rate = self.gamma * self.gae_lambda
        stats = {"actor_update_norm": 0.0, "critic_update_norm": 0.0}
        residual_a = residual_c = 0.0
        for t in range(buf.buffer_size):
            decay = (decay_rate * (1.0 - buf.episode_starts[t])).astype(np.float32)
            delta = buf.advantages[t].astype(np.float32)  # one-step TD errors (the buffer's lambda is 0)
            if kernels is not None:
                residual_a_t, residual_c_t = self._online_step_kernel(kernels, t, decay, delta)
            else:
                residual_a_t, residual_c_t = self._online_step_torch(t, decay, delta)
            residual_a += residual_a_t
            residual_c += residual_c_t
            self._apply_update(stats)
        n = buf.buffer_size
        return {
            "actor_update_norm": stats["actor_update_norm"] / n,
            "critic_update_norm": stats["critic_update_norm"] / n,
            "mean_advantage": float(buf.advantages.mean()),
            "settle_residual_actor": residual_a / n,
            "settle_residual_critic": residual_c / n,
            "n_updates": n,
        }

    def _online_step_kernel(self, kernels, t: int, decay: np.ndarray, delta: np.ndarray) -> tuple[float, float]:
        buf = self.rollout_buffer
        actor_k, critic_k = kernels
        x = self.policy.features_numpy(buf.observations[t])
        actions = buf.actions[t]
        h_a = buf.actor_hidden[t].copy()
        _, sig_a, res_a = self._settle_numpy(actor_k, "actor", x, h_a, actions)
        h_c = buf.critic_hidden[t].copy()
        critic_out = buf.critic_output[t]
        pot_c, sig_c, res_c = self._settle_numpy(critic_k, "critic", x, h_c, critic_out)
        coef_c = critic_coefficients(self.critic_rule, critic_out, buf.values[t], pot_c[:, -1]).astype(np.float32)
        ones = np.ones_like(delta)
        n_actor = 2 * len(actor_k.Ws)
        grads = self._grads_np
        for k, name, h, sig, coef, offset in (
            (actor_k, "actor", h_a, sig_a, ones, 0),
            (critic_k, "critic", h_c, sig_c, coef_c, n_actor),
        ):
            zw, zb = self._trace_views[name]  # type: ignore[index]
            n_layers = len(k.Ws)
            kernel.trace_step(
                x, h, k.offs, k.uoffs, sig, coef, decay, delta, zw, zb,
                tuple(grads[offset + 2 * l] for l in range(n_layers)),
                tuple(grads[offset + 2 * l + 1] for l in range(n_layers)),
            )  # fmt: skip
        return float(res_a.mean()), float(res_c.mean())

    def _online_step_torch(self, t: int, decay: np.ndarray, delta: np.ndarray) -> tuple[float, float]:
        buf = self.rollout_buffer
        x = self.policy.features(self.policy.obs_to_tensor(buf.observations[t])[0])
        decay_t = th.as_tensor(decay, device=self.device)
        delta_t = th.as_tensor(delta, device=self.device) / self.n_envs
        residuals = []
        for name in ("actor", "critic"):
            net: CoagentNetwork = getattr(self.policy, name)
            hidden = th.as_tensor(getattr(buf, f"{name}_hidden")[t], device=self.device)
            out_np = buf.actions[t] if name == "actor" else buf.critic_output[t]
            out = th.as_tensor(out_np, device=self.device)
            settled = self._settle_batch(name, x, hidden, out)
            coef = th.ones_like(delta_t)
            if name == "critic":
                values = th.as_tensor(buf.values[t], device=self.device)
                coef = critic_coefficients(self.critic_rule, out, values, settled.output_potential[:, 0])
            signals = [s * coef.reshape(-1, 1) for s in settled.signals]
            zw, zb = self._traces[name]
            per_sample = per_sample_weight_gradients(net.layer_inputs(x, settled.hiddens), signals)
            for layer, (gw, gb) in enumerate(per_sample):
                zw[layer].mul_(decay_t.reshape(-1, 1, 1)).add_(gw)
                zb[layer].mul_(decay_t.reshape(-1, 1)).add_(gb)
                net.weights[layer].grad.copy_(-th.tensordot(delta_t, zw[layer], dims=1))  # type: ignore[union-attr]
                net.biases[layer].grad.copy_(-th.tensordot(delta_t, zb[layer], dims=1))  # type: ignore[union-attr]
            residuals.append(float(settled.residual.mean()))
        return residuals[0], residuals[1]

    def _settle_batch(self, name: str, x: th.Tensor, hidden: th.Tensor, out: th.Tensor) -> Settled:
        """Settle a batch of one network, through the compiled kernel where it applies."""
        net: CoagentNetwork = getattr(self.policy, name)
        kernels = self.policy.kernels()
        if kernels is None:
            hiddens = list(th.split(hidden, net.hidden_sizes, dim=1))
            return net.settle(x, hiddens, out, self.n_settle_steps, self.settle_step_sizes(name), self.settle_noise)
        k = kernels[0] if name == "actor" else kernels[1]
        h = np.ascontiguousarray(hidden.numpy())
        pot, sig, residual = self._settle_numpy(k, name, np.ascontiguousarray(x.numpy()), h, out.numpy())
        split = lambda a, offs: [th.from_numpy(a[:, i:j].copy()) for i, j in zip(offs[:-1], offs[1:])]  # noqa: E731
        return Settled(split(h, k.offs), split(sig, k.uoffs), th.from_numpy(pot[:, k.uoffs[-2]:].copy()), th.from_numpy(residual))

    def _train_gae(self) -> dict[str, float]:
        stats = {"actor_update_norm": 0.0, "critic_update_norm": 0.0}
        residual_a = residual_c = 0.0
        advantages_seen = []
        n_updates = 0
        for _ in range(self.n_epochs):
            for data in self.rollout_buffer.get(self.batch_size):
                x = self.policy.features(data.observations)
                advantages = data.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                advantages_seen.append(float(advantages.mean()))
                targets = data.returns - data.old_values
                for name, hidden, out in (
                    ("actor", data.actor_hidden, data.actions),
                    ("critic", data.critic_hidden, data.critic_output),
                ):
                    net: CoagentNetwork = getattr(self.policy, name)
                    settled = self._settle_batch(name, x, hidden, out)
                    if name == "actor":
                        updates = weight_gradients(net.layer_inputs(x, settled.hiddens), settled.signals, advantages)
                        residual_a += float(settled.residual.mean())
                    else:
                        # eq. 16/17 with the lambda-return as the target A*
                        updates = critic_weight_gradients(net, x, settled, out, data.old_values, targets, self.critic_rule)
                        residual_c += float(settled.residual.mean())
                    for layer, (dw, db) in enumerate(updates):
                        net.weights[layer].grad.copy_(-dw)  # type: ignore[union-attr]
                        net.biases[layer].grad.copy_(-db)  # type: ignore[union-attr]
                self._apply_update(stats)
                n_updates += 1
        return {
            "actor_update_norm": stats["actor_update_norm"] / n_updates,
            "critic_update_norm": stats["critic_update_norm"] / n_updates,
            "mean_advantage": float(np.mean(advantages_seen)),
            "settle_residual_actor": residual_a / n_updates,
            "settle_residual_critic": residual_c / n_updates,
            "n_updates": n_updates,
        }

    def learn(
        self: SelfMAPProp,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 100,
        tb_log_name: str = "MAPProp",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMAPProp:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
