"""ICIL (Bica et al., NeurIPS 2021, "Invariant causal imitation learning") as a transition model.

GRADER's paper uses ICIL "only for transition model learning": here the imitation policy is gone
and the next state is predicted from the invariant representation. As we read Bica et al.:

* a *causal* encoder ``phi(s)`` shared by all training environments, and one *noise* encoder
  ``psi_e(s)`` per training environment ``e`` (a shared first layer, one output head per
  environment);
* the model of interest reads ``phi`` only: here the next-state prediction ``T([phi(s), a])``;
* ``phi`` and ``psi_e`` together must *reconstruct* the state, ``D([phi(s), psi_e(s)]) ~ s``, so
  what ``phi`` leaves out (environment-specific information) has a place to go;
* the mutual information ``I(phi; psi)`` is estimated by MINE (Belghazi et al. 2018, the
  Donsker-Varadhan bound ``E_joint[T] - log E_marginal[exp T]``, marginal samples by shuffling
  ``psi`` in the batch) and minimised by the encoders, so that ``phi`` carries no
  environment-specific information. The MINE statistics network maximises the bound.

The min-max runs in one backward pass: the features enter the statistics network through a
*gradient reversal* (identity forward, gradient times ``-mi_weight`` backward), and the term
``loss_mine = -MI estimate`` is minimised by everything. The statistics network thus ascends the
bound while the encoders descend it, with one optimizer whose MINE parameter group has its own
learning rate (:meth:`ICILWorldModel.param_groups`). Belghazi et al.'s moving-average correction of
the bound's gradient is not used. ``loss_mine`` logs minus the MI estimate.

The environment of each transition is read from the batch (``"env_index"``, written by
:class:`~torchrl_grader.envs.RoundRobinEnv`).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torch import nn

from ...graph import NodeLayout
from ..base import LOG_STD_MAX, LOG_STD_MIN, NodeWorldModelBase

__all__ = ["ICILWorldModel"]


class ICILWorldModel(NodeWorldModelBase):
    """Transition model on invariant features, with per-environment noise features and MINE.

    Prediction: ``params = T([phi(s), a])`` (MLP ``[H + A -> H -> H -> M * O]``, ReLU), with
    ``phi`` an MLP ``[D_s -> H -> H]``. Training adds, through :meth:`auxiliary_losses`,

    * ``loss_reconstruction``: per-node negative log-likelihood of ``s`` under
      ``D([phi(s), psi_e(s)])`` (times ``reconstruction_weight``), ``e`` the transition's environment;
    * ``loss_mine``: minus the MINE estimate of ``I(phi(s); psi_e(s))``, maximised by the statistics
      network and minimised by the encoders (gradient reversal scaled by ``mi_weight``; see the
      module docstring).

    Args:
        layout (NodeLayout): state and action nodes.

    Keyword Args:
        num_envs (int): number of training environments ``K`` (the paper: 5 Stack / 3 Unlock /
            3 Crash / 5 Chemistry).
        hidden_size (int): width of the encoders, the features and the MLPs. Default 32.
        mine_hidden_size (int): width of the MINE statistics network. Default 32.
        mine_lr (float): learning rate of the MINE parameter group. Default 1e-4 (the paper's).
        mi_weight (float): weight of the mutual-information term for the encoders. Default 1.0.
        reconstruction_weight (float): weight of the reconstruction term. Default 1.0.
        env_index_key (NestedKey): key of the environment index in training batches. Default
            ``"env_index"``.
        in_keys, out_keys: as :class:`~torchrl_grader.modules.NodeWorldModelBase`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalWorldModelLoss, Node, NodeLayout
        >>> from torchrl_grader.modules.baselines import ICILWorldModel
        >>> layout = NodeLayout([Node("a", 3), Node("v", 2, "continuous")], [Node("u", 4)])
        >>> model = ICILWorldModel(layout, num_envs=3, hidden_size=16)
        >>> obs = torch.cat([torch.eye(3)[[0, 2, 1, 1]], torch.randn(4, 2)], -1)
        >>> data = TensorDict({"observation": obs, "action": torch.eye(4)[[1, 3, 0, 0]],
        ...                    ("next", "observation"): obs, "env_index": torch.tensor([[0], [1], [2], [0]])}, [4])
        >>> sorted(CausalWorldModelLoss(model)(data).keys())
        ['loss_categorical', 'loss_gaussian', 'loss_mine', 'loss_reconstruction', 'node_accuracy']
        >>> [g["lr"] for g in model.param_groups(1e-3)]
        [0.001, 0.0001]
    """

    def __init__(
        self,
        layout: NodeLayout,
        *,
        num_envs: int,
        hidden_size: int = 32,
        mine_hidden_size: int = 32,
        mine_lr: float = 1e-4,
        mi_weight: float = 1.0,
        reconstruction_weight: float = 1.0,
        env_index_key: NestedKey = "env_index",
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_keys: Sequence[NestedKey] = ("predicted_observation", "predicted_params"),
    ):
        super().__init__(layout, in_keys=in_keys, out_keys=out_keys)
        for name, value in (("num_envs", num_envs), ("hidden_size", hidden_size), ("mine_hidden_size", mine_hidden_size)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}.")
        for name, value in (("mine_lr", mine_lr), ("mi_weight", mi_weight), ("reconstruction_weight", reconstruction_weight)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}.")
        self.num_envs = num_envs
        self.mine_lr = float(mine_lr)
        self.mi_weight = float(mi_weight)
        self.reconstruction_weight = float(reconstruction_weight)
        self.env_index_key = env_index_key
        h, ds, da, mo = hidden_size, layout.state_dim, layout.action_dim, layout.num_state * self.out_width
        self.phi = nn.Sequential(nn.Linear(ds, h), nn.ReLU(), nn.Linear(h, h))
        self.psi_trunk = nn.Sequential(nn.Linear(ds, h), nn.ReLU())
        bound = 1.0 / math.sqrt(h)
        self.psi_weight = nn.Parameter(torch.empty(num_envs, h, h).uniform_(-bound, bound))
        self.psi_bias = nn.Parameter(torch.empty(num_envs, h).uniform_(-bound, bound))
        self.dynamics = nn.Sequential(nn.Linear(h + da, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, mo))
        self.decoder = nn.Sequential(nn.Linear(2 * h, h), nn.ReLU(), nn.Linear(h, mo))
        self.mine = nn.Sequential(
            nn.Linear(2 * h, mine_hidden_size), nn.ReLU(), nn.Linear(mine_hidden_size, mine_hidden_size), nn.ReLU(),
            nn.Linear(mine_hidden_size, 1),
        )

    def forward_params(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        batch_shape = observation.shape[:-1]
        raw = observation.reshape(-1, observation.shape[-1])
        obs, act = self.normalize_inputs(raw, action.reshape(-1, action.shape[-1]).to(raw.dtype))
        z = torch.cat([self.phi(obs), act], -1)
        out = self.dynamics(z).view(raw.shape[0], self.layout.num_state, self.out_width)
        out = self.denormalize_params(out, raw)  # identity before set_normalization
        return out.reshape(*batch_shape, self.layout.num_state, self.out_width)

    def noise_features(self, observation: torch.Tensor, env_index: torch.Tensor) -> torch.Tensor:
        """``psi_e(s)`` ``[B, H]`` of flat observations ``[B, D_s]`` from environments ``[B]``."""
        trunk = self.psi_trunk(observation)
        return torch.bmm(trunk[:, None, :], self.psi_weight[env_index]).squeeze(1) + self.psi_bias[env_index]

    def mutual_information(self, phi: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
        """MINE's Donsker-Varadhan estimate of ``I(phi; psi)`` on a batch (``psi`` shuffled for the
        product of the marginals)."""
        b = phi.shape[0]
        joint = self.mine(torch.cat([phi, psi], -1)).squeeze(-1)
        perm = torch.randperm(b, device=psi.device)
        marginal = self.mine(torch.cat([phi, psi[perm]], -1)).squeeze(-1)
        return joint.mean() - (torch.logsumexp(marginal, 0) - math.log(b))

    def auxiliary_losses(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        obs = tensordict.get(self.in_keys[0])
        obs = obs.reshape(-1, obs.shape[-1])
        env = tensordict.get(self.env_index_key, None)
        if env is None:
            raise KeyError(
                f"ICILWorldModel needs the environment of each transition under {self.env_index_key!r} "
                "(collect with torchrl_grader.envs.RoundRobinEnv)."
            )
        env = env.reshape(-1).long()
        if env.shape[0] != obs.shape[0]:
            raise ValueError(f"{self.env_index_key!r} holds {env.shape[0]} indices for {obs.shape[0]} transitions.")
        if bool((env < 0).any()) or bool((env >= self.num_envs).any()):
            raise ValueError(f"{self.env_index_key!r} must be in [0, {self.num_envs}), got values "
                             f"{sorted(set(env.tolist()))}.")
        # the networks read standardised continuous dims after set_normalization (as forward_params),
        # and the reconstruction is of those values
        obs, _ = self.normalize_inputs(obs)
        phi = self.phi(obs)
        psi = self.noise_features(obs, env)
        recon = self.decoder(torch.cat([phi, psi], -1)).view(-1, self.layout.num_state, self.out_width)
        mi = self.mutual_information(_GradReverse.apply(phi, self.mi_weight), _GradReverse.apply(psi, self.mi_weight))
        return {
            "loss_reconstruction": self.reconstruction_weight * self._nll(recon, obs).mean(),
            "loss_mine": -mi,
        }

    def param_groups(self, lr: float) -> list[dict]:
        """The model's parameters at ``lr``, the MINE statistics network's at ``mine_lr``."""
        mine = {id(p) for p in self.mine.parameters()}
        rest = [p for p in self.parameters() if id(p) not in mine]
        return [{"params": rest, "lr": lr}, {"params": list(self.mine.parameters()), "lr": self.mine_lr}]

    def _nll(self, params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Per-sample negative log-likelihood ``[B]`` of flat states under node parameters ``[B, M, O]``
        (cross-entropy per categorical node, Gaussian per continuous node, summed over nodes)."""
        out, start = params.new_zeros(params.shape[0]), 0
        for j, nd in enumerate(self.layout.state):
            block = target[:, start:start + nd.size]
            start += nd.size
            if nd.is_categorical:
                out = out + nn.functional.cross_entropy(params[:, j, :nd.size], block.argmax(-1), reduction="none")
            else:
                mean = params[:, j, :nd.size]
                log_std = params[:, j, nd.size:2 * nd.size].clamp(LOG_STD_MIN, LOG_STD_MAX)
                z = (block - mean) * torch.exp(-log_std)
                out = out + (0.5 * z.pow(2) + log_std + 0.5 * math.log(2 * math.pi)).sum(-1)
        return out


class _GradReverse(torch.autograd.Function):
    """Identity forward; the gradient times ``-scale`` backward (the encoders minimise what the
    statistics network maximises)."""

    @staticmethod
    def forward(ctx, x, scale):
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return -ctx.scale * grad, None
