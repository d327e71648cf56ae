"""Runs GRADER on Stack or Unlock over settings x graph modes x seeds, then tabulates.

    python recipes/task_sweep.py --experiment stack --settings I S C --seeds 0 1 2 3 4 --workers 2
    python recipes/task_sweep.py --experiment unlock --table-only

Each run is ``recipes/grader.py +experiment=<experiment>`` in its own process (``OMP_NUM_THREADS=1``
so that ``--workers`` processes share the cores), written to ``<out>/<Env>-<setting>/<mode>/seed<k>``;
a run whose ``summary.json`` exists is not redone. The table (mean ± std over seeds, population std,
of the final success rate over the test episodes, and SHD / precision / recall / F1 of the final graph
against the env's true graph) goes to ``<results>/<experiment>.md`` and ``.csv`` beside the paper's
GRADER row (Table "Success rate for nine settings").
"""
from __future__ import annotations

import argparse
import itertools
import pathlib
from concurrent.futures import ThreadPoolExecutor

from _sweep import aggregate, run_grader

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = {  # GRADER row of the paper's main table, success %
    "stack": {"I": 95.6, "S": 97.6, "C": 93.7},
    "unlock": {"I": 64.2, "S": 61.4, "C": 82.1},
}
GRAPH_MODES = ("discovered", "full", "true", "offline", "random_policy")


def run_one(experiment: str, setting: str, mode: str, seed: int, out: pathlib.Path, extra: list[str]) -> pathlib.Path:
    run_dir = out / f"{experiment.capitalize()}-{setting}" / mode / f"seed{seed}"
    overrides = [f"+experiment={experiment}", f"env.setting={setting}", f"graph_mode={mode}", f"seed={seed}", *extra]
    return run_grader(run_dir, overrides, f"{experiment}-{setting} {mode} seed{seed}")


def table(experiment: str, settings, modes, out: pathlib.Path, results: pathlib.Path) -> str:
    header = ("| task | mode | seeds | success % (mean ± std) | paper GRADER % | SHD (mean ± std) | precision | recall "
              "| F1 | minutes/run |")
    rows = [header, "|---" * (header.count("|") - 1) + "|"]
    csv = ["task,mode,seeds,success_mean,success_std,shd_mean,shd_std,precision,recall,f1,paper_success"]
    for setting in settings:
        for mode in modes:
            task = f"{experiment.capitalize()}-{setting}"
            a = aggregate(out / task / mode)
            if a is None:
                continue
            paper = PAPER[experiment][setting]
            graph = (f"{a['shd_mean']:.2f} ± {a['shd_std']:.2f} | {a['precision']:.2f} | {a['recall']:.2f} | {a['f1']:.2f}"
                     if mode != "random_policy" else "- | - | - | -")
            rows.append(f"| {task} | {mode} | {a['seeds']} | {a['sr_mean']:.1f} ± {a['sr_std']:.1f} | {paper} | {graph} | "
                        f"{a['minutes']:.1f} |")
            csv.append(f"{task},{mode},{a['seeds']},{a['sr_mean']:.2f},{a['sr_std']:.2f},{a['shd_mean']:.2f},{a['shd_std']:.2f},"
                       f"{a['precision']:.3f},{a['recall']:.3f},{a['f1']:.3f},{paper}")
    md = "\n".join(rows)
    results.mkdir(parents=True, exist_ok=True)
    (results / f"{experiment}.md").write_text(md + "\n")
    (results / f"{experiment}.csv").write_text("\n".join(csv) + "\n")
    return md


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--experiment", required=True, choices=sorted(PAPER))
    p.add_argument("--settings", nargs="+", default=["I", "S", "C"], choices=["I", "S", "C"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--modes", nargs="+", default=["discovered", "random_policy", "full", "true"], choices=GRAPH_MODES)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=pathlib.Path, default=ROOT / "runs" / "sweeps")
    p.add_argument("--results", type=pathlib.Path, default=ROOT / "results")
    p.add_argument("--table-only", action="store_true")
    p.add_argument("--set", dest="overrides", nargs="+", default=[], metavar="KEY=VALUE",
                   help="Hydra overrides for every run, e.g. --set eval.every_episodes=50")
    args = p.parse_args()
    if not args.table_only:
        jobs = list(itertools.product(args.modes, args.seeds, args.settings))
        with ThreadPoolExecutor(args.workers) as pool:
            list(pool.map(lambda j: run_one(args.experiment, j[2], j[0], j[1], args.out, args.overrides), jobs))
    print(table(args.experiment, args.settings, args.modes, args.out, args.results))


if __name__ == "__main__":
    main()
