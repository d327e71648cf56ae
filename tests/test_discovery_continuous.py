import pytest
import torch
from tensordict import TensorDict

from synthetic import random_graph, synthetic_transitions
from torchrl_grader import CausalGraph, Node, NodeLayout, discover
from torchrl_grader.discovery import independence_pvalues, regression_pvalues

ETA = 0.01


@pytest.fixture(autouse=True)
def _one_thread():
    # Many small batched solves: on a shared 2-core machine, intra-op threads mostly contend.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _pvalues(data, layout, **kwargs):
    return regression_pvalues(data["observation"], data["action"], data["next", "observation"], layout, **kwargs)


def _self_and_action_graph(m):
    """Continuous states whose only parents are themselves and the action: every state u -> v
    (u != v) is conditionally independent of v' given (v, a), although u, v and a are correlated."""
    layout = NodeLayout([Node(f"s{i}", 1, "continuous") for i in range(m)], [Node("a", 2, "continuous")])
    adj = torch.zeros(m + 1, m, dtype=torch.bool)
    adj[torch.arange(m), torch.arange(m)] = True
    adj[m] = True
    return layout, CausalGraph(layout, adj)


def test_calibrated_false_positive_rate_and_power():
    layout, graph = _self_and_action_graph(8)
    null, alt = [], []
    for rep in range(40):
        data = synthetic_transitions(layout, graph, 400, seed=rep, noise=0.5)
        p = _pvalues(data, layout, generator=rep)
        null.append(p[~graph.adjacency])
        alt.append(p[graph.adjacency])
    null, alt = torch.cat(null), torch.cat(alt)
    assert null.numel() == 40 * 56
    fpr = (null < ETA).double().mean().item()
    assert 0.005 <= fpr <= 0.02, fpr  # measured 0.0125 (28 of 2240, n = 400, leave-one-out; 2026-12-22)
    # Under independence the p-values are not piled up at 1 (the naive held-out error test would be).
    assert 0.02 <= (null < 0.05).double().mean().item() <= 0.10  # measured 0.075
    assert (alt < ETA).double().mean().item() >= 0.85


@pytest.mark.slow
@pytest.mark.parametrize("n,reps", [(1000, 20), (2000, 10)])
def test_calibration_holds_at_larger_samples(n, reps):
    """The restricted model's size grows with n (n / 16 frequencies): the false-positive rate stays
    in the window at the sizes a discovery window holds (measured with leave-one-out on 2026-12-22:
    0.80 % and 0.89 %, power 99.1 % and 100 %)."""
    layout, graph = _self_and_action_graph(8)
    null, alt = [], []
    for rep in range(reps):
        data = synthetic_transitions(layout, graph, n, seed=rep, noise=0.5)
        p = _pvalues(data, layout, generator=rep)
        null.append(p[~graph.adjacency])
        alt.append(p[graph.adjacency])
    fpr = (torch.cat(null) < ETA).double().mean().item()
    assert 0.005 <= fpr <= 0.02, fpr
    assert (torch.cat(alt) < ETA).double().mean().item() >= 0.95


@pytest.mark.slow
def test_conditioning_on_all_sources_calibration_and_power():
    """conditioning="all" (every other source in the conditioning set) at the size of a discovery
    window: measured false-positive rate 1.25 % (7 of 560) at eta = 0.01, 7.9 % at 0.05, power 100 %
    (0.36 % / 6.8 % with the earlier 512 restricted frequencies)."""
    layout, graph = _self_and_action_graph(8)
    null, alt = [], []
    for rep in range(10):
        data = synthetic_transitions(layout, graph, 2000, seed=rep, noise=0.5)
        p = _pvalues(data, layout, generator=rep, conditioning="all")
        null.append(p[~graph.adjacency])
        alt.append(p[graph.adjacency])
    null, alt = torch.cat(null), torch.cat(alt)
    assert (null < ETA).double().mean().item() <= 0.02
    assert 0.02 <= (null < 0.05).double().mean().item() <= 0.10
    assert (alt < ETA).double().mean().item() >= 0.95


def test_conditioning_sets_all_sources():
    from torchrl_grader.discovery import conditioning_sets

    layout = NodeLayout([Node("x", 1, "continuous"), Node("c", 3)], [Node("a", 2, "continuous")])
    target = conditioning_sets(layout)
    assert target[0, 1] == [1, 2] and target[1, 1] == [2] and target[2, 1] == [1]
    every = conditioning_sets(layout, conditioning="all")
    assert every[0, 1] == [1, 2] and every[1, 1] == [0, 2] and every[2, 0] == [0, 1]
    assert all(v == [] for v in conditioning_sets(layout, "marginal", "all").values())
    with pytest.raises(ValueError, match="Unknown conditioning"):
        conditioning_sets(layout, conditioning="some")


