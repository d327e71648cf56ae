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

Then a design that ``CausalWorldModel`` does not have, in plain PyTorch (:class:`InstanceSum`): one
GRU pass per instance from the same start state (``h_0 = E(x)``, input ``E(d_k)``, shared weights)
and the predicted changes summed, ``x' = x + sum_k D(h^k)``. It is fitted on the same one-instance
data with the absent instance encoded three ways:

* ``d1 = 0``: inside the support of the present ``d0`` (uniform on ``[0, 4]``), where ``f`` is 0;
* ``d1 = -3``: outside it (``f(-3)`` is 0 too);
* ``d1 = 0`` plus a presence input ``p_k`` (1 present, 0 absent) read with ``d_k``: as Crash's
  ``crash{k}`` node, whose *absent* value a present pedestrian never takes;
* left out of the sum (``x' = x + sum_k p_k D(h^k)``): the model is told which instances are absent.

A one-instance training set fixes ``D(h^0) + D(h^1)`` only: a per-instance change is identified up
to a constant that moves from one instance to the other, unless the absent input also occurs as
a present one (the first encoding). So the sum is expected to carry over only there.

Last, the library's answer, ``CausalWorldModel(instance_pool=...)`` (the layout gets presence
nodes ``p0``, ``p1``, tied, with ``absent=("p0", 1)``; ``x`` reads ``d0`` only, as discovery finds
it): one pass per present instance, pooled by ``"largest"`` (the pass that changes ``x`` most) or
``"mean"``. With ``--task max`` the data follow ``x' = x - max_k f(d_k)`` instead (a car brakes
once for whichever pedestrian is in its way: Crash's rule), where ``"largest"`` is the exact
pooling; on the default ``--task sum`` it is exact unless both bumps are active at once.
"""
from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from torch import nn

from torchrl_grader import CausalGraph, CausalWorldModel, CausalWorldModelLoss, Node, NodeLayout

LAYOUT = NodeLayout([Node("x", 1, "continuous"), Node("d0", 1, "continuous"), Node("d1", 1, "continuous")],
                    [Node("a", 1, "continuous")], tied=[("d0", "d1")])
MOVES = [("d0", "d0"), ("a", "d0"), ("d1", "d1"), ("a", "d1")]
# The same scene with presence nodes (0 present, 1 absent) for CausalWorldModel(instance_pool=...).
POOL_LAYOUT = NodeLayout(
    [Node("x", 1, "continuous"), Node("d0", 1, "continuous"), Node("d1", 1, "continuous"), Node("p0", 2), Node("p1", 2)],
    [Node("a", 1, "continuous")], tied=[("d0", "d1"), ("p0", "p1")], absent=("p0", 1))
POOL_EDGES = [("x", "x"), ("d0", "x"), ("p0", "p0"), ("p1", "p1")] + MOVES


def bump(d: torch.Tensor) -> torch.Tensor:
    return torch.exp(-4.0 * (d - 2.0) ** 2)


def transitions(n: int, second: bool, generator: torch.Generator, task: str = "sum") -> TensorDict:
    """``n`` transitions (``second``: both instances present); ``task`` ``"sum"``: ``x`` drops by
    ``f(d0) + f(d1)``, ``"max"``: by ``max(f(d0), f(d1))``."""
    if task not in ("sum", "max"):
        raise ValueError(f"task must be 'sum' or 'max', got {task!r}.")
    x = torch.randn(n, 1, generator=generator)
    d0 = 4.0 * torch.rand(n, 1, generator=generator)
    a = torch.rand(n, 1, generator=generator) - 0.5
    d1 = 4.0 * torch.rand(n, 1, generator=generator) if second else torch.zeros(n, 1)
    f1 = bump(d1) if second else torch.zeros(n, 1)
    nx = x - (bump(d0) + f1 if task == "sum" else torch.maximum(bump(d0), f1))
    nd1 = d1 + a if second else d1
    return TensorDict({"observation": torch.cat([x, d0, d1], -1), "action": a,
                       ("next", "observation"): torch.cat([nx, d0 + a, nd1], -1)}, [n])


def with_presence(data: TensorDict, second: bool) -> TensorDict:
    """``data`` in :data:`POOL_LAYOUT`: presence nodes appended (``p1`` absent unless ``second``)."""
    n = data.shape[0]
    p = torch.cat([torch.tensor([[1.0, 0.0]]).expand(n, 2),
                   torch.tensor([[1.0, 0.0] if second else [0.0, 1.0]]).expand(n, 2)], -1)
    return TensorDict({"observation": torch.cat([data["observation"], p], -1), "action": data["action"],
                       ("next", "observation"): torch.cat([data["next", "observation"], p], -1)}, [n])


def fit(graph: CausalGraph, data: TensorDict, steps: int, seed: int, lr: float,
        instance_pool: str | None = None) -> CausalWorldModel:
    torch.manual_seed(seed)
    model = CausalWorldModel(graph.layout, graph, hidden_size=32, instance_pool=instance_pool)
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


class InstanceSum(nn.Module):
    """``x' = x + sum_k D(GRUCell(E_d(in_k), E_x(x)))``: one pass per instance, shared weights."""

    def __init__(self, in_size: int, hidden: int = 32):
        super().__init__()
        self.enc_x, self.enc_d = nn.Linear(1, hidden), nn.Linear(in_size, hidden)
        self.cell, self.dec = nn.GRUCell(hidden, hidden), nn.Linear(hidden, 1)

    def forward(self, x: torch.Tensor, instances: list[torch.Tensor], present: list[torch.Tensor] | None = None) -> torch.Tensor:
        h0 = torch.tanh(self.enc_x(x))
        changes = [self.dec(self.cell(torch.tanh(self.enc_d(d)), h0)) for d in instances]
        if present is not None:  # absent instances contribute nothing
            changes = [c * p for c, p in zip(changes, present)]
        return x + sum(changes)


