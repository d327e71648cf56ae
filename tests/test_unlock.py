import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from minigrid.minigrid_env import MiniGridEnv
from scipy.stats import chi2_contingency
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs

import grader_envs  # noqa: F401
from grader_envs import UnlockEnv


def test_is_a_minigrid_env_with_its_objects():
    env = UnlockEnv(setting="C", split="test")
    env.reset(seed=0)
    assert isinstance(env, MiniGridEnv)
    kinds = {type(env.grid.get(x, y)).__name__ for x in range(env.width) for y in range(env.height)}
    assert {"Wall", "Door", "Key"} <= kinds
    assert env.node_layout.state_dim == 36 and env.node_layout.action_dim == 6  # size=4


def test_minigrid_step_equals_pure_transition():
    """The minigrid-backed step and the pure code transition (from which the true graph is derived)
    agree on random and expert rollouts in every setting."""
    rng = np.random.default_rng(0)
    for setting, split in (("I", "train"), ("S", "train"), ("C", "test")):
        env = UnlockEnv(setting=setting, split=split)
        for ep in range(60):
            env.reset(seed=ep)
            for t in range(15):
                codes = env._codes()
                a = env.expert_action() if (ep % 2 and rng.random() < 0.7) else int(rng.integers(6))
                _, _, term, trunc, _ = env.step(a)
                assert np.array_equal(env._codes(), env.batch_transition(codes[None], [a])[0]), (setting, ep, t, a)
                if term or trunc:
                    break


def test_true_graph_is_a_fixed_point_of_tying():
    # Instances of a tied type are exchangeable in the true dynamics: tying targets and the
    # sources of untied targets (CausalGraph.tied(sources=True), discover(tied_sources=True))
    # adds no edge to the true graph.
    g = UnlockEnv().true_graph
    assert g.layout.tied
    assert torch.equal(g.tied().adjacency, g.adjacency)
    assert torch.equal(g.tied(sources=True).adjacency, g.adjacency)


def test_true_graph_matches_the_rules():
    env = UnlockEnv()
    names = [nd.name for nd in env.node_layout.sources]
    expected = {
        "agent_x": {"agent_x", "agent_y", "key_x", "key_y", "action"},
        "agent_y": {"agent_x", "agent_y", "key_x", "key_y", "action"},
        "key_x": {"agent_x", "agent_y", "key_x", "key_y", "action"},
        "key_y": {"agent_x", "agent_y", "key_x", "key_y", "action"},
        "door0_y": {"door0_y"},
        "door0_state": {"agent_x", "agent_y", "key_x", "key_y", "door0_y", "door0_state", "action"},
        "door1_y": {"door1_y"},
        "door1_state": {"agent_x", "agent_y", "key_x", "key_y", "door1_y", "door1_state", "action"},
    }
    adj = env.true_graph.adjacency.numpy()
    for j, target in enumerate(env.node_layout.state_names):
        assert {names[i] for i in np.flatnonzero(adj[:, j])} == expected[target], target


def test_interventions_on_non_parents_never_change_a_child():
    env = UnlockEnv(setting="C", split="test")
    rng = np.random.default_rng(1)
    states, actions = [], []
    for ep in range(150):  # reachable states, with and without the key held / doors open
        env.reset(seed=1000 + ep)
        for _ in range(int(rng.integers(0, 15))):
            _, _, term, trunc, _ = env.step(env.expert_action() if rng.random() < 0.6 else int(rng.integers(6)))
            if term or trunc:
                break
        states.append(env._codes())
        actions.append(int(rng.integers(6)))
    states, actions = np.array(states), np.array(actions)
    adj = env.true_graph.adjacency.numpy()
    sizes = [nd.size for nd in env.node_layout.sources]
    base = env.batch_transition(states, actions)
    for src in range(len(sizes)):
        for shift in range(1, sizes[src]):
            s, a = states.copy(), actions.copy()
            if src < 8:
                s[:, src] = (s[:, src] + shift) % sizes[src]
            else:
                a = (a + shift) % 6
            changed = (env.batch_transition(s, a) != base).any(0)
            assert not (changed & ~adj[src]).any(), f"source {src} changed a non-child"