def test_conditioning_on_all_sources_removes_edges_through_an_omitted_parent():
    # y' depends on v only; x is a noisy copy of v. Given (y, a) x predicts y' (through v): the
    # "target" sets keep the false edge x -> y, conditioning on all sources (v among them) drops it.
    layout = NodeLayout([Node("v", 1, "continuous"), Node("x", 1, "continuous"), Node("y", 1, "continuous")],
                        [Node("a", 1, "continuous")])
    g = torch.Generator().manual_seed(0)
    n = 1500
    v = torch.randn(n, 1, generator=g)
    x = v + 0.3 * torch.randn(n, 1, generator=g)
    y, a = torch.randn(n, 1, generator=g), torch.randn(n, 1, generator=g)
    nxt = torch.cat([v + 0.5 * torch.randn(n, 1, generator=g), x + 0.5 * torch.randn(n, 1, generator=g),
                     torch.sin(2 * v) + 0.3 * torch.randn(n, 1, generator=g)], -1)
    data = TensorDict({"observation": torch.cat([v, x, y], -1), "action": a, ("next", "observation"): nxt}, [n])
    assert _pvalues(data, layout)[1, 2] < ETA
    p = _pvalues(data, layout, conditioning="all")
    assert p[1, 2] > ETA and p[0, 2] < ETA


def _proxy_data(n=1500, seed=0):
    """y' depends on v only; x is a noisy copy of v (a proxy of the parent)."""
    layout = NodeLayout([Node("v", 1, "continuous"), Node("x", 1, "continuous"), Node("y", 1, "continuous")],
                        [Node("a", 1, "continuous")])
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, 1, generator=g)
    x = v + 0.3 * torch.randn(n, 1, generator=g)
    y, a = torch.randn(n, 1, generator=g), torch.randn(n, 1, generator=g)
    nxt = torch.cat([v + 0.5 * torch.randn(n, 1, generator=g), x + 0.5 * torch.randn(n, 1, generator=g),
                     torch.sin(2 * v) + 0.3 * torch.randn(n, 1, generator=g)], -1)
    return TensorDict({"observation": torch.cat([v, x, y], -1), "action": a, ("next", "observation"): nxt}, [n]), layout


def test_refine_drops_a_proxy_edge_given_the_other_kept_parents():
    from torchrl_grader.discovery import refine_edges

    data, layout = _proxy_data()
    first = discover(data, layout)  # the "target" sets (y, a) keep the proxy x -> y
    assert first.adjacency[1, 2] and first.adjacency[0, 2]
    refined = discover(data, layout, refine=True)
    assert not refined.adjacency[1, 2] and refined.adjacency[0, 2]  # x -> y given v: gone; v -> y given x: kept
    assert not (refined.adjacency & ~first.adjacency).any()  # only removes edges
    assert torch.equal(refine_edges(data, layout, first.adjacency), refined.adjacency)
    # on a random mixed graph the refinement keeps the true edges the first level found
    mixed = NodeLayout([Node("p", 2, "continuous"), Node("c", 3), Node("q", 1, "continuous")],
                       [Node("a", 2, "continuous"), Node("b", 2)])
    true = random_graph(mixed, p_edge=0.35, seed=4)
    mdata = synthetic_transitions(mixed, true, 1500, seed=1, correlation=0.0)
    one, two = (discover(mdata, mixed, conditioning="all", refine=r).adjacency for r in (False, True))
    assert not (two & ~one).any() and not ((one & true.adjacency) & ~two).any()


def test_refine_errors_and_explicit_sets():
    from test_discovery import synthetic

    cat_data, cat_layout, _ = synthetic(500, seed=0)
    with pytest.raises(ValueError, match="refine needs the regression test"):
        discover(cat_data, cat_layout, refine=True)
    data, layout = _proxy_data(400)
    mask = torch.zeros(4, 3, dtype=torch.bool)
    mask[1, 2] = True
    p_given_v = _pvalues(data, layout, mask=mask, sets={(1, 2): [0]})
    assert p_given_v[1, 2] > ETA and _pvalues(data, layout, mask=mask, sets={(1, 2): [3]})[1, 2] < ETA
    assert (p_given_v[~mask] == 1).all()
    with pytest.raises(ValueError, match="no conditioning set for the tested pair \\(1, 2\\)"):
        _pvalues(data, layout, mask=mask, sets={})
    with pytest.raises(ValueError, match="not the source 1"):
        _pvalues(data, layout, mask=mask, sets={(1, 2): [1, 0]})


def test_conditioning_on_all_sources_mixed_layout():
    # Categorical targets (one-hot regression) with continuous and categorical sources.
    layout = NodeLayout([Node("p", 2, "continuous"), Node("c", 3), Node("q", 1, "continuous")],
                        [Node("a", 2, "continuous"), Node("b", 2)])
    true = random_graph(layout, p_edge=0.35, seed=4)
    data = synthetic_transitions(layout, true, 1500, seed=1, correlation=0.0)
    est = discover(data, layout, conditioning="all")
    assert est.metrics(true)["shd"] <= 2
    p = independence_pvalues(data, layout, conditioning="all")
    assert torch.isfinite(p).all() and ((p >= 0) & (p <= 1)).all()
    assert not torch.equal(p, independence_pvalues(data, layout))


def test_conditioning_all_needs_the_regression_test_on_categorical_layouts():
    from test_discovery import synthetic

    data, layout, _ = synthetic(500, seed=0)
    with pytest.raises(ValueError, match="needs the regression test"):
        discover(data, layout, conditioning="all")
    with pytest.raises(ValueError, match="Unknown conditioning"):
        discover(data, layout, conditioning="every")
    g = discover(data, layout, conditioning="all", categorical_pairs="regression")
    assert g.adjacency.shape == (layout.num_state + layout.num_action, layout.num_state)