def instance_inputs(obs: torch.Tensor, absent: str) -> list[torch.Tensor]:
    """Per-instance inputs of :class:`InstanceSum`; a row's ``d1`` is absent where it is exactly 0."""
    d0, d1 = obs[:, 1:2], obs[:, 2:3]
    present1 = (d1 != 0).to(obs.dtype)
    if absent == "zero":
        return [d0, d1]
    if absent == "outside":
        return [d0, torch.where(present1.bool(), d1, torch.full_like(d1, -3.0))]
    if absent == "masked":
        return [d0, d1]
    return [torch.cat([d0, torch.ones_like(d0)], -1), torch.cat([d1, present1], -1)]  # "flag"


def instance_presence(obs: torch.Tensor, absent: str) -> list[torch.Tensor] | None:
    """Presence masks of the ``masked`` encoding (``None`` for the others)."""
    if absent != "masked":
        return None
    return [torch.ones_like(obs[:, 1:2]), (obs[:, 2:3] != 0).to(obs.dtype)]


def fit_instance_sum(data: TensorDict, absent: str, steps: int, seed: int, lr: float) -> InstanceSum:
    torch.manual_seed(seed)
    model = InstanceSum(2 if absent == "flag" else 1)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    obs, target = data["observation"], data["next", "observation"][:, :1]
    for _ in range(steps):
        idx = torch.randint(obs.shape[0], (256,), generator=g)
        pred = model(obs[idx, :1], instance_inputs(obs[idx], absent), instance_presence(obs[idx], absent))
        loss = ((pred - target[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=6000, help="gradient steps per model (default 6000)")
    p.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate (default 3e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", choices=("sum", "max"), default="sum",
                   help="x drops by the sum (default) or the max of the two bumps")
    p.add_argument("--only-pool", action="store_true", help="fit only the instance_pool models")
    args = p.parse_args()
    if args.steps < 1:
        p.error("--steps must be >= 1")
    if not args.lr > 0:
        p.error("--lr must be > 0")
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(args.seed)
    one, two, test = (transitions(4000, False, g, args.task), transitions(4000, True, g, args.task),
                      transitions(2000, True, g, args.task))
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
    for name, edges, data in ([] if args.only_pool else cases):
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
    for absent, what in ([] if args.only_pool else (
            ("zero", "absent d1 = 0 (inside d0's support)"), ("outside", "absent d1 = -3 (outside it)"),
            ("flag", "absent d1 = 0 with a presence input"), ("masked", "absent d1 left out of the sum"))):
        start = time.perf_counter()
        model = fit_instance_sum(one, absent, args.steps, args.seed, args.lr)
        with torch.no_grad():
            pred = model(obs[:, :1], instance_inputs(obs, absent), instance_presence(obs, absent))[:, 0]
            o1 = one["observation"]
            fitted = model(o1[:, :1], instance_inputs(o1, absent), instance_presence(o1, absent))[:, 0]
        train_mse = float(((fitted - one["next", "observation"][:, 0]) ** 2).mean())
        mse = float(((pred - nxt) ** 2).mean())
        drop = float((without_d1 - pred)[near].mean())
        print(f"InstanceSum (plain PyTorch), {what}, one-instance training: training MSE {train_mse:.5f}, "
              f"test MSE {mse:.4f}; drop from d1 where f(d1) > 0.5: predicted {drop:.3f}, true {true_drop:.3f} "
              f"({time.perf_counter() - start:.0f} s)", flush=True)
    one_p, test_p = with_presence(one, False), with_presence(test, True)
    for pool in ("largest", "mean"):
        start = time.perf_counter()
        model = fit(CausalGraph.from_edges(POOL_LAYOUT, POOL_EDGES), one_p, args.steps, args.seed, args.lr,
                    instance_pool=pool)
        with torch.no_grad():
            pred = model(test_p.clone())["predicted_observation"][:, 0]
            fitted = model(one_p.clone())["predicted_observation"][:, 0]
        train_mse = float(((fitted - one_p["next", "observation"][:, 0]) ** 2).mean())
        mse = float(((pred - nxt) ** 2).mean())
        drop = float((without_d1 - pred)[near].mean())
        print(f"CausalWorldModel(instance_pool={pool!r}), x reads d0, one-instance training: training MSE "
              f"{train_mse:.5f}, test MSE {mse:.4f}; drop from d1 where f(d1) > 0.5: predicted {drop:.3f}, "
              f"true {true_drop if not args.only_pool else float((without_d1 - nxt)[near].mean()):.3f} "
              f"({time.perf_counter() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
