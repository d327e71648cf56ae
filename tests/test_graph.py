import json

import pytest
import torch

from torchrl_grader import CausalGraph, Node, NodeLayout


@pytest.fixture
def layout():
    return NodeLayout([Node("a", 3), Node("b", 2), Node("c", 2, "continuous")], [Node("u", 4)])


def test_node_validation():
    with pytest.raises(ValueError, match="unknown node kind 'discrete'"):
        Node("x", 3, "discrete")
    with pytest.raises(ValueError, match="size must be a positive int"):
        Node("x", 0)
    with pytest.raises(ValueError, match="at least 2 categories"):
        Node("x", 1)


def test_layout_sizes_and_duplicates(layout):
    assert (layout.num_state, layout.num_action, layout.state_dim, layout.action_dim) == (3, 1, 7, 4)
    assert layout.source_names == ["a", "b", "c", "u"]
    assert layout.state_slices()[1] == slice(3, 5)
    with pytest.raises(ValueError, match="repeated: \\['a'\\]"):
        NodeLayout([Node("a", 2), Node("a", 2)], [])


def test_layout_width_errors(layout):
    with pytest.raises(ValueError, match="'observation' has trailing width"):
        layout.check_widths(torch.zeros(4, 6), torch.zeros(4, 4))
    with pytest.raises(ValueError, match="'action' has trailing width"):
        layout.check_widths(torch.zeros(4, 7), torch.zeros(4, 5))


def test_adjacency_shape_and_dtype_errors(layout):
    with pytest.raises(ValueError, match=r"shape \[M \+ N, M\] = \[4, 3\]"):
        CausalGraph(layout, torch.zeros(3, 4, dtype=torch.bool))
    with pytest.raises(TypeError, match="bool tensor"):
        CausalGraph(layout, torch.zeros(4, 3))


def test_metrics_against_known_graph(layout):
    true = CausalGraph.from_edges(layout, [("a", "a"), ("u", "a"), ("b", "c")])
    est = CausalGraph.from_edges(layout, [("a", "a"), ("u", "b"), ("b", "c")])
    m = est.metrics(true)
    assert m["shd"] == 2 and m["tp"] == 2 and m["fp"] == 1 and m["fn"] == 1
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)
    assert m["accuracy"] == pytest.approx(10 / 12)
    empty = CausalGraph.empty(layout).metrics(CausalGraph.empty(layout))
    assert empty["precision"] == 1.0 and empty["recall"] == 1.0 and empty["shd"] == 0
    assert CausalGraph.full(layout).shd(CausalGraph.empty(layout)) == 12


def test_json_round_trip(layout, tmp_path):
    g = CausalGraph.from_edges(layout, [("u", "a"), ("c", "b")])
    d = json.loads(json.dumps(g.to_dict()))
    assert CausalGraph.from_dict(d) == g
    g.save_json(tmp_path / "g.json")
    assert CausalGraph.load_json(tmp_path / "g.json") == g
    assert CausalGraph.from_dict(d).edges() == [("c", "b"), ("u", "a")]


def test_update_in_place_is_seen_by_holders(layout):
    g = CausalGraph.empty(layout)
    holder = g.adjacency
    g.update_(CausalGraph.full(layout))
    assert holder.all() and g.version == 1
    with pytest.raises(ValueError, match="shape"):
        g.update_(torch.ones(2, 2, dtype=torch.bool))


def test_picture_marks_errors(layout, tmp_path):
    true = CausalGraph.from_edges(layout, [("a", "a"), ("u", "a")])
    est = CausalGraph.from_edges(layout, [("a", "a"), ("b", "c")])
    fig = est.draw(true)
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert sorted(texts) == ["+", "-"]  # one false positive, one missed edge
    assert "SHD 2" in fig.axes[0].get_title()
    est.save_picture(tmp_path / "g.png", true)
    assert (tmp_path / "g.png").read_bytes()[:4] == b"\x89PNG"