def test_naive_error_difference_would_be_conservative():
    # The design choice the module docstring argues: a t-test of the held-out error difference
    # finds no false positive at all, i.e. it is far from calibrated; ours has mean ~0 under the null.
    layout, graph = _self_and_action_graph(6)
    data = synthetic_transitions(layout, graph, 600, seed=3, noise=0.5)
    p = _pvalues(data, layout)
    null = p[~graph.adjacency]
    assert 0.2 < null.median() < 0.8


def test_power_on_weak_dependence():
    layout = NodeLayout([Node("x", 1, "continuous"), Node("y", 2, "continuous")], [Node("a", 1, "continuous")])
    g = torch.Generator().manual_seed(0)
    n = 600
    s, a = torch.randn(n, 3, generator=g), torch.randn(n, 1, generator=g)
    x_next = s[:, :1] + 0.5 * torch.sin(2 * a) + torch.randn(n, 1, generator=g)  # weak action effect
    y_next = s[:, 1:] + 0.4 * s[:, :1] * a + torch.randn(n, 2, generator=g)  # only through an interaction
    data = TensorDict({"observation": s, "action": a, ("next", "observation"): torch.cat([x_next, y_next], -1)}, [n])
    p = _pvalues(data, layout)
    assert p[2, 0] < ETA  # a -> x
    assert p[0, 1] < ETA  # x -> y, seen only through x * a
    assert p[1, 0] > ETA  # y -> x is absent


def test_recovers_known_mixed_graph():
    layout = NodeLayout([Node("p", 2, "continuous"), Node("c", 3), Node("q", 1, "continuous"), Node("k", 4)],
                        [Node("a", 3)])
    true = random_graph(layout, p_edge=0.3, seed=1)
    data = synthetic_transitions(layout, true, 2000, seed=0, correlation=0.0)
    for mode in ("chi2", "regression"):
        m = discover(data, layout, categorical_pairs=mode).metrics(true)
        assert m["shd"] <= 1, (mode, m)


def test_mixed_layout_with_continuous_action_end_to_end():
    layout = NodeLayout([Node("p", 2, "continuous"), Node("c", 3), Node("q", 1, "continuous")],
                        [Node("a", 2, "continuous"), Node("b", 2)])
    true = random_graph(layout, p_edge=0.35, seed=4)
    data = synthetic_transitions(layout, true, 1500, seed=1, correlation=0.0)
    est = discover(data, layout)
    assert est.layout == layout and est.adjacency.shape == (5, 3)
    assert est.metrics(true)["shd"] <= 2
    p = independence_pvalues(data, layout)
    assert torch.isfinite(p).all() and ((p >= 0) & (p <= 1)).all()


def test_all_categorical_layout_unchanged_by_default():
    from test_discovery import synthetic

    data, layout, _ = synthetic(1000, seed=2, policy_dependent=True)
    from torchrl_grader.discovery import categorical_pvalues

    ref = categorical_pvalues(data["observation"], data["action"], data["next", "observation"], layout)
    assert torch.equal(independence_pvalues(data, layout), ref)
    reg = independence_pvalues(data, layout, categorical_pairs="regression")
    assert not torch.equal(reg, ref) and torch.isfinite(reg).all()


def test_deterministic_by_seed():
    layout, graph = _self_and_action_graph(3)
    data = synthetic_transitions(layout, graph, 300, seed=0)
    p0 = _pvalues(data, layout, generator=7)
    assert torch.equal(p0, _pvalues(data, layout, generator=7))
    assert torch.equal(p0, _pvalues(data, layout, generator=torch.Generator().manual_seed(7)))
    assert not torch.equal(p0, _pvalues(data, layout, generator=8))
    assert torch.equal(discover(data, layout).adjacency, discover(data, layout).adjacency)


def test_degenerate_inputs_give_defined_results():
    layout = NodeLayout([Node("x", 2, "continuous"), Node("y", 1, "continuous")], [Node("a", 1, "continuous")])
    n = 40
    g = torch.Generator().manual_seed(0)
    obs = torch.cat([torch.zeros(n, 1), torch.randn(n, 2, generator=g)], -1)  # a constant column
    act = torch.ones(n, 1)  # a constant action
    nxt = torch.cat([torch.randn(n, 2, generator=g), torch.full((n, 1), 3.0)], -1)  # a constant target
    data = TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [n])
    p = independence_pvalues(data, layout)
    assert torch.isfinite(p).all()
    assert (p[2] == 1).all() and (p[:, 1] == 1).all()
    # Fewer samples than features: still defined (ridge), no edge from pure noise.
    small = TensorDict({"observation": torch.randn(25, 3, generator=g), "action": torch.randn(25, 1, generator=g),
                        ("next", "observation"): torch.randn(25, 3, generator=g)}, [25])
    p = independence_pvalues(small, layout, folds=5)
    assert torch.isfinite(p).all() and ((p >= 0) & (p <= 1)).all()
    # Exact copies (zero noise) do not break the solves.
    exact = TensorDict({"observation": obs, "action": torch.randn(n, 1, generator=g),
                        ("next", "observation"): obs.clone()}, [n])
    assert torch.isfinite(independence_pvalues(exact, layout, folds=4)).all()


