import numpy as np
import pytest
import torch
from tensordict import TensorDict

import grader_envs
from reference import LoopGRUWorldModel
from torchrl_grader import CausalGraph, CausalWorldModel, CausalWorldModelLoss, Node, NodeLayout
from recipe_utils import random_batch




@pytest.fixture
def chem():
    return grader_envs.ChemistryEnv(num_objects=5, graph="jungle")


@pytest.mark.parametrize("graph_kind", ["true", "full", "random", "no_self"])
def test_same_outputs_as_per_node_gru_loop(chem, graph_kind):
    layout = chem.node_layout
    adj = {"true": chem.true_graph.adjacency, "full": torch.ones(6, 5, dtype=torch.bool),
           "random": torch.rand(6, 5) < 0.4, "no_self": chem.true_graph.adjacency & ~torch.eye(6, 5, dtype=torch.bool)}[graph_kind]
    model = CausalWorldModel(layout, CausalGraph(layout, adj.clone()), hidden_size=16)
    obs, act = random_batch(layout, 64)
    fast = model.forward_params(obs, act)
    with torch.no_grad():  # the table-lookup path
        looked_up = model.forward_params(obs, act)
    ref = LoopGRUWorldModel(model)(obs, act)
    for j in range(5):
        torch.testing.assert_close(fast[:, j, :5], ref[j], atol=1e-5, rtol=0)
        torch.testing.assert_close(looked_up[:, j, :5], ref[j], atol=1e-5, rtol=0)
    # The check has teeth: a perturbed reference differs.
    ref_model = LoopGRUWorldModel(model)
    with torch.no_grad():
        ref_model.decoders[0].bias.add_(1e-3)
    assert not torch.allclose(fast[:, 0, :5], ref_model(obs, act)[0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("graph_kind", ["true", "full", "random", "no_self"])
def test_same_gradients_as_per_node_gru_loop(chem, graph_kind):
    """The hand-written backward of the recursion gives autograd's gradients through ``nn.GRU``."""
    layout = chem.node_layout
    gen = torch.Generator().manual_seed(1)
    adj = {"true": chem.true_graph.adjacency, "full": torch.ones(6, 5, dtype=torch.bool),
           "random": torch.rand(6, 5, generator=gen) < 0.5,
           "no_self": chem.true_graph.adjacency & ~torch.eye(6, 5, dtype=torch.bool)}[graph_kind]
    model = CausalWorldModel(layout, CausalGraph(layout, adj.clone()), hidden_size=8).double()
    ref = LoopGRUWorldModel(model).double()
    obs, act = (x.double() for x in random_batch(layout, 32, seed=2))
    target = torch.randint(5, (32, 5), generator=gen)
    # Decoder outputs beyond a node's size are padding; the loss only reads the first 5 (all sizes 5).
    loss = torch.nn.functional.cross_entropy(model.forward_params(obs, act).transpose(1, 2), target)
    loss.backward()
    ref_loss = torch.nn.functional.cross_entropy(torch.stack(ref(obs, act), 2), target)
    ref_loss.backward()
    torch.testing.assert_close(loss, ref_loss)
    emb = model.cat_embedding.grad
    for i, enc in enumerate(ref.encoders):
        off = int(model._value_offset[i])
        mine = emb[off:off + layout.sources[i].size].T
        torch.testing.assert_close(mine, enc.weight.grad if enc.weight.grad is not None else torch.zeros_like(mine))
    for j, (gru, dec) in enumerate(zip(ref.grus, ref.decoders)):
        for name, mine in (("weight_ih_l0", model.weight_ih), ("weight_hh_l0", model.weight_hh),
                           ("bias_ih_l0", model.bias_ih), ("bias_hh_l0", model.bias_hh)):
            theirs = getattr(gru, name).grad
            torch.testing.assert_close(mine.grad[j], theirs if theirs is not None else torch.zeros_like(mine[j]))
        torch.testing.assert_close(model.dec_weight.grad[j, :5], dec.weight.grad)
        torch.testing.assert_close(model.dec_bias.grad[j, :5], dec.bias.grad)
    assert model.weight_hh.grad.abs().sum() > 0


@pytest.mark.parametrize("graph_kind,limit", [("full", 0), ("full", 5), ("full", 200), ("full", 4000), ("nominal", 30), ("nominal", 125)])
def test_prefix_tables_equal_the_recursion(graph_kind, limit):
    """Without gradients, targets are split into full lookups, prefix tables + recursion and plain
    recursion according to ``lookup_limit``; every split gives the reference outputs."""
    env = grader_envs.ChemistryEnv(num_objects=5, graph="chain")
    layout = env.node_layout
    graph = CausalGraph.full(layout) if graph_kind == "full" else env.nominal_graph.clone()
    model = CausalWorldModel(layout, graph, hidden_size=16, lookup_limit=limit)
    structure = model._structure()
    covered = {j: c for j, (_, c) in structure["prefix"].items()}
    if (graph_kind, limit) == ("full", 200):  # own x 2 parents (125) fits, x 3 (625) does not
        assert not structure["lookup"] and covered == {j: 2 for j in range(5)}
    if (graph_kind, limit) == ("nominal", 125):  # obj0: own x action = 125; obj_j: own x obj_{j-1}, then x action
        assert structure["lookup"] == [0] and covered == {j: 1 for j in range(1, 5)}
    if limit == 0:
        assert not structure["lookup"] and not structure["prefix"]
    obs, act = random_batch(layout, 300, seed=3)
    ref = LoopGRUWorldModel(model)(obs, act)
    with torch.no_grad():
        out = model.forward_params(obs, act)
    for j in range(5):
        torch.testing.assert_close(out[:, j, :5], ref[j], atol=1e-5, rtol=0)


def test_lookup_tables_follow_parameter_and_graph_updates(chem):
    layout = chem.node_layout
    graph = chem.true_graph.clone()
    model = CausalWorldModel(layout, graph, hidden_size=8)
    assert len(model._structure()["lookup"]) == 5
    obs, act = random_batch(layout, 32)
    opt = torch.optim.SGD(model.parameters(), lr=0.5)
    with torch.no_grad():
        before = model.forward_params(obs, act)
    model.forward_params(obs, act).sum().backward()
    opt.step()  # in-place parameter update: the cached tables must be rebuilt
    with torch.no_grad():
        after = model.forward_params(obs, act)
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, model.forward_params(obs, act).detach())
    graph.update_(CausalGraph.full(layout))
    with torch.no_grad():
        full = model.forward_params(obs, act)
    torch.testing.assert_close(full, model.forward_params(obs, act).detach())
    assert not torch.allclose(full, after)


def test_non_parent_cannot_change_prediction_parent_can(chem):
    layout = chem.node_layout
    graph = CausalGraph.from_edges(layout, [("obj0", "obj1"), ("action", "obj1"), ("obj1", "obj1")])
    model = CausalWorldModel(layout, graph, hidden_size=16)
    obs, act = random_batch(layout, 256)
    base = model.forward_params(obs, act)[:, 1]
    for name in ("obj2", "obj3", "obj4"):
        j = layout.index(name)
        other = obs.clone()
        other[:, j * 5:(j + 1) * 5] = other[:, j * 5:(j + 1) * 5].roll(1, -1)
        assert torch.equal(model.forward_params(other, act)[:, 1], base)
    for sl in (slice(0, 5), slice(5, 10)):  # obj0 and obj1 itself are parents
        other = obs.clone()
        other[:, sl] = other[:, sl].roll(1, -1)
        assert not torch.allclose(model.forward_params(other, act)[:, 1], base)
    other_act = act.roll(1, -1)
    assert not torch.allclose(model.forward_params(obs, other_act)[:, 1], base)


def test_graph_update_in_place_changes_the_model(chem):
    layout = chem.node_layout
    graph = CausalGraph.full(layout)
    model = CausalWorldModel(layout, graph, hidden_size=8)
    obs, act = random_batch(layout, 32)
    before = model.forward_params(obs, act)
    graph.update_(CausalGraph.empty(layout))
    after = model.forward_params(obs, act)
    assert not torch.allclose(before, after)
    # Empty graph: every prediction is the decoder's constant.
    assert torch.allclose(after, after[:1].expand_as(after))


def test_tensordict_interface_and_flat_output(chem):
    layout = chem.node_layout
    model = CausalWorldModel(layout, chem.true_graph, hidden_size=8)
    obs, act = random_batch(layout, 10)
    td = model(TensorDict({"observation": obs, "action": act}, [10]))
    pred = td["predicted_observation"]
    assert pred.shape == (10, 25)
    assert torch.equal(pred.view(10, 5, 5).sum(-1), torch.ones(10, 5))  # one-hot per node
    assert td["predicted_params"].shape == (10, 5, 5)
    with pytest.raises(ValueError, match="'observation' has trailing width"):
        model(TensorDict({"observation": obs[:, :20], "action": act}, [10]))


def test_mixed_layout_forward_and_gaussian_loss():
    layout = NodeLayout([Node("pos", 2, "continuous"), Node("flag", 3)], [Node("force", 2, "continuous"), Node("mode", 2)])
    model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=16)
    obs, act = random_batch(layout, 128)
    nxt = obs.clone()
    nxt[:, :2] = obs[:, :2] + 0.5 * act[:, :2]
    data = TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [128])
    loss_fn = CausalWorldModelLoss(model)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(300):
        out = loss_fn(data)
        total = out["loss_gaussian"] + out["loss_categorical"]
        first = first if first is not None else total.item()
        opt.zero_grad()
        total.backward()
        opt.step()
    assert total.item() < first - 2.0
    pred = model(data.clone())["predicted_observation"]
    assert (pred[:, :2] - nxt[:, :2]).abs().mean() < 0.15


