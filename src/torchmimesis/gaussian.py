"""Masked full-covariance Gaussian(-mixture) log-densities: the HMM output distributions.

Shapes: ``x [B, T, D]`` frames, ``mask [B, T, D]`` bool (True = observed), components stacked
as ``[K, N, M]`` (K symbols, N states, M mixtures): ``means [K, N, M, D]``,
``covars [K, N, M, D, D]``, ``weights [K, N, M]``.

Missing data (``missing=``):
    ``"marginal"`` (default): exact marginalization. A frame with observed set ``O`` is scored
        with the Gaussian ``N(x_O; mu_O, Sigma_OO)`` (the observed sub-block of the covariance,
        normalized in ``|O|`` dimensions).
    ``"paper"``: the paper's rule: the residual of a missing dimension is set to zero,
        ``r = mask * (x - mu)``, and scored with the FULL covariance and the full
        ``D``-dimensional normalizer: ``-0.5 (r^T Sigma^{-1} r + log|Sigma| + D log 2 pi)``.
    A frame with EVERY dimension masked contributes log-probability exactly 0 (for every
    component and for the mixture) in both modes; masked values may hold anything, NaN included.

Two evaluations of the same densities, both on the factors below:

* :func:`gmm_component_log_prob` / :func:`gmm_log_prob` (and the E-step of training, through
  :func:`stacked_component_log_prob`) for large batches: the log-density is a quadratic form,
  so with the features ``phi(x) = [x_i x_j (i <= j), x_i, 1]`` of the centred frame,
  ``log N(x; mu_c, Sigma_c) = phi(x) @ W[:, c]`` for a precomputed ``W [D(D+1)/2 + D + 1, C]``:
  ONE well-shaped matmul per distinct mask ( ``[B*T, 561] x [561, 540]`` at D = 32 ), near the
  matmul peak. Frames are grouped by their distinct mask (one ``torch.unique`` over bit-packed
  rows); each group costs one batched factorization for all components, in float64 (the Schur
  complement ``(Sigma_OO)^-1 = P_OO - P_OH P_HH^-1 P_HO`` of the full precision when fewer
  dimensions are hidden than observed, else a Cholesky of the observed block). Frames and means
  are centred on the mean of the component means and ``W`` is built in float64, so float32
  keeps ~1e-5 relative accuracy on realistic data; ``method="whitened"`` evaluates the residual
  form ``|L^{-1}(x - mu)|^2`` instead (slower, the most accurate at extreme scales).
* :class:`torchmimesis.gaussian_scorer.GaussianScorer` (the module that holds the factors) for
  fixed Gaussians scored many times on short sequences (one view of the converted symbols): the
  precision and ``log det`` are factorized once, each distinct mask costs one small Cholesky of
  its hidden block (cached, LRU), and circular (angle) dimensions are scored with wrapped
  residuals.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
from torch import Tensor

from .checks import check_float_tensor, check_int, check_number
from .chunking import SCORING_BLOCK_FRAMES, SCORING_BLOCK_FRAMES_ACCELERATOR

__all__ = [
    "cholesky_safe",
    "condition_gaussian",
    "gmm_component_log_prob",
    "gmm_log_prob",
    "group_masks",
    "stacked_component_log_prob",
    "wrap_angle",
]

_LOG2PI = math.log(2.0 * math.pi)


# ----------------------------------------------------------------------------- checks
def _check_float(name: str, t, ndim: Optional[int] = None) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
    if ndim is not None and t.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(t.shape)}")


def _check_same(name: str, t: Tensor, ref: Tensor, ref_name: str) -> None:
    if t.dtype != ref.dtype:
        raise TypeError(f"{name} has dtype {t.dtype} but {ref_name} has {ref.dtype}")
    if t.device != ref.device:
        raise ValueError(f"{name} is on {t.device} but {ref_name} is on {ref.device}")


def _check_mask(mask, x: Tensor, name: str = "mask") -> Optional[Tensor]:
    if mask is None:
        return None
    if not isinstance(mask, Tensor):
        raise TypeError(f"{name} must be a bool torch.Tensor or None, got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor (True = observed), got dtype {mask.dtype}")
    if tuple(mask.shape) != tuple(x.shape):
        raise ValueError(f"{name} must have the shape of x {tuple(x.shape)}, got {tuple(mask.shape)}")
    if mask.device != x.device:
        raise ValueError(f"{name} is on {mask.device} but x is on {x.device}")
    return mask


def _check_gmm(x, means, covars, mask, missing):
    _check_float("x", x, 3)
    _check_float("means", means, 4)
    _check_float("covars", covars, 5)
    D = x.shape[-1]
    if means.shape[-1] != D:
        raise ValueError(f"x has D = {D} dimensions but means has D = {means.shape[-1]} "
                         f"(means must be [K, N, M, {D}])")
    if tuple(covars.shape) != tuple(means.shape) + (D,):
        raise ValueError(f"covars must have shape [K, N, M, D, D] = {list(means.shape) + [D]}, "
                         f"got {list(covars.shape)}")
    _check_same("means", means, x, "x")
    _check_same("covars", covars, x, "x")
    if missing not in ("marginal", "paper"):
        raise ValueError(f"missing must be 'marginal' or 'paper', got {missing!r}")
    mask = _check_mask(mask, x)
    if torch.isnan(means).any() or torch.isinf(means).any():
        raise ValueError("means contains NaN or inf")
    if torch.isnan(covars).any() or torch.isinf(covars).any():
        raise ValueError("covars contains NaN or inf")
    bad = ~torch.isfinite(x)
    if bad.any():
        if mask is None or (bad & mask).any():
            raise ValueError("x contains NaN or inf where the mask says observed "
                             "(mask those entries, mask=False)")
    return mask


# ----------------------------------------------------------------------------- helpers
def cholesky_safe(covars: Tensor, floor: float = 0.0, *, max_tries: int = 8) -> Tensor:
    """Cholesky factor of a batch of covariances, adding jitter to the near-singular ones.

    The matrices are symmetrized and ``floor * I`` is added to all of them first (a variance
    floor; 0 by default). A matrix whose factorization still fails gets ``jitter * I`` added,
    with ``jitter`` starting at ``1e-10`` (float64) / ``1e-6`` (float32) times its mean diagonal
    (at least ``floor``) and growing 10x per try.

    Args:
        covars: ``[..., D, D]`` symmetric covariances.
        floor: added to every diagonal (variance floor), in the data's squared units.
        max_tries: jitter attempts before giving up.

    Returns:
        ``L [..., D, D]`` lower-triangular, ``L L^T = covars + floor I (+ jitter I where needed)``.

    Raises:
        TypeError: ``covars`` is not a float32 or float64 tensor; ``floor`` not a number,
            ``max_tries`` not an integer.
        ValueError: ``covars`` is not square, holds NaN/inf, or a matrix stays non-positive-definite
            after ``max_tries`` jitter steps (the message gives the first failing index).
    """
    check_float_tensor(covars, "covars")
    floor = check_number(floor, "floor", low=0.0)
    max_tries = check_int(max_tries, "max_tries", low=0)
    if covars.dim() < 2 or covars.shape[-1] != covars.shape[-2]:
        raise ValueError(f"covars must be [..., D, D], got shape {tuple(covars.shape)}")
    if not torch.isfinite(covars).all():
        raise ValueError("covars contains NaN or inf")
    D = covars.shape[-1]
    if D == 0:
        return covars.clone()
    eye = torch.eye(D, dtype=covars.dtype, device=covars.device)
    S = 0.5 * (covars + covars.transpose(-1, -2))
    if floor:
        S = S + floor * eye
    L, info = torch.linalg.cholesky_ex(S)
    if not bool((info != 0).any()):
        return L
    rel = 1e-10 if covars.dtype == torch.float64 else 1e-6
    scale = S.diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp_min(torch.finfo(S.dtype).tiny)
    jitter = torch.maximum(rel * scale, torch.full_like(scale, float(floor)))
    failed = info != 0
    extra = torch.zeros_like(scale)
    for _ in range(max_tries):
        extra = torch.where(failed, jitter, extra)
        L2, info = torch.linalg.cholesky_ex(S + extra[..., None, None] * eye)
        L = torch.where(failed[..., None, None], L2, L)
        failed = failed & (info != 0)
        if not bool(failed.any()):
            return L
        jitter = jitter * 10.0
    idx = [int(i) for i in failed.nonzero()[0]] if failed.dim() else []
    raise ValueError(f"covars is not positive definite (first failing index {idx}) even after "
                     f"adding {float(jitter.max() / 10):.3g} * I; raise the covariance floor")


def group_masks(mask_rows: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Group rows by their distinct mask.

    Args:
        mask_rows: ``[R, D]`` bool.

    Returns:
        (unique ``[G, D]`` bool, order ``[R]`` long (row indices sorted by group),
        counts ``[G]`` long): rows ``order[start_g : start_g + counts[g]]`` share ``unique[g]``.
    """
    R, D = mask_rows.shape
    if D <= 62:
        weights = (2 ** torch.arange(D, device=mask_rows.device, dtype=torch.long))
        key = (mask_rows.long() * weights).sum(-1)
        ukey, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
        bits = (ukey[:, None] // weights[None, :]) % 2
        unique = bits.bool()
    else:
        unique, inverse, counts = torch.unique(mask_rows, dim=0, return_inverse=True, return_counts=True)
    order = torch.argsort(inverse, stable=True)
    return unique, order, counts


def _n_features(d: int) -> int:
    return d * (d + 1) // 2 + d + 1


def _features(xc: Tensor) -> Tensor:
    """``phi(x) = [x_i x_j (i <= j, row-major upper triangle), x_i, 1]``: ``xc [..., R, d]`` ->
    ``[..., R, d(d+1)/2 + d + 1]``."""
    *lead, R, d = xc.shape
    if xc.requires_grad:  # out= has no autograd: the same layout by concatenation
        ones = torch.ones(*lead, R, 1, dtype=xc.dtype, device=xc.device)
        return torch.cat([xc[..., i:i + 1] * xc[..., i:] for i in range(d)] + [xc, ones], dim=-1)
    return _features_t(xc.transpose(-1, -2).contiguous())


def _features_t(xt: Tensor) -> Tensor:
    """:func:`_features` of frames given feature-major, ``xt [..., d, R]`` (rows of ``R``
    contiguous values) -> ``[..., R, d(d+1)/2 + d + 1]`` (no autograd)."""
    # built feature-major (each product block is one contiguous write) and returned as a
    # transposed view: the matmul takes it as is, and runs faster on it than on the row-major copy
    *lead, d, R = xt.shape
    F_ = torch.empty(*lead, _n_features(d), R, dtype=xt.dtype, device=xt.device)
    off = 0
    for i in range(d):
        torch.mul(xt[..., i:i + 1, :], xt[..., i:, :], out=F_[..., off:off + d - i, :])
        off += d - i
    F_[..., off:off + d, :] = xt
    F_[..., -1, :] = 1.0
    return F_.transpose(-1, -2)


def _quad_weights(mu: Tensor, P: Tensor, const: Tensor) -> Tensor:
    """``W [..., F, C]`` with ``phi(x) @ W = -0.5 ((x - mu)^T P (x - mu) + const)``.

    Args: mu ``[..., C, d]``, P ``[..., C, d, d]`` (symmetric), const ``[..., C]``.
    """
    d = mu.shape[-1]
    iu = torch.triu_indices(d, d, device=mu.device)
    Pu = P[..., iu[0], iu[1]]  # [..., C, d(d+1)/2], row-major like _features
    off = (iu[0] != iu[1]).to(P.dtype)
    w_quad = -0.5 * Pu * (1.0 + off)  # x_i x_j appears twice off the diagonal
    Pmu = torch.einsum("...ij,...j->...i", P, mu)
    w_c = -0.5 * ((mu * Pmu).sum(-1) + const)
    return torch.cat([w_quad, Pmu, w_c[..., None]], dim=-1).transpose(-1, -2)  # [..., F, C]


def _chol_inverse(S: Tensor, floor: float) -> Tuple[Tensor, Tensor, Tensor]:
    """(L, P = S^{-1}, logdet) for ``S [..., d, d]``."""
    L = cholesky_safe(S, floor)
    P = torch.cholesky_inverse(L)
    P = 0.5 * (P + P.transpose(-1, -2))
    logdet = 2.0 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)
    return L, P, logdet


