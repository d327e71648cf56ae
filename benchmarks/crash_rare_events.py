"""The collision node's parents on Crash data under each rare-event rule of ``discover``.

For each data set ``benchmarks/discovery_continuous.crash_transitions(n, seed=s)`` it runs the
Crash preset's discovery (``conditioning="all"``, ``refine=True``) with no rare-event rule, with
``rare_events="keep"`` (every varying source) and with ``rare_events="test"`` (the small
conditioning sets), and prints ``crash0``'s non-self true parents found, the non-parents kept and the
graph's SHD (README, "Discovery", "Rare events with continuous nodes").

    python benchmarks/crash_rare_events.py --seeds 0 1 2 3
"""
from __future__ import annotations

import argparse
import time

import torch

from discovery_continuous import crash_transitions
from torchrl_grader.discovery import discover

RULES = {"none": {}, "keep": {"min_informative": 100, "rare_events": "keep"},
         "test": {"min_informative": 100, "rare_events": "test"}}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--transitions", type=int, default=2000)
    parser.add_argument("--target", default="crash0")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for seed in args.seeds:
        data, layout, true = crash_transitions(args.transitions, seed=seed)
        j = layout.state_names.index(args.target)
        parents = set(true.parents(args.target)) - {args.target}
        cur = data["observation"][:, layout.state_slices()[j]].argmax(-1)
        nxt = data["next", "observation"][:, layout.state_slices()[j]].argmax(-1)
        print(f"data set {seed}: {args.transitions} transitions, {int((cur != nxt).sum())} changes of {args.target}")
        for name, kw in RULES.items():
            start = time.perf_counter()
            graph = discover(data, layout, conditioning="all", refine=True, **kw)
            seconds = time.perf_counter() - start
            found = set(graph.parents(args.target)) - {args.target}
            print(f"  {name:5s} parents {len(found & parents)} / {len(parents)}, non-parents "
                  f"{sorted(found - parents)}, SHD {graph.metrics(true)['shd']}, {seconds:.1f} s")


if __name__ == "__main__":
    main()
