"""How hard is the synthetic motion set? Nearest-mean baselines on per-pattern mean joint vectors.

Each pattern is summarised by its mean joint vector [20]. On a seeded stratified split
(30 % of each motion's patterns held out, repeated over ``--splits`` splits) a pattern is given
the motion whose training mean is nearest:

* ``all joints``: Euclidean distance over the 20-D mean vector;
* ``best single joint``: the same with one joint's mean only, for the joint that does best.

A static posture summary that separated the classes would make recognition trivial; the
synthetic set is built so that no single joint's mean does. A real motion folder given with
``--data`` (the paper's mdb set: seven motions of ``.beh`` files) is printed beside it. Usage::

    python bench/studies/synthetic_baseline.py [--seed 0] [--splits 20] [--data path/to/mdb]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from torchmimesis.data import load_motion_dir
from torchmimesis.synthetic import synthetic_motions


def pattern_means(dataset):
    """``(features [P, 20], labels [P] long, names)`` of a motion dataset."""
    names = sorted(dataset)
    feats, labels = [], []
    for i, k in enumerate(names):
        for x in dataset[k]:
            feats.append(x.to(torch.float64).mean(0))
            labels.append(i)
    return torch.stack(feats), torch.tensor(labels), names


def stratified_split(labels, frac, gen):
    test = torch.zeros(len(labels), dtype=torch.bool)
    for c in labels.unique():
        idx = (labels == c).nonzero().flatten()
        idx = idx[torch.randperm(len(idx), generator=gen)]
        n = max(1, int(round(frac * len(idx))))
        test[idx[:n]] = True
    return test


def nearest_mean_accuracy(x, labels, test, cols=None):
    x = x if cols is None else x[:, cols]
    classes = labels.unique()
    means = torch.stack([x[~test & (labels == c)].mean(0) for c in classes])
    d = torch.cdist(x[test], means)
    pred = classes[d.argmin(1)]
    return float((pred == labels[test]).double().mean())


def baselines(dataset, splits=20, frac=0.3, seed=0):
    """Mean accuracies over seeded splits: (all joints, per-joint [20])."""
    x, y, _ = pattern_means(dataset)
    gen = torch.Generator().manual_seed(seed)
    full, single = [], []
    for _ in range(splits):
        test = stratified_split(y, frac, gen)
        full.append(nearest_mean_accuracy(x, y, test))
        single.append([nearest_mean_accuracy(x, y, test, cols=[j]) for j in range(x.shape[1])])
    return sum(full) / len(full), torch.tensor(single).mean(0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--splits", type=int, default=20)
    ap.add_argument("--data", default=None, help="a real .beh motion folder to print beside the synthetic set")
    a = ap.parse_args(argv)
    rows = []
    syn = synthetic_motions(seed=a.seed)
    rows.append((f"synthetic (seed {a.seed})", syn))
    if a.data is not None:
        if not Path(a.data).is_dir():
            ap.error(f"--data: {a.data!r} is not a folder")
        rows.append(("real mdb", load_motion_dir(a.data)))
    print(f"{'dataset':22s} {'classes':>7s} {'patterns':>8s} {'chance':>7s} {'all joints':>10s} "
          f"{'best joint':>10s} {'(column)':>8s} {'median joint':>12s}")
    for name, ds in rows:
        full, single = baselines(ds, splits=a.splits, seed=a.seed)
        k = len(ds)
        n = sum(len(v) for v in ds.values())
        j = int(single.argmax())
        print(f"{name:22s} {k:7d} {n:8d} {1 / k:7.2f} {full:10.2f} {float(single[j]):10.2f} "
              f"{j + 1:8d} {float(single.median()):12.2f}")


if __name__ == "__main__":
    main()
