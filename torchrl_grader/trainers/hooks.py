"""Trainer hook that re-runs causal discovery on recent replay data (paper, Algorithm 1)."""
from __future__ import annotations

import logging
from typing import Any, Callable, Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.trainers import TrainerHookBase

from ..discovery import DEFAULT_TEST, RARE_TESTS, discover
from ..graph import CausalGraph

__all__ = ["CausalDiscoveryHook", "RARE_POOLS"]

RARE_POOLS = ("window", "buffer")

log = logging.getLogger(__name__)


class CausalDiscoveryHook(TrainerHookBase):
    """Every ``every_episodes`` finished episodes, re-estimates the shared graph from the buffer.

    The estimate uses the ``window`` most recent transitions of ``replay_buffer`` (in write order,
    whatever the storage's circular layout), so edges can be removed as well as added, and replaces
    the adjacency of ``graph`` *in place*: the world model and the causal-mask transform that hold
    the same graph see the new one at their next call. When ``true_graph`` is given, SHD, precision,
    recall, F1 and accuracy are computed at every discovery and logged.

    Register it with :meth:`register` (after the replay-buffer ``extend`` hook, so the newest batch
    is included), or call it yourself with each collected batch.

    Args:
        replay_buffer (ReplayBuffer): buffer of transitions with ``"observation"``, ``"action"``,
            ``("next", "observation")``.
        graph (CausalGraph): the shared graph to update.

    Keyword Args:
        every_episodes (int): discovery period in finished episodes. Default 10 (the paper's).
        window (int): number of most recent transitions used. Default 4000.
        eta (float): p-value threshold. Default 0.01.
        test (str): independence test, see :func:`~torchrl_grader.discover`.
        min_samples (int): discovery is skipped (with a log message) while the buffer holds fewer
            transitions.
        true_graph (CausalGraph, optional): ground truth, for metrics.
        done_key (NestedKey): key counting finished episodes. Default ``("next", "done")``.
        on_discovery (callable, optional): called as ``on_discovery(graph, metrics)`` after each
            discovery (e.g. to save a picture).
        screening (bool): PC's order-1 screening of state parents after the first-level test
            (see :func:`~torchrl_grader.discovery.discover`). Default False.
        min_informative (int): keep edges whose test saw a rare event only (see
            :func:`~torchrl_grader.discovery.discover`). Default 0.
        conditioning (str): conditioning sets of the regression test, ``"target"`` (default) or
            ``"all"`` (see :func:`~torchrl_grader.discovery.discover`).
        interactions (bool): order-1 search for state parents that act only together with a
            partner (see :func:`~torchrl_grader.discovery.discover`). Default False.
        refine (bool): re-test every kept edge given the target's other kept parents (layouts
            with continuous nodes, see :func:`~torchrl_grader.discovery.discover`). Default False.
        rare_events (str, optional): ``discover``'s rule for rare categorical targets under
            ``min_informative`` (``"test"``, the default with continuous nodes, or ``"keep"``).
        rare_pool (str): ``"window"`` (default): rare targets are tested on the window only;
            ``"buffer"``: a rare target is tested on every event of the whole buffer plus as many
            non-events as the window holds, drawn from the whole buffer (``discover``'s ``rare_data``
            = the transitions before the window; every hit of a run stays in the buffer, while a
            window of 2000 holds only the last ~67 Crash episodes' hits).
        rare_slack (float): ``discover``'s level for rare targets with too few events to reach
            ``eta`` (a multiple of the attainable p-value). Default 0 (off).
        rare_test (str): ``discover``'s test of a rare target's sources: ``"regression"``
            (default), ``"permutation"`` (energy-distance permutation test, no p-value floor
            at few events; :func:`~torchrl_grader.discovery.permutation.energy_pvalues`) or
            ``"either"`` (a source passes either).
        min_effect (float): ``discover``'s smallest effect size of a regression-tested edge (the
            share of the target's variance the source explains beyond the conditioning set).
            Default 0 (off).
        tied_sources (bool): ``discover``'s rule for untied targets of tied sources (every instance
            of a tied type read when one is; :meth:`CausalGraph.tied` with ``sources=True``). Default False.
        oracle_columns (sequence of str): an ablation, not a discovery rule: after every discovery
            the parents of these state nodes are replaced by their parents in ``true_graph``
            (required), the rest of the graph stays discovered. It tells which discovered parent
            sets cost a learning run its success (``recipes/grader.py discovery.oracle_columns=[ego_vel]``).
            Instances of a tied node type are replaced one by one: name every instance to keep
            them tied. Default ``()``.
        hold_parents (sequence of str): state nodes whose parent sets only grow: after every
            discovery each of them keeps the union of its new parents and the ones it had before
            (the rest of the graph is re-estimated as usual, edges removed as well as added). Meant
            for the goal node of a rare event (Crash's ``crash0`` / ``crash1``): the planner can
            aim only at a hit the model foresees, so a parent lost to a window where the test lacks
            power costs the run its hits (docs/crash.md, Crash-S seed 2), while a wrong extra
            parent costs the model one more input. The union starts at the hook's first discovery
            (the graph it was given, e.g. the recipe's initial ``full`` one, is not held), and
            from then on it is over every discovery's estimate. Each discovery's metrics then
            include ``held_edges``: the edges into these nodes that this discovery's estimate
            dropped and the hold kept. Default ``()``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from torchrl_grader import CausalDiscoveryHook, CausalGraph, Node, NodeLayout
        >>> layout = NodeLayout([Node("x", 2)], [Node("a", 2)])
        >>> graph = CausalGraph.full(layout)
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(100))
        >>> hook = CausalDiscoveryHook(rb, graph, every_episodes=1, window=100)
        >>> a = torch.randint(2, (50,))
        >>> onehot = lambda v: torch.nn.functional.one_hot(v, 2).float()
        >>> batch = TensorDict({"observation": onehot(torch.zeros(50, dtype=torch.long)), "action": onehot(a),
        ...                     ("next", "observation"): onehot(a), ("next", "done"): torch.ones(50, 1, dtype=torch.bool)}, [50])
        >>> _ = rb.extend(batch)
        >>> _ = hook(batch)
        >>> graph.edges()
        [('a', 'x')]
    """

    def __init__(
        self,
        replay_buffer,
        graph: CausalGraph,
        *,
        every_episodes: int = 10,
        window: int = 4000,
        eta: float = 0.01,
        test: str = DEFAULT_TEST,
        min_samples: int = 20,
        true_graph: CausalGraph | None = None,
        done_key: NestedKey = ("next", "done"),
        on_discovery: Callable[[CausalGraph, dict], None] | None = None,
        screening: bool = False,
        min_informative: int = 0,
        conditioning: str = "target",
        interactions: bool = False,
        refine: bool = False,
        rare_events: str | None = None,
        rare_pool: str = "window",
        rare_slack: float = 0.0,
        rare_test: str = "regression",
        min_effect: float = 0.0,
        oracle_columns: Sequence[str] = (),
        tied_sources: bool = False,
        hold_parents: Sequence[str] = (),
    ):
        if every_episodes < 1:
            raise ValueError(f"every_episodes must be >= 1, got {every_episodes}.")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}.")
        if not 0.0 < eta < 1.0:
            raise ValueError(f"eta must lie in (0, 1), got {eta!r}.")
        if rare_pool not in RARE_POOLS:
            raise ValueError(f"Unknown rare_pool {rare_pool!r}; expected one of {RARE_POOLS}.")
        if rare_pool == "buffer" and (graph.layout.all_categorical or rare_events == "keep"):
            raise ValueError("rare_pool='buffer' needs rare_events='test' (the default), on a layout with continuous nodes.")
        if rare_test not in RARE_TESTS:
            raise ValueError(f"Unknown rare_test {rare_test!r}; expected one of {RARE_TESTS}.")
        if rare_test != "regression" and (graph.layout.all_categorical or rare_events == "keep"):
            raise ValueError(f"rare_test={rare_test!r} needs rare_events='test' (the default), on a layout with "
                             "continuous nodes.")
        self.replay_buffer = replay_buffer
        self.graph = graph
        self.rare_events = rare_events
        self.rare_pool = rare_pool
        self.rare_slack = rare_slack
        self.rare_test = rare_test
        self.min_effect = min_effect
        self.oracle_columns = tuple(oracle_columns)
        self.tied_sources = tied_sources
        if self.oracle_columns:
            if true_graph is None:
                raise ValueError("oracle_columns needs true_graph: the named targets' parents are read from it.")
            if true_graph.layout != graph.layout:
                raise ValueError("true_graph's layout differs from graph's.")
            names = graph.layout.state_names
            unknown = [n for n in self.oracle_columns if n not in names]
            if unknown:
                raise ValueError(f"oracle_columns {unknown} are not state nodes of the layout; expected some of {names}.")
        if isinstance(hold_parents, str):
            raise ValueError(f"hold_parents must be a sequence of state-node names, got the string {hold_parents!r}.")
        self.hold_parents = tuple(hold_parents)
        unknown = [n for n in self.hold_parents if n not in graph.layout.state_names]
        if unknown:
            raise ValueError(f"hold_parents {unknown} are not state nodes of the layout; expected some of "
                             f"{graph.layout.state_names}.")
        self._held = [graph.layout.index(n) for n in self.hold_parents]
        self.every_episodes = every_episodes
        self.window = window
        self.eta = eta
        self.test = test
        self.screening = screening
        self.min_informative = min_informative
        self.conditioning = conditioning
        self.interactions = interactions
        self.refine = refine
        self.min_samples = min_samples
        self.true_graph = true_graph
        self.done_key = done_key
        self.on_discovery = on_discovery
        self.episodes = 0
        self.num_discoveries = 0
        self.last_metrics: dict[str, float] = {}
        self._pending_log: dict[str, float] = {}

    def _indices(self, older: bool = False) -> torch.Tensor:
        rb = self.replay_buffer
        size = len(rb)
        w = min(self.window, size)
        first, last = (0, size - w) if older else (size - w, size)
        if size == rb._storage.max_size:  # full circular storage: slot of the k-th oldest entry
            return (torch.arange(first, last) + rb.write_count - size) % size
        return torch.arange(first, last)

    def recent(self) -> TensorDictBase:
        """The ``window`` most recent transitions of the buffer, oldest first."""
        return self.replay_buffer[self._indices()]

    def older(self) -> TensorDictBase | None:
        """The buffer's transitions before the window, oldest first (``None`` when there are none)."""
        idx = self._indices(older=True)
        return self.replay_buffer[idx] if idx.numel() else None

    def run_discovery(self) -> dict[str, float]:
        """Runs discovery now, updates the graph in place and returns the metrics."""
        data = self.recent()
        estimate = discover(data, self.graph.layout, eta=self.eta, test=self.test, min_samples=self.min_samples,
                            screening=self.screening, min_informative=self.min_informative,
                            conditioning=self.conditioning, interactions=self.interactions, refine=self.refine,
                            rare_events=self.rare_events,
                            rare_data=self.older() if self.rare_pool == "buffer" else None,
                            rare_slack=self.rare_slack, rare_test=self.rare_test, min_effect=self.min_effect,
                            tied_sources=self.tied_sources)
        if self.oracle_columns:
            adjacency = estimate.adjacency.clone()
            for name in self.oracle_columns:
                j = self.graph.layout.index(name)
                adjacency[:, j] = self.true_graph.adjacency[:, j].to(adjacency.device)
            estimate = adjacency
        held = 0
        if self._held and self.num_discoveries > 0:
            adjacency = (estimate.adjacency if isinstance(estimate, CausalGraph) else estimate).clone()
            cols = torch.tensor(self._held)
            before = self.graph.adjacency[:, cols].to(adjacency.device)
            held = int((before & ~adjacency[:, cols]).sum())
            adjacency[:, cols] |= before
            estimate = adjacency
        self.graph.update_(estimate)
        self.num_discoveries += 1
        metrics: dict[str, float] = {"graph_edges": float(self.graph.num_edges), "discovery_samples": float(data.numel())}
        if self._held:
            metrics["held_edges"] = float(held)
        if self.true_graph is not None:
            metrics.update({k: float(v) for k, v in self.graph.metrics(self.true_graph).items()
                            if k in ("shd", "precision", "recall", "f1", "accuracy")})
        self.last_metrics = metrics
        self._pending_log = dict(metrics)
        log.info("discovery %d on %d transitions: %s", self.num_discoveries, data.numel(), metrics)
        if self.on_discovery is not None:
            self.on_discovery(self.graph, metrics)
        return metrics

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        finished = int(batch.get(self.done_key).sum()) if self.done_key in batch.keys(True) else 0
        before = self.episodes // self.every_episodes
        self.episodes += finished
        if self.episodes // self.every_episodes > before:
            if len(self.replay_buffer) < self.min_samples:
                log.info("discovery skipped: %d transitions < min_samples=%d", len(self.replay_buffer), self.min_samples)
            else:
                self.run_discovery()
        return batch

    def log(self, batch: TensorDictBase | None = None) -> dict[str, float] | None:
        """Metrics of a discovery that happened since the last call (for the trainer's logger)."""
        out, self._pending_log = self._pending_log, {}
        return out or None

    def state_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "num_discoveries": self.num_discoveries,
            "adjacency": self.graph.adjacency.clone(),
            "last_metrics": dict(self.last_metrics),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.episodes = int(state_dict["episodes"])
        self.num_discoveries = int(state_dict["num_discoveries"])
        self.graph.update_(torch.as_tensor(state_dict["adjacency"], dtype=torch.bool))
        self.last_metrics = dict(state_dict.get("last_metrics", {}))

    def register(self, trainer, name: str = "causal_discovery"):
        trainer.register_module(name, self)
        trainer.register_op("batch_process", self)
        trainer.register_op("pre_steps_log", self.log)
