"""Vectorised chi-square / G independence tests between every (source, target) pair of nodes.

All ``(M + N) * M`` contingency tables are built at once (marginal: a matrix product of the one-hot
blocks, which the flat observations and actions already are; conditional: one ``bincount`` per group
of pairs), and every statistic, degree of freedom and p-value is computed in the same batched pass:
no Python loop over pairs and no per-sample conversion.

Two tests are offered:

* ``"marginal"`` (the paper's): ``source_t`` vs ``target_{t+1}``, Pearson chi-square on the
  ``K_s x K_t`` table, with the same conventions as ``scipy.stats.chi2_contingency`` applied to the
  table of observed values (rows/columns that never occur are dropped; Yates' correction when the
  table has one degree of freedom), so decisions are identical to a per-pair scipy loop.
* ``"conditional"``: a stratified test (statistics and degrees of freedom summed over the
  non-empty strata) that conditions on the target's other dominant causes:

  - state ``u_t -> v_{t+1}`` (``u != v``): given ``(v_t, a_t)``;
  - ``v_t -> v_{t+1}``: given ``a_t``;
  - action ``a_t -> v_{t+1}``: given ``v_t``.

  Why: a node's own current value and the action explain most of its next value, and under a
  learned policy the action depends on the whole state, so ``u_t`` and ``v_{t+1}`` are marginally
  dependent through ``u_t -> a_t -> v_{t+1}`` even when ``u`` is no parent of ``v``. Conditioning on
  ``(v_t, a_t)`` blocks that path, and it concentrates the test on the strata where ``v`` actually
  changes, which is where a true ``u -> v`` edge shows.
"""
from __future__ import annotations

import torch

from ..graph import NodeLayout

__all__ = ["categorical_pvalues", "screen_state_parents", "interaction_parents", "informative_counts", "TESTS", "STATISTICS"]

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


def _xlogx(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x > 0, x * torch.log(x.clamp_min(1e-300)), torch.zeros_like(x))


def _chi2_tables(counts: torch.Tensor, statistic: str, correction: bool):
    """Statistic and degrees of freedom of every table in ``counts[..., r, c]``.

    Matches ``scipy.stats.chi2_contingency`` on the table restricted to its non-empty rows and
    columns. Closed forms keep the work on the ``r x c`` cells to one or two passes:
    Pearson ``X2 = N (sum O^2 / (R_i C_j) - 1)``, G ``= 2 (sum O log O - sum R log R - sum C log C + N log N)``.
    Yates' correction (scipy's default for a single table with one degree of freedom) is applied
    with the cell-wise formula to those tables only. Empty tables give statistic 0 and 0 degrees of
    freedom.
    """
    rows = counts.sum(-1)
    cols = counts.sum(-2)
    total = rows.sum(-1)
    dof = ((rows > 0).sum(-1) - 1).clamp_min(0) * ((cols > 0).sum(-1) - 1).clamp_min(0)
    if statistic == "pearson":
        inv_r = torch.where(rows > 0, 1.0 / rows.clamp_min(1e-300), torch.zeros_like(rows))
        inv_c = torch.where(cols > 0, 1.0 / cols.clamp_min(1e-300), torch.zeros_like(cols))
        s = ((counts * counts).mul_(inv_r[..., :, None]).sum(-2) * inv_c).sum(-1)
        stat = (total * s - total).clamp_min(0)
    else:
        stat = 2.0 * (_xlogx(counts).sum((-1, -2)) - _xlogx(rows).sum(-1) - _xlogx(cols).sum(-1) + _xlogx(total))
        stat = stat.clamp_min(0)
    if correction:
        one = dof == 1
        if one.any():
            o = counts[one]
            r, c, n = rows[one], cols[one], total[one]
            e = r[:, :, None] * c[:, None, :] / n[:, None, None]
            diff = e - o
            o = o + torch.sign(diff) * diff.abs().clamp_max(0.5)
            valid = e > 0
            safe_e = torch.where(valid, e, torch.ones_like(e))
            if statistic == "pearson":
                terms = (o - e) ** 2 / safe_e
            else:
                terms = 2.0 * o * torch.log(torch.where(valid & (o > 0), o / safe_e, torch.ones_like(o)))
            stat = stat.clone()
            stat[one] = torch.where(valid, terms, torch.zeros_like(terms)).sum((-1, -2))
    return stat, dof


