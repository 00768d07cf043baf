"""The demonstrator's pose T_CD from the 2D pixels of his static (trunk) markers (paper V-A).

Two estimators, batched over any leading dims (no Python loop over frames):

``method="paper"`` follows section V-A. Each visible static marker's pixel is backprojected to a
ray d_i = (dx_i, dy_i, focal) (eq 5-7, 15). The rough scale k = min_ij D_model(i, j) / |d_i - d_j|
(eq 16) puts every marker at p_i = k d_i. Then per-marker scale factors are refined by successive
over-relaxation: sweeping over the markers, h* = argmin_h W(h) = sum_j (|h p_i - p_j|^2 -
D_model(i, j)^2)^2 (eq 17; the exact global minimiser of this quartic, from the roots of its
cubic derivative) and k_i <- k_i (1 + omega (h* - 1)) (eq 18 over-relaxed), until every |h* - 1| is
below `sor_tol`, plus after each sweep one exact common-scale step (the slow mode of the
marker-wise relaxation). W has a second local minimum for the nearly planar trunk (the depth-
flipped configuration), so the relaxation is restarted from the mirror image of its first
solution and the smaller total W wins. The frame follows eq 19-22 from the waist, left hip and chest (made the nearest
proper rotation, and mapped through the same frame of the model so that any model works); when one
of those three is hidden, any three or more visible non-collinear static markers give the
rotation and translation by Kabsch's least-squares fit between the model's static marker
positions and the recovered 3D points.

``method="refined"`` (default) runs a Levenberg-Marquardt refinement of the full 6-DOF pose
minimising the squared reprojection error of all visible static markers through the distorted
camera (analytic Jacobians, right-multiplied so(3) x R^3 update, Marquardt damping, at most
`lm_iterations` iterations with per-pose accept/reject): the maximum-likelihood pose under
isotropic Gaussian pixel noise. The six static markers are coplanar (the trunk plane), whose
reprojection error has a second, mirrored local minimum, so LM starts from three poses at once
(the paper's estimate, the mirror SOR solution, the rough-scale fit of eq 16), keeps the lowest
cost, and tries once more from the depth-flipped image of the best pose.

``reduce="sequence"`` treats the last batch dim of `uv` as the frames of one sequence with one
fixed pose (the data has no root motion): frames with fewer than three usable static markers are
skipped; "refined" runs a joint LM over every used frame's markers, started from the per-frame
refined pose that best explains the whole sequence; "paper" returns a robust mean of the per-frame
paper estimates (component-wise median of the translations, nearest rotation to the
element-wise median of the rotation matrices).

The per-sequence poses and their mirrored hypotheses are in :mod:`torchmimesis.sequence_pose`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .camera import Camera, project_points
from .checks import check_bool_tensor, check_float_tensor, check_int, check_number
from .rigid import check_rigid, make_transform, nearest_rotation, skew

__all__ = ["estimate_pose", "PoseInfo", "reprojection_error", "kabsch", "rough_scale",
           "sor_scales", "frame_from_three"]

_PAPER_MARKERS = ("waist", "l_hip", "chest")


@dataclass
class PoseInfo:
    """Diagnostics of `estimate_pose` (shapes: [...] = the batch shape of the returned T_CD).

    Attributes:
        reprojection_rms_px: [...] RMS over used markers of the pixel distance between observed
            and reprojected static markers (NaN where invalid).
        n_markers: [...] long, static markers used per frame ("frame") or in total ("sequence").
        markers_used: [..., S] bool per frame ("frame") or [..., T, S] ("sequence").
        valid: [...] bool, False where no pose could be estimated (only with on_invalid="nan";
            the transform is all NaN there).
        n_frames: [...] long, frames used per sequence ("sequence"), else None.
        T_paper: [..., 4, 4] the paper method's estimate (the refined one's start).
        sor_sweeps: SOR sweeps run; lm_iterations: LM iterations run (0 for "paper").
        method, reduce: as requested.
    """
    reprojection_rms_px: torch.Tensor
    n_markers: torch.Tensor
    markers_used: torch.Tensor
    valid: torch.Tensor
    n_frames: torch.Tensor | None
    T_paper: torch.Tensor
    sor_sweeps: int
    lm_iterations: int
    method: str
    reduce: str


# ---------------------------------------------------------------------------------- pure pieces
def _check_sets(points, name: str, mask, other=None, other_name: str = "", other_shape: str = "") -> None:
    """points [N, S, 3] float32/float64, mask [N, S] bool, other (model [S, 3] or model_dist [S, S])."""
    check_float_tensor(points, name, ndim=3, shape="[N, S, 3]")
    if points.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [N, S, 3], got {list(points.shape)}")
    check_bool_tensor(mask, "mask", shape=points.shape[:2], like=f"{name}'s [N, S]")
    if other is not None:
        S = points.shape[1]
        want = (S, 3) if other_shape == "[S, 3]" else (S, S)
        check_float_tensor(other, other_name, ndim=2, shape=other_shape)
        if tuple(other.shape) != want:
            raise ValueError(f"{other_name} must have shape {list(want)} ({other_shape}), got {list(other.shape)}")


def rough_scale(rays: torch.Tensor, model_dist: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Eq 16: k = min over visible pairs of D_model(i, j) / |d_i - d_j|.

    Args:
        rays: [N, S, 3]; model_dist: [S, S]; mask: [N, S] bool.

    Returns:
        [N] rough scale (inf where fewer than two visible markers).
    """
    _check_sets(rays, "rays", mask, model_dist, "model_dist", "[S, S]")
    dd = torch.linalg.vector_norm(rays[:, :, None] - rays[:, None], dim=-1)     # [N, S, S]
    pair = mask[:, :, None] & mask[:, None] & ~torch.eye(mask.shape[1], dtype=torch.bool,
                                                          device=mask.device)
    ratio = model_dist / torch.where(pair, dd, torch.ones_like(dd))
    ratio = torch.where(pair & (dd > 0), ratio, torch.full_like(ratio, math.inf))
    return ratio.flatten(1).amin(1)


