"""The paper's comparisons in one command: methods x tasks x seeds, then tables and plots.

    python recipes/results.py --preset small                  # < 1 hour on a 2-core CPU
    python recipes/results.py --preset full --workers 8       # the paper's protocol (days on a CPU)
    python recipes/results.py --methods grader pets --tasks Stack-I Stack-C --seeds 0 1
    python recipes/results.py --preset small --table-only     # re-read finished runs, rewrite tables
    python recipes/results.py --tasks Crash-I Crash-S Crash-C --methods grader true random \
        --experiment crash=crash_cpu --out runs/results/crash_cpu --results results/crash_cpu   # Crash, CPU protocol
    python recipes/results.py --preset full --backend ray --ray-address auto --workers 64   # on a Ray cluster

Every method is a recipe built from the same components (env wrappers, planner, evaluation,
run-folder format), so differences come from the method alone:

* ``grader`` / ``full`` / ``offline`` / ``true`` / ``random``: ``recipes/grader.py`` with
  ``graph_mode=discovered|full|offline|true|random_policy``;
* ``score``, ``pets``, ``ticsa``, ``icil``, ``gnn``: ``recipes/grader.py method=<name>`` (another world
  model, the same planner and loop);
* ``sac``, ``icin``: ``recipes/sac.py`` and ``recipes/icin.py`` (model-free).

Tasks: the nine of the paper's main table (``Stack-I`` ... ``Crash-C``) and the Chemistry tasks of
its appendix (``Chemistry-ID-<graph>``: setting I, 10 objects; ``Chemistry-OOD-<graph>``: setting S,
5 objects; graph in collider / chain / jungle / full).

Each run is one process (``OMP_NUM_THREADS=1``, ``--workers`` at a time) writing
``<out>/<task>/<method>/seed<k>/``. A run whose ``summary.json`` exists is not redone, and a run
that was interrupted mid-training resumes from its checkpoint (``resume=true``), so an interrupted
sweep carries on where it stopped; a failed run leaves ``error.log`` and is retried next time. The tables go to ``<results>/``:

* ``main.md`` / ``main.csv``: success % (mean ± population std over seeds) per method and task, the
  paper's number and the difference, and the list of tasks where GRADER does not beat the best
  baseline;
* ``chemistry.md`` / ``chemistry.csv``: Chemistry success (ID, OOD) per graph and method, and the
  discovery table (SHD / accuracy / precision / recall / F1, GRADER vs Score, ID tasks);
* ``plots/success_<task>.png`` (test success vs environment steps, every method),
  ``plots/shd_<task>.png`` (SHD vs steps: GRADER, Score, Offline), ``graphs/<task>_<method>.png``
  (discovered vs true graph of seed 0).
"""
from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import paper_results  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"

# method -> (recipe script, overrides selecting it). Order = row order of the tables.
METHODS: dict[str, tuple[str, list[str]]] = {
    "sac": ("sac.py", []),
    "icin": ("icin.py", []),
    "pets": ("grader.py", ["method=pets"]),
    "ticsa": ("grader.py", ["method=ticsa"]),
    "icil": ("grader.py", ["method=icil"]),
    "gnn": ("grader.py", ["method=gnn"]),
    "score": ("grader.py", ["method=score"]),
    "full": ("grader.py", ["graph_mode=full"]),
    "offline": ("grader.py", ["graph_mode=offline"]),
    "grader": ("grader.py", ["graph_mode=discovered"]),
    "true": ("grader.py", ["graph_mode=true"]),
    "random": ("grader.py", ["graph_mode=random_policy"]),
}
BASELINES = ("sac", "icin", "pets", "ticsa", "icil", "gnn")
# Methods that run Stack with tied slots (``env.tied_slots``): those whose world model reads a
# sparse graph (discovered, oracle). Tied slots need one: on a full graph every slot's shared
# mechanism reads its neighbours in different roles and nothing is learnt (GRADER's own full-graph
# ablation: 1 % with tied slots, 83 % untied), so every other method keeps one model per slot.
TIED_STACK_METHODS = ("grader", "offline", "true", "random")
LABELS = {"sac": "SAC", "icin": "ICIN", "pets": "PETS", "ticsa": "TICSA", "icil": "ICIL", "gnn": "GNN",
          "score": "Score", "full": "Full", "offline": "Offline", "grader": "GRADER", "true": "True graph (oracle)",
          "random": "Random policy"}
