"""Vectorised regression test of conditional independence for continuous and mixed nodes.

The paper tests continuous variables with FCIT (Chalupka et al., 2018: decision trees, held-out
error with and without the source, one test at a time). This module tests every candidate edge
``source_t -> target_{t+1}`` at once, with closed-form ridge regression on random Fourier features,
batched over pairs as ``[pairs, n, features]`` design matrices.

**Conditioning set** (``test="conditional"``, as in the categorical conditional test of
:mod:`~torchrl_grader.discovery.independence`): state ``u_t -> v_{t+1}`` (``u != v``) given
``(v_t, a_t)`` (every action node), ``v_t -> v_{t+1}`` given ``a_t``, action ``a_t -> v_{t+1}``
given ``v_t``. ``test="marginal"`` conditions on nothing. ``conditioning="all"``: every pair
``u_t -> v_{t+1}`` given all the other sources (leave-one-covariate-out); the restricted model of
``u`` is then shared by every target, and both models get ``block_features`` random features of
each source node alone (the same columns whether the node is in ``Z`` or is the source).

**Models.** Every input is standardised column-wise (categorical nodes enter as their one-hot
columns; the target ``Y = v_{t+1}`` of a categorical node is its one-hot vector). With ``D``
frequencies ``w_k = (w_k^Z, w_k^X)`` and phases ``b_k``:

* restricted model ``Y ~ [1, Z, cos(w_k^Z Z + b_k), sin(w_k^Z Z + b_k)]``;
* full model: the restricted features plus ``[X, cos(w_k^Z Z + w_k^X X + b_k)]``, which carry the
  source's main effect and its interactions with the conditioning set.

The joint features reuse the restricted features' ``Z``-frequencies, so their ``Z``-only part lies
in the restricted span: the full model gains no extra capacity in ``Z`` alone, which would otherwise
let it "explain" a misfit of the restricted model through any source correlated with ``Z``.

**Statistic.** Every sample is predicted by both models fitted without it: by default
leave-one-out (``folds=None``), in closed form from one fit on all samples (ridge leave-one-out
residuals ``e_i / (1 - h_i)`` from the hat matrix's diagonal ``h``; the full model's hat matrix is the
restricted one plus a rank-``fb`` term of the source's columns, see :func:`_loo_pvalues`), so one
Cholesky factor of the restricted Gram matrix serves every pair that shares the conditioning set,
and no fit is repeated per fold. With an int ``folds`` the samples are split into that many folds
and both models are refitted on the other folds for each (fold Grams by subtraction). Held out:
residual ``r_i = y_i - f_R(i)`` and improvement ``delta_i = f_F(i) - f_R(i)``. The statistic is the studentised mean of ``S_i = <r_i, delta_i>``,
``T = sqrt(n) mean(S) / sd(S)``, with one-sided p-value ``1 - Phi(T)``.

**Calibration.** The per-sample error difference of the restricted and full models is
``d_i = |r_i|^2 - |r_i - delta_i|^2 = 2 S_i - |delta_i|^2``. Under independence ``delta`` is fitted
noise of size ``~ sqrt(features / n)``, so ``mean(d) ~ -E|delta|^2`` is negative by an amount that
dominates its own standard error: a t-test of ``d`` (FCIT's design) is very conservative and has
little power (measured: false-positive rate ~0 at ``eta = 0.01``). ``S`` drops the ``|delta|^2``
term. Given the training folds, ``delta_i`` is a function of ``(x_i, z_i)`` only, so under
``Y independent of X given Z`` and a well-specified restricted model,
``E[S_i | training folds, x_i, z_i] = 0`` whatever the noise law and its dependence on ``Z``; the
self-normalised sum ``T`` is then asymptotically standard normal, and ``sd(S)`` is estimated from the
same samples, so heteroscedastic noise is accounted for. Under dependence, ``delta`` approximates
the true improvement ``g`` and ``mean(S) ~ E|g|^2 > 0``. The false-positive rate at ``eta = 0.01``
and the power are measured by simulation in ``tests/test_discovery_continuous.py`` and
``benchmarks/discovery_continuous.py``. As for any regression-based test (Shah and Peters, 2020),
a badly misspecified restricted model can make it anti-conservative when the source is strongly
correlated with ``Z``: more features (``num_features``) reduce that risk.

Degenerate inputs give defined values: a constant source or target, or a test whose statistic has
no spread, has p-value 1.
"""
from __future__ import annotations