def _param_dtype(dtype):
    """Factorizations run in float64 below float64 (parameter work, not per frame)."""
    return torch.float64 if dtype in (torch.float32, torch.float16, torch.bfloat16) else dtype


def stacked_component_log_prob(X: Tensor, means: Tensor, covars: Tensor
                               ) -> Tuple[Tensor, Tensor, Tensor]:
    """Full-covariance component log-densities of G frame sets, each under its own components.

    The kernel of :func:`gmm_component_log_prob` (centred quadratic features, ``W`` built in
    float64) batched over a leading axis: one ``bmm`` ``[G, R, F] x [G, F, C]``. Training uses it
    with G = K symbols, every sequence slot scored under its own symbol only.

    Args:
        X: ``[G, R, D]`` frames (complete, finite).
        means: ``[G, C, D]``.
        covars: ``[G, C, D, D]`` (near-singular ones get jitter, see :func:`cholesky_safe`).

    Returns:
        ``(log_prob [G, R, C], phi [G, R, D(D+1)/2 + D + 1], centre [G, D])``: ``phi`` are the
        features ``[x_i x_j (i <= j), x_i, 1]`` of ``X - centre`` (reused for the sufficient
        statistics of EM), ``centre`` the mean of each group's component means.
    """
    _check_float("X", X, 3)
    _check_float("means", means, 3)
    _check_float("covars", covars, 4)
    G, R, D = X.shape
    if means.shape[0] != G or means.shape[-1] != D:
        raise ValueError(f"means must have shape [G, C, D] = [{G}, C, {D}], got {tuple(means.shape)}")
    if tuple(covars.shape) != tuple(means.shape) + (D,):
        raise ValueError(f"covars must have shape [G, C, D, D] = {list(means.shape) + [D]}, "
                         f"got {list(covars.shape)}")
    dtype = X.dtype
    pd = _param_dtype(dtype)
    mu = means.to(pd)
    _, P, logdet = _chol_inverse(covars.to(pd), 0.0)
    centre = mu.mean(-2)                                                   # [G, D]
    W = _quad_weights(mu - centre[:, None], P, logdet + D * _LOG2PI).to(dtype)  # [G, F, C]
    phi = _features(X - centre[:, None].to(dtype))                         # [G, R, F]
    return torch.bmm(phi, W), phi, centre.to(dtype)


