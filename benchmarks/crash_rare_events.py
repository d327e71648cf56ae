"""The collision node's parents on Crash data under each rare-event rule of ``discover``.

For each data set ``benchmarks/discovery_continuous.crash_transitions(n, seed=s)`` it runs the
Crash preset's discovery (``conditioning="all"``, ``refine=True``) with no rare-event rule, with
``rare_events="keep"`` (every varying source) and with ``rare_events="test"`` (the small
conditioning sets), and prints ``crash0``'s non-self true parents found, the non-parents kept and the
graph's SHD (docs/discovery.md, "Rare events with continuous nodes"). The rule ``perm`` is
``rare_events="test"`` with ``rare_test="permutation"`` (the energy-distance permutation test of
the rare target's sources), ``either`` the same with ``rare_test="either"`` (a source passes
either test).

    python benchmarks/crash_rare_events.py --seeds 0 1 2 3

Fewer or more events than a data set of ``--transitions`` holds (about 1 % hits):

* ``--hits K ...``: keep only ``K`` of the data set's hits (a seeded random choice) and every other
  transition, for each ``K``; with ``--slack S ...`` the rule ``test`` is run with each
  ``rare_slack`` (docs/discovery.md's table of true parents / non-parents kept at 1-15 hits):

      python benchmarks/crash_rare_events.py --seeds 0 1 2 3 --hits 1 2 5 10 15 --slack 0 1.5 2 --rules test

* ``--pool N --rows R --hits K ...``: draw ``R``-row samples holding ``K`` hits from ``N``
  transitions (the hand-over at ``--min-informative``, default 100: with ``K`` at or above it the
  column is tested by the usual rule, below it by the rare-event test):

      python benchmarks/crash_rare_events.py --seeds 0 --pool 12000 --rows 2000 --hits 60 100 140 --rules test
      python benchmarks/crash_rare_events.py --seeds 0 --pool 12000 --rows 2000 --hits 60 100 140 --rules test --min-informative 1000000

A *hit* is a transition in which ``--target`` changes value (pedestrian 0 goes from not hit to hit).
"""
from __future__ import annotations

import argparse
import time

import torch

from discovery_continuous import crash_transitions
from torchrl_grader.discovery import discover

RULES = ("none", "keep", "test", "perm", "either")


def rule_kwargs(rule: str, min_informative: int, slack: float) -> dict:
    if rule == "none":
        return {}
    if rule == "keep":
        return {"min_informative": min_informative, "rare_events": "keep"}
    kwargs = {"min_informative": min_informative, "rare_events": "test", "rare_slack": slack}
    if rule in ("perm", "either"):
        kwargs["rare_test"] = "permutation" if rule == "perm" else "either"
    return kwargs


def subsample(data, hits: torch.Tensor, k: int, rows: int | None, generator: torch.Generator):
    """``k`` of the ``hits`` rows plus every other row (or ``rows - k`` of them, drawn at random)."""
    hit_idx, other_idx = torch.nonzero(hits).flatten(), torch.nonzero(~hits).flatten()
    if k > hit_idx.numel():
        raise SystemExit(f"--hits {k}: the data set holds only {hit_idx.numel()} hits (raise --pool).")
    keep_hits = hit_idx[torch.randperm(hit_idx.numel(), generator=generator)[:k]]
    if rows is not None:
        if rows - k > other_idx.numel() or rows <= k:
            raise SystemExit(f"--rows {rows}: need more than --hits ({k}) and at most {other_idx.numel() + k} rows.")
        other_idx = other_idx[torch.randperm(other_idx.numel(), generator=generator)[:rows - k]]
    return data[torch.cat([keep_hits, other_idx]).sort().values]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--transitions", type=int, default=2000)
    parser.add_argument("--target", default="crash0")
    parser.add_argument("--rules", nargs="+", choices=RULES, default=list(RULES))
    parser.add_argument("--hits", type=int, nargs="+", default=None,
                        help="keep only this many hits (one data set per value); default: all of them")
    parser.add_argument("--slack", type=float, nargs="+", default=[0.0], help="rare_slack values of the rule 'test'")
    parser.add_argument("--pool", type=int, default=None, help="transitions to draw from (default --transitions)")
    parser.add_argument("--rows", type=int, default=None, help="rows per sample with --hits (default: every non-hit row)")
    parser.add_argument("--min-informative", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for seed in args.seeds:
        full, layout, true = crash_transitions(args.pool or args.transitions, seed=seed)
        j = layout.state_names.index(args.target)
        parents = set(true.parents(args.target)) - {args.target}
        sl = layout.state_slices()[j]
        is_hit = full["observation"][:, sl].argmax(-1) != full["next", "observation"][:, sl].argmax(-1)
        print(f"data set {seed}: {full.shape[0]} transitions, {int(is_hit.sum())} changes of {args.target}", flush=True)
        for k in (args.hits or [None]):
            if k is None:
                data = full
            else:
                data = subsample(full, is_hit, k, args.rows, torch.Generator().manual_seed(seed))
                print(f" {k} hits kept, {data.shape[0]} rows", flush=True)
            for rule in args.rules:
                for slack in (args.slack if rule in ("test", "perm", "either") else [0.0]):
                    start = time.perf_counter()
                    graph = discover(data, layout, conditioning="all", refine=True,
                                     **rule_kwargs(rule, args.min_informative, slack))
                    seconds = time.perf_counter() - start
                    found = set(graph.parents(args.target)) - {args.target}
                    tag = f"{rule} slack {slack:g}" if rule in ("test", "perm", "either") else rule
                    print(f"  {tag:14s} parents {len(found & parents)} / {len(parents)}, non-parents "
                          f"{sorted(found - parents)}, SHD {graph.metrics(true)['shd']}, {seconds:.1f} s", flush=True)


if __name__ == "__main__":
    main()
