"""One-step accuracy of GRADER's world model on Crash data, with and without continuous-node
normalization (``CausalWorldModel.set_normalization``), trained the same way on the same data.

Data: ``--transitions`` training-split transitions of Crash-``--setting`` (half the episodes the
scripted expert with action noise, half uniform random actions: ``discovery_continuous.crash_transitions``)
for training, and as many from other seeds for the test. The model reads the env's true graph and
is fitted with Adam (``--lr``, batch 256) for ``--steps`` gradient steps. Printed per variant, on
the test transitions: the Gaussian NLL of the continuous nodes, the RMSE of each object's
predicted next position (m), pedestrian 0's collision node's accuracy on the transitions where it
gets hit (the event the planner must foresee) and on all transitions, and its mean predicted hit
probability on those events and on the other not-yet-hit transitions (what ``planner.reward=
expected_dense`` reads).

    python benchmarks/crash_model_fit.py
    python benchmarks/crash_model_fit.py --steps 2000 --hidden 128 --lr 1e-4
"""
from __future__ import annotations

import argparse
import time

import torch

from discovery_continuous import crash_transitions
from torchrl_grader import CausalWorldModel, CausalWorldModelLoss


def evaluate(model, data, layout) -> dict:
    with torch.no_grad():
        params = model.forward_params(data["observation"], data["action"])
        loss = CausalWorldModelLoss(model)(data)
        pred = model.params_to_observation(params)
    nxt, obs = data["next", "observation"], data["observation"]
    out = {"nll": float(loss["loss_gaussian"])}
    start = 0
    for nd in layout.state:
        if nd.name.endswith("_pos") and nd.name != "ped1_pos" and nd.name != "ped1_vel":
            err = (pred[:, start:start + 2] - nxt[:, start:start + 2]).pow(2).sum(-1).mean().sqrt()
            out[f"rmse_{nd.name}"] = float(err)
        start += nd.size
    crash_pred = pred[:, 24:27].argmax(-1)
    crash_true, crash_now = nxt[:, 24:27].argmax(-1), obs[:, 24:27].argmax(-1)
    events = (crash_true == 1) & (crash_now == 0)
    out["hit_events"] = int(events.sum())
    out["acc_hit_events"] = float((crash_pred[events] == 1).float().mean()) if events.any() else float("nan")
    out["acc_crash_all"] = float((crash_pred == crash_true).float().mean())
    # the planner's expected reward reads the hit probability: is it higher where a hit happens?
    p_hit = params[:, 12, :3].softmax(-1)[:, 1]
    others = (crash_now == 0) & ~events
    out["p_hit_events"] = float(p_hit[events].mean()) if events.any() else float("nan")
    out["p_hit_no_hit"] = float(p_hit[others].mean())
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--setting", default="I")
    p.add_argument("--scene", default="parked", choices=("parked", "open"))
    p.add_argument("--transitions", type=int, default=4000)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    train, layout, graph = crash_transitions(args.transitions, args.setting, seed=args.seed, scene=args.scene)
    test, _, _ = crash_transitions(args.transitions, args.setting, seed=args.seed + 1000, scene=args.scene)
    print(f"Crash-{args.setting} ({args.scene}), {args.transitions} training / test transitions, true graph, "
          f"hidden {args.hidden}, Adam {args.lr}, {args.steps} steps of batch 256")
    for normalize in (False, True):
        torch.manual_seed(args.seed)
        model = CausalWorldModel(layout, graph, hidden_size=args.hidden)
        if normalize:
            model.set_normalization(train["observation"], train["action"], train["next", "observation"])
        loss_fn = CausalWorldModelLoss(model)
        opt = torch.optim.Adam(model.parameters(), lr=args.lr)
        gen = torch.Generator().manual_seed(args.seed)
        t0 = time.perf_counter()
        for _ in range(args.steps):
            batch = train[torch.randint(len(train), (256,), generator=gen)]
            losses = loss_fn(batch)
            total = sum(v for k, v in losses.items() if k.startswith("loss_"))
            opt.zero_grad()
            total.backward()
            opt.step()
        res = evaluate(model, test, layout)
        res["fit_s"] = time.perf_counter() - t0
        print(f"normalize={normalize!s:5s} " + " ".join(
            f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in res.items()), flush=True)


if __name__ == "__main__":
    main()
