"""Trainer hooks around rare goal events: chosen replay-buffer transitions (the events, the worst-fit ones) added to every
model-fitting batch, and uniform random collection until the buffer holds a first event."""
from __future__ import annotations

import logging
from typing import Any, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.trainers import TrainerHookBase

from ..graph import NodeLayout

__all__ = ["EventReplayHook", "HardExampleReplayHook", "RandomUntilEventsHook"]

log = logging.getLogger(__name__)


class _PoolReplayHook(TrainerHookBase):
    """Appends ``per_batch`` transitions drawn (with replacement) from a pool of buffer positions to
    every optimisation batch; subclasses fill the pool in :meth:`refresh`, which runs before each
    optimisation phase. Stateless beyond the buffer (the pool is a function of it)."""

    def __init__(self, replay_buffer, per_batch: int):
        if isinstance(per_batch, bool) or not isinstance(per_batch, int) or per_batch < 1:
            raise ValueError(f"per_batch must be an int >= 1, got {per_batch!r}.")
        self.replay_buffer = replay_buffer
        self.per_batch = per_batch
        self._pool = torch.zeros(0, dtype=torch.long)
        self._pending_log: dict[str, float] = {}

    def refresh(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if self._pool.numel() == 0:
            return batch
        pick = self._pool[torch.randint(self._pool.numel(), (self.per_batch,))]
        extra = self.replay_buffer[pick]
        keys = [k for k in batch.keys(True, True) if k in extra.keys(True, True)]
        return torch.cat([batch.select(*keys), extra.select(*keys).to(batch.device)], 0)

    def log(self, batch: TensorDictBase | None = None) -> dict[str, float] | None:
        out, self._pending_log = self._pending_log, {}
        return out or None

    def state_dict(self) -> dict[str, Any]:
        return {}  # a function of the buffer (checkpointed by the replay-buffer hook)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._pool = torch.zeros(0, dtype=torch.long)

    def register(self, trainer, name: str):
        """Registers :meth:`refresh` before each optimisation phase and ``self`` as a
        ``process_optim_batch`` op: register it *after* the replay-buffer hook, whose ``sample``
        op produces the batch."""
        trainer.register_module(name, self)
        trainer.register_op("pre_optim_steps", self.refresh)
        trainer.register_op("process_optim_batch", self)
        trainer.register_op("pre_steps_log", self.log)


class EventReplayHook(_PoolReplayHook):
    """Appends ``per_batch`` transitions in which a goal node changed value to every optimisation batch.

    Why: where the goal is a rare event (Crash: a pedestrian is hit in about 1 % of random-action
    episodes), uniform batches of 256 from a 10,000-transition buffer that holds three hits show
    the world model a hit in one batch out of ten, and the cross-entropy of the goal node is then
    minimised by predicting "no hit" everywhere: the model's hit probability on the very contexts
    that produced a hit ends up *below* its average (measured on the oracle-graph Crash-I run,
    docs/crash.md). A random-shooting planner reading such a model sees a flat goal reward and acts
    at random. Replaying the events in every batch (with replacement) keeps them in the fit, so
    the model predicts the event near the contexts where it happened, and a planner reading the
    predicted event probability (``planner.reward=expected_dense``) is drawn there; where the
    model overgeneralises, the real env's non-events correct it. This is a known remedy for class
    imbalance (oversampling the rare class), not part of the paper's GRADER: the recipe enables it
    with ``model.event_replay`` (number of appended transitions per batch; 0, the default, leaves
    the paper's uniform batches).

    An *event* is a transition of the buffer where one of ``nodes`` (categorical state nodes) has a
    different value in ``("next", "observation")`` than in ``"observation"``. The event index is
    recomputed from the whole buffer before each optimisation phase (``pre_optim_steps``), so it
    follows the circular storage and needs no state of its own in a checkpoint.

    Args:
        replay_buffer (ReplayBuffer): the transitions (flat ``"observation"``, ``"action"``,
            ``("next", "observation")``).
        layout (NodeLayout): their node layout.
        nodes (sequence of str): the categorical state nodes whose changes are events (the goal nodes).

    Keyword Args:
        per_batch (int): event transitions appended to each batch (drawn uniformly, with
            replacement, from the events in the buffer; nothing is appended while there are none).
            Default 16.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_grader import Node, NodeLayout
        >>> from torchrl_grader.trainers import EventReplayHook
        >>> layout = NodeLayout([Node("x", 1, kind="continuous"), Node("hit", 2)], [Node("a", 1, kind="continuous")])
        >>> obs = torch.tensor([[0., 1., 0.]]).repeat(100, 1)
        >>> nxt = obs.clone()
        >>> nxt[7, 1:] = torch.tensor([0., 1.])  # transition 7: "hit" goes 0 -> 1
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
        >>> _ = rb.extend(TensorDict({"observation": obs, "action": torch.zeros(100, 1),
        ...                           "next": {"observation": nxt}}, [100]))
        >>> hook = EventReplayHook(rb, layout, ["hit"], per_batch=4)
        >>> hook.refresh()
        >>> hook.num_events
        1
        >>> batch = hook(rb.sample())
        >>> batch.shape, bool((batch["next", "observation"][-4:, 2] == 1).all())
        (torch.Size([12]), True)
    """

    def __init__(self, replay_buffer, layout: NodeLayout, nodes: Sequence[str], *, per_batch: int = 16):
        if not isinstance(layout, NodeLayout):
            raise TypeError(f"layout must be a NodeLayout, got {type(layout).__name__}.")
        names = layout.state_names
        nodes = list(nodes)
        unknown = [n for n in nodes if n not in names]
        if unknown or not nodes:
            raise ValueError(f"nodes must be state nodes of the layout ({names}), got {nodes}.")
        continuous = [n for n in nodes if not layout.state[names.index(n)].is_categorical]
        if continuous:
            raise ValueError(f"event nodes must be categorical; {continuous} are continuous.")
        super().__init__(replay_buffer, per_batch)
        self.layout = layout
        self.nodes = nodes
        slices = layout.state_slices()
        self._slices = [slices[names.index(n)] for n in nodes]

    @property
    def num_events(self) -> int:
        """Event transitions found in the buffer by the last :meth:`refresh`."""
        return int(self._pool.numel())

    def event_mask(self, observation: torch.Tensor, next_observation: torch.Tensor) -> torch.Tensor:
        """``[*batch]`` bool: the transitions in which one of the event nodes changes value."""
        changed = [observation[..., s].argmax(-1) != next_observation[..., s].argmax(-1) for s in self._slices]
        return torch.stack(changed, -1).any(-1)

    def refresh(self) -> None:
        """Re-indexes the events of the whole buffer (storage positions)."""
        size = len(self.replay_buffer)
        if size == 0:
            self._pool = torch.zeros(0, dtype=torch.long)
            return
        data = self.replay_buffer[:size]
        mask = self.event_mask(data.get("observation"), data.get(("next", "observation")))
        self._pool = mask.nonzero().squeeze(-1).cpu()
        self._pending_log = {"event_transitions": float(self._pool.numel())}

    def register(self, trainer, name: str = "event_replay"):
        return super().register(trainer, name)


class HardExampleReplayHook(_PoolReplayHook):
    """Appends ``per_batch`` of the transitions that the world model currently fits worst, per
    node, to every optimisation batch.

    Why: in a model-based loop the planner seeks out the states where the model is wrong in its
    favour. Measured on the oracle-graph Crash-I run with event replay (docs/crash.md): in failed
    test episodes the model gave a pedestrian 8-10 m ahead of the braking car a hit probability of
    0.5-0.66 for the next 0.2 s step, and missed the car's braking onset by 0.65 m/s; the planner
    walked the pedestrian into the car's view there, and the car stopped. The env's answer to such
    a plan ("no hit", "the car brakes") is in the replay buffer after the episode, but as a few
    transitions among thousands; uniform batches revisit them rarely. This hook finds them by
    their loss and replays them in every batch, like :class:`EventReplayHook` does for goal
    events (which it does not need to know about: an unpredicted hit has a large loss too). Not
    part of the paper's GRADER; the recipe enables it with ``model.hard_replay`` (per batch; 0,
    the default, leaves the paper's uniform batches).

    Before each optimisation phase (``pre_optim_steps``) the per-node loss of every transition of
    the buffer is computed (:meth:`CausalWorldModelLoss.node_losses`, no gradient, in chunks) and,
    for every state node separately, the ``per_node`` transitions with the largest loss of that
    node form the pool (their union): the losses of different nodes are on different scales (a
    Gaussian negative log-likelihood of a nearly deterministic node can be hundreds of nats, a
    cross-entropy a few), so a pool ranked by the total would hold only the first kind. Nodes whose
    loss does not vary over the buffer (e.g. an object absent from every transition) add nothing.

    Args:
        replay_buffer (ReplayBuffer): the transitions (flat ``"observation"``, ``"action"``,
            ``("next", "observation")``).
        loss_module (CausalWorldModelLoss): the loss of the model being fitted.

    Keyword Args:
        per_batch (int): pool transitions appended to each batch (with replacement). Default 16.
        per_node (int): worst-fit transitions kept per state node. Default 16.
        chunk (int): transitions per no-grad forward pass when scoring the buffer. Default 4096.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_grader import CausalGraph, CausalWorldModel, CausalWorldModelLoss, Node, NodeLayout
        >>> from torchrl_grader.trainers import HardExampleReplayHook
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> layout = NodeLayout([Node("x", 1, kind="continuous")], [Node("a", 1, kind="continuous")])
        >>> model = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8)
        >>> obs = torch.zeros(100, 1)
        >>> nxt = obs.clone()
        >>> nxt[7] = 50.0  # transition 7: a jump no model fits yet
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
        >>> _ = rb.extend(TensorDict({"observation": obs, "action": torch.zeros(100, 1),
        ...                           "next": {"observation": nxt}}, [100]))
        >>> hook = HardExampleReplayHook(rb, CausalWorldModelLoss(model), per_batch=4, per_node=1)
        >>> hook.refresh()
        >>> hook.pool.tolist()
        [7]
        >>> hook(rb.sample()).shape
        torch.Size([12])
    """

    def __init__(self, replay_buffer, loss_module, *, per_batch: int = 16, per_node: int = 16, chunk: int = 4096):
        from ..objectives import CausalWorldModelLoss

        if not isinstance(loss_module, CausalWorldModelLoss):
            raise TypeError(f"loss_module must be a CausalWorldModelLoss, got {type(loss_module).__name__}.")
        for name, value in (("per_node", per_node), ("chunk", chunk)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}.")
        super().__init__(replay_buffer, per_batch)
        self.loss_module = loss_module
        self.per_node = per_node
        self.chunk = chunk

    @property
    def pool(self) -> torch.Tensor:
        """Storage positions of the transitions chosen by the last :meth:`refresh`."""
        return self._pool

    @torch.no_grad()
    def refresh(self) -> None:
        """Scores every transition of the buffer and keeps each node's ``per_node`` worst."""
        size = len(self.replay_buffer)
        if size == 0:
            self._pool = torch.zeros(0, dtype=torch.long)
            return
        device = next(self.loss_module.world_model.parameters()).device
        keys = [*self.loss_module.in_keys]
        losses = []
        for start in range(0, size, self.chunk):
            data = self.replay_buffer[start:min(size, start + self.chunk)].select(*keys).to(device)
            losses.append(self.loss_module.node_losses(data).cpu())
        losses = torch.cat(losses, 0)  # [size, M]
        k = min(self.per_node, size)
        varies = (losses.amax(0) - losses.amin(0)) > 1e-6
        top = losses[:, varies].topk(k, dim=0).indices  # [k, M']
        self._pool = torch.unique(top.flatten())
        self._pending_log = {"hard_transitions": float(self._pool.numel())}

    def register(self, trainer, name: str = "hard_replay"):
        return super().register(trainer, name)


class RandomUntilEventsHook(TrainerHookBase):
    """Uniform random actions while collecting until the replay buffer holds ``min_events`` goal events.

    Why: before the world model has seen a goal event (Crash: a pedestrian hit), a planner that
    reads the predicted event probability (``planner.reward=expected_dense``) maximises values that
    differ by noise, and random shooting's argmax over them is a *systematic* policy, not a random
    one: it can steer away from the event for a long time. Measured on the Crash-I preset with the
    oracle graph (docs/crash.md): seed 2's first hit came at training episode 118, where uniform
    random actions hit in about 5 % of the episodes (the chance of no hit in 117 such episodes is
    0.2 %), and the run ended at 2 / 30. Acting uniformly at random (epsilon 1) until the buffer
    holds ``min_events`` events spends the blind phase on the policy that is known to find the
    event at the random rate; afterwards the policy's own ``eps`` is restored. Not part of the
    paper's GRADER; the recipe enables it with ``planner.random_until_events`` (0, the default,
    leaves the paper's epsilon-greedy planning throughout). Measured with ``min_events=1`` on the
    Crash-I preset's five seeds (docs/crash.md): 18.0 % with the discovered graph against 39.3 %
    without (the first hit came earlier on one seed, later on two); with the oracle graph 73.3 %
    against 52.2 % on seeds 1-3. Off by default for that reason.

    Events are counted as by :class:`EventReplayHook` (a goal node's value differs between
    ``"observation"`` and ``("next", "observation")``), over the whole buffer after each
    collected batch (``post_steps``): events that leave a circular buffer count no more. The
    epsilon in force is part of :meth:`state_dict`, so a resumed run collects its next batch as the
    interrupted one would have. Logged after each batch as ``explore_eps``: the epsilon the next
    batch is collected with.

    Args:
        policy (EpsilonGreedyPlanner): the collecting policy (its ``eps`` is set by this hook).
        replay_buffer (ReplayBuffer): the transitions.
        layout (NodeLayout): their node layout.
        nodes (sequence of str): the categorical state nodes whose changes are events (the goal nodes).

    Keyword Args:
        min_events (int): events needed before the planner acts (``>= 1``). Default 1.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, Node, NodeLayout
        >>> from torchrl_grader import RandomShootingPlanner
        >>> from torchrl_grader.modules import EpsilonGreedyPlanner
        >>> from torchrl_grader.trainers import RandomUntilEventsHook
        >>> layout = NodeLayout([Node("hit", 2)], [Node("a", 2)])
        >>> env = CausalModelEnv(CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8))
        >>> policy = EpsilonGreedyPlanner(RandomShootingPlanner(env, 2, 8), eps=0.3)
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=2)
        >>> hook = RandomUntilEventsHook(policy, rb, layout, ["hit"])
        >>> policy.eps
        1.0
        >>> obs = torch.tensor([[1., 0.]])
        >>> _ = rb.extend(TensorDict({"observation": obs, "action": torch.zeros(1, 2),
        ...                           "next": {"observation": torch.tensor([[0., 1.]])}}, [1]))
        >>> hook()
        >>> policy.eps, hook.num_events
        (0.3, 1)
    """

    def __init__(self, policy, replay_buffer, layout: NodeLayout, nodes: Sequence[str], *, min_events: int = 1):
        if not hasattr(policy, "eps"):
            raise TypeError(f"policy must have an 'eps' attribute (an EpsilonGreedyPlanner), got {type(policy).__name__}.")
        if isinstance(min_events, bool) or not isinstance(min_events, int) or min_events < 1:
            raise ValueError(f"min_events must be an int >= 1, got {min_events!r}.")
        # node validation and the event rule are EventReplayHook's
        self._events = EventReplayHook(replay_buffer, layout, nodes, per_batch=1)
        self.policy = policy
        self.replay_buffer = replay_buffer
        self.min_events = min_events
        self.eps_after = float(policy.eps)
        self.num_events = 0
        self._pending_log: dict[str, float] = {}
        self()

    def __call__(self) -> None:
        """Recounts the buffer's events and sets the policy's epsilon for the next batch."""
        self._events.refresh()
        self.num_events = self._events.num_events
        self.policy.eps = 1.0 if self.num_events < self.min_events else self.eps_after
        self._pending_log = {"explore_eps": float(self.policy.eps)}

    def log(self, batch: TensorDictBase | None = None) -> dict[str, float] | None:
        out, self._pending_log = self._pending_log, {}
        return out or None

    def state_dict(self) -> dict[str, Any]:
        return {"eps": float(self.policy.eps), "num_events": self.num_events}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.policy.eps = float(state_dict["eps"])
        self.num_events = int(state_dict["num_events"])

    def register(self, trainer, name: str = "random_until_events"):
        """Registers the recount after each collected batch (``post_steps``) and its log."""
        trainer.register_module(name, self)
        trainer.register_op("post_steps", self)
        trainer.register_op("post_steps_log", self.log)
