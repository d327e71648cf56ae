import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from scipy.stats import ks_2samp
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs

import grader_envs
from grader_envs.crash import ABSENT, HIT, NOT_HIT, CrashEnv, _contexts


def test_registered_ids():
    ids = grader_envs.registered_ids()
    assert "grader/Crash-v0" in ids
    for setting in "ISC":
        for split in ("train", "test"):
            env = gym.make(f"grader/Crash-{setting}-{split}-v0").unwrapped
            assert (env.setting, env.split) == (setting, split)


def test_layout_uses_highway_env_objects():
    from highway_env.road.road import Road
    from highway_env.vehicle.kinematics import Vehicle

    env = CrashEnv()
    assert isinstance(env.road, Road) and all(isinstance(v, Vehicle) for v in env.road.vehicles)
    lay = env.node_layout
    assert lay.state_dim == 30 and lay.action_dim == 8 and env.action_space.shape == (8,)
    assert {nd.kind for nd in lay.state[:12]} == {"continuous"} and lay.state[12].kind == "categorical"


def test_checkers_render_and_seeding():
    env = CrashEnv(render_mode="rgb_array")
    check_env(env, skip_render_check=False)
    check_env_specs(GymEnv("grader/Crash-C-test-v0"))
    env.reset(seed=3)
    before = env.render().copy()
    for _ in range(5):
        env.step(env.expert_action())
    after = env.render()
    assert before.shape == (160, 600, 3) and before.dtype == np.uint8 and (before != after).any()
    a, b = CrashEnv(), CrashEnv()
    for env in (a, b):
        env.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(30):
        act = rng.uniform(-1, 1, 8).astype(np.float32)
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
        assert np.array_equal(oa["observation"], ob["observation"]) and ra == rb
    c = CrashEnv()
    assert not np.array_equal(c.reset(seed=8)[0]["observation"], b.reset(seed=7)[0]["observation"])


def test_transition_equals_step():
    env = CrashEnv(setting="C", split="test")
    rng = np.random.default_rng(0)
    for ep in range(5):
        env.reset(seed=ep)
        for _ in range(30):
            s = env.get_state()
            a = env.expert_action() if rng.random() < 0.7 else rng.uniform(-1, 1, 8).astype(np.float32)
            pred = env.transition(s, a)
            assert np.array_equal(env.get_state(), s)  # transition leaves the episode as it was
            obs, *_ = env.step(a)
            assert np.allclose(obs["observation"], pred.astype(np.float32))


def _parents(graph, target):
    return set(graph.parents(target))


def test_car_headings_stay_continuous_around_their_driving_direction():
    """Cars 2 and 3 drive towards -x (heading pi): wrapped to (-pi, pi], random steering made their
    heading jump by 2 pi in ~10 % of the steps; wrapped around their direction, never."""
    env = CrashEnv()
    rng = np.random.default_rng(0)
    heading = slice(3, 24, 4)  # ego, ped0, ped1, car1, car2, car3
    jumps, steps = np.zeros(6), 0
    for ep in range(20):
        env.reset(seed=ep)
        state = env.get_state()
        assert np.allclose(state[heading][4:], np.pi)
        for _ in range(30):
            env._simulate(rng.uniform(-1, 1, 8))
            nxt = env.get_state()
            jumps += np.abs(nxt[heading] - state[heading]) > np.pi
            steps += 1
            state = nxt
            assert (state[heading][4:] > 0).all() and (state[heading][4:] <= 2 * np.pi).all()
            assert (np.abs(state[heading][:4]) <= np.pi).all()
    assert jumps[[0, 3, 4, 5]].sum() == 0 and steps == 600


def test_true_graph_is_a_fixed_point_of_tying():
    # Instances of a tied type are exchangeable in the true dynamics: tying targets and the
    # sources of untied targets (CausalGraph.tied(sources=True), discover(tied_sources=True))
    # adds no edge to the true graph.
    g = CrashEnv().true_graph
    assert g.layout.tied
    assert torch.equal(g.tied().adjacency, g.adjacency)
    assert torch.equal(g.tied(sources=True).adjacency, g.adjacency)


def test_true_graph_has_the_causal_story():
    g = CrashEnv().true_graph
    assert {"car1_pos", "ped0_pos", "ego_pos", "ego_vel"} <= _parents(g, "ego_vel")  # occlusion -> braking
    assert {"ped0_pos", "ego_pos", "ego_vel", "crash0"} <= _parents(g, "crash0")
    for car in ("car2", "car3"):
        for target in g.layout.state_names:
            if not target.startswith(car):
                assert not {f"{car}_pos", f"{car}_vel", f"{car}_act"} & _parents(g, target), (car, target)
    assert _parents(g, "ego_pos") == {"ego_pos", "ego_vel"}
    # the two pedestrian slots are instances of one type
    assert {p.replace("0", "1") for p in _parents(g, "crash0")} == _parents(g, "crash1")
    assert g.tied().adjacency.sum() == g.adjacency.sum()


