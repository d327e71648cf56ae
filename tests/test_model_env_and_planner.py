import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase, GymEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

import grader_envs  # noqa: F401
from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModel, Node, NodeLayout, RandomShootingPlanner
from torchrl_grader.modules import EpsilonGreedyPlanner


class CounterEnv(EnvBase):
    """Not batch-locked toy env with a known optimal first action.

    State x (float). Action: OneHot(3) adding -1, 0, +1, or Categorical / Bounded variants.
    Reward -|x - 3|; done when x == 3. From x = 0 the optimal first action is "+1".
    """

    def __init__(self, kind="onehot"):
        super().__init__(batch_size=torch.Size([]))
        self._batch_locked = False
        self.kind = kind
        self.observation_spec = Composite(observation=Unbounded(1))
        if kind == "onehot":
            self.action_spec = OneHot(3)
        elif kind == "categorical":
            self.action_spec = Categorical(3, shape=(1,))
        else:
            self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(1)

    def _delta(self, action):
        if self.kind == "onehot":
            return (action.float().argmax(-1, keepdim=True) - 1).float()
        if self.kind == "categorical":
            return (action - 1).float()
        return action

    def _reset(self, td=None):
        return TensorDict({"observation": torch.zeros(*(td.batch_size if td is not None else ()), 1)}, td.batch_size if td is not None else [])

    def _step(self, td):
        x = td["observation"] + self._delta(td["action"])
        done = (x - 3).abs() < 1e-6
        return TensorDict({"observation": x, "reward": -(x - 3).abs(), "done": done, "terminated": done.clone()}, td.batch_size)

    def _set_seed(self, seed):
        return None


@pytest.mark.parametrize("kind", ["onehot", "categorical"])
def test_planner_finds_optimal_first_action(kind):
    env = CounterEnv(kind)
    planner = RandomShootingPlanner(env, planning_horizon=3, num_candidates=200)
    td = TensorDict({"observation": torch.zeros(4, 1)}, [4])  # a batch of start states
    action = planner(td)["action"]
    if kind == "onehot":
        assert (action.float().argmax(-1) == 2).all()
    else:
        assert (action.squeeze(-1) == 2).all()


def test_planner_bounded_actions_in_range_and_best():
    env = CounterEnv("bounded")
    planner = RandomShootingPlanner(env, planning_horizon=3, num_candidates=500)
    acts = planner.sample_actions(torch.Size([1000]))
    assert acts.min() >= -1 and acts.max() <= 1 and acts.std() > 0.4
    a = planner(TensorDict({"observation": torch.zeros(1)}, []))["action"]
    assert a.item() > 0.7  # moving towards 3 as fast as possible


def test_planner_masks_rewards_after_done():
    # A candidate that reaches the goal early and then "would" collect negative rewards must not be
    # penalised for them: from x=2, "+1" reaches x=3 (done) at once.
    env = CounterEnv("onehot")
    planner = RandomShootingPlanner(env, planning_horizon=4, num_candidates=300)
    a = planner(TensorDict({"observation": torch.full((1,), 2.0)}, []))["action"]
    assert a.float().argmax().item() == 2


def test_planner_tie_break_is_random():
    env = CounterEnv("onehot")

    class Flat(CounterEnv):
        def _step(self, td):
            out = super()._step(td)
            out["reward"] = torch.zeros_like(out["reward"])
            out["done"] = torch.zeros_like(out["done"])
            out["terminated"] = torch.zeros_like(out["terminated"])
            return out

    planner = RandomShootingPlanner(Flat(), planning_horizon=1, num_candidates=30)
    firsts = {planner(TensorDict({"observation": torch.zeros(1)}, []))["action"].float().argmax().item() for _ in range(30)}
    assert firsts == {0, 1, 2}


def test_planner_errors():
    locked = GymEnv("grader/Chemistry-v0")
    with pytest.raises(ValueError, match="batch_locked"):
        RandomShootingPlanner(locked, 2, 10)
    env = CounterEnv("onehot")
    env.action_spec = Unbounded(1)
    with pytest.raises(ValueError, match="action specs; the env's 'action' spec is Unbounded"):
        RandomShootingPlanner(env, 2, 10)
    with pytest.raises(ValueError, match="planning_horizon and num_candidates"):
        RandomShootingPlanner(CounterEnv(), 0, 10)


