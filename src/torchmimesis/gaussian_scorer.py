"""The masked scorer of fixed full-covariance Gaussians: an ``nn.Module`` that holds their
factors (precision, ``log det``) as buffers and caches the small per-mask factorizations.

Scoring one view of the converted symbols many times on short sequences is the job: the
precision of every component is factorized once, and a frame with hidden dimensions ``m`` costs
only the Schur complement of the small block ``P_mm`` (one batched Cholesky per distinct mask,
cached). The math (:func:`torchmimesis.gaussian.gmm_component_log_prob` computes the same
densities for large batches) lives in :mod:`torchmimesis.gaussian`.

Shapes: ``means [..., D]`` (any leading shape, e.g. ``[K, N, M]``), ``covars [..., D, D]``;
``forward(x [B, T, D], mask [B, T, D]) -> [B, T, ...]``.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

from .checks import check_int
from .gaussian import _check_float, _check_mask, _check_same, group_masks, wrap_angle
from .scorer_factors import mask_factors, precision_factors, quadratic_pairs, residual_chunk, wrap_shifts

__all__ = ["GaussianScorer"]


def _entry_numel(entry) -> int:
    """Cached factor entries of one mask of :class:`GaussianScorer` (its W, P mu_o and W mu_o)."""
    return sum(0 if t is None else t.numel() for t in (entry[1], entry[2], entry[5]))


def _check_params(means: Tensor, covars: Tensor, circular: Optional[Tensor]) -> None:
    """The ValueError / TypeError of :class:`GaussianScorer`'s bad ``means``, ``covars`` or ``circular``."""
    _check_float("means", means)
    if means.dim() < 1 or means.shape[-1] < 1:
        raise ValueError(f"means must be [..., D] with D >= 1, got shape {tuple(means.shape)}")
    _check_float("covars", covars)
    D = means.shape[-1]
    if tuple(covars.shape) != tuple(means.shape) + (D,):
        raise ValueError(f"covars must have shape {list(means.shape) + [D]} (means' shape "
                         f"+ [D]), got {list(covars.shape)}")
    _check_same("covars", covars, means, "means")
    if not bool(torch.isfinite(means).all()):
        raise ValueError("means contains NaN or inf")
    if circular is not None:
        if not isinstance(circular, Tensor) or circular.dtype != torch.bool:
            raise TypeError(f"circular must be a bool tensor [D] or None, got "
                            f"{getattr(circular, 'dtype', type(circular).__name__)}")
        if tuple(circular.shape) != (D,):
            raise ValueError(f"circular must have shape [{D}], got {list(circular.shape)}")


