"""CausalWorldModel(instance_pool=...): untied targets that read objects of tied groups, one pass
per present object, pooled; and the layout's ``absent`` marker, and tied normalization."""
import pathlib
import sys

import pytest
import torch

import grader_envs
from torchrl_grader import CausalGraph, CausalWorldModel, Node, NodeLayout

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))


def crash_layout():
    return grader_envs.CrashEnv(setting="C", split="test").node_layout


def crash_batch(layout, b, present1=True, generator=None):
    g = generator or torch.Generator().manual_seed(0)
    obs = torch.randn(b, layout.state_dim, generator=g) * 3
    sl, names = layout.state_slices(), layout.state_names
    for k in (0, 1):
        code = torch.randint(0, 2, (b,), generator=g) if (k == 0 or present1) else torch.full((b,), 2)
        obs[:, sl[names.index(f"crash{k}")]] = torch.eye(3)[code]
    act = torch.rand(b, layout.action_dim, generator=g) * 2 - 1
    return obs, act


def swap_objects(layout, obs):
    sl, names, out = layout.state_slices(), layout.state_names, obs.clone()
    for a, b in layout.tied:
        out[:, sl[names.index(a)]] = obs[:, sl[names.index(b)]]
        out[:, sl[names.index(b)]] = obs[:, sl[names.index(a)]]
    return out


def normalized_model(layout, graph, pool, seed=0):
    torch.manual_seed(seed)
    model = CausalWorldModel(layout, graph, hidden_size=16, instance_pool=pool)
    obs, act = crash_batch(layout, 256, generator=torch.Generator().manual_seed(seed + 1))
    model.set_normalization(obs, act, obs + 0.3 * torch.randn(obs.shape, generator=torch.Generator().manual_seed(2)))
    return model


# -- layout ---------------------------------------------------------------------------------------
def test_layout_absent_marker_validation_and_round_trip():
    state = [Node("d0", 1, "continuous"), Node("d1", 1, "continuous"), Node("p0", 2), Node("p1", 2), Node("x", 2)]
    action = [Node("a", 2)]
    tied = [("d0", "d1"), ("p0", "p1")]
    layout = NodeLayout(state, action, tied=tied, absent=("p0", 1))
    assert layout.presence_nodes() == (("p0", "p1"), 1)
    back = NodeLayout.from_dict(layout.to_dict())
    assert back == layout and hash(back) == hash(layout)
    assert NodeLayout(state, action, tied=tied) != layout  # the marker is part of the layout
    assert NodeLayout(state, action, tied=tied).presence_nodes() is None
    with pytest.raises(ValueError, match="not a member of a tied group"):
        NodeLayout(state, action, tied=tied, absent=("x", 1))
    with pytest.raises(ValueError, match="must be a categorical node"):
        NodeLayout(state, action, tied=tied, absent=("d0", 0))
    with pytest.raises(ValueError, match=r"an int in \[0, 2\)"):
        NodeLayout(state, action, tied=tied, absent=("p0", 2))
    with pytest.raises(ValueError, match="pair"):
        NodeLayout(state, action, tied=tied, absent="p0")


def test_crash_layout_declares_the_absent_pedestrian():
    layout = crash_layout()
    assert layout.presence_nodes() == (("crash0", "crash1"), grader_envs.crash.ABSENT)


# -- model: errors ------------------------------------------------------------------------------------
def test_instance_pool_errors():
    layout = crash_layout()
    with pytest.raises(ValueError, match="not one of"):
        CausalWorldModel(layout, CausalGraph.full(layout), instance_pool="max")
    plain = NodeLayout(list(layout.state), list(layout.action), tied=layout.tied)
    with pytest.raises(ValueError, match="absent"):
        CausalWorldModel(plain, CausalGraph.full(plain), instance_pool="largest")
    uneven = NodeLayout([Node("a0", 2), Node("a1", 2), Node("a2", 2), Node("b0", 2), Node("b1", 2)], [Node("u", 2)],
                        tied=[("a0", "a1", "a2"), ("b0", "b1")], absent=("b0", 1))
    with pytest.raises(ValueError, match="one length"):
        CausalWorldModel(uneven, CausalGraph.full(uneven), instance_pool="mean")


