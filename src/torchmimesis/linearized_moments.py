"""A view's moments by linearization, block by block (paper section V-B, the ``"jacobian"`` method).

A marker-wise map ``y_k = g(x_k)`` (the distorted projection, eq 8, the ray slopes) linearized at
the means has a block-diagonal Jacobian ``A = blockdiag(P_1 R, ..., P_K R)`` (``P_k [d, 3]`` the
map's Jacobian at marker k's mean in {C}, ``R`` the view's rotation when the symbols are in {D}),
so the converted covariance is made of ``[d, d]`` blocks ``A_k Sigma[k, l] A_l^T`` and the
cross-covariance of ``cross[:, k] A_k^T``: no product involves two markers' blocks, and a
marker whose rows of ``Sigma`` and ``cross`` are zero in every Gaussian (the static markers of
the trunk, whose frame is {D}) has exactly zero rows in the result.

:func:`_linearized_moments` computes the blocks of the other markers only, with the Gaussians as
the innermost (contiguous) dimension: the input's moving blocks are laid out so once per symbol
set (:func:`_moving_layout`, kept in memory on the set, dropped when its covariances change), and
each view's work is then a few elementwise products of contiguous planes. The maps and their
per-marker Jacobians are closed forms on coordinate planes (every marker of every Gaussian at
once): :func:`_image_linearization` (eq 2-4, the Jacobian of ``Camera.project_jacobian``),
:func:`_ray_linearization`, :func:`_spherical_linearization` (eq 8).

Shapes: ``G`` Gaussians, ``K`` markers (``Km`` moving), ``d`` outputs per marker, ``J`` joints.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

__all__: list = []

#: Where a symbol set keeps the layout of its moving markers' moments: an attribute set with
#: ``object.__setattr__`` (neither a buffer nor a submodule: never saved, never moved by ``.to()``).
_LAYOUT_ATTR = "_linearized_layout"


def _ray_linearization(p: Tensor) -> tuple[Tensor, Tensor]:
    """The ray slopes ``(x/z, y/z)`` and their Jacobian on coordinate planes: ``p [3, ...]``
    camera-frame points -> ``(y [2, ...], P [2, 3, ...])`` (infinite or NaN at z = 0)."""
    x, y, z = p.unbind(0)
    iz = 1 / z
    a, b = x * iz, y * iz
    zero = torch.zeros_like(z)
    P = torch.stack([torch.stack([iz, zero, -a * iz]), torch.stack([zero, iz, -b * iz])])
    return torch.stack([x / z, y / z]), P


def _spherical_linearization(p: Tensor) -> tuple[Tensor, Tensor]:
    """Eq 8 (``cartesian_to_spherical``: ``rho``, longitude ``atan2(y, x)``, colatitude
    ``atan2(hypot(x, y), z)``) and its Jacobian on coordinate planes: ``p [3, ...]`` -> ``(y [3,
    ...], P [3, 3, ...])``. On the optical axis (``x = y = 0``) the longitude's and colatitude's
    derivatives in x and y are undefined: NaN there."""
    x, y, z = p.unbind(0)
    s = torch.hypot(x, y)
    s2 = x * x + y * y
    rho2 = s2 + z * z
    rho = torch.sqrt(rho2)
    zero = torch.zeros_like(z)
    c = z / (s * rho2)                                   # d phi / d (x, y) = (x, y) z / (s rho^2)
    P = torch.stack([torch.stack([x / rho, y / rho, z / rho]),
                     torch.stack([-y / s2, x / s2, zero]),
                     torch.stack([x * c, y * c, -s / rho2])])
    return torch.stack([rho, torch.atan2(y, x), torch.atan2(s, z)]), P


def _image_linearization(camera):
    """The distorted projection (eq 2-4, ``Camera.project``) and its Jacobian (as
    ``Camera.project_jacobian``) on coordinate planes: a map ``p [3, ...]`` camera-frame points in
    front of the camera -> ``(uv [2, ...], P [2, 3, ...])``; NaN outside the projectable disc
    (kappa > 0)."""
    def linearization(p: Tensor) -> tuple[Tensor, Tensor]:
        f, kappa = camera.focal, camera.kappa
        su, sv = camera.pixel_size[0], camera.pixel_size[1]
        cu, cv = camera.center[0], camera.center[1]
        x, y, z = p.unbind(0)
        fz = f / z
        a, b = x / z, y / z
        dx, dy = f * x / z, f * y / z                     # eq 2, metres on the plane
        q = torch.sqrt(1 - 4 * kappa * (dx * dx + dy * dy))      # NaN outside the disc
        g = 2 / (1 + q)
        c = 8 * kappa / (q * (1 + q) ** 2)                # d g / d dx = c dx
        # d(uv)/d(dx, dy) = diag(1/s) [g I + c d d^T]; d(dx, dy)/dp = f/z [[1, 0, -a], [0, 1, -b]]
        A00, A01, A11 = g + c * dx * dx, c * dx * dy, g + c * dy * dy
        P = torch.stack([torch.stack([A00 * fz, A01 * fz, -(A00 * a + A01 * b) * fz]) / su,
                         torch.stack([A01 * fz, A11 * fz, -(A01 * a + A11 * b) * fz]) / sv])
        uv = torch.stack([2 * dx / ((1 + q) * su) + cu, 2 * dy / ((1 + q) * sv) + cv])   # eq 3-4
        return uv, P
    return linearization


def _moving_markers(Sigma: Tensor, cross: Tensor) -> Tensor:
    """The markers with a nonzero entry in their rows of ``Sigma [G, 3K, 3K]`` or ``cross [G, J,
    3K]`` in some Gaussian (NaN counts as nonzero): ``[Km]`` indices."""
    G, D = Sigma.shape[:2]
    K = D // 3
    nz = (Sigma.reshape(G, K, 3 * D) != 0).any(-1).any(0)
    if cross.numel():
        nz |= (cross.reshape(G, -1, K, 3) != 0).any(-1).any(1).any(0)
    return nz.nonzero().squeeze(-1)


def _all_finite(x: Tensor) -> bool:
    """Whether every entry of ``x`` is finite: a finite sum proves it (a NaN or an infinity
    makes the sum NaN or infinite), one reduction; else the entries are tested."""
    return bool(torch.isfinite(x.sum())) or bool(torch.isfinite(x).all())


def _version(t: Tensor):
    try:
        return t._version
    except RuntimeError:           # inference tensors keep no version counter
        return None


def _layout(Sigma: Tensor, cross: Tensor) -> tuple:
    """``(moving [Km], Sigma_m [Km, 3, Km, 3, G], cross_m [J, Km, 3, G], run)``: the moving markers
    of ``Sigma [G, 3K, 3K]`` / ``cross [G, J, 3K]``, their blocks with the Gaussians last, and
    ``(first, Km)`` where the moving markers are one run of consecutive markers (else None)."""
    G, D = Sigma.shape[:2]
    K, J = D // 3, cross.shape[1]
    moving = _moving_markers(Sigma, cross)
    S5 = Sigma.reshape(G, K, 3, K, 3)
    C4 = cross.reshape(G, J, K, 3)
    if moving.numel() < K:
        S5 = S5.index_select(1, moving).index_select(3, moving)
        C4 = C4.index_select(2, moving)
    idx = moving.tolist()
    run = (idx[0], len(idx)) if idx and idx == list(range(idx[0], idx[0] + len(idx))) else None
    return moving, S5.permute(1, 2, 3, 4, 0).contiguous(), C4.permute(1, 2, 3, 0).contiguous(), run


def _moving_layout(symbols, Sigma: Tensor, cross: Tensor) -> tuple:
    """:func:`_layout` of a set's ``Sigma [G, 3K, 3K]`` / ``cross [G, J, 3K]`` (its covariances and
    cross-covariances, flattened), computed once and kept on the set, keyed by those two tensors
    and their in-place version counters (a changed or replaced tensor lays them out again)."""
    key = (symbols.covars, _version(symbols.covars), symbols.cross_covars,
           None if symbols.cross_covars is None else _version(symbols.cross_covars), tuple(cross.shape))
    kept = getattr(symbols, _LAYOUT_ATTR, None)
    if kept is not None and all((a is b) if isinstance(b, Tensor) else a == b for a, b in zip(kept[0], key)):
        return kept[1]
    layout = _layout(Sigma, cross)
    object.__setattr__(symbols, _LAYOUT_ATTR, (key, layout))
    return layout


def _linearized_moments(symbols, A: Tensor, Sigma: Tensor, cross: Tensor,
                        layout: Optional[tuple] = None) -> tuple[Tensor, Tensor, bool]:
    """``A Sigma A^T`` and ``cross A^T`` for ``A = blockdiag(A_1, ..., A_K)``: the linearized
    covariance and cross-covariance of a marker-wise map.

    Args:
        symbols: the set whose ``covars`` / ``cross_covars`` are ``Sigma`` / ``cross`` (where the
            moving markers' layout is kept), or None (laid out for this call only).
        A: ``[K, d, 3, G]`` the per-marker Jacobians (finite), the Gaussians last.
        Sigma: ``[G, 3K, 3K]``; cross: ``[G, J, 3K]`` (J may be 0).
        layout: the result of :func:`_layout` (default: :func:`_moving_layout` of ``symbols``).

    Returns:
        ``(Sigma_y [G, dK, dK]`` (symmetric), ``cross_y [G, J, dK]``, whether both are finite).
    """
    K, d, _, G = A.shape
    J = cross.shape[1]
    if layout is None:
        layout = _layout(Sigma, cross) if symbols is None else _moving_layout(symbols, Sigma, cross)
    moving, Sm, Cm, run = layout
    Sigma_y = A.new_zeros(G, K, d, K, d)
    cross_y = A.new_zeros(G, J, K, d)
    Km = moving.numel()
    if Km == 0:
        return Sigma_y.reshape(G, K * d, K * d), cross_y.reshape(G, J, K * d), True
    At = A if Km == K else A.index_select(0, moving)                                 # [Km, d, 3, G]
    # A_k Sigma[k, :]: [Km, d, Km, 3, G], one product per column of the 3-wide blocks
    AS = At[:, :, 0, None, None] * Sm[:, None, 0]
    AS.addcmul_(At[:, :, 1, None, None], Sm[:, None, 1]).addcmul_(At[:, :, 2, None, None], Sm[:, None, 2])
    # (A_k Sigma[k, l]) A_l^T: [Km, d, Km, d, G]
    out = AS[:, :, :, None, 0] * At[None, None, :, :, 0]
    out.addcmul_(AS[:, :, :, None, 1], At[None, None, :, :, 1]).addcmul_(AS[:, :, :, None, 2], At[None, None, :, :, 2])
    out = (out + out.permute(2, 3, 0, 1, 4)).mul_(0.5)                  # symmetric to the last bit
    cr = Cm[:, :, None, 0] * At[None, :, :, 0]                                        # [J, Km, d, G]
    cr.addcmul_(Cm[:, :, None, 1], At[None, :, :, 1]).addcmul_(Cm[:, :, None, 2], At[None, :, :, 2])
    finite = _all_finite(out) and _all_finite(cr)
    if Km == K:
        Sigma_y.copy_(out.permute(4, 0, 1, 2, 3))
        cross_y.copy_(cr.permute(3, 0, 1, 2))
    elif run is not None:                             # the moving markers in one run: plain slices
        lo = run[0]
        Sigma_y[:, lo:lo + Km, :, lo:lo + Km] = out.permute(4, 0, 1, 2, 3)
        cross_y[:, :, lo:lo + Km] = cr.permute(3, 0, 1, 2)
    else:
        Sigma_y[:, moving[:, None], :, moving[None, :]] = out.permute(0, 2, 4, 1, 3)   # [Km, Km, G, d, d]
        cross_y[:, :, moving] = cr.permute(3, 0, 1, 2)
    return Sigma_y.reshape(G, K * d, K * d), cross_y.reshape(G, J, K * d), finite
