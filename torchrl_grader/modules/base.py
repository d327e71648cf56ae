"""What every node-factored world model shares, so that the loss, the model env and the planners
work with GRADER's :class:`~torchrl_grader.CausalWorldModel` and with the baselines alike.

A node world model maps a flat observation and a flat action (laid out as a
:class:`~torchrl_grader.NodeLayout`) to *prediction parameters* ``[*B, M, O]``: for each of the ``M``
state nodes, ``K`` logits (categorical node of size ``K``) or ``d`` means followed by ``d`` log-stds
(continuous node of size ``d``), padded to the widest node ``O``. From that one convention follow

* the training loss (:class:`~torchrl_grader.CausalWorldModelLoss`: cross-entropy / Gaussian NLL per
  node, plus whatever :meth:`NodeWorldModelBase.auxiliary_losses` adds: a sparsity penalty, a
  mutual-information term, ...);
* the predicted next observation (:meth:`NodeWorldModelBase.params_to_observation`: one-hot argmax
  / Gaussian mean), which :class:`~torchrl_grader.CausalModelEnv` steps and the planners search.

Subclasses implement :meth:`forward_params`; an ensemble also overrides :meth:`member_params` so
that every member is trained on its own likelihood.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ..graph import CausalGraph, NodeLayout

__all__ = ["NodeWorldModelBase", "LOG_STD_MIN", "LOG_STD_MAX"]

LOG_STD_MIN, LOG_STD_MAX = -7.0, 2.0


class NodeWorldModelBase(TensorDictModuleBase):
    """Base class of the node-factored world models (GRADER's and the baselines').

    Args:
        layout (NodeLayout): state and action nodes.

    Keyword Args:
        in_keys (sequence of NestedKey): flat observation and action. Default
            ``["observation", "action"]``.
        out_keys (sequence of NestedKey): predicted next observation in the flat layout and the raw
            prediction parameters. Default ``["predicted_observation", "predicted_params"]``.

    Subclasses implement :meth:`forward_params`. Optional hooks: :meth:`member_params` (ensembles),
    :meth:`auxiliary_losses` (regularisers added to the likelihood by the loss module) and
    :meth:`graph_estimate` (a model that learns its own structure reports it as a
    :class:`~torchrl_grader.CausalGraph`, so that its SHD can be measured like GRADER's).

    Examples:
        A linear model for one categorical node; the loss, :class:`~torchrl_grader.CausalModelEnv`
        and the planners accept it like GRADER's model:

        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalWorldModelLoss, Node, NodeLayout
        >>> from torchrl_grader.modules import NodeWorldModelBase
        >>> class Linear(NodeWorldModelBase):
        ...     def __init__(self, layout):
        ...         super().__init__(layout)
        ...         self.net = torch.nn.Linear(layout.state_dim + layout.action_dim, layout.num_state * self.out_width)
        ...     def forward_params(self, observation, action):
        ...         out = self.net(torch.cat([observation, action], -1))
        ...         return out.unflatten(-1, (self.layout.num_state, self.out_width))
        >>> layout = NodeLayout([Node("a", 3)], [Node("u", 3)])
        >>> model = Linear(layout)
        >>> obs = torch.eye(3)[[0, 1]]
        >>> model.predict(obs, torch.eye(3)[[2, 2]]).shape
        torch.Size([2, 3])
        >>> data = TensorDict({"observation": obs, "action": torch.eye(3)[[2, 2]], ("next", "observation"): obs}, [2])
        >>> sorted(CausalWorldModelLoss(model)(data).keys())
        ['loss_categorical', 'node_accuracy']
    """

    def __init__(
        self,
        layout: NodeLayout,
        *,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_keys: Sequence[NestedKey] = ("predicted_observation", "predicted_params"),
    ):
        super().__init__()
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)
        if len(self.in_keys) != 2 or len(self.out_keys) != 2:
            raise ValueError(f"{type(self).__name__} takes 2 in_keys (observation, action) and 2 out_keys.")
        self.layout = layout
        self._out_sizes = [nd.size if nd.is_categorical else 2 * nd.size for nd in layout.state]
        self._o = max(self._out_sizes)
        out_valid = torch.zeros(layout.num_state, self._o, dtype=torch.bool)
        for j, o in enumerate(self._out_sizes):
            out_valid[j, :o] = True
        self.register_buffer("_out_valid", out_valid, persistent=False)
        self._obs_runs = _runs(layout.state)
        self._act_runs = _runs(layout.action)
        self._has_continuous = any(not nd.is_categorical for nd in layout.state + layout.action)
        # Continuous-node normalization (``set_normalization``; identity until it is called):
        # inputs ``x * in_scale + in_shift`` (1 and 0 on categorical dims, so one-hot blocks stay
        # one-hot), and for continuous targets the mean is ``current + out_scale * raw`` (a residual
        # on the node's current value) and the log-std ``raw + log(out_scale)`` (``out_shift``).
        # Persistent, so ``model.pt`` and checkpoints carry them.
        m, o = layout.num_state, self._o
        self.register_buffer("normalized", torch.zeros((), dtype=torch.bool))
        self.register_buffer("in_scale_obs", torch.ones(layout.state_dim))
        self.register_buffer("in_shift_obs", torch.zeros(layout.state_dim))
        self.register_buffer("in_scale_act", torch.ones(layout.action_dim))
        self.register_buffer("in_shift_act", torch.zeros(layout.action_dim))
        self.register_buffer("out_scale", torch.ones(m, o))
        self.register_buffer("out_shift", torch.zeros(m, o))
        # Where each continuous target's mean entry reads its current value in the flat observation
        # (``state_dim``, a zero pad column, for every other entry).
        cur = torch.full((m, o), layout.state_dim, dtype=torch.long)
        mean_col = torch.zeros(m, o, dtype=torch.bool)
        for j, (nd, sl) in enumerate(zip(layout.state, layout.state_slices())):
            if not nd.is_categorical:
                cur[j, :nd.size] = torch.arange(sl.start, sl.stop)
                mean_col[j, :nd.size] = True
        self.register_buffer("_norm_current", cur, persistent=False)
        self.register_buffer("_norm_mean", mean_col, persistent=False)

    @property
    def out_width(self) -> int:
        """``O``: the width of the prediction parameters of the widest node."""
        return self._o

    @property
    def out_valid(self) -> torch.Tensor:
        """``[M, O]`` boolean mask of the meaningful entries of the prediction parameters."""
        return self._out_valid

    def forward_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Prediction parameters ``[*B, M, O]`` of the next state (see the module docstring)."""
        raise NotImplementedError

    def member_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Parameters ``[E, *B, M, O]`` whose likelihoods are summed in training (``E`` ensemble
        members; a single model returns ``E = 1``)."""
        return self.forward_params(observation, action).unsqueeze(0)

    def auxiliary_losses(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """Extra loss terms (e.g. ``{"loss_sparsity": ...}``), added by the loss module to the
        likelihood. Called after :meth:`member_params` on the same batch (``tensordict``, which
        may carry extra keys such as an environment index), so a model may use what it cached
        there. Keys must start with ``"loss_"``."""
        return {}

    _NORMALIZATION = ("normalized", "in_scale_obs", "in_shift_obs", "in_scale_act", "in_shift_act",
                      "out_scale", "out_shift")

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):
        # State dicts saved before continuous-node normalization existed have none of its buffers:
        # they load as an unnormalized model (what they were), not as an error.
        absent = [prefix + k for k in self._NORMALIZATION if prefix + k not in state_dict]
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)
        if len(absent) == len(self._NORMALIZATION):
            for k in absent:
                if k in missing_keys:
                    missing_keys.remove(k)

    @property
    def is_normalized(self) -> bool:
        """Whether :meth:`set_normalization` has been called on a layout with continuous nodes."""
        return self._has_continuous and bool(self.normalized)

    @torch.no_grad()
    def set_normalization(self, observation: torch.Tensor, action: torch.Tensor,
                          next_observation: torch.Tensor, *, min_std: float = 1e-3) -> None:
        """Normalize the continuous nodes by statistics of transitions ``[B, *]`` (e.g. the replay
        buffer's): every continuous input dimension to zero mean and unit variance, and every
        continuous target predicted as a residual, ``next = current + std(next - current) * raw``,
        with its log-std shifted by ``log std(next - current)``. Standard practice for continuous
        world models (PETS, MBPO): raw positions in metres saturate the encoders, and the change of
        a state is easier to learn than the state. Categorical nodes are untouched, and so is
        everything until this is called; call it again as data arrive (the recipe does before every
        fit, ``model.normalize``). Standard deviations below ``min_std`` are raised to it (constant
        dimensions). The members of a tied group (``NodeLayout(tied=...)``: instances of one node
        type, which GRADER's model encodes and predicts with one set of weights) share one set of
        statistics, those of all members' rows pooled, leaving out the rows where the member's
        object is absent when the layout declares an ``absent`` marker: per-member statistics of an
        object that is absent from the data (Crash-C's second pedestrian in training) would be a
        constant's, which scales its values at test by ``1 / min_std``. A layout without continuous nodes is left as it is. Every world model of the
        project has it (GRADER's and the baselines'); how a model applies it: :meth:`normalize_inputs`
        and :meth:`denormalize_params` (GRADER's model adds the residual only to a target that reads
        its own value, which GRADER's graphs always let it).

        Examples:
            >>> import torch
            >>> from torchrl_grader import CausalGraph, CausalWorldModel, Node, NodeLayout
            >>> layout = NodeLayout([Node("x", 2, "continuous")], [Node("u", 1, "continuous")])
            >>> model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8)
            >>> obs, act = 100 + 10 * torch.randn(64, 2), torch.randn(64, 1)
            >>> model.set_normalization(obs, act, obs + act)
            >>> bool(model.normalized), model.in_shift_obs.shape
            (True, torch.Size([2]))
        """
        lay = self.layout
        if not self._has_continuous:
            return
        for name, x, width in (("observation", observation, lay.state_dim), ("action", action, lay.action_dim),
                               ("next_observation", next_observation, lay.state_dim)):
            if x.ndim != 2 or x.shape[-1] != width:
                raise ValueError(f"set_normalization: {name} must be [B, {width}], got {tuple(x.shape)}.")
            if x.shape[0] < 2:
                raise ValueError(f"set_normalization needs at least 2 transitions, got {x.shape[0]}.")
        dev = self.in_scale_obs.device
        observation, action, next_observation = (t.to(dev, torch.float32) for t in (observation, action, next_observation))
        pooled = self._tied_rows(observation)
        for nodes, x, scale, shift in ((lay.state, observation, self.in_scale_obs, self.in_shift_obs),
                                       (lay.action, action, self.in_scale_act, self.in_shift_act)):
            start = 0
            for nd in nodes:
                if not nd.is_categorical:
                    block = pooled[nd.name](x) if nd.name in pooled and x is observation else x[:, start:start + nd.size]
                    std = block.std(0).clamp_min(min_std)
                    scale[start:start + nd.size] = 1.0 / std
                    shift[start:start + nd.size] = -block.mean(0) / std
                start += nd.size
        start = 0
        change = next_observation - observation
        for j, nd in enumerate(lay.state):
            if not nd.is_categorical:
                d = nd.size
                block = pooled[nd.name](change) if nd.name in pooled else change[:, start:start + d]
                std = block.std(0).clamp_min(min_std)
                self.out_scale[j, :d] = std
                self.out_shift[j, d:2 * d] = std.log()
            start += nd.size
        self.normalized.fill_(True)

    def _tied_rows(self, observation: torch.Tensor) -> dict:
        """For every continuous member of a tied group, a function of a flat ``[B, state_dim]``
        tensor that returns the group's pooled rows ``[B', d]`` (every member's block, stacked; rows
        of absent objects left out when the layout declares an ``absent`` marker and at least two
        rows remain)."""
        lay = self.layout
        starts = dict(zip(lay.state_names, lay._offsets(lay.state)))
        sizes = {nd.name: nd.size for nd in lay.state}
        kinds = {nd.name: nd.is_categorical for nd in lay.state}
        presence = lay.presence_nodes()
        present = None
        if presence is not None:
            group, value = presence
            present = [observation[:, starts[g]:starts[g] + sizes[g]].argmax(-1) != value for g in group]
        out = {}
        for group in lay.tied:
            if kinds[group[0]]:
                continue
            d = sizes[group[0]]
            keep = None
            if present is not None and len(group) == len(present):
                keep = torch.cat(present)
                if int(keep.sum()) < 2:
                    keep = None

            def rows(x, group=group, d=d, keep=keep):
                block = torch.cat([x[:, starts[g]:starts[g] + d] for g in group], 0)
                return block[keep] if keep is not None else block

            for g in group:
                out[g] = rows
        return out

    def normalize_inputs(self, observation: torch.Tensor, action: torch.Tensor | None = None):
        """``(observation, action)`` with their continuous dims standardised (unchanged before
        :meth:`set_normalization`); ``action`` may be ``None``."""
        if not self.is_normalized:
            return observation, action
        observation = torch.addcmul(self.in_shift_obs, observation, self.in_scale_obs)
        if action is not None:
            action = torch.addcmul(self.in_shift_act, action.to(observation.dtype), self.in_scale_act)
        return observation, action

    def denormalize_params(self, params: torch.Tensor, observation: torch.Tensor,
                           residual: torch.Tensor | None = None) -> torch.Tensor:
        """Prediction parameters ``[..., B, M, O]`` of a network that read :meth:`normalize_inputs`,
        in the data's units: continuous means ``current + out_scale * raw``, log-stds
        ``raw + out_shift``; logits unchanged. ``observation`` is the raw flat observation ``[B, D]``;
        ``residual`` (``[M]`` bool, default all) says which targets add their current value.
        Identity before :meth:`set_normalization`."""
        if not self.is_normalized:
            return params
        mask = self._norm_mean if residual is None else self._norm_mean & residual[:, None]
        current = torch.nn.functional.pad(observation, (0, 1))[:, self._norm_current]  # [B, M, O]
        current = current * mask.to(params.dtype)
        return torch.addcmul(self.out_shift + current, params, self.out_scale)

    def param_groups(self, lr: float) -> list[dict]:
        """Optimizer parameter groups (the recipe builds one Adam from them). A model with parts
        that need their own learning rate (e.g. a mutual-information estimator) overrides this."""
        return [{"params": list(self.parameters()), "lr": lr}]

    def graph_estimate(self) -> CausalGraph | None:
        """The structure the model has learned, if it learns one (``None`` otherwise)."""
        return None

    def params_to_observation(self, params: torch.Tensor) -> torch.Tensor:
        """Flat next observation from prediction parameters: one-hot argmax / Gaussian mean."""
        blocks, j = [], 0
        for _, count, size, categorical in self._obs_runs:
            p = params[..., j:j + count, :size]
            j += count
            if categorical:
                eye = torch.eye(size, dtype=params.dtype, device=params.device)
                blocks.append(eye.index_select(0, p.argmax(-1).flatten()).view(*p.shape[:-2], count * size))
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
