"""Constraint-based discovery of the transition causal graph (paper Sec. 3.3, Appendix C.1)."""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from ..graph import CausalGraph, Node, NodeLayout
from .independence import (STATISTICS, TESTS, categorical_pvalues, informative_counts, interaction_parents,
                           screen_state_parents)
from .permutation import energy_pvalues
from .regression import CONDITIONING, conditioning_sets, regression_pvalues

__all__ = ["discover", "independence_pvalues", "categorical_pvalues", "regression_pvalues", "conditioning_sets",
           "TESTS", "STATISTICS", "CATEGORICAL_PAIRS", "DEFAULT_TEST", "CONDITIONING", "interaction_parents",
           "screen_state_parents", "informative_counts", "refine_edges", "REFINE_Z_FEATURES", "rare_event_edges",
           "rare_event_pvalues", "RARE_EVENTS", "RARE_TESTS", "attainable_pvalue", "energy_pvalues"]


CATEGORICAL_PAIRS = ("chi2", "regression")
RARE_EVENTS = ("test", "keep")
RARE_TESTS = ("regression", "permutation", "either")

# Default test: chosen by SHD measured in benchmarks/discovery_accuracy.py (see README, "Discovery"):
# the conditional test recovers parent->child edges that only show through a co-parent's
# intervention, and drops the spurious ones that correlated states produce under a marginal test.
DEFAULT_TEST = "conditional"


def _rows(x: torch.Tensor) -> torch.Tensor:
    """``x`` as a 2-d ``[rows, width]`` tensor; unlike ``reshape(-1, width)`` also for width 0 (a layout
    without action nodes)."""
    return x.reshape(math.prod(x.shape[:-1]), x.shape[-1])


def independence_pvalues(
    data: TensorDictBase,
    layout: NodeLayout,
    *,
    test: str = DEFAULT_TEST,
    statistic: str = "pearson",
    correction: bool = True,
    min_samples: int = 20,
    categorical_pairs: str = "chi2",
    num_features: int = 24,
    z_features: int | None = None,
    folds: int | None = None,
    ridge: float = 1e-3,
    bandwidth: float | None = None,
    generator: torch.Generator | int | None = None,
    conditioning: str = "target",
    block_features: int | None = None,
    return_effect: bool = False,
):
    """p-values ``[M + N, M]`` of the independence of every source at ``t`` and target at ``t + 1``.

    See :func:`discover` for the arguments. With ``return_effect=True`` also the effect sizes of
    the regression test (``regression_pvalues(..., return_effect=True)``), ``inf`` for pairs that
    the chi-square tests decide (no effect-size rule applies to them).
    """
    if test not in TESTS:
        raise ValueError(f"Unknown test {test!r}; expected one of {TESTS}.")
    if statistic not in STATISTICS:
        raise ValueError(f"Unknown statistic {statistic!r}; expected one of {STATISTICS}.")
    if categorical_pairs not in CATEGORICAL_PAIRS:
        raise ValueError(f"Unknown categorical_pairs {categorical_pairs!r}; expected one of {CATEGORICAL_PAIRS}.")
    if conditioning not in CONDITIONING:
        raise ValueError(f"Unknown conditioning {conditioning!r}; expected one of {CONDITIONING}.")
    for key in ("observation", "action", ("next", "observation")):
        if key not in data.keys(True):
            raise KeyError(f"discover needs the key {key!r} in the data; found {sorted(map(str, data.keys(True, True)))}.")
    obs = data.get("observation")
    act = data.get("action")
    nxt = data.get(("next", "observation"))
    layout.check_widths(obs, act, nxt)
    obs, act, nxt = (_rows(x).cpu() for x in (obs, act, nxt))
    n = obs.shape[0]
    if n < min_samples:
        raise ValueError(
            f"discover got {n} transitions, fewer than min_samples={min_samples}: too few for an "
            f"independence test; collect more data or lower min_samples."
        )
    # The chi-square test conditions on the categorical sets of the "target" rule only; conditioning
    # on all other sources (continuous ones among them) is the regression test's.
    chi2 = categorical_pairs == "chi2" and conditioning == "target"
    if layout.all_categorical and categorical_pairs == "chi2" and conditioning != "target":
        raise ValueError(f"conditioning={conditioning!r} needs the regression test: an all-categorical layout "
                         f"uses the chi-square test unless categorical_pairs='regression'.")
    if layout.all_categorical and chi2:
        pvalues = categorical_pvalues(obs, act, nxt, layout, test=test, statistic=statistic, correction=correction)
        return (pvalues, torch.full_like(pvalues, math.inf)) if return_effect else pvalues
    cat_state = [j for j, nd in enumerate(layout.state) if nd.is_categorical]
    use_chi2 = chi2 and bool(cat_state) and all(nd.is_categorical for nd in layout.action)
    mask = torch.ones(layout.num_state + layout.num_action, layout.num_state, dtype=torch.bool)
    if use_chi2:
        cat_rows = cat_state + list(range(layout.num_state, layout.num_state + layout.num_action))
        mask[torch.tensor(cat_rows)[:, None], torch.tensor(cat_state)[None, :]] = False
    pvalues, effect = regression_pvalues(obs, act, nxt, layout, test=test, mask=mask, num_features=num_features,
                                         z_features=z_features, folds=folds, ridge=ridge, bandwidth=bandwidth,
                                         generator=generator, conditioning=conditioning,
                                         block_features=block_features, return_effect=True)
    if use_chi2:
        # Pairs whose source, target and conditioning set are all categorical keep the chi-square
        # test: the sub-layout of the categorical state nodes (and all actions) gives the same
        # conditioning sets as the full layout for those pairs.
        sub = NodeLayout([layout.state[j] for j in cat_state], layout.action)
        cols = torch.cat([torch.arange(sl.start, sl.stop) for sl in (layout.state_slices()[j] for j in cat_state)])
        sub_p = categorical_pvalues(obs[:, cols], act, nxt[:, cols], sub, test=test, statistic=statistic,
                                    correction=correction)
        rows = torch.tensor(cat_state + list(range(layout.num_state, layout.num_state + layout.num_action)))
        pvalues[rows[:, None], torch.tensor(cat_state)[None, :]] = sub_p
        effect[rows[:, None], torch.tensor(cat_state)[None, :]] = math.inf
    return (pvalues, effect) if return_effect else pvalues


