"""Success-rate evaluation of a policy on a goal env, as a function and as a trainer hook."""
from __future__ import annotations

import logging
from typing import Callable

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.trainers import TrainerHookBase

__all__ = ["evaluate_success", "EvaluationHook"]

log = logging.getLogger(__name__)


@torch.no_grad()
def evaluate_success(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    num_episodes: int,
    *,
    max_steps: int,
    success_key: NestedKey = ("next", "terminated"),
    progress: Callable[[int, float], None] | None = None,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
) -> dict[str, float]:
    """Runs ``num_episodes`` episodes and returns the success rate.

    An episode succeeds when ``success_key`` is set at any of its steps (for the goal envs of this
    project, ``terminated`` means the goal was reached). The policy runs under
    ``exploration_type`` (default ``DETERMINISTIC``: a stochastic actor's mode or mean, a planner
    without its epsilon-greedy exploration); ``ExplorationType.RANDOM`` samples a stochastic
    actor's actions.

    Returns:
        ``{"success_rate", "success_sem", "episode_length"}``: mean success, its standard error
        over episodes, and the mean episode length.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}.")
    if not isinstance(exploration_type, ExplorationType):
        raise TypeError(f"exploration_type must be a torchrl ExplorationType, got {exploration_type!r}.")
    successes, lengths = [], []
    with set_exploration_type(exploration_type):
        for i in range(num_episodes):
            traj = env.rollout(max_steps, policy, break_when_any_done=True)
            successes.append(float(traj.get(success_key).any()))
            lengths.append(traj.numel())
            if progress is not None:
                progress(i + 1, sum(successes) / len(successes))
    s = torch.tensor(successes)
    sem = float(s.std(unbiased=True) / len(s) ** 0.5) if len(s) > 1 else 0.0
    return {"success_rate": float(s.mean()), "success_sem": sem, "episode_length": float(sum(lengths) / len(lengths))}


class EvaluationHook(TrainerHookBase):
    """Every ``every_episodes`` finished training episodes, tests the policy on a test env.

    Registered at ``post_steps_log``; the result is logged by the trainer as ``test_success`` (and
    shown in its progress bar). The curve is kept in :attr:`history`.

    Args:
        env (EnvBase): the test env (e.g. the test split).
        policy (callable): the greedy policy (e.g. the planner without exploration).

    Keyword Args:
        every_episodes (int): test period in finished training episodes.
        num_episodes (int): test episodes per evaluation.
        max_steps (int): episode length limit.
        done_key (NestedKey): key counting finished training episodes in collected batches.
        extra (callable, optional): returns extra scalars to record with each point (e.g. SHD).
        exploration_type (ExplorationType): as in :func:`evaluate_success` (default ``DETERMINISTIC``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs import GymEnv
        >>> import grader_envs
        >>> from torchrl_grader.trainers import EvaluationHook
        >>> hook = EvaluationHook(GymEnv("grader/Chemistry-v0", split="test"), None, every_episodes=2,
        ...                       num_episodes=3, max_steps=10, extra=lambda: {"shd": 0.0})
        >>> batch = TensorDict({("next", "done"): torch.tensor([[False], [True], [True]])}, [3])
        >>> hook(batch)["test_success"] <= 1.0  # two episodes finished: one test of 3 episodes
        True
        >>> sorted(hook.history[0])
        ['env_steps', 'episode', 'shd', 'test_success']
    """

    def __init__(self, env: EnvBase, policy, *, every_episodes: int, num_episodes: int, max_steps: int,
                 done_key: NestedKey = ("next", "done"), extra: Callable[[], dict] | None = None,
                 exploration_type: ExplorationType = ExplorationType.DETERMINISTIC):
        if every_episodes < 1:
            raise ValueError(f"every_episodes must be >= 1, got {every_episodes}.")
        self.env, self.policy = env, policy
        self.every_episodes, self.num_episodes, self.max_steps = every_episodes, num_episodes, max_steps
        self.done_key = done_key
        self.extra = extra
        if not isinstance(exploration_type, ExplorationType):
            raise TypeError(f"exploration_type must be a torchrl ExplorationType, got {exploration_type!r}.")
        self.exploration_type = exploration_type
        self.episodes = 0
        self.env_steps = 0
        self.history: list[dict[str, float]] = []

    def __call__(self, batch: TensorDictBase) -> dict | None:
        before = self.episodes // self.every_episodes
        self.episodes += int(batch.get(self.done_key).sum())
        self.env_steps += batch.numel()
        if self.episodes // self.every_episodes == before:
            return None
        res = evaluate_success(self.env, self.policy, self.num_episodes, max_steps=self.max_steps,
                               exploration_type=self.exploration_type)
        point = {"episode": float(self.episodes), "env_steps": float(self.env_steps), "test_success": res["success_rate"]}
        if self.extra is not None:
            point.update(self.extra())
        self.history.append(point)
        log.info("episode %d: test success %.3f", self.episodes, res["success_rate"])
        return {"test_success": res["success_rate"], "log_pbar": True}

    def state_dict(self):
        return {"episodes": self.episodes, "env_steps": self.env_steps, "history": list(self.history)}

    def load_state_dict(self, state_dict):
        self.episodes = state_dict["episodes"]
        self.env_steps = state_dict["env_steps"]
        self.history = list(state_dict["history"])

    def register(self, trainer, name: str = "evaluation"):
        trainer.register_module(name, self)
        trainer.register_op("post_steps_log", self)