def _pvalue(stat: torch.Tensor, dof: torch.Tensor) -> torch.Tensor:
    """Upper tail of the chi-square distribution; 1.0 where there are no degrees of freedom."""
    dof_f = dof.to(torch.float64)
    p = torch.special.gammaincc(dof_f.clamp_min(1) / 2, stat.clamp_min(0) / 2)
    return torch.where(dof > 0, p, torch.ones_like(p))


def _codes(x: torch.Tensor, nodes) -> torch.Tensor:
    """Category index ``[n, len(nodes)]`` of every one-hot block."""
    sizes = [node.size for node in nodes]
    if len(set(sizes)) == 1:
        return x.reshape(x.shape[0], len(nodes), sizes[0]).argmax(-1)
    return torch.stack([b.argmax(-1) for b in torch.split(x, sizes, dim=-1)], -1)


def _stratified(x, y, z, kx: int, ky: int, statistic: str, correction: bool):
    """Stratified test for ``P`` pairs at once: ``x, y, z`` are ``[n, P]`` codes and stratum ids.

    Returns the statistic and degrees of freedom summed over each pair's non-empty strata.
    """
    n, p = x.shape
    zmax = int(z.max()) + 1 if z.numel() else 1
    pair = torch.arange(p).expand(n, p)
    key = pair * zmax + z
    if p * zmax * kx * ky <= 2**24:
        groups, group_pair = key, torch.arange(p).repeat_interleave(zmax)
        g = p * zmax
    else:  # only the occupied strata
        uniq, groups = torch.unique(key, return_inverse=True)
        group_pair, g = uniq // zmax, uniq.numel()
    counts = torch.bincount(((groups * kx + x) * ky + y).flatten(), minlength=g * kx * ky)
    stat, dof = _chi2_tables(counts.view(g, kx, ky).to(torch.float64), statistic, correction)
    return (torch.zeros(p, dtype=stat.dtype).index_add_(0, group_pair, stat),
            torch.zeros(p, dtype=dof.dtype).index_add_(0, group_pair, dof))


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
    if test == "conditional":
        return _conditional_pvalues(observation, action, next_observation, layout, statistic, correction)
    m, na = layout.num_state, layout.num_action
    n = observation.shape[0]
    # float32 sums of 0/1 products are exact up to 2**24 samples.
    dtype = torch.float32 if n < 2**24 else torch.float64
    kt = max(node.size for node in layout.state)
    tgt = _blocks(next_observation.to(dtype), layout.state, kt).reshape(n, m * kt)
    stats, dofs = [], []
    # State and action sources separately: a wide action node must not pad every state block.
    for x, nodes in ((observation, layout.state), (action, layout.action)):
        if not nodes:
            continue
        ks = max(node.size for node in nodes)
        src = _blocks(x.to(dtype), nodes, ks).reshape(n, len(nodes) * ks)
        counts = (src.T @ tgt).reshape(len(nodes), ks, m, kt).permute(0, 2, 1, 3)
        stat, dof = _chi2_tables(counts.to(torch.float64), statistic, correction)
        stats.append(stat)
        dofs.append(dof)
    return _pvalue(torch.cat(stats), torch.cat(dofs))


def _conditional_pvalues(observation, action, next_observation, layout, statistic, correction):
    # Yates' correction is a single-table device (scipy's); stratified sums are left uncorrected.
    del correction
    m, na = layout.num_state, layout.num_action
    cur = _codes(observation, layout.state)  # [n, M]
    nxt = _codes(next_observation, layout.state)  # [n, M]
    n = cur.shape[0]
    kt = max(node.size for node in layout.state)
    out_stat = torch.zeros(m + na, m, dtype=torch.float64)
    out_dof = torch.zeros(m + na, m, dtype=torch.long)
    if na:
        act = _codes(action, layout.action)  # [n, N]
        joint = torch.zeros(n, dtype=torch.long)
        for k, node in enumerate(layout.action):
            joint = joint * node.size + act[:, k]
    else:
        joint = torch.zeros(n, dtype=torch.long)
    # state u -> target v (u != v): given (v_t, a_t).
    if m > 1:
        u_idx, v_idx = torch.nonzero(~torch.eye(m, dtype=torch.bool), as_tuple=True)
        z = cur[:, v_idx] * (int(joint.max()) + 1) + joint[:, None]
        stat, dof = _stratified(cur[:, u_idx], nxt[:, v_idx], z, kt, kt, statistic, False)
        out_stat[u_idx, v_idx], out_dof[u_idx, v_idx] = stat, dof
    # v_t -> v_{t+1}: given a_t.
    stat, dof = _stratified(cur, nxt, joint[:, None].expand(n, m), kt, kt, statistic, False)
    ar = torch.arange(m)
    out_stat[ar, ar], out_dof[ar, ar] = stat, dof
    # action a_k -> target v: given v_t.
    for k, node in enumerate(layout.action):
        stat, dof = _stratified(act[:, k:k + 1].expand(n, m), nxt, cur, node.size, kt, statistic, False)
        out_stat[m + k], out_dof[m + k] = stat, dof
    return _pvalue(out_stat, out_dof)


