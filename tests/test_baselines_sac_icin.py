"""The model-free baselines: SAC (recipes/sac.py) and ICIN (DAgger with the true graph, recipes/icin.py)."""
import json
import os
import pathlib
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, MultiOneHot, OneHot
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.objectives import DiscreteSACLoss, SACLoss

import grader_envs  # noqa: F401
from torchrl_grader import CausalGraph, CausalMaskTransform
from torchrl_grader.envs.transforms import JointCategoricalAction
from torchrl_grader.modules.icin import DAggerPolicy, ExpertPolicy, ICINPolicy
from torchrl_grader.objectives.imitation import ImitationLoss
from torchrl_grader.trainers import evaluate_success
from recipe_utils import compose_config, load_recipe

ROOT = pathlib.Path(__file__).resolve().parents[1]
EVAL = ["eval.every_episodes=4", "eval.episodes=2", "eval.final_episodes=5", "progress_bar=false"]
TINY = {"sac": ["train_episodes=8", *EVAL], "icin": ["train_episodes=8", "dagger.iteration_episodes=2", *EVAL]}
# Crash episodes last 30 steps and its nets are the widest (256): fewer episodes, narrower nets.
CRASH = {"sac": ["train_episodes=2", "sac.hidden_size=32", "sac.batch_size=32", "sac.update_iterations=1", "eval.every_episodes=2", "eval.episodes=1",
                 "eval.final_episodes=1", "progress_bar=false"],
         "icin": ["train_episodes=2", "dagger.iteration_episodes=1", "icin.hidden_size=32", "eval.every_episodes=2",
                  "eval.episodes=1", "eval.final_episodes=1", "progress_bar=false"]}


@pytest.fixture(autouse=True)
def _one_thread():
    # The nets are tiny: one thread is faster than two on them, and the suite shares two cores.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def config(name, overrides):
    return compose_config(overrides, name)


def chemistry_env(split="train", seed=0, graph=None):
    env = GymEnv("grader/Chemistry-v0", split=split)
    base = env._env.unwrapped
    env = TransformedEnv(env, CausalMaskTransform(base.true_graph if graph is None else graph))
    env.set_seed(seed)
    return env, base


# recipes --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["sac", "icin"])
def test_cli_run_on_chemistry_writes_the_run_folder(tmp_path, method):
    run_dir = tmp_path / "run"
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / f"{method}.py"), *TINY[method], f"hydra.run.dir={run_dir}"],
                         capture_output=True, text=True, cwd=tmp_path, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stderr[-3000:]
    assert "success rate:" in res.stdout and str(run_dir) in res.stdout
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["method"] == method and summary["env"] == "Chemistry-I"
    assert 0.0 <= summary["success_rate"] <= 1.0 and summary["env_steps"] >= 8
    for key in ("wall_time_s", "config", "test_episodes"):
        assert key in summary
    for name in ("curves.csv", "curves.png", "config.yaml", "versions.json"):
        assert (run_dir / name).stat().st_size > 0
    assert list((run_dir / "wandb").glob("offline-run-*/run-*.wandb"))
    assert list((run_dir / "csv").rglob("*.csv"))
    if method == "icin":  # the true graph is given, and reported as such
        assert summary["shd"] == 0 and summary["graph_mode"] == "true" and (run_dir / "graph.json").exists()
        assert summary["dagger_iterations"] >= 1
    else:
        assert "shd" not in summary and not (run_dir / "graph.json").exists()


@pytest.mark.parametrize("method", ["sac", "icin"])
@pytest.mark.parametrize("env", ["stack", "crash"])
def test_tiny_runs_on_stack_and_crash(tmp_path, method, env):
    overrides = CRASH[method] if env == "crash" else TINY[method]
    summary = load_recipe(method).train(config(method, [f"env={env}", "env.setting=C", *overrides,
                                                       "logger.wandb=false", f"run_dir={tmp_path}"]))
    assert summary["method"] == method and summary["env"] == f"{env.capitalize()}-C"
    assert 0.0 <= summary["success_rate"] <= 1.0
    assert json.loads((tmp_path / "summary.json").read_text())["method"] == method


