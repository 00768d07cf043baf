"""Benchmark: the proto-symbol space of the bundled synthetic symbols (and of the real set when present).

    python bench/space.py --data path/to/mdb    # full run, with the real-data rows
    python bench/space.py --quick               # fewer repeats (and 5 EM iterations on --data)
    python bench/space.py --device cuda
    python bench/space.py --timings --threads 2   # the two timing rows only

One table: the time of the K x K KL matrix (9 symbols x 20 states x 3 mixtures, 64 sampled sequences
of 60 frames per symbol, one batched scoring pass) and of the Bhattacharyya matrix (medians of
--repeats runs), the stress of both maps, the share of held-out sequences whose nearest symbol
point is their own label (joint angles, and the camera scores of ``Mimesis.imitate_batch`` from the
paper's three views), the 50/50 blends of every pair located nearer the pair's midpoint than either
end (the expected motion of the synthesized symbol, and 8 sequences sampled from it), one-hot
reproduction, positive definiteness under extrapolation, and the real-data rows; then the blend
table.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from torchmimesis.camera import Camera  # noqa: E402
from torchmimesis.cli.space import locate_split  # noqa: E402
from torchmimesis.kinematics import Humanoid  # noqa: E402
from torchmimesis.space import SymbolSpace, kl_distances  # noqa: E402
from torchmimesis.space_math import bhattacharyya_matrix  # noqa: E402
from torchmimesis.symbols import ProtoSymbols  # noqa: E402
from torchmimesis.training import (BUNDLED_CONFIG, bundled_symbols_path, load_dataset, split_dataset,  # noqa: E402
                                   train_symbols)

def timed(fn, repeats):
    """``(output, median wall seconds, median process CPU seconds)`` over ``repeats`` runs; the CPU time
    (all threads of this process) is the figure other jobs on a shared machine disturb least."""
    out, times, cpu = None, [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return out, statistics.median(times), statistics.median(cpu)


def share(space, points, labels):
    near = space.nearest(points).tolist()
    return sum(space.names[j] == lab for lab, j in zip(labels, near)) / max(1, len(labels))


def blends(space, n_samples=8):
    """Per pair: the blend's located expected motion and the mean of its located samples, each as
    (|p - mid|, |p - a|, |p - b|, t) against the symbol points, t the position of p along the segment
    from a (0) to b (1): nearer the midpoint than either end exactly when 1/4 < t < 3/4."""
    Y, names = space.coordinates, space.names
    rows = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            w = {names[a]: 0.5, names[b]: 0.5}
            m = 0.5 * (Y[a] + Y[b])
            p = space.locate_motion(space.generate(w, 60)[None])[0]
            h = space.synthesize(w)
            g = torch.Generator().manual_seed(a * 100 + b)
            xs = torch.stack([h.sample(60, generator=g)[0] for _ in range(n_samples)])
            q = space.locate_motion(xs).mean(0)
            ab = Y[b] - Y[a]
            r = [float((p - m).norm()), float((p - Y[a]).norm()), float((p - Y[b]).norm()),
                 float((p - Y[a]) @ ab / (ab @ ab))]
            s = [float((q - m).norm()), float((q - Y[a]).norm()), float((q - Y[b]).norm()),
                 float((q - Y[a]) @ ab / (ab @ ab))]
            rows.append((names[a], names[b], r, s))
    return rows


def positive_definite(space, lo=-0.5, hi=1.5, steps=5):
    names, ok = space.names, True
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            for t in torch.linspace(lo, hi, steps).tolist():
                h = space.synthesize({names[a]: t, names[b]: 1.0 - t})
                ok &= bool(torch.linalg.cholesky_ex(h.covars)[1].eq(0).all())
    return ok


def one_hot_error(space, n=4):
    err = 0.0
    for k, name in enumerate(space.names):
        h, h0 = space.synthesize({name: 1.0}), space.symbols.hmm(k)
        g = torch.Generator().manual_seed(k)
        x = torch.stack([h0.sample(60, generator=g)[0] for _ in range(n)])
        err = max(err, float((h.log_likelihood(x) - h0.log_likelihood(x)).abs().max()))
    return err


def print_table(rows, args, dev, reps) -> int:
    load = ""
    if hasattr(os, "getloadavg"):
        load = f", load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    print(f"device {dev}, {args.threads} thread(s), median of {reps}{load}")
    w = max(len(r[0]) for r in rows) + 2
    print(f"{'':<{w}}{'value':>12}  target")
    print("-" * (w + 30))
    for name, value, target in rows:
        print(f"{name:<{w}}{value:>12}  {target}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--timings", action="store_true", help="only the KL and Bhattacharyya timing rows")
    ap.add_argument("--data", default=None, help="a real .beh motion folder: adds its rows (trained on 2/3)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    reps = args.repeats or (3 if args.quick else 9)
    rows = []
    syms = ProtoSymbols.load(bundled_symbols_path(), device=dev)
    cov = syms.scoring_covars()
    kl_distances(syms, 8, 10, 0)  # warm-up
    (_, se), t_kl, c_kl = timed(lambda: kl_distances(syms, 64, 60, 0), reps)
    bhattacharyya_matrix(syms.startprob, syms.transmat, syms.weights, syms.means, cov, 60)  # warm-up
    _, t_bh, c_bh = timed(lambda: bhattacharyya_matrix(syms.startprob, syms.transmat, syms.weights, syms.means, cov,
                                                       60), reps)
    rows.append(("KL matrix 9x20x3, 64 x 60 frames per symbol (s)", f"{t_kl:.3f}", "< 2"))
    rows.append(("  its process CPU time (s)", f"{c_kl:.3f}", ""))
    rows.append(("  its largest Monte Carlo standard error (nats/frame)", f"{float(se.max()):.2f}", ""))
    rows.append(("Bhattacharyya matrix 9x20x3 (s)", f"{t_bh:.3f}", "< 0.1"))
    rows.append(("  its process CPU time (s)", f"{c_bh:.3f}", ""))
    if args.timings:
        return print_table(rows, args, dev, reps)
    space = SymbolSpace.fit(syms)
    space_bh = SymbolSpace.fit(syms, distance="bhattacharyya")
    neg = sum(1 for v in space.eigenvalues.tolist() if v < -1e-9 * float(space.eigenvalues.abs().max()))
    rows.append(("stress, KL map (normalised)", f"{space.stress:.4f}", f"{space.dim} axes, {neg} negative eig."))
    rows.append(("stress, Bhattacharyya map (normalised)", f"{space_bh.stress:.4f}", f"{space_bh.dim} axes"))
    cfg = syms.meta.get("train_config", {})
    _, test = split_dataset(load_dataset(None), float(cfg.get("train_fraction", 2 / 3)), seed=int(cfg.get("split_seed", 0)))
    h, cam = Humanoid.default(device=dev), Camera.default(device=dev)
    pts, labels = locate_split(space, test, "joint")
    rows.append((f"located, joint space ({len(labels)} held-out)", f"{100 * share(space, pts, labels):.1f} %", ">= 95 %"))
    pts_b, labels_b = locate_split(space_bh, test, "joint")
    rows.append(("located, joint space, Bhattacharyya map", f"{100 * share(space_bh, pts_b, labels_b):.1f} %", ""))
    t = time.perf_counter()
    pts_i, labels_i = locate_split(space, test, "camera", h, cam)
    t_i = time.perf_counter() - t
    rows.append((f"located, image space, paper's 3 views ({len(labels_i)})", f"{100 * share(space, pts_i, labels_i):.1f} %",
                 f">= 90 % ({t_i:.0f} s)"))
    table = blends(space, n_samples=4 if args.quick else 8)
    n_exp = sum(r[0] < min(r[1], r[2]) for _, _, r, _ in table)
    n_smp = sum(s[0] < min(s[1], s[2]) for _, _, _, s in table)
    rows.append(("50/50 blends nearer the midpoint: expected motion", f"{n_exp}/{len(table)}", f"{len(table)}/{len(table)}"))
    rows.append(("50/50 blends nearer the midpoint: sampled motions", f"{n_smp}/{len(table)}", ""))
    rows.append(("one-hot weights: max |log p - log p_parent| (f64)", f"{one_hot_error(space):.1e}", "<= 1e-10"))
    rows.append(("blends positive definite at weights -0.5..1.5", "yes" if positive_definite(space) else "NO", "yes"))
    if args.data:
        ds = load_dataset(args.data)
        tr, te = split_dataset(ds, BUNDLED_CONFIG["train_fraction"], seed=0)
        t = time.perf_counter()
        rs = train_symbols(tr, n_iter=5 if args.quick else BUNDLED_CONFIG["n_iter"], device=dev, progress=False)
        t_tr = time.perf_counter() - t
        rsp = SymbolSpace.fit(rs)
        p_r, l_r = locate_split(rsp, te, "joint")
        rows.append((f"real data: stress ({len(rs.names)} symbols, trained in {t_tr:.0f} s)", f"{rsp.stress:.4f}", ""))
        rows.append((f"real data: located, joint space ({len(l_r)})", f"{100 * share(rsp, p_r, l_r):.1f} %", ""))
        p_ri, l_ri = locate_split(rsp, te, "camera", h, cam)
        rows.append((f"real data: located, image space, 3 views ({len(l_ri)})", f"{100 * share(rsp, p_ri, l_ri):.1f} %", ""))
    print_table(rows, args, dev, reps)
    print("\n50/50 blends (distances in the KL map): expected motion |p-mid| |p-a| |p-b| t; sampled likewise"
          "\n(t: position along a -> b, nearer the midpoint exactly when 0.25 < t < 0.75)")
    for a, b, r, s in table:
        flag = "" if r[0] < min(r[1], r[2]) else "  <- nearer an end"
        print(f"{a:>13} + {b:<13} {r[0]:6.2f} {r[1]:6.2f} {r[2]:6.2f} {r[3]:5.2f}   "
              f"{s[0]:6.2f} {s[1]:6.2f} {s[2]:6.2f} {s[3]:5.2f}{flag}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
