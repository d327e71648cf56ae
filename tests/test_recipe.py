import json
import math
import pathlib
import subprocess
import sys

import pytest
import torch
from hydra.errors import ConfigCompositionException
from recipe_utils import compose_config
from recipe_utils import load_recipe as _load

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ["train_episodes=8", "eval.every_episodes=4", "eval.episodes=2", "eval.final_episodes=5",
        "planner.num_candidates=64", "discovery.every_episodes=4", "model.max_optim_steps=8", "progress_bar=false"]


def load_recipe():
    return _load("grader")


def config(overrides):
    return compose_config(overrides)


def test_tiny_run_writes_run_folder_and_wandb_files_and_reproduces(tmp_path):
    run_dir = tmp_path / "run"
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "grader.py"), *TINY, "threads=1",
                          f"hydra.run.dir={run_dir}"], capture_output=True, text=True, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "success rate:" in res.stdout and "SHD" in res.stdout and str(run_dir) in res.stdout
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in ("success_rate", "shd", "precision", "recall", "f1", "env_steps", "wall_time_s", "config"):
        assert key in summary
    assert 0.0 <= summary["success_rate"] <= 1.0 and summary["env_steps"] >= 8
    for name in ("graph.json", "graph.png", "true_graph.json", "curves.csv", "curves.png"):
        assert (run_dir / name).stat().st_size > 0
    wandb_runs = list((run_dir / "wandb").glob("offline-run-*"))
    assert len(wandb_runs) == 1
    assert list(wandb_runs[0].glob("run-*.wandb"))[0].stat().st_size > 0
    assert list((run_dir / "csv").rglob("*.csv"))
    assert json.loads((run_dir / "versions.json").read_text())["torch_threads"] == 1  # threads=1 was applied

    # Same seed in another process (this one): identical summary except the wall time.
    again = load_recipe().train(config([*TINY, "logger.wandb=false", f"run_dir={tmp_path / 'again'}"]))
    first = {k: v for k, v in summary.items() if k not in ("wall_time_s", "config")}
    second = {k: v for k, v in json.loads(json.dumps(again)).items() if k not in ("wall_time_s", "config")}
    assert first == second
    assert (run_dir / "graph.json").read_text() == (tmp_path / "again" / "graph.json").read_text()


