"""Motion data: the .beh loaders (against the real mdb set and numpy's own parser), their bad
inputs, and the synthetic motion set (reproducibility, shape, limits, the real data's convention,
and that no single joint's mean separates the motions)."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchmimesis.data import (DEFAULT_PATTERN_COUNTS, MOTIONS, load_beh, load_motion_dir,
                               synthetic_motions)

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
def syn():
    return synthetic_motions(seed=0)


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
def test_synthetic_classes_counts_and_frames(syn):
    assert tuple(syn) == MOTIONS and len(MOTIONS) == 9
    counts = {k: len(v) for k, v in syn.items()}
    assert counts == DEFAULT_PATTERN_COUNTS
    assert all(13 <= c <= 28 for c in counts.values()) and len(set(counts.values())) > 4
    lengths = torch.tensor([x.shape[0] for v in syn.values() for x in v], dtype=torch.float64)
    assert lengths.min() >= 54 and lengths.max() <= 69  # about 2 s at 30 Hz
    assert 58 <= float(lengths.mean()) <= 64
    for v in syn.values():
        for x in v:
            assert x.dtype == torch.float64 and x.shape[1] == 20 and torch.isfinite(x).all()


def test_synthetic_reproducible_and_seeded(syn):
    again = synthetic_motions(seed=0)
    assert all(torch.equal(a, b) for k in MOTIONS for a, b in zip(syn[k], again[k]))
    other = synthetic_motions(seed=1, n_patterns=3)
    assert all(not torch.equal(a[:10], b[:10]) for k in MOTIONS for a, b in zip(syn[k], other[k]))


def test_synthetic_inside_joint_limits(syn, limits):
    lo, hi = limits
    x = torch.cat([p for v in syn.values() for p in v])
    assert (x >= lo).all() and (x <= hi).all()


def test_synthetic_patterns_move_and_vary(syn):
    for k, v in syn.items():
        ranges = torch.stack([x.amax(0) - x.amin(0) for x in v])  # [P, 20]
        assert (ranges.amax(1) > 0.5).all(), k  # every pattern moves some joint by > 0.5 rad
        means = torch.stack([x.mean(0) for x in v])
        assert float(means.std(0).mean()) > 0.05, k  # patterns of a motion differ


def test_synthetic_uses_the_real_data_convention(syn, mdb_dir):
    """Per-column means of each synthetic motion correlate with its real counterpart."""
    real = load_motion_dir(mdb_dir)
    pairs = {"walk": "ashibum", "raise_arms": "banzai", "dance": "dance", "kick": "kick",
             "punch": "punch", "squat": "squat", "throw": "throw"}
    for s, r in pairs.items():
        a, b = torch.cat(syn[s]).mean(0), torch.cat(real[r]).mean(0)
        corr = float(torch.corrcoef(torch.stack([a, b]))[0, 1])
        assert corr > 0.6, (s, r, corr)
    # the squat drops through hip flexion (cols 3, 13 negative) and knees (4, 14 positive)
    for x in syn["squat"]:
        deepest = x[x[:, 2].argmin()]
        assert deepest[2] < -0.6 and deepest[12] < -0.6 and deepest[3] > 0.6 and deepest[13] > 0.6


def _nearest_mean_accuracy(feats, labels, test, cols):
    classes = sorted(set(labels.tolist()))
    means = torch.stack([feats[(labels == c) & ~test][:, cols].mean(0) for c in classes])
    d = ((feats[test][:, cols][:, None, :] - means[None]) ** 2).sum(-1)
    pred = torch.tensor(classes)[d.argmin(1)]
    return float((pred == labels[test]).double().mean())


def test_no_single_joint_mean_separates_the_classes(syn):
    feats = torch.stack([x.mean(0) for k in MOTIONS for x in syn[k]])
    labels = torch.tensor([i for i, k in enumerate(MOTIONS) for _ in syn[k]])
    gen = torch.Generator().manual_seed(0)
    single, full = torch.zeros(20), 0.0
    n_splits = 10
    for _ in range(n_splits):
        test = torch.zeros(len(labels), dtype=torch.bool)
        for c in range(len(MOTIONS)):
            idx = (labels == c).nonzero().flatten()
            test[idx[torch.randperm(len(idx), generator=gen)[: round(0.3 * len(idx))]]] = True
        full += _nearest_mean_accuracy(feats, labels, test, list(range(20))) / n_splits
        for j in range(20):
            single[j] += _nearest_mean_accuracy(feats, labels, test, [j]) / n_splits
    chance = 1 / len(MOTIONS)
    assert float(single.max()) < 0.5, single  # measured 0.35 (column 14, left knee)
    assert full > 3 * chance  # the mean posture does carry class information (measured 0.81)


def test_style_cycle_is_balanced_and_covers_combinations():
    """Discrete styles cycle with the pattern index: equal shares, every option within the first
    n patterns, and a second choice with shift=1 runs through every combination."""
    from torchmimesis.data import _Rng

    r = _Rng(0)
    first, second = [], []
    for i in range(18):
        r.i = i
        first.append(r.cycle("abc"))
        second.append(r.cycle("xyz", shift=1))
    assert set(first[:3]) == set("abc") and set(second[:3]) == set("xyz")
    assert all(first.count(o) == 6 for o in "abc") and all(second.count(o) == 6 for o in "xyz")
    assert len(set(zip(first[:9], second[:9]))) == 9


def test_one_sided_motions_use_both_sides_in_turn(syn):
    """Kicks alternate the kicking leg (the hip that flexes most: columns 3 and 13, negative =
    thigh forward), so a two-thirds training split has patterns of both sides."""
    right = [float(x[:, 2].min()) < float(x[:, 12].min()) for x in syn["kick"]]
    assert right[:2] == [True, False]
    assert abs(sum(right) - (len(right) - sum(right))) <= 1


def test_synthetic_bad_arguments():
    with pytest.raises(ValueError, match="motions"):
        synthetic_motions(motions=("walk", "fly"))
    with pytest.raises(ValueError, match="n_patterns"):
        synthetic_motions(n_patterns=0)
    with pytest.raises(ValueError, match="frames"):
        synthetic_motions(frames=(10, 5))
    with pytest.raises(TypeError, match="seed"):
        synthetic_motions(seed=1.5)
    with pytest.raises(ValueError, match="joint_limits"):
        synthetic_motions(joint_limits=(torch.zeros(3), torch.ones(3)))


def test_synthetic_subset_counts_dtype():
    d = synthetic_motions(seed=2, n_patterns={"kick": 2}, motions=("kick", "squat"), frames=(30, 30),
                          dtype=torch.float32)
    assert list(d) == ["kick", "squat"] and len(d["kick"]) == 2
    assert len(d["squat"]) == DEFAULT_PATTERN_COUNTS["squat"]
    assert all(x.shape == (30, 20) and x.dtype == torch.float32 for v in d.values() for x in v)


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
