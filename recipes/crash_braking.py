"""Does a Crash run's world model brake the ego for each pedestrian it sees?

    python recipes/crash_braking.py runs/crash_er/C_st20_true_s0                 # Crash-C test split
    python recipes/crash_braking.py RUN_DIR --split train --episodes 100

The ego's rule (``envs/crash.py``): it brakes when its sensor detects a present pedestrian. This
loads a finished Crash run's world model (``config.yaml`` and ``model.pt``, written by
``recipes/grader.py``), plays ``--episodes`` episodes of setting ``--setting`` (default: the run's)
and ``--split`` (default ``test``) with the data-collection policy of
``benchmarks/discovery_continuous.py`` (each episode, with probability 1/2, the scripted expert
plus Gaussian noise of std 0.3, otherwise uniform random actions; no planner, so it is quick), and
compares the model's one-step prediction of the ego's speed change with the env's, grouped by
which pedestrians the ego sees before the step (:meth:`CrashEnv.seen_pedestrians`). A model that
never saw a second pedestrian vary shows here whether it brakes for it (Crash-C's composition
question, docs/crash.md). ``--json PATH`` writes the table. ``--instance-pool`` and
``--renormalize`` rebuild the model as ``recipes/retest.py`` does (the same weights pooled over
the pedestrians; the normalization recomputed from the kept checkpoint's buffer).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib

import numpy as np
import torch
from omegaconf import OmegaConf

ROOT = pathlib.Path(__file__).resolve().parent
GROUPS = (("sees none", (False, False)), ("sees ped0 only", (True, False)),
          ("sees ped1 only", (False, True)), ("sees both", (True, True)))


def _recipe():
    spec = importlib.util.spec_from_file_location("grader_recipe", ROOT / "grader.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def play(env, episodes: int, seed: int, noise: float = 0.3):
    """``(observation, action, next_observation, seen)`` arrays over ``episodes`` episodes."""
    rng = np.random.default_rng(seed)
    obs_l, act_l, nxt_l, seen_l = [], [], [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed * 100_003 + ep)
        scripted = rng.random() < 0.5
        for _ in range(env.max_steps):
            if scripted:
                a = np.clip(env.expert_action() + noise * rng.standard_normal(8), -1, 1)
            else:
                a = rng.uniform(-1, 1, 8)
            a = a.astype(np.float32)
            seen_l.append(env.seen_pedestrians())
            nxt, _, term, trunc, _ = env.step(a)
            obs_l.append(obs["observation"])
            act_l.append(a)
            nxt_l.append(nxt["observation"])
            obs = nxt
            if term or trunc:
                break
    return np.stack(obs_l), np.stack(act_l), np.stack(nxt_l), np.array(seen_l, dtype=bool)


def braking_table(world_model, layout, observation, action, next_observation, seen) -> list[dict]:
    """Per group of :data:`GROUPS`: transitions, mean true and predicted ego speed change, RMSE."""
    speed = layout.state_slices()[layout.state_names.index("ego_vel")].start  # (speed, heading)
    obs, act = torch.as_tensor(observation), torch.as_tensor(action)
    with torch.no_grad():
        pred = world_model.predict(obs, act).numpy()
    true_dv = next_observation[:, speed] - observation[:, speed]
    pred_dv = pred[:, speed] - observation[:, speed]
    rows = []
    for name, key in GROUPS:
        mask = (seen[:, 0] == key[0]) & (seen[:, 1] == key[1])
        n = int(mask.sum())
        rows.append({"group": name, "transitions": n,
                     "true_speed_change": float(true_dv[mask].mean()) if n else None,
                     "predicted_speed_change": float(pred_dv[mask].mean()) if n else None,
                     "rmse": float(np.sqrt(((pred_dv[mask] - true_dv[mask]) ** 2).mean())) if n else None})
    return rows


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=pathlib.Path)
    p.add_argument("--episodes", type=int, default=150)
    p.add_argument("--split", choices=("train", "test"), default="test")
    p.add_argument("--setting", choices=("I", "S", "C"), default=None, help="default: the run's")
    p.add_argument("--seed", type=int, default=9, help="episode seed (default 9)")
    p.add_argument("--json", type=pathlib.Path, default=None)
    p.add_argument("--instance-pool", default=None, choices=("largest", "mean"))
    p.add_argument("--renormalize", action="store_true")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    cfg = OmegaConf.load(args.run_dir / "config.yaml")
    if cfg.env.name != "Crash":
        p.error(f"{args.run_dir} is a {cfg.env.name} run; this script reads Crash runs only")
    from grader_envs import CrashEnv

    setting = args.setting or cfg.env.setting
    env = CrashEnv(setting=setting, split=args.split, scene=cfg.env.scene, ped_steering=cfg.env.ped_steering)
    if args.instance_pool is not None:
        cfg.model.instance_pool = args.instance_pool
    if args.renormalize and not (args.run_dir / "checkpoint.pt").exists():
        p.error(f"{args.run_dir / 'checkpoint.pt'} not found: --renormalize needs a run with checkpoint.keep=true")
    world_model, graph, episodes = _recipe().load_model(args.run_dir, cfg, env.node_layout)
    if args.renormalize:
        import sys

        sys.path.insert(0, str(ROOT))
        from refit import load_buffer

        buffer, _ = load_buffer(args.run_dir / "checkpoint.pt", cfg)
        data = buffer[:len(buffer)]
        world_model.set_normalization(data["observation"], data["action"], data["next", "observation"])
    world_model.eval()
    lay = env.node_layout
    parents = graph.parents("ego_vel")
    print(f"{args.run_dir.name}: model.pt after {episodes} training episodes; Crash-{setting} {args.split} split, "
          f"{args.episodes} episodes (seed {args.seed})"
          f"{', instance_pool ' + args.instance_pool if args.instance_pool else ''}"
          f"{', renormalized' if args.renormalize else ''}\n  ego_vel reads: {', '.join(parents)}")
    rows = braking_table(world_model, lay, *play(env, args.episodes, args.seed))
    print(f"  {'ego sees':16s} {'n':>6s} {'true dv':>9s} {'predicted':>9s} {'RMSE':>7s}")
    for r in rows:
        if r["transitions"]:
            print(f"  {r['group']:16s} {r['transitions']:6d} {r['true_speed_change']:+9.3f} "
                  f"{r['predicted_speed_change']:+9.3f} {r['rmse']:7.3f}")
        else:
            print(f"  {r['group']:16s} {0:6d}")
    if args.json is not None:
        args.json.write_text(json.dumps({"run": str(args.run_dir), "setting": setting, "split": args.split,
                                         "episodes": args.episodes, "seed": args.seed, "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()