def _state_codes(observation, action, next_observation, layout):
    """Current and next state codes ``[n, M]``, the joint action code ``[n]`` and its cardinality,
    and the widest state node's size (the shared table width)."""
    cur = _codes(observation, layout.state)
    nxt = _codes(next_observation, layout.state)
    joint = torch.zeros(cur.shape[0], dtype=torch.long)
    if layout.num_action:
        act = _codes(action, layout.action)
        for k, node in enumerate(layout.action):
            joint = joint * node.size + act[:, k]
    kt = max(node.size for node in layout.state)
    return cur, nxt, joint, int(joint.max()) + 1 if joint.numel() else 1, kt


def _order1_table(cur, nxt, joint, a_card, kt, triples, m, statistic, max_pairs):
    """p-values ``[u, w, v]`` of ``u_t`` vs ``v_{t+1}`` given ``(v_t, a_t, w_t)`` for the bool
    ``triples`` ``[M, M, M]`` (1.0 elsewhere), in chunks of ``max_pairs`` stratified tests."""
    u_idx, w_idx, v_idx = torch.nonzero(triples, as_tuple=True)
    table = torch.ones(m, m, m, dtype=torch.float64)
    for start in range(0, u_idx.numel(), max_pairs):
        sl = slice(start, start + max_pairs)
        u, w, v = u_idx[sl], w_idx[sl], v_idx[sl]
        z = (cur[:, v] * a_card + joint[:, None]) * kt + cur[:, w]
        stat, dof = _stratified(cur[:, u], nxt[:, v], z, kt, kt, statistic, False)
        table[u, w, v] = _pvalue(stat, dof)
    return table


def screen_state_parents(observation, action, next_observation, layout, keep: torch.Tensor, *, eta: float,
                         statistic: str = "pearson", max_pairs: int = 4096) -> torch.Tensor:
    """Order-1 screening of state parents (the PC algorithm's second level), vectorised.

    For every kept state edge ``u -> v`` (``u != v``) and every other kept state parent ``w`` of
    ``v``, tests ``u_t`` against ``v_{t+1}`` given ``(v_t, a_t, w_t)``. The edge is removed when some
    ``w`` screens it off (p-value ``>= eta``) while ``w`` itself stays dependent given ``u``
    (p-value ``< eta``): ``u`` then only stood in for ``w`` (a node correlated with a true parent).
    When ``u`` and ``w`` screen each other off, they carry the same information about ``v``'s next
    value (e.g. a slot's colour and shape are empty together) and no observational test can tell
    which one is the parent: both are kept.

    Args:
        keep (torch.Tensor): bool ``[M + N, M]``, the edges kept by the first-level test.

    Returns:
        the screened adjacency (a new tensor); action edges and self edges are unchanged.
    """
    m = layout.num_state
    state = keep[:m].clone()
    state.fill_diagonal_(False)
    # Triples (u, v, w): u and w distinct kept state parents of v, neither of them v.
    both = state[:, None, :] & state[None, :, :]  # [u, w, v]
    both &= ~torch.eye(m, dtype=torch.bool)[:, :, None]
    out = keep.clone()
    if not both.any():
        return out
    cur, nxt, joint, a_card, kt = _state_codes(observation, action, next_observation, layout)
    table = _order1_table(cur, nxt, joint, a_card, kt, both, m, statistic, max_pairs)  # [u, w, v]: p of u given w
    screened = (table >= eta) & (table.transpose(0, 1) < eta) & both  # w screens u off, not vice versa
    remove = screened.any(1)  # [u, v]
    out[:m] &= ~remove
    return out


