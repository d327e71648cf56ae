"""The paper's GNN baseline (GRADER, Sec. 5.1): a Relational Graph Convolutional Network
(Schlichtkrull et al., 2018) over the state and action nodes, on a full graph."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import NestedKey
from torch import nn

from ...graph import NodeLayout
from ..base import NodeWorldModelBase
from ._common import param_masks, soft_bound_log_std

__all__ = ["RGCNWorldModel", "RELATIONS"]

RELATIONS = ("self", "state_to_state", "action_to_state")


class RGCNWorldModel(NodeWorldModelBase):
    """R-GCN world model on the full transition graph.

    The graph has one vertex per source node (the ``M`` state nodes at ``t`` and the ``N`` action
    nodes). It is the *full* graph, fixed by the layout: the model takes no
    :class:`~torchrl_grader.CausalGraph` and reads none from the env or the data (the authors' code
    wrongly fed the GNN the env's true graph). Every state node receives a message from every source
    node, so any source can influence any target.

    * Encoders: one per source node, to ``hidden_size`` (a categorical node's is an embedding table,
      i.e. a linear map of its one-hot block; a continuous node's a linear layer), followed by ReLU.
      Tied instances (``layout.tied``) share their type's encoder.
    * ``num_layers`` R-GCN layers ``h_j' = ReLU(W_0 h_j + sum_r sum_{i in N_r(j)} W_r h_i / c_{j,r} + b)``
      with ``c_{j,r} = |N_r(j)|`` (mean over the neighbours of each relation) and three relations
      (:data:`RELATIONS`), one per kind of edge of the bipartite transition graph:

      - ``self`` (``W_0``): the node's own previous value (the edge ``s_j^t -> s_j^{t+1}``;
        for an action vertex, its only update, as it has no parents);
      - ``state_to_state``: every *other* state node ``s_i^t -> s_j^{t+1}``, ``i != j``;
      - ``action_to_state``: every action node ``a_k^t -> s_j^{t+1}``.

      Fewer relations would make a target unable to tell its own past from other objects or from
      the action (whose roles differ in every environment here: persistence, interaction,
      intervention); one relation per (source, target) pair would give each edge its own weights
      and so turn the GNN into a per-edge MLP without the weight sharing that defines it.
      Each layer is vectorised over all vertices and relations: one dense ``[R * S, S]``
      normalised-adjacency product aggregates every relation, one matmul with the stacked
      ``[W_0; W_1; W_2]`` transforms the result.
    * Decoders: one linear layer per state node (shared by tied instances) to the node's prediction
      parameters (logits, or means and smoothly bounded log-stds).

    Tied node types (``layout.tied``): since the relation weights are shared by all vertices and the
    encoders and decoders by the instances of a type, an instance that is absent during training
    (the second door of Unlock-C, the second pedestrian of Crash-C) is encoded, updated and
    decoded at test time by the weights its type learned from the first instance; unlike PETS's
    flat MLP, the model has no instance-specific parameters. (The mean over ``state_to_state``
    neighbours still counts an absent instance's vertex, as the layout's slots are fixed.)

    Args:
        layout (NodeLayout): state and action nodes.

    Keyword Args:
        hidden_size (int): vertex feature width. Default 32.
        num_layers (int): number of R-GCN layers. Default 2.
        in_keys (sequence of NestedKey): flat observation and action. Default
            ``["observation", "action"]``.
        out_keys (sequence of NestedKey): predicted next observation and the raw prediction
            parameters. Default ``["predicted_observation", "predicted_params"]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import Node, NodeLayout
        >>> from torchrl_grader.modules.baselines import RGCNWorldModel
        >>> layout = NodeLayout([Node("a", 3), Node("b", 3), Node("v", 2, "continuous")], [Node("u", 4)])
        >>> model = RGCNWorldModel(layout, hidden_size=16)
        >>> obs = torch.cat([torch.eye(3)[[0]], torch.eye(3)[[2]], torch.randn(1, 2)], -1).expand(8, 8)
        >>> td = TensorDict({"observation": obs, "action": torch.eye(4)[[1]].expand(8, 4)}, [8])
        >>> model(td)["predicted_observation"].shape
        torch.Size([8, 8])
        >>> model.adjacency.shape  # [relations, target vertex, source vertex], rows sum to 1 or 0
        torch.Size([3, 4, 4])
    """

    def __init__(
        self,
        layout: NodeLayout,
        *,
        hidden_size: int = 32,
        num_layers: int = 2,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_keys: Sequence[NestedKey] = ("predicted_observation", "predicted_params"),
    ):
        super().__init__(layout, in_keys=in_keys, out_keys=out_keys)
        for name, value in (("hidden_size", hidden_size), ("num_layers", num_layers)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}.")
        self.hidden_size = h = hidden_size
        self.num_layers = num_layers
        sources = layout.sources
        m, s, o = layout.num_state, len(sources), self.out_width
        canon = layout.canonical_index()
        slots = sorted(set(canon))  # one parameter slot per untied source / tied type
        slot_of = [slots.index(c) for c in canon]

        # Encoders as one [D, S * H] matrix assembled from per-slot rows: input column ``c`` of
        # source ``i`` uses row ``enc_row[c]`` of ``enc_weight`` and writes to vertex ``i`` only.
        first_row, r = {}, 0
        for sl in slots:
            first_row[sl] = r
            r += sources[sl].size
        enc_row, enc_src = [], []
        for i, nd in enumerate(sources):
            enc_row += range(first_row[canon[i]], first_row[canon[i]] + nd.size)
            enc_src += [i] * nd.size
        assign = nn.functional.one_hot(torch.tensor(enc_src), s).float()  # [D, S]
        self.register_buffer("_enc_row", torch.tensor(enc_row, dtype=torch.long), persistent=False)
        self.register_buffer("_enc_assign", assign, persistent=False)
        self.register_buffer("_src_slot", torch.tensor(slot_of, dtype=torch.long), persistent=False)
        self.register_buffer("_tgt_slot", torch.tensor(slot_of[:m], dtype=torch.long), persistent=False)

        def uniform(fan_in, *shape):
            bound = 1.0 / math.sqrt(fan_in)
            return nn.Parameter(torch.empty(*shape).uniform_(-bound, bound))

        # A categorical encoder row is an embedding (its input is a single 1.0), so it gets unit-scale
        # rows; a continuous encoder's rows get nn.Linear's init.
        rows = torch.cat([
            torch.randn(sources[sl].size, h) if sources[sl].is_categorical
            else torch.empty(sources[sl].size, h).uniform_(-1, 1) / math.sqrt(sources[sl].size)
            for sl in slots
        ])
        self.enc_weight = nn.Parameter(rows)
        self.enc_bias = uniform(h, len(slots), h)
        nr = len(RELATIONS)
        # [W_0; W_1; W_2] stacked, applied on the right to the [R * H]-wide aggregated features.
        self.rel_weight = uniform(nr * h, num_layers, nr * h, h)
        self.rel_bias = uniform(h, num_layers, h)
        self.dec_weight = uniform(h, len(slots), h, o)
        self.dec_bias = uniform(h, len(slots), 1, o)

        adj = torch.zeros(nr, s, s)
        adj[0] = torch.eye(s)
        if m > 1:
            adj[1, :m, :m] = (1.0 - torch.eye(m)) / (m - 1)
        if layout.num_action:
            adj[2, :m, m:] = 1.0 / layout.num_action
        self.register_buffer("adjacency", adj, persistent=False)
        all_cat = all(nd.is_categorical for nd in layout.state)
        self.register_buffer("_log_std", None if all_cat else param_masks(layout, o)["log_std"], persistent=False)

    def forward_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Prediction parameters ``[*B, M, O]``."""
        batch_shape = observation.shape[:-1]
        obs = observation.reshape(-1, observation.shape[-1])
        x = torch.cat(self.normalize_inputs(obs, action.reshape(-1, action.shape[-1]).to(obs.dtype)), -1)
        b, s, h, nr = x.shape[0], self._enc_assign.shape[1], self.hidden_size, len(RELATIONS)
        w_enc = (self._enc_assign[:, :, None] * self.enc_weight.index_select(0, self._enc_row)[:, None, :]).view(-1, s * h)
        bias = self.enc_bias.index_select(0, self._src_slot).view(s * h)
        # Vertex-major features [S, B * H]: the aggregation of every relation is then one matmul
        # with the [R * S, S] stacked adjacency (a batch of B tiny matmuls would cost far more).
        feat = torch.relu(torch.addmm(bias, x, w_enc)).view(b, s, h).transpose(0, 1).reshape(s, b * h)
        for layer in range(self.num_layers):
            # sum_r A_r H W_r: aggregate per relation first, then one matmul with [W_0; W_1; W_2].
            agg = (self.adjacency.view(nr * s, s) @ feat).view(nr, s, b, h).permute(1, 2, 0, 3).reshape(s * b, nr * h)
            feat = torch.relu(torch.addmm(self.rel_bias[layer], agg, self.rel_weight[layer])).view(s, b * h)
        m = self.layout.num_state
        tgt = self._tgt_slot
        out = torch.baddbmm(self.dec_bias.index_select(0, tgt), feat[:m].view(m, b, h), self.dec_weight.index_select(0, tgt))
        out = out.transpose(0, 1)  # [B, M, O]
        # after set_normalization: residual means and scaled log-stds (identity before)
        out = self.denormalize_params(out, obs)
        if self._log_std is not None:
            out = torch.where(self._log_std, soft_bound_log_std(out), out)
        return out.reshape(*batch_shape, m, self.out_width)
