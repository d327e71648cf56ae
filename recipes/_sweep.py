"""What the sweep scripts share: one ``recipes/grader.py`` run per process, resumable."""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def aggregate(folder: pathlib.Path) -> dict | None:
    """Mean / population std over the ``seed*/summary.json`` in ``folder`` (``None`` if there are none):
    success rate in %, SHD, mean precision / recall / F1, minutes per run and the number of seeds."""
    sums = [json.loads(p.read_text()) for p in sorted(folder.glob("seed*/summary.json"))]
    if not sums:
        return None
    sr = np.array([s["success_rate"] for s in sums]) * 100
    shd = np.array([s["shd"] for s in sums], dtype=float)
    out = {"seeds": len(sums), "sr_mean": sr.mean(), "sr_std": sr.std(), "shd_mean": shd.mean(), "shd_std": shd.std(),
           "minutes": np.mean([s["wall_time_s"] for s in sums]) / 60}
    out.update({k: float(np.mean([s[k] for s in sums])) for k in ("precision", "recall", "f1")})
    return out


def run_grader(run_dir: pathlib.Path, overrides: list[str], label: str) -> pathlib.Path:
    """Runs the recipe with ``overrides`` into ``run_dir`` unless its ``summary.json`` exists.

    One thread per process (``OMP_NUM_THREADS=1``) so that parallel runs share the cores; a failed
    run leaves the tail of its output in ``run_dir/error.log``.
    """
    if (run_dir / "summary.json").exists():
        return run_dir
    cmd = [sys.executable, str(ROOT / "recipes" / "grader.py"), *overrides, "progress_bar=false", "logger.wandb=false",
           f"hydra.run.dir={run_dir}"]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    t = time.time()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    status = "ok" if res.returncode == 0 else f"FAILED ({res.returncode})"
    print(f"[{time.strftime('%H:%M:%S')}] {label}: {status} in {time.time() - t:.0f}s", flush=True)
    if res.returncode != 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "error.log").write_text(res.stdout[-5000:] + res.stderr[-5000:])
    return run_dir
