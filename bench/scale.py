"""Benchmark: EM and scoring at scale (one table).

    python bench/scale.py --data path/to/mdb          # full run (several minutes)
    python bench/scale.py --data path/to/mdb --quick  # a short run (a few minutes): 3 iterations, 10,000 scored
    python bench/scale.py                             # the synthetic nine motions instead of mdb

Rows, each measured in a fresh process (so its peak RSS is its own):

- EM time per iteration at 1x, 4x and 16x the training set (the set replicated, every copy
  perturbed by Gaussian noise of 1e-3 of each joint's spread), 1 thread, the E-step chunked
  within ``--em-memory`` (default 256MB); the slope of time against frames (least squares
  through the three points, with the 16x/1x ratio) and the peak RSS of each. An iteration is
  an E-step, the all-reduce (distributed) and an M-step, timed between the ends of the first
  and the last M-step (5 iterations, 3 with ``--quick``): the initialization is not counted.
- 4x on this machine: 2 processes x 1 thread (torch.distributed, gloo) against 1 process x 2
  threads, and the measured all-reduce of the statistics (bytes per iteration, seconds).
- The extrapolation model: per-iteration time on R ranks = compute / R + all-reduce(bytes), with
  compute = the 1-process 1-thread time at 4x and the all-reduce measured between 2 local ranks;
  written out for R = 1, 2, 4, 8.
- Scoring 100,000 sequences x 60 frames in image space (9 symbols x 20 states x 3 mixtures,
  D = 32 = 16 markers x 2, float32, about 20 % of the markers hidden per frame from 32 distinct
  masks) with the default memory budget, beside the 900-sequence batch (timed before and after
  the large run, the mean): sequences per second of each, in wall-clock and in CPU time
  (one thread, so CPU time is what the work cost, whatever else the machine runs), the chunks
  and the peak RSS of the large run. Generating the input is not timed.

The machine may be shared with other jobs: figures from a busy machine are marked so by the
reader, not corrected here.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1] / "src"))


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------- data

def training_set(data, scale: int):
    """The set (mdb folder or synthetic) replicated ``scale`` times with small perturbations."""
    import torch

    from torchmimesis.training import load_dataset

    base = load_dataset(data)
    g = torch.Generator().manual_seed(0)
    out = {}
    for name, seqs in base.items():
        spread = torch.cat(seqs).std(0).clamp_min(1e-6)
        rep = []
        for c in range(scale):
            for s in seqs:
                rep.append(s if c == 0 else s + 1e-3 * spread * torch.randn(s.shape, generator=g, dtype=s.dtype))
        out[name] = rep
    return out


# ----------------------------------------------------------------------------- workers

def em_worker(cfg) -> dict:
    import torch

    from torchmimesis.em import fit_em
    from torchmimesis.em_init import init_params

    torch.set_num_threads(cfg["threads"])
    ds = training_set(cfg["data"], cfg["scale"])
    names = list(ds)
    seqs = [s for n in names for s in ds[n]]
    syms = [k for k, n in enumerate(names) for _ in ds[n]]
    params = init_params(seqs, syms, len(names), 20, 3, max_jump=2, reg_covar=1e-2)
    stamps = []
    fit_em(seqs, syms, params, n_iter=cfg["iters"], tol=float("-inf"), reg_covar=1e-2,
           progress=False, max_memory=cfg["em_memory"], callback=lambda _: stamps.append(time.perf_counter()))
    return {"seconds_per_iteration": per_iteration(stamps), "frames": sum(s.shape[0] for s in seqs),
            "sequences": len(seqs), "peak_rss_mb": peak_rss_mb()}


def per_iteration(stamps) -> float:
    """Seconds of one EM iteration (E-step, all-reduce, M-step) from the times of the M-steps'
    ends: the initialization and the first E-step are not counted."""
    return (stamps[-1] - stamps[0]) / (len(stamps) - 1)


def _dist_rank(rank, world, store, cfg, out):
    import torch
    import torch.distributed as dist

    from torchmimesis.distributed import shard_dataset, stats_numel
    from torchmimesis.symbols import ProtoSymbols

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    ds = shard_dataset(training_set(cfg["data"], cfg["scale"]), rank, world)
    stamps = []
    sym = ProtoSymbols.fit(ds, n_states=20, n_mix=3, max_jump=2, reg_covar=1e-2,
                           n_iter=cfg["iters"], tol=float("-inf"), progress=False,
                           max_memory=cfg["em_memory"], callback=lambda _: stamps.append(time.perf_counter()))
    dt = per_iteration(stamps)
    K, N, M, D = sym.means.shape
    buf = torch.zeros(stats_numel(K, N, M, D) + world, dtype=torch.float64)
    for _ in range(3):
        dist.all_reduce(buf)
    reps = 20
    t1 = time.perf_counter()
    for _ in range(reps):
        dist.all_reduce(buf)
    t_ar = (time.perf_counter() - t1) / reps
    if rank == 0:
        Path(out).write_text(json.dumps({
            "seconds_per_iteration": dt, "allreduce_seconds": t_ar,
            "allreduce_bytes": sym.meta["distributed"]["allreduce_bytes_per_iteration"],
            "peak_rss_mb": peak_rss_mb()}))
    dist.destroy_process_group()


def dist_worker(cfg) -> dict:
    import tempfile

    import torch.multiprocessing as mp

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rank0.json"
        mp.start_processes(_dist_rank, args=(cfg["ranks"], str(Path(tmp) / "store"), cfg, str(out)),
                           nprocs=cfg["ranks"], join=True, start_method="spawn")
        return json.loads(out.read_text())


def score_worker(cfg) -> dict:
    import torch

    from torchmimesis.symbols import ProtoSymbols

    torch.set_num_threads(cfg["threads"])
    K, N, M, D, T = 9, 20, 3, 32, 60
    g = torch.Generator().manual_seed(0)
    f = dict(dtype=torch.float64)
    A = torch.diag_embed(torch.full((K, N), 0.8, **f)) + torch.diag_embed(torch.full((K, N - 1), 0.2, **f), 1)
    A[:, -1, -1] = 1.0
    pi = torch.zeros(K, N, **f)
    pi[:, 0] = 1.0
    w = torch.full((K, N, M), 1.0 / M, **f)
    mu = 320 + 100 * torch.randn(K, N, M, D, generator=g, **f)
    L = torch.randn(K, N, M, D, D, generator=g, **f) * 0.3
    cov = L @ L.transpose(-1, -2) + 25 * torch.eye(D, **f)
    sym = ProtoSymbols(pi, A, w, mu, cov, [f"s{k}" for k in range(K)], space="image").to(torch.float32)
    B = cfg["n"]
    masks = torch.rand(32, 16, generator=g) > 0.2                        # 32 distinct marker masks
    masks = masks.repeat_interleave(2, dim=1)                              # [32, D]
    x = torch.empty(B, T, D, dtype=torch.float32)
    mask = torch.empty(B, T, D, dtype=torch.bool)
    for i in range(0, B, 10000):                                            # bounded temporaries
        j = min(B, i + 10000)
        x[i:j] = (320 + 100 * torch.randn(j - i, T, D, generator=g)).float()
        mask[i:j] = masks[torch.randint(0, 32, (j - i, T), generator=g)]
    small = 900
    sym.log_likelihood(x[:small], mask[:small])                             # warm-up

    def timed(n, **kw):
        w0, c0 = time.perf_counter(), time.process_time()
        out = sym.log_likelihood(x[:n], mask[:n], **kw)
        return out, time.perf_counter() - w0, time.process_time() - c0

    _, w_a, c_a = timed(small)
    out, w_big, c_big = timed(B, max_memory=cfg["score_memory"])
    assert out.shape == (B, K) and bool(torch.isfinite(out).all())
    _, w_b, c_b = timed(small)                   # again after it: a shared machine's load drifts
    rows = sym._chunk_rows(x, cfg["score_memory"]) or B
    return {"n": B, "seq_per_s_900": 2 * small / (w_a + w_b), "seq_per_s_big": B / w_big,
            "cpu_seq_per_s_900": 2 * small / (c_a + c_b), "cpu_seq_per_s_big": B / c_big,
            "seconds_big": w_big, "peak_rss_mb": peak_rss_mb(), "rows_per_chunk": rows,
            "chunks": -(-B // rows), "input_mb": (x.numel() * 4 + mask.numel()) / 2 ** 20}


WORKERS = {"em": em_worker, "dist": dist_worker, "score": score_worker}


def run_worker(kind: str, cfg: dict) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(cfg.get("threads", 1)))
    proc = subprocess.run([sys.executable, str(HERE), "--worker", kind, "--cfg", json.dumps(cfg)],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"{kind} worker failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- table

def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=None, help="mdb folder (default: the synthetic nine motions)")
    p.add_argument("--quick", action="store_true", help="fewer iterations, 10,000 sequences scored")
    p.add_argument("--em-memory", default="256MB", help="E-step budget (default 256MB)")
    p.add_argument("--score-memory", default=None, help="scoring budget (default: the library's)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--cfg", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        print(json.dumps(WORKERS[a.worker](json.loads(a.cfg))))
        return 0
    iters = 3 if a.quick else 5
    base = {"data": a.data, "iters": iters, "em_memory": a.em_memory, "threads": 1}
    rows = []
    em = {}
    for s in (1, 4, 16):
        em[s] = run_worker("em", {**base, "scale": s})
        rows.append((f"EM {s}x, 1 process x 1 thread", f"{em[s]['seconds_per_iteration']:.3f} s/iter",
                     f"{em[s]['frames']} frames, {em[s]['sequences']} seqs"
                     + ("; target: peak RSS < 2048 MB" if s == 16 else ""), f"{em[s]['peak_rss_mb']:.0f} MB"))
    xs = [em[s]["frames"] for s in (1, 4, 16)]
    ys = [em[s]["seconds_per_iteration"] for s in (1, 4, 16)]
    mx, my = sum(xs) / 3, sum(ys) / 3
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    rows.append(("EM slope", f"{slope * 1e6:.2f} us/frame/iter",
                 f"16x/1x time ratio {ys[2] / ys[0]:.1f} (frames x{xs[2] / xs[0]:.0f})", ""))
    two_threads = run_worker("em", {**base, "scale": 4, "threads": 2})
    two_procs = run_worker("dist", {**base, "scale": 4, "ranks": 2})
    rows.append(("EM 4x, 1 process x 2 threads", f"{two_threads['seconds_per_iteration']:.3f} s/iter", "",
                 f"{two_threads['peak_rss_mb']:.0f} MB"))
    ratio = two_procs["seconds_per_iteration"] / two_threads["seconds_per_iteration"]
    rows.append(("EM 4x, 2 processes x 1 thread", f"{two_procs['seconds_per_iteration']:.3f} s/iter",
                 f"{ratio:.2f}x the 1 process x 2 threads time (target <= 1.3); "
                 f"{two_procs['seconds_per_iteration'] / em[4]['seconds_per_iteration']:.2f}x 1 x 1",
                 f"{two_procs['peak_rss_mb']:.0f} MB (rank 0)"))
    rows.append(("all-reduce of the statistics", f"{two_procs['allreduce_seconds'] * 1e3:.2f} ms",
                 f"{two_procs['allreduce_bytes']} bytes per iteration, any data size", ""))
    compute = em[4]["seconds_per_iteration"]
    for R in (1, 2, 4, 8):
        t = compute / R + (two_procs["allreduce_seconds"] if R > 1 else 0.0)
        rows.append((f"model, {R} rank(s), 4x", f"{t:.3f} s/iter",
                     f"time = compute / R + all-reduce(bytes) = {compute:.3f} / {R}"
                     + (f" + {two_procs['allreduce_seconds'] * 1e3:.2f} ms" if R > 1 else "")
                     + f"; speed-up {compute / t:.2f}", ""))
    n = 10_000 if a.quick else 100_000
    sc = run_worker("score", {"n": n, "threads": 1, "score_memory": a.score_memory})
    rows.append(("scoring 900 x 60, image space", f"{sc['seq_per_s_900']:.0f} seq/s",
                 f"float32, masks; {sc['cpu_seq_per_s_900']:.0f} seq/s of CPU time", ""))
    rows.append((f"scoring {n} x 60, image space", f"{sc['seq_per_s_big']:.0f} seq/s",
                 f"{sc['seq_per_s_big'] / sc['seq_per_s_900'] * 100:.0f} % of the 900 batch (target >= 90); "
                 f"CPU time: {sc['cpu_seq_per_s_big']:.0f} seq/s, "
                 f"{sc['cpu_seq_per_s_big'] / sc['cpu_seq_per_s_900'] * 100:.0f} %; {sc['chunks']} chunks of "
                 f"{sc['rows_per_chunk']}; input {sc['input_mb']:.0f} MB; {sc['seconds_big']:.1f} s",
                 f"{sc['peak_rss_mb']:.0f} MB (target < 2048)"))
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    head = ("row", "time", "notes", "peak RSS")
    w = [max(wi, len(h)) for wi, h in zip(w, head)]
    print(" | ".join(h.ljust(wi) for h, wi in zip(head, w)))
    print("-|-".join("-" * wi for wi in w))
    for r in rows:
        print(" | ".join(c.ljust(wi) for c, wi in zip(r, w)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
