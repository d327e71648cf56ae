"""Factorisation of state and action into nodes, and the bipartite transition causal graph.

Conventions (see ``DESIGN.md``):

* a categorical node of size ``K`` is a ``K``-wide one-hot block of the flat vector; a continuous node
  of size ``d`` is ``d`` floats;
* flat state / action vectors are the concatenation of node blocks in layout order;
* ``CausalGraph.adjacency`` is a bool tensor of shape ``[M + N, M]``: rows are the sources (the ``M``
  state nodes at ``t``, then the ``N`` action nodes at ``t``), columns are the targets (the state nodes
  at ``t + 1``).
"""
from __future__ import annotations

import json
import os
import pathlib
import tempfile
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import torch
from tensordict import MemoryMappedTensor

__all__ = ["Node", "NodeLayout", "CausalGraph", "NODE_KINDS"]

NODE_KINDS = ("categorical", "continuous")


@dataclass(frozen=True)
class Node:
    """One factor of the state or of the action.

    Args:
        name (str): unique name of the node within its layout.
        size (int): number of categories (categorical) or of floats (continuous).
        kind (str): ``"categorical"`` (a one-hot block) or ``"continuous"``.

    Examples:
        >>> Node("colour_0", 5).kind
        'categorical'
        >>> Node("velocity", 2, "continuous").size
        2
    """

    name: str
    size: int
    kind: str = "categorical"

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Node name must be a non-empty string, got {self.name!r}.")
        if isinstance(self.size, bool) or not isinstance(self.size, int) or self.size < 1:
            raise ValueError(f"Node {self.name!r}: size must be a positive int, got {self.size!r}.")
        if self.kind not in NODE_KINDS:
            raise ValueError(
                f"Node {self.name!r}: unknown node kind {self.kind!r}; expected one of {NODE_KINDS}."
            )
        if self.kind == "categorical" and self.size < 2:
            raise ValueError(f"Node {self.name!r}: a categorical node needs at least 2 categories.")

    @property
    def is_categorical(self) -> bool:
        return self.kind == "categorical"

    def to_dict(self) -> dict:
        return {"name": self.name, "size": self.size, "kind": self.kind}


