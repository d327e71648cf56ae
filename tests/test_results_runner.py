"""The results runner: resumable sweeps, tables beside the paper's numbers, failures reported."""
import importlib.util
import json
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ["train_episodes=4", "eval.every_episodes=2", "eval.episodes=1", "eval.final_episodes=3",
        "planner.num_candidates=16", "discovery.every_episodes=2", "model.max_optim_steps=2", "logger.wandb=false"]


def load_runner():
    spec = importlib.util.spec_from_file_location("results_runner", ROOT / "recipes" / "results.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["results_runner"] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def fake_run(out, task, method, seed, success, shd=None):
    d = out / task / method / f"seed{seed}"
    d.mkdir(parents=True)
    summary = {"success_rate": success, "wall_time_s": 1.0, "shd": shd, "accuracy": 0.9, "precision": 0.8,
               "recall": 0.7, "f1": 0.75}
    (d / "summary.json").write_text(json.dumps(summary))
    (d / "curves.csv").write_text(f"episode,env_steps,test_success,shd\n1,10,{success / 2},{shd or 0}\n2,20,{success},{shd or 0}\n")


def test_runs_resumes_and_tabulates(tmp_path):
    runner = load_runner()
    out, results = tmp_path / "runs", tmp_path / "tables"
    args = ["--methods", "grader", "random", "--tasks", "Chemistry-OOD-chain", "--seeds", "0",
            "--out", str(out), "--results", str(results), "--set", *TINY]
    assert runner.main(args) == 0
    summary = out / "Chemistry-OOD-chain" / "grader" / "seed0" / "summary.json"
    assert json.loads(summary.read_text())["method"] == "grader"
    first = summary.stat().st_mtime_ns
    table = (results / "chemistry.md").read_text()
    assert "| Chemistry-OOD-chain |" in table and "paper 82.3" in table  # GRADER's published OOD chain number
    assert (results / "plots" / "success_Chemistry-OOD-chain.png").stat().st_size > 0
    assert (results / "graphs" / "Chemistry-OOD-chain_grader.png").stat().st_size > 0
    # A second call finds the finished runs and does not redo them.
    assert runner.main(args) == 0
    assert summary.stat().st_mtime_ns == first


def test_failed_run_is_reported_and_retried(tmp_path):
    runner = load_runner()
    out = tmp_path / "runs"
    args = ["--methods", "grader", "--tasks", "Chemistry-OOD-chain", "--seeds", "0", "--out", str(out),
            "--results", str(tmp_path / "t"), "--set", *TINY, "train_episodes=0"]
    assert runner.main(args) == 1
    log = (out / "Chemistry-OOD-chain" / "grader" / "seed0" / "error.log").read_text()
    assert "train_episodes must be >= 1" in log
    assert not (out / "Chemistry-OOD-chain" / "grader" / "seed0" / "summary.json").exists()


def test_main_table_beside_paper_and_flags_lost_cells(tmp_path):
    runner = load_runner()
    out = tmp_path / "runs"
    for seed, (g, p) in enumerate([(0.90, 0.99), (0.94, 0.97)]):
        fake_run(out, "Stack-I", "grader", seed, g, shd=3)
        fake_run(out, "Stack-I", "pets", seed, p)
    fake_run(out, "Stack-S", "grader", 0, 0.99, shd=1)
    fake_run(out, "Stack-S", "pets", 0, 0.50)
    md, rows = runner.main_table(out, ["pets", "grader"], ["Stack-I", "Stack-S"])
    assert "| GRADER | 92.0 ± 2.0 [2] · paper 95.6 (-3.6) | 99.0 ± 0.0 [1] · paper 97.6 (+1.4) |" in md
    assert "Stack-I: GRADER 92.0 does not beat the best baseline, PETS 98.0." in md
    assert "Stack-S:" not in md.split("Tasks where")[1]
    assert "Stack-I,grader,2,92.00,2.00,95.6,5.4,-3.60,3.00,1.0" in rows


def test_table_only_does_not_claim_the_presets_protocol(tmp_path):
    """Re-read runs may come from any command: the header names the run folders, not a preset."""
    runner = load_runner()
    out, results = tmp_path / "runs", tmp_path / "tables"
    fake_run(out, "Crash-I", "random", 0, 0.05)
    assert runner.main(["--table-only", "--methods", "random", "--tasks", "Crash-I", "--seeds", "0",
                        "--out", str(out), "--results", str(results)]) == 0
    md = (results / "main.md").read_text()
    assert "`--table-only`" in md and "its own `config.yaml`" in md
    assert "Preset `small`" not in md and "train_episodes=100" not in md
    assert "| Random policy | 5.0 ± 0.0 [1] |" in md


def test_bad_selection_is_rejected():
    runner = load_runner()
    with pytest.raises(SystemExit):
        runner.main(["--methods", "nope", "--table-only"])
    with pytest.raises(SystemExit):
        runner.main(["--tasks", "Stack-X", "--table-only"])


def test_task_overrides():
    runner = load_runner()
    assert runner.task_overrides("Stack-C", "grader.py") == ["+experiment=stack", "env.setting=C"]
    assert runner.task_overrides("Crash-S", "sac.py") == ["env=crash", "env.setting=S"]
    assert runner.task_overrides("Chemistry-ID-jungle", "grader.py") == ["env.setting=I", "env.num_objects=10",
                                                                         "env.graph=jungle"]


def test_another_experiment_preset_for_one_env_family(tmp_path, capsys):
    """``--experiment crash=crash_cpu`` swaps grader.py's Crash preset and nothing else."""
    runner = load_runner()
    assert runner.task_overrides("Crash-C", "grader.py", "crash_cpu") == ["+experiment=crash_cpu", "env.setting=C"]
    assert runner.task_overrides("Crash-C", "sac.py", "crash_cpu") == ["env=crash", "env.setting=C"]
    parser = runner.argparse.ArgumentParser()
    assert runner.parse_experiments(parser, ["crash=crash_cpu"]) == {"crash": "crash_cpu"}
    cmd = runner.Job("Crash-I", "true", 0, "crash_cpu").command(tmp_path, ["model.hidden_size=16"])
    assert "+experiment=crash_cpu" in cmd and "graph_mode=true" in cmd and "model.hidden_size=16" in cmd
    assert "+experiment=crash" not in cmd
    for bad, message in ((["crash"], "expected ENV=PRESET"), (["chemistry=crash_cpu"], "unknown env family"),
                         (["crash=nope"], "no preset 'nope'"), (["crash=crash_cpu", "crash=crash"], "given twice")):
        with pytest.raises(SystemExit):
            runner.main(["--table-only", "--tasks", "Crash-I", "--out", str(tmp_path), "--experiment", *bad])
        assert message in capsys.readouterr().err


def test_ray_backend_runs_a_two_trial_sweep_on_a_local_ray_instance(tmp_path):
    ray = pytest.importorskip("ray")
    runner = load_runner()
    out, results = tmp_path / "runs", tmp_path / "tables"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        code = runner.main(["--backend", "ray", "--methods", "grader", "random", "--tasks", "Chemistry-OOD-chain",
                            "--seeds", "0", "--workers", "2", "--out", str(out), "--results", str(results),
                            "--set", *TINY])
    finally:
        ray.shutdown()
    assert code == 0
    for method in ("grader", "random"):
        summary = json.loads((out / "Chemistry-OOD-chain" / method / "seed0" / "summary.json").read_text())
        assert summary["graph_mode"] == ("discovered" if method == "grader" else "random_policy")
    table = (results / "chemistry.md").read_text()
    assert "GRADER" in table and "Random policy" in table and "[1]" in table


SMOKE = ["train_episodes=3", "eval.every_episodes=3", "eval.episodes=1", "eval.final_episodes=2",
         "planner.num_candidates=8", "planner.horizon=2", "planner.beam_width=4", "model.hidden_size=16", "discovery.every_episodes=2",
         "discovery.offline_episodes=8", "discovery.min_samples=5", "model.max_optim_steps=2",
         "collector.init_random_frames=5", "logger.wandb=false", "sac.update_iterations=1", "sac.batch_size=16",
         "icin.max_optim_steps=2", "dagger.iteration_episodes=1"]
# Every method once, the four env families (and all three settings) covered.
PAIRS = [("sac", "Stack-C"), ("icin", "Unlock-C"), ("pets", "Crash-S"), ("ticsa", "Chemistry-ID-collider"),
         ("icil", "Stack-S"), ("gnn", "Unlock-I"), ("score", "Crash-C"), ("full", "Chemistry-OOD-jungle"),
         ("offline", "Stack-I"), ("grader", "Crash-I"), ("true", "Unlock-S"), ("random", "Chemistry-OOD-full")]


def smoke(runner, pairs, tmp_path):
    out = tmp_path / "runs"
    jobs = [runner.Job(task, method, 0) for method, task in pairs]
    failures = runner.run_all(jobs, out, SMOKE, workers=2, progress=False)
    errors = {f"{j.method}/{j.task}": (j.run_dir(out) / "error.log").read_text()[-1500:]
              for j in jobs if (j.run_dir(out) / "error.log").exists()}
    assert failures == 0, errors
    for job in jobs:
        summary = json.loads((job.run_dir(out) / "summary.json").read_text())
        assert 0.0 <= summary["success_rate"] <= 1.0
        assert summary["method"] == {"full": "grader", "offline": "grader", "true": "grader",
                                     "random": "grader"}.get(job.method, job.method)


def test_every_method_runs_at_a_tiny_budget(tmp_path):
    runner = load_runner()
    assert {m for m, _ in PAIRS} == set(runner.METHODS)
    assert {t.split("-")[0] for _, t in PAIRS} == {"Stack", "Unlock", "Crash", "Chemistry"}
    smoke(runner, PAIRS, tmp_path)


@pytest.mark.slow
def test_every_method_runs_on_every_env_family_and_setting(tmp_path):
    runner = load_runner()
    tasks = ["Chemistry-ID-chain", "Chemistry-OOD-chain", *runner.MAIN_TASKS]
    smoke(runner, [(m, t) for m in runner.METHODS for t in tasks], tmp_path)


def test_overrides_reach_only_the_recipes_that_have_the_key():
    runner = load_runner()
    grader = runner.Job("Stack-I", "grader", 0).command(pathlib.Path("out"), ["planner.horizon=2", "eval.episodes=1"])
    sac = runner.Job("Stack-I", "sac", 0).command(pathlib.Path("out"), ["planner.horizon=2", "eval.episodes=1"])
    assert "planner.horizon=2" in grader and "eval.episodes=1" in grader
    assert "planner.horizon=2" not in sac and "eval.episodes=1" in sac and "env=stack" in sac


def test_stack_slots_are_tied_only_for_sparse_graph_methods():
    runner = load_runner()
    cmd = lambda task, method: runner.Job(task, method, 0).command(pathlib.Path("out"), [])
    for method in runner.METHODS:
        untied = "env.tied_slots=false" in cmd("Stack-C", method)
        assert untied == (method not in ("grader", "offline", "true", "random")), method
        assert "env.tied_slots=false" not in cmd("Chemistry-OOD-chain", method)


def test_an_interrupted_run_is_resumed_from_its_checkpoint(tmp_path):
    runner = load_runner()
    out = tmp_path / "runs"
    job = runner.Job("Chemistry-OOD-chain", "grader", 0)
    run_dir = job.run_dir(out)
    run_dir.mkdir(parents=True)
    (run_dir / "checkpoint.pt").write_bytes(b"left by a killed run")
    (run_dir / "config.yaml").write_text("seed: 0\n")
    res = runner.run_job(job, out, job.command(out, TINY))
    # It was resumed (and refused: the config differs), not silently started over.
    assert "error" in res
    assert "resume=true with a config that differs" in (run_dir / "error.log").read_text()
