"""Deriving an env's true transition graph from its pure transition function by interventions."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from torchrl_grader.graph import CausalGraph, NodeLayout

__all__ = ["intervention_graph"]


def intervention_graph(layout: NodeLayout, transition: Callable[[np.ndarray, np.ndarray], np.ndarray],
                       states: np.ndarray, actions: np.ndarray) -> CausalGraph:
    """``source -> target`` is an edge iff setting the source to some other value, on some of the
    given contexts, changes the target's next value.

    Args:
        layout: the env's node layout (all categorical).
        transition: ``(states [B, M], actions [B, N]) -> next states [B, M]`` on node codes.
        states, actions: the contexts, node codes ``[B, M]`` and ``[B, N]``.
    """
    m, sizes = layout.num_state, [nd.size for nd in layout.sources]
    states, actions = np.asarray(states, dtype=np.int64), np.asarray(actions, dtype=np.int64).reshape(len(states), -1)
    base = transition(states, actions)
    adj = np.zeros((len(sizes), m), dtype=bool)
    for src in range(len(sizes)):
        for shift in range(1, sizes[src]):
            s, a = states.copy(), actions.copy()
            if src < m:
                s[:, src] = (s[:, src] + shift) % sizes[src]
            else:
                a[:, src - m] = (a[:, src - m] + shift) % sizes[src]
            adj[src] |= (transition(s, a) != base).any(0)
    return CausalGraph(layout, torch.as_tensor(adj))
