"""The factors that :class:`~torchmimesis.gaussian_scorer.GaussianScorer` computes once per set of
Gaussians and once per mask: the precision of every component, the packed weights of its quadratic
form and a mask's Schur-complement factors; and the two pieces of math a block of frames needs
beyond them: the 2 pi shifts of longitude residuals and the residual-first path below float64.

Shapes: ``S [G, D, D]`` covariances, ``P [G, D, D]`` precisions, ``mu [G, D]`` means; a mask ``m
[D]`` bool (True = observed).
"""
from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor

from .gaussian import _LOG2PI, cholesky_safe, wrap_angle

__all__: list = []  # the internals of GaussianScorer


def precision_factors(S: Tensor) -> tuple[Tensor, Tensor, Optional[Tensor]]:
    """``(P = S^-1 [G, D, D], log det S [G], decoupled dims [D] bool or None)`` of ``S [G, D, D]``.

    Where every entry is finite (one sum tells) and the dimensions whose rows and columns are zero
    off the diagonal in every component (a view's static marker images: their noise alone) leave
    an exactly symmetric, positive definite block of the others, only that block is factorized
    (their 1x1 blocks invert as they are; P is block diagonal the same way, exact zeros) and the
    decoupled dimensions are returned; otherwise the whole of :func:`cholesky_safe` (symmetrized,
    jitter where needed) and None."""
    G, D, _ = S.shape
    if G and D and bool(torch.isfinite(S.sum())):
        nz = (S != 0).any(0)  # [D, D]: nonzero in some component
        nz = nz | nz.T
        nz.fill_diagonal_(False)
        dec = ~nz.any(-1)
        c = (~dec).nonzero().squeeze(-1)
        lo = int(c[0]) if c.numel() else 0
        run = bool((c == torch.arange(lo, lo + c.numel(), device=c.device)).all())
        cc = slice(lo, lo + c.numel()) if run else c
        S_cc = S[:, cc, cc] if run else S[:, c[:, None], c[None, :]]
        var = torch.diagonal(S, dim1=-2, dim2=-1)[:, dec]  # [G, Dd]
        if torch.equal(S_cc, S_cc.transpose(-1, -2)) and bool((var > 0).all()):
            L, info = torch.linalg.cholesky_ex(S_cc)
            if not bool((info != 0).any()):
                P_cc = torch.cholesky_inverse(L)
                # exactly symmetric as it comes on the CPU (its transpose is then row-major)
                P_cc = (P_cc.transpose(-1, -2) if torch.equal(P_cc, P_cc.transpose(-1, -2))
                        else 0.5 * (P_cc + P_cc.transpose(-1, -2)))
                if not bool(dec.any()):
                    P = P_cc.contiguous()
                else:
                    P = torch.zeros_like(S)
                    if run:
                        P[:, cc, cc] = P_cc
                    else:
                        P[:, c[:, None], c[None, :]] = P_cc
                    d = dec.nonzero().squeeze(-1)
                    P[:, d, d] = 1.0 / var
                logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1) + torch.log(var).sum(-1)
                return P, logdet, dec
    L = cholesky_safe(S)
    P = torch.cholesky_inverse(L)
    P = 0.5 * (P + P.transpose(-1, -2))
    return P, 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1), None


