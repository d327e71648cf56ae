"""Speed and SHD of the regression test in ``discover`` against FCIT (the paper's continuous test).

FCIT is a benchmark-only dependency, not a project dependency; it no longer installs with its
declared requirements, so install it (and scikit-learn, which it imports) with::

    pip install scikit-learn && pip install --no-deps fcit

Both tests get the same data and the same conditioning sets
(:func:`torchrl_grader.discovery.conditioning_sets`); FCIT runs one pair after the other in this
process (joblib's sequential backend). An edge is kept when ``p < eta``; FCIT's NaN p-values count
as "no edge" and are reported. Data: :func:`synthetic.synthetic_transitions` on a random graph over
a continuous layout (``--layout``), or any saved TensorDict of transitions with its layout and true
graph (``--data``, a ``torch.save``'d dict with keys ``data``, ``layout`` (``NodeLayout.to_dict``)
and ``graph`` (``CausalGraph.to_dict``)), or Crash transitions collected here (``--env crash``:
``grader/Crash-{setting}-train`` episodes, each either the scripted expert with Gaussian action
noise or uniform random actions, half and half; true graph :attr:`CrashEnv.true_graph`). With tied
node types in the layout (Crash's pedestrian slots) ``discover`` returns :meth:`CausalGraph.tied`,
and FCIT's graph is tied the same way before its SHD is taken.

Both run on ``--threads`` threads (default 1: FCIT is sequential, so both get one core; on a shared
machine more threads also make torch's timings erratic). Each data set gets one untimed warm-up
call of ``discover``, then ``--repeats`` timed calls (default 3), the first half before FCIT's run
and the rest after it, so that both ends of FCIT's minutes-long run are sampled; ours is their
median (their range is printed), FCIT is timed once. On this project's shared 2-core machine one
call of ours on the same data took from 3.6 to 6.0 s at different times of one day (2026-12-21),
while FCIT's 6-7 minutes average such swings out: a single timing of ours made the ratio swing
between ~60x and ~100x.

    python benchmarks/discovery_continuous.py --transitions 2000 --seeds 3
    python benchmarks/discovery_continuous.py --env crash --transitions 2000 --seeds 2
    python benchmarks/discovery_continuous.py --env crash --transitions 2000 --seeds 2 --conditioning all --refine
    python benchmarks/discovery_continuous.py --env crash --seeds 3 --seed-offset 4 --conditioning all --refine
    python benchmarks/discovery_continuous.py --env crash --seeds 7 --conditioning all --refine --min-informative 100 --min-effect 1e-4 --no-fcit
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from synthetic import random_graph, synthetic_transitions
from torchrl_grader import CausalGraph, Node, NodeLayout, discover
from torchrl_grader.discovery import CONDITIONING, conditioning_sets


def _import_fcit():
    try:
        import joblib
        from fcit import fcit
    except ImportError as err:
        raise SystemExit(
            f"This benchmark needs the fcit package ({err}). Install it with:\n"
            "    pip install scikit-learn && pip install --no-deps fcit"
        ) from None
    return fcit, joblib


def fcit_graph(data, layout: NodeLayout, eta: float, test: str = "conditional", conditioning: str = "target"):
    """The graph FCIT gives with the same conditioning sets; returns (graph, seconds, NaN count)."""
    fcit, joblib = _import_fcit()
    obs, act, nxt = (data[k].reshape(-1, data[k].shape[-1]).double().numpy()
                     for k in ("observation", "action", ("next", "observation")))
    sl = layout.state_slices() + [slice(layout.state_dim + s.start, layout.state_dim + s.stop) for s in layout.action_slices()]
    src = np.concatenate([obs, act], -1)
    cond = conditioning_sets(layout, test, conditioning)
    m = layout.num_state
    adj = torch.zeros(m + layout.num_action, m, dtype=torch.bool)
    nans = 0
    start = time.perf_counter()
    with joblib.parallel_config(backend="sequential"):
        for (i, j), zs in cond.items():
            x, y = src[:, sl[i]], nxt[:, layout.state_slices()[j]]
            z = np.concatenate([src[:, sl[q]] for q in zs], -1) if zs else None
            p = fcit.test(x, y, z)
            if p is None or math.isnan(p):
                nans += 1
            else:
                adj[i, j] = bool(p < eta)
    graph = CausalGraph(layout, adj)
    return (graph.tied() if layout.tied else graph), time.perf_counter() - start, nans


def crash_transitions(transitions: int, setting: str = "I", seed: int = 0, noise: float = 0.3,
                      scene: str = "parked", ped_steering: float = 60.0):
    """``transitions`` Crash transitions (training split of ``setting``, start ``scene``) and the true graph.

    ``ped_steering`` stays 60 deg (``CrashEnv``'s default before 2026-12-18, 20 since) so that the
    data sets, and every figure measured on them, stay the same.

    Every episode is, with probability 1/2, the scripted expert (:meth:`CrashEnv.expert_action`)
    plus Gaussian noise of standard deviation ``noise`` (clipped to [-1, 1]), otherwise uniform
    random actions; episodes run to the step limit (training episodes go on after the crash).
    """
    from tensordict import TensorDict
    from grader_envs import CrashEnv

    env = CrashEnv(setting=setting, split="train", scene=scene, ped_steering=ped_steering)
    rng = np.random.default_rng(seed)
    obs_l, act_l, nxt_l = [], [], []
    ep = 0
    while len(obs_l) < transitions:
        obs, _ = env.reset(seed=seed * 100_003 + ep)
        ep += 1
        scripted = rng.random() < 0.5
        for _ in range(env.max_steps):
            if scripted:
                a = np.clip(env.expert_action() + noise * rng.standard_normal(8), -1, 1).astype(np.float32)
            else:
                a = rng.uniform(-1, 1, 8).astype(np.float32)
            nxt, _, term, trunc, _ = env.step(a)
            obs_l.append(obs["observation"]); act_l.append(a); nxt_l.append(nxt["observation"])
            obs = nxt
            if term or trunc:
                break
    t = lambda x: torch.from_numpy(np.stack(x[:transitions]))
    data = TensorDict({"observation": t(obs_l), "action": t(act_l), ("next", "observation"): t(nxt_l)}, [transitions])
    return data, env.node_layout, env.true_graph


def _layout(spec: str) -> NodeLayout:
    """``"s:1,2,1,2;a:2"``: continuous state nodes of those sizes, then continuous action nodes."""
    parts = dict(p.split(":") for p in spec.split(";"))
    state = [Node(f"s{i}", int(k), "continuous") for i, k in enumerate(parts["s"].split(","))]
    action = [Node(f"a{i}", int(k), "continuous") for i, k in enumerate(parts.get("a", "").split(",")) if k]
    return NodeLayout(state, action)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layout", default="s:1,2,1,2,1;a:2", help="continuous layout of the synthetic data")
    p.add_argument("--transitions", type=int, default=2000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--seed-offset", type=int, default=0,
                   help="data sets use seeds seed-offset .. seed-offset + seeds - 1 (e.g. sets not used to choose defaults)")
    p.add_argument("--p-edge", type=float, default=0.3)
    p.add_argument("--correlation", type=float, default=0.0, help="state correlation of the synthetic data")
    p.add_argument("--eta", type=float, default=0.01)
    p.add_argument("--data", default=None, help="a saved dict {data, layout, graph} instead of synthetic data")
    p.add_argument("--env", choices=("synthetic", "crash"), default="synthetic",
                   help="crash: --seeds data sets of --transitions Crash transitions instead of synthetic data")
    p.add_argument("--setting", default="I", help="Crash setting (training split) with --env crash")
    p.add_argument("--scene", default="parked", choices=("parked", "open"),
                   help="Crash start scene with --env crash (docs/crash.md's figures before 2026-12-17: open)")
    p.add_argument("--conditioning", choices=CONDITIONING, default="target",
                   help="conditioning sets of both tests (discover's conditioning=): target = (v_t, a_t) style, "
                        "all = every other source")
    p.add_argument("--threads", type=int, default=1, help="torch threads (FCIT runs sequentially)")
    p.add_argument("--refine", action="store_true",
                   help="ours with discover(refine=True): kept edges re-tested given the target's other kept "
                        "parents (timed in full); the first-level SHD is printed beside it")
    p.add_argument("--min-informative", type=int, default=0,
                   help="ours with discover(min_informative=K): rare categorical targets (Crash's collision "
                        "node) tested with the small conditioning sets (rare_events='test', the Crash preset: 100)")
    p.add_argument("--min-effect", type=float, default=0.0,
                   help="ours with discover(min_effect=TAU): regression-tested edges also need that effect size")
    p.add_argument("--no-fcit", action="store_true", help="ours only (SHD and time; no FCIT run)")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed calls of ours per data set (median; the first half before FCIT, the rest after)")
    args = p.parse_args()
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    if not args.no_fcit:
        _import_fcit()
    torch.set_num_threads(args.threads)
    runs = []
    if args.env == "crash":
        for seed in range(args.seed_offset, args.seed_offset + args.seeds):
            data, layout, true = crash_transitions(args.transitions, args.setting, seed=seed, scene=args.scene)
            runs.append((data, layout, true))
    elif args.data:
        saved = torch.load(args.data, weights_only=False)
        layout = NodeLayout.from_dict(saved["layout"])
        runs.append((saved["data"], layout, CausalGraph.from_dict(saved["graph"])))
    else:
        layout = _layout(args.layout)
        for seed in range(args.seed_offset, args.seed_offset + args.seeds):
            true = random_graph(layout, p_edge=args.p_edge, seed=seed)
            runs.append((synthetic_transitions(layout, true, args.transitions, seed=seed, correlation=args.correlation),
                         layout, true))
    pairs = (layout.num_state + layout.num_action) * layout.num_state
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {layout!r}; {runs[0][0].numel()} transitions, "
          f"{pairs} candidate edges, eta={args.eta}, conditioning={args.conditioning}, refine={args.refine}, "
          f"min_informative={args.min_informative}, min_effect={args.min_effect:g}, "
          f"{len(runs)} data sets")
    print(f"{'set':>3s} {'true':>5s} {'ours s':>8s} {'fcit s':>8s} {'ratio':>7s} {'SHD ours':>9s} {'SHD fcit':>9s} {'fcit NaN':>8s}"
          + (f" {'SHD 1st':>8s}" if args.refine else "") + f" {'ours range s':>13s}")
    totals = np.zeros(4)
    for k, (data, lay, true) in enumerate(runs, start=0 if args.data else args.seed_offset):
        kw = dict(eta=args.eta, conditioning=args.conditioning, refine=args.refine, min_informative=args.min_informative,
                  min_effect=args.min_effect)
        discover(data, lay, **kw)  # warm-up
        times = []

        def timed():
            t = time.perf_counter()
            graph = discover(data, lay, **kw)
            times.append(time.perf_counter() - t)
            return graph

        for _ in range((args.repeats + 1) // 2):
            ours = timed()
        if args.no_fcit:
            theirs, t_fcit, nans = None, float("nan"), 0
        else:
            theirs, t_fcit, nans = fcit_graph(data, lay, args.eta, conditioning=args.conditioning)
        for _ in range(args.repeats // 2):
            again = timed()
            if not torch.equal(again.adjacency, ours.adjacency):
                raise RuntimeError("discover gave a different graph on the same data: not deterministic")
        t_ours = float(np.median(times))
        s_ours = ours.metrics(true)["shd"]
        s_fcit = theirs.metrics(true)["shd"] if theirs is not None else -1
        totals += (t_ours, t_fcit, s_ours, s_fcit)
        first = (f" {discover(data, lay, eta=args.eta, conditioning=args.conditioning, min_effect=args.min_effect).metrics(true)['shd']:8d}"
                 if args.refine else "")
        fcit_cols = (f"{'-':>8s} {'-':>7s} {s_ours:9d} {'-':>9s} {'-':>8s}" if args.no_fcit else
                     f"{t_fcit:8.2f} {t_fcit / t_ours:6.0f}x {s_ours:9d} {s_fcit:9d} {nans:8d}")
        print(f"{k:3d} {true.num_edges:5d} {t_ours:8.3f} " + fcit_cols + first + f" {min(times):6.2f}-{max(times):<6.2f}")
    if args.no_fcit:
        print(f"total: ours {totals[0]:.2f} s; mean SHD ours {totals[2] / len(runs):.2f} (no FCIT run)")
    else:
        print(f"total: ours {totals[0]:.2f} s (sum of the medians), fcit {totals[1]:.1f} s, speed ratio {totals[1] / totals[0]:.0f}x; "
              f"mean SHD ours {totals[2] / len(runs):.2f}, fcit {totals[3] / len(runs):.2f}")


if __name__ == "__main__":
    main()
