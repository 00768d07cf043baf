"""The synthetic motion set: reproducibility, shape, joint limits, the real data's convention, the
balance of its styles, and that no single joint's mean separates the motions."""

import pytest
import torch

from torchmimesis.data import load_motion_dir
from torchmimesis.synthetic import DEFAULT_PATTERN_COUNTS, MOTIONS, synthetic_motions


@pytest.fixture(scope="module")
def syn():
    return synthetic_motions(seed=0)


@pytest.fixture(scope="module")
def limits():
    from torchmimesis.kinematics import Humanoid
    return Humanoid.default().joint_limits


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
    from torchmimesis.synthetic import _Rng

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


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"n_patterns": 2.7}, TypeError, "n_patterns"), ({"n_patterns": True}, TypeError, "n_patterns"),
    ({"n_patterns": {"kick": 1.5}}, TypeError, "n_patterns"), ({"n_patterns": {"fly": 2}}, ValueError, "n_patterns"),
    ({"n_patterns": -1}, ValueError, "n_patterns"), ({"frames": (30.5, 40)}, ValueError, "frames"),
    ({"frames": 30}, ValueError, "frames"), ({"frames": (1, 1)}, ValueError, "frames"),
    ({"noise": -0.1}, ValueError, "noise"), ({"noise": float("nan")}, ValueError, "noise"),
    ({"dtype": torch.int64}, TypeError, "dtype"), ({"dtype": torch.float16}, TypeError, "dtype"),
    ({"motions": "walk"}, TypeError, "motions"), ({"motions": ()}, ValueError, "motions"),
    ({"seed": True}, TypeError, "seed"),
    ({"joint_limits": (torch.ones(20), torch.zeros(20))}, ValueError, "joint_limits"),
    ({"joint_limits": (torch.full((20,), float("nan")), torch.ones(20))}, ValueError, "joint_limits"),
])
def test_synthetic_refuses_what_it_would_truncate_or_ignore(kwargs, exc, match):
    kwargs.setdefault("motions", ("kick",))
    with pytest.raises(exc, match=match):
        synthetic_motions(n_patterns=kwargs.pop("n_patterns", 1), **kwargs)


def test_synthetic_any_int_seed():
    """Seeds far beyond 64 bits (``--seed`` takes up to 2**63 - 1) still give patterns."""
    for seed in (2 ** 63 - 1, -2 ** 70, 10 ** 30):
        d = synthetic_motions(seed=seed, n_patterns=1, motions=("kick",))
        assert torch.isfinite(d["kick"][0]).all()
