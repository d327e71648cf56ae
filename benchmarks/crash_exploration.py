"""How often a policy that knows nothing reaches Crash's goal: the exploration side of the task.

Before its world model has seen a crash, GRADER's planner ties every candidate (no predicted hit, a
flat imagined reward) and acts uniformly at random, as its epsilon-greedy share does anyway, so the
first crashes in the replay buffer come from random actions. This script prints, per pedestrian
steering limit (``CrashEnv(ped_steering=...)``) and setting, the share of episodes that uniform
random actions in ``[-1, 1]^8`` end in the goal; the same with Car 1 moved out of the scene (0
when every crash needs Car 1's cover, the causal story of the task); and the scripted
``expert_action()``'s success (the scene stays solvable). Episode ``k`` resets with seed ``k``.

``--noise`` replaces the uniform i.i.d. random actions by temporally correlated ones (does
exploration that keeps a command for a while reach the crash more often?): ``hold:K`` draws a
uniform action every ``K`` steps and keeps it; ``colored:BETA`` draws each episode's sequence from
a power-law spectrum ``1 / f^BETA`` (1: pink, 2: red), standardised to the uniform law's standard
deviation and clipped to ``[-1, 1]``. On the parked scene at 20 degrees long correlations crash
less often than white noise and 3-step holds gain on the training splits only (docs/crash.md,
"Pedestrian steering").

    python benchmarks/crash_exploration.py
    python benchmarks/crash_exploration.py --steering 60 30 20 15 --episodes 1000
    python benchmarks/crash_exploration.py --steering 20 --episodes 1000 --expert-episodes 0 --noise white hold:3 hold:10 colored:1 colored:2
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from grader_envs.crash import SCENES, CrashEnv

CASES = (("I", "test"), ("S", "train"), ("C", "train"), ("C", "test"))


def random_actions(rng: np.random.Generator, steps: int, noise: str = "white") -> np.ndarray:
    """One episode's random actions ``[steps, 8]`` in ``[-1, 1]`` (``noise``: see the module docstring)."""
    kind, _, arg = noise.partition(":")
    if kind == "white" and not arg:
        return rng.uniform(-1.0, 1.0, (steps, 8))
    if kind == "hold" and arg.isdigit() and int(arg) >= 1:
        k = int(arg)
        return np.repeat(rng.uniform(-1.0, 1.0, (-(-steps // k), 8)), k, 0)[:steps]
    if kind == "colored":
        try:
            beta = float(arg)
        except ValueError:
            beta = -1.0
        if beta >= 0:
            n = 4 * steps  # a longer sequence than the episode, so its lowest frequencies are not all 0
            f = np.fft.rfftfreq(n)
            f[0] = f[1]
            amp = f ** (-beta / 2)
            spec = (rng.normal(size=(8, f.size)) + 1j * rng.normal(size=(8, f.size))) * amp
            x = np.fft.irfft(spec, n=n)[:, :steps]
            x /= x.std(1, keepdims=True).clip(1e-9)
            return np.clip(x.T / np.sqrt(3.0), -1.0, 1.0)  # sd of U(-1, 1) is 1 / sqrt(3)
    raise ValueError(f"Unknown noise {noise!r}; expected white, hold:K (K >= 1) or colored:BETA (BETA >= 0).")


def success_rate(env: CrashEnv, episodes: int, policy: str, seed: int = 0, noise: str = "white") -> float:
    """Share of ``episodes`` reaching the goal under ``policy``: ``"random"``, ``"random_no_car1"``
    (Car 1 parked 60 m behind the ego and braking) or ``"expert"``; the random policies' actions
    follow ``noise`` (:func:`random_actions`)."""
    rng = np.random.default_rng(seed)
    wins = 0
    for ep in range(episodes):
        env.reset(seed=ep)
        if policy == "random_no_car1":
            env.cars[0].position = np.array([-60.0, 4.0])
        # white noise is drawn step by step (the stream of every figure measured before --noise)
        acts = random_actions(rng, env.max_steps, noise) if policy != "expert" and noise != "white" else None
        success = False
        for t in range(env.max_steps):
            if policy == "expert":
                a = env.expert_action()
            else:
                a = rng.uniform(-1.0, 1.0, 8) if acts is None else acts[t].copy()
                if policy == "random_no_car1":
                    a[2:4] = (-1.0, 0.0)
            _, _, term, trunc, info = env.step(a)
            success = info["is_success"]
            if term or trunc:
                break
        wins += int(success)
    return wins / episodes


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steering", type=float, nargs="+", default=[60.0, 20.0], help="ped_steering values (deg)")
    p.add_argument("--episodes", type=int, default=1000, help="random-action episodes per case")
    p.add_argument("--expert-episodes", type=int, default=200)
    p.add_argument("--scene", default="parked", choices=list(SCENES))
    p.add_argument("--noise", nargs="+", default=["white"],
                   help="random actions: white (uniform i.i.d.), hold:K, colored:BETA; one row per value")
    args = p.parse_args()
    if args.episodes < 1 or args.expert_episodes < 0:
        p.error("--episodes must be >= 1 and --expert-episodes >= 0")
    for noise in args.noise:
        try:
            random_actions(np.random.default_rng(0), 30, noise)
        except ValueError as err:
            p.error(str(err))
    print(f"Crash, scene {args.scene}: share of episodes reaching the goal "
          f"({args.episodes} random-action episodes per case, {args.expert_episodes} expert episodes)", flush=True)
    head = "  ".join(f"random {s}-{sp}" for s, sp in CASES)
    print(f"{'ped_steering':>12s}  {'noise':>10s}  {head}  random I-test no Car 1  expert I-test")
    for deg in args.steering:
        expert = (success_rate(CrashEnv(setting="I", split="test", scene=args.scene, ped_steering=deg),
                               args.expert_episodes, "expert") if args.expert_episodes else float("nan"))
        for noise in args.noise:
            t0 = time.perf_counter()
            row = [success_rate(CrashEnv(setting=s, split=sp, scene=args.scene, ped_steering=deg), args.episodes,
                                "random", noise=noise) for s, sp in CASES]
            row.append(success_rate(CrashEnv(setting="I", split="test", scene=args.scene, ped_steering=deg),
                                    args.episodes, "random_no_car1", noise=noise))
            cells = "  ".join(f"{v:>{len(f'random {s}-{sp}')}.3f}" for v, (s, sp) in zip(row, CASES))
            print(f"{deg:>12g}  {noise:>10s}  {cells}  {row[-1]:>22.3f}  {expert:>13.3f}   "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
