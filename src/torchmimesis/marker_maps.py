"""Maps of marker-major vectors (paper eq 8, 23-25): the pure math the conversions apply.

A marker vector is marker-major: ``(x0, y0, z0, x1, ...)`` for ``K`` 3-D points. Here: the rigid
map {D} -> {C} of a Gaussian's moments (exact, the map is affine) and of points, eq 8 per
marker, the ray slopes ``(x/z, y/z)`` (also on coordinate planes ``[3, ...]``, the layout of the
cached particles' fast path), and the test that every marker lies in front of the camera. No
symbol sets, no state: tensors in, tensors out.
"""
from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor

from .checks import check_float_tensor
from .propagate import _symmetrize
from .rigid import check_rigid

__all__ = ["rigid_transform_moments", "markers_to_spherical", "markers_to_ray"]


def _check_markers(x, name: str = "x", per: int = 3) -> None:
    """``x``: a float32/float64 ``[..., per K]`` tensor of marker-major coordinates."""
    check_float_tensor(x, name, shape=f"[..., {per}K]")
    if x.dim() < 1 or x.shape[-1] % per:
        raise ValueError(f"{name} must be [..., {per}K] marker-major coordinates, got shape {list(x.shape)}")


def rigid_transform_moments(T: Tensor, mu: Tensor, Sigma: Tensor, cross: Optional[Tensor] = None):
    """Eq 23-25 for marker-major vectors: ``mu_i -> R mu_i + t`` per marker, ``Sigma -> B Sigma B^T``
    and ``cross -> cross B^T`` with ``B = blockdiag(R, ..., R)``. Exact (the map is affine).

    Args:
        T: ``[4, 4]`` rigid.  mu: ``[..., 3K]``.  Sigma: ``[..., 3K, 3K]``.  cross: ``[..., J, 3K]``.
    """
    check_float_tensor(T, "T", ndim=2, shape="[4, 4]")
    check_rigid(T, "T", batched=False, atol=1e-5 if T.dtype == torch.float64 else 1e-3)
    _check_markers(mu, "mu")
    check_float_tensor(Sigma, "Sigma", shape="[..., 3K, 3K]")
    if Sigma.shape[-2:] != (mu.shape[-1], mu.shape[-1]):
        raise ValueError(f"Sigma must be [..., {mu.shape[-1]}, {mu.shape[-1]}] to match mu, got {list(Sigma.shape)}")
    if cross is not None:
        check_float_tensor(cross, "cross", shape="[..., J, 3K]")
        if cross.dim() < 2 or cross.shape[-1] != mu.shape[-1]:
            raise ValueError(f"cross must be [..., J, {mu.shape[-1]}] to match mu, got {list(cross.shape)}")
    R, t = T[:3, :3], T[:3, 3]
    K = mu.shape[-1] // 3
    mu_out = (mu.unflatten(-1, (K, 3)) @ R.mT + t).flatten(-2)
    B = torch.block_diag(*([R] * K))
    Sigma_out = _symmetrize(B @ Sigma @ B.mT)
    cross_out = None if cross is None else cross @ B.mT
    return mu_out, Sigma_out, cross_out


def _rigid_points(T: Tensor, x: Tensor) -> Tensor:
    """``x [..., 3K]`` marker-major -> per-marker ``R p + t``."""
    K = x.shape[-1] // 3
    return (x.unflatten(-1, (K, 3)) @ T[:3, :3].mT + T[:3, 3]).flatten(-2)


def markers_to_spherical(x: Tensor, lon_ref: Optional[Tensor] = None) -> Tensor:
    """Eq 8 per marker: ``[..., 3K]`` camera coordinates -> ``[..., 3K]`` (rho, theta, phi).

    ``rho = |p|``, longitude ``theta = atan2(y, x)`` in (-pi, pi], colatitude
    ``phi = atan2(sqrt(x^2 + y^2), z)`` (``camera.cartesian_to_spherical``). With ``lon_ref
    [..., K]`` the longitude is unwrapped into ``(lon_ref - pi, lon_ref + pi]`` so that particles
    straddling the +-pi cut average correctly.
    """
    from .camera import cartesian_to_spherical
    _check_markers(x)
    K = x.shape[-1] // 3
    if lon_ref is not None:
        check_float_tensor(lon_ref, "lon_ref", shape=f"[..., {K}]")
    s = cartesian_to_spherical(x.unflatten(-1, (K, 3)))
    if lon_ref is not None:
        lon = s[..., 1]
        lon = lon_ref + torch.remainder(lon - lon_ref + math.pi, 2 * math.pi) - math.pi
        s = torch.stack([s[..., 0], lon, s[..., 2]], -1)
    return s.flatten(-2)


def markers_to_ray(x: Tensor) -> Tensor:
    """Ray slopes per marker: ``[..., 3K]`` camera coordinates -> ``[..., 2K]`` ``(x/z, y/z)``.

    The undistorted normalised image coordinates: what ``Camera.backproject(uv) / focal`` gives
    for the observations. Smooth and well-conditioned near the optical axis (unlike the longitude
    of eq 8) and linear in the projective sense; needs ``z > 0``.
    """
    _check_markers(x)
    K = x.shape[-1] // 3
    p = x.unflatten(-1, (K, 3))
    return (p[..., :2] / p[..., 2:3]).flatten(-2)


def _ray_planes(p: Tensor, mu: Optional[Tensor] = None) -> Tensor:
    """:func:`markers_to_ray` on coordinate planes: ``p [3, ...]`` camera coordinates (x, y and z
    each one contiguous plane) -> ``[2, ...]`` ``(x/z, y/z)``; ``mu`` (unused) as for
    :func:`_spherical_planes`."""
    return p[:2] / p[2:3]


def _spherical_planes(p: Tensor, mu: Tensor) -> Tensor:
    """:func:`markers_to_spherical` on coordinate planes, the longitudes unwrapped around those of
    the Gaussians' mean marker positions: ``p [3, G, S, k]`` (particles), ``mu [3, G, k]`` (the
    means) -> ``[3, G, S, k]`` (rho, theta, phi)."""
    x, y, z = p.unbind(0)
    rho = torch.sqrt(x * x + y * y + z * z)
    ref = torch.atan2(mu[1], mu[0]).unsqueeze(1)                     # [G, 1, k] mean longitudes
    lon = torch.atan2(y, x)
    lon = ref + torch.remainder(lon - ref + math.pi, 2 * math.pi) - math.pi
    return torch.stack([rho, lon, torch.atan2(torch.hypot(x, y), z)])


def _in_front(x: Tensor) -> Tensor:
    """``x [..., 3K]`` -> bool ``[...]``: every marker has z > 0."""
    return (x.unflatten(-1, (x.shape[-1] // 3, 3))[..., 2] > 0).all(-1)


def _check_in_front(x: Tensor, what: str) -> None:
    """``x [..., 3K]`` camera coordinates: every marker must be in front of the camera."""
    z = x.unflatten(-1, (x.shape[-1] // 3, 3))[..., 2]
    n_bad = int((z <= 0).sum())
    if n_bad:
        raise ValueError(f"{what}: {n_bad} marker position(s) lie on or behind the camera plane "
                         f"(z <= 0, min z = {z.min().item():.3g} m); the view T_CD must put the "
                         f"demonstrator in front of the camera (z > 0)")
