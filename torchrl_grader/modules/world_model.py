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
  imagined step;
* the recursion itself is one ``torch.autograd.Function`` with a hand-written backward (GRU
  backpropagation through time on contiguous per-step tensors), checked against autograd through
  ``nn.GRU`` in the tests;
* without gradients, a batch is reduced to its distinct input rows before the recursion (planning
  batches repeat: every candidate starts from the same state).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import NestedKey
from torch import nn

from ..graph import CausalGraph, NodeLayout
from .base import LOG_STD_MAX as _LOG_STD_MAX
from .base import LOG_STD_MIN as _LOG_STD_MIN
from .base import NodeWorldModelBase

__all__ = ["CausalWorldModel"]


class CausalWorldModel(NodeWorldModelBase):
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
        dedup_min (int): without gradients, a batch of at least this many all-categorical inputs
            is reduced to its distinct rows before the recursion (when at most 3/4 of the rows are
            distinct) and the predictions are gathered back: planning batches repeat themselves a
            lot. 0 disables. Default 64.
        instance_pool (str, optional): how an *untied* target that reads objects of the layout's
            tied groups combines them (composition, e.g. Crash-C's ego braking for either of two
            pedestrians after training with one). Needs a layout with an ``absent`` marker
            (:class:`~torchrl_grader.NodeLayout`) and tied groups of equal length (one member per
            object). Such a target reads a tied group in *every* object if its graph parents
            include any member of it, and is computed once per object ``k`` with the same weights
            (pass ``k`` reads object ``k``'s members in the roles of object 0's, its other parents
            as they are); absent objects are left out and the passes are pooled:

            * ``"largest"``: the present object whose pass predicts the largest change of the
              target (continuous: squared distance of the predicted mean from the current value,
              in units of the normalization scale when set), i.e. the object that matters most
              decides (a car brakes when *any* pedestrian is in its way);
            * ``"mean"``: the mean of the present objects' prediction parameters.

            Categorical targets take the mean of the logits under both rules. With one present
            object every rule is that object's pass, so training data with one object fix the
            model completely (no share of the prediction is left to an object never seen); with
            none present, object 0's pass. ``None`` (default): no pooling, every instance a
            separate parent.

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

        One object in the data, two at test (``instance_pool``): ``x`` reads ``d0`` in the graph,
        and the pooled model reads both objects alike, leaving absent ones out.

        >>> two = NodeLayout([Node("x", 1, "continuous"), Node("d0", 1, "continuous"), Node("d1", 1, "continuous"),
        ...                   Node("p0", 2), Node("p1", 2)], [Node("u", 1, "continuous")],
        ...                  tied=[("d0", "d1"), ("p0", "p1")], absent=("p0", 1))
        >>> g = CausalGraph.from_edges(two, [("x", "x"), ("d0", "x"), ("d0", "d0"), ("d1", "d1"), ("p0", "p0"), ("p1", "p1")])
        >>> pooled = CausalWorldModel(two, g, hidden_size=8, instance_pool="largest")
        >>> obs = torch.tensor([[0.0, 1.0, 2.0, 1, 0, 1, 0], [0.0, 2.0, 1.0, 1, 0, 1, 0]])  # objects swapped
        >>> out = pooled.forward_params(obs, torch.zeros(2, 1))
        >>> bool(torch.allclose(out[0, 0], out[1, 0]))
        True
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
        dedup_min: int = 64,
        instance_pool: str | None = None,
    ):
        super().__init__(layout, in_keys=in_keys, out_keys=out_keys)
        if graph.layout != layout:
            raise ValueError("The graph's layout differs from the world model's layout.")
        if hidden_size < 1:
            raise ValueError(f"hidden_size must be positive, got {hidden_size}.")
        self.graph = graph
        self.hidden_size = h = hidden_size
        m, s = layout.num_state, len(layout.sources)
        self._m, self._s = m, s

        sources = layout.sources
        self._src_cat = [i for i, nd in enumerate(sources) if nd.is_categorical]
        self._src_cont = [i for i, nd in enumerate(sources) if not nd.is_categorical]
        self._dc = max([sources[i].size for i in self._src_cont], default=1)
        # Tied sources (instances of one node type, ``layout.tied``) share their parameters: every
        # source maps to its canonical (first) instance, every target to a parameter slot.
        canon = layout.canonical_index()
        self._canon = canon
        # Instance number of every source within its tied group (None if untied).
        self._instance: list[int | None] = [None] * s
        for group in layout.tied:
            for k, name in enumerate(group):
                self._instance[layout.source_names.index(name)] = k
        # Every value of every categorical source gets one row of a global value table.
        offsets, v = torch.zeros(s, dtype=torch.long), 0
        for i in self._src_cat:
            if canon[i] != i:
                offsets[i] = offsets[canon[i]]
                continue
            offsets[i] = v
            v += sources[i].size
        self._num_values = v
        slots = sorted({canon[j] for j in range(m)})
        param_of = torch.tensor([slots.index(canon[j]) for j in range(m)], dtype=torch.long)
        n_cont = len({canon[i] for i in self._src_cont})

        bound = 1.0 / math.sqrt(h)

        def uniform(*shape):
            return nn.Parameter(torch.empty(*shape).uniform_(-bound, bound))

        # Encoders: a categorical source's encoder is an embedding table (a Linear layer on a one-hot
        # input, one row per value); a continuous source's is Linear(d, H). Both followed by tanh.
        self.cat_embedding = nn.Parameter(torch.randn(max(v, 1), h) * 0.5)
        self.cont_weight = uniform(n_cont, h, self._dc)
        self.cont_bias = uniform(n_cont, h)
        # One GRU per target (per tied group of targets; PyTorch's gate order: reset, update, new).
        t = len(slots)
        self.weight_ih = uniform(t, 3 * h, h)
        self.weight_hh = uniform(t, 3 * h, h)
        self.bias_ih = uniform(t, 3 * h)
        self.bias_hh = uniform(t, 3 * h)
        # One decoder per target.
        self.dec_weight = uniform(t, self._o, h)
        self.dec_bias = uniform(t, self._o)

        # Static index bookkeeping.
        self.register_buffer("_value_offset", offsets, persistent=False)
        pos = torch.zeros(s, dtype=torch.long)
        cont_slots = sorted({canon[i] for i in self._src_cont})
        for i in self._src_cont:
            pos[i] = cont_slots.index(canon[i])
        self.register_buffer("_cont_pos", pos, persistent=False)  # parameter slot of a continuous source
        row = torch.zeros(s, dtype=torch.long)
        row[self._src_cont] = torch.arange(len(self._src_cont))
        self.register_buffer("_cont_row", row, persistent=False)  # its column in ``conts`` / ``cont_emb``
        self.register_buffer("_cont_slot", pos[self._src_cont].clone(), persistent=False)
        self.register_buffer("_param_of", param_of, persistent=False)
        is_cat = torch.zeros(s, dtype=torch.bool)
        is_cat[self._src_cat] = True
        self.register_buffer("_src_is_cat", is_cat, persistent=False)
        # Additive mask of the padded logit columns (-inf past a node's size) and the flat-observation
        # start of every state node: the no-gradient ``predict`` works on value codes.
        self.register_buffer(
            "_out_pad", torch.zeros(m, self._o).masked_fill(~self._out_valid, float("-inf")), persistent=False
        )
        starts = torch.tensor([0] + [nd.size for nd in layout.state[:-1]], dtype=torch.long).cumsum(0)
        self.register_buffer("_obs_start", starts[None, :], persistent=False)
        # Continuous-node normalization: NodeWorldModelBase (set_normalization, its buffers).
        self._structure_cache: tuple | None = None
        self._table_cache: tuple | None = None
        self._weights_cache: dict = {}
        self.lookup_limit = lookup_limit
        if dedup_min < 0:
            raise ValueError(f"dedup_min must be >= 0, got {dedup_min}.")
        self.dedup_min = dedup_min
        self._setup_instance_pool(instance_pool)
        # Mixed-radix strides that turn a row of categorical source codes into one int64 key
        # (``None`` when the joint value count does not fit, then rows are compared whole).
        sizes = [nd.size for nd in sources]
        if not self._src_cont and math.prod(sizes) < 2**62:
            strides = [math.prod(sizes[i + 1:]) for i in range(s)]
            self.register_buffer("_joint_strides", torch.tensor(strides, dtype=torch.long), persistent=False)
        else:
            self._joint_strides = None
        # A categorical block is one-hot, so one matmul with these "value index" matrices turns the
        # flat observation and action into every categorical source's global value-table row
        # (much cheaper than one argmax per block on a CPU).
        for name, nodes, first in (("_row_index_obs", layout.state, 0), ("_row_index_act", layout.action, m)):
            w = torch.zeros(sum(nd.size for nd in nodes), s)
            start = 0
            for i, nd in enumerate(nodes, start=first):
                if nd.is_categorical:
                    w[start:start + nd.size, i] = torch.arange(nd.size) + float(offsets[i])
                start += nd.size
            self.register_buffer(name, w, persistent=False)

    # ------------------------------------------------------------------------------------------
    INSTANCE_POOLS = ("largest", "mean")

    def _setup_instance_pool(self, instance_pool):
        """Index bookkeeping of ``instance_pool`` (see the class docstring)."""
        if instance_pool is not None and instance_pool not in self.INSTANCE_POOLS:
            raise ValueError(f"instance_pool={instance_pool!r} is not one of {self.INSTANCE_POOLS} (or None).")
        self.instance_pool = instance_pool
        if instance_pool is None:
            return
        layout = self.layout
        presence = layout.presence_nodes()
        if presence is None:
            raise ValueError("instance_pool needs a layout that declares which objects are absent: "
                             "NodeLayout(..., tied=..., absent=(node, value)).")
        group, absent_value = presence
        n = len(group)
        lengths = sorted({len(g) for g in layout.tied})
        if lengths != [n]:
            raise ValueError(f"instance_pool needs tied groups of one length (one member per object); "
                             f"the layout's have lengths {lengths}.")
        names = layout.source_names
        self._groups = [[names.index(x) for x in g] for g in layout.tied]  # [group][object] -> source
        in_group = {i for g in self._groups for i in g}
        self._untied_targets = [j for j in range(self._m) if j not in in_group]
        # Pass k reads object k's members in object 0's places: a permutation of the sources (and
        # of the continuous sources' columns of ``conts``) that swaps object 0 and object k.
        perms, cont_perms = [], []
        for k in range(1, n):
            perm = list(range(self._s))
            for g in self._groups:
                perm[g[0]], perm[g[k]] = g[k], g[0]
            perms.append(perm)
            cont_perms.append([int(self._cont_row[perm[i]]) for i in self._src_cont])
        self.register_buffer("_pool_perm", torch.tensor(perms, dtype=torch.long).reshape(n - 1, self._s),
                             persistent=False)
        self.register_buffer("_pool_cont_perm",
                             torch.tensor(cont_perms, dtype=torch.long).reshape(n - 1, len(self._src_cont)),
                             persistent=False)
        presence_src = torch.tensor([names.index(x) for x in group], dtype=torch.long)
        self.register_buffer("_presence_src", presence_src, persistent=False)
        # value-table row of "absent" for every object's marker
        self.register_buffer("_absent_row", self._value_offset[presence_src] + absent_value, persistent=False)

    def _pooled_adjacency(self, adj: torch.Tensor):
        """The adjacency the recursion reads with ``instance_pool``, and the pooled targets: an
        untied target that reads any member of a tied group reads that group's object-0 member
        (in every pass, the member of the pass's object) and no other member."""
        adj = adj.clone()
        pooled = []
        for j in self._untied_targets:
            reads = [bool(adj[g, j].any()) for g in self._groups]
            if not any(reads):
                continue
            pooled.append(j)
            for g, r in zip(self._groups, reads):
                adj[g, j] = False
                adj[g[0], j] = r
        return adj, pooled

    def _pool_instances(self, out, observation, raw_observation, rows, conts, structure):
        """``out`` ``[B, M, O]`` (data units) with the pooled targets' columns replaced by the
        pooled per-object passes (see ``instance_pool``)."""
        pl = structure["pooled"]
        order, own, steps, _, gather = pl["plan"]
        passes = [out.index_select(1, order)]  # object 0's pass: the ordinary recursion
        for k in range(self._pool_perm.shape[0]):
            rows_k = rows.index_select(1, self._pool_perm[k])
            conts_k = conts.index_select(1, self._pool_cont_perm[k]) if conts is not None else None
            res = self._recurse(observation, rows_k, conts_k, order, own, steps, gather).transpose(0, 1)  # [B, P, O]
            if self.is_normalized:
                full = out.new_zeros(out.shape[0], self._m, self._o).index_copy(1, order, res)
                res = self.denormalize_params(full, raw_observation,
                                              self.graph.adjacency.diagonal().to(out.device)).index_select(1, order)
            passes.append(res)
        stack = torch.stack(passes)  # [n, B, P, O]
        present = rows.index_select(1, self._presence_src).T != self._absent_row[:, None]  # [n, B]
        # with no object present, object 0's pass (what the layout's absent values give)
        present = present.clone()
        present[0] |= ~present.any(0)
        w = present.to(stack.dtype)
        mean = (stack * w[:, :, None, None]).sum(0) / w.sum(0)[:, None, None]
        if self.instance_pool == "mean":
            pooled = mean
        else:
            current = nn.functional.pad(raw_observation, (0, 1))[:, pl["current"]]  # [B, P, O]
            change = (stack - current) * pl["mean_valid"].to(stack.dtype)
            if self.is_normalized:
                change = change / self.out_scale.index_select(0, order)
            score = change.pow(2).sum(-1).masked_fill(~present[:, :, None], float("-inf"))  # [n, B, P]
            pick = score.argmax(0)  # [B, P]
            chosen = stack.gather(0, pick[None, :, :, None].expand(1, -1, -1, self._o)).squeeze(0)
            pooled = torch.where(pl["categorical"][None, :, None], mean, chosen)
        return out.index_copy(1, order, pooled)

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
        self._weights_cache.clear()
        adj = self.graph.adjacency
        pooled = []
        if self.instance_pool is not None:
            adj, pooled = self._pooled_adjacency(adj)
        m = self._m
        diag = torch.arange(m)
        own = adj[diag, diag].clone()
        others = adj.clone()
        others[diag, diag] = False
        sizes = torch.tensor([nd.size for nd in self.layout.sources])
        lookup, prefix = [], {}
        for j in range(m):
            srcs = ([j] if own[j] else []) + self._parents(others, j)
            combos = int(torch.prod(sizes[srcs])) if srcs else 1
            if bool(self._src_is_cat[srcs].all()) and combos <= self.lookup_limit:
                lookup.append(j)
                continue
            # Longest categorical prefix of the input sequence (own value, then parents) whose joint
            # values fit in the table: its hidden state is a table row, the recursion continues
            # from there for the remaining parents only.
            n, c = 0, 1
            while n < len(srcs) and self._src_is_cat[srcs[n]] and c * int(sizes[srcs[n]]) <= self.lookup_limit:
                c *= int(sizes[srcs[n]])
                n += 1
            covered = n - int(own[j])  # parent steps the table replaces
            if covered >= 1:
                prefix[j] = (srcs[:n], covered)
        device = self.weight_ih.device
        rest = [j for j in range(m) if j not in lookup]
        out = {
            "recursive": self._plan(list(range(m)), own, others, device),
            "rest": self._plan(rest, own, others, device, skip={j: cv for j, (_, cv) in prefix.items()}),
            "lookup": lookup,
            "prefix": prefix,
            "own": own,
            "others": others,
        }
        if out["rest"] is not None:
            # Prefix tables are stacked in the recursion's target order, so when every recursion
            # target has one the hidden states after the prefixes are the start state as they are.
            rest_order = out["rest"][0].tolist()
            out["prefix"] = prefix = {j: prefix[j] for j in rest_order if j in prefix}
            out["prefix_pos"] = torch.tensor([rest_order.index(j) for j in prefix], dtype=torch.long, device=device)
        out["pooled"] = None
        if pooled:
            plan = self._plan(pooled, own, others, device)
            order = plan[0]
            d = torch.tensor([self.layout.state[j].size for j in order.tolist()], device=device)
            cols = torch.arange(self._o, device=device)
            valid = cols[None, :] < d[:, None]  # [P, O]: mean columns of continuous targets
            current = torch.where(valid, self._obs_start[0, order][:, None] + cols[None, :],
                                  torch.full_like(valid, self.layout.state_dim, dtype=torch.long))
            out["pooled"] = {"plan": plan, "order": order, "categorical": self._src_is_cat[order],
                             "mean_valid": valid, "current": current}
        self._structure_cache = (key, out)
        return out

    def _parents(self, others: torch.Tensor, j: int) -> list[int]:
        """Parents of target ``j`` other than itself, in GRU input order: by canonical source index
        (so tied instances read their parents in the same roles), then, among instances of one
        tied type, by their instance offset from ``j`` (nearest first: Stack's "slot below" is the
        first colour input of every slot whatever else was discovered), then by index."""
        inst = self._instance
        def key(i):
            if inst[i] is None or inst[j] is None:
                return (self._canon[i], 0, 0, i)
            d = inst[j] - inst[i]
            return (self._canon[i], abs(d), -d, i)
        return sorted(torch.nonzero(others[:, j]).flatten().tolist(), key=key)

    def _plan(self, targets: list[int], own, others, device, skip: dict | None = None):
        """Recursion plan of ``targets``; ``skip[j]`` leading parents of ``j`` are already folded
        into its starting hidden state (prefix tables)."""
        if not targets:
            return None
        skip = skip or {}
        t = torch.tensor(targets, dtype=torch.long)
        counts = others[:, t].sum(0) - torch.tensor([skip.get(j, 0) for j in targets], dtype=torch.long)
        perm = torch.sort(counts, descending=True, stable=True).indices
        order = t[perm]
        counts = counts[perm]
        parents = [torch.tensor(self._parents(others, j), dtype=torch.long)[skip.get(j, 0):] for j in order.tolist()]
        steps = []
        for step in range(int(counts.max()) if len(counts) else 0):
            active = int((counts > step).sum())
            src = torch.stack([parents[r][step] for r in range(active)])
            steps.append((
                active, src.to(device), bool(self._src_is_cat[src].all()), bool((~self._src_is_cat[src]).all()),
                (torch.arange(active) * self._num_values)[:, None].to(device),  # row offset of each target's gi table
                torch.nonzero(self._src_is_cat[src]).flatten().to(device),  # targets reading a categorical source
            ))
        inverse = torch.argsort(order)  # un-permutes the output when ``targets`` are all of them
        # Every step's sources and gi-table row offsets, concatenated: one gather for all steps.
        gather = (
            (torch.cat([st[1] for st in steps]), torch.cat([st[4] for st in steps]).flatten()[:, None])
            if steps else None
        )
        return order.to(device), own[order].to(device), steps, inverse.to(device), gather

    def _lookup_tables(self, structure):
        """Tables of the lookup targets' predictions and of the prefix targets' hidden states over
        all their (prefix) input values (no gradients).

        Rebuilt when the graph or any parameter changes (parameters' in-place version counters), so
        within a planning call and across the calls between two optimiser steps it is built once.
        Returns ``{"lookup": ..., "lookup_codes": ..., "prefix": ...}``; ``lookup`` and ``prefix``
        are ``None`` or ``(rows, row_offset per target, mixed-radix strides [S, n_targets], the
        strides and offsets as floats)``: a sample's source codes times the strides, plus the
        target's offset, is its row (:func:`_table_rows`). Lookup rows are prediction parameters
        ``[., O]`` and ``lookup_codes`` their argmax; prefix rows are the GRU hidden state after the
        prefix ``[., H]``.
        """
        lookup, prefix = structure["lookup"], structure["prefix"]
        key = (self.graph.version, id(self.graph), self.weight_ih.device, tuple(p._version for p in self.parameters()))
        if self._table_cache is not None and self._table_cache[0] == key:
            return self._table_cache[1]
        own, others = structure["own"], structure["others"]
        emb = torch.tanh(self.cat_embedding)
        sizes = [nd.size for nd in self.layout.sources]
        device = self.weight_ih.device

        def hidden_table(j, srcs):
            pj = int(self._param_of[j])
            off = self._value_offset
            if own[j]:
                h = emb[off[j]:off[j] + sizes[j]]  # [K_own, H]
                parents = srcs[1:]
            else:
                h = emb.new_zeros(1, self.hidden_size)
                parents = srcs
            for p in parents:
                values = emb[off[p]:off[p] + sizes[p]]  # [K_p, H]
                gi = values @ self.weight_ih[pj].T + self.bias_ih[pj]
                gh = h @ self.weight_hh[pj].T + self.bias_hh[pj]
                h = _gru_cell(gi[None], gh[:, None], h[:, None]).reshape(-1, self.hidden_size)
            return h

        def stack(items):
            if not items:
                return None
            tables, row_offsets, total = [], [], 0
            strides = torch.zeros(len(sizes), len(items), dtype=torch.long)
            for col, (srcs, rows) in enumerate(items):
                stride = 1
                for p in reversed(srcs):  # the last input is the least significant digit
                    strides[p, col] = stride
                    stride *= sizes[p]
                tables.append(rows)
                row_offsets.append(total)
                total += rows.shape[0]
            # Table row of a sample = its source codes times the strides plus the target's offset,
            # one ``addmm`` in floating point: exact while every row index is below 2**24 (float32).
            key_dtype = torch.float32 if total < 2**24 else torch.float64
            return (torch.cat(tables, 0), torch.tensor(row_offsets, device=device), strides.to(device),
                    strides.to(device, key_dtype), torch.tensor(row_offsets, device=device, dtype=key_dtype))

        full, codes = [], []
        for j in lookup:
            srcs = ([j] if own[j] else []) + self._parents(others, j)
            pj = int(self._param_of[j])
            logits = hidden_table(j, srcs) @ self.dec_weight[pj].T + self.dec_bias[pj]
            full.append((srcs, logits))
            if self.layout.state[j].is_categorical:
                codes.append((logits + self._out_pad[j]).argmax(-1))  # the predicted value of each row
            else:
                codes.append(torch.zeros(logits.shape[0], dtype=torch.long, device=device))
        out = {
            "lookup": stack(full),
            "lookup_codes": torch.cat(codes) if codes else None,
            "prefix": stack([(srcs, hidden_table(j, srcs)) for j, (srcs, _) in prefix.items()]),
        }
        self._table_cache = (key, out)
        return out

    def _source_values(self, observation: torch.Tensor, action: torch.Tensor):
        """Global value-table rows ``[B, S]`` of categorical sources (0 for continuous ones) and the
        continuous values ``[B, S_cont, d]``. Categorical blocks must be one-hot."""
        rows = torch.addmm(
            action @ self._row_index_act.to(action.dtype), observation, self._row_index_obs.to(observation.dtype)
        ).long()
        if not self._src_cont:
            return rows, None
        b, conts = observation.shape[0], []
        for flat, runs in ((observation, self._obs_runs), (action, self._act_runs)):
            for start, count, size, categorical in runs:
                if not categorical:
                    block = flat[:, start:start + count * size].reshape(b, count, size)
                    conts.append(nn.functional.pad(block, (0, self._dc - size)))
        return rows, torch.cat(conts, -2)

    def forward_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Prediction parameters ``[*batch, M, O]`` (logits or mean/log-std, padded to ``O``)."""
        batch_shape = observation.shape[:-1]
        observation = observation.reshape(-1, observation.shape[-1])
        action = action.reshape(-1, action.shape[-1]).to(observation.dtype)
        raw_observation = observation
        observation, action = self.normalize_inputs(observation, action)
        structure = self._structure()
        rows, conts = self._source_values(observation, action)  # rows [B, S]
        rows, observation, inverse = self._dedup(rows, observation, conts, structure)
        out = self._params_from_rows(observation, rows, conts, structure)
        if inverse is not None:
            out = out.index_select(0, inverse)
        if self.is_normalized:
            # residual only for targets that read their own value
            out = self.denormalize_params(out, raw_observation, self.graph.adjacency.diagonal().to(out.device))
        if structure["pooled"] is not None:
            out = self._pool_instances(out, observation, raw_observation, rows, conts, structure)
        return out.reshape(*batch_shape, self._m, self._o)

    def predict(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted flat next observation (one-hot argmax / Gaussian mean).

        Without gradients and with categorical nodes only (planning), the prediction is built
        from value codes directly: a lookup target's code is a precomputed column of its table
        (the argmax of each table row), only the recursion targets' logits are computed and
        reduced, and the one-hot output is one ``scatter``. Equal to
        ``params_to_observation(forward_params(...))``, which is used otherwise.
        """
        if torch.is_grad_enabled() or self._src_cont or self._structure()["pooled"] is not None:
            return super().predict(observation, action)
        batch_shape = observation.shape[:-1]
        observation = observation.reshape(-1, observation.shape[-1])
        action = action.reshape(-1, action.shape[-1]).to(observation.dtype)
        structure = self._structure()
        rows, _ = self._source_values(observation, action)
        rows, observation, inverse = self._dedup(rows, observation, None, structure)
        codes = self._codes_from_rows(observation, rows, structure)  # [B', M]
        if inverse is not None:
            codes = codes.index_select(0, inverse)
        out = observation.new_zeros(codes.shape[0], observation.shape[-1])
        out.scatter_(1, codes + self._obs_start, 1.0)
        return out.reshape(*batch_shape, out.shape[-1])

    def _dedup(self, rows, observation, conts, structure):
        """Without gradients, the distinct input rows of a large all-categorical batch (and the
        inverse index that gathers the results back), or the batch unchanged (inverse ``None``)."""
        b = rows.shape[0]
        if not (self.dedup_min and b >= self.dedup_min and conts is None and not torch.is_grad_enabled()
                and structure["rest"] is not None and structure["pooled"] is None):
            return rows, observation, None
        # Identical inputs give identical predictions: planning batches repeat themselves a lot
        # (every candidate starts from the same state; many action sequences meet again), so
        # the recursion runs on the distinct input rows only and the result is gathered back.
        if self._joint_strides is not None:
            unique, inverse = torch.unique((rows - self._value_offset) @ self._joint_strides, return_inverse=True)
        else:
            unique, inverse = torch.unique(rows, dim=0, return_inverse=True)
        if unique.shape[0] > 0.75 * b:
            return rows, observation, None
        first = torch.empty(unique.shape[0], dtype=torch.long, device=rows.device)
        first.scatter_(0, inverse, torch.arange(b, device=rows.device))
        return rows.index_select(0, first), observation.index_select(0, first), inverse

    def _codes_from_rows(self, observation, rows, structure) -> torch.Tensor:
        """Predicted value code of every (categorical) target ``[B, M]``, without gradients."""
        b = observation.shape[0]
        use_tables = bool(structure["lookup"] or structure["prefix"])
        plan = structure["rest"] if use_tables else structure["recursive"]
        codes = rows.new_empty(b, self._m)
        h_start = None
        if use_tables:
            tables = self._lookup_tables(structure)
            src_codes = rows - self._value_offset
            if tables["lookup"] is not None:
                codes[:, structure["lookup"]] = tables["lookup_codes"][_table_rows(src_codes, tables["lookup"])]
            if tables["prefix"] is not None:
                h_start = (structure["prefix_pos"], tables["prefix"][0][_table_rows(src_codes, tables["prefix"]).T])
        if plan is not None:
            order, own, steps, _, gather = plan
            res = self._recurse(observation, rows, None, order, own, steps, gather, h_start)  # [k, B, O]
            codes[:, order] = res.add_(self._out_pad[order][:, None, :]).argmax(-1).T
        return codes

    def _params_from_rows(self, observation, rows, conts, structure) -> torch.Tensor:
        b, m = observation.shape[0], self._m
        use_tables = not torch.is_grad_enabled() and bool(structure["lookup"] or structure["prefix"])
        plan = structure["rest"] if use_tables else structure["recursive"]
        out = observation.new_empty(b, m, self._o)
        h_start = None
        if use_tables:
            tables = self._lookup_tables(structure)
            codes = rows - self._value_offset
            if tables["lookup"] is not None:
                out[:, structure["lookup"]] = tables["lookup"][0][_table_rows(codes, tables["lookup"])]
            if tables["prefix"] is not None:
                h_start = (structure["prefix_pos"], tables["prefix"][0][_table_rows(codes, tables["prefix"]).T])  # [n_p, B, H]
        if plan is not None:
            order, own, steps, inverse, gather = plan
            res = self._recurse(observation, rows, conts, order, own, steps, gather, h_start)
            if use_tables:
                out[:, order] = res.transpose(0, 1)
            else:  # every target recursed: un-permute with a gather (cheap backward)
                out = res.index_select(0, inverse).transpose(0, 1)
        return out

    def _recurse(self, observation, rows, conts, order, own, steps, gather, h_start=None):
        """Batched GRU recursion of the targets ``order``; returns ``[len(order), B, O]``.

        Written for autograd's cost on small tensors: every gather is an ``index_select`` (its
        backward is an ``index_add``, not the sort-based ``index_put`` of advanced indexing), every
        split of a tensor is ``split``/``chunk`` (backward: one ``cat``, no zero-filled copies), the
        recurrent bias of the r/z gates is folded into the input-gate table, and the cell is five
        ops (``baddbmm`` x2, ``sigmoid``, ``addcmul`` + ``tanh``, ``lerp``).
        """
        b, k, h, nv = observation.shape[0], len(order), self.hidden_size, self._num_values
        cont_emb = None
        if conts is not None:
            # one embedding per continuous source; tied instances share their type's weights
            pre = (torch.einsum("bsd,shd->bsh", conts, self.cont_weight.index_select(0, self._cont_slot))
                   + self.cont_bias.index_select(0, self._cont_slot))
            cont_emb = torch.tanh(pre) if torch.is_grad_enabled() else _tanh_(pre)
        w = self._recursion_weights(order, any(not step[3] for step in steps))
        emb = w["emb"]  # [V, H]
        w_ih, w_hh_rz, w_hh_n, b_hh_n, b_in, gi_table = (
            w["w_ih"], w["w_hh_rz"], w["w_hh_n"], w["b_hh_n"], w["b_in"], w["gi_table"]
        )
        tgt_cat = self._src_is_cat[order]
        if h_start is not None and h_start[1].shape[0] == k:
            hcur = h_start[1]  # every target starts after its table-covered prefix (in plan order)
        else:
            if nv:
                h0 = emb.index_select(0, rows.index_select(1, order).T.reshape(-1)).view(k, b, h)
            else:
                h0 = observation.new_zeros(k, b, h)
            if cont_emb is not None and (~tgt_cat).any():
                h0 = torch.where(tgt_cat[:, None, None], h0, cont_emb[:, self._cont_row[order]].transpose(0, 1))
            hcur = h0 * own[:, None, None].to(h0.dtype)
            if h_start is not None:  # hidden states after the table-covered prefixes (no gradients)
                hcur[h_start[0]] = h_start[1]
        actives = tuple(step[0] for step in steps)
        if not steps:
            return torch.baddbmm(w["dec_bias"], hcur, w["dec_weight"])
        # Input-gate terms: rows of the (target, categorical value) table, one gather index for all
        # steps; with continuous sources the per-step terms themselves form the table.
        per_step = None
        if all(step[2] for step in steps):
            table = gi_table
            idx = (rows.index_select(1, gather[0]).T + gather[1]).reshape(-1)
        else:
            gis = []
            for active, src, all_cat, all_cont, value_offset, cat_pos in steps:
                wi, bi = w_ih[:active], b_in[:active]
                if all_cat:
                    idx = rows.index_select(1, src).T + value_offset
                    gi = gi_table.index_select(0, idx.reshape(-1)).view(active, b, 3 * h)
                else:
                    x = cont_emb[:, self._cont_row[src]].transpose(0, 1)  # [active, B, H]
                    # bmm, then the bias: cheaper on CPU than baddbmm's broadcast copy of it
                    gi = torch.bmm(x, wi.transpose(1, 2)).add_(bi[:, None, :])
                    if not all_cont:
                        # the targets that read a categorical source take their table rows instead
                        idx = rows.index_select(1, src.index_select(0, cat_pos)).T + value_offset.index_select(0, cat_pos)
                        cat_gi = gi_table.index_select(0, idx.reshape(-1)).view(len(cat_pos), b, 3 * h)
                        gi = gi.index_copy(0, cat_pos, cat_gi) if torch.is_grad_enabled() else gi.index_copy_(0, cat_pos, cat_gi)
                gis.append(gi)
            if torch.is_grad_enabled():
                table = torch.cat([gi.reshape(-1, 3 * h) for gi in gis], 0)
                idx = torch.arange(table.shape[0], device=table.device)
            else:
                # Without gradients each step reads its own (fresh) gate terms: no concatenation
                # and no gather of all of them (on Crash planning they were 27 % of the call).
                table, idx, per_step = None, None, gis
        if torch.is_grad_enabled():
            tab_rz, tab_n = table.split([2 * h, h], -1)
            hs = _GRURecursion.apply(tab_rz, tab_n, idx, hcur, w_hh_rz, w_hh_n, b_hh_n, actives)  # [k, B, H], plan order
        else:
            hs = _gru_recursion_no_grad(table, idx, hcur, w["w_hh"], w["b_gh"], actives, per_step)
        return torch.baddbmm(w["dec_bias"], hs, w["dec_weight"])

    def _recursion_weights(self, order, need_gi_table: bool):
        """Per-target weights of the recursion in plan order, and the input-gate table.

        Without gradients they only change with the parameters, so they are cached on the
        parameters' version counters (planning calls reuse them between optimiser steps).
        """
        key = None
        if not torch.is_grad_enabled():
            key = (id(order), id(self.graph), self.graph.version, self.weight_ih.device, need_gi_table,
                   tuple(p._version for p in self.parameters()))
            cached = self._weights_cache.get(id(order))
            if cached is not None and cached[0] == key:
                return cached[1]
        h, k, nv = self.hidden_size, len(order), self._num_values
        emb = torch.tanh(self.cat_embedding)  # [V, H]: every categorical value's embedding
        slot = self._param_of.index_select(0, order)  # parameter slot of each target
        w_hh_rz, w_hh_n = self.weight_hh.index_select(0, slot).transpose(1, 2).split([2 * h, h], -1)
        b_hh_rz, b_hh_n = self.bias_hh.index_select(0, slot).split([2 * h, h], -1)
        w_ih = self.weight_ih.index_select(0, slot)
        # Input-gate bias with the recurrent r/z bias folded in: r, z = sigmoid(gi_rz + W_hrz h).
        b_in = self.bias_ih.index_select(0, slot) + nn.functional.pad(b_hh_rz, (0, h))
        out = {
            "emb": emb,
            "w_ih": w_ih, "w_hh_rz": w_hh_rz, "w_hh_n": w_hh_n, "b_hh_n": b_hh_n[:, None, :], "b_in": b_in,
            "dec_bias": self.dec_bias.index_select(0, slot)[:, None, :],
            # No-gradient recursion: all three recurrent gate terms in one ``baddbmm``.
            "w_hh": self.weight_hh.index_select(0, slot).transpose(1, 2).contiguous() if key is not None else None,
            "b_gh": nn.functional.pad(b_hh_n, (2 * h, 0))[:, None, :] if key is not None else None,
            "dec_weight": self.dec_weight.index_select(0, slot).transpose(1, 2),
            # Input-gate term of every (target, categorical value): [k * V, 3H], gathered per sample.
            "gi_table": torch.baddbmm(b_in[:, None, :], emb.expand(k, -1, -1), w_ih.transpose(1, 2)).view(k * nv, 3 * h)
            if need_gi_table and nv else None,
        }
        if key is not None:
            self._weights_cache[id(order)] = (key, out)
        return out


