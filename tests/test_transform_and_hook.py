import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

import grader_envs  # noqa: F401
from torchrl_grader import CausalDiscoveryHook, CausalGraph, CausalMaskTransform, Node, NodeLayout


def chem_env(graph):
    return TransformedEnv(GymEnv("grader/Chemistry-v0", num_objects=4), CausalMaskTransform(graph))


def test_transform_env_path_specs_and_in_place_updates():
    layout = grader_envs.ChemistryEnv(num_objects=4).node_layout
    graph = CausalGraph.empty(layout)
    env = chem_env(graph)
    check_env_specs(env)
    td = env.rollout(3)
    assert td["causal_mask"].shape == (td.shape[0], 5, 4) and not td["causal_mask"].any()
    graph.update_(CausalGraph.full(layout))
    td = env.rollout(3)
    assert td["causal_mask"].all() and td["next", "causal_mask"].all()


def test_transform_replay_buffer_path():
    layout = NodeLayout([Node("x", 2)], [Node("a", 2)])
    graph = CausalGraph.empty(layout)
    rb = ReplayBuffer(storage=LazyTensorStorage(10), batch_size=4, transform=CausalMaskTransform(graph))
    rb.extend(TensorDict({"observation": torch.zeros(10, 2)}, [10]))
    assert not rb.sample()["causal_mask"].any()
    graph.update_(CausalGraph.full(layout))
    assert rb.sample()["causal_mask"].all()
    with pytest.raises(TypeError, match="expects a CausalGraph"):
        CausalMaskTransform(torch.ones(2, 1, dtype=torch.bool))


def make_batch(n, dependent: bool, done_every=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randint(2, (n,), generator=g)
    a = torch.randint(2, (n,), generator=g)
    nxt = a if dependent else torch.randint(2, (n,), generator=g)
    oh = lambda v: torch.nn.functional.one_hot(v, 2).float()
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[done_every - 1::done_every] = True
    return TensorDict({"observation": oh(x), "action": oh(a), ("next", "observation"): oh(nxt), ("next", "done"): done}, [n])


def test_hook_runs_every_k_episodes_on_recent_window_and_removes_edges():
    layout = NodeLayout([Node("x", 2)], [Node("a", 2)])
    graph = CausalGraph.full(layout)
    true = CausalGraph.from_edges(layout, [("a", "x")])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(400))
    hook = CausalDiscoveryHook(rb, graph, every_episodes=20, window=200, true_graph=true)
    for i in range(2):  # 20 episodes of dependent data -> one discovery
        batch = make_batch(100, True, seed=i)
        rb.extend(batch)
        hook(batch)
    assert hook.num_discoveries == 1 and graph.edges() == [("a", "x")]
    assert hook.log()["shd"] == 0.0 and hook.log() is None  # logged once
    for i in range(4):  # newer, independent data fills the window: the edge must go
        batch = make_batch(100, False, seed=10 + i)
        rb.extend(batch)
        hook(batch)
    assert hook.num_discoveries == 3 and graph.num_edges == 0
    assert hook.last_metrics["shd"] == 1.0


def two_node_batch(n, x_reads_a: bool, y_reads_a: bool, seed: int):
    # x' = a and / or y' = a, else fresh noise; 10-step episodes.
    g = torch.Generator().manual_seed(seed)
    x, y, a, nx, ny = (torch.randint(2, (n,), generator=g) for _ in range(5))
    oh = lambda v: torch.nn.functional.one_hot(v, 2).float()
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[9::10] = True
    nxt = torch.cat([oh(a if x_reads_a else nx), oh(a if y_reads_a else ny)], -1)
    return TensorDict({"observation": torch.cat([oh(x), oh(y)], -1), "action": oh(a),
                       ("next", "observation"): nxt, ("next", "done"): done}, [n])


