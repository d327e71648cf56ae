"""EventSimilarityBonus on Unlock: the planner goes to the door row the data never showed open."""
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, OneHot, ReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type

import grader_envs
from grader_envs.unlock import ABSENT, LOCKED
from model_ceiling import ExactWorldModel
from torchrl_grader import CausalModelEnv
from torchrl_grader.envs import EventSimilarityBonus
from torchrl_grader.modules import BeamSearchPlanner

TOGGLE = 5


class BlindModel(ExactWorldModel):
    """The exact dynamics, except that the first door never changes while it is in ``row``: a learned
    model whose data never showed the door open there."""

    def __init__(self, env, row):
        super().__init__(env)
        self.row = row
        self._sizes = [nd.size for nd in env.node_layout.state]

    def forward_params(self, observation, action):
        params = super().forward_params(observation, action)
        codes = torch.stack([b.argmax(-1) for b in torch.split(observation, self._sizes, -1)], -1)
        blind = codes[..., 4] == self.row
        keep = torch.full_like(params[..., 5, :], -self.scale).scatter_(-1, codes[..., 5:6], self.scale)
        params[..., 5, :] = torch.where(blind[..., None], keep, params[..., 5, :])
        return params


def onehot(codes, layout):
    codes = torch.as_tensor(np.asarray(codes))
    return torch.cat([torch.nn.functional.one_hot(codes[:, i], nd.size) for i, nd in enumerate(layout.state)], -1).float()


def door_row_3_training_episodes(bonus_scale, episodes=6):
    env = grader_envs.UnlockEnv(setting="I", split="train")
    layout, n = env.node_layout, env.size
    graph = env.true_graph
    # The data: the door opened once in each of rows 0-2 (key held, agent by the door, toggle).
    states = np.array([[n - 1, r, n, n, r, LOCKED, n, ABSENT] for r in range(3)])
    nxt = env.batch_transition(states, np.full(3, TOGGLE))
    rb = ReplayBuffer(storage=LazyTensorStorage(2000))
    rb.extend(TensorDict({"observation": onehot(states, layout), "action": torch.eye(6)[[TOGGLE] * 3],
                          "next": {"observation": onehot(nxt, layout)}}, [3]))
    model_env = CausalModelEnv(BlindModel(env, row=3), goal_nodes=env.goal_nodes,
                               action_spec=OneHot(6, dtype=torch.float32))
    bonus = EventSimilarityBonus(rb, graph, env.goal_nodes, scale=bonus_scale)
    if bonus_scale > 0:
        model_env.exploration_bonus = bonus
    planner = BeamSearchPlanner(model_env, 10, 256, gamma=0.99)
    torch.manual_seed(0)
    opened, seed = [], 0
    for episode in range(episodes):
        while True:  # the next start with the door in row 3
            obs, _ = env.reset(seed=seed)
            seed += 1
            if env._door_rows[0] == 3:
                break
        rows = []
        for _ in range(env.max_steps):
            td = TensorDict({"observation": torch.as_tensor(obs["observation"]),
                             "desired_goal": torch.as_tensor(obs["desired_goal"])}, [])
            with set_exploration_type(ExplorationType.RANDOM):
                action = planner(model_env.reset(td))["action"]
            bonus.observe(td["observation"][None], action[None])
            new, reward, terminated, truncated, _ = env.step(int(action.argmax()))
            rows.append((td["observation"], action, torch.as_tensor(new["observation"])))
            obs = new
            if reward > 0:
                opened.append(episode)
                break
        o, a, x = (torch.stack(c) for c in zip(*rows))
        rb.extend(TensorDict({"observation": o, "action": a, "next": {"observation": x}}, [len(rows)]))
    return opened


def test_bonus_opens_the_door_in_the_row_it_never_saw_open():
    """Without the bonus every plan scores the same in row 3 and the actions are random (a uniform
    policy opens the door in 1.8 % of training episodes); with it, the planner tries the untried
    contexts nearest to the seen openings (the other rows by the door, then one parent further) and
    finds the row-3 opening within a few episodes. The model stays blind there, so the found context
    becomes an event context without a bonus and is not sought again."""
    with_bonus = door_row_3_training_episodes(0.5)
    without = door_row_3_training_episodes(0.0)
    assert with_bonus and with_bonus[0] < 6, with_bonus
    assert without == [], without