def _cubic_real_roots(A, B, C, D):
    """Real roots of A h^3 + B h^2 + C h + D (A > 0), as [..., 3] (repeated where only one)."""
    b, c, d = B / A, C / A, D / A
    p = c - b * b / 3
    q = 2 * b ** 3 / 27 - b * c / 3 + d
    disc = (q / 2) ** 2 + (p / 3) ** 3
    # one real root (disc > 0): Cardano
    s = torch.sqrt(torch.clamp(disc, min=0))
    t1 = torch.sign(-q / 2 + s) * torch.abs(-q / 2 + s) ** (1 / 3) \
        + torch.sign(-q / 2 - s) * torch.abs(-q / 2 - s) ** (1 / 3)
    # three real roots (disc <= 0): trigonometric form
    pm = torch.clamp(-p / 3, min=1e-300)
    m = 2 * torch.sqrt(pm)
    arg = torch.clamp((3 * q / (2 * p.clamp(max=-1e-300))) * torch.sqrt(1 / pm), -1, 1)
    th = torch.acos(arg) / 3
    trig = torch.stack([m * torch.cos(th - 2 * math.pi * k / 3) for k in range(3)], -1)
    one = (disc > 0)[..., None]
    roots = torch.where(one, t1[..., None].expand_as(trig), trig)
    return roots - b[..., None] / 3


def sor_scales(rays, model_dist, mask, k0, omega=1.2, tol=1e-13, max_sweeps=1000, rescale=True,
               exact_sweeps=10):
    """Per-marker scale factors by successive over-relaxation on W(h) (eq 17-18).

    Args:
        rays: [N, S, 3] rays (z = focal); model_dist: [S, S] model distances;
        mask: [N, S] bool visible; k0: [N] starting scale (eq 16) or [N, S] per marker.
        omega: over-relaxation factor in (0, 2); tol: stop when every |h* - 1| < tol;
        max_sweeps: sweep limit.
        rescale: after each sweep also take the exact common-scale step (all k_i times one s,
            the minimiser of the total W); this accelerates the slow common depth mode of the
            marker-wise relaxation and does not change its fixed points.
        exact_sweeps: sweeps in which h* is the global minimiser of the quartic W(h) (roots of
            its cubic derivative); later sweeps take three Newton steps from h = 1, which find
            the same local minimiser once the iteration has settled.

    Returns:
        (k [N, S], sweeps run).
    """
    _check_sets(rays, "rays", mask, model_dist, "model_dist", "[S, S]")
    N, S, _ = rays.shape
    check_float_tensor(k0, "k0", shape="[N] or [N, S]")
    if tuple(k0.shape) not in ((N,), (N, S)):
        raise ValueError(f"k0 must have shape [{N}] or [{N}, {S}], got {list(k0.shape)}")
    check_number(omega, "omega", low=0.0, high=2.0, low_open=True, high_open=True)
    check_number(tol, "tol", low=0.0)
    check_int(max_sweeps, "max_sweeps", low=1)
    check_int(exact_sweeps, "exact_sweeps", low=0)
    if not isinstance(rescale, bool):
        raise TypeError(f"rescale must be True or False, got {rescale!r}")
    k = (k0[:, None] if k0.ndim == 1 else k0).expand(N, S).clone()
    k = torch.where(mask, k, torch.ones_like(k))
    w = mask.to(rays.dtype)
    G = rays @ rays.transpose(-1, -2)                                 # [N, S, S] ray Gram matrix
    Gd = torch.diagonal(G, dim1=-2, dim2=-1)                          # [N, S]
    D2 = model_dist ** 2
    pair = w[:, :, None] * w[:, None]
    eyeS = torch.eye(S, dtype=rays.dtype, device=rays.device)
    wjs = [w * (1 - eyeS[i]) for i in range(S)]
    ns = [x.sum(-1) for x in wjs]
    # a marker visible in no frame never moves (h* = 1 there): its updates are skipped
    seen = [i for i, v in enumerate(mask.any(0).tolist()) if v]
    sweeps = 0
    for sweeps in range(1, max_sweeps + 1):
        step = torch.zeros(N, dtype=rays.dtype, device=rays.device)
        exact = sweeps <= exact_sweeps
        for i in seen:
            wj, n = wjs[i], ns[i]
            ki = k[:, i]
            a = ki * ki * Gd[:, i]                                    # |p_i|^2
            bj = ki[:, None] * k * G[:, i]                            # p_i . p_j
            gj = k * k * Gd - D2[i]                                   # |p_j|^2 - D_ij^2
            A = n * a * a
            B = -3 * a * (wj * bj).sum(-1)
            C = (wj * (2 * bj * bj + a[:, None] * gj)).sum(-1)
            Dc = -(wj * bj * gj).sum(-1)
            act = mask[:, i] & (n > 0) & (a > 0)
            A1 = torch.where(act, A, torch.ones_like(A))
            if exact:
                roots = _cubic_real_roots(A1, B, C, Dc)               # [N, 3]
                h = roots[..., :, None]
                W = (wj[:, None] * (a[:, None, None] * h * h - 2 * bj[:, None] * h + gj[:, None]) ** 2).sum(-1)
                W = torch.where(roots > 0, W, torch.full_like(W, math.inf))   # depths stay positive
                hs = torch.gather(roots, 1, W.argmin(1, keepdim=True))[:, 0]
                newton = 2
            else:
                hs = torch.ones_like(a)
                newton = 3
            for _ in range(newton):                                   # Newton on W'(h) = 0
                f = ((A1 * hs + B) * hs + C) * hs + Dc
                fp = (3 * A1 * hs + 2 * B) * hs + C
                hs = torch.where(fp > 0, hs - f / torch.where(fp > 0, fp, torch.ones_like(fp)), hs)
            hs = torch.where(act & torch.isfinite(hs) & (hs > 0), hs, torch.ones_like(hs))
            fac = 1 + omega * (hs - 1)
            k[:, i] = ki * torch.where(fac > 0.5 * hs, fac, hs)       # over-relax, keep k > 0
            step = torch.maximum(step, (hs - 1).abs())
        if rescale:
            # common-mode step: the scale s minimising sum_ij (s^2 |p_i - p_j|^2 - D_ij^2)^2
            kk = k[:, :, None] * k[:, None]
            d2 = (k * k * Gd)[:, :, None] + (k * k * Gd)[:, None] - 2 * kk * G
            d2 = d2 * pair
            num, den = (d2 * D2).sum((1, 2)), (d2 * d2).sum((1, 2))
            s = torch.sqrt(torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)),
                                       torch.ones_like(den)))
            k = k * s[:, None]
            step = torch.maximum(step, (s - 1).abs())
        if sweeps % 2 == 0 or sweeps == max_sweeps:
            if not bool((step > tol).any()):
                break
    return k, sweeps