def test_hook_hold_parents_keeps_found_parents_of_the_named_nodes_only():
    # Both x and y read a in the first window, neither in the later ones: without hold_parents
    # both edges go; with hold_parents=["x"] a -> x stays and a -> y goes. The first discovery
    # replaces the initial full graph (it is not held), so x gets no spurious parent.
    layout = NodeLayout([Node("x", 2), Node("y", 2)], [Node("a", 2)])
    results = {}
    for held in ((), ("x",)):
        graph = CausalGraph.full(layout)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
        hook = CausalDiscoveryHook(rb, graph, every_episodes=20, window=200, hold_parents=held)
        history, held_log = [], []
        for i, dependent in enumerate((True, True, False, False, False, False)):
            batch = two_node_batch(100, dependent, dependent, seed=i)
            rb.extend(batch)
            hook(batch)
            if i % 2:
                history.append(sorted(graph.edges()))
                held_log.append(hook.last_metrics.get("held_edges"))
        assert hook.num_discoveries == 3
        assert history[0] == [("a", "x"), ("a", "y")]
        results[held] = history[-1]
        # held_edges: edges into the held nodes that the estimate dropped (a -> x at discoveries 2-3)
        assert held_log == ([0.0, 1.0, 1.0] if held else [None, None, None])
        if held:  # the state dict carries the held graph; a reloaded hook keeps holding it
            other_graph = CausalGraph.full(layout)
            other = CausalDiscoveryHook(rb, other_graph, every_episodes=20, window=200, hold_parents=held)
            other.load_state_dict(hook.state_dict())
            other.run_discovery()
            assert sorted(other_graph.edges()) == [("a", "x")]
    assert results[()] == []
    assert results[("x",)] == [("a", "x")]
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    with pytest.raises(ValueError, match=r"hold_parents \['a'\] are not state nodes"):
        CausalDiscoveryHook(rb, CausalGraph.full(layout), hold_parents=["a"])
    with pytest.raises(ValueError, match="got the string 'x'"):
        CausalDiscoveryHook(rb, CausalGraph.full(layout), hold_parents="x")


def test_hook_recent_is_in_write_order_after_wraparound():
    layout = NodeLayout([Node("x", 2)], [Node("a", 2)])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(8))
    hook = CausalDiscoveryHook(rb, CausalGraph.full(layout), window=5)
    rb.extend(TensorDict({"t": torch.arange(11)}, [11]))
    assert hook.recent()["t"].tolist() == [6, 7, 8, 9, 10]


def test_hook_state_dict_round_trip():
    layout = NodeLayout([Node("x", 2)], [Node("a", 2)])
    graph = CausalGraph.full(layout)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200))
    hook = CausalDiscoveryHook(rb, graph, every_episodes=5)
    batch = make_batch(100, True)
    rb.extend(batch)
    hook(batch)
    state = hook.state_dict()
    other_graph = CausalGraph.full(layout)
    other = CausalDiscoveryHook(rb, other_graph, every_episodes=5)
    other.load_state_dict(state)
    assert other_graph == graph and other.episodes == hook.episodes == 10 and other.num_discoveries == 1
    with pytest.raises(ValueError, match="eta must lie in"):
        CausalDiscoveryHook(rb, graph, eta=0)


def test_hook_oracle_columns_replace_only_the_named_targets():
    # x' = a (discoverable), y' independent of everything, but the "true" graph claims x -> y:
    # with oracle_columns=["y"] the y column is the true one whatever the data say, x stays discovered.
    layout = NodeLayout([Node("x", 2), Node("y", 2)], [Node("a", 2)])
    true = CausalGraph.from_edges(layout, [("a", "x"), ("x", "y")])
    g = torch.Generator().manual_seed(0)
    n = 400
    x, y, a, ny = (torch.randint(2, (n,), generator=g) for _ in range(4))
    oh = lambda v: torch.nn.functional.one_hot(v, 2).float()
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[9::10] = True
    batch = TensorDict({"observation": torch.cat([oh(x), oh(y)], -1), "action": oh(a),
                        ("next", "observation"): torch.cat([oh(a), oh(ny)], -1), ("next", "done"): done}, [n])
    results = {}
    for columns in ((), ("y",)):
        graph = CausalGraph.full(layout)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n))
        rb.extend(batch)
        hook = CausalDiscoveryHook(rb, graph, every_episodes=40, true_graph=true, oracle_columns=columns)
        hook(batch)
        assert hook.num_discoveries == 1
        results[columns] = sorted(graph.edges())
    assert results[()] == [("a", "x")]
    assert results[("y",)] == [("a", "x"), ("x", "y")]
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n))
    with pytest.raises(ValueError, match="needs true_graph"):
        CausalDiscoveryHook(rb, CausalGraph.full(layout), oracle_columns=["y"])
    with pytest.raises(ValueError, match="not state nodes"):
        CausalDiscoveryHook(rb, CausalGraph.full(layout), true_graph=true, oracle_columns=["a"])
