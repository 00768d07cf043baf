"""Moving proto-symbols' output distributions between spaces (paper sections IV and V-B).

The conversions, each from one space of :data:`~torchmimesis.conversion_steps.SPACES` to the next:
:func:`symbols_to_cartesian` (joint space -> 48-D marker space {D}, eq 9-14, here),
:func:`symbols_transform` (the rigid map {D} -> {C}, eq 23-25, exact, here), then the projection
into the camera's spaces (:mod:`torchmimesis.projection`): :func:`symbols_to_image` (32-D pixels
through the distorted projection) and :func:`symbols_to_spherical` (eq 8 per marker, or the
well-conditioned ray form); :func:`convert_for_view` chains the last two steps in one call. The
Gaussians are moved by the pure propagators of :mod:`torchmimesis.propagate` (linearized, Monte
Carlo, unscented). A, pi and the mixture weights c never change (``symbols.with_emissions``).
Every converted set keeps the joint-space Gaussians (``joint_means``, ``joint_covars``) and
``cross_covars = Cov(theta, x)``, and carries an explicit measurement-noise covariance
``noise_covar`` (metres, pixels or radians) that the scorer adds to every covariance: a
converted covariance is rank-deficient (20 joints drive 48 or 32 dims, and the static markers
do not move at all), the noise makes each emission a proper density.

Caching: ``symbols_to_cartesian`` with ``method="monte_carlo"`` or ``"unscented"`` keeps the
joint particles (sigma points) and their {D} marker positions on the returned set
(:mod:`torchmimesis.conversion_cache`); ``transform`` records the rigid map, so a new view never
runs forward kinematics again.

Choices the paper leaves open (measured in bench/convert.py): Monte Carlo particles are
moment-matched by default and the unscented transform uses ``kappa = 3 - J`` (see
:mod:`torchmimesis.propagate`).

Shapes: ``K`` symbols, ``N`` states, ``M`` mixture components, ``G = K * N * M`` Gaussians,
``J`` joints (20), ``S`` particles per Gaussian. Marker vectors are marker-major:
``(x0, y0, z0, x1, ...)``.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Optional

import torch
from torch import Tensor

from .checks import check_choice
from .conversion_cache import ConversionCache, _set_cache, get_cache
from .conversion_steps import (DEFAULT_NOISE_M, _check_sampling, _check_symbols, _emit, _joint_params, _noise,
                               _noise_repr, _view_transform)
from .marker_maps import rigid_transform_moments
from .projection import symbols_to_image, symbols_to_spherical, wrap_spherical
from .propagate import (DEFAULT_CHUNK, _check_method, _symmetrize, propagate_linearized, propagate_monte_carlo,
                        propagate_unscented)

__all__ = [
    "symbols_to_cartesian",
    "symbols_transform",
    "convert_for_view",
    # the projection's public steps, part of the conversions' API
    "symbols_to_image",
    "symbols_to_spherical",
    "wrap_spherical",
]


def symbols_to_cartesian(symbols, humanoid, method: str = "jacobian", *, noise_m=DEFAULT_NOISE_M,
                         n_samples: int = 1000, generator: Optional[torch.Generator] = None,
                         chunk_size: int = DEFAULT_CHUNK, moment_match: bool = True,
                         alpha: float = 1.0, beta: float = 2.0, kappa: Optional[float] = None,
                         progress: bool = False, cache: bool = True):
    """Joint-space symbols -> 48-D marker space {D} (space ``"cartesian"``), eq 9-14.

    Args:
        symbols: ``ProtoSymbols`` in space ``"joint"`` (means ``[K, N, M, J]``).
        humanoid: ``Humanoid`` (``marker_positions``, optionally ``marker_jacobian``) of the
            symbols' dtype and device.
        method: ``"jacobian"`` (eq 9-11), ``"monte_carlo"`` (eq 12-14) or ``"unscented"``.
        noise_m: measurement noise in metres: a std, ``[48]`` stds or a ``[48, 48]`` covariance
            (stored as ``noise_covar``; the converted ``covars`` themselves stay noise-free).
        n_samples, generator, chunk_size, moment_match, progress: Monte Carlo options
            (:func:`propagate_monte_carlo`).
        alpha, beta, kappa: unscented options.
        cache: keep the particles / sigma points in memory on the result for later views.

    Returns:
        ``ProtoSymbols`` in space ``"cartesian"`` with ``joint_means``, ``joint_covars`` and
        ``cross_covars [K, N, M, J, 48]``.
    """
    _check_symbols(symbols, ("joint",), "to_cartesian",
                   "to_cartesian converts joint-space symbols only (a converted set already is in marker space)")
    method = _check_method(method)
    _check_sampling(n_samples, chunk_size, generator, progress)
    if not isinstance(cache, bool) or not isinstance(moment_match, bool):
        raise TypeError(f"cache and moment_match must be True or False, got {cache!r} and {moment_match!r}")
    means, covars = symbols.means, symbols.covars
    if not hasattr(humanoid, "marker_positions"):
        raise TypeError(f"humanoid must be a Humanoid (with marker_positions), got {type(humanoid).__name__}")
    J = means.shape[-1]
    if getattr(humanoid, "n_joints", J) != J:
        raise ValueError(f"the symbols have {J} joint dimensions but the humanoid has "
                         f"{humanoid.n_joints} joints")
    h_dtype = getattr(humanoid, "dtype", means.dtype)
    h_device = getattr(humanoid, "device", means.device)
    if h_dtype != means.dtype or torch.device(h_device) != means.device:
        raise ValueError(f"the humanoid is {h_dtype} on {h_device} but the symbols are {means.dtype} "
                         f"on {means.device}; use humanoid.to(device=..., dtype=...)")
    lead = tuple(means.shape[:-1])
    G = math.prod(lead)
    m, C = means.reshape(G, J), covars.reshape(G, J, J)

    def fk(theta: Tensor) -> Tensor:
        return humanoid.marker_positions(theta).flatten(-2)

    K3 = 3 * getattr(humanoid, "n_markers", 16)
    noise_covar = _noise(noise_m, K3, means.dtype, means.device, "noise_m")
    step = {"to": "cartesian", "method": method, "noise_m": _noise_repr(noise_m)}
    new_cache = None
    if method == "jacobian":
        # reverse-mode autograd of the composed map, one batched backward pass (540 Gaussians:
        # 0.35 s; Humanoid.marker_jacobian took 3.2 s on its first call, 0.13 s once warm; a
        # conversion is done once, so the cold cost is the one that matters)
        mu, Sigma, cross = propagate_linearized(fk, m, C, chunk_size=chunk_size)
    elif method == "monte_carlo":
        mu, Sigma, cross, (theta, x) = propagate_monte_carlo(
            fk, m, C, n_samples, generator, chunk_size=chunk_size, moment_match=moment_match,
            progress=progress, return_particles=True)
        step.update(n_samples=n_samples, moment_match=moment_match)
        if cache:
            new_cache = ConversionCache("monte_carlo", theta, x, None, None,
                                        m if moment_match else theta.mean(1))
    else:
        mu, Sigma, cross, (pts, x, wm, wc) = propagate_unscented(fk, m, C, alpha, beta, kappa,
                                                                 chunk_size=chunk_size, return_points=True)
        step.update(alpha=alpha, beta=beta, kappa=kappa)
        if cache:
            new_cache = ConversionCache("unscented", pts, x, wm, wc, m)
    out = _emit(symbols, lead, mu, Sigma, cross, m, C, "cartesian", noise_covar, step)
    _set_cache(out, new_cache)
    return out


def symbols_transform(symbols, T_CD):
    """{D} marker-space symbols -> camera frame {C} (space ``"camera"``), eq 23-25, exact.

    Per marker ``mu_i -> R mu_i + t``; the full 48x48 covariance ``Sigma -> B Sigma B^T`` with
    ``B = blockdiag(R, ..., R)`` (cross-marker blocks rotate too); ``cross -> cross B^T``; the
    noise covariance rotates the same way (an isotropic one is unchanged). A particle cache is
    carried over with the map recorded (nothing recomputed).

    Args:
        symbols: ``ProtoSymbols`` in space ``"cartesian"``.
        T_CD: ``[4, 4]`` rigid transform, ``p_C = R p_D + t``, the symbols' dtype and device.
    """
    _check_symbols(symbols, ("cartesian",), "transform",
                   "transform maps {D} marker-space symbols; convert joint-space symbols with "
                   "to_cartesian(humanoid) first")
    means = symbols.means
    T = _view_transform(means, T_CD)
    (jm, jc, cr), lead = _joint_params(symbols)
    D = means.shape[-1]
    G = math.prod(lead)
    mu, Sigma, cross = rigid_transform_moments(T, means.reshape(G, D), symbols.covars.reshape(G, D, D), cr)
    noise = symbols.noise_covar
    if noise is not None:
        B = torch.block_diag(*([T[:3, :3]] * (D // 3)))
        noise = _symmetrize(B @ noise @ B.mT)
    step = {"to": "camera", "T_CD": T.tolist()}
    out = _emit(symbols, lead, mu, Sigma, cross, jm, jc, "camera", noise, step)
    cache = get_cache(symbols)
    if cache is not None:
        T_total = T if cache.T is None else T @ cache.T
        cache = replace(cache, T=T_total)
    _set_cache(out, cache)
    return out


def convert_for_view(cartesian_symbols, T_CD, camera=None, space: str = "image", **kwargs):
    """One call for a view: ``transform(T_CD)`` then ``to_image(camera)`` (``space="image"``),
    ``to_spherical("spherical")`` or ``to_spherical("ray")``. Keyword arguments go to the last
    step. With a particle cache on ``cartesian_symbols`` no forward kinematics runs."""
    check_choice(space, "space", ("image", "spherical", "ray", "camera"))
    cam_symbols = symbols_transform(cartesian_symbols, T_CD)
    if space == "camera":
        return cam_symbols
    if space == "image":
        if camera is None:
            raise ValueError("space='image' needs a camera")
        return symbols_to_image(cam_symbols, camera, **kwargs)
    return symbols_to_spherical(cam_symbols, param=space, **kwargs)
