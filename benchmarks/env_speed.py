"""Single-process env speed: random-action steps per second, resets included.

Targets (issue): Stack >= 2,000 steps/s, Unlock >= 500 steps/s, Crash >= 200 steps/s. For Unlock,
minigrid's stock ``MiniGrid-Unlock-v0`` (same library, image observations, turn-based actions) runs
in the same process as a reference; for Crash, highway-env's stock ``highway-v0`` with its default
config (fewer steps: it is slow).

    python benchmarks/env_speed.py --steps 20000
"""
from __future__ import annotations

import argparse
import time

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-v0)
import minigrid  # noqa: F401  (registers MiniGrid-*)

import grader_envs  # noqa: F401


def steps_per_second(env_id: str, steps: int, **kwargs) -> float:
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    env.action_space.seed(0)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=20000)
    args = p.parse_args()
    rows = [
        ("grader/Chemistry-v0 (5 objects)", steps_per_second("grader/Chemistry-v0", args.steps), None, None),
        ("grader/Stack-I-train-v0", steps_per_second("grader/Stack-I-train-v0", args.steps), 2000, None),
        ("grader/Stack-C-test-v0", steps_per_second("grader/Stack-C-test-v0", args.steps), 2000, None),
    ]
    ref = steps_per_second("MiniGrid-Unlock-v0", args.steps)
    for env_id in ("grader/Unlock-I-train-v0", "grader/Unlock-C-test-v0"):
        rows.append((env_id, steps_per_second(env_id, args.steps), 500, ref))
    hw_ref = steps_per_second("highway-v0", max(args.steps // 100, 50))
    crash = [(env_id, steps_per_second(env_id, args.steps), 200, hw_ref) for env_id in ("grader/Crash-I-train-v0", "grader/Crash-C-test-v0")]
    print(f"{'env':34s} {'steps/s':>10s} {'target':>8s}  vs minigrid MiniGrid-Unlock-v0 ({ref:,.0f} steps/s)")
    print(f"{'':34s} {'':>10s} {'':>8s}  (Crash: vs highway-env highway-v0, {hw_ref:,.1f} steps/s)")
    for name, sps, target, reference in rows + crash:
        tgt = f"{target:>8,d}" if target else f"{'-':>8s}"
        ratio = f"{sps / reference:.1f}x" if reference else ""
        ok = "" if target is None else ("  ok" if sps >= target else "  BELOW TARGET")
        print(f"{name:34s} {sps:>10,.0f} {tgt}  {ratio}{ok}")


if __name__ == "__main__":
    main()
