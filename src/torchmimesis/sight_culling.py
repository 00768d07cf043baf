"""The occlusion test of many sampled configurations for one view, culled to the pairs that can block.

A view's visibility model (:meth:`torchmimesis.view.ViewCache.visibility_model`) puts every
sampled configuration of every Gaussian through the self-occlusion test of
:func:`~torchmimesis.occlusion.visibility`. :func:`sight_culled_visibility` gives the same
booleans while testing exactly only the (marker, capsule) pairs that two cheap bounds let block
(about one in thirty of them).

Layout: the configurations are the contiguous last dimension of every array (coordinate planes
``[3, n, P]`` for the markers, ``[3, C, P]`` for the capsules), so the bounds over every pair are
``[n, C, t]`` elementwise passes whose operands broadcast over leading dimensions only (a
broadcast in the last dimension, or a batched matmul of ``[n, 3] @ [3, C]`` blocks, costs several
times more per pair on the CPU).

Bits: the booleans are those of :func:`~torchmimesis.occlusion.occluded` on the points of
:func:`~torchmimesis.rigid.transform_points` and :meth:`~torchmimesis.camera.Camera.in_view`.
The rigid map of the planes is one ``[3, 3] @ [3, n P]`` product and the pixel test repeats
:func:`~torchmimesis.camera.project_points`' operations on planes; each is checked once per dtype
and device against the marker-major form (else that form is used). The exact test's dot products
are formed for the pairs that pass only, with the bits of its batched matmul: on the CPU in
float32 that matmul forms a 3-term dot product as fused multiply-adds in coordinate order, which
:func:`_fma_dot` repeats in float64 (each float32 product is exact there); where a check finds the
matmul forming them otherwise (float64, another device or library) they are read from one batched
matmul of every pair instead. With :func:`_fma_dot`, whose operations are elementwise, a pair
whose inputs hold the same bits in every configuration (a static marker against the trunk or the
head) is tested in configuration 0 only (:func:`_constant_pairs`).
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
    only where two cheap bounds allow it: the pair is not attached, the marker is in view, the
    sight segment passes within ``radius + half axis length`` of the axis' midpoint and reaches
    that sphere (about a tenth of the pairs), and the sight line passes within the radius of the
    axis' line (about a third of those). Each bound is widened past its float32 round-off (1 mm,
    and a relative slack), so it keeps every pair the exact test blocks and the booleans are the
    same.

    Args:
        p_D: ``[P, n, 3]`` marker positions in {D}; T: ``[4, 4]`` view; camera: the camera (of
            ``p_D``'s dtype); capsules: :func:`~torchmimesis.occlusion.body_capsules` (that dtype);
            chunk: configurations whose ``[n, C, chunk]`` bounds are formed at once.

    Returns:
        bool ``[P, n]``.

    Raises:
        TypeError: ``p_D`` or ``T`` not float tensors, ``capsules`` not the dict of
            :func:`~torchmimesis.occlusion.body_capsules`, ``chunk`` not an int, the camera of
            another dtype or device.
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
    if camera.dtype != p_D.dtype or camera.device != p_D.device:
        raise TypeError(f"camera must have p_D's dtype and device ({p_D.dtype}, {p_D.device}), got "
                        f"{camera.dtype}, {camera.device}")
    from .occlusion import OCCLUSION_TOL, SIGHT_MARGIN
    from .rigid import transform_points

    P, n = p_D.shape[:2]
    if P == 0:
        return torch.zeros(0, n, dtype=torch.bool, device=p_D.device)
    T = T.to(p_D)
    scale = float(capsules.get("scale", 1.0))       # the margins are sized like the body, as there
    margin, tol = SIGHT_MARGIN * scale, OCCLUSION_TOL * scale
    radius = capsules["radius"].to(p_D)
    p, p_rows = _camera_planes(T, p_D)                                        # [3, n, P], [P, n, 3]
    vis = _in_view(p, camera)                                                 # [n, P]
    dist = p_rows.norm(dim=-1).clamp_min(1e-12).t()                           # [n, P], occluded's bits
    end = p * (1.0 - margin / dist).clamp_min(0.0)                            # shortened sight segment end
    a = _dot(end, end)
    extra = transform_points(T, capsules["extra_D"].to(p_D))                  # [E, 3]
    pts = torch.cat([p, extra.t().unsqueeze(2).expand(3, -1, P)], dim=1)      # [3, n + E, P]
    qa, qb = pts.index_select(1, capsules["a"]), pts.index_select(1, capsules["b"])   # [3, C, P]
    d2 = qb - qa
    e, qq, f = _dot(d2, d2), _dot(qa, qa), -_dot(d2, qa)                      # [C, P]
    same = _constant_pairs(p, end, capsules) if _fma_dots_match(a.dtype, a.device) else None
    skip = capsules["attached"] if same is None else capsules["attached"] | same
    kt, ct = _candidates(end, a, vis, qa, d2, e, qq, radius, skip, scale, chunk)
    hidden = _exact(p, end, a, qa, d2, e, qq, f, radius, tol, kt, ct).view(n, P)
    if same is not None and bool(same.any()):                               # tested in configuration 0 only
        k0, c0 = same.nonzero().unbind(1)
        hidden0 = _exact(p, end, a, qa, d2, e, qq, f, radius, tol, k0 * P, c0 * P).view(n, P)[:, 0]
        hidden[hidden0] = True
    return (vis & ~hidden).t().contiguous()


def _constant_pairs(p: Tensor, end: Tensor, capsules: dict) -> Tensor:
    """The pairs not attached whose every input to the exact test is the same in every
    configuration -> bool ``[n, C]``: the marker's planes and sight segment end hold one value
    along the configurations (the static markers, compared bit for bit) and so do both ends of
    the capsule's axis (static markers or extra points). The exact test's operations are
    elementwise (:func:`_fma_dot`'s products included), so such a pair's decision in
    configuration 0 is its decision in every configuration."""
    const = None
    for x in (p, end):                                 # the same bits: the largest word is the smallest
        w = x.view(torch.int32) if x.dtype == torch.float32 else x.view(torch.int64)
        c = (w.amax(2) == w.amin(2)).all(0)
        const = c if const is None else const & c                             # [n]
    E = capsules["extra_D"].shape[0]
    pts = torch.cat([const, torch.ones(E, dtype=torch.bool, device=const.device)])
    fixed = pts.index_select(0, capsules["a"]) & pts.index_select(0, capsules["b"])   # [C]
    return const.unsqueeze(1) & fixed.unsqueeze(0) & ~capsules["attached"]


def _dot(x: Tensor, y: Tensor) -> Tensor:
    """``x . y`` over the planes ``[3, ...]``, summed in coordinate order as ``(x * y).sum(-1)``
    sums the rows ``[..., 3]``."""
    return (x[0] * y[0] + x[1] * y[1]) + x[2] * y[2]


def _candidates(end, a, vis, qa, d2, e, qq, radius, attached, scale: float, chunk: int):
    """The pairs the bounds let block, as flat indices ``k P + t`` into the marker planes and
    ``c P + t`` into the capsule planes (``[Q]`` each, sorted by marker, capsule, configuration).

    The sphere bound: a point within ``radius`` of the axis lies within ``R = |d2| / 2 + radius``
    of the axis midpoint ``m``, so the sight ray (unit ``u``) must pass within ``R`` of ``m``
    (``u . m >= sqrt(|m|^2 - R^2)`` unless the camera lies within ``R`` of ``m``) and the segment
    must reach ``|m| - R``. The line bound: the sight line and the axis' line come within
    ``|u . N| / |u x d2|`` with ``N = d2 x qa``, at least ``|u . N| / |d2|``, which must not exceed
    the radius: ``|u . N| / (rho |d2|) <= 1`` (0 for the head's sphere, ``d2 = 0``). ``R`` and
    ``rho`` are widened by 1 mm and by ``3e-5`` times the squared distance (``R`` twice that;
    ``|d2|^2`` by ``1e-4 + 1e-5 |qa| / rho`` relative) past the float32 round-off of these tests and
    of the exact test's distance, whose expanded squares lose about ``1e-7`` of the squared distance
    from the camera. A pair passes where the maximum of ``1 + thr - u . m``, ``1 + |m| - R - |end|``
    and the line bound is at most 1 (the added 1 rounds by under ``1e-7 (|m| + 1)``, far inside
    the 2 mm of ``R``; an attached pair's line bound is infinite, a NaN fails)."""
    n, P = a.shape
    C = qa.shape[1]
    rad = radius.unsqueeze(1)                                                 # [C, 1]
    m = torch.add(qa, d2, alpha=0.5)
    mm = _dot(m, m)
    R = 0.5 * e.sqrt() + rad + (2e-3 * scale + 6e-5 * mm)
    RR = R * R
    inside = mm <= RR                                                         # the camera within reach
    thr1 = (mm - RR).clamp_min_(0.0).sqrt_().add_(1.0).masked_fill_(inside, -torch.finfo(mm.dtype).max)   # 1 + thr
    near1 = mm.sqrt().sub_(R).add_(1.0)
    len_end = a.sqrt()
    reach = torch.where(vis, len_end, float("-inf"))                          # hidden by the image: no pair
    u = end / len_end.clamp_min(torch.finfo(a.dtype).tiny)                    # [3, n, P] (0 at the camera)
    rho = rad + (1e-3 * scale + 3e-5 * qq)                                   # [C, P]
    e_slack = e * (1.0 + 1e-4 + 1e-5 * qq.sqrt() / rho)
    inv = torch.where(e_slack > 0, (rho * e_slack.sqrt()).reciprocal_(), 0.0)   # 0 for a sphere
    N = torch.empty_like(qa)                                           # [3, C, P]: d2 x qa / (rho |d2|)
    for i, (j, k) in enumerate(((1, 2), (2, 0), (0, 1))):
        torch.mul(d2[j], qa[k], out=N[i]).addcmul_(d2[k], qa[j], value=-1).mul_(inv)
    pen = torch.where(attached, float("inf"), 0.0).to(a).unsqueeze(2)         # [n, C, 1]: attached pairs out
    kts, cts = [], []
    for s0 in range(0, P, chunk):
        s1 = min(P, s0 + chunk)
        t_ = s1 - s0
        uu = [u[i, :, s0:s1].unsqueeze(1) for i in range(3)]                  # [n, 1, t]
        x = torch.empty(n, C, t_, dtype=a.dtype, device=a.device)
        y = torch.empty_like(x)
        torch.addcmul(thr1[:, s0:s1], uu[0], m[0, :, s0:s1], value=-1, out=x)   # sphere: 1 + thr - u . m
        x.addcmul_(uu[1], m[1, :, s0:s1], value=-1).addcmul_(uu[2], m[2, :, s0:s1], value=-1)
        torch.sub(near1[:, s0:s1], reach[:, s0:s1].unsqueeze(1), out=y)       # depth: 1 + |m| - R - |end|
        torch.maximum(x, y, out=x)
        torch.addcmul(pen, uu[0], N[0, :, s0:s1], out=y)                      # line: |u . N| / (rho |d2|)
        y.addcmul_(uu[1], N[1, :, s0:s1]).addcmul_(uu[2], N[2, :, s0:s1]).abs_()
        torch.maximum(x, y, out=x)
        idx = _flat_nonzero(x <= 1.0)                                         # (k, c, t) in [n, C, t]
        kc = idx // t_
        ti = idx - kc * t_ + s0
        k = kc // C
        kts.append(k * P + ti)
        cts.append((kc - k * C) * P + ti)
    return torch.cat(kts), torch.cat(cts)


def _flat_nonzero(mask: Tensor) -> Tensor:
    """``mask.view(-1).nonzero()`` as ``[Q]``: the words of eight booleans that hold one first (a
    scan of an eighth as many elements), then the booleans of those words."""
    flat = mask.reshape(-1)
    if flat.numel() % 8:
        return flat.nonzero().squeeze(1)
    w = flat.view(torch.int64).nonzero().squeeze(1)
    j = flat.view(-1, 8).index_select(0, w).view(-1).nonzero().squeeze(1)
    return w.index_select(0, j >> 3) * 8 + (j & 7)


def _exact(p, end, a, qa, d2, e, qq, f, radius, tol: float, kt: Tensor, ct: Tensor) -> Tensor:
    """:func:`~torchmimesis.occlusion.occluded`'s test of the pairs ``(kt, ct)`` (flat indices
    of :func:`_candidates`) with its operations and bits -> bool ``[n P]``, True where a capsule
    hides the marker."""
    from .occlusion import _closest_parameters

    n, P = a.shape
    fused = _fma_dots_match(a.dtype, a.device)
    ev, pv, dv, qv = end.reshape(3, -1), p.reshape(3, -1), d2.reshape(3, -1), qa.reshape(3, -1)
    E = [ev[i].index_select(0, kt).double() for i in range(3)] if fused else None
    D = [dv[i].index_select(0, ct) for i in range(3)]
    A = [qv[i].index_select(0, ct) for i in range(3)]
    a_ = a.reshape(-1).index_select(0, kt)
    e_, qq_, f_ = (x.reshape(-1).index_select(0, ct) for x in (e, qq, f))
    if fused:
        D, A = [x.double() for x in D], [x.double() for x in A]
        b_, c_ = _fma_dot(E, D), -_fma_dot(E, A)
    else:
        prod, rows = _pair_products(end, p, d2, qa, kt, ct)
        b_, c_ = prod.index_select(0, rows), -prod.index_select(0, rows + 1)
    s, t = _closest_parameters(a_, b_, c_, e_, f_, qq_, 1e-12)
    dd = s * s * a_ + qq_ + t * t * e_ + 2.0 * s * c_ - 2.0 * s * t * b_ - 2.0 * t * f_
    r_ = radius.index_select(0, ct // P)
    blocked = dd.clamp_min(0.0).sqrt() < (r_ - tol)
    # of those, the capsules that do not contain the marker hide it
    keep = blocked.nonzero().squeeze(-1)
    kt, e_, qq_, f_, r_ = (x.index_select(0, keep) for x in (kt, e_, qq_, f_, r_))
    pk = [pv[i].index_select(0, kt) for i in range(3)]
    if fused:
        pd = [x.double() for x in pk]
        pq = _fma_dot(pd, [x.index_select(0, keep) for x in A])               # p . qa
        rd = _fma_dot(pd, [x.index_select(0, keep) for x in D]) + f_          # p . d2 + f
    else:
        rows = rows.index_select(0, keep)
        pq, rd = prod.index_select(0, rows + 3), prod.index_select(0, rows + 2) + f_
    rr = (_dot(pk, pk) - 2.0 * pq + qq_).clamp_min(0.0)
    tiny = torch.finfo(a_.dtype).tiny
    seg = e_ > torch.clamp(1e-12 * torch.maximum(e_, rr), min=tiny)
    tt = (rd / torch.where(seg, e_, torch.ones_like(e_))).clamp(0, 1) * seg
    d_marker = (rr - 2.0 * tt * rd + tt * tt * e_).clamp_min(0.0).sqrt()
    hidden = torch.zeros(n * P, dtype=torch.bool, device=a.device)
    hidden[kt[d_marker >= r_]] = True
    return hidden


def _pair_products(end, p, d2, qa, kt: Tensor, ct: Tensor):
    """The exact test's dot products read from one batched matmul of every pair, as
    :func:`~torchmimesis.occlusion.occluded` forms them: ``(prod, rows)`` with ``end . d2``,
    ``end . qa``, ``p . d2``, ``p . qa`` of pair ``j`` at ``prod[rows[j] + 0, 1, 2, 3]``."""
    n, P = end.shape[1:]
    C = d2.shape[1]
    left = torch.cat([end, p], 1).permute(2, 1, 0).contiguous()               # [P, 2n, 3]
    right = torch.cat([d2, qa], 1).permute(2, 1, 0).contiguous()              # [P, 2C, 3]
    prod = torch.bmm(left, right.transpose(1, 2)).view(P, 2, n, 2, C).permute(0, 2, 4, 1, 3).reshape(-1)   # [P, n, C, 2, 2]
    k, t, c = kt // P, kt % P, ct // P
    return prod, ((t * n + k) * C + c) * 4


def _fma_dot(x: list, y: list) -> Tensor:
    """``x . y`` of float32 planes (three ``[Q]`` tensors each, given in float64) as the batched
    matmul forms it on the CPU in float32: fused multiply-adds in coordinate order (each float32
    product exact in float64, each sum rounded once to float32)."""
    acc = (x[0] * y[0]).float()
    acc = (acc.double() + x[1] * y[1]).float()
    return (acc.double() + x[2] * y[2]).float()


_FMA_MATCH: dict = {}
_PLANES_MATCH: dict = {}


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
            xs = x.unsqueeze(2).expand(-1, -1, 14, -1).reshape(-1, 3).t()
            ys = y.unsqueeze(1).expand(-1, 16, -1, -1).reshape(-1, 3).t()
            got = _fma_dot(list(xs.double()), list(ys.double()))
            ok = bool(torch.equal(got, ref.reshape(-1)))
        _FMA_MATCH[key] = ok
    return _FMA_MATCH[key]


def _camera_planes(T: Tensor, p_D: Tensor):
    """``p_D [P, n, 3]`` moved into {C}: ``(planes [3, n, P], rows [P, n, 3])``, both with the bits
    of :func:`~torchmimesis.rigid.transform_points`. The planes are one ``[3, 3] @ [3, n P]``
    product where a check (once per dtype and device, on random points of the bundled set's size)
    finds it giving those bits, else the rows are mapped and transposed."""
    from .rigid import transform_points

    P, n = p_D.shape[:2]
    if _planes_match(p_D.dtype, p_D.device):
        flat = p_D.permute(2, 1, 0).reshape(3, -1)                            # [3, n P]
        planes = (T[:3, :3] @ flat + T[:3, 3:]).view(3, n, P)
        return planes, planes.permute(2, 1, 0).contiguous()
    rows = transform_points(T, p_D)
    return rows.permute(2, 1, 0).contiguous(), rows


def _planes_match(dtype, device) -> bool:
    key = (dtype, str(device))
    if key not in _PLANES_MATCH:
        from .rigid import transform_points

        g = torch.Generator().manual_seed(0)
        x = (3.0 * torch.randn(4096, 16, 3, generator=g, dtype=torch.float64)).to(device=device, dtype=dtype)
        q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3], T[:3, 3] = q * torch.sign(torch.linalg.det(q)), torch.randn(3, generator=g, dtype=torch.float64)
        T = T.to(device=device, dtype=dtype)
        ref = transform_points(T, x).permute(2, 1, 0)
        got = (T[:3, :3] @ x.permute(2, 1, 0).reshape(3, -1) + T[:3, 3:]).view(ref.shape)
        _PLANES_MATCH[key] = bool(torch.equal(got, ref))
    return _PLANES_MATCH[key]


def _in_view(p: Tensor, camera) -> Tensor:
    """:meth:`~torchmimesis.camera.Camera.in_view` of the planes ``p [3, ...]`` -> bool ``[...]``:
    :func:`~torchmimesis.camera.project_points`' operations in its order, on planes."""
    x, y, z = p[0], p[1], p[2]
    front = z > 0
    zs = torch.where(front, z, torch.ones_like(z))
    dx = camera.focal * x / zs
    dy = camera.focal * y / zs
    disc = 1 - 4 * camera.kappa * (dx * dx + dy * dy)
    ok = front & (disc >= 0)
    q1 = 1 + torch.sqrt(torch.where(ok, disc, torch.ones_like(disc)))
    ps, c = camera.pixel_size, camera.center
    u = 2 * dx / (q1 * ps[0]) + c[0]
    v = 2 * dy / (q1 * ps[1]) + c[1]
    w, h = camera.image_size
    return ok & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
