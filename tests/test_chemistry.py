import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs

import grader_envs
from grader_envs import ChemistryEnv


@pytest.mark.parametrize("graph", ["chain", "collider", "full", "jungle", "random"])
def test_gymnasium_checker_and_torchrl_specs(graph):
    env = gym.make("grader/Chemistry-v0", num_objects=5, graph=graph, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    check_env_specs(GymEnv("grader/Chemistry-v0", num_objects=5, graph=graph))
    frame = env.unwrapped.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


def test_graph_structures():
    assert grader_envs.chemistry.object_dag("jungle", 5).sum() == 6
    assert grader_envs.chemistry.object_dag("jungle", 10).sum() == 16
    assert grader_envs.chemistry.object_dag("collider", 10)[:, 9].sum() == 9
    assert grader_envs.chemistry.object_dag("chain", 10).sum() == 9


def test_true_graph_matches_interventions():
    """Changing a non-parent source never changes a target's next value; true edges do show."""
    for graph in ("chain", "collider", "jungle", "full"):
        env = ChemistryEnv(num_objects=5, graph=graph)
        true = env.true_graph.adjacency.numpy()
        seen = np.zeros_like(true)
        rng = np.random.default_rng(0)
        for _ in range(1500):
            s = rng.integers(0, 5, 5)
            a = int(rng.integers(25))
            base = env.transition(s, a)
            for u in range(5):
                alt = s.copy()
                alt[u] = (alt[u] + rng.integers(1, 5)) % 5
                changed = env.transition(alt, a) != base
                assert not changed[~true[u]].any(), f"{graph}: non-parent obj{u} changed a child"
                seen[u] |= changed
            alt_a = int(rng.integers(25))
            changed = env.transition(s, alt_a) != base
            assert not changed[~true[5]].any()
            seen[5] |= changed
        assert (seen == true).all(), f"{graph}: some true edge never showed"
    # The nominal graph has parent edges the one-step transition cannot reveal (single-parent chain).
    chain = ChemistryEnv(num_objects=5, graph="chain")
    assert chain.nominal_graph.num_edges - chain.true_graph.num_edges == 4


def test_same_mechanism_seed_same_env_across_processes():
    code = ("import grader_envs, json; e = grader_envs.ChemistryEnv(num_objects=5, graph='jungle', mechanism_seed=3);"
            "import numpy as np; print(json.dumps([e.transition(np.arange(5) % 5, a).tolist() for a in range(25)]))")
    outs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout]
    e = ChemistryEnv(num_objects=5, graph="jungle", mechanism_seed=3)
    assert json.loads(outs[0]) == [e.transition(np.arange(5) % 5, a).tolist() for a in range(25)]
    other = ChemistryEnv(num_objects=5, graph="jungle", mechanism_seed=4)
    assert any(other.transition(np.arange(5) % 5, a).tolist() != e.transition(np.arange(5) % 5, a).tolist() for a in range(25))


def test_seeded_resets():
    a, b = ChemistryEnv(), ChemistryEnv()
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    assert all((oa[k] == ob[k]).all() for k in oa)
    oc, _ = b.reset(seed=8)
    assert not all((oa[k] == oc[k]).all() for k in oa)


def test_spurious_setting_goal_distributions_differ():
    train = ChemistryEnv(setting="S", split="train")
    test = ChemistryEnv(setting="S", split="test")
    all_equal = {"train": 0, "test": 0}
    for name, env in (("train", train), ("test", test)):
        for i in range(200):
            env.reset(seed=i)
            all_equal[name] += int(len(set(env._goal.tolist())) == 1)
    assert all_equal["train"] == 200
    assert all_equal["test"] < 10  # 5 colours, 5 objects: P(all equal) = 5 / 5**5


def test_episode_limit_and_reward():
    env = ChemistryEnv(num_objects=5, max_steps=10)
    env.reset(seed=0)
    for t in range(1, 11):
        # object 0 toggled between two colours never reaches a goal of 10 interventions... almost surely
        _, r, term, trunc, _ = env.step(t % 2)
        if term:
            break
    assert t == 10 and (trunc or term)
    # index-order oracle reaches any goal within num_objects steps
    for seed in range(20):
        env.reset(seed=seed)
        for i in range(5):
            _, r, term, trunc, info = env.step(i * 5 + int(env._goal[i]))
            if term:
                break
        assert term and r == 1.0 and info["is_success"]
    achieved = np.eye(5)[[0, 1, 2, 3, 4]].reshape(1, -1)
    assert env.compute_reward(np.repeat(achieved, 3, 0), np.repeat(achieved, 3, 0), None).tolist() == [1, 1, 1]


@pytest.mark.parametrize("kwargs, match", [
    ({"graph": "tree"}, "Unknown graph 'tree'"),
    ({"setting": "C"}, "no composition setting"),
    ({"split": "valid"}, "Unknown split 'valid'"),
    ({"num_objects": 1}, "num_objects must be an int >= 2"),
    ({"render_mode": "human"}, "Unknown render_mode"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ChemistryEnv(**kwargs)


def test_invalid_action():
    env = ChemistryEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Invalid action 25"):
        env.step(25)