GRAPHS = ("collider", "chain", "jungle", "full")
MAIN_TASKS = list(paper_results.TASKS)
CHEMISTRY_TASKS = [f"Chemistry-{split}-{g}" for split in ("ID", "OOD") for g in GRAPHS]
TASKS = MAIN_TASKS + CHEMISTRY_TASKS

PRESETS = {
    # 30 min on the 2-core project CPU with --workers 2 (measured 2026-12-12; README, "Results runner").
    "small": {
        "tasks": ["Chemistry-OOD-chain", "Stack-I"],
        "methods": list(METHODS),
        "seeds": [0, 1],
        "overrides": ["train_episodes=100", "eval.every_episodes=25", "eval.episodes=10", "eval.final_episodes=100"],
        # Plus the discovery table's two rows (GRADER vs Score) on one 10-object Chemistry graph.
        "extra": [{"tasks": ["Chemistry-ID-chain"], "methods": ["grader", "score"]}],
    },
    # The paper's protocol: every task, every method, 5 seeds, each recipe's own budget.
    "full": {"tasks": TASKS, "methods": list(METHODS), "seeds": [0, 1, 2, 3, 4], "overrides": []},
}


def task_overrides(task: str, script: str, experiment: str | None = None) -> list[str]:
    """Hydra overrides that select ``task`` for ``script``. ``grader.py`` takes the per-env
    experiment presets (the paper's hyper-parameters for that env: ``+experiment=<env>``, or
    ``experiment`` when given, e.g. ``crash_cpu``); the model-free recipes pick their per-env values
    themselves from ``env=<name>``."""
    if task.startswith("Chemistry-"):
        _, split, graph = task.split("-")
        setting, n = ("I", 10) if split == "ID" else ("S", 5)
        return [f"env.setting={setting}", f"env.num_objects={n}", f"env.graph={graph}"]
    env, setting = task.split("-")
    env = env.lower()
    if script == "grader.py":
        return [f"+experiment={experiment or env}", f"env.setting={setting}"]
    return [f"env={env}", f"env.setting={setting}"]


@dataclass(frozen=True)
class Job:
    task: str
    method: str
    seed: int
    experiment: str | None = None  # grader.py's preset for the task's env family (default: the family's own)

    def run_dir(self, out: pathlib.Path) -> pathlib.Path:
        return out / self.task / self.method / f"seed{self.seed}"

    def command(self, out: pathlib.Path, overrides: list[str]) -> list[str]:
        script, method_overrides = METHODS[self.method]
        selection = [*method_overrides, *task_overrides(self.task, script, self.experiment)]
        if self.task.startswith("Stack-") and self.method not in TIED_STACK_METHODS:
            selection.append("env.tied_slots=false")
        return [sys.executable, str(RECIPES / script), *selection, f"seed={self.seed}",
                *applicable(script, selection, overrides), "progress_bar=false", f"hydra.run.dir={self.run_dir(out)}"]


_KEYS_CACHE: dict = {}


