"""Motion data: the .beh loaders (against the real mdb set and numpy's own parser), the observation
file loader, and their bad inputs (every malformed file a ValueError naming it, every unreadable
path an OSError naming it, nothing skipped in silence)."""
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from torchmimesis.data import load_beh, load_motion_dir

# The real motion database's own table of contents: folder -> (patterns, min frames, max frames).
MDB_TABLE = {"ashibum": (19, 65, 74), "banzai": (10, 77, 100), "dance": (5, 121, 131),
             "kick": (13, 55, 65), "punch": (10, 93, 105), "squat": (9, 92, 106),
             "throw": (9, 116, 139)}


def _write(path: Path, header: str, rows: list[str]) -> Path:
    path.write_text(header + "".join(r + "\n" for r in rows))
    return path


def _row(values) -> str:
    return "33," + ",".join(f"{v:.6f}" for v in values)


HEADER = "#dof\t20\n#num_of_poses\t{n}\n#sampling_time\t33\n#angle_type\t1\n#label\tkick\n"


@pytest.fixture(scope="module")
def limits():
    from torchmimesis.kinematics import Humanoid
    return Humanoid.default().joint_limits


# ------------------------------------------------------------------ real data
def test_real_counts_and_frames_match_readme(mdb_dir):
    data = load_motion_dir(mdb_dir)
    assert sorted(data) == sorted(MDB_TABLE)
    for label, (n, lo, hi) in MDB_TABLE.items():
        pats = data[label]
        assert len(pats) == n, label
        for x in pats:
            assert x.dtype == torch.float64 and x.ndim == 2 and x.shape[1] == 20
            assert torch.isfinite(x).all()
            # the README counts rows; 10 ashibum files carry one artefact row that their
            # #num_of_poses does not count and load_beh drops, hence lo - 1
            assert lo - 1 <= x.shape[0] <= hi, (label, x.shape[0])


def test_real_frames_inside_joint_limits(mdb_dir, limits):
    lo, hi = limits
    x = torch.cat([p for v in load_motion_dir(mdb_dir).values() for p in v])
    assert x.shape[0] > 6000
    assert (x >= lo).all() and (x <= hi).all()


def test_load_beh_matches_numpy_parser(mdb_dir):
    for f in [mdb_dir / "kick" / "kick0.beh", mdb_dir / "squat" / "squat3.beh"]:
        label, x = load_beh(f)
        ref = np.loadtxt(f, delimiter=",", comments="#")
        n = int(next(l for l in f.read_text().splitlines() if l.startswith("#num_of_poses")).split()[1])
        assert label == f.parent.name
        np.testing.assert_array_equal(x.numpy(), ref[:n, 1:])


def test_artefact_row_of_ashibum_is_dropped(mdb_dir):
    f = mdb_dir / "ashibum" / "ashibum0.beh"
    raw = np.loadtxt(f, delimiter=",", comments="#")[:, 1:]
    _, x = load_beh(f)
    assert x.shape[0] == raw.shape[0] - 1 == 70
    # the dropped row repeats the one before it with column 9 shifted by -2 pi
    np.testing.assert_allclose(raw[-1, 8] + 2 * math.pi, raw[-2, 8], atol=1e-5)
    with pytest.raises(ValueError, match="num_of_poses"):
        load_beh(f, strict=True)


def test_load_motion_dir_is_sorted_and_natural(tmp_path):
    (tmp_path / "k").mkdir()
    for i in [10, 2, 1]:
        _write(tmp_path / "k" / f"kick{i}.beh", HEADER.format(n=2), [_row([i] * 20)] * 2)
    _write(tmp_path / "a.beh", HEADER.format(n=1).replace("kick", "banzai"), [_row([0.5] * 20)])
    data = load_motion_dir(tmp_path)
    assert list(data) == ["banzai", "kick"]  # grouped by #label, labels sorted
    assert [float(x[0, 0]) for x in data["kick"]] == [1.0, 2.0, 10.0]  # kick2 before kick10
    again = load_motion_dir(tmp_path)
    assert all(torch.equal(a, b) for a, b in zip(data["kick"], again["kick"]))