def test_bad_arguments():
    layout, graph = _self_and_action_graph(2)
    data = synthetic_transitions(layout, graph, 100, seed=0)
    for kwargs, match in (({"num_features": 0}, "num_features"), ({"folds": 1}, "folds"), ({"ridge": 0.0}, "ridge"),
                          ({"bandwidth": float("nan")}, "bandwidth"), ({"test": "fcit"}, "Unknown test")):
        with pytest.raises(ValueError, match=match):
            _pvalues(data, layout, **kwargs)
    with pytest.raises(ValueError, match="at least 2 \\* folds"):
        _pvalues(data[:15], layout, folds=10)
    with pytest.raises(TypeError, match="generator"):
        _pvalues(data, layout, generator="seed")
    with pytest.raises(ValueError, match="mask must have shape"):
        _pvalues(data, layout, mask=torch.ones(2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="Unknown categorical_pairs"):
        discover(data, layout, categorical_pairs="fcit")


def test_leave_one_out_closed_form_matches_refitting():
    # The default (folds=None) computes leave-one-out from one fit; refitting both models without
    # each sample in turn (the k-fold path with n singleton folds) must give the same p-values.
    from torchrl_grader.discovery.regression import _cross_fitted_pvalues, _loo_pvalues, _loo_restricted

    g = torch.Generator().manual_seed(0)
    n, p = 120, 3
    z, x = torch.randn(n, 3, generator=g), torch.randn(p, n, 2, generator=g)
    w = torch.randn(3, 18, generator=g)
    a = torch.cat([torch.ones(n, 1), z, torch.cos(z @ w), torch.sin(z @ w)], -1)
    b = torch.cat([x, torch.cos(x @ torch.randn(2, 6, generator=g) + z[:, :1])], -1)
    y = torch.randn(p, n, 2, generator=g) + z[:, :1] + torch.tensor([0.0, 0.3, 1.0])[:, None, None] * x[..., :1]
    held = [torch.tensor([i]) for i in range(n)]
    for dtype in (torch.float64, torch.float32):
        loo = _loo_pvalues(_loo_restricted(a.to(dtype), 1e-3), b.to(dtype), y.to(dtype))
        ref = _cross_fitted_pvalues(a.double(), b.double(), y.double(), held, 1e-3)
        assert torch.allclose(loo, ref, rtol=1e-3, atol=1e-6), (dtype, loo, ref)
    assert ref[2] < ETA < ref[0]  # the strong source is found, the absent one not
    # Through the public function: leave-one-out by default, and folds=n is the same thing.
    layout, graph = _self_and_action_graph(3)
    data = synthetic_transitions(layout, graph, 200, seed=0)
    assert torch.equal(_pvalues(data, layout), _pvalues(data, layout, folds=200))
    assert not torch.equal(_pvalues(data, layout), _pvalues(data, layout, folds=10))


def test_shared_source_columns_give_the_per_pair_result():
    # One source tested against several targets (every group of conditioning="all"): its columns
    # are projected once ([1, n, fb]) instead of once per pair; the p-values must not change.
    from torchrl_grader.discovery.regression import _cross_fitted_pvalues, _loo_pvalues, _loo_restricted

    g = torch.Generator().manual_seed(1)
    n, p = 150, 4
    z, x = torch.randn(n, 3, generator=g), torch.randn(1, n, 2, generator=g)
    w = torch.randn(3, 16, generator=g)
    a = torch.cat([torch.ones(n, 1), z, torch.cos(z @ w), torch.sin(z @ w)], -1).double()
    b = torch.cat([x, torch.cos(x @ torch.randn(2, 5, generator=g) + z[:, :1])], -1).double()
    scale = torch.tensor([0.0, 0.2, 0.5, 2.0])[:, None, None]
    y = (torch.randn(p, n, 2, generator=g) + z[:, 1:2] + scale * torch.sin(2 * x[..., :1])).double()
    fit = _loo_restricted(a, 1e-3)
    shared = _loo_pvalues(fit, b, y)
    per_pair = _loo_pvalues(fit, b.expand(p, -1, -1).contiguous(), y)
    assert torch.allclose(shared, per_pair, rtol=1e-9, atol=1e-12), (shared, per_pair)
    held = [torch.tensor([i]) for i in range(n)]
    assert torch.allclose(shared, _cross_fitted_pvalues(a, b.expand(p, -1, -1), y, held, 1e-3), rtol=1e-6, atol=1e-9)
    assert shared[3] < ETA < shared[0]
    # The public function takes that path for conditioning="all": the same p-values as one pair per
    # solve (chunk_size=1, the same random features).
    layout, graph = _self_and_action_graph(3)
    data = synthetic_transitions(layout, graph, 300, seed=2, noise=0.5)
    every = _pvalues(data, layout, conditioning="all")
    alone = _pvalues(data, layout, conditioning="all", chunk_size=1)
    assert torch.allclose(alone, every, rtol=1e-3, atol=1e-7), (alone, every)
    assert torch.equal(alone < ETA, every < ETA)


def _rare_hit_data(n, hits, seed=0):
    """A continuous position x, an action, and a categorical ``hit`` that turns on only where
    x > threshold, set so that ``hits`` samples are events; ``noise`` is an unrelated constant."""
    layout = NodeLayout([Node("x", 1, "continuous"), Node("hit", 2), Node("noise", 2)], [Node("a", 1, "continuous")])
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=g)
    a = torch.rand(n, 1, generator=g) * 2 - 1
    order = x[:, 0].argsort(descending=True)
    nxt_hit = torch.zeros(n, dtype=torch.long)
    nxt_hit[order[:hits]] = 1
    oh = lambda v: torch.nn.functional.one_hot(v, 2).float()
    zeros = torch.zeros(n, dtype=torch.long)
    obs = torch.cat([x, oh(zeros), oh(zeros)], -1)
    nxt = torch.cat([(x + 0.1 * a).clamp(0, 1), oh(nxt_hit), oh(zeros)], -1)
    return layout, TensorDict({"observation": obs, "action": a, ("next", "observation"): nxt}, [n])


