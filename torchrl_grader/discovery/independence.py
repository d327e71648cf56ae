"""Vectorised chi-square / G independence tests between every (source, target) pair of nodes.

All ``(M + N) * M`` contingency tables are built with one matrix product of one-hot blocks (the
flat observations and actions already *are* one-hot), and every statistic, degree of freedom and
p-value is computed in the same batched pass: no Python loop over pairs and no per-sample
conversion.

Two tests are offered:

* ``"marginal"`` (the paper's): ``source_t`` vs ``target_{t+1}``, Pearson chi-square on the
  ``K_s x K_t`` table, with the same conventions as ``scipy.stats.chi2_contingency`` applied to the
  table of observed values (rows/columns that never occur are dropped; Yates' correction when the
  table has one degree of freedom), so decisions are identical to a per-pair scipy loop.
* ``"conditional"``: ``source_t`` vs ``target_{t+1}`` given ``target_t`` (the target's own current
  value), a stratified test: statistics and degrees of freedom are summed over the strata. A node's
  own current value is its dominant cause (most transitions leave it unchanged), so conditioning on
  it removes most of the variance a marginal test has to fight through, and it removes spurious
  dependence that flows through correlated current states. The edge ``target_t -> target_{t+1}``
  itself cannot be conditioned on itself and uses the marginal test.
"""
from __future__ import annotations

import torch

from ..graph import NodeLayout

__all__ = ["categorical_pvalues", "TESTS", "STATISTICS"]

TESTS = ("marginal", "conditional")
STATISTICS = ("pearson", "g")


def _blocks(x: torch.Tensor, nodes, width: int) -> torch.Tensor:
    """``[n, sum(sizes)]`` one-hot blocks -> ``[n, len(nodes), width]`` zero-padded blocks."""
    sizes = [node.size for node in nodes]
    if all(s == width for s in sizes):
        return x.reshape(x.shape[0], len(nodes), width)
    out = x.new_zeros(x.shape[0], len(nodes), width)
    start = 0
    for i, s in enumerate(sizes):
        out[:, i, :s] = x[:, start:start + s]
        start += s
    return out


def _chi2_tables(counts: torch.Tensor, statistic: str, correction: bool):
    """Statistic and degrees of freedom of every table in ``counts[..., r, c]``.

    Matches ``scipy.stats.chi2_contingency`` on the table restricted to non-empty rows and columns.
    Empty tables give statistic 0 and 0 degrees of freedom.
    """
    rows = counts.sum(-1, keepdim=True)
    cols = counts.sum(-2, keepdim=True)
    total = rows.sum(-2, keepdim=True)
    expected = rows * cols / total.clamp_min(1)
    r = (rows > 0).sum((-1, -2))
    c = (cols > 0).sum((-1, -2))
    dof = (r - 1).clamp_min(0) * (c - 1).clamp_min(0)
    observed = counts
    if correction:
        diff = expected - observed
        yates = torch.sign(diff) * diff.abs().clamp_max(0.5)
        observed = torch.where((dof == 1)[..., None, None], observed + yates, observed)
    valid = expected > 0
    safe_e = torch.where(valid, expected, torch.ones_like(expected))
    if statistic == "pearson":
        terms = (observed - expected) ** 2 / safe_e
    else:
        ratio = torch.where(valid & (observed > 0), observed / safe_e, torch.ones_like(observed))
        terms = 2.0 * observed * torch.log(ratio)
    stat = torch.where(valid, terms, torch.zeros_like(terms)).sum((-1, -2))
    return stat, dof


def _pvalue(stat: torch.Tensor, dof: torch.Tensor) -> torch.Tensor:
    """Upper tail of the chi-square distribution; 1.0 where there are no degrees of freedom."""
    dof_f = dof.to(torch.float64)
    p = torch.special.gammaincc(dof_f.clamp_min(1) / 2, stat.clamp_min(0) / 2)
    return torch.where(dof > 0, p, torch.ones_like(p))


def categorical_pvalues(
    observation: torch.Tensor,
    action: torch.Tensor,
    next_observation: torch.Tensor,
    layout: NodeLayout,
    *,
    test: str = "conditional",
    statistic: str = "pearson",
    correction: bool = True,
) -> torch.Tensor:
    """p-values of "source_t independent of target_{t+1}" for every (source, target) pair.

    Args:
        observation, action, next_observation (torch.Tensor): flat ``[n, dim]`` tensors of one-hot
            blocks laid out as ``layout``.
        layout (NodeLayout): an all-categorical layout.
        test (str): ``"marginal"`` or ``"conditional"`` (see module docstring).
        statistic (str): ``"pearson"`` (chi-square) or ``"g"`` (log-likelihood ratio).
        correction (bool): Yates' continuity correction for one-degree-of-freedom tables, as
            scipy does by default.

    Returns:
        float64 tensor ``[M + N, M]`` of p-values (1.0 where a test has no degrees of freedom).
    """
    m = layout.num_state
    n = observation.shape[0]
    # float32 sums of 0/1 products are exact up to 2**24 samples.
    dtype = torch.float32 if n < 2**24 else torch.float64
    ks = max(node.size for node in layout.sources)
    kt = max(node.size for node in layout.state)
    src = torch.cat([
        _blocks(observation.to(dtype), layout.state, ks),
        _blocks(action.to(dtype), layout.action, ks),
    ], dim=1)  # [n, S, ks]
    tgt = _blocks(next_observation.to(dtype), layout.state, kt)  # [n, M, kt]
    s = src.shape[1]
    src_flat = src.reshape(n, s * ks)
    marginal = (src_flat.T @ tgt.reshape(n, m * kt)).reshape(s, ks, m, kt).permute(0, 2, 1, 3)
    stat, dof = _chi2_tables(marginal.to(torch.float64), statistic, correction)
    if test == "conditional":
        # Strata = target's current value: counts[s, x, m, z, y] = sum_n src[n,s,x] cur[n,m,z] tgt[n,m,y].
        cur = _blocks(observation.to(dtype), layout.state, kt)
        joint = (cur[:, :, :, None] * tgt[:, :, None, :]).reshape(n, m * kt * kt)
        strat = (src_flat.T @ joint).reshape(s, ks, m, kt, kt).permute(0, 2, 3, 1, 4)  # [s, m, z, x, y]
        c_stat, c_dof = _chi2_tables(strat.to(torch.float64), statistic, correction)
        c_stat, c_dof = c_stat.sum(-1), c_dof.sum(-1)
        own = torch.zeros(s, m, dtype=torch.bool)
        own[torch.arange(m), torch.arange(m)] = True
        stat = torch.where(own, stat, c_stat)
        dof = torch.where(own, dof, c_dof)
    return _pvalue(stat, dof)
