"""A view's moments from the cached particles / sigma points, moving and static markers apart.

A joint-space symbol set converted to {D} by Monte Carlo or the unscented transform keeps its
particles and their marker positions (:class:`~torchmimesis.conversion_cache.ConversionCache`). The
static markers (waist, hips, chest, shoulders: fixed to the trunk, whose frame is {D}) sit at
the same point in every particle of every Gaussian, so for any view and any marker-wise map
``g`` (projection, eq 8, ray slopes) their images are one constant: their means are that
constant and their rows and columns of the covariance and of ``Cov(theta, y)`` are exactly zero.
:func:`_cached_view_moments` therefore maps only the moving markers' particles (10 of 16 for the
bundled humanoid), forms their moments, and puts the static markers' images and the zero blocks
in place: the moments of mapping every marker, with the work of the moving ones alone.

Where the sigma points' central weight is negative (the unscented transform's default) the
covariance is projected onto the positive semi-definite cone where it has a negative eigenvalue
beyond round-off; a Cholesky factorization proves most blocks positive definite first, so the
eigenvalues are computed only for those it refuses (:func:`psd_project_checked`).

Shapes: ``G`` Gaussians, ``S`` particles per Gaussian, ``J`` joints, ``K`` markers (``Km``
moving), ``d`` outputs per marker of the map.
"""
from __future__ import annotations

from typing import Callable, Optional

import torch
from torch import Tensor

from .checks import check_float_tensor
from .linearized_moments import _all_finite
from .propagate import _psd_project

__all__ = ["marker_split", "psd_project_checked"]

#: At most this many moving-marker points (Gaussians x particles x moving markers) per block of
#: Gaussians: a block's coordinate planes and images (about 650 KB each in float64) are mapped
#: and reduced while in a core's cache. Measured on one CPU thread, views alternating with other
#: work as in a first call: 0.6-0.7 of the time of one block of every Gaussian (3 blocks for
#: the bundled symbols' 540 Gaussians x 41 sigma points x 10 moving markers; 131072 points per
#: block took about as long, 40960 a little longer).
_BLOCK_POINTS = 81920