class NodeLayout:
    """The factorisation of a flat state vector and a flat action vector into nodes.

    Args:
        state (sequence of Node): the ``M`` state nodes, in the order of the flat observation.
        action (sequence of Node): the ``N`` action nodes, in the order of the flat action.

    Keyword Args:
        tied (sequence of sequences of str): groups of state nodes that are *instances of one node
            type* (e.g. ``[("door0_y", "door1_y"), ("door0_state", "door1_state")]``: the k-th member
            of every group belongs to object k). Tied nodes share their encoder, GRU and decoder in
            :class:`~torchrl_grader.CausalWorldModel`, and :func:`~torchrl_grader.discover` gives
            every instance the union of the instances' parent sets (:meth:`CausalGraph.tied`). This
            is how a model trained with one object handles two at test time (composition).
        absent (tuple of (str, int), optional): ``(node, value)``: a categorical member of a tied
            group and the value that marks its object as *absent* (e.g. Crash's ``("crash0", 2)``: a
            missing pedestrian). Instance ``k`` of every tied group (its ``k``-th member) belongs to
            an absent object when the ``k``-th member of ``node``'s group takes ``value``.
            :class:`~torchrl_grader.CausalWorldModel` with ``instance_pool`` leaves absent objects
            out of an untied target's prediction. Default ``None`` (every object always present).

    Examples:
        >>> layout = NodeLayout([Node("a", 3), Node("b", 3)], [Node("act", 6)])
        >>> layout.num_state, layout.num_action, layout.state_dim, layout.action_dim
        (2, 1, 6, 6)
        >>> layout.source_names
        ['a', 'b', 'act']
        >>> two = NodeLayout([Node("d0", 1, "continuous"), Node("d1", 1, "continuous"), Node("p0", 2), Node("p1", 2)],
        ...                  [Node("act", 2)], tied=[("d0", "d1"), ("p0", "p1")], absent=("p0", 1))
        >>> two.presence_nodes()  # object k is absent where p{k} == 1
        (('p0', 'p1'), 1)
    """

    def __init__(self, state: Sequence[Node], action: Sequence[Node], *, tied: Sequence[Sequence[str]] = (),
                 absent: "tuple[str, int] | None" = None):
        state, action = tuple(state), tuple(action)
        if not state:
            raise ValueError("A NodeLayout needs at least one state node.")
        for node in state + action:
            if not isinstance(node, Node):
                raise TypeError(f"NodeLayout expects Node instances, got {type(node).__name__}.")
        names = [n.name for n in state + action]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"Node names must be unique within a layout; repeated: {dupes}.")
        self.state = state
        self.action = action
        self.tied = tuple(tuple(g) for g in tied)
        by_name = {n.name: n for n in state}
        seen: set[str] = set()
        for group in self.tied:
            if len(group) < 2:
                raise ValueError(f"A tied group needs at least two state nodes, got {group}.")
            unknown = [g for g in group if g not in by_name]
            if unknown:
                raise ValueError(f"Tied nodes {unknown} are not state nodes of the layout.")
            if seen & set(group):
                raise ValueError(f"Tied groups overlap: {sorted(seen & set(group))}.")
            seen |= set(group)
            kinds = {(by_name[g].kind, by_name[g].size) for g in group}
            if len(kinds) > 1:
                raise ValueError(f"Tied nodes must share kind and size; {group} have {sorted(kinds)}.")
        self.absent: tuple[str, int] | None = None
        if absent is not None:
            if not isinstance(absent, (tuple, list)) or len(absent) != 2 or not isinstance(absent[0], str):
                raise ValueError(f"absent must be a (node name, value) pair, got {absent!r}.")
            name, value = absent
            group = next((g for g in self.tied if name in g), None)
            if group is None:
                raise ValueError(f"absent={absent!r}: {name!r} is not a member of a tied group {list(self.tied)}.")
            if not by_name[name].is_categorical:
                raise ValueError(f"absent={absent!r}: {name!r} is {by_name[name].kind}; the absent marker "
                                 "must be a categorical node.")
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < by_name[name].size:
                raise ValueError(f"absent={absent!r}: the value must be an int in [0, {by_name[name].size}).")
            self.absent = (name, int(value))

    # sizes -----------------------------------------------------------------------------------
    @property
    def num_state(self) -> int:
        return len(self.state)

    @property
    def num_action(self) -> int:
        return len(self.action)

    @property
    def sources(self) -> tuple[Node, ...]:
        return self.state + self.action

    @property
    def source_names(self) -> list[str]:
        return [n.name for n in self.sources]

    @property
    def state_names(self) -> list[str]:
        return [n.name for n in self.state]

    @property
    def state_dim(self) -> int:
        return sum(n.size for n in self.state)

    @property
    def action_dim(self) -> int:
        return sum(n.size for n in self.action)

    @property
    def all_categorical(self) -> bool:
        return all(n.is_categorical for n in self.sources)

    @staticmethod
    def _offsets(nodes: Iterable[Node]) -> list[int]:
        out, start = [], 0
        for n in nodes:
            out.append(start)
            start += n.size
        return out

    def state_slices(self) -> list[slice]:
        return [slice(o, o + n.size) for o, n in zip(self._offsets(self.state), self.state)]

    def action_slices(self) -> list[slice]:
        return [slice(o, o + n.size) for o, n in zip(self._offsets(self.action), self.action)]

    def index(self, name: str) -> int:
        """Source index (row of the adjacency) of the node called ``name``."""
        try:
            return self.source_names.index(name)
        except ValueError:
            raise KeyError(f"No node named {name!r}; nodes are {self.source_names}.") from None

    def presence_nodes(self) -> tuple[tuple[str, ...], int] | None:
        """The absent marker's tied group (its ``k``-th member marks object ``k``) and the absent
        value, or ``None`` when the layout declares no ``absent`` marker."""
        if self.absent is None:
            return None
        return next(g for g in self.tied if self.absent[0] in g), self.absent[1]

    def canonical_index(self) -> list[int]:
        """For every source, the source index of the first member of its tied group (its own index
        if untied): tied sources share parameters, and parents are ordered by this key."""
        names = self.source_names
        out = list(range(len(names)))
        for group in self.tied:
            first = names.index(group[0])
            for g in group:
                out[names.index(g)] = first
        return out

    # data helpers ------------------------------------------------------------------------------
    def check_widths(self, observation: torch.Tensor, action: torch.Tensor | None = None,
                     next_observation: torch.Tensor | None = None) -> None:
        """Raises a ``ValueError`` naming the mismatch when flat tensors do not fit the layout."""
        for key, value, width in (
            ("observation", observation, self.state_dim),
            ("action", action, self.action_dim),
            (("next", "observation"), next_observation, self.state_dim),
        ):
            if value is None:
                continue
            if value.ndim == 0 or value.shape[-1] != width:
                raise ValueError(
                    f"{key!r} has trailing width {tuple(value.shape)[-1:] or '()'}, but the layout's "
                    f"nodes add up to {width} ({[(n.name, n.size) for n in (self.action if key == 'action' else self.state)]})."
                )

    def to_dict(self) -> dict:
        d = {"state": [n.to_dict() for n in self.state], "action": [n.to_dict() for n in self.action]}
        if self.tied:
            d["tied"] = [list(g) for g in self.tied]
        if self.absent is not None:
            d["absent"] = list(self.absent)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NodeLayout":
        return cls([Node(**n) for n in d["state"]], [Node(**n) for n in d["action"]], tied=d.get("tied", ()),
                   absent=tuple(d["absent"]) if d.get("absent") is not None else None)

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, NodeLayout) and self.state == other.state and self.action == other.action
                and self.tied == other.tied and self.absent == other.absent)

    def __hash__(self) -> int:
        return hash((self.state, self.action, self.tied, self.absent))

    def __repr__(self) -> str:
        def fmt(nodes):
            return ", ".join(f"{n.name}:{n.kind[:3]}{n.size}" for n in nodes)

        return f"NodeLayout(state=[{fmt(self.state)}], action=[{fmt(self.action)}])"


