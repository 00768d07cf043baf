"""Camera-space symbols projected into the spaces the camera observes (paper section V-B):
pixels through the distorted projection (Strategy I), eq 8 per marker (Strategy II) or the ray
slopes ``(x/z, y/z)``.

:func:`symbols_to_image` and :func:`symbols_to_spherical` move each Gaussian through a marker-wise
map with the method of the set's conversion: with a particle cache
(:mod:`torchmimesis.conversion_cache`) the cached particles are rigidly moved and mapped, no
forward kinematics; for the linearized method the composed Jacobian ``J_proj(mu_C) R J_D`` gives
``J_proj Sigma_C J_proj^T`` exactly, so the moments suffice. Without a cache (a set loaded from
disk, moved to another device/dtype, or whose means were modified in place) the joint Gaussian
of ``(theta, x_C)`` (moments and ``cross_covars``) is propagated through the map.

Choices the paper leaves open (measured in bench/convert.py):

* Particles with a marker behind the camera are dropped (they are invisible) and counted in
  ``meta``; more than ``max_dropped`` (5 %) of one Gaussian's particles raises.
* Spherical sets keep one longitude window per marker (:func:`wrap_spherical` for observations).

Shapes: ``G = K * N * M`` Gaussians, ``J`` joints (20), ``S`` particles per Gaussian. Marker
vectors are marker-major: ``(x0, y0, z0, x1, ...)`` for 3-D points, ``(u0, v0, u1, ...)`` for
pixels.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Callable, Optional

import torch
from torch import Tensor

from .checks import check_choice, check_float_tensor
from .conversion_cache import get_cache
from .linearized_moments import (_all_finite, _image_linearization, _linearized_moments, _ray_linearization,
                                 _spherical_linearization)
from .conversion_steps import (DEFAULT_NOISE_M, DEFAULT_NOISE_PX, DEFAULT_NOISE_RAD, _check_sampling,
                               _check_symbols, _emit, _joint_params, _noise, _noise_repr)
from .marker_maps import (_check_in_front, _in_front, _ray_planes, _rigid_points, _spherical_planes, markers_to_ray,
                          markers_to_spherical, rigid_transform_moments)
from .propagate import (DEFAULT_CHUNK, METHODS, _check_method, _psd_project, sample_gaussians, sigma_points,
                        weighted_moments)

__all__ = ["symbols_to_image", "symbols_to_spherical", "wrap_spherical", "longitude_center"]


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


def _view_moments(symbols, g_factory: Callable, method: Optional[str], *, n_samples: int,
                  generator, chunk_size: int, progress: bool, what: str, needs_front: bool,
                  max_dropped: float = 0.05, moment_match: bool = True,
                  alpha: float = 1.0, beta: float = 2.0, kappa: Optional[float] = None,
                  d_out: int, linearize: Callable, T: Optional[Tensor] = None,
                  planes: Optional[Callable] = None, cross: bool = True):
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
      rotation) block-diagonal per marker, every Gaussian at once
      (:func:`~torchmimesis.linearized_moments._linearized_moments`).

    ``planes``: the same map on coordinate planes (see
    :func:`~torchmimesis.cached_moments._cached_view_moments`), used with the particle cache.
    ``linearize``: the map and its per-marker Jacobian in closed form on coordinate planes, ``p [3,
    ...]`` camera-frame points -> ``(y [d_out, ...], P [d_out, 3, ...])`` (e.g.
    :func:`~torchmimesis.linearized_moments._ray_linearization`), used by ``"jacobian"``.
    ``cross=False``: with the particle cache, ``Cov(theta, y)`` is not computed (None); the
    other paths compute it all the same.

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
    if progress and not (method == "jacobian" and not use_cache):     # (the linearization: one step)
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
                                      group=group, psd=cache.wc is not None and float(cache.wc[0]) < 0,
                                      planes=planes, cross=cross)
            if res is not None:   # moments of finite images (checked there)
                return (res[0], res[1], res[2] if has_joint else None), method, True, 0
        if method == "jacobian" and not use_cache:
            res = _linearized(symbols, linearize, mu_C, Sig_C, cr, R, d_out, what)
            return (res[0], res[1], res[2] if has_joint else None), method, False, 0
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


def _linearized(symbols, linearize: Callable, mu_C: Tensor, Sig: Tensor, cross: Tensor, R: Optional[Tensor],
                d_out: int, what: str) -> tuple[Tensor, Tensor, Tensor]:
    """The ``"jacobian"`` moments of every Gaussian: the map at the means ``mu_C [G, 3K]`` (in {C})
    and the blocks ``(P_k R) Sigma[k, l] (P_l R)^T``, ``cross[:, k] (P_k R)^T`` (``Sig [G, 3K, 3K]``
    and ``cross [G, J, 3K]`` in {D} with ``R`` the view's rotation, or in {C} with ``R`` None).
    Undefined derivatives (the longitude of a marker on the optical axis) count as zero."""
    G, K = mu_C.shape[0], mu_C.shape[-1] // 3
    y, P = linearize(mu_C.reshape(G, K, 3).permute(2, 1, 0).contiguous())       # [d, K, G], [d, 3, K, G]
    y = y.permute(2, 1, 0).reshape(G, K * d_out)
    P = P.permute(2, 0, 1, 3)                                                    # [K, d, 3, G]
    A = torch.nan_to_num(P, nan=0.0, posinf=0.0, neginf=0.0)
    if R is not None:                                                            # the chain rule through x_C = R x_D + t
        A = torch.matmul(R.mT, A)                                                # (P_k R)[a, j] = sum_i P_k[a, i] R[i, j]
    Sigma_y, cross_y, finite = _linearized_moments(symbols, A.contiguous(), Sig, cross)
    if not (finite and _all_finite(y)):
        raise ValueError(f"{what}: the map gave non-finite values (points outside the "
                         f"camera's valid domain, e.g. beyond the distortion's limit)")
    return y, Sigma_y, cross_y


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


def _image_planes(camera) -> Callable:
    """The camera's projection (eq 2-4, ``Camera.project``) on coordinate planes: a map ``(p [3,
    ...], mu) -> [2, ...]`` pixels ``(u, v)`` of camera-frame points in front of the camera (z >
    0); NaN outside the projectable disc (kappa > 0). ``mu`` is unused (the plane maps' signature,
    :func:`~torchmimesis.cached_moments._cached_view_moments`)."""
    def planes(p: Tensor, mu=None) -> Tensor:
        fz = camera.focal / p[2]
        dx, dy = p[0] * fz, p[1] * fz                                     # eq 2, metres on the plane
        q = dx * dx + dy * dy
        q.mul_(-4 * camera.kappa).add_(1).sqrt_()                         # NaN outside the disc
        scale = 2.0 / q.add_(1)
        uv = torch.empty((2,) + dx.shape, dtype=dx.dtype, device=dx.device)
        torch.mul(dx, scale, out=uv[0])
        torch.mul(dy, scale, out=uv[1])
        shape = (2,) + (1,) * dx.dim()
        return uv.div_(camera.pixel_size.reshape(shape)).add_(camera.center.reshape(shape))   # eq 3-4
    return planes


def _image_parts(symbols, camera, method, noise_px, n_samples, generator, chunk_size, progress, max_dropped,
                 T: Optional[Tensor] = None, cross: bool = True):
    """What :func:`symbols_to_image` emits, for camera-space symbols or (with ``T``) {D} ones
    (``cross``: as :func:`_view_moments`)."""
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
        max_dropped=max_dropped, d_out=2, T=T, planes=_image_planes(camera), linearize=_image_linearization(camera),
        cross=cross)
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
                     max_dropped, T: Optional[Tensor] = None, cross: bool = True):
    """What :func:`symbols_to_spherical` emits, for camera-space symbols or (with ``T``) {D} ones
    (``cross``: as :func:`_view_moments`)."""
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
        max_dropped=max_dropped, d_out=2 if param == "ray" else 3, T=T,
        planes=_ray_planes if param == "ray" else _spherical_planes,
        linearize=_ray_linearization if param == "ray" else _spherical_linearization, cross=cross)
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
