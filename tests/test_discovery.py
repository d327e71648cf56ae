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


def _proxy_data(n=3000, copy_noise=0.1, seed=0):
    """w -> v' is a true edge; u is a noisy copy of w (a proxy, no edge); the action only moves x."""
    g = torch.Generator().manual_seed(seed)
    k = 3
    w = torch.randint(k, (n,), generator=g)
    flip = torch.rand(n, generator=g) < copy_noise
    u = torch.where(flip, torch.randint(k, (n,), generator=g), w)
    v = torch.randint(k, (n,), generator=g)
    x = torch.randint(k, (n,), generator=g)
    a = torch.randint(2, (n,), generator=g)
    v_next = torch.where(torch.rand(n, generator=g) < 0.8, (v + w) % k, v)
    x_next = (x + a) % k
    oh = lambda c, size=k: torch.nn.functional.one_hot(c, size).float()
    layout = NodeLayout([Node("u", k), Node("w", k), Node("v", k), Node("x", k)], [Node("a", 2)])
    data = TensorDict({
        "observation": torch.cat([oh(u), oh(w), oh(v), oh(x)], -1), "action": oh(a, 2),
        ("next", "observation"): torch.cat([oh(u), oh(w), oh(v_next), oh(x_next)], -1),
    }, [n])
    return layout, data


def test_screening_removes_a_proxy_of_a_true_parent():
    layout, data = _proxy_data()
    plain = discover(data, layout)
    screened = discover(data, layout, screening=True)
    assert ("u", "v") in plain.edges()  # the first-level test cannot tell a proxy from the parent
    assert ("u", "v") not in screened.edges() and ("w", "v") in screened.edges()
    assert set(screened.edges()) == set(plain.edges()) - {("u", "v")}


def test_screening_keeps_both_of_two_equivalent_parents():
    """An exact copy carries the same information as the parent: no test can choose, both stay."""
    layout, data = _proxy_data(copy_noise=0.0)
    screened = discover(data, layout, screening=True)
    assert {("u", "v"), ("w", "v")} <= set(screened.edges())


def test_screening_on_stack_halves_the_false_positives_without_new_misses():
    import grader_envs

    # Untied slots: the property is the tests' own (tied slots mirror every edge over the slots).
    env = grader_envs.StackEnv(setting="I", split="train", tied_slots=False)
    rng = np.random.default_rng(0)
    obs, act, nxt, ep = [], [], [], 0
    while len(obs) < 1500:
        o, _ = env.reset(seed=ep)
        ep += 1
        for _ in range(env.max_steps):
            a = rng.integers(env.action_space.nvec)
            o2, _, term, trunc, _ = env.step(a)
            obs.append(o["observation"])
            act.append(np.concatenate([np.eye(k)[x] for k, x in zip(env.action_space.nvec, a)]))
            nxt.append(o2["observation"])
            o = o2
            if term or trunc:
                break
    t = lambda x: torch.tensor(np.array(x), dtype=torch.float32)
    data = TensorDict({"observation": t(obs), "action": t(act), ("next", "observation"): t(nxt)}, [len(obs)])
    plain = discover(data, env.node_layout).metrics(env.true_graph)
    screened = discover(data, env.node_layout, screening=True).metrics(env.true_graph)
    assert screened["fp"] <= 0.6 * plain["fp"] and plain["fp"] >= 10
    assert screened["fn"] == plain["fn"]


def test_screening_needs_a_categorical_layout():
    layout = NodeLayout([Node("x", 1, "continuous")], [Node("a", 2)])
    data = TensorDict({"observation": torch.randn(50, 1), "action": torch.eye(2)[torch.randint(2, (50,))],
                       ("next", "observation"): torch.randn(50, 1)}, [50])
    with pytest.raises(ValueError, match="screening"):
        discover(data, layout, screening=True)


