import pytest
import torch
from recipe_utils import compose_config, load_recipe, train_tiny_kept_run

from torchrl_grader import CausalGraph, Node, NodeLayout

refit = load_recipe("refit")


def test_refit_graph_swaps_exactly_the_named_columns():
    layout = NodeLayout([Node("a", 2), Node("b", 2), Node("c", 2)], [Node("u", 2)])
    true = CausalGraph.from_edges(layout, [("a", "a"), ("b", "b"), ("c", "c"), ("u", "a"), ("a", "b")])
    discovered = torch.ones(4, 3, dtype=torch.bool)
    g = refit.refit_graph("discovered", discovered, true, ["b"])
    assert torch.equal(g.adjacency[:, 1], true.adjacency.bool()[:, 1])
    assert g.adjacency[:, [0, 2]].all()  # the other columns are the discovered ones
    assert torch.equal(refit.refit_graph("true", None, true).adjacency, true.adjacency.bool())
    assert refit.refit_graph("full", None, true, ["a"]).adjacency[:, 1:].all()
    with pytest.raises(ValueError, match="'u' is not a state node"):
        refit.refit_graph("true", None, true, ["u"])
    back = refit.refit_graph("true", discovered, true, discovered_columns=["c"])
    assert back.adjacency[:, 2].all() and torch.equal(back.adjacency[:, :2], true.adjacency.bool()[:, :2])
    with pytest.raises(ValueError, match="needs the checkpoint of a run with graph_mode=discovered"):
        refit.refit_graph("discovered", None, true)
    with pytest.raises(ValueError, match="needs the checkpoint of a run with graph_mode=discovered"):
        refit.refit_graph("true", None, true, discovered_columns=["a"])
    with pytest.raises(ValueError, match="both true and discovered"):
        refit.refit_graph("full", discovered, true, ["a"], ["a"])
    with pytest.raises(ValueError, match="is not one of"):
        refit.refit_graph("oracle", None, true)
    given = CausalGraph.from_edges(layout, [("c", "a")])
    assert torch.equal(refit.refit_graph(given, None, true, ["c"]).adjacency[:, [0, 2]],
                       torch.stack([given.adjacency.bool()[:, 0], true.adjacency.bool()[:, 2]], 1))
    other = NodeLayout([Node("a", 2)], [Node("u", 2)])
    with pytest.raises(ValueError, match="layout"):
        refit.refit_graph(CausalGraph.full(other), None, true)


def test_refit_fits_on_the_run_buffer_and_tests_reproducibly(tmp_path):
    recipe = train_tiny_kept_run(tmp_path)
    state = recipe.RunCheckpoint(tmp_path / "checkpoint.pt").load()
    stored = state["trainer"]["replay_buffer"]["replay_buffer"]["_storage"]
    kw = dict(steps=30, episodes=2, progress=False)
    out = refit.refit(tmp_path, graph="true", **kw)
    assert out["shd"] == 0 and out["buffer_transitions"] == int(stored["_len"])
    first, final = sum(out["first_losses"].values()), sum(out["final_losses"].values())
    assert final < first  # the model was fitted
    again = refit.refit(tmp_path, graph="true", **kw)
    assert again["final_losses"] == out["final_losses"] and again["success_rate"] == out["success_rate"]
    swapped = refit.refit(tmp_path, graph="discovered", true_columns=["obj0"], **kw)
    base = recipe.make_env(recipe.OmegaConf.load(tmp_path / "config.yaml"), "test", None, 0)._env.unwrapped
    assert base.node_layout.state_names[0] == "obj0"
    expected = refit.refit_graph("discovered", state["trainer"]["causal_discovery"]["adjacency"], base.true_graph, ["obj0"])
    assert swapped["shd"] == expected.shd(base.true_graph) and swapped["edges"] == expected.num_edges
    expected.save_json(tmp_path / "g.json")
    from_file = refit.refit(tmp_path, graph=str(tmp_path / "g.json"), **kw)
    assert from_file["shd"] == swapped["shd"] and from_file["final_losses"] == swapped["final_losses"]
    with pytest.raises(FileNotFoundError, match="neither one of"):
        refit.refit(tmp_path, graph="nope.json", **kw)
    with pytest.raises(FileNotFoundError, match="checkpoint.keep=true"):
        refit.refit(tmp_path, checkpoint=tmp_path / "missing.pt", **kw)


def test_refit_replays_the_goal_events_of_the_loaded_buffer(tmp_path):
    # The Crash preset appends goal events to every batch (model.event_replay); the hook's event
    # index must be built from the loaded buffer, or the refit model never sees a hit.
    from discovery_continuous import crash_transitions
    from omegaconf import OmegaConf
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from torchrl_grader.trainers import RunCheckpoint

    cfg = compose_config(["+experiment=crash", "model.hidden_size=8", "planner.num_candidates=16", "planner.horizon=3",
                          "model.batch_size=32"])
    OmegaConf.save(cfg, tmp_path / "config.yaml")
    data, layout, _ = crash_transitions(1000, seed=2)
    sl = layout.state_slices()[layout.state_names.index("crash0")]
    hits = int((data["observation"][:, sl].argmax(-1) != data["next", "observation"][:, sl].argmax(-1)).sum())
    assert hits > 0
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.model.buffer_size), batch_size=cfg.model.batch_size)
    rb.extend(data)
    RunCheckpoint(tmp_path / "copy.pt").save({"trainer": {"replay_buffer": {"replay_buffer": rb.state_dict()}}})
    out = refit.refit(tmp_path, graph="true", checkpoint=tmp_path / "copy.pt", steps=3, episodes=1, progress=False)
    assert out["buffer_transitions"] == 1000 and out["goal_events"] == hits
    with pytest.raises(ValueError, match="graph_mode=discovered"):
        refit.refit(tmp_path, graph="discovered", checkpoint=tmp_path / "copy.pt", steps=3, episodes=1, progress=False)
