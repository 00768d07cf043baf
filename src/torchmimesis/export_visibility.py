"""The visibility evidence of a view inside an exported graph, tensor-only: which of a symbol
set's sampled configurations show each marker to the camera (the self-occlusion test of
:func:`~torchmimesis.sight_culling.sight_culled_visibility`, the same booleans), and the
per-marker Bernoulli log-probabilities of :func:`~torchmimesis.occlusion.visibility_log_probs`
folded into the weights the scorers add (``vis_w [n, G]``, ``vis_c [G]``).

Every (marker, capsule) pair is decided by the exact test that
:func:`~torchmimesis.sight_culling.sight_culled_visibility` applies to the pairs its bounds let
through (the operations of the simulator's occlusion test, in the same order and dtype, float32),
here on every pair: the library's bounds only skip pairs that test cannot block, so the booleans
are bit for bit those of the library's visibility model (the camera recognizer's tests compare
them). The dot products are read from one batched matmul (whose bits the library's test
reproduces), the sight margin and tolerance are sized by the body as there, and the segments'
closest points are :func:`~torchmimesis.occlusion.closest_parameters`, the library's own.

Shapes: ``P`` configurations (``G`` Gaussians of ``S`` samples each), ``n`` markers, ``C``
capsules, ``E`` extra capsule points.
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from .export_camera import project
from .occlusion import closest_parameters

__all__ = ["sight_visibility", "visibility_weights"]



def sight_visibility(p_D: Tensor, T: Tensor, focal: Tensor, pixel_size: Tensor, center: Tensor, kappa: Tensor,
                     image_wh: Tensor, ia: Tensor, ib: Tensor, radius: Tensor, free: Tensor, extra_D: Tensor,
                     margin: float, tol: float) -> Tensor:
    """Which markers of ``p_D [P, n, 3]`` (float32, {D}) the views ``T [U, 4, 4]`` show: in the
    image (``image_wh [2]`` width, height) and hidden by no capsule (``ia, ib [C]`` indices into
    the markers then ``extra_D [E, 3]``, ``radius [C]``, ``free [n, C]`` the pairs that may block;
    ``margin``, ``tol`` as ``SIGHT_MARGIN``, ``OCCLUSION_TOL``) -> bool ``[U, P, n]``. Memory is
    about 30 ``[U, P, n, C]`` float32 tensors: give a few thousand configurations at a time."""
    U = T.shape[0]
    T = T.to(p_D.dtype)
    Rt, tr = T[:, :3, :3].transpose(-1, -2), T[:, :3, 3]
    p = (torch.matmul(p_D.unsqueeze(0), Rt.unsqueeze(1)) + tr[:, None, None, :]).flatten(0, 1)  # [U P, n, 3]
    uv = project(p, focal, pixel_size, center, kappa)
    u, v = uv[..., 0], uv[..., 1]
    vis = (u >= -0.5) & (u < image_wh[0] - 0.5) & (v >= -0.5) & (v < image_wh[1] - 0.5)
    P, n = vis.shape[0], vis.shape[1]
    extra = torch.matmul(extra_D.unsqueeze(0), Rt) + tr[:, None, :]          # [U, E, 3]
    extra = extra.unsqueeze(1).expand(U, p_D.shape[0], extra.shape[1], 3).flatten(0, 1)
    pts = torch.cat([p, extra], dim=-2)
    qa, qb = pts.index_select(1, ia), pts.index_select(1, ib)                # [U P, C, 3]
    dist = p.norm(2.0, -1, True).clamp_min(1e-12)
    end = p * (1.0 - margin / dist).clamp_min(0.0)
    d2 = qb - qa
    e = (d2 * d2).sum(-1).unsqueeze(1)                                       # [U P, 1, C]
    qq = (qa * qa).sum(-1).unsqueeze(1)
    f = -(d2 * qa).sum(-1).unsqueeze(1)
    a = (end * end).sum(-1).unsqueeze(-1)                                    # [U P, n, 1]
    m = qa + 0.5 * d2
    mm = (m * m).sum(-1).unsqueeze(1)
    Rb = 0.5 * e.sqrt() + radius + (1e-3 + 3e-5 * mm)
    inside = mm <= Rb * Rb
    thr = torch.where(inside, torch.full_like(mm, -3.4028234663852886e38), (mm - Rb * Rb).clamp_min(0.0).sqrt())
    len_end = a.sqrt()
    C = qa.shape[1]
    prod = torch.bmm(torch.cat([end, p], 1), torch.cat([d2, qa, m], 1).transpose(1, 2))  # [U P, 2n, 3C]
    cand = prod[:, :n, 2 * C:] >= len_end * thr
    cand = cand & (len_end >= mm.sqrt() - Rb)
    cand = cand & free
    cand = cand & vis.unsqueeze(-1)
    b_, c_ = prod[:, :n, :C], -prod[:, :n, C:2 * C]
    s, t = closest_parameters(a, b_, c_, e, f, qq, 1e-12, 1.1754943508222875e-38)
    dd = s * s * a + qq + t * t * e + 2.0 * s * c_ - 2.0 * s * t * b_ - 2.0 * t * f
    blocked = dd.clamp_min(0.0).sqrt() < (radius - tol)
    pq = prod[:, n:, C:2 * C]                                                # p . qa
    rr = ((p * p).sum(-1).unsqueeze(-1) - 2.0 * pq + qq).clamp_min(0.0)
    rd = prod[:, n:, :C] + f                                                 # p . d2 + f
    seg = e > torch.clamp(1e-12 * torch.maximum(e, rr), min=1.1754943508222875e-38)
    tt = (rd / torch.where(seg, e, torch.ones_like(e))).clamp(0, 1) * seg
    d_marker = (rr - 2.0 * tt * rd + tt * tt * e).clamp_min(0.0).sqrt()
    hidden = (cand & blocked & (d_marker >= radius)).any(-1)
    return (vis & ~hidden).view(U, -1, n)


def visibility_weights(vis: Tensor, G: int, prior: float, dtype: torch.dtype) -> Tuple[Tensor, Tensor]:
    """Sampled visibility ``vis [U, G S, n]`` bool -> ``(vis_w [U, n, G], vis_c [U, G])`` float64: with
    ``p = (n_seen + prior) / (S + 2 prior)`` per Gaussian and marker (the log-probabilities
    rounded to ``dtype``, the symbols' dtype, as the library's view model keeps them),
    ``vis_w = log p - log(1 - p)`` and ``vis_c = sum log(1 - p)``: a frame's evidence is
    ``seen [n] @ vis_w + vis_c``."""
    U, n = vis.shape[0], vis.shape[-1]
    S = vis.shape[1] // G
    p = (vis.view(U, G, S, n).sum(2).to(torch.float64) + prior) / (S + 2.0 * prior)
    lp = torch.log(p).to(dtype).to(torch.float64)
    lq = torch.log1p(-p).to(dtype).to(torch.float64)
    return (lp - lq).transpose(1, 2).contiguous(), lq.sum(-1)