def test_label_falls_back_to_file_name(tmp_path):
    f = _write(tmp_path / "squat12.beh", "", [_row([0.1] * 20)] * 3)
    label, x = load_beh(f)
    assert label == "squat" and x.shape == (3, 20)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("header, match", [
    (HEADER.format(n=3).replace("#dof\t20", "#dof\t19"), r":1: #dof is 19"),
    (HEADER.format(n=3).replace("#angle_type\t1", "#angle_type\t0"), r":4: #angle_type is 0"),
    (HEADER.format(n=3).replace("#num_of_poses\t3", "#num_of_poses\tthree"), r":2: header #num_of_poses"),
    (HEADER.format(n=3).replace("#sampling_time\t33", "#sampling_time\t-5"), r":3: #sampling_time"),
    (HEADER.format(n=3).replace("#label\tkick", "#label"), r":5: #label has no value"),
])
def test_bad_header_names_file_and_line(tmp_path, header, match):
    f = _write(tmp_path / "bad.beh", header, [_row([0.0] * 20)] * 3)
    with pytest.raises(ValueError, match=match) as e:
        load_beh(f)
    assert str(f) in str(e.value)


@pytest.mark.parametrize("n_header, n_rows", [(50, 3), (3, 5), (4, 3)])
def test_wrong_num_of_poses(tmp_path, n_header, n_rows):
    f = _write(tmp_path / "n.beh", HEADER.format(n=n_header), [_row([0.0] * 20)] * n_rows)
    with pytest.raises(ValueError, match=rf"{f}:2: #num_of_poses is {n_header} but the file has {n_rows} rows"):
        load_beh(f)


@pytest.mark.parametrize("bad, match", [
    ("33," + ",".join(["0.1"] * 19), r":7: expected 21 comma-separated values .* got 20"),
    ("33," + ",".join(["0.1"] * 21), r":7: expected 21 comma-separated values .* got 22"),
    ("33," + ",".join(["0.1"] * 19 + ["abc"]), r":7: 'abc' is not a number"),
    ("33," + ",".join(["0.1"] * 19 + ["nan"]), r":7: NaN or inf"),
    ("33," + ",".join(["inf"] + ["0.1"] * 19), r":7: NaN or inf"),
])
def test_bad_row_names_file_and_line(tmp_path, bad, match):
    f = _write(tmp_path / "r.beh", HEADER.format(n=3), [_row([0.0] * 20), bad, _row([0.0] * 20)])
    with pytest.raises(ValueError, match=match) as e:
        load_beh(f)
    assert str(f) in str(e.value)


def test_other_bad_files(tmp_path):
    f = _write(tmp_path / "empty.beh", HEADER.format(n=1), [])
    with pytest.raises(ValueError, match="no data rows"):
        load_beh(f)
    f = _write(tmp_path / "late.beh", HEADER.format(n=1), [_row([0.0] * 20), "#label\tpunch"])
    with pytest.raises(ValueError, match=":7: header line"):
        load_beh(f)
    with pytest.raises(FileNotFoundError, match="path"):
        load_beh(tmp_path / "missing.beh")
    with pytest.raises(FileNotFoundError, match="directory"):
        load_motion_dir(tmp_path / "nowhere")
    (tmp_path / "void").mkdir()
    with pytest.raises(ValueError, match="no \\*.beh files"):
        load_motion_dir(tmp_path / "void")
    with pytest.raises(ValueError, match="dof"):
        load_beh(f, dof=0)


def test_dof_other_than_20(tmp_path):
    f = _write(tmp_path / "d.beh", "#dof\t3\n#num_of_poses\t2\n", ["33,1,2,3", "33,4,5,6"])
    _, x = load_beh(f, dof=3)
    assert x.tolist() == [[1, 2, 3], [4, 5, 6]]
    with pytest.raises(ValueError, match="#dof is 3, expected 20"):
        load_beh(f)