def test_interventions_on_non_parents_never_change_a_child():
    env = CrashEnv()
    rng = np.random.default_rng(123)
    states, actions = _contexts(150, rng)  # other contexts than the derivation's
    adj = env.true_graph.adjacency.numpy()
    lay = env.node_layout
    cuts = np.concatenate([[0], np.cumsum([nd.size for nd in lay.state])])
    a_cuts = np.concatenate([[0], np.cumsum([nd.size for nd in lay.action])])
    base = env.batch_transition(states, actions)
    for src, node in enumerate(lay.sources):
        s, a = states.copy(), actions.copy()
        if src < lay.num_state:
            lo, hi = cuts[src], cuts[src + 1]
            s[:, lo:hi] = s[rng.permutation(len(s)), lo:hi] if node.kind == "continuous" else np.eye(node.size)[
                rng.integers(node.size, size=len(s))]
        else:
            lo, hi = a_cuts[src - lay.num_state], a_cuts[src - lay.num_state + 1]
            a[:, lo:hi] = rng.uniform(-1, 1, (len(a), hi - lo))
        diff = env.batch_transition(s, a) != base
        changed = np.array([diff[:, cuts[j]:cuts[j + 1]].any() for j in range(lay.num_state)])
        assert not (changed & ~adj[src]).any(), (node.name, [lay.state_names[j] for j in np.flatnonzero(changed & ~adj[src])])


def test_car1_blocks_the_view_and_a_hidden_pedestrian_is_hit():
    env = CrashEnv()
    env.reset(seed=0)
    state = env.get_state()
    state[0:4] = [0.0, 0.0, 6.0, 0.0]  # ego
    state[4:8] = [8.0, 3.5, 0.0, -np.pi / 2]  # pedestrian in Car 1's lane, 8 m ahead
    state[12:16] = [5.0, 4.0, 0.0, 0.0]  # Car 1 between them
    env.set_state(state)
    assert not env._ego_sees_a_pedestrian()
    assert env.seen_pedestrians() == (False, False)
    assert env.transition(state, np.zeros(8))[2] > 6.0 - 1e-9  # no braking
    state[12:14] = [-20.0, 4.0]  # Car 1 elsewhere
    env.set_state(state)
    assert env._ego_sees_a_pedestrian()
    assert env.seen_pedestrians() == (True, False)  # the second slot is absent in setting I
    state[8:10] = state[4:6]  # an absent pedestrian is never seen, wherever its slot says it is
    env.set_state(state)
    assert env.seen_pedestrians() == (True, False)
    state[27:30] = [1.0, 0.0, 0.0]  # ... and a present one there is
    env.set_state(state)
    assert env.seen_pedestrians() == (True, True)
    state[8:10], state[27:30] = 0.0, [0.0, 0.0, 1.0]  # absent again
    assert env.transition(state, np.zeros(8))[2] < 6.0  # brakes
    # a hidden pedestrian stepping out in front: the ego cannot stop and hits it
    env.reset(seed=0)
    state[12:14] = [5.0, 4.0]
    state[4:6] = [6.5, 2.6]
    env.set_state(state)
    for _ in range(10):
        env.step(np.array([1, 0, 0, 0, 0, 0, 0, 0], dtype=np.float32))
    assert env.crash[0] == HIT


def distances(setting, split, n=300):
    env = CrashEnv(setting=setting, split=split)
    out = []
    for ep in range(n):
        obs, _ = env.reset(seed=ep)
        s = obs["observation"]
        out.append((s[4] - s[0], s[25] , np.argmax(s[27:30])))  # ego-ped0 distance, crash0 not-hit, crash1 code
    return np.array(out)


def test_setting_S_distance_constant_only_in_training():
    train, test = distances("S", "train"), distances("S", "test")
    assert train[:, 0].std() < 1e-5
    assert test[:, 0].std() > 2.0
    assert ks_2samp(train[:, 0], test[:, 0]).pvalue < 1e-6


def test_setting_C_second_pedestrian_only_at_test():
    train, test = distances("C", "train", 100), distances("C", "test", 100)
    assert (train[:, 2] == ABSENT).all() and (test[:, 2] == NOT_HIT).all()
    obs, _ = CrashEnv(setting="C", split="test").reset(seed=0)
    assert obs["desired_goal"].tolist() == [0, 1, 0, 0, 1, 0]  # both hit
    obs, _ = CrashEnv(setting="C", split="train").reset(seed=0)
    assert obs["desired_goal"].tolist() == [0, 1, 0, 0, 0, 1]  # one hit, second absent