def test_rare_events_of_a_categorical_target_keep_its_edges_in_mixed_layouts():
    from torchrl_grader.discovery import rare_event_edges

    layout, data = _rare_hit_data(2000, hits=8)
    plain = discover(data, layout, conditioning="all")
    kept = discover(data, layout, conditioning="all", min_informative=50, rare_events="keep")
    hit = layout.state_names.index("hit")
    assert not plain.adjacency[0, hit]  # 8 events: the regression test cannot show x -> hit
    # with the rule: every varying source (x, a) -> hit; constant ones (hit, noise) are not added
    assert kept.parents("hit") == ["x", "a"]
    # continuous targets and the other edges are as without the rule
    assert torch.equal(kept.adjacency[:, [0, 2]], plain.adjacency[:, [0, 2]])
    assert torch.equal(rare_event_edges(data, layout, 50)[:, hit], torch.tensor([True, False, False, True]))
    # enough events: the rule no longer applies, and the test finds x -> hit itself
    layout, many = _rare_hit_data(2000, hits=200)
    assert not rare_event_edges(many, layout, 50).any()
    assert discover(many, layout, conditioning="all", min_informative=50, rare_events="keep").adjacency[0, hit]


def test_rare_categorical_target_is_tested_with_the_small_sets():
    # rare_events="test" (the default with continuous nodes): the rare target's column is tested
    # given (v_t, a_t), unrefined, whatever the conditioning of the rest
    layout, data = _rare_hit_data(2000, hits=20)
    hit = layout.state_names.index("hit")
    tested = discover(data, layout, conditioning="all", refine=True, min_informative=50)
    assert tested.parents("hit") == ["x"]  # found; the action is not kept ...
    kept = discover(data, layout, conditioning="all", refine=True, min_informative=50, rare_events="keep")
    assert kept.parents("hit") == ["x", "a"]  # ... as it is by the rule that keeps every varying source
    assert torch.equal(tested.adjacency[:, [0, 2]], discover(data, layout, conditioning="all", refine=True).adjacency[:, [0, 2]])
    # above min_informative events the column gets the usual test
    from torchrl_grader.discovery import rare_event_pvalues
    assert torch.isnan(rare_event_pvalues(data, layout, 20)[:, hit]).all()
    assert not torch.isnan(rare_event_pvalues(data, layout, 21)[:, hit]).any()
    with pytest.raises(ValueError, match="rare_events"):
        discover(data, layout, min_informative=50, rare_events="drop")
    with pytest.raises(ValueError, match="rare_data"):
        discover(data, layout, min_informative=50, rare_events="keep", rare_data=data)
    with pytest.raises(ValueError, match="min_events"):
        rare_event_pvalues(data, layout, 0)
    cat_layout = NodeLayout([Node("x", 2)], [Node("a", 2)])
    with pytest.raises(ValueError, match="continuous"):
        discover(data, cat_layout, rare_events="test")


def _rare_pool_data(n, hits, shift, seed):
    """x causes a rare ``hit`` (the ``hits`` largest x); z and the action do not, and z's mean is ``shift``."""
    layout = NodeLayout([Node("x", 1, "continuous"), Node("z", 1, "continuous"), Node("hit", 2)],
                        [Node("a", 1, "continuous")])
    g = torch.Generator().manual_seed(seed)
    x, z, a = torch.randn(3, n, 1, generator=g)
    z = z + shift
    nxt_hit = torch.zeros(n, dtype=torch.long)
    nxt_hit[x[:, 0].argsort(descending=True)[:hits]] = 1
    oh = lambda v: torch.nn.functional.one_hot(v, 2).float()
    zeros = torch.zeros(n, dtype=torch.long)
    obs = torch.cat([x, z, oh(zeros)], -1)
    nxt = torch.cat([0.9 * x, z, oh(nxt_hit)], -1)
    return layout, TensorDict({"observation": obs, "action": a, ("next", "observation"): nxt}, [n])