# Restricted-model frequencies of the refinement test (``min(REFINE_Z_FEATURES, n / 4)``): the
# conditioning sets are the kept parents (a few nodes), far smaller than "all". Measured on Crash
# (benchmarks/discovery_continuous.py --conditioning all --refine, 2 data sets of 2000 transitions,
# final SHD / added seconds, first level with 512 frequencies): 128 -> 23 / 23 (+1.0 s), 256 -> 19 / 20
# (+2.4 s), 512 -> 20 / 18 (+6.9 s). 128 since the first level's default went to 384 (regression.FEATURE_DEFAULTS):
# the pair 384 / 128 is what reaches >= 100x FCIT's speed with a lower SHD; 384 / 192 gave 29 / 23
# on those two sets at ~0.3 s more.
REFINE_Z_FEATURES = 128


def refine_edges(
    data: TensorDictBase,
    layout: NodeLayout,
    keep: torch.Tensor,
    *,
    eta: float = 0.01,
    num_features: int = 24,
    z_features: int = REFINE_Z_FEATURES,
    ridge: float = 1e-3,
    bandwidth: float | None = None,
    generator: torch.Generator | int | None = None,
    block_features: int | None = None,
    min_effect: float = 0.0,
) -> torch.Tensor:
    """The kept edges ``keep`` ``[M + N, M]`` that stay dependent given the target's other kept parents.

    Each kept ``u -> v`` is tested with the regression test
    (:func:`~torchrl_grader.discovery.regression.regression_pvalues`, the feature sizes of
    ``conditioning="all"`` with ``z_features`` restricted-model frequencies) given
    ``{w : keep[w, v], w != u}``, and kept when its p-value is ``< eta``. By the Markov property a
    non-parent is independent of the target given any superset of the target's parents, so an edge
    removed here was not needed if the first level kept every parent; a true parent stays dependent
    given the others. Only removes edges (the result is a subset of ``keep``); after a first level
    with ``test="marginal"`` it is still a conditional test, on the kept parents. With
    ``min_effect > 0`` an edge must also have an effect size of at least ``min_effect`` (see
    :func:`discover`).

    The other arguments are those of :func:`discover`.
    """
    obs, act, nxt = (_rows(data.get(k)).cpu()
                     for k in ("observation", "action", ("next", "observation")))
    rows = layout.num_state + layout.num_action
    sets = {(i, j): [q for q in range(rows) if keep[q, j] and q != i]
            for i, j in torch.nonzero(keep).tolist()}
    pvalues, effect = regression_pvalues(obs, act, nxt, layout, test="conditional", mask=keep,
                                         num_features=num_features, z_features=z_features, ridge=ridge,
                                         bandwidth=bandwidth, generator=generator, conditioning="all",
                                         block_features=block_features, sets=sets, return_effect=True)
    kept = keep & (pvalues < eta)
    return kept & (effect >= min_effect) if min_effect else kept


