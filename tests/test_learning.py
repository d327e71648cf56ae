"""Learning checks: GRADER must actually learn (fixed seeds, thresholds with margin). Slow: run with -m slow."""
import importlib.util
import pathlib

import pytest
from hydra import compose, initialize_config_dir

ROOT = pathlib.Path(__file__).resolve().parents[1]


def train(overrides):
    spec = importlib.util.spec_from_file_location("grader_recipe", ROOT / "recipes" / "grader.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with initialize_config_dir(str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose("grader", overrides=overrides)
    return mod.train(cfg)


@pytest.mark.slow
@pytest.mark.parametrize("setting, threshold", [("I", 0.85), ("S", 0.75)])
def test_grader_learns_chemistry_5_objects_chain(tmp_path, setting, threshold):
    # Measured on the project CPU with seed 0: I 0.995 (200 test episodes), S 0.90.
    out = train([f"env.setting={setting}", "seed=0", "eval.every_episodes=100", "eval.episodes=10",
                 "eval.final_episodes=100", "progress_bar=false", "logger.wandb=false", f"run_dir={tmp_path}"])
    assert out["success_rate"] >= threshold
    assert out["shd"] <= 2
    random = train([f"env.setting={setting}", "graph_mode=random_policy", "eval.final_episodes=100",
                    "progress_bar=false", "logger.wandb=false", f"run_dir={tmp_path / 'random'}"])
    assert random["success_rate"] < 0.2


@pytest.mark.slow
def test_tied_slots_make_stack_composition_work(tmp_path):
    """Stack-C (training goals of 1-2 objects, test goals of 1-5): with the slots tied, what the
    low slots teach holds for the high ones. Measured on the project CPU, seed 0, 100 training
    episodes: tied 1.00, untied 0.61 (100 test episodes each)."""
    common = ["+experiment=stack", "env.setting=C", "seed=0", "train_episodes=100", "eval.every_episodes=100",
              "eval.final_episodes=100", "progress_bar=false", "logger.wandb=false"]
    tied = train(common + [f"run_dir={tmp_path / 'tied'}"])
    untied = train(common + ["env.tied_slots=false", f"run_dir={tmp_path / 'untied'}"])
    assert tied["success_rate"] >= 0.9
    assert untied["success_rate"] <= tied["success_rate"] - 0.2
