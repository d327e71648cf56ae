import pathlib
import sys

import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def onehot(codes: torch.Tensor, k: int) -> torch.Tensor:
    return torch.nn.functional.one_hot(codes, k).float().flatten(-2) if codes.ndim > 1 else torch.nn.functional.one_hot(codes, k).float()
