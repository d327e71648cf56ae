import pytest
import torch
from recipe_utils import load_recipe, train_tiny_kept_run

from torchrl_grader import discover

rediscover = load_recipe("rediscover")


def test_parse_variant():
    assert rediscover.parse_variant("min_effect=5e-5,refine=true, window=400") == {
        "min_effect": 5e-5, "refine": True, "window": 400}
    assert rediscover.parse_variant("oracle_columns=[obj0]") == {"oracle_columns": ["obj0"]}
    with pytest.raises(ValueError, match="unknown discovery key 'eta_'"):
        rediscover.parse_variant("eta_=0.1")
    with pytest.raises(ValueError, match="not KEY=VALUE"):
        rediscover.parse_variant("eta")
    with pytest.raises(ValueError, match="empty variant"):
        rediscover.parse_variant(" , ")


def test_rediscover_reruns_the_hook_on_the_checkpoint_buffer(tmp_path):
    recipe = train_tiny_kept_run(tmp_path)
    rows = rediscover.rediscover(tmp_path, [{"eta": 0.5}, {"eta": 1e-12}], nodes=["obj0"])
    assert [r["variant"] for r in rows] == [{}, {"eta": 0.5}, {"eta": 1e-12}]
    # the run's settings: what discover() gives on the same window
    cfg = recipe.OmegaConf.load(tmp_path / "config.yaml")
    buffer, _ = rediscover.load_buffer(tmp_path / "checkpoint.pt", cfg)
    base = recipe.make_env(cfg, "test", None, 0)._env.unwrapped
    window = buffer[torch.arange(max(0, len(buffer) - cfg.discovery.window), len(buffer))]
    direct = discover(window, base.node_layout, eta=cfg.discovery.eta, test=cfg.discovery.test,
                      min_samples=cfg.discovery.min_samples)
    assert rows[0]["shd"] == direct.shd(base.true_graph) and rows[0]["edges"] == direct.num_edges
    # a looser level keeps at least as many edges as a stricter one, and here strictly more
    assert rows[1]["edges"] > rows[2]["edges"]
    assert set(rows[0]["nodes"]) == {"obj0"}
    true_parents = set(base.true_graph.parents("obj0"))
    assert set(rows[2]["nodes"]["obj0"]["missing"]) <= true_parents
    with pytest.raises(ValueError, match="not state nodes"):
        rediscover.rediscover(tmp_path, nodes=["nope"])
    with pytest.raises(FileNotFoundError, match="checkpoint.keep=true"):
        rediscover.rediscover(tmp_path, checkpoint=tmp_path / "missing.pt")
