"""Benchmark: marker positions and marker Jacobians per second, pytorch-kinematics vs the fast path.

    python bench/kinematics.py [--device cpu|cuda] [--threads 1] [--repeats R] [--sizes 1 1000 100000]

For each number of configurations (uniform in the joint limits of `Humanoid.default()`, float64):
* positions: `marker_positions(method="pytorch_kinematics")` (forward_kinematics_tensor, frame-major)
  vs `method="fast"` (the plain-torch level-batched FK);
* Jacobians [3K, J]: `marker_jacobian(method="pytorch_kinematics")` (torch.autograd.functional.jacobian
  through pytorch-kinematics), `method="fast"` (forward-mode autograd through the fast FK) and
  `method="analytic"` (joint-axis columns w_j x (p - o_j) from the fast FK's frames).
Rates are configurations per second, the median of `--repeats` runs after one warm-up. The time of
a cell is predicted from the previous size's rate: over --cap seconds it repeats less, and where one
run would exceed --cap it runs on the first n configurations only (shown as "rate (n)").
Keeps under about 2 minutes on a quiet 2-core CPU.
"""
import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from torchmimesis.kinematics import Humanoid  # noqa: E402


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def rate(fn, theta, repeats, device):
    fn(theta[: min(len(theta), 64)])                  # warm-up (functorch / pk first-call costs)
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn(theta)
        _sync(device)
        times.append(time.perf_counter() - t)
    return len(theta) / statistics.median(times), statistics.median(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (default 1: on a shared machine 2 threads made pytorch-kinematics' "
                         "48 backward passes ~150x slower through pool contention; 0 = torch's default)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 1000, 100000])
    ap.add_argument("--cap", type=float, default=4.0,
                    help="seconds per cell (all repeats); slower cells repeat less, then subsample")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    h = Humanoid.default(device=dev)
    lo, hi = h.joint_limits
    g = torch.Generator(device="cpu").manual_seed(a.seed)
    print(f"torchmimesis kinematics benchmark: device={dev} threads={torch.get_num_threads()} "
          f"float64, J={h.n_joints}, K={h.n_markers}, median of {a.repeats} (configurations per second)")
    cols = ["configs", "quantity", "pytorch-kinematics", "fast", "fast/pk", "analytic", "analytic/pk"]
    rows = []
    last = {}                                   # (quantity, method) -> configurations/s at the previous size
    for n in a.sizes:
        theta = (lo.cpu() + (hi - lo).cpu() * torch.rand(n, h.n_joints, generator=g, dtype=torch.float64)).to(dev)
        for qty, methods in (("positions", ("pytorch_kinematics", "fast")),
                             ("jacobian", ("pytorch_kinematics", "fast", "analytic"))):
            res = {}
            for m in methods:
                fn = (lambda t, m=m: h.marker_positions(t, method=m)) if qty == "positions" else \
                     (lambda t, m=m: h.marker_jacobian(t, method=m))
                est = n / last[qty, m] if (qty, m) in last else 0.0      # predicted seconds per run
                n_eff, reps, mark = n, a.repeats, ""
                if est * a.repeats > a.cap:
                    reps = max(1, min(a.repeats, int(a.cap / max(est, 1e-9))))
                    if est > a.cap:                                     # subsample, keep >= 1000
                        n_eff = max(1000, min(n, int(a.cap * last[qty, m] / 1000) * 1000))
                        mark = "*" if n_eff < n else ""
                r, _ = rate(fn, theta[:n_eff], reps, dev)
                last[qty, m] = r
                res[m] = (r, mark, n_eff)
            pk = res["pytorch_kinematics"][0]
            fmt = lambda m: (f"{res[m][0]:,.0f}" if res[m][0] >= 100 else f"{res[m][0]:.1f}") + (f" ({res[m][2]:,})" if res[m][1] else "") if m in res else ""
            rows.append([f"{n:,}", qty, fmt("pytorch_kinematics"), fmt("fast"), f"{res['fast'][0] / pk:.1f}x",
                         fmt("analytic"), f"{res['analytic'][0] / pk:.1f}x" if "analytic" in res else ""])
    w = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    print("| " + " | ".join(c.ljust(w[i]) for i, c in enumerate(cols)) + " |")
    print("|" + "|".join("-" * (x + 2) for x in w) + "|")
    for r in rows:
        print("| " + " | ".join(v.rjust(w[i]) if i != 1 else v.ljust(w[i]) for i, v in enumerate(r)) + " |")
    print(f"(n): measured on the first n configurations, where the full set would take over {a.cap:g} s a run")


if __name__ == "__main__":
    main()
