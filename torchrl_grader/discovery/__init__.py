"""Constraint-based discovery of the transition causal graph (paper Sec. 3.3, Appendix C.1)."""
from __future__ import annotations

from tensordict import TensorDictBase

from ..graph import CausalGraph, NodeLayout
from .independence import STATISTICS, TESTS, categorical_pvalues

__all__ = ["discover", "independence_pvalues", "categorical_pvalues", "TESTS", "STATISTICS", "DEFAULT_TEST"]

# Default test: chosen by SHD measured in benchmarks/discovery_accuracy.py (see README, "Discovery"):
# the conditional test recovers parent->child edges that only show through a co-parent's
# intervention, and drops the spurious ones that correlated states produce under a marginal test.
DEFAULT_TEST = "conditional"


def independence_pvalues(
    data: TensorDictBase,
    layout: NodeLayout,
    *,
    test: str = DEFAULT_TEST,
    statistic: str = "pearson",
    correction: bool = True,
    min_samples: int = 20,
):
    """p-values ``[M + N, M]`` of the independence of every source at ``t`` and target at ``t + 1``.

    See :func:`discover` for the arguments.
    """
    if test not in TESTS:
        raise ValueError(f"Unknown test {test!r}; expected one of {TESTS}.")
    if statistic not in STATISTICS:
        raise ValueError(f"Unknown statistic {statistic!r}; expected one of {STATISTICS}.")
    for key in ("observation", "action", ("next", "observation")):
        if key not in data.keys(True):
            raise KeyError(f"discover needs the key {key!r} in the data; found {sorted(map(str, data.keys(True, True)))}.")
    obs = data.get("observation")
    act = data.get("action")
    nxt = data.get(("next", "observation"))
    layout.check_widths(obs, act, nxt)
    obs, act, nxt = (x.reshape(-1, x.shape[-1]).cpu() for x in (obs, act, nxt))
    n = obs.shape[0]
    if n < min_samples:
        raise ValueError(
            f"discover got {n} transitions, fewer than min_samples={min_samples}: too few for an "
            f"independence test; collect more data or lower min_samples."
        )
    if not layout.all_categorical:
        kinds = sorted({nd.name for nd in layout.sources if not nd.is_categorical})
        raise NotImplementedError(
            f"discover has only the categorical (chi-square) test so far; continuous nodes {kinds} "
            "need the continuous test."
        )
    return categorical_pvalues(obs, act, nxt, layout, test=test, statistic=statistic, correction=correction)


def discover(
    data: TensorDictBase,
    layout: NodeLayout,
    *,
    eta: float = 0.01,
    test: str = DEFAULT_TEST,
    statistic: str = "pearson",
    correction: bool = True,
    min_samples: int = 20,
) -> CausalGraph:
    """Estimates the transition causal graph from a batch of transitions.

    An edge ``source -> target`` is kept when the test rejects independence at level ``eta``
    (p-value ``< eta``). The estimate uses only ``data``: calling it again on a newer window of
    transitions can remove edges as well as add them. With tied node groups in the layout, the
    result is :meth:`CausalGraph.tied`.

    Args:
        data (TensorDictBase): transitions with flat ``"observation"``, ``"action"`` and
            ``("next", "observation")``; any batch shape (it is flattened).
        layout (NodeLayout): the node layout of the flat vectors.
        eta (float): p-value threshold in ``(0, 1)``. Default 0.01 (the paper's).
        test (str): ``"conditional"`` (default; given the target's current value) or
            ``"marginal"`` (the paper's). See :mod:`torchrl_grader.discovery.independence`.
        statistic (str): ``"pearson"`` chi-square (default) or ``"g"`` (G-test).
        correction (bool): Yates' correction on one-degree-of-freedom tables (scipy's default).
        min_samples (int): fewer transitions than this raise a ``ValueError``.

    Degenerate data never gives NaN: a constant column or an empty stratum contributes no degree
    of freedom, and a test with none has p-value 1 (no edge).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import Node, NodeLayout, discover
        >>> layout = NodeLayout([Node("x", 2), Node("y", 2)], [Node("a", 2)])
        >>> g = torch.Generator().manual_seed(0)
        >>> x, y, a = (torch.randint(2, (500,), generator=g) for _ in range(3))
        >>> onehot = lambda v: torch.nn.functional.one_hot(v, 2).float()
        >>> data = TensorDict({
        ...     "observation": torch.cat([onehot(x), onehot(y)], -1),
        ...     "action": onehot(a),
        ...     ("next", "observation"): torch.cat([onehot(x ^ a), onehot(y)], -1),
        ... }, [500])
        >>> discover(data, layout).edges()
        [('x', 'x'), ('y', 'y'), ('a', 'x')]
    """
    if not (isinstance(eta, (int, float)) and 0.0 < float(eta) < 1.0):
        raise ValueError(f"eta must lie in (0, 1), got {eta!r}.")
    pvalues = independence_pvalues(
        data, layout, test=test, statistic=statistic, correction=correction, min_samples=min_samples
    )
    graph = CausalGraph(layout, pvalues < eta)
    # Instances of a tied node type share their mechanism: each gets the union of their parent
    # sets (an object absent from the data, e.g. a second door, inherits the first one's).
    return graph.tied() if layout.tied else graph
