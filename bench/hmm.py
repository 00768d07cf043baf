"""Benchmark: torchmimesis proto-symbols vs hmmlearn GMMHMM and pomegranate 1.x DenseHMM.

    python bench/hmm.py            # full run (hmmlearn rows take minutes)
    python bench/hmm.py --quick    # a few minutes: the slow peers run on a subsample and are
                                   # extrapolated linearly (rows marked "extrapolated")
    python bench/hmm.py --quick --scoring-only   # the scoring rows and pomegranate's only

One table, every row measured side by side in the same run, medians of --repeats runs:

- Scoring: 900 sequences x 60 frames, D = 32 (image space), against 9 symbols x 20 states x
  3 mixtures, full covariance. torchmimesis unmasked and with occlusion masks (about 20% of
  the 16 markers hidden, a few dozen distinct masks); hmmlearn ``score`` and pomegranate
  ``DenseHMM.log_probability`` cannot mask, so they score the unmasked batch (pomegranate's
  -inf scores are counted). Beside our float32 row, the same scores the unfused way: the
  ``[B, T, K, N]`` emission tensor from ``gmm_log_prob``, then ``inference.log_likelihood``.
- Training: 9 symbols, 20 sequences each, 60-100 frames, D = 20, 20 EM iterations (no early
  stop), 20 states x 3 full-covariance components: torchmimesis (all 9 symbols in one
  batched pass) vs hmmlearn GMMHMM and pomegranate DenseHMM (one model per symbol; pomegranate
  gets a covariance floor by hand: ``Normal(min_cov=...)``).
- Emission stage: achieved GFLOP/s of the mixture log-density (counted as 2 D^2 flops per
  frame x component, the dense whitening mat-vec) beside a float32 matmul peak in the same run.
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from torchmimesis.gaussian import gmm_log_prob  # noqa: E402
from torchmimesis.inference import log_likelihood  # noqa: E402
from torchmimesis.symbols import ProtoSymbols  # noqa: E402

K, N, M = 9, 20, 3


# ----------------------------------------------------------------------------- data

def random_models(D, seed, scale, noise):
    """K left-to-right symbols whose state means follow smooth random trajectories."""
    g = torch.Generator().manual_seed(seed)
    f = dict(dtype=torch.float64)
    t = torch.linspace(0, 1, N, **f)
    freq = 1 + 3 * torch.rand(K, 1, 1, D, generator=g, **f)
    phase = 6.3 * torch.rand(K, 1, 1, D, generator=g, **f)
    base = scale * torch.randn(K, 1, 1, D, generator=g, **f)
    means = base + scale * 0.5 * torch.sin(freq * t[None, :, None, None] * 6 + phase)
    means = means + noise * torch.randn(K, N, M, D, generator=g, **f)
    Q = torch.randn(K, N, M, D, D, generator=g, **f)
    covars = noise ** 2 * (Q @ Q.transpose(-1, -2) / D + 0.2 * torch.eye(D, **f))
    A = torch.zeros(K, N, N, **f)
    stay = 0.55 + 0.2 * torch.rand(K, N, generator=g, **f)
    idx = torch.arange(N)
    A[:, idx, idx] = stay
    A[:, idx[:-1], idx[1:]] = 1 - stay[:, :-1]
    A[:, -1, -1] = 1.0
    pi = torch.zeros(K, N, **f)
    pi[:, 0] = 1
    w = torch.softmax(0.5 * torch.randn(K, N, M, generator=g, **f), -1)
    return ProtoSymbols(pi, A, w, means, covars, names=[f"m{k}" for k in range(K)])


def sample_batch(ps, k, n, T, g):
    """n sequences of T frames from symbol k, vectorized over sequences."""
    A, pi, w = ps.transmat[k], ps.startprob[k], ps.weights[k]
    s = torch.multinomial(pi.expand(n, N), 1, generator=g)[:, 0]
    states = [s]
    for _ in range(T - 1):
        s = torch.multinomial(A[s], 1, generator=g)[:, 0]
        states.append(s)
    S = torch.stack(states, 1)                                          # [n, T]
    C = torch.multinomial(w[S.reshape(-1)], 1, generator=g)[:, 0].view(n, T)
    L = torch.linalg.cholesky(ps.covars[k][S, C])
    z = torch.randn(n, T, ps.dim, 1, generator=g, dtype=torch.float64)
    return ps.means[k][S, C] + (L @ z)[..., 0]


def occlusion_masks(B, T, g, n_patterns=36, n_markers=16, hidden=3):
    """Marker-level visibility: each sequence alternates between 2 of n_patterns patterns (runs
    of 10-30 frames); each pattern hides `hidden` of 16 markers (~20%). Returns [B, T, 32]."""
    pats = torch.ones(n_patterns, n_markers, dtype=torch.bool)
    for p in range(n_patterns):
        pats[p, torch.randperm(n_markers, generator=g)[:hidden]] = False
    mask = torch.empty(B, T, n_markers, dtype=torch.bool)
    for b in range(B):
        two = torch.randint(n_patterns, (2,), generator=g)
        t, j = 0, 0
        while t < T:
            run = int(torch.randint(10, 31, (1,), generator=g))
            mask[b, t:t + run] = pats[two[j % 2]]
            t += run
            j += 1
    return mask.repeat_interleave(2, dim=-1)


# ----------------------------------------------------------------------------- timing

def timed(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def matmul_peak(n=2048, repeats=5):
    a = torch.randn(n, n)
    b = torch.randn(n, n)
    a @ b
    t, _ = timed(lambda: a @ b, repeats)
    return 2 * n ** 3 / t / 1e9


# ----------------------------------------------------------------------------- peers

def hmmlearn_model(ps, k):
    from hmmlearn.hmm import GMMHMM
    h = GMMHMM(n_components=N, n_mix=M, covariance_type="full", init_params="")
    h.startprob_ = ps.startprob[k].numpy()
    h.transmat_ = ps.transmat[k].numpy()
    h.weights_ = ps.weights[k].numpy()
    h.means_ = ps.means[k].numpy()
    h.covars_ = ps.covars[k].numpy()
    h.n_features = ps.dim
    return h


def pomegranate_model(ps, k):
    from pomegranate.distributions import Normal
    from pomegranate.gmm import GeneralMixtureModel
    from pomegranate.hmm import DenseHMM
    dists = [GeneralMixtureModel([Normal(ps.means[k, n, m].float(), ps.covars[k, n, m].float(),
                                         covariance_type="full") for m in range(M)],
                                 priors=ps.weights[k, n].float()) for n in range(N)]
    return DenseHMM(dists, edges=ps.transmat[k].float(), starts=ps.startprob[k].float(),
                    ends=torch.ones(N))


def _floored_normal_class():
    """pomegranate's Normal ignores min_cov for full covariances (Cholesky error on the first
    degenerate component): add the floor to the diagonal by hand in from_summaries."""
    from pomegranate._utils import _update_parameter
    from pomegranate.distributions import Normal

    class FlooredNormal(Normal):
        def from_summaries(self):
            if self.frozen:
                return
            means = self._xw_sum / self._w_sum
            v = self._xw_sum.unsqueeze(0) * self._xw_sum.unsqueeze(1)
            covs = self._xxw_sum / self._w_sum - v / self._w_sum ** 2.0
            covs = covs + self.min_cov * torch.eye(covs.shape[-1], dtype=covs.dtype)
            _update_parameter(self.means, means, self.inertia)
            _update_parameter(self.covs, covs, self.inertia)
            self._reset_cache()
    return FlooredNormal


def pomegranate_train(seqs, min_cov, n_iter, seed):
    from pomegranate.gmm import GeneralMixtureModel
    from pomegranate.hmm import DenseHMM
    Normal = _floored_normal_class()
    torch.manual_seed(seed)
    dists = [GeneralMixtureModel([Normal(covariance_type="full", min_cov=min_cov)
                                  for _ in range(M)], max_iter=5, random_state=seed)
             for _ in range(N)]
    model = DenseHMM(dists, max_iter=n_iter, tol=1e-12, random_state=seed)  # tol must be > 0
    model.fit([s.float() for s in seqs])
    return model


# ----------------------------------------------------------------------------- main

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="subsample the slow peers and extrapolate (a few minutes)")
    ap.add_argument("--repeats", type=int, default=3, help="repeats per row (median)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    ap.add_argument("--skip-peers", action="store_true", help="torchmimesis rows only")
    ap.add_argument("--scoring-only", action="store_true",
                    help="the scoring rows with pomegranate's and the emission row only (no "
                         "hmmlearn, no training): the pomegranate ratio in about a minute")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    R = args.repeats
    rows = []  # (section, name, seconds, note)
    warnings.filterwarnings("ignore")

    print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads, device {dev}, "
          f"{os.cpu_count()} CPUs (shared with other jobs: timings are noisy)", flush=True)

    # ---------------------------------------------------------------- scoring
    D = 32
    ps = random_models(D, seed=0, scale=80.0, noise=4.0)
    g = torch.Generator().manual_seed(1)
    B, T = 900, 60
    x = torch.cat([sample_batch(ps, k, B // K, T, g) for k in range(K)])
    labels = torch.arange(K).repeat_interleave(B // K)
    mask = occlusion_masks(B, T, g)
    n_masks = len(torch.unique(mask.reshape(-1, D), dim=0))
    ps_d = ps.to(dev)
    x_d = x.to(dev)
    sync = (lambda: torch.cuda.synchronize()) if dev.type == "cuda" else (lambda: None)

    def score(ps_, x_, m_=None):
        out = ps_.log_likelihood(x_, mask=m_)
        sync()
        return out

    score(ps_d, x_d[:10])
    t64, ll64 = timed(lambda: score(ps_d, x_d), R)
    ps32 = ProtoSymbols(*(getattr(ps, n).float().to(dev) for n in ("startprob", "transmat",
                                                                   "weights", "means", "covars")),
                        names=ps.names)
    x32 = x_d.float()
    score(ps32, x32[:10])
    t32, ll32 = timed(lambda: score(ps32, x32), R)

    def unfused(ps_, x_):  # the emission tensor [B, T, K, N], then the forward pass on it
        lb = gmm_log_prob(x_, ps_.weights, ps_.means, ps_.scoring_covars())
        out = log_likelihood(lb, torch.log(ps_.startprob), torch.log(ps_.transmat))
        sync()
        return out
    tu32, llu32 = timed(lambda: unfused(ps32, x32), R)
    xm = torch.where(mask, x, torch.full_like(x, float("nan"))).to(dev)
    mask_d = mask.to(dev)
    tm64, llm64 = timed(lambda: score(ps_d, xm, mask_d), R)
    tm32, llm32 = timed(lambda: score(ps32, xm.float(), mask_d), R)
    acc = lambda ll: float((ll.argmax(-1).cpu() == labels).float().mean())  # noqa: E731
    rel32 = float(((ll32.double() - ll64) / ll64.abs()).abs().max())
    rows += [("scoring", "torchmimesis float64, unmasked", t64,
              f"finite {int(torch.isfinite(ll64).sum())}/{ll64.numel()}, acc {acc(ll64):.3f}"),
             ("scoring", "torchmimesis float32, unmasked", t32,
              f"finite {int(torch.isfinite(ll32).sum())}/{ll32.numel()}, max rel diff to f64 "
              f"{rel32:.1e}"),
             ("scoring", "torchmimesis float32, unmasked, unfused (gmm_log_prob, then "
              "inference.log_likelihood)", tu32,
              f"max rel diff to the fused {float(((llu32 - ll32) / ll32.abs()).abs().max()):.1e}"),
             ("scoring", f"torchmimesis float64, masked ({n_masks} masks, "
              f"{1 - mask.float().mean():.0%} dims hidden)", tm64,
              f"finite {int(torch.isfinite(llm64).sum())}/{llm64.numel()}, acc {acc(llm64):.3f}"),
             ("scoring", "torchmimesis float32, masked", tm32,
              f"finite {int(torch.isfinite(llm32).sum())}/{llm32.numel()}")]
    print(f"scoring: torchmimesis done ({t64:.2f} s f64, {t32:.2f} s f32)", flush=True)

    # emission stage GFLOP/s
    cov32 = ps32.covars
    flops = 2.0 * B * T * K * N * M * D * D

    def emis():
        out = gmm_log_prob(x32, ps32.weights, ps32.means, cov32)
        sync()
        return out

    emis()
    te, _ = timed(emis, R)
    peak = matmul_peak()
    rows.append(("emission", "gmm_log_prob float32 [900x60 frames x 540 comps, D=32]", te,
                 f"{flops / te / 1e9:.1f} GFLOP/s = {flops / te / 1e9 / peak:.0%} of the "
                 f"float32 matmul peak {peak:.1f} GFLOP/s"))
    try:
        if args.scoring_only:
            raise RuntimeError("--scoring-only")
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from emissions import emission_gflops  # bench/emissions.py, beside this file
        r = emission_gflops()
        rows.append(("emission", "bench/emissions.py emission_gflops()", float("nan"), str(r)))
    except Exception as e:  # noqa: BLE001
        rows.append(("emission", "bench/emissions.py emission_gflops()", float("nan"),
                     f"not run ({e})" if args.scoring_only else
                     f"not available ({type(e).__name__})"))

    t_pg = float("nan")
    if not args.skip_peers:
        # pomegranate scoring (full batch, float32: it cannot mask)
        try:
            pms = [pomegranate_model(ps, k) for k in range(K)]
            xf = x.float()

            def pg_score():
                return torch.stack([pm.log_probability(xf) for pm in pms], 1)
            tp, llp = timed(pg_score, R)
            t_pg = tp
            ninf = int(torch.isinf(llp).sum())
            rows.append(("scoring", "pomegranate DenseHMM (unmasked only)", tp,
                         f"-inf scores {ninf}/{llp.numel()} ({ninf / llp.numel():.0%}); "
                         f"acc {acc(llp.double()):.3f}"))
        except Exception as e:  # noqa: BLE001
            rows.append(("scoring", "pomegranate DenseHMM", float("nan"), f"failed: {e}"))
    if not args.skip_peers and not args.scoring_only:
        # hmmlearn scoring (one call per sequence and model; cannot mask)
        hms = [hmmlearn_model(ps, k) for k in range(K)]
        n_h = 90 if args.quick else B
        sub = torch.cat([torch.arange(k * (B // K), k * (B // K) + n_h // K) for k in range(K)])
        xn = x[sub].numpy()

        def hl_score():
            return np.array([[h.score(s) for h in hms] for s in xn])
        th, llh = timed(hl_score, 1)
        note = f"1 run; finite {np.isfinite(llh).sum()}/{llh.size}; max rel diff to ours " \
               f"{np.max(np.abs(llh - ll64[sub].numpy()) / np.abs(llh)):.1e}"
        if n_h < B:
            note = f"extrapolated x{B / n_h:g} from {n_h} sequences; " + note
        rows.append(("scoring", "hmmlearn GMMHMM.score (unmasked only)", th * B / n_h, note))
        print("scoring: peers done", flush=True)

    tt = float("nan")
    if not args.scoring_only:
        tt = training_rows(args, rows, dev, sync, R)
    table(rows, R, t64, t32, tu32, tm64, te, tt, t_pg, B)


def training_rows(args, rows, dev, sync, R):
    """The training section's rows (appended to ``rows``); returns our float64 time."""
    D = 20
    tps = random_models(D, seed=2, scale=0.6, noise=0.08)
    g = torch.Generator().manual_seed(3)
    dataset = {}
    for k in range(K):
        lens = torch.randint(60, 101, (20,), generator=g)
        dataset[tps.names[k]] = [sample_batch(tps, k, 1, int(L), g)[0] for L in lens]
    n_iter = 20
    ddev = {n: [s.to(dev) for s in v] for n, v in dataset.items()}

    def ours_train(dtype=torch.float64):
        out = ProtoSymbols.fit(ddev, n_states=N, n_mix=M, n_iter=n_iter, tol=-math.inf, seed=0,
                               progress=False, dtype=dtype, device=dev)
        sync()
        return out
    tt, model = timed(ours_train, R)
    hist = model.fit_history
    test = torch.cat([sample_batch(tps, k, 10, 80, g) for k in range(K)]).to(dev)
    tl = torch.arange(K).repeat_interleave(10)
    tacc = float((model.recognize(test)[0].cpu() == tl).float().mean())
    rows.append(("training", "torchmimesis ProtoSymbols.fit float64 (9 symbols batched)", tt,
                 f"{len(hist)} iters, loglik {hist[0]:.4g} -> {hist[-1]:.4g}, monotone "
                 f"{bool(np.all(np.diff(hist) >= -1e-9 * np.abs(hist[1:])))}, held-out acc "
                 f"{tacc:.2f}"))
    tt32, model32 = timed(lambda: ours_train(torch.float32), R)
    h32 = model32.fit_history
    rows.append(("training", "torchmimesis ProtoSymbols.fit float32", tt32,
                 f"loglik {h32[0]:.4g} -> {h32[-1]:.4g}, finite "
                 f"{all(math.isfinite(v) for v in h32)}"))
    print(f"training: torchmimesis done ({tt:.2f} s)", flush=True)

    if not args.skip_peers:
        from hmmlearn.hmm import GMMHMM
        k_h = 1 if args.quick else K

        def hl_train():
            lls = []
            for k in range(k_h):
                seqs = [s.numpy() for s in dataset[tps.names[k]]]
                h = GMMHMM(n_components=N, n_mix=M, covariance_type="full", n_iter=n_iter,
                           tol=-np.inf, random_state=0, min_covar=1e-3)
                h.fit(np.concatenate(seqs), lengths=[len(s) for s in seqs])
                lls.append(h.monitor_.history[-1])
            return lls
        th, lls = timed(hl_train, 1)
        note = f"1 run; final loglik finite {all(np.isfinite(lls))}"
        if k_h < K:
            note = f"extrapolated x{K / k_h:g} from {k_h} symbol(s); " + note
        rows.append(("training", "hmmlearn GMMHMM (one model per symbol)", th * K / k_h, note))
        k_p = 1 if args.quick else K

        def pg_train():
            out = []
            for k in range(k_p):
                out.append(pomegranate_train(dataset[tps.names[k]], 1e-3, n_iter, seed=k))
            return out
        try:
            tp, _ = timed(pg_train, 1 if args.quick else min(R, 2))
            note = "covariance floor 1e-3 added by hand in Normal.from_summaries"
            if k_p < K:
                note = f"extrapolated x{K / k_p:g} from {k_p} symbols; " + note
            rows.append(("training", "pomegranate DenseHMM (one model per symbol)", tp * K / k_p,
                         note))
        except Exception as e:  # noqa: BLE001
            rows.append(("training", "pomegranate DenseHMM", float("nan"), f"failed: {e}"))

    return tt


def table(rows, R, t64, t32, tu32, tm64, te, tt, t_pg, B):
    ref = {"scoring": t64, "training": tt, "emission": te}
    print()
    print(f"| section | implementation | seconds (median of {R}) | vs torchmimesis f64 | notes |")
    print("|---|---|---:|---:|---|")
    for sec, name, t, note in rows:
        ratio = t / ref[sec] if math.isfinite(t) else float("nan")
        ts = f"{t:.3f}" if math.isfinite(t) else "-"
        rs = f"{ratio:.1f}x" if math.isfinite(ratio) else "-"
        print(f"| {sec} | {name} | {ts} | {rs} | {note} |")
    print()
    print(f"scoring throughput: {B / t64:.0f} sequences/s (f64), {B / t32:.0f} (f32), masked "
          f"{B / tm64:.0f} (f64) = {tm64 / t64:.2f}x the unmasked time")
    if math.isfinite(t_pg):
        print(f"unmasked scoring, pomegranate's time over ours: {t_pg / t32:.2f}x (float32), "
              f"{t_pg / t64:.2f}x (float64); over the unfused float32 scorer's: {t_pg / tu32:.2f}x")


if __name__ == "__main__":
    main()
