"""Moment propagation: Gaussians pushed through a batched nonlinear map (paper section IV).

Pure functions on any row-wise map ``f: [B, J] -> [B, D]`` (forward kinematics, a projection, a
composition of them). Every Gaussian ``N(mu_theta, Sigma_theta)`` of a batch ``means [G, J]``,
``covars [G, J, J]`` is propagated at once, by

* :func:`propagate_linearized` (eq 9-11): ``mu = f(mu_theta)``, ``Sigma = J Sigma_theta J^T``;
* :func:`propagate_monte_carlo` (eq 12-14): ``n_samples`` particles per Gaussian, all of them
  through ``f`` in memory-bounded chunks;
* :func:`propagate_unscented`: the 2J+1 sigma points of the scaled unscented transform;
* :func:`propagate`: one of the three by name (:data:`METHODS`).

Each returns ``(mu [G, D], Sigma [G, D, D], cross [G, J, D])`` where ``cross = Cov(theta, y)``:
the imitation step conditions the joint angles on the observed markers with it.

Choices the paper leaves open (measured in bench/convert.py):

* Monte Carlo particles are moment-matched by default: each Gaussian's standard-normal draws are
  whitened so the particles' mean and (1/nS) covariance equal mu_theta and Sigma_theta exactly.
  Linear maps are then exact; on the humanoid nS = 1,000 matched particles give the covariance
  as accurately as 10,000 plain ones, and 100 matched ones already beat 10,000 plain ones on the
  mean. ``moment_match=False`` gives the paper's plain estimator.
* The unscented transform uses ``kappa = 3 - J`` (points at +-sqrt(3) sigma); ``kappa = 0``
  with J = 20 puts them at 4.5 sigma and its covariance is worse than the linearization's.

Shapes: ``G`` Gaussians, ``J`` input dimensions, ``D`` output dimensions, ``S`` particles or
sigma points per Gaussian, ``B`` rows per call of ``f``.
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import torch
from torch import Tensor

from .checks import check_choice, check_float_tensor, check_int, check_number

__all__ = [
    "propagate_linearized",
    "propagate_monte_carlo",
    "propagate_unscented",
    "propagate",
    "batched_jacobian",
    "psd_sqrt",
    "sample_gaussians",
    "sigma_points",
    "weighted_moments",
    "METHODS",
    "DEFAULT_CHUNK",
]

METHODS = ("jacobian", "monte_carlo", "unscented")
DEFAULT_CHUNK = 1 << 15    # configurations per call of f


# --------------------------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------------------------

def _check_gaussians(means: Tensor, covars: Tensor, name: str = "means") -> None:
    """``means [G, J]`` and ``covars [G, J, J]``: finite float32/float64 tensors of one dtype and device."""
    check_float_tensor(means, name, shape="[G, J]")
    check_float_tensor(covars, "covars", shape="[G, J, J]")
    if means.dim() != 2:
        raise ValueError(f"{name} must be [G, J], got shape {tuple(means.shape)}")
    G, J = means.shape
    if covars.shape != (G, J, J):
        raise ValueError(f"covars must be [G, J, J] = {(G, J, J)} to match {name}, got "
                         f"{tuple(covars.shape)}")
    if covars.dtype != means.dtype or covars.device != means.device:
        raise ValueError(f"covars ({covars.dtype}, {covars.device}) must have the dtype and device "
                         f"of {name} ({means.dtype}, {means.device})")
    if not (torch.isfinite(means).all() and torch.isfinite(covars).all()):
        raise ValueError(f"{name} and covars must be finite (found NaN or inf)")


def _check_psd(covars: Tensor, name: str = "covars") -> None:
    """Every ``covars [G, J, J]`` is symmetric positive semi-definite (to a relative 1e-8 of its
    largest eigenvalue); a propagated negative variance would be a silent wrong result."""
    if covars.numel() == 0:
        return
    scale = covars.abs().amax(dim=(-1, -2)).clamp_min(torch.finfo(covars.dtype).tiny)
    asym = (covars - covars.mT).abs().amax(dim=(-1, -2)) / scale
    tol = 1e-6 if covars.dtype == torch.float32 else 1e-8
    if bool((asym > tol).any()):
        g = int(torch.nonzero(asym > tol)[0, 0])
        raise ValueError(f"{name} must be symmetric covariance matrices; matrix {g} is not "
                         f"(relative asymmetry {float(asym[g]):.3g})")
    low = torch.linalg.eigvalsh(0.5 * (covars + covars.mT))[..., 0] / scale
    if bool((low < -tol).any()):
        g = int(torch.nonzero(low < -tol)[0, 0])
        raise ValueError(f"{name} must be positive semi-definite; matrix {g} has an eigenvalue of "
                         f"{float(low[g] * scale[g]):.3g}")


def _check_output(y: Tensor, rows: int, what: str = "f") -> Tensor:
    if not isinstance(y, Tensor) or y.dim() != 2 or y.shape[0] != rows:
        shape = tuple(y.shape) if isinstance(y, Tensor) else type(y).__name__
        raise ValueError(f"{what} must map [B, J] to [B, D]; for B = {rows} it returned {shape}")
    return y


# --------------------------------------------------------------------------------------------
# small linear algebra
# --------------------------------------------------------------------------------------------

def psd_sqrt(covars: Tensor) -> Tensor:
    """A square root ``L`` with ``L L^T = covars`` for (possibly singular) PSD matrices.

    Cholesky where it succeeds; a symmetric eigendecomposition with negative eigenvalues clamped
    to zero elsewhere (rank-deficient converted covariances, zero-variance static markers).

    Args:
        covars: ``[..., J, J]`` symmetric positive semi-definite.

    Returns:
        ``[..., J, J]``.
    """
    check_float_tensor(covars, "covars", shape="[..., J, J]", finite=True)
    if covars.dim() < 2 or covars.shape[-1] != covars.shape[-2]:
        raise ValueError(f"covars must be square matrices [..., J, J], got shape {list(covars.shape)}")
    sym = 0.5 * (covars + covars.mT)
    L, info = torch.linalg.cholesky_ex(sym)
    bad = info != 0
    if bool(bad.any()):
        w, V = torch.linalg.eigh(sym[bad])
        L = L.clone()
        L[bad] = V * w.clamp_min(0).sqrt().unsqueeze(-2)
    return L


def _symmetrize(S: Tensor) -> Tensor:
    return 0.5 * (S + S.mT)


def _psd_project(S: Tensor) -> Tensor:
    """Set negative eigenvalues of the symmetric ``S [..., D, D]`` to zero (only where there are
    any, beyond round-off)."""
    w = torch.linalg.eigvalsh(S)
    tol = 1e3 * torch.finfo(S.dtype).eps * w.abs().amax(-1)
    bad = w.amin(-1) < -tol
    if bool(bad.any()):
        wb, V = torch.linalg.eigh(S[bad])
        S = S.clone()
        S[bad] = _symmetrize((V * wb.clamp_min(0).unsqueeze(-2)) @ V.mT)
    return S


def _map_chunked(f: Callable[[Tensor], Tensor], x: Tensor, chunk_size: int,
                 progress: bool = False, desc: str = "propagate") -> Tensor:
    """``f`` on the rows of ``x [B, J]`` in chunks of at most ``chunk_size`` rows -> ``[B, D]``."""
    B = x.shape[0]
    if B <= chunk_size:
        return _check_output(f(x), B)
    starts = range(0, B, chunk_size)
    if progress:
        from tqdm.auto import tqdm
        starts = tqdm(starts, desc=desc, unit="chunk", leave=False)
    parts = []
    for s in starts:
        xs = x[s:s + chunk_size]
        parts.append(_check_output(f(xs), xs.shape[0]))
    return torch.cat(parts, 0)


def batched_jacobian(f: Callable[[Tensor], Tensor], x: Tensor, chunk_size: int = DEFAULT_CHUNK) -> Tensor:
    """Per-row Jacobians of a row-wise map by reverse-mode autograd.

    ``f`` must treat rows independently (``f(x)[b]`` depends on ``x[b]`` only), as forward
    kinematics and projections do; then ``d sum_b f(x)[b, d] / d x`` is row ``d`` of every
    Jacobian at once. One batched backward pass (``is_grads_batched``) when ``f`` supports vmap,
    else D backward passes.

    Args:
        f: ``[B, J] -> [B, D]``.
        x: ``[B, J]``.

    Returns:
        ``[B, D, J]``.
    """
    if not callable(f):
        raise TypeError(f"f must be a callable [B, J] -> [B, D], got {type(f).__name__}")
    check_float_tensor(x, "x", ndim=2, shape="[B, J]")
    check_int(chunk_size, "chunk_size", low=1)
    out = []
    for s in range(0, x.shape[0], chunk_size):
        xs = x[s:s + chunk_size].detach().clone().requires_grad_(True)
        with torch.enable_grad():
            y = _check_output(f(xs), xs.shape[0])
            D = y.shape[1]
            eye = torch.eye(D, dtype=y.dtype, device=y.device)
            grads = eye[:, None, :].expand(D, xs.shape[0], D)
            try:
                (g,) = torch.autograd.grad(y, xs, grads, retain_graph=True, is_grads_batched=True,
                                           allow_unused=True)
                if g is None:
                    g = torch.zeros(D, *xs.shape, dtype=xs.dtype, device=xs.device)
            except Exception:  # map not vmap-friendly (e.g. pytorch-kinematics): D passes
                rows = []
                for d in range(D):
                    (gd,) = torch.autograd.grad(y[:, d].sum(), xs, retain_graph=d < D - 1,
                                                allow_unused=True)
                    rows.append(torch.zeros_like(xs) if gd is None else gd)
                g = torch.stack(rows, 0)
        out.append(g.permute(1, 0, 2).detach())
    return torch.cat(out, 0)


def weighted_moments(theta: Tensor, y: Tensor, wm: Optional[Tensor] = None, wc: Optional[Tensor] = None,
                     theta_mean: Optional[Tensor] = None) -> tuple[Tensor, Tensor, Tensor]:
    """Mean, covariance and cross-covariance of paired point sets.

    Args:
        theta: ``[G, S, J]`` input points.
        y: ``[G, S, D]`` their images.
        wm, wc: ``[S]`` or ``[G, S]`` mean / covariance weights; ``None`` = ``1/S`` (eq 13-14).
        theta_mean: ``[G, J]`` the input mean to centre ``theta`` on; ``None`` = weighted mean.

    Returns:
        ``mu [G, D]``, ``Sigma [G, D, D]``, ``cross [G, J, D] = sum_i wc_i (theta_i - theta_mean)
        (y_i - mu)^T``.
    """
    check_float_tensor(theta, "theta", ndim=3, shape="[G, S, J]")
    check_float_tensor(y, "y", ndim=3, shape="[G, S, D]")
    if y.shape[:2] != theta.shape[:2] or y.shape[1] == 0:
        raise ValueError(f"theta [G, S, J] and y [G, S, D] must share G and S >= 1, got {list(theta.shape)} and "
                         f"{list(y.shape)}")
    for nm, w in (("wm", wm), ("wc", wc)):
        if w is not None:
            check_float_tensor(w, nm, shape="[S] or [G, S]")
    if theta_mean is not None:
        check_float_tensor(theta_mean, "theta_mean", ndim=2, shape="[G, J]")
    G, S = y.shape[:2]
    if wm is None:
        wm = torch.full((S,), 1.0 / S, dtype=y.dtype, device=y.device)
    if wc is None:
        wc = wm
    wm, wc = wm.expand(G, S), wc.expand(G, S)
    y0 = y[:, :1, :]                       # shift by a point: exact zeros stay exact (static markers)
    ys = y - y0
    mus = torch.einsum("gs,gsd->gd", wm, ys)
    mu = y0[:, 0] + mus
    yc = ys - mus[:, None, :]
    ycw = yc * wc[..., None]
    Sigma = _symmetrize(ycw.mT @ yc)
    if theta_mean is None:
        theta_mean = torch.einsum("gs,gsj->gj", wm, theta)
    tc = theta - theta_mean[:, None, :]
    cross = tc.mT @ ycw
    return mu, Sigma, cross


# --------------------------------------------------------------------------------------------
# moment propagation
# --------------------------------------------------------------------------------------------

def propagate_linearized(f: Callable[[Tensor], Tensor], means: Tensor, covars: Tensor, *,
                         jacobian: Optional[Callable[[Tensor], Tensor]] = None,
                         chunk_size: int = DEFAULT_CHUNK, return_jacobian: bool = False):
    """First-order propagation (eq 9-11): ``mu = f(m)``, ``Sigma = J S J^T``, ``cross = S J^T``.

    Args:
        f: batched map ``[B, J] -> [B, D]`` treating rows independently.
        means: ``[G, J]``.
        covars: ``[G, J, J]``.
        jacobian: optional ``[B, J] -> [B, D, J]`` (for example ``Humanoid.marker_jacobian``);
            default: autograd of ``f`` (:func:`batched_jacobian`).
        chunk_size: rows per call of ``f``.
        return_jacobian: also return ``J [G, D, J]``.

    Returns:
        ``mu [G, D]``, ``Sigma [G, D, D]``, ``cross [G, J, D]`` (and ``J`` if asked).
    """
    _check_gaussians(means, covars)
    _check_psd(covars)
    if not callable(f):
        raise TypeError(f"f must be a callable [B, J] -> [B, D], got {type(f).__name__}")
    check_int(chunk_size, "chunk_size", low=1)
    with torch.no_grad():
        mu = _map_chunked(f, means, chunk_size)
    if jacobian is None:
        Jac = batched_jacobian(f, means, chunk_size)
    else:
        Jac = jacobian(means)
        if not isinstance(Jac, Tensor) or Jac.shape != (means.shape[0], mu.shape[1], means.shape[1]):
            raise ValueError(f"jacobian must return [G, D, J] = {(means.shape[0], mu.shape[1], means.shape[1])}, "
                             f"got {tuple(Jac.shape) if isinstance(Jac, Tensor) else type(Jac).__name__}")
        Jac = Jac.detach()
    cross = covars @ Jac.mT
    Sigma = _symmetrize(Jac @ cross)
    return (mu, Sigma, cross, Jac) if return_jacobian else (mu, Sigma, cross)


def _moment_match(z: Tensor) -> Tensor:
    """Standardize ``z [G, S, J]`` so each Gaussian's sample mean is 0 and (1/S) sample cov is I."""
    zc = z - z.mean(1, keepdim=True)
    C = zc.mT @ zc / z.shape[1]
    L = torch.linalg.cholesky(C)
    return torch.linalg.solve_triangular(L, zc.mT, upper=False).mT


