"""The occlusion test of many sampled configurations for one view, culled to the pairs that can block.

A view's visibility model (:meth:`torchmimesis.view.ViewCache.visibility_model`) puts every
sampled configuration of every Gaussian through the self-occlusion test of
:func:`~torchmimesis.occlusion.visibility`. :func:`sight_culled_visibility` gives the same
booleans while testing exactly only the (marker, capsule) pairs a cheap bound lets block (a few
per cent of them), reading every dot product the exact test needs from one batched product per
block of configurations.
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
    of the axis' midpoint. A few per cent of the pairs pass, so most of the elementwise work of
    the exact test is skipped; its dot products come from the same batched products as there,
    so the booleans are the same.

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
    ia, ib, radius = capsules["a"], capsules["b"], capsules["radius"].to(p_D)
    free = ~capsules["attached"]                                             # [n, C]
    extra = transform_points(T, capsules["extra_D"].to(p_D))                 # [E, 3]
    out = []
    for s0 in range(0, p_D.shape[0], chunk):
        p = transform_points(T, p_D[s0: s0 + chunk])                         # [t, n, 3]
        vis = camera.in_view(p)
        t_, n = vis.shape
        pts = torch.cat([p, extra.unsqueeze(0).expand(t_, -1, 3)], dim=-2)
        qa, qb = pts.index_select(1, ia), pts.index_select(1, ib)            # [t, C, 3]
        dist = p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        end = p * (1.0 - SIGHT_MARGIN / dist).clamp_min(0.0)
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
        # every dot product of a sight end or marker with a capsule, as the exact test forms them
        prod = torch.bmm(torch.cat([end, p], 1), torch.cat([d2, qa, m], 1).transpose(1, 2))   # [t, 2n, 3C]
        em = prod[:, :n, 2 * C:]                                             # end . m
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
            row = ti * (6 * n * C) + ki * (3 * C) + ci                       # (t, k, c) in [t, 2n, 3C]
            pf = prod.reshape(-1)
            b_, c_ = pf.take(row), -pf.take(row + C)
            s, t = _closest_parameters(a_, b_, c_, e_, f_, qq_, 1e-12)
            dd = s * s * a_ + qq_ + t * t * e_ + 2.0 * s * c_ - 2.0 * s * t * b_ - 2.0 * t * f_
            r_ = radius.take(ci)
            blocked = dd.clamp_min(0.0).sqrt() < (r_ - OCCLUSION_TOL)
            # of those, the capsules that do not contain the marker hide it
            keep = blocked.nonzero().squeeze(-1)
            tk, e_, qq_, f_, r_, row = tk[keep], e_[keep], qq_[keep], f_[keep], r_[keep], row[keep]
            pm = p.reshape(-1, 3).index_select(0, tk)
            pq = pf.take(row + 3 * n * C + C)                                # p . qa
            rr = ((pm * pm).sum(-1) - 2.0 * pq + qq_).clamp_min(0.0)
            rd = pf.take(row + 3 * n * C) + f_                               # p . d2 + f
            tiny = torch.finfo(a_.dtype).tiny
            seg = e_ > torch.clamp(1e-12 * torch.maximum(e_, rr), min=tiny)
            tt = (rd / torch.where(seg, e_, torch.ones_like(e_))).clamp(0, 1) * seg
            d_marker = (rr - 2.0 * tt * rd + tt * tt * e_).clamp_min(0.0).sqrt()
            hidden = torch.zeros(t_ * n, dtype=torch.bool, device=p.device)
            hidden[tk[d_marker >= r_]] = True
            vis = vis & ~hidden.reshape(t_, n)
        out.append(vis)
    return torch.cat(out) if out else torch.zeros(p_D.shape[:2], dtype=torch.bool, device=p_D.device)