def test_learns_chemistry_transitions(chem):
    layout = chem.node_layout
    rng = torch.Generator().manual_seed(1)
    states = torch.randint(5, (1000, 5), generator=rng)
    actions = torch.randint(25, (1000,), generator=rng)
    nxt = torch.stack([torch.from_numpy(chem.transition(s.numpy(), int(a))) for s, a in zip(states, actions)])
    onehot = lambda c, k: torch.nn.functional.one_hot(c, k).float().flatten(-2)
    data = TensorDict({"observation": onehot(states, 5), "action": torch.nn.functional.one_hot(actions, 25).float(),
                       ("next", "observation"): onehot(nxt, 5)}, [1000])
    model = CausalWorldModel(layout, chem.true_graph.clone(), hidden_size=32)
    loss_fn = CausalWorldModelLoss(model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for step in range(250):
        batch = data[torch.randint(1000, (256,), generator=rng)]
        loss = loss_fn(batch)["loss_categorical"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    acc = loss_fn(data)["node_accuracy"]
    assert acc > 0.95


def test_loss_keys_and_no_input_mutation(chem):
    layout = chem.node_layout
    model = CausalWorldModel(layout, chem.true_graph, hidden_size=8)
    obs, act = random_batch(layout, 16)
    data = TensorDict({"observation": obs, "action": act, ("next", "observation"): obs.clone()}, [16])
    snapshot = data.clone()
    out = CausalWorldModelLoss(model)(data)
    assert set(out.keys()) == {"loss_categorical", "node_accuracy"}
    assert out["loss_categorical"].requires_grad and not out["node_accuracy"].requires_grad
    assert (data == snapshot).all()
    with pytest.raises(TypeError, match="expects a node world model"):
        CausalWorldModelLoss(torch.nn.Linear(2, 2))


def test_tied_nodes_share_parameters_and_mirror_predictions():
    """Unlock's two door slots are tied: with the second door in the same state as the first,
    both doors' predictions are identical, and the model has one parameter slot for both."""
    env = grader_envs.UnlockEnv(setting="C", split="test")
    layout = env.node_layout
    untied = NodeLayout(layout.state, layout.action)
    model = CausalWorldModel(layout, env.true_graph.clone(), hidden_size=16)
    plain = CausalWorldModel(untied, CausalGraph(untied, env.true_graph.adjacency.clone()), hidden_size=16)
    assert model.weight_ih.shape[0] == 6 and plain.weight_ih.shape[0] == 8
    assert model.cat_embedding.shape[0] == plain.cat_embedding.shape[0] - (env.size + 1) - 4  # door1_y, door1_state
    rng = np.random.default_rng(0)
    codes = []
    for ep in range(64):
        env.reset(seed=ep)
        for _ in range(int(rng.integers(0, 10))):
            env.step(env.expert_action())
        c = env._codes()
        c[6], c[7] = c[4], c[5]  # second door mirrors the first
        codes.append(c)
    codes = torch.as_tensor(np.array(codes))
    obs = torch.cat([torch.nn.functional.one_hot(codes[:, i], nd.size) for i, nd in enumerate(layout.state)], -1).float()
    act = torch.nn.functional.one_hot(torch.randint(6, (64,)), 6).float()
    for grad in (True, False):
        with torch.set_grad_enabled(grad):
            out = model.forward_params(obs, act)
        torch.testing.assert_close(out[:, 7], out[:, 5], atol=1e-6, rtol=0)  # door1_state == door0_state
        torch.testing.assert_close(out[:, 6], out[:, 4], atol=1e-6, rtol=0)


def test_tied_graph_and_layout_errors():
    a, b, x = Node("d0", 3), Node("d1", 3), Node("x", 2)
    with pytest.raises(ValueError, match="not state nodes"):
        NodeLayout([a, b], [x], tied=[("d0", "zz")])
    with pytest.raises(ValueError, match="share kind and size"):
        NodeLayout([a, Node("d1", 4)], [x], tied=[("d0", "d1")])
    with pytest.raises(ValueError, match="overlap"):
        NodeLayout([a, b, Node("d2", 3)], [x], tied=[("d0", "d1"), ("d1", "d2")])
    with pytest.raises(ValueError, match="at least two"):
        NodeLayout([a, b], [x], tied=[("d0",)])
    layout = NodeLayout([Node("y0", 2), Node("s0", 2), Node("y1", 2), Node("s1", 2)], [x], tied=[("y0", "y1"), ("s0", "s1")])
    g = CausalGraph.from_edges(layout, [("y0", "s0"), ("s0", "s0"), ("x", "s0"), ("y1", "s0")]).tied()
    assert set(g.edges()) == {("y0", "s0"), ("s0", "s0"), ("x", "s0"), ("y1", "s0"), ("y1", "s1"), ("s1", "s1"), ("x", "s1")}
    assert NodeLayout.from_dict(layout.to_dict()) == layout


def test_duplicate_rows_are_computed_once_and_gathered_back(chem, monkeypatch):
    """Without gradients, a batch with repeated inputs runs the recursion on its distinct rows only
    and gives exactly the predictions of the plain path."""
    layout = chem.node_layout
    model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=16, lookup_limit=0)
    plain = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=16, lookup_limit=0, dedup_min=0)
    plain.load_state_dict(model.state_dict())
    obs, act = random_batch(layout, 40, seed=4)
    pick = torch.randint(40, (400,), generator=torch.Generator().manual_seed(5))
    obs, act = obs[pick], act[pick]  # 400 rows, at most 40 distinct
    seen = []
    inner = CausalWorldModel._params_from_rows

    def spy(self, observation, *args):
        seen.append(observation.shape[0])
        return inner(self, observation, *args)

    monkeypatch.setattr(CausalWorldModel, "_params_from_rows", spy)
    with torch.no_grad():
        fast, ref = model.forward_params(obs, act), plain.forward_params(obs, act)
    assert seen[0] == torch.unique(pick).numel() and seen[1] == 400
    torch.testing.assert_close(fast, ref, atol=0, rtol=0)
    # All-distinct batches and gradient-enabled calls take the plain path.
    seen.clear()
    model.forward_params(obs, act)
    with torch.no_grad():
        model.forward_params(*random_batch(layout, 100, seed=6))
    assert seen == [400, 100]
    with pytest.raises(ValueError, match="dedup_min"):
        CausalWorldModel(layout, CausalGraph.full(layout), dedup_min=-1)


