"""Which edges matter: refit a world model on a run's replay buffer with another graph, then test it.

    python recipes/refit.py RUN_DIR --graph discovered              # the run's own last discovered graph
    python recipes/refit.py RUN_DIR --graph true                    # the env's true graph, same data
    python recipes/refit.py RUN_DIR --graph discovered --true-columns ego_vel   # one column swapped
    python recipes/refit.py RUN_DIR --checkpoint other.pt --graph full --steps 2000 --episodes 10

A learning run's success mixes two effects of its graph: the model fitted on the data, and the data
that model's planner collected. This tool holds the data fixed. It loads the replay buffer of a
checkpoint of a ``recipes/grader.py`` run (``RUN_DIR/checkpoint.pt``, which exists while the run
trains or with ``checkpoint.keep=true``, or ``--checkpoint PATH``, a copy of one), fits a fresh
world model of the run's configuration (same kind, hidden size, learning rate, batch size,
normalization and event replay) for ``--steps`` gradient steps on the whole buffer, masked by
``--graph``:

* ``discovered``: the graph the run's discovery hook held at the checkpoint;
* ``true``: the env's true graph; ``full``: every edge;
* a path: a graph JSON file of the env's layout (``CausalGraph.save_json``), e.g. the graph another
  discovery rule gives on the same buffer;

with ``--true-columns NODE ...`` the named target nodes' parent sets replaced by their true ones
(``--graph discovered --true-columns crash0 crash1``: the discovered graph with the collision
nodes' true parents), and with ``--discovered-columns NODE ...`` by the discovered ones
(``--graph true --discovered-columns ego_vel``). The model is then tested like a run's final test: ``--episodes`` greedy
episodes of the test split with the run's planner, the test env seeded with ``--seed`` (default:
the run's seed + 10000, as ``recipes/retest.py``), so every graph is tested on the same start
states. ``--model-seed`` seeds the model's initialisation and batches (default: the run's seed).
Prints (and with ``--json PATH`` writes) the graph's SHD and edges, the fit's final losses and the
success rate.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import torch
from omegaconf import OmegaConf
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModelLoss
from torchrl_grader.trainers import EventReplayHook, RunCheckpoint, evaluate_success

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from model_errors import _recipe  # noqa: E402  (loads recipes/grader.py as a module)

GRAPHS = ("discovered", "true", "full")


def refit_graph(base: "str | CausalGraph", discovered: torch.Tensor | None, true_graph: CausalGraph,
                true_columns=(), discovered_columns=()) -> CausalGraph:
    """The graph to refit with: ``base`` (one of :data:`GRAPHS`, or a graph of the same layout) with
    the parent sets of the target nodes ``true_columns`` taken from ``true_graph`` and those of
    ``discovered_columns`` from ``discovered``."""
    layout = true_graph.layout
    if isinstance(base, CausalGraph):
        if base.layout != layout:
            raise ValueError(f"the given graph's layout {base.layout} is not the env's {layout}.")
    elif base not in GRAPHS:
        raise ValueError(f"graph={base!r} is not one of {GRAPHS} (or a graph JSON file).")
    if set(true_columns) & set(discovered_columns):
        raise ValueError(f"columns {sorted(set(true_columns) & set(discovered_columns))} are both true and discovered.")
    if (base == "discovered" or discovered_columns) and discovered is None:
        raise ValueError("the discovered graph needs the checkpoint of a run with graph_mode=discovered "
                         "(it has no discovered adjacency).")
    if isinstance(base, CausalGraph):
        adj = base.adjacency.bool().clone()
    elif base == "discovered":
        adj = torch.as_tensor(discovered).bool().clone()
    elif base == "true":
        adj = true_graph.adjacency.bool().clone()
    else:
        adj = CausalGraph.full(layout).adjacency.bool().clone()
    for names, source, flag in ((true_columns, true_graph.adjacency, "--true-columns"),
                                (discovered_columns, discovered, "--discovered-columns")):
        for name in names:
            if name not in layout.state_names:
                raise ValueError(f"{flag}: {name!r} is not a state node; state nodes: {layout.state_names}.")
            j = layout.state_names.index(name)
            adj[:, j] = torch.as_tensor(source).bool()[:, j]
    return CausalGraph(layout, adj)


def run_files(run_dir, checkpoint=None, tool: str = "refit") -> tuple[pathlib.Path, pathlib.Path]:
    """``(config.yaml, checkpoint)`` paths of a ``recipes/grader.py`` run folder, or a
    ``FileNotFoundError`` that says what is missing (``tool`` names the caller)."""
    run_dir = pathlib.Path(run_dir)
    cfg_path = run_dir / "config.yaml"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{cfg_path} not found: {tool} needs the folder of a recipes/grader.py run.")
    ckpt = pathlib.Path(checkpoint) if checkpoint is not None else run_dir / "checkpoint.pt"
    if not ckpt.exists():
        raise FileNotFoundError(f"{ckpt} not found: the run's checkpoint is deleted when it ends unless "
                                "checkpoint.keep=true; pass a copy with --checkpoint.")
    return cfg_path, ckpt


def load_buffer(path: pathlib.Path, cfg) -> tuple[TensorDictReplayBuffer, torch.Tensor | None]:
    """The replay buffer and the discovery hook's adjacency (``None`` without discovery) of a checkpoint."""
    state = RunCheckpoint(path).load()
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.model.buffer_size), batch_size=cfg.model.batch_size)
    buffer.load_state_dict(state["trainer"]["replay_buffer"]["replay_buffer"])
    hook = state["trainer"].get("causal_discovery")
    return buffer, (hook["adjacency"] if hook is not None else None)


