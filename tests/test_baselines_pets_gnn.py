"""PETS's ensemble and the R-GCN baseline world models, and their recipe entries."""
import doctest
import importlib
import inspect
import json
import math

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import Bounded

import grader_envs
from test_recipe import TINY, config, load_recipe
from torchrl_grader import CausalGraph, CausalModelEnv, CausalWorldModelLoss, Node, NodeLayout, RandomShootingPlanner
from torchrl_grader.modules.base import LOG_STD_MAX, LOG_STD_MIN
from torchrl_grader.modules.baselines import EnsembleWorldModel, RGCNWorldModel

MIXED = NodeLayout([Node("a", 3), Node("v", 2, "continuous"), Node("b", 4)], [Node("u", 5), Node("w", 1, "continuous")])
# Two instances of a (categorical, continuous) object type plus an untied node, as in Unlock-C / Crash-C.
TIED = NodeLayout(
    [Node("door0", 3), Node("pos0", 2, "continuous"), Node("door1", 3), Node("pos1", 2, "continuous"), Node("agent", 4)],
    [Node("act", 6)], tied=[("door0", "door1"), ("pos0", "pos1")],
)


def make(kind, layout, **kwargs):
    if kind == "ensemble":
        return EnsembleWorldModel(layout, hidden_size=16, ensemble_size=3, **kwargs)
    return RGCNWorldModel(layout, hidden_size=16, **kwargs)