def test_tied_continuous_nodes_keep_their_own_values():
    """Tied continuous instances share weights but are embedded from their own values: swapping
    the two instances' values swaps their predictions."""
    p0, p1 = Node("p0", 2, "continuous"), Node("p1", 2, "continuous")
    layout = NodeLayout([p0, p1, Node("c", 3)], [Node("u", 2, "continuous")], tied=[("p0", "p1")])
    model = CausalWorldModel(layout, CausalGraph.full(layout).tied(), hidden_size=8)
    assert model.cont_weight.shape[0] == 2  # one slot for p0/p1, one for u
    g = torch.Generator().manual_seed(0)
    x0, x1 = torch.randn(16, 2, generator=g), torch.randn(16, 2, generator=g)
    c = torch.nn.functional.one_hot(torch.randint(3, (16,), generator=g), 3).float()
    act = torch.randn(16, 2, generator=g)
    for grad in (True, False):
        with torch.set_grad_enabled(grad):
            out = model.forward_params(torch.cat([x0, x1, c], -1), act)
            swapped = model.forward_params(torch.cat([x1, x0, c], -1), act)
        assert not torch.allclose(out[:, 0], out[:, 1])
        torch.testing.assert_close(swapped[:, 0], out[:, 1], atol=1e-6, rtol=0)
        torch.testing.assert_close(swapped[:, 1], out[:, 0], atol=1e-6, rtol=0)