def test_per_env_paper_hyper_parameters_are_selected_by_env_name():
    unlock = config("sac", ["env=unlock", "env.setting=S"])
    assert (unlock.sac.lr, unlock.sac.buffer_size, unlock.sac.tau, unlock.sac.hidden_size) == (0.001, 10000, 0.005, 128)
    crash = config("sac", ["env=crash"])
    assert (crash.sac.lr, crash.sac.buffer_size, crash.sac.tau, crash.sac.hidden_size) == (0.0001, 10000, 0.0001, 256)
    chem = config("sac", [])
    assert (chem.sac.lr, chem.sac.buffer_size, chem.sac.tau, chem.sac.hidden_size) == (0.001, 4000, 0.005, 64)
    assert config("sac", ["env=stack", "sac.lr=0.01"]).sac.lr == 0.01  # a command-line value wins
    stack = config("icin", ["env=stack"])
    assert (stack.icin.lr, stack.icin.buffer_size, stack.icin.hidden_size, stack.icin.num_layers) == (0.001, 4000, 64, 3)
    assert config("icin", ["env=crash"]).icin.hidden_size == 256


@pytest.mark.parametrize("method, override, match", [
    ("sac", "sac.tau=0", "sac.tau must be > 0"),
    ("sac", "train_episodes=0", "train_episodes must be >= 1"),
    ("sac", "eval.exploration=mean", "eval.exploration must be one of"),
    ("icin", "graph_mode=full", "graph_mode must be 'true'"),
    ("icin", "dagger.beta_decay=1.5", "dagger.beta_decay must lie in"),
    ("sac", "threads=-2", "threads must be a positive integer or null"),
    ("icin", "threads=1.5", "threads must be a positive integer or null"),
])
def test_bad_config_values_fail_at_start(tmp_path, method, override, match):
    with pytest.raises(ValueError, match=match):
        load_recipe(method).train(config(method, [override, "logger.wandb=false", f"run_dir={tmp_path}"]))


@pytest.mark.parametrize("env, loss_type, num_actions", [
    ("chemistry", DiscreteSACLoss, 25), ("unlock", DiscreteSACLoss, 6), ("stack", DiscreteSACLoss, 50),
    ("crash", SACLoss, None),
])
def test_sac_loss_matches_the_action_spec(env, loss_type, num_actions):
    recipe = load_recipe("sac")
    cfg = config("sac", [f"env={env}", "sac.hidden_size=8"])
    train_env = recipe.make_sac_env(cfg, "train", 0)
    actor, loss = recipe.make_sac_loss(cfg, train_env)
    assert type(loss) is loss_type
    if num_actions is not None:
        assert isinstance(train_env.action_spec, OneHot) and train_env.action_spec.space.n == num_actions
    else:
        assert isinstance(train_env.action_spec, Bounded)
    data = train_env.rollout(3, actor)
    assert data["action"].shape[-1] == train_env.action_spec.shape[-1]
    out = loss(data.reshape(-1))
    assert torch.isfinite(out["loss_qvalue"]) and torch.isfinite(out["loss_actor"])
    train_env.close()


# joint categorical action -----------------------------------------------------------------------------
def test_joint_categorical_action_covers_every_combination_once():
    env = TransformedEnv(GymEnv("grader/Stack-v0"), JointCategoricalAction())
    check_env_specs(env)
    joint = torch.eye(50, dtype=torch.long)
    combos = {tuple(p.argmax(-1).item() for p in env.transform.split(j)) for j in joint}
    assert len(combos) == 50 and combos == {(c, s, t) for c in range(5) for s in range(5) for t in range(2)}
    assert env.transform.to_multi_one_hot(joint).sum(-1).eq(3).all()
    with pytest.raises(TypeError, match="MultiOneHot"):
        TransformedEnv(GymEnv("grader/Chemistry-v0"), JointCategoricalAction()).action_spec