class GaussianScorer(nn.Module):
    """Masked log-densities of G fixed full-covariance Gaussians, fast for short sequences.

    The covariances ``S`` of all G components (``means [..., D]``, any leading shape, e.g.
    ``[K, N, M]``) are factorized once: precision ``P = S^-1`` and ``log det S``, kept as buffers
    (``.to()`` moves them). A frame whose missing dimensions are ``m`` then needs only the small
    block ``P_mm``: with the missing residual set to zero (``r_m = 0``),

        r_o^T S_oo^-1 r_o = r^T P r - (P_m. r)^T P_mm^-1 (P_m. r),
        log det S_oo     = log det S + log det P_mm,

    (Schur complements), so each distinct mask costs one batched Cholesky of ``[G, |m|, |m|]``
    with ``|m|`` the few hidden dimensions; its factor is folded into the hidden rows of P,
    ``W = L_mm^-1 P_m.``, so the correction is ``|W r|^2``. These per-mask factors are cached
    (LRU, at most ``mask_cache_numel`` entries; occlusion patterns repeat within a view, so most
    masks are factorized once) and the cache is cleared whenever the module is moved or cast.
    The result equals :func:`gmm_component_log_prob` (``missing="marginal"``; with
    ``missing="paper"`` the correction is dropped and the full ``log det S`` and D are used).

    ``circular [D]`` (bool) marks angle dimensions (longitudes) whose residuals are wrapped into
    ``[-pi, pi)``, so a longitude observed at -pi + e is near a mean of pi - e (the cut of atan2).

    Args:
        means: ``[..., D]`` component means.
        covars: ``[..., D, D]`` symmetric positive definite covariances (near-singular ones get
            jitter, see :func:`cholesky_safe`).
        circular: ``[D]`` bool or None.
        mask_cache_numel: bound on the cached per-mask factor entries (2^22: 32 MB in float64). A
            view that hides much of the body shows a dozen or more distinct masks per sequence,
            each up to ``G * |m| * D`` entries (about 2.6 M in all for the bundled 540 Gaussians
            of 32 dimensions); a bound below that evicts masks the same sequence needs again.

    Example:
        >>> s = GaussianScorer(torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3))
        >>> s(torch.zeros(1, 4, 3), torch.ones(1, 4, 3, dtype=torch.bool)).shape
        torch.Size([1, 4, 2])
    """

    def __init__(self, means: Tensor, covars: Tensor, circular: Optional[Tensor] = None, *,
                 mask_cache_numel: int = 1 << 22):
        super().__init__()
        _check_params(means, covars, circular)
        D = means.shape[-1]
        mask_cache_numel = check_int(mask_cache_numel, "mask_cache_numel", low=0)
        self.lead = tuple(means.shape[:-1])
        self.D = D
        mu = means.reshape(-1, D)
        ref = None
        if circular is not None:
            # wrapped residuals do not see a common rotation of a longitude: measure each longitude
            # from the circular mean of its means (so the cut of [-pi, pi) lies opposite them and
            # few residuals need wrapping), and keep the means in [-pi, pi)
            circular = circular.to(mu.device)
            c = torch.atan2(torch.sin(mu).mean(0), torch.cos(mu).mean(0))
            ref = torch.where(circular, c, torch.zeros_like(c))  # [D]
            mu = torch.where(circular, wrap_angle(mu - ref), mu)
        P, logdet, dec = precision_factors(covars.reshape(-1, D, D))
        self.register_buffer("mu", mu)                                     # [G, D]
        self.register_buffer("P", P)                                       # [G, D, D]
        self.register_buffer("logdet", logdet)                             # [G]
        self.register_buffer("circular", circular)                         # [D] bool or None
        self.register_buffer("ref", ref)                                   # [D] or None
        self.mask_cache_numel = mask_cache_numel
        self._mask_cache: dict = {}
        self._mask_cache_numel = 0
        self._decoupled, self._base = dec, None

    def clear_cache(self) -> None:
        """Forget the per-mask factors (they are rebuilt on the next call)."""
        self._mask_cache = {}
        self._mask_cache_numel = 0

    def _decoupled_dims(self) -> Tensor:
        """bool ``[D]``: the dimensions whose precision row is zero off the diagonal in every
        component (exact zeros: a view's static marker images carry only their own noise).

        Hiding such a dimension leaves the other residuals' correction unchanged (its row of
        ``P_m.`` meets only its own, zeroed, residual), so it is left out of the per-mask
        Cholesky; only its ``log P_ii`` enters ``log det S_oo``."""
        if getattr(self, "_decoupled", None) is None:
            nz = (self.P != 0).any(0)  # [D, D]: coupled in some component
            nz.fill_diagonal_(False)
            self._decoupled = ~nz.any(-1)
        return self._decoupled

    def _load_from_state_dict(self, *args, **kwargs):
        # the per-mask factors, P mu and the decoupled dimensions derive from the old buffers
        self.clear_cache()
        self._decoupled = self._base = None
        return super()._load_from_state_dict(*args, **kwargs)

    def _apply(self, fn, *args, **kwargs):
        # the cached per-mask factors live on the old device / dtype
        self.clear_cache()
        self._decoupled = self._base = None
        return super()._apply(fn, *args, **kwargs)

    def extra_repr(self) -> str:
        return (f"components={list(self.lead)}, D={self.D}, "
                f"circular={None if self.circular is None else int(self.circular.sum())}")

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        """:meth:`component_log_prob` with ``missing="marginal"``: ``[B, T, D]`` -> ``[B, T, ...]``."""
        return self.component_log_prob(x, mask)

    def _mask_base(self):
        """``(P mu [G, D], log P_ii [G, D], (pairs, w))`` of every component, kept for the per-mask
        factors (a mask's ``P mu_o`` is ``P mu`` less its hidden columns' share, a hidden decoupled
        dimension's factor ``sqrt(P_ii)``) and the packed quadratic form
        (:func:`~torchmimesis.scorer_factors.quadratic_pairs`)."""
        if getattr(self, "_base", None) is None:
            Pmu = torch.bmm(self.P, self.mu.unsqueeze(-1)).squeeze(-1)
            self._base = (Pmu, torch.log(torch.diagonal(self.P, dim1=-2, dim2=-1)),
                          quadratic_pairs(self.P, self._decoupled_dims()))
        return self._base

    def _mask_factors(self, m_g: Tensor, missing: str):
        """:func:`~torchmimesis.scorer_factors.mask_factors` of one mask ``m_g [D]``, cached (LRU)."""
        mkey = (missing, tuple(m_g.tolist()))
        hit = self._mask_cache.get(mkey)
        if hit is not None:  # scored this mask before: reuse its factors
            self._mask_cache[mkey] = self._mask_cache.pop(mkey)  # LRU
            return hit
        Pmu, logPd, _ = self._mask_base()
        entry = mask_factors(self.P, self.mu, self.logdet, Pmu, logPd, self._decoupled_dims(), m_g, missing)
        self._mask_cache[mkey] = entry
        self._mask_cache_numel += _entry_numel(entry)
        while self._mask_cache_numel > self.mask_cache_numel and len(self._mask_cache) > 1:
            self._mask_cache_numel -= _entry_numel(self._mask_cache.pop(next(iter(self._mask_cache))))
        return entry

    def solve_observed(self, r: Tensor, mask: Tensor, comps: Tensor) -> Tensor:
        """``S_oo^-1 r_o`` of residuals under given components, from the cached per-mask factors
        (no factorization where the mask was scored): ``P r - W^T (W r)`` on the observed rows
        (``W = L_mm^-1 P_m.`` of the hidden coupled dims; a hidden decoupled dim's column of ``P``
        meets only its own, zeroed, residual).

        Args:
            r: ``[F, D]`` residuals ``x - mu`` (anything where hidden: set to zero).
            mask: ``[F, D]`` bool, True = observed.
            comps: ``[F]`` long, each row's component (flat index into the leading shape).

        Returns:
            ``[F, D]``, zero on the hidden dims (and on rows with nothing observed).

        Raises:
            ValueError / TypeError: wrong shapes, dtypes or devices, NaN where observed,
            components out of range.
        """
        _check_float("r", r, 2)
        D, G = self.D, self.mu.shape[0]
        if r.shape[-1] != D:
            raise ValueError(f"r has D = {r.shape[-1]} dimensions but the scorer has D = {D}")
        if r.device != self.mu.device:
            raise ValueError(f"r is on {r.device} but the scorer is on {self.mu.device}")
        if not isinstance(mask, Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != tuple(r.shape):
            raise TypeError(f"mask must be a bool tensor of r's shape {list(r.shape)}, got "
                            f"{getattr(mask, 'dtype', type(mask).__name__)} {list(getattr(mask, 'shape', []))}")
        if (not isinstance(comps, Tensor) or comps.is_floating_point() or comps.dtype == torch.bool
                or tuple(comps.shape) != (r.shape[0],)):
            raise TypeError(f"comps must be an integer tensor [F] = [{r.shape[0]}], got "
                            f"{getattr(comps, 'dtype', type(comps).__name__)} {list(getattr(comps, 'shape', []))}")
        if comps.numel() and (int(comps.min()) < 0 or int(comps.max()) >= G):
            raise ValueError(f"comps must hold components in [0, {G}), got {int(comps.min())}..{int(comps.max())}")
        zero = torch.zeros((), dtype=self.mu.dtype, device=self.mu.device)
        r = torch.where(mask, r.to(self.mu.dtype), zero)
        if not bool(torch.isfinite(r).all()):
            raise ValueError("r contains NaN or inf where the mask says observed")
        out = torch.zeros_like(r)
        if r.shape[0] == 0:
            return out
        unique, order, counts = group_masks(mask)
        start = 0
        for g, n in enumerate(counts.tolist()):
            rows = order[start:start + n]
            start += n
            _, W, _, _, const, _, cols = self._mask_factors(unique[g], "marginal")
            if const is None:  # nothing observed
                continue
            rg, cg = r.index_select(0, rows).unsqueeze(-1), comps.index_select(0, rows)
            v = torch.bmm(self.P.index_select(0, cg), rg)  # [n, D, 1]
            if W is not None:
                Wg = W.index_select(0, cg)  # [n, dc, n_cols]
                v[:, cols] -= torch.bmm(Wg.transpose(-1, -2), torch.bmm(Wg, rg.index_select(1, cols)))
            out[rows] = torch.where(unique[g], v.squeeze(-1), zero)
        return out

    def component_log_prob(self, x: Tensor, mask: Optional[Tensor] = None,
                           missing: str = "marginal", chunk_frames: int = 256) -> Tensor:
        """Log-density of every frame under every component.

        With ``x_o = m * x`` and ``mu_o = m * mu`` (the frame's mask m), the quadratic form is
        ``x_o^T P x_o - 2 x_o^T (P mu_o) + mu_o^T P mu_o``: the first term of every frame and
        component is one GEMM over the pairs ``i <= j`` that ``P`` couples (``[F, pairs] @
        [pairs, G]``), the other two one GEMM per distinct mask with factors cached per mask, so no
        ``[F, G, D]`` residual is formed (float64 only: below it the expanded form cancels, and
        every component takes the residual path). A longitude residual at least pi from its mean
        is wrapped by a shift ``d`` of a multiple of 2 pi, which adds ``2 d^T P r + d^T P d`` to
        the form and ``W d`` to the correction's ``W r``, on the few longitudes where some
        residual needs it.

        Args:
            x: ``[B, T, D]`` (masked entries may hold anything, NaN included); cast to the
                scorer's dtype.
            mask: ``[B, T, D]`` bool, True = observed, or None (all observed).
            missing: ``"marginal"`` or ``"paper"`` (see the module docstring).
            chunk_frames: frames per block.

        Returns:
            ``[B, T, *lead]`` (``lead`` = the leading shape of ``means``); 0 where every
            dimension of a frame is masked.

        Raises:
            ValueError / TypeError: wrong shape, dtype or device, NaN where observed, bad ``missing``.
        """
        _check_float("x", x, 3)
        D = self.D
        if x.shape[-1] != D:
            raise ValueError(f"x has D = {x.shape[-1]} dimensions but the scorer has D = {D}")
        if x.device != self.mu.device:
            raise ValueError(f"x is on {x.device} but the scorer is on {self.mu.device}")
        if missing not in ("marginal", "paper"):
            raise ValueError(f"missing must be 'marginal' or 'paper', got {missing!r}")
        chunk_frames = check_int(chunk_frames, "chunk_frames", low=1)
        if mask is None:
            mask = torch.ones(x.shape, dtype=torch.bool, device=x.device)
        _check_mask(mask, x)
        if not bool((torch.isfinite(x) | ~mask).all()):
            raise ValueError("x contains NaN or inf where the mask says observed "
                             "(mask those entries, mask=False)")
        x = x.to(self.mu.dtype)
        B, T, _ = x.shape
        F = B * T
        xr = x.reshape(F, D)
        if self.ref is not None:  # longitudes measured from the same reference as the means
            xr = torch.where(self.circular, wrap_angle(xr - self.ref), xr)
        mr = mask.reshape(F, D)
        G = self.mu.shape[0]
        out = torch.empty(F, G, dtype=self.mu.dtype, device=self.mu.device)
        unique, order, counts = group_masks(mr)
        zero = torch.zeros((), dtype=xr.dtype, device=xr.device)
        groups = []  # (first row, end row) of each mask group in `order`, then its factors
        start = 0
        for g, n in enumerate(counts.tolist()):
            groups.append((start, start + n) + self._mask_factors(unique[g], missing))
            start += n
        pairs, Wq = self._mask_base()[2]  # x^T P_g x of every g in one GEMM over the pairs i <= j
        for s in range(0, F, chunk_frames):
            e = min(s + chunk_frames, F)
            sel = order[s:e]
            ms = mr[sel]
            xm = torch.where(ms, xr[sel], zero)  # [f, D]
            if xm.dtype != torch.float64:
                # below float64 the expanded form x^T P x - 2 x^T P mu + mu^T P mu cancels
                # catastrophically on pixel-scale data: residuals first, per component
                residual_chunk(xm, ms, sel, s, e, groups, out, self.mu, self.P, self.circular)
                continue
            delta = None
            if self.circular is not None:  # longitudes at least pi from some component's mean
                delta, wd = wrap_shifts(xm, ms, self.mu, self.circular)
            q_all = (xm.unsqueeze(-1) * xm.unsqueeze(-2)).reshape(e - s, D * D).index_select(1, pairs) @ Wq.T
            for g0, g1, miss, W, Pmu, c_mu, const, Wmu, cols in groups:
                a, b = max(g0, s), min(g1, e)
                if a >= b:
                    continue
                rows = sel[a - s:b - s]
                if const is None:
                    out[rows] = 0.0
                    continue
                xg = xm[a - s:b - s]  # [f, D]
                qg = q_all[a - s:b - s] - 2.0 * (xg @ Pmu.T) + c_mu  # [f, G]
                if W is not None:
                    dm = miss.numel()
                    xc = xg.index_select(1, cols)  # the observed coupled dims
                    z = (xc @ W.reshape(G * dm, -1).T).reshape(b - a, G, dm) - Wmu  # L_mm^-1 P_mo r_o
                if delta is not None:
                    # the wrapped residual r + d (d: -2 pi k on the longitudes wd): r^T P r gains
                    # 2 d^T P r + d^T P d, and z = W r gains W d
                    dg = delta[a - s:b - s]  # [f, G, nw]
                    Pw = self.P.index_select(1, wd)  # [G, nw, D]
                    Pr = (xg @ Pw.reshape(-1, D).T).reshape(b - a, G, -1) - Pmu.index_select(1, wd)
                    Pww = Pw.index_select(2, wd)  # [G, nw, nw]
                    qg = qg + (dg * (2.0 * Pr + (dg.unsqueeze(-1) * Pww).sum(-2))).sum(-1)
                    if W is not None:  # W's columns of wd (0 for a longitude not among cols)
                        Wd = W @ (cols.unsqueeze(0) == wd.unsqueeze(1)).T.to(W.dtype)  # [G, dm, nw]
                        z = z + (dg.unsqueeze(-2) * Wd).sum(-1)
                if W is not None:
                    qg = qg - z.square().sum(-1)
                out[rows] = -0.5 * (qg + const)
        return out.reshape(B, T, *self.lead)
