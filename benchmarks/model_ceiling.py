"""Success of the recipe's planner when its world model is the env's *exact* transition function.

An upper bound for any learned world model under the same planner, imagined reward and test
episodes: if the planner cannot solve a task with the true dynamics, no world model will make it.
Unlike ``planning_ceiling.py`` (Chemistry only, NumPy planners), this goes through the library's
own path: ``CausalModelEnv`` + the planner the recipe builds (``planner.*`` keys) + the recipe's
test env and ``evaluate_success``; only the world model is replaced by :class:`ExactWorldModel`.
Works for every env with categorical nodes and a pure ``batch_transition`` (Chemistry, Stack,
Unlock).

    python benchmarks/model_ceiling.py +experiment=stack env.setting=I --episodes 100
    python benchmarks/model_ceiling.py +experiment=stack planner.beam_width=128 --episodes 100
    python benchmarks/model_ceiling.py env.num_objects=10 env.graph=full planner.kind=beam planner.horizon=10

Arguments other than ``--episodes`` / ``--seed`` are Hydra overrides of ``recipes/config/grader.yaml``.
"""
from __future__ import annotations

import argparse
import importlib.util
import pathlib
import time

import numpy as np
import torch
from hydra import compose, initialize_config_dir

from torchrl_grader import CausalModelEnv
from torchrl_grader.modules.base import NodeWorldModelBase
from torchrl_grader.trainers.evaluation import evaluate_success

ROOT = pathlib.Path(__file__).resolve().parents[1]


class ExactWorldModel(NodeWorldModelBase):
    """A :class:`NodeWorldModelBase` whose prediction is ``env.batch_transition`` (one-hot logits of
    +-``scale``): the exact dynamics behind the library's model-env interface."""

    def __init__(self, env, scale: float = 30.0):
        layout = env.node_layout
        if not layout.all_categorical:
            raise ValueError("ExactWorldModel needs an env whose nodes are all categorical.")
        if not hasattr(env, "batch_transition"):
            raise ValueError(f"{type(env).__name__} has no batch_transition(states, actions).")
        super().__init__(layout)
        self.env, self.scale = env, scale
        self._dummy = torch.nn.Parameter(torch.zeros(()))  # a parameter, for device lookups

    @staticmethod
    def _codes(flat: torch.Tensor, nodes) -> np.ndarray:
        out, start = [], 0
        for nd in nodes:
            out.append(flat[:, start:start + nd.size].argmax(-1))
            start += nd.size
        return torch.stack(out, -1).cpu().numpy()

    def forward_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        batch = observation.shape[:-1]
        obs, act = observation.reshape(-1, observation.shape[-1]), action.reshape(-1, action.shape[-1])
        states = self._codes(obs, self.layout.state)
        actions = self._codes(act, self.layout.action)
        if actions.shape[1] == 1:
            actions = actions[:, 0]
        nxt = torch.as_tensor(self.env.batch_transition(states, actions), device=observation.device)
        params = torch.full((obs.shape[0], self.layout.num_state, self.out_width), -self.scale,
                            device=observation.device, dtype=observation.dtype)
        params.scatter_(2, nxt[..., None], self.scale)
        return params.reshape(*batch, self.layout.num_state, self.out_width)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    args, overrides = p.parse_known_args()
    spec = importlib.util.spec_from_file_location("grader_recipe", ROOT / "recipes" / "grader.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    with initialize_config_dir(str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose("grader", overrides=overrides)
    recipe.seed_everything(args.seed)
    test_env = recipe.make_env(cfg, "test", None, args.seed + 10_000)
    base = test_env._env.unwrapped
    model_env = CausalModelEnv(ExactWorldModel(base), action_spec=test_env.action_spec,
                               goal_nodes=getattr(base, "goal_nodes", None), reward_type=cfg.planner.reward,
                               device=torch.device("cpu"))
    pc = cfg.planner
    planner = recipe.build_planner(cfg, model_env)
    what = {"beam": f"beam width {pc.beam_width}", "cem": f"CEM {pc.num_candidates} x {pc.cem_iterations} iterations"}.get(
        pc.kind, f"random shooting {pc.num_candidates}")
    t0 = time.perf_counter()
    res = evaluate_success(test_env, planner, args.episodes, max_steps=cfg.env.max_steps)
    print(f"{cfg.env.name}-{cfg.env.setting} (test split), exact model, {what}, horizon {pc.horizon}, "
          f"gamma {pc.gamma}, {cfg.planner.reward} imagined reward: success {res['success_rate']:.3f} "
          f"± {res['success_sem']:.3f} (s.e.m.) over {args.episodes} episodes, {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
