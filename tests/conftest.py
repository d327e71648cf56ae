import os
import pathlib
import sys

if os.environ.get("PYTEST_XDIST_WORKER"):
    # Several test processes share the cores: one thread each (and in the runs they start), else
    # torch's worker threads spin against each other's and every process slows down several-fold.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")

import pytest
import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)



# The two files whose tests run whole recipes in subprocesses take about half of the default
# suite's time between them; collected first, each goes to its own xdist worker at the start
# (``--dist loadfile`` hands out files in collection order) instead of trailing at the end.
_LONG_FILES = ("test_results_runner.py", "test_checkpoint.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
