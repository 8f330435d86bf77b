"""sb3-mapprop: MAP propagation for Stable-Baselines3, networks trained without backpropagation."""

from sb3_mapprop.async_mapprop import AsyncMAPProp, AsyncMAPPropPolicy
from sb3_mapprop.common.errors import NonFiniteUpdateError
from sb3_mapprop.common.policies import MAPPropPolicy, MlpPolicy
from sb3_mapprop.common.vec_env import LeanDummyVecEnv
from sb3_mapprop.envs import register_envs
from sb3_mapprop.mapprop import MAPProp

__version__ = "0.2.0"

register_envs()

__all__ = [
    "AsyncMAPProp",
    "AsyncMAPPropPolicy",
    "LeanDummyVecEnv",
    "MAPProp",
    "MAPPropPolicy",
    "MlpPolicy",
    "NonFiniteUpdateError",
    "__version__",
]
