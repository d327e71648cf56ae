"""Re-test a finished run's final world model on fresh test episodes, optionally with another planner reward.

    python recipes/retest.py runs/crash_er/I_true_er16_eps0.5_s0 --episodes 30
    python recipes/retest.py RUN_A RUN_B --episodes 30        # several runs on the same episodes

Loads each run's ``config.yaml`` and ``model.pt`` (written by ``recipes/grader.py``), builds the
test env with seed ``--seed`` (default: the run's seed + 10000, where the run's own periodic and
final tests start) and the run's planner, and prints the success rate over ``--episodes``
greedy episodes. Unlike the run's final test, which continues the test env after the periodic
tests, every run given here is tested on the same episodes, so two runs' models (e.g. two
variants of one seed) are compared on identical start states. ``--reward`` overrides the
planner's imagined reward (``planner.reward``), ``--instance-pool`` the world model's
``model.instance_pool`` (the same weights, pooled over objects: ``CausalWorldModel``), and
``--renormalize`` recomputes the model's normalization statistics with the current code
(``set_normalization``) from the replay buffer of the run's kept checkpoint (``checkpoint.pt``,
``checkpoint.keep=true``; its last save, up to ``checkpoint.every_batches`` episodes before the end),
e.g. to apply the tied-statistics fix of 2026-12-20 to a model trained before it. ``--set KEY=VALUE ...``
overrides keys of the run's config (an unknown key is an error), e.g. another planner on the same model:

    python recipes/retest.py RUN --episodes 30 --set planner.kind=cem planner.num_candidates=250
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import torch
import yaml
from omegaconf import OmegaConf

from torchrl_grader import CausalGraph, CausalModelEnv
from torchrl_grader.envs.model_based import REWARD_TYPES
from torchrl_grader.trainers import evaluate_success

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from model_errors import _recipe  # noqa: E402  (loads recipes/grader.py as a module)


def _override(cfg, overrides) -> None:
    """Apply ``KEY=VALUE`` strings (``planner.kind=cem``; the value is read as YAML) to ``cfg``; a key
    the run's config does not have is an error, not a new key."""
    for item in overrides or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set takes KEY=VALUE, got {item!r}.")
        if OmegaConf.select(cfg, key, default=_MISSING) is _MISSING:
            raise KeyError(f"--set {item!r}: the run's config has no key {key!r}.")
        OmegaConf.update(cfg, key, yaml.safe_load(value), merge=False)


_MISSING = object()


def load_run(run_dir, *, seed: int | None = None, reward: str | None = None, instance_pool: str | None = None,
             renormalize: bool = False, overrides=()):
    """A finished run's pieces, rebuilt as its final test used them: ``(cfg, test_env, model,
    model_env, planner, layout, seed)``; ``seed`` (default: the run's seed + 10000) seeds the test
    env and torch, ``reward`` overrides ``planner.reward``, ``instance_pool`` ``model.instance_pool``,
    ``renormalize`` recomputes the normalization from the checkpoint's buffer (module docstring)."""
    run_dir = pathlib.Path(run_dir)
    for name in ("config.yaml", "model.pt"):
        if not (run_dir / name).exists():
            raise FileNotFoundError(f"{run_dir / name} not found: retest needs a finished run of recipes/grader.py.")
    if reward is not None and reward not in REWARD_TYPES:
        raise ValueError(f"reward={reward!r} is not one of {REWARD_TYPES}.")
    rec = _recipe()
    cfg = OmegaConf.load(run_dir / "config.yaml")
    _override(cfg, overrides)
    if reward is not None:
        cfg.planner.reward = reward
    if instance_pool is not None:
        cfg.model.instance_pool = instance_pool
    if renormalize and not (run_dir / "checkpoint.pt").exists():
        raise FileNotFoundError(f"{run_dir / 'checkpoint.pt'} not found: --renormalize needs a run with checkpoint.keep=true.")
    seed = cfg.seed + 10_000 if seed is None else seed
    rec.seed_everything(seed)
    saved = torch.load(run_dir / "model.pt", weights_only=False)
    probe = rec.make_env(cfg, "train", None, cfg.seed)
    base = probe.unwrapped if hasattr(probe, "unwrapped") else probe._env.unwrapped
    layout, goal_nodes = base.node_layout, getattr(base, "goal_nodes", None)
    probe.close()
    graph = CausalGraph(layout, torch.as_tensor(saved["graph"]).bool())
    env = rec.make_env(cfg, "test", graph, seed)
    model = rec.build_world_model(cfg, layout, graph)
    model.load_state_dict(saved["world_model"])
    if renormalize:
        from refit import load_buffer

        buffer, _ = load_buffer(run_dir / "checkpoint.pt", cfg)
        data = buffer[:len(buffer)]
        model.set_normalization(data["observation"], data["action"], data["next", "observation"])
    model_env = CausalModelEnv(model, action_spec=env.action_spec, goal_nodes=goal_nodes,
                               reward_type=cfg.planner.reward)
    return cfg, env, model, model_env, rec.build_planner(cfg, model_env), layout, seed


def retest(run_dir, episodes: int, *, seed: int | None = None, reward: str | None = None,
           instance_pool: str | None = None, renormalize: bool = False, overrides=()) -> dict:
    """Success of ``run_dir``'s final model over ``episodes`` test episodes (see the module docstring)."""
    cfg, env, _, _, planner, _, seed = load_run(run_dir, seed=seed, reward=reward, instance_pool=instance_pool,
                                                renormalize=renormalize, overrides=overrides)
    out = evaluate_success(env, planner, episodes, max_steps=cfg.env.max_steps)
    env.close()
    return {"run": str(run_dir), "reward": cfg.planner.reward, "episodes": episodes, "seed": seed, **out}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--reward", default=None, choices=REWARD_TYPES)
    p.add_argument("--instance-pool", default=None, choices=("largest", "mean"))
    p.add_argument("--renormalize", action="store_true")
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                   help="override keys of the runs' config, e.g. planner.kind=cem planner.num_candidates=250")
    args = p.parse_args()
    for run in args.runs:
        r = retest(run, args.episodes, seed=args.seed, reward=args.reward, instance_pool=args.instance_pool,
                   renormalize=args.renormalize, overrides=args.set)
        extra = "".join([f", instance_pool {args.instance_pool}" if args.instance_pool else "",
                         ", renormalized" if args.renormalize else "",
                         f", {' '.join(args.set)}" if args.set else ""])
        print(f"{r['run']}: success {r['success_rate']:.3f} over {r['episodes']} test episodes "
              f"(seed {r['seed']}, planner reward {r['reward']}{extra})", flush=True)


if __name__ == "__main__":
    main()
