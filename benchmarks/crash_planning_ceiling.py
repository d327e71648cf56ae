"""Success of random-shooting MPC on Crash with the *exact* dynamics as its model.

The Crash counterpart of ``planning_ceiling.py``: the planner samples ``--candidates`` action
sequences uniformly in ``[-1, 1]^8`` (what ``RandomShootingPlanner`` does with the Bounded spec),
rolls each one out ``--horizon`` steps through :meth:`grader_envs.CrashEnv.batch_transition` (the
env's own highway-env objects and rules, so the imagined rollouts are exact), scores them with the
recipe's dense imagined reward (share of collision nodes at their goal value, minus 1; rewards after
the goal are masked; discount ``--gamma``) and applies the first action of the best one (ties at
random). No learned world model can do better under the same planner and budget, so this bounds
what GRADER can reach on Crash with the paper's random shooting.

The exact model is a Python loop over candidates (about 5,000 transitions per second on one core),
so one planning call of the paper's 1000 x 20 takes a few seconds:

    python benchmarks/crash_planning_ceiling.py --setting I --episodes 20
    python benchmarks/crash_planning_ceiling.py --setting I --scene open --episodes 10
    python benchmarks/crash_planning_ceiling.py --setting I --ped-steering 20 --episodes 10
    python benchmarks/crash_planning_ceiling.py --setting C --candidates 200 --horizon 10 --episodes 50
"""
from __future__ import annotations

import argparse
import time

import numpy as np

import grader_envs
from grader_envs import crash

# flat indices of the two collision nodes' "hit" and "absent" values (node_layout order)
_CRASH = slice(24, 30)


def _score(states: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Share of the two collision nodes at their goal value, per row of ``states`` ``[K, 30]``."""
    crash = states[:, _CRASH].reshape(-1, 2, 3).argmax(-1)
    return (crash == goal[None]).mean(1)


def plan(env: grader_envs.CrashEnv, state: np.ndarray, goal: np.ndarray, horizon: int, candidates: int,
         gamma: float, rng: np.random.Generator) -> tuple[np.ndarray, bool]:
    """First action of the best sampled sequence, and whether any sequence reached the goal."""
    acts = rng.uniform(-1.0, 1.0, (candidates, horizon, 8))
    s = np.repeat(state[None], candidates, 0)
    ret, alive = np.zeros(candidates), np.ones(candidates, dtype=bool)
    for t in range(horizon):
        s = env.batch_transition(s, acts[:, t])
        match = _score(s, goal)
        ret += gamma**t * np.where(alive, match - 1.0, 0.0)
        alive &= match < 1
    best = np.flatnonzero(ret == ret.max())
    return acts[rng.choice(best), 0], bool((~alive).any())


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--setting", default="I", choices=list(crash.SETTINGS))
    p.add_argument("--split", default="test", choices=list(crash.SPLITS))
    p.add_argument("--scene", default="parked", choices=list(crash.SCENES))
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--candidates", type=int, default=1000)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--ped-steering", type=float, default=60.0, help="the env's ped_steering (degrees)")
    p.add_argument("--seed", type=int, default=0, help="planner seed; episode k resets with seed 10000 + k")
    args = p.parse_args()
    kw = dict(setting=args.setting, split=args.split, scene=args.scene, ped_steering=args.ped_steering)
    env = grader_envs.CrashEnv(**kw)
    sim = grader_envs.CrashEnv(**kw)  # the planner's model
    print(f"exact-model random shooting ({args.candidates} x {args.horizon}, gamma {args.gamma}) on Crash-"
          f"{args.setting} {args.split}, scene {args.scene}, ped_steering {args.ped_steering:g}, "
          f"{args.episodes} episodes", flush=True)
    rng = np.random.default_rng(args.seed)
    wins, seen, t0 = 0, 0, time.perf_counter()
    for ep in range(args.episodes):
        obs, _ = env.reset(seed=10_000 + ep)
        goal = obs["desired_goal"].reshape(2, 3).argmax(-1)
        found = False
        for _ in range(env.max_steps):
            a, hit = plan(sim, obs["observation"].astype(np.float64), goal, args.horizon, args.candidates,
                          args.gamma, rng)
            found |= hit
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        wins += int(term)
        seen += int(found)
        print(f"episode {ep + 1:3d}/{args.episodes}: {'success' if term else 'failure'} "
              f"(a planned sequence reached the goal: {found}); success so far {wins / (ep + 1):.2f}, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    print(f"Crash-{args.setting} {args.split}: success {wins / args.episodes:.2f} over {args.episodes} episodes; "
          f"episodes in which some planned sequence reached the goal: {seen / args.episodes:.2f}")


if __name__ == "__main__":
    main()
