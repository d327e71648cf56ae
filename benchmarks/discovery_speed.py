"""Speed of ``discover`` against a per-pair ``scipy.stats.chi2_contingency`` loop, same data, same run.

Data: 10-object Chemistry (jungle), ``--transitions`` transitions of a goal-directed epsilon policy.
Checks that the marginal test's p-values and decisions equal the scipy loop's, then prints median
times and ratios.

    python benchmarks/discovery_speed.py --transitions 4000
"""
from __future__ import annotations

import argparse
import numpy as np
import torch

import grader_envs
from discovery_accuracy import collect
from timing import median_time
from reference import pairwise_chi2_pvalues
from torchrl_grader import discover
from torchrl_grader.discovery import independence_pvalues




def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--transitions", type=int, default=4000)
    p.add_argument("--objects", type=int, default=10)
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args()
    env = grader_envs.ChemistryEnv(num_objects=args.objects, graph="jungle")
    data = collect(env, args.transitions, "goal", np.random.default_rng(0))
    layout = env.node_layout
    obs, act, nxt = (data[k].numpy() for k in ("observation", "action", ("next", "observation")))

    ref_p = pairwise_chi2_pvalues(obs, act, nxt, layout)
    ours_p = independence_pvalues(data, layout, test="marginal").numpy()
    same = bool(((ref_p < 0.01) == (ours_p < 0.01)).all())
    max_diff = float(np.abs(ref_p - ours_p).max())

    t_ref = median_time(lambda: pairwise_chi2_pvalues(obs, act, nxt, layout), max(3, args.repeats // 5))
    t_marg = median_time(lambda: discover(data, layout, test="marginal"), args.repeats)
    t_cond = median_time(lambda: discover(data, layout, test="conditional"), args.repeats)
    pairs = (layout.num_state + layout.num_action) * layout.num_state
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.objects} objects, {args.transitions} transitions, {pairs} candidate edges")
    print(f"marginal decisions identical to the scipy loop: {same} (max |p diff| {max_diff:.2e})")
    print(f"scipy chi2_contingency per pair : {t_ref * 1e3:8.2f} ms")
    print(f"discover(test='marginal')       : {t_marg * 1e3:8.2f} ms   ratio {t_ref / t_marg:6.1f}x")
    print(f"discover(test='conditional')    : {t_cond * 1e3:8.2f} ms   ratio {t_ref / t_cond:6.1f}x")


if __name__ == "__main__":
    main()