def refit(run_dir, *, graph: str = "discovered", true_columns=(), discovered_columns=(), checkpoint=None, steps: int = 4000,
          episodes: int = 30, seed: int | None = None, model_seed: int | None = None, progress: bool = True) -> dict:
    """Refits and tests as the module docstring says; returns the printed figures as a dict."""
    run_dir = pathlib.Path(run_dir)
    if steps < 1 or episodes < 1:
        raise ValueError(f"steps and episodes must be >= 1, got {steps} and {episodes}.")
    cfg_path, ckpt = run_files(run_dir, checkpoint, "refit")
    rec = _recipe()
    cfg = OmegaConf.load(cfg_path)
    if cfg.model.kind != "gru":
        raise ValueError(f"refit needs GRADER's world model (model.kind=gru), the run has {cfg.model.kind!r}.")
    buffer, discovered = load_buffer(ckpt, cfg)
    probe = rec.make_env(cfg, "train", None, cfg.seed)
    base = probe.unwrapped if hasattr(probe, "unwrapped") else probe._env.unwrapped
    layout, goal_nodes, true_graph = base.node_layout, getattr(base, "goal_nodes", None), base.true_graph
    probe.close()
    if graph not in GRAPHS:
        if not pathlib.Path(graph).is_file():
            raise FileNotFoundError(f"graph={graph!r} is neither one of {GRAPHS} nor a graph JSON file.")
        base_graph = CausalGraph.load_json(graph)
    else:
        base_graph = graph
    g = refit_graph(base_graph, discovered, true_graph, true_columns, discovered_columns)

    rec.seed_everything(cfg.seed if model_seed is None else model_seed)
    model = rec.build_world_model(cfg, layout, g)
    data = buffer[:len(buffer)]
    if cfg.model.get("normalize", False) and hasattr(model, "set_normalization"):
        model.set_normalization(data["observation"], data["action"], data["next", "observation"])
    loss_module = CausalWorldModelLoss(model)
    optimizer = torch.optim.Adam(model.param_groups(cfg.model.lr))
    per_batch = int(cfg.model.get("event_replay", 0) or 0)
    events = None
    if per_batch and goal_nodes:
        events = EventReplayHook(buffer, layout, goal_nodes, per_batch=per_batch)
        events.refresh()  # index the loaded buffer's events (the trainer does this before each fit)
    start = time.perf_counter()
    first = None
    for step in range(steps):
        batch = buffer.sample()
        if events is not None:
            batch = events(batch)
        losses = loss_module(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        optimizer.zero_grad()
        if first is None:
            first = {k: float(v.detach()) for k, v in losses.items() if k.startswith("loss_")}
        total.backward()
        optimizer.step()
        if progress and (step + 1) % max(1, steps // 10) == 0:
            print(f"  fit step {step + 1}/{steps}: loss {float(total):.4f}", flush=True)
    fit_s = time.perf_counter() - start

    seed = cfg.seed + 10_000 if seed is None else seed
    rec.seed_everything(seed)
    env = rec.make_env(cfg, "test", g, seed)
    model_env = CausalModelEnv(model, action_spec=env.action_spec, goal_nodes=goal_nodes, reward_type=cfg.planner.reward)
    planner = rec.build_planner(cfg, model_env)
    start = time.perf_counter()
    report = (lambda i, rate: print(f"  test episode {i}/{episodes}: success so far {rate:.3f}", flush=True)) if progress else None
    result = evaluate_success(env, planner, episodes, max_steps=cfg.env.max_steps, progress=report)
    env.close()
    metrics = g.metrics(true_graph)
    return {
        "run": str(run_dir), "checkpoint": str(ckpt), "graph": graph, "true_columns": list(true_columns),
        "discovered_columns": list(discovered_columns),
        "buffer_transitions": len(buffer), "goal_events": events.num_events if events is not None else None,
        "steps": steps, "first_losses": first, "final_losses": {k: float(v.detach()) for k, v in losses.items() if k.startswith("loss_")},
        "shd": int(metrics["shd"]), "edges": g.num_edges, "episodes": episodes, "seed": seed,
        "fit_s": fit_s, "test_s": time.perf_counter() - start, **result,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run")
    p.add_argument("--graph", default="discovered", help=f"one of {GRAPHS}, or a graph JSON file (CausalGraph.save_json)")
    p.add_argument("--true-columns", nargs="*", default=[])
    p.add_argument("--discovered-columns", nargs="*", default=[])
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--model-seed", type=int, default=None)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    r = refit(args.run, graph=args.graph, true_columns=args.true_columns,
              discovered_columns=args.discovered_columns, checkpoint=args.checkpoint,
              steps=args.steps, episodes=args.episodes, seed=args.seed, model_seed=args.model_seed)
    cols = f" + true columns {' '.join(r['true_columns'])}" if r["true_columns"] else ""
    cols += f" + discovered columns {' '.join(r['discovered_columns'])}" if r["discovered_columns"] else ""
    print(f"{r['run']} ({r['buffer_transitions']} transitions, {r['goal_events']} goal events), graph "
          f"{r['graph']}{cols}: SHD {r['shd']}, {r['edges']} edges; {r['steps']} steps in {r['fit_s']:.0f} s; "
          f"success {r['success_rate']:.3f} over {r['episodes']} test episodes (seed {r['seed']})", flush=True)
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()