def chem_model_env(reward_type="dense"):
    env = GymEnv("grader/Chemistry-v0", num_objects=3, num_colors=3)
    base = env._env.unwrapped
    wm = CausalWorldModel(base.node_layout, base.true_graph, hidden_size=8)
    return env, CausalModelEnv(wm, action_spec=env.action_spec, reward_type=reward_type)


def test_model_env_specs_and_not_batch_locked():
    real, menv = chem_model_env()
    assert not menv.batch_locked
    start = real.reset()
    check_env_specs(menv, tensordict=menv.reset(start.select("observation", "desired_goal")))
    batch = start.select("observation", "desired_goal").expand(7).clone()
    out = menv.rollout(3, auto_reset=False, tensordict=menv.reset(batch), break_when_any_done=True)
    assert out.batch_size[0] == 7


def test_model_env_goal_reward_and_done():
    layout = NodeLayout([Node("a", 2), Node("b", 2)], [Node("u", 2)])
    wm = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=4)
    menv = CausalModelEnv(wm)
    obs = torch.tensor([[1.0, 0.0, 1.0, 0.0]])
    for desired, reward, done in (([1.0, 0.0, 1.0, 0.0], 0.0, True), ([0.0, 1.0, 1.0, 0.0], -0.5, False),
                                   ([0.0, 1.0, 0.0, 1.0], -1.0, False)):
        r, d = menv._outcome(obs, torch.tensor([desired]))
        assert r.item() == reward and d.item() == done
    sparse = CausalModelEnv(wm, reward_type="sparse")
    r, d = sparse._outcome(obs, obs)
    assert r.item() == 1.0 and d.item()


def test_model_env_expected_rewards_are_expectations_under_the_model():
    layout = NodeLayout([Node("a", 3), Node("b", 2), Node("c", 2)], [Node("u", 2)])
    torch.manual_seed(0)
    wm = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=4)
    menv = CausalModelEnv(wm, goal_nodes=["a", "c"], reward_type="expected_sparse")
    edense = CausalModelEnv(wm, goal_nodes=["a", "c"], reward_type="expected_dense")
    dense = CausalModelEnv(wm, goal_nodes=["a", "c"])
    obs = torch.eye(3)[torch.randint(3, (6,))]
    obs = torch.cat([obs, torch.eye(2)[torch.randint(2, (6,))], torch.eye(2)[torch.randint(2, (6,))]], -1)
    desired = torch.cat([torch.eye(3)[torch.randint(3, (6,))], torch.eye(2)[torch.randint(2, (6,))]], -1)
    action = torch.eye(2)[torch.randint(2, (6,))]
    td = TensorDict({"observation": obs, "desired_goal": desired, "action": action}, [6])
    with torch.no_grad():
        out = menv.step(menv.reset(td.clone()).set("action", action))["next"]
        ref = dense.step(dense.reset(td.clone()).set("action", action))["next"]
        mean = edense.step(edense.reset(td.clone()).set("action", action))["next", "reward"]
        logits = wm.forward_params(obs, action)
    pa = (logits[:, 0, :3].softmax(-1) * desired[:, :3]).sum(-1)
    pc = (logits[:, 2, :2].softmax(-1) * desired[:, 3:]).sum(-1)
    torch.testing.assert_close(out["reward"].squeeze(-1), pa * pc)
    torch.testing.assert_close(mean.squeeze(-1), (pa + pc) / 2 - 1)
    assert ((out["reward"] > 0) & (out["reward"] < 1)).all()
    # the imagined state and done are the most likely ones, as with the other reward types
    torch.testing.assert_close(out["observation"], ref["observation"])
    assert torch.equal(out["done"], ref["done"])
    cont = NodeLayout([Node("x", 1, kind="continuous")], [Node("u", 2)])
    with pytest.raises(ValueError, match="categorical goal nodes; \\['x'\\] are continuous"):
        CausalModelEnv(CausalWorldModel(cont, CausalGraph.full(cont), hidden_size=4), reward_type="expected_dense")


