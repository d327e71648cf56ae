"""SHD of the marginal (paper) and conditional independence tests on Chemistry data.

Data: ``--transitions`` transitions of 10-step episodes from (a) a uniform random policy and
(b) a goal-directed policy (with probability 0.6 the oracle action: the first object, in index
order, whose colour differs from the goal, set to its goal colour; otherwise uniform), which, like a
trained GRADER agent, makes actions depend on the state. SHD against the env's true graph, mean
over ``--seeds`` seeds.

    python benchmarks/discovery_accuracy.py --objects 10 --transitions 4000 --seeds 5

``--env unlock``: Unlock (``--size``, default 4) training-split data of settings I / S / C, from a
uniform policy and from one that takes the scripted expert's action with probability 0.5 (200
episodes, ``--transitions`` caps them), where the door's parents act only together (the
interaction search's case).

    python benchmarks/discovery_accuracy.py --env unlock --transitions 3000 --seeds 5
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from tensordict import TensorDict

import grader_envs
from torchrl_grader import discover


def rollouts(env, transitions: int, n_act: int, choose, rng: np.random.Generator):
    """``transitions`` transitions of episodes where ``choose(env, rng)`` picks each action."""
    obs_l, act_l, nxt_l = [], [], []
    seed = int(rng.integers(1 << 30))
    ep = 0
    while len(obs_l) < transitions:
        obs, _ = env.reset(seed=seed + ep)
        ep += 1
        for _ in range(env.max_steps):
            a = choose(env, rng)
            nxt, _, term, trunc, _ = env.step(a)
            obs_l.append(obs["observation"]); act_l.append(np.eye(n_act, dtype=np.float32)[a]); nxt_l.append(nxt["observation"])
            obs = nxt
            if term or trunc:
                break
    t = lambda x: torch.from_numpy(np.stack(x[:transitions]))
    return TensorDict({"observation": t(obs_l), "action": t(act_l), ("next", "observation"): t(nxt_l)}, [transitions])


def collect(env, transitions: int, policy: str, rng: np.random.Generator):
    n_act = env.action_space.n

    def choose(env, rng):
        if policy == "goal" and rng.random() < 0.6:
            wrong = np.flatnonzero(env._state != env._goal)
            if len(wrong):
                return int(wrong[0]) * env.num_colors + int(env._goal[wrong[0]])
        return int(rng.integers(n_act))

    return rollouts(env, transitions, n_act, choose, rng)


def collect_unlock(env, transitions: int, policy: str, rng: np.random.Generator):
    def choose(env, rng):
        return env.expert_action() if (policy == "expert" and rng.random() < 0.5) else int(rng.integers(6))

    return rollouts(env, transitions, 6, choose, rng)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=int, default=10)
    p.add_argument("--transitions", type=int, default=4000)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--eta", type=float, default=0.01)
    p.add_argument("--env", choices=["chemistry", "unlock"], default="chemistry")
    p.add_argument("--size", type=int, default=4, help="Unlock room size")
    args = p.parse_args()
    tests = {"marginal": dict(test="marginal"), "conditional": dict(test="conditional"),
             "cond.+screening": dict(test="conditional", screening=True),
             "cond.+interactions": dict(test="conditional", interactions=True)}
    if args.env == "unlock":
        print(f"Unlock, size {args.size}, {args.transitions} transitions (training split), eta={args.eta}, "
              f"mean SHD (FP/FN) over {args.seeds} seeds")
        cases = [(s, grader_envs.UnlockEnv(setting=s, split="train", size=args.size), p, collect_unlock)
                 for s in ("I", "S", "C") for p in ("random", "expert")]
        first = "setting"
    else:
        print(f"Chemistry, {args.objects} objects, {args.transitions} transitions, eta={args.eta}, mean SHD (FP/FN) "
              f"over {args.seeds} seeds")
        cases = [(g, grader_envs.ChemistryEnv(num_objects=args.objects, graph=g), p, collect)
                 for g in ("chain", "collider", "jungle", "full") for p in ("random", "goal")]
        first = "graph"
    print(f"{first:10s} {'policy':7s} {'true edges':>10s} " + " ".join(f"{t:>18s}" for t in tests))
    for name, env, policy, collector in cases:
        res = {t: [] for t in tests}
        for seed in range(args.seeds):
            data = collector(env, args.transitions, policy, np.random.default_rng(seed))
            for test in res:
                m = discover(data, env.node_layout, eta=args.eta, **tests[test]).metrics(env.true_graph)
                res[test].append((m["shd"], m["fp"], m["fn"]))
        cells = [f"{a[0]:6.1f} ({a[1]:.1f}/{a[2]:.1f})" for a in (np.array(res[t], dtype=float).mean(0) for t in tests)]
        print(f"{name:10s} {policy:7s} {env.true_graph.num_edges:10d} " + " ".join(f"{c:>18s}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
