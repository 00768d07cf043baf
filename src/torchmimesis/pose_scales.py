"""The static markers' depths along their rays (paper V-A, eq 16-18): pure functions on tensors.

Each visible static marker's pixel backprojects to a ray ``d_i = (dx_i, dy_i, focal)``; the
marker sits at ``p_i = k_i d_i``. :func:`rough_scale` is eq 16's common scale,
:func:`sor_scales` refines the per-marker scales by successive over-relaxation on eq 17's
quartic ``W`` (its exact global minimiser from the roots of the cubic derivative, eq 18
over-relaxed). ``W`` has a second local minimum for the nearly planar trunk (the depth-flipped
configuration): :func:`_necker_start` gives the relaxation's start there, :func:`_total_w`
compares the two solutions.

Shapes: ``N`` point sets (frames), ``S`` static markers.
"""
from __future__ import annotations

import math

import torch

from .checks import check_bool_tensor, check_float_tensor, check_int, check_number

__all__ = ["rough_scale", "sor_scales"]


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
