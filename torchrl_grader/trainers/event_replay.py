"""Trainer hook that adds the replay buffer's rare goal events to every model-fitting batch."""
from __future__ import annotations

import logging
from typing import Any, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.trainers import TrainerHookBase

from ..graph import NodeLayout

__all__ = ["EventReplayHook"]

log = logging.getLogger(__name__)


class EventReplayHook(TrainerHookBase):
    """Appends ``per_batch`` transitions in which a goal node changed value to every optimisation batch.

    Why: where the goal is a rare event (Crash: a pedestrian is hit in about 1 % of random-action
    episodes), uniform batches of 256 from a 10,000-transition buffer that holds three hits show
    the world model a hit in one batch out of ten, and the cross-entropy of the goal node is then
    minimised by predicting "no hit" everywhere: the model's hit probability on the very contexts
    that produced a hit ends up *below* its average (measured on the oracle-graph Crash-I run,
    README "Crash"). A random-shooting planner reading such a model sees a flat goal reward and acts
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
        if isinstance(per_batch, bool) or not isinstance(per_batch, int) or per_batch < 1:
            raise ValueError(f"per_batch must be an int >= 1, got {per_batch!r}.")
        self.replay_buffer = replay_buffer
        self.layout = layout
        self.nodes = nodes
        self.per_batch = per_batch
        slices = layout.state_slices()
        self._slices = [slices[names.index(n)] for n in nodes]
        self._events = torch.zeros(0, dtype=torch.long)
        self._pending_log: dict[str, float] = {}

    @property
    def num_events(self) -> int:
        """Event transitions found in the buffer by the last :meth:`refresh`."""
        return int(self._events.numel())

    def event_mask(self, observation: torch.Tensor, next_observation: torch.Tensor) -> torch.Tensor:
        """``[*batch]`` bool: the transitions in which one of the event nodes changes value."""
        changed = [observation[..., s].argmax(-1) != next_observation[..., s].argmax(-1) for s in self._slices]
        return torch.stack(changed, -1).any(-1)

    def refresh(self) -> None:
        """Re-indexes the events of the whole buffer (storage positions)."""
        size = len(self.replay_buffer)
        if size == 0:
            self._events = torch.zeros(0, dtype=torch.long)
            return
        data = self.replay_buffer[:size]
        mask = self.event_mask(data.get("observation"), data.get(("next", "observation")))
        self._events = mask.nonzero().squeeze(-1).cpu()
        self._pending_log = {"event_transitions": float(self._events.numel())}

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if self._events.numel() == 0:
            return batch
        pick = self._events[torch.randint(self._events.numel(), (self.per_batch,))]
        extra = self.replay_buffer[pick]
        keys = [k for k in batch.keys(True, True) if k in extra.keys(True, True)]
        return torch.cat([batch.select(*keys), extra.select(*keys).to(batch.device)], 0)

    def log(self, batch: TensorDictBase | None = None) -> dict[str, float] | None:
        out, self._pending_log = self._pending_log, {}
        return out or None

    def state_dict(self) -> dict[str, Any]:
        return {}  # a function of the buffer (checkpointed by the replay-buffer hook)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._events = torch.zeros(0, dtype=torch.long)

    def register(self, trainer, name: str = "event_replay"):
        """Registers :meth:`refresh` before each optimisation phase and ``self`` as a
        ``process_optim_batch`` op: register it *after* the replay-buffer hook, whose ``sample``
        op produces the batch."""
        trainer.register_module(name, self)
        trainer.register_op("pre_optim_steps", self.refresh)
        trainer.register_op("process_optim_batch", self)
        trainer.register_op("pre_steps_log", self.log)