def test_rare_data_adds_power_and_stays_calibrated_under_a_shift():
    # A window of 1000 transitions with 3 hits, older transitions (3000, 30 hits) in which the
    # unrelated z has another mean (a change of policy). The case-control sample (every hit of
    # both, controls from both) finds x -> hit, and z -> hit no more often than eta says;
    # controls from the window alone would pit old hits against new non-events (z would show).
    from torchrl_grader.discovery import rare_event_pvalues

    reps, found, false_z, false_a, window_only, naive_z = 100, 0, 0, 0, 0, 0
    mask = torch.zeros(4, 3, dtype=torch.bool)
    mask[:, 2] = True
    for r in range(reps):
        layout, win = _rare_pool_data(1000, 3, shift=0.0, seed=2 * r)
        _, old = _rare_pool_data(3000, 30, shift=1.0, seed=2 * r + 1)
        p = rare_event_pvalues(win, layout, 100, rare_data=old, generator=r)[:, 2]
        found += int(p[0] < 0.01)
        false_z += int(p[1] < 0.01)
        false_a += int(p[3] < 0.01)
        window_only += int(rare_event_pvalues(win, layout, 100, generator=r)[0, 2] < 0.01)
        naive = torch.cat([win, old[old["next", "observation"][:, 3] > 0.5]])  # the window + old hits only
        naive_z += int(regression_pvalues(naive["observation"], naive["action"], naive["next", "observation"], layout,
                                          mask=mask, generator=r)[1, 2] < 0.01)
    assert found >= 0.9 * reps  # measured: 100 / 100
    assert window_only <= 0.3 * reps  # 3 hits alone: little power (measured: 0 / 100)
    assert false_z <= 0.03 * reps and false_a <= 0.03 * reps  # measured: 0 / 100 and 0 / 100
    assert naive_z >= 0.05 * reps  # measured: 9 / 100, anti-conservative
    # the hook passes the buffer's older transitions with rare_pool="buffer"
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl_grader import CausalDiscoveryHook, CausalGraph

    layout, win = _rare_pool_data(1000, 3, shift=0.0, seed=0)
    _, old = _rare_pool_data(3000, 30, shift=0.0, seed=1)
    for pool, expected in (("window", []), ("buffer", ["x"])):
        rb = ReplayBuffer(storage=LazyTensorStorage(5000))
        rb.extend(old)
        rb.extend(win)
        graph = CausalGraph.full(layout)
        hook = CausalDiscoveryHook(rb, graph, window=1000, min_informative=100, rare_pool=pool)
        assert torch.equal(hook.recent()["observation"], win["observation"])
        assert torch.equal(hook.older()["observation"], old["observation"])
        hook.run_discovery()
        assert graph.parents("hit") == expected
    with pytest.raises(ValueError, match="rare_pool"):
        CausalDiscoveryHook(rb, graph, rare_pool="all")
    with pytest.raises(ValueError, match="rare_pool"):
        CausalDiscoveryHook(rb, graph, rare_pool="buffer", rare_events="keep")


def test_crash_collision_parents_found_by_the_rare_event_test():
    # Crash (2000 transitions, 23 pedestrian hits): the preset's test (conditioning="all", refine)
    # finds at most 2 of crash0's 5 parents; rare_events="test" finds them all, and the graph's SHD
    # is lower than with keep-all (measured on data sets 0-3: 18 / 10 / 16 / 23 vs 34 / 28 / 34 / 39)
    from discovery_continuous import crash_transitions

    data, layout, true = crash_transitions(2000, seed=2)
    kw = dict(conditioning="all", refine=True, min_informative=100)
    tested, kept = discover(data, layout, **kw), discover(data, layout, rare_events="keep", **kw)
    parents = set(true.parents("crash0"))
    assert set(tested.parents("crash0")) == parents
    assert not (set(discover(data, layout, conditioning="all", refine=True).parents("crash0")) >= parents)
    assert tested.metrics(true)["shd"] + 10 <= kept.metrics(true)["shd"]


def test_rare_slack_keeps_the_strongest_sources_of_a_target_with_few_events():
    # 5 hits: the test's p-values cannot go below attainable_pvalue(5) = 0.057, so at eta = 0.01
    # crash0 reads nothing; rare_slack=2 keeps the sources below 2 x 0.057 (measured on data sets
    # 0-3 with 5 hits: 15 of the 20 true parents, 1 non-parent; set 2: all 5, none)
    from discovery_continuous import crash_transitions
    from torchrl_grader.discovery import attainable_pvalue

    data, layout, true = crash_transitions(2000, seed=2)
    sl = layout.state_slices()[layout.state_names.index("crash0")]
    hit = (data["observation"][:, sl].argmax(-1) == 0) & (data["next", "observation"][:, sl].argmax(-1) == 1)
    rows = torch.cat([torch.nonzero(~hit).flatten(), torch.nonzero(hit).flatten()[:5]]).sort().values
    few = data[rows]
    kw = dict(conditioning="all", refine=True, min_informative=100)
    parents = set(true.parents("crash0")) - {"crash0"}
    assert set(discover(few, layout, **kw).parents("crash0")) - {"crash0"} == set()
    slack = set(discover(few, layout, rare_slack=2.0, **kw).parents("crash0")) - {"crash0"}
    assert len(slack & parents) >= 4 and len(slack - parents) <= 1
    # with enough events the slack no longer changes anything (2 x attainable < eta from 14 events)
    assert float(2 * attainable_pvalue(14)) < 0.01 < float(2 * attainable_pvalue(13))
    full = discover(data, layout, **kw)
    assert torch.equal(discover(data, layout, rare_slack=2.0, **kw).adjacency, full.adjacency)
    with pytest.raises(ValueError, match="rare_slack"):
        discover(data, layout, rare_slack=-1.0, **kw)
    with pytest.raises(ValueError, match="rare_slack"):
        discover(data, layout, rare_slack=2.0, rare_events="keep", **kw)