def test_setting_I_train_and_test_agree():
    train, test = distances("I", "train"), distances("I", "test")
    assert ks_2samp(train[:, 0], test[:, 0]).pvalue > 1e-3
    assert train[:, 0].std() > 2.0


def test_expert_reaches_the_goal_often():
    env = gym.make("grader/Crash-I-test-v0").unwrapped
    wins = 0
    for ep in range(40):
        env.reset(seed=ep)
        for _ in range(env.max_steps):
            _, reward, term, trunc, info = env.step(env.expert_action())
            if term or trunc:
                break
        wins += int(term and reward == 1.0 and info["is_success"])
    assert wins >= 34, wins  # measured 95.0 % over 200 episodes (parked scene, 20 deg); random actions 7.3 %
    rand, rng = 0, np.random.default_rng(0)
    for ep in range(40):
        env.reset(seed=ep)
        for _ in range(env.max_steps):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 8).astype(np.float32))
            if term or trunc:
                break
        rand += int(term)
    assert rand < wins


@pytest.mark.parametrize("setting", ["I", "C"])
def test_parked_scene_starts_with_car1_hiding_the_kerb(setting):
    """Default scene: Car 1 stands 1.5-3.5 m before pedestrian 0, the pedestrians wait at the kerb
    facing the road; the scene "open" keeps the earlier start (Car 1 driving 5-15 m ahead, the
    pedestrians on the sidewalk facing along the road)."""
    for scene in ("parked", "open"):
        env = CrashEnv(setting=setting, split="test", scene=scene)
        for ep in range(50):
            s = env.reset(seed=ep)[0]["observation"]
            behind, car_speed = s[4] - s[12], s[14]
            peds = [s[4 + 4 * k:8 + 4 * k] for k in range(env.num_pedestrians)]
            if scene == "parked":
                assert 1.5 <= behind <= 3.5 and 0.0 <= car_speed <= 1.0
                assert all(p[1] == 6.5 and p[3] == pytest.approx(-np.pi / 2) and p[2] == 0.0 for p in peds)
            else:
                assert 5.0 <= s[12] <= 15.0 and all(p[1] == 8.5 and p[3] == 0.0 for p in peds)
        assert not env._ego_sees_a_pedestrian()  # nothing within 15 m at the start


def test_random_actions_crash_rarely_and_only_in_the_parked_scene():
    rng = np.random.default_rng(0)
    wins = {}
    for scene in ("parked", "open"):
        env = CrashEnv(setting="I", split="test", scene=scene, ped_steering=60)  # the measured limit
        wins[scene] = 0
        for ep in range(300):
            env.reset(seed=ep)
            for _ in range(env.max_steps):
                _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 8))
                if term or trunc:
                    break
            wins[scene] += int(term)
    # measured: 1.3 % (parked) and 0 / 1000 (open) over 1000 episodes
    assert 1 <= wins["parked"] <= 15 and wins["open"] <= 1, wins


def _random_hits(env, episodes, rng, car1_away=False):
    hits = 0
    for ep in range(episodes):
        env.reset(seed=ep)
        if car1_away:  # nothing can hide the pedestrian
            env.cars[0].position = np.array([-60.0, 4.0])
        for _ in range(env.max_steps):
            a = rng.uniform(-1, 1, 8)
            if car1_away:
                a[2:4] = (-1.0, 0.0)
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        hits += int(term)
    return hits


def test_pedestrian_steering_limit():
    """``ped_steering`` (degrees) scales the pedestrians' steering command only: a full left
    command turns them less at 20 than at 60 deg, uniform random actions then crash more often
    (measured over 1000 test episodes: 7.3 % at 20 vs 1.3 % at 60), a hit still needs Car 1's
    cover (0 of 1000 at either limit with Car 1 out of the scene), and the graph is unchanged."""
    turns = {}
    for deg in (60, 20):
        env = CrashEnv(setting="I", split="test", ped_steering=deg)
        env.reset(seed=0)
        env.peds[0].speed = 1.5
        h0 = env.peds[0].heading
        env.step(np.array([0, 1, 0, 0, 0, 0, 0, 0], dtype=np.float64))
        turns[deg] = env.peds[0].heading - h0
    assert 0 < turns[20] < 0.5 * turns[60], turns
    hits = {deg: _random_hits(CrashEnv(setting="I", split="test", ped_steering=deg), 300,
                              np.random.default_rng(0)) for deg in (60, 20)}
    assert hits[20] >= 10 and hits[20] > 2 * hits[60], hits
    assert _random_hits(CrashEnv(setting="I", split="test", ped_steering=20), 300,
                        np.random.default_rng(1), car1_away=True) == 0
    env = CrashEnv(ped_steering=20)
    assert torch.equal(env.derive_true_graph().adjacency, env.true_graph.adjacency)


