"""Continuous actions end to end on Crash: the causal world model on its mixed layout, the model env
as a first-class TorchRL env (TorchRL's own CEMPlanner runs on it), random shooting in the Bounded
action box."""
import pytest
import torch
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import CEMPlanner

import grader_envs
from torchrl_grader import CausalModelEnv, CausalWorldModel, RandomShootingPlanner
from torchrl_grader.modules import BoundedCEMPlanner


@pytest.fixture(scope="module")
def crash():
    real = GymEnv("grader/Crash-I-test-v0")
    real.set_seed(0)
    base = grader_envs.CrashEnv(setting="I", split="test")
    torch.manual_seed(0)
    model = CausalWorldModel(base.node_layout, base.true_graph.clone(), hidden_size=16)
    model_env = CausalModelEnv(model, action_spec=real.action_spec, goal_nodes=base.goal_nodes)
    return real, model_env


def test_model_env_passes_torchrl_spec_checks(crash):
    real, model_env = crash
    start = real.reset()
    td = model_env.reset(start.select("observation", "desired_goal").expand(4))
    out = model_env.rollout(3, auto_reset=False, tensordict=td)
    assert out["next", "observation"].shape == (4, 3, real.observation_spec["observation"].shape[-1])
    assert torch.isfinite(out["next", "observation"]).all()
    assert set(out["next", "reward"].unique().tolist()) <= {-1.0, -0.5, 0.0}  # dense reward over 2 goal nodes


@pytest.mark.parametrize("make", ["cem", "bounded_cem", "random_shooting"])
def test_planners_act_in_the_bounded_box_and_drive_the_real_env(crash, make):
    real, model_env = crash
    if make == "cem":
        planner = CEMPlanner(model_env, planning_horizon=3, optim_steps=2, num_candidates=16, top_k=4)
    elif make == "bounded_cem":
        planner = BoundedCEMPlanner(model_env, planning_horizon=3, num_candidates=16, optim_steps=3, top_k=4)
    else:
        planner = RandomShootingPlanner(model_env, planning_horizon=3, num_candidates=32)
    low, high = real.action_spec.space.low, real.action_spec.space.high
    td = real.reset()
    actions = []
    for _ in range(4):
        td = planner(td)
        a = td["action"]
        assert a.shape == (8,) and (a >= low).all() and (a <= high).all()
        actions.append(a)
        td = real.step(td)["next"]
    # Actions are planned, not constant: different states give different plans.
    assert not all(torch.equal(actions[0], a) for a in actions[1:])


def test_random_shooting_samples_fill_the_box(crash):
    """Candidates are uniform in [low, high]: the sample mean is near the centre and the spread
    reaches both bounds."""
    _, model_env = crash
    planner = RandomShootingPlanner(model_env, planning_horizon=2, num_candidates=4000)
    sample = planner.sample_actions(torch.Size([4000, 2]))
    assert sample.shape[-1] == 8
    flat = sample.reshape(-1, 8)
    assert (flat.mean(0).abs() < 0.05).all()
    assert (flat.min(0).values < -0.98).all() and (flat.max(0).values > 0.98).all()
    assert ((flat >= -1) & (flat <= 1)).all()
