from sb3_mapprop.mapprop.mapprop import MAPProp

__all__ = ["MAPProp"]