def test_bom_crlf_and_binary(tmp_path):
    f = tmp_path / "w.beh"
    f.write_bytes(b"\xef\xbb\xbf" + (HEADER.format(n=2) + _row([0.2] * 20) + "\n" + _row([0.3] * 20) + "\n")
                  .replace("\n", "\r\n").encode())
    label, x = load_beh(f)
    assert label == "kick" and x.shape == (2, 20)
    g = tmp_path / "b.beh"
    g.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="not UTF-8"):
        load_beh(g)


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.float16, torch.bfloat16, torch.complex64, "float64"])
def test_load_beh_refuses_other_dtypes(tmp_path, dtype):
    """An integer dtype would truncate the angles, float16 round them: refused, not cast."""
    f = _write(tmp_path / "k.beh", HEADER.format(n=2), [_row([0.25] * 20)] * 2)
    with pytest.raises(TypeError, match="dtype"):
        load_beh(f, dtype=dtype)
    with pytest.raises(TypeError, match="dtype"):
        load_motion_dir(tmp_path, dtype=dtype)


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"dof": True}, TypeError, "dof"), ({"dof": 20.0}, TypeError, "dof"), ({"dof": -1}, ValueError, "dof"),
    ({"strict": "yes"}, TypeError, "strict"),
])
def test_load_beh_bad_options(tmp_path, kwargs, exc, match):
    f = _write(tmp_path / "k.beh", HEADER.format(n=2), [_row([0.25] * 20)] * 2)
    with pytest.raises(exc, match=match):
        load_beh(f, **kwargs)


def test_load_beh_float32(tmp_path):
    f = _write(tmp_path / "k.beh", HEADER.format(n=2), [_row([0.25] * 20)] * 2)
    _, x = load_beh(f, dtype=torch.float32)
    assert x.dtype == torch.float32 and float(x[0, 0]) == 0.25


def test_paths_that_are_not_beh_files(tmp_path):
    (tmp_path / "d.beh").mkdir()
    with pytest.raises(IsADirectoryError) as e:
        load_beh(tmp_path / "d.beh")
    assert e.value.filename == str(tmp_path / "d.beh")
    f = _write(tmp_path / "k.beh", HEADER.format(n=1), [_row([0.0] * 20)])
    with pytest.raises(NotADirectoryError) as e:
        load_motion_dir(f)
    assert e.value.filename == str(f)


def _motion_folder(root):
    for sub, label in (("a", "kick"), ("b", "punch")):
        (root / sub).mkdir(parents=True)
        _write(root / sub / f"{label}1.beh", HEADER.format(n=1).replace("kick", label), [_row([0.1] * 20)])
    return root


def _deny(monkeypatch, denied):
    """os.scandir (what os.walk lists folders with) refuses the folder ``denied``."""
    real = os.scandir

    def scandir(path="."):
        if os.path.realpath(path) == os.path.realpath(denied):
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)


def test_unreadable_subfolder_raises_naming_it(tmp_path, monkeypatch):
    root = _motion_folder(tmp_path / "mdb")
    _deny(monkeypatch, root / "b")
    with pytest.raises(PermissionError, match="cannot read this folder") as e:
        load_motion_dir(root)
    assert e.value.filename == str(root / "b")
    assert "unreadable='skip'" in str(e.value)


def test_unreadable_subfolder_skipped_with_a_warning(tmp_path, monkeypatch):
    root = _motion_folder(tmp_path / "mdb")
    _deny(monkeypatch, root / "b")
    with pytest.warns(UserWarning, match="skipped the folder .*b"):
        data = load_motion_dir(root, unreadable="skip")
    assert list(data) == ["kick"]


def test_unreadable_beh_file(tmp_path, monkeypatch):
    root = _motion_folder(tmp_path / "mdb")
    bad = root / "b" / "punch1.beh"
    real = Path.read_text

    def read_text(self, *a, **k):
        if self == bad:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "read_text", read_text)
    with pytest.raises(PermissionError) as e:
        load_motion_dir(root)
    assert e.value.filename == str(bad)
    with pytest.warns(UserWarning, match="skipped the file .*punch1.beh"):
        assert list(load_motion_dir(root, unreadable="skip")) == ["kick"]


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root reads unreadable folders")
def test_unreadable_subfolder_for_real(tmp_path):
    root = _motion_folder(tmp_path / "mdb")
    (root / "b").chmod(0)
    try:
        with pytest.raises(PermissionError) as e:
            load_motion_dir(root)
        assert e.value.filename == str(root / "b")
    finally:
        (root / "b").chmod(0o755)


def test_a_malformed_file_raises_even_when_skipping_unreadable(tmp_path):
    root = _motion_folder(tmp_path / "mdb")
    (root / "b" / "punch2.beh").write_text("#dof 20\n33,1,2\n")
    with pytest.raises(ValueError, match="punch2.beh:2"):
        load_motion_dir(root, unreadable="skip")


@pytest.mark.parametrize("kwargs, exc, match", [({"unreadable": "ignore"}, ValueError, "unreadable"),
                                                ({"pattern": ""}, TypeError, "pattern"),
                                                ({"pattern": 3}, TypeError, "pattern")])
