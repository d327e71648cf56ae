"""World models that learn a soft adjacency jointly with the transition model.

Both models hold one learnable logit per (source node, state node) pair, laid out as a
:class:`~torchrl_grader.CausalGraph` adjacency ``[M + N, M]`` (sources at ``t`` x targets at
``t + 1``). The edge probability is ``sigmoid(logit)``; an l1 penalty ``sparsity * sum(prob)`` in
:meth:`~torchrl_grader.modules.NodeWorldModelBase.auxiliary_losses` pushes edges that the likelihood
does not need towards zero (``sparsity`` times the *mean* probability), and :meth:`graph_estimate` reports the edges whose probability exceeds
0.5, so that the recipe measures the structural Hamming distance of the learned structure.

* :class:`SoftMaskWorldModel` (TICSA, Wang et al., "Task-independent causal state abstraction"):
  one MLP per target node whose input is every source block multiplied by its *deterministic* edge
  probability.
* :class:`ScoreWorldModel` (the paper's "Score" ablation, DCDI-style score-based learning,
  Brouillard et al. 2020): GRADER's per-node GRU model family over *all* sources, every source
  embedding gated by a relaxed Bernoulli sample of its edge during training, by the thresholded
  graph at prediction.

Tied node types (``layout.tied``, Unlock-C / Crash-C) share parameters *and* mask entries between
the instances: target ``t_k`` (instance ``k`` of a type) reads its sources in the roles that
instance 0 sees them, i.e. with instance ``k``'s and instance 0's members of every tied group
swapped, and uses instance 0's weights and logits (:func:`tied_roles`). An edge ``s -> t_k`` is
therefore the same parameter as its image ``role(s) -> t_0``, as :meth:`CausalGraph.tied` mirrors
GRADER's discovered parents.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torch import nn

from ...graph import CausalGraph, NodeLayout
from ..base import NodeWorldModelBase

__all__ = ["SoftMaskWorldModel", "ScoreWorldModel", "tied_roles"]


def tied_roles(layout: NodeLayout) -> tuple[torch.Tensor, torch.Tensor]:
    """How each target sees the sources when tied node types share parameters.

    Returns ``roles`` ``[M, S]`` (``roles[j, i]``: the source that ``i`` stands for when target
    ``j`` uses the parameters of its type's first instance; the identity for untied targets) and
    ``slot`` ``[M]`` (the parameter slot of each target: tied instances share one). For target
    instance ``k`` of a tied type, every tied group's members ``0`` and ``k`` are swapped; each row
    of ``roles`` is therefore an involution.

    Examples:
        >>> from torchrl_grader import Node, NodeLayout
        >>> layout = NodeLayout([Node("x", 2), Node("d0", 2), Node("d1", 2)], [Node("u", 2)],
        ...                     tied=[("d0", "d1")])
        >>> roles, slot = tied_roles(layout)
        >>> roles[2].tolist(), slot.tolist()
        ([0, 2, 1, 3], [0, 1, 1])
    """
    names = layout.source_names
    m, s = layout.num_state, len(names)
    roles = torch.arange(s).repeat(m, 1)
    instance = {}
    for group in layout.tied:
        for k, name in enumerate(group):
            instance[names.index(name)] = k
    for j in range(m):
        k = instance.get(j, 0)
        if k == 0:
            continue
        for group in layout.tied:
            if len(group) > k:
                a, b = names.index(group[0]), names.index(group[k])
                roles[j, a], roles[j, b] = b, a
    canon = layout.canonical_index()
    slots = sorted({canon[j] for j in range(m)})
    slot = torch.tensor([slots.index(canon[j]) for j in range(m)], dtype=torch.long)
    return roles, slot


class _SoftAdjacency(nn.Module):
    """Edge logits ``[S, T]`` over (source role, target slot), read as a ``[S, M]`` adjacency."""

    def __init__(self, layout: NodeLayout, mask_init: float):
        super().__init__()
        roles, slot = tied_roles(layout)
        s = len(layout.sources)
        self.logits = nn.Parameter(torch.full((s, int(slot.max()) + 1), float(mask_init)))
        # Flat index of each (source, target) pair's logit, [S, M].
        index = roles.T * self.logits.shape[1] + slot[None, :]
        self.register_buffer("_index", index, persistent=False)
        self.register_buffer("roles", roles, persistent=False)
        self.register_buffer("slot", slot, persistent=False)

    def edge_logits(self) -> torch.Tensor:
        return self.logits.flatten()[self._index]

    def probabilities(self) -> torch.Tensor:
        return torch.sigmoid(self.edge_logits())


def _check(hidden_size, sparsity):
    if isinstance(hidden_size, bool) or not isinstance(hidden_size, int) or hidden_size < 1:
        raise ValueError(f"hidden_size must be a positive int, got {hidden_size!r}.")
    if not sparsity >= 0:
        raise ValueError(f"sparsity must be >= 0, got {sparsity!r}.")


class _SoftMaskBase(NodeWorldModelBase):
    """Shared by both models: the soft adjacency, its penalty and its estimate."""

    def __init__(self, layout, *, sparsity, mask_init, in_keys, out_keys):
        super().__init__(layout, in_keys=in_keys, out_keys=out_keys)
        self.sparsity = float(sparsity)
        self.mask_init = float(mask_init)
        self.adjacency = _SoftAdjacency(layout, mask_init)

    def edge_probabilities(self) -> torch.Tensor:
        """``[M + N, M]`` edge probabilities ``sigmoid(logit)`` (sources x targets)."""
        return self.adjacency.probabilities()

    def auxiliary_losses(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """``{"loss_sparsity": sparsity * mean of the distinct edge probabilities}`` (an l1 penalty:
        the probabilities are positive; the mean keeps a coefficient's meaning across layout
        sizes). Tied instances share an entry, counted once."""
        return {"loss_sparsity": self.sparsity * torch.sigmoid(self.adjacency.logits).mean()}

    def graph_estimate(self) -> CausalGraph:
        """The edges whose probability exceeds 0.5."""
        with torch.no_grad():
            return CausalGraph(self.layout, self.edge_probabilities().cpu() > 0.5)


class SoftMaskWorldModel(_SoftMaskBase):
    """TICSA's transition model: one MLP per target over softly masked source blocks.

    For target ``j``, every source block ``x_i`` (one-hot or floats) is multiplied by
    ``sigmoid(logit[i, j])`` before ``j``'s MLP ``[D -> H -> H -> O]`` (tanh, then ReLU), ``D`` the
    flat source width. The mask multiplies the rows of the first weight matrix instead of the input,
    which is the same function and costs what an unmasked MLP costs; all targets run as one batched
    matmul.

    The paper's "initialized mask coef. 1.0" is read as the initial value of the mask *parameters*:
    every logit starts at ``mask_init`` (1.0), i.e. every edge at probability 0.73, present in the
    estimate. A mask that starts at probability 1 would need infinite logits, and a saturated sigmoid
    would give the sparsity penalty no gradient to remove edges with.

    A deterministic soft mask is a gate only where it reaches 0: otherwise the network can undo a
    shrinking mask entry with larger weights, and the sparsity penalty then drives *every* entry
    towards 0 at no cost in likelihood (measured: all edges below 0.1 on a synthetic graph, fit
    perfect). Two things make the mask carry the scale: the first layer's weights have unit norm per
    (source block, hidden unit), so a block's input scale is its mask entry, and the other weights
    get ``weight_decay`` (:meth:`param_groups`), so amplifying a shrunk input downstream costs. With
    them the synthetic graph is recovered exactly (``tests/test_baselines_soft_icil.py``).

    Args:
        layout (NodeLayout): state and action nodes.

    Keyword Args:
        hidden_size (int): width of the two hidden layers. Default 32.
        sparsity (float): weight of the l1 penalty on the edge probabilities. Default 0.5.
        mask_init (float): initial value of every edge logit. Default 1.0.
        weight_decay (float): L2 weight decay of the network's weights (not of the edge logits) in
            :meth:`param_groups`. Default 0.01.
        in_keys, out_keys: as :class:`~torchrl_grader.modules.NodeWorldModelBase`.

    Examples:
        >>> import torch
        >>> from torchrl_grader import Node, NodeLayout
        >>> from torchrl_grader.modules.baselines import SoftMaskWorldModel
        >>> layout = NodeLayout([Node("a", 3), Node("v", 2, "continuous")], [Node("u", 4)])
        >>> model = SoftMaskWorldModel(layout, hidden_size=16)
        >>> obs = torch.cat([torch.eye(3)[[0, 2]], torch.randn(2, 2)], -1)
        >>> model.forward_params(obs, torch.eye(4)[[1, 3]]).shape  # [B, M, O]
        torch.Size([2, 2, 4])
        >>> model.graph_estimate().num_edges  # every edge starts present
        6
    """

    def __init__(
        self,
        layout: NodeLayout,
        *,
        hidden_size: int = 32,
        sparsity: float = 0.5,
        mask_init: float = 1.0,
        weight_decay: float = 1e-2,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_keys: Sequence[NestedKey] = ("predicted_observation", "predicted_params"),
    ):
        _check(hidden_size, sparsity)
        if not weight_decay >= 0:
            raise ValueError(f"weight_decay must be >= 0, got {weight_decay!r}.")
        super().__init__(layout, sparsity=sparsity, mask_init=mask_init, in_keys=in_keys, out_keys=out_keys)
        self.hidden_size = h = hidden_size
        self.weight_decay = float(weight_decay)
        sources = layout.sources
        starts = [0]
        for nd in sources:
            starts.append(starts[-1] + nd.size)
        d = starts[-1]
        src_of_dim = torch.tensor([i for i, nd in enumerate(sources) for _ in range(nd.size)], dtype=torch.long)
        roles, slot = self.adjacency.roles, self.adjacency.slot
        # Row of the slot's first weight matrix that each flat input dim uses for each target: the
        # same offset inside the block of the source it stands for (tied instances swap blocks).
        local = torch.arange(d) - torch.tensor(starts[:-1])[src_of_dim]
        role_dim = torch.tensor(starts[:-1])[roles[:, src_of_dim]] + local  # [M, D]
        self.register_buffer("_w1_rows", slot[:, None] * d + role_dim, persistent=False)
        self.register_buffer("_src_of_dim", src_of_dim, persistent=False)
        self._num_sources = len(sources)
        t = int(slot.max()) + 1
        self.w1 = nn.Parameter(_uniform((t, d, h), d))
        self.b1 = nn.Parameter(_uniform((t, 1, h), d))
        self.w2 = nn.Parameter(_uniform((t, h, h), h))
        self.b2 = nn.Parameter(_uniform((t, 1, h), h))
        self.w3 = nn.Parameter(_uniform((t, h, self.out_width), h))
        self.b3 = nn.Parameter(_uniform((t, 1, self.out_width), h))

    def forward_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        batch_shape = observation.shape[:-1]
        raw = observation.reshape(-1, observation.shape[-1])
        x = torch.cat(self.normalize_inputs(raw, action.reshape(-1, action.shape[-1]).to(raw.dtype)), -1)
        slot = self.adjacency.slot
        mask = self.edge_probabilities().T[:, self._src_of_dim]  # [M, D]
        # Unit-norm weights per (slot, source block, hidden unit): a block's input scale is its mask
        # entry alone, and tanh makes a small scale a real loss (a shrunk input is only seen
        # linearly), so the network cannot undo a shrinking mask by growing its weights.
        norm = self.w1.new_zeros(self.w1.shape[0], self._num_sources, self.hidden_size)
        norm = norm.index_add(1, self._src_of_dim, self.w1.square()).clamp_min(1e-12).sqrt()
        w1 = self.w1 / norm.index_select(1, self._src_of_dim)
        w1 = w1.reshape(-1, self.hidden_size)[self._w1_rows] * mask[..., None]  # [M, D, H]
        hid = torch.tanh(torch.matmul(x, w1) + self.b1[slot])  # [M, B, H]
        hid = torch.relu(torch.baddbmm(self.b2[slot], hid, self.w2[slot]))
        out = torch.baddbmm(self.b3[slot], hid, self.w3[slot])  # [M, B, O]
        out = self.denormalize_params(out.transpose(0, 1), raw)  # identity before set_normalization
        return out.reshape(*batch_shape, self.layout.num_state, self.out_width)

    def param_groups(self, lr: float) -> list[dict]:
        """The network's weights with ``weight_decay``, the edge logits without it."""
        logits = self.adjacency.logits
        rest = [p for p in self.parameters() if p is not logits]
        return [{"params": rest, "lr": lr, "weight_decay": self.weight_decay},
                {"params": [logits], "lr": lr, "weight_decay": 0.0}]

    @property
    def _d_in(self) -> int:
        return self._src_of_dim.shape[0]


class ScoreWorldModel(_SoftMaskBase):
    """GRADER's per-node GRU model over all sources, gated by a learned soft adjacency (DCDI-style).

    For target ``j`` (paper Eq. 6 with every source as a candidate parent)::

        h_0 = g_jj E_j(s_j)
        h_l = GRU_j(g_{p_l j} E_{p_l}(x_{p_l}), h_{l-1})   for every other source p_1, p_2, ...
        s_j' ~ D_j(h_L)

    ``E_i`` is one encoder per source (a value embedding for a categorical node, ``Linear`` for a
    continuous one, then ``tanh``), ``GRU_j`` and ``D_j`` one per target, sources in canonical order.
    The gate ``g_ij``:

    * in training (module in training mode, gradients enabled): a straight-through Gumbel-sigmoid
      sample, one per transition and edge: the forward value is the hard 0/1 sample of
      ``Bernoulli(sigmoid(logit))`` (logistic noise, ``temperature``), the gradient that of the
      relaxed sample. Hard samples, so the model always sees the binary gates it is evaluated
      with;
    * at prediction (planning, evaluation): the thresholded graph ``sigmoid(logit) > 0.5``, the one
      :meth:`graph_estimate` reports, so the planner uses exactly the structure whose SHD is
      measured.

    All targets run batched (``bmm`` over per-target weights); the only Python loop is over the
    ``M + N - 1`` source steps of the recursion.

    Args:
        layout (NodeLayout): state and action nodes.

    Keyword Args:
        hidden_size (int): embedding and GRU width. Default 32.
        sparsity (float): weight of the l1 penalty on the edge probabilities. Default 0.5.
        mask_init (float): initial value of every edge logit (probability ``sigmoid(mask_init)``).
            Default 1.0.
        temperature (float): temperature of the Gumbel-sigmoid relaxation. Default 1.0.
        in_keys, out_keys: as :class:`~torchrl_grader.modules.NodeWorldModelBase`.

    Examples:
        >>> import torch
        >>> from torchrl_grader import Node, NodeLayout
        >>> from torchrl_grader.modules.baselines import ScoreWorldModel
        >>> layout = NodeLayout([Node("a", 3), Node("v", 2, "continuous")], [Node("u", 4)])
        >>> model = ScoreWorldModel(layout, hidden_size=16)
        >>> obs = torch.cat([torch.eye(3)[[0, 2]], torch.randn(2, 2)], -1)
        >>> model.forward_params(obs, torch.eye(4)[[1, 3]]).shape  # [B, M, O]
        torch.Size([2, 2, 4])
        >>> sorted(model.auxiliary_losses(None))
        ['loss_sparsity']
    """

    def __init__(
        self,
        layout: NodeLayout,
        *,
        hidden_size: int = 32,
        sparsity: float = 0.5,
        mask_init: float = 1.0,
        temperature: float = 1.0,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_keys: Sequence[NestedKey] = ("predicted_observation", "predicted_params"),
    ):
        _check(hidden_size, sparsity)
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature!r}.")
        super().__init__(layout, sparsity=sparsity, mask_init=mask_init, in_keys=in_keys, out_keys=out_keys)
        self.hidden_size = h = hidden_size
        self.temperature = float(temperature)
        sources = layout.sources
        s, m = len(sources), layout.num_state
        canon = layout.canonical_index()
        # Encoders: one weight row per flat input dim of a canonical source (a categorical block is
        # one-hot, so its rows are the value embeddings); tied sources use their type's rows.
        starts = [0]
        for nd in sources:
            starts.append(starts[-1] + nd.size)
        d = starts[-1]
        src_of_dim = [i for i, nd in enumerate(sources) for _ in range(nd.size)]
        row_of_dim = [starts[canon[i]] + (dim - starts[i]) for dim, i in enumerate(src_of_dim)]
        self.enc_weight = nn.Parameter(_uniform((d, h), 1))
        self.enc_bias = nn.Parameter(_uniform((s, h), 1))
        self.register_buffer("_src_of_dim", torch.tensor(src_of_dim, dtype=torch.long), persistent=False)
        self.register_buffer("_row_of_dim", torch.tensor(row_of_dim, dtype=torch.long), persistent=False)
        self.register_buffer("_canon", torch.tensor(canon, dtype=torch.long), persistent=False)
        # Input sequence of each target: every other source, ordered as its type's first instance
        # orders them (by canonical index, then index), mapped through the target's roles.
        roles, slot = self.adjacency.roles, self.adjacency.slot
        first_of_slot = {int(slot[j]): j for j in reversed(range(m))}
        seq = []
        for j in range(m):
            c = first_of_slot[int(slot[j])]
            order = sorted((i for i in range(s) if i != c), key=lambda i: (canon[i], i))
            seq.append(roles[j, order])
        self.register_buffer("_seq", torch.stack(seq) if s > 1 else torch.zeros(m, 0, dtype=torch.long),
                             persistent=False)  # [M, S - 1]
        t = int(slot.max()) + 1
        self.weight_ih = nn.Parameter(_uniform((t, h, 3 * h), h))
        self.weight_hh = nn.Parameter(_uniform((t, h, 3 * h), h))
        self.bias_ih = nn.Parameter(_uniform((t, 1, 3 * h), h))
        self.bias_hh = nn.Parameter(_uniform((t, 1, 3 * h), h))
        self.dec_weight = nn.Parameter(_uniform((t, h, self.out_width), h))
        self.dec_bias = nn.Parameter(_uniform((t, 1, self.out_width), h))

    def gates(self, batch: int) -> torch.Tensor:
        """Gates ``[B or 1, S, M]``: straight-through samples in training, else the thresholded graph."""
        logits = self.adjacency.edge_logits()
        if self.training and torch.is_grad_enabled():
            u = torch.rand(batch, *logits.shape, device=logits.device).clamp_(1e-6, 1 - 1e-6)
            soft = torch.sigmoid((logits + torch.log(u) - torch.log1p(-u)) / self.temperature)
            return soft + ((soft > 0.5).to(soft.dtype) - soft).detach()
        return (logits > 0).to(logits.dtype)[None]

    def forward_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        batch_shape = observation.shape[:-1]
        m, h = self.layout.num_state, self.hidden_size
        raw = observation.reshape(-1, observation.shape[-1])
        x = torch.cat(self.normalize_inputs(raw, action.reshape(-1, action.shape[-1]).to(raw.dtype)), -1)
        b, s = x.shape[0], self._canon.shape[0]
        # Block-diagonal encoder: [D, S * H], one matmul embeds every source.
        enc = x.new_zeros(x.shape[1], s, h)
        enc[torch.arange(x.shape[1], device=x.device), self._src_of_dim] = self.enc_weight[self._row_of_dim]
        emb = torch.tanh((x @ enc.view(x.shape[1], s * h)).view(b, s, h) + self.enc_bias[self._canon])  # [B, S, H]
        gates = self.gates(b)  # [B', S, M]
        targets = torch.arange(m, device=x.device)
        slot = self.adjacency.slot
        w_ih, w_hh = self.weight_ih[slot], self.weight_hh[slot]
        b_ih, b_hh = self.bias_ih[slot], self.bias_hh[slot]
        hcur = (emb[:, :m] * gates[:, targets, targets, None]).transpose(0, 1)  # [M, B, H]
        for step in range(self._seq.shape[1]):
            src = self._seq[:, step]  # [M]
            inp = (emb[:, src] * gates[:, src, targets, None]).transpose(0, 1)  # [M, B, H]
            gi = torch.baddbmm(b_ih, inp, w_ih)
            gh = torch.baddbmm(b_hh, hcur, w_hh)
            i_r, i_z, i_n = gi.chunk(3, -1)
            h_r, h_z, h_n = gh.chunk(3, -1)
            r, z = torch.sigmoid(i_r + h_r), torch.sigmoid(i_z + h_z)
            hcur = torch.lerp(torch.tanh(i_n + r * h_n), hcur, z)
        out = torch.baddbmm(self.dec_bias[slot], hcur, self.dec_weight[slot])  # [M, B, O]
        out = self.denormalize_params(out.transpose(0, 1), raw)  # identity before set_normalization
        return out.reshape(*batch_shape, m, self.out_width)


def _uniform(shape, fan_in: int) -> torch.Tensor:
    bound = 1.0 / math.sqrt(fan_in)
    return torch.empty(*shape).uniform_(-bound, bound)