def marker_split(x_D: Tensor) -> tuple[Tensor, Tensor]:
    """``(moving, static)`` marker indices of particle positions ``x_D [G, S, 3K]``: a marker is
    static where its position is the same in every particle of every Gaussian.

    Raises:
        TypeError: ``x_D`` not a float32/float64 tensor.
        ValueError: not ``[G, S, 3K]`` with G, S >= 1.
    """
    check_float_tensor(x_D, "x_D", ndim=3, shape="[G, S, 3K]")
    if x_D.shape[-1] % 3 or x_D.shape[0] == 0 or x_D.shape[1] == 0:
        raise ValueError(f"x_D must be [G, S, 3K] marker positions with G, S >= 1, got shape {list(x_D.shape)}")
    x = x_D.unflatten(-1, (x_D.shape[-1] // 3, 3))
    same = (x == x[:1, :1]).all(-1).flatten(0, 1).all(0)           # [K]
    return (~same).nonzero().squeeze(-1), same.nonzero().squeeze(-1)


def psd_project_checked(S: Tensor) -> Tensor:
    """``S [..., D, D]`` (symmetric) with its negative eigenvalues beyond round-off set to zero,
    as :func:`~torchmimesis.propagate._psd_project`; the matrices a Cholesky factorization
    accepts (positive definite, so without negative eigenvalues) are returned as they are and
    only the others are decomposed.

    Raises:
        TypeError: ``S`` not a float32/float64 tensor.
        ValueError: not ``[..., D, D]``, or NaN / inf.
    """
    check_float_tensor(S, "S", shape="[..., D, D]", finite=True)
    if S.dim() < 2 or S.shape[-1] != S.shape[-2]:
        raise ValueError(f"S must be square matrices [..., D, D], got shape {list(S.shape)}")
    return _psd_project_checked(S)


def _psd_project_checked(S: Tensor) -> Tensor:
    """:func:`psd_project_checked` without the argument checks."""
    if S.shape[-1] == 0 or S.numel() == 0:
        return S
    _, info = torch.linalg.cholesky_ex(S)
    refused = info != 0
    if not bool(refused.any()):
        return S
    S = S.clone()
    S[refused] = _psd_project(S[refused])
    return S


def _split_of(cache):
    """The cache's moving / static marker split, with the static markers' one position each
    ``[Ks, 3]`` (computed once per cache)."""
    split = getattr(cache, "split", None)
    if split is None:
        moving, static = marker_split(cache.x_D)
        x = cache.x_D.unflatten(-1, (cache.x_D.shape[-1] // 3, 3))
        split = (moving, static, x[0, 0].index_select(0, static))
        cache.split = split
    return split


def _moving_points(cache) -> Tensor:
    """The moving markers' particles ``[G, S, Km, 3]`` (computed once per cache, for a map given
    marker-major only)."""
    points = getattr(cache, "moving_points", None)
    if points is None:
        x = cache.x_D.unflatten(-1, (cache.x_D.shape[-1] // 3, 3))
        points = x.index_select(2, _split_of(cache)[0]).contiguous()
        cache.moving_points = points
    return points


def _moving_planes(cache) -> Tensor:
    """The moving markers' particles as coordinate planes ``[3, G, S, Km]`` (computed once per
    cache): a view's rigid map is then one ``[3, 3] @ [3, G S Km]`` product and a plane map's
    elementwise work runs on contiguous planes."""
    planes = getattr(cache, "moving_planes", None)
    if planes is None:
        x = cache.x_D.unflatten(-1, (cache.x_D.shape[-1] // 3, 3))
        planes = x.index_select(2, _split_of(cache)[0]).permute(3, 0, 1, 2).contiguous()
        cache.moving_planes = planes
    return planes


def _centered_theta(cache) -> Tensor:
    """The particles' offsets from the mean they are centred on, transposed: ``(theta -
    theta_mean)^T [G, J, S]`` (computed once per cache; what every view's ``Cov(theta, y)``
    multiplies)."""
    tc = getattr(cache, "centered_theta", None)
    if tc is None:
        tc = (cache.theta - cache.theta_mean[:, None, :]).mT.contiguous()
        cache.centered_theta = tc
    return tc


def _block_moments(tcT: Tensor, y: Tensor, wm: Optional[Tensor], wc: Optional[Tensor], mu: Tensor, Sigma: Tensor,
                   cross: Optional[Tensor]) -> None:
    """:func:`~torchmimesis.propagate.weighted_moments` of a block of Gaussians with the centred
    particles given (``tcT [g, J, S]``, :func:`_centered_theta`), the same operations for the
    mean and covariance: ``y [g, S, D]`` -> ``mu [g, D]``, ``Sigma [g, D, D]`` (symmetric),
    ``cross [g, J, D]`` (None: not computed), written into those (contiguous) tensors. ``y`` (the block's images,
    made for this call) is overwritten: it is shifted and centred in place, the same
    operations as into new tensors, so the same moments bit for bit with two passes' fewer
    buffers."""
    G, S = y.shape[:2]
    if wm is None:
        wm = torch.full((S,), 1.0 / S, dtype=y.dtype, device=y.device)
    if wc is None:
        wc = wm
    wm, wc = wm.expand(G, S), wc.expand(G, S)
    y0 = y[:, 0, :].clone()                # shift by a point (as weighted_moments)
    ys = y.sub_(y0[:, None, :])
    mus = torch.einsum("gs,gsd->gd", wm, ys)
    torch.add(y0, mus, out=mu)
    yc = ys.sub_(mus[:, None, :])
    ycw = yc * wc[..., None]
    A = ycw.mT @ yc
    torch.add(A, A.mT, out=Sigma).mul_(0.5)
    if cross is not None:
        torch.bmm(tcT, ycw, out=cross)


def _cached_view_moments(cache, T: Optional[Tensor], g_factory: Callable, mu_C: Tensor, d_out: int, *,
                         needs_front: bool, group: int, psd: bool, rows: Optional[Tensor] = None,
                         planes: Optional[Callable] = None, cross: bool = True):
    """Moments of ``y = g(R x + t)`` over the cached particles, the static markers mapped once.

    Args:
        cache: a :class:`~torchmimesis.conversion_cache.ConversionCache` (its ``x_D [G, S, 3K]``, ``theta
            [G, S, J]``, weights and ``theta_mean``); its ``split`` is filled on first use.
        T: ``[4, 4]`` rigid map {D} -> {C} (None: the identity).
        g_factory: ``mu [g, 3k] -> g`` as in :func:`~torchmimesis.projection._view_moments` (``g``
            maps ``[g, S, 3k] -> [g, S, d_out k]`` marker by marker, into a new tensor that is then
            centred in place; ``mu`` the Gaussians' mean marker positions in {C}).
        mu_C: ``[G, 3K]`` the Gaussians' mean marker positions in {C}.
        rows: ``[G']`` the Gaussians to convert (default: all); ``mu_C`` then holds theirs.
        planes: the same map on coordinate planes, ``(p [3, g, S, k], mu [3, g, k]) -> [d_out,
            g, S, k]`` (``mu`` the Gaussians' mean marker positions; e.g.
            :func:`~torchmimesis.marker_maps._ray_planes`): the moving markers' particles are
            then moved and mapped as planes (:func:`_moving_planes`), the same moments to
            round-off with a third of the elementwise work; None: ``g_factory``'s map on the
            marker-major particles.
        needs_front: every particle's markers must lie in front of the camera (z > 0).
        group: Gaussians per block (at most; fewer where a block would exceed
            :data:`_BLOCK_POINTS` points).
        psd: project the covariances onto the PSD cone (a negative central weight).
        cross: compute ``Cov(theta, y)`` (False: None in its place, one product per block
            fewer; mean and covariance the same bit for bit).

    Returns:
        ``(mu [G, d K], Sigma [G, d K, d K], cross [G, J, d K])`` (finite), or None where a
        particle falls outside the map's domain (behind the camera, a non-finite image) or the
        moments overflow: the caller then takes the general path, which drops or refuses such
        particles.
    """
    moving, static, xs = _split_of(cache)
    if moving.numel() == 0:
        return None
    tcT = _centered_theta(cache)                                              # [G, J, S]
    if planes is None:
        xm = _moving_points(cache)
    if rows is not None:
        tcT = tcT.index_select(0, rows)
        if planes is None:
            xm = xm.index_select(0, rows)
    G, K = tcT.shape[0], cache.x_D.shape[-1] // 3
    Km, d = moving.numel(), d_out
    dt, dev = cache.x_D.dtype, cache.x_D.device
    if T is not None:
        R, t = T[:3, :3].to(dt), T[:3, 3].to(dt)
        xs = xs @ R.mT + t
    mu3 = mu_C.unflatten(-1, (K, 3))
    ys = None
    if static.numel():
        if needs_front and not bool((xs[:, 2] > 0).all()):
            return None
        ys = g_factory(xs.reshape(1, -1))(xs.reshape(1, 1, -1))[0, 0]             # [d Ks]
        if not bool(torch.isfinite(ys).all()):
            return None
    mov_dims = (moving[:, None] * d + torch.arange(d, device=dev)).flatten()   # [d Km]
    lo = int(mov_dims[0])
    if bool((mov_dims == torch.arange(lo, lo + mov_dims.numel(), device=dev)).all()):
        mov_dims = slice(lo, lo + mov_dims.numel())       # the moving markers in one run: plain slices
    J = tcT.shape[1]
    Dm = Km * d
    mu_m = torch.empty(G, Dm, dtype=dt, device=dev)       # the moving markers' moments, block by block
    Sigma_m = torch.empty(G, Dm, Dm, dtype=dt, device=dev)
    cross_m = torch.empty(G, J, Dm, dtype=dt, device=dev) if cross else None
    if planes is not None:
        X = _moving_planes(cache)
        if rows is not None:
            X = X.index_select(1, rows)
    group = max(1, min(group, _BLOCK_POINTS // (cache.x_D.shape[1] * Km)))
    for s in range(0, G, group):
        sl = slice(s, s + group)
        mu_b = mu3[sl].index_select(1, moving)                                # [g, Km, 3]
        if planes is not None:
            P = X[:, sl]
            if T is not None:
                P = torch.addmm(t[:, None], R, P.reshape(3, -1)).reshape(P.shape)   # [3, g, S, Km]
            if needs_front and not bool((P[2] > 0).all()):
                return None
            y = planes(P, mu_b.permute(2, 0, 1)).permute(1, 2, 3, 0).flatten(2)      # [g, S, Km d]
        else:
            p = xm[sl]
            if T is not None:
                p = p @ R.mT + t                                              # [g, S, Km, 3]
            if needs_front and not bool((p[..., 2] > 0).all()):
                return None
            y = g_factory(mu_b.flatten(-2))(p.flatten(-2))                    # [g, S, d Km]
        if not _all_finite(y):
            return None
        _block_moments(tcT[sl], y, cache.wm, cache.wc, mu_m[sl], Sigma_m[sl], None if cross_m is None else cross_m[sl])
    if not bool(torch.isfinite(Sigma_m.diagonal(dim1=-2, dim2=-1)).all()):   # overflow (|S_ij| <= sqrt(S_ii S_jj))
        return None
    if psd:
        Sigma_m = _psd_project_checked(Sigma_m)
    mu = torch.empty(G, K, d, dtype=dt, device=dev)
    if ys is not None:
        mu[:, static] = ys.reshape(-1, d)
    mu[:, moving] = mu_m.unflatten(-1, (Km, d))
    Sigma = torch.zeros(G, K * d, K * d, dtype=dt, device=dev)
    if isinstance(mov_dims, slice):
        Sigma[:, mov_dims, mov_dims] = Sigma_m
    else:
        Sigma[:, mov_dims[:, None], mov_dims[None, :]] = Sigma_m
    if cross_m is None:
        return mu.flatten(1), Sigma, None
    cross = torch.zeros(G, J, K * d, dtype=dt, device=dev)
    cross[:, :, mov_dims] = cross_m
    return mu.flatten(1), Sigma, cross