def test_min_informative_keeps_the_causes_of_a_rare_event():
    """A door that opened 3 times in 2000 transitions: the test cannot show its causes yet, and
    min_informative keeps them; edges the data do test are decided as before."""
    g = torch.Generator().manual_seed(0)
    n, k = 2000, 3
    key = torch.randint(k, (n,), generator=g)
    door = torch.zeros(n, dtype=torch.long)
    a = torch.randint(2, (n,), generator=g)
    x = torch.randint(k, (n,), generator=g)
    opens = (key == 2) & (a == 1) & (torch.arange(n) % 200 == 0)  # 3 of the 2000 rows
    oh = lambda c, size=k: torch.nn.functional.one_hot(c, size).float()
    # "slot": a node that never changes in the data (Unlock-C's absent second door in training)
    layout = NodeLayout([Node("key", k), Node("door", 2), Node("x", k), Node("slot", k)], [Node("a", 2)])
    slot = torch.full((n,), k - 1)
    data = TensorDict({
        "observation": torch.cat([oh(key), oh(door, 2), oh(x), oh(slot)], -1), "action": oh(a, 2),
        ("next", "observation"): torch.cat([oh(key), oh(opens.long(), 2), oh((x + a) % k), oh(slot)], -1),
    }, [n])
    assert 0 < int(opens.sum()) <= 5
    plain = set(discover(data, layout).edges())
    kept = set(discover(data, layout, min_informative=50).edges())
    assert ("key", "door") not in plain and ("key", "door") in kept and ("a", "door") in kept
    assert {e for e in kept if e[1] != "door"} == {e for e in plain if e[1] != "door"}
    # a constant source is no candidate cause: no evidence, and a model would only extrapolate on it
    assert ("slot", "door") not in kept and ("x", "door") in kept
    with pytest.raises(ValueError, match="min_informative"):
        discover(data, layout, min_informative=-1)


def _equality_data(n=3000, seed=0, k=4):
    """A door that opens where ``row == door_row`` (both uniform) and the action toggles; ``z`` a
    distractor that moves on its own: neither row alone is dependent on the door's next state."""
    g = torch.Generator().manual_seed(seed)
    row, door_row, z = (torch.randint(k, (n,), generator=g) for _ in range(3))
    door = torch.randint(2, (n,), generator=g)
    a = torch.randint(2, (n,), generator=g)
    opens = (row == door_row) & (a == 1)
    oh = lambda c, size=k: torch.nn.functional.one_hot(c, size).float()
    layout = NodeLayout([Node("row", k), Node("door_row", k), Node("door", 2), Node("z", k)], [Node("a", 2)])
    nxt_z = torch.where(torch.rand(n, generator=g) < 0.5, z, torch.randint(k, (n,), generator=g))
    data = TensorDict({
        "observation": torch.cat([oh(row), oh(door_row), oh(door, 2), oh(z)], -1), "action": oh(a, 2),
        ("next", "observation"): torch.cat([oh(row), oh(door_row), oh(torch.where(opens, 1, door), 2), oh(nxt_z)], -1),
    }, [n])
    true = CausalGraph.from_edges(layout, [("row", "row"), ("door_row", "door_row"), ("z", "z"), ("door", "door"),
                                           ("row", "door"), ("door_row", "door"), ("a", "door")])
    return data, layout, true


def test_interactions_find_two_parents_that_act_only_together():
    data, layout, true = _equality_data()
    plain = set(discover(data, layout).edges())
    found = discover(data, layout, interactions=True)
    assert ("row", "door") not in plain and ("door_row", "door") not in plain  # invisible one at a time
    assert found.metrics(true)["shd"] == 0  # both found, the distractor z not
    # Screening would remove each of the two given the other's absence of marginal effect: the
    # edges the interaction search adds are exempt from it.
    assert set(discover(data, layout, interactions=True, screening=True).edges()) >= {("row", "door"), ("door_row", "door")}
    with pytest.raises(ValueError, match="interactions"):
        discover(TensorDict({"observation": torch.randn(50, 1), "action": torch.eye(2)[torch.randint(2, (50,))],
                             ("next", "observation"): torch.randn(50, 1)}, [50]),
                 NodeLayout([Node("x", 1, "continuous")], [Node("a", 2)]), interactions=True)


