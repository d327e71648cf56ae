from .planners import EpsilonGreedyPlanner, RandomShootingPlanner
from .world_model import CausalWorldModel

__all__ = ["CausalWorldModel", "RandomShootingPlanner", "EpsilonGreedyPlanner"]