def _table_rows(codes: torch.Tensor, entry: tuple) -> torch.Tensor:
    """Rows ``[B, n_targets]`` of a stacked table (see ``_lookup_tables``) for source codes ``[B, S]``."""
    strides, offsets = entry[3], entry[4]
    return torch.addmm(offsets, codes.to(strides.dtype), strides).long()


def _tanh_(x: torch.Tensor) -> torch.Tensor:
    """In-place ``tanh`` of a fresh (non-leaf, no-autograd) tensor.

    On CPU it is computed as ``2 sigmoid(2 x) - 1``: ATen's vectorised float ``tanh`` costs about
    4x its ``sigmoid`` on the same tensor (AVX2 build of torch 2.13, [700, 32] floats: 97 vs 24 us,
    one thread), and the four cheap passes of the identity stay below one ``tanh``. The identity is
    exact; in float32 the two differ by at most a few 1e-8 (absolute). On other devices ``tanh_``.
    """
    if x.device.type != "cpu":
        return x.tanh_()
    return x.mul_(2.0).sigmoid_().mul_(2.0).sub_(1.0)


def _gru_cell(gi: torch.Tensor, gh: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """PyTorch's GRU update from precomputed input and recurrent terms (gate order r, z, n)."""
    hs = h.shape[-1]
    gi_rz, gi_n = gi.split([2 * hs, hs], -1)
    gh_rz, gh_n = gh.split([2 * hs, hs], -1)
    r, z = torch.sigmoid(gi_rz + gh_rz).chunk(2, -1)
    n = torch.addcmul(gi_n, r, gh_n)
    n = torch.tanh(n) if torch.is_grad_enabled() else _tanh_(n)
    return torch.lerp(n, h, z)


def _gru_recursion_no_grad(table, idx, h, w_hh, b_gh, actives, per_step=None):
    """:class:`_GRURecursion`'s forward without gradients: one gather of the input-gate rows
    ``[R, 3H]`` and one ``bmm`` of the recurrent terms (``w_hh`` ``[k, H, 3H]``; bias ``b_gh``
    ``[k, 1, 3H]``, zero on the r/z gates, whose recurrent bias is in the table, so only its
    new-gate part is added) per step. ``per_step``: instead of ``table`` / ``idx``, the gate terms
    of each step ``[actives[l], B, 3H]`` (updated in place)."""
    b, hd = h.shape[1], h.shape[-1]
    b_n = b_gh[..., 2 * hd:]
    off, hcur, finished = 0, h, []
    for step, a in enumerate(actives):
        if a < hcur.shape[0]:
            hcur, done = hcur.split([a, hcur.shape[0] - a])
            finished.append(done)
        if per_step is not None:
            gi = per_step[step]
        else:
            gi = table.index_select(0, idx[off:off + a * b]).view(a, b, 3 * hd)
        off += a * b
        # bmm, then the new gate's recurrent bias added to its slice: on CPU a baddbmm with the
        # [a, 1, 3H] bias broadcast took 1.7x as long at a = 10 (6.1 vs 3.6 ms, [10, 700, 96]).
        gh = torch.bmm(hcur, w_hh[:a])
        rz = gi[..., : 2 * hd].add_(gh[..., : 2 * hd]).sigmoid_()
        n = _tanh_(gi[..., 2 * hd:].addcmul_(rz[..., :hd], gh[..., 2 * hd:].add_(b_n[:a])))
        hcur = torch.lerp(n, hcur, rz[..., hd:])
    finished.append(hcur)
    return torch.cat(finished[::-1], 0) if len(finished) > 1 else hcur


class _GRURecursion(torch.autograd.Function):
    """The GRU recursion of all targets over their parent steps, with a hand-written backward.

    ``forward(tab_rz, tab_n, idx, h, w_rz, w_n, b_n, actives)``: the input-gate terms of step ``l``
    are rows ``idx[B * sum(actives[:l]) : B * sum(actives[:l + 1])]`` of ``tab_rz`` ``[R, 2H]`` (r/z
    gates, recurrent r/z bias folded in) and ``tab_n`` ``[R, H]`` (new gate), viewed as
    ``[actives[l], B, .]``: step ``l`` updates the first ``actives[l]`` targets. ``h`` ``[k, B, H]``
    holds the initial hidden states, ``w_rz`` ``[k, H, 2H]`` / ``w_n`` ``[k, H, H]`` the transposed
    recurrent weights and ``b_n`` ``[k, 1, H]`` the recurrent bias of the new gate. Returns every
    target's hidden state after its last step, ``[k, B, H]``.

    Why by hand: on a CPU at these sizes autograd's per-op bookkeeping and the generic backward
    formulas (``lerp``, ``addcmul``, ``split``/``cat``, the ``index_select`` of the gate terms) cost
    as much as the arithmetic. The backward is the textbook GRU backpropagation through time on
    contiguous per-step tensors, accumulating the weight gradients in place and the gate-table
    gradients with one ``index_add_`` per step.
    """

    @staticmethod
    def forward(ctx, tab_rz, tab_n, idx, h, w_rz, w_n, b_n, actives):
        b, hd = h.shape[1], h.shape[-1]
        saved, off = [], 0
        hcur, finished = h, []
        for a in actives:
            if a < hcur.shape[0]:
                hcur, done = hcur.split([a, hcur.shape[0] - a])
                finished.append(done)
            rows = idx[off:off + a * b]
            off += a * b
            rz = tab_rz.index_select(0, rows).view(a, b, 2 * hd).baddbmm_(hcur, w_rz[:a]).sigmoid_()
            ghn = torch.baddbmm(b_n[:a], hcur, w_n[:a])
            n = _tanh_(tab_n.index_select(0, rows).view(a, b, hd).addcmul_(rz[..., :hd], ghn))
            hnew = torch.lerp(n, hcur, rz[..., hd:])
            saved.append((hcur, rz, n, ghn))
            hcur = hnew
        finished.append(hcur)
        out = torch.cat(finished[::-1], 0) if len(finished) > 1 else hcur
        ctx.saved = saved
        ctx.actives = actives
        ctx.save_for_backward(idx, w_rz, w_n)
        ctx.table_shapes = (tab_rz.shape, tab_n.shape)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        idx, w_rz, w_n = ctx.saved_tensors
        actives, saved = ctx.actives, ctx.saved
        b, hd = grad_out.shape[1], grad_out.shape[-1]
        need_rz, need_n, _, need_h, need_wrz, need_wn, need_bn = ctx.needs_input_grad[:7]
        dtab_rz = grad_out.new_zeros(ctx.table_shapes[0]) if need_rz else None
        dtab_n = grad_out.new_zeros(ctx.table_shapes[1]) if need_n else None
        dw_rz = torch.zeros_like(w_rz) if need_wrz else None
        dw_n = torch.zeros_like(w_n) if need_wn else None
        db_n = grad_out.new_zeros(w_n.shape[0], 1, hd) if need_bn else None
        dh = grad_out.clone()
        off = idx.shape[0]
        for a, (hprev, rz, n, ghn) in zip(reversed(actives), reversed(saved)):
            off -= a * b
            rows = idx[off:off + a * b]
            r, z = rz[..., :hd], rz[..., hd:]
            d = dh[:a]
            # h' = n + z (h - n);  n = tanh(gi_n + r * ghn);  [r, z] = sigmoid(gi_rz + h W_rz)
            dpre_n = (d - d * z).mul_(1 - n * n)
            dpre_rz = torch.cat([dpre_n * ghn, d * (hprev - n)], -1).mul_(rz - rz * rz)
            dghn = dpre_n * r
            dprev = (d * z).baddbmm_(dpre_rz, w_rz[:a].transpose(1, 2)).baddbmm_(dghn, w_n[:a].transpose(1, 2))
            if need_rz:
                dtab_rz.index_add_(0, rows, dpre_rz.view(-1, 2 * hd))
            if need_n:
                dtab_n.index_add_(0, rows, dpre_n.view(-1, hd))
            if need_wrz:
                dw_rz[:a].baddbmm_(hprev.transpose(1, 2), dpre_rz)
            if need_wn:
                dw_n[:a].baddbmm_(hprev.transpose(1, 2), dghn)
            if need_bn:
                db_n[:a] += dghn.sum(1, keepdim=True)
            dh[:a] = dprev
        return dtab_rz, dtab_n, None, (dh if need_h else None), dw_rz, dw_n, db_n, None