def _total_w(k, rays, Dm, mask):
    P = k[..., None] * rays
    D2 = ((P[:, :, None] - P[:, None]) ** 2).sum(-1)
    pair = (mask[:, :, None] & mask[:, None]).to(P.dtype)
    return (pair * (D2 - Dm ** 2) ** 2).sum((1, 2))


def _necker_start(k, rays, mask):
    """Scales of the recovered points reflected through the plane normal to the mean viewing
    direction at their centroid (the depth-flipped configuration), projected back onto the rays."""
    w = mask.to(rays.dtype)
    P = k[..., None] * rays
    c = (w[..., None] * P).sum(1) / w.sum(-1).clamp(min=1)[:, None]
    n = c / torch.linalg.vector_norm(c, dim=-1, keepdim=True).clamp(min=1e-300)
    Pf = P - 2 * ((P - c[:, None]) * n[:, None]).sum(-1, keepdim=True) * n[:, None]
    kf = (Pf * rays).sum(-1) / (rays * rays).sum(-1)
    return torch.where(mask & (kf > 0), kf, k)


def frame_from_three(p0, p1, p2):
    """Eq 19-22: [..., 3] waist p0, left hip p1, chest p2 -> [..., 3, 3] [e_x e_y e_z] (columns),
    e_y = (p1 - p0)/|.|, e_z = (p2 - p0)/|.|, e_x = e_y x e_z (not orthonormalised)."""
    for name, p in (("p0", p0), ("p1", p1), ("p2", p2)):
        check_float_tensor(p, name, shape="[..., 3]")
        if p.dim() < 1 or p.shape[-1] != 3:
            raise ValueError(f"{name} must have shape [..., 3], got {list(p.shape)}")
    ey = (p1 - p0) / torch.linalg.vector_norm(p1 - p0, dim=-1, keepdim=True)
    ez = (p2 - p0) / torch.linalg.vector_norm(p2 - p0, dim=-1, keepdim=True)
    ex = torch.linalg.cross(ey, ez)
    return torch.stack([ex, ey, ez], -1)


def kabsch(model: torch.Tensor, points: torch.Tensor, mask: torch.Tensor):
    """Least-squares rigid fit points ~ R model + t over the masked markers.

    Args:
        model: [S, 3]; points: [N, S, 3]; mask: [N, S] bool (>= 3 non-collinear markers per row
            for a unique fit).

    Returns:
        (R [N, 3, 3], t [N, 3]).
    """
    _check_sets(points, "points", mask, model, "model", "[S, 3]")
    w = mask.to(points.dtype)
    n = w.sum(-1).clamp(min=1)
    pts = torch.where(mask[..., None], points, torch.zeros_like(points))
    mc = (w[..., None] * model).sum(1) / n[:, None]
    pc = (w[..., None] * pts).sum(1) / n[:, None]
    M = ((w[..., None] * (pts - pc[:, None]))[..., :, None] * (model - mc[:, None])[..., None, :]).sum(1)
    R = nearest_rotation(M)
    t = pc - (R @ mc[..., None])[..., 0]
    return R, t


def _so3_exp(w):
    th = torch.linalg.vector_norm(w, dim=-1)
    small = th < 1e-8
    ths = torch.where(small, torch.ones_like(th), th)
    A = torch.where(small, 1 - th ** 2 / 6, torch.sin(ths) / ths)
    Bc = torch.where(small, 0.5 - th ** 2 / 24, (1 - torch.cos(ths)) / ths ** 2)
    K = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + A[..., None, None] * K + Bc[..., None, None] * (K @ K)


