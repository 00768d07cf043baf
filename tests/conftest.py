"""Shared fixtures: dtype/device parametrization and the real motion data (skipped when absent)."""
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
MDB_DIR = REPO.parent / "shared" / "data" / "mdb"


def _devices():
    devs = ["cpu"]
    if torch.cuda.is_available():
        devs.append("cuda")
    return devs


@pytest.fixture(params=_devices())
def device(request):
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request):
    return request.param


@pytest.fixture
def mdb_dir():
    """The real 20-DOF motion folder `../shared/data/mdb`; the test is skipped when it is absent."""
    if not MDB_DIR.is_dir():
        pytest.skip(f"real motion data not found at {MDB_DIR}")
    return MDB_DIR
