import json
import subprocess
import sys

import pytest
import torch
from recipe_utils import ROOT, load_recipe, train_tiny_kept_run

from torchrl_grader import Node, NodeLayout
from torchrl_grader.modules import NodeWorldModelBase

model_errors = load_recipe("model_errors")


class NoChange(NodeWorldModelBase):
    """Predicts that nothing changes: every event is a miss, every other transition right."""

    def __init__(self, layout):
        super().__init__(layout)
        self._dummy = torch.nn.Parameter(torch.zeros(()))

    def forward_params(self, observation, action):
        out = torch.zeros(*observation.shape[:-1], self.layout.num_state, self.out_width)
        for j, (nd, sl) in enumerate(zip(self.layout.state, self.layout.state_slices())):
            if nd.is_categorical:
                out[..., j, : nd.size] = 10 * observation[..., sl]
            else:
                out[..., j, : nd.size] = observation[..., sl]  # mean = current value, log-std 0
        return out


def test_one_step_errors_separate_events_from_the_rest_and_split_them_by_a_source():
    layout = NodeLayout([Node("a", 3), Node("x", 1, kind="continuous")], [Node("u", 2)])
    eye3, eye2 = torch.eye(3), torch.eye(2)
    a_now, a_next, u = torch.tensor([0, 1, 2, 2, 0]), torch.tensor([0, 2, 2, 1, 1]), torch.tensor([0, 1, 1, 0, 1])
    x_now, x_next = torch.zeros(5, 1), torch.tensor([[0.0], [1.0], [0.0], [2.0], [0.0]])
    obs, nxt = torch.cat([eye3[a_now], x_now], -1), torch.cat([eye3[a_next], x_next], -1)
    out = model_errors.one_step_errors(NoChange(layout), obs, eye2[u], nxt, by="u")
    # a changes at transitions 1, 3, 4 (u = 1, 0, 1): three events, all missed, nothing else wrong
    assert out["a"] == {"transitions": 5, "wrong": 3, "events": 3, "events_wrong": 3, "other_wrong": 0,
                        "events_by": [1, 2], "events_wrong_by": [1, 2]}
    assert out["x"]["rmse"] == pytest.approx((5 / 5) ** 0.5) and out["x"]["rmse_no_change"] == pytest.approx(1.0)
    counts = model_errors.count_events(layout, obs, eye2[u], nxt, by="a")
    assert counts == {"a": {"events": 3, "events_by": [1, 1, 1]}}
    with pytest.raises(ValueError, match="not a node"):
        model_errors.one_step_errors(NoChange(layout), obs, eye2[u], nxt, by="b")
    with pytest.raises(ValueError, match="categorical"):
        model_errors.count_events(layout, obs, eye2[u], nxt, by="x")


def test_a_run_leaves_its_final_model_and_model_errors_replays_it(tmp_path):
    recipe = train_tiny_kept_run(tmp_path)
    saved = torch.load(tmp_path / "model.pt", weights_only=True)
    assert saved["train_episodes"] == 8
    cfg = recipe.OmegaConf.load(tmp_path / "config.yaml")
    base = recipe.make_env(cfg, "test", None, 0)._env.unwrapped
    world_model, g, episodes = recipe.load_model(tmp_path, cfg, base.node_layout)
    assert episodes == 8 and torch.equal(g.adjacency, recipe.CausalGraph.load_json(tmp_path / "graph.json").adjacency)
    # trained weights (not the seed's initial ones) from after the last periodic checkpoint
    recipe.seed_everything(cfg.seed)
    init = recipe.build_world_model(cfg, base.node_layout, g).state_dict()
    periodic = recipe.RunCheckpoint(tmp_path / "checkpoint.pt").load()
    assert periodic["trainer"]["episode_counter"]["n"] < 8  # no save after the trainer was asked to stop
    periodic = {k.removeprefix("loss_module.world_model."): v for k, v in periodic["trainer"]["loss_module"].items()}
    for name, value in world_model.state_dict().items():
        assert value.shape == init[name].shape
    assert any(not torch.equal(v, init[k]) for k, v in world_model.state_dict().items())
    assert any(not torch.equal(v, periodic[k]) for k, v in world_model.state_dict().items())

    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "model_errors.py"), str(tmp_path), "--episodes", "3",
                          "--by", "action", "--no-progress", "--json", str(tmp_path / "errors.json")],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads((tmp_path / "errors.json").read_text())
    names = [nd.name for nd in base.node_layout.state]
    assert set(out["nodes"]) == set(names) and all(nd in res.stdout for nd in names)
    n = out["transitions"]
    assert 3 <= n <= 3 * cfg.env.max_steps
    for row in out["nodes"].values():
        assert row["transitions"] == n and row["wrong"] == row["events_wrong"] + row["other_wrong"]
        assert sum(row["events_by"]) == row["events"]
    assert out["train_buffer_episodes"] in (6, 8)  # the last periodic save of the kept checkpoint
    assert all(v["events"] >= 0 for v in out["train_events"].values())

    empty = tmp_path / "empty"
    empty.mkdir()
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "model_errors.py"), str(empty)], capture_output=True, text=True)
    assert res.returncode != 0 and "no config.yaml" in res.stderr
