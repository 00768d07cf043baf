"""Benchmark: the deployment recognizers (torchmimesis.export) beside the library's eager stages.

    python bench/export.py                 # full run
    python bench/export.py --quick         # one repeat, fewer streamed frames and test sequences
    python bench/export.py --device cuda   # on a GPU (the card is named in the table)

One table, every row measured in the same run (median of --repeats after two warm-up calls),
the bundled symbols (9 symbols x 20 states x 3 mixtures), float32:

- Scoring 900 sequences x 60 frames: eager ``ProtoSymbols.log_likelihood`` (the reference) beside
  the JointRecognizer as a module, as the loaded ``.pt2`` program and as the loaded TorchScript
  ``.pt``; then the 2D observations of the same motions seen from the paper's first view
  (self-occlusion hides markers): the library's view path (the cached view model's scorer and
  the forward pass) beside the ViewRecognizer forms.
- The CameraRecognizer (the view an input, converted inside the graph; module, .pt and .pt2)
  beside a ViewRecognizer whose conversion is cached, on 64 of the sequences of one view.
- Streaming: one frame (B = 1) through the StreamingRecognizer (.pt2 and .pt) on one thread,
  p50 / p99 per frame, fully observed and with 3 joint angles hidden.
- Online recognition at the paper's views: for each held-out test sequence, the first frame
  from which the final label is the top score and stays so; the median per motion (frames, and
  the fraction of the sequence).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from emissions import median_time, sync  # noqa: E402  (bench/emissions.py, beside this file)

from torchmimesis import export as ex  # noqa: E402
from torchmimesis.camera import Camera  # noqa: E402
from torchmimesis.inference import log_likelihood  # noqa: E402
from torchmimesis.kinematics import Humanoid  # noqa: E402
from torchmimesis.mimesis import Mimesis  # noqa: E402
from torchmimesis.occlusion import observe  # noqa: E402
from torchmimesis.symbols import ProtoSymbols  # noqa: E402
from torchmimesis.training import bundled_symbols_path, load_dataset, split_dataset  # noqa: E402
from torchmimesis.viewpoints import paper_views  # noqa: E402


def timed(fn, repeats, device):
    """Median seconds of ``fn()`` over ``repeats`` runs after two warm-up calls, without autograd:
    a loaded TorchScript file profiles its first call and optimizes its graph during the second
    (about 0.3 s for the joint recognizer), so only the third call on shows its steady speed."""
    with torch.no_grad():
        fn()
        return median_time(fn, device, repeats)


def first_calls(fn, device, n=2):
    """Seconds of each of the first ``n`` calls of ``fn()`` (a fresh loaded file's warm-up)."""
    out = []
    with torch.no_grad():
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            sync(device)
            out.append(time.perf_counter() - t0)
    return out


def batch_900x60(test: dict, train: dict, B=900, T=60, seed=0):
    """900 joint-angle sequences of 60 frames: the patterns cycled, cropped or padded at their
    last frame, with a little noise so no two are equal."""
    pats = [p for d in (train, test) for k in d for p in d[k]]
    g = torch.Generator().manual_seed(seed)
    out = torch.empty(B, T, pats[0].shape[1], dtype=torch.float64)
    for b in range(B):
        p = pats[b % len(pats)]
        idx = torch.arange(T).clamp(max=p.shape[0] - 1)
        out[b] = p[idx] + 0.01 * torch.randn(T, p.shape[1], generator=g, dtype=torch.float64)
    return out


def observe_batch(theta, T_CD, h, cam):
    B, T, _ = theta.shape
    uv = torch.zeros(B, T, h.n_markers, 2, dtype=torch.float64)
    vis = torch.zeros(B, T, h.n_markers, dtype=torch.bool)
    for b in range(B):
        u, v = observe(h, theta[b], T_CD, cam)
        uv[b], vis[b] = torch.nan_to_num(u), v
    return uv, vis


def save_load(module, path, fmt, example=None):
    p, _ = ex.save(module, path, format=fmt, example=example)
    return ex.load(p)[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=None)
    a = ap.parse_args(argv)
    dev = torch.device(a.device)
    reps = a.repeats or (1 if a.quick else 3)
    card = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
    tmp = Path(tempfile.mkdtemp(prefix="bench_export_"))
    rows = []

    print(f"# bench/export.py on {card}, torch {torch.__version__} (on a shared machine the ratios matter, not the times)")
    print(f"{'what':<66} {'seconds':>10} {'ratio':>8}  note", flush=True)

    def row(what, sec, ref=None, note=""):
        rows.append((what, sec, None if ref is None else ref / sec, note))
        r = "" if ref is None else f"{ref / sec:8.2f}"
        print(f"{what:<66} {sec:10.4f} {r:>8}  {note}", flush=True)

    syms64 = ProtoSymbols.load(bundled_symbols_path())
    syms = ProtoSymbols.load(bundled_symbols_path(), dtype=torch.float32).to(dev)
    data = load_dataset(None)
    train, test = split_dataset(data, 2.0 / 3.0, seed=0)
    theta = batch_900x60(test, train)
    x = theta.float().to(dev)
    mask = torch.ones(x.shape, dtype=torch.bool, device=dev)
    L = torch.full((x.shape[0],), x.shape[1], dtype=torch.long, device=dev)

    # -- joint space, 900 x 60
    t_ref = timed(lambda: syms.log_likelihood(x, mask, L), reps, dev)
    row("eager ProtoSymbols.log_likelihood, 900x60 joint", t_ref, t_ref)
    joint = ex.JointRecognizer(syms, dtype=torch.float32)
    row("JointRecognizer module (eager)", timed(lambda: joint(x, mask, L), reps, dev), t_ref)
    for fmt in ("export", "torchscript"):
        m = save_load(joint.cpu(), tmp / f"joint{ex.FORMATS[fmt]}", fmt).to(dev) if dev.type == "cpu" else None
        if m is None:  # a .pt2 program keeps the device it was exported on: export on the device
            m = save_load(joint.to(dev), tmp / f"joint{ex.FORMATS[fmt]}", fmt,
                          tuple(t.to(dev) for t in ex.example_inputs(joint)))
        c1, c2 = first_calls(lambda: m(x, mask, L), dev)
        row(f"JointRecognizer {ex.FORMATS[fmt]}", timed(lambda: m(x, mask, L), reps, dev), t_ref,
            f"first two calls {c1:.3f} / {c2:.3f} s")

    # -- 2D markers at the paper's first view, 900 x 60
    h, cam = Humanoid.default(), Camera.default()
    views = paper_views()
    T0 = views[0]
    uv, vis = observe_batch(theta, T0, h, cam)
    mim = Mimesis(syms64, h, cam)
    view, _, _ = mim.view(T0, "I")
    xs, ms = view.select(*mim.observation_features(uv, vis, "I"))
    hidden = float((~vis).float().mean())
    uvf, visd = uv.float().to(dev), vis.to(dev)
    vsyms = view.symbols.to(torch.float32).to(dev)
    xsf, msd = xs.float().to(dev), ms.to(dev)
    t_vref = timed(lambda: vsyms.log_likelihood(xsf, msd, L), reps, dev)
    row(f"eager ProtoSymbols.log_likelihood, 900x60 image ({100 * hidden:.0f}% hidden)", t_vref, t_vref)
    cached = [view.to(dev)]

    def library_view():
        _, lb = cached[0](xs.to(dev), ms.to(dev), L)
        return log_likelihood(lb, mim.log_pi.to(dev), mim.log_A.to(dev), L)
    row("library view path (cached view model + forward), float64", timed(library_view, reps, dev), t_vref)
    vr = ex.ViewRecognizer(syms64, h, cam, T0, "I", dtype=torch.float32)
    row("ViewRecognizer module (eager)", timed(lambda: vr.to(dev)(uvf, visd, L), reps, dev), t_vref)
    vpt = save_load(vr.cpu(), tmp / "view.pt", "torchscript").to(dev)
    row("ViewRecognizer .pt", timed(lambda: vpt(uvf, visd, L), reps, dev), t_vref)
    vpt2 = save_load(vr.cpu(), tmp / "view.pt2", "export")
    if dev.type == "cpu":
        row("ViewRecognizer .pt2", timed(lambda: vpt2(uvf, visd, L), reps, dev), t_vref)

    # -- camera recognizer vs a cached view, 64 sequences
    nb = 64
    mim_u = Mimesis(syms64, h, cam, conversion="unscented", visibility_evidence=False)
    T_key = mim_u.views.key_matrix(mim_u.views.key(T0))
    vr_u = ex.ViewRecognizer(syms64, h, cam, T0, "I", dtype=torch.float32, conversion="unscented",
                             visibility_evidence=False).to(dev)
    cr = ex.CameraRecognizer(syms64, h, cam, "I", dtype=torch.float32, visibility_evidence=False).to(dev)
    Tb = T_key.float().expand(nb, 4, 4).contiguous().to(dev)
    t_view = timed(lambda: vr_u(uvf[:nb], visd[:nb], L[:nb]), reps, dev)
    row(f"ViewRecognizer (cached conversion), {nb}x60", t_view, t_view)
    row("CameraRecognizer module (view converted in the graph)", timed(lambda: cr(uvf[:nb], visd[:nb], L[:nb], Tb),
                                                                       reps, dev), t_view)
    cpt = save_load(cr.cpu(), tmp / "camera.pt", "torchscript",
                    (uvf[:2].cpu(), visd[:2].cpu(), L[:2].cpu(), Tb[:2].cpu())).to(dev)
    row("CameraRecognizer .pt", timed(lambda: cpt(uvf[:nb], visd[:nb], L[:nb], Tb), reps, dev), t_view)
    ex2 = (uvf[:2, :3], visd[:2, :3], L[:2].clamp(max=3), Tb[:2])  # a .pt2 keeps the device it was exported on
    cpt2 = save_load(cr.to(dev), tmp / "camera.pt2", "export", tuple(t.to(dev) for t in ex2))
    row("CameraRecognizer .pt2 (the distinct views found in the graph)",
        timed(lambda: cpt2(uvf[:nb], visd[:nb], L[:nb], Tb), reps, dev), t_view)

    # -- streaming, one frame, B = 1, one thread
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    st = ex.StreamingRecognizer(syms, dtype=torch.float32)
    lat = {}
    n_frames = 200 if a.quick else 1000
    for fmt in ("export", "torchscript"):
        m = save_load(st.cpu(), tmp / f"stream{ex.FORMATS[fmt]}", fmt)
        for hidden in (0, 3):  # a fully observed frame, and one with 3 of the 20 joint angles hidden
            state = st.init_state(1)
            xt, mt = x[:1].cpu(), mask[:1].cpu().clone()
            mt[..., :hidden] = False
            ts = []
            with torch.no_grad():
                for i in range(n_frames + 20):
                    t0 = time.perf_counter()
                    _, state = m(xt[:, i % 60], mt[:, i % 60], state)
                    ts.append(time.perf_counter() - t0)
            ts = sorted(ts[20:])
            lat[fmt, hidden] = (ts[len(ts) // 2], ts[int(0.99 * (len(ts) - 1))])
            what = "one frame" if hidden == 0 else f"one frame, {hidden} dims hidden"
            print(f"StreamingRecognizer {ex.FORMATS[fmt]:<4} {what}, B=1, 1 thread: p50 "
                  f"{1e3 * lat[fmt, hidden][0]:.3f} ms, p99 {1e3 * lat[fmt, hidden][1]:.3f} ms ({n_frames} frames)",
                  flush=True)
    torch.set_num_threads(threads)

    # -- online recognition at the paper's views (Strategy I, StreamingViewRecognizer eager)
    online = {}
    for vi in range(3):
        sv = ex.StreamingViewRecognizer(syms64, h, cam, views[vi], "I", dtype=torch.float32)
        names = sv.names
        for label in test:
            for p in (test[label][:2] if a.quick else test[label]):
                u, v = observe(h, p, views[vi], cam)
                state = sv.init_state(1)
                tops = []
                with torch.no_grad():
                    for t in range(p.shape[0]):
                        sc, state = sv(torch.nan_to_num(u[t:t + 1]).float(), v[t:t + 1], state)
                        tops.append(int(sc.argmax()))
                final = tops[-1]
                first = len(tops)
                while first > 0 and tops[first - 1] == final:
                    first -= 1
                online.setdefault(label, []).append((first + 1, (first + 1) / len(tops), names[final] == label))

    print("ratio: reference time / this row's time (> 1: faster than the reference, the first row of each block)")
    print("\nonline recognition, paper views, Strategy I: frames until the final label is top and stays")
    print(f"{'motion':<14} {'n':>3} {'median frames':>14} {'median fraction':>16} {'final correct':>14}")
    for label, items in online.items():
        fr = statistics.median(i[0] for i in items)
        frac = statistics.median(i[1] for i in items)
        ok = sum(i[2] for i in items) / len(items)
        print(f"{label:<14} {len(items):>3} {fr:>14.0f} {frac:>16.2f} {100 * ok:>13.0f}%")


if __name__ == "__main__":
    main()