def sample_gaussians(means: Tensor, covars: Tensor, n_samples: int, generator: Optional[torch.Generator] = None,
                     moment_match: bool = True) -> Tensor:
    """``n_samples`` particles of every Gaussian, drawn Gaussian by Gaussian (chunk independent).

    Args:
        means: ``[G, J]``; covars: ``[G, J, J]`` PSD (singular allowed).
        n_samples: particles per Gaussian.
        generator: a ``torch.Generator`` on ``means.device`` for reproducible draws.
        moment_match: shift and whiten the standard-normal draws so that every Gaussian's particle
            mean and (1/S-normalised) covariance equal ``means`` and ``covars`` exactly (needs
            ``n_samples > J``). Linear maps are then propagated exactly, and the error for smooth
            maps drops (the first two moments carry no sampling noise).

    Returns:
        ``[G, n_samples, J]``.
    """
    _check_gaussians(means, covars)
    check_int(n_samples, "n_samples", low=1)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    G, J = means.shape
    if moment_match and n_samples <= J:
        raise ValueError(f"moment_match needs n_samples > J = {J}, got n_samples={n_samples}")
    z = torch.stack([torch.randn(n_samples, J, generator=generator, dtype=means.dtype, device=means.device)
                     for _ in range(G)], 0) if G else means.new_zeros(0, n_samples, J)
    if moment_match and G:
        z = _moment_match(z)
    L = psd_sqrt(covars)
    return means[:, None, :] + z @ L.mT