class CausalGraph:
    """Bipartite transition causal graph (paper, Definition 1): sources at ``t`` -> state at ``t + 1``.

    The object is meant to be *shared*: the world model, the causal-mask transform and the
    discovery hook hold the same instance, and :meth:`update_` changes it in place, so there is a
    single source of truth. :attr:`version` increases at every in-place update.

    Args:
        layout (NodeLayout): the node layout.
        adjacency (torch.Tensor): bool tensor of shape ``[M + N, M]`` (sources x targets).

    Examples:
        >>> layout = NodeLayout([Node("a", 2), Node("b", 2)], [Node("u", 2)])
        >>> g = CausalGraph.empty(layout)
        >>> g.adjacency.shape
        torch.Size([3, 2])
        >>> true = CausalGraph.full(layout)
        >>> g.metrics(true)["shd"]
        6
        >>> CausalGraph.from_dict(true.to_dict()) == true
        True
    """

    def __init__(self, layout: NodeLayout, adjacency: torch.Tensor):
        if not isinstance(layout, NodeLayout):
            raise TypeError(f"layout must be a NodeLayout, got {type(layout).__name__}.")
        self.layout = layout
        self.adjacency = self._check(adjacency)
        # A tensor, not an int, so that a graph shared across processes (:meth:`share_memory_`)
        # shares its version too: world models key their caches on it.
        self._version = torch.zeros(1, dtype=torch.long)

    @property
    def version(self) -> int:
        """Number of in-place updates so far (shared with other processes after :meth:`share_memory_`)."""
        return int(self._version[0])

    @property
    def is_shared(self) -> bool:
        return isinstance(self.adjacency, MemoryMappedTensor)

    def share_memory_(self, filename: str | os.PathLike | None = None) -> "CausalGraph":
        """Moves the adjacency (and version) into a memory-mapped file, so that copies of this graph
        in other processes see every :meth:`update_`: a pickled shared graph refers to the file,
        not to a copy of its values. This is how the discovered graph reaches the workers of
        TorchRL's multi-process collectors (e.g. ``MultiSyncCollector``), whose env factories
        (holding a :class:`~torchrl_grader.CausalMaskTransform`) are pickled into each worker.

        Args:
            filename (path-like, optional): the file (e.g. in the run folder). Default: a new
                temporary file. A ``<filename>.version`` file holds the version counter.

        Examples:
            >>> import pickle
            >>> layout = NodeLayout([Node("a", 2)], [Node("u", 2)])
            >>> g = CausalGraph.empty(layout).share_memory_()
            >>> copy = pickle.loads(pickle.dumps(g))  # what a worker process receives
            >>> _ = g.update_(CausalGraph.full(layout))
            >>> copy.num_edges, copy.version
            (2, 1)
        """
        if self.is_shared:
            return self
        if filename is None:
            fd, filename = tempfile.mkstemp(prefix="causal_graph_", suffix=".memmap")
            os.close(fd)
        filename = os.fspath(filename)
        self.adjacency = MemoryMappedTensor.from_tensor(self.adjacency, filename=filename, existsok=True)
        self._version = MemoryMappedTensor.from_tensor(self._version, filename=filename + ".version", existsok=True)
        return self

    def _check(self, adjacency) -> torch.Tensor:
        if not isinstance(adjacency, torch.Tensor):
            adjacency = torch.as_tensor(adjacency)
        if adjacency.dtype != torch.bool:
            raise TypeError(
                f"adjacency must be a bool tensor, got dtype {adjacency.dtype}; use `.bool()` on a 0/1 tensor."
            )
        expected = (self.layout.num_state + self.layout.num_action, self.layout.num_state)
        if tuple(adjacency.shape) != expected:
            raise ValueError(
                f"adjacency must have shape [M + N, M] = {list(expected)} for this layout "
                f"(M={self.layout.num_state} state nodes, N={self.layout.num_action} action nodes), "
                f"got {list(adjacency.shape)}."
            )
        return adjacency.detach().clone().cpu()

    # constructors --------------------------------------------------------------------------------
    @classmethod
    def full(cls, layout: NodeLayout) -> "CausalGraph":
        return cls(layout, torch.ones(layout.num_state + layout.num_action, layout.num_state, dtype=torch.bool))

    @classmethod
    def empty(cls, layout: NodeLayout) -> "CausalGraph":
        return cls(layout, torch.zeros(layout.num_state + layout.num_action, layout.num_state, dtype=torch.bool))

    @classmethod
    def from_edges(cls, layout: NodeLayout, edges: Iterable[tuple[str, str]]) -> "CausalGraph":
        """Builds a graph from ``(source_name, target_name)`` pairs."""
        g = cls.empty(layout)
        for src, tgt in edges:
            j = layout.index(tgt)
            if j >= layout.num_state:
                raise ValueError(f"Edge target {tgt!r} is an action node; targets must be state nodes.")
            g.adjacency[layout.index(src), j] = True
        return g

    # in-place update -----------------------------------------------------------------------------
    def update_(self, adjacency: "torch.Tensor | CausalGraph") -> "CausalGraph":
        """Copies ``adjacency`` into this graph in place (every holder sees the change)."""
        if isinstance(adjacency, CausalGraph):
            if adjacency.layout != self.layout:
                raise ValueError("Cannot update a graph from a graph with a different layout.")
            adjacency = adjacency.adjacency
        self.adjacency.copy_(self._check(adjacency))
        self._version += 1
        return self

    def tied(self, sources: bool = False) -> "CausalGraph":
        """A new graph where every instance of a tied node type (``layout.tied``) has the union of
        the instances' parent sets, mapped to itself: an edge ``s -> t_k`` becomes ``s -> t_j`` for
        every instance ``j`` when ``s`` is untied, and an edge ``s_i -> t_k`` from instance ``i``
        of a tied group becomes ``s_{j-(k-i)} -> t_j`` for every ``j`` whose partner exists: the
        same-instance member (``i = k``, e.g. a door's row for its state) and the instance at the
        same offset (``i = k - 1``: Stack's "slot below"). With two instances per group an edge
        between different instances has no other image. Without tied groups, a copy.

        With ``sources=True``, also the *sources* of untied targets: an edge ``s_i -> t`` from an
        instance of a tied group into an untied target ``t`` becomes ``s_j -> t`` for every
        instance ``j`` (the instances are exchangeable for ``t``: Crash's ego brakes for either
        pedestrian, Unlock's agent is blocked by either door). Data where the other instances never
        vary (Crash-C's training split: one pedestrian, the second slot absent) cannot show those
        edges, and a model without them ignores the second instance when it appears at test. Every
        env's true graph here is a fixed point of this rule (``tests/test_graph.py``).

        Examples:
            >>> layout = NodeLayout([Node("x", 2), Node("d0", 2), Node("d1", 2)], [Node("u", 2)],
            ...                     tied=[("d0", "d1")])
            >>> g = CausalGraph.from_edges(layout, [("x", "d0"), ("d0", "d0"), ("u", "d0")]).tied()
            >>> sorted(e for e in g.edges() if e[1] == "d1")
            [('d1', 'd1'), ('u', 'd1'), ('x', 'd1')]
            >>> h = CausalGraph.from_edges(layout, [("d0", "x")])  # x reads the first instance only
            >>> h.tied().parents("x"), h.tied(sources=True).parents("x")
            (['d0'], ['d0', 'd1'])
        """
        adj = self.adjacency.clone()
        names = self.layout.source_names
        member = {}
        for gi, group in enumerate(self.layout.tied):
            for k, name in enumerate(group):
                member[name] = (gi, k)
        groups = self.layout.tied
        for t_name, (gt, kt) in member.items():
            t = names.index(t_name)
            for s in torch.nonzero(self.adjacency[:, t]).flatten().tolist():
                if names[s] in member:
                    gs, ks = member[names[s]]
                    d = kt - ks  # instance offset of the edge, kept for every instance
                    for j in range(len(groups[gt])):
                        if 0 <= j - d < len(groups[gs]):
                            adj[names.index(groups[gs][j - d]), names.index(groups[gt][j])] = True
                else:
                    for j in range(len(groups[gt])):
                        adj[s, names.index(groups[gt][j])] = True
        if sources:
            for t in range(self.layout.num_state):
                if names[t] in member:
                    continue
                for s in torch.nonzero(self.adjacency[:, t]).flatten().tolist():
                    if names[s] in member:
                        for other in groups[member[names[s]][0]]:
                            adj[names.index(other), t] = True
        return CausalGraph(self.layout, adj)

    def clone(self) -> "CausalGraph":
        return CausalGraph(self.layout, self.adjacency.clone())

    # queries -------------------------------------------------------------------------------------
    def parents(self, target: str | int) -> list[str]:
        j = self.layout.index(target) if isinstance(target, str) else int(target)
        names = self.layout.source_names
        return [names[i] for i in torch.nonzero(self.adjacency[:, j]).flatten().tolist()]

    def edges(self) -> list[tuple[str, str]]:
        names = self.layout.source_names
        return [(names[i], names[j]) for i, j in torch.nonzero(self.adjacency).tolist()]

    @property
    def num_edges(self) -> int:
        return int(self.adjacency.sum())

    def metrics(self, true_graph: "CausalGraph") -> dict[str, float]:
        """Edge-classification metrics of this (estimated) graph against ``true_graph``.

        In a bipartite transition graph every edge has a fixed direction, so the structural Hamming
        distance is the number of edges present in one graph and absent in the other. Precision,
        recall and F1 with no predicted (or no true) edges are 1.0 if both graphs agree on that and
        0.0 otherwise, never NaN.
        """
        if true_graph.layout != self.layout:
            raise ValueError("Graphs with different layouts cannot be compared.")
        est, true = self.adjacency, true_graph.adjacency
        tp = int((est & true).sum())
        fp = int((est & ~true).sum())
        fn = int((~est & true).sum())
        tn = int((~est & ~true).sum())
        precision = tp / (tp + fp) if tp + fp else float(fn == 0)
        recall = tp / (tp + fn) if tp + fn else float(fp == 0)
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        return {
            "shd": fp + fn,
            "precision": precision,
            "recall": recall,
            "f1": f1,
            "accuracy": (tp + tn) / est.numel(),
            "tp": tp,
            "fp": fp,
            "fn": fn,
        }

    def shd(self, other: "CausalGraph") -> int:
        return int(self.metrics(other)["shd"])

    # serialisation -------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "layout": self.layout.to_dict(),
            "sources": self.layout.source_names,
            "targets": self.layout.state_names,
            "adjacency": self.adjacency.int().tolist(),
            "edges": [list(e) for e in self.edges()],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CausalGraph":
        return cls(NodeLayout.from_dict(d["layout"]), torch.tensor(d["adjacency"], dtype=torch.bool))

    def save_json(self, path: str | pathlib.Path) -> None:
        pathlib.Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load_json(cls, path: str | pathlib.Path) -> "CausalGraph":
        return cls.from_dict(json.loads(pathlib.Path(path).read_text()))

    # drawing -------------------------------------------------------------------------------------
    def draw(self, true_graph: "CausalGraph | None" = None, *, title: str | None = None):
        """Draws the adjacency as a sources x targets grid and returns a matplotlib ``Figure``.

        With ``true_graph``, the discovered graph is drawn beside the true one and each cell of
        the discovered graph is coloured by its status: correct edge (dark blue), false positive
        (red, marked ``+``), missed edge (orange, marked ``-``), correct absence (white).
        """
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
        from matplotlib.colors import ListedColormap

        layout = self.layout
        panels = [(self, title or "discovered")] + ([(true_graph, "true")] if true_graph is not None else [])
        fig, axes = plt.subplots(
            1, len(panels), figsize=(0.5 * layout.num_state * len(panels) + 3, 0.4 * len(layout.sources) + 1.5),
            squeeze=False,
        )
        cmap = ListedColormap(["white", "#1f4e9c", "#d62728", "#ff9f1c"])
        for ax, (graph, name) in zip(axes[0], panels):
            est = graph.adjacency
            status = est.int().clone()
            if true_graph is not None and graph is self:
                status = torch.zeros_like(status)
                status[est & true_graph.adjacency] = 1
                status[est & ~true_graph.adjacency] = 2
                status[~est & true_graph.adjacency] = 3
                m = self.metrics(true_graph)
                name = f"{name} (SHD {m['shd']}, F1 {m['f1']:.2f})"
            ax.imshow(status.numpy(), cmap=cmap, vmin=0, vmax=3, aspect="auto")
            for (i, j) in torch.nonzero(status >= 2).tolist():
                ax.text(j, i, "+" if status[i, j] == 2 else "-", ha="center", va="center", color="black")
            ax.set_xticks(range(layout.num_state), [f"{n}'" for n in layout.state_names], rotation=90)
            ax.set_yticks(range(len(layout.sources)), layout.source_names)
            ax.set_xticks([x - 0.5 for x in range(1, layout.num_state)], minor=True)
            ax.set_yticks([y - 0.5 for y in range(1, len(layout.sources))], minor=True)
            ax.grid(which="minor", color="#cccccc", linewidth=0.5)
            ax.axhline(layout.num_state - 0.5, color="black", linewidth=1.0)
            ax.set_xlabel("target (t+1)")
            ax.set_ylabel("source (t)")
            ax.set_title(name, fontsize=9)
        fig.tight_layout()
        return fig

    def save_picture(self, path: str | pathlib.Path, true_graph: "CausalGraph | None" = None, **kwargs) -> None:
        import matplotlib.pyplot as plt

        fig = self.draw(true_graph, **kwargs)
        fig.savefig(path, dpi=100)
        plt.close(fig)

    # dunder --------------------------------------------------------------------------------------
    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, CausalGraph)
            and self.layout == other.layout
            and torch.equal(self.adjacency, other.adjacency)
        )

    __hash__ = None

    def __repr__(self) -> str:
        return f"CausalGraph(M={self.layout.num_state}, N={self.layout.num_action}, edges={self.num_edges})"
