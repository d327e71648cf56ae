"""Synthetic transition data with a known bipartite causal graph, for any mix of node kinds.

:func:`random_graph` draws a graph; :func:`synthetic_transitions` draws ``n`` i.i.d. transitions
whose mechanisms follow it exactly:

* state at ``t``: continuous nodes are correlated Gaussians (a shared factor), categorical nodes the
  argmax of noisy linear scores of that factor, so that state nodes are dependent;
* action at ``t``: with weight ``policy_dependence`` a function of the state (as under a learned
  policy), otherwise random;
* state at ``t + 1``: for each target, the sum over its parents of a random mechanism of the parent
  (linear, ``sin``, ``tanh`` or a square), plus the product of two parents' terms when it has
  several (an interaction), plus noise. A continuous target is that sum (per dimension); a
  categorical target is sampled from a softmax of per-category sums.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from torchrl_grader import CausalGraph, NodeLayout


def random_graph(layout: NodeLayout, *, p_edge: float = 0.3, self_edges: bool = True, seed: int = 0) -> CausalGraph:
    """Every target keeps its self edge (if ``self_edges``) and each other source with ``p_edge``."""
    g = torch.Generator().manual_seed(seed)
    m = layout.num_state
    adj = torch.rand(m + layout.num_action, m, generator=g) < p_edge
    if self_edges:
        adj[torch.arange(m), torch.arange(m)] = True
    return CausalGraph(layout, adj)


def _onehot(codes: torch.Tensor, k: int) -> torch.Tensor:
    return torch.nn.functional.one_hot(codes, k).to(torch.float32)


def _gumbel_argmax(scores: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    u = torch.rand(scores.shape, generator=g).clamp(1e-9, 1 - 1e-9)
    return (scores - torch.log(-torch.log(u))).argmax(-1)


def _mechanism(inp: torch.Tensor, out_dim: int, g: torch.Generator) -> torch.Tensor:
    """A random function ``[n, d_in] -> [n, out_dim]`` with roughly unit-variance output."""
    w = torch.randn(inp.shape[1], out_dim, generator=g) / math.sqrt(inp.shape[1])
    h = inp @ w
    h = (h - h.mean(0)) / h.std(0).clamp_min(1e-6)
    kind = int(torch.randint(4, (1,), generator=g))
    if kind == 1:
        h = torch.sin(2.0 * h)
    elif kind == 2:
        h = torch.tanh(2.0 * h)
    elif kind == 3:
        h = h * h - 1.0
    return (h - h.mean(0)) / h.std(0).clamp_min(1e-6)


def synthetic_transitions(layout: NodeLayout, graph: CausalGraph, n: int, *, seed: int = 0, noise: float = 0.5,
                          effect: float = 1.0, correlation: float = 0.5, policy_dependence: float = 0.5) -> TensorDict:
    """``n`` transitions ``{"observation", "action", ("next", "observation")}`` following ``graph``.

    Args:
        noise: standard deviation of the continuous targets' noise, relative to a unit effect.
        effect: scale of every parent's mechanism (a categorical target's logits use ``3 * effect``).
        correlation: weight of the factor shared by the state nodes.
        policy_dependence: weight of the state in continuous actions (a categorical action follows
            the state with this probability).
    """
    g = torch.Generator().manual_seed(seed)
    factor = torch.randn(n, 1, generator=g)
    cur = []
    for nd in layout.state:
        if nd.is_categorical:
            scores = 2.0 * factor * torch.randn(1, nd.size, generator=g) * correlation
            cur.append(_onehot(_gumbel_argmax(scores, g), nd.size))
        else:
            cur.append(math.sqrt(correlation) * factor + math.sqrt(1 - correlation) * torch.randn(n, nd.size, generator=g))
    state = torch.cat(cur, -1)
    acts = []
    for nd in layout.action:
        policy = _mechanism(state, nd.size, g)
        if nd.is_categorical:
            follow = torch.rand(n, generator=g) < policy_dependence
            codes = torch.where(follow, policy.argmax(-1), torch.randint(nd.size, (n,), generator=g))
            acts.append(_onehot(codes, nd.size))
        else:
            acts.append(policy_dependence * policy + math.sqrt(1 - policy_dependence ** 2) * torch.randn(n, nd.size, generator=g))
    sources = cur + acts
    nxt = []
    for j, nd in enumerate(layout.state):
        parents = torch.nonzero(graph.adjacency[:, j]).flatten().tolist()
        out = torch.zeros(n, nd.size)
        terms = [_mechanism(sources[p], nd.size, g) for p in parents]
        for t in terms:
            out = out + effect * t
        if len(terms) >= 2:
            a, b = torch.randperm(len(terms), generator=g)[:2].tolist()
            out = out + effect * terms[a] * terms[b]
        if nd.is_categorical:
            nxt.append(_onehot(_gumbel_argmax(3.0 * out, g), nd.size))
        else:
            nxt.append(out + noise * torch.randn(n, nd.size, generator=g))
    return TensorDict({"observation": state, "action": torch.cat(acts, -1) if acts else torch.zeros(n, 0),
                       ("next", "observation"): torch.cat(nxt, -1)}, [n])
