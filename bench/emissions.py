"""Emission-stage benchmark: achieved GFLOP/s of the masked full-covariance GMM scoring.

Shape of the scoring benchmark of bench/hmm.py: 900 sequences x 60 frames, D = 32 (16 image
markers, u/v), against 9 symbols x 20 states x 3 mixtures, full covariance. Prints one table:
a float32 matmul peak measured in the same run, the emission stage unmasked and with realistic
occlusion masks (~20% of markers hidden in (u, v) pairs, a few dozen distinct masks that persist
over runs of frames), each as the median of several repeats.

    python bench/emissions.py [--device cpu|cuda] [--repeats 5] [--json]

``bench/hmm.py`` imports :func:`emission_gflops` and prints its rows beside the HMM rows.

FLOP count: the quadratic-form evaluation is one matmul ``[rows, F] x [F, K*N*M]`` per mask group
with ``F = d(d+1)/2 + d + 1`` features for ``d`` observed dimensions; we count ``2 * rows * F * C``
(the feature construction and mixture logsumexp are O(rows * (F + C)) more and not counted).
The "equivalent" column counts ``2 * rows * C * d^2`` instead, the work of the usual
triangular-solve formulation ``|L^{-1}(x - mu)|^2`` (what bench/hmm.py counts): about 1.8x more
FLOPs than we execute, so the same time reads as a higher rate.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from torchmimesis.gaussian import gmm_log_prob, group_masks  # noqa: E402
from torchmimesis.inference import forward, posteriors, viterbi  # noqa: E402


def sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def median_time(fn, device, repeats):
    """Median seconds of ``fn()`` over ``repeats`` runs after one warm-up (CUDA synchronized)."""
    fn()
    sync(device)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync(device)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def matmul_peak(device="cpu", dtype=torch.float32, n=None, repeats=5):
    """Float32 matmul GFLOP/s on square matrices (n = 2048 on CPU, 8192 on CUDA)."""
    n = n or (8192 if torch.device(device).type == "cuda" else 2048)
    g = torch.Generator(device="cpu").manual_seed(0)
    a = torch.randn(n, n, generator=g, dtype=dtype).to(device)
    b = torch.randn(n, n, generator=g, dtype=dtype).to(device)
    t = median_time(lambda: a @ b, device, repeats)
    return 2 * n ** 3 / t / 1e9


def occlusion_masks(B=900, T=60, n_markers=16, hidden_frac=0.2, n_patterns=32, run=10, seed=0,
                    device="cpu"):
    """Realistic marker-visibility masks ``[B, T, 2 * n_markers]`` (u, v hidden together).

    A pool of ``n_patterns`` visibility patterns, each hiding about ``hidden_frac`` of the
    markers (pattern 0 hides none); every sequence switches pattern every ~``run`` frames.
    """
    g = torch.Generator().manual_seed(seed)
    pool = torch.rand(n_patterns, n_markers, generator=g) >= hidden_frac * 1.25  # pattern 0 below
    pool[0] = True
    n_runs = (T + run - 1) // run
    pick = torch.randint(0, n_patterns, (B, n_runs), generator=g)
    pick[torch.rand(B, n_runs, generator=g) < 0.2] = 0  # some runs fully visible
    vis = pool[pick].repeat_interleave(run, dim=1)[:, :T]  # [B, T, n_markers]
    return vis.repeat_interleave(2, dim=-1).to(device)


def _model(K=9, N=20, M=3, D=32, device="cpu", dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    centre = torch.rand(D, generator=g, dtype=torch.float64) * 400 + 100  # pixels
    means = centre + 40 * torch.randn(K, N, M, D, generator=g, dtype=torch.float64)
    Q = torch.randn(K, N, M, D, D, generator=g, dtype=torch.float64) * 3
    covars = Q @ Q.transpose(-1, -2) / D * 25 + 4.0 * torch.eye(D, dtype=torch.float64)
    weights = torch.full((K, N, M), 1.0 / M, dtype=torch.float64)
    return [t.to(device=device, dtype=dtype) for t in (weights, means, covars)]


def emission_gflops(device="cpu", dtype=torch.float32, B=900, T=60, K=9, N=20, M=3, D=32,
                    repeats=5, seed=0):
    """Time ``gmm_log_prob`` on the benchmark shape, unmasked and with occlusion masks.

    Returns a dict: ``peak_gflops`` (float32 matmul), ``unmasked_s``, ``unmasked_gflops``,
    ``masked_s``, ``masked_gflops``, ``masked_over_unmasked``, ``fraction_of_peak`` (unmasked),
    ``n_distinct_masks``, ``hidden_fraction``, ``frames``, ``components``.
    """
    weights, means, covars = _model(K, N, M, D, device, dtype, seed)
    g = torch.Generator().manual_seed(seed + 1)
    k = torch.randint(0, K, (B,), generator=g)
    n = torch.randint(0, N, (B, T), generator=g)
    x = (means[k[:, None], n, 0].cpu().double()
         + 3.0 * torch.randn(B, T, D, generator=g, dtype=torch.float64)).to(device=device, dtype=dtype)
    mask = occlusion_masks(B, T, D // 2, seed=seed, device=device)
    C = K * N * M
    unique, order, counts = group_masks(mask.reshape(-1, D))
    d = unique.sum(-1)
    F = d * (d + 1) // 2 + d + 1
    flops_masked = float((2 * counts * F * C).sum())
    flops_full = 2.0 * B * T * (D * (D + 1) // 2 + D + 1) * C
    eq_full = 2.0 * B * T * C * D * D
    eq_masked = float((2 * counts * C * d * d).sum())
    peak = matmul_peak(device, torch.float32, repeats=repeats)
    with torch.no_grad():
        t_full = median_time(lambda: gmm_log_prob(x, weights, means, covars), device, repeats)
        t_mask = median_time(lambda: gmm_log_prob(x, weights, means, covars, mask), device, repeats)
        peak2 = matmul_peak(device, torch.float32, repeats=repeats)  # again: the machine is shared
        lp = gmm_log_prob(x, weights, means, covars, mask)
    peak = max(peak, peak2)
    return {
        "device": str(torch.device(device)), "dtype": str(dtype).replace("torch.", ""),
        "frames": B * T, "components": C, "dim": D,
        "peak_gflops": peak,
        "unmasked_s": t_full, "unmasked_gflops": flops_full / t_full / 1e9,
        "masked_s": t_mask, "masked_gflops": flops_masked / t_mask / 1e9,
        "unmasked_equiv_gflops": eq_full / t_full / 1e9, "masked_equiv_gflops": eq_masked / t_mask / 1e9,
        "masked_over_unmasked": t_mask / t_full,
        "fraction_of_peak": flops_full / t_full / 1e9 / peak,
        "n_distinct_masks": int(unique.shape[0]),
        "hidden_fraction": float(1.0 - mask.float().mean()),
        "all_finite": bool(torch.isfinite(lp).all()),
    }


def inference_timings(device="cpu", dtype=torch.float32, B=900, T=60, K=9, N=20, repeats=3, seed=0):
    """Seconds for forward (scoring only / with alpha), viterbi and posteriors on ``[B, T, K, N]``
    log-emissions with a left-to-right (max jump 2, banded kernel) and an ergodic (dense) model."""
    g = torch.Generator().manual_seed(seed)
    log_b = (torch.randn(B, T, K, N, generator=g) * 30 - 100).to(device=device, dtype=dtype)
    out = {}
    for topo in ("left-to-right", "ergodic"):
        if topo == "ergodic":
            A = torch.rand(K, N, N, generator=g) + 0.1
            pi = torch.full((K, N), 1.0 / N)
        else:
            A = torch.zeros(K, N, N)
            for i in range(N):
                for j, p in ((i, 0.6), (i + 1, 0.3), (i + 2, 0.1)):
                    if j < N:
                        A[:, i, j] = p
            pi = torch.zeros(K, N)
            pi[:, 0] = 1.0
        A = A / A.sum(-1, keepdim=True)
        lA, lp = A.log().to(device=device, dtype=dtype), pi.log().to(device=device, dtype=dtype)
        with torch.no_grad():
            out[topo] = {
                "forward_loglik_only_s": median_time(
                    lambda: forward(log_b, lp, lA, return_alpha=False), device, repeats),
                "forward_s": median_time(lambda: forward(log_b, lp, lA), device, repeats),
                "viterbi_s": median_time(lambda: viterbi(log_b, lp, lA), device, repeats),
                "posteriors_s": median_time(lambda: posteriors(log_b, lp, lA), device, repeats),
            }
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", action="store_true")
    p.add_argument("--inference", action="store_true",
                   help="also time forward / viterbi / posteriors on [900, 60, 9, 20] log-emissions")
    a = p.parse_args(argv)
    r = emission_gflops(a.device, repeats=a.repeats)
    inf = inference_timings(a.device, repeats=a.repeats) if a.inference else None
    if a.json:
        print(json.dumps({"emissions": r, "inference": inf}, indent=1))
        return
    print(f"emission stage: {r['frames']} frames x {r['components']} components, D = {r['dim']}, "
          f"{r['dtype']} on {r['device']} ({torch.get_num_threads()} threads), median of {a.repeats}")
    pk = r['peak_gflops']
    print(f"{'row':26s} {'seconds':>8s} {'GFLOP/s':>8s} {'of peak':>8s} {'equiv GFLOP/s':>14s} {'of peak':>8s}")
    print(f"{'float32 matmul peak':26s} {'':>8s} {pk:8.1f} {'100%':>8s}")
    for name, key in (("emissions, unmasked", "unmasked"), ("emissions, masked", "masked")):
        print(f"{name:26s} {r[key + '_s']:8.3f} {r[key + '_gflops']:8.1f} {r[key + '_gflops'] / pk:8.0%} "
              f"{r[key + '_equiv_gflops']:14.1f} {r[key + '_equiv_gflops'] / pk:8.0%}")
    print(f"masked / unmasked time: {r['masked_over_unmasked']:.2f}x  ({r['n_distinct_masks']} distinct masks, "
          f"{r['hidden_fraction']:.0%} of dimensions hidden; all scores finite: {r['all_finite']})")
    if inf:
        print("inference on [900, 60, 9, 20] float32 log-emissions (seconds):")
        print(f"{'model':16s} {'loglik only':>12s} {'forward':>9s} {'viterbi':>9s} {'posteriors':>11s}")
        for topo, t in inf.items():
            print(f"{topo:16s} {t['forward_loglik_only_s']:12.3f} {t['forward_s']:9.3f} "
                  f"{t['viterbi_s']:9.3f} {t['posteriors_s']:11.3f}")


if __name__ == "__main__":
    main()
