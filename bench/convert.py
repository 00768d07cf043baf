"""Accuracy and cost of the proto-symbol conversions (convert.py, projection.py): a table.

For the Gaussians of a few small trained symbols (``torchmimesis.synthetic.synthetic_motions()`` when
present, else the real 20-DOF motions of the mdb folder, else random SPD covariances of the
paper's size), rescaled to 1x and 3x the paper's joint covariance (0.015 rad^2 per joint on average, correlations kept), the
three propagation methods are compared with a plain Monte Carlo reference of 100,000 particles
per Gaussian in the {D} marker space and, for one of the paper's views, in the image (pixels),
in the spherical angles of eq 8 and in the ray form (x/z, y/z):

* mean error: RMS over the dimensions (mm in {D}, px in the image, mrad for angles / slopes),
* covariance and cross-covariance Cov(theta, x) error: ||S - S_ref||_F / ||S_ref||_F,

each the median over the Gaussians. The reference's own error is estimated from its two halves
(``ref noise``: |half_1 - half_2| / 2 ~ one standard error of the full reference).
Then the cost on a paper-size set (9 symbols x 20 states x 3 components = 540 Gaussians):
``to_cartesian`` per method and the time of a new view from the cartesian set (with the particle
cache, and for Monte Carlo also without it).

    python bench/convert.py            # full run (a few minutes on 2 shared cores)
    python bench/convert.py --quick    # 20,000-particle reference, fewer Gaussians
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from torchmimesis import convert as cv
from torchmimesis import marker_maps
from torchmimesis import propagate as pg
from torchmimesis.camera import Camera
from torchmimesis.kinematics import Humanoid

PAPER_VAR = 0.015
MDB = Path(__file__).resolve().parents[2] / "shared" / "data" / "mdb"


# --------------------------------------------------------------------------------------------
# symbols
# --------------------------------------------------------------------------------------------

def trained_symbols(n_states, n_mix, seed):
    """(ProtoSymbols in joint space, source description)."""
    from torchmimesis.symbols import ProtoSymbols
    data, source = None, None
    try:
        from torchmimesis.synthetic import synthetic_motions
        data, source = synthetic_motions(seed=seed), "synthetic_motions()"
    except (ImportError, AttributeError):
        pass
    if data is None and MDB.is_dir():
        from torchmimesis.data import load_motion_dir
        data, source = load_motion_dir(MDB), f"mdb ({MDB})"
    if data is None:
        return None, "none"
    names = [n for n in ("walk", "ashibum", "punch", "squat", "kick") if n in data][:3] or list(data)[:3]
    sub = {n: data[n] for n in names}
    sym = ProtoSymbols.fit(sub, n_states=n_states, n_mix=n_mix, n_iter=10, seed=seed, progress=False)
    return sym, f"{source}: {', '.join(names)}, N={n_states}, M={n_mix}"


def random_symbols(K, N, M, J, seed, var=PAPER_VAR):
    from torchmimesis.symbols import ProtoSymbols
    g = torch.Generator().manual_seed(seed)
    h = Humanoid.default()
    lo, hi = h.joint_limits
    lo, hi = lo.clamp(-1.2, 1.2), hi.clamp(-1.2, 1.2)
    means = lo + (hi - lo) * (0.25 + 0.5 * torch.rand(K, N, M, J, generator=g, dtype=torch.float64))
    A = torch.randn(K, N, M, J, J, generator=g, dtype=torch.float64)
    C = A @ A.mT / J + 0.3 * torch.eye(J, dtype=torch.float64)
    C = C * (var / C.diagonal(dim1=-2, dim2=-1).mean(-1)[..., None, None])
    f = dict(dtype=torch.float64)
    return ProtoSymbols(torch.full((K, N), 1.0 / N, **f), torch.full((K, N, N), 1.0 / N, **f),
                        torch.full((K, N, M), 1.0 / M, **f), means, C, [f"r{k}" for k in range(K)])


def rescaled(sym, var):
    """Same means and correlations, covariances scaled so the mean joint variance is ``var``."""
    C = sym.covars
    C = C * (var / C.diagonal(dim1=-2, dim2=-1).mean(-1)[..., None, None])
    return sym.with_emissions(means=sym.means, covars=C, space="joint")


# --------------------------------------------------------------------------------------------
# the reference
# --------------------------------------------------------------------------------------------

def spaces_of(x_D, views, camera, lon_refs):
    """x_D [g, S, 48] -> {space: [g, S, D']} for {D} and, per view, image / spherical angles (rho
    dropped: it is missing in Strategy II) / ray."""
    out = {"D": x_D}
    for (vname, T), lon_ref in zip(views, lon_refs):
        x_C = marker_maps._rigid_points(T, x_D)
        out[f"{vname} image"] = camera.project(x_C.unflatten(-1, (16, 3))).flatten(-2)
        sph = marker_maps.markers_to_spherical(x_C, lon_ref[:, None, :]).unflatten(-1, (16, 3))
        out[f"{vname} spherical"] = sph[..., 1:].flatten(-2)
        out[f"{vname} ray"] = marker_maps.markers_to_ray(x_C)
    return out


def reference(sym, humanoid, views, camera, n, seed, chunk=1 << 15):
    """Plain Monte Carlo, Gaussian by Gaussian: {part: {space: (mu, Sigma, cross)}} for the full
    reference ("full") and its two halves ("h1", "h2")."""
    m, C = sym.means.reshape(-1, 20), sym.covars.reshape(-1, 20, 20)
    gen = torch.Generator().manual_seed(seed)
    fk = lambda t: humanoid.marker_positions(t).flatten(-2)  # noqa: E731
    acc = {"full": {}, "h1": {}, "h2": {}}
    for g in range(m.shape[0]):
        theta = pg.sample_gaussians(m[g:g + 1], C[g:g + 1], n, gen, moment_match=False)
        x = pg._map_chunked(fk, theta[0], chunk)[None]
        x0 = fk(m[g:g + 1])
        lon_refs = [marker_maps.markers_to_spherical(marker_maps._rigid_points(T, x0)).unflatten(-1, (16, 3))[..., 1]
                    for _, T in views]
        ys = spaces_of(x, views, camera, lon_refs)
        for part, sl in (("full", slice(None)), ("h1", slice(0, n // 2)), ("h2", slice(n // 2, None))):
            for sp, y in ys.items():
                acc[part].setdefault(sp, []).append(pg.weighted_moments(theta[:, sl], y[:, sl]))
    return {part: {sp: tuple(torch.cat([t[i] for t in lst]) for i in range(3)) for sp, lst in d.items()}
            for part, d in acc.items()}


# --------------------------------------------------------------------------------------------
# the methods under test (the real conversion API)
# --------------------------------------------------------------------------------------------

def converted(sym, humanoid, views, camera, method, n=None, seed=0, **kw):
    """{space: (mu, Sigma, cross)} through the real API: to_cartesian once, then every view from
    the cartesian set (transform + to_image / to_spherical)."""
    gen = torch.Generator().manual_seed(seed)
    cart = cv.symbols_to_cartesian(sym, humanoid, method, n_samples=n or 1000, generator=gen, **kw)
    G = cart.means[..., 0].numel()

    def flat(s, keep=None):
        D = s.means.shape[-1]
        mu, S, c = s.means.reshape(G, D), s.covars.reshape(G, D, D), s.cross_covars.reshape(G, 20, D)
        if keep is not None:
            mu, S, c = mu[:, keep], S[:, keep][:, :, keep], c[:, :, keep]
        return mu, S, c
    ang = torch.tensor([d for d in range(48) if d % 3], dtype=torch.long)
    out = {"D": flat(cart)}
    for vname, T in views:
        cam = cv.symbols_transform(cart, T)
        out[f"{vname} image"] = flat(cv.symbols_to_image(cam, camera))
        out[f"{vname} spherical"] = flat(cv.symbols_to_spherical(cam, "spherical"), ang)
        out[f"{vname} ray"] = flat(cv.symbols_to_spherical(cam, "ray"))
    return out


UNITS = {"D": (1e3, "mm"), "image": (1.0, "px"), "spherical": (1e3, "mrad"), "ray": (1e3, "mrad")}


def unit(sp):
    return UNITS[sp.split()[-1]]


def errors(est, ref):
    """(mean RMS error in the space's unit, cov rel error, cross rel error), medians over Gaussians."""
    res = {}
    for sp, (mu, S, c) in est.items():
        rmu, rS, rc = ref[sp]
        scale = unit(sp)[0]
        e_mu = ((mu - rmu) ** 2).mean(-1).sqrt() * scale
        e_S = (S - rS).norm(dim=(-2, -1)) / rS.norm(dim=(-2, -1))
        e_c = (c - rc).norm(dim=(-2, -1)) / rc.norm(dim=(-2, -1))
        res[sp] = tuple(float(x.median()) for x in (e_mu, e_S, e_c))
    return res


def timed(fn, repeats):
    ts = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


# --------------------------------------------------------------------------------------------

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20,000-particle reference, fewer Gaussians")
    ap.add_argument("--ref-samples", type=int, default=None, help="reference particles (default 100,000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats (median)")
    ap.add_argument("--no-timing", action="store_true", help="skip the cost table")
    ap.add_argument("--timing-only", action="store_true", help="only the cost table")
    args = ap.parse_args(argv)
    torch.manual_seed(args.seed)
    n_ref = args.ref_samples or (20_000 if args.quick else 100_000)
    h = Humanoid.default()
    cam = Camera.default()
    from torchmimesis.rigid import PAPER_VIEWS, pose_to_matrix
    chest_h = float(h.static_marker_positions()[1, 2])
    views = [("v1", pose_to_matrix(torch.tensor(PAPER_VIEWS[0], dtype=torch.float64))),
             ("vc", pose_to_matrix(torch.tensor((0.0, chest_h, 2.5, 0.0, 0.0, 0.0), dtype=torch.float64)))]

    t0 = time.perf_counter()
    N, M = (3, 2) if args.quick else (4, 2)
    sym, source = trained_symbols(N, M, args.seed)
    if sym is None:
        sym, source = random_symbols(3, N, M, 20, args.seed), "random SPD (no motion data found)"
    G = sym.means[..., 0].numel()
    native = float(sym.covars.diagonal(dim1=-2, dim2=-1).mean())
    print(f"# torchmimesis bench/convert.py  (torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"CPU shared with other jobs)")
    print(f"symbols: {source}; G = {G} Gaussians (trained mean joint variance {native:.4f} rad^2, "
          f"rescaled to 1x / 3x of {PAPER_VAR}); reference: plain MC, {n_ref:,} particles per Gaussian; "
          f"trained in {time.perf_counter() - t0:.1f} s")
    print(f"views: v1 = PAPER_VIEWS[0] {PAPER_VIEWS[0]}; vc = facing the camera 2.5 m away, optical axis "
          f"through the (static) chest marker: markers near the image centre, where eq 8's longitude is "
          f"ill-conditioned")
    print("errors: mean = RMS over the dims (mm / px / mrad), cov and cross = ||S - S_ref||_F / ||S_ref||_F; "
          "medians over the Gaussians")

    rows = []
    for mult in (() if args.timing_only else (1, 3)):
        s = rescaled(sym, mult * PAPER_VAR)
        ref = reference(s, h, views, cam, n_ref, args.seed + 100)
        noise = errors(ref["h1"], ref["h2"])
        rows.append((mult, "ref noise (|h1-h2|/2)", {sp: tuple(v / 2 for v in e) for sp, e in noise.items()}))
        cases = [("jacobian", dict(method="jacobian")),
                 ("unscented k=3-J", dict(method="unscented")),
                 ("unscented k=0", dict(method="unscented", kappa=0.0))]
        for n in (100, 1000, 10_000):
            cases.append((f"MC plain nS={n:,}", dict(method="monte_carlo", n=n, moment_match=False)))
            cases.append((f"MC matched nS={n:,}", dict(method="monte_carlo", n=n, moment_match=True)))
        for name, kw in cases:
            method = kw.pop("method")
            n = kw.pop("n", None)
            est = converted(s, h, views, cam, method, n=n, seed=args.seed + 1, **kw)
            rows.append((mult, name, errors(est, ref["full"])))
            print(f"  {mult}x {name}: done", file=sys.stderr)

    for spaces in (() if args.timing_only else
                   (("D", "v1 image"), ("v1 spherical", "v1 ray"), ("vc image", "vc spherical", "vc ray"))):
        print()
        print("| cov | method | " + " | ".join(
            f"{sp} mean {unit(sp)[1]} | {sp} cov | {sp} cross" for sp in spaces) + " |")
        print("|" + "---|" * (2 + 3 * len(spaces)))
        for mult, name, e in rows:
            cells = []
            for sp in spaces:
                a, b_, c = e[sp]
                cells += [f"{a:.3g}", f"{b_:.3f}", f"{c:.3f}"]
            print(f"| {mult}x | {name} | " + " | ".join(cells) + " |")

    if args.no_timing:
        return 0
    # ---------------------------------------------------------------- cost at the paper's size
    K, N, M = (9, 20, 3)
    big = random_symbols(K, N, M, 20, args.seed + 7)
    T2 = views[0][1]
    print()
    print(f"cost on {K} x {N} x {M} = {K * N * M} Gaussians (median of {args.repeats}; seconds)")
    print("| method | to_cartesian | new view, image | new view, spherical | new view, ray | image view without cache |")
    print("|---|---|---|---|---|---|")
    for method, kw in (("jacobian", {}), ("unscented", {}), ("monte_carlo", dict(n_samples=1000))):
        gen = torch.Generator().manual_seed(0)
        t_cart, cart = timed(lambda: cv.symbols_to_cartesian(big, h, method, generator=gen, **kw), args.repeats)
        t_img, _ = timed(lambda: cv.convert_for_view(cart, T2, cam, space="image"), args.repeats)
        t_sph, _ = timed(lambda: cv.convert_for_view(cart, T2, cam, space="spherical"), args.repeats)
        t_ray, _ = timed(lambda: cv.convert_for_view(cart, T2, cam, space="ray"), args.repeats)
        if method == "jacobian":
            nocache = "(no cache needed)"
        else:
            cam_syms = cv.symbols_transform(cart, T2)
            object.__setattr__(cam_syms, "_conversion_cache", None)
            t_nc, _ = timed(lambda: cv.symbols_to_image(cam_syms, cam, method=method,
                                                        generator=torch.Generator().manual_seed(1)), 1)
            nocache = f"{t_nc:.2f}"
        name = method + (" nS=1,000" if method == "monte_carlo" else "")
        print(f"| {name} | {t_cart:.2f} | {t_img:.2f} | {t_sph:.2f} | {t_ray:.2f} | {nocache} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
