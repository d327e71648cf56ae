from .planners import BeamSearchPlanner, CategoricalCEMPlanner, EpsilonGreedyPlanner, RandomShootingPlanner
from .world_model import CausalWorldModel

__all__ = ["CausalWorldModel", "RandomShootingPlanner", "CategoricalCEMPlanner", "BeamSearchPlanner", "EpsilonGreedyPlanner"]