def _residuals(R, t, model, uv, w, camera):
    """R [G,3,3], t [G,3], model [S,3], uv [G,F,S,2], w [G,F,S] -> (p [G,F,S,3], r, cost [G])."""
    p = torch.einsum("gij,sj->gsi", R, model)[:, None] + t[:, None, None]     # [G, 1, S, 3]
    p = p.expand(*uv.shape[:-1], 3)
    pr = project_points(p, camera.focal, camera.pixel_size, camera.center, camera.kappa, check=False)
    r = torch.where(w[..., None] > 0, pr - uv, torch.zeros_like(pr))
    cost = (w * (r * r).sum(-1)).sum((1, 2))
    return p, r, cost


def _lm(R, t, model, uv, w, camera, iterations):
    """Batched Levenberg-Marquardt on the reprojection error; one pose per group G."""
    G = R.shape[0]
    lam = torch.full((G,), 1e-3, dtype=R.dtype, device=R.device)
    p, r, cost = _residuals(R, t, model, uv, w, camera)
    eye6 = torch.eye(6, dtype=R.dtype, device=R.device)
    it = 0
    for it in range(1, iterations + 1):
        Jp = camera.project_jacobian(p)                                   # [G, F, S, 2, 3]
        # dp/dxi for p = R (exp(om) m + v) + t: [-R [m]x, R]
        Rm = -R[:, None] @ skew(model)[None]                             # [G, S, 3, 3]
        dP = torch.cat([Rm, R[:, None].expand_as(Rm)], -1)                # [G, S, 3, 6]
        Jr = Jp @ dP[:, None]                                             # [G, F, S, 2, 6]
        Jr = torch.where(w[..., None, None] > 0, Jr, torch.zeros_like(Jr))
        H = torch.einsum("gfsai,gfsaj->gij", Jr, Jr)
        g = torch.einsum("gfsai,gfsa->gi", Jr, r)
        dH = torch.diagonal(H, dim1=-2, dim2=-1)
        Hd = H + (lam[:, None] * dH + 1e-12 * dH.amax(-1, keepdim=True).clamp(min=1.0))[..., None] * eye6
        sol, info = torch.linalg.solve_ex(Hd, g[..., None])
        step = -sol[..., 0]
        step = torch.where(torch.isfinite(step) & (info == 0)[:, None], step, torch.zeros_like(step))
        Rn = R @ _so3_exp(step[:, :3])
        tn = t + (R @ step[:, 3:, None])[..., 0]
        pn, rn, cn = _residuals(Rn, tn, model, uv, w, camera)
        acc = torch.isfinite(cn) & (cn < cost)
        R = torch.where(acc[:, None, None], Rn, R)
        t = torch.where(acc[:, None], tn, t)
        p = torch.where(acc[:, None, None, None], pn, p)
        r = torch.where(acc[:, None, None, None], rn, r)
        cost = torch.where(acc, cn, cost)
        lam = torch.where(acc, (lam / 3).clamp(min=1e-12), (lam * 4).clamp(max=1e12))
        if it % 5 == 0:
            rel = torch.linalg.vector_norm(step, dim=-1)
            if not bool(((rel > 1e-13) & (lam < 1e11)).any()):
                break
    return R, t, cost, it


def _safe_start(R, t, model, uv, w, camera, c_obs):
    """Replace non-finite starts, and starts that put a used marker behind the camera, by the
    rotation R (or I) placed so the model's centroid sits at the rough 3D centroid c_obs."""
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    okR = torch.isfinite(R).all(-1).all(-1)
    R = torch.where(okR[:, None, None], R, eye)
    wm = w[:, 0]
    mc = (wm[..., None] * model).sum(1) / wm.sum(-1).clamp(min=1)[:, None]
    t_safe = c_obs - (R @ mc[..., None])[..., 0]
    t = torch.where(torch.isfinite(t).all(-1)[:, None], t, t_safe)
    cost = _residuals(R, t, model, uv, w, camera)[2]
    bad = ~torch.isfinite(cost)
    return R, torch.where(bad[:, None], t_safe, t)


def _lm_multi_start(starts, invalid, model, uv, w, camera, iterations, c_obs):
    """LM from several starts at once (the paper's pose, the mirror SOR solution, the rough-scale
    fit); keep the lowest cost, then try once more from the depth-flipped (Necker) image of the
    best pose, which holds the other local minimum of a nearly planar target's reprojection
    error."""
    eye = torch.eye(3, dtype=uv.dtype, device=uv.device)
    n, m = uv.shape[0], len(starts)
    Rs, ts = [], []
    for R, t in starts:
        R = torch.where(invalid[:, None, None], eye, R)
        t = torch.where(invalid[:, None], c_obs, t)
        R, t = _safe_start(R, t, model, uv, w, camera, c_obs)
        Rs.append(R)
        ts.append(t)
    R, t, cost, its = _lm(torch.cat(Rs), torch.cat(ts), model, uv.repeat(m, 1, 1, 1),
                          w.repeat(m, 1, 1), camera, iterations)
    cost = torch.where(torch.isfinite(cost), cost, torch.full_like(cost, math.inf)).reshape(m, n)
    best = cost.argmin(0)
    ar = torch.arange(n, device=uv.device)
    R = R.reshape(m, n, 3, 3)[best, ar]
    t = t.reshape(m, n, 3)[best, ar]
    cost = cost[best, ar]
    mask = w[:, 0] > 0
    P = torch.einsum("nij,sj->nsi", R, model) + t[:, None]
    c = (w[:, 0, :, None] * P).sum(1) / w[:, 0].sum(-1).clamp(min=1)[:, None]
    nrm = c / torch.linalg.vector_norm(c, dim=-1, keepdim=True).clamp(min=1e-300)
    Pf = P - 2 * ((P - c[:, None]) * nrm[:, None]).sum(-1, keepdim=True) * nrm[:, None]
    Rf, tf = kabsch(model, Pf, mask)
    Rf = torch.where(invalid[:, None, None], eye, Rf)
    tf = torch.where(invalid[:, None], c_obs, tf)
    Rf, tf = _safe_start(Rf, tf, model, uv, w, camera, c_obs)
    R2, t2, c2, its2 = _lm(Rf, tf, model, uv, w, camera, iterations)
    third = torch.isfinite(c2) & (c2 < cost)
    return (torch.where(third[:, None, None], R2, R), torch.where(third[:, None], t2, t),
            torch.where(third, c2, cost), max(its, its2))


