"""Random-shooting model-predictive control for any non-batch-locked TorchRL env."""
from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, MultiOneHot, OneHot
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules.planners import MPCPlannerBase

__all__ = ["RandomShootingPlanner", "EpsilonGreedyPlanner", "SUPPORTED_ACTION_SPECS"]

SUPPORTED_ACTION_SPECS = (OneHot, Categorical, MultiOneHot, Bounded)


class RandomShootingPlanner(MPCPlannerBase):
    """Random-shooting MPC (paper Sec. 3.2): sample action sequences, roll them out, act the best.

    At each call, ``num_candidates`` action sequences of length ``planning_horizon`` are drawn
    uniformly from the env's action spec (``OneHot``, ``Categorical``, ``MultiOneHot``: uniform
    categories; ``Bounded``: uniform in ``[low, high]``), rolled out together in one batched
    imagined rollout, and scored by their discounted return. Rewards after a candidate's first
    ``done`` are ignored (the reward at that step is kept). The first action of the best sequence is
    returned; ties are broken uniformly at random.

    Works on any TorchRL env that is not batch-locked (e.g. :class:`~torchrl_grader.CausalModelEnv`,
    or a simulator that accepts any batch size): the input tensordict can have any batch shape.

    Args:
        env (EnvBase): env to plan in; must not be batch-locked.
        planning_horizon (int): length of each candidate sequence.
        num_candidates (int): number of candidate sequences.

    Keyword Args:
        reward_key (NestedKey): reward in the step output. Default ``("next", "reward")``.
        action_key (NestedKey): action key. Default ``"action"``.
        gamma (float): discount of the return. Default 1.0.
        done_key (NestedKey): done flag in the step output. Default ``("next", "done")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, Node, NodeLayout
        >>> from torchrl_grader import RandomShootingPlanner
        >>> layout = NodeLayout([Node("a", 2)], [Node("u", 2)])
        >>> env = CausalModelEnv(CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8))
        >>> planner = RandomShootingPlanner(env, planning_horizon=3, num_candidates=16)
        >>> td = TensorDict({"observation": torch.tensor([1., 0.]), "desired_goal": torch.tensor([0., 1.])}, [])
        >>> planner(env.reset(td))["action"].shape
        torch.Size([2])
    """

    def __init__(
        self,
        env: EnvBase,
        planning_horizon: int,
        num_candidates: int,
        *,
        reward_key: NestedKey = ("next", "reward"),
        action_key: NestedKey = "action",
        gamma: float = 1.0,
        done_key: NestedKey = ("next", "done"),
    ):
        super().__init__(env=env, action_key=action_key)
        if planning_horizon < 1 or num_candidates < 1:
            raise ValueError(
                f"planning_horizon and num_candidates must be >= 1, got {planning_horizon} and {num_candidates}."
            )
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma}.")
        spec = env.full_action_spec[action_key]
        if not isinstance(spec, SUPPORTED_ACTION_SPECS):
            raise ValueError(
                f"RandomShootingPlanner samples from {[c.__name__ for c in SUPPORTED_ACTION_SPECS]} action "
                f"specs; the env's {action_key!r} spec is {type(spec).__name__}."
            )
        self.action_spec = spec
        self.planning_horizon = planning_horizon
        self.num_candidates = num_candidates
        self.reward_key = reward_key
        self.done_key = done_key
        self.action_key = action_key
        self.gamma = gamma

    def sample_actions(self, shape: torch.Size) -> torch.Tensor:
        """Uniform actions of batch shape ``shape`` drawn from the action spec."""
        return self.action_spec.rand(torch.Size(shape))

    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        batch = tensordict.batch_size
        c, horizon = self.num_candidates, self.planning_horizon
        actions = self.sample_actions(torch.Size([*batch, c, horizon]))  # [*B, C, H, *A]
        td = tensordict.unsqueeze(len(batch)).expand(*batch, c).clone(recurse=False)
        ret = torch.zeros(*batch, c, device=actions.device)
        alive = torch.ones(*batch, c, dtype=torch.bool, device=actions.device)
        discount = 1.0
        for t in range(horizon):
            td.set(self.action_key, actions.select(len(batch) + 1, t))
            td = self.env.step(td)
            reward = td.get(self.reward_key).reshape(*batch, c, -1).sum(-1)
            done = td.get(self.done_key).reshape(*batch, c, -1).any(-1)
            ret = ret + discount * torch.where(alive, reward, torch.zeros_like(reward))
            alive = alive & ~done
            discount *= self.gamma
            td = td.get("next")
        best = ret.max(-1, keepdim=True).values
        # Uniform tie-break: a random score among the maximisers only.
        noise = torch.rand(ret.shape, device=ret.device)
        choice = torch.where(ret >= best, noise, torch.full_like(noise, -1.0)).argmax(-1)  # [*B]
        first = actions.select(len(batch) + 1, 0)  # [*B, C, *A]
        idx = choice.reshape(*batch, 1, *([1] * (first.ndim - len(batch) - 1)))
        idx = idx.expand(*batch, 1, *first.shape[len(batch) + 1:])
        return first.gather(len(batch), idx).squeeze(len(batch))


class EpsilonGreedyPlanner(TensorDictModuleBase):
    """Epsilon-greedy exploration around a planner, planning only when it exploits.

    With probability ``eps`` (per batch element) the action is drawn uniformly from the action
    spec, otherwise the planner's action is used. TorchRL's ``EGreedyModule`` would do the same
    *after* the planner has run for every element; since a planning call is the dominant cost of
    acting (hundreds of imagined rollouts), this wrapper runs the planner only on the elements that
    exploit. Exploration happens only under ``ExplorationType.RANDOM`` (the collector's default);
    under ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the planner always acts.

    Args:
        planner (MPCPlannerBase): the planner (its ``action_spec`` is used for random actions).
        eps (float): exploration probability in ``[0, 1]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, Node, NodeLayout
        >>> from torchrl_grader import RandomShootingPlanner
        >>> from torchrl_grader.modules import EpsilonGreedyPlanner
        >>> layout = NodeLayout([Node("a", 2)], [Node("u", 2)])
        >>> env = CausalModelEnv(CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8))
        >>> policy = EpsilonGreedyPlanner(RandomShootingPlanner(env, 2, 8), eps=0.5)
        >>> td = TensorDict({"observation": torch.tensor([[1., 0.]] * 4), "desired_goal": torch.tensor([[0., 1.]] * 4)}, [4])
        >>> policy(env.reset(td))["action"].shape
        torch.Size([4, 2])
    """

    def __init__(self, planner: MPCPlannerBase, eps: float):
        super().__init__()
        if not 0.0 <= eps <= 1.0:
            raise ValueError(f"eps must lie in [0, 1], got {eps}.")
        self.planner = planner
        self.eps = eps
        self.in_keys = list(planner.in_keys)
        self.out_keys = list(planner.out_keys)
        self.action_key = planner.out_keys[0]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        spec = self.planner.action_spec
        batch = tensordict.batch_size
        explore = (
            torch.rand(batch) < self.eps
            if exploration_type() in (ExplorationType.RANDOM, None)
            else torch.zeros(batch, dtype=torch.bool)
        )
        if not batch:
            if bool(explore):
                tensordict.set(self.action_key, spec.rand())
            else:
                self.planner(tensordict)
            return tensordict
        action = spec.rand(batch)
        exploit = ~explore
        if exploit.any():
            planned = self.planner(tensordict[exploit].clone(recurse=False)).get(self.action_key)
            action[exploit] = planned.to(action.dtype)
        tensordict.set(self.action_key, action)
        return tensordict
