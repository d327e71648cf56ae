"""Step-by-step trace of a finished run's planner on test episodes: what the model expected, what happened.

    python recipes/plan_trace.py runs/crash_er/I_true_er16_eps0.5_s0 --episodes 4 --nodes ego_vel
    python recipes/plan_trace.py RUN --episodes 2 --json trace.json

For every step of ``--episodes`` greedy test episodes (the same episodes as ``recipes/retest.py``
with the same ``--seed``), prints

* ``plan``: the imagined return of the sequence the planner chose (the best of its candidates;
  with ``planner.reward=expected_dense`` on Crash, -0.15 means "a hit is almost certain within a
  step or two");
* ``p_goal``: the model's one-step probability, on the real transition just taken, that every goal
  node takes its desired value (product over goal nodes);
* for each node of ``--nodes``: its real value before and after the step and the model's one-step
  prediction (every dimension of a continuous node, e.g. ``x, y`` of a position; the class of a
  categorical one).

This is how the Crash failure of the event-replay model was found (docs/crash.md): in failed
episodes ``p_goal`` rose to 0.5-0.66 while the pedestrian was still 8-10 m ahead of a braking car.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from retest import load_run  # noqa: E402


def trace(run_dir, episodes: int, *, nodes=(), seed: int | None = None) -> list[dict]:
    """One dict per episode: ``success``, ``steps`` and per step ``plan``, ``p_goal`` and, per node
    of ``nodes``, ``(before, after, predicted)``: class indices of a categorical node, lists of every
    dimension of a continuous one."""
    cfg, env, model, model_env, planner, layout, seed = load_run(run_dir, seed=seed)
    names = layout.state_names
    unknown = [n for n in nodes if n not in names]
    if unknown:
        raise ValueError(f"nodes {unknown} are not state nodes of the layout ({names}).")
    slices = dict(zip(names, layout.state_slices()))
    plans: list[float] = []
    returns = planner.returns

    def recording_returns(tensordict, actions):
        ret = returns(tensordict, actions)
        plans.append(float(ret.max()))
        return ret

    planner.returns = recording_returns
    out = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            plans.clear()
            traj = env.rollout(cfg.env.max_steps, planner, break_when_any_done=True)
            n = traj.numel()
            obs = traj["observation"].reshape(n, -1)
            act = traj["action"].reshape(n, -1)
            nxt = traj["next", "observation"].reshape(n, -1)
            desired = traj["desired_goal"].reshape(n, -1)
            with torch.no_grad():
                params = model.forward_params(obs, act)
                pred = model.params_to_observation(params)
                p_goal = model_env.goal_probabilities(params, desired).prod(-1)
            steps = []
            for t in range(n):
                row = {"plan": plans[t] if t < len(plans) else None, "p_goal": float(p_goal[t])}
                for name in nodes:
                    s, nd = slices[name], layout.state[names.index(name)]
                    value = ((lambda x: int(x[s].argmax())) if nd.is_categorical
                             else (lambda x: [round(float(v), 4) for v in x[s]]))
                    row[name] = (value(obs[t]), value(nxt[t]), value(pred[t]))
                steps.append(row)
            out.append({"success": bool(traj["next", "terminated"].any()), "steps": steps})
    env.close()
    return out


def _fmt(value) -> str:
    """A categorical class as it is, a continuous node's dimensions as ``a,b`` (2 decimals)."""
    return str(value) if isinstance(value, int) else ",".join(f"{v:.2f}" for v in value)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--nodes", nargs="*", default=[])
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--json", default=None, help="also write the trace to this file")
    args = p.parse_args()
    episodes = trace(args.run, args.episodes, nodes=args.nodes, seed=args.seed)
    for i, ep in enumerate(episodes):
        print(f"episode {i}: success {ep['success']}, {len(ep['steps'])} steps")
        for t, row in enumerate(ep["steps"]):
            plan = "  n/a" if row["plan"] is None else f"{row['plan']:6.2f}"
            cols = "".join(f"  {k} {_fmt(v[0])}->{_fmt(v[1])} (pred {_fmt(v[2])})"
                           for k, v in row.items() if isinstance(v, tuple))
            print(f"  t{t:3d} plan {plan}  p_goal {row['p_goal']:.3f}{cols}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(episodes, indent=1))


if __name__ == "__main__":
    main()