def test_effect_size_estimates_the_explained_variance_and_min_effect_drops_weak_edges():
    # y' = x + 0.1 w + noise(0.05): w explains ~1 % of y's variance given x, x ~99 %; u nothing.
    g = torch.Generator().manual_seed(0)
    n = 2000
    x, w, u = (torch.randn(n, 1, generator=g) for _ in range(3))
    layout = NodeLayout([Node("x", 1, "continuous"), Node("w", 1, "continuous"), Node("u", 1, "continuous"),
                         Node("y", 1, "continuous")], [Node("a", 1, "continuous")])
    y = x + 0.1 * w + 0.05 * torch.randn(n, 1, generator=g)
    obs = torch.cat([x, w, u, torch.zeros(n, 1)], -1)
    act = torch.randn(n, 1, generator=g)
    nxt = torch.cat([x, w, u, y], -1)
    data = TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [n])
    p, effect = regression_pvalues(obs, act, nxt, layout, conditioning="all", return_effect=True)
    assert torch.equal(p, regression_pvalues(obs, act, nxt, layout, conditioning="all"))
    share_w = 0.01 / float(y.var())
    assert 0.5 * share_w < float(effect[1, 3]) < 2 * share_w
    assert float(effect[0, 3]) > 0.9 and abs(float(effect[2, 3])) < 1e-3 and abs(float(effect[4, 3])) < 1e-3
    base = discover(data, layout, conditioning="all")
    assert set(base.parents("y")) == {"x", "w"}
    strict = discover(data, layout, conditioning="all", min_effect=3e-2)
    assert set(strict.parents("y")) == {"x"}
    assert set(discover(data, layout, conditioning="all", refine=True, min_effect=3e-2).parents("y")) == {"x"}
    assert torch.equal(discover(data, layout, conditioning="all", min_effect=0.0).adjacency, base.adjacency)
    for bad in (-1e-3, float("nan"), True, "1"):
        with pytest.raises(ValueError, match="min_effect"):
            discover(data, layout, min_effect=bad)
    cat = NodeLayout([Node("a", 2)], [Node("b", 2)])
    onehot = torch.nn.functional.one_hot(torch.randint(2, (100,), generator=g), 2).float()
    cat_data = TensorDict({"observation": onehot, "action": onehot, ("next", "observation"): onehot}, [100])
    with pytest.raises(ValueError, match="min_effect needs the regression test"):
        discover(cat_data, cat, min_effect=1e-3)


def test_min_effect_removes_misfit_edges_on_crash_data():
    # Deterministic Crash dynamics: any misfit of the restricted model is a significant dependence
    # for a correlated non-parent, but a tiny one. Data sets 0-6, conditioning all + refine + the
    # rare-event test: mean SHD 16.9 -> 11.7 with min_effect=1e-4 (docs/discovery.md, "Effect sizes").
    from discovery_continuous import crash_transitions

    data, layout, true = crash_transitions(2000, seed=2)
    kw = dict(conditioning="all", refine=True, min_informative=100)
    base, strict = discover(data, layout, **kw), discover(data, layout, min_effect=1e-4, **kw)
    mb, ms = base.metrics(true), strict.metrics(true)
    assert ms["shd"] + 3 <= mb["shd"] and ms["precision"] >= mb["precision"] + 0.05
    assert set(strict.parents("crash0")) == set(base.parents("crash0"))  # rare-event columns untouched


def test_energy_permutation_test_is_calibrated_stratified_and_finds_a_cause_from_few_events():
    from torchrl_grader.discovery import energy_pvalues

    g = torch.Generator().manual_seed(0)
    # Calibration: 3 events placed at random among 400 rows, a 2-d source; P(p <= alpha) <= alpha
    # (measured at this seed: 4.2 % at 0.05, 0.8 % at 0.01 over 500 repetitions).
    reps, at5, at1 = 500, 0, 0
    for r in range(reps):
        x = torch.randn(400, 2, generator=g)
        ev = torch.zeros(400, dtype=torch.bool)
        ev[torch.randperm(400, generator=g)[:3]] = True
        p = float(energy_pvalues([x], ev, permutations=199, generator=r)[0])
        at5 += p <= 0.05
        at1 += p <= 0.01
    assert 0.02 * reps <= at5 <= 0.08 * reps and at1 <= 0.025 * reps
    # Power where the regression test has none: 5 hits among 1000 rows, caused by a large x; the
    # regression test's p-value cannot go below attainable_pvalue(5) = 0.057.
    found, false_z = 0, 0
    for r in range(50):
        layout, data = _rare_pool_data(1000, 5, shift=0.0, seed=r)
        x, z = data["observation"][:, :1], data["observation"][:, 1:2]
        ev = data["next", "observation"][:, 3] > 0.5
        p = energy_pvalues([x, z], ev, generator=r)
        found += int(p[0] < 0.01)
        false_z += int(p[1] < 0.01)
    assert found >= 45 and false_z <= 3  # measured: 50 / 50 and 0 / 50
    # Strata: a source that differs between strata (the target's current value) but not between
    # events and non-events within one is no evidence; pooled, it would look like one.
    s = torch.randn(2000, 1, generator=g)
    strata = (torch.arange(2000) < 1000).long()
    s = s + 6.0 * strata[:, None]
    ev = torch.zeros(2000, dtype=torch.bool)
    ev[torch.randperm(1000, generator=g)[:20]] = True  # all in stratum 1 (rows 0-999)
    assert float(energy_pvalues([s], ev, strata)[0]) > 0.05
    assert float(energy_pvalues([s], ev)[0]) < 0.01
    # no informative stratum: every p-value is 1; a constant source: 1
    assert energy_pvalues([s], torch.zeros(2000, dtype=torch.bool)).tolist() == [1.0]
    assert energy_pvalues([torch.zeros(2000, 2)], ev).tolist() == [1.0]
    for bad in (0, True, 1.5):
        with pytest.raises(ValueError, match="permutations"):
            energy_pvalues([s], ev, permutations=bad)
    with pytest.raises(ValueError, match="bool"):
        energy_pvalues([s], ev.long())
    with pytest.raises(ValueError, match="source 0"):
        energy_pvalues([s[:10]], ev)
    with pytest.raises(ValueError, match="strata"):
        energy_pvalues([s], ev, strata.float())