def test_model_env_finished_episodes_are_absorbing_and_cem_runs_past_them():
    """Every start reaches the goal at step 1 (the goal is the model's own prediction); a rollout that
    does not stop at done, and TorchRL's CEMPlanner, carry the finished episodes on unchanged."""
    from torchrl.modules import CEMPlanner

    layout = NodeLayout([Node("a", 3), Node("b", 2)], [Node("u", 1, kind="continuous")])
    torch.manual_seed(0)
    wm = CausalWorldModel(layout, CausalGraph.empty(layout), hidden_size=4)  # ignores the action
    menv = CausalModelEnv(wm, action_spec=Bounded(-1.0, 1.0, shape=(1,)), reward_type="sparse")
    obs = torch.cat([torch.eye(3)[torch.randint(3, (8,))], torch.eye(2)[torch.randint(2, (8,))]], -1)
    with torch.no_grad():
        goal = wm.predict(obs, torch.zeros(8, 1))
        start = menv.reset(TensorDict({"observation": obs, "desired_goal": goal}, [8]))
        traj = menv.rollout(4, auto_reset=False, tensordict=start, break_when_any_done=False)
    assert traj.batch_size == torch.Size([8, 4])
    assert traj["next", "done"].all()
    assert torch.equal(traj["next", "reward"][:, 0], torch.ones(8, 1))
    assert torch.equal(traj["next", "reward"][:, 1:], torch.zeros(8, 3, 1))  # sparse: 0 after done
    for t in range(1, 4):  # the state is kept
        torch.testing.assert_close(traj["next", "observation"][:, t], goal)
    with torch.no_grad():
        action = CEMPlanner(menv, planning_horizon=3, optim_steps=2, num_candidates=8, top_k=2)(start)["action"]
    assert action.shape == (8, 1) and (action.abs() <= 1).all()
    with pytest.raises(RuntimeError, match="no start-state distribution"):
        menv.reset(TensorDict({"_reset": torch.ones(8, 1, dtype=torch.bool)}, [8]))


def test_model_env_errors():
    layout = NodeLayout([Node("a", 2)], [Node("u", 2)])
    wm = CausalWorldModel(layout, CausalGraph.full(layout), hidden_size=4)
    with pytest.raises(ValueError, match="Unknown reward_type"):
        CausalModelEnv(wm, reward_type="shaped")
    with pytest.raises(ValueError, match="goal_nodes \\['z'\\]"):
        CausalModelEnv(wm, goal_nodes=["z"])
    with pytest.raises(ValueError, match="starts from real observations"):
        CausalModelEnv(wm).reset()


def test_planner_on_model_env_with_true_model_solves_one_step_goal():
    # Plug the exact Chemistry transition in as the "world model" check: the learned-model path is
    # exercised in the recipe tests; here the planner must pick the one intervention that reaches a
    # goal one step away.
    real, menv = chem_model_env()
    base = real._env.unwrapped
    start = real.reset()
    state = start["observation"].view(3, 3).argmax(-1).numpy()
    goal = base.transition(state, 4)  # object 1 -> colour 1
    start["desired_goal"] = torch.nn.functional.one_hot(torch.as_tensor(goal), 3).float().flatten()

    class Exact(torch.nn.Module):
        layout = base.node_layout

        def predict(self, obs, act):
            s = obs.view(-1, 3, 3).argmax(-1)
            a = act.float().argmax(-1)
            nxt = torch.stack([torch.as_tensor(base.transition(si.numpy(), int(ai))) for si, ai in zip(s, a)])
            return torch.nn.functional.one_hot(nxt, 3).float().flatten(-2)

    menv.world_model = Exact()
    planner = RandomShootingPlanner(menv, planning_horizon=1, num_candidates=60)
    action = planner(menv.reset(start.select("observation", "desired_goal")))["action"]
    assert base.transition(state, int(action.argmax())).tolist() == goal.tolist()


def test_epsilon_greedy_planner_explores_only_when_random():
    env = CounterEnv("onehot")
    planner = RandomShootingPlanner(env, planning_horizon=3, num_candidates=100)
    policy = EpsilonGreedyPlanner(planner, eps=1.0)
    td = TensorDict({"observation": torch.zeros(300, 1)}, [300])
    with set_exploration_type(ExplorationType.RANDOM):
        random_actions = policy(td.clone())["action"].float().argmax(-1)
    assert set(random_actions.tolist()) == {0, 1, 2}
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = policy(td.clone())["action"].float().argmax(-1)
    assert (greedy == 2).all()
    with pytest.raises(ValueError, match="eps must lie in \\[0, 1\\]"):
        EpsilonGreedyPlanner(planner, eps=1.5)