# ICIN policy -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id, kind", [("grader/Chemistry-v0", OneHot), ("grader/Stack-v0", MultiOneHot),
                                          ("grader/Crash-v0", Bounded)])
def test_icin_policy_output_shapes(env_id, kind):
    env = GymEnv(env_id)
    base = env._env.unwrapped
    env = TransformedEnv(env, CausalMaskTransform(base.true_graph))
    assert isinstance(env.action_spec, kind)
    policy = ICINPolicy(base.node_layout, env.action_spec, goal_dim=env.observation_spec["desired_goal"].shape[-1],
                        hidden_size=16)
    td = env.reset()
    batch = td.expand(7).clone()
    out = policy(batch)
    assert out["action"].shape == (7, env.action_spec.shape[-1])
    assert env.action_spec.is_in(out["action"][0])
    if kind is MultiOneHot:
        assert out["logits"].shape == (7, 12) and out["action"].sum(-1).eq(3).all()  # one value per component
    if kind is Bounded:
        assert (out["action"] >= -1).all() and (out["action"] <= 1).all() and "logits" not in out.keys()
    env.close()


def test_icin_policy_reads_the_graph():
    torch.manual_seed(0)
    env, base = chemistry_env()
    layout = base.node_layout
    policy = ICINPolicy(layout, env.action_spec, goal_dim=25, hidden_size=16)
    td = env.reset()
    chain, full, empty = base.true_graph, CausalGraph.full(layout), CausalGraph.empty(layout)
    logits = [policy(td.clone().set("causal_mask", g.adjacency))["logits"] for g in (chain, full, empty)]
    assert not torch.allclose(logits[0], logits[1]) and not torch.allclose(logits[0], logits[2])
    assert torch.isfinite(logits[2]).all()  # an empty graph is valid (the null token)
    with pytest.raises(KeyError, match="CausalMaskTransform"):
        policy(td.clone().exclude("causal_mask"))
    with pytest.raises(ValueError, match="graph of shape"):
        policy(td.clone().set("causal_mask", torch.ones(3, 3, dtype=torch.bool)))


# DAgger ------------------------------------------------------------------------------------------------
def chemistry_expert_index(td):
    """The Chemistry expert from the data alone: the first object (index order, a topological order
    of the chain) whose colour differs from the goal, set to its goal colour."""
    state = td["observation"].reshape(-1, 5, 5).argmax(-1)
    goal = td["desired_goal"].reshape(-1, 5, 5).argmax(-1)
    first = (state != goal).int().argmax(-1)
    return first * 5 + goal.gather(-1, first[:, None]).squeeze(-1)


def test_dagger_labels_every_visited_state_with_the_expert_action():
    torch.manual_seed(0)
    env, base = chemistry_env()
    learner = ICINPolicy(base.node_layout, env.action_spec, goal_dim=25, hidden_size=16)
    policy = DAggerPolicy(learner, ExpertPolicy(env), beta=0.0)  # the learner acts
    traj = torch.cat([env.rollout(10, policy, break_when_any_done=True) for _ in range(5)])
    assert traj["expert_action"].argmax(-1).tolist() == chemistry_expert_index(traj).tolist()
    assert torch.equal(traj["action"], learner(traj.clone())["action"].to(traj["action"].dtype))
    assert not torch.equal(traj["action"], traj["expert_action"])  # an untrained learner is not the expert
    policy.beta = 1.0
    traj = env.rollout(10, policy)
    assert torch.equal(traj["action"], traj["expert_action"]) and traj["next", "terminated"][-1]
    with pytest.raises(ValueError, match="beta must lie in"):
        policy.beta = 1.5


