"""A TorchRL transform that writes the current causal graph into tensordicts."""
from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Binary, Composite
from torchrl.envs.transforms import Transform

from ..graph import CausalGraph

__all__ = ["CausalMaskTransform"]


class CausalMaskTransform(Transform):
    """Writes the adjacency of a shared :class:`~torchrl_grader.CausalGraph` under ``out_key``.

    On the env path it adds the mask to every reset and step output (and declares it in the
    observation spec, so ``check_env_specs`` passes); on the replay-buffer path
    (``ReplayBuffer(transform=...)`` or ``rb.append_transform``) it adds the mask to sampled batches.
    The transform holds a *reference* to the graph: when the discovery hook updates the graph in
    place, the next tensordict carries the new mask. No copy of the graph is kept.

    Args:
        graph (CausalGraph): the shared graph.

    Keyword Args:
        out_key (NestedKey): where to write the ``[M + N, M]`` bool mask. Default ``"causal_mask"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalGraph, CausalMaskTransform, Node, NodeLayout
        >>> layout = NodeLayout([Node("a", 2)], [Node("u", 2)])
        >>> graph = CausalGraph.empty(layout)
        >>> t = CausalMaskTransform(graph)
        >>> graph.update_(torch.ones(2, 1, dtype=torch.bool))
        CausalGraph(M=1, N=1, edges=2)
        >>> t(TensorDict({}, [4]))["causal_mask"].shape
        torch.Size([4, 2, 1])
    """

    def __init__(self, graph: CausalGraph, *, out_key: NestedKey = "causal_mask"):
        super().__init__(in_keys=[], out_keys=[out_key])
        if not isinstance(graph, CausalGraph):
            raise TypeError(f"CausalMaskTransform expects a CausalGraph, got {type(graph).__name__}.")
        self.graph = graph
        self.out_key = out_key

    def _mask(self, tensordict: TensorDictBase) -> torch.Tensor:
        adj = self.graph.adjacency
        if tensordict.device is not None:
            adj = adj.to(tensordict.device)
        return adj.expand(*tensordict.batch_size, *adj.shape)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.out_key, self._mask(next_tensordict).clone())
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = self.graph.adjacency.shape
        observation_spec[self.out_key] = Binary(
            n=shape[-1], shape=(*observation_spec.shape, *shape), dtype=torch.bool, device=observation_spec.device
        )
        return observation_spec