import math

import torch

from ..graph import NodeLayout

__all__ = ["regression_pvalues", "conditioning_sets", "CONDITIONING", "FEATURE_DEFAULTS"]


CONDITIONING = ("target", "all")

# Feature defaults per conditioning rule (``None`` arguments of :func:`regression_pvalues`):
# restricted-model frequencies ``min(z_features, n // z_per_sample)``, length scale, per-source
# frequencies. "all" (~18 sources, ~36 conditioning dims on Crash) needs a much larger restricted
# model than "target". Measured on Crash (benchmarks/discovery_continuous.py, 2 data sets of 2000
# transitions, SHD): the "target" sizes plus 8 per-source frequencies 50 / 67; these 47 / 43.
# bandwidth 0.5 gave 36 / 33 but is anti-conservative (false-positive rate 6 % at eta = 0.01, n = 2000,
# in the calibration scenario of tests/test_discovery_continuous.py), so it is not the default.
# z_features of "all": with refine=True on top (the Crash preset), Crash data sets 0-3 (final SHD,
# seconds of the whole discover call, one thread): 512 -> 19 / 20 / 25 / 22 (~3.5 s), 384 ->
# 29 / 25 / 32 / 22 (2.2-2.6 s), 256 -> 26-38 with block_features 4; block_features 4 instead of 8
# saved ~0.4 s but raised the false-positive rate at n = 2000 to 2.3 % (above the 2 % bound).
# 384 keeps SHD below FCIT's (33-37 on those sets) at >= 100x its speed; on the held-out sets 4-6:
# SHD 26 / 22 / 25 vs FCIT 33 / 35 / 39, 113x (docs/discovery.md, "Continuous and mixed nodes").
FEATURE_DEFAULTS = {
    "target": {"z_features": 128, "z_per_sample": 16, "bandwidth": 1.0, "block_features": 0},
    "all": {"z_features": 384, "z_per_sample": 4, "bandwidth": 1.0, "block_features": 8},
}


def conditioning_sets(layout: NodeLayout, test: str = "conditional",
                      conditioning: str = "target") -> dict[tuple[int, int], list[int]]:
    """Source indices (rows of the adjacency) conditioned on for every ``(source, target)`` pair.

    ``conditioning="target"`` (default, the sets of the categorical conditional test): state
    ``u -> v`` given ``(v_t, a_t)``, ``v -> v`` given ``a_t``, action ``a -> v`` given ``v_t``.
    ``conditioning="all"``: every pair ``u -> v`` given all the other sources (every state and
    action node but ``u``), the leave-one-covariate-out (Granger) comparison. With
    ``test="marginal"`` every set is empty.
    """
    if conditioning not in CONDITIONING:
        raise ValueError(f"Unknown conditioning {conditioning!r}; expected one of {CONDITIONING}.")
    m, na = layout.num_state, layout.num_action
    actions = list(range(m, m + na))
    out = {}
    for i in range(m + na):
        for j in range(m):
            if test == "marginal":
                out[i, j] = []
            elif conditioning == "all":
                out[i, j] = [q for q in range(m + na) if q != i]
            elif i >= m:
                out[i, j] = [j]
            elif i == j:
                out[i, j] = actions
            else:
                out[i, j] = [j] + actions
    return out


def _standardise(x: torch.Tensor) -> torch.Tensor:
    """Column z-scores; constant columns become zero (no information, no NaN)."""
    x = x.to(torch.float64)
    mean = x.mean(0)
    std = x.std(0, correction=0)
    keep = std > 1e-8 * (1.0 + mean.abs())
    return torch.where(keep, (x - mean) / torch.where(keep, std, torch.ones_like(std)), torch.zeros_like(x))


