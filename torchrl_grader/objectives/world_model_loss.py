"""Negative log-likelihood of the causal world model (paper Eq. 6: maximise log p(s^{t+1} | s^t, a^t, G))."""
from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from ..modules.base import LOG_STD_MAX as _LOG_STD_MAX
from ..modules.base import LOG_STD_MIN as _LOG_STD_MIN
from ..modules.base import NodeWorldModelBase

__all__ = ["CausalWorldModelLoss"]


class CausalWorldModelLoss(LossModule):
    """Per-node negative log-likelihood of the true next state under a node world model.

    Categorical nodes contribute their cross-entropy, continuous nodes their Gaussian negative
    log-likelihood; each is summed over nodes and over ensemble members
    (:meth:`~torchrl_grader.modules.NodeWorldModelBase.member_params`; one for GRADER's model) and
    averaged over the batch. The input tensordict is never modified.

    Writes ``"loss_categorical"`` (when the layout has categorical nodes), ``"loss_gaussian"`` (when it
    has continuous ones), every term of the model's
    :meth:`~torchrl_grader.modules.NodeWorldModelBase.auxiliary_losses` (e.g. ``"loss_sparsity"``)
    and, detached, ``"node_accuracy"`` (share of categorical node values predicted exactly, by the
    model's aggregate prediction).

    Args:
        world_model (NodeWorldModelBase): the model to train (:class:`CausalWorldModel` or a
            baseline's).

    Keyword Args:
        target_key (NestedKey): the true next observation. Default ``("next", "observation")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalGraph, CausalWorldModel, CausalWorldModelLoss, Node, NodeLayout
        >>> layout = NodeLayout([Node("a", 3)], [Node("u", 3)])
        >>> model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8)
        >>> onehot = torch.eye(3)
        >>> data = TensorDict({"observation": onehot[[0, 1]], "action": onehot[[2, 2]],
        ...                    ("next", "observation"): onehot[[2, 2]]}, [2])
        >>> sorted(CausalWorldModelLoss(model)(data).keys())
        ['loss_categorical', 'node_accuracy']
    """

    def __init__(self, world_model: NodeWorldModelBase, *, target_key: NestedKey = ("next", "observation")):
        super().__init__()
        if not isinstance(world_model, NodeWorldModelBase):
            raise TypeError(
                f"CausalWorldModelLoss expects a node world model (CausalWorldModel or another "
                f"NodeWorldModelBase), got {type(world_model).__name__}."
            )
        self.world_model = world_model
        self.target_key = target_key
        layout = world_model.layout
        self._cat = [j for j, nd in enumerate(layout.state) if nd.is_categorical]
        self._cont = [j for j, nd in enumerate(layout.state) if not nd.is_categorical]

    @property
    def in_keys(self):
        return [*self.world_model.in_keys, self.target_key]

    @property
    def out_keys(self):
        keys = (["loss_categorical"] if self._cat else []) + (["loss_gaussian"] if self._cont else [])
        return keys + (["node_accuracy"] if self._cat else [])

    def _terms(self, tensordict: TensorDictBase):
        """Per-member, per-sample terms: ``ce`` ``[E, B, Mc]`` (or None), ``nll`` ``[E, B, Mn]`` (or
        None), and the categorical ``logits`` and ``labels`` (or None)."""
        model = self.world_model
        obs = tensordict.get(model.in_keys[0])
        act = tensordict.get(model.in_keys[1])
        target = tensordict.get(self.target_key)
        model.layout.check_widths(obs, act, target)
        params = model.member_params(obs, act)  # [E, *B, M, O]
        e = params.shape[0]
        params = params.reshape(e, -1, *params.shape[-2:])
        target = target.reshape(-1, target.shape[-1])
        blocks = torch.split(target, [nd.size for nd in model.layout.state], dim=-1)
        ce = nll = logits = labels = None
        if self._cat:
            idx = torch.tensor(self._cat, device=params.device)
            logits = params[:, :, idx]  # [E, B, Mc, O]
            logits = logits.masked_fill(~model.out_valid[idx], -1e9)
            labels = torch.stack([blocks[j].argmax(-1) for j in self._cat], -1)  # [B, Mc]
            ce = nn.functional.cross_entropy(
                logits.flatten(0, 1).transpose(1, 2), labels.repeat(e, 1), reduction="none"
            ).view(e, -1, len(self._cat))
        if self._cont:
            terms = []
            for j in self._cont:
                d = model.layout.state[j].size
                mean, log_std = params[:, :, j, :d], params[:, :, j, d:2 * d].clamp(_LOG_STD_MIN, _LOG_STD_MAX)
                z = (blocks[j] - mean) * torch.exp(-log_std)
                terms.append((0.5 * z.pow(2) + log_std + 0.5 * math.log(2 * math.pi)).sum(-1))
            nll = torch.stack(terms, -1)  # [E, B, Mn]
        return ce, nll, logits, labels

    def node_losses(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Per-transition, per-node loss ``[B, M]`` (``B``: the flattened batch; state-node order):
        the cross-entropy of a categorical node, the Gaussian negative log-likelihood of a
        continuous one, summed over ensemble members. The mean over ``B`` of its sum over nodes is
        ``loss_categorical + loss_gaussian`` of :meth:`forward`; auxiliary losses are not included.
        Used to find the transitions a model fits worst
        (:class:`~torchrl_grader.trainers.HardExampleReplayHook`).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl_grader import CausalGraph, CausalWorldModel, CausalWorldModelLoss, Node, NodeLayout
            >>> layout = NodeLayout([Node("a", 3), Node("b", 1, kind="continuous")], [Node("u", 3)])
            >>> model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8)
            >>> data = TensorDict({"observation": torch.zeros(5, 4), "action": torch.zeros(5, 3),
            ...                    ("next", "observation"): torch.zeros(5, 4)}, [5])
            >>> CausalWorldModelLoss(model).node_losses(data).shape
            torch.Size([5, 2])
        """
        ce, nll, _, _ = self._terms(tensordict)
        b = (ce if ce is not None else nll).shape[1]
        out = torch.zeros(b, self.world_model.layout.num_state, device=(ce if ce is not None else nll).device)
        if ce is not None:
            out[:, self._cat] = ce.sum(0)
        if nll is not None:
            out[:, self._cont] = nll.sum(0)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        model = self.world_model
        ce, nll, logits, labels = self._terms(tensordict)
        e = (ce if ce is not None else nll).shape[0]
        out = TensorDict({}, batch_size=[])
        if ce is not None:
            out.set("loss_categorical", ce.sum(-1).mean() * e)
            with torch.no_grad():
                pred = logits.softmax(-1).mean(0).argmax(-1) if e > 1 else logits[0].argmax(-1)
                out.set("node_accuracy", (pred == labels).float().mean())
        if nll is not None:
            out.set("loss_gaussian", nll.sum(-1).sum(0).mean())
        for key, value in model.auxiliary_losses(tensordict).items():
            if not key.startswith("loss_"):
                raise ValueError(f"{type(model).__name__}.auxiliary_losses() returned {key!r}; keys must start with 'loss_'.")
            out.set(key, value)
        return out
