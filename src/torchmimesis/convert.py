"""Moving proto-symbols' output distributions between spaces (paper sections IV and V-B).

The conversions, each from one space of :data:`SPACES` to the next:
:func:`symbols_to_cartesian` (joint space -> 48-D marker space {D}, eq 9-14),
:func:`symbols_transform` (the rigid map {D} -> {C}, eq 23-25, exact),
:func:`symbols_to_image` (32-D pixels through the distorted projection),
:func:`symbols_to_spherical` (eq 8 per marker, or the well-conditioned ray form) and the
one-call :func:`convert_for_view`. The Gaussians are moved by the pure propagators of
:mod:`torchmimesis.propagate` (linearized, Monte Carlo, unscented). A, pi and the mixture weights
c never change (``symbols.with_emissions``). Every converted set keeps the joint-space Gaussians
(``joint_means``, ``joint_covars``) and ``cross_covars = Cov(theta, x)``, and carries an explicit
measurement-noise covariance ``noise_covar`` (metres, pixels or radians) that the scorer adds to
every covariance: a converted covariance is rank-deficient (20 joints drive 48 or 32 dims, and
the static markers do not move at all), the noise makes each emission a proper density.

Caching: what does not depend on the view is computed once. ``symbols_to_cartesian`` with
``method="monte_carlo"`` or ``"unscented"`` keeps the joint particles (sigma points) and their
{D} marker positions on the returned set (in memory only, never saved; :func:`get_cache`);
``transform`` records the rigid map; ``to_image`` / ``to_spherical`` then only rigidly move and
project the cached particles, so a new view never runs forward kinematics again. For the
linearized method the composed Jacobian ``J_proj(mu_C) R J_D`` gives ``J_proj Sigma_C J_proj^T``
exactly, so the moments suffice. Without a cache (a set loaded from disk, moved to another
device/dtype, or whose means were modified in place) a view propagates the joint Gaussian of
``(theta, x_C)`` (moments and ``cross_covars``) through the projection.

Choices the paper leaves open (measured in bench/convert.py):

* Monte Carlo particles are moment-matched by default and the unscented transform uses
  ``kappa = 3 - J`` (see :mod:`torchmimesis.propagate`).
* Particles with a marker behind the camera are dropped (they are invisible) and counted in
  ``meta``; more than ``max_dropped`` (5 %) of one Gaussian's particles raises.
* Spherical sets keep one longitude window per marker (:func:`wrap_spherical` for observations).

Shapes: ``K`` symbols, ``N`` states, ``M`` mixture components, ``G = K * N * M`` Gaussians,
``J`` joints (20), ``S`` particles per Gaussian. Marker vectors are marker-major:
``(x0, y0, z0, x1, ...)`` for 3-D points, ``(u0, v0, u1, ...)`` for pixels.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Optional

import torch
from torch import Tensor

from .propagate import (DEFAULT_CHUNK, METHODS, _check_method, _psd_project, _symmetrize,
                        propagate_linearized, propagate_monte_carlo,
                        propagate_unscented, sample_gaussians, sigma_points, weighted_moments)
from .checks import check_choice, check_float_tensor, check_int, check_number
from .rigid import check_rigid

__all__ = [
    "rigid_transform_moments",
    "markers_to_spherical",
    "markers_to_ray",
    "symbols_to_cartesian",
    "symbols_transform",
    "symbols_to_image",
    "symbols_to_spherical",
    "convert_for_view",
    "view_emissions",
    "ViewEmissions",
    "wrap_spherical",
    "longitude_center",
    "get_cache",
    "ConversionCache",
    "SPACES",
    "DEFAULT_NOISE_M",
    "DEFAULT_NOISE_PX",
    "DEFAULT_NOISE_RAD",
]

#: The spaces a symbol set can be in, in the order of the conversions: joint angles, marker
#: positions in {D} ("cartesian") and in {C} ("camera"), pixels, per-marker spherical
#: coordinates (eq 8) and ray slopes.
SPACES = ("joint", "cartesian", "camera", "image", "spherical", "ray")
DEFAULT_NOISE_M = 0.01     # 1 cm marker noise in {D} / {C}
DEFAULT_NOISE_PX = 2.0     # 2 px in the image
DEFAULT_NOISE_RAD = 0.01   # 10 mrad on angles / ray slopes (about 2 px of Camera.default, f = 180 px)


# --------------------------------------------------------------------------------------------
# rigid map and marker-space maps
# --------------------------------------------------------------------------------------------

def _check_markers(x, name: str = "x", per: int = 3) -> None:
    """``x``: a float32/float64 ``[..., per K]`` tensor of marker-major coordinates."""
    check_float_tensor(x, name, shape=f"[..., {per}K]")
    if x.dim() < 1 or x.shape[-1] % per:
        raise ValueError(f"{name} must be [..., {per}K] marker-major coordinates, got shape {list(x.shape)}")


def _check_sampling(n_samples, chunk_size, generator, progress, max_dropped=None) -> None:
    """The Monte Carlo options every conversion shares."""
    check_int(n_samples, "n_samples", low=1)
    check_int(chunk_size, "chunk_size", low=1)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    if not isinstance(progress, bool):
        raise TypeError(f"progress must be True or False, got {progress!r}")
    if max_dropped is not None:
        check_number(max_dropped, "max_dropped", low=0.0, high=1.0)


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


# --------------------------------------------------------------------------------------------
# caching of view-independent work
# --------------------------------------------------------------------------------------------

@dataclass
class ConversionCache:
    """What a converted set keeps in memory (never saved): the joint particles / sigma points and
    their {D} marker positions, and the rigid map applied since ({D} -> {C}).

    Attributes:
        method: ``"monte_carlo"`` or ``"unscented"``.
        theta: ``[G, S, J]`` particles or sigma points.
        x_D: ``[G, S, 48]`` their marker positions in {D}.
        wm, wc: ``[S]`` weights (``None`` = uniform 1/S).
        theta_mean: ``[G, J]`` what the cross-covariance is centred on.
        T: ``[4, 4]`` rigid map applied to ``x_D`` (``None`` = identity, i.e. still in {D}).
        owner: ``(means, version)``: the means tensor of the set it belongs to and that tensor's
            in-place version counter (see :func:`get_cache`).
    """
    method: str
    theta: Tensor
    x_D: Tensor
    wm: Optional[Tensor]
    wc: Optional[Tensor]
    theta_mean: Tensor
    T: Optional[Tensor] = None
    owner: tuple = field(default=(), compare=False, repr=False)
    split: Optional[tuple] = field(default=None, compare=False, repr=False)

    def points(self, chunk: slice) -> Tensor:
        x = self.x_D[chunk]
        return x if self.T is None else _rigid_points(self.T, x)


#: Where a converted set keeps its cache: an attribute set with ``object.__setattr__``, so that
#: it is neither a buffer nor a submodule (never saved, never moved by ``.to()``).
_CACHE_ATTR = "_conversion_cache"


def _version(t: Tensor):
    try:
        return t._version
    except RuntimeError:           # inference tensors keep no version counter
        return None


def _owner_key(t: Tensor) -> tuple:
    return (t, _version(t))


def get_cache(symbols) -> Optional[ConversionCache]:
    """The in-memory particle cache of a converted set, or ``None``.

    The cache is valid only for the very means tensor it was made with, unmodified: the key is
    that tensor object itself (held by the cache, so its memory can never be reused by another
    tensor) and its in-place version counter. ``symbols.to(device/dtype)`` replaces the means
    buffer by a new tensor and ``means.copy_(...)`` bumps the version, so after either the cache
    is dropped and ``None`` is returned (the conversions then propagate the moments instead).
    ``.to()`` to the same device and dtype keeps the tensor and the cache.

    Args:
        symbols: a converted ``ProtoSymbols`` (any object with ``means``).
    """
    if not hasattr(symbols, "means"):
        raise TypeError(f"symbols must be ProtoSymbols (with means), got {type(symbols).__name__}")
    cache = getattr(symbols, _CACHE_ATTR, None)
    if cache is None:
        return None
    means = getattr(symbols, "means", None)
    owner, version = cache.owner if len(cache.owner) == 2 else (None, None)
    if owner is not means or version != _version(means):
        object.__setattr__(symbols, _CACHE_ATTR, None)        # stale: drop it (frees the particles)
        return None
    return cache


def _set_cache(symbols, cache: Optional[ConversionCache]) -> None:
    if cache is not None:
        cache = replace(cache, owner=_owner_key(symbols.means))
    object.__setattr__(symbols, _CACHE_ATTR, cache)


# --------------------------------------------------------------------------------------------
# symbol conversions
# --------------------------------------------------------------------------------------------

def _check_symbols(symbols, allowed: tuple, op: str, hint: str) -> None:
    space = getattr(symbols, "space", None)
    if space is None or not hasattr(symbols, "with_emissions"):
        raise TypeError(f"{op} expects a ProtoSymbols, got {type(symbols).__name__}")
    if space not in allowed:
        raise ValueError(f"{op} needs symbols in space {' or '.join(repr(a) for a in allowed)}, but "
                         f"these are in space {space!r}; {hint}")


def _view_transform(means: Tensor, T_CD) -> Tensor:
    """``T_CD [4, 4]`` checked as a rigid transform in the dtype and device of {D} symbols whose
    ``means [..., 3K]`` are marker positions (a ValueError when D is not a multiple of 3)."""
    check_float_tensor(T_CD, "T_CD", ndim=2, shape="[4, 4]")
    # a view's T_CD may come from a float32 pose or a file: 1e-5 (float64) / 1e-3 tolerance
    T = check_rigid(T_CD, "T_CD", dtype=means.dtype, device=means.device, batched=False,
                    atol=1e-5 if means.dtype == torch.float64 else 1e-3)
    if means.shape[-1] % 3:
        raise ValueError(f"cartesian symbols must have 3K dimensions, got D = {means.shape[-1]}")
    return T


def _noise(noise, D: int, dtype, device, name: str) -> Tensor:
    """float std | Tensor [D] stds | Tensor [D, D] covariance -> [D, D] covariance."""
    if isinstance(noise, Tensor):
        check_float_tensor(noise, name, finite=True)
        noise = noise.to(dtype=dtype, device=device)
        if noise.shape == (D,):
            if (noise < 0).any():
                raise ValueError(f"{name} standard deviations must be >= 0")
            return torch.diag(noise ** 2)
        if noise.shape == (D, D):
            if not torch.allclose(noise, noise.mT) or torch.linalg.eigvalsh(noise).min() < -1e-12:
                raise ValueError(f"{name} as a [D, D] matrix must be a symmetric PSD covariance")
            return noise.clone()
        raise ValueError(f"{name} must be a float std, a [{D}] tensor of stds or a [{D}, {D}] "
                         f"covariance, got shape {tuple(noise.shape)}")
    noise = check_number(noise, name, low=0.0)
    return torch.eye(D, dtype=dtype, device=device) * noise ** 2


def _joint_params(symbols):
    """(joint_means [G, J], joint_covars [G, J, J], cross [G, J, D]) of a set, each ``None`` when
    the set has none (joint space: no cross; a set trained directly in marker space: nothing)."""
    lead = tuple(symbols.means.shape[:-1])
    G = math.prod(lead)
    if symbols.space == "joint":
        J = symbols.means.shape[-1]
        return (symbols.means.reshape(G, J), symbols.covars.reshape(G, J, J), None), lead
    jm, jc, cr = symbols.joint_means, symbols.joint_covars, symbols.cross_covars
    if jm is None or jc is None or cr is None:
        return (None, None, None), lead
    J = jm.shape[-1]
    return (jm.reshape(G, J), jc.reshape(G, J, J), cr.reshape(G, J, cr.shape[-1])), lead


def _meta(symbols, step: dict) -> dict:
    meta = dict(getattr(symbols, "meta", None) or {})
    meta["conversions"] = list(meta.get("conversions", [])) + [step]
    return meta


def _emit(symbols, lead, mu, Sigma, cross, jm, jc, space, noise_covar, step):
    D = mu.shape[-1]
    if jm is None or cross is None:          # a set without joint-space moments stays without
        joint = dict(joint_means=None, joint_covars=None, cross_covars=None)
    else:
        J = jm.shape[-1]
        joint = dict(joint_means=jm.reshape(*lead, J), joint_covars=jc.reshape(*lead, J, J),
                     cross_covars=cross.reshape(*lead, J, D))
    return symbols.with_emissions(
        means=mu.reshape(*lead, D), covars=Sigma.reshape(*lead, D, D), space=space,
        noise_covar=noise_covar, meta=_meta(symbols, step), **joint)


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


def _noise_repr(noise):
    if isinstance(noise, Tensor):
        return f"tensor{tuple(noise.shape)}"
    return float(noise)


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


def _particle_moments(theta: Tensor, x: Tensor, g: Callable, wm, wc, theta_mean, *, needs_front: bool,
                      max_dropped: float, what: str, unscented: bool):
    """Moments of ``g(x)`` over particles / sigma points, dropping those outside the map's domain.

    A particle with a marker on or behind the camera plane (``needs_front``), or whose image is
    not finite (outside the distortion's domain), would be invisible: Monte Carlo drops it and
    re-weights the rest (the moments are then those of the visible part of the distribution);
    more than ``max_dropped`` of a Gaussian's particles dropped means the view is wrong and raises.
    Sigma points cannot be dropped: any invalid one raises (use Monte Carlo there).

    Returns:
        ``(mu, Sigma, cross)`` and the number of dropped particles.
    """
    G, S = x.shape[:2]
    valid = _in_front(x) if needs_front else torch.ones(G, S, dtype=torch.bool, device=x.device)
    if not bool(valid.all()):
        # evaluate g on finite stand-ins (the first valid particle) so no NaN or exception arises
        first = valid.float().argmax(1)
        stand = x[torch.arange(G, device=x.device), first][:, None, :]
        x = torch.where(valid[..., None], x, stand)
    y = g(x)
    valid = valid & torch.isfinite(y).all(-1)
    n_bad = int((~valid).sum())
    if n_bad == 0:
        return weighted_moments(theta, y, wm, wc, theta_mean=theta_mean), 0
    frac = 1.0 - valid.double().mean(1)
    if unscented:
        raise ValueError(f"{what}: {n_bad} sigma point(s) of {int((frac > 0).sum())} Gaussian(s) fall "
                         f"behind the camera or outside the camera's domain; sigma points cannot be "
                         f"dropped, use method='monte_carlo' for this view (or a view with the "
                         f"demonstrator farther in front of the camera)")
    if float(frac.max()) > max_dropped:
        raise ValueError(f"{what}: up to {100 * float(frac.max()):.1f}% of a Gaussian's particles lie "
                         f"behind the camera or outside the camera's domain (max_dropped = "
                         f"{100 * max_dropped:.1f}%); the view T_CD must put the demonstrator in front "
                         f"of the camera (z > 0)")
    w = valid.to(y.dtype)
    w = w / w.sum(1, keepdim=True)
    first = valid.to(torch.float32).argmax(1)
    ok = torch.where(valid[..., None], y, y[torch.arange(G, device=y.device), first][:, None, :])
    return weighted_moments(theta, ok, w, w, theta_mean=None), n_bad


def _marker_jacobians(g: Callable, x0: Tensor, d_out: int) -> Tensor:
    """Per-marker Jacobians of a marker-wise map: ``g [G, 1, 3K] -> [G, 1, d_out K]`` whose marker
    k output depends on marker k's input only (a projection, eq 8, the ray slopes) ->
    ``[G, K, d_out, 3]``. One backward pass per output coordinate (all markers at once: the
    cross-marker derivatives are zero), instead of one per output dimension; undefined
    derivatives (the longitude of a marker exactly on the optical axis, e.g. a static trunk
    marker in a centred view) count as zero."""
    G, D = x0.shape
    K = D // 3
    xs = x0.detach().clone().requires_grad_(True)
    rows = []
    with torch.enable_grad():
        y = g(xs[:, None, :])[:, 0].unflatten(-1, (K, d_out))            # [G, K, d_out]
        for a in range(d_out):
            (ga,) = torch.autograd.grad(y[..., a].sum(), xs, retain_graph=a < d_out - 1, allow_unused=True)
            rows.append(torch.zeros_like(xs) if ga is None else ga)
    P = torch.stack(rows, -2).unflatten(-1, (K, 3)).detach()               # [G, d_out, K, 3]
    return torch.nan_to_num(P.transpose(1, 2), nan=0.0, posinf=0.0, neginf=0.0)


def _block_sandwich(A: Tensor, Sigma: Tensor, cross: Tensor) -> tuple[Tensor, Tensor]:
    """``A Sigma A^T`` and ``cross A^T`` for a block-diagonal ``A = blockdiag(A_1, ..., A_K)``
    (``A [G, K, d, 3]``, ``Sigma [G, 3K, 3K]``, ``cross [G, J, 3K]``): a marker-wise map's
    linearization, with no dense ``[dK, 3K]`` product."""
    G, K, d, _ = A.shape
    J = cross.shape[1]
    S5 = Sigma.reshape(G, K, 3, K, 1, 3)
    Ar = A.reshape(G, 1, 1, K, d, 3)
    # three-term contractions as broadcast products (a batched matmul of 3-wide blocks is slow)
    right = S5[..., 0] * Ar[..., 0] + S5[..., 1] * Ar[..., 1] + S5[..., 2] * Ar[..., 2]   # [G, K, 3, K, d]
    Al = A.reshape(G, K, d, 3, 1, 1)
    right = right.unsqueeze(2)                                                           # [G, K, 1, 3, K, d]
    out = (Al[:, :, :, 0] * right[:, :, :, 0] + Al[:, :, :, 1] * right[:, :, :, 1]
           + Al[:, :, :, 2] * right[:, :, :, 2]).reshape(G, K * d, K * d)               # [G, K, d, K, d]
    c4 = cross.reshape(G, J, K, 1, 3)
    Ac = A.reshape(G, 1, K, d, 3)
    cr = c4[..., 0] * Ac[..., 0] + c4[..., 1] * Ac[..., 1] + c4[..., 2] * Ac[..., 2]      # [G, J, K, d]
    return _symmetrize(out), cr.reshape(G, cross.shape[1], K * d)


def _view_moments(symbols, g_factory: Callable, method: Optional[str], *, n_samples: int,
                  generator, chunk_size: int, progress: bool, what: str, needs_front: bool,
                  max_dropped: float = 0.05, moment_match: bool = True,
                  alpha: float = 1.0, beta: float = 2.0, kappa: Optional[float] = None,
                  d_out: int, T: Optional[Tensor] = None):
    """Moments of ``y = g(x_C)`` for camera-space symbols, Gaussian group by Gaussian group.

    ``g_factory(mu_C [g, D]) -> g`` builds the map for a group of Gaussians from their mean marker
    positions (the spherical form unwraps longitudes around them); ``g`` maps ``[g, S, D] ->
    [g, S, D']`` marker by marker (``d_out`` outputs per marker). With ``T [4, 4]`` the symbols
    are in {D} ("cartesian") and ``x_C = R x_D + t`` per marker: the camera-space set is never
    built (a view's conversion in one step).

    * With a matching particle cache: ``g`` on the cached particles, moved by the recorded rigid
      map; no forward kinematics.
    * Otherwise the joint Gaussian of ``z = (theta, x_C)`` (mean ``[joint_means, means]``,
      covariance ``[[joint_covars, cross], [cross^T, covars]]``) is propagated through
      ``z -> g(x)`` with ``method`` (default: the method of the set's ``to_cartesian``); the
      first J rows of the resulting cross-covariance are ``Cov(theta, y)``. ``"jacobian"``
      linearizes ``g`` at ``mu_C``: ``P Sigma_C P^T`` and ``cross P^T`` with ``P`` (and the
      rotation) block-diagonal per marker.

    Returns:
        ``(mu [G, D'], Sigma [G, D', D'], cross [G, J, D'])``, the method used, whether the cache
        was used, the number of dropped particles.
    """
    stored = cache = get_cache(symbols)
    if cache is not None and T is not None:
        cache = replace(cache, T=T if cache.T is None else T @ cache.T)
    (jm, jc, cr), lead = _joint_params(symbols)
    D = symbols.means.shape[-1]
    G = math.prod(lead)
    mu_C = symbols.means.reshape(G, D)
    Sig_C = symbols.covars.reshape(G, D, D)     # in {D} when T is given (moved where it is needed)
    if T is not None:
        mu_C = _rigid_points(T, mu_C)
    has_joint = cr is not None
    if not has_joint:                      # no joint-space moments: propagate x_C alone, no cross
        jm, jc, cr = mu_C[:, :0], Sig_C[:, :0, :0], Sig_C[:, :0, :]
    J = jm.shape[-1]
    R = None if T is None else T[:3, :3]
    if method is not None:
        _check_method(method)
    if not (0 <= max_dropped < 1):
        raise ValueError(f"max_dropped must be a fraction in [0, 1), got {max_dropped}")
    use_cache = cache is not None and (method is None or method == cache.method)
    method = cache.method if use_cache else (method or _source_method(symbols))
    if not use_cache and method == "monte_carlo" and (not isinstance(n_samples, int) or n_samples < 2):
        raise ValueError(f"n_samples must be an int >= 2, got {n_samples!r}")
    if use_cache:
        S = cache.x_D.shape[1]
    elif method == "jacobian":
        S = 1
    elif method == "monte_carlo":
        S = n_samples
    else:
        S = 2 * (J + D) + 1
    group = max(1, chunk_size // S)
    starts = range(0, G, group)
    if progress:
        from tqdm.auto import tqdm
        starts = tqdm(starts, desc=what, unit="group", leave=False)
    mm = moment_match and n_samples > J + D
    if T is not None and not use_cache and method != "jacobian":   # sampling needs Sigma_C, cross_C
        Sig_C, cr = rigid_transform_moments(T, symbols.means.reshape(G, D), Sig_C, cr)[1:]
        R = None
    mus, Sigmas, crosses = [], [], []
    dropped = 0
    with torch.no_grad():
        if needs_front:
            _check_in_front(mu_C, what)
        if use_cache and not progress:
            # the static markers mapped once, the moving ones' particles only (the same moments)
            from .cached_moments import _cached_view_moments

            res = _cached_view_moments(stored, cache.T, g_factory, mu_C, d_out, needs_front=needs_front,
                                      group=group, psd=cache.wc is not None and float(cache.wc[0]) < 0)
            if res is not None:   # moments of finite images (checked there)
                return (res[0], res[1], res[2] if has_joint else None), method, True, 0
        for s in starts:
            sl = slice(s, s + group)
            g = g_factory(mu_C[sl])
            w0 = None
            if use_cache:
                res, nb = _particle_moments(cache.theta[sl], cache.points(sl), g, cache.wm, cache.wc,
                                            cache.theta_mean[sl], needs_front=needs_front,
                                            max_dropped=max_dropped, what=what,
                                            unscented=cache.method == "unscented")
                dropped += nb
                w0 = cache.wc
            elif method == "jacobian":
                x0 = mu_C[sl]
                y = g(x0[:, None, :])[:, 0]
                A = _marker_jacobians(g, x0, d_out)                      # [g, K, d_out, 3]
                if R is not None:                                         # the chain rule through x_C = R x_D + t
                    A = A @ R
                res = (y,) + _block_sandwich(A, Sig_C[sl], cr[sl])
            else:
                z_mean = torch.cat([jm[sl], mu_C[sl]], -1)
                z_cov = torch.cat([torch.cat([jc[sl], cr[sl]], -1),
                                   torch.cat([cr[sl].mT, Sig_C[sl]], -1)], -2)
                if method == "monte_carlo":
                    pts = sample_gaussians(z_mean, z_cov, n_samples, generator, moment_match=mm)
                    wm = wc = None
                else:
                    pts, wm, wc = sigma_points(z_mean, z_cov, alpha, beta, kappa)
                    w0 = wc
                (m_, S_, c_), nb = _particle_moments(
                    pts, pts[..., J:], g, wm, wc, z_mean if (mm or wm is not None) else None,
                    needs_front=needs_front, max_dropped=max_dropped, what=what,
                    unscented=method == "unscented")
                dropped += nb
                res = (m_, S_, c_[:, :J])
            if w0 is not None and float(w0[0]) < 0:
                res = (res[0], _psd_project(res[1]), res[2])
            if not all(bool(torch.isfinite(r).all()) for r in res if r.numel()):
                raise ValueError(f"{what}: the map gave non-finite values (points outside the "
                                 f"camera's valid domain, e.g. beyond the distortion's limit)")
            mus.append(res[0]); Sigmas.append(res[1]); crosses.append(res[2])
    cross = torch.cat(crosses) if has_joint else None
    return (torch.cat(mus), torch.cat(Sigmas), cross), method, use_cache, dropped


def _source_method(symbols) -> str:
    """The method of the set's joint -> {D} conversion (from its meta), default Monte Carlo."""
    steps = (getattr(symbols, "meta", None) or {}).get("conversions", [])
    for step in reversed(steps):
        if step.get("to") == "cartesian" and step.get("method") in METHODS:
            return step["method"]
    return "monte_carlo"


def symbols_to_image(symbols, camera, method: Optional[str] = None, *, noise_px=DEFAULT_NOISE_PX,
                     n_samples: int = 1000, generator: Optional[torch.Generator] = None,
                     chunk_size: int = DEFAULT_CHUNK, progress: bool = False, max_dropped: float = 0.05):
    """Camera-space symbols -> 32-D pixels ``(u0, v0, u1, ...)`` through the distorted projection
    (eq 2-4; space ``"image"``): the paper's Strategy I.

    With a particle cache (a Monte Carlo / unscented ``to_cartesian`` followed by ``transform``)
    the cached particles are projected: no forward kinematics. ``method="jacobian"`` linearizes
    the projection at the mean: ``P Sigma_C P^T`` with ``P = d proj / d x (mu_C)``, which equals
    ``(P B J_D) Sigma_theta (P B J_D)^T`` for a Jacobian-converted set.

    Args:
        symbols: ``ProtoSymbols`` in space ``"camera"``.
        camera: ``Camera`` (``project``).
        method: ``None`` = the cache's method, or without a cache the method of the set's
            ``to_cartesian`` (its ``meta``), else Monte Carlo.
        noise_px: pixel noise: a std, ``[32]`` stds or a ``[32, 32]`` covariance.
        n_samples, generator, chunk_size, progress: Monte Carlo options when no cache is used.
        max_dropped: particles with a marker behind the camera (invisible) are dropped and the
            rest re-weighted (recorded as ``meta["conversions"][-1]["dropped_particles"]``);
            more than this fraction of one Gaussian's particles raises ValueError.

    Raises:
        ValueError: symbols not in space ``"camera"``; a mean marker position on or behind the
            camera plane; too many particles behind it; camera of another dtype / device.
    """
    _check_symbols(symbols, ("camera",), "to_image",
                   "to_image projects camera-frame symbols; use to_cartesian(humanoid).transform(T_CD) first")
    return _emit(symbols, *_image_parts(symbols, camera, method, noise_px, n_samples, generator, chunk_size,
                                        progress, max_dropped))


def _image_parts(symbols, camera, method, noise_px, n_samples, generator, chunk_size, progress, max_dropped,
                 T: Optional[Tensor] = None):
    """What :func:`symbols_to_image` emits, for camera-space symbols or (with ``T``) {D} ones."""
    if not hasattr(camera, "project"):
        raise TypeError(f"camera must be a Camera (with project), got {type(camera).__name__}")
    if method is not None:
        _check_method(method)
    _check_sampling(n_samples, chunk_size, generator, progress, max_dropped)
    c_dtype = getattr(camera, "dtype", symbols.means.dtype)
    c_device = getattr(camera, "device", symbols.means.device)
    if c_dtype != symbols.means.dtype or torch.device(c_device) != symbols.means.device:
        raise ValueError(f"the camera is {c_dtype} on {c_device} but the symbols are {symbols.means.dtype} "
                         f"on {symbols.means.device}; use camera.to(device=..., dtype=...)")
    D = symbols.means.shape[-1]

    def proj(x: Tensor) -> Tensor:
        # marker-major [..., 3K] -> [..., 2K] pixels; NaN (not an exception) outside the camera's
        # domain, so that such particles can be dropped
        return camera.project(x.unflatten(-1, (x.shape[-1] // 3, 3)), check=False).flatten(-2)

    (mu, Sigma, cross), used, cached, dropped = _view_moments(
        symbols, lambda mu_C: proj, method, n_samples=n_samples, generator=generator,
        chunk_size=chunk_size, progress=progress, what="to_image", needs_front=True,
        max_dropped=max_dropped, d_out=2, T=T)
    (jm, jc, _), lead = _joint_params(symbols)
    noise = _noise(noise_px, 2 * (D // 3), mu.dtype, mu.device, "noise_px")
    step = {"to": "image", "method": used, "cached": cached, "noise_px": _noise_repr(noise_px),
            "dropped_particles": dropped}
    return lead, mu, Sigma, cross, jm, jc, "image", noise, step


def symbols_to_spherical(symbols, param: str = "spherical", method: Optional[str] = None, *,
                         noise_rad=DEFAULT_NOISE_RAD, noise_rho_m=DEFAULT_NOISE_M, n_samples: int = 1000,
                         generator: Optional[torch.Generator] = None, chunk_size: int = DEFAULT_CHUNK,
                         progress: bool = False, max_dropped: float = 0.05):
    """Camera-space symbols -> per-marker directions: the paper's Strategy II.

    ``param="spherical"`` (eq 8, space ``"spherical"``, 48-D ``(rho, theta, phi)`` per marker; the
    scorer treats rho as missing): longitudes of particles are unwrapped around the longitude
    of the Gaussian's mean marker position; the mean longitudes are then put into one window
    per marker, ``(c_k - pi, c_k + pi]`` with ``c_k`` the circular mean over the set's Gaussians
    (``meta["conversions"][-1]["longitude_center"]``), and observations must be put into the
    same windows with :func:`wrap_spherical` before scoring. The longitude about the optical axis is ill-conditioned near the image centre
    (``d theta / d p ~ 1 / sqrt(x^2 + y^2)``), so ``param="ray"`` (space ``"ray"``, 32-D
    ``(x/z, y/z)`` per marker: the undistorted normalised image coordinates) is offered as the
    well-conditioned alternative (see bench/convert.py for the comparison).

    Args:
        symbols: ``ProtoSymbols`` in space ``"camera"``.
        param: ``"spherical"`` or ``"ray"``.
        method: ``None`` = the cache's method, or without a cache the method of the set's
            ``to_cartesian``, else Monte Carlo.
        max_dropped: as in :func:`symbols_to_image` (ray form only; spherical coordinates are
            defined everywhere).
        noise_rad: angle / slope noise: a std, or a ``[D]`` / ``[D, D]`` tensor (then it is the
            whole noise and ``noise_rho_m`` is ignored).
        noise_rho_m: the std of rho (metres) in the spherical form.
    """
    _check_symbols(symbols, ("camera",), "to_spherical",
                   "to_spherical needs camera-frame symbols; use to_cartesian(humanoid).transform(T_CD) first")
    return _emit(symbols, *_spherical_parts(symbols, param, method, noise_rad, noise_rho_m, n_samples, generator,
                                            chunk_size, progress, max_dropped))


def _spherical_parts(symbols, param, method, noise_rad, noise_rho_m, n_samples, generator, chunk_size, progress,
                     max_dropped, T: Optional[Tensor] = None):
    """What :func:`symbols_to_spherical` emits, for camera-space symbols or (with ``T``) {D} ones."""
    check_choice(param, "param", ("spherical", "ray"))
    if method is not None:
        _check_method(method)
    _check_sampling(n_samples, chunk_size, generator, progress, max_dropped)
    D = symbols.means.shape[-1]
    K = D // 3
    dtype, device = symbols.means.dtype, symbols.means.device
    if param == "ray":
        def factory(mu_C):
            return markers_to_ray
        noise = _noise(noise_rad, 2 * K, dtype, device, "noise_rad")
    else:
        def factory(mu_C):
            ref = markers_to_spherical(mu_C).unflatten(-1, (mu_C.shape[-1] // 3, 3))[..., 1]   # [g, K] mean longitudes
            return lambda x: markers_to_spherical(x, ref[:, None, :])
        if isinstance(noise_rad, Tensor) and noise_rad.dim() == 2:
            noise = _noise(noise_rad, D, dtype, device, "noise_rad")
        else:
            std = torch.empty(K, 3, dtype=dtype, device=device)
            std[:, 0] = float(noise_rho_m)
            if isinstance(noise_rad, Tensor) and noise_rad.dim() == 1:
                if noise_rad.shape != (2 * K,):
                    raise ValueError(f"noise_rad as stds must be [{2 * K}] (theta, phi per marker), "
                                     f"got {tuple(noise_rad.shape)}")
                std[:, 1:] = noise_rad.to(dtype=dtype, device=device).reshape(K, 2)
            else:
                std[:, 1:] = float(noise_rad)
            noise = _noise(std.flatten(), D, dtype, device, "noise_rad")
    (mu, Sigma, cross), used, cached, dropped = _view_moments(
        symbols, factory, method, n_samples=n_samples, generator=generator, chunk_size=chunk_size,
        progress=progress, what=f"to_spherical({param!r})", needs_front=param == "ray",
        max_dropped=max_dropped, d_out=2 if param == "ray" else 3, T=T)
    center = None
    if param == "spherical":
        # one longitude window per marker for the whole set: centred on the circular mean of the
        # Gaussians' mean longitudes, so that no state's mean sits across the +-pi cut from
        # another's; observations go into the same window with wrap_spherical(x, symbols)
        mu = mu.unflatten(-1, (K, 3))
        lon = mu[..., 1]
        center = torch.atan2(torch.sin(lon).mean(0), torch.cos(lon).mean(0))          # [K]
        lon = _wrap_to(lon, center)
        mu = torch.stack([mu[..., 0], lon, mu[..., 2]], -1).flatten(-2)
    (jm, jc, _), lead = _joint_params(symbols)
    step = {"to": param, "method": used, "cached": cached, "noise_rad": _noise_repr(noise_rad),
            "dropped_particles": dropped}
    if param == "spherical":
        step["noise_rho_m"] = float(noise_rho_m)
        step["longitude_center"] = [float(c) for c in center]
    return lead, mu, Sigma, cross, jm, jc, param, noise, step


def _wrap_to(lon: Tensor, center: Tensor) -> Tensor:
    """Longitudes into the window ``(center - pi, center + pi]``."""
    return center - torch.remainder(center - lon + math.pi, 2 * math.pi) + math.pi


def longitude_center(symbols) -> Tensor:
    """``[K]`` per-marker centre of the longitude window of a spherical set (see
    :func:`symbols_to_spherical`)."""
    if getattr(symbols, "space", None) != "spherical":
        raise ValueError(f"longitude_center needs symbols in space 'spherical', got "
                         f"{getattr(symbols, 'space', type(symbols).__name__)!r}")
    for step in reversed((symbols.meta or {}).get("conversions", [])):
        if step.get("to") == "spherical" and "longitude_center" in step:
            return torch.tensor(step["longitude_center"], dtype=symbols.means.dtype,
                                device=symbols.means.device)
    # no record (e.g. built by hand): the circular mean of the set's longitudes
    lon = symbols.means.reshape(-1, symbols.means.shape[-1] // 3, 3)[..., 1]
    return torch.atan2(torch.sin(lon).mean(0), torch.cos(lon).mean(0))


def wrap_spherical(x: Tensor, symbols) -> Tensor:
    """Put observed spherical coordinates into the longitude windows of a spherical symbol set.

    eq 8's longitude jumps by 2 pi across its cut (x < 0, y = 0 in {C}: left of the image centre
    on the centre row); a marker observed there and a state mean on the other side would differ
    by about 2 pi. :func:`symbols_to_spherical` wraps every mean longitude into one window per
    marker; this wraps observations the same way.

    Args:
        x: ``[..., 3K]`` (rho, theta, phi) per marker, as from ``cartesian_to_spherical``.
        symbols: ``ProtoSymbols`` in space ``"spherical"``.

    Returns:
        ``[..., 3K]`` with every theta in ``(center_k - pi, center_k + pi]``.
    """
    c = longitude_center(symbols)
    K = c.shape[0]
    check_float_tensor(x, "x", shape=f"[..., {3 * K}]")
    if x.dim() < 1 or x.shape[-1] != 3 * K:
        raise ValueError(f"x must be [..., {3 * K}] spherical coordinates, got {tuple(x.shape)}")
    s = x.unflatten(-1, (K, 3))
    return torch.stack([s[..., 0], _wrap_to(s[..., 1], c.to(x.dtype)), s[..., 2]], -1).flatten(-2)


@dataclass
class ViewEmissions:
    """The output distributions of {D} symbols converted for one view (:func:`view_emissions`),
    as tensors: what a view's scorer and decoder read, without building (and validating) the
    intermediate camera-space and final symbol sets. :meth:`to_symbols` builds the
    ``ProtoSymbols`` that ``transform(T_CD)`` then ``to_image`` / ``to_spherical`` return.

    Attributes:
        space: ``"image"``, ``"spherical"`` or ``"ray"``.
        means ``[K, N, M, D]``, covars ``[K, N, M, D, D]`` (noise-free), noise_covar ``[D, D]``,
        cross_covars ``[K, N, M, J, D]``, joint_means ``[K, N, M, J]``, joint_covars
        ``[K, N, M, J, J]`` (None where the {D} set has no joint moments), weights ``[K, N, M]``.
        source: the {D} symbols; steps: the two ``meta["conversions"]`` records.
    """
    space: str
    means: Tensor
    covars: Tensor
    noise_covar: Tensor
    cross_covars: Optional[Tensor]
    joint_means: Optional[Tensor]
    joint_covars: Optional[Tensor]
    weights: Tensor
    source: object = field(repr=False)
    steps: list = field(default_factory=list, repr=False)

    def scoring_covars(self) -> Tensor:
        """``covars + noise_covar`` ``[K, N, M, D, D]``."""
        return self.covars + self.noise_covar

    def to_symbols(self):
        """The ``ProtoSymbols`` in :attr:`space` (validated; meta records both steps)."""
        joint = dict(joint_means=self.joint_means, joint_covars=self.joint_covars, cross_covars=self.cross_covars)
        meta = dict(getattr(self.source, "meta", None) or {})
        meta["conversions"] = list(meta.get("conversions", [])) + list(self.steps)
        return self.source.with_emissions(means=self.means, covars=self.covars, space=self.space,
                                          noise_covar=self.noise_covar, meta=meta, **joint)


def view_emissions(cartesian_symbols, T_CD, camera, space: str = "image", method: Optional[str] = None, *,
                   noise=None, noise_rho_m=DEFAULT_NOISE_M, n_samples: int = 1000,
                   generator: Optional[torch.Generator] = None, chunk_size: int = DEFAULT_CHUNK,
                   max_dropped: float = 0.05) -> ViewEmissions:
    """{D} symbols converted for the view ``T_CD`` in one step: the moments of
    ``transform(T_CD)`` then ``to_image(camera)`` (``space="image"``) or
    ``to_spherical(space)`` (``"spherical"``, ``"ray"``), without the camera-space set.

    The same math as the two steps: the particle cache (if any) is moved and mapped; the
    linearization composes the rotation with the per-marker Jacobian of the map, block by block
    (``(P_k R) Sigma_D[k, l] (P_l R)^T``), never forming ``blockdiag(R) Sigma_D blockdiag(R)^T``.

    Args:
        cartesian_symbols: ``ProtoSymbols`` in space ``"cartesian"``.
        T_CD: ``[4, 4]`` rigid transform {D} -> {C}, the symbols' dtype and device.
        camera: the ``Camera`` (projection of ``"image"``).
        space: ``"image"``, ``"spherical"`` or ``"ray"``.
        method, n_samples, generator, chunk_size, max_dropped: as :func:`symbols_to_image`.
        noise: pixel noise for ``"image"`` (default ``DEFAULT_NOISE_PX``), angle / slope noise
            otherwise (default ``DEFAULT_NOISE_RAD``): a std, ``[D]`` stds or a ``[D, D]``
            covariance; noise_rho_m: the std of rho (metres) in the spherical form.

    Returns:
        :class:`ViewEmissions`.
    """
    _check_symbols(cartesian_symbols, ("cartesian",), "view_emissions",
                   "view_emissions converts {D} marker-space symbols; convert joint-space symbols with "
                   "to_cartesian(humanoid) first")
    check_choice(space, "space", ("image", "spherical", "ray"))
    means = cartesian_symbols.means
    T = _view_transform(means, T_CD)
    if method is not None:
        _check_method(method)
    if space == "image":
        parts = _image_parts(cartesian_symbols, camera, method, DEFAULT_NOISE_PX if noise is None else noise,
                             n_samples, generator, chunk_size, False, max_dropped, T=T)
    else:
        parts = _spherical_parts(cartesian_symbols, space, method, DEFAULT_NOISE_RAD if noise is None else noise,
                                 noise_rho_m, n_samples, generator, chunk_size, False, max_dropped, T=T)
    lead, mu, Sigma, cross, jm, jc, sp, noise_covar, step = parts
    D = mu.shape[-1]
    if jm is None or cross is None:
        jm_, jc_, cr_ = None, None, None
    else:
        J = jm.shape[-1]
        jm_, jc_, cr_ = jm.reshape(*lead, J), jc.reshape(*lead, J, J), cross.reshape(*lead, J, D)
    steps = [{"to": "camera", "T_CD": T.tolist()}, step]
    return ViewEmissions(sp, mu.reshape(*lead, D), Sigma.reshape(*lead, D, D), noise_covar, cr_, jm_, jc_,
                         cartesian_symbols.weights.to(dtype=mu.dtype, device=mu.device), cartesian_symbols, steps)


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