def quadratic_pairs(P: Tensor, dec: Optional[Tensor] = None) -> tuple[Tensor, Tensor]:
    """``(pairs [n], w [G, n])`` with ``x^T P_g x = sum_p w[g, p] x_i x_j`` for symmetric ``P [G, D,
    D]`` and ``pairs = i * D + j``: the pairs ``i <= j`` that may be nonzero, weighted ``P_ii`` on
    the diagonal and ``2 P_ij`` off it (exact: a factor two). With the decoupled dimensions ``dec
    [D]`` (their rows zero off the diagonal) those are the upper triangle of the coupled block and
    the decoupled diagonal, else the pairs nonzero in some component. A view's precision couples
    nothing to the static markers' dimensions, so its form needs about a fifth of the ``D^2``
    products of the full one."""
    G, D, _ = P.shape
    if dec is None:
        nz = (P != 0).any(0)
        nz = nz | nz.T
    else:
        nz = ~dec[:, None] & ~dec[None, :]
        nz.diagonal().fill_(True)
    ii, jj = torch.triu(nz).nonzero(as_tuple=True)
    pairs = ii * D + jj
    two = torch.where(ii == jj, 1.0, 2.0).to(P.dtype)
    return pairs, P.reshape(G, D * D).index_select(1, pairs) * two


def mask_factors(P: Tensor, mu: Tensor, logdet: Tensor, Pmu: Tensor, logPd: Tensor, dec: Tensor,
                 m: Tensor, missing: str) -> tuple:
    """``(hidden coupled dims [dc], W [G, dc, n], P mu_o [G, D], mu_o^T P mu_o [G], constant [G],
    W mu_o [G, dc], observed coupled dims [n])`` of one mask ``m [D]``, from the precisions ``P [G,
    D, D]``, the means ``mu [G, D]``, ``log det S [G]``, ``P mu [G, D]``, ``log P_ii [G, D]`` and the
    decoupled dimensions ``dec [D]``.

    With the hidden residuals set to zero, the quadratic form of the observed block is ``x_o^T P
    x_o - 2 x_o^T (P mu_o) + mu_o^T P mu_o - |W x_o - W mu_o|^2`` with ``W = L_mm^-1 P_m.``
    (``L_mm`` the Cholesky factor of the hidden coupled block ``P_mm``) and ``log det S_oo = log
    det S + log det P_mm``. ``W`` keeps only its columns of observed coupled dims (a hidden dim's
    column meets a zeroed residual, a decoupled one's column of ``P_m.`` is zero): ``W x_o`` reads
    ``x`` on those. A hidden decoupled dimension needs no factor: its column of ``P`` is zero off
    the diagonal and its row of ``W`` would meet only its own, zeroed, residual, so it only adds
    ``log P_ii``. ``W`` and ``W mu_o`` are None where the correction is zero (no hidden coupled
    dim, or none observed; or ``missing="paper"``: no correction, the full ``log det S`` and
    ``D``); every entry but the dims is None when nothing is observed."""
    G, D = mu.shape
    n_obs = int(m.sum())
    miss = (~m).nonzero().squeeze(-1)
    if n_obs == 0:
        return miss, None, None, None, None, None, None
    zero = torch.zeros((), dtype=mu.dtype, device=mu.device)
    mu_o = torch.where(m, mu, zero)  # [G, D]
    hdec = dec.index_select(0, miss)
    cm = miss[~hdec]
    # P mu_o on the observed rows: P mu less the coupled hidden columns' share, P_m.^T mu_m (P
    # symmetric); the hidden rows meet zeroed x and mu_o only, and are set to zero
    if cm.numel():
        P_m = P.index_select(1, cm)  # [G, dc, D]
        Pmu = Pmu - (mu.index_select(1, cm).unsqueeze(-1) * P_m).sum(1)  # (elementwise: G small bmm's are slower)
    Pmu = torch.where(m, Pmu, zero)  # [G, D]
    c_mu = (Pmu * mu_o).sum(-1)  # [G]
    W = Wmu = cols = None
    if miss.numel() and missing == "marginal":
        logdet_oo = logdet
        if bool(hdec.any()):
            logdet_oo = logdet_oo + logPd.index_select(1, miss[hdec]).sum(-1)
        if cm.numel():
            L = torch.linalg.cholesky(P_m.index_select(2, cm))  # [G, dc, dc]
            logdet_oo = logdet_oo + 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
            cols = (m & ~dec).nonzero().squeeze(-1)
            if cols.numel():
                W = torch.linalg.solve_triangular(L, P_m.index_select(2, cols), upper=False)  # [G, dc, n]
                Wmu = (W * mu.index_select(1, cols).unsqueeze(1)).sum(-1)  # [G, dc]
            else:
                cols = None
        miss = cm
        const = logdet_oo + n_obs * _LOG2PI
    else:
        const = logdet + (D if missing == "paper" else n_obs) * _LOG2PI
    return miss, W, Pmu, c_mu, const, Wmu, cols


