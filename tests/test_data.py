"""Motion data: the .beh loaders (against the real mdb set and numpy's own parser) and their bad
inputs."""
import math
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


# ------------------------------------------------------------------ synthetic motions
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