@pytest.mark.parametrize("case", ["chem_true", "chem_full", "chem_no_tables", "unlock_tied", "stack"])
def test_code_predict_equals_argmax_of_the_parameters(case):
    """Without gradients, ``predict`` builds the one-hot prediction from value codes (lookup-table
    columns, argmax of the recursion targets only); it must equal the one-hot argmax of
    ``forward_params`` in every table/recursion split, with tied nodes and with nodes of
    different sizes (padded logits), and for batches that are deduplicated or not."""
    if case.startswith("chem"):
        env = grader_envs.ChemistryEnv(num_objects=5, graph="jungle")
        graph = CausalGraph.full(env.node_layout) if case == "chem_full" else env.true_graph.clone()
    elif case == "unlock_tied":
        env = grader_envs.UnlockEnv(setting="C", split="test")
        graph = env.true_graph.clone()
    else:
        env = grader_envs.StackEnv()
        graph = env.true_graph.clone()
    layout = env.node_layout
    model = CausalWorldModel(layout, graph, hidden_size=16, lookup_limit=0 if case == "chem_no_tables" else 16384)
    with torch.no_grad():  # untrained logits are close together: sharpen them so argmax is not a near tie
        model.dec_weight.mul_(20)
    structure = model._structure()
    if case == "chem_true":
        assert structure["lookup"]
    if case == "chem_full":
        assert structure["prefix"] and not structure["lookup"]
    for n, repeat in ((7, False), (300, True), (300, False)):
        obs, act = random_batch(layout, n, seed=n + repeat)
        if repeat:
            obs[: n // 2], act[: n // 2] = obs[0], act[0]
        with torch.no_grad():
            fast = model.predict(obs, act)
            ref = model.params_to_observation(model.forward_params(obs, act))
        assert fast.shape == ref.shape
        assert torch.equal(fast, ref)
    with torch.enable_grad():  # with gradients: the parameter path
        assert torch.equal(model.predict(obs, act), ref)


def test_tied_chain_edges_are_mirrored_by_offset_and_read_in_the_same_role():
    """Three tied slots: an edge ``s0 -> s1`` ("the slot below") becomes ``s1 -> s2`` too, an edge
    ``s0 -> s2`` (offset 2) has no other image, a same-instance edge is mirrored to every slot;
    and every slot's GRU reads its nearest tied parent first, whatever else it has."""
    nodes = [Node(f"s{i}", 3) for i in range(3)]
    layout = NodeLayout(nodes, [Node("u", 2)], tied=[("s0", "s1", "s2")])
    g = CausalGraph.from_edges(layout, [("s0", "s1"), ("s0", "s2"), ("u", "s1"), ("s1", "s1")]).tied()
    assert set(g.edges()) == {("s0", "s1"), ("s1", "s2"), ("s0", "s2"), ("u", "s0"), ("u", "s1"), ("u", "s2"),
                              ("s0", "s0"), ("s1", "s1"), ("s2", "s2")}
    model = CausalWorldModel(layout, g, hidden_size=8)
    names = layout.source_names
    order = lambda j: [names[i] for i in model._parents(model._structure()["others"], j)]
    assert order(1) == ["s0", "u"]
    assert order(2) == ["s1", "s0", "u"]  # the slot below first, then the one under it
    # Two instances per group (Unlock's doors): a cross-instance edge has no other image.
    two = NodeLayout([Node("d0", 2), Node("d1", 2)], [Node("u", 2)], tied=[("d0", "d1")])
    assert set(CausalGraph.from_edges(two, [("d0", "d1")]).tied().edges()) == {("d0", "d1")}


def test_no_gradient_path_equals_the_autograd_path_on_mixed_layouts():
    # Without gradients the recursion takes the per-step gate terms as they are, overwrites the rows
    # of targets that read a categorical source at a mixed step, and computes tanh as
    # 2 sigmoid(2x) - 1 on CPU: all of it must give the autograd path's parameters.
    from torchrl_grader.modules.world_model import _tanh_

    x = torch.linspace(-12, 12, 10001)
    assert (_tanh_(x.clone()) - torch.tanh(x)).abs().max() < 2e-7
    layout = NodeLayout(
        [Node("pos", 2, "continuous"), Node("flag", 3), Node("vel", 1, "continuous"), Node("mode", 4)],
        [Node("force", 2, "continuous"), Node("switch", 2)],
    )
    adj = torch.zeros(6, 4, dtype=torch.bool)
    adj[torch.arange(4), torch.arange(4)] = True
    adj[1, 0] = adj[4, 0] = True  # pos reads flag (categorical), then force (continuous)
    adj[0, 1] = adj[5, 1] = True  # flag reads pos (continuous), then switch (categorical)
    adj[4, 2] = adj[3, 2] = adj[1, 2] = True  # vel: flag, mode, force
    adj[2, 3] = True  # mode: vel
    graph = CausalGraph(layout, adj)
    torch.manual_seed(0)
    model = CausalWorldModel(layout, graph, hidden_size=8)
    # at least one parent step mixes targets with categorical and continuous sources
    steps = model._structure()["recursive"][2]
    assert any(not all_cat and not all_cont for _, _, all_cat, all_cont, *_ in steps)
    obs, act = random_batch(layout, 64)
    with_grad = model.forward_params(obs, act)
    with torch.no_grad():
        without = model.forward_params(obs, act)
    assert torch.allclose(with_grad, without, atol=1e-5), (with_grad - without).abs().max()
    # and a non-parent still cannot change a prediction on that path
    obs2 = obs.clone()
    obs2[:, 5] += 5.0  # vel (flat column 5) is a parent of mode only (and of itself)
    with torch.no_grad():
        moved = model.forward_params(obs2, act)
    assert torch.equal(moved[:, 0], without[:, 0]) and torch.equal(moved[:, 1], without[:, 1])
    assert not torch.allclose(moved[:, 3], without[:, 3])


def _offset_system(n, seed=0):
    """x' = x + 0.3 u (2-d position in the hundreds of metres), flag' = flag: a Crash-like scale."""
    layout = NodeLayout([Node("pos", 2, "continuous"), Node("flag", 3)], [Node("force", 2, "continuous")])
    g = torch.Generator().manual_seed(seed)
    pos = 300.0 + 100.0 * torch.randn(n, 2, generator=g)
    flag = torch.eye(3)[torch.randint(3, (n,), generator=g)]
    act = torch.rand(n, 2, generator=g) * 2 - 1
    obs = torch.cat([pos, flag], -1)
    nxt = torch.cat([pos + 0.3 * act, flag], -1)
    return layout, TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [n])