def test_interactions_false_positive_rate_on_independent_nodes():
    """Six nodes that each move on their own (no cross edges): the Bonferroni-corrected search adds
    few of the 30 absent edges over 10 data sets (expected at most eta = 1 % of them each)."""
    k, m, n = 3, 6, 2000
    layout = NodeLayout([Node(f"x{i}", k) for i in range(m)], [Node("a", 2)])
    added = 0
    for seed in range(10):
        g = torch.Generator().manual_seed(100 + seed)
        s = torch.randint(k, (n, m), generator=g)
        a = torch.randint(2, (n,), generator=g)
        stay = torch.rand(n, m, generator=g) < 0.6
        nxt = torch.where(stay, s, (s + 1 + a[:, None]) % k)
        oh = lambda c: torch.nn.functional.one_hot(c, k).float().flatten(-2)
        data = TensorDict({"observation": oh(s), "action": torch.nn.functional.one_hot(a, 2).float(),
                           ("next", "observation"): oh(nxt)}, [n])
        plain = discover(data, layout).adjacency
        both = discover(data, layout, interactions=True).adjacency
        assert bool((both >= plain).all())  # the search only adds
        added += int((both & ~plain)[:m].sum())
    assert added <= 6  # of 300 absent state edges; 1 % would be 3


def test_interactions_recover_unlock_doors_parents():
    """Unlock-I training data (half expert, half uniform actions): the door's row and the agent's
    row act only together; the interaction search recovers them (recall from about 0.7 to above
    0.9 at unchanged precision)."""
    from env_data import unlock_transitions
    from grader_envs import UnlockEnv

    env = UnlockEnv(setting="I", split="train", size=4)
    data = unlock_transitions(env, 200)
    plain = discover(data, env.node_layout).metrics(env.true_graph)
    found = discover(data, env.node_layout, interactions=True)
    metrics = found.metrics(env.true_graph)
    assert plain["recall"] < 0.8 and metrics["recall"] > 0.9 and metrics["precision"] >= 0.95
    assert {("agent_y", "door0_state"), ("door0_y", "door0_state")} <= set(found.edges())


def test_discovery_hook_passes_the_interaction_search_on():
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from torchrl_grader import CausalDiscoveryHook

    data, layout, true = _equality_data()
    rb = ReplayBuffer(storage=LazyTensorStorage(len(data)))
    rb.extend(data)
    for flag in (False, True):
        graph = CausalGraph.full(layout)
        CausalDiscoveryHook(rb, graph, window=len(data), interactions=flag).run_discovery()
        assert (("row", "door") in graph.edges()) is flag


@pytest.mark.parametrize("kind", ["categorical", "continuous"])
def test_discover_on_a_layout_without_action_nodes(kind):
    # Two state nodes that swap values every step, no action node (zero-width action): the swap edges
    # are found and nothing else (the action tensor of width 0 once failed in a reshape).
    n = 600
    g = torch.Generator().manual_seed(0)
    if kind == "categorical":
        layout = NodeLayout([Node("a", 3), Node("b", 3)], [])
        a, b = (torch.nn.functional.one_hot(torch.randint(0, 3, (n,), generator=g), 3).float() for _ in range(2))
        nxt = torch.cat([b, a], -1)
        tests = [dict(test="marginal"), dict(test="conditional")]
    else:
        layout = NodeLayout([Node("a", 1, kind="continuous"), Node("b", 1, kind="continuous")], [])
        a, b = torch.randn(n, 1, generator=g), torch.randn(n, 1, generator=g)
        nxt = torch.cat([b + 0.1 * torch.randn(n, 1, generator=g), a], -1)
        tests = [dict(), dict(conditioning="all", refine=True)]
    data = TensorDict({"observation": torch.cat([a, b], -1), "action": torch.zeros(n, 0),
                       ("next", "observation"): nxt}, [n])
    for kwargs in tests:
        graph = discover(data, layout, **kwargs)
        assert graph.adjacency.tolist() == [[False, True], [True, False]], kwargs