# ---------------------------------------------------------------------------------- checks
def _frames_str(idx, shape):
    idx = idx.flatten().nonzero()[:, 0].tolist()
    coords = [tuple(int(c) for c in torch.unravel_index(torch.tensor(i), shape)) if len(shape) > 1
              else int(i) for i in idx[:8]]
    more = f" and {len(idx) - 8} more" if len(idx) > 8 else ""
    return f"{coords}{more}"


def _model_geometry(model):
    """Pairwise distances [S, S] and per-subset degeneracy helper."""
    return torch.linalg.vector_norm(model[:, None] - model[None], dim=-1)


def _spread_rank2(points, mask):
    """Second singular value of the masked, centred point sets: [N, S, 3] -> [N]."""
    w = mask.to(points.dtype)
    n = w.sum(-1).clamp(min=1)
    c = (w[..., None] * points).sum(-2) / n[..., None]
    X = (points - c[..., None, :]) * w[..., None]
    return torch.linalg.svdvals(X)[..., 1]


def _check_static_model(humanoid) -> None:
    lacks = [a for a in ("static_marker_names", "static_marker_indices", "static_marker_positions")
             if not hasattr(humanoid, a)]
    if lacks:
        raise TypeError(f"humanoid: expected a Humanoid (lacks {', '.join(lacks)}), got {type(humanoid).__name__}")