def test_rare_test_permutation_finds_the_cause_of_a_target_with_few_events():
    from torchrl_grader.discovery import rare_event_pvalues

    layout, data = _rare_pool_data(1000, 5, shift=0.0, seed=0)
    assert discover(data, layout, min_informative=100).parents("hit") == []  # regression: p >= 0.057
    perm = discover(data, layout, min_informative=100, rare_test="permutation")
    assert perm.parents("hit") == ["x"]
    p = rare_event_pvalues(data, layout, 100, test="permutation")
    reg = rare_event_pvalues(data, layout, 100)
    assert torch.equal(p[2, 2], reg[2, 2])  # the target's own row keeps the regression test
    assert float(p[0, 2]) == 1 / 1000 and float(reg[0, 2]) > 0.05
    # the rows of the other (continuous) targets are untested, as with the regression test
    assert torch.isnan(p[:, :2]).all()
    with pytest.raises(ValueError, match="rare_test"):
        discover(data, layout, min_informative=100, rare_test="exact")
    with pytest.raises(ValueError, match="rare_test"):
        discover(data, layout, min_informative=100, rare_events="keep", rare_test="permutation")
    with pytest.raises(ValueError, match="rare_permutations"):
        discover(data, layout, min_informative=100, rare_test="permutation", rare_permutations=0)
    with pytest.raises(ValueError, match="test"):
        rare_event_pvalues(data, layout, 100, test="exact")
    # "either": the union of the two rules, each at its own level (the regression test's with the slack)
    for seed in range(4):
        layout, few = _rare_pool_data(1000, 2, shift=0.0, seed=seed)
        union = set()
        for rare_test in ("regression", "permutation"):
            union |= set(discover(few, layout, min_informative=100, rare_test=rare_test, rare_slack=2.0).parents("hit"))
        assert set(discover(few, layout, min_informative=100, rare_test="either", rare_slack=2.0).parents("hit")) == union
    # the hook passes it on
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl_grader import CausalDiscoveryHook, CausalGraph

    rb = ReplayBuffer(storage=LazyTensorStorage(2000))
    rb.extend(data)
    for rare_test, expected in (("regression", []), ("permutation", ["x"])):
        graph = CausalGraph.full(layout)
        CausalDiscoveryHook(rb, graph, window=1000, min_informative=100, rare_test=rare_test).run_discovery()
        assert graph.parents("hit") == expected
    with pytest.raises(ValueError, match="rare_test"):
        CausalDiscoveryHook(rb, graph, rare_test="exact")
    with pytest.raises(ValueError, match="rare_test"):
        CausalDiscoveryHook(rb, graph, rare_test="permutation", rare_events="keep")


def test_tied_sources_give_an_untied_target_every_instance_of_a_parent_type():
    # x' = x - d0 (x brakes for the first instance); the second instance d1 is absent (zeros) in
    # the data, as Crash-C's second pedestrian in training: the test cannot see d1 -> x, the tie can.
    layout = NodeLayout([Node("x", 1, "continuous"), Node("d0", 1, "continuous"), Node("d1", 1, "continuous")],
                        [Node("a", 1, "continuous")], tied=[("d0", "d1")])
    g = torch.Generator().manual_seed(0)
    n = 800
    x, d0, a = torch.randn(3, n, 1, generator=g)
    d1 = torch.zeros(n, 1)
    nxt = torch.cat([x - torch.tanh(2 * d0), d0 + a, d1], -1)
    data = TensorDict({"observation": torch.cat([x, d0, d1], -1), "action": a, ("next", "observation"): nxt}, [n])
    plain = discover(data, layout, conditioning="all")
    mirrored = discover(data, layout, conditioning="all", tied_sources=True)
    assert set(plain.parents("x")) == {"x", "d0"}
    assert set(mirrored.parents("x")) == {"x", "d0", "d1"}
    # only the untied target's column changes; tied targets were already mirrored
    changed = torch.nonzero(mirrored.adjacency != plain.adjacency).tolist()
    assert changed == [[layout.index("d1"), layout.index("x")]]
    with pytest.raises(ValueError, match="tied_sources must be True or False"):
        discover(data, layout, tied_sources="yes")