def informative_counts(observation, action, next_observation, layout) -> torch.Tensor:
    """Evidence ``[M + N, M]`` that the conditional test of each pair can learn from.

    Within a stratum of the conditional test (``(v_t, a_t)`` for a state source ``u != v``,
    ``a_t`` for ``v`` itself, ``v_t`` for an action source), the samples whose next value of the
    target differs from the stratum's most common one are the *events* that a source could
    explain; this counts them over the strata. 0: the target never does anything its stratum does
    not already fix (nothing to explain). A handful: a rare event (a door that opened twice) that
    no test can attribute yet. A source that takes a single value in the data explains nothing:
    its row is 0 (Unlock-C trains with the second door slot always *absent*; an edge from it, kept
    for lack of evidence, would feed a model values at test that it never saw in training).
    """
    m, na = layout.num_state, layout.num_action
    cur, nxt, joint, a_card, kt = _state_codes(observation, action, next_observation, layout)
    n = cur.shape[0]

    def events(z: torch.Tensor) -> torch.Tensor:
        """[M] samples off their stratum's mode, strata ``z`` ``[n, M]``."""
        zmax = int(z.max()) + 1
        key = torch.arange(m) * zmax + z  # [n, M]
        counts = torch.bincount((key * kt + nxt).flatten(), minlength=m * zmax * kt).view(m, zmax, kt)
        return (counts.sum(-1) - counts.amax(-1)).sum(-1)

    out = torch.zeros(m + na, m, dtype=torch.long)
    out[:m] = events(cur * a_card + joint[:, None])[None, :]  # u -> v given (v, a)
    diag = torch.arange(m)
    out[diag, diag] = events(joint[:, None].expand(n, m))  # v -> v given a
    out[m:] = events(cur)[None, :]  # a -> v given v
    varies = (cur != cur[:1]).any(0)
    if na:
        act = _codes(action, layout.action)
        varies = torch.cat([varies, (act != act[:1]).any(0)])
    return out * varies[:, None]


def interaction_parents(observation, action, next_observation, layout, keep: torch.Tensor, *, eta: float,
                        statistic: str = "pearson", max_pairs: int = 4096):
    """Order-1 search for state parents that act only together with another node, vectorised.

    A source whose effect on a target depends on the value of a second node can be independent of
    the target's next value on its own: a door opens where the agent's row *equals* the door's
    row, and with the door's row uniform, neither row alone changes the chance that the door
    opens. The first-level test cannot see such a pair; conditioning on the partner can. For every
    state pair ``u -> v`` (``u != v``) that ``keep`` lacks and every other state node ``w``
    (``w != u, v``), this tests ``u_t`` against ``v_{t+1}`` given ``(v_t, a_t, w_t)`` and adds the
    edge when the smallest p-value over the ``M - 2`` partners, Bonferroni-corrected
    (``min_w p * (M - 2) < eta``), rejects independence.

    The correction pays for the number of partners tried. It does not remove a second source of
    false positives: ``w_t`` is an effect of the state at ``t - 1``, so conditioning on it can
    make a non-parent ``u_t`` informative about a true parent through their common history
    (collider bias). This is why the search is opt-in; its effect on false positives is measured
    in ``tests/test_discovery.py`` and docs/discovery.md ("Parents that act only together").

    Args:
        keep (torch.Tensor): bool ``[M + N, M]``, the edges kept so far.

    Returns:
        ``(adjacency, pvalues)``: ``keep`` with the found edges added (a new tensor), and the
        corrected p-values ``[M, M]`` of the state pairs tested (1.0 elsewhere). Action edges and
        self edges are unchanged.
    """
    m = layout.num_state
    out = keep.clone()
    corrected = torch.ones(m, m, dtype=torch.float64)
    if m < 3:
        return out, corrected
    # Triples (u, w, v): u -> v missing, w any third state node.
    missing = ~keep[:m].clone()
    missing.fill_diagonal_(False)
    eye = torch.eye(m, dtype=torch.bool)
    triples = missing[:, None, :] & ~eye[:, :, None] & ~eye[None, :, :]  # [u, w, v]
    if not triples.any():
        return out, corrected
    cur, nxt, joint, a_card, kt = _state_codes(observation, action, next_observation, layout)
    table = _order1_table(cur, nxt, joint, a_card, kt, triples, m, statistic, max_pairs)
    best = (table.amin(1) * (m - 2)).clamp_max(1.0)  # [u, v]
    corrected[missing] = best[missing]
    out[:m] |= missing & (best < eta)
    return out, corrected
