from .checkpoint import CheckpointError, FiniteLossGuard, NonFiniteLossError, RunCheckpoint
from .evaluation import EvaluationHook, evaluate_success
from .event_replay import EventReplayHook, HardExampleReplayHook, RandomUntilEventsHook
from .hooks import CausalDiscoveryHook

__all__ = [
    "CausalDiscoveryHook",
    "EventReplayHook",
    "HardExampleReplayHook",
    "RandomUntilEventsHook",
    "EvaluationHook",
    "evaluate_success",
    "RunCheckpoint",
    "CheckpointError",
    "FiniteLossGuard",
    "NonFiniteLossError",
]