# -- model: structure ------------------------------------------------------------------------------
@pytest.mark.parametrize("pool", ["largest", "mean"])
def test_pooled_target_is_symmetric_in_the_objects(pool):
    layout = crash_layout()
    env = grader_envs.CrashEnv(setting="C", split="test")
    model = normalized_model(layout, env.true_graph, pool)
    obs, act = crash_batch(layout, 128)
    j = layout.state_names.index("ego_vel")
    with torch.no_grad():
        a, b = model.forward_params(obs, act), model.forward_params(swap_objects(layout, obs), act)
    torch.testing.assert_close(a[:, j], b[:, j], rtol=0, atol=1e-5)
    # and the un-pooled model is not (the test could fail)
    plain = CausalWorldModel(layout, env.true_graph, hidden_size=16)
    plain.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert (plain.forward_params(obs, act)[:, j] - plain.forward_params(swap_objects(layout, obs), act)[:, j]).abs().max() > 1e-3


@pytest.mark.parametrize("pool", ["largest", "mean"])
def test_absent_object_cannot_change_the_prediction_and_one_object_is_the_plain_model(pool):
    layout = crash_layout()
    # the discovered kind of graph: ego_vel reads pedestrian 0 only
    true = grader_envs.CrashEnv(setting="C", split="test").true_graph
    adj = true.adjacency.clone()
    j = layout.state_names.index("ego_vel")
    for name in ("ped1_pos", "crash1"):
        adj[layout.index(name), j] = False
    graph = CausalGraph(layout, adj)
    model = normalized_model(layout, graph, pool)
    obs, act = crash_batch(layout, 128, present1=False)
    moved = obs.clone()
    for name in ("ped1_pos", "ped1_vel"):
        moved[:, layout.state_slices()[layout.state_names.index(name)]] += 7.0
    with torch.no_grad():
        base = model.forward_params(obs, act)
        torch.testing.assert_close(base[:, j], model.forward_params(moved, act)[:, j], rtol=0, atol=0)
        # one object present: exactly the un-pooled model of the same weights
        plain = CausalWorldModel(layout, graph, hidden_size=16)
        plain.load_state_dict(model.state_dict())
        torch.testing.assert_close(base, plain.forward_params(obs, act), rtol=0, atol=1e-6)
    # with both present, pedestrian 1 is read although the graph names pedestrian 0 only
    obs2, act2 = crash_batch(layout, 128, present1=True)
    moved2 = obs2.clone()
    moved2[:, layout.state_slices()[layout.state_names.index("ped1_pos")]] += 7.0
    with torch.no_grad():
        assert (model.forward_params(obs2, act2)[:, j] - model.forward_params(moved2, act2)[:, j]).abs().max() > 1e-3


def test_pooling_rules_pick_the_largest_change_or_average():
    layout = crash_layout()
    graph = grader_envs.CrashEnv(setting="C", split="test").true_graph
    j = layout.state_names.index("ego_vel")
    obs, act = crash_batch(layout, 256)
    both = obs[:, layout.state_slices()[layout.state_names.index("crash1")]].argmax(-1) != 2
    assert both.all()
    for pool in ("largest", "mean"):
        model = normalized_model(layout, graph, pool)
        # the per-object passes, computed by the plain model (object 0's graph) on swapped inputs
        adj, pooled = model._pooled_adjacency(graph.adjacency)
        assert [layout.state_names[t] for t in pooled] == ["ego_vel"]
        plain = CausalWorldModel(layout, CausalGraph(layout, adj), hidden_size=16)
        plain.load_state_dict(model.state_dict())
        with torch.no_grad():
            got = model.forward_params(obs, act)[:, j]
            p0 = plain.forward_params(obs, act)[:, j]
            p1 = plain.forward_params(swap_objects(layout, obs), act)[:, j]
        if pool == "mean":
            torch.testing.assert_close(got, (p0 + p1) / 2, rtol=0, atol=1e-5)
            continue
        d = layout.state[j].size
        current = obs[:, layout.state_slices()[j]]
        scale = model.out_scale[j, :d]
        s0 = (((p0[:, :d] - current) / scale) ** 2).sum(-1)
        s1 = (((p1[:, :d] - current) / scale) ** 2).sum(-1)
        expect = torch.where((s1 > s0)[:, None], p1, p0)
        torch.testing.assert_close(got, expect, rtol=0, atol=1e-5)
        assert 0 < int((s1 > s0).sum()) < obs.shape[0]  # both objects get picked somewhere


