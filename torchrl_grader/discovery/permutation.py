"""Energy-distance permutation test of rare events against their sources.

A rare categorical target (a collision that happens in ~1 % of the transitions) gives the
regression test of :mod:`~torchrl_grader.discovery.regression` little to work with: its statistic
is a studentised mean over all rows, and when only ``k`` rows carry a signal the p-value cannot go
below about ``Phi(-sqrt(k / 2))`` (:func:`~torchrl_grader.discovery.attainable_pvalue`: 0.013 at 10
events), however clearly those ``k`` rows stand out. A two-sample test of *where the events lie*
does not have that floor: if the 10 hits all happened with the car within a few metres of the
pedestrian, a region that holds 5 % of the other rows, chance would put them all there with
probability ``0.05 ** 10``.

:func:`energy_pvalues` compares, for each source, the source's values on the event rows with its
values on the other rows by the energy distance (Szekely and Rizzo, 2004),

    E = 2 mean |x_e - x_c| - mean |x_e - x_e'| - mean |x_c - x_c'|   (e, e': events; c, c': non-events),

on the standardised source (Euclidean distance over its columns; zero exactly when the two
distributions are equal), and calibrates it by permuting the event labels, within strata (the
target's current value), ``permutations`` times: ``p = (1 + #{E_perm >= E}) / (1 + permutations)``.
Under "the source is independent of the event given the stratum" with exchangeable rows the labels
are exchangeable within a stratum, so ``P(p <= alpha) <= alpha`` for every ``alpha``, at any number of
events; the smallest p-value is ``1 / (1 + permutations)``.

What it does *not* condition on: anything but the stratum. The regression test of
``conditioning="target"`` tests a state source given the target's current value *and the actions*;
here the actions are not held fixed, so a state that steers the policy's action, which causes the
event, can show as a source (the same holds for a state correlated with a true parent, in both
tests). On Crash data it kept Car 1's position and velocity on one of four data sets at 10-15 hits
(a hit needs Car 1's cover; the test does not condition on the ego's braking) and Car 3's on one
learning run's buffer at 14 hits (docs/discovery.md, "Rare events with continuous nodes").

Cost: the row sums of the ``n x n`` distance matrix of each source (computed in blocks of
``block`` rows, never stored whole) and, per permutation, the ``k x k`` distances among the drawn
event rows: ``O(n^2 d + permutations k^2 d)`` per source.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["energy_pvalues"]


def _row_sums(x: torch.Tensor, block: int) -> torch.Tensor:
    """Row sums of the Euclidean distance matrix of ``x`` ``[n, d]``, ``block`` rows at a time."""
    return torch.cat([torch.cdist(x[i:i + block], x).sum(-1) for i in range(0, x.shape[0], block)])


def _energy(rs: torch.Tensor, total: torch.Tensor, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Energy distance between the rows ``idx`` ``[..., k]`` of ``x`` and the others, from the row sums ``rs``."""
    n, k = x.shape[0], idx.shape[-1]
    m = n - k
    s_ea = rs[idx].sum(-1)  # events to all rows
    xe = x[idx]
    s_ee = torch.cdist(xe, xe).sum((-1, -2))  # events to events (ordered pairs)
    s_ec = s_ea - s_ee
    s_cc = total - 2 * s_ea + s_ee
    return 2 * s_ec / (k * m) - s_ee / (k * k) - s_cc / (m * m)