def test_normalization_is_identity_until_set_and_skips_categorical_layouts(chem):
    layout, data = _offset_system(64)
    torch.manual_seed(0)
    model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8)
    before = model.forward_params(data["observation"], data["action"])
    assert not bool(model.normalized)
    model.set_normalization(data["observation"], data["action"], data["next", "observation"])
    after = model.forward_params(data["observation"], data["action"])
    assert bool(model.normalized) and not torch.allclose(before[:, 0], after[:, 0])
    # a categorical-only layout has nothing to normalize: the model stays exactly as it was
    cat_model = CausalWorldModel(chem.node_layout, chem.true_graph, hidden_size=8)
    obs, act = random_batch(chem.node_layout, 16)
    ref = cat_model.forward_params(obs, act)
    cat_model.set_normalization(obs, act, obs)
    assert not bool(cat_model.normalized) and torch.equal(cat_model.forward_params(obs, act), ref)


def test_normalization_predicts_a_scaled_residual_on_the_own_value():
    layout, data = _offset_system(256)
    obs, act, nxt = data["observation"], data["action"], data["next", "observation"]
    adj = CausalGraph.full(layout).adjacency.clone()
    model = CausalWorldModel(layout, CausalGraph(layout, adj), hidden_size=8)
    model.set_normalization(obs, act, nxt)
    with torch.no_grad():
        model.dec_weight.zero_()
        model.dec_bias.zero_()
    params = model.forward_params(obs, act)
    delta_std = (nxt[:, :2] - obs[:, :2]).std(0)
    assert torch.allclose(params[:, 0, :2], obs[:, :2])  # raw 0: the mean is the current value
    assert torch.allclose(params[:, 0, 2:4], delta_std.log().expand(256, 2))
    assert torch.allclose(model.in_scale_obs[:2], 1 / obs[:, :2].std(0)) and model.in_scale_obs[2:].eq(1).all()
    adj[0, 0] = False  # pos no longer reads its own value: no residual on it
    model.graph.update_(adj)
    assert torch.allclose(model.forward_params(obs, act)[:, 0, :2], torch.zeros(256, 2))