def test_expert_policy_encodes_multi_discrete_and_continuous_actions():
    stack = GymEnv("grader/Stack-v0")
    stack.set_seed(0)
    traj = stack.rollout(5, ExpertPolicy(stack))
    assert traj["action"].sum(-1).eq(3).all() and traj["next", "observation"][-1].sum() > 0
    crash = GymEnv("grader/Crash-v0")
    crash.set_seed(0)
    out = ExpertPolicy(crash)(crash.reset())
    assert out["action"].shape == (8,) and out["action"].dtype == crash.action_spec.dtype
    with pytest.raises(TypeError, match="GymEnv"):
        ExpertPolicy(object())


# learning ----------------------------------------------------------------------------------------------
def test_icin_behaviour_cloning_learns_chemistry_chain():
    """Behaviour cloning (DAgger's first iteration) on expert data of the 5-object chain: measured
    0.80 test success at seed 0 (a uniform policy: about 0.03)."""
    torch.manual_seed(0)
    env, base = chemistry_env(seed=0)
    expert = ExpertPolicy(env)
    data = torch.cat([env.rollout(10, DAggerPolicy(expert, expert), break_when_any_done=True) for _ in range(300)])
    policy = ICINPolicy(base.node_layout, env.action_spec, goal_dim=25, hidden_size=64)
    loss = ImitationLoss(policy)
    optim = torch.optim.Adam(policy.parameters(), lr=1e-3)
    for _ in range(600):
        out = loss(data[torch.randint(len(data), (256,))])
        optim.zero_grad()
        out["loss_imitation"].backward()
        optim.step()
    test_env, _ = chemistry_env("test", seed=10_000)
    assert evaluate_success(test_env, policy, 50, max_steps=10)["success_rate"] >= 0.6


SMALL_CHEMISTRY = ["env.num_objects=2", "env.num_colors=3", "eval.every_episodes=50", "eval.episodes=5",
                   "eval.final_episodes=50", "progress_bar=false", "logger.wandb=false"]


def test_sac_learns_a_small_chemistry(tmp_path):
    """2 objects, 3 colours, a small entropy coefficient: measured 0.88 test success after 100
    episodes at seed 0 (a uniform policy: 0.66)."""
    summary = load_recipe("sac").train(config("sac", [*SMALL_CHEMISTRY, "train_episodes=100", "sac.alpha=0.01",
                                                      f"run_dir={tmp_path}"]))
    assert summary["success_rate"] >= 0.7


@pytest.mark.slow
def test_sac_with_the_papers_fixed_alpha_avoids_the_goal(tmp_path):
    """The paper's alpha = 0.2: the entropy bonus of continuing outweighs the goal reward (see
    recipes/config/sac.yaml); measured 0.00 test success on the same task."""
    summary = load_recipe("sac").train(config("sac", [*SMALL_CHEMISTRY, "train_episodes=150", f"run_dir={tmp_path}"]))
    assert summary["success_rate"] <= 0.3


def test_evaluation_runs_the_policy_under_the_exploration_type_asked_for():
    from torchrl.envs.utils import ExplorationType, exploration_type
    from torchrl_grader.trainers import EvaluationHook

    env, _ = chemistry_env("test", seed=3)
    seen = []

    def act(td):
        seen.append(exploration_type())
        return td.set("action", env.action_spec.rand())

    evaluate_success(env, act, 2, max_steps=3)
    assert set(seen) == {ExplorationType.DETERMINISTIC}
    seen.clear()
    evaluate_success(env, act, 2, max_steps=3, exploration_type=ExplorationType.RANDOM)
    assert set(seen) == {ExplorationType.RANDOM}
    seen.clear()
    hook = EvaluationHook(env, act, every_episodes=1, num_episodes=1, max_steps=3,
                          exploration_type=ExplorationType.RANDOM)
    hook(TensorDict({("next", "done"): torch.ones(1, 1, dtype=torch.bool)}, [1]))
    assert seen and set(seen) == {ExplorationType.RANDOM}
    with pytest.raises(TypeError, match="ExplorationType"):
        evaluate_success(env, act, 1, max_steps=3, exploration_type="random")
    with pytest.raises(TypeError, match="ExplorationType"):
        EvaluationHook(env, act, every_episodes=1, num_episodes=1, max_steps=3, exploration_type="random")
