"""The occlusion test of many sampled configurations for one view, culled to the pairs that can block.

A view's visibility model (:meth:`torchmimesis.view.ViewCache.visibility_model`) puts every
sampled configuration of every Gaussian through the self-occlusion test of
:func:`~torchmimesis.occlusion.visibility`. :func:`sight_culled_visibility` gives the same
booleans while testing exactly only the (marker, capsule) pairs a cheap bound lets block (about
a tenth of them). The bound needs one dot product per pair (one batched product per block of
configurations); the exact test's other dot products are formed for the pairs that pass only,
with the bits of the exact test's batched matmul: on the CPU in float32 that matmul forms a
3-term dot product as fused multiply-adds in coordinate order, which :func:`_fma_dot` repeats in
float64 (each float32 product is exact there); where a check finds the matmul forming them
otherwise (float64, another device or library) they are read from one batched product of every
pair instead.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["sight_culled_visibility"]


def sight_culled_visibility(p_D: Tensor, T: Tensor, camera, capsules: dict, chunk: int = 2048) -> Tensor:
    """:func:`~torchmimesis.occlusion.visibility` of many configurations for one view, with the
    same result, testing only the (marker, capsule) pairs that can block.

    The exact test (:func:`~torchmimesis.occlusion.occluded`: the sight segment from the camera
    to the marker, shortened by ``SIGHT_MARGIN``, passes within ``radius - OCCLUSION_TOL`` of
    the capsule's axis, the capsule is not attached to the marker and does not contain it) runs
    only where a cheap bound allows it: the pair is not attached, the marker is in view, and the
    sight segment passes within ``radius + half axis length`` (plus 1 mm for float32 round-off)
    of the axis' midpoint. About a tenth of the pairs pass; the bound reads one dot product per
    pair (one batched matmul), and only the pairs that pass get the exact test's other dot
    products, formed as its batched matmul forms them (:func:`_fma_dot`; else read from one
    batched matmul of every pair), so the booleans are the same.

    Args:
        p_D: ``[P, n, 3]`` marker positions in {D}; T: ``[4, 4]`` view; camera: the camera (of
            ``p_D``'s dtype); capsules: :func:`~torchmimesis.occlusion.body_capsules` (that dtype).

    Returns:
        bool ``[P, n]``.

    Raises:
        TypeError: ``p_D`` or ``T`` not float tensors, ``capsules`` not the dict of
            :func:`~torchmimesis.occlusion.body_capsules`, ``chunk`` not an int.
        ValueError: ``p_D`` not ``[P, n, 3]``, ``T`` not ``[4, 4]``, ``chunk`` below 1.
    """
    from .checks import check_float_tensor, check_int
    from .occlusion import _check_capsules

    check_float_tensor(p_D, "p_D", ndim=3, shape="[P, n, 3]")
    if p_D.shape[-1] != 3:
        raise ValueError(f"p_D must have shape [P, n, 3], got {list(p_D.shape)}")
    check_float_tensor(T, "T", ndim=2, shape="[4, 4]")
    if tuple(T.shape) != (4, 4):
        raise ValueError(f"T must have shape [4, 4], got {list(T.shape)}")
    _check_capsules(capsules)
    check_int(chunk, "chunk", low=1)
    from .occlusion import OCCLUSION_TOL, SIGHT_MARGIN, _closest_parameters
    from .rigid import transform_points

    T = T.to(p_D)
    scale = float(capsules.get("scale", 1.0))       # the margins are sized like the body, as there
    margin, tol = SIGHT_MARGIN * scale, OCCLUSION_TOL * scale
    ia, ib, radius = capsules["a"], capsules["b"], capsules["radius"].to(p_D)
    free = ~capsules["attached"]                                             # [n, C]
    extra = transform_points(T, capsules["extra_D"].to(p_D))                 # [E, 3]
    fused = _fma_dots_match(p_D.dtype, p_D.device)
    out = []
    for s0 in range(0, p_D.shape[0], chunk):
        p = transform_points(T, p_D[s0: s0 + chunk])                         # [t, n, 3]
        vis = camera.in_view(p)
        t_, n = vis.shape
        pts = torch.cat([p, extra.unsqueeze(0).expand(t_, -1, 3)], dim=-2)
        qa, qb = pts.index_select(1, ia), pts.index_select(1, ib)            # [t, C, 3]
        dist = p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        end = p * (1.0 - margin / dist).clamp_min(0.0)
        d2 = qb - qa
        e = (d2 * d2).sum(-1).unsqueeze(1)                                   # [t, 1, C]
        qq = (qa * qa).sum(-1).unsqueeze(1)
        f = -(d2 * qa).sum(-1).unsqueeze(1)
        a = (end * end).sum(-1).unsqueeze(-1)                                # [t, n, 1]
        # bound: a point within `radius` of the axis lies within R = |d2| / 2 + radius of the
        # axis midpoint m, so the sight ray must pass within R of m (the angle test) and the
        # segment must reach |m| - R (the depth test)
        m = qa + 0.5 * d2
        mm = (m * m).sum(-1).unsqueeze(1)                                    # [t, 1, C]
        R = 0.5 * e.sqrt() + radius + (1e-3 + 3e-5 * mm)                     # + the bound's round-off
        inside = mm <= R * R                                                 # the camera within reach
        thr = torch.where(inside, torch.full_like(mm, -torch.finfo(mm.dtype).max), (mm - R * R).clamp_min(0.0).sqrt())
        len_end = a.sqrt()
        C = qa.shape[1]
        em = torch.bmm(end, m.transpose(1, 2))                               # [t, n, C] end . m
        cand = em >= len_end * thr
        cand &= len_end >= mm.sqrt() - R
        cand &= free
        cand &= vis.unsqueeze(-1)
        idx = cand.nonzero()                                                 # [P, 3]: pairs that may block
        if idx.shape[0]:
            ti, ki, ci = idx.unbind(1)
            tk = ti * n + ki                                                 # t * n + k
            tc = ti * C + ci                                                 # t * C + c
            a_ = a.reshape(-1).take(tk)
            e_, qq_, f_ = e.reshape(-1).take(tc), qq.reshape(-1).take(tc), f.reshape(-1).take(tc)
            if fused:
                end_k = end.reshape(-1, 3).index_select(0, tk)
                b_ = _fma_dot(end_k, d2.reshape(-1, 3).index_select(0, tc))
                c_ = -_fma_dot(end_k, qa.reshape(-1, 3).index_select(0, tc))
            else:
                prod = torch.bmm(torch.cat([end, p], 1), torch.cat([d2, qa], 1).transpose(1, 2))   # [t, 2n, 2C]
                pf = prod.reshape(-1)
                row = ti * (4 * n * C) + ki * (2 * C) + ci                   # (t, k, c) in [t, 2n, 2C]
                b_, c_ = pf.take(row), -pf.take(row + C)
            s, t = _closest_parameters(a_, b_, c_, e_, f_, qq_, 1e-12)
            dd = s * s * a_ + qq_ + t * t * e_ + 2.0 * s * c_ - 2.0 * s * t * b_ - 2.0 * t * f_
            r_ = radius.take(ci)
            blocked = dd.clamp_min(0.0).sqrt() < (r_ - tol)
            # of those, the capsules that do not contain the marker hide it
            keep = blocked.nonzero().squeeze(-1)
            tk, tc, e_, qq_, f_, r_ = tk[keep], tc[keep], e_[keep], qq_[keep], f_[keep], r_[keep]
            if fused:
                p_k = p.reshape(-1, 3).index_select(0, tk)
                pq = _fma_dot(p_k, qa.reshape(-1, 3).index_select(0, tc))   # p . qa
                rd = _fma_dot(p_k, d2.reshape(-1, 3).index_select(0, tc)) + f_   # p . d2 + f
            else:
                row = row[keep]
                pq = pf.take(row + 2 * n * C + C)
                rd = pf.take(row + 2 * n * C) + f_
            rr = ((p * p).sum(-1).reshape(-1).take(tk) - 2.0 * pq + qq_).clamp_min(0.0)
            tiny = torch.finfo(a_.dtype).tiny
            seg = e_ > torch.clamp(1e-12 * torch.maximum(e_, rr), min=tiny)
            tt = (rd / torch.where(seg, e_, torch.ones_like(e_))).clamp(0, 1) * seg
            d_marker = (rr - 2.0 * tt * rd + tt * tt * e_).clamp_min(0.0).sqrt()
            hidden = torch.zeros(t_ * n, dtype=torch.bool, device=p.device)
            hidden[tk[d_marker >= r_]] = True
            vis = vis & ~hidden.reshape(t_, n)
        out.append(vis)
    return torch.cat(out) if out else torch.zeros(p_D.shape[:2], dtype=torch.bool, device=p_D.device)


def _fma_dot(x: Tensor, y: Tensor) -> Tensor:
    """``x . y`` of float32 rows ``[P, 3]`` as the batched matmul forms it on the CPU: fused
    multiply-adds in coordinate order (each float32 product exact in float64, each sum rounded
    once to float32)."""
    xy = x.double() * y.double()
    acc = xy[:, 0].float()
    acc = (acc.double() + xy[:, 1]).float()
    return (acc.double() + xy[:, 2]).float()


_FMA_MATCH: dict = {}


def _fma_dots_match(dtype, device) -> bool:
    """Whether :func:`_fma_dot` gives the bits of ``torch.bmm`` (the products of the exact test,
    :func:`~torchmimesis.occlusion.occluded`) for ``dtype`` on ``device``: checked once on random
    rows of the exact test's shapes (a third of random 3-term products differ between summation
    orders, so another order is seen at once); float32 only (float64 has no wider type to round
    from), else the products are read from one batched matmul."""
    key = (dtype, str(device))
    if key not in _FMA_MATCH:
        ok = dtype == torch.float32
        if ok:
            g = torch.Generator().manual_seed(0)
            x = torch.randn(64, 16, 3, generator=g).to(device)
            y = torch.randn(64, 14, 3, generator=g).to(device)
            ref = torch.bmm(x, y.transpose(1, 2))
            got = _fma_dot(x.unsqueeze(2).expand(-1, -1, 14, -1).reshape(-1, 3),
                           y.unsqueeze(1).expand(-1, 16, -1, -1).reshape(-1, 3))
            ok = bool(torch.equal(got, ref.reshape(-1)))
        _FMA_MATCH[key] = ok
    return _FMA_MATCH[key]
