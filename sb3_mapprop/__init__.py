"""sb3-mapprop: MAP propagation for Stable-Baselines3, networks trained without backpropagation."""

from sb3_mapprop.envs import register_envs
from sb3_mapprop.mapprop import MAPProp, NonFiniteUpdateError
from sb3_mapprop.common.policies import MAPPropPolicy, MlpPolicy
from sb3_mapprop.common.vec_env import LeanDummyVecEnv

__version__ = "0.1.0"

register_envs()

__all__ = ["LeanDummyVecEnv", "MAPProp", "MAPPropPolicy", "MlpPolicy", "NonFiniteUpdateError", "__version__"]
