"""The E-step and M-step of Baum-Welch for K Gaussian-mixture HMMs, batched over the symbols.

Pure functions on stacked parameters (``startprob [K, N]``, ``transmat [K, N, N]``,
``weights [K, N, M]``, ``means [K, N, M, D]``, ``covars [K, N, M, D, D]``) and sequences laid out
per symbol (``X [S, T, K, D]``, ``lengths [S, K]``, :func:`torchmimesis.em.pad_by_symbol`):

- :func:`own_component_log_prob` scores every sequence slot under its own symbol only.
- :func:`e_step` returns ADDITIVE sufficient statistics (a dict of tensors, keys
  :data:`STAT_KEYS`): statistics of two halves of a data set summed (:func:`sum_stats`) equal
  those of the whole. The moments are taken about a per-symbol shift (the mean of its component
  means), so the covariances stay accurate under any constant offset of the data.
- :func:`m_step` maps statistics to parameters (exact maximum likelihood, plus ``reg_covar`` on
  the covariance diagonal; every covariance positive definite).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .checks import check_number
from .gaussian import stacked_component_log_prob
from .inference import backward, forward
from .validate import check_update

__all__ = ["own_component_log_prob", "e_step", "sum_stats", "m_step", "STAT_KEYS"]

_TINY = 1e-300


def _own_log_prob(X: Tensor, means: Tensor, covars: Tensor):
    """:func:`own_component_log_prob` in the ``[K, F = S*T, C = N*M]`` layout.

    Returns ``(log_comp [K, F, C], phi [K, F, D(D+1)/2 + D + 1], centre [K, D])``: the features
    of ``X - centre_k`` are reused for the statistics.
    """
    S, T, K, D = X.shape
    C = means.shape[1] * means.shape[2]
    return stacked_component_log_prob(X.permute(2, 0, 1, 3).reshape(K, S * T, D),
                                      means.reshape(K, C, D), covars.reshape(K, C, D, D))


def own_component_log_prob(X: Tensor, means: Tensor, covars: Tensor) -> Tensor:
    """Component log-densities of every sequence slot under ITS OWN symbol only.

    Args:
        X: ``[S, T, K, D]`` (see :func:`pad_by_symbol`).
        means: ``[K, N, M, D]``.  covars: ``[K, N, M, D, D]``.

    Returns:
        ``[S, T, K, N, M]``: ``log N(X[s, t, k] | means[k, n, m], covars[k, n, m])``, one batched
        matmul of quadratic features per symbol (:func:`torchmimesis.gaussian.stacked_component_log_prob`).
    """
    S, T, K, D = X.shape
    N, M = means.shape[1:3]
    lc = _own_log_prob(X, means, covars)[0]
    return lc.view(K, S, T, N, M).permute(1, 2, 0, 3, 4)


STAT_KEYS = ("start", "trans", "post", "sum_x", "sum_xx", "loglik", "n_seq", "n_frames", "shift")


def _band_offsets(transmat: Tensor) -> list[int] | None:
    """Forward offsets ``j - i`` that carry probability when all are >= 0 and few (a
    left-to-right band), else None (dense)."""
    N = transmat.shape[-1]
    i = torch.arange(N, device=transmat.device)
    d = (i[None, :] - i[:, None]).expand_as(transmat)
    nz = transmat > 0
    if bool((d[nz] < 0).any()):
        return None
    offs = sorted(set(torch.unique(d[nz]).tolist()))
    return offs if len(offs) <= max(1, N // 4) else None


def _expected_transitions(log_alpha: Tensor, lbb: Tensor, log_A: Tensor, loglik: Tensor,
                          valid_next: Tensor) -> Tensor:
    """``sum_{s,t} xi_t(i, j)`` ``[K, N, N]`` in log space (exact at any dynamic range).

    ``log xi_t(i,j) = log alpha_t(i) + log A_ij + log b_{t+1}(j) + log beta_{t+1}(j) - log P``;
    ``lbb = log b + log beta`` ``[S, T, K, N]``; ``valid_next [S, T-1, K]`` marks t+1 inside
    the sequence. Left-to-right bands only touch their few diagonals.
    """
    S, T, K, N = log_alpha.shape
    ninf = torch.tensor(-math.inf, dtype=log_alpha.dtype, device=log_alpha.device)
    la = torch.where(valid_next[..., None], log_alpha[:, :-1] - loglik[:, None, :, None], ninf)
    lb1 = lbb[:, 1:]
    offs = _band_offsets(torch.exp(log_A))
    if offs is None:                       # dense: chunks of frames bound the [.., N, N] memory
        la_f, lb_f = la.flatten(0, 1), lb1.flatten(0, 1)                   # [F, K, N]
        step = max(1, (1 << 23) // (K * N * N))
        parts = [torch.logsumexp(la_f[i:i + step, :, :, None] + lb_f[i:i + step, :, None, :], 0)
                 for i in range(0, la_f.shape[0], step)]
        return torch.exp(torch.logsumexp(torch.stack(parts), 0) + log_A)
    out = torch.zeros(K, N, N, dtype=log_alpha.dtype, device=log_alpha.device)
    i = torch.arange(N, device=log_alpha.device)
    for o in offs:
        n = N - o
        lx = torch.logsumexp((la[..., :n] + lb1[..., o:]).flatten(0, 1), dim=0)   # [K, n]
        out[:, i[:n], i[:n] + o] = torch.exp(lx + log_A[:, i[:n], i[:n] + o])
    return out


def e_step(X: Tensor, lengths: Tensor, startprob: Tensor, transmat: Tensor, weights: Tensor,
           means: Tensor, covars: Tensor) -> dict[str, Tensor]:
    """One batched E-step for K symbols.

    Args:
        X: ``[S, T, K, D]`` padded per symbol, ``lengths [S, K]`` (0 = empty slot).
        startprob ``[K, N]``, transmat ``[K, N, N]``, weights ``[K, N, M]``,
        means ``[K, N, M, D]``, covars ``[K, N, M, D, D]``.

    Returns:
        Additive statistics: ``start [K, N]`` (sum of gamma at t = 0), ``trans [K, N, N]``
        (expected transition counts), ``post [K, N, M]`` (sum of component responsibilities r),
        ``sum_x [K, N, M, D]`` (sum r (x - shift)), ``sum_xx [K, N, M, D, D]``
        (sum r (x - shift)(x - shift)^T), ``loglik [K]`` (total log-likelihood per symbol),
        ``n_seq [K]``, ``n_frames [K]``, and ``shift [K, D]``, the mean of each symbol's
        component means. The moments are taken about ``shift``, a function of the parameters
        only (the same for every minibatch, so the sums stay additive), which keeps the
        covariance ``sum_xx / n - (sum_x / n)(sum_x / n)^T`` accurate under any constant offset
        of the data; uncentred moments would lose every digit once the offset's square dwarfs
        the variance.
    """
    S, T, K, D = X.shape
    N, M = weights.shape[1], weights.shape[2]
    C = N * M
    t_idx = torch.arange(T, device=X.device)
    valid = t_idx[None, :, None] < lengths[:, None, :]                     # [S, T, K]
    log_comp, phi, centre = _own_log_prob(X, means, covars)               # [K, F, C]
    log_wc = log_comp.add_(torch.log(weights).reshape(K, 1, C)).view(K, S * T, N, M)
    # log-sum-exp over the M components by hand: the shifted exponentials are reused for r
    mx = log_wc.amax(-1, keepdim=True)
    mx = torch.where(torch.isfinite(mx), mx, torch.zeros_like(mx))
    e = log_wc.sub_(mx).exp_()                                             # [K, F, N, M]
    esum = e.sum(-1)                                                       # [K, F, N]
    log_bk = torch.log(esum) + mx[..., 0]                                  # [K, F, N]
    log_b = log_bk.view(K, S, T, N).permute(1, 2, 0, 3)                    # [S, T, K, N]
    log_b = torch.where(valid[..., None], log_b, torch.zeros((), dtype=X.dtype, device=X.device))
    # log b = 0 on padding keeps alpha's total mass (rows of A sum to 1) and beta = 1 there, so
    # no per-slot lengths are needed by forward/backward; padded transitions are dropped below.
    log_pi = torch.log(startprob)
    log_A = torch.log(transmat)
    log_alpha, loglik = forward(log_b, log_pi, log_A, None)               # [S, T, K, N], [S, K]
    log_beta = backward(log_b, log_A, None)
    has = lengths > 0                                                      # [S, K]
    loglik = torch.where(has, loglik, torch.zeros_like(loglik))
    log_gamma = log_alpha + log_beta - loglik[:, None, :, None]
    zero = torch.zeros((), dtype=X.dtype, device=X.device)
    gamma = torch.where(valid[..., None], torch.exp(log_gamma), zero)     # [S, T, K, N]
    if T > 1:
        trans = _expected_transitions(log_alpha, log_b + log_beta, log_A, loglik, valid[:, 1:])
    else:
        trans = torch.zeros_like(transmat)
    # component responsibilities r = gamma * softmax over components, layout [K, F, C]
    gk = gamma.permute(2, 0, 1, 3).reshape(K, S * T, N)
    Rk = e.mul_((gk / esum.clamp_min(torch.finfo(X.dtype).tiny))[..., None]).reshape(K, S * T, C)
    post = Rk.sum(1)                                                       # [K, C]
    # moments of the centred frames: phi = [x_i x_j (i <= j), x_i, 1], one bmm for both
    nq = D * (D + 1) // 2
    mom = torch.bmm(Rk.transpose(1, 2), phi)                               # [K, C, nq + D + 1]
    tri, sxc = mom[..., :nq], mom[..., nq:nq + D]
    iu, ju = torch.triu_indices(D, D, device=X.device)
    sxxc = torch.zeros(K, C, D, D, dtype=X.dtype, device=X.device)
    sxxc[..., iu, ju] = tri
    sxxc[..., ju, iu] = tri
    return {
        "start": gamma[:, 0].sum(0),
        "trans": trans,
        "post": post.view(K, N, M),
        "sum_x": sxc.reshape(K, N, M, D),
        "sum_xx": sxxc.view(K, N, M, D, D),
        "loglik": loglik.sum(0),
        "n_seq": has.sum(0).to(X.dtype),
        "n_frames": lengths.sum(0).to(X.dtype),
        "shift": centre,
    }


def sum_stats(*stats: dict[str, Tensor]) -> dict[str, Tensor]:
    """Add statistics dicts (minibatches; ``torch.distributed.all_reduce`` does the same per key,
    except ``shift``, which every part computed from the same parameters shares).

    Raises:
        ValueError: no statistics, or parts whose ``shift`` differs (computed from different
            parameters).
    """
    if not stats:
        raise ValueError("sum_stats needs at least one statistics dict")
    out = {k: v.clone() for k, v in stats[0].items()}
    for i, s in enumerate(stats[1:], 1):
        for k in out:
            if k == "shift":
                if not torch.equal(out[k], s[k]):
                    raise ValueError(f"stats[{i}] has another shift than stats[0]: statistics "
                                     f"can only be added when computed from the same parameters")
                continue
            out[k] = out[k] + s[k]
    return out


def _project_psd(cov: Tensor, reg_covar: float) -> Tensor:
    """``cov + reg_covar I`` with a positive definite guarantee.

    In exact arithmetic ``cov`` (a weighted sample covariance) is positive semi-definite; the
    rare matrix that rounding leaves with an eigenvalue below ``-reg_covar / 2`` has its negative
    eigenvalues set to 0 first, so every result has eigenvalues >= ``reg_covar / 2`` (>=
    ``reg_covar`` for a projected one). Matrices that need no projection are returned bit for bit.
    """
    D = cov.shape[-1]
    eye = torch.eye(D, dtype=cov.dtype, device=cov.device)
    out = cov + reg_covar * eye
    _, info = torch.linalg.cholesky_ex(cov + (0.5 * reg_covar) * eye)
    bad = info != 0
    if bool(bad.any()):
        c = cov[bad]
        ev, V = torch.linalg.eigh(c)
        fixed = (V * ev.clamp_min(0.0)[..., None, :]) @ V.transpose(-1, -2)
        out[bad] = 0.5 * (fixed + fixed.transpose(-1, -2)) + reg_covar * eye
    return out


def m_step(stats: dict[str, Tensor], startprob: Tensor, transmat: Tensor, weights: Tensor,
           means: Tensor, covars: Tensor, reg_covar: float = 1e-3,
           update: str = "stmcw") -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Maximum-likelihood parameters from additive statistics (pure; inputs are not modified).

    The current parameters are only used where the statistics carry no information (a state
    never visited, a component with zero responsibility): those keep their previous values, so
    degenerate data never produces NaN. ``reg_covar`` is added to every covariance diagonal
    and every new covariance is positive definite (see :func:`_project_psd`; with
    ``reg_covar = 0``, the exact ML step, semi-definite). ``update`` picks what is
    re-estimated, like hmmlearn's ``params`` (s, t, w, m, c); covariances re-estimated with
    the means held fixed are taken about those fixed means (the ML covariance given them).

    Args:
        stats: from :func:`e_step` (or :func:`sum_stats`).
        startprob ``[K, N]``, transmat ``[K, N, N]``, weights ``[K, N, M]``,
        means ``[K, N, M, D]``, covars ``[K, N, M, D, D]``: the current parameters.
        reg_covar: >= 0.  update: letters from ``"stmcw"``.

    Returns:
        ``(startprob, transmat, weights, means, covars)``.

    Raises:
        ValueError / TypeError: ``reg_covar`` negative, NaN or inf; ``update`` not letters of
            ``"stmcw"``.
    """
    reg_covar = check_number(reg_covar, "reg_covar", low=0.0)
    check_update(update)
    dt = means.dtype
    if "s" in update:
        tot = stats["start"].sum(-1, keepdim=True)
        startprob = torch.where(tot > _TINY, stats["start"] / tot.clamp_min(_TINY), startprob)
    if "t" in update:
        row = stats["trans"].sum(-1, keepdim=True)
        transmat = torch.where(row > _TINY, stats["trans"] / row.clamp_min(_TINY), transmat)
    post = stats["post"]                                                  # [K, N, M]
    if "w" in update:
        tot = post.sum(-1, keepdim=True)
        weights = torch.where(tot > _TINY, post / tot.clamp_min(_TINY), weights)
    ok = (post > 1e-10 * post.sum((-1, -2), keepdim=True).clamp_min(_TINY)) & (post > _TINY)
    n = post.clamp_min(_TINY)[..., None]
    shift = stats["shift"].to(dt)[:, None, None, :]                        # [K, 1, 1, D]
    d = stats["sum_x"] / n                                                 # new mean - shift
    if "c" in update:
        if "m" not in update:          # about the fixed means: ML given them
            d_fix = d - (means - shift)
            extra = d_fix[..., :, None] * d_fix[..., None, :]
        else:
            extra = 0.0
        cov = stats["sum_xx"] / n[..., None] - d[..., :, None] * d[..., None, :] + extra
        cov = _project_psd(0.5 * (cov + cov.transpose(-1, -2)), reg_covar)
        covars = torch.where(ok[..., None, None], cov, covars)
    if "m" in update:
        means = torch.where(ok[..., None], shift + d, means)
    return startprob, transmat, weights, means, covars