def random_inputs(layout, *batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    parts = []
    for nodes in (layout.state, layout.action):
        parts.append(torch.cat([
            torch.nn.functional.one_hot(torch.randint(nd.size, batch, generator=g), nd.size).float()
            if nd.is_categorical else torch.randn(*batch, nd.size, generator=g)
            for nd in nodes
        ], -1))
    return parts


def onehot_data(states, actions, nxt, colours, n_actions):
    oh = lambda c: torch.nn.functional.one_hot(c, colours).float().flatten(-2)
    return TensorDict({"observation": oh(states), "action": torch.nn.functional.one_hot(actions, n_actions).float(),
                       ("next", "observation"): oh(nxt)}, [len(states)])


@pytest.mark.parametrize("name", ["torchrl_grader.modules.baselines.ensemble", "torchrl_grader.modules.baselines.gnn"])
def test_docstring_examples_run(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


@pytest.mark.parametrize("kind", ["ensemble", "rgcn"])
@pytest.mark.parametrize("layout", [MIXED, TIED], ids=["mixed", "tied"])
def test_output_shapes_and_parameter_convention(kind, layout):
    model = make(kind, layout)
    obs, act = random_inputs(layout, 4, 3)
    params = model.forward_params(obs, act)
    m, o = layout.num_state, model.out_width
    assert params.shape == (4, 3, m, o) and torch.isfinite(params).all()
    td = model(TensorDict({"observation": obs, "action": act}, [4, 3]))
    assert td["predicted_observation"].shape == (4, 3, layout.state_dim)
    for j, nd in enumerate(layout.state):
        if not nd.is_categorical:
            log_std = params[..., j, nd.size:2 * nd.size]
            assert (log_std >= LOG_STD_MIN).all() and (log_std <= LOG_STD_MAX).all()
    members = model.member_params(obs, act)
    assert members.shape == ((3,) if kind == "ensemble" else (1,)) + (4, 3, m, o)


def test_ensemble_members_differ_and_loss_is_the_sum_of_member_losses():
    model = make("ensemble", MIXED)
    obs, act = random_inputs(MIXED, 32)
    nxt, _ = random_inputs(MIXED, 32, seed=1)
    members = model.member_params(obs, act)
    for e in range(1, 3):
        assert not torch.allclose(members[0], members[e], atol=1e-3)
    data = TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [32])
    total = CausalWorldModelLoss(model)(data)
    singles = []
    for e in range(3):
        single = EnsembleWorldModel(MIXED, hidden_size=16, ensemble_size=1)
        with torch.no_grad():
            for mine, theirs in zip([*single.weights, *single.biases], [*model.weights, *model.biases]):
                mine.copy_(theirs[e:e + 1])
        torch.testing.assert_close(single.forward_params(obs, act), members[e])
        singles.append(CausalWorldModelLoss(single)(data))
    for key in ("loss_categorical", "loss_gaussian"):
        torch.testing.assert_close(total[key], sum(s[key] for s in singles))


def test_ensemble_prediction_is_the_moment_matched_mixture():
    model = make("ensemble", MIXED)
    obs, act = random_inputs(MIXED, 16)
    members, agg = model.member_params(obs, act), model.forward_params(obs, act)
    for j, nd in enumerate(MIXED.state):
        p, d = members[:, :, j], nd.size
        if nd.is_categorical:
            torch.testing.assert_close(agg[:, j, :d].exp(), p[..., :d].softmax(-1).mean(0))
        else:
            mu, var = p[..., :d], p[..., d:2 * d].exp() ** 2
            torch.testing.assert_close(agg[:, j, :d], mu.mean(0))
            total = var.mean(0) + (mu ** 2).mean(0) - mu.mean(0) ** 2  # law of total variance
            torch.testing.assert_close(agg[:, j, d:2 * d], 0.5 * total.log(), atol=1e-4, rtol=1e-4)


def test_rgcn_tied_instances_share_parameters_and_mirror_predictions():
    model = make("rgcn", TIED)
    untied = make("rgcn", NodeLayout(TIED.state, TIED.action))
    assert sum(p.numel() for p in model.parameters()) < sum(p.numel() for p in untied.parameters())
    obs, act = random_inputs(TIED, 8)
    obs[:, 5:10] = obs[:, 0:5]  # door1/pos1 in the same state as door0/pos0
    params = model.forward_params(obs, act)
    torch.testing.assert_close(params[:, 0], params[:, 2])
    torch.testing.assert_close(params[:, 1], params[:, 3])


@pytest.mark.parametrize("kind", ["ensemble", "rgcn"])
def test_every_source_influences_every_target(kind):
    """A full graph: changing any one source node changes the prediction of every state node."""
    layout = MIXED
    model = make(kind, layout)
    obs, act = random_inputs(layout, 16)
    base = model.forward_params(obs, act)
    cols = list(layout.state_slices()) + [slice(s.start + layout.state_dim, s.stop + layout.state_dim)
                                         for s in layout.action_slices()]
    for i, (nd, sl) in enumerate(zip(layout.sources, cols)):
        x = torch.cat([obs, act], -1)
        block = x[:, sl]
        x[:, sl] = block.roll(1, -1) if nd.is_categorical else block + 1.0
        changed = (model.forward_params(x[:, :layout.state_dim], x[:, layout.state_dim:]) - base).abs()
        assert (changed.amax((0, 2)) > 1e-6).all(), f"source {nd.name} does not reach every target"


def test_rgcn_reads_no_graph():
    chem = grader_envs.ChemistryEnv(num_objects=5, graph="chain")
    assert "graph" not in inspect.signature(RGCNWorldModel).parameters
    cfg = config(["method=gnn", "model.hidden_size=8"])
    recipe = load_recipe()
    outs = []
    for graph in (chem.true_graph.clone(), CausalGraph.full(chem.node_layout)):
        torch.manual_seed(3)
        model = recipe.build_world_model(cfg, chem.node_layout, graph)
        assert not any(isinstance(v, CausalGraph) for v in vars(model).values())
        outs.append(model.forward_params(*random_inputs(chem.node_layout, 8)))
    torch.testing.assert_close(outs[0], outs[1])
    # Its message passing is the full graph's: all off-diagonal state pairs and every action.
    adj = model.adjacency
    assert (adj[1, :5, :5] > 0).sum() == 5 * 4 and (adj[2, :5, 5:] > 0).all()
    torch.testing.assert_close(adj.sum((0, 2))[:5], torch.full((5,), 3.0))


@pytest.mark.parametrize("kind", ["ensemble", "rgcn"])
def test_learns_deterministic_chemistry_transitions(kind):
    chem = grader_envs.ChemistryEnv(num_objects=5, graph="chain")
    rng = torch.Generator().manual_seed(1)
    states, actions = torch.randint(5, (1500, 5), generator=rng), torch.randint(25, (1500,), generator=rng)
    nxt = torch.from_numpy(chem.batch_transition(states.numpy(), actions.numpy()))
    data = onehot_data(states, actions, nxt, 5, 25)
    train, held_out = data[:1000], data[1000:]
    torch.manual_seed(0)
    model = EnsembleWorldModel(chem.node_layout, hidden_size=32) if kind == "ensemble" else RGCNWorldModel(chem.node_layout)
    loss_fn = CausalWorldModelLoss(model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(300):
        loss = loss_fn(train[torch.randint(1000, (256,), generator=rng)])["loss_categorical"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        acc = loss_fn(held_out)["node_accuracy"]
    assert acc > 0.95  # measured 0.98-0.99 (ensemble) and 1.0 (R-GCN) with model seeds 0, 1, 2


@pytest.mark.parametrize("kind", ["ensemble", "rgcn"])
def test_model_env_and_planner_on_categorical_and_continuous_actions(kind):
    chem = grader_envs.ChemistryEnv(num_objects=5, graph="chain")
    obs, _ = chem.reset(seed=0)
    model = make(kind, chem.node_layout)
    env = CausalModelEnv(model)
    start = TensorDict({"observation": torch.as_tensor(obs["observation"]),
                        "desired_goal": torch.as_tensor(obs["desired_goal"])}, [])
    rollout = env.rollout(3, auto_reset=False, tensordict=env.reset(start.expand(4).clone()))
    assert rollout["next", "observation"].shape == (4, 3, 25)
    action = RandomShootingPlanner(env, 3, 32)(start.clone())["action"]
    assert action.shape == (25,) and action.sum() == 1

    layout = NodeLayout([Node("pos", 2, "continuous"), Node("hit", 2)], [Node("push", 2, "continuous")])
    env = CausalModelEnv(make(kind, layout), action_spec=Bounded(-1.0, 1.0, shape=(2,)), goal_nodes=["hit"])
    start = TensorDict({"observation": torch.tensor([0.5, -0.5, 1.0, 0.0]), "desired_goal": torch.tensor([0.0, 1.0])}, [])
    action = RandomShootingPlanner(env, 3, 16)(start)["action"]
    assert action.shape == (2,) and action.abs().max() <= 1.0


@pytest.mark.parametrize("kind", ["ensemble", "rgcn"])
def test_bad_arguments_are_rejected(kind):
    cls = EnsembleWorldModel if kind == "ensemble" else RGCNWorldModel
    with pytest.raises(ValueError, match="hidden_size must be a positive int"):
        cls(MIXED, hidden_size=0)
    with pytest.raises(ValueError, match="num_layers must be a positive int"):
        cls(MIXED, num_layers=2.5)
    if kind == "ensemble":
        with pytest.raises(ValueError, match="ensemble_size must be a positive int"):
            EnsembleWorldModel(MIXED, ensemble_size=0)


@pytest.mark.parametrize("method,kind", [("pets", "ensemble"), ("gnn", "rgcn")])
def test_method_configs_compose_with_experiment_presets(method, kind):
    cfg = config([f"method={method}"])
    assert (cfg.method, cfg.graph_mode, cfg.model.kind, cfg.model.num_layers) == (method, "full", kind, 2)
    for experiment, hidden, lr in (("stack", 32, 1e-3), ("unlock", 64, 1e-3), ("crash", 128, 1e-4)):
        cfg = config([f"method={method}", f"+experiment={experiment}"])
        assert (cfg.graph_mode, cfg.model.kind, cfg.model.hidden_size, cfg.model.lr) == ("full", kind, hidden, lr)
    assert config([f"method={method}", "graph_mode=discovered"]).graph_mode == "discovered"  # the command line wins
    assert config([]).method == "grader" and config([]).graph_mode == "discovered"


@pytest.mark.parametrize("method", ["pets", "gnn"])
def test_tiny_recipe_runs_on_chemistry(tmp_path, method):
    recipe = load_recipe()
    summary = recipe.train(config([f"method={method}", *TINY, "logger.wandb=false", f"run_dir={tmp_path}"]))
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["method"] == summary["method"] == method and on_disk["graph_mode"] == "full"
    assert on_disk["graph_edges"] == 6 * 5 and 0.0 <= on_disk["success_rate"] <= 1.0
    assert on_disk["config"]["model"]["kind"] == ("ensemble" if method == "pets" else "rgcn")
    with pytest.raises(ValueError, match="uses no graph; it needs graph_mode=full"):
        recipe.train(config([f"method={method}", "graph_mode=discovered", "logger.wandb=false", f"run_dir={tmp_path}"]))


@pytest.mark.parametrize("method", ["pets", "gnn"])
def test_tiny_recipe_runs_on_crash(tmp_path, method):
    summary = load_recipe().train(config([
        f"method={method}", "+experiment=crash", "env.setting=C", "train_episodes=2", "planner.horizon=3",
        "planner.num_candidates=16", "model.hidden_size=8", "model.epochs=1", "model.max_optim_steps=4",
        "eval.every_episodes=100", "eval.episodes=1", "eval.final_episodes=1", "progress_bar=false",
        "logger.wandb=false", f"run_dir={tmp_path}"]))
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["method"] == method and on_disk["env"] == "Crash-C" and on_disk["env_steps"] == 60
    assert OmegaConf.create(on_disk["config"]).model.hidden_size == 8
    assert math.isfinite(summary["success_rate"])
    # the recipe normalized the baseline's continuous nodes from the buffer (model.normalize)
    state = torch.load(tmp_path / "model.pt", weights_only=True)["world_model"]
    assert bool(state["normalized"]) and not torch.equal(state["in_scale_obs"], torch.ones_like(state["in_scale_obs"]))