def test_recipe_mains_run_when_called_from_another_script(tmp_path):
    # A wrapper script elsewhere (another folder, another __main__) imports the recipes and calls
    # their Hydra main(): the config folder must not be looked up relative to the caller.
    wrapper = tmp_path / "wrapper.py"
    wrapper.write_text(
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT / 'recipes')!r})\n"
        "import grader, icin, sac\n"
        "for recipe in (grader, sac, icin):\n"
        "    sys.argv = ['wrapper', '--cfg', 'job', 'seed=7']\n"
        "    recipe.main()\n"
    )
    res = subprocess.run([sys.executable, str(wrapper)], cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    for method in ("grader", "sac", "icin"):
        assert f"method: {method}" in res.stdout
    assert res.stdout.count("seed: 7") == 3


def test_unknown_config_key_is_rejected():
    with pytest.raises(ConfigCompositionException, match="foo"):
        config(["foo=1"])
    with pytest.raises(ConfigCompositionException, match="hiden_size"):
        config(["model.hiden_size=3"])


@pytest.mark.parametrize("override, match", [
    ("graph_mode=bogus", "graph_mode='bogus' is not one of"),
    ("planner.reward=shaped", "planner.reward='shaped' is not one of"),
    ("planner.kind=mppi", "planner.kind='mppi' is not one of"),
    ("planner.explore=novelty", "planner.explore='novelty' is not one of"),
    ("planner.explore_scale=-1", "planner.explore_scale must be a finite number >= 0"),
    ("env.graph=tree", "Unknown graph 'tree'"),
    ("env.setting=C", "no composition setting"),
    ("env.setting=X", r"env.setting='X' is not one of \('I', 'S', 'C'\)"),
    ("discovery.test=fisher", "discovery.test='fisher' is not one of"),
    ("discovery.eta=1.5", r"discovery.eta must lie in \(0, 1\)"),
    ("discovery.conditioning=granger", "discovery.conditioning='granger' is not one of"),
    ("discovery.interactions=maybe", "discovery.interactions must be true or false"),
    ("discovery.refine=1", "discovery.refine must be true or false"),
    ("eval.final_episodes=0", "eval.final_episodes must be a positive integer"),
    ("planner.num_candidates=-3", "planner.num_candidates must be a positive integer"),
    ("planner.epsilon=2", r"planner.epsilon must lie in \[0, 1\]"),
    ("planner.random_until_events=-1", r"planner.random_until_events must be an int >= 0"),
    ("model.lr=0", "model.lr must be a positive number"),
    ("checkpoint.every_batches=-1", "checkpoint.every_batches must be an integer >= 0"),
    ("model.kind=transformer", "model.kind='transformer' is not one of"),
    ("threads=0", "threads must be a positive integer or null"),
    ("threads=true", "threads must be a positive integer or null"),
])
def test_bad_config_values_fail_at_start(tmp_path, override, match):
    with pytest.raises(ValueError, match=match):
        load_recipe().train(config([override, "logger.wandb=false", f"run_dir={tmp_path}"]))


def test_random_until_events_collects_at_random_until_the_buffer_holds_goal_events(tmp_path):
    # Chemistry's goal nodes change at almost every step: one event is there after the first
    # batch, so epsilon drops to planner.epsilon (0.4) from the second batch on; a threshold
    # never reached keeps every batch random.
    recipe = load_recipe()
    for until, expect in ((1, 0.4), (10**6, 1.0)):
        run_dir = tmp_path / str(until)
        recipe.train(config([*TINY, f"planner.random_until_events={until}", "logger.wandb=false", f"run_dir={run_dir}"]))
        rows = (run_dir / "csv" / "scalars" / "explore_eps.csv").read_text().split()
        eps = [float(r.split(",")[1]) for r in rows]
        assert len(eps) >= 6 and all(e == expect for e in eps), eps


@pytest.mark.parametrize("overrides, match", [
    (["graph_mode=full", "discovery.oracle_columns=[ego_vel]"], "needs graph_mode=discovered, got 'full'"),
    (["discovery.oracle_columns=[ego_vel]"], r"oracle_columns \['ego_vel'\] are not state nodes"),
    (["graph_mode=true", "discovery.hold_parents=[obj0]"], "hold_parents=\\['obj0'\\] holds discovered parent sets"),
    (["discovery.hold_parents=[crash0]"], r"hold_parents \['crash0'\] are not state nodes"),
])
def test_discovery_node_lists_are_checked_at_start(tmp_path, overrides, match):
    with pytest.raises(ValueError, match=match):
        load_recipe().train(config([*overrides, "logger.wandb=false", f"run_dir={tmp_path}"]))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_cuda_device_without_cuda_fails_at_start(tmp_path):
    with pytest.raises(ValueError, match="device='cuda' was asked for"):
        load_recipe().train(config(["device=cuda", "logger.wandb=false", f"run_dir={tmp_path}"]))


def test_graph_modes_full_true_offline_random(tmp_path):
    recipe = load_recipe()
    for mode in ("full", "true", "offline", "random_policy"):
        extra = ["planner.kind=cem", "planner.cem_iterations=2"] if mode == "true" else []
        out = recipe.train(config([*TINY, *extra, f"graph_mode={mode}", "discovery.offline_episodes=5", "logger.wandb=false",
                                   f"run_dir={tmp_path / mode}"]))
        if mode == "full":
            assert out["graph_edges"] == 6 * 5  # a truly full graph, never the true one
        if mode == "true":
            assert out["shd"] == 0
        if mode == "offline":
            assert out["graph_edges"] < 30


@pytest.mark.parametrize("experiment,setting", [("stack", "S"), ("unlock", "C")])
def test_tiny_runs_on_stack_and_unlock(tmp_path, experiment, setting):
    summary = load_recipe().train(config([f"+experiment={experiment}", f"env.setting={setting}", *TINY,
                                          "planner.horizon=3", "logger.wandb=false", f"run_dir={tmp_path}"]))
    assert summary["env"] == f"{experiment.capitalize()}-{setting}"
    assert 0.0 <= summary["success_rate"] <= 1.0 and summary["env_steps"] >= 8
    assert json.loads((tmp_path / "true_graph.json").read_text())  # the env's derived graph
    assert (tmp_path / "graph.png").stat().st_size > 0


def test_interaction_search_is_off_by_default_and_on_in_the_unlock_preset():
    assert config([]).discovery.interactions is False
    assert config(["+experiment=unlock"]).discovery.interactions is True
    assert config(["+experiment=unlock"]).discovery.min_informative == 20
    assert config(["+experiment=unlock"]).train_episodes == 400 and config([]).train_episodes == 200
    assert config(["+experiment=unlock", "train_episodes=5"]).train_episodes == 5
    assert config([]).planner.explore == "none" and config(["+experiment=stack"]).planner.explore == "none"
    assert config(["+experiment=unlock"]).planner.explore == "similarity"


def test_conditioning_and_refine_defaults_and_the_crash_preset():
    crash = config(["+experiment=crash"]).discovery
    assert crash.conditioning == "all" and crash.refine is True
    assert config(["+experiment=crash", "discovery.conditioning=target"]).discovery.conditioning == "target"
    assert config([]).discovery.conditioning == "target" and config([]).discovery.refine is False
    # the collision node: tested with the small sets on the whole buffer's hits (docs/discovery.md, "Rare events with continuous nodes")
    assert crash.min_informative == 100 and crash.rare_events == "test" and crash.rare_pool == "buffer"
    assert config([]).discovery.rare_events is None and config([]).discovery.rare_pool == "window"
    assert config([]).discovery.rare_test == "regression" and crash.rare_test == "regression"
    assert config(["+experiment=crash", "discovery.rare_test=permutation"]).discovery.rare_test == "permutation"
    preset = config(["+experiment=crash"])
    assert preset.model.event_replay == 16 and preset.planner.reward == "expected_dense"
    # the recipes' pedestrians steer up to 20 deg (the env class keeps highway-env's 60; docs/crash.md)
    env = _load("grader").make_env(preset, "train", None, 0)
    assert preset.env.ped_steering == 20 and env._env.unwrapped.ped_steering == 20.0
    assert config(["env=crash"]).env.ped_steering == 20
    assert _load("grader").make_env(config(["+experiment=crash", "env.ped_steering=60"]), "train", None, 0) \
        ._env.unwrapped.ped_steering == 60.0
    # the paper's 10 epochs per episode, uncapped (ceil(10 * 10000 / 256) = 391 steps at a full buffer)
    assert preset.model.max_optim_steps >= math.ceil(preset.model.epochs * preset.model.buffer_size / preset.model.batch_size)
    assert config([]).model.max_optim_steps == 64
    assert config([]).model.event_replay == 0 and config([]).planner.reward == "dense"


def test_crash_cpu_preset_is_the_crash_preset_with_the_cpu_protocol():
    from omegaconf import OmegaConf

    def flat(cfg, prefix=""):
        out = {}
        for key, value in cfg.items():
            out.update(flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
        return out

    cpu = flat(OmegaConf.to_container(config(["+experiment=crash_cpu"])))
    paper = flat(OmegaConf.to_container(config(["+experiment=crash"])))
    changed = {key for key in cpu.keys() | paper.keys() if cpu.get(key) != paper.get(key)}
    assert changed == {"model.hidden_size", "model.lr", "eval.every_episodes", "eval.episodes", "eval.final_episodes"}
    assert (cpu["model.hidden_size"], cpu["model.lr"]) == (32, 3e-4) and paper["model.hidden_size"] == 128
    assert (cpu["eval.every_episodes"], cpu["eval.episodes"], cpu["eval.final_episodes"]) == (50, 10, 30)
    # still overridable, like every preset
    assert config(["+experiment=crash_cpu", "model.lr=0.0001"]).model.lr == 1e-4
    assert config(["+experiment=crash_cpu", "env.setting=C"]).env.setting == "C"


def test_tiny_run_on_crash_discovers_a_mixed_graph(tmp_path):
    """Crash: continuous state and action nodes, the regression independence test in the discovery
    hook, random shooting in the Bounded action box."""
    summary = load_recipe().train(config([
        "+experiment=crash", "env.setting=C", "train_episodes=2", "discovery.every_episodes=1",
        "planner.horizon=2", "planner.num_candidates=8", "model.hidden_size=8", "model.epochs=1",
        "eval.every_episodes=100", "eval.episodes=1", "eval.final_episodes=1", "progress_bar=false",
        "logger.wandb=false", f"run_dir={tmp_path}"]))
    assert summary["env"] == "Crash-C" and summary["env_steps"] == 60
    graph = json.loads((tmp_path / "graph.json").read_text())
    true = json.loads((tmp_path / "true_graph.json").read_text())
    assert graph != true and 0 < summary["shd"]  # estimated from 60 transitions, not copied
    assert summary["recall"] > 0
    # recipes/plan_trace.py on a continuous node: every dimension (x, y of a position) per step
    episodes = _load("plan_trace").trace(tmp_path, 1, nodes=["ego_pos", "crash0"])
    for row in episodes[0]["steps"]:
        before, after, predicted = row["ego_pos"]
        assert len(before) == len(after) == len(predicted) == 2 and after[0] > before[0]  # the ego drives on
        assert all(isinstance(v, int) for v in row["crash0"])
    # recipes/retest.py --set: the same model planned by Gaussian CEM in the Bounded action box
    retest = _load("retest")
    _, env, _, _, planner, _, _ = retest.load_run(tmp_path, overrides=["planner.kind=cem", "planner.cem_iterations=2"])
    env.close()
    assert type(planner).__name__ == "BoundedCEMPlanner" and planner.optim_steps == 2
    with pytest.raises(KeyError, match="no key 'planner.nope'"):
        retest.load_run(tmp_path, overrides=["planner.nope=1"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        retest.load_run(tmp_path, overrides=["planner.kind"])


def test_event_replay_adds_the_goal_events_to_the_fitting_batches_and_retest(tmp_path):
    """model.event_replay=k registers EventReplayHook: on Chemistry every colour change of a goal
    node is an event, so the buffer's event count is logged and grows. model.hard_replay=k with
    hard_per_node=2 registers HardExampleReplayHook: a pool of 1-2 transitions per state node."""
    out = load_recipe().train(config([*TINY, "model.event_replay=4", "model.hard_replay=4", "model.hard_per_node=2",
                                      "logger.wandb=false", f"run_dir={tmp_path}"]))
    assert out["config"]["model"]["event_replay"] == 4 and out["config"]["model"]["hard_replay"] == 4
    rows = (tmp_path / "csv" / "scalars" / "event_transitions.csv").read_text().split()
    counts = [float(r.split(",")[1]) for r in rows]
    assert counts[-1] > counts[0] > 0
    pools = [float(r.split(",")[1]) for r in (tmp_path / "csv" / "scalars" / "hard_transitions.csv").read_text().split()]
    num_nodes = len(json.loads((tmp_path / "graph.json").read_text())["layout"]["state"])
    assert pools and all(2 <= n <= 2 * num_nodes for n in pools), (pools, num_nodes)

    # recipes/retest.py on that run: same seed -> same episodes and success; the saved model is
    # what is tested (a run folder without model.pt is refused)
    retest = _load("retest")
    a, b = retest.retest(tmp_path, 3), retest.retest(tmp_path, 3)
    assert a["success_rate"] == b["success_rate"] and a["episode_length"] == b["episode_length"]
    assert a["episodes"] == 3 and a["seed"] == 10_000 and 0.0 <= a["success_rate"] <= 1.0
    with pytest.raises(ValueError, match="reward"):
        retest.retest(tmp_path, 2, reward="nope")
    with pytest.raises(FileNotFoundError, match="checkpoint.keep=true"):  # this run kept no checkpoint
        retest.retest(tmp_path, 2, renormalize=True)
    with pytest.raises(ValueError, match="absent"):  # Chemistry's layout declares no absent objects
        retest.retest(tmp_path, 2, instance_pool="largest")

    # recipes/plan_trace.py: the same episodes step by step (lengths and successes as retest's)
    plan_trace = _load("plan_trace")
    node = json.loads((tmp_path / "graph.json").read_text())["layout"]["state"][0]["name"]
    episodes = plan_trace.trace(tmp_path, 3, nodes=[node])
    assert len(episodes) == 3
    assert sum(len(ep["steps"]) for ep in episodes) / 3 == pytest.approx(a["episode_length"])
    assert sum(ep["success"] for ep in episodes) / 3 == pytest.approx(a["success_rate"])
    for ep in episodes:
        for row in ep["steps"]:
            assert isinstance(row["plan"], float) and 0.0 <= row["p_goal"] <= 1.0
            assert len(row[node]) == 3 and all(isinstance(v, int) for v in row[node])  # categorical: classes
    with pytest.raises(ValueError, match="not state nodes"):
        plan_trace.trace(tmp_path, 1, nodes=["nope"])
    (tmp_path / "model.pt").unlink()
    with pytest.raises(FileNotFoundError, match="model.pt"):
        retest.retest(tmp_path, 2)

