import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from scipy.stats import chi2_contingency
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs

import grader_envs
from grader_envs import StackEnv


def goals(setting, split, n=3000, seed=0):
    env = StackEnv(setting=setting, split=split)
    env.reset(seed=seed)
    out = []
    for _ in range(n):
        env.reset()
        out.append(env.tower(env._goal))
    return env, out


def test_training_episodes_go_on_after_success():
    env = StackEnv(split="train")
    env.reset(seed=0)
    env._goal = env.empty_state()
    env._goal[0:2] = (1, 2)
    _, r, term, trunc, info = env.step([1, 2, 0])
    assert r == pytest.approx(0.9) and not term and info["is_success"]
    _, r, term, trunc, info = env.step([0, 0, 0])  # goes on: no second success reward
    assert r == pytest.approx(-0.1) and not term and info["is_success"] and env.tower() == [(1, 2), (0, 0)]


def test_dynamics_stack_stop_full_and_reward():
    env = StackEnv(stack_penalty=0.1, split="test")
    env.reset(seed=0)
    env._goal = env.empty_state()
    env._goal[0:2] = (1, 2)
    env._goal[2:4] = (3, 4)
    _, r, term, trunc, _ = env.step([1, 2, 0])
    assert env.tower() == [(1, 2)] and r == pytest.approx(-0.1) and not term and not trunc
    _, r, term, trunc, info = env.step([3, 4, 0])
    assert env.tower() == [(1, 2), (3, 4)] and term and info["is_success"] and r == pytest.approx(0.9)
    # stop: tower unchanged, no penalty, episode ends as truncated (terminated means success) on the
    # test split; in training it only leaves the tower unchanged
    env = StackEnv(split="test")
    env.reset(seed=1)
    _, r, term, trunc, _ = env.step([0, 0, 1])
    assert env.tower() == [] and r == 0.0 and trunc and not term
    env = StackEnv(split="train")
    env.reset(seed=1)
    _, r, term, trunc, _ = env.step([0, 0, 1])
    assert env.tower() == [] and r == 0.0 and not trunc and not term
    # a full tower does not change
    full = env.empty_state()
    full[0::2], full[1::2] = 0, 1
    assert np.array_equal(env.transition(full, [4, 4, 0]), full)
    # episode limit
    env.reset(seed=2)
    env._goal = env.empty_state()  # unreachable (the empty tower is never a goal after a stack)
    for t in range(5):
        _, _, term, trunc, _ = env.step([0, 0, 0])
    assert trunc and not term and env._steps == 5


def test_layout_dimensions_and_registration():
    env = StackEnv()
    lay = env.node_layout
    assert lay.num_state == 10 and lay.state_dim == 60 and lay.action_dim == 12
    ids = grader_envs.registered_ids()
    for s in ("I", "S", "C"):
        for split in ("train", "test"):
            e = gym.make(f"grader/Stack-{s}-{split}-v0").unwrapped
            assert (e.setting, e.split) == (s, split)
            assert f"grader/Stack-{s}-{split}-v0" in ids


def test_true_graph_is_a_fixed_point_of_tying():
    # Instances of a tied type are exchangeable in the true dynamics: tying targets and the
    # sources of untied targets (CausalGraph.tied(sources=True), discover(tied_sources=True))
    # adds no edge to the true graph.
    g = StackEnv().true_graph
    assert g.layout.tied
    assert torch.equal(g.tied().adjacency, g.adjacency)
    assert torch.equal(g.tied(sources=True).adjacency, g.adjacency)


def test_true_graph_is_the_two_chains():
    env = StackEnv()
    lay = env.node_layout
    names = [nd.name for nd in lay.sources]
    expected = np.zeros((13, 10), dtype=bool)
    for i in range(5):
        for kind, act in (("colour", "colour"), ("shape", "shape")):
            t = names.index(f"{kind}{i}")
            expected[t, t] = True
            if i:
                expected[names.index(f"{kind}{i - 1}"), t] = True
            expected[names.index(act), t] = True
            expected[names.index("stop"), t] = True
    assert np.array_equal(env.true_graph.adjacency.numpy(), expected)
    assert env.true_graph.num_edges == 38


