"""The wheel: it ships the bundled symbols from models/ (as torchmimesis/models/), the URDF and the
CLI package, and an installed copy finds the bundled file from any directory."""
import hashlib
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BUNDLED = "synthetic_symbols.safetensors"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# the fixtures `wheel` and `installed_wheel` (tests/conftest.py): built and installed once per run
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
def test_installed_wheel_finds_the_bundled_symbols_anywhere(installed_wheel, tmp_path):
    site = installed_wheel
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
