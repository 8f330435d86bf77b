from sb3_mapprop.mapprop.mapprop import MAPProp, NonFiniteUpdateError

__all__ = ["MAPProp", "NonFiniteUpdateError"]