def _lse_slabs(Z: Tensor, out: Optional[Tensor] = None) -> Tensor:
    """logsumexp over the middle axis of ``Z [r, M, KN]`` (M contiguous slabs) -> ``[r, KN]``.

    With ``out [r, KN]`` (no autograd) it works in place on ``Z`` (a scratch block of the feature
    matmul) and writes into ``out``: the caller guarantees that every slab has a finite
    entry in exact arithmetic (a state with a non-zero weight); a block that overflowed to -inf
    then comes out NaN, which the overflow check names.
    """
    M = Z.shape[1]
    # the max term contributes 1; flooring the other exponents at -cut changes nothing in the
    # float result and keeps exp off the CPU's denormal/underflow path (~40x slower)
    cut = 700.0 if Z.dtype == torch.float64 else 80.0
    if out is not None:
        if M == 1:
            return out.copy_(Z[:, 0])
        m = Z.amax(1)                                                      # [r, KN]
        e = Z.sub_(m[:, None]).clamp_(min=-cut).exp_()
        torch.add(e[:, 0], e[:, 1], out=out)  # slab by slab: a reduction into out would fill it
        for j in range(2, M):
            out.add_(e[:, j])
        return out.log_().add_(m)
    if M == 1:
        return Z[:, 0]
    m_raw = Z.detach().amax(1)                                             # [r, KN]
    m = m_raw.clamp(min=torch.finfo(Z.dtype).min)  # finite shift for all -inf rows
    if Z.requires_grad:
        e = torch.exp((Z - m[:, None]).clamp(min=-cut))
    else:
        e = Z.sub_(m[:, None]).clamp_(min=-cut).exp_()
    return (torch.log(e.sum(1)) + m).masked_fill_(m_raw == -math.inf, -math.inf)


