"""torchrl_grader: GRADER (Ding et al., NeurIPS 2022) as TorchRL components."""
from .discovery import discover
from .envs import CausalMaskTransform, CausalModelEnv
from .graph import CausalGraph, Node, NodeLayout
from .modules import CausalWorldModel, RandomShootingPlanner
from .objectives import CausalWorldModelLoss
from .trainers import CausalDiscoveryHook

__version__ = "0.1.0"

__all__ = [
    "Node",
    "NodeLayout",
    "CausalGraph",
    "discover",
    "CausalWorldModel",
    "CausalWorldModelLoss",
    "CausalModelEnv",
    "CausalMaskTransform",
    "CausalDiscoveryHook",
    "RandomShootingPlanner",
]
