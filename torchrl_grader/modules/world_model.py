"""The causal world model: one GRU per state node, fed only with that node's parents.

For target node ``j`` (paper, Eq. 6 and Appendix C.2)::

    h_0 = E_j(s_j^t)                       (own embedding; zeros if s_j^t is not a parent of s_j^{t+1})
    h_l = GRU_j(E_{p_l}(x_{p_l}^t), h_{l-1})   for the other parents p_1 < p_2 < ... of j
    s_j^{t+1} ~ D_j(h_L)                   (logits, or Gaussian mean / log-std)

``E_p`` is one encoder per source node (shared by every target), ``GRU_j`` and ``D_j`` are one per
target. A source that is not a parent of ``j`` never enters ``j``'s recursion, so it cannot change
``j``'s prediction.

Why it is fast on a CPU (see ``REFERENCE.md``: batching alone loses to a loop of ``nn.GRU`` because
gate arithmetic on small tensors dominates):

* all targets are computed together in ``[M, B, ...]`` tensors with ``bmm``; the only Python loop is
  over the parent steps ``l``, as many as the largest real parent count, not over nodes;
* a categorical source has ``K`` possible embeddings, so the input-gate term
  ``W_ih^j E_p(v) + b_ih^j`` of every (target, parent step, value) is a small table computed once per
  call and *gathered* per sample: no encoder and no input matmul on the batch;
* without gradients (planning), a target whose own value and parents are categorical with few joint
  values (own 5 x action 25 = 125 in 5-object Chemistry) is a pure table lookup: the table of its
  prediction for every input combination is built once per parameter update and reused by every
  imagined step.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from ..graph import CausalGraph, NodeLayout

__all__ = ["CausalWorldModel"]

_LOG_STD_MIN, _LOG_STD_MAX = -7.0, 2.0


class CausalWorldModel(TensorDictModuleBase):
    """Per-node GRU world model masked by a shared :class:`~torchrl_grader.CausalGraph`.

    Args:
        layout (NodeLayout): state and action nodes.
        graph (CausalGraph): the graph whose parents each target may read. The model keeps a
            reference, so in-place updates of the graph (e.g. by
            :class:`~torchrl_grader.CausalDiscoveryHook`) take effect at the next call.

    Keyword Args:
        hidden_size (int): embedding and GRU width. Default 64.
        in_keys (sequence of NestedKey): flat observation and action. Default
            ``["observation", "action"]``.
        out_keys (sequence of NestedKey): predicted next observation in the flat layout (one-hot
            argmax for categorical nodes, the mean for continuous nodes) and the raw prediction
            parameters (per node: ``K`` logits, or ``d`` means followed by ``d`` log-stds).
            Default ``["predicted_observation", "predicted_params"]``.
        lookup_limit (int): without gradients (planning, evaluation), a target whose inputs are all
            categorical with at most this many joint values is predicted by a table lookup, exactly
            equal to the recursion (see :meth:`_lookup_tables`). 0 disables. Default 16384.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalGraph, CausalWorldModel, Node, NodeLayout
        >>> layout = NodeLayout([Node("a", 3), Node("b", 3)], [Node("u", 4)])
        >>> model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=16)
        >>> td = TensorDict({"observation": torch.eye(3)[[0, 1]].flatten().expand(8, 6),
        ...                  "action": torch.eye(4)[2].expand(8, 4)}, [8])
        >>> model(td)["predicted_observation"].shape
        torch.Size([8, 6])
    """

    def __init__(
        self,
        layout: NodeLayout,
        graph: CausalGraph,
        *,
        hidden_size: int = 64,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_keys: Sequence[NestedKey] = ("predicted_observation", "predicted_params"),
        lookup_limit: int = 16384,
    ):
        super().__init__()
        if graph.layout != layout:
            raise ValueError("The graph's layout differs from the world model's layout.")
        if hidden_size < 1:
            raise ValueError(f"hidden_size must be positive, got {hidden_size}.")
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)
        if len(self.in_keys) != 2 or len(self.out_keys) != 2:
            raise ValueError("CausalWorldModel takes 2 in_keys (observation, action) and 2 out_keys.")
        self.layout = layout
        self.graph = graph
        self.hidden_size = h = hidden_size
        m, s = layout.num_state, len(layout.sources)
        self._m, self._s = m, s

        sources = layout.sources
        self._src_cat = [i for i, nd in enumerate(sources) if nd.is_categorical]
        self._src_cont = [i for i, nd in enumerate(sources) if not nd.is_categorical]
        self._dc = max([sources[i].size for i in self._src_cont], default=1)
        # Every value of every categorical source gets one row of a global value table.
        offsets, v = torch.zeros(s, dtype=torch.long), 0
        for i in self._src_cat:
            offsets[i] = v
            v += sources[i].size
        self._num_values = v

        bound = 1.0 / math.sqrt(h)

        def uniform(*shape):
            return nn.Parameter(torch.empty(*shape).uniform_(-bound, bound))

        # Encoders: a categorical source's encoder is an embedding table (a Linear layer on a one-hot
        # input, one row per value); a continuous source's is Linear(d, H). Both followed by tanh.
        self.cat_embedding = nn.Parameter(torch.randn(max(v, 1), h) * 0.5)
        self.cont_weight = uniform(len(self._src_cont), h, self._dc)
        self.cont_bias = uniform(len(self._src_cont), h)
        # One GRU per target (PyTorch's gate order: reset, update, new).
        self.weight_ih = uniform(m, 3 * h, h)
        self.weight_hh = uniform(m, 3 * h, h)
        self.bias_ih = uniform(m, 3 * h)
        self.bias_hh = uniform(m, 3 * h)
        # One decoder per target.
        self._out_sizes = [nd.size if nd.is_categorical else 2 * nd.size for nd in layout.state]
        self._o = max(self._out_sizes)
        self.dec_weight = uniform(m, self._o, h)
        self.dec_bias = uniform(m, self._o)

        # Static index bookkeeping.
        self.register_buffer("_value_offset", offsets, persistent=False)
        pos = torch.zeros(s, dtype=torch.long)
        pos[self._src_cont] = torch.arange(len(self._src_cont))
        self.register_buffer("_cont_pos", pos, persistent=False)
        is_cat = torch.zeros(s, dtype=torch.bool)
        is_cat[self._src_cat] = True
        self.register_buffer("_src_is_cat", is_cat, persistent=False)
        out_valid = torch.zeros(m, self._o, dtype=torch.bool)
        for j, o in enumerate(self._out_sizes):
            out_valid[j, :o] = True
        self.register_buffer("_out_valid", out_valid, persistent=False)
        self._structure_cache: tuple | None = None
        self._table_cache: tuple | None = None
        self.lookup_limit = lookup_limit
        # Runs of consecutive nodes of the same kind and size: one reshape + argmax per run.
        self._obs_runs = _runs(layout.state)
        self._act_runs = _runs(layout.action)

    # ------------------------------------------------------------------------------------------
    def _structure(self):
        """Plans derived from the current graph, cached per graph version.

        * ``lookup``: targets whose inputs are all categorical with at most ``lookup_limit`` joint
          values (own value x parents' values); without gradients their whole prediction is a table
          row, see :meth:`_lookup_tables`.
        * ``recursive`` (all targets, used with gradients) and ``rest`` (the non-lookup ones):
          recursion plans. Targets are processed in decreasing order of parent count, so at parent
          step ``l`` the targets still running are a prefix ``[:active[l]]`` of that order: each step
          computes only the targets that have an ``l``-th parent and the total work is the number of
          edges, not ``M`` times the longest parent list.
        """
        key = (id(self.graph), self.graph.version, self.weight_ih.device, self.lookup_limit)
        if self._structure_cache is not None and self._structure_cache[0] == key:
            return self._structure_cache[1]
        adj = self.graph.adjacency
        m = self._m
        diag = torch.arange(m)
        own = adj[diag, diag].clone()
        others = adj.clone()
        others[diag, diag] = False
        sizes = torch.tensor([nd.size for nd in self.layout.sources])
        lookup = []
        for j in range(m):
            srcs = ([j] if own[j] else []) + torch.nonzero(others[:, j]).flatten().tolist()
            combos = int(torch.prod(sizes[srcs])) if srcs else 1
            if bool(self._src_is_cat[srcs].all()) and combos <= self.lookup_limit:
                lookup.append(j)
        device = self.weight_ih.device
        out = {
            "recursive": self._plan(list(range(m)), own, others, device),
            "rest": self._plan([j for j in range(m) if j not in lookup], own, others, device),
            "lookup": lookup,
            "own": own,
            "others": others,
        }
        self._structure_cache = (key, out)
        return out

    def _plan(self, targets: list[int], own, others, device):
        if not targets:
            return None
        t = torch.tensor(targets, dtype=torch.long)
        counts = others[:, t].sum(0)
        perm = torch.sort(counts, descending=True, stable=True).indices
        order = t[perm]
        counts = counts[perm]
        parents = [torch.nonzero(others[:, j]).flatten() for j in order.tolist()]
        steps = []
        for step in range(int(counts.max()) if len(counts) else 0):
            active = int((counts > step).sum())
            src = torch.stack([parents[r][step] for r in range(active)])
            steps.append((active, src.to(device), bool(self._src_is_cat[src].all()), bool((~self._src_is_cat[src]).all())))
        return order.to(device), own[order].to(device), steps

    def _lookup_tables(self, structure):
        """Prediction table of every lookup target over all its input values (no gradients).

        Rebuilt when the graph or any parameter changes (parameters' in-place version counters), so
        within a planning call and across the calls between two optimiser steps it is built once.
        Returns the stacked rows ``[sum C_j, O]``, the row offset of each target and the mixed-radix
        strides ``[S, n_lookup]`` that turn a sample's source codes into its row.
        """
        lookup = structure["lookup"]
        key = (self.graph.version, id(self.graph), self.weight_ih.device, tuple(p._version for p in self.parameters()), tuple(lookup))
        if self._table_cache is not None and self._table_cache[0] == key:
            return self._table_cache[1]
        own, others = structure["own"], structure["others"]
        emb = torch.tanh(self.cat_embedding)
        sizes = [nd.size for nd in self.layout.sources]
        offsets = self._value_offset
        tables, row_offsets = [], []
        strides = torch.zeros(len(sizes), len(lookup), dtype=torch.long)
        total = 0
        for col, j in enumerate(lookup):
            srcs = ([j] if own[j] else []) + torch.nonzero(others[:, j]).flatten().tolist()
            if own[j]:
                h = emb[offsets[j]:offsets[j] + sizes[j]]  # [K_own, H]
                parents = srcs[1:]
            else:
                h = emb.new_zeros(1, self.hidden_size)
                parents = srcs
            for p in parents:
                values = emb[offsets[p]:offsets[p] + sizes[p]]  # [K_p, H]
                gi = values @ self.weight_ih[j].T + self.bias_ih[j]
                gh = h @ self.weight_hh[j].T + self.bias_hh[j]
                h = _gru_cell(gi[None], gh[:, None], h[:, None]).reshape(-1, self.hidden_size)
            tables.append(h @ self.dec_weight[j].T + self.dec_bias[j])
            stride = 1
            for p in reversed(srcs):  # the last parent is the least significant digit
                strides[p, col] = stride
                stride *= sizes[p]
            row_offsets.append(total)
            total += tables[-1].shape[0]
        device = self.weight_ih.device
        out = (torch.cat(tables, 0), torch.tensor(row_offsets, device=device), strides.to(device))
        self._table_cache = (key, out)
        return out

    def _source_values(self, observation: torch.Tensor, action: torch.Tensor):
        """Global value-table rows ``[B, S]`` of categorical sources (0 for continuous ones) and the
        continuous values ``[B, S_cont, d]``."""
        b = observation.shape[0]
        rows, conts = [], []
        for flat, runs in ((observation, self._obs_runs), (action, self._act_runs)):
            for start, count, size, categorical in runs:
                block = flat[:, start:start + count * size].reshape(b, count, size)
                if categorical:
                    rows.append(block.argmax(-1))
                else:
                    rows.append(torch.zeros(b, count, dtype=torch.long, device=flat.device))
                    conts.append(nn.functional.pad(block, (0, self._dc - size)))
        rows = torch.cat(rows, -1) + self._value_offset
        conts = torch.cat(conts, -2) if conts else None
        return rows, conts

    def forward_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Prediction parameters ``[*batch, M, O]`` (logits or mean/log-std, padded to ``O``)."""
        batch_shape = observation.shape[:-1]
        observation = observation.reshape(-1, observation.shape[-1])
        action = action.reshape(-1, action.shape[-1]).to(observation.dtype)
        b, m = observation.shape[0], self._m
        structure = self._structure()
        rows, conts = self._source_values(observation, action)  # rows [B, S]
        use_lookup = not torch.is_grad_enabled() and bool(structure["lookup"])
        plan = structure["rest"] if use_lookup else structure["recursive"]
        out = observation.new_empty(b, m, self._o)
        if use_lookup:
            table, row_offsets, strides = self._lookup_tables(structure)
            codes = rows - self._value_offset
            idx = (codes[:, :, None] * strides[None]).sum(1) + row_offsets  # [B, n_lookup]
            out[:, structure["lookup"]] = table[idx]
        if plan is not None:
            order, own, steps = plan
            out[:, order] = self._recurse(observation, rows, conts, order, own, steps).transpose(0, 1)
        return out.reshape(*batch_shape, m, self._o)

    def _recurse(self, observation, rows, conts, order, own, steps):
        """Batched GRU recursion of the targets ``order``; returns ``[len(order), B, O]``."""
        b, k, h, nv = observation.shape[0], len(order), self.hidden_size, self._num_values
        emb = torch.tanh(self.cat_embedding)  # [V, H]
        cont_emb = (
            torch.tanh(torch.einsum("bsd,shd->bsh", conts, self.cont_weight) + self.cont_bias)
            if conts is not None else None
        )
        w_ih, b_ih = self.weight_ih[order], self.bias_ih[order]
        w_hh, b_hh = self.weight_hh[order], self.bias_hh[order]
        tgt_cat = self._src_is_cat[order]
        h0 = emb[rows[:, order].T] if nv else observation.new_zeros(k, b, h)  # [k, B, H]
        if cont_emb is not None and (~tgt_cat).any():
            h0 = torch.where(tgt_cat[:, None, None], h0, cont_emb[:, self._cont_pos[order]].transpose(0, 1))
        hcur = h0 * own[:, None, None].to(h0.dtype)
        gi_table = None
        if steps and not all(all_cont for _, _, _, all_cont in steps):
            # Input-gate term of every (target, categorical value): [k, V, 3H], gathered per sample.
            gi_table = torch.baddbmm(b_ih[:, None, :], emb.expand(k, -1, -1), w_ih.transpose(1, 2)).reshape(k * max(nv, 1), 3 * h)
        finished = []
        for active, src, all_cat, all_cont in steps:
            if active < hcur.shape[0]:
                finished.append(hcur[active:])
                hcur = hcur[:active]
            gh = torch.baddbmm(b_hh[:active, None, :], hcur, w_hh[:active].transpose(1, 2))
            gi = None
            if not all_cont:
                idx = rows[:, src].T + torch.arange(active, device=rows.device)[:, None] * nv  # [active, B]
                gi = gi_table[idx]
            if not all_cat:
                x = cont_emb[:, self._cont_pos[src]].transpose(0, 1)  # [active, B, H]
                gi_c = torch.baddbmm(b_ih[:active, None, :], x, w_ih[:active].transpose(1, 2))
                gi = gi_c if gi is None else torch.where(self._src_is_cat[src][:, None, None], gi, gi_c)
            hcur = _gru_cell(gi, gh, hcur)
        finished.append(hcur)
        hs = torch.cat(finished[::-1], 0) if len(finished) > 1 else hcur  # plan order
        return torch.baddbmm(self.dec_bias[order][:, None, :], hs, self.dec_weight[order].transpose(1, 2))

    # ------------------------------------------------------------------------------------------
    def params_to_observation(self, params: torch.Tensor) -> torch.Tensor:
        """Flat next observation from prediction parameters: one-hot argmax / Gaussian mean."""
        blocks, j = [], 0
        for _, count, size, categorical in self._obs_runs:
            p = params[..., j:j + count, :size]
            j += count
            if categorical:
                blocks.append(nn.functional.one_hot(p.argmax(-1), size).to(params.dtype).flatten(-2))
            else:
                blocks.append(p.flatten(-2))
        return torch.cat(blocks, -1) if len(blocks) > 1 else blocks[0]

    def predict(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted flat next observation."""
        return self.params_to_observation(self.forward_params(observation, action))

    def forward(self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None, **kwargs):
        obs = tensordict.get(self.in_keys[0])
        act = tensordict.get(self.in_keys[1])
        self.layout.check_widths(obs, act)
        params = self.forward_params(obs, act)
        if tensordict_out is None:
            tensordict_out = tensordict
        tensordict_out.set(self.out_keys[0], self.params_to_observation(params))
        tensordict_out.set(self.out_keys[1], params)
        return tensordict_out


def _runs(nodes) -> list[tuple[int, int, int, bool]]:
    """``(start, count, size, categorical)`` runs of consecutive same-kind, same-size nodes."""
    runs, start = [], 0
    for nd in nodes:
        if runs and runs[-1][2] == nd.size and runs[-1][3] == nd.is_categorical:
            s0, c, sz, cat = runs[-1]
            runs[-1] = (s0, c + 1, sz, cat)
        else:
            runs.append((start, 1, nd.size, nd.is_categorical))
        start += nd.size
    return runs


def _gru_cell(gi: torch.Tensor, gh: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """PyTorch's GRU update from precomputed input and recurrent terms (gate order r, z, n)."""
    hs = h.shape[-1]
    rz = torch.sigmoid(gi[..., : 2 * hs] + gh[..., : 2 * hs])
    r, z = rz[..., :hs], rz[..., hs:]
    n = torch.tanh(gi[..., 2 * hs:] + r * gh[..., 2 * hs:])
    return n + z * (h - n)
