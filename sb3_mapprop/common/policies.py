"""The SB3 policy: an actor and a critic coagent network (no autograd is used to train them)."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from sb3_mapprop.common import defaults
from sb3_mapprop.common.backends import Backend, PolicySample, make_backend
from sb3_mapprop.common.coagent import (
    ACTIVATIONS,
    BernoulliHead,
    CategoricalHead,
    CoagentNetwork,
    GaussianHead,
    MultiCategoricalHead,
    OutputHead,
)
from sb3_mapprop.common.optim import KernelAdam, StepGuard
from sb3_mapprop.common.utils import check_integer, check_positive_list, check_real, non_finite_values, refuse_unsupported

SUPPORTED_ACTION_SPACES = (spaces.Discrete, spaces.Box, spaces.MultiDiscrete, spaces.MultiBinary)


# float32 variances below this round to 0 or make the inverse variance overflow
MIN_VARIANCE = 1e-30


def parse_net_arch(
    net_arch: list[int] | dict[str, list[int]] | list[dict[str, list[int]]] | None,
) -> tuple[list[int], list[int]]:
    """
    The hidden sizes of the actor (``pi``) and the critic (``vf``) from any of SB3's ``net_arch`` forms:
    one list for both, ``dict(pi=[...], vf=[...])``, or the legacy ``[dict(pi=..., vf=...)]`` (with SB3's warning).

    :param net_arch: the policy's ``net_arch`` argument (None: the default, [64, 32] for both)
    """
    if net_arch is None:
        return list(defaults.NET_ARCH), list(defaults.NET_ARCH)
    arch: Any = net_arch
    if isinstance(arch, list) and len(arch) > 0 and isinstance(arch[0], dict):
        warnings.warn(
            "As shared layers in the mlp_extractor are removed since SB3 v1.8.0, you should now pass directly a "
            "dictionary and not a list (net_arch=dict(pi=..., vf=...) instead of net_arch=[dict(pi=..., vf=...)])",
            stacklevel=3,
        )
        arch = arch[0]
    if isinstance(arch, dict):
        # as SB3: a missing key is a network without hidden layers
        pi_arch, vf_arch = arch.get("pi", []), arch.get("vf", [])
    else:
        pi_arch = vf_arch = arch
    for name, sizes in (("net_arch pi", pi_arch), ("net_arch vf", vf_arch)):
        if not isinstance(sizes, (list, tuple)) or not all(
            isinstance(h, (int, np.integer)) and not isinstance(h, bool) and h > 0 for h in sizes
        ):
            raise ValueError(f"{name} must list hidden layer widths, each a positive integer, got {sizes}")
    return [int(h) for h in pi_arch], [int(h) for h in vf_arch]


# ActorCriticPolicy arguments without a meaning here, and why (or what to use instead)
UNSUPPORTED_POLICY_ARGUMENTS = {
    "log_std_init": "the Gaussian output's spread is fixed by its variance: the last entry of actor_variances "
    "(exp(2 * log_std_init))",
    "full_std": "gSDE is not supported (exploration comes from the stochastic units)",
    "use_expln": "gSDE is not supported (exploration comes from the stochastic units)",
    "squash_output": "Box actions are clipped to the action space, as A2C does without squashing",
    "ortho_init": "the weights start Glorot-uniform with zero biases, the reference's initialisation",
    "share_features_extractor": "actor and critic share the features extractor, which has no trainable parameters",
}


def make_head(action_space: spaces.Space, temperature: float, output_variance: float) -> OutputHead:
    """The actor's output distribution for an action space."""
    if isinstance(action_space, spaces.Discrete):
        return CategoricalHead(int(action_space.n), temperature)
    if isinstance(action_space, spaces.MultiDiscrete):
        if action_space.nvec.ndim != 1:
            raise ValueError(
                "MultiDiscrete action spaces must have a 1-d nvec (as for SB3's policies), "
                f"got nvec {action_space.nvec.tolist()}"
            )
        return MultiCategoricalHead(action_space.nvec.tolist(), temperature)
    if isinstance(action_space, spaces.MultiBinary):
        return BernoulliHead(int(np.prod(action_space.shape)), temperature)
    if isinstance(action_space, spaces.Box):
        return GaussianHead(int(np.prod(action_space.shape)), output_variance)
    names = ", ".join(s.__name__ for s in SUPPORTED_ACTION_SPACES)
    raise ValueError(f"action space {action_space} is not supported; supported: {names}")


class MAPPropPolicy(BasePolicy):
    """
    Actor and critic as separate networks of stochastic Gaussian units.

    * ``forward``/``predict`` sample: every hidden layer draws ``N(g(H W + b), sigma^2)``.
    * ``predict(deterministic=True)`` propagates the means (no noise in any layer) and takes the
      output's mode (argmax of the softmax, the mean of a Gaussian action).
    * ``predict_values`` is the critic's output mean ``A_bar`` after a sampled forward pass, the
      quantity the TD errors are made of.
    * the log-probabilities returned are ``log pi_L(A | H^{L-1})`` given the sampled hidden layer
      (the marginal ``Pr(A | S)`` is intractable).

    :param observation_space: Observation space
    :param action_space: Action space
    :param lr_schedule: learning rate schedule (the optimizer's initial rate; MAPProp sets per-layer rates)
    :param net_arch: hidden sizes, shared by actor and critic (``[64, 32]``) or ``dict(pi=[...], vf=[...])``
    :param actor_variances: sigma^2 of each actor layer, output last (unused by a softmax or Bernoulli head)
    :param critic_variances: sigma^2 of each critic layer, output last
    :param temperature: T of the softmax / Bernoulli output
    :param activation_fn: hidden mean function, ``"softplus"`` or ``"relu"``
    :param features_extractor_class: turns observations into the input vector (no trainable parameters)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide image observations by 255
    :param optimizer_class: the optimizer that applies the local updates (Adam, with a compiled CPU step)
    :param optimizer_kwargs: its keyword arguments
    :param use_fast_kernel: use the compiled CPU kernel when the networks allow it
    :param noise_sample_freq: draw the actor's sampling noise (every hidden unit's and the output's) afresh every
        this many samples and reuse it in between, so exploration is correlated in time (as gSDE's
        ``sde_sample_freq``); 1, the paper's, draws it every sample
    :param use_sde: not supported, must be False
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        actor_variances: Sequence[float] | None = None,
        critic_variances: Sequence[float] | None = None,
        temperature: float = 2.0,
        activation_fn: str = "softplus",
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = KernelAdam,
        optimizer_kwargs: dict[str, Any] | None = None,
        use_fast_kernel: bool = True,
        noise_sample_freq: int = 1,
        use_sde: bool = False,
        **unsupported: Any,
    ) -> None:
        refuse_unsupported("MAPPropPolicy", unsupported, UNSUPPORTED_POLICY_ARGUMENTS)
        noise_sample_freq = check_integer("noise_sample_freq", noise_sample_freq, 1)
        temperature = check_real("temperature", temperature, low=0.0)
        if use_sde:
            raise ValueError("use_sde is not supported by MAPPropPolicy (exploration comes from its stochastic units)")
        if optimizer_kwargs is None:
            # The reference code's Adam: beta 0.9/0.999, eps 1e-9 (upper layers use rates near 1e-6).
            optimizer_kwargs = {"eps": defaults.ADAM_EPS}
        eps = optimizer_kwargs.get("eps", defaults.ADAM_EPS)
        if issubclass(optimizer_class, KernelAdam) and not (isinstance(eps, (int, float)) and np.isfinite(eps) and eps > 0):
            raise ValueError(f"optimizer_kwargs eps must be a finite number > 0 (Adam divides by sqrt(v) + eps), got {eps!r}")
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=False,
        )
        if not isinstance(action_space, SUPPORTED_ACTION_SPACES):
            make_head(action_space, 1.0, 1.0)  # raises with the list of supported spaces
        pi_arch, vf_arch = parse_net_arch(net_arch)
        if activation_fn not in ACTIVATIONS:
            raise ValueError(f"activation_fn must be one of {ACTIVATIONS}, got {activation_fn!r}")
        if temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        self.net_arch = net_arch
        if actor_variances is None:
            actor_variances = defaults.variances(len(pi_arch))
        if critic_variances is None:
            critic_variances = defaults.variances(len(vf_arch))
        self.actor_variances = check_positive_list("actor_variances", actor_variances, len(pi_arch) + 1, MIN_VARIANCE)
        self.critic_variances = check_positive_list("critic_variances", critic_variances, len(vf_arch) + 1, MIN_VARIANCE)
        self.temperature = float(temperature)
        self.activation_fn = activation_fn
        self.use_fast_kernel = use_fast_kernel
        self.noise_sample_freq = int(noise_sample_freq)

        self.features_extractor = self.make_features_extractor().eval()
        self.features_dim = self.features_extractor.features_dim
        head = make_head(action_space, self.temperature, self.actor_variances[-1])
        self.actor = CoagentNetwork(self.features_dim, pi_arch, head, self.actor_variances[:-1], activation_fn)
        self.critic = CoagentNetwork(
            self.features_dim, vf_arch, GaussianHead(1, self.critic_variances[-1]), self.critic_variances[:-1], activation_fn
        )
        self.optimizer = self.optimizer_class(self.param_groups(lr_schedule(1)), **self.optimizer_kwargs)
        self._backend: Backend | None = None
        self._step_guard: StepGuard | None = None
        # Plain vector observations skip torch entirely on the fast path.
        self._flat_box_obs = (
            isinstance(observation_space, spaces.Box)
            and not is_image_space(observation_space)
            and isinstance(self.features_extractor, FlattenExtractor)
        )
        self._rng = np.random.default_rng(int(th.randint(0, 2**31 - 1, (1,)).item()))

    def reseed(self, seed: int) -> None:
        """Seed the sampler of the compiled path (a numpy generator of the policy's own).

        :param seed: the seed
        """
        self._rng = np.random.default_rng(seed)

    def param_groups(self, lr: float) -> list[dict[str, Any]]:
        """One optimizer group per layer of each network, so that every layer has its own rate."""
        groups = []
        for name, net in (("actor", self.actor), ("critic", self.critic)):
            for layer, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
                groups.append({"params": [w, b], "lr": lr, "network": name, "layer": layer})
        return groups

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                lr_schedule=self._dummy_schedule,  # not needed to load the policy alone
                net_arch=self.net_arch,
                actor_variances=self.actor_variances,
                critic_variances=self.critic_variances,
                temperature=self.temperature,
                activation_fn=self.activation_fn,
                use_fast_kernel=self.use_fast_kernel,
                noise_sample_freq=self.noise_sample_freq,
            )
        )
        return data

    def set_training_mode(self, mode: bool) -> None:
        # Nothing here is trained by gradients, so a features extractor stays in eval mode for good (set at
        # construction): an update then sees the same features the action was sampled from, a BatchNorm
        # extractor works at batch 1, Dropout stays off. The networks have no mode-dependent layers: only the
        # flag is set, without nn.Module.train's recursion or __setattr__ (called every rollout)
        self.__dict__["training"] = mode

    @property
    def backend(self) -> Backend:
        """Where sampling, settling and the local updates run (compiled CPU kernels or torch), chosen
        once for the networks' device and dtype; moving the policy chooses again."""
        if self._backend is None:
            self._backend = make_backend(self)
        return self._backend

    @property
    def step_guard(self) -> StepGuard:
        """Keeps an optimizer step only if every resulting weight is finite (see :class:`StepGuard`)."""
        guard = getattr(self, "_step_guard", None)
        if guard is None:
            guard = self._step_guard = StepGuard(self.optimizer)
        return guard

    def _apply(self, fn: Callable[[th.Tensor], th.Tensor], recurse: bool = True) -> MAPPropPolicy:  # type: ignore[override]
        # .to(), .double(), ... may replace the parameters' storage the backend holds views of
        self._backend = None
        self._step_guard = None
        return super()._apply(fn, recurse)

    def features(self, obs: PyTorchObs) -> th.Tensor:
        """The networks' input ``H^0`` for a preprocessed-to-tensor batch of observations (in the
        networks' dtype, so that a policy moved to float64 takes float32 observations)."""
        x = self.extract_features(obs, self.features_extractor)  # type: ignore[arg-type]
        dtype = self.actor.weights[0].dtype
        return x if x.dtype == dtype else x.to(dtype)

    def features_numpy(self, obs: VecEnvObs) -> np.ndarray:
        """The networks' input ``H^0`` for a batch of raw observations, as float32 numpy."""
        if self._flat_box_obs and isinstance(obs, np.ndarray):
            return np.ascontiguousarray(obs.reshape(obs.shape[0], -1), dtype=np.float32)
        with th.no_grad():
            return self.features_tensor(obs).cpu().numpy().astype(np.float32)

    def features_tensor(self, obs: VecEnvObs) -> th.Tensor:
        """The networks' input ``H^0`` for a batch of raw observations (a VecEnv's, or the rollout
        buffer's, where a Discrete observation is stored as ``(n, 1)``), preprocessed as SB3 does
        (one-hot for discrete spaces, images scaled)."""
        obs = self.check_obs(obs)
        if isinstance(obs, dict):
            tensors: PyTorchObs = {key: th.as_tensor(value, device=self.device) for key, value in obs.items()}
        else:
            tensors = th.as_tensor(obs, device=self.device)
        return self.features(tensors)

    @staticmethod
    def check_obs(obs: VecEnvObs) -> np.ndarray | dict[str, np.ndarray]:
        """Array or dict observations; SB3 has no policy for tuple observations either."""
        if isinstance(obs, tuple):
            raise ValueError("tuple observations are not supported (use a Dict observation space)")
        return obs

    def sample(self, obs: VecEnvObs) -> PolicySample:
        """
        Sample actor and critic for a batch of observations (vectorised env layout), with the
        policy's own generator: what the rollouts store.

        :param obs: observations as the VecEnv returns them
        """
        return self.backend.sample(obs)

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """:return: actions, values (the critic's ``A_bar``) and ``log pi_L(A | H^{L-1})``"""
        x = self.features(obs)
        _, action, a_pot = self.actor.sample(x, deterministic=deterministic)
        _, _, c_pot = self.critic.sample(x)
        return action, c_pot, self.actor.head.log_prob(a_pot, action)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        _, action, _ = self.actor.sample(self.features(observation), deterministic=deterministic)  # type: ignore[arg-type]
        return action

    @staticmethod
    def check_finite_observation(observation: np.ndarray | dict[str, np.ndarray]) -> None:
        """Refuse a non-finite observation before it reaches the networks (its action would be meaningless)."""
        arrays = observation.values() if isinstance(observation, dict) else [observation]
        for array in arrays:
            bad = non_finite_values(array)
            if bad is not None:
                raise ValueError(f"the observation passed to predict is not finite ({bad}...): no action is defined for it")

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``, refusing a non-finite observation.

        :param observation: the observation(s)
        :param state: passed through (the policy is not recurrent)
        :param episode_start: unused
        :param deterministic: propagate the means and take the output's mode instead of sampling
        :return: the action(s) and ``state``
        """
        self.check_finite_observation(observation)
        return super().predict(observation, state, episode_start, deterministic)

    def output_actions(self, values: np.ndarray) -> np.ndarray:
        """The actor output's stored values (``(n, values)`` floats) as actions of the action space."""
        space = self.action_space
        if isinstance(space, spaces.Discrete):
            return values[:, 0].astype(np.int64)
        if isinstance(space, spaces.MultiDiscrete):
            return values.astype(np.int64)
        if isinstance(space, spaces.MultiBinary):
            return values.reshape((-1, *space.shape)).astype(np.int8)  # type: ignore[misc, arg-type]
        return values.reshape((-1, *space.shape))  # type: ignore[misc, arg-type]

    def evaluate_actions(self, obs: PyTorchObs, actions: th.Tensor) -> Any:
        """Not available: ``Pr(A | S)`` marginalises over the stochastic hidden units and has no closed form."""
        raise NotImplementedError(
            "MAPPropPolicy has no evaluate_actions: the action's probability given the state integrates over the "
            "stochastic hidden units (no closed form); forward() returns log pi_L(A | H^{L-1}) at the sampled hidden values"
        )

    def get_distribution(self, obs: PyTorchObs) -> Any:
        """Not available, as :meth:`evaluate_actions`: the policy is a network of stochastic units."""
        raise NotImplementedError(
            "MAPPropPolicy has no action distribution object: actions are sampled through its stochastic hidden "
            "units (use predict, or sample for the hidden values too)"
        )

    def predict_values(self, obs: PyTorchObs) -> th.Tensor:
        """The critic's output mean after a sampled forward pass, shape ``(batch, 1)``."""
        _, _, c_pot = self.critic.sample(self.features(obs))  # type: ignore[arg-type]
        return c_pot


MlpPolicy = MAPPropPolicy


class CnnPolicy(MAPPropPolicy):
    """Refused with the reason: there is no trainable convolutional extractor without backprop."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise ValueError(
            "MAPProp has no CnnPolicy: a convolutional feature extractor is trained by backpropagation, which MAP "
            "propagation replaces. Use 'MlpPolicy' on vector observations (for images: downsample and flatten them, "
            "or feed features from a fixed, pre-trained extractor)"
        )


class MultiInputPolicy(MAPPropPolicy):
    """
    :class:`MAPPropPolicy` for Dict observations: every key flattened (discrete ones one-hot) and
    concatenated by SB3's ``CombinedExtractor``, which has no trainable parameters for vector keys.
    Image keys are refused (SB3 would give them a CNN, which only backprop could train).
    """

    def __init__(
        self, observation_space: spaces.Space, action_space: spaces.Space, lr_schedule: Schedule, **kwargs: Any
    ) -> None:
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(f"MultiInputPolicy is for Dict observation spaces, got {observation_space}; use 'MlpPolicy'")
        images = [key for key, space in observation_space.spaces.items() if is_image_space(space)]
        if images:
            raise ValueError(
                f"MultiInputPolicy cannot take the image keys {images}: SB3 feeds them through a CNN, which only "
                "backpropagation could train. Flatten or downsample them into vectors, or drop them"
            )
        kwargs.setdefault("features_extractor_class", CombinedExtractor)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
