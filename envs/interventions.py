"""Deriving an env's true transition graph from its pure transition function by interventions."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from torchrl_grader.graph import CausalGraph, NodeLayout

__all__ = ["intervention_graph", "intervention_graph_flat"]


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


def intervention_graph_flat(layout: NodeLayout, transition: Callable[[np.ndarray, np.ndarray], np.ndarray],
                            states: np.ndarray, actions: np.ndarray, *, rng: np.random.Generator,
                            swaps: int = 2, jitters: int = 1, scale: float = 0.5) -> CausalGraph:
    """Like :func:`intervention_graph`, on flat vectors, for layouts with continuous nodes.

    A source is intervened on by giving it, in every context, its value in another context
    (``swaps`` random permutations; categorical one-hot blocks stay valid), and, for continuous
    nodes, its own value plus Gaussian noise of std ``scale`` (``jitters`` times), for categorical
    nodes every one of its values.
    ``source -> target`` is an edge iff some intervention changes some element of the target's
    next value.

    Args:
        layout: the env's node layout.
        transition: ``(states [B, state_dim], actions [B, action_dim]) -> next states [B, state_dim]``.
        states, actions: the contexts, flat ``[B, state_dim]`` and ``[B, action_dim]``.
        rng: the random generator of the interventions.
    """
    states, actions = np.asarray(states, dtype=np.float64), np.asarray(actions, dtype=np.float64)
    m, b = layout.num_state, len(states)
    widths = [nd.size for nd in layout.state]
    cuts = np.concatenate([[0], np.cumsum(widths)])
    a_cuts = np.concatenate([[0], np.cumsum([nd.size for nd in layout.action])])
    base = transition(states, actions)
    adj = np.zeros((len(layout.sources), m), dtype=bool)
    for src, node in enumerate(layout.sources):
        is_state = src < m
        arr = states if is_state else actions
        lo, hi = (cuts[src], cuts[src + 1]) if is_state else (a_cuts[src - m], a_cuts[src - m + 1])
        reps = swaps + (jitters if node.kind == "continuous" else node.size)
        for r in range(reps):
            new = arr.copy()
            if r < swaps:
                new[:, lo:hi] = arr[rng.permutation(b), lo:hi]
            elif node.kind == "continuous":
                new[:, lo:hi] = arr[:, lo:hi] + rng.normal(0.0, scale, (b, hi - lo))
            else:
                new[:, lo:hi] = np.eye(node.size)[r - swaps]
            nxt = transition(new, actions) if is_state else transition(states, new)
            diff = nxt != base
            adj[src] |= np.array([diff[:, cuts[j]:cuts[j + 1]].any() for j in range(m)])
    return CausalGraph(layout, torch.as_tensor(adj))
