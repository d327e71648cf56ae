"""One random-shooting planning call on Crash (continuous state and action) through CausalModelEnv.

Times the Crash preset's planner (1000 candidates x horizon 20, GRU width 128) on an untrained
world model with the true and the full graph and prints the median over ``--repeats`` calls. There
is no reference implementation of the mixed layout to take a ratio against (the ``nn.GRU`` loop of
``reference.py`` covers categorical layouts), so this script reports times only: use it to compare
two versions of the code on the same machine, and to size a Crash run (one call per env step).

    python benchmarks/crash_planning_speed.py
    python benchmarks/crash_planning_speed.py --graphs true --repeats 3 --threads 1
    python benchmarks/crash_planning_speed.py --device cuda
"""
from __future__ import annotations

import argparse

import torch
from torchrl.envs import GymEnv

import grader_envs
from timing import median_time
from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, RandomShootingPlanner


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--graphs", nargs="+", default=["true", "full"], choices=["true", "full"])
    p.add_argument("--candidates", type=int, default=1000)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    real = GymEnv("grader/Crash-I-test-v0")
    real.set_seed(0)
    base = grader_envs.CrashEnv(setting="I", split="test")
    start = real.reset().to(dev)
    print(f"torch {torch.__version__}, device {dev}, {torch.get_num_threads()} threads; Crash-I, "
          f"{args.candidates} candidates x horizon {args.horizon}, hidden {args.hidden}")
    for mode in args.graphs:
        torch.manual_seed(0)
        graph = base.true_graph.clone() if mode == "true" else CausalGraph.full(base.node_layout)
        model = CausalWorldModel(base.node_layout, graph, hidden_size=args.hidden).to(dev)
        env = CausalModelEnv(model, action_spec=real.action_spec.to(dev), goal_nodes=base.goal_nodes)
        planner = RandomShootingPlanner(env, planning_horizon=args.horizon, num_candidates=args.candidates)

        @torch.no_grad()
        def plan():
            planner(start.clone())
            sync()

        t = median_time(plan, args.repeats, warmup=1)
        print(f"{mode:4s} graph ({graph.num_edges:3d} edges): one planning call, median {t:7.3f} s")


if __name__ == "__main__":
    main()
