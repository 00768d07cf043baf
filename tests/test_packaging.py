"""The wheel: it ships the bundled symbols from models/ (as torchmimesis/models/), the URDF and the
CLI package, and an installed copy finds the bundled file from any directory."""
import hashlib
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BUNDLED = "synthetic_symbols.safetensors"
SKIP = {".git", ".venv", "build", "dist", "out", "__pycache__", ".pytest_cache", ".hypothesis"}


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """A wheel built offline from a copy of the checkout (the checkout itself is left untouched)."""
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=lambda d, names: [n for n in names if n in SKIP or n.endswith(".egg-info")])
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                          "-w", str(root / "dist"), str(src)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    wheels = list((root / "dist").glob("torchmimesis-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.mark.slow
def test_wheel_ships_the_bundled_symbols(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        assert f"torchmimesis/models/{BUNDLED}" in names
        assert _sha256(z.read(f"torchmimesis/models/{BUNDLED}")) == _sha256((REPO / "models" / BUNDLED).read_bytes())
        assert "torchmimesis/models/README.md" in names
        assert "torchmimesis/assets/humanoid.urdf" in names
        for module in ("__init__", "__main__", "common", "simulate", "train", "recognize", "render", "export"):
            assert f"torchmimesis/cli/{module}.py" in names
        assert not [n for n in names if n.endswith(".safetensors") and not n.startswith("torchmimesis/models/")]
        entry = next(n for n in names if n.endswith("entry_points.txt"))
        assert "torchmimesis = torchmimesis.cli:main" in z.read(entry).decode()


@pytest.mark.slow
def test_installed_wheel_finds_the_bundled_symbols_anywhere(wheel, tmp_path):
    site = tmp_path / "site"
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--target", str(site),
                          str(wheel)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = ("import torchmimesis.simulate as s; p = s.bundled_symbols_path(); "
            "print(s.__file__); print(p); print(p.is_file())")
    env = dict(os.environ, PYTHONPATH=str(site))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=elsewhere, env=env,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    module, path, found = run.stdout.split()
    assert Path(module).is_relative_to(site) and Path(path) == site / "torchmimesis" / "models" / BUNDLED
    assert found == "True"