@pytest.mark.parametrize("kind", ["onehot", "categorical"])
def test_categorical_cem_finds_optimal_first_action(kind):
    from torchrl_grader.modules import CategoricalCEMPlanner

    planner = CategoricalCEMPlanner(CounterEnv(kind), planning_horizon=3, num_candidates=30, optim_steps=3)
    action = planner(TensorDict({"observation": torch.zeros(4, 1)}, [4]))["action"]
    first = action.float().argmax(-1) if kind == "onehot" else action.squeeze(-1)
    assert (first == 2).all()
    with pytest.raises(ValueError, match="needs a OneHot or Categorical action spec"):
        CategoricalCEMPlanner(CounterEnv("bounded"), 2, 10)


def test_bounded_cem_one_iteration_is_random_shooting():
    """optim_steps=1 draws and picks exactly as RandomShootingPlanner (same seed, same action)."""
    from torchrl_grader.modules import BoundedCEMPlanner

    env, td = CounterEnv("bounded"), TensorDict({"observation": torch.full((8, 1), 1.5)}, [8])
    torch.manual_seed(3)
    rs = RandomShootingPlanner(env, planning_horizon=3, num_candidates=40, gamma=0.9)(td.clone())["action"]
    torch.manual_seed(3)
    cem = BoundedCEMPlanner(env, planning_horizon=3, num_candidates=40, gamma=0.9, optim_steps=1)(td.clone())["action"]
    assert torch.equal(rs, cem)


def test_bounded_cem_refines_beyond_random_shooting_at_equal_cost():
    """From x = 2.63 the one-step optimum is a = 0.37 (reward -|x + a - 3|). 4 CEM iterations of 16
    candidates (64 rollouts) land much closer to it than random shooting with 64 candidates
    (measured, seed 0: mean error 0.0023 vs 0.0155 over 256 start states), and stay in the box."""
    from torchrl_grader.modules import BoundedCEMPlanner

    env, td = CounterEnv("bounded"), TensorDict({"observation": torch.full((256, 1), 2.63)}, [256])
    torch.manual_seed(0)
    rs = RandomShootingPlanner(env, planning_horizon=1, num_candidates=64)(td.clone())["action"]
    torch.manual_seed(0)
    cem = BoundedCEMPlanner(env, planning_horizon=1, num_candidates=16, optim_steps=4, top_k=4)(td.clone())["action"]
    assert (cem - 0.37).abs().mean() < 0.5 * (rs - 0.37).abs().mean()
    assert cem.min() >= -1 and cem.max() <= 1
    # A long horizon towards a far target: the plan's first action is the largest step.
    far = BoundedCEMPlanner(env, planning_horizon=3, num_candidates=50, optim_steps=3)
    assert far(TensorDict({"observation": torch.zeros(1)}, []))["action"].item() > 0.7


def test_bounded_cem_bad_input():
    from torchrl_grader.modules import BoundedCEMPlanner

    with pytest.raises(ValueError, match="needs a Bounded action spec, got OneHot"):
        BoundedCEMPlanner(CounterEnv("onehot"), 2, 10)
    with pytest.raises(ValueError, match="optim_steps must be >= 1"):
        BoundedCEMPlanner(CounterEnv("bounded"), 2, 10, optim_steps=0)
    with pytest.raises(ValueError, match="top_k must lie in"):
        BoundedCEMPlanner(CounterEnv("bounded"), 2, 10, top_k=11)
    with pytest.raises(ValueError, match="smoothing must lie in"):
        BoundedCEMPlanner(CounterEnv("bounded"), 2, 10, smoothing=1.0)


class LockEnv(EnvBase):
    """Combination lock: 10 actions, the code 3-1-4-1 opens it (reward 1, done); any wrong digit
    resets the progress. Rewards are 0 until the lock opens, so only a search that keeps distinct
    states finds the code; 200 random sequences of 4 digits find it with probability ~2%."""

    code = (3, 1, 4, 1)

    def __init__(self):
        super().__init__(batch_size=torch.Size([]))
        self._batch_locked = False
        self.observation_spec = Composite(observation=Unbounded(1))
        self.action_spec = OneHot(10)
        self.reward_spec = Unbounded(1)

    def _reset(self, td=None):
        shape = td.batch_size if td is not None else torch.Size([])
        return TensorDict({"observation": torch.zeros(*shape, 1)}, shape)

    def _step(self, td):
        progress = td["observation"].long()
        digit = td["action"].long().argmax(-1, keepdim=True)
        expected = torch.tensor(self.code)[progress.clamp(max=3)]
        progress = torch.where(digit == expected, progress + 1, torch.zeros_like(progress))
        done = progress == 4
        return TensorDict({"observation": progress.float(), "reward": done.float(), "done": done,
                           "terminated": done.clone()}, td.batch_size)

    def _set_seed(self, seed):
        return None


