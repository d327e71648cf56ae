"""Straightforward reference implementations that the fast code is checked and timed against.

* :class:`LoopGRUWorldModel`: the per-node world model the way the authors wrote it: a Python loop over
  target nodes, one ``nn.GRU`` per target, encoders applied to one-hot inputs. It copies its weights
  from a :class:`~torchrl_grader.CausalWorldModel`, so both must give the same outputs.
* :func:`pairwise_chi2_pvalues`: one ``scipy.stats.chi2_contingency`` call per (source, target) pair on
  the table of observed values (empty rows and columns dropped, as a pandas crosstab would).
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.stats import chi2_contingency
from torch import nn

from torchrl_grader import CausalWorldModel, NodeLayout


class LoopGRUWorldModel(nn.Module):
    def __init__(self, fast: CausalWorldModel):
        super().__init__()
        layout = fast.layout
        if not layout.all_categorical or layout.tied:
            raise ValueError("the reference model covers categorical layouts without tied nodes only")
        self.layout, self.graph, h = layout, fast.graph, fast.hidden_size
        self.encoders = nn.ModuleList()
        for i, nd in enumerate(layout.sources):
            lin = nn.Linear(nd.size, h)
            off = int(fast._value_offset[i])
            emb = fast.cat_embedding[off:off + nd.size].detach()  # [K, H]
            with torch.no_grad():
                lin.weight.copy_(emb.T)
                lin.bias.zero_()
            self.encoders.append(lin)
        self.grus, self.decoders = nn.ModuleList(), nn.ModuleList()
        for j, nd in enumerate(layout.state):
            gru = nn.GRU(h, h, batch_first=True)
            dec = nn.Linear(h, nd.size)
            with torch.no_grad():
                gru.weight_ih_l0.copy_(fast.weight_ih[j])
                gru.weight_hh_l0.copy_(fast.weight_hh[j])
                gru.bias_ih_l0.copy_(fast.bias_ih[j])
                gru.bias_hh_l0.copy_(fast.bias_hh[j])
                dec.weight.copy_(fast.dec_weight[j, : nd.size])
                dec.bias.copy_(fast.dec_bias[j, : nd.size])
            self.grus.append(gru)
            self.decoders.append(dec)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> list[torch.Tensor]:
        """Per-target logits (a list of ``[B, K_j]``)."""
        flat = torch.cat([observation, action], -1)
        blocks, start = [], 0
        for nd in self.layout.sources:
            blocks.append(flat[:, start:start + nd.size])
            start += nd.size
        embs = [torch.tanh(enc(x)) for enc, x in zip(self.encoders, blocks)]
        adj = self.graph.adjacency
        out = []
        for j in range(self.layout.num_state):
            parents = [i for i in torch.nonzero(adj[:, j]).flatten().tolist() if i != j]
            h0 = embs[j] if adj[j, j] else torch.zeros_like(embs[j])
            if parents:
                seq = torch.stack([embs[i] for i in parents], 1)
                _, hn = self.grus[j](seq, h0[None].contiguous())
                h = hn[0]
            else:
                h = h0
            out.append(self.decoders[j](h))
        return out


def pairwise_chi2_pvalues(observation: np.ndarray, action: np.ndarray, next_observation: np.ndarray,
                          layout: NodeLayout) -> np.ndarray:
    """Marginal chi-square p-values ``[M + N, M]``, one scipy call per pair (1.0 if a table is degenerate)."""

    def codes(x, nodes):
        out, start = [], 0
        for nd in nodes:
            out.append(x[:, start:start + nd.size].argmax(1))
            start += nd.size
        return out

    src = codes(observation, layout.state) + codes(action, layout.action)
    tgt = codes(next_observation, layout.state)
    p = np.ones((len(src), len(tgt)))
    for i, xs in enumerate(src):
        for j, ys in enumerate(tgt):
            table = np.zeros((layout.sources[i].size, layout.state[j].size))
            np.add.at(table, (xs, ys), 1)
            table = table[table.sum(1) > 0][:, table.sum(0) > 0]
            if min(table.shape) < 2:
                continue
            p[i, j] = chi2_contingency(table).pvalue
    return p