# ---------------------------------------------------------------------------------- public
def estimate_pose(uv: torch.Tensor, visible: torch.Tensor, humanoid, camera: Camera,
                  method: str = "refined", reduce: str = "frame", return_info: bool = False,
                  on_invalid: str = "raise", omega: float = 1.2, sor_tol: float = 1e-10,
                  max_sweeps: int | None = None, lm_iterations: int = 50):
    """Estimate T_CD from the pixels of the visible static markers.

    Args:
        uv: [..., K, 2] pixels of all K = humanoid.n_markers markers (or of the S static ones).
        visible: [..., K] bool, True = observed (hidden markers' pixels are ignored, NaN allowed).
        humanoid: exposes `static_marker_names`, `static_marker_indices`, `static_marker_positions()`.
        camera: the calibrated `Camera` (same dtype and device as `uv`).
        method: "refined" (paper + 6-DOF Levenberg-Marquardt on the reprojection error) or "paper".
        reduce: "frame" (one pose per frame) or "sequence" (one pose per sequence; the last batch
            dim of `uv` is time; frames with fewer than 3 usable static markers are skipped).
        return_info: also return a `PoseInfo`.
        on_invalid: "raise" (ValueError naming the frames) or "nan" (NaN transform, valid=False)
            for frames ("frame") / sequences ("sequence") without three usable static markers.
        omega, sor_tol, max_sweeps: the SOR of eq 17-18 (max_sweeps None: 1000 for "paper",
            30 for "refined", whose LM needs only the right basin).
        lm_iterations: LM iteration limit (stops earlier once converged).

    Returns:
        T_CD [..., 4, 4] ("frame") or [...minus the time dim, 4, 4] ("sequence"), and the PoseInfo
        when `return_info`.

    Raises:
        ValueError: fewer than three visible static markers, only collinear or coincident static
            markers (in the model or as pixels), NaN pixels marked visible, pixels whose rays do
            not point in front of the camera, recovered points behind the camera, bad shapes.
        TypeError: non-tensor or non-float uv, non-bool visible, dtype mismatch with the camera.
    """
    if method not in ("refined", "paper"):
        raise ValueError(f"method: expected 'refined' or 'paper', got {method!r}")
    if reduce not in ("frame", "sequence"):
        raise ValueError(f"reduce: expected 'frame' or 'sequence', got {reduce!r}")
    if on_invalid not in ("raise", "nan"):
        raise ValueError(f"on_invalid: expected 'raise' or 'nan', got {on_invalid!r}")
    omega = check_number(omega, "omega", low=0.0, high=2.0, low_open=True, high_open=True)
    check_number(sor_tol, "sor_tol", low=0.0)
    if max_sweeps is not None:
        check_int(max_sweeps, "max_sweeps", low=1)
    check_int(lm_iterations, "lm_iterations", low=0)
    if not isinstance(return_info, bool):
        raise TypeError(f"return_info must be True or False, got {return_info!r}")
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a torchmimesis Camera, got {type(camera).__name__}")
    _check_static_model(humanoid)
    if not isinstance(uv, torch.Tensor) or not uv.is_floating_point():
        raise TypeError(f"uv: expected a floating-point tensor, got "
                        f"{getattr(uv, 'dtype', type(uv).__name__)}")
    if not isinstance(visible, torch.Tensor) or visible.dtype != torch.bool:
        raise TypeError(f"visible: expected a bool tensor, got "
                        f"{getattr(visible, 'dtype', type(visible).__name__)}")
    if uv.device != camera.device or visible.device != uv.device:
        raise ValueError(f"uv/visible/camera: device mismatch ({uv.device}, {visible.device}, "
                         f"{camera.device})")
    if uv.dtype != camera.dtype:
        raise TypeError(f"uv: has dtype {uv.dtype} but the camera has {camera.dtype}; "
                        f"use camera.to(dtype=...)")
    names = list(humanoid.static_marker_names)
    sidx = torch.as_tensor(humanoid.static_marker_indices, device=uv.device).long()
    S = len(names)
    n_markers = getattr(humanoid, "n_markers", None)
    if uv.ndim < 2 or uv.shape[-1] != 2:
        raise ValueError(f"uv: expected shape [..., K, 2], got {list(uv.shape)}")
    K = uv.shape[-2]
    if K not in (n_markers, S):
        raise ValueError(f"uv: expected {n_markers} markers (or the {S} static ones) in dim -2, "
                         f"got shape {list(uv.shape)}")
    if tuple(visible.shape) != tuple(uv.shape[:-1]):
        raise ValueError(f"visible: expected shape {list(uv.shape[:-1])} (uv without its last "
                         f"dim), got {list(visible.shape)}")
    if reduce == "sequence" and uv.ndim < 3:
        raise ValueError(f"uv: reduce='sequence' needs [..., T, K, 2], got {list(uv.shape)}")
    if reduce == "sequence" and uv.shape[-3] == 0:
        raise ValueError(f"uv: reduce='sequence' needs at least one frame (T >= 1), got shape {list(uv.shape)}")
    if K != S or n_markers == S:
        uv_s, vis = uv.index_select(-2, sidx), visible.index_select(-1, sidx)
    else:
        uv_s, vis = uv, visible
    batch = uv_s.shape[:-2]
    uvf = uv_s.reshape(-1, S, 2)
    visf = vis.reshape(-1, S)
    N = uvf.shape[0]
    dt, dev = uv.dtype, uv.device

    bad = visf & ~torch.isfinite(uvf).all(-1)
    if bool(bad.any()):
        raise ValueError(f"uv: NaN or inf pixels marked visible at frames "
                         f"{_frames_str(bad.any(-1), batch)} (markers "
                         f"{sorted({names[j] for j in bad.nonzero()[:, 1].tolist()})}); "
                         "need finite pixels wherever visible is True")
    uvz = torch.where(visf[..., None], uvf, camera.center.expand_as(uvf))
    rays = camera.backproject(uvz, check=False)
    miss = visf & ~torch.isfinite(rays).all(-1)
    if bool(miss.any()):
        raise ValueError(
            f"uv: rays that miss: visible pixels at frames {_frames_str(miss.any(-1), batch)} lie "
            f"beyond the camera's backprojectable radius ({camera.backproject_limit_px():.1f} px "
            "from the principal point), so their rays would point at or behind the camera; need "
            "pixels that a point in front of the camera can produce")
    model = humanoid.static_marker_positions().to(device=dev, dtype=dt)
    if tuple(model.shape) != (S, 3):
        raise ValueError(f"humanoid: static_marker_positions() should be [{S}, 3], "
                         f"got {list(model.shape)}")
    Dm = _model_geometry(model)
    scale = float(Dm.max()) if S > 1 else 1.0

    # usable frames: >= 3 visible, not collinear in the model, no two visible pixels coincident
    nvis = visf.sum(-1)
    few = nvis < 3
    spread = _spread_rank2(model.expand(N, S, 3), visf)
    collinear = ~few & (spread < 1e-6 * max(scale, 1e-30))
    same = ((uvf[:, :, None] - uvf[:, None]).abs().amax(-1) < 1e-9) \
        & visf[:, :, None] & visf[:, None] & ~torch.eye(S, dtype=torch.bool, device=dev)
    coincident = same.flatten(1).any(-1)
    frame_invalid = few | collinear | coincident
    if reduce == "frame" and on_invalid == "raise" and bool(frame_invalid.any()):
        msg = []
        if bool(coincident.any()):
            msg.append(f"coincident static markers: two visible static markers share a pixel at "
                       f"frames {_frames_str(coincident, batch)}")
        if bool(few.any()):
            msg.append(f"fewer than three visible static markers at frames {_frames_str(few, batch)} "
                       f"(found {', '.join(str(n) for n in sorted(set(nvis[few].tolist())))} of the {S} static "
                       "markers visible; 3 are needed)")
        if bool(collinear.any()):
            j = int(collinear.nonzero()[0, 0])
            seen = [names[s] for s in range(S) if bool(visf[j, s])]
            msg.append(f"only collinear (or coincident) static markers at frames "
                       f"{_frames_str(collinear, batch)} (e.g. {seen})")
        raise ValueError("uv/visible: " + "; ".join(msg) + "; need at least three visible, "
                         "non-collinear static markers per frame (or reduce='sequence' / "
                         "on_invalid='nan' to skip such frames)")
    use = visf & ~frame_invalid[:, None]

    # ---- paper method, every usable frame at once
    if max_sweeps is None:
        max_sweeps = 1000 if method == "paper" else 30
    k0 = rough_scale(rays, Dm, use)
    k0 = torch.where(torch.isfinite(k0), k0, torch.ones_like(k0))
    kA, sweeps = sor_scales(rays, Dm, use, k0, omega=omega, tol=sor_tol, max_sweeps=max_sweeps)
    # W has a second (mirror) local minimum for a nearly planar trunk: restart the relaxation from
    # the mirror image of the first solution and keep the smaller W.
    kB, sw2 = sor_scales(rays, Dm, use, _necker_start(kA, rays, use), omega=omega, tol=sor_tol,
                         max_sweeps=max_sweeps)
    sweeps += sw2
    WA, WB = _total_w(kA, rays, Dm, use), _total_w(kB, rays, Dm, use)
    firstA = ~(WB < WA)
    k = torch.where(firstA[:, None], kA, kB)
    k_alt = torch.where(firstA[:, None], kB, kA)
    P = k[..., None] * rays                                                  # [N, S, 3]
    Rk, tk = kabsch(model, P, use)
    R_alt, t_alt = kabsch(model, k_alt[..., None] * rays, use)
    P_rough = k0[:, None, None] * rays                                       # eq 16 points
    R_rough, t_rough = kabsch(model, P_rough, use)
    wu = use.to(dt)
    c_rough = (wu[..., None] * P_rough).sum(1) / wu.sum(-1).clamp(min=1)[:, None]
    try:
        i0, i1, i2 = (names.index(n) for n in _PAPER_MARKERS)
        have3 = use[:, i0] & use[:, i1] & use[:, i2]
        Fm = frame_from_three(model[i0], model[i1], model[i2])
        if abs(float(torch.linalg.det(Fm))) < 1e-9:
            raise ValueError
        Ps = torch.where(have3[:, None, None], P, model.expand_as(P))      # safe where unused
        Fo = frame_from_three(Ps[:, i0], Ps[:, i1], Ps[:, i2])
        R3 = nearest_rotation(Fo @ torch.linalg.inv(Fm))
        t3 = Ps[:, i0] - (R3 @ model[i0])
        R_p = torch.where(have3[:, None, None], R3, Rk)
        t_p = torch.where(have3[:, None], t3, tk)
    except ValueError:
        R_p, t_p = Rk, tk
    nanR = torch.full_like(R_p, float("nan"))

    if reduce == "frame":
        R_p = torch.where(frame_invalid[:, None, None], nanR, R_p)
        t_p = torch.where(frame_invalid[:, None], torch.full_like(t_p, float("nan")), t_p)
        T_paper = make_transform(R_p, t_p)
        w = use.to(dt)[:, None]                                              # [N, 1, S]
        uvg = uvz[:, None]
        if method == "refined":
            R0 = torch.where(frame_invalid[:, None, None], torch.eye(3, dtype=dt, device=dev), R_p)
            t0 = torch.where(frame_invalid[:, None], torch.tensor([0, 0, 1.0], dtype=dt, device=dev), t_p)
            R, t, cost, its = _lm_multi_start([(R0, t0), (R_alt, t_alt), (R_rough, t_rough)],
                                              frame_invalid, model, uvg, w, camera, lm_iterations,
                                              c_rough)
            R = torch.where(frame_invalid[:, None, None], nanR, R)
            t = torch.where(frame_invalid[:, None], torch.full_like(t, float("nan")), t)
            T = make_transform(R, t)
        else:
            T, its = T_paper, 0
            cost = _residuals(R_p, t_p, model, uvg, w, camera)[2]
        nused = use.sum(-1)
        rms = torch.sqrt(cost / nused.clamp(min=1).to(dt))
        rms = torch.where(frame_invalid, torch.full_like(rms, float("nan")), rms)
        T = torch.where(frame_invalid[:, None, None], torch.full_like(T, float("nan")), T)
        T_paper = torch.where(frame_invalid[:, None, None], torch.full_like(T, float("nan")), T_paper)
        T = T.reshape(*batch, 4, 4)
        if not return_info:
            return T
        info = PoseInfo(rms.reshape(batch), nused.reshape(batch), use.reshape(*batch, S),
                        (~frame_invalid).reshape(batch), None, T_paper.reshape(*batch, 4, 4),
                        sweeps, its, method, reduce)
        return T, info

    # ---- reduce == "sequence": groups over the last batch dim
    Tn = batch[-1]
    sb = batch[:-1]
    G = N // Tn
    useg = use.reshape(G, Tn, S)
    fvalid = ~frame_invalid.reshape(G, Tn)
    nfr = fvalid.sum(-1)
    seq_invalid = nfr == 0
    if on_invalid == "raise" and bool(seq_invalid.any()):
        most = int(nvis.reshape(G, Tn).max(-1).values[seq_invalid].max())
        raise ValueError(f"uv/visible: fewer than three visible, non-collinear static markers in "
                         f"every frame of sequences {_frames_str(seq_invalid, sb) if sb else [0]} "
                         f"(at most {most} of the {S} static markers visible in a frame); "
                         "need at least one frame with three")
    Rg, tg = R_p.reshape(G, Tn, 3, 3), t_p.reshape(G, Tn, 3)
    Rnan = torch.where(fvalid[..., None, None], Rg, torch.full_like(Rg, float("nan")))
    tnan = torch.where(fvalid[..., None], tg, torch.full_like(tg, float("nan")))
    Rmed = torch.nan_to_num(torch.nanmedian(Rnan, dim=1).values)
    Rmed = torch.where(seq_invalid[:, None, None], torch.eye(3, dtype=dt, device=dev), Rmed)
    R_seq_p = nearest_rotation(Rmed)
    t_seq_p = torch.nan_to_num(torch.nanmedian(tnan, dim=1).values, nan=1.0)
    T_paper = make_transform(R_seq_p, t_seq_p)
    uvg = uvz.reshape(G, Tn, S, 2)
    wg = useg.to(dt)
    if method == "refined":
        # per-frame refinement, then the frame pose that best explains the whole sequence
        Rf0 = torch.where(fvalid.reshape(-1)[:, None, None], R_p, torch.eye(3, dtype=dt, device=dev))
        tf0 = torch.where(fvalid.reshape(-1)[:, None], t_p, torch.tensor([0, 0, 1.0], dtype=dt, device=dev))
        Rf, tf, _, _ = _lm_multi_start([(Rf0, tf0), (R_alt, t_alt), (R_rough, t_rough)],
                                       frame_invalid, model, uvz[:, None], use.to(dt)[:, None],
                                       camera, lm_iterations, c_rough)
        Rf, tf = Rf.reshape(G, Tn, 3, 3), tf.reshape(G, Tn, 3)
        C = min(Tn, 32)
        cand = torch.linspace(0, Tn - 1, C, device=dev).round().long()
        # prefer valid frames: sort frames so valid ones come first, then take C spread ones
        order = torch.argsort((~fvalid).to(torch.int8), dim=1, stable=True)
        nv = nfr.clamp(min=1)
        pick = (cand[None].to(dt) / max(Tn - 1, 1) * (nv[:, None] - 1).to(dt)).round().long()
        ci = torch.gather(order, 1, pick)                                    # [G, C]
        Rc = torch.gather(Rf, 1, ci[..., None, None].expand(G, C, 3, 3))
        tc = torch.gather(tf, 1, ci[..., None].expand(G, C, 3))
        _, _, cc = _residuals(Rc.reshape(G * C, 3, 3), tc.reshape(G * C, 3), model,
                              uvg.repeat_interleave(C, 0), wg.repeat_interleave(C, 0), camera)
        cc = torch.where(torch.isfinite(cc), cc, torch.full_like(cc, math.inf)).reshape(G, C)
        best = cc.argmin(1)
        Rs0 = Rc[torch.arange(G, device=dev), best]
        ts0 = tc[torch.arange(G, device=dev), best]
        R, t, cost, its = _lm(Rs0, ts0, model, uvg, wg, camera, lm_iterations)
    else:
        R, t, its = R_seq_p, t_seq_p, 0
        cost = _residuals(R, t, model, uvg, wg, camera)[2]
    nused = useg.sum((1, 2))
    rms = torch.sqrt(cost / nused.clamp(min=1).to(dt))
    R = torch.where(seq_invalid[:, None, None], torch.full_like(R, float("nan")), R)
    t = torch.where(seq_invalid[:, None], torch.full_like(t, float("nan")), t)
    rms = torch.where(seq_invalid, torch.full_like(rms, float("nan")), rms)
    T = make_transform(R, t)
    T = torch.where(seq_invalid[:, None, None], torch.full_like(T, float("nan")), T).reshape(*sb, 4, 4)
    if not return_info:
        return T
    T_paper = torch.where(seq_invalid[:, None, None], torch.full_like(T_paper, float("nan")), T_paper)
    info = PoseInfo(rms.reshape(sb), nused.reshape(sb), useg.reshape(*batch, S),
                    (~seq_invalid).reshape(sb), nfr.reshape(sb), T_paper.reshape(*sb, 4, 4),
                    sweeps, its, method, reduce)
    return T, info