def test_exploration_script_rates():
    """``benchmarks/crash_exploration.py``: the scripted expert still solves the scene with the
    pedestrians' 20-deg steering (95 % of 200 measured), and without Car 1 nothing crashes."""
    from crash_exploration import success_rate
    env = CrashEnv(setting="I", split="test", ped_steering=20)
    assert success_rate(env, 20, "expert") >= 0.8
    assert success_rate(env, 100, "random_no_car1", seed=3) == 0.0


def test_exploration_script_noise_kinds():
    """``--noise``: held actions repeat for K steps, colored sequences stay in [-1, 1] and are
    smoother than white noise; an unknown kind is an error naming it."""
    from crash_exploration import random_actions
    rng = np.random.default_rng(0)
    held = random_actions(rng, 30, "hold:4")
    assert held.shape == (30, 8) and np.array_equal(held[4], held[7]) and not np.array_equal(held[3], held[4])
    white = random_actions(rng, 30, "white")
    red = random_actions(rng, 30, "colored:2")
    assert red.shape == (30, 8) and np.abs(red).max() <= 1.0 and np.abs(white).max() <= 1.0
    lag1 = [np.mean([np.corrcoef(x[:-1, d], x[1:, d])[0, 1] for d in range(8)]) for x in (white, red)]
    assert lag1[1] > 0.5 > lag1[0], lag1
    with pytest.raises(ValueError, match="pink"):
        random_actions(rng, 30, "pink")


def test_exact_model_random_shooting_finishes_the_experts_crash():
    """``benchmarks/crash_planning_ceiling.py``'s planner, handed over 10 steps before the scripted
    expert's crash, creates the crash itself (8 of 8 episodes were measured at 200 x 10)."""
    from crash_planning_ceiling import plan

    env, sim = CrashEnv(setting="I", split="test"), CrashEnv(setting="I", split="test")
    rng, wins, tried = np.random.default_rng(0), 0, 0
    for ep in range(10):
        env.reset(seed=ep)
        steps = 0
        for steps in range(1, env.max_steps + 1):
            _, _, term, trunc, _ = env.step(env.expert_action())
            if term or trunc:
                break
        if not term or steps <= 10:
            continue
        obs, _ = env.reset(seed=ep)
        for _ in range(steps - 10):
            obs, *_ = env.step(env.expert_action())
        goal = obs["desired_goal"].reshape(2, 3).argmax(-1)
        for _ in range(env.max_steps - (steps - 10)):
            a, _ = plan(sim, obs["observation"].astype(np.float64), goal, 10, 100, 0.99, rng)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        wins, tried = wins + int(term), tried + 1
        if tried == 3:
            break
    assert tried == 3 and wins >= 2, (wins, tried)


def test_training_episodes_go_on_after_success_and_reward_once():
    env = CrashEnv(setting="I", split="train")
    for ep in range(20):
        env.reset(seed=ep)
        rewards = []
        for _ in range(30):
            _, r, term, trunc, info = env.step(env.expert_action())
            assert not term
            rewards.append(r)
        if info["is_success"]:
            assert trunc and sum(rewards) == 1.0
            g = env.compute_reward(np.stack([env._obs()["achieved_goal"]] * 2), np.stack([env._obs()["desired_goal"]] * 2))
            assert g.tolist() == [1.0, 1.0]
            return
    pytest.fail("no training episode reached the goal")


@pytest.mark.parametrize("kwargs,match", [
    ({"setting": "X"}, "Unknown setting 'X' for Crash"),
    ({"split": "val"}, "Unknown split 'val'"),
    ({"max_steps": 0}, "max_steps must be an int >= 1"),
    ({"max_steps": 2.5}, "max_steps must be an int >= 1"),
    ({"render_mode": "human"}, "Unknown render_mode"),
    ({"scene": "street"}, "Unknown scene 'street' for Crash"),
    ({"ped_steering": 0}, "ped_steering must be a number of degrees in"),
    ({"ped_steering": 90}, "ped_steering must be a number of degrees in"),
    ({"ped_steering": "20"}, "ped_steering must be a number of degrees in"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CrashEnv(**kwargs)


def test_bad_action():
    env = CrashEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Invalid action"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="Invalid action"):
        env.step(np.full(8, np.nan))