def test_interventions_on_non_parents_never_change_a_child():
    """Independent check of the true graph on reachable towers and random actions."""
    env = StackEnv()
    rng = np.random.default_rng(5)
    adj = env.true_graph.adjacency.numpy()
    lay = env.node_layout
    sizes = [nd.size for nd in lay.sources]
    # reachable states: random stacking sequences from the empty tower
    states = []
    for _ in range(600):
        s = env.empty_state()
        for _ in range(rng.integers(0, 6)):
            s = env.transition(s, [rng.integers(5), rng.integers(5), 0])
        states.append(s)
    states = np.array(states)
    actions = np.stack([rng.integers(0, 5, 600), rng.integers(0, 5, 600), rng.integers(0, 2, 600)], 1)
    base = env.batch_transition(states, actions)
    changed_any = np.zeros_like(adj)
    for src in range(13):
        for shift in range(1, sizes[src]):
            s, a = states.copy(), actions.copy()
            if src < 10:
                s[:, src] = (s[:, src] + shift) % sizes[src]
            else:
                a[:, src - 10] = (a[:, src - 10] + shift) % sizes[src]
            changed_any[src] |= (env.batch_transition(s, a) != base).any(0)
    assert not (changed_any & ~adj).any(), "a non-parent changed a child's next value"
    assert changed_any[adj].mean() > 0.9  # and (almost) every parent does change it somewhere


def test_setting_S_pairs_colour_with_shape_in_training_only():
    env, train = goals("S", "train")
    _, test = goals("S", "test")
    objs_train = [o for g in train for o in g]
    objs_test = [o for g in test for o in g]
    assert all(c == env.pairing[s] for c, s in objs_train)
    paired = np.mean([c == env.pairing[s] for c, s in objs_test])
    assert 0.15 < paired < 0.25  # independent colour: 1 / 5
    table = np.zeros((5, 5))
    for c, s in objs_test:
        table[c, s] += 1
    assert chi2_contingency(table).pvalue > 1e-3  # independence not rejected at test
    table_train = np.zeros((5, 5))
    for c, s in objs_train:
        table_train[c, s] += 1
    assert chi2_contingency(table_train).pvalue < 1e-10  # strongly dependent in training


def test_setting_C_train_goals_short_test_goals_up_to_five():
    _, train = goals("C", "train")
    _, test = goals("C", "test")
    k_train = np.bincount([len(g) for g in train], minlength=6)
    k_test = np.bincount([len(g) for g in test], minlength=6)
    assert k_train[3:].sum() == 0 and k_train[1] > 0 and k_train[2] > 0
    assert (k_test[1:] > 0.15 * len(test)).all()  # 1..5 roughly uniform


def test_setting_I_train_and_test_agree():
    _, train = goals("I", "train", seed=1)
    _, test = goals("I", "test", seed=2)
    k = np.stack([np.bincount([len(g) for g in train], minlength=6)[1:], np.bincount([len(g) for g in test], minlength=6)[1:]])
    assert chi2_contingency(k).pvalue > 1e-3
    objs = [o for g in train for o in g]
    table = np.zeros((5, 5))
    for c, s in objs:
        table[c, s] += 1
    assert chi2_contingency(table).pvalue > 1e-3


def test_checkers_render_and_seeding():
    env = StackEnv(render_mode="rgb_array")
    check_env(env, skip_render_check=False)
    check_env_specs(GymEnv("grader/Stack-C-train-v0"))
    env.reset(seed=3)
    before = env.render().copy()
    env.step([0, 1, 0])
    after = env.render()
    assert before.shape == after.shape and before.ndim == 3 and (before != after).any()
    a, b = StackEnv(), StackEnv()
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    assert np.array_equal(oa["desired_goal"], ob["desired_goal"])


@pytest.mark.parametrize("kwargs,match", [
    ({"setting": "X"}, "Unknown setting 'X' for Stack"),
    ({"split": "val"}, "Unknown split 'val'"),
    ({"num_slots": 1}, "num_slots must be an int >= 2"),
    ({"setting": "S", "num_colors": 4}, "num_colors must equal num_shapes"),
    ({"setting": "C", "num_slots": 2}, "num_slots must be >= 3"),
    ({"max_steps": 0}, "max_steps must be an int >= 1"),
    ({"stack_penalty": -1}, "stack_penalty must be >= 0"),
    ({"render_mode": "human"}, "Unknown render_mode"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StackEnv(**kwargs)


def test_bad_action():
    env = StackEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Invalid action"):
        env.step([5, 0, 0])
    with pytest.raises(ValueError, match="Invalid action"):
        env.step(3)
