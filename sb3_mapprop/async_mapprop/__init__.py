from sb3_mapprop.async_mapprop.async_mapprop import AsyncMAPProp
from sb3_mapprop.async_mapprop.policies import AsyncMAPPropPolicy

__all__ = ["AsyncMAPProp", "AsyncMAPPropPolicy"]