def propagate_monte_carlo(f: Callable[[Tensor], Tensor], means: Tensor, covars: Tensor,
                          n_samples: int = 1000, generator: Optional[torch.Generator] = None, *,
                          chunk_size: int = DEFAULT_CHUNK, moment_match: bool = True,
                          progress: bool = False, return_particles: bool = False):
    """Monte Carlo propagation (eq 12-14): particles of every Gaussian through ``f``.

    Gaussians are processed in groups of ``max(1, chunk_size // n_samples)``; ``f`` sees at most
    ``chunk_size`` configurations per call, so memory stays bounded (about ``chunk_size`` FK
    evaluations at a time, plus the particles of one group unless ``return_particles``).
    Covariances use the paper's ``1/nS`` normalisation (eq 14).

    Args:
        f: batched map ``[B, J] -> [B, D]``.
        means: ``[G, J]``; covars: ``[G, J, J]``.
        n_samples: particles per Gaussian (nS).
        generator: seeds the draws (``torch.Generator(device=means.device).manual_seed(s)``).
        chunk_size: configurations per call of ``f``.
        moment_match: see :func:`sample_gaussians`; ``False`` gives plain Monte Carlo.
        progress: a tqdm bar over the groups.
        return_particles: also return ``(theta [G, S, J], y [G, S, D])`` (for caching).

    Returns:
        ``mu [G, D]``, ``Sigma [G, D, D]``, ``cross [G, J, D]`` (and the particles if asked).
    """
    _check_gaussians(means, covars)
    _check_psd(covars)
    check_int(n_samples, "n_samples", low=2)
    check_int(chunk_size, "chunk_size", low=1)
    G, J = means.shape
    group = max(1, chunk_size // n_samples)
    starts = range(0, G, group)
    if progress:
        from tqdm.auto import tqdm
        starts = tqdm(starts, desc="monte carlo", unit="group", leave=False)
    mus, Sigmas, crosses, thetas, ys = [], [], [], [], []
    with torch.no_grad():
        for s in starts:
            m, C = means[s:s + group], covars[s:s + group]
            theta = sample_gaussians(m, C, n_samples, generator, moment_match)
            g = theta.shape[0]
            y = _map_chunked(f, theta.reshape(g * n_samples, J), chunk_size).reshape(g, n_samples, -1)
            mu, Sigma, cross = weighted_moments(theta, y, theta_mean=m if moment_match else None)
            mus.append(mu); Sigmas.append(Sigma); crosses.append(cross)
            if return_particles:
                thetas.append(theta); ys.append(y)
    if G == 0:
        raise ValueError("means must hold at least one Gaussian (G >= 1)")
    out = (torch.cat(mus), torch.cat(Sigmas), torch.cat(crosses))
    if return_particles:
        return out + ((torch.cat(thetas), torch.cat(ys)),)
    return out


def sigma_points(means: Tensor, covars: Tensor, alpha: float = 1.0, beta: float = 2.0,
                 kappa: Optional[float] = None) -> tuple[Tensor, Tensor, Tensor]:
    """Scaled unscented-transform sigma points (2J+1 per Gaussian) and weights.

    ``lambda = alpha^2 (J + kappa) - J``; points ``m`` and ``m +- sqrt(J + lambda) L[:, i]``;
    ``wm_0 = lambda / (J + lambda)``, ``wc_0 = wm_0 + 1 - alpha^2 + beta``, others
    ``1 / (2 (J + lambda))``. ``kappa=None`` means ``3 - J`` (Julier's choice: the points then
    reproduce the Gaussian's fourth moment along each axis, ``J + kappa = 3``).

    Returns:
        ``points [G, 2J+1, J]``, ``wm [2J+1]``, ``wc [2J+1]``.
    """
    _check_gaussians(means, covars)
    G, J = means.shape
    alpha = check_number(alpha, "alpha", low=0.0, low_open=True)
    beta = check_number(beta, "beta")
    kappa = 3.0 - J if kappa is None else check_number(kappa, "kappa")
    lam = alpha ** 2 * (J + kappa) - J
    if not (J + lam > 0):
        raise ValueError(f"alpha^2 (J + kappa) must be > 0 (J = {J}), got alpha={alpha}, kappa={kappa}")
    L = psd_sqrt(covars) * math.sqrt(J + lam)         # columns are the offsets
    off = L.mT                                         # [G, J(i), J]
    pts = torch.cat([means[:, None, :], means[:, None, :] + off, means[:, None, :] - off], 1)
    wm = torch.full((2 * J + 1,), 0.5 / (J + lam), dtype=means.dtype, device=means.device)
    wc = wm.clone()
    wm[0] = lam / (J + lam)
    wc[0] = lam / (J + lam) + (1 - alpha ** 2 + beta)
    return pts, wm, wc


def propagate_unscented(f: Callable[[Tensor], Tensor], means: Tensor, covars: Tensor, alpha: float = 1.0,
                        beta: float = 2.0, kappa: Optional[float] = None, *, chunk_size: int = DEFAULT_CHUNK,
                        return_points: bool = False):
    """Unscented transform: the 2J+1 sigma points of every Gaussian through ``f``.

    Exact for linear (affine) maps, second-order accurate for the mean of smooth maps.

    Args:
        f: batched map ``[B, J] -> [B, D]``.
        means: ``[G, J]``; covars: ``[G, J, J]``.
        alpha, beta, kappa: the scaled-UT parameters. ``kappa=None`` (default) is ``3 - J``
            (points at ``+-sqrt(3)`` standard deviations); ``beta = 2`` is optimal for Gaussian
            inputs. With J = 20, ``kappa = 0`` puts the points at ``+-sqrt(20) ~ 4.5`` standard
            deviations and overweights the fourth-order terms: on the humanoid its covariance is
            then worse than the linearization's (bench/convert.py). A negative central weight
            can make a covariance indefinite; such covariances are projected onto the PSD cone
            (negative eigenvalues set to zero).
        chunk_size: configurations per call of ``f``.
        return_points: also return ``(points [G, 2J+1, J], y [G, 2J+1, D], wm, wc)``.

    Returns:
        ``mu [G, D]``, ``Sigma [G, D, D]``, ``cross [G, J, D]`` (and the points if asked).
    """
    _check_gaussians(means, covars)
    _check_psd(covars)
    check_int(chunk_size, "chunk_size", low=1)
    G, J = means.shape
    if G == 0:
        raise ValueError("means must hold at least one Gaussian (G >= 1)")
    pts, wm, wc = sigma_points(means, covars, alpha, beta, kappa)
    with torch.no_grad():
        y = _map_chunked(f, pts.reshape(G * (2 * J + 1), J), chunk_size).reshape(G, 2 * J + 1, -1)
    mu, Sigma, cross = weighted_moments(pts, y, wm, wc, theta_mean=means)
    if float(wc[0]) < 0:
        Sigma = _psd_project(Sigma)
    if return_points:
        return mu, Sigma, cross, (pts, y, wm, wc)
    return mu, Sigma, cross


def propagate(f: Callable[[Tensor], Tensor], means: Tensor, covars: Tensor, method: str = "jacobian", *,
              n_samples: int = 1000, generator: Optional[torch.Generator] = None,
              chunk_size: int = DEFAULT_CHUNK, progress: bool = False, **kwargs):
    """Dispatch to one of the three propagators by name (``"jacobian"``, ``"monte_carlo"``,
    ``"unscented"``); returns ``(mu, Sigma, cross)``."""
    method = _check_method(method)
    if method == "jacobian":
        return propagate_linearized(f, means, covars, chunk_size=chunk_size, **kwargs)
    if method == "monte_carlo":
        return propagate_monte_carlo(f, means, covars, n_samples, generator, chunk_size=chunk_size,
                                     progress=progress, **kwargs)
    return propagate_unscented(f, means, covars, chunk_size=chunk_size, **kwargs)


def _check_method(method: str) -> str:
    return check_choice(method, "method", METHODS)
