"""Success of random-shooting MPC with the *exact* Chemistry dynamics as its model.

An upper bound for any learned world model under the same planner: if the planner cannot solve a task
with the true transition function, no world model will make it do so.

    python benchmarks/planning_ceiling.py --objects 10 --episodes 50
"""
from __future__ import annotations

import argparse

import numpy as np

import grader_envs


def plan(env, state, goal, horizon, candidates, gamma, rng):
    n_act = env.num_objects * env.num_colors
    acts = rng.integers(0, n_act, (candidates, horizon))
    s = np.repeat(state[None], candidates, 0)
    ret, alive = np.zeros(candidates), np.ones(candidates, dtype=bool)
    for t in range(horizon):
        s = env.batch_transition(s, acts[:, t])
        match = (s == goal).mean(1)
        ret += gamma**t * np.where(alive, match - 1.0, 0.0)
        alive &= match < 1
    best = np.flatnonzero(ret == ret.max())
    return int(acts[rng.choice(best), 0])


def plan_beam(env, state, goal, horizon, width, gamma, rng):
    """Beam search over states: expand every kept state by every action, keep the ``width`` best
    distinct states by discounted return (ties at random)."""
    n_act = env.num_objects * env.num_colors
    states, first = state[None], np.full(1, -1)
    score, alive = np.zeros(1), np.ones(1, dtype=bool)
    for t in range(horizon):
        k = len(states)
        s = env.batch_transition(np.repeat(states, n_act, 0), np.tile(np.arange(n_act), k))
        f = np.where(first[:, None] >= 0, first[:, None], np.arange(n_act)[None]).reshape(-1)
        a = np.repeat(alive, n_act)
        s = np.where(a[:, None], s, np.repeat(states, n_act, 0))
        match = (s == goal).mean(1)
        sc = np.repeat(score, n_act) + gamma**t * np.where(a, match - 1.0, 0.0)
        order = np.lexsort((rng.random(len(sc)), -sc))
        _, uniq = np.unique(s[order], axis=0, return_index=True)
        keep = order[np.sort(uniq)][:width]
        states, first, score, alive = s[keep], f[keep], sc[keep], a[keep] & (match[keep] < 1)
    return int(first[np.argmax(score)])


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=int, default=10)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--candidates", type=int, default=700)
    p.add_argument("--setting", default="I")
    p.add_argument("--planner", default="random_shooting", choices=["random_shooting", "beam"])
    p.add_argument("--width", type=int, default=32, help="beam width (planner=beam)")
    p.add_argument("--graphs", default="collider,chain,jungle,full")
    args = p.parse_args()
    print(f"exact-model random shooting ({args.candidates} x {args.horizon}, gamma 0.99), {args.objects} objects, "
          f"setting {args.setting}, test split, {args.episodes} episodes")
    for graph in args.graphs.split(","):
        env = grader_envs.ChemistryEnv(num_objects=args.objects, graph=graph, setting=args.setting, split="test")
        rng = np.random.default_rng(0)
        wins = 0
        for ep in range(args.episodes):
            env.reset(seed=10_000 + ep)
            for _ in range(env.max_steps):
                if args.planner == "beam":
                    a = plan_beam(env, env._state, env._goal, args.horizon, args.width, 0.99, rng)
                else:
                    a = plan(env, env._state, env._goal, args.horizon, args.candidates, 0.99, rng)
                _, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    break
            wins += int(term)
        print(f"{graph:9s} success {wins / args.episodes:.2f}")


if __name__ == "__main__":
    main()
