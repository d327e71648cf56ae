from .exploration import EventSimilarityBonus, RecordContexts
from .model_based import CausalModelEnv, goal_match
from .multi_env import RoundRobinEnv
from .transforms import CausalMaskTransform, JointCategoricalAction

__all__ = ["CausalModelEnv", "CausalMaskTransform", "EventSimilarityBonus", "JointCategoricalAction", "RecordContexts",
           "RoundRobinEnv", "goal_match"]
