"""Benchmark: imitating one 2-second sequence per view, after the one-time conversion (CPU).

Prints one table: for each of the paper's three views (and one random view) and each strategy,
the median time of ``Mimesis.imitate`` on a 60-frame observation (pose estimation, then
recognition over all nine symbols and generation) once the view's conversion is cached, split
into its pose part, the recognition + generation of the kept pose, and the rest (mostly the
mirrored-pose hypothesis: its static-marker refinement, its bag-of-frames screen on every 4th
frame and, if it passes, its full scoring, which is never decoded unless it wins), plus the
one-time costs (joint -> Cartesian conversion of the symbols; on the first call of a view, every
conversion it needs: the view, its mirror where plausible, the screen's ray space for Strategy II,
and the visibility models, which the strategies share, so I pays them first). The mirror column
says what became of the mirrored pose: '-' (it does not reproject the static markers about as
well), 'screened' (dropped by the screen), 'scored' (scored in full, lost) or 'chosen'.

A second table gives the first call on views never seen before (``--new-views`` random views
per strategy, one sequence each): the median time of that first ``imitate`` beside the same
sequence's second (cached-view) call, wall clock and process time, and where the median first
call's time goes: the pose, the view conversions (every view the call needs: the kept pose's,
the mirror's where plausible, Strategy II's ray-space screen), their visibility models (the
mirror's only where its screen needs them), and the rest (the mirrored pose's refinement,
scoring with the new views' per-mask factors, the screen, decoding); 'views': the views it
converted. A list splits the process times by the way the pose was found, and a last table says
where the same first calls' process time goes, function by function (each part's own time).

Run:  python bench/mimesis.py [--repeats 7] [--noise-px 1] [--threads 1] [--new-views 9]
The symbols are the bundled synthetic ones when present (else trained: about 20 s).
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch


def _mirror_state(d: dict) -> str:
    """What happened to the mirrored pose: '-' (implausible), 'screened' (dropped by the screen),
    'scored' (scored in full, lost) or 'chosen'."""
    if d.get("pose_mirror_chosen"):
        return "chosen"
    if d.get("pose_mirror_screened_out"):
        return "screened"
    return "scored" if d.get("pose_mirror_tried") else "-"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--noise-px", type=float, default=1.0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--frames", type=int, default=60, help="frames per sequence (default 60 = 2 s at 30 Hz)")
    ap.add_argument("--no-mirror", action="store_true",
                    help="skip the mirrored-pose hypotheses (pose_hypotheses=False)")
    ap.add_argument("--conversion", default="unscented", choices=["jacobian", "unscented", "monte_carlo"],
                    help="joint -> Cartesian conversion (default unscented, as simulate)")
    ap.add_argument("--new-views", type=int, default=9,
                    help="fresh random views per strategy for the first-call table (default 9; 0: skip)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from torchmimesis.camera import Camera
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.mimesis import Mimesis
    from torchmimesis.occlusion import observe
    from torchmimesis.training import BUNDLED_CONFIG, bundled_config, load_dataset, load_or_train, split_dataset
    from torchmimesis.viewpoints import paper_views, random_views

    h = Humanoid.default()
    cam = Camera.default()
    ds = load_dataset(None)
    train, test = split_dataset(ds, BUNDLED_CONFIG["train_fraction"], seed=BUNDLED_CONFIG["split_seed"])
    symbols, source = load_or_train(bundled_config(train), train, progress=False)
    t0 = time.perf_counter()
    mim = Mimesis(symbols, h, cam, noise_px=args.noise_px, conversion=args.conversion,
                  pose_hypotheses=not args.no_mirror)
    t_cart = time.perf_counter() - t0
    th = next(s for s in test["kick"] if s.shape[0] >= args.frames)[: args.frames]
    views = list(paper_views()) + list(random_views(1, h, cam, seed=1))
    names = ["paper 1", "paper 2", "paper 3", "random"]
    g = torch.Generator().manual_seed(0)
    rows = []
    for vname, T in zip(names, views):
        uv, vis = observe(h, th, T, cam, noise_px=args.noise_px, generator=g)
        for strat in ("I", "II", "ray"):
            mim.views.drop_views()
            c0 = mim.seconds_converting
            t1 = time.perf_counter()
            r = mim.imitate(uv, vis, strategy=strat)  # cache miss: converts the view (and its mirror)
            t_first = time.perf_counter() - t1
            conv = mim.seconds_converting - c0
            tot, pose, rec = [], [], []
            for _ in range(args.repeats):
                t1 = time.perf_counter()
                r = mim.imitate(uv, vis, strategy=strat)
                tot.append(time.perf_counter() - t1)
                pose.append(r.diagnostics["seconds_pose"])
                rec.append(r.diagnostics["seconds_recognition_generation"])
            hit = r.diagnostics["cache_hit"]
            other = [a - b - c for a, b, c in zip(tot, pose, rec)]
            rows.append((vname, strat, 1e3 * statistics.median(tot), 1e3 * statistics.median(pose),
                         1e3 * statistics.median(rec), 1e3 * statistics.median(other), 1e3 * conv, 1e3 * t_first,
                         hit, r.label, _mirror_state(r.diagnostics)))
    print(f"symbols: {len(symbols.names)} x {symbols.n_states} states x {symbols.n_mix} mixtures ({source}); "
          f"one-time joint->Cartesian conversion ({args.conversion}) {1e3 * t_cart:.0f} ms; {args.frames} frames, "
          f"noise {args.noise_px:g} px, {args.threads} thread(s), median of {args.repeats}, "
          f"mirrored-pose hypotheses {'off' if args.no_mirror else 'on'}")
    vt = []
    for _ in range(5):
        t1 = time.perf_counter()
        mim.views.compute_visibility_model(views[2])  # the occlusion tests of every Gaussian's samples, one view
        vt.append(time.perf_counter() - t1)
    print(f"visibility model of one view ({mim.visibility_samples} samples x {symbols.n_states * symbols.n_mix * len(symbols.names)} "
          f"Gaussians, paper view 3): {1e3 * statistics.median(vt):.0f} ms (median of 5)")
    head = (f"{'view':<9}{'strategy':<9}{'imitate ms':>11}{'pose ms':>9}{'recog+gen ms':>13}{'mirror+rest':>12}"
            f"{'conv ms':>9}{'1st call ms':>12}{'cached':>8}{'mirror':>10}  label")
    print(head)
    print("-" * len(head))
    for v, s, a, b, c, o, d, e, hit, lab, mir in rows:
        print(f"{v:<9}{s:<9}{a:>11.1f}{b:>9.1f}{c:>13.1f}{o:>12.1f}{d:>9.1f}{e:>12.1f}{str(hit):>8}"
              f"{mir:>10}  {lab}")
    if args.new_views > 0:
        _new_views(mim, h, cam, th, args)


def _new_views(mim, h, cam, th, args):
    """The first call on never-seen views, beside the cached-view call of the same sequence."""
    from torchmimesis.occlusion import observe
    from torchmimesis.viewpoints import random_views

    med = statistics.median
    g = torch.Generator().manual_seed(1)
    views = random_views(3 * args.new_views, h, cam, seed=101)
    print(f"\nfirst call on a new view: {args.new_views} fresh random views per strategy: the median first call "
          f"(and its parts), the median cached-view call, ms; 'cpu': the same calls' process time (what one "
          f"core spends on them, which a shared machine does not inflate as much as the wall clock)")
    head = (f"{'strategy':<9}{'1st call ms':>12}{'cached ms':>10}{'1st cpu':>9}{'cached cpu':>11}{'pose':>8}"
            f"{'conversion':>11}{'visibility':>11}{'rest':>8}{'views':>7}")
    print(head)
    print("-" * len(head))
    by_pose = {}
    split = _Split()
    for j, strat in enumerate(("I", "II", "ray")):
        cols = [[] for _ in range(9)]
        for T in views[j * args.new_views:(j + 1) * args.new_views]:
            uv, vis = observe(h, th, T, cam, noise_px=args.noise_px, generator=g)
            vc = mim.views
            c0, v0, m0 = vc.seconds_converting, vc.seconds_visibility, vc.misses
            split.on = strat
            t1, p1 = time.perf_counter(), time.process_time()
            r = mim.imitate(uv, vis, strategy=strat)
            first, first_cpu = time.perf_counter() - t1, time.process_time() - p1
            split.on = None
            split.total[strat] = split.total.get(strat, 0.0) + first_cpu
            conv, visib = vc.seconds_converting - c0, vc.seconds_visibility - v0
            t1, p1 = time.perf_counter(), time.process_time()
            mim.imitate(uv, vis, strategy=strat)
            cached, cached_cpu = time.perf_counter() - t1, time.process_time() - p1
            pose = r.diagnostics["seconds_pose"]
            for col, val in zip(cols, (first, cached, first_cpu, cached_cpu, pose, conv - visib, visib,
                                       first - pose - conv, vc.misses - m0)):
                col.append(val)
            how = r.diagnostics.get("pose_solver", r.diagnostics.get("pose_method", "?"))
            by_pose.setdefault((strat, how), []).append((first_cpu, cached_cpu))
        # the breakdown of the call with the median first-call time (so its parts add up)
        i = sorted(range(len(cols[0])), key=cols[0].__getitem__)[len(cols[0]) // 2]
        c, fc, cc = med(cols[1]), med(cols[2]), med(cols[3])
        f, _, _, _, p, cv, vi, rest, nv = (col[i] for col in cols)
        print(f"{strat:<9}{1e3 * f:>12.1f}{1e3 * c:>10.1f}{1e3 * fc:>9.1f}{1e3 * cc:>11.1f}{1e3 * p:>8.1f}"
              f"{1e3 * cv:>11.1f}{1e3 * vi:>11.1f}{1e3 * rest:>8.1f}{nv:>7.0f}")
    print("\nby the way the pose was found (planar: four or more static markers seen; three_marker: the same three "
          "in every usable frame, solved once on their averaged pixels; static_markers: the per-frame relaxation "
          "and Levenberg-Marquardt of estimate_pose; whole_body: the visible limb markers under the symbols): "
          "median cpu ms, first / cached call")
    for (strat, how), v in sorted(by_pose.items()):
        print(f"  {strat:<4}{how:<15}{len(v):>3} views  {1e3 * med(a for a, _ in v):7.1f} / {1e3 * med(b for _, b in v):6.1f}")
    split.restore()
    print("\nwhere a first call's process time goes (the same first calls, mean cpu ms per call and share; each "
          "part without the parts it calls): pose (the static-marker pose and the mirrored pose's refinement), "
          "conversion (the views' moments), states (Strategy II's bound from its best states, converted alone), "
          "visibility (the visibility model), scorer (each view's GaussianScorer: Cholesky, precision), masks "
          "(its per-mask factors), decoding, rest (scoring, the forward pass, the screen, bookkeeping)")
    names = [part for _, _, part in _Split.PARTS] + ["rest"]
    head = f"{'strategy':<9}{'1st cpu':>9}" + "".join(f"{n:>13}" for n in names)
    print(head)
    print("-" * len(head))
    for strat in ("I", "II", "ray"):
        tot = split.total[strat]
        parts = [split.acc.get((strat, n), 0.0) for n in names[:-1]]
        parts.append(tot - sum(parts))
        k = args.new_views
        print(f"{strat:<9}{1e3 * tot / k:>9.1f}" + "".join(f"{1e3 * v / k:>7.1f} {100 * v / tot:>3.0f}% " for v in parts))


class _Split:
    """Process time spent in some functions while ``on`` holds a strategy, each function's own
    (the time of the wrapped functions it calls is theirs), keyed ``(strategy, part)``."""

    PARTS = [("torchmimesis.mimesis:Mimesis", "estimate_poses", "pose"),
             ("torchmimesis.view_conversion", "view_emissions", "conversion"),
             ("torchmimesis.view:ViewCache", "state_model", "states"),
             ("torchmimesis.view:ViewCache", "compute_visibility_model", "visibility"),
             ("torchmimesis.gaussian_scorer:GaussianScorer", "__init__", "scorer"),
             ("torchmimesis.gaussian_scorer:GaussianScorer", "_mask_factors", "masks"),
             ("torchmimesis.decode:Decoder", "forward", "decoding")]

    def __init__(self):
        import importlib

        self.on, self.acc, self.total, self._stack, self._saved = None, {}, {}, [], []
        for where, name, part in self.PARTS:
            mod, _, cls = where.partition(":")
            owner = importlib.import_module(mod)
            owner = getattr(owner, cls) if cls else owner
            self._saved.append((owner, name, owner.__dict__[name] if cls else getattr(owner, name)))
            setattr(owner, name, self._wrap(getattr(owner, name), part))

    def _wrap(self, f, part):
        import functools

        @functools.wraps(f)
        def timed(*a, **k):
            if self.on is None:
                return f(*a, **k)
            t0 = time.process_time()
            self._stack.append(0.0)
            try:
                return f(*a, **k)
            finally:
                dt = time.process_time() - t0
                key = (self.on, part)
                self.acc[key] = self.acc.get(key, 0.0) + dt - self._stack.pop()
                if self._stack:
                    self._stack[-1] += dt
        return timed

    def restore(self):
        for owner, name, f in self._saved:
            setattr(owner, name, f)


if __name__ == "__main__":
    main()
