"""Shared test helpers: load a recipe script as a module, compose its Hydra config, draw a random
batch for a node layout."""
import importlib.util
import pathlib

import torch
from hydra import compose, initialize_config_dir

ROOT = pathlib.Path(__file__).resolve().parents[1]


def load_recipe(name: str = "grader"):
    """``recipes/<name>.py`` as a fresh module (its ``train(cfg)`` runs in this process)."""
    spec = importlib.util.spec_from_file_location(f"{name}_recipe", ROOT / "recipes" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def compose_config(overrides, name: str = "grader"):
    """The composed config of ``recipes/config/<name>.yaml`` with ``overrides``."""
    with initialize_config_dir(str(ROOT / "recipes" / "config"), version_base="1.3"):
        return compose(name, overrides=overrides)


def train_tiny_kept_run(run_dir, episodes: int = 8):
    """Trains GRADER on Chemistry for ``episodes`` episodes at a tiny budget into ``run_dir``, keeping
    its last periodic checkpoint (``checkpoint.keep=true``, a save every 2 batches); returns the
    recipe module."""
    recipe = load_recipe("grader")
    recipe.train(compose_config([
        f"train_episodes={episodes}", "eval.every_episodes=4", "eval.episodes=2", "eval.final_episodes=4",
        "planner.num_candidates=64", "discovery.every_episodes=4", "model.max_optim_steps=8",
        "progress_bar=false", "logger.wandb=false", "checkpoint.every_batches=2", "checkpoint.keep=true",
        f"run_dir={run_dir}"]))
    return recipe


def random_batch(layout, b, seed=0):
    """``[observation, action]``: ``b`` random flat rows of ``layout`` (one-hot categorical nodes,
    standard-normal continuous ones), from a fixed seed."""
    g = torch.Generator().manual_seed(seed)
    parts = []
    for nodes in (layout.state, layout.action):
        cols = []
        for nd in nodes:
            if nd.is_categorical:
                cols.append(torch.nn.functional.one_hot(torch.randint(nd.size, (b,), generator=g), nd.size).float())
            else:
                cols.append(torch.randn(b, nd.size, generator=g))
        parts.append(torch.cat(cols, -1))
    return parts