def applicable(script: str, selection: list[str], overrides: list[str]) -> list[str]:
    """The overrides whose key exists in ``script``'s composed config: a sweep's budget overrides
    (``train_episodes``, ``eval.*``) apply to every recipe, planner or discovery keys only to the
    recipes that have them (the model-free ones have no planner)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    key = (script, tuple(selection))
    if key not in _KEYS_CACHE:
        with initialize_config_dir(str(RECIPES / "config"), version_base="1.3"):
            cfg = compose(pathlib.Path(script).stem, overrides=[o for o in selection if not o.startswith("hydra.")])
        _KEYS_CACHE[key] = cfg
    cfg = _KEYS_CACHE[key]
    keep = []
    for o in overrides:
        name = o.split("=", 1)[0].lstrip("+~")
        if o.startswith("+") or OmegaConf.select(cfg, name, default="__absent__") != "__absent__":
            keep.append(o)
    return keep


def parse_experiments(parser: argparse.ArgumentParser, items: list[str]) -> dict[str, str]:
    """``["crash=crash_cpu"]`` -> ``{"crash": "crash_cpu"}``, checked: the family has a preset of its
    own (``stack``, ``unlock``, ``crash``) and the named preset exists."""
    families = sorted({t.split("-")[0].lower() for t in MAIN_TASKS})
    chosen = {}
    for item in items:
        env, sep, name = item.partition("=")
        if not sep or not env or not name:
            parser.error(f"--experiment: expected ENV=PRESET (e.g. crash=crash_cpu), got {item!r}")
        if env not in families:
            parser.error(f"--experiment: unknown env family {env!r}; expected one of {families}")
        if not (RECIPES / "config" / "experiment" / f"{name}.yaml").exists():
            known = sorted(f.stem for f in (RECIPES / "config" / "experiment").glob("*.yaml"))
            parser.error(f"--experiment: no preset {name!r} in recipes/config/experiment; known: {known}")
        if env in chosen:
            parser.error(f"--experiment: {env!r} given twice")
        chosen[env] = name
    return chosen


def run_job(job: Job, out: pathlib.Path, command: list[str]) -> dict:
    """Runs one job's ``command`` in a subprocess (one thread) unless its ``summary.json`` exists;
    returns its summary, or ``{"error": ...}`` with the tail of the output in ``error.log``."""
    run_dir = job.run_dir(out)
    summary_path = run_dir / "summary.json"
    if summary_path.exists():
        return json.loads(summary_path.read_text())
    if (run_dir / "checkpoint.pt").exists() and (run_dir / "config.yaml").exists():
        command = [*command, "resume=true"]  # a run interrupted mid-training carries on from its checkpoint
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    res = subprocess.run(command, env=env, capture_output=True, text=True, cwd=ROOT)
    if res.returncode != 0 or not summary_path.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "error.log").write_text(res.stdout[-8000:] + "\n" + res.stderr[-8000:])
        return {"error": f"exit {res.returncode}, see {run_dir / 'error.log'}"}
    (run_dir / "error.log").unlink(missing_ok=True)
    return json.loads(summary_path.read_text())


def run_all(jobs: list[Job], out: pathlib.Path, overrides: list[str], workers: int, progress: bool = True) -> int:
    """Runs ``jobs`` on ``workers`` local processes with a progress bar; returns the failures."""
    from tqdm import tqdm

    failures = 0
    bar = tqdm(total=len(jobs), desc="runs", file=sys.stderr, disable=not progress)
    with ThreadPoolExecutor(max(1, workers)) as pool:
        # Commands are built here, in one thread: composing configs (Hydra) is not thread-safe.
        futures = {pool.submit(run_job, j, out, j.command(out, overrides)): j for j in jobs}
        for fut in as_completed(futures):
            job, res = futures[fut], fut.result()
            bar.update(1)
            if "error" in res:
                failures += 1
                bar.write(f"[{time.strftime('%H:%M:%S')}] {job.task} {job.method} seed{job.seed}: FAILED ({res['error']})")
            else:
                shd = res.get("shd")
                bar.set_postfix(last=f"{job.method}/{job.task}", success=f"{res['success_rate']:.2f}",
                                shd="-" if shd is None else f"{shd:g}", failed=failures)
    bar.close()
    return failures


RUN_FILES = ("summary.json", "curves.csv", "graph.json", "true_graph.json", "graph.png", "config.yaml", "versions.json")


def _ray_trial(job: Job, out: str, command: list[str]) -> dict:
    """One trial on a Ray worker: the same subprocess as a local run, then the run folder's small
    files travel back to the driver (the worker's disk need not be shared)."""
    res = run_job(job, pathlib.Path(out), command)
    run_dir = job.run_dir(pathlib.Path(out))
    files = {name: (run_dir / name).read_bytes() for name in RUN_FILES if (run_dir / name).exists()}
    if "error" in res and (run_dir / "error.log").exists():
        files["error.log"] = (run_dir / "error.log").read_bytes()
    return {"result": res, "files": files}


def run_all_ray(jobs: list[Job], out: pathlib.Path, overrides: list[str], workers: int, address: str | None,
                progress: bool = True) -> int:
    """Runs ``jobs`` as Ray tasks (one CPU each, at most ``workers`` in flight) on the cluster at
    ``address`` (``None``: a local Ray instance; ``"auto"``: the cluster this machine belongs to) and
    gathers every run folder's results under ``out`` on this machine. Every node needs this project
    installed at the same path (e.g. a shared checkout, or Ray's ``runtime_env``)."""
    import ray
    from tqdm import tqdm

    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    # This file is a script, not an installed module: ship its functions to the workers by value.
    module = sys.modules[__name__]
    if module.__name__ != "__main__":
        ray.cloudpickle.register_pickle_by_value(module)
    remote = ray.remote(num_cpus=1)(_ray_trial)
    todo = [j for j in jobs if not (j.run_dir(out) / "summary.json").exists()]
    failures, pending = 0, {}
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="runs (ray)", file=sys.stderr, disable=not progress)
    try:
        while todo or pending:
            while todo and len(pending) < max(1, workers):
                job = todo.pop(0)
                pending[remote.remote(job, str(out), job.command(out, overrides))] = job
            done, _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(done[0])
            res = ray.get(done[0])
            run_dir = job.run_dir(out)
            run_dir.mkdir(parents=True, exist_ok=True)
            for name, blob in res["files"].items():
                (run_dir / name).write_bytes(blob)
            bar.update(1)
            if "error" in res["result"]:
                failures += 1
                bar.write(f"{job.task} {job.method} seed{job.seed}: FAILED ({res['result']['error']})")
            else:
                bar.set_postfix(last=f"{job.method}/{job.task}", success=f"{res['result']['success_rate']:.2f}",
                                failed=failures)
    finally:
        bar.close()
        if started:
            ray.shutdown()
    return failures