def energy_pvalues(
    sources: Sequence[torch.Tensor],
    events: torch.Tensor,
    strata: torch.Tensor | None = None,
    *,
    permutations: int = 999,
    generator: torch.Generator | int | None = None,
    block: int = 1024,
) -> torch.Tensor:
    """Permutation p-values of "source independent of the event label given the stratum", one per source.

    Args:
        sources (sequence of Tensor): ``[n, d_i]`` (or ``[n]``) values of each source on the same
            ``n`` rows; each is standardised per stratum (a constant column stays zero).
        events (Tensor): ``[n]`` bool, the rows where the event happened.
        strata (Tensor, optional): ``[n]`` int, labels are permuted within equal values (the
            target's current value). Default: one stratum. Strata with no event or only events
            carry no information and are left out.
        permutations (int): number of label permutations ``B`` (>= 1); the p-values are multiples of
            ``1 / (B + 1)``, at least ``1 / (B + 1)``. Default 999 (0.001).
        generator (torch.Generator or int, optional): seed or generator of the permutations
            (default seed 0: the same data give the same p-values). The same permutations serve
            every source.
        block (int): rows per block of the distance matrix's row sums (memory ``block x n``).

    Returns:
        Tensor: ``[len(sources)]`` float64 p-values in ``(0, 1]``; 1 for every source when no
        stratum holds both events and non-events.

    Examples:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> x, z = torch.randn(2, 2000, 1, generator=g)
        >>> events = x[:, 0] > 2.3  # about 1 % of the rows, where x is large; z plays no part
        >>> int(events.sum())
        27
        >>> p = energy_pvalues([x, z], events)
        >>> (p < 0.01).tolist()
        [True, False]
    """
    if isinstance(permutations, bool) or not isinstance(permutations, int) or permutations < 1:
        raise ValueError(f"permutations must be an int >= 1, got {permutations!r}.")
    if isinstance(block, bool) or not isinstance(block, int) or block < 1:
        raise ValueError(f"block must be an int >= 1, got {block!r}.")
    events = torch.as_tensor(events)
    if events.dtype != torch.bool or events.dim() != 1:
        raise ValueError(f"events must be a 1-d bool tensor, got dtype {events.dtype} and shape {tuple(events.shape)}.")
    n = events.numel()
    strata = torch.zeros(n, dtype=torch.long) if strata is None else torch.as_tensor(strata)
    if strata.shape != events.shape or strata.dtype.is_floating_point or strata.dtype == torch.bool:
        raise ValueError(f"strata must be an integer tensor of shape {tuple(events.shape)}, "
                         f"got dtype {strata.dtype} and shape {tuple(strata.shape)}.")
    xs = []
    for i, x in enumerate(sources):
        x = torch.as_tensor(x)
        x = x[:, None] if x.dim() == 1 else x
        if x.dim() != 2 or x.shape[0] != n:
            raise ValueError(f"source {i} has shape {tuple(x.shape)}; expected [{n}, d] (the rows of events).")
        xs.append(x.to(torch.float64))
    if isinstance(generator, torch.Generator):
        gen = generator
    else:
        if generator is not None and (isinstance(generator, bool) or not isinstance(generator, int)):
            raise TypeError(f"generator must be an int seed or a torch.Generator, got {type(generator).__name__}.")
        gen = torch.Generator().manual_seed(0 if generator is None else generator)
    # Draw the permutations once per informative stratum (shared by every source).
    groups = []
    for c in torch.unique(strata):
        rows = torch.nonzero(strata == c).flatten()
        k = int(events[rows].sum())
        if 0 < k < rows.numel():
            drawn = torch.rand(permutations, rows.numel(), generator=gen).argsort(-1)[:, :k]
            groups.append((rows, torch.nonzero(events[rows]).flatten(), drawn))
    pvalues = torch.ones(len(xs), dtype=torch.float64)
    if not groups:
        return pvalues
    for i, x in enumerate(xs):
        observed = torch.zeros((), dtype=torch.float64)
        null = torch.zeros(permutations, dtype=torch.float64)
        for rows, ev, drawn in groups:
            xc = x[rows]
            sd = xc.std(0, unbiased=False)
            xc = (xc - xc.mean(0)) / torch.where(sd > 0, sd, torch.ones_like(sd))
            rs = _row_sums(xc, block)
            total = rs.sum()
            observed = observed + _energy(rs, total, xc, ev)
            chunk = max(1, 2 ** 22 // max(1, ev.numel() ** 2 * xc.shape[1]))
            null = null + torch.cat([_energy(rs, total, xc, drawn[b:b + chunk])
                                     for b in range(0, permutations, chunk)])
        # Ties (a constant source gives E = 0 for every labelling) count as at least as extreme.
        tol = 1e-9 * (observed.abs() + 1e-12)
        pvalues[i] = (1 + int((null >= observed - tol).sum())) / (1 + permutations)
    return pvalues
