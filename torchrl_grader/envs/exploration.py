"""Directed exploration of a rare goal event: contexts that resemble the event's, not yet tried."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from ..graph import CausalGraph

__all__ = ["EventSimilarityBonus", "RecordContexts"]


class EventSimilarityBonus:
    """Exploration bonus for untried causal contexts of a goal node that resemble its known events.

    Where a goal is a rare event (Unlock: a door opens only with the key held, by the door, in the
    door's row), a planner's goal reward is flat in every situation the data have not shown the event
    in, and its actions there are random. A count bonus over the goal node's whole causal context
    does not help: nearly every context is new for thousands of transitions. This bonus is narrower.
    For each goal node ``g``, with parents ``P`` in the current ``graph`` (state and action sources):

    * an *event* is a transition of the replay buffer's window where ``g``'s value changed, and its
      *context* the values of ``P`` before it;
    * the *similarity* ``s(c)`` of a context ``c`` is the largest share of parents on which ``c``
      agrees with an event context;
    * the bonus of ``c`` is ``scale * s(c) / (1 + N(c))``, ``N(c)`` the visits of ``c`` in the
      window plus those recorded since (:meth:`observe`), and 0 for event contexts themselves and for
      goal nodes without events.

    A planner that adds it to its reward goes first to the untried contexts that differ from a known
    event in the fewest parents (Unlock: the door's row differs from the rows it opened in, the rest
    of the opening's context is the same), then to the next ones; a tried context loses its bonus.
    The causal graph is what makes this sensible: only the goal node's parents are compared, so the
    positions of unrelated objects do not make a context new.

    Counts and events are recomputed whenever the buffer has been written to or the graph has
    changed, so they are a function of the buffer, the graph and the contexts observed since the
    last write (nothing to checkpoint beyond those). Categorical layouts only. Not part of the
    paper's GRADER: the recipe adds it (``planner.explore=similarity``) only while collecting
    training data, never when testing.

    Args:
        replay_buffer (ReplayBuffer): transitions with flat one-hot ``"observation"``, ``"action"``
            and ``("next", "observation")``.
        graph (CausalGraph): the (shared, updated in place) causal graph.
        nodes (sequence of str): the goal's state nodes.

    Keyword Args:
        scale (float): bonus of an untried context that agrees with an event on every parent but one
            is about ``scale``. Default 0.5.
        window (int): most recent transitions used. Default 10,000.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from torchrl_grader import CausalGraph, Node, NodeLayout
        >>> from torchrl_grader.envs import EventSimilarityBonus
        >>> layout = NodeLayout([Node("x", 3), Node("d", 2)], [Node("a", 2)])
        >>> graph = CausalGraph.from_edges(layout, [("x", "d"), ("d", "d"), ("a", "d")])
        >>> eye3, eye2 = torch.eye(3), torch.eye(2)
        >>> def flat(x, d):
        ...     return torch.cat([eye3[x], eye2[d]], -1)
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(10))  # d opened once: x=0, d=0, a=1
        >>> _ = rb.extend(TensorDict({"observation": flat([0, 1], [0, 0]), "action": eye2[[1, 1]],
        ...                           "next": {"observation": flat([0, 1], [1, 0])}}, [2]))
        >>> bonus = EventSimilarityBonus(rb, graph, ["d"], scale=1.0)
        >>> bonus(flat([0, 1, 2], [0, 0, 0]), eye2[[1, 1, 1]]).squeeze(-1)  # event / tried once / new
        tensor([0.0000, 0.3333, 0.6667])
    """

    def __init__(self, replay_buffer, graph: CausalGraph, nodes: Sequence[str], *, scale: float = 0.5,
                 window: int = 10_000):
        layout = graph.layout
        if not layout.all_categorical:
            raise ValueError("EventSimilarityBonus compares categorical contexts; the layout has continuous nodes.")
        names = layout.state_names
        nodes = list(nodes)
        unknown = [n for n in nodes if n not in names]
        if unknown or not nodes:
            raise ValueError(f"nodes must be state nodes of the layout ({names}), got {nodes}.")
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (scale >= 0 and math.isfinite(scale)):
            raise ValueError(f"scale must be a finite number >= 0, got {scale!r}.")
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be an int >= 1, got {window!r}.")
        self._sizes = [nd.size for nd in layout.sources]
        if sum(math.log2(s) for s in self._sizes) > 62:
            raise ValueError(f"The joint source space is too large for int64 context codes (sizes {self._sizes}).")
        self.replay_buffer, self.graph, self.scale, self.window = replay_buffer, graph, float(scale), window
        self.nodes = nodes
        self._targets = [names.index(n) for n in nodes]
        self._state_sizes = [nd.size for nd in layout.state]
        radix = [1]
        for s in self._sizes[:-1]:
            radix.append(radix[-1] * s)
        self._radix = torch.tensor(radix, dtype=torch.long)
        self._seen: tuple | None = None
        self._pending: list[Tensor] = []
        # per goal node: parent mask [S], sorted context keys and counts of the window, event codes [K, S]
        self._tables: list[tuple[Tensor, Tensor, Tensor, Tensor, Tensor]] = []

    def _codes(self, observation: Tensor, action: Tensor) -> Tensor:
        flat = torch.cat([observation, action.to(observation.dtype)], -1)
        return torch.stack([b.argmax(-1) for b in torch.split(flat, self._sizes, -1)], -1)  # [B, S]

    def _keys(self, codes: Tensor, parents: Tensor) -> Tensor:
        return codes @ (self._radix.to(codes.device) * parents.to(codes.device))

    def _window(self) -> TensorDictBase | None:
        rb = self.replay_buffer
        size = len(rb)
        if size == 0:
            return None
        w = min(self.window, size)
        capacity = rb._storage.max_size
        start = rb.write_count - w
        idx = (torch.arange(start, start + w) % capacity) if size == capacity else torch.arange(size - w, size)
        return rb[idx]

    def _refresh(self) -> None:
        seen = (self.replay_buffer.write_count, self.graph.adjacency.clone())
        if self._seen is not None and self._seen[0] == seen[0] and torch.equal(self._seen[1], seen[1]):
            return
        if self._seen is None or self._seen[0] != seen[0]:
            self._pending = []  # the buffer now holds what was observed before the write
        self._seen = seen
        data = self._window()
        self._tables = []
        if data is None:
            return
        obs, act = data.get("observation").cpu(), data.get("action").cpu()
        codes = self._codes(obs, act)
        nxt = data.get(("next", "observation")).cpu()
        next_state = torch.stack([b.argmax(-1) for b in torch.split(nxt, self._state_sizes, -1)], -1)
        adjacency = self.graph.adjacency.cpu()
        for j in self._targets:
            parents = adjacency[:, j].long()
            keys, counts = torch.unique(self._keys(codes, parents), return_counts=True)
            changed = next_state[:, j] != codes[:, j]
            events = torch.unique(codes[changed] * parents, dim=0) if changed.any() else codes[:0]
            event_keys = torch.unique(self._keys(events, parents))
            self._tables.append((parents, keys, counts, events, event_keys))

    def observe(self, observation: Tensor, action: Tensor) -> None:
        """Count the contexts of real transitions not yet written to the buffer (e.g. the steps of the
        episode being collected), so that a context tried once loses its bonus at once."""
        self._refresh()
        obs = observation.reshape(-1, observation.shape[-1]).detach().cpu()
        self._pending.append(self._codes(obs, action.reshape(-1, action.shape[-1]).detach().cpu()))

    @staticmethod
    def _lookup(table: Tensor, values: Tensor, keys: Tensor) -> Tensor:
        if table.numel() == 0:
            return torch.zeros_like(keys)
        pos = torch.searchsorted(table, keys).clamp_(max=table.numel() - 1)
        return torch.where(table[pos] == keys, values[pos], torch.zeros_like(keys))

    def similarity(self, observation: Tensor, action: Tensor) -> Tensor:
        """``[*B, len(nodes)]``: the largest share of parents on which the context agrees with an event
        of the node (0 for a node without events)."""
        return self._evaluate(observation, action)[0]

    def _evaluate(self, observation: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        self._refresh()
        batch = observation.shape[:-1]
        codes = self._codes(observation.reshape(-1, observation.shape[-1]), action.reshape(-1, action.shape[-1]))
        device, n = codes.device, codes.shape[0]
        sims, visits, is_event = [], [], []
        pending = torch.cat(self._pending).to(device) if self._pending else None
        for j in range(len(self._targets)):
            if not self._tables:
                sims.append(torch.zeros(n, device=device))
                visits.append(torch.zeros(n, dtype=torch.long, device=device))
                is_event.append(torch.zeros(n, dtype=torch.bool, device=device))
                continue
            parents, keys, counts, events, event_keys = (t.to(device) for t in self._tables[j])
            k = self._keys(codes, parents)
            count = self._lookup(keys, counts, k)
            if pending is not None:
                count = count + (self._keys(pending, parents)[None, :] == k[:, None]).sum(-1)
            if events.shape[0] == 0:
                sim = torch.zeros(n, device=device)
            else:
                agree = ((codes[:, None, :] == events[None]) & parents.bool()[None, None]).sum(-1)  # [B, K]
                sim = agree.amax(-1).to(torch.get_default_dtype()) / parents.sum().clamp(min=1)
            sims.append(sim)
            visits.append(count)
            is_event.append(self._lookup(event_keys, torch.ones_like(event_keys), k).bool())
        stack = lambda xs: torch.stack(xs, -1).reshape(*batch, len(self._targets))  # noqa: E731
        return stack(sims), stack(visits), stack(is_event)

    def __call__(self, observation: Tensor, action: Tensor) -> Tensor:
        """Bonus ``[*B, 1]`` of the contexts ``(observation, action)``."""
        sim, visits, is_event = self._evaluate(observation, action)
        per_node = torch.where(is_event, torch.zeros_like(sim), sim / (1.0 + visits.to(sim.dtype)))
        return self.scale * per_node.sum(-1, keepdim=True).to(observation.dtype)


class RecordContexts(TensorDictModuleBase):
    """A policy that also passes each acted ``(observation, action)`` to an exploration bonus's
    ``observe`` (e.g. :class:`EventSimilarityBonus`), so that contexts tried in the episode being
    collected lose their bonus before the episode reaches the replay buffer.

    Args:
        policy (TensorDictModuleBase): the acting policy (writes ``action_key``).
        bonus: an object with ``observe(observation, action)``.
        observation_key, action_key (NestedKey): where to read them. Defaults ``"observation"`` and
            ``"action"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> class Counter:
        ...     seen = 0
        ...     def observe(self, observation, action):
        ...         self.seen += observation.shape[0]
        >>> policy = TensorDictModule(lambda obs: torch.ones(obs.shape[0], 2), ["observation"], ["action"])
        >>> counter = Counter()
        >>> recorder = RecordContexts(policy, counter)
        >>> recorder(TensorDict({"observation": torch.zeros(3, 4)}, [3]))["action"].shape
        torch.Size([3, 2])
        >>> counter.seen
        3
    """

    def __init__(self, policy: TensorDictModuleBase, bonus, observation_key="observation", action_key="action"):
        super().__init__()
        if not callable(getattr(bonus, "observe", None)):
            raise TypeError(f"bonus must have an observe(observation, action) method, got {type(bonus).__name__}.")
        self.policy, self.bonus = policy, bonus
        self.observation_key, self.action_key = observation_key, action_key
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        self.bonus.observe(tensordict.get(self.observation_key), tensordict.get(self.action_key))
        return tensordict