def discover(
    data: TensorDictBase,
    layout: NodeLayout,
    *,
    eta: float = 0.01,
    test: str = DEFAULT_TEST,
    statistic: str = "pearson",
    correction: bool = True,
    min_samples: int = 20,
    categorical_pairs: str = "chi2",
    num_features: int = 24,
    z_features: int | None = None,
    folds: int | None = None,
    ridge: float = 1e-3,
    bandwidth: float | None = None,
    generator: torch.Generator | int | None = None,
    screening: bool = False,
    min_informative: int = 0,
    conditioning: str = "target",
    block_features: int | None = None,
    interactions: bool = False,
    refine: bool = False,
    rare_events: str | None = None,
    rare_data: TensorDictBase | None = None,
    rare_slack: float = 0.0,
    rare_test: str = "regression",
    rare_permutations: int = 999,
    min_effect: float = 0.0,
    tied_sources: bool = False,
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
        categorical_pairs (str): in a layout with continuous nodes, ``"chi2"`` (default) keeps the
            chi-square test for the pairs whose source, target and conditioning set are all
            categorical (possible when every action node is categorical); ``"regression"`` uses the
            regression test for every pair (also in an all-categorical layout).
        num_features, z_features, folds, ridge, bandwidth, generator: options of the regression
            test used for every pair that involves a continuous node
            (:func:`~torchrl_grader.discovery.regression.regression_pvalues`): random Fourier
            frequencies of the source (24) and of the conditioning set (default 128, capped at ``n / 16``;
            384 and ``n / 4`` with ``conditioning="all"``),
            cross-fitting folds (default ``None``: leave-one-out, in closed form), ridge penalty
            (1e-3), feature length scale (default 1.0), and the seed or ``torch.Generator`` of the random features and folds (default seed 0: the same
            data give the same graph).
        screening (bool): after the first-level test, remove a state edge ``u -> v`` that another
            kept state parent ``w`` of ``v`` screens off (PC's order-1 step, see
            :func:`~torchrl_grader.discovery.independence.screen_state_parents`; all-categorical
            layouts). Default False.
        conditioning (str): conditioning sets of the regression test. ``"target"`` (default): the
            sets of the categorical conditional test (below). ``"all"``: every candidate ``u -> v``
            given all the other sources (state and action nodes), the leave-one-covariate-out
            (Granger) comparison, which removes edges that a parent omitted from the small sets
            would explain (e.g. Crash's ``car1_vel`` for ``car1_pos'``); it uses every pair's
            regression test (no chi-square sub-test), a larger restricted model and per-source
            features (:data:`~torchrl_grader.discovery.regression.FEATURE_DEFAULTS`), and raises
            on an all-categorical layout unless ``categorical_pairs="regression"``.
        block_features (int, optional): random frequencies of each source node alone, added to
            both models of the regression test (default per ``conditioning``: 0 / 8).
        interactions (bool): after the first-level test, add a state edge ``u -> v`` that shows
            only given a third state node ``w`` (``u_t`` vs ``v_{t+1}`` given ``(v_t, a_t, w_t)``,
            Bonferroni over the ``M - 2`` partners; see
            :func:`~torchrl_grader.discovery.independence.interaction_parents`): two sources that
            act only together, e.g. Unlock's door opens where the agent's row equals the door's
            row, so neither row alone is dependent on the door's next state. Screening does not
            remove the edges this adds (it would: each of the two is independent of the target
            given a third parent). All-categorical layouts, ``test="conditional"``. Default False.
        min_informative (int): keep an edge whose conditional test has seen at least one but fewer
            than this many *events* (samples whose target's next value is not the one its stratum
            usually gives, :func:`~torchrl_grader.discovery.independence.informative_counts`): a
            rare event, e.g. a door that has opened twice, whose causes no test can show yet.
            Targets without any event keep the usual rule. 0 (default) drops every edge without
            significant dependence (the paper's rule). In a layout with continuous nodes the rule
            applies to the categorical targets, with events counted given the target's own current
            value only (samples whose next value is not the most common one after that value), and
            keeps the target's edges from every source that varies in the data: Crash's collision
            node changes only when a pedestrian is hit (about 1 % of the transitions early on), too
            rarely for the regression test to find any of its five parents (docs/crash.md).
        refine (bool): after the first-level test, test every kept edge ``u -> v`` again with the
            regression test, given the *other kept parents* of ``v`` (a second, PC-style level,
            :func:`refine_edges`), and drop it unless it is still dependent. If the first level
            kept every parent of ``v``, a non-parent is independent of ``v_{t+1}`` given the others,
            and the smaller conditioning set lets the restricted model fit the target far better
            than a set of every other source does, so fewer edges are kept for dependence that the
            restricted model merely failed to fit. It only removes edges. Layouts with continuous
            nodes (or ``categorical_pairs="regression"``). Measured on Crash with
            ``conditioning="all"`` (docs/discovery.md): SHD 35 / 36 / 28 -> 26 / 22 / 25 on three data sets.
            Default False.
        rare_events (str, optional): what ``min_informative`` does to a rare categorical target
            (at least one but fewer than ``min_informative`` events) in a layout with continuous
            nodes. ``"test"`` (the default there): its column is tested with the small conditioning
            sets of ``conditioning="target"`` (the target's own current value and the actions) on
            ``data`` plus the target's events in ``rare_data``, whatever ``conditioning`` is, and
            is not refined (:func:`rare_event_pvalues`). ``"keep"``: an edge from every source that
            varies (:func:`rare_event_edges`, the rule before 2026-12-18). All-categorical layouts
            have only ``"keep"`` (their rule keeps edges whose chi-square strata saw too few events).
            Why: on Crash's collision node (about 1 % hits in 2000 transitions) the leave-one-covariate-out test
            (``conditioning="all"``) and ``refine`` find at most 2 of its 5 parents, because each
            parent is largely redundant given the others (the car's and the pedestrian's positions and
            velocities meet only together), while the small sets find all 5 (``car1_act``, a
            proxy through the scripted expert, in 2 of 4 data sets, 23-25 hits each); keeping every
            source instead took an oracle-graph run from 20 / 30 to 2 / 30 (docs/crash.md).
        rare_data (TensorDictBase, optional): more transitions (e.g. a replay buffer's older ones)
            for the rare targets' tests: each is tested on every one of its *events* (next value not
            the most common one after its current value) in ``data`` and ``rare_data``, plus as many
            non-events as ``data`` holds, drawn from both (a case-control sample, which leaves the
            target's conditional independences unchanged; :func:`rare_event_pvalues`). Only with
            ``rare_events="test"``; the rest of the graph uses ``data`` alone.
        rare_slack (float): with ``rare_events="test"``, a rare target with ``k`` events keeps
            the sources whose p-value is below ``max(eta, rare_slack * attainable_pvalue(k))``
            instead of ``eta``. With ``k`` events the test's p-value cannot go much below
            ``Phi(-sqrt(k / 2))`` (:func:`attainable_pvalue`: 0.057 at 5 events), so below ~11
            events no source can pass ``eta = 0.01`` and the target would read nothing. The slack
            keeps the sources with the strongest evidence the data can give: many of them at 1-2
            events (near the keep-every-source rule), fewer as events accumulate, and from
            ``k`` with ``rare_slack * Phi(-sqrt(k / 2)) < eta`` (14 events at slack 2) the level is
            ``eta``. Default 0 (off). Measured on Crash data sets 0-3 with 1 / 2 / 5 / 10 / 15 of
            their hits kept, true parents (of 20) / non-parents kept at slack 2: 10 / 11, 14 / 11,
            15 / 1, 11 / 0, 15 / 0; without slack 0 / 0 up to 5 hits (docs/discovery.md, "Rare events with
            continuous nodes").
        rare_test (str): with ``rare_events="test"``, the test of a rare target's sources:
            ``"regression"`` (default; the regression test given the target's current value and the
            actions) or ``"permutation"`` (an energy-distance two-sample test of the sources' values
            at the events against the other rows, event labels permuted within the target's current
            value; :func:`~torchrl_grader.discovery.permutation.energy_pvalues`). The permutation
            test has no floor but ``1 / (1 + rare_permutations)`` on its p-value, so it can find a
            source from a handful of events, but it does not condition on the actions (the
            target's own row keeps the regression test). With it, ``rare_slack`` scales that floor
            (``max(eta, rare_slack / (1 + rare_permutations))``: ``eta`` at the defaults).
            ``"either"``: a source passes if either test passes at its level (the regression
            test's with ``rare_slack``): the slack's guesses while there are one or two events, the
            permutation test's power from a few more. See :func:`rare_event_pvalues` and docs/discovery.md,
            "Rare events with continuous nodes".
        rare_permutations (int): label permutations of ``rare_test="permutation"`` (default 999).

        min_effect (float): with the regression test (pairs that involve a continuous node), an
            edge must also have an *effect size* of at least ``min_effect``: the estimated share of
            the target's variance (per standardised column) that the source explains beyond the
            conditioning set on held-out samples (``regression_pvalues(..., return_effect=True)``),
            at the first level and in ``refine``; the rare-event columns of ``rare_events="test"``
            and the chi-square pairs are not affected. ``p < eta`` says that there is a dependence;
            on deterministic dynamics (Crash) any misfit of the restricted model is a "dependence"
            that a correlated non-parent can explain, with n = 2000 at p far below ``eta`` but with
            a tiny effect. Default 0 (off: the paper's rule). Measured on Crash (docs/discovery.md,
            "Discovery", "Effect sizes").
        tied_sources (bool): with tied node groups, the result is ``CausalGraph.tied(sources=True)``:
            an untied target that reads one instance of a tied type reads every instance (Crash's
            ego brakes for either pedestrian; Crash-C's training data never show the second one).
            Default False (:meth:`CausalGraph.tied`, target instances only).

    Tests. All-categorical layouts use the chi-square tests of
    :mod:`~torchrl_grader.discovery.independence` (unchanged). Any pair that involves a continuous
    node (source, target or conditioning set) uses the cross-fitted ridge regression test of
    :mod:`~torchrl_grader.discovery.regression`: categorical nodes enter it as one-hot columns, and
    a categorical target is regressed as its one-hot vector. The conditioning sets are those of the
    categorical conditional test: ``(v_t, a_t)`` for state ``u -> v``, ``a_t`` for ``v -> v``, ``v_t``
    for action ``a -> v``; none with ``test="marginal"``.

    Degenerate data never gives NaN: a constant column or an empty stratum contributes no degree
    of freedom, and a test with none has p-value 1 (no edge); in the regression test a constant
    source or target, or a statistic without spread, has p-value 1.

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
    if rare_events is None:
        rare_events = "keep" if layout.all_categorical else "test"
    if rare_events not in RARE_EVENTS:
        raise ValueError(f"Unknown rare_events {rare_events!r}; expected one of {RARE_EVENTS}.")
    if layout.all_categorical and rare_events != "keep":
        raise ValueError("rare_events='test' needs a layout with continuous nodes; an all-categorical layout keeps the "
                         "edges of rare chi-square strata (rare_events='keep').")
    if rare_data is not None and rare_events != "test":
        raise ValueError("rare_data is used only with rare_events='test'.")
    if not isinstance(rare_slack, (int, float)) or isinstance(rare_slack, bool) or rare_slack < 0:
        raise ValueError(f"rare_slack must be a number >= 0, got {rare_slack!r}.")
    if rare_slack and rare_events != "test":
        raise ValueError("rare_slack is used only with rare_events='test'.")
    if rare_test not in RARE_TESTS:
        raise ValueError(f"Unknown rare_test {rare_test!r}; expected one of {RARE_TESTS}.")
    if rare_test != "regression" and rare_events != "test":
        raise ValueError("rare_test is used only with rare_events='test'.")
    if isinstance(rare_permutations, bool) or not isinstance(rare_permutations, int) or rare_permutations < 1:
        raise ValueError(f"rare_permutations must be an int >= 1, got {rare_permutations!r}.")
    if refine and layout.all_categorical and categorical_pairs == "chi2":
        raise ValueError("refine needs the regression test: an all-categorical layout uses the chi-square "
                         "test unless categorical_pairs='regression' (screening is its order-1 step).")
    if (not isinstance(min_effect, (int, float)) or isinstance(min_effect, bool) or not math.isfinite(min_effect)
            or min_effect < 0):
        raise ValueError(f"min_effect must be a finite number >= 0, got {min_effect!r}.")
    if min_effect and layout.all_categorical and categorical_pairs == "chi2":
        raise ValueError("min_effect needs the regression test: an all-categorical layout uses the chi-square "
                         "test unless categorical_pairs='regression'.")
    if not isinstance(tied_sources, bool):
        raise ValueError(f"tied_sources must be True or False, got {tied_sources!r}.")
    pvalues, effect = independence_pvalues(
        data, layout, test=test, statistic=statistic, correction=correction, min_samples=min_samples,
        categorical_pairs=categorical_pairs, num_features=num_features, z_features=z_features, folds=folds,
        ridge=ridge, bandwidth=bandwidth, generator=generator, conditioning=conditioning,
        block_features=block_features, return_effect=True,
    )
    keep = pvalues < eta
    if min_effect:
        keep &= effect >= min_effect
    if refine:
        keep = refine_edges(data, layout, keep, eta=eta, num_features=num_features, ridge=ridge,
                            bandwidth=bandwidth, generator=generator, block_features=block_features,
                            min_effect=min_effect)
    if not isinstance(min_informative, int) or isinstance(min_informative, bool) or min_informative < 0:
        raise ValueError(f"min_informative must be an int >= 0, got {min_informative!r}.")
    if min_informative and not (screening or interactions) and not layout.all_categorical:
        if rare_events == "keep":
            keep = keep | rare_event_edges(data, layout, min_informative)
        else:
            rare_keep = None
            for one in (("regression", "permutation") if rare_test == "either" else (rare_test,)):
                rare_p, events = rare_event_pvalues(data, layout, min_informative, rare_data=rare_data,
                                                    num_features=num_features, ridge=ridge, bandwidth=bandwidth,
                                                    generator=generator, return_events=True, test=one,
                                                    permutations=rare_permutations)
                rare_cols = torch.isfinite(rare_p).all(0)
                # With few events the regression test cannot reach eta (attainable_pvalue); rare_slack > 0
                # keeps the sources whose p-value is within that factor of the attainable one instead.
                # The permutation test's floor is 1 / (1 + permutations) at any number of events.
                floor = (attainable_pvalue(events) if one == "regression"
                         else torch.full(events.shape, 1.0 / (1 + rare_permutations), dtype=torch.float64))
                level = torch.clamp(rare_slack * floor, min=float(eta))
                passed = rare_p < level
                rare_keep = passed if rare_keep is None else rare_keep | passed
            keep[:, rare_cols] = rare_keep[:, rare_cols]
    elif screening or min_informative or interactions:
        if not layout.all_categorical or test != "conditional":
            raise ValueError("screening, min_informative and interactions need an all-categorical layout and "
                             "test='conditional'.")
        obs, act, nxt = (_rows(data.get(k)).cpu()
                         for k in ("observation", "action", ("next", "observation")))
        added = torch.zeros_like(keep)
        if interactions:
            # Tested on the first-level edges, so that an edge screening removes (a proxy) is not
            # found again through a partner.
            added = interaction_parents(obs, act, nxt, layout, keep, eta=eta, statistic=statistic)[0] & ~keep
        if screening:
            keep = screen_state_parents(obs, act, nxt, layout, keep, eta=eta, statistic=statistic)
        keep = keep | added
        if min_informative:
            # Too little evidence either way: keep the edge (a rare event, e.g. a door that opened
            # twice, must not lose its causes before the data can show them).
            events = informative_counts(obs, act, nxt, layout)
            keep = keep | ((events > 0) & (events < min_informative))
    graph = CausalGraph(layout, keep)
    # Instances of a tied node type share their mechanism: each gets the union of their parent
    # sets (an object absent from the data, e.g. a second door, inherits the first one's).
    return graph.tied(sources=tied_sources) if layout.tied else graph


def rare_event_edges(data: TensorDictBase, layout: NodeLayout, min_events: int) -> torch.Tensor:
    """Edges ``[M + N, M]`` that ``min_informative`` keeps in a layout with continuous nodes: for
    every categorical target with at least one but fewer than ``min_events`` *events* (samples
    whose next value differs from the most common next value after the same current value), an
    edge from every source whose value varies in ``data``; nothing for continuous targets.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import Node, NodeLayout
        >>> layout = NodeLayout([Node("x", 1, "continuous"), Node("hit", 2)], [Node("a", 1, "continuous")])
        >>> x = torch.linspace(0, 1, 100)[:, None]
        >>> hit = torch.zeros(100, dtype=torch.long)
        >>> nxt_hit = (x[:, 0] > 0.97).long()  # 3 events
        >>> onehot = lambda v: torch.nn.functional.one_hot(v, 2).float()
        >>> data = TensorDict({"observation": torch.cat([x, onehot(hit)], -1), "action": x,
        ...                    ("next", "observation"): torch.cat([x, onehot(nxt_hit)], -1)}, [100])
        >>> rare_event_edges(data, layout, 10)[:, 1].tolist()  # hit's column; hit itself is constant
        [True, False, True]
    """
    obs, act, nxt = (_rows(data.get(k)) for k in ("observation", "action", ("next", "observation")))
    m = layout.num_state
    varies = []
    for flat, nodes in ((obs, layout.state), (act, layout.action)):
        start = 0
        for nd in nodes:
            block = flat[:, start:start + nd.size]
            varies.append(bool((block != block[:1]).any()))
            start += nd.size
    varies = torch.tensor(varies, dtype=torch.bool)
    keep = torch.zeros(m + layout.num_action, m, dtype=torch.bool)
    start = 0
    for j, nd in enumerate(layout.state):
        if nd.is_categorical:
            k = nd.size
            cur = obs[:, start:start + k].argmax(-1)
            new = nxt[:, start:start + k].argmax(-1)
            counts = torch.bincount(cur * k + new, minlength=k * k).view(k, k)
            events = int((counts.sum(-1) - counts.amax(-1)).sum())
            if 0 < events < min_events:
                keep[:, j] = varies
        start += nd.size
    return keep


def _flat(data: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return tuple(_rows(data.get(k)).cpu()
                 for k in ("observation", "action", ("next", "observation")))


def _blocks(flat: torch.Tensor, nodes) -> list[torch.Tensor]:
    """The column block of every node of ``nodes`` in the flat rows ``flat``."""
    out, start = [], 0
    for nd in nodes:
        out.append(flat[:, start:start + nd.size])
        start += nd.size
    return out


def _event_rows(obs: torch.Tensor, nxt: torch.Tensor, start: int, k: int, modal: torch.Tensor) -> torch.Tensor:
    """Rows whose categorical block ``[start, start + k)`` moves to another value than ``modal[current]``."""
    cur = obs[:, start:start + k].argmax(-1)
    return nxt[:, start:start + k].argmax(-1) != modal[cur]


def rare_event_pvalues(
    data: TensorDictBase,
    layout: NodeLayout,
    min_events: int,
    *,
    rare_data: TensorDictBase | None = None,
    num_features: int = 24,
    ridge: float = 1e-3,
    bandwidth: float | None = None,
    generator: torch.Generator | int | None = None,
    return_events: bool = False,
    test: str = "regression",
    permutations: int = 999,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """p-values ``[M + N, M]`` of the rare categorical targets' columns (``discover(rare_events="test")``).

    A categorical target of a layout with continuous nodes is *rare* when ``data`` and ``rare_data``
    together hold at least one but fewer than ``min_events`` of its events (rows whose next value is
    not the most common next value after the same current value in ``data``). Its column is tested
    with :func:`~torchrl_grader.discovery.regression.regression_pvalues` (``conditioning="target"``:
    state ``u -> v`` given ``(v_t, a_t)``, ``v -> v`` given ``a_t``, action ``a -> v`` given ``v_t``)
    on ``data``, or, with ``rare_data``, on a case-control sample of both: every event of the
    target, and as many of their non-events as ``data`` holds, drawn uniformly (seeded by
    ``generator``). Selecting rows on the target's current and next values keeps every conditional
    independence of the target given a set that holds its current value (the law of the sources
    given those values is unchanged), so the test stays valid on the sample and gains power with
    every event. Columns of the other targets are NaN. With ``return_events``, also the events
    counted per target (``[M]``, int64; 0 for continuous targets).

    ``test="permutation"``: every source but the target itself is tested instead by the
    energy-distance permutation test of :func:`~torchrl_grader.discovery.permutation.energy_pvalues`
    on the same rows: the source's values on the event rows against the other rows, labels
    permuted ``permutations`` times within the target's current value. It conditions on the
    target's current value only (not on the actions) and its p-value has no floor but
    ``1 / (1 + permutations)``, where the regression test's is about ``Phi(-sqrt(k / 2))`` at ``k``
    events (:func:`attainable_pvalue`). The target's own row keeps the regression test (given the
    actions): within a stratum of its current value it is constant.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import Node, NodeLayout
        >>> layout = NodeLayout([Node("x", 1, "continuous"), Node("z", 1, "continuous"), Node("hit", 2)],
        ...                     [Node("a", 1, "continuous")])
        >>> g = torch.Generator().manual_seed(0)
        >>> x, z, a = torch.randn(3, 3000, 1, generator=g)
        >>> hit = torch.zeros(3000, dtype=torch.long)
        >>> nxt_hit = (x[:, 0] > 2.3).long()  # about 1 % events, caused by x only
        >>> onehot = lambda v: torch.nn.functional.one_hot(v, 2).float()
        >>> data = TensorDict({"observation": torch.cat([x, z, onehot(hit)], -1), "action": a,
        ...                    ("next", "observation"): torch.cat([x, z, onehot(nxt_hit)], -1)}, [3000])
        >>> p = rare_event_pvalues(data, layout, 100)
        >>> (p[:, 2] < 0.01).tolist()  # x, z, hit, a -> hit
        [True, False, False, False]
    """
    if test not in ("regression", "permutation"):
        raise ValueError(f"Unknown test {test!r}; expected 'regression' or 'permutation'.")
    obs, act, nxt = _flat(data)
    m, na = layout.num_state, layout.num_action
    pvalues = torch.full((m + na, m), float("nan"), dtype=torch.float64)
    counted = torch.zeros(m, dtype=torch.long)
    if layout.all_categorical:
        return (pvalues, counted) if return_events else pvalues
    extra = _flat(rare_data) if rare_data is not None else None
    if not isinstance(min_events, int) or isinstance(min_events, bool) or min_events < 1:
        raise ValueError(f"min_events must be an int >= 1, got {min_events!r}.")
    # The controls' draw has its own generator (seeded like the test's), so the test's random
    # features do not depend on whether rare_data was given.
    gen = torch.Generator().manual_seed(generator if isinstance(generator, int) else 0)
    start = 0
    for j, nd in enumerate(layout.state):
        if not nd.is_categorical:
            start += nd.size
            continue
        k = nd.size
        cur = obs[:, start:start + k].argmax(-1)
        new = nxt[:, start:start + k].argmax(-1)
        counts = torch.bincount(cur * k + new, minlength=k * k).view(k, k)
        modal = counts.argmax(-1)
        events = int((counts.sum(-1) - counts.amax(-1)).sum())
        rows = (obs, act, nxt)
        if extra is not None and extra[0].shape[0]:
            # Case-control sample of data + rare_data: every event, and as many non-events as
            # ``data`` has, drawn uniformly from both (controls from the window alone would
            # compare older events with newer non-events: a change of policy would show as
            # dependence).
            pooled = tuple(torch.cat([mine, theirs]) for mine, theirs in zip(rows, extra))
            is_event = _event_rows(pooled[0], pooled[2], start, k, modal)
            events = int(is_event.sum())
            controls = torch.nonzero(~is_event).flatten()
            n_controls = obs.shape[0] - int(_event_rows(obs, nxt, start, k, modal).sum())
            controls = controls[torch.randperm(controls.numel(), generator=gen)[:n_controls]]
            pick = torch.cat([torch.nonzero(is_event).flatten(), controls]).sort().values
            rows = tuple(t[pick] for t in pooled)
        if 0 < events < min_events:
            mask = torch.zeros(m + na, m, dtype=torch.bool)
            mask[:, j] = True
            if test == "permutation":
                mask[:, j] = False
                mask[j, j] = True
            col = regression_pvalues(*rows, layout, test="conditional", mask=mask, num_features=num_features,
                                     ridge=ridge, bandwidth=bandwidth, generator=generator, conditioning="target")
            pvalues[:, j] = col[:, j]
            if test == "permutation":
                r_obs, r_act, r_nxt = rows
                cur = r_obs[:, start:start + k].argmax(-1)
                is_event = _event_rows(r_obs, r_nxt, start, k, modal)
                blocks = _blocks(r_obs, layout.state) + _blocks(r_act, layout.action)
                others = [i for i in range(m + na) if i != j]
                perm_p = energy_pvalues([blocks[i] for i in others], is_event, cur, permutations=permutations,
                                        generator=generator)
                pvalues[others, j] = perm_p
        counted[j] = events
        start += nd.size
    return (pvalues, counted) if return_events else pvalues


def attainable_pvalue(events: torch.Tensor | int) -> torch.Tensor:
    """About the smallest p-value the regression test can give a target with ``events`` events.

    Its statistic is the studentised mean of per-sample terms (``T = sqrt(n / 2) mean / sd``); when
    only ``k`` samples carry it, equally, ``T = sqrt(k / 2)`` whatever ``n``, so ``p >= Phi(-sqrt(k / 2))``:
    0.24 at 1 event, 0.057 at 5, 0.013 at 10, below 0.01 from 11 on. Unequal terms give larger
    p-values. Used by ``discover(rare_slack=...)``.

    Examples:
        >>> [round(float(p), 3) for p in attainable_pvalue(torch.tensor([1, 5, 10, 20]))]
        [0.24, 0.057, 0.013, 0.001]
    """
    k = torch.as_tensor(events, dtype=torch.float64)
    return torch.special.ndtr(-torch.sqrt(k / 2.0))
