"""``benchmarks/model_ceiling.py``: the exact dynamics behind the library's model-env interface."""
import numpy as np
import pytest
import torch
from torchrl.envs import GymEnv

import grader_envs
from model_ceiling import ExactWorldModel
from torchrl_grader import CausalModelEnv
from torchrl_grader.modules import BeamSearchPlanner
from torchrl_grader.trainers.evaluation import evaluate_success


@pytest.mark.parametrize("env", [grader_envs.StackEnv(), grader_envs.UnlockEnv(), grader_envs.ChemistryEnv(num_objects=5)])
def test_exact_model_predicts_batch_transition(env):
    layout = env.node_layout
    model = ExactWorldModel(env)
    rng = np.random.default_rng(0)
    states = np.stack([rng.integers(0, nd.size, 64) for nd in layout.state], 1)
    actions = np.stack([rng.integers(0, nd.size, 64) for nd in layout.action], 1)
    onehot = lambda codes, nodes: torch.cat(
        [torch.nn.functional.one_hot(torch.as_tensor(codes[:, i]), nd.size) for i, nd in enumerate(nodes)], -1).float()
    pred = model.predict(onehot(states, layout.state), onehot(actions, layout.action))
    expected = env.batch_transition(states, actions[:, 0] if actions.shape[1] == 1 else actions)
    assert torch.equal(pred, onehot(expected, layout.state))


def test_beam_search_with_the_exact_model_solves_stack():
    """With the true dynamics, the recipe's Stack planner (beam width 32, horizon 5) reaches every
    test goal: the gap of learned models on Stack is the model's, not the planner's."""
    test_env = GymEnv("grader/Stack-v0", setting="I", split="test")
    test_env.set_seed(3)
    base = test_env._env.unwrapped
    model_env = CausalModelEnv(ExactWorldModel(base), action_spec=test_env.action_spec,
                               goal_nodes=getattr(base, "goal_nodes", None), reward_type="dense")
    planner = BeamSearchPlanner(model_env, 5, 32, gamma=0.99)
    res = evaluate_success(test_env, planner, 8, max_steps=base.max_steps)
    assert res["success_rate"] == 1.0
    with pytest.raises(ValueError, match="all categorical"):
        ExactWorldModel(grader_envs.CrashEnv())
