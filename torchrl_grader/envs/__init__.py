from .model_based import CausalModelEnv, goal_match
from .transforms import CausalMaskTransform

__all__ = ["CausalModelEnv", "CausalMaskTransform", "goal_match"]