def test_load_motion_dir_bad_options(tmp_path, kwargs, exc, match):
    root = _motion_folder(tmp_path / "mdb")
    with pytest.raises(exc, match=match):
        load_motion_dir(root, **kwargs)


def test_links_to_folders_are_followed_once(tmp_path):
    root = _motion_folder(tmp_path / "mdb")
    os.symlink(root, root / "a" / "loop")  # a cycle
    os.symlink(root / "b", tmp_path / "mdb" / "c")
    data = load_motion_dir(root)
    assert {k: len(v) for k, v in data.items()} == {"kick": 1, "punch": 1}


# ------------------------------------------------------------------ observation files

UV = np.linspace(0.0, 600.0, 3 * 16 * 2).reshape(3, 16, 2)
VIS = np.ones((3, 16), bool)
VIS[1, 4] = False


def _save(path, **arrays):
    """Write ``arrays`` in the format of ``path``'s suffix."""
    if path.suffix == ".npz":
        np.savez(path, **arrays)
    elif path.suffix == ".pt":
        torch.save({k: torch.as_tensor(v) for k, v in arrays.items()}, path)
    else:
        from safetensors.torch import save_file
        save_file({k: torch.as_tensor(v).contiguous() for k, v in arrays.items()}, str(path))
    return path


@pytest.mark.parametrize("suffix", [".npz", ".pt", ".safetensors"])
def test_load_observation_formats(tmp_path, suffix):
    from torchmimesis.data import load_observation

    uv = UV.copy()
    uv[1, 4] = np.nan  # hidden, so its coordinates do not matter
    uv_, vis = load_observation(_save(tmp_path / f"o{suffix}", uv=uv, visible=VIS), n_markers=16)
    assert uv_.dtype == torch.float64 and vis.dtype == torch.bool
    np.testing.assert_array_equal(vis.numpy(), VIS)
    np.testing.assert_allclose(uv_.numpy()[VIS], uv[VIS], rtol=1e-6 if suffix != ".npz" else 0)
    _, vis = load_observation(_save(tmp_path / f"n{suffix}", uv=uv))
    np.testing.assert_array_equal(vis.numpy(), np.isfinite(uv).all(-1))  # default: the finite markers


@pytest.mark.parametrize("visible", [VIS.astype(np.uint8), VIS.astype(np.float32), VIS.astype(np.int64)])
def test_load_observation_numeric_visible(tmp_path, visible):
    from torchmimesis.data import load_observation

    _, vis = load_observation(_save(tmp_path / "o.npz", uv=UV, visible=visible))
    np.testing.assert_array_equal(vis.numpy(), VIS)