def _check_args(num_features, folds, ridge, bandwidth, chunk_size, n):
    for name, value, low in (("num_features", num_features, 1), ("folds", 2 if folds is None else folds, 2),
                             ("chunk_size", chunk_size, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}.")
    for name, value in (("ridge", ridge), ("bandwidth", bandwidth)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be a positive finite number, got {value!r}.")
    if folds is None:
        if n < 4:
            raise ValueError(f"The regression test needs at least 4 samples, got {n}.")
    elif n < 2 * folds and folds != n:
        raise ValueError(f"The regression test needs at least 2 * folds = {2 * folds} samples, got {n}.")


def _generator(generator) -> torch.Generator:
    if isinstance(generator, torch.Generator):
        return generator
    if generator is None:
        generator = 0
    if isinstance(generator, bool) or not isinstance(generator, int):
        raise TypeError(f"generator must be an int seed or a torch.Generator, got {type(generator).__name__}.")
    return torch.Generator().manual_seed(generator)


def regression_pvalues(
    observation: torch.Tensor,
    action: torch.Tensor,
    next_observation: torch.Tensor,
    layout: NodeLayout,
    *,
    test: str = "conditional",
    mask: torch.Tensor | None = None,
    num_features: int = 24,
    z_features: int | None = None,
    folds: int | None = None,
    ridge: float = 1e-3,
    bandwidth: float | None = None,
    generator: torch.Generator | int | None = None,
    chunk_size: int = 32,
    conditioning: str = "target",
    block_features: int | None = None,
    sets: dict[tuple[int, int], list[int]] | None = None,
    return_effect: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """p-values of "source_t independent of target_{t+1} given the conditioning set" for every pair.

    Works for any mix of node kinds (see the module docstring for the test and its calibration).

    Args:
        observation, action, next_observation (torch.Tensor): flat ``[n, dim]`` tensors laid out as
            ``layout`` (categorical nodes as one-hot blocks).
        layout (NodeLayout): the node layout.

    Keyword Args:
        test (str): ``"conditional"`` or ``"marginal"``.
        mask (torch.Tensor, optional): bool ``[M + N, M]``; only these pairs are tested, the others
            get p-value 1. Default: all pairs.
        num_features (int): random Fourier frequencies ``D`` of the joint (source, conditioning set)
            features per pair. Default 24.
        z_features (int, optional): random Fourier frequencies of the restricted model (conditioning
            set only), at most ``n // 16`` (``n // 4`` with ``conditioning="all"``) and at least
            ``num_features``. Default 128 (384 with ``conditioning="all"``).
        folds (int, optional): cross-fitting folds. Default ``None``: leave-one-out (``n`` folds),
            computed in closed form, the fastest and the limit that the calibration argument's
            symmetric case approaches as folds grow. An int ``k`` refits both models on ``k``
            folds (``k = n`` is leave-one-out, also in closed form).
        ridge (float): ridge penalty on the mean squared error (features are standardised).
        bandwidth (float, optional): length scale of the random features in units of the inputs' standard
            deviation (times the square root of the input dimension).
        generator (torch.Generator or int, optional): source of the random features and folds; an int
            is a seed. Default: seed 0, so results are reproducible.
        conditioning (str): ``"target"`` (default) or ``"all"``, see :func:`conditioning_sets`.
        block_features (int, optional): per-source random frequencies (cos and sin) in both models.
            Default 0 (8 with ``conditioning="all"``); ``None`` arguments take
            :data:`FEATURE_DEFAULTS` of ``conditioning``.
        chunk_size (int): pairs per batched solve (bounds memory at about
            ``chunk_size * n * (3 D + widths)`` floats).
        sets (dict, optional): explicit conditioning sets, ``{(source, target): [source rows]}``
            for every tested pair (rows of the adjacency, not containing the pair's source); they
            replace the rule of ``conditioning``, whose feature defaults still apply. Used by
            ``discover(refine=True)`` to condition each kept edge on the target's other kept parents.
        return_effect (bool): also return each pair's *effect size*: the estimated reduction of
            the held-out mean squared error that the source brings, ``mean(S) / width`` with the
            statistic ``S`` of the module docstring and the target's width (its columns are
            standardised, so the effect is the fraction of the target's variance, per column, that
            the source explains beyond the conditioning set). 0 for untested pairs.

    Returns:
        float64 tensor ``[M + N, M]`` of p-values; with ``return_effect`` the pair
        ``(pvalues, effect)``.

    Examples:
        >>> import torch
        >>> from torchrl_grader import Node, NodeLayout
        >>> layout = NodeLayout([Node("x", 1, "continuous"), Node("y", 1, "continuous")],
        ...                     [Node("a", 1, "continuous")])
        >>> g = torch.Generator().manual_seed(0)
        >>> s, a = torch.randn(500, 2, generator=g), torch.randn(500, 1, generator=g)
        >>> nxt = torch.cat([s[:, :1] + torch.sin(2 * a), 0.5 * s[:, 1:]], -1) + 0.1 * torch.randn(500, 2, generator=g)
        >>> (regression_pvalues(s, a, nxt, layout) < 0.01).int().tolist()
        [[1, 0], [0, 1], [1, 0]]
    """
    n = observation.shape[0]
    if conditioning not in CONDITIONING:
        raise ValueError(f"Unknown conditioning {conditioning!r}; expected one of {CONDITIONING}.")
    defaults = FEATURE_DEFAULTS[conditioning]
    z_features = defaults["z_features"] if z_features is None else z_features
    bandwidth = defaults["bandwidth"] if bandwidth is None else bandwidth
    block_features = defaults["block_features"] if block_features is None else block_features
    _check_args(num_features, folds, ridge, bandwidth, chunk_size, n)
    if isinstance(block_features, bool) or not isinstance(block_features, int) or block_features < 0:
        raise ValueError(f"block_features must be an int >= 0, got {block_features!r}.")
    if isinstance(z_features, bool) or not isinstance(z_features, int) or z_features < 1:
        raise ValueError(f"z_features must be an int >= 1, got {z_features!r}.")
    if test not in ("conditional", "marginal"):
        raise ValueError(f"Unknown test {test!r}; expected 'conditional' or 'marginal'.")
    m, na = layout.num_state, layout.num_action
    if mask is None:
        mask = torch.ones(m + na, m, dtype=torch.bool)
    elif tuple(mask.shape) != (m + na, m):
        raise ValueError(f"mask must have shape {[m + na, m]}, got {list(mask.shape)}.")
    gen = _generator(generator)

    cur = torch.split(_standardise(observation), [nd.size for nd in layout.state], dim=-1)
    acts = torch.split(_standardise(action), [nd.size for nd in layout.action], dim=-1) if na else ()
    nxt = torch.split(_standardise(next_observation), [nd.size for nd in layout.state], dim=-1)
    sources = list(cur) + list(acts)
    informative = torch.tensor([bool(b.abs().sum() > 0) for b in sources])

    cond = conditioning_sets(layout, test, conditioning) if sets is None else _check_sets(sets, mask, m + na)
    pairs = [(i, j) for i, j in torch.nonzero(mask).tolist() if informative[i] and bool(nxt[j].abs().sum() > 0)]
    pvalues = torch.ones(m + na, m, dtype=torch.float64)
    effect = torch.zeros(m + na, m, dtype=torch.float64)
    if not pairs:
        return (pvalues, effect) if return_effect else pvalues
    dx = max(sources[i].shape[1] for i, _ in pairs)
    dz = max([sum(sources[c].shape[1] for c in cond[p]) for p in pairs] + [1])
    dy = max(nxt[j].shape[1] for _, j in pairs)
    d = num_features
    # The first ``d`` Z-frequencies are shared with the joint features; the restricted model has
    # ``z_features`` in all (more capacity in Z than the full model adds), at most n / 16 of them.
    # Calibration depends on this ratio (simulation of ``test_calibrated_false_positive_rate_and_power``'s
    # scenario, false-positive rate at eta = 0.01, 10 folds): n / 16 gave 0.98 % / 0.63 % / 0.71 % at
    # n = 400 / 1000 / 2000; n / 8 gave 0.67 % / 0.27 % (too conservative) / 0.71 %; a fixed 64 gave
    # 3.6 % at n = 2000 (a restricted model too small for the data: anti-conservative). With
    # leave-one-out (the default) n / 16 gives 1.25 % / 0.80 % / 0.89 %.
    dzf = max(d, min(z_features, n // defaults["z_per_sample"]))
    w_z = torch.randn(dz, dzf, generator=gen, dtype=torch.float64)
    w_x = torch.randn(dx, d, generator=gen, dtype=torch.float64)
    phase = torch.rand(dzf, generator=gen, dtype=torch.float64) * 2 * math.pi
    if folds is None or folds == n:
        held = None
    else:
        fold_of = torch.randperm(n, generator=gen) % folds
        held = [torch.nonzero(fold_of == k).flatten() for k in range(folds)]
    # Per-source features (``block_features`` frequencies of each source node alone, scaled by its
    # own width): the same columns for a node whether it is in the conditioning set or the source.
    kb = block_features
    block = []
    if kb:
        for src in sources:
            wq = torch.randn(src.shape[1], kb, generator=gen, dtype=torch.float64) / (bandwidth * math.sqrt(src.shape[1]))
            bq = torch.rand(kb, generator=gen, dtype=torch.float64) * 2 * math.pi
            proj = torch.addmm(bq, src, wq).to(torch.float32)
            block.append(torch.cat([torch.cos(proj), torch.sin(proj)], -1))

    # Pairs with the same conditioning set share the restricted design (one Gram matrix and
    # Cholesky factor, per fold or for leave-one-out); only the source's extra columns are per pair.
    # Designs, their Gram matrices and the restricted Cholesky factors are float32 (their products are
    # the bulk of the work); the coefficient solves and the statistic are float64.
    f32 = torch.float32
    sources32 = [src.to(f32) for src in sources]
    nxt32 = [t.to(f32) for t in nxt]
    w_z32, w_x32, phase32 = w_z.to(f32), w_x.to(f32), phase.to(f32)
    groups: dict[tuple[int, ...], list[tuple[int, int]]] = {}
    for pair in pairs:
        groups.setdefault(tuple(cond[pair]), []).append(pair)
    for cset, members in groups.items():
        if cset:
            z = torch.cat([sources32[q] for q in cset], -1)
            dzc = z.shape[1]
            proj_z = torch.addmm(phase32, z, w_z32[:dzc], alpha=1.0 / (bandwidth * math.sqrt(dzc)))
            restricted = torch.empty(n, 1 + dzc + 2 * dzf, dtype=f32)
            restricted[:, 0] = 1.0
            restricted[:, 1:1 + dzc] = z
            torch.cos(proj_z, out=restricted[:, 1 + dzc:1 + dzc + dzf])
            torch.sin(proj_z, out=restricted[:, 1 + dzc + dzf:])
            if kb:
                restricted = torch.cat([restricted] + [block[q] for q in cset], -1)
        else:
            proj_z = phase32.expand(n, dzf)
            restricted = torch.ones(n, 1, dtype=f32)
        fit = _loo_restricted(restricted, ridge) if held is None else None
        for start in range(0, len(members), chunk_size):
            chunk = members[start:start + chunk_size]
            c = len(chunk)
            # The source's columns depend only on the source and the conditioning set: when every
            # pair of the chunk has the same source (always with conditioning="all", where the set
            # determines the source), they are built and projected once for all its targets.
            shared = len({i for i, _ in chunk}) == 1
            extra = torch.zeros(1 if shared else c, n, dx + d + 2 * kb, dtype=f32)
            y = torch.zeros(c, n, dy, dtype=f32)
            for k, (i, j) in enumerate(chunk):
                y[k, :, :nxt32[j].shape[1]] = nxt32[j]
                if shared and k:
                    continue
                src = sources32[i]
                extra[k, :, :src.shape[1]] = src
                proj_x = torch.addmm(proj_z[:, :d], src, w_x32[:src.shape[1]],
                                     alpha=1.0 / (bandwidth * math.sqrt(src.shape[1])))
                torch.cos(proj_x, out=extra[k, :, dx:dx + d])
                if kb:
                    extra[k, :, dx + d:] = block[i]
            if held is None:
                s = _loo_pvalues(fit, extra, y, return_s=True)
            else:
                s = _cross_fitted_pvalues(restricted, extra.expand(c, -1, -1), y, held, ridge, return_s=True)
            stats, mean_s = _studentised_pvalues(s, n), s.mean(1)
            for k, (i, j) in enumerate(chunk):
                pvalues[i, j] = stats[k]
                effect[i, j] = mean_s[k] / nxt[j].shape[1]
    return (pvalues, effect) if return_effect else pvalues


def _check_sets(sets, mask: torch.Tensor, rows: int) -> dict[tuple[int, int], list[int]]:
    out = {}
    for i, j in torch.nonzero(mask).tolist():
        if (i, j) not in sets:
            raise ValueError(f"sets has no conditioning set for the tested pair ({i}, {j}).")
        cset = [int(q) for q in sets[i, j]]
        if any(q < 0 or q >= rows for q in cset) or i in cset or len(set(cset)) != len(cset):
            raise ValueError(f"conditioning set {cset} of pair ({i}, {j}): rows must be distinct, in "
                             f"[0, {rows}) and not the source {i}.")
        out[i, j] = sorted(cset)
    return out


def _cross_fitted_pvalues(a, b, y, held, ridge: float, return_s: bool = False) -> torch.Tensor:
    """One-sided p-values ``[pairs]`` of the studentised held-out statistic ``<r, delta>``.

    ``a``: shared restricted design ``[n, fa]``; ``b``: per-pair extra columns ``[P, n, fb]``;
    ``y``: per-pair targets ``[P, n, dy]``. The full model is solved through the Schur complement
    of the restricted block, so a pair costs ``O(n fa fb)`` rather than ``O(n (fa + fb)^2)``.
    """
    p, n, fb = b.shape
    fa = a.shape[1]
    f64 = torch.float64
    aa = (a.T @ a).to(f64)
    ab = torch.einsum("nf,png->pfg", a, b).to(f64)
    bb = (b.transpose(1, 2) @ b).to(f64)
    ay = torch.einsum("nf,pnd->pfd", a, y).to(f64)
    by = (b.transpose(1, 2) @ y).to(f64)
    eye_a, eye_b = torch.eye(fa, dtype=f64), torch.eye(fb, dtype=f64)
    s = torch.zeros(p, n, dtype=f64)
    for idx in held:
        ah, bh, yh = a[idx], b[:, idx], y[:, idx]
        n_train = n - idx.numel()
        g_aa = (aa - (ah.T @ ah).to(f64)) / n_train + ridge * eye_a
        g_ab = (ab - torch.einsum("nf,png->pfg", ah, bh).to(f64)) / n_train
        g_bb = (bb - (bh.transpose(1, 2) @ bh).to(f64)) / n_train + ridge * eye_b
        c_a = (ay - torch.einsum("nf,pnd->pfd", ah, yh).to(f64)) / n_train
        c_b = (by - (bh.transpose(1, 2) @ yh).to(f64)) / n_train
        chol_a = _cholesky(g_aa)
        # One solve against the shared restricted factor for every pair's right-hand sides
        # (a single wide triangular solve is far cheaper than ``p`` batched narrow ones).
        dy = c_a.shape[-1]
        rhs = torch.cat([c_a.permute(1, 0, 2).reshape(fa, p * dy), g_ab.permute(1, 0, 2).reshape(fa, p * fb)], 1)
        sol = torch.cholesky_solve(rhs, chol_a)
        beta_r = sol[:, :p * dy].reshape(fa, p, dy).permute(1, 0, 2)
        gamma = sol[:, p * dy:].reshape(fa, p, fb).permute(1, 0, 2)
        schur = g_bb - g_ab.transpose(1, 2) @ gamma
        beta_b = torch.cholesky_solve(c_b - g_ab.transpose(1, 2) @ beta_r, _cholesky(schur))
        ah64 = ah.to(f64)
        # Held-out improvement of the full model: (B - A Gamma) beta_B; residual of the restricted.
        delta = (bh.to(f64) - ah64 @ gamma) @ beta_b
        resid = yh.to(f64) - ah64 @ beta_r
        s[:, idx] = (resid * delta).sum(-1)
    return s if return_s else _studentised_pvalues(s, n)


def _loo_restricted(a: torch.Tensor, ridge: float):
    """Leave-one-out factors of the restricted model on the design ``a`` ``[n, fa]``.

    Returns ``(L, Q, h, lam)``: the Cholesky factor (float64) of ``A^T A + lam I`` with
    ``lam = ridge * (n - 1)``, ``Q = A L^-T`` ``[n, fa]`` (dtype of ``a``) and the leverages
    ``h_i = |Q_i|^2`` (float64).

    The Gram matrix is formed in the dtype of ``a`` and factored in it too (then widened): with
    a float32 design the Gram matrix already carries float32 rounding, and a float32 Cholesky
    factorisation adds a backward error of the same order. Measured against a float64
    factorisation of the same Gram matrix on a Crash data set (``regression_pvalues(...,
    conditioning="all")``, 2000 transitions, 252 pairs): z-statistics within 0.002, no decision at
    ``eta = 0.01`` changed; the factorisation of the ~1,100-column first-level designs took 0.6x
    the time.
    """
    n, fa = a.shape
    lam = ridge * (n - 1)
    gram = _gram(a)
    gram.diagonal().add_(lam)
    chol = _cholesky(gram)
    q = torch.linalg.solve_triangular(chol.mT, a, upper=True, left=False)
    h = torch.linalg.vector_norm(q, dim=1).to(torch.float64).square_()
    return chol.to(torch.float64), q, h, lam


def _gram(a: torch.Tensor, block: int = 192) -> torch.Tensor:
    """``a.T @ a`` from its upper block triangle (about half the products of one matrix product).

    PyTorch has no symmetric rank-k update (BLAS ``syrk``); the Gram matrices of the restricted
    designs (about 1,100 columns on Crash with ``conditioning="all"``) were a third of a Crash
    ``discover`` call. Measured with ``benchmarks/discovery_continuous.py``'s designs (2000 x 1077,
    float32, one thread, another job on the second core): 63 ms in blocks of 180 columns vs 114 ms
    for ``a.T @ a``.
    """
    fa = a.shape[1]
    if fa <= 2 * block:
        return a.T @ a
    at = a.T.contiguous()
    out = torch.empty(fa, fa, dtype=a.dtype)
    for i in range(0, fa, block):
        rows = at[i:i + block] @ a[:, i:]  # block row i, from the diagonal block on
        out[i:i + block, i:] = rows
        out[i:, i:i + block] = rows.T
    return out


def _loo_pvalues(restricted, b, y, return_s: bool = False) -> torch.Tensor:
    """:func:`_cross_fitted_pvalues` with ``n`` folds of one sample (leave-one-out), in closed form.

    ``restricted``: :func:`_loo_restricted` of the shared design ``A``; ``b``: per-pair extra columns
    ``[P, n, fb]``, or ``[1, n, fb]`` when every pair has the same ones (one source); ``y``: per-pair targets ``[P, n, dy]``. A ridge fit with penalty
    ``lam = ridge * (n - 1)`` on the unnormalised Gram matrix is the fit on ``n - 1`` samples of
    :func:`_cross_fitted_pvalues`; its leave-one-out residual is ``e_i / (1 - h_i)``, with ``e`` the
    full-data residual and ``h`` the diagonal of the hat matrix. The full model's hat matrix is the
    restricted one plus ``C S^-1 C^T`` (``C = B - A Gamma``, ``Gamma = (A^T A + lam)^-1 A^T B``,
    ``S = C^T C + lam (I + Gamma^T Gamma)`` the Schur complement of the restricted block), so
    ``h_F = h + k`` with ``k_i = c_i^T S^-1 c_i``, ``e_F = e - g`` with ``g = C S^-1 C^T y``, and the
    leave-one-out improvement is ``delta = g / (1 - h - k) - e k / ((1 - h) (1 - h - k))`` (no
    difference of nearly equal terms). One factorisation of the restricted Gram matrix serves every
    pair and sample.
    """
    chol, q, h, lam = restricted
    p, n, dy = y.shape
    fb = b.shape[-1]
    fa = q.shape[1]
    f64 = torch.float64
    shared = b.shape[0] == 1 and p > 1
    if shared:
        # One source's columns shared by every pair: project them once, then broadcast.
        flat = torch.cat([b[0], y.permute(1, 0, 2).reshape(n, p * dy)], -1)
    else:
        # Both the source's columns and the target, for all pairs: one wide product with Q each way.
        flat = torch.cat([b.expand(p, -1, -1), y], -1).permute(1, 0, 2).reshape(n, p * (fb + dy))
    # ``flat^T Q`` rather than ``Q^T flat``: MKL's float GEMM with the tall ``Q`` as the second,
    # untransposed operand took 0.6x the time at Crash's sizes (2000 x 1077 by 62 columns, one thread).
    proj = (flat.T @ q).T  # [fa, cols] = L^-1 A^T flat, a transposed view
    resid = torch.addmm(flat, q, proj, alpha=-1.0).to(f64)  # the part of flat the restricted model leaves
    coef = torch.linalg.solve_triangular(chol.mT, proj.to(f64), upper=True)  # restricted coefficients of flat
    eye = lam * torch.eye(fb, dtype=f64)
    if shared:
        # Every Gram product the Schur complement needs, from one product each: [C, E]^T [C, E] and
        # [Gamma, beta_R]^T [Gamma, beta_R] hold C^T C, C^T e_k, Gamma^T Gamma and Gamma^T beta_k.
        rr, cc = resid.T @ resid, coef.T @ coef
        c = resid[:, :fb][None]  # [1, n, fb]
        e = resid[:, fb:].reshape(n, p, dy).permute(1, 0, 2)  # [p, n, dy]
        schur = (rr[:fb, :fb] + lam * cc[:fb, :fb] + eye)[None]
        # C^T y = C^T e + lam Gamma^T beta_R (C^T A = lam Gamma^T), without the cancellation of B^T y - ...
        cty = (rr[:fb, fb:] + lam * cc[:fb, fb:]).reshape(fb, p, dy).permute(1, 0, 2)
    else:
        resid = resid.reshape(n, p, fb + dy).permute(1, 0, 2)  # [p, n, fb + dy]
        coef = coef.reshape(fa, p, fb + dy).permute(1, 0, 2)
        rr, cc = resid.transpose(1, 2) @ resid, coef.transpose(1, 2) @ coef  # [p, fb + dy, fb + dy]
        c, e = resid[..., :fb], resid[..., fb:]  # the part of B, resp. y, the restricted model leaves
        schur = rr[:, :fb, :fb] + lam * cc[:, :fb, :fb] + eye
        cty = rr[:, :fb, fb:] + lam * cc[:, :fb, fb:]
    ct = c.transpose(1, 2)
    chol_s = _cholesky(schur)
    g = c @ torch.cholesky_solve(cty, chol_s)  # [p, n, dy]: full minus restricted full-data fit
    w = torch.linalg.solve_triangular(chol_s, ct, upper=False)  # L_S^-1 C^T
    k = (w * w).sum(1)  # [p or 1, n]: the full model's extra leverages
    # 1 - h and 1 - h - k are positive (ridge > 0); the clamp only guards against rounding when a
    # sample is fitted almost exactly (fewer samples than features).
    one_h = (1.0 - h).clamp_min(1e-12)[None, :]
    one_hk = (one_h - k).clamp_min(1e-12)
    r = e / one_h[..., None]
    delta = g / one_hk[..., None] - e * (k / (one_h * one_hk))[..., None]
    s = (r * delta).sum(-1)  # [p, n]: the statistic S_i of every pair and sample
    return s if return_s else _studentised_pvalues(s, n)


def _studentised_pvalues(s: torch.Tensor, n: int) -> torch.Tensor:
    mean = s.mean(1)
    sd = s.std(1, correction=1)
    # A statistic without spread (delta identically 0: nothing to learn from the source) has no
    # evidence against independence.
    ok = sd > 1e-12 * (1.0 + mean.abs())
    # Under independence sum_i S_i is a quadratic form in the noise whose pairs (i, l) from
    # different folds enter twice (delta_i depends on y_l and delta_l on y_i, almost symmetrically),
    # while sum_i S_i^2 counts each once: the variance is up to twice the plug-in estimate.
    t = math.sqrt(n / 2.0) * mean / torch.where(ok, sd, torch.ones_like(sd))
    pv = torch.special.ndtr(-t)
    return torch.where(ok & torch.isfinite(pv), pv, torch.ones_like(pv))


def _cholesky(g: torch.Tensor) -> torch.Tensor:
    chol, info = torch.linalg.cholesky_ex(g)
    if bool((info != 0).any()):  # numerically indefinite: add jitter (ridge > 0 prevents it in exact arithmetic)
        scale = g.diagonal(dim1=-2, dim2=-1).abs().mean(-1)[..., None, None]
        chol, _ = torch.linalg.cholesky_ex(g + 1e-6 * (1.0 + scale) * torch.eye(g.shape[-1], dtype=g.dtype))
    return chol
