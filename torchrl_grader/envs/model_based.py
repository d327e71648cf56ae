"""A TorchRL model-based env that steps a :class:`CausalWorldModel` with a goal-conditioned reward."""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, MultiOneHot, OneHot, TensorSpec, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.envs.utils import ExplorationType, exploration_type

from ..graph import NodeLayout
from ..modules.base import NodeWorldModelBase

__all__ = ["CausalModelEnv", "goal_match"]

REWARD_TYPES = ("dense", "sparse", "expected_dense", "expected_sparse")


def goal_match(achieved: torch.Tensor, desired: torch.Tensor, layout_nodes, tolerance: float = 0.05) -> torch.Tensor:
    """Per-node match ``[*batch, n_nodes]`` of two flat goal vectors laid out as ``layout_nodes``.

    A categorical node matches when both one-hot blocks have the same argmax; a continuous node when
    every coordinate is within ``tolerance``.
    """
    out, start = [], 0
    for nd in layout_nodes:
        a, d = achieved[..., start:start + nd.size], desired[..., start:start + nd.size]
        start += nd.size
        if nd.is_categorical:
            out.append(a.argmax(-1) == d.argmax(-1))
        else:
            out.append(((a - d).abs() <= tolerance).all(-1))
    return torch.stack(out, -1)


def action_spec_from_layout(layout: NodeLayout) -> TensorSpec:
    """Action spec of a layout: ``OneHot`` for one categorical node, ``MultiOneHot`` for several,
    ``Unbounded`` for continuous nodes."""
    if layout.all_categorical and layout.action:
        sizes = [nd.size for nd in layout.action]
        return OneHot(sizes[0]) if len(sizes) == 1 else MultiOneHot(sizes)
    return Unbounded(layout.action_dim)