def wrap_shifts(xm: Tensor, ms: Tensor, mu: Tensor, circular: Tensor):
    """``(d [f, G, nw], wd [nw])`` or ``(None, None)``: the longitudes ``wd`` (of ``circular
    [D]``) on which some observed residual of the frames ``xm [f, D]`` (mask ``ms``) lies at least
    pi from some mean of ``mu [G, D]``, and the shifts ``d = wrap(r) - r = -2 pi floor((r + pi) /
    2 pi)`` that take those residuals into ``[-pi, pi)`` (0 where hidden or already there)."""
    circ = circular.nonzero().squeeze(-1)
    xc, mc = xm.index_select(1, circ), ms.index_select(1, circ)
    mu_c = mu.index_select(1, circ)  # [G, Dc]
    big = torch.finfo(xm.dtype).max
    x_hi = torch.where(mc, xc, torch.full_like(xc, -big)).max(0).values  # [Dc]
    x_lo = torch.where(mc, xc, torch.full_like(xc, big)).min(0).values
    far = (torch.maximum(x_hi - mu_c, mu_c - x_lo) >= math.pi).any(0)  # [Dc] (unseen: False)
    wd = circ[far]
    if not wd.numel():
        return None, None
    r = xm.index_select(1, wd).unsqueeze(1) - mu.index_select(1, wd)  # [f, G, nw]
    d = torch.floor((r + math.pi) / (2 * math.pi)) * (-2 * math.pi)
    return torch.where(ms.index_select(1, wd).unsqueeze(1), d, torch.zeros((), dtype=d.dtype, device=d.device)), wd


def residual_chunk(xm: Tensor, ms: Tensor, sel: Tensor, s: int, e: int, groups: list, out: Tensor, mu: Tensor,
                   P: Tensor, circular: Optional[Tensor]) -> None:
    """Writes into ``out [F, G]`` the log-densities of the chunk ``s:e`` of the frames sorted by
    mask (``xm [f, D]`` zero where hidden, mask ``ms``, rows ``sel [f]`` of ``out``) by residuals
    first: the path below float64, where the expanded form cancels. Longitude residuals (``circular
    [D]``) wrapped; ``groups``: each mask's ``(first row, end row)`` and its :func:`mask_factors`.
    Laid out ``[G, f, D]`` so every product is one batched GEMM."""
    zero = torch.zeros((), dtype=xm.dtype, device=xm.device)
    r = torch.where(ms.unsqueeze(0), xm.unsqueeze(0) - mu.unsqueeze(1), zero)  # [G, f, D]
    if circular is not None:
        r = torch.where(circular, wrap_angle(r), r)
    q = (torch.bmm(r, P) * r).sum(-1)  # [G, f] ((P r)^T, P symmetric)
    for g0, g1, miss, W, Pmu, c_mu, const, Wmu, cols in groups:
        a, b = max(g0, s), min(g1, e)
        if a >= b:
            continue
        rows = sel[a - s:b - s]
        if const is None:  # every dimension masked: log-probability 0
            out[rows] = 0.0
            continue
        qg = q[:, a - s:b - s]  # [G, fg]
        if W is not None:
            z = torch.bmm(r[:, a - s:b - s].index_select(2, cols), W.transpose(-1, -2))  # [G, fg, dm]
            qg = qg - z.square().sum(-1)
        out[rows] = -0.5 * (qg.transpose(0, 1) + const)