def _bad_observations(d):
    """name -> (file, words of the ValueError), one per class of malformed observation file."""
    import pickle

    out = {}
    out["no uv npz"] = (_save(d / "nouv.npz", visible=VIS, extra=UV), ["no 'uv'", "found ['extra', 'visible']"])
    out["no uv pt"] = (_save(d / "nouv.pt", visible=VIS), ["no 'uv'", "found ['visible']"])
    out["no uv st"] = (_save(d / "nouv.safetensors", visible=VIS), ["no 'uv'"])
    np.save(d / "a.npy", UV)
    os.replace(d / "a.npy", d / "renamed.npz")
    out["npy as npz"] = (d / "renamed.npz", ["single NumPy array", ".npy"])
    (d / "text.npz").write_text("uv = 1\n")
    out["text as npz"] = (d / "text.npz", ["not a NumPy .npz archive"])
    (d / "text.pt").write_text("hello world\n")
    out["text as pt"] = (d / "text.pt", ["not a readable torch .pt file"])
    (d / "empty.pt").write_bytes(b"")
    out["empty pt"] = (d / "empty.pt", ["not a readable torch .pt file"])
    with open(d / "pickled.pt", "wb") as fh:
        pickle.dump({"uv": UV}, fh)
    out["pickled pt"] = (d / "pickled.pt", ["refused", "could run code"])
    torch.save([torch.zeros(3, 16, 2)], d / "list.pt")
    out["list pt"] = (d / "list.pt", ["holds a list", "expected a dict"])
    good = _save(d / "good.safetensors", uv=UV)
    (d / "trunc.safetensors").write_bytes(good.read_bytes()[:40])
    out["truncated st"] = (d / "trunc.safetensors", ["not a readable safetensors file"])
    zipped = _save(d / "good.npz", uv=UV)
    (d / "trunc.npz").write_bytes(zipped.read_bytes()[:100])
    out["truncated npz"] = (d / "trunc.npz", ["not a readable"])
    np.savez(d / "objects.npz", uv=np.array([{"a": 1}], dtype=object))
    out["object array"] = (d / "objects.npz", ["'uv'", "Python objects"])
    out["complex"] = (_save(d / "complex.npz", uv=UV + 1j), ["'uv' must be real"])
    out["strings"] = (_save(d / "str.npz", uv=np.array(["a", "b"])), ["'uv' must be an array of real numbers"])
    out["bool uv"] = (_save(d / "bool.npz", uv=UV > 0), ["'uv' must be pixel coordinates"])
    out["uv 2-D"] = (_save(d / "flat.npz", uv=UV[:, :, 0]), ["'uv' must have shape [T, K, 2]"])
    out["uv 3 coords"] = (_save(d / "xyz.npz", uv=np.zeros((3, 16, 3))), ["'uv' must have shape [T, K, 2]"])
    out["no frame"] = (_save(d / "t0.npz", uv=np.zeros((0, 16, 2))), ["at least one frame"])
    out["markers"] = (_save(d / "k5.npz", uv=UV[:, :5]), ["5 markers, expected 16"])
    out["visible shape"] = (_save(d / "vshape.npz", uv=UV, visible=VIS[:, :3]), ["'visible' must have shape [T, K] = [3, 16]"])
    out["visible values"] = (_save(d / "v2.npz", uv=UV, visible=VIS * 2.5), ["'visible' must be bool"])
    uv = UV.copy()
    uv[2, 7] = np.inf
    out["inf where visible"] = (_save(d / "inf.npz", uv=uv, visible=VIS), ["NaN or infinite where 'visible'",
                                                                         "frame 2 marker 7"])
    (d / "obs.txt").write_text("x")
    out["suffix"] = (d / "obs.txt", ["unknown observation file type '.txt'"])
    return out


BAD_OBSERVATIONS = ["no uv npz", "no uv pt", "no uv st", "npy as npz", "text as npz", "text as pt", "empty pt",
                    "pickled pt", "list pt", "truncated st", "truncated npz", "object array", "complex", "strings",
                    "bool uv", "uv 2-D", "uv 3 coords", "no frame", "markers", "visible shape", "visible values",
                    "inf where visible", "suffix"]


@pytest.mark.parametrize("case", BAD_OBSERVATIONS)
def test_load_observation_malformed(tmp_path, case):
    from torchmimesis.data import load_observation

    files = _bad_observations(tmp_path)
    assert sorted(files) == sorted(BAD_OBSERVATIONS)
    path, words = files[case]
    with pytest.raises(ValueError) as e:
        load_observation(path, n_markers=16)
    msg = str(e.value)
    assert msg.startswith(str(path)), msg
    assert "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)


def test_load_observation_paths(tmp_path):
    from torchmimesis.data import load_observation

    with pytest.raises(FileNotFoundError) as e:
        load_observation(tmp_path / "none.npz")
    assert e.value.filename == str(tmp_path / "none.npz")
    (tmp_path / "d.npz").mkdir()
    with pytest.raises(IsADirectoryError) as e:
        load_observation(tmp_path / "d.npz")
    assert e.value.filename == str(tmp_path / "d.npz")
    with pytest.raises(ValueError, match="n_markers"):
        load_observation(_save(tmp_path / "o.npz", uv=UV), n_markers=0)


@pytest.mark.parametrize("call", ["load_beh", "load_motion_dir", "load_observation"])
@pytest.mark.parametrize("bad", [3, None, b"mdb", ["mdb"]])
def test_path_of_the_wrong_kind(call, bad):
    import torchmimesis.data as data

    with pytest.raises(TypeError, match="path|directory"):
        getattr(data, call)(bad)


@pytest.mark.parametrize("device", ["bogus", "", "cuda:x"])
def test_unknown_device(tmp_path, device):
    f = _write(tmp_path / "k.beh", HEADER.format(n=1), [_row([0.0] * 20)])
    with pytest.raises(ValueError, match="device"):
        load_beh(f, device=device)
    with pytest.raises(ValueError, match="device"):
        load_motion_dir(tmp_path, device=device)