class CausalModelEnv(ModelBasedEnvBase):
    """Imagined env: world-model transitions and a goal-conditioned reward from predicted states.

    Starts from real observations: :meth:`reset` takes a tensordict holding ``"observation"`` and
    ``"desired_goal"`` (e.g. the current tensordict of the real env) and keeps the desired goal fixed
    through the imagined rollout. Not batch-locked: any batch shape works, which is what planners
    need.

    At each step the world model predicts the next observation, the achieved goal is read from it
    (``goal_nodes``), and

    * ``reward_type="dense"`` (default): reward = ``-(share of goal nodes not matched)``, so a
      planner is guided towards the goal, and 0 once it is reached;
    * ``reward_type="sparse"``: reward = 1 when every goal node matches, else 0 (the real env's);
    * ``reward_type="expected_dense"`` / ``"expected_sparse"``: the expectation of the dense /
      sparse reward under the model's factorised categorical prediction of the next state:
      ``mean_j p_j - 1`` / ``prod_j p_j``, with ``p_j`` the predicted probability that goal node
      ``j`` takes its desired value. The imagined state still follows the most likely values.
      Unlike ``dense`` and ``sparse``, they are not flat while the most likely prediction never
      reaches the goal: a model that has seen a rare goal event a few times already gives it a
      higher probability in the right context, which can draw a planner there. ``expected_dense``
      also credits each goal node on its own (one of two doors open), which ``expected_sparse``
      does not. Goal nodes must be categorical. Measured on Unlock (docs/unlock.md),
      ``expected_sparse`` (and ``expected_dense`` together with an exploration bonus) gave no
      consistent gain over ``dense``, so no preset uses them.

    ``done`` / ``terminated`` are set when every goal node matches (most likely values).

    With ``exploration_bonus`` (e.g. :class:`~torchrl_grader.envs.EventSimilarityBonus`), its value
    at each step's ``(observation, action)`` is added to the reward while the exploration type is
    ``RANDOM`` or unset (a collector gathering training data), never under ``DETERMINISTIC``
    (testing), the same rule as :class:`~torchrl_grader.modules.EpsilonGreedyPlanner`'s.

    A finished imagined episode is **absorbing**: the env has no start-state distribution of its
    own, so it never resets inside a rollout. A step taken from a tensordict whose ``"done"`` is
    set keeps the observation, gives reward 0 and stays done. Rollouts with
    ``break_when_any_done=False`` (TorchRL's ``CEMPlanner`` and ``MPPIPlanner`` use them) therefore
    run the full horizon for every candidate, and the rewards they mask after the first ``done`` are
    0 anyway. Planners that call :meth:`step` directly (ours) see the same absorbing states.

    Args:
        world_model (NodeWorldModelBase): the transition model: GRADER's :class:`CausalWorldModel`
            or any other node world model (the baselines' PETS ensemble, soft-mask and GNN models).

    Keyword Args:
        action_spec (TensorSpec, optional): the real env's action spec (default: built from the
            layout: ``OneHot`` / ``MultiOneHot`` / ``Unbounded``).
        goal_nodes (sequence of str, optional): names of the state nodes forming the goal, in the
            goal vector's order. Default: every state node (goal = full state).
        reward_type (str): ``"dense"``, ``"sparse"``, ``"expected_dense"`` or ``"expected_sparse"``.
        goal_tolerance (float): per-coordinate tolerance for continuous goal nodes.
        exploration_bonus (callable, optional): ``bonus(observation, action) -> [*batch, 1]``, added
            to the reward while exploring (above).
        device (torch.device, optional): device of the env.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, Node, NodeLayout
        >>> layout = NodeLayout([Node("a", 2), Node("b", 2)], [Node("u", 4)])
        >>> env = CausalModelEnv(CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8))
        >>> start = TensorDict({"observation": torch.tensor([1., 0., 1., 0.]).expand(5, 4),
        ...                     "desired_goal": torch.tensor([0., 1., 0., 1.]).expand(5, 4)}, [5])
        >>> td = env.rollout(3, auto_reset=False, tensordict=env.reset(start))
        >>> td["next", "reward"].shape[0], td["next", "reward"].shape[-1]
        (5, 1)
    """

    def __init__(
        self,
        world_model: NodeWorldModelBase,
        *,
        action_spec: TensorSpec | None = None,
        goal_nodes: Sequence[str] | None = None,
        reward_type: str = "dense",
        goal_tolerance: float = 0.05,
        exploration_bonus: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
        device: torch.device | str | None = None,
    ):
        if not isinstance(world_model, NodeWorldModelBase):
            raise TypeError(
                f"CausalModelEnv expects a node world model (CausalWorldModel or another NodeWorldModelBase), "
                f"got {type(world_model).__name__}."
            )
        if reward_type not in REWARD_TYPES:
            raise ValueError(f"Unknown reward_type {reward_type!r}; expected one of {REWARD_TYPES}.")
        if device is None:
            device = next(world_model.parameters()).device
        super().__init__(world_model, device=device, batch_size=torch.Size([]))
        layout = world_model.layout
        self.layout = layout
        self.reward_type = reward_type
        self.goal_tolerance = goal_tolerance
        if exploration_bonus is not None and not callable(exploration_bonus):
            raise TypeError(f"exploration_bonus must be callable, got {type(exploration_bonus).__name__}.")
        self.exploration_bonus = exploration_bonus
        names = layout.state_names
        goal_nodes = list(names if goal_nodes is None else goal_nodes)
        unknown = [g for g in goal_nodes if g not in names]
        if unknown:
            raise ValueError(f"goal_nodes {unknown} are not state nodes of the layout ({names}).")
        self.goal_nodes = goal_nodes
        self._goal_node_objs = [layout.state[names.index(g)] for g in goal_nodes]
        if reward_type.startswith("expected"):
            continuous = [g.name for g in self._goal_node_objs if not g.is_categorical]
            if continuous:
                raise ValueError(f"reward_type={reward_type!r} needs categorical goal nodes; {continuous} are continuous.")
        self._goal_index = [names.index(g) for g in goal_nodes]
        slices = layout.state_slices()
        goal_cols = torch.cat([torch.arange(slices[names.index(g)].start, slices[names.index(g)].stop) for g in goal_nodes])
        self._goal_cols = goal_cols.to(self.device)
        goal_dim = int(goal_cols.numel())
        obs_spec = Unbounded(layout.state_dim, device=self.device)
        goal_spec = Unbounded(goal_dim, device=self.device)
        self.observation_spec = Composite(
            observation=obs_spec, achieved_goal=goal_spec, desired_goal=goal_spec.clone(), device=self.device
        )
        # The desired goal is part of the state: it is carried from step to step unchanged.
        self.state_spec = Composite(desired_goal=goal_spec.clone(), device=self.device)
        spec = action_spec if action_spec is not None else action_spec_from_layout(layout)
        self.action_spec = spec.clone().to(self.device)
        self.reward_spec = Unbounded(1, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            device=self.device,
        )

    def achieved_goal(self, observation: torch.Tensor) -> torch.Tensor:
        return observation.index_select(-1, self._goal_cols)

    def _outcome(self, achieved: torch.Tensor, desired: torch.Tensor):
        match = goal_match(achieved, desired, self._goal_node_objs, self.goal_tolerance)
        done = match.all(-1, keepdim=True)
        if self.reward_type == "dense":
            reward = match.float().mean(-1, keepdim=True) - 1.0
        else:  # sparse; the expected rewards replace it in _step
            reward = done.float()
        return reward, done

    def goal_probabilities(self, params: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
        """``[*batch, n_goal_nodes]`` probability, under prediction parameters ``params``
        ``[*batch, M, O]`` (the world model's ``forward_params``), that each goal node takes its
        desired value."""
        out, start = [], 0
        for j, nd in zip(self._goal_index, self._goal_node_objs):
            want = desired[..., start:start + nd.size].argmax(-1, keepdim=True)
            start += nd.size
            out.append(params[..., j, : nd.size].softmax(-1).gather(-1, want))
        return torch.cat(out, -1)

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """No-op: finished imagined episodes are absorbing (see the class docstring), so
        :meth:`~torchrl.envs.EnvBase.step_and_maybe_reset` and rollouts with
        ``break_when_any_done=False`` carry them on instead of resetting them."""
        return tensordict

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and "_reset" in tensordict.keys() and "observation" not in tensordict.keys():
            raise RuntimeError(
                "CausalModelEnv cannot reset a finished imagined episode to a new start state: it has no "
                "start-state distribution of its own. Pass the start states ('observation' and "
                "'desired_goal') to reset(); inside a rollout, finished episodes are absorbing instead."
            )
        if tensordict is None or "observation" not in tensordict.keys() or "desired_goal" not in tensordict.keys():
            raise ValueError(
                "CausalModelEnv starts from real observations: reset(tensordict) needs 'observation' and "
                "'desired_goal' (e.g. the current tensordict of the real env)."
            )
        obs = tensordict.get("observation")
        desired = tensordict.get("desired_goal")
        _, done = self._outcome(self.achieved_goal(obs), desired)
        return TensorDict(
            {
                "observation": obs,
                "achieved_goal": self.achieved_goal(obs),
                "desired_goal": desired,
                "done": torch.zeros_like(done),
                "terminated": torch.zeros_like(done),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        action = tensordict.get("action")
        desired = tensordict.get("desired_goal")
        expected = self.reward_type.startswith("expected")
        if expected:
            params = self.world_model.forward_params(obs, action)
            next_obs = self.world_model.params_to_observation(params)
        else:
            next_obs = self.world_model.predict(obs, action)
        finished = tensordict.get("done", None)
        if finished is not None:  # absorbing: a finished episode keeps its state
            next_obs = torch.where(finished, obs, next_obs)
        achieved = self.achieved_goal(next_obs)
        reward, done = self._outcome(achieved, desired)
        if expected:
            p = self.goal_probabilities(params, desired).to(reward.dtype)
            reward = p.mean(-1, keepdim=True) - 1.0 if self.reward_type == "expected_dense" else p.prod(-1, keepdim=True)
        if self.exploration_bonus is not None and exploration_type() in (ExplorationType.RANDOM, None):
            reward = reward + self.exploration_bonus(obs, action).to(reward.dtype)
        if finished is not None:  # ... with reward 0, and stays done
            reward = torch.where(finished, torch.zeros_like(reward), reward)
            done = done | finished
        return TensorDict(
            {
                "observation": next_obs,
                "achieved_goal": achieved,
                "desired_goal": desired,
                "reward": reward,
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        # Stateless: the world model is deterministic given its inputs.
        return None
