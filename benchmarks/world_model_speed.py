"""World-model speed against a loop of one ``nn.GRU`` per target node (the authors' structure).

Both models share weights (the reference copies them), outputs are checked equal to 1e-5, then
median times (calls alternated, see ``timing.paired_median_times``) of (a) forward + backward on a batch of 256 transitions and (b) an imagined rollout of
700 candidates x 5 steps (forward only, argmax feedback) are printed with their ratio, and beside the
training ratio the ratio of the two implementations' matmul arithmetic (``matmul_flops``).

    python benchmarks/world_model_speed.py
"""
from __future__ import annotations

import argparse
import torch

import grader_envs
from timing import paired_median_times
from reference import LoopGRUWorldModel
from torchrl_grader import CausalGraph, CausalWorldModel




def onehot_obs(codes, k):
    return torch.nn.functional.one_hot(codes, k).float().flatten(-2)


def matmul_flops(layout, graph, hidden: int, batch: int) -> tuple[float, float]:
    """Matmul FLOPs of one forward + backward (batch ``batch``): (ours, reference).

    Per GRU step of a target (one parent read), ``U = batch * H * 3H`` multiply-adds: the reference
    (``nn.GRU``) spends 2 U forward (input and recurrent projections) and 4 U backward (input grad,
    ``W_ih`` grad, hidden grad, ``W_hh`` grad); ours 1 U forward (the input projection is a table
    row) and 2 U backward. Tables, encoders and decoders are counted too. Where the recursion
    dominates (dense graphs) the ratio tends to 2: that is the most any implementation of the same
    model in fp32 can gain over the loop once per-call overhead is gone.
    """
    h, m = hidden, layout.num_state
    adj = graph.adjacency
    steps = int(adj.sum()) - int(adj[torch.arange(m), torch.arange(m)].sum())  # parent reads
    unit = batch * h * 3 * h
    values = sum(nd.size for nd in layout.sources)
    out = sum(nd.size for nd in layout.state)
    dec = 3 * batch * h * out  # forward + weight grad + input grad
    enc = 2 * batch * values * h  # reference: one-hot Linear forward + weight grad
    tables = 3 * m * values * h * 3 * h  # ours: gate tables forward + 2 backward matmuls
    return 2.0 * (3 * steps * unit + tables + dec), 2.0 * (6 * steps * unit + enc + dec)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    print(f"torch {torch.__version__}, device {dev}, {torch.get_num_threads()} threads, hidden {args.hidden}")
    print(f"{'setup':34s} {'fwd+bwd 256 (ms)':>18s} {'ratio':>6s} {'arith.':>6s} {'rollout 700x5 (ms)':>19s} {'ratio':>6s}")
    for n, graph_name, mode in ((5, "chain", "true"), (5, "jungle", "true"), (5, "chain", "full"),
                                (10, "collider", "true"), (10, "jungle", "true"), (10, "chain", "full")):
        env = grader_envs.ChemistryEnv(num_objects=n, graph=graph_name)
        layout, c = env.node_layout, env.num_colors
        graph = env.true_graph.clone() if mode == "true" else CausalGraph.full(layout)
        fast = CausalWorldModel(layout, graph, hidden_size=args.hidden)
        ref = LoopGRUWorldModel(fast)
        fast.to(dev), ref.to(dev)
        g = torch.Generator().manual_seed(0)
        obs = onehot_obs(torch.randint(c, (256, n), generator=g), c).to(dev)
        act = torch.nn.functional.one_hot(torch.randint(n * c, (256,), generator=g), n * c).float().to(dev)
        labels = obs.view(256, n, c).argmax(-1)
        out_fast = fast.forward_params(obs, act)
        out_ref = ref(obs, act)
        err = max((out_fast[:, j, :c] - out_ref[j]).abs().max().item() for j in range(n))
        assert err < 1e-5, f"outputs differ by {err}"

        def train_fast():
            logits = fast.forward_params(obs, act)
            torch.nn.functional.cross_entropy(logits.transpose(1, 2), labels).backward()
            sync()

        def train_ref():
            logits = torch.stack(ref(obs, act), 1)
            torch.nn.functional.cross_entropy(logits.transpose(1, 2), labels).backward()
            sync()

        start = onehot_obs(torch.randint(c, (1, n), generator=g), c).expand(700, -1).to(dev)
        acts = torch.nn.functional.one_hot(torch.randint(n * c, (5, 700), generator=g), n * c).float().to(dev)

        @torch.no_grad()
        def roll_fast():
            x = start
            for t in range(5):
                x = fast.predict(x, acts[t])
            sync()

        @torch.no_grad()
        def roll_ref():
            x = start
            for t in range(5):
                x = torch.cat([torch.nn.functional.one_hot(l.argmax(-1), c).float() for l in ref(x, acts[t])], -1)
            sync()

        tf, tr = paired_median_times([train_fast, train_ref], args.repeats)
        rf, rr = paired_median_times([roll_fast, roll_ref], args.repeats)
        name = f"{n} objects, {graph_name} ({mode} graph, {graph.num_edges} edges)"
        ours_flops, ref_flops = matmul_flops(layout, graph, args.hidden, 256)
        print(f"{name:34s} {tf * 1e3:8.2f} vs {tr * 1e3:7.2f} {tr / tf:5.1f}x {ref_flops / ours_flops:5.1f}x "
              f"{rf * 1e3:9.2f} vs {rr * 1e3:7.2f} {rr / rf:5.1f}x")
    print("arith.: reference / our matmul FLOPs of forward + backward (see matmul_flops): the ratio a "
          "purely arithmetic-bound CPU run could reach.")


if __name__ == "__main__":
    main()
