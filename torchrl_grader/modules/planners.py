"""Random-shooting model-predictive control for any non-batch-locked TorchRL env."""
from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, MultiOneHot, OneHot
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules.planners import MPCPlannerBase

__all__ = ["RandomShootingPlanner", "CategoricalCEMPlanner", "BoundedCEMPlanner", "BeamSearchPlanner", "EpsilonGreedyPlanner", "SUPPORTED_ACTION_SPECS"]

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

    def returns(self, tensordict: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Discounted returns ``[*B, C]`` of the candidate sequences ``actions`` ``[*B, C, H, *A]``.

        Rewards after a candidate's first ``done`` are ignored (the reward at that step is kept).
        """
        batch = tensordict.batch_size
        c = actions.shape[len(batch)]
        td = tensordict.unsqueeze(len(batch)).expand(*batch, c).clone(recurse=False)
        ret = torch.zeros(*batch, c, device=actions.device)
        alive = torch.ones(*batch, c, dtype=torch.bool, device=actions.device)
        discount = 1.0
        for t in range(actions.shape[len(batch) + 1]):
            td.set(self.action_key, actions.select(len(batch) + 1, t))
            td = self.env.step(td)
            reward = td.get(self.reward_key).reshape(*batch, c, -1).sum(-1)
            done = td.get(self.done_key).reshape(*batch, c, -1).any(-1)
            ret = ret + discount * torch.where(alive, reward, torch.zeros_like(reward))
            alive = alive & ~done
            discount *= self.gamma
            td = td.get("next")
        return ret

    @staticmethod
    def _argmax_random_ties(ret: torch.Tensor) -> torch.Tensor:
        best = ret.max(-1, keepdim=True).values
        noise = torch.rand(ret.shape, device=ret.device)
        return torch.where(ret >= best, noise, torch.full_like(noise, -1.0)).argmax(-1)

    @staticmethod
    def _pick(values: torch.Tensor, choice: torch.Tensor, dim: int) -> torch.Tensor:
        """``values[..., choice, ...]`` along ``dim`` (the candidate dim), one choice per batch element."""
        idx = choice.reshape(*choice.shape, 1, *([1] * (values.ndim - dim - 1)))
        return values.gather(dim, idx.expand(*choice.shape, 1, *values.shape[dim + 1:])).squeeze(dim)

    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        batch = tensordict.batch_size
        actions = self.sample_actions(torch.Size([*batch, self.num_candidates, self.planning_horizon]))
        choice = self._argmax_random_ties(self.returns(tensordict, actions))  # uniform tie-break
        return self._pick(actions.select(len(batch) + 1, 0), choice, len(batch))


def _cem_top_k(optim_steps: int, top_k: int | None, num_candidates: int) -> int:
    """The elite count of a CEM planner (default a tenth of the candidates, at least one), after
    checking ``optim_steps`` and ``top_k``."""
    if optim_steps < 1:
        raise ValueError(f"optim_steps must be >= 1, got {optim_steps}.")
    top_k = max(1, num_candidates // 10) if top_k is None else top_k
    if not 1 <= top_k <= num_candidates:
        raise ValueError(f"top_k must lie in [1, num_candidates], got {top_k}.")
    return top_k


class CategoricalCEMPlanner(RandomShootingPlanner):
    """Cross-entropy method over a single categorical action (``OneHot`` or ``Categorical`` spec).

    Keeps one categorical distribution per planning step (uniform at first); each of ``optim_steps``
    iterations samples ``num_candidates`` sequences from it, rolls them out like
    :class:`RandomShootingPlanner`, and moves the distribution towards the empirical distribution of
    the ``top_k`` best sequences (``smoothing`` keeps part of the old one, ``min_prob`` keeps every
    action possible). Returns the first action of the best sequence seen. TorchRL's ``CEMPlanner``
    samples Gaussian actions and does not fit one-hot actions; this is its categorical counterpart.

    Args:
        env, planning_horizon, num_candidates: as :class:`RandomShootingPlanner`.

    Keyword Args:
        optim_steps (int): CEM iterations. Default 4.
        top_k (int): elites per iteration. Default ``num_candidates // 10``.
        smoothing (float): weight of the old distribution in each update. Default 0.5.
        min_prob (float): share of the uniform distribution mixed into the elite frequencies. Default 0.1.
        **kwargs: ``reward_key``, ``action_key``, ``gamma``, ``done_key``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, Node, NodeLayout
        >>> from torchrl_grader.modules import CategoricalCEMPlanner
        >>> layout = NodeLayout([Node("a", 2)], [Node("u", 2)])
        >>> env = CausalModelEnv(CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8))
        >>> planner = CategoricalCEMPlanner(env, planning_horizon=3, num_candidates=16, optim_steps=2)
        >>> td = TensorDict({"observation": torch.tensor([1., 0.]), "desired_goal": torch.tensor([0., 1.])}, [])
        >>> planner(env.reset(td))["action"].shape
        torch.Size([2])
    """

    def __init__(self, env: EnvBase, planning_horizon: int, num_candidates: int, *, optim_steps: int = 4,
                 top_k: int | None = None, smoothing: float = 0.5, min_prob: float = 0.1, **kwargs):
        super().__init__(env, planning_horizon, num_candidates, **kwargs)
        spec = self.action_spec
        if not isinstance(spec, (OneHot, Categorical)):
            raise ValueError(f"CategoricalCEMPlanner needs a OneHot or Categorical action spec, got {type(spec).__name__}.")
        self.top_k = _cem_top_k(optim_steps, top_k, num_candidates)
        if not (0.0 <= smoothing < 1.0 and 0.0 <= min_prob <= 1.0):
            raise ValueError(f"smoothing must lie in [0, 1) and min_prob in [0, 1], got {smoothing} and {min_prob}.")
        self.optim_steps, self.smoothing, self.min_prob = optim_steps, smoothing, min_prob
        self._n = spec.space.n

    def _encode(self, idx: torch.Tensor) -> torch.Tensor:
        spec = self.action_spec
        if isinstance(spec, OneHot):
            return torch.nn.functional.one_hot(idx, self._n).to(spec.dtype)
        return idx.reshape(*idx.shape, *spec.shape).to(spec.dtype)

    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        batch = tensordict.batch_size
        c, horizon, n = self.num_candidates, self.planning_horizon, self._n
        probs = torch.full((*batch, horizon, n), 1.0 / n)
        best_ret = torch.full(batch, -float("inf"))
        best_first = None
        for _ in range(self.optim_steps):
            flat = probs.reshape(-1, n)
            idx = torch.multinomial(flat, c, replacement=True).reshape(*batch, horizon, c).movedim(-1, len(batch))
            actions = self._encode(idx)  # [*B, C, H, *A]
            ret = self.returns(tensordict, actions)
            choice = self._argmax_random_ties(ret)
            it_best = ret.max(-1).values
            first = self._pick(actions.select(len(batch) + 1, 0), choice, len(batch))
            better = it_best > best_ret
            if best_first is None:
                best_first = first
            else:
                mask = better.reshape(*batch, *([1] * (first.ndim - len(batch))))
                best_first = torch.where(mask, first, best_first)
            best_ret = torch.maximum(best_ret, it_best)
            elite = ret.topk(self.top_k, dim=-1).indices  # [*B, k]
            elite_idx = idx.gather(len(batch), elite[..., None].expand(*batch, self.top_k, horizon))
            freq = torch.nn.functional.one_hot(elite_idx, n).float().mean(len(batch))  # [*B, H, n]
            target = (1 - self.min_prob) * freq + self.min_prob / n
            probs = self.smoothing * probs + (1 - self.smoothing) * target
        return best_first


class BoundedCEMPlanner(RandomShootingPlanner):
    """Cross-entropy method for continuous actions in a ``Bounded`` spec.

    The first of ``optim_steps`` iterations is :class:`RandomShootingPlanner`'s: ``num_candidates``
    sequences drawn uniformly in ``[low, high]`` (with ``optim_steps=1`` it *is* random shooting, the
    same draws included). Each later iteration samples from one diagonal Gaussian per planning step
    and action dimension, clipped to the bounds, fitted to the ``top_k`` best sequences of the
    iteration before (``smoothing`` keeps part of the old mean and std; the std never drops below
    ``min_std`` times the half-range). Returns the first action of the best sequence seen in any
    iteration, so the imagined return of the chosen plan is never below random shooting's on the
    same first draws. Cost: ``optim_steps`` times random shooting's ``num_candidates`` rollouts.

    Differs from TorchRL's ``CEMPlanner``, which starts every call from N(0, 1) regardless of the
    spec's bounds (projecting the draws onto them), sums rewards undiscounted and returns the
    mean's first action: here the search starts from the spec's uniform distribution, rewards are
    discounted with ``gamma`` and masked after ``done`` like :class:`RandomShootingPlanner`'s.

    Args:
        env, planning_horizon, num_candidates: as :class:`RandomShootingPlanner`; the action spec
            must be ``Bounded``.

    Keyword Args:
        optim_steps (int): CEM iterations. Default 4.
        top_k (int): elites per iteration. Default ``num_candidates // 10``.
        smoothing (float): weight of the old mean and std in each update, in [0, 1). Default 0.
        min_std (float): lower bound of the std as a share of the half-range ``(high - low) / 2``,
            in [0, 1]. Default 0.05.
        **kwargs: ``reward_key``, ``action_key``, ``gamma``, ``done_key``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, Node, NodeLayout
        >>> from torchrl.data import Bounded
        >>> from torchrl_grader.modules import BoundedCEMPlanner
        >>> layout = NodeLayout([Node("a", 2)], [Node("u", 1, "continuous")])
        >>> env = CausalModelEnv(CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8),
        ...                      action_spec=Bounded(-1.0, 1.0, shape=(1,)))
        >>> planner = BoundedCEMPlanner(env, planning_horizon=3, num_candidates=16, optim_steps=2)
        >>> td = TensorDict({"observation": torch.tensor([1., 0.]), "desired_goal": torch.tensor([0., 1.])}, [])
        >>> planner(env.reset(td))["action"].shape
        torch.Size([1])
    """

    def __init__(self, env: EnvBase, planning_horizon: int, num_candidates: int, *, optim_steps: int = 4,
                 top_k: int | None = None, smoothing: float = 0.0, min_std: float = 0.05, **kwargs):
        super().__init__(env, planning_horizon, num_candidates, **kwargs)
        spec = self.action_spec
        if not isinstance(spec, Bounded):
            raise ValueError(f"BoundedCEMPlanner needs a Bounded action spec, got {type(spec).__name__} "
                             "(CategoricalCEMPlanner plans over OneHot / Categorical actions).")
        if not spec.dtype.is_floating_point:
            raise ValueError(f"BoundedCEMPlanner needs a floating-point Bounded spec, got dtype {spec.dtype}.")
        self.top_k = _cem_top_k(optim_steps, top_k, num_candidates)
        if not (0.0 <= smoothing < 1.0 and 0.0 <= min_std <= 1.0):
            raise ValueError(f"smoothing must lie in [0, 1) and min_std in [0, 1], got {smoothing} and {min_std}.")
        self.optim_steps, self.smoothing, self.min_std = optim_steps, smoothing, min_std

    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        batch = tensordict.batch_size
        nb, c, horizon = len(batch), self.num_candidates, self.planning_horizon
        low, high = self.action_spec.space.low, self.action_spec.space.high
        half = (high - low) / 2
        actions = self.sample_actions(torch.Size([*batch, c, horizon]))  # [*B, C, H, *A]
        mean = std = None
        best_ret, best_first = None, None
        for step in range(self.optim_steps):
            if step:
                noise = torch.randn(actions.shape, dtype=actions.dtype, device=actions.device)
                actions = torch.maximum(torch.minimum(mean.unsqueeze(nb) + std.unsqueeze(nb) * noise, high), low)
            ret = self.returns(tensordict, actions)
            choice = self._argmax_random_ties(ret)
            it_best = ret.max(-1).values
            first = self._pick(actions.select(nb + 1, 0), choice, nb)
            if best_first is None:
                best_ret, best_first = it_best, first
            else:
                mask = (it_best > best_ret).reshape(*batch, *([1] * (first.ndim - nb)))
                best_first = torch.where(mask, first, best_first)
                best_ret = torch.maximum(best_ret, it_best)
            if step == self.optim_steps - 1:
                break
            elite = ret.topk(self.top_k, dim=-1).indices  # [*B, k]
            idx = elite.reshape(*elite.shape, *([1] * (actions.ndim - nb - 1)))
            elites = actions.gather(nb, idx.expand(*elite.shape, *actions.shape[nb + 1:]))  # [*B, k, H, *A]
            e_mean, e_std = elites.mean(nb), elites.std(nb, correction=0)
            if mean is None:
                mean, std = e_mean, e_std
            else:
                mean = self.smoothing * mean + (1 - self.smoothing) * e_mean
                std = self.smoothing * std + (1 - self.smoothing) * e_std
            std = torch.maximum(std, self.min_std * half)
        return best_first


class BeamSearchPlanner(CategoricalCEMPlanner):
    """Beam search over imagined states for categorical actions (``OneHot``, ``Categorical``, or
    ``MultiOneHot`` with at most ``max_joint_actions`` joint values, all enumerated).

    At each of ``planning_horizon`` depths every kept state is expanded by *every* action in one
    batched ``env.step``; expansions are scored by their discounted return so far (rewards after a
    ``done`` are ignored, finished branches keep their score), branches reaching the same
    ``dedupe_key`` value keep only the best one, and the ``beam_width`` best distinct branches are
    kept (ties broken at random). Returns the first action of the best branch.

    Why it exists: with few actions and deceptive dense rewards (Chemistry: intervening on a parent
    scrambles its children, so the right plan looks bad half-way), random shooting cannot find the
    long plans a goal needs, even with the exact dynamics as its model; deduplicated beam search does
    (``benchmarks/planning_ceiling.py``). Its cost per call is ``planning_horizon x beam_width x
    n_actions`` model steps in ``planning_horizon`` batched calls.

    Args:
        env (EnvBase): env to plan in; must not be batch-locked and must keep its whole state in the
            tensordict (every TorchRL model-based env does), since branches are stepped from copies.
        planning_horizon (int): search depth.
        beam_width (int): branches kept per depth.

    Keyword Args:
        dedupe_key (NestedKey or None): key of the next tensordict identifying a state (default
            ``"observation"``); ``None`` keeps duplicates.
        max_joint_actions (int): largest ``MultiOneHot`` joint action space accepted. Default 4096.
        **kwargs: ``reward_key``, ``action_key``, ``gamma``, ``done_key``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, Node, NodeLayout
        >>> from torchrl_grader.modules import BeamSearchPlanner
        >>> layout = NodeLayout([Node("a", 2)], [Node("u", 2)])
        >>> env = CausalModelEnv(CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=8))
        >>> planner = BeamSearchPlanner(env, planning_horizon=3, beam_width=4)
        >>> td = TensorDict({"observation": torch.tensor([1., 0.]), "desired_goal": torch.tensor([0., 1.])}, [])
        >>> planner(env.reset(td))["action"].shape
        torch.Size([2])
    """

    def __init__(self, env: EnvBase, planning_horizon: int, beam_width: int, *,
                 dedupe_key: NestedKey | None = "observation", max_joint_actions: int = 4096, **kwargs):
        RandomShootingPlanner.__init__(self, env, planning_horizon, beam_width, **kwargs)
        spec = self.action_spec
        if isinstance(spec, MultiOneHot):
            self._nvec = [int(v) for v in spec.nvec]
            self._n = int(torch.tensor(self._nvec).prod())
            if self._n > max_joint_actions:
                raise ValueError(
                    f"BeamSearchPlanner enumerates every joint action; the MultiOneHot spec {self._nvec} has "
                    f"{self._n} > max_joint_actions={max_joint_actions}."
                )
        elif isinstance(spec, (OneHot, Categorical)):
            self._nvec = None
            self._n = spec.space.n
        else:
            raise ValueError(
                f"BeamSearchPlanner needs a OneHot, Categorical or MultiOneHot action spec, got {type(spec).__name__}."
            )
        self.beam_width = beam_width
        self.dedupe_key = dedupe_key

    def _encode(self, idx: torch.Tensor) -> torch.Tensor:
        if self._nvec is None:
            return super()._encode(idx)
        blocks, rest = [], idx
        for size in reversed(self._nvec):  # mixed radix, the last node is the least significant digit
            blocks.append(torch.nn.functional.one_hot(rest % size, size))
            rest = rest // size
        return torch.cat(blocks[::-1], -1).to(self.action_spec.dtype)

    @staticmethod
    def _state_hash(x: torch.Tensor) -> torch.Tensor:
        """A float64 fingerprint of each row of ``x`` ``[B, K, ...]`` (fixed projection)."""
        flat = x.reshape(*x.shape[:2], -1).double()
        w = torch.sin(torch.arange(1, flat.shape[-1] + 1, dtype=torch.float64, device=x.device) * 12.9898) * 43758.5453
        return flat @ (w - torch.floor(w) + 0.5)

    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        batch = tensordict.batch_size
        td = tensordict.reshape(-1)
        b, n, width = td.shape[0], self._n, self.beam_width
        device = td.device if td.device is not None else torch.device("cpu")
        all_actions = self._encode(torch.arange(n, device=device))  # [n, *A]
        action_shape = all_actions.shape[1:]
        rows = torch.arange(b, device=device)[:, None]
        beam = td.unsqueeze(1)  # [B, 1]
        first = torch.full((b, 1), -1, dtype=torch.long, device=device)
        score = torch.zeros(b, 1, device=device)
        alive = torch.ones(b, 1, dtype=torch.bool, device=device)
        discount = 1.0
        for _ in range(self.planning_horizon):
            w = beam.shape[1]
            exp = beam.unsqueeze(2).expand(b, w, n).reshape(b, w * n).clone(recurse=False)
            exp.set(self.action_key, all_actions.expand(b, w, n, *action_shape).reshape(b, w * n, *action_shape))
            exp = self.env.step(exp)
            reward = exp.get(self.reward_key).reshape(b, w * n, -1).sum(-1)
            done = exp.get(self.done_key).reshape(b, w * n, -1).any(-1)
            live = alive.repeat_interleave(n, 1)
            sc = score.repeat_interleave(n, 1) + discount * torch.where(live, reward, torch.zeros_like(reward))
            # A finished branch is carried on by one expansion only, its score frozen.
            carried = live | (torch.arange(n, device=device).repeat(w)[None] == 0)
            sc = torch.where(carried, sc, torch.full_like(sc, -float("inf")))
            fst = first.repeat_interleave(n, 1)
            fst = torch.where(fst >= 0, fst, torch.arange(n, device=device).repeat(w)[None])
            nxt = exp.get("next")
            # Random tie-break, then best-first; a stable sort by state keeps each state's best first.
            order = torch.rand(sc.shape, device=device).argsort(-1)
            order = order.gather(-1, sc.gather(-1, order).argsort(dim=-1, descending=True, stable=True))
            if self.dedupe_key is not None:
                key = self._state_hash(nxt.get(self.dedupe_key)).gather(-1, order)
                by_key = key.argsort(dim=-1, stable=True)
                sorted_key = key.gather(-1, by_key)
                first_of_state = torch.ones_like(sorted_key, dtype=torch.bool)
                first_of_state[:, 1:] = sorted_key[:, 1:] != sorted_key[:, :-1]
                distinct = torch.empty_like(first_of_state).scatter_(-1, by_key, first_of_state)
                # distinct states first (in score order), duplicates after them
                order = order.gather(-1, (~distinct).to(torch.int8).argsort(dim=-1, stable=True))
            keep = order[:, : min(width, w * n)]
            beam = nxt[rows, keep]
            first, score = fst.gather(-1, keep), sc.gather(-1, keep)
            alive = (live & ~done).gather(-1, keep)
            discount *= self.gamma
        best = self._argmax_random_ties(score)
        action = all_actions[first.gather(-1, best[:, None]).squeeze(-1)]
        return action.reshape(*batch, *action_shape)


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