def reprojection_error(T_CD: torch.Tensor, uv: torch.Tensor, visible: torch.Tensor, humanoid,
                       camera: Camera) -> torch.Tensor:
    """Pixel distance between observed and reprojected static markers.

    Args:
        T_CD: [..., 4, 4] rigid transform (checked); uv: [..., K, 2]; visible: [..., K] bool
            (K = humanoid.n_markers or the S static markers).

    Returns:
        [..., S] distances in pixels, NaN where not visible.
    """
    check_rigid(T_CD, "T_CD")
    _check_static_model(humanoid)
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a torchmimesis Camera, got {type(camera).__name__}")
    check_float_tensor(uv, "uv", shape="[..., K, 2]")
    if uv.ndim < 2 or uv.shape[-1] != 2:
        raise ValueError(f"uv: expected shape [..., K, 2], got {list(uv.shape)}")
    check_bool_tensor(visible, "visible", shape=uv.shape[:-1], like="uv's [..., K]")
    S = len(humanoid.static_marker_names)
    if uv.shape[-2] != S:
        sidx = torch.as_tensor(humanoid.static_marker_indices, device=uv.device).long()
        uv, visible = uv.index_select(-2, sidx), visible.index_select(-1, sidx)
    model = humanoid.static_marker_positions().to(device=uv.device, dtype=uv.dtype)
    p = torch.einsum("...ij,sj->...si", T_CD[..., :3, :3], model) + T_CD[..., None, :3, 3]
    pr = camera.project(p, check=False)
    d = torch.linalg.vector_norm(pr - uv, dim=-1)
    return torch.where(visible, d, torch.full_like(d, float("nan")))
