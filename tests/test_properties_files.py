"""Property-based tests (hypothesis) of the loaders and the command line on arbitrary bytes,
text and JSON: every reader returns a valid result or raises ValueError (or TypeError) naming
the file, never another exception; the CLI answers any input file with one line and status 2,
leaving nothing behind. Derandomized and bounded (conftest.py).
"""
from __future__ import annotations

import string

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from torchmimesis import Camera, Humanoid, ProtoSymbols, load_beh

from catalogue import random_symbols

F64 = torch.float64
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


# ------------------------------------------------------------------------------ loaders

@settings(max_examples=60, **SETTINGS)
@given(blob=st.binary(max_size=600), keep=st.integers(0, 4000))
def test_symbols_load_any_bytes(tmp_path_factory, blob, keep):
    """ProtoSymbols.load on random bytes, or on a prefix of a good file followed by random bytes,
    raises ValueError naming the file (or loads, for an untouched good file)."""
    d = tmp_path_factory.mktemp("load")
    good = _good_blob()
    data = good[:keep] + blob
    p = d / "f.safetensors"
    p.write_bytes(data)
    if data == good:
        ProtoSymbols.load(p)
        return
    with pytest.raises(ValueError, match="f.safetensors"):
        ProtoSymbols.load(p)


_GOOD: list = []


def _good_blob():
    if not _GOOD:
        s = random_symbols(np.random.default_rng(0), 2, 2, 1, 2)
        import tempfile
        from pathlib import Path
        with tempfile.TemporaryDirectory() as d:
            _GOOD.append(s.save(Path(d) / "g.safetensors").read_bytes())
    return _GOOD[0]


beh_text = st.lists(st.one_of(
    st.sampled_from(["#dof 20", "#num_of_poses 2", "#num_of_poses x", "#angle_type 1", "#angle_type 0",
                     "#sampling_time 33", "#label kick", "#label", "#type_tag", "", "nan", "1e999"]),
    st.lists(st.sampled_from(["33", "0.1", "-1", "x", "nan", "inf", "", "1e308"]), min_size=1, max_size=23)
    .map(",".join),
    st.text(string.printable, max_size=40)), max_size=8).map("\n".join)


@settings(max_examples=80, **SETTINGS)
@given(text=beh_text)
def test_load_beh_any_text(tmp_path_factory, text):
    """load_beh on any text returns finite angles with one row per frame and 20 columns, or
    raises ValueError naming the file."""
    p = tmp_path_factory.mktemp("beh") / "m1.beh"
    p.write_text(text)
    try:
        label, theta = load_beh(p)
    except ValueError as e:
        assert "m1.beh" in str(e), e
        return
    assert theta.dim() == 2 and theta.shape[1] == 20 and theta.shape[0] >= 1
    assert torch.isfinite(theta).all() and isinstance(label, str) and label


@settings(max_examples=40, **SETTINGS)
@given(blob=st.binary(max_size=300))
def test_load_beh_any_bytes(tmp_path_factory, blob):
    p = tmp_path_factory.mktemp("behb") / "b.beh"
    p.write_bytes(blob)
    try:
        load_beh(p)
    except ValueError as e:
        assert "b.beh" in str(e), e


@settings(max_examples=40, **SETTINGS)
@given(blob=st.binary(max_size=300), suffix=st.sampled_from([".npz", ".pt", ".safetensors", ".npy"]))
def test_load_observation_any_bytes(tmp_path_factory, blob, suffix):
    """The recognize command's observation reader refuses any bytes with a ValueError naming the file."""
    from torchmimesis.data import load_observation

    p = tmp_path_factory.mktemp("obs") / f"o{suffix}"
    p.write_bytes(blob)
    with pytest.raises(ValueError, match=f"o{suffix}"):
        load_observation(str(p))


@settings(max_examples=40, **SETTINGS)
@given(text=st.text(max_size=200))
def test_humanoid_any_urdf_text(text):
    """Humanoid on arbitrary text builds a body or raises ValueError/TypeError, never another exception."""
    try:
        Humanoid(text, ["waist"], [])
    except (ValueError, TypeError) as e:
        assert str(e)


# ------------------------------------------------------------------------------ the command line

@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    s = random_symbols(np.random.default_rng(5), 2, 2, 1, 20)
    s.save(d / "s.safetensors")
    return d