def test_normalized_model_learns_large_offset_dynamics_the_raw_one_does_not():
    layout, train = _offset_system(2048, seed=0)
    _, test = _offset_system(512, seed=1)
    errors = {}
    for normalize in (False, True):
        torch.manual_seed(0)
        model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=16)
        if normalize:
            model.set_normalization(train["observation"], train["action"], train["next", "observation"])
        loss_fn, opt = CausalWorldModelLoss(model), torch.optim.Adam(model.parameters(), lr=1e-3)
        gen = torch.Generator().manual_seed(0)
        for _ in range(300):
            batch = train[torch.randint(2048, (256,), generator=gen)]
            out = loss_fn(batch)
            opt.zero_grad()
            (out["loss_gaussian"] + out["loss_categorical"]).backward()
            opt.step()
        with torch.no_grad():
            pred = model.predict(test["observation"], test["action"])
        errors[normalize] = float((pred[:, :2] - test["next", "observation"][:, :2]).pow(2).mean().sqrt())
    # the position moves by at most 0.3 per step; measured RMSE 0.002 (normalized) vs 319 (raw)
    assert errors[True] < 0.1 and errors[False] > 10 * errors[True], errors


def test_normalization_state_dict_round_trip_and_bad_input():
    layout, data = _offset_system(64)
    model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8)
    model.set_normalization(data["observation"], data["action"], data["next", "observation"])
    other = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8)
    other.load_state_dict(model.state_dict())
    assert bool(other.normalized) and torch.equal(
        other.forward_params(data["observation"], data["action"]), model.forward_params(data["observation"], data["action"]))
    # a state dict from before normalization existed loads as an unnormalized model
    old = {k: v for k, v in model.state_dict().items() if k not in CausalWorldModel._NORMALIZATION}
    fresh = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8)
    fresh.load_state_dict(old)
    assert not bool(fresh.normalized)
    with pytest.raises(ValueError, match=r"observation must be \[B, 5\]"):
        model.set_normalization(data["observation"][:, :4], data["action"], data["next", "observation"])
    with pytest.raises(ValueError, match="at least 2 transitions"):
        model.set_normalization(data["observation"][:1], data["action"][:1], data["next", "observation"][:1])
