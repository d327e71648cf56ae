"""What the sweep scripts share: one ``recipes/grader.py`` run per process, resumable."""
from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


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
