"""Runs the paper's Chemistry protocol over graphs x settings x graph modes x seeds, then tabulates.

    python recipes/chemistry_sweep.py --seeds 0 1 2 3 4 --workers 2 --set eval.every_episodes=50
    python recipes/chemistry_sweep.py --table-only          # re-read finished runs and print the table

Each run is ``recipes/grader.py`` in its own process (``OMP_NUM_THREADS=1`` so that ``--workers``
processes share the cores), written to ``<out>/<task>/<mode>/seed<k>``; a run whose ``summary.json``
exists is not redone, so an interrupted sweep resumes where it stopped. The table (mean ± std over
seeds, population std, of the final success rate, and SHD / precision / recall / F1 of the final
graph against the env's true graph; no graph metrics for the random policy) goes to
``<results>/chemistry.md`` and ``.csv`` beside the paper's GRADER numbers.
"""
from __future__ import annotations

import argparse
import itertools
import pathlib
from concurrent.futures import ThreadPoolExecutor

from _sweep import aggregate, run_grader

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Paper, Appendix Tables "Success rate for Chemistry" (GRADER row) and "Discovery results" (SHD).
PAPER = {
    ("I", 10, "collider"): (85.5, 3.70), ("I", 10, "chain"): (77.0, 2.80),
    ("I", 10, "jungle"): (69.6, 7.00), ("I", 10, "full"): (59.1, 2.40),
    ("S", 5, "collider"): (95.8, None), ("S", 5, "chain"): (82.3, None),
    ("S", 5, "jungle"): (84.4, None), ("S", 5, "full"): (83.9, None),
}
TASKS = [("I", 10, g) for g in ("collider", "chain", "jungle", "full")] + [("S", 5, g) for g in ("collider", "chain", "jungle", "full")]
TASK_NAMES = [f"{s}-{n}-{g}" for s, n, g in TASKS]
GRAPH_MODES = ("discovered", "full", "true", "offline", "random_policy")


def run_one(task, mode, seed, out: pathlib.Path, extra: list[str]) -> pathlib.Path:
    setting, n, graph = task
    run_dir = out / f"{setting}-n{n}-{graph}" / mode / f"seed{seed}"
    overrides = [f"env.setting={setting}", f"env.num_objects={n}", f"env.graph={graph}", f"graph_mode={mode}",
                 f"seed={seed}", *extra]
    return run_grader(run_dir, overrides, f"{setting}-n{n}-{graph} {mode} seed{seed}")


def table(out: pathlib.Path, modes, results: pathlib.Path) -> str:
    rows, csv = [], ["task,mode,seeds,success_mean,success_std,shd_mean,shd_std,precision,recall,f1,paper_success,paper_shd"]
    header = ("| task | mode | seeds | success % (mean ± std) | paper GRADER % | SHD (mean ± std) | paper SHD "
              "| precision | recall | F1 | minutes/run |")
    rows.append(header)
    rows.append("|---" * (header.count("|") - 1) + "|")
    for task in TASKS:
        for mode in modes:
            a = aggregate(out / f"{task[0]}-n{task[1]}-{task[2]}" / mode)
            if a is None:
                continue
            paper_sr, paper_shd = PAPER[task]
            name = f"Chemistry-{task[0]} n={task[1]} {task[2]}"
            graph_cells = (f"{a['shd_mean']:.2f} ± {a['shd_std']:.2f} | {paper_shd if paper_shd is not None else '-'} | "
                           f"{a['precision']:.2f} | {a['recall']:.2f} | {a['f1']:.2f}") if mode != "random_policy" else "- | - | - | - | -"
            rows.append(f"| {name} | {mode} | {a['seeds']} | {a['sr_mean']:.1f} ± {a['sr_std']:.1f} | {paper_sr} | "
                        f"{graph_cells} | {a['minutes']:.1f} |")
            csv.append(f"{name},{mode},{a['seeds']},{a['sr_mean']:.2f},{a['sr_std']:.2f},{a['shd_mean']:.2f},{a['shd_std']:.2f},"
                       f"{a['precision']:.3f},{a['recall']:.3f},{a['f1']:.3f},{paper_sr},{paper_shd if paper_shd is not None else ''}")
    md = "\n".join(rows)
    results.mkdir(parents=True, exist_ok=True)
    (results / "chemistry.md").write_text(md + "\n")
    (results / "chemistry.csv").write_text("\n".join(csv) + "\n")
    return md


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--modes", nargs="+", default=["discovered", "random_policy", "full", "true"])
    p.add_argument("--tasks", nargs="+", default=None, help="subset, e.g. I-10-collider S-5-chain")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=pathlib.Path, default=ROOT / "runs" / "sweeps" / "chemistry")
    p.add_argument("--results", type=pathlib.Path, default=ROOT / "results")
    p.add_argument("--table-only", action="store_true")
    p.add_argument("--set", dest="overrides", nargs="+", default=[], metavar="KEY=VALUE",
                   help="Hydra overrides for every run, e.g. --set eval.every_episodes=50 eval.episodes=20")
    args = p.parse_args()
    for name, values, allowed in (("--modes", args.modes, GRAPH_MODES), ("--tasks", args.tasks or [], TASK_NAMES)):
        unknown = [v for v in values if v not in allowed]
        if unknown:
            p.error(f"{name}: unknown {unknown}; allowed: {list(allowed)} (Hydra overrides go after --set)")
    tasks = TASKS if args.tasks is None else [t for t in TASKS if f"{t[0]}-{t[1]}-{t[2]}" in args.tasks]
    if not args.table_only:
        jobs = list(itertools.product(args.modes, args.seeds, tasks))
        with ThreadPoolExecutor(args.workers) as pool:
            list(pool.map(lambda j: run_one(j[2], j[0], j[1], args.out, args.overrides), jobs))
    print(table(args.out, args.modes, args.results))


if __name__ == "__main__":
    main()