def test_pooled_model_trains_and_its_backward_matches_autograd_of_the_passes():
    layout = crash_layout()
    graph = grader_envs.CrashEnv(setting="C", split="test").true_graph
    model = normalized_model(layout, graph, "mean")
    obs, act = crash_batch(layout, 64)
    j = layout.state_names.index("ego_vel")
    model.forward_params(obs, act)[:, j].pow(2).sum().backward()
    got = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    adj, _ = model._pooled_adjacency(graph.adjacency)
    plain = CausalWorldModel(layout, CausalGraph(layout, adj), hidden_size=16)
    plain.load_state_dict(model.state_dict())
    ((plain.forward_params(obs, act)[:, j] + plain.forward_params(swap_objects(layout, obs), act)[:, j]) / 2
     ).pow(2).sum().backward()
    for n, p in plain.named_parameters():
        if p.grad is not None:
            torch.testing.assert_close(got[n], p.grad, rtol=1e-4, atol=1e-4)


# -- normalization ----------------------------------------------------------------------------------
def test_tied_members_share_normalization_without_absent_rows():
    layout = crash_layout()
    model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8)
    obs, act = crash_batch(layout, 512, present1=False)
    sl, names = layout.state_slices(), layout.state_names
    for name in ("ped1_pos", "ped1_vel"):
        obs[:, sl[names.index(name)]] = 0.0  # the absent pedestrian: constant zeros
    nxt = obs + 0.5 * torch.randn(obs.shape, generator=torch.Generator().manual_seed(3))
    for name in ("ped1_pos", "ped1_vel"):
        nxt[:, sl[names.index(name)]] = 0.0
    model.set_normalization(obs, act, nxt)
    for a, b in (("ped0_pos", "ped1_pos"), ("ped0_vel", "ped1_vel")):
        ia, ib = names.index(a), names.index(b)
        torch.testing.assert_close(model.in_scale_obs[sl[ia]], model.in_scale_obs[sl[ib]])
        torch.testing.assert_close(model.in_shift_obs[sl[ia]], model.in_shift_obs[sl[ib]])
        torch.testing.assert_close(model.out_scale[ia], model.out_scale[ib])
        # the statistics are the present pedestrian's, not diluted by the absent one's zeros
        block = obs[:, sl[ia]]
        torch.testing.assert_close(model.in_scale_obs[sl[ia]], 1.0 / block.std(0))
        assert float(model.out_scale[ib, 0]) > 0.3  # not min_std: pedestrian 1 can move at test


# -- learning: one object in training, two at test ------------------------------------------------
def test_pooled_model_carries_a_braking_rule_to_a_second_object():
    """benchmarks/tied_composition.py's miniature with ``x' = x - max_k f(d_k)``: the pooled model
    fitted on one-instance data predicts the second instance's drop (the plain model cannot: it
    never saw ``d1`` vary)."""
    import tied_composition as tc

    g = torch.Generator().manual_seed(0)
    one, test = tc.transitions(3000, False, g, "max"), tc.transitions(1000, True, g, "max")
    one_p, test_p = tc.with_presence(one, False), tc.with_presence(test, True)
    graph = CausalGraph.from_edges(tc.POOL_LAYOUT, tc.POOL_EDGES)
    model = tc.fit(graph, one_p, steps=400, seed=0, lr=3e-3, instance_pool="largest")
    obs, nxt = test["observation"], test["next", "observation"][:, 0]
    ignore = ((obs[:, 0] - tc.bump(obs[:, 1]) - nxt) ** 2).mean()  # what a model ignoring d1 gets at best
    with torch.no_grad():
        pred = model(test_p.clone())["predicted_observation"][:, 0]
    mse = ((pred - nxt) ** 2).mean()
    assert ignore > 0.05
    assert mse < 0.3 * ignore, (float(mse), float(ignore))
