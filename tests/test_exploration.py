"""EventSimilarityBonus / RecordContexts: directed exploration of a goal node's rare events."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, Node, NodeLayout
from torchrl_grader.envs import EventSimilarityBonus, RecordContexts

# state: x (3 values), y (3), z (2, not a parent of d), d (2, the goal); action a (3)
LAYOUT = NodeLayout([Node("x", 3), Node("y", 3), Node("z", 2), Node("d", 2)], [Node("a", 3)])
SIZES = [3, 3, 2, 2]


def flat(rows, sizes=SIZES):
    """One-hot flat rows from integer codes ``[[x, y, z, d], ...]``."""
    rows = torch.as_tensor(rows)
    return torch.cat([torch.nn.functional.one_hot(rows[:, i], s).float() for i, s in enumerate(sizes)], -1)


def act(codes):
    return torch.nn.functional.one_hot(torch.as_tensor(codes), 3).float()


def graph():
    return CausalGraph.from_edges(LAYOUT, [("x", "d"), ("y", "d"), ("d", "d"), ("a", "d"),
                                           ("x", "x"), ("a", "x")])


def buffer_with(states, actions, next_states):
    rb = ReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(TensorDict({"observation": flat(states), "action": act(actions),
                          "next": {"observation": flat(next_states)}}, [len(states)]))
    return rb


def test_bonus_values_follow_similarity_visits_and_events():
    # d opened once at (x=2, y=2, a=2); the context (x=2, y=0, a=2) was tried once, without event.
    rb = buffer_with([[2, 2, 0, 0], [2, 0, 0, 0]], [2, 2], [[2, 2, 0, 1], [2, 0, 0, 0]])
    bonus = EventSimilarityBonus(rb, graph(), ["d"], scale=1.0)
    queries = flat([[2, 2, 1, 0],   # the event's context; z is no parent of d, so it is the same context
                    [2, 0, 0, 0],   # 3 of 4 parents agree, visited once
                    [2, 1, 0, 0],   # 3 of 4, never visited
                    [0, 1, 0, 0],   # 2 of 4, never visited
                    [0, 0, 1, 1]])  # 0 of 4 (d=1 differs too)
    got = bonus(queries, act([2, 2, 2, 2, 0])).squeeze(-1)
    torch.testing.assert_close(got, torch.tensor([0.0, 0.75 / 2, 0.75, 0.5, 0.0]))
    torch.testing.assert_close(bonus.similarity(queries[:2], act([2, 2]))[:, 0], torch.tensor([1.0, 0.75]))
    # scale is linear; a goal node that never changed gives nothing
    half = EventSimilarityBonus(rb, graph(), ["d"], scale=0.5)(queries, act([2, 2, 2, 2, 0])).squeeze(-1)
    torch.testing.assert_close(half, got / 2)
    none = EventSimilarityBonus(rb, graph(), ["z"], scale=1.0)(queries, act([2, 2, 2, 2, 0]))
    assert none.shape == (5, 1) and not none.any()


def test_observe_counts_until_the_buffer_is_written_and_graph_changes_apply():
    rb = buffer_with([[2, 2, 0, 0]], [2], [[2, 2, 0, 1]])
    g = graph()
    bonus = EventSimilarityBonus(rb, g, ["d"], scale=1.0)
    q, a = flat([[2, 1, 0, 0]]), act([2])
    assert bonus(q, a).item() == pytest.approx(0.75)
    bonus.observe(q, a)
    assert bonus(q, a).item() == pytest.approx(0.75 / 2)
    bonus.observe(q, a)
    assert bonus(q, a).item() == pytest.approx(0.75 / 3)
    # the observed transitions reach the buffer: counted once, from the buffer
    rb.extend(TensorDict({"observation": q.expand(2, -1), "action": a.expand(2, -1),
                          "next": {"observation": q.expand(2, -1)}}, [2]))
    assert bonus(q, a).item() == pytest.approx(0.75 / 3)
    # batch shapes are kept
    assert bonus(q.expand(4, 2, -1), a.expand(4, 2, -1)).shape == (4, 2, 1)
    # the graph is read when it changes: without y -> d, the query is the event's context (x, d, a)
    g.adjacency[LAYOUT.source_names.index("y"), LAYOUT.state_names.index("d")] = False
    assert bonus(q, a).item() == 0.0
    assert bonus(flat([[0, 1, 0, 0]]), a).item() == pytest.approx(2 / 3)


def test_model_env_adds_the_bonus_only_while_exploring():
    rb = buffer_with([[2, 2, 0, 0]], [2], [[2, 2, 0, 1]])
    bonus = EventSimilarityBonus(rb, graph(), ["d"], scale=1.0)
    model = CausalWorldModel(LAYOUT, graph(), hidden_size=8)
    plain = CausalModelEnv(model, goal_nodes=["d"])
    env = CausalModelEnv(model, goal_nodes=["d"], exploration_bonus=bonus)
    start = TensorDict({"observation": flat([[2, 1, 0, 0], [0, 0, 0, 0]]),
                        "desired_goal": torch.tensor([[0.0, 1.0]] * 2)}, [2])

    def reward(e):
        td = e.reset(start.clone())
        td.set("action", act([2, 0]))
        return e.step(td)["next", "reward"].squeeze(-1)

    expected = bonus(start["observation"], act([2, 0])).squeeze(-1)
    assert expected[0] > 0
    with set_exploration_type(ExplorationType.RANDOM):
        torch.testing.assert_close(reward(env), reward(plain) + expected)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(reward(env), reward(plain))
    with pytest.raises(TypeError, match="exploration_bonus must be callable"):
        CausalModelEnv(model, exploration_bonus=3)


def test_record_contexts_passes_acted_contexts_to_the_bonus():
    rb = buffer_with([[2, 2, 0, 0]], [2], [[2, 2, 0, 1]])
    bonus = EventSimilarityBonus(rb, graph(), ["d"], scale=1.0)
    policy = TensorDictModule(lambda obs: act([2]).expand(obs.shape[0], -1), ["observation"], ["action"])
    recorder = RecordContexts(policy, bonus)
    assert recorder.in_keys == ["observation"] and recorder.out_keys == ["action"]
    q = flat([[2, 1, 0, 0]])
    before = bonus(q, act([2])).item()
    out = recorder(TensorDict({"observation": q}, [1]))
    torch.testing.assert_close(out["action"], act([2]))
    assert bonus(q, act([2])).item() == pytest.approx(before / 2)
    with pytest.raises(TypeError, match="observe"):
        RecordContexts(policy, object())


def test_bad_arguments_are_rejected():
    rb, g = ReplayBuffer(storage=LazyTensorStorage(4)), graph()
    with pytest.raises(ValueError, match="nodes must be state nodes"):
        EventSimilarityBonus(rb, g, ["a"])
    with pytest.raises(ValueError, match="nodes must be state nodes"):
        EventSimilarityBonus(rb, g, [])
    with pytest.raises(ValueError, match="scale must be"):
        EventSimilarityBonus(rb, g, ["d"], scale=-1)
    with pytest.raises(ValueError, match="window must be"):
        EventSimilarityBonus(rb, g, ["d"], window=0)
    mixed = NodeLayout([Node("p", 2, kind="continuous"), Node("d", 2)], [Node("a", 2)])
    with pytest.raises(ValueError, match="continuous"):
        EventSimilarityBonus(rb, CausalGraph.full(mixed), ["d"])
    # an empty buffer gives no bonus
    bonus = EventSimilarityBonus(rb, g, ["d"])
    assert not bonus(flat([[0, 0, 0, 0]]), act([0])).any()