# ---------------------------------------------------------------------------------------------------
# Tables


def summaries(out: pathlib.Path, task: str, method: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / task / method).glob("seed*/summary.json"))]


def stats(values) -> tuple[float, float]:
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std())


def _cell(ours: list[dict] | None, paper: tuple[float, float] | None) -> str:
    parts = []
    if ours:
        m, s = stats([100 * r["success_rate"] for r in ours])
        parts.append(f"{m:.1f} ± {s:.1f} [{len(ours)}]")
    else:
        parts.append("–")
    if paper is not None:
        parts.append(f"paper {paper[0]:.1f}" + (f" ({m - paper[0]:+.1f})" if ours else ""))
    return " · ".join(parts)


def main_table(out: pathlib.Path, methods: list[str], tasks: list[str]) -> tuple[str, str]:
    """Markdown and CSV of the paper's main table layout (rows: methods, columns: tasks)."""
    tasks = [t for t in MAIN_TASKS if t in tasks]
    lines = ["| method | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
    rows = io.StringIO()
    w = csv.writer(rows, lineterminator="\n")
    w.writerow(["task", "method", "seeds", "success_mean", "success_std", "paper_mean", "paper_std", "difference",
                "shd_mean", "wall_time_s_mean"])
    for method in methods:
        cells = []
        for task in tasks:
            ours = summaries(out, task, method)
            paper = paper_results.MAIN.get(method, {}).get(task)
            cells.append(_cell(ours, paper))
            if ours:
                m, s = stats([100 * r["success_rate"] for r in ours])
                shd = [r["shd"] for r in ours if r.get("shd") is not None]
                w.writerow([task, method, len(ours), f"{m:.2f}", f"{s:.2f}", paper[0] if paper else "",
                            paper[1] if paper else "", f"{m - paper[0]:.2f}" if paper else "",
                            f"{np.mean(shd):.2f}" if shd else "", f"{np.mean([r['wall_time_s'] for r in ours]):.1f}"])
        lines.append(f"| {LABELS[method]} | " + " | ".join(cells) + " |")
    lines += ["", *grader_vs_baselines(out, tasks, methods)]
    return "\n".join(lines), rows.getvalue()


def grader_vs_baselines(out: pathlib.Path, tasks: list[str], methods: list[str]) -> list[str]:
    """One line per task where GRADER's mean success does not exceed the best baseline's."""
    notes = []
    for task in tasks:
        ours = summaries(out, task, "grader")
        if not ours:
            continue
        g = stats([100 * r["success_rate"] for r in ours])[0]
        best = None
        for b in BASELINES:
            runs = summaries(out, task, b) if b in methods else []
            if runs:
                v = stats([100 * r["success_rate"] for r in runs])[0]
                if best is None or v > best[1]:
                    best = (b, v)
        if best is not None and g <= best[1]:
            notes.append(f"- {task}: GRADER {g:.1f} does not beat the best baseline, {LABELS[best[0]]} {best[1]:.1f}.")
    if not notes:
        return ["GRADER beats the best baseline run on every task above that has both."]
    return ["Tasks where GRADER does not beat the best baseline:", *notes]


def chemistry_tables(out: pathlib.Path, methods: list[str], tasks: list[str]) -> tuple[str, str]:
    """Chemistry success (ID / OOD x graph, columns: methods) and the discovery table."""
    lines = ["Success % (mean ± std [seeds] · paper):", "",
             "| task | " + " | ".join(LABELS[m] for m in methods) + " |", "|---" * (len(methods) + 1) + "|"]
    rows = io.StringIO()
    w = csv.writer(rows, lineterminator="\n")
    w.writerow(["table", "task", "method", "metric", "seeds", "mean", "std", "paper_mean", "paper_std"])
    for task in CHEMISTRY_TASKS:
        if task not in tasks:
            continue
        _, split, graph = task.split("-")
        cells = []
        for method in methods:
            ours = summaries(out, task, method)
            paper = paper_results.CHEMISTRY[(split, graph)].get(method)
            cells.append(_cell(ours, paper))
            if ours:
                m, s = stats([100 * r["success_rate"] for r in ours])
                w.writerow(["success", task, method, "success", len(ours), f"{m:.2f}", f"{s:.2f}",
                            paper[0] if paper else "", paper[1] if paper else ""])
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += ["", *grader_vs_baselines(out, [t for t in CHEMISTRY_TASKS if t in tasks], methods)]
    lines += ["", "Discovery on Chemistry-ID (10 objects), final graph vs the env's true graph "
                  "(mean ± std [seeds] · paper):", "",
              "| metric | method | " + " | ".join(GRAPHS) + " |", "|---" * (len(GRAPHS) + 2) + "|"]
    for metric in ("shd", "accuracy", "precision", "recall", "f1"):
        for method in ("grader", "score"):
            if method not in methods:
                continue
            cells = []
            for graph in GRAPHS:
                task = f"Chemistry-ID-{graph}"
                ours = summaries(out, task, method) if task in tasks else []
                paper = paper_results.DISCOVERY[metric][graph][method]
                if ours:
                    m, s = stats([r[metric] for r in ours])
                    cells.append(f"{m:.2f} ± {s:.2f} [{len(ours)}] · paper {paper[0]:.2f}")
                    w.writerow(["discovery", task, method, metric, len(ours), f"{m:.3f}", f"{s:.3f}", paper[0], paper[1]])
                else:
                    cells.append(f"– · paper {paper[0]:.2f}")
            lines.append(f"| {metric} | {LABELS[method]} | " + " | ".join(cells) + " |")
    return "\n".join(lines), rows.getvalue()


# ---------------------------------------------------------------------------------------------------
# Plots


def _curves(run_dirs) -> list[dict[str, np.ndarray]]:
    curves = []
    for d in run_dirs:
        path = d / "curves.csv"
        if path.exists():
            with path.open() as f:
                rows = list(csv.DictReader(f))
            if rows:
                curves.append({k: np.array([float(r[k]) for r in rows]) for k in rows[0]})
    return curves


def _mean_curve(curves, key):
    """Mean over seeds on the shortest common schedule (the seeds of one method share it)."""
    curves = [c for c in curves if key in c]
    if not curves:
        return None
    n = min(len(c[key]) for c in curves)
    return curves[0]["env_steps"][:n], np.mean([c[key][:n] for c in curves], 0)


def plots(out: pathlib.Path, results: pathlib.Path, methods: list[str], tasks: list[str]) -> list[pathlib.Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    (results / "plots").mkdir(parents=True, exist_ok=True)
    (results / "graphs").mkdir(parents=True, exist_ok=True)
    for task in tasks:
        for key, subset, ylabel, name in (("test_success", methods, "test success rate", "success"),
                                          ("shd", [m for m in ("grader", "score", "offline") if m in methods], "SHD", "shd")):
            fig, ax = plt.subplots(figsize=(5.5, 3.5))
            drawn = 0
            for method in subset:
                mc = _mean_curve(_curves(sorted((out / task / method).glob("seed*"))), key)
                if mc is not None:
                    # One fixed colour per method across all plots (12 methods: tab20's dark shades
                    # and a dashed line for the reference rows); GRADER drawn thicker.
                    i = list(METHODS).index(method)
                    ax.plot(*mc, label=LABELS[method], color=plt.cm.tab20(2 * (i % 10) + i // 10),
                            linestyle="--" if method in ("true", "random") else "-",
                            linewidth=2.5 if method == "grader" else 1.3)
                    drawn += 1
            if drawn:
                ax.set_title(task)
                ax.set_xlabel("environment steps")
                ax.set_ylabel(ylabel)
                ax.legend(fontsize=7)
                fig.tight_layout()
                path = results / "plots" / f"{name}_{task}.png"
                fig.savefig(path, dpi=100)
                written.append(path)
            plt.close(fig)
        for method in ("grader", "score", "offline"):
            pic = out / task / method / "seed0" / "graph.png"
            if pic.exists():
                dest = results / "graphs" / f"{task}_{method}.png"
                shutil.copyfile(pic, dest)
                written.append(dest)
    return written


def write_results(out: pathlib.Path, results: pathlib.Path, methods: list[str], tasks: list[str],
                  protocol: str) -> str:
    results.mkdir(parents=True, exist_ok=True)
    text = [f"# Results\n\n{protocol}\n"]
    if any(t in MAIN_TASKS for t in tasks):
        md, rows = main_table(out, methods, tasks)
        (results / "main.md").write_text(f"{protocol}\n\nSuccess % (mean ± std [seeds] · paper (difference)):\n\n{md}\n")
        (results / "main.csv").write_text(rows)
        text.append(md)
    if any(t in CHEMISTRY_TASKS for t in tasks):
        md, rows = chemistry_tables(out, methods, tasks)
        (results / "chemistry.md").write_text(f"{protocol}\n\n{md}\n")
        (results / "chemistry.csv").write_text(rows)
        text.append(md)
    plots(out, results, methods, tasks)
    return "\n\n".join(text)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default="small")
    p.add_argument("--methods", nargs="+", help=f"subset of {list(METHODS)}")
    p.add_argument("--tasks", nargs="+", help=f"subset of {TASKS}")
    p.add_argument("--seeds", type=int, nargs="+")
    p.add_argument("--workers", type=int, default=2, help="runs at once (local processes, or Ray tasks in flight)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local processes (default) or Ray tasks (pip install '.[ray]')")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster to join ('auto', or host:port); default: start a local Ray instance")
    p.add_argument("--out", type=pathlib.Path, help="run folders (default runs/results/<preset>)")
    p.add_argument("--results", type=pathlib.Path, help="tables and plots (default results/<preset>)")
    p.add_argument("--experiment", dest="experiments", nargs="+", default=[], metavar="ENV=PRESET",
                   help="another recipes/config/experiment preset for an env family's grader.py runs, e.g. "
                        "--experiment crash=crash_cpu (the CPU protocol of the README's Crash table)")
    p.add_argument("--table-only", action="store_true", help="do not run anything, re-read finished runs")
    p.add_argument("--set", dest="overrides", nargs="+", default=[], metavar="KEY=VALUE",
                   help="Hydra overrides for every run (after the preset's), e.g. --set eval.final_episodes=50")
    args = p.parse_args(argv)
    preset = PRESETS[args.preset]
    methods = args.methods or preset["methods"]
    tasks = args.tasks or preset["tasks"]
    seeds = args.seeds if args.seeds is not None else preset["seeds"]
    for name, values, allowed in (("--methods", methods, METHODS), ("--tasks", tasks, TASKS)):
        unknown = [v for v in values if v not in allowed]
        if unknown:
            p.error(f"{name}: unknown {unknown}; allowed: {list(allowed)}")
    missing = sorted({METHODS[m][0] for m in methods if not (RECIPES / METHODS[m][0]).exists()}
                     | {f"config/method/{o.split('=')[1]}.yaml" for m in methods for o in METHODS[m][1]
                        if o.startswith("method=") and not (RECIPES / "config" / "method" / f"{o.split('=')[1]}.yaml").exists()})
    if missing:
        p.error(f"recipes missing for the selected methods: {missing}")
    experiments = parse_experiments(p, args.experiments)
    methods = [m for m in METHODS if m in methods]
    tasks = [t for t in TASKS if t in tasks]
    pairs = list(itertools.product(tasks, methods))
    if not (args.methods or args.tasks):  # a preset's extra (task, method) pairs, unless a subset was asked for
        for extra in preset.get("extra", []):
            pairs += [(t, m) for t in extra["tasks"] for m in extra["methods"] if (t, m) not in pairs]
        tasks = [t for t in TASKS if t in {t for t, _ in pairs}]
    overrides = [*preset["overrides"], *args.overrides]
    out = args.out or ROOT / "runs" / "results" / args.preset
    results = args.results or ROOT / "results" / args.preset
    failures = 0
    if not args.table_only:
        jobs = [Job(t, m, s, experiments.get(t.split("-")[0].lower())) for (t, m), s in itertools.product(pairs, seeds)]
        t0 = time.time()
        if args.backend == "ray":
            try:
                import ray  # noqa: F401
            except ImportError:
                p.error("--backend ray needs Ray: pip install -c constraints.txt -e '.[ray]'")
            failures = run_all_ray(jobs, out, overrides, args.workers, args.ray_address)
        else:
            failures = run_all(jobs, out, overrides, args.workers)
        print(f"{len(jobs)} runs ({failures} failed) in {(time.time() - t0) / 60:.1f} min with {args.workers} workers "
              f"({args.backend})", file=sys.stderr)
    common = ("success = share of the final test episodes on the test split that reach the goal; std = population "
              "std over seeds; `[n]` = finished seeds.")
    if args.table_only:
        # The runs may come from another command (or another preset): do not claim a protocol.
        protocol = (f"Re-read from the finished runs in `{out}` (`--table-only`): methods {methods}, tasks {tasks}, "
                    f"seeds {seeds}; each run's protocol is its own `config.yaml`. {common}")
    else:
        chosen = "".join(f", grader.py's `{env}` tasks with `+experiment={name}`" for env, name in experiments.items())
        flag = "".join(f" --experiment {env}={name}" for env, name in experiments.items())
        protocol = (f"Preset `{args.preset}`: methods {methods}, tasks {tasks}, seeds {seeds}, overrides "
                    f"{overrides or 'none'} (each recipe's defaults otherwise{chosen}); {common} Produced by "
                    f"`python recipes/results.py --preset {args.preset}{flag}`.")
    print(write_results(out, results, methods, tasks, protocol))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
