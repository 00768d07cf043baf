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
    """The real 20-DOF motion set (mdb), looked for beside the repository; the test is skipped when it is absent."""
    if not MDB_DIR.is_dir():
        pytest.skip(f"real motion data not found at {MDB_DIR}")
    return MDB_DIR


# "package" scope: every test module sits in this one folder, so each of these is built once per run
@pytest.fixture(scope="package")
def camera():
    """The bundled camera, float64."""
    from torchmimesis.camera import Camera

    return Camera.default()


@pytest.fixture(scope="package")
def small_setup():
    """Small proto-symbols (three synthetic motions, 6 states, 2 mixtures) trained once, with the
    held-out patterns, the bundled humanoid and camera, and a default recognizer."""
    from torchmimesis.camera import Camera
    from torchmimesis.synthetic import synthetic_motions
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.mimesis import Mimesis
    from torchmimesis.training import split_dataset, train_symbols

    ds = synthetic_motions(seed=1, n_patterns=6, motions=["raise_arms", "squat", "punch"])
    train, test = split_dataset(ds, 2.0 / 3.0, seed=0)
    syms = train_symbols(train, n_states=6, n_mix=2, n_iter=10, seed=0, progress=False)
    h = Humanoid.default()
    cam = Camera.default()
    mim = Mimesis(syms, h, cam, noise_px=1.0)
    return {"symbols": syms, "humanoid": h, "camera": cam, "mim": mim, "test": test, "train": train}


# The wheel of this checkout, built and installed once per run (pip builds it in a few seconds of
# a subprocess each time): test_packaging reads the archive, it and test_kinematics run the
# installed copy in a fresh interpreter.
_NOT_BUILT = {".git", ".venv", "build", "dist", "out", "__pycache__", ".pytest_cache", ".hypothesis"}


@pytest.fixture(scope="session")
def wheel(tmp_path_factory):
    """The wheel built offline (no build isolation, no index) from a copy of the checkout, so that
    setuptools' build/ and *.egg-info never land in the checkout itself."""
    import shutil
    import subprocess
    import sys

    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=lambda d, names: [n for n in names if n in _NOT_BUILT or n.endswith(".egg-info")])
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                          "-w", str(root / "dist"), str(src)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    wheels = list((root / "dist").glob("torchmimesis-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.fixture(scope="session")
def installed_wheel(wheel, tmp_path_factory):
    """The folder the wheel is installed in (``pip install --target``): the ``PYTHONPATH`` of a
    process that must run the installed copy, not the source tree."""
    import subprocess
    import sys

    site = tmp_path_factory.mktemp("site")
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--target", str(site),
                          str(wheel)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return site


# Property-based tests: the same examples on every run (derandomized: a fixed seed per test), no
# per-example deadline (a shared CI machine is slow at times), no example database on disk.
# HYPOTHESIS_PROFILE=dev draws fresh random examples instead.
from hypothesis import settings as _hyp_settings  # noqa: E402

_hyp_settings.register_profile("ci", derandomize=True, deadline=None, database=None, print_blob=True)
_hyp_settings.register_profile("dev", deadline=None)
_hyp_settings.load_profile(__import__("os").environ.get("HYPOTHESIS_PROFILE", "ci"))
