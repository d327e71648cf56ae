from .base import NodeWorldModelBase
from .icin import DAggerPolicy, ExpertPolicy, ICINPolicy
from .planners import BeamSearchPlanner, BoundedCEMPlanner, CategoricalCEMPlanner, EpsilonGreedyPlanner, RandomShootingPlanner
from .world_model import CausalWorldModel

__all__ = [
    "NodeWorldModelBase",
    "CausalWorldModel",
    "RandomShootingPlanner",
    "BoundedCEMPlanner",
    "CategoricalCEMPlanner",
    "BeamSearchPlanner",
    "EpsilonGreedyPlanner",
    "ICINPolicy",
    "ExpertPolicy",
    "DAggerPolicy",
]
