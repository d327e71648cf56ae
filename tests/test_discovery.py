import numpy as np
import pytest
import torch
from tensordict import TensorDict

from reference import pairwise_chi2_pvalues
from torchrl_grader import CausalGraph, Node, NodeLayout, discover
from torchrl_grader.discovery import independence_pvalues

K = 3


def onehot(codes, k=K):
    return torch.nn.functional.one_hot(codes, k).float().flatten(-2)


def synthetic(n, seed=0, policy_dependent=False):
    """x0' = a-driven, x1' = f(x0, x1) when a hits x1, x2' = x2 (no parents but itself)."""
    g = torch.Generator().manual_seed(seed)
    s = torch.randint(K, (n, 3), generator=g)
    a = torch.randint(2 * K, (n,), generator=g)
    if policy_dependent:  # the action depends on the state, as under a learned policy
        a = torch.where(torch.rand(n, generator=g) < 0.7, s[:, 2] + K * (s[:, 2] % 2), a)
    nxt = s.clone()
    hit0 = a < K
    nxt[hit0, 0] = a[hit0]
    hit1 = ~hit0
    nxt[hit1, 1] = (s[hit1, 0] + s[hit1, 1] + a[hit1]) % K
    layout = NodeLayout([Node(f"x{i}", K) for i in range(3)], [Node("a", 2 * K)])
    data = TensorDict({"observation": onehot(s), "action": torch.nn.functional.one_hot(a, 2 * K).float(),
                       ("next", "observation"): onehot(nxt)}, [n])
    true = CausalGraph.from_edges(layout, [("x0", "x0"), ("x1", "x1"), ("x2", "x2"), ("x0", "x1"), ("a", "x0"), ("a", "x1")])
    return data, layout, true


@pytest.mark.parametrize("policy_dependent", [False, True])
def test_conditional_test_recovers_known_graph(policy_dependent):
    data, layout, true = synthetic(3000, policy_dependent=policy_dependent)
    assert discover(data, layout).metrics(true)["shd"] == 0


def test_marginal_decisions_identical_to_scipy_loop():
    data, layout, _ = synthetic(1500, seed=3, policy_dependent=True)
    ours = independence_pvalues(data, layout, test="marginal").numpy()
    ref = pairwise_chi2_pvalues(data["observation"].numpy(), data["action"].numpy(),
                                data["next", "observation"].numpy(), layout)
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-12)
    assert ((ours < 0.01) == (ref < 0.01)).all()


def test_conditional_beats_marginal_under_policy_dependence():
    data, layout, true = synthetic(3000, seed=1, policy_dependent=True)
    marg = discover(data, layout, test="marginal").metrics(true)["shd"]
    cond = discover(data, layout, test="conditional").metrics(true)["shd"]
    assert cond < marg


def test_edges_can_be_removed_on_a_newer_window():
    data, layout, _ = synthetic(2000)
    first = discover(data, layout)
    assert ("a", "x0") in first.edges()
    # Newer data where the action no longer matters for x0.
    frozen = data.clone()
    frozen["next", "observation"][:, :K] = frozen["observation"][:, :K]
    assert ("a", "x0") not in discover(frozen, layout).edges()


@pytest.mark.parametrize("test", ["marginal", "conditional"])
@pytest.mark.parametrize("statistic", ["pearson", "g"])
def test_degenerate_data_gives_no_nan(test, statistic):
    layout = NodeLayout([Node("x", K), Node("y", K)], [Node("a", K)])
    n = 40
    const = onehot(torch.zeros(n, 2, dtype=torch.long))
    data = TensorDict({"observation": const, "action": torch.nn.functional.one_hot(torch.zeros(n, dtype=torch.long), K).float(),
                       ("next", "observation"): const}, [n])
    p = independence_pvalues(data, layout, test=test, statistic=statistic)
    assert torch.isfinite(p).all() and (p == 1).all()
    assert discover(data, layout, test=test, statistic=statistic).num_edges == 0


def test_bad_input_errors():
    data, layout, _ = synthetic(100)
    for eta in (0.0, 1.0, -0.1, 2):
        with pytest.raises(ValueError, match="eta must lie in \\(0, 1\\)"):
            discover(data, layout, eta=eta)
    with pytest.raises(ValueError, match="fewer than min_samples=20"):
        discover(data[:10], layout)
    bad = NodeLayout([Node(f"x{i}", K) for i in range(2)], [Node("a", 2 * K)])
    with pytest.raises(ValueError, match="'observation' has trailing width"):
        discover(data, bad)
    with pytest.raises(ValueError, match="Unknown test"):
        discover(data, layout, test="fcit")
    with pytest.raises(KeyError, match="needs the key"):
        discover(data.exclude("action"), layout)