def test_beam_search_finds_deceptive_plan_random_shooting_misses():
    from torchrl_grader.modules import BeamSearchPlanner

    td = TensorDict({"observation": torch.zeros(4, 1)}, [4])
    beam = BeamSearchPlanner(LockEnv(), planning_horizon=4, beam_width=6)
    assert (beam(td.clone())["action"].long().argmax(-1) == 3).all()
    # from progress 2 the next digit is 4
    assert beam(TensorDict({"observation": torch.full((1,), 2.0)}, []))["action"].long().argmax().item() == 4
    torch.manual_seed(0)
    rs = RandomShootingPlanner(LockEnv(), planning_horizon=4, num_candidates=200)
    firsts = rs(td.clone())["action"].long().argmax(-1)
    assert not (firsts == 3).all()  # all-zero returns: random shooting picks at random


@pytest.mark.parametrize("kind", ["onehot", "categorical"])
def test_beam_search_counter_env_and_errors(kind):
    from torchrl_grader.modules import BeamSearchPlanner

    planner = BeamSearchPlanner(CounterEnv(kind), planning_horizon=3, beam_width=3)
    action = planner(TensorDict({"observation": torch.zeros(2, 1)}, [2]))["action"]
    first = action.float().argmax(-1) if kind == "onehot" else action.squeeze(-1)
    assert (first == 2).all()
    with pytest.raises(ValueError, match="needs a OneHot, Categorical or MultiOneHot action spec"):
        BeamSearchPlanner(CounterEnv("bounded"), 2, 4)
    with pytest.raises(ValueError, match="must be >= 1"):
        BeamSearchPlanner(CounterEnv(kind), 2, 0)


def test_beam_search_on_multi_one_hot_stack_with_exact_model():
    """Stack's action is MultiOneHot(5, 5, 2): beam search enumerates the 50 joint actions. With the
    exact dynamics as the model it builds 5-object towers, where random shooting (500 x 5) often
    commits to a half-right object (exact-model ceiling ~0.64, see README)."""
    from torchrl.data import MultiOneHot

    from torchrl_grader.modules import BeamSearchPlanner

    env = grader_envs.StackEnv(setting="I", split="test")

    class ExactStack(EnvBase):
        def __init__(self):
            super().__init__(batch_size=torch.Size([]))
            self._batch_locked = False
            self.observation_spec = Composite(observation=Unbounded(10))
            self.action_spec = MultiOneHot([5, 5, 2])
            self.reward_spec = Unbounded(1)

        def _reset(self, td):
            return td.clone()

        def _step(self, td):
            s = td["observation"].long().reshape(-1, 10).numpy()
            a = td["action"].long().reshape(-1, 12)
            codes = torch.stack([a[:, :5].argmax(-1), a[:, 5:10].argmax(-1), a[:, 10:].argmax(-1)], -1).numpy()
            nxt = torch.as_tensor(env.batch_transition(s, codes)).reshape(td["observation"].shape)
            match = (nxt == td["goal"]).float().mean(-1, keepdim=True)
            done = match == 1
            return TensorDict({"observation": nxt.float(), "goal": td["goal"], "reward": match - 1, "done": done,
                               "terminated": done.clone()}, td.batch_size)

        def _set_seed(self, seed):
            return None

    model = ExactStack()
    planner = BeamSearchPlanner(model, planning_horizon=5, beam_width=8, dedupe_key=None)
    wins = 0
    for ep in range(10):
        env.reset(seed=ep)
        while True:
            td = TensorDict({"observation": torch.as_tensor(env._state).float(), "goal": torch.as_tensor(env._goal).float()}, [])
            a = planner(td)["action"].long()
            codes = [int(a[:5].argmax()), int(a[5:10].argmax()), int(a[10:].argmax())]
            _, _, term, trunc, _ = env.step(codes)
            if term or trunc:
                break
        wins += term
    assert wins == 10
    with pytest.raises(ValueError, match="max_joint_actions"):
        BeamSearchPlanner(model, 2, 4, max_joint_actions=10)