def _evaluate(x: Tensor, means: Tensor, covars: Tensor, mask: Optional[Tensor], missing: str,
              method: str, floor: float, chunk_rows: Optional[int], log_w: Optional[Tensor]) -> Tensor:
    """Rows ``[R, K*N*M]`` of component log-densities, or ``[R, K*N]`` mixtures when ``log_w``."""
    B, T, D = x.shape
    K, N, M = means.shape[:3]
    C, KN = K * N * M, K * N
    floor = check_number(floor, "floor", low=0.0)
    if chunk_rows is None:
        chunk_rows = SCORING_BLOCK_FRAMES.get(x.device.type, SCORING_BLOCK_FRAMES_ACCELERATOR)
    chunk_rows = check_int(chunk_rows, "chunk_rows", low=1)
    dtype, device = x.dtype, x.device
    pdtype = _param_dtype(dtype)
    mu = means.reshape(C, D).to(pdtype)
    cov = covars.reshape(C, D, D).to(pdtype)
    lw = None if log_w is None else log_w.reshape(C).to(pdtype)
    live = lw is not None and bool((lw.view(KN, M) > -math.inf).any(-1).all())
    center = mu.mean(0)  # [D]: centring keeps the float32 quadratic form accurate
    mu_c = mu - center
    R = B * T
    xr = x.reshape(R, D)
    if mask is not None:
        xr = torch.where(mask.reshape(R, D), xr, torch.zeros((), dtype=dtype, device=device))
    xc = xr - center.to(dtype)
    n_out = C if log_w is None else KN
    full = []  # cached (L, P, logdet) of the full covariances

    def _full():
        if not full:
            full.append(_chol_inverse(cov, floor))
        return full[0]

    def _params(obs: Optional[Tensor], obs_mask: Optional[Tensor] = None):
        """(m_o [C, d], P [C, d, d], L [C, d, d] or None, const [C]) for an observed index set."""
        if obs is None:
            L, P, logdet = _full()
            return mu_c, P, L, logdet + D * _LOG2PI
        d = obs.numel()
        if missing == "paper":
            _, P_full, logdet = _full()
            P = P_full[:, obs][:, :, obs]
            L = cholesky_safe(torch.linalg.inv(P)) if method == "whitened" else None
            return mu_c[:, obs], P, L, logdet + D * _LOG2PI  # r_O^T P_OO r_O, full normalizer
        hid = (~obs_mask).nonzero().squeeze(-1)
        if method == "quadratic" and hid.numel() <= d:
            # Schur complement of the full precision: (Sigma_OO)^-1 = P_OO - P_OH P_HH^-1 P_HO and
            # log|Sigma_OO| = log|Sigma| + log|P_HH|; only the small hidden block is factorized
            _, P_full, logdet = _full()
            P_OO = P_full[:, obs][:, :, obs]
            P_HO = P_full[:, hid][:, :, obs]
            L_H = cholesky_safe(P_full[:, hid][:, :, hid])
            X = torch.cholesky_solve(P_HO, L_H)  # P_HH^-1 P_HO
            P = P_OO - P_HO.transpose(-1, -2) @ X
            P = 0.5 * (P + P.transpose(-1, -2))
            logdet_o = logdet + 2.0 * torch.log(L_H.diagonal(dim1=-2, dim2=-1)).sum(-1)
            return mu_c[:, obs], P, None, logdet_o + d * _LOG2PI
        L, P, logdet = _chol_inverse(cov[:, obs][:, :, obs], floor)
        return mu_c[:, obs], P, L, logdet + d * _LOG2PI

    def _score(rows_x: Tensor, obs: Optional[Tensor], obs_mask: Optional[Tensor] = None) -> Tensor:
        """``[r, d]`` centred observed sub-vectors -> ``[r, n_out]``."""
        m_o, P, L, const = _params(obs, obs_mask)
        r = rows_x.shape[0]
        out = torch.empty(r, n_out, dtype=dtype, device=device)
        if method == "whitened":
            Lc, mc, cc = L.to(dtype), m_o.to(dtype), const.to(dtype)
            step = max(1, chunk_rows // 16)
            for s in range(0, r, step):
                diff = rows_x[s:s + step, None, :] - mc[None]  # [r, C, d]
                z = torch.linalg.solve_triangular(Lc[None], diff.unsqueeze(-1), upper=False).squeeze(-1)
                comp = -0.5 * (z.square().sum(-1) + cc)
                if lw is not None:
                    comp = torch.logsumexp((comp + lw.to(dtype)).view(-1, KN, M), -1)
                out[s:s + step] = comp
            return out
        W = _quad_weights(m_o, P, const)  # [F, C] in (K, N, M) column order
        if lw is not None:
            W = W.clone()
            W[-1] += lw  # fold log weights into the constant feature
            W = W.view(-1, KN, M).transpose(1, 2).reshape(-1, C)  # (M, K*N) column order
        W = W.to(dtype)
        for s in range(0, r, chunk_rows):
            Z = _features(rows_x[s:s + chunk_rows]) @ W
            if lw is None:
                out[s:s + chunk_rows] = Z
            elif live and not Z.requires_grad:  # a component of non-zero weight in every state
                _lse_slabs(Z.view(-1, M, KN), out[s:s + chunk_rows])
            else:
                out[s:s + chunk_rows] = _lse_slabs(Z.view(-1, M, KN))
        return out

    if mask is None or bool(mask.all()):
        return _score(xc, None)
    unique, order, counts = group_masks(mask.reshape(R, D))
    xs = xc[order]  # rows sorted by group: each group is one contiguous block
    outs = []
    start = 0
    for g, n in enumerate(counts.tolist()):
        rows = xs[start:start + n]
        start += n
        obs = unique[g].nonzero().squeeze(-1)
        d = obs.numel()
        if d == 0:  # every dimension masked: log-probability 0 by definition
            outs.append(torch.zeros(n, n_out, dtype=dtype, device=device))
        elif d == D:
            outs.append(_score(rows, None))
        else:
            outs.append(_score(rows[:, obs], obs, unique[g]))
    out = torch.empty(R, n_out, dtype=dtype, device=device)
    out[order] = torch.cat(outs, 0)
    return out


# ----------------------------------------------------------------------------- public API
def gmm_component_log_prob(x: Tensor, means: Tensor, covars: Tensor, mask: Optional[Tensor] = None,
                           missing: str = "marginal", *, method: str = "quadratic",
                           floor: float = 0.0, chunk_rows: Optional[int] = None) -> Tensor:
    """Log-density of every frame under every Gaussian component.

    Args:
        x: ``[B, T, D]`` frames (masked entries may hold anything, NaN included).
        means: ``[K, N, M, D]`` component means.
        covars: ``[K, N, M, D, D]`` full covariances (symmetric positive definite; near-singular
            ones get jitter, see :func:`cholesky_safe`).
        mask: ``[B, T, D]`` bool, True = observed, or ``None`` (all observed).
        missing: ``"marginal"`` (exact, the observed sub-block) or ``"paper"`` (missing residual
            set to zero, full covariance); see the module docstring.
        method: ``"quadratic"`` (one feature matmul per mask group, fast) or ``"whitened"``
            (residual form ``|L^{-1}(x - mu)|^2``, slower, most accurate).
        floor: variance floor added to every covariance diagonal before factorizing.
        chunk_rows: frames per matmul block; default 1024 on CPU (keeps each block in cache:
            measured fastest here), 65536 on CUDA.

    Returns:
        ``[B, T, K, N, M]`` log N(x_t; mu, Sigma) (0 for a frame with every dimension masked).

    Raises:
        ValueError: wrong D, shape mismatch, non-bool mask, NaN where observed, bad ``missing``.
    """
    mask = _check_gmm(x, means, covars, mask, missing)
    if method not in ("quadratic", "whitened"):
        raise ValueError(f"method must be 'quadratic' or 'whitened', got {method!r}")
    out = _evaluate(x, means, covars, mask, missing, method, floor, chunk_rows, None)
    return out.reshape(*x.shape[:2], *means.shape[:3])


def gmm_log_prob(x: Tensor, weights: Tensor, means: Tensor, covars: Tensor,
                 mask: Optional[Tensor] = None, missing: str = "marginal", *,
                 method: str = "quadratic", floor: float = 0.0, chunk_rows: Optional[int] = None) -> Tensor:
    """Log-density of every frame under every state's Gaussian mixture.

    The log weights are folded into the feature matmul and the mixture logsumexp runs on each
    block while it is in cache, so this costs about the same as the component densities.

    Args:
        x: ``[B, T, D]``.
        weights: ``[K, N, M]`` mixture weights (non-negative; each state's weights sum to 1).
        means: ``[K, N, M, D]``.
        covars: ``[K, N, M, D, D]``.
        mask: ``[B, T, D]`` bool (True = observed) or ``None``.
        missing: ``"marginal"`` or ``"paper"`` (see :func:`gmm_component_log_prob`).
        method, floor, chunk_rows: as in :func:`gmm_component_log_prob`.

    Returns:
        ``[B, T, K, N]`` ``log sum_m w_m N(x; mu_m, Sigma_m)``; exactly 0 on a frame with every
        dimension masked. This is the ``log_b`` that :mod:`torchmimesis.inference` takes.
    """
    _check_float("weights", weights, 3)
    _check_float("means", means, 4)
    if tuple(weights.shape) != tuple(means.shape[:3]):
        raise ValueError(f"weights must have shape [K, N, M] = {list(means.shape[:3])}, "
                         f"got {list(weights.shape)}")
    _check_float("x", x, 3)
    _check_same("weights", weights, x, "x")
    if torch.isnan(weights).any() or (weights < 0).any():
        raise ValueError("weights must be non-negative and not NaN")
    mask = _check_gmm(x, means, covars, mask, missing)
    if method not in ("quadratic", "whitened"):
        raise ValueError(f"method must be 'quadratic' or 'whitened', got {method!r}")
    out = _evaluate(x, means, covars, mask, missing, method, floor, chunk_rows, torch.log(weights))
    return out.reshape(*x.shape[:2], *means.shape[:2])


def condition_gaussian(mean_a: Tensor, mean_b: Tensor, cov_ab: Tensor, cov_bb: Tensor, x_b: Tensor,
                       mask_b: Optional[Tensor] = None, *, cov_aa: Optional[Tensor] = None,
                       floor: float = 0.0) -> Tuple[Tensor, Tensor]:
    """Condition a joint Gaussian over ``(a, b)`` on an observed (possibly partly masked) ``b``.

    ``cond_mean = mean_a + cov_ab cov_bb^{-1} (x_b - mean_b)``, using only the observed
    sub-block of ``b`` when ``mask_b`` is given (exact: missing dimensions are marginalized).

    Args:
        mean_a: ``[..., A]``.
        mean_b: ``[..., Bd]``.
        cov_ab: ``[..., A, Bd]`` (= Cov(a, b)).
        cov_bb: ``[..., Bd, Bd]``.
        x_b: ``[..., Bd]`` observation (masked entries may hold anything, NaN included).
        mask_b: ``[..., Bd]`` bool (True = observed) or ``None``; broadcast against the rest.
        cov_aa: ``[..., A, A]`` prior covariance of ``a``; optional.
        floor: added to the observed block's diagonal before factorizing (measurement noise).

    Returns:
        (cond_mean ``[..., A]``, cond_cov ``[..., A, A]``). ``cond_cov`` is the posterior covariance
        ``cov_aa - cov_ab cov_bb^{-1} cov_ba`` when ``cov_aa`` is given; without ``cov_aa`` it is the
        REDUCTION term ``cov_ab cov_bb^{-1} cov_ba`` (subtract it from your prior covariance).
        With every dimension of ``b`` masked the mean is ``mean_a`` and the reduction is 0.

    Raises:
        TypeError: an argument that is not a float32 or float64 tensor.
        ValueError: mismatched shapes, or NaN/inf in a mean or covariance (naming it) or in
            ``x_b`` where observed.
    """
    for name, t in (("mean_a", mean_a), ("mean_b", mean_b), ("cov_ab", cov_ab), ("cov_bb", cov_bb),
                    ("x_b", x_b)):
        check_float_tensor(t, name, finite=name != "x_b")
    Bd = mean_b.shape[-1]
    A = mean_a.shape[-1]
    if cov_bb.shape[-2:] != (Bd, Bd):
        raise ValueError(f"cov_bb must be [..., {Bd}, {Bd}], got {tuple(cov_bb.shape)}")
    if cov_ab.shape[-2:] != (A, Bd):
        raise ValueError(f"cov_ab must be [..., {A}, {Bd}], got {tuple(cov_ab.shape)}")
    if x_b.shape[-1] != Bd:
        raise ValueError(f"x_b must have {Bd} dims in its last axis, got {tuple(x_b.shape)}")
    if cov_aa is not None:
        check_float_tensor(cov_aa, "cov_aa", finite=True)
        if cov_aa.shape[-2:] != (A, A):
            raise ValueError(f"cov_aa must be [..., {A}, {A}], got {tuple(cov_aa.shape)}")
    floor = check_number(floor, "floor", low=0.0)
    dtype = mean_a.dtype
    eye = torch.eye(Bd, dtype=dtype, device=mean_a.device)
    if mask_b is not None:
        if not isinstance(mask_b, Tensor) or mask_b.dtype != torch.bool:
            raise ValueError("mask_b must be a bool tensor (True = observed)")
        if mask_b.shape[-1] != Bd:
            raise ValueError(f"mask_b must have {Bd} dims in its last axis, got {tuple(mask_b.shape)}")
        if (~torch.isfinite(x_b) & mask_b).any():
            raise ValueError("x_b contains NaN or inf where mask_b says observed")
        m = mask_b.to(dtype)
        # exact marginalization: decouple the missing dims (identity block, zero cross terms)
        r = torch.where(mask_b, x_b - mean_b, torch.zeros((), dtype=dtype, device=x_b.device))
        S = cov_bb * m[..., :, None] * m[..., None, :] + torch.diag_embed(1.0 - m)
        Cab = cov_ab * m[..., None, :]
    else:
        if not torch.isfinite(x_b).all():
            raise ValueError("x_b contains NaN or inf (pass mask_b to mark missing entries)")
        r = x_b - mean_b
        S = cov_bb
        Cab = cov_ab
    if floor:
        S = S + floor * (eye if mask_b is None else torch.diag_embed(mask_b.to(dtype)))
    L = cholesky_safe(S)
    shape = torch.broadcast_shapes(L.shape[:-2], Cab.shape[:-2], r.shape[:-1])
    L = L.expand(*shape, Bd, Bd)
    # K^T = S^{-1} Cab^T
    KT = torch.cholesky_solve(Cab.transpose(-1, -2).expand(*shape, Bd, A), L)  # [..., Bd, A]
    cond_mean = mean_a + (KT.transpose(-1, -2) @ r.expand(*shape, Bd).unsqueeze(-1)).squeeze(-1)
    red = Cab.expand(*shape, A, Bd) @ KT
    red = 0.5 * (red + red.transpose(-1, -2))
    if cov_aa is None:
        return cond_mean, red
    return cond_mean, cov_aa - red


# ----------------------------------------------------------------------------- fixed Gaussians
def wrap_angle(a: Tensor) -> Tensor:
    """Angles wrapped into ``[-pi, pi)`` (any shape)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi
