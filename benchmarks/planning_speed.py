"""One random-shooting planning call (700 candidates x horizon 5, 5 objects) through CausalModelEnv.

Prints the median over ``--repeats`` calls for the true and the full graph, and the same planning
done with the per-node ``nn.GRU`` loop model (reference) in a plain loop, for the ratio.

    python benchmarks/planning_speed.py
"""
from __future__ import annotations

import argparse
import torch
from torchrl.envs import GymEnv

import grader_envs  # noqa: F401
from timing import median_time
from reference import LoopGRUWorldModel
from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, RandomShootingPlanner




def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=int, default=5)
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--repeats", type=int, default=30)
    args = p.parse_args()
    real = GymEnv("grader/Chemistry-v0", num_objects=args.objects, graph="chain")
    base = real._env.unwrapped
    n, c = base.num_objects, base.num_colors
    start = real.reset()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {n} objects, 700 candidates x horizon 5, hidden {args.hidden}")
    for mode in ("true", "full"):
        graph = base.true_graph.clone() if mode == "true" else CausalGraph.full(base.node_layout)
        wm = CausalWorldModel(base.node_layout, graph, hidden_size=args.hidden)
        planner = RandomShootingPlanner(CausalModelEnv(wm, action_spec=real.action_spec), 5, 700, gamma=0.99)
        ref = LoopGRUWorldModel(wm)
        goal = start["desired_goal"].view(n, c).argmax(-1)

        @torch.no_grad()
        def ref_plan():
            acts = torch.nn.functional.one_hot(torch.randint(n * c, (700, 5)), n * c).float()
            x = start["observation"].expand(700, -1)
            ret, alive = torch.zeros(700), torch.ones(700, dtype=torch.bool)
            for t in range(5):
                x = torch.cat([torch.nn.functional.one_hot(l.argmax(-1), c).float() for l in ref(x, acts[:, t])], -1)
                match = (x.view(700, n, c).argmax(-1) == goal).float().mean(-1)
                ret += 0.99**t * torch.where(alive, match - 1, torch.zeros(700))
                alive &= match < 1
            return acts[ret.argmax(), 0]

        t_fast = median_time(lambda: planner(start.clone()), args.repeats, warmup=3)
        t_ref = median_time(ref_plan, args.repeats, warmup=3)
        print(f"{mode:4s} graph ({graph.num_edges:2d} edges): RandomShootingPlanner median {t_fast * 1e3:6.1f} ms; "
              f"loop-of-nn.GRU reference {t_ref * 1e3:6.1f} ms; ratio {t_ref / t_fast:4.1f}x")


if __name__ == "__main__":
    main()