def test_expert_solves_every_episode_within_the_limit():
    for setting, split in (("I", "train"), ("S", "train"), ("S", "test"), ("C", "train"), ("C", "test")):
        env = gym.make(f"grader/Unlock-{setting}-{split}-v0", end_on_success=True).unwrapped
        for ep in range(100):
            env.reset(seed=ep)
            for _ in range(env.max_steps):
                _, reward, term, trunc, _ = env.step(env.expert_action())
                if term or trunc:
                    break
            assert term and reward == 1.0, (setting, split, ep)


def test_training_episodes_go_on_after_success():
    env = UnlockEnv(setting="I", split="train")
    env.reset(seed=0)
    rewards, successes = [], []
    for _ in range(15):
        _, r, term, trunc, info = env.step(env.expert_action() if not env._succeeded else 1)
        assert not term
        rewards.append(r), successes.append(info["is_success"])
    assert trunc and sum(rewards) == 1.0 and successes[-1]
    assert UnlockEnv(split="test").end_on_success and not env.end_on_success


def layouts(setting, split, n=2000):
    env = UnlockEnv(setting=setting, split=split)
    out = []
    for ep in range(n):
        env.reset(seed=ep)
        c = env._codes()
        out.append((c[3], c[4], c[7]))  # key row, door0 row, door1 state
    return np.array(out)


def test_setting_S_key_in_door_row_only_in_training():
    train, test = layouts("S", "train"), layouts("S", "test")
    assert (train[:, 0] == train[:, 1]).all()
    n = UnlockEnv().size
    same = (test[:, 0] == test[:, 1]).mean()
    assert abs(same - 1 / n) < 0.06  # rows independent at test: about 1 / size
    table = np.zeros((n, n))
    np.add.at(table, (test[:, 0], test[:, 1]), 1)
    assert chi2_contingency(table).pvalue > 1e-3


def test_setting_C_second_door_only_at_test():
    train, test = layouts("C", "train", 300), layouts("C", "test", 300)
    assert (train[:, 2] == 3).all()  # absent
    assert (test[:, 2] == 0).all()  # locked second door
    obs, _ = UnlockEnv(setting="C", split="test").reset(seed=0)
    assert obs["desired_goal"].tolist() == [0, 0, 1, 0, 0, 0, 1, 0]  # both doors open


def test_setting_I_train_and_test_agree():
    train, test = layouts("I", "train"), layouts("I", "test")
    n = UnlockEnv().size
    for col in (0, 1):
        k = np.stack([np.bincount(train[:, col], minlength=n), np.bincount(test[:, col], minlength=n)])
        assert chi2_contingency(k).pvalue > 1e-3


def test_checkers_render_and_seeding():
    env = UnlockEnv(render_mode="rgb_array")
    check_env(env, skip_render_check=False)
    check_env_specs(GymEnv("grader/Unlock-C-test-v0"))
    env.reset(seed=2)
    before = env.render().copy()
    env.step(env.expert_action())
    after = env.render()
    assert before.shape == ((env.size + 2) * 32, (env.size + 2) * 32, 3) and (before != after).any()
    a, b = UnlockEnv(), UnlockEnv()
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=5)
    assert np.array_equal(oa["observation"], ob["observation"])


@pytest.mark.parametrize("kwargs,match", [
    ({"setting": "X"}, "Unknown setting 'X' for Unlock"),
    ({"split": "val"}, "Unknown split 'val'"),
    ({"size": 2}, "size must be an int >= 3"),
    ({"max_steps": 0}, "max_steps must be an int >= 1"),
    ({"render_mode": "human"}, "Unknown render_mode"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        UnlockEnv(**kwargs)


def test_bad_action():
    env = UnlockEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Invalid action"):
        env.step(6)
    with pytest.raises(ValueError, match="Invalid action"):
        env.step(1.5)


def test_discovery_on_one_door_data_gives_the_second_door_the_first_ones_parents():
    from env_data import unlock_transitions
    from torchrl_grader import discover

    env = UnlockEnv(setting="C", split="train")
    data = unlock_transitions(env, 300)
    graph = discover(data, env.node_layout)
    edges = set(graph.edges())
    door0 = {s for s, t in edges if t == "door0_state"}
    door1 = {s for s, t in edges if t == "door1_state"}
    assert {"action", "door0_state", "key_x", "agent_x"} <= door0  # toggling needs the key: found from one-door data
    assert door1 == {s.replace("door0", "door1") for s in door0}  # inherited, with door0 -> door1
    assert door0 <= {s for s, t in env.true_graph.edges() if t == "door0_state"}
