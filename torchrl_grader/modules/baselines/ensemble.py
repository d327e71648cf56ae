"""PETS's world model (Chua et al., NeurIPS 2018): an ensemble of probabilistic MLPs on the flat
state and action, for the paper's PETS baseline (GRADER, Sec. 5.1)."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import NestedKey
from torch import nn

from ...graph import NodeLayout
from ..base import LOG_STD_MAX, LOG_STD_MIN, NodeWorldModelBase
from ._common import param_masks, soft_bound_log_std

__all__ = ["EnsembleWorldModel"]


class EnsembleWorldModel(NodeWorldModelBase):
    """Ensemble of ``E`` probabilistic MLPs reading the whole flat ``[observation, action]``.

    Every member is an MLP with ``num_layers`` hidden layers of ``hidden_size`` units (SiLU, the
    "swish" of PETS) whose output layer gives the node parameters of the
    :class:`~torchrl_grader.modules.NodeWorldModelBase` convention: ``K`` logits per categorical
    node, ``d`` means and ``d`` log-stds per continuous node. As in PETS, a continuous node's mean
    is predicted as a change of its current value (``s + delta``) and its log-std is bounded
    smoothly to ``[LOG_STD_MIN, LOG_STD_MAX]``. After
    :meth:`~torchrl_grader.modules.NodeWorldModelBase.set_normalization` (the recipe calls it before
    every fit on layouts with continuous nodes, ``model.normalize``) the inputs are standardised and
    ``delta`` is predicted in units of the buffer's ``std(next - current)``, as PETS normalises.

    All members run as one batched computation: the weights of layer ``l`` are one
    ``[E, in, out]`` tensor and the layer is one ``baddbmm``.

    **Training** (:meth:`member_params`, ``[E, *B, M, O]``): every member is fitted to its own
    likelihood on the same mini-batches (:class:`~torchrl_grader.CausalWorldModelLoss` sums the
    members' negative log-likelihoods). Members differ by their independent random initialisation
    only, not by bootstrap resampling: the loss hands every member the same targets, and deep
    ensembles get their diversity from the initialisation alone (Lakshminarayanan et al., 2017),
    while bootstrapping throws away about a third of each member's data in the small buffers used
    here (4000 transitions on Chemistry).

    **Prediction and planning** (:meth:`forward_params`, ``[*B, M, O]``): moment matching, not
    trajectory sampling. PETS's TS-inf keeps one member per particle for a whole imagined rollout,
    which needs per-particle state that the stateless :class:`~torchrl_grader.CausalModelEnv`
    does not carry; TS-1 (a fresh random member per step) would make the imagined rollouts random
    while the model env is documented and seeded as deterministic, and the predicted observation is
    the one-hot argmax / mean anyway. So the members are merged into one predictive distribution:

    * categorical node: the logits are the log of the mean of the members' softmaxes (the mixture's
      log-probabilities, so its argmax is the ensemble's vote weighted by confidence);
    * continuous node: the mixture mean ``mean_e mu_e`` and the total-variance log-std
      ``0.5 log(mean_e sigma_e^2 + var_e mu_e)`` (aleatoric plus epistemic spread).

    **Tied node types** (``layout.tied``, the composition settings Unlock-C, Crash-C, ...): they are
    ignored. An MLP on the flat vector has one input column and one output head per instance, so
    the second instance of a type is its own, separately learned function of the whole flat vector;
    in the composition settings that instance is absent (constant) during training, so its test-time
    prediction is whatever the untrained head extrapolates. The model runs on these layouts (the
    paper reports PETS on them) but cannot generalise to a new instance; that is the point of the
    comparison.

    Args:
        layout (NodeLayout): state and action nodes.

    Keyword Args:
        hidden_size (int): width of every hidden layer. Default 32 (the paper's PETS on Chemistry
            and Stack; 64 on Unlock, 128 on Crash).
        num_layers (int): number of hidden layers. Default 2.
        ensemble_size (int): number of members ``E``. Default 5.
        in_keys (sequence of NestedKey): flat observation and action. Default
            ``["observation", "action"]``.
        out_keys (sequence of NestedKey): predicted next observation and the raw prediction
            parameters. Default ``["predicted_observation", "predicted_params"]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import Node, NodeLayout
        >>> from torchrl_grader.modules.baselines import EnsembleWorldModel
        >>> layout = NodeLayout([Node("a", 3), Node("v", 2, "continuous")], [Node("u", 4)])
        >>> model = EnsembleWorldModel(layout, hidden_size=16, ensemble_size=3)
        >>> obs = torch.cat([torch.eye(3)[[0]], torch.randn(1, 2)], -1).expand(8, 5)
        >>> td = TensorDict({"observation": obs, "action": torch.eye(4)[[2]].expand(8, 4)}, [8])
        >>> model(td)["predicted_params"].shape  # [batch, M, O]: O = max(3 logits, 2 + 2)
        torch.Size([8, 2, 4])
        >>> model.member_params(obs, td["action"]).shape
        torch.Size([3, 8, 2, 4])
    """

    def __init__(
        self,
        layout: NodeLayout,
        *,
        hidden_size: int = 32,
        num_layers: int = 2,
        ensemble_size: int = 5,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_keys: Sequence[NestedKey] = ("predicted_observation", "predicted_params"),
    ):
        super().__init__(layout, in_keys=in_keys, out_keys=out_keys)
        for name, value in (("hidden_size", hidden_size), ("num_layers", num_layers), ("ensemble_size", ensemble_size)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}.")
        self.hidden_size = hidden_size
        self.num_layers = num_layers
        self.ensemble_size = e = ensemble_size
        m, o = layout.num_state, self.out_width
        widths = [layout.state_dim + layout.action_dim] + [hidden_size] * num_layers + [m * o]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(widths[:-1], widths[1:]):
            # nn.Linear's default init, drawn independently per member: the members' only difference.
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(e, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(e, 1, fan_out).uniform_(-bound, bound)))
        masks = param_masks(layout, o)
        for name in ("logit", "log_std", "mean_col"):
            self.register_buffer(f"_{name}", masks[name], persistent=False)
        # Column of the flat observation that each mean entry adds to (its node's current value),
        # or the zero column that :meth:`member_params` appends, for every other entry.
        resid = torch.full((m, o), layout.state_dim, dtype=torch.long)
        for j, (nd, sl) in enumerate(zip(layout.state, layout.state_slices())):
            if not nd.is_categorical:
                resid[j, :nd.size] = torch.arange(sl.start, sl.stop)
        self.register_buffer("_resid_col", resid.flatten(), persistent=False)
        self._has_cont = not all(nd.is_categorical for nd in layout.state)

    def member_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Every member's prediction parameters, ``[E, *B, M, O]``."""
        batch_shape = observation.shape[:-1]
        obs = observation.reshape(-1, observation.shape[-1])
        x = torch.cat(self.normalize_inputs(obs, action.reshape(-1, action.shape[-1]).to(obs.dtype)), -1)
        w, b = self.weights, self.biases
        h = nn.functional.silu(torch.matmul(x, w[0]) + b[0])  # [E, B, H]: x broadcast to every member
        for layer in range(1, len(w) - 1):
            h = nn.functional.silu(torch.baddbmm(b[layer], h, w[layer]))
        out = torch.baddbmm(b[-1], h, w[-1]).view(self.ensemble_size, obs.shape[0], *self._logit.shape)
        if self._has_cont:
            resid = torch.cat([obs, obs.new_zeros(obs.shape[0], 1)], -1).index_select(1, self._resid_col)
            # out_scale / out_shift: 1 / 0 until set_normalization, then the buffer's change statistics
            out = torch.where(self._log_std, soft_bound_log_std(out + self.out_shift),
                              torch.addcmul(resid.view_as(out[0]), out, self.out_scale))
        return out.view(self.ensemble_size, *batch_shape, *self._logit.shape)

    def forward_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The members' moment-matched prediction parameters, ``[*B, M, O]`` (see the class docstring)."""
        params = self.member_params(observation, action)
        if self.ensemble_size == 1:
            return params[0]
        # Mixture log-probabilities log(mean_e softmax(logits_e)). The softmax is spelt out: on a
        # CPU, softmax / logsumexp over a last dimension of a few entries are several times slower
        # than these elementwise ops (planning calls this on thousands of rows per imagined step).
        # Padding logits get -1e9, not -inf, so the all-padding rows of continuous nodes stay finite
        # (they are replaced below); the clamp keeps padding logits finite too.
        logits = params.masked_fill(~self._logit, -1e9)
        e = torch.exp(logits - logits.amax(-1, keepdim=True))
        logits = (e / e.sum(-1, keepdim=True)).mean(0).clamp_min(torch.finfo(e.dtype).tiny).log()
        if not self._has_cont:
            return logits
        mean = params.mean(0)
        # Total variance of the mixture, at every log-std entry: the members' mean variance plus
        # the variance of their means (read from the matching mean column).
        spread = params.var(0, correction=0)
        spread = spread.gather(-1, self._mean_col.expand_as(spread))
        # exp only of log-std entries: large logits would overflow, and an inf in the branch that
        # ``where`` drops still turns its gradient into NaN.
        total = torch.exp(2 * params.masked_fill(~self._log_std, 0.0)).mean(0) + spread
        log_std = (0.5 * total.clamp_min(1e-12).log()).clamp(LOG_STD_MIN, LOG_STD_MAX)
        return torch.where(self._logit, logits, torch.where(self._log_std, log_std, mean))
