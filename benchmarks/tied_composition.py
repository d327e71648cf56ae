"""Does an untied target generalise to a second instance of a tied parent type it never saw vary?

    python benchmarks/tied_composition.py              # about 6 min on one core of the project CPU
    python benchmarks/tied_composition.py --steps 1000 # quicker, the models under-fitted

Crash-C's question in miniature. State ``x`` (untied, like the ego's velocity) and two tied
instances ``d0``, ``d1`` (like the pedestrians); ``x' = x - f(d0) - f(d1)`` with a bump
``f(d) = exp(-4 (d - 2)^2)`` (the ego brakes for a pedestrian in a band ahead), ``d_k' = d_k + a``.
The training data hold one instance (``d1`` absent: zeros, as Crash's absent pedestrian; ``f(0)``
is about 0), the test data two. ``CausalWorldModel`` (hidden 32, Adam 3e-3, batch 256, 6000 steps:
the training MSE is then below 1e-4) is fitted
on the training data with ``x`` reading

* ``d0`` only (what discovery finds: ``d1`` never varies), or
* ``d0`` and ``d1`` (``discover(tied_sources=True)``: the true graph),

and, for reference, with the true graph on two-instance training data. Printed per model: the test
MSE of ``x'``, and on the test rows where ``f(d1) > 0.5`` the mean drop of ``x'`` that the model
attributes to ``d1`` against the true one (0 for a model that ignores ``d1``).
"""
from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from torchrl_grader import CausalGraph, CausalWorldModel, CausalWorldModelLoss, Node, NodeLayout

LAYOUT = NodeLayout([Node("x", 1, "continuous"), Node("d0", 1, "continuous"), Node("d1", 1, "continuous")],
                    [Node("a", 1, "continuous")], tied=[("d0", "d1")])
MOVES = [("d0", "d0"), ("a", "d0"), ("d1", "d1"), ("a", "d1")]


def bump(d: torch.Tensor) -> torch.Tensor:
    return torch.exp(-4.0 * (d - 2.0) ** 2)


def transitions(n: int, second: bool, generator: torch.Generator) -> TensorDict:
    x = torch.randn(n, 1, generator=generator)
    d0 = 4.0 * torch.rand(n, 1, generator=generator)
    a = torch.rand(n, 1, generator=generator) - 0.5
    d1 = 4.0 * torch.rand(n, 1, generator=generator) if second else torch.zeros(n, 1)
    nx = x - bump(d0) - (bump(d1) if second else 0.0)
    nd1 = d1 + a if second else d1
    return TensorDict({"observation": torch.cat([x, d0, d1], -1), "action": a,
                       ("next", "observation"): torch.cat([nx, d0 + a, nd1], -1)}, [n])


def fit(graph: CausalGraph, data: TensorDict, steps: int, seed: int, lr: float) -> CausalWorldModel:
    torch.manual_seed(seed)
    model = CausalWorldModel(LAYOUT, graph, hidden_size=32)
    model.set_normalization(data["observation"], data["action"], data["next", "observation"])
    loss_fn = CausalWorldModelLoss(model)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        batch = data[torch.randint(data.shape[0], (256,), generator=g)]
        losses = loss_fn(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        opt.step()
    return model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=6000, help="gradient steps per model (default 6000)")
    p.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate (default 3e-3)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if args.steps < 1:
        p.error("--steps must be >= 1")
    if not args.lr > 0:
        p.error("--lr must be > 0")
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(args.seed)
    one, two, test = transitions(4000, False, g), transitions(4000, True, g), transitions(2000, True, g)
    obs, nxt = test["observation"], test["next", "observation"][:, 0]
    without_d1 = obs[:, 0] - bump(obs[:, 1])  # x' if d1 had no effect
    near = bump(obs[:, 2]) > 0.5
    print(f"test: {test.shape[0]} transitions with two instances, {int(near.sum())} with f(d1) > 0.5; "
          f"MSE of ignoring d1 exactly: {((without_d1 - nxt) ** 2).mean():.4f}")
    cases = [
        ("x reads d0 (discovered), one-instance training", [("x", "x"), ("d0", "x")], one),
        ("x reads d0, d1 (tied_sources), one-instance training", [("x", "x"), ("d0", "x"), ("d1", "x")], one),
        ("x reads d0, d1, two-instance training (reference)", [("x", "x"), ("d0", "x"), ("d1", "x")], two),
    ]
    for name, edges, data in cases:
        start = time.perf_counter()
        model = fit(CausalGraph.from_edges(LAYOUT, edges + MOVES), data, args.steps, args.seed, args.lr)
        with torch.no_grad():
            pred = model(test.clone())["predicted_observation"][:, 0]
            fitted = model(data.clone())["predicted_observation"][:, 0]
        train_mse = float(((fitted - data["next", "observation"][:, 0]) ** 2).mean())
        mse = float(((pred - nxt) ** 2).mean())
        drop, true_drop = float((without_d1 - pred)[near].mean()), float((without_d1 - nxt)[near].mean())
        print(f"{name}: training MSE {train_mse:.5f}, test MSE {mse:.4f}; drop from d1 where f(d1) > 0.5: predicted {drop:.3f}, "
              f"true {true_drop:.3f} ({time.perf_counter() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
