"""Levenberg-Marquardt refinement of the 6-DOF pose on the static markers' reprojection error
through the distorted camera: analytic Jacobians, a right-multiplied so(3) x R^3 update,
Marquardt damping, per-pose accept/reject, batched over groups of frames; and the multi-start
that covers the mirrored local minimum of the coplanar trunk markers.

Shapes: ``G`` poses refined together, ``F`` frames per pose, ``S`` static markers.
"""
from __future__ import annotations

import math

import torch

from .camera import project_points
from .pose_frame import kabsch
from .rigid import skew, so3_exp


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
        Rn = R @ so3_exp(step[:, :3])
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