def _cli_run(argv, cwd, capsys):
    import os

    from torchmimesis.cli import main

    old = os.getcwd()
    os.chdir(cwd)
    try:
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
    finally:
        os.chdir(old)
    return rc, capsys.readouterr()


@settings(max_examples=40, **SETTINGS)
@given(blob=st.binary(max_size=400), suffix=st.sampled_from([".npz", ".pt", ".safetensors", ".npy", ".txt", ""]),
       command=st.sampled_from(["recognize", "export"]))
def test_cli_any_input_file_is_one_line(cli_dir, capsys, blob, suffix, command):
    """Any bytes as the observation (recognize) or the symbols (export): exit 2, one line on
    stderr naming the file, no traceback, nothing left in the folder."""
    import shutil
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory(dir=cli_dir) as d:
        d = Path(d)
        shutil.copy(cli_dir / "s.safetensors", d / "s.safetensors")
        name = f"in{suffix}"
        (d / name).write_bytes(blob)
        before = sorted(p.name for p in d.iterdir())
        argv = (["recognize", "--json", "s.safetensors", name, "--out", "r.npz"] if command == "recognize"
                else ["export", "--json", name, "x.json"])
        rc, cap = _cli_run(argv, d, capsys)
        lines = [ln for ln in cap.err.splitlines() if ln.strip()]
        assert "Traceback" not in cap.err
        assert rc == 2, (rc, cap.err)
        assert len(lines) == 1 and name in lines[0], cap.err
        assert sorted(p.name for p in d.iterdir()) == before


# ------------------------------------------------------------------------------ more loaders

json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-10 ** 6, 10 ** 6),
                                     st.floats(allow_nan=False), st.text(max_size=5)),
                           lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                   st.dictionaries(st.text(max_size=5), inner, max_size=3)),
                           max_leaves=8)
camera_docs = st.fixed_dictionaries({}, optional={k: json_values for k in
                                                  ("focal", "pixel_size", "center", "kappa", "image_size", "x")})


@settings(max_examples=60, **SETTINGS)
@given(doc=st.one_of(camera_docs, json_values))
def test_load_camera_any_json(tmp_path_factory, doc):
    """The camera file reader on any JSON value builds a camera or raises ValueError naming the file."""
    import json

    from torchmimesis.cli.recognize import load_camera

    p = tmp_path_factory.mktemp("cam") / "cam.json"
    p.write_text(json.dumps(doc))
    try:
        cam = load_camera(str(p))
    except ValueError as e:
        assert "cam.json" in str(e), e
        return
    assert isinstance(cam, Camera) and float(cam.focal) > 0


@settings(max_examples=40, **SETTINGS)
@given(blob=st.binary(max_size=400))
def test_from_urdf_any_bytes(tmp_path_factory, blob):
    """Humanoid.from_urdf on any bytes raises ValueError/TypeError (or builds a body), never another exception."""
    p = tmp_path_factory.mktemp("urdf") / "r.urdf"
    p.write_bytes(blob)
    try:
        Humanoid.from_urdf(p, ["waist"])
    except (ValueError, TypeError) as e:
        assert str(e)


_SPACE_SYMBOLS = random_symbols(np.random.default_rng(3), 3, 3, 2, 2)


@settings(max_examples=40, **SETTINGS)
@given(blob=st.binary(max_size=400))
def test_space_load_any_bytes(tmp_path_factory, blob):
    """SymbolSpace.load on any bytes raises ValueError naming the file."""
    from torchmimesis import SymbolSpace

    p = tmp_path_factory.mktemp("sp") / "m.safetensors"
    p.write_bytes(blob)
    with pytest.raises(ValueError, match="m.safetensors"):
        SymbolSpace.load(p, _SPACE_SYMBOLS)


@settings(max_examples=40, **SETTINGS)
@given(doc=json_values)
def test_export_sidecar_any_json(tmp_path_factory, doc):
    """export.read_sidecar on any JSON sidecar raises ValueError naming the sidecar or the file."""
    import json

    from torchmimesis import export

    d = tmp_path_factory.mktemp("side")
    (d / "m.pt").write_bytes(b"model")
    (d / "m.pt.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"m\.pt"):
        export.read_sidecar(d / "m.pt")
