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
* the first recurrent term ``W_hh^j h_0 + b_hh^j`` is also a table when the target is categorical.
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
        self._k = max([sources[i].size for i in self._src_cat], default=1)
        self._dc = max([sources[i].size for i in self._src_cont], default=1)

        bound = 1.0 / math.sqrt(h)

        def uniform(*shape):
            return nn.Parameter(torch.empty(*shape).uniform_(-bound, bound))

        # Encoders: a categorical source's encoder is an embedding table (a Linear layer on a one-hot
        # input); a continuous source's is Linear(d, H). Both followed by tanh.
        self.cat_embedding = nn.Parameter(torch.randn(len(self._src_cat), self._k, h) * 0.5)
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
        pos = torch.zeros(s, dtype=torch.long)
        pos[self._src_cat] = torch.arange(len(self._src_cat))
        pos[self._src_cont] = torch.arange(len(self._src_cont))
        self.register_buffer("_src_pos", pos, persistent=False)
        is_cat = torch.zeros(s, dtype=torch.bool)
        is_cat[self._src_cat] = True
        self.register_buffer("_src_is_cat", is_cat, persistent=False)
        out_valid = torch.zeros(m, self._o, dtype=torch.bool)
        for j, o in enumerate(self._out_sizes):
            out_valid[j, :o] = True
        self.register_buffer("_out_valid", out_valid, persistent=False)
        self._structure_cache: tuple | None = None

    # ------------------------------------------------------------------------------------------
    def _structure(self):
        """Parent-step indices from the current graph, cached per graph version."""
        key = (id(self.graph), self.graph.version, self._src_pos.device)
        if self._structure_cache is not None and self._structure_cache[0] == key:
            return self._structure_cache[1]
        adj = self.graph.adjacency
        m = self._m
        own = adj[torch.arange(m), torch.arange(m)]
        others = adj.clone()
        others[torch.arange(m), torch.arange(m)] = False
        counts = others.sum(0)
        steps = int(counts.max()) if m else 0
        src_idx = torch.zeros(m, max(steps, 1), dtype=torch.long)
        for j in range(m):
            parents = torch.nonzero(others[:, j]).flatten()
            src_idx[j, : len(parents)] = parents
        step_mask = torch.arange(max(steps, 1))[None, :] < counts[:, None]
        device = self._src_pos.device
        out = (steps, src_idx.to(device), step_mask.to(device), own.to(device))
        self._structure_cache = (key, out)
        return out

    def _source_values(self, observation: torch.Tensor, action: torch.Tensor):
        """Categorical codes ``[B, S_cat]`` and continuous values ``[B, S_cont, d]`` of every source."""
        flat = torch.cat([observation, action], dim=-1)
        codes, conts, start = [], [], 0
        for nd in self.layout.sources:
            block = flat[..., start:start + nd.size]
            start += nd.size
            if nd.is_categorical:
                codes.append(block.argmax(-1))
            else:
                conts.append(nn.functional.pad(block, (0, self._dc - nd.size)))
        codes = torch.stack(codes, -1) if codes else None
        conts = torch.stack(conts, -2) if conts else None
        return codes, conts

    def _embed_cont(self, conts: torch.Tensor) -> torch.Tensor:
        # [B, Sc, d] -> [B, Sc, H]
        return torch.tanh(torch.einsum("bsd,shd->bsh", conts, self.cont_weight) + self.cont_bias)

    def forward_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Prediction parameters ``[*batch, M, O]`` (logits or mean/log-std, padded to ``O``)."""
        batch_shape = observation.shape[:-1]
        observation = observation.reshape(-1, observation.shape[-1])
        action = action.reshape(-1, action.shape[-1]).to(observation.dtype)
        b, m, h = observation.shape[0], self._m, self.hidden_size
        steps, src_idx, step_mask, own = self._structure()
        codes, conts = self._source_values(observation, action)
        emb_table = torch.tanh(self.cat_embedding)  # [Sc, K, H]
        cont_emb = self._embed_cont(conts) if conts is not None else None

        # Initial hidden state h0 [M, B, H] and its recurrent term W_hh h0 + b_hh [M, B, 3H].
        tgt = torch.arange(m, device=observation.device)
        tgt_is_cat = self._src_is_cat[:m]
        h0 = observation.new_zeros(m, b, h)
        gh0 = self.bias_hh[:, None, :].expand(m, b, 3 * h)
        if tgt_is_cat.any():
            cat_t = tgt[tgt_is_cat]
            table = emb_table[self._src_pos[cat_t]]  # [Mc, K, H]
            gh_table = torch.baddbmm(self.bias_hh[cat_t][:, None, :], table, self.weight_hh[cat_t].transpose(1, 2))
            idx = codes[:, self._src_pos[cat_t]].T  # [Mc, B]
            h0_c = torch.gather(table, 1, idx[..., None].expand(-1, -1, h))
            gh0_c = torch.gather(gh_table, 1, idx[..., None].expand(-1, -1, 3 * h))
            h0 = h0.index_copy(0, cat_t, h0_c)
            gh0 = gh0.index_copy(0, cat_t, gh0_c)
        if (~tgt_is_cat).any():
            cont_t = tgt[~tgt_is_cat]
            h0_n = cont_emb[:, self._src_pos[cont_t]].transpose(0, 1)  # [Mn, B, H]
            gh0_n = torch.baddbmm(self.bias_hh[cont_t][:, None, :], h0_n, self.weight_hh[cont_t].transpose(1, 2))
            h0 = h0.index_copy(0, cont_t, h0_n)
            gh0 = gh0.index_copy(0, cont_t, gh0_n)
        own_f = own[:, None, None].to(h0.dtype)
        h = h0 * own_f
        gh0 = torch.where(own[:, None, None], gh0, self.bias_hh[:, None, :].expand(m, b, 3 * h.shape[-1]))

        if steps > 0:
            gi = self._input_terms(steps, src_idx, codes, emb_table, cont_emb, b)  # [M, L, B, 3H]
            w_hh_t = self.weight_hh.transpose(1, 2)
            for step in range(steps):
                gh = gh0 if step == 0 else torch.baddbmm(self.bias_hh[:, None, :], h, w_hh_t)
                h_new = _gru_cell(gi[:, step], gh, h)
                h = torch.where(step_mask[:, step, None, None], h_new, h)
        out = torch.baddbmm(self.dec_bias[:, None, :], h, self.dec_weight.transpose(1, 2))  # [M, B, O]
        return out.transpose(0, 1).reshape(*batch_shape, m, self._o)

    def _input_terms(self, steps, src_idx, codes, emb_table, cont_emb, b):
        """Input-gate terms ``W_ih^j E_p(x_p) + b_ih^j`` for every target and parent step."""
        m, h = self._m, self.hidden_size
        src = src_idx[:, :steps]  # [M, L]
        w_ih = self.weight_ih
        gi = None
        if codes is not None:
            # Table [M, L, K, 3H] of every value of every parent step, then one gather per sample.
            emb = emb_table[self._src_pos[src]]  # [M, L, K, H]
            table = torch.einsum("mlkh,mgh->mlkg", emb, w_ih) + self.bias_ih[:, None, None, :]
            vals = codes[:, self._src_pos[src].clamp_max(codes.shape[1] - 1)]  # [B, M, L]
            vals = torch.where(self._src_is_cat[src], vals, torch.zeros_like(vals))
            flat_idx = (torch.arange(m * steps, device=vals.device).view(m, steps) * self._k + vals)  # [B, M, L]
            gi = table.reshape(m * steps * self._k, 3 * h)[flat_idx.permute(1, 2, 0).reshape(-1)]
            gi = gi.view(m, steps, b, 3 * h)
        if cont_emb is not None and (~self._src_is_cat[src]).any():
            pick = cont_emb[:, self._src_pos[src].clamp_max(cont_emb.shape[1] - 1)]  # [B, M, L, H]
            gi_cont = torch.einsum("bmlh,mgh->mlbg", pick, w_ih) + self.bias_ih[:, None, None, :]
            gi = gi_cont if gi is None else torch.where(~self._src_is_cat[src][..., None, None], gi_cont, gi)
        return gi

    # ------------------------------------------------------------------------------------------
    def params_to_observation(self, params: torch.Tensor) -> torch.Tensor:
        """Flat next observation from prediction parameters: one-hot argmax / Gaussian mean."""
        blocks = []
        for j, nd in enumerate(self.layout.state):
            p = params[..., j, :]
            if nd.is_categorical:
                blocks.append(nn.functional.one_hot(p[..., : nd.size].argmax(-1), nd.size).to(params.dtype))
            else:
                blocks.append(p[..., : nd.size])
        return torch.cat(blocks, -1)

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


def _gru_cell(gi: torch.Tensor, gh: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """PyTorch's GRU update from precomputed input and recurrent terms (gate order r, z, n)."""
    hs = h.shape[-1]
    rz = torch.sigmoid(gi[..., : 2 * hs] + gh[..., : 2 * hs])
    r, z = rz[..., :hs], rz[..., hs:]
    n = torch.tanh(gi[..., 2 * hs:] + r * gh[..., 2 * hs:])
    return n + z * (h - n)
