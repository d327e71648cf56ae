"""Where a trained run's world model is wrong: one-step errors per node on real episodes.

    python recipes/model_errors.py runs/grader/Unlock-C/discovered/seed4-20261217-023700 --episodes 40
    python recipes/model_errors.py RUN_DIR --by door0_y      # each node's events split by door0_y's value

Loads the run's ``config.yaml`` and ``model.pt`` (the final world model and the graph it is masked
with, written by ``recipes/grader.py``), plays ``--episodes`` episodes of the ``--split`` (default
``test``) with the run's own planner, greedy as in the final test, and compares the model's
one-step prediction on every real transition with what the env did. Per state node:

* categorical: wrong predictions among all transitions, among the node's *events* (transitions
  where its value changed) and among the other transitions. Rare events (a door opening) are where
  a learned model fails, and an overall accuracy hides them;
* continuous: RMSE of the predicted mean, beside the RMSE of predicting no change.

When the run kept its checkpoint (``checkpoint.keep=true``), the events of each node in the
replay buffer of that checkpoint are counted too: an event the model never saw in training is one
it cannot predict. The checkpoint is the last *periodic* save (``checkpoint.every_batches``), so it
can lack the last few episodes. ``--by NODE`` splits every categorical node's events, in the
episodes and in the buffer, by the current value of the categorical node ``NODE`` (state or
action). ``--json PATH`` writes everything as JSON.

The episodes are drawn with seed ``--seed`` (default: the run's seed + 20000, so not the final
test's episodes).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib
import sys

import torch
from omegaconf import OmegaConf
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_grader import CausalModelEnv
from torchrl_grader.graph import NodeLayout
from torchrl_grader.trainers import RunCheckpoint

ROOT = pathlib.Path(__file__).resolve().parent


def _recipe():
    spec = importlib.util.spec_from_file_location("grader_recipe", ROOT / "grader.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def node_values(flat: torch.Tensor, nodes, slices) -> list[torch.Tensor]:
    """One tensor ``[B]`` per node: the category index (argmax of its one-hot block) of a
    categorical node, the value ``[B, size]`` of a continuous one."""
    return [flat[..., sl].argmax(-1) if nd.is_categorical else flat[..., sl] for nd, sl in zip(nodes, slices)]


def _by_values(layout: NodeLayout, by: str | None, observation, action):
    if by is None:
        return None
    names = layout.source_names
    if by not in names:
        raise ValueError(f"--by {by!r} is not a node of this layout; its nodes are {names}.")
    i = names.index(by)
    node = layout.sources[i]
    if not node.is_categorical:
        raise ValueError(f"--by needs a categorical node; {by!r} is continuous.")
    if i < layout.num_state:
        return observation[..., layout.state_slices()[i]].argmax(-1), node.size
    return action[..., layout.action_slices()[i - layout.num_state]].argmax(-1), node.size


def count_events(layout: NodeLayout, observation, action, next_observation, *, by: str | None = None) -> dict:
    """Events (value changes) of every categorical state node in transitions, and with ``by`` the
    same split by the current value of the categorical node ``by``: ``{node: {"events": n,
    "events_by": [n_0, n_1, ...]}}``."""
    cur = node_values(observation, layout.state, layout.state_slices())
    nxt = node_values(next_observation, layout.state, layout.state_slices())
    split = _by_values(layout, by, observation, action)
    out = {}
    for nd, c, n in zip(layout.state, cur, nxt):
        if not nd.is_categorical:
            continue
        event = n != c
        out[nd.name] = {"events": int(event.sum())}
        if split is not None:
            out[nd.name]["events_by"] = torch.bincount(split[0][event], minlength=split[1]).tolist()
    return out


@torch.no_grad()
def one_step_errors(world_model, observation, action, next_observation, *, by: str | None = None) -> dict:
    """One-step errors of ``world_model`` (a ``NodeWorldModelBase``) on real transitions, per state
    node. Categorical nodes: ``transitions``, ``wrong``, ``events``, ``events_wrong``,
    ``other_wrong`` (and with ``by``, ``events_by`` / ``events_wrong_by``: per value of the
    categorical node ``by``). Continuous nodes: ``transitions``, ``rmse`` and ``rmse_no_change``.

    Examples:
        >>> import torch
        >>> from torchrl_grader import CausalGraph, CausalWorldModel, Node, NodeLayout
        >>> layout = NodeLayout([Node("a", 3)], [Node("u", 2)])
        >>> wm = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8)
        >>> obs, act = torch.eye(3)[[0, 1]], torch.eye(2)[[0, 1]]
        >>> sorted(one_step_errors(wm, obs, act, torch.eye(3)[[0, 2]])["a"])
        ['events', 'events_wrong', 'other_wrong', 'transitions', 'wrong']
    """
    layout = world_model.layout
    pred = world_model.predict(observation, action)
    cur = node_values(observation, layout.state, layout.state_slices())
    nxt = node_values(next_observation, layout.state, layout.state_slices())
    got = node_values(pred, layout.state, layout.state_slices())
    split = _by_values(layout, by, observation, action)
    out = {}
    for nd, c, n, p in zip(layout.state, cur, nxt, got):
        if nd.is_categorical:
            wrong, event = p != n, n != c
            row = {"transitions": int(n.numel()), "wrong": int(wrong.sum()), "events": int(event.sum()),
                   "events_wrong": int((wrong & event).sum()), "other_wrong": int((wrong & ~event).sum())}
            if split is not None:
                row["events_by"] = torch.bincount(split[0][event], minlength=split[1]).tolist()
                row["events_wrong_by"] = torch.bincount(split[0][event & wrong], minlength=split[1]).tolist()
        else:
            row = {"transitions": int(n.shape[0]), "rmse": float((p - n).pow(2).mean().sqrt()),
                   "rmse_no_change": float((c - n).pow(2).mean().sqrt())}
        out[nd.name] = row
    return out


def buffer_transitions(run_dir: pathlib.Path, cfg):
    """``(observation, action, next_observation, episodes)`` of the replay buffer in the run's
    kept checkpoint, or ``None`` when there is none."""
    path = run_dir / "checkpoint.pt"
    if not path.exists():
        return None
    state = RunCheckpoint(path).load()
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.model.buffer_size))
    buffer.load_state_dict(state["trainer"]["replay_buffer"]["replay_buffer"])
    data = buffer[: len(buffer)]
    return (data["observation"], data["action"], data["next", "observation"],
            int(state["trainer"]["episode_counter"]["n"]))


def _pct(k: int, n: int) -> str:
    return f"{k} / {n} ({100.0 * k / n:.1f} %)" if n else "-"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=pathlib.Path)
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--split", choices=("train", "test"), default="test")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--by", default=None, help="split events by the value of this categorical node")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", type=pathlib.Path, default=None)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    run_dir = args.run_dir
    if not (run_dir / "config.yaml").exists():
        p.error(f"{run_dir} is not a run folder of recipes/grader.py (no config.yaml)")
    recipe = _recipe()
    cfg = OmegaConf.load(run_dir / "config.yaml")
    cfg.device = args.device
    seed = cfg.seed + 20_000 if args.seed is None else args.seed
    recipe.seed_everything(seed)
    env = recipe.make_env(cfg, args.split, None, seed)
    base = env._env.unwrapped
    layout = base.node_layout
    world_model, graph, episodes = recipe.load_model(run_dir, cfg, layout)
    world_model = world_model.to(args.device)
    env = recipe.make_env(cfg, args.split, graph, seed)  # with the mask transform, as in the run
    model_env = CausalModelEnv(world_model, action_spec=env.action_spec, goal_nodes=getattr(base, "goal_nodes", None),
                               reward_type=cfg.planner.reward, device=torch.device(args.device))
    planner = recipe.build_planner(cfg, model_env)
    progress = recipe._progress_printer(args.episodes, not args.no_progress)
    trajs, successes = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in range(args.episodes):
            traj = env.rollout(cfg.env.max_steps, planner, break_when_any_done=True)
            trajs.append(traj)
            successes.append(bool(traj["next", "terminated"].any()))
            if progress is not None:
                progress(i + 1, sum(successes) / len(successes))
    data = torch.cat([t.reshape(-1) for t in trajs]).to(args.device)
    errors = one_step_errors(world_model, data["observation"], data["action"], data["next", "observation"], by=args.by)
    train = buffer_transitions(run_dir, cfg)
    train_events = None if train is None else count_events(layout, *[x.to(args.device) for x in train[:3]], by=args.by)

    name = f"{cfg.env.name}-{cfg.env.setting}, graph_mode={cfg.graph_mode}, seed {cfg.seed}"
    print(f"{name}: model.pt after {episodes} training episodes, planner {cfg.planner.kind}")
    print(f"{args.episodes} {args.split}-split episodes (seed {seed}): success {100.0 * sum(successes) / len(successes):.1f} %")
    print(f"one-step predictions on the {data.numel()} real transitions of these episodes:")
    buf = "" if train is None else f"   events in training (buffer at episode {train[3]})"
    print(f"{'node':<16}{'wrong':>22}{'events':>8}{'events wrong':>24}{'other wrong':>22}{buf}")
    for nd in layout.state:
        r = errors[nd.name]
        if nd.is_categorical:
            t = "" if train_events is None else f"   {train_events[nd.name]['events']:>8}"
            print(f"{nd.name:<16}{_pct(r['wrong'], r['transitions']):>22}{r['events']:>8}"
                  f"{_pct(r['events_wrong'], r['events']):>24}{_pct(r['other_wrong'], r['transitions'] - r['events']):>22}{t}")
        else:
            print(f"{nd.name:<16}  RMSE {r['rmse']:.4g} (no change: {r['rmse_no_change']:.4g})")
    if args.by is not None:
        print(f"events by the value of {args.by} (episodes: events, wrong; training: events):")
        for nd in layout.state:
            if not nd.is_categorical or not (errors[nd.name]["events"] or (train_events and train_events[nd.name]["events"])):
                continue
            r = errors[nd.name]
            cells = []
            for v, (e, w) in enumerate(zip(r["events_by"], r["events_wrong_by"])):
                t = "" if train_events is None else f", train {train_events[nd.name]['events_by'][v]}"
                cells.append(f"{v}: {e}, {w} wrong{t}")
            print(f"  {nd.name:<14}" + " | ".join(cells))
    result = {"run_dir": str(run_dir), "split": args.split, "seed": seed, "episodes": args.episodes,
              "success_rate": sum(successes) / len(successes), "transitions": data.numel(), "nodes": errors,
              "train_events": train_events, "train_buffer_episodes": None if train is None else train[3]}
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
