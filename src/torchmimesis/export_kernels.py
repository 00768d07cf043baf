"""Tensor-only building blocks of the exported recognizers: masked Gaussian scoring, the forward
recursion over a whole sequence, the camera model and the in-graph view conversion.

The forward recursion is in :mod:`torchmimesis.export_forward`, the camera model in
:mod:`torchmimesis.export_camera`, the one-product-per-row core in
:mod:`torchmimesis.export_mixture` and the grouped marginal in :mod:`torchmimesis.export_schur`
(all re-exported here). Everything here runs under ``torch.export`` (no Python branch on a
tensor's values; the time loop is a ``scan``) and under TorchScript (the time loop is a plain
loop), and gives the same numbers
as the library's eager stages (:class:`~torchmimesis.gaussian_scorer.GaussianScorer`,
:func:`~torchmimesis.inference.log_likelihood`, :func:`~torchmimesis.camera.project_points`,
the unscented view conversion of :mod:`torchmimesis.convert`).

Shapes: ``R`` rows (frames), ``G = K * N * M`` Gaussians of ``D`` dims, ``K`` symbols of ``N``
states, ``B`` sequences of ``T`` frames, ``S`` sigma points.

Missing dimensions are marginalized exactly. A fully observed frame costs one row of a matrix
product (the quadratic form as a linear map of the frame's features
``[x_i x_j (i <= j), x_i, 1]``). A partly observed frame needs the precision's hidden block:
the frames are grouped by their mask and each group scored through the Schur complement of its
hidden block (:mod:`torchmimesis.export_schur`): a loop over the distinct masks eagerly and in
TorchScript, a ``scan`` over windows of the mask-sorted frames in a ``torch.export`` graph. The
one-frame forms of a few rows and the wrapped (longitude) forms score residuals directly: one
small Cholesky per distinct mask eagerly and in TorchScript (:func:`partial_grouped`), one
factorization of the embedded hidden block ``H P H + (I - H)`` per row in a graph
(:func:`partial_embedded`).
"""
from __future__ import annotations

import math
from typing import List, Optional, Tuple

import torch
from torch import Tensor, nn

from .export_camera import pixels_to_features, project
from .export_forward import HMMForward
from .export_mixture import fold_mixture, mixture_block, mixture_blocks
from .export_schur import partial_schur, partial_schur_graph
from .export_checks import kernel_check

__all__ = ["MaskedGaussians", "MixtureEmissions", "HMMForward", "pixels_to_features", "project", "wrap_angle",
           "quad_weights", "fold_mixture", "mixture_block", "mixture_blocks", "partial_schur", "partial_schur_graph",
           "features",
           "residuals", "partial_embedded", "partial_grouped", "partial_grouped_graph", "partial_rows"]

_LOG2PI = math.log(2.0 * math.pi)
#: a zero mixture weight in the folded weight matrix: its component then contributes below the
#: resolution of any float (exp floors at -80 in float32, -700 in float64), as a weight of 0 does
LOG_ZERO = -1e30


def wrap_angle(a: Tensor) -> Tensor:
    """Angles wrapped into ``[-pi, pi)`` (any shape)."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("wrap_angle", a=a)
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def quad_weights(mu: Tensor, P: Tensor, logdet: Tensor, iu0: Tensor, iu1: Tensor, log2pi: float) -> Tuple[Tensor, Tensor]:
    """``(Wq [..., F, G], centre [..., D])`` with ``phi(x - centre) @ Wq`` the log-density of a
    fully observed frame under each Gaussian (``mu [..., G, D]``, ``P [..., G, D, D]``,
    ``logdet [..., G]``; ``phi`` the features ``[x_i x_j (i <= j), x_i, 1]``)."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("quad_weights", mu=mu, P=P, logdet=logdet, iu0=iu0, iu1=iu1)
    D = mu.shape[-1]
    centre = mu.mean(-2)
    mc = mu - centre.unsqueeze(-2)
    Pu = P.flatten(-2).index_select(-1, iu0 * D + iu1)
    off = (iu0 != iu1).to(P.dtype)
    Pmu = (P * mc.unsqueeze(-2)).sum(-1)
    w_c = -0.5 * ((mc * Pmu).sum(-1) + logdet + D * log2pi)
    Wq = torch.cat([-0.5 * Pu * (1.0 + off), Pmu, w_c.unsqueeze(-1)], -1).transpose(-1, -2)
    return Wq, centre


def features(xc: Tensor, iu0: Tensor, iu1: Tensor) -> Tensor:
    """``[..., R, D] -> [..., R, D(D+1)/2 + D + 1]``: ``[x_i x_j (i <= j), x_i, 1]``."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("features", xc=xc, iu0=iu0, iu1=iu1)
    ones = torch.ones(xc.shape[:-1], dtype=xc.dtype, device=xc.device).unsqueeze(-1)
    return torch.cat([xc.index_select(-1, iu0) * xc.index_select(-1, iu1), xc, ones], dim=-1)


def residuals(x: Tensor, m: Tensor, mu: Tensor, circular: Optional[Tensor]) -> Tensor:
    """``x, m [R, D]``, ``mu [R or 1, G, D]`` -> ``[R, G, D]`` residuals of the observed dims (0
    where hidden), longitudes (``circular [D]``) wrapped into ``[-pi, pi)``."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("residuals", x=x, m=m, mu=mu, circular=circular)
    r = x.unsqueeze(1) - mu
    if circular is not None:
        r = torch.where(circular, wrap_angle(r), r)
    return torch.where(m.unsqueeze(1), r, torch.zeros_like(r))


def partial_embedded(x: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor,
                     circular: Optional[Tensor], log2pi: float, per_row: bool = False,
                     stand_in: bool = True) -> Tensor:
    """Log-densities of partly observed rows, one factorization of the embedded hidden block
    ``H P H + (I - H)`` per row and Gaussian (graph-friendly): ``x, m [R, D]`` with
    ``mu [R or 1, G, D]``, ``P [R or 1, G, D, D]``, ``logdet [R or 1, G]`` (``per_row``: one set
    of Gaussians per row) -> ``[R, G]``. ``stand_in`` (for a data-dependent ``R`` that may be
    zero): one fully observed row is factorized with them and dropped, so the graph never
    factorizes an empty batch."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("partial_embedded", x=x, m=m, mu=mu, P=P, logdet=logdet, circular=circular, log2pi=log2pi,
                     per_row=per_row)
    if not stand_in:
        return _embedded(x, m, mu, P, logdet, circular, log2pi)
    x = torch.cat([x, torch.zeros(1, x.shape[1], dtype=x.dtype, device=x.device)], 0)
    m = torch.cat([m, torch.ones(1, m.shape[1], dtype=m.dtype, device=m.device)], 0)
    if per_row:
        G, D = P.shape[1], P.shape[2]
        eye = torch.eye(D, dtype=P.dtype, device=P.device).expand(1, G, D, D)
        mu = torch.cat([mu, torch.zeros(1, G, D, dtype=mu.dtype, device=mu.device)], 0)
        P = torch.cat([P, eye], 0)
        logdet = torch.cat([logdet, torch.zeros(1, G, dtype=logdet.dtype, device=logdet.device)], 0)
    return _embedded(x, m, mu, P, logdet, circular, log2pi)[:-1]


def _embedded(x: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor, circular: Optional[Tensor],
              log2pi: float) -> Tensor:
    r = residuals(x, m, mu, circular)
    Pr = (P * r.unsqueeze(-2)).sum(-1)
    q = (Pr * r).sum(-1)
    h = (~m).to(P.dtype)  # [R, D]
    hh = (h.unsqueeze(-1) * h.unsqueeze(-2)).unsqueeze(1)  # [R, 1, D, D]
    Q = hh * P + torch.diag_embed(1.0 - h).unsqueeze(1)
    L = torch.linalg.cholesky(Q)
    z = torch.cholesky_solve((h.unsqueeze(1) * Pr).unsqueeze(-1), L)
    quad = q - ((h.unsqueeze(1) * Pr) * z.squeeze(-1)).sum(-1)
    logdet_oo = logdet + 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    n_obs = m.sum(-1, keepdim=True).to(P.dtype)
    val = -0.5 * (quad + logdet_oo + n_obs * log2pi)
    return torch.where(n_obs > 0, val, torch.zeros_like(val))


def partial_grouped(x: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor,
                    circular: Optional[Tensor], log2pi: float) -> Tensor:
    """As :func:`partial_embedded` for one set of Gaussians (``mu [1, G, D]``, ``P [1, G, D, D]``,
    ``logdet [1, G]``), the rows grouped by their mask: one small Cholesky of the hidden block
    per distinct mask (loops, so eager and TorchScript only): ``[R, G]``."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("partial_grouped", x=x, m=m, mu=mu, P=P, logdet=logdet, circular=circular, log2pi=log2pi)
    out = torch.zeros(x.shape[0], mu.shape[1], dtype=P.dtype, device=x.device)
    uniq, inv = torch.unique(m, dim=0, return_inverse=True)
    P0, ld0 = P[0], logdet[0]
    for u in range(uniq.shape[0]):
        sel = (inv == u).nonzero().squeeze(1)
        mk = uniq[u]
        n_obs = int(mk.sum())
        if n_obs == 0:
            continue
        r = residuals(x[sel], m[sel], mu, circular)
        q = (torch.einsum("rgd,gde->rge", r, P0) * r).sum(-1)
        miss = (~mk).nonzero().squeeze(1)
        P_m = P0[:, miss, :]
        L = torch.linalg.cholesky(P_m[:, :, miss])
        W = torch.linalg.solve_triangular(L, P_m, upper=False)  # [G, h, D]
        z = torch.einsum("rgd,ghd->rgh", r, W)
        logdet_oo = ld0 + 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        out[sel] = -0.5 * (q - z.square().sum(-1) + logdet_oo + n_obs * log2pi)
    return out


@torch.jit.unused
def partial_grouped_graph(x: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor,
                          circular: Optional[Tensor], log2pi: float) -> Tensor:
    """:func:`partial_grouped` as a ``torch.export`` graph (``D <= 62``): a ``while_loop`` over
    the distinct masks of the rows (as integer keys, any number, zero included), carrying the
    ``[R, G]`` result; every row must have a hidden dim. One small Cholesky of the hidden block
    per distinct mask, as eagerly."""
    from torch._higher_order_ops.while_loop import while_loop

    R, D = x.shape
    G = mu.shape[1]
    if D > 62:
        raise ValueError(f"m must have at most 62 dims (masks are integer keys), got {D}")
    ld0 = logdet[0]
    Pf = P[0].reshape(G, D * D).clone()  # the loop's only view of P (two closure inputs may not alias)
    bit = torch.pow(2, torch.arange(D, device=x.device, dtype=torch.long))
    key = (m.long() * bit).sum(-1)
    ukey = torch.unique(key)
    cols = torch.arange(D, device=x.device)

    def more(i: Tensor, out: Tensor):
        return i < ukey.shape[0]

    def one_mask(i: Tensor, out: Tensor):
        k = ukey.index_select(0, i.view(1))
        sel = (key == k).nonzero().squeeze(1)
        mk = (torch.div(k, bit, rounding_mode="floor") % 2) == 1  # [D]
        hid = (~mk).nonzero().squeeze(1)
        torch._check(hid.shape[0] >= 1)
        h = hid.shape[0]
        r = residuals(x.index_select(0, sel), m.index_select(0, sel), mu, circular)
        q = (torch.einsum("rgd,gde->rge", r, Pf.view(G, D, D)) * r).sum(-1)
        # gathers from the flat precision (no chained gathers on two dims of one tensor)
        P_m = Pf.index_select(1, (hid.unsqueeze(1) * D + cols.unsqueeze(0)).reshape(-1)).view(G, h, D)
        L = torch.linalg.cholesky(Pf.index_select(1, (hid.unsqueeze(1) * D + hid.unsqueeze(0)).reshape(-1))
                                  .view(G, h, h))
        W = torch.linalg.solve_triangular(L, P_m, upper=False)  # [G, h, D]
        z = torch.einsum("rgd,ghd->rgh", r, W)
        ld = ld0 + 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        n_obs = mk.to(P.dtype).sum()
        val = -0.5 * (q - z.square().sum(-1) + ld + n_obs * log2pi)
        return i + 1, out.index_copy(0, sel, torch.where(n_obs > 0, val, torch.zeros_like(val)))

    _, out = while_loop(more, one_mask, (torch.zeros((), dtype=torch.long, device=x.device),
                                         torch.zeros(R, G, dtype=P.dtype, device=x.device)))
    return out


def partial_rows(x: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor,
                 circular: Optional[Tensor], log2pi: float) -> Tensor:
    """:func:`partial_grouped` eagerly and in TorchScript, :func:`partial_grouped_graph` in a
    ``torch.export`` graph (:func:`partial_embedded` for masks of more than 62 dims)."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("partial_rows", x=x, m=m, mu=mu, P=P, logdet=logdet, circular=circular, log2pi=log2pi)
    if torch.jit.is_scripting():
        return partial_grouped(x, m, mu, P, logdet, circular, log2pi)
    if torch.compiler.is_compiling():
        if x.shape[1] > 62:
            return partial_embedded(x, m, mu, P, logdet, circular, log2pi)
        return partial_grouped_graph(x, m, mu, P, logdet, circular, log2pi)
    return partial_grouped(x, m, mu, P, logdet, circular, log2pi)


class MaskedGaussians(nn.Module):
    """Masked log-densities of ``G`` fixed full-covariance Gaussians, tensor-only.

    Args:
        mu: ``[G, D]`` means (longitudes already measured from ``ref``).
        P: ``[G, D, D]`` precisions; logdet: ``[G]`` ``log det`` of the covariances.
        circular: ``[D]`` bool longitude dims (residuals wrapped into ``[-pi, pi)``) or None.
        ref: ``[D]`` reference subtracted from observed longitudes (with ``circular``).
        dtype: the dtype of the scores (the precision work runs in float64).

    ``forward(x [R, D], mask [R, D]) -> [R, G]``; 0 for a frame with every dimension masked;
    masked entries of ``x`` may hold anything, NaN included.
    """

    def __init__(self, mu: Tensor, P: Tensor, logdet: Tensor, circular: Optional[Tensor] = None,
                 ref: Optional[Tensor] = None, dtype: torch.dtype = torch.float64):
        if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
            kernel_check("MaskedGaussians", mu=mu, P=P, logdet=logdet, circular=circular, ref=ref)
        super().__init__()
        G, D = mu.shape
        f64 = dict(dtype=torch.float64, device=mu.device)
        mu, P, logdet = mu.to(**f64), P.to(**f64), logdet.to(**f64)
        has_circ = circular is not None and bool(circular.any())
        self.has_circular = has_circ
        self.D = D
        self.log2pi = _LOG2PI
        P = 0.5 * (P + P.transpose(-1, -2))
        # own copies (a buffer sharing storage with another tensor is saved twice by torch.export)
        self.register_buffer("mu", mu.unsqueeze(0).clone())  # [1, G, D]
        self.register_buffer("P", P.unsqueeze(0).clone())  # [1, G, D, D]
        self.register_buffer("logdet", logdet.unsqueeze(0).clone())  # [1, G]
        circ = circular.to(mu.device) if has_circ else torch.zeros(D, dtype=torch.bool, device=mu.device)
        self.register_buffer("circular", circ)
        self.register_buffer("ref", (ref.to(**f64) if (has_circ and ref is not None)
                                     else torch.zeros(D, **f64)))
        iu = torch.triu_indices(D, D, device=mu.device)
        self.register_buffer("iu0", iu[0].clone())
        self.register_buffer("iu1", iu[1].clone())
        Wq, centre = quad_weights(mu, P, logdet, iu[0], iu[1], _LOG2PI)
        self.register_buffer("Wq", Wq.to(dtype).contiguous())  # [F, G]
        self.register_buffer("centre", centre.to(dtype))

    def _circ(self) -> Optional[Tensor]:
        return self.circular if self.has_circular else None

    def _prep(self, x: Tensor, mask: Tensor) -> Tensor:
        x = torch.where(mask, x, torch.zeros_like(x)).to(torch.float64)
        if self.has_circular:
            x = torch.where(self.circular, wrap_angle(x - self.ref), x)
        return x

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        """``x [R, D]``, ``mask [R, D]`` bool -> component log-densities ``[R, G]``."""
        if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
            kernel_check("MaskedGaussians.forward", x=x, mask=mask, D=self.D)
        if self.has_circular:  # wrapped residuals: no quadratic-feature form
            xf = self._prep(x, mask)
            full = torch.ones_like(mask)
            r = residuals(xf, full, self.mu, self._circ())
            q = (torch.einsum("rgd,gde->rge", r, self.P[0]) * r).sum(-1)
            out = (-0.5 * (q + self.logdet + self.D * self.log2pi)).to(self.Wq.dtype)
        else:
            xz = torch.where(mask, x, torch.zeros_like(x)).to(self.Wq.dtype)
            out = features(xz - self.centre, self.iu0, self.iu1) @ self.Wq
        rows = (~mask).any(-1).nonzero().squeeze(1)
        mp = mask.index_select(0, rows)
        xp = self._prep(x.index_select(0, rows), mp)
        part = partial_rows(xp, mp, self.mu, self.P, self.logdet, self._circ(), self.log2pi)
        return out.index_put((rows,), part.to(out.dtype))


class MixtureEmissions(nn.Module):
    """State log-emissions of ``K N`` Gaussian mixtures of ``M`` components, tensor-only: the
    components of a :class:`MaskedGaussians`, their log weights, and optionally the visibility
    evidence of the view forms (per marker, a log-probability of being seen or hidden, summed).

    Args:
        gauss: the ``G = K N M`` Gaussians (in (K, N, M) order).
        log_w: ``[K, N, M]`` log mixture weights (-inf for a zero weight).
        vis: ``(log_seen, log_hidden)``, each ``[K, N, M, n]``, or None; marker ``i`` is seen
            when ``mask[:, 2 i]`` is True.
        dtype: of the scores.

    ``forward(x [R, D], mask [R, D]) -> [R, K N]``. A fully observed row costs one row of the
    product with :func:`fold_mixture`'s matrix (the log weights and the visibility evidence
    folded in) and a logsumexp over the mixture slots on it, in blocks of 1024 rows eagerly and
    in TorchScript, one block per frame of every sequence in a ``torch.export`` graph (a
    ``scan``). A partly observed row is scored by the Gaussians' exact marginal, its group's
    weights built from the Schur complement of the hidden block (:meth:`partial`).
    """

    def __init__(self, gauss: MaskedGaussians, log_w: Tensor, vis: Optional[Tuple[Tensor, Tensor]],
                 dtype: torch.dtype):
        if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
            kernel_check("MixtureEmissions", gauss=gauss, log_w=log_w, vis=vis)
        super().__init__()
        self.gauss = gauss
        K, N, M = log_w.shape
        self.K, self.N, self.M = K, N, M
        G = K * N * M
        self.cut = 80.0 if dtype == torch.float32 else 700.0
        self.register_buffer("log_w", log_w.to(torch.float64).reshape(G).clamp(min=LOG_ZERO).to(dtype))
        self.has_visibility = vis is not None
        vis_w: Optional[Tensor] = None
        vis_c: Optional[Tensor] = None
        if vis is not None:
            lp, lq = vis[0].to(torch.float64), vis[1].to(torch.float64)
            n = lp.shape[-1]
            vis_w = (lp - lq).reshape(G, n).transpose(0, 1).contiguous()  # [n, G]
            vis_c = lq.sum(-1).reshape(G)
            self.register_buffer("vis_w", vis_w.to(dtype))
            self.register_buffer("vis_c", vis_c.to(dtype))
            self.register_buffer("vis_w64", vis_w.clone())
            self.register_buffer("vis_c64", vis_c.clone())
        else:
            self.register_buffer("vis_w", torch.zeros(1, 1, dtype=dtype))
            self.register_buffer("vis_c", torch.zeros(1, dtype=dtype))
            self.register_buffer("vis_w64", torch.zeros(1, 1, dtype=torch.float64))
            self.register_buffer("vis_c64", torch.zeros(1, dtype=torch.float64))
        self.register_buffer("log_w64", log_w.to(torch.float64).clamp(min=LOG_ZERO).clone())  # [K, N, M]
        Wq, _ = quad_weights(gauss.mu[0], gauss.P[0], gauss.logdet[0], gauss.iu0, gauss.iu1, gauss.log2pi)
        self.register_buffer("W", fold_mixture(Wq, log_w, vis_w, vis_c).to(dtype))

    def mix(self, comp: Tensor, mask: Tensor) -> Tensor:
        """Component log-densities ``comp [r, G]`` of rows with ``mask [r, D]`` -> ``[r, K N]``
        (visibility evidence and weights added, logsumexp over the components)."""
        if self.has_visibility:
            comp = comp + mask[:, 0::2].to(self.vis_w.dtype) @ self.vis_w + self.vis_c
        z = (comp + self.log_w).view(comp.shape[0], self.K * self.N, self.M)
        m = z.amax(-1, keepdim=True)  # finite: the log weights are floored at LOG_ZERO
        return torch.log(torch.exp((z - m).clamp(min=-self.cut)).sum(-1)) + m.squeeze(-1)

    def full_rows(self, xc: Tensor, vis: Optional[Tensor]) -> Tensor:
        """``xc [R, D]`` or ``[T, B, D]`` centred frames (``vis [..., n]`` or None) -> ``[R, K N]``
        (``R = T B``), every row taken as fully observed."""
        if torch.jit.is_scripting():
            return self._blocks(xc, vis)
        if torch.compiler.is_compiling():
            return self._scan_frames(xc, vis)
        return self._blocks(xc, vis)

    @torch.jit.unused
    def _scan_frames(self, xc: Tensor, vis: Optional[Tensor]) -> Tensor:
        """The ``torch.export`` form: one block per frame of ``[T, B, D]`` (a ``scan`` over T, so
        each block stays cache-sized whatever T), or one block of ``[R, D]``."""
        g = self.gauss
        if xc.dim() == 2:
            return mixture_block(xc, vis, self.W, g.iu0, g.iu1, self.M, self.cut)
        from torch._higher_order_ops.scan import scan

        T, B = xc.shape[0], xc.shape[1]
        # two padding frames: the scan then runs at least twice for every T >= 1 (a scan of
        # length 0 or 1 specializes the exported graph)
        pad = torch.zeros_like(xc[:1])
        xs = torch.cat([xc, pad, pad], 0)
        vs = torch.zeros_like(xs[..., :1]) if vis is None else torch.cat([vis, vis[:1], vis[:1]], 0)
        has_vis = vis is not None
        W, iu0, iu1, M, cut = self.W, g.iu0, g.iu1, self.M, self.cut

        def body(carry: Tensor, inp: List[Tensor]):
            x_t, v_t = inp
            return carry.clone(), mixture_block(x_t, v_t if has_vis else None, W, iu0, iu1, M, cut)

        _, ys = scan(body, torch.zeros((), dtype=xc.dtype, device=xc.device), (xs, vs))
        return ys[:T].reshape(T * B, -1)

    def _blocks(self, xc: Tensor, vis: Optional[Tensor]) -> Tensor:
        g = self.gauss
        xc = xc.reshape(-1, xc.shape[-1])
        if vis is not None:
            vis = vis.reshape(-1, vis.shape[-1])
        return mixture_blocks(xc, vis, self.W, g.iu0, g.iu1, self.M, self.cut)

    def prepare(self, x: Tensor, mask: Tensor) -> Tuple[Tensor, Optional[Tensor]]:
        """``x, mask [..., D]`` -> ``(xc [..., D], vis [..., n] or None)``: the frames with hidden
        entries zeroed and centred, in the scores' dtype, and the visibility indicators."""
        dt = self.W.dtype
        xc = torch.where(mask, x, torch.zeros_like(x)).to(dt) - self.gauss.centre
        vis: Optional[Tensor] = None
        if self.has_visibility:
            vis = mask[..., 0::2].to(dt)
        return xc, vis

    def partial(self, x: Tensor, mask: Tensor) -> Tuple[Tensor, Tensor]:
        """``x, mask [R, D]`` -> ``(rows [r], lb [r, K N])``: the partly observed rows and their
        exact state log-emissions (the hidden dimensions marginalized), grouped by mask: a loop
        over the distinct masks (:func:`partial_schur`) eagerly and in TorchScript, a ``scan``
        over windows of the mask-sorted rows in a ``torch.export`` graph
        (:func:`partial_schur_graph`)."""
        g = self.gauss
        rows = (~mask).any(-1).nonzero().squeeze(1)
        mp = mask.index_select(0, rows)
        xp = g._prep(x.index_select(0, rows), mp)
        if torch.jit.is_scripting():
            return rows, self._grouped(xp, mp)
        if torch.compiler.is_compiling():
            return rows, self._grouped_graph(xp, mp)
        return rows, self._grouped(xp, mp)

    @torch.jit.unused
    def _grouped_graph(self, xp: Tensor, mp: Tensor) -> Tensor:
        """The ``torch.export`` form of :meth:`_grouped`: :func:`partial_schur_graph` (one
        factorization per distinct mask and window of sorted rows); masks of more than 62 dims
        (no integer key) take one factorization per row (:func:`partial_embedded`)."""
        g = self.gauss
        if g.D > 62:
            part = partial_embedded(xp, mp, g.mu, g.P, g.logdet, g._circ(), g.log2pi)
            return self.mix(part.to(self.W.dtype), mp)
        vw: Optional[Tensor] = None
        vc: Optional[Tensor] = None
        if self.has_visibility:
            vw, vc = self.vis_w64, self.vis_c64
        return partial_schur_graph(xp, mp, g.mu[0], g.P[0], g.logdet[0], self.log_w64, vw, vc, g.log2pi,
                                   self.W.dtype, self.cut)

    def _grouped(self, xp: Tensor, mp: Tensor) -> Tensor:
        g = self.gauss
        if xp.shape[0] <= 16:  # a few rows (a stream's frame): direct residuals beat building weights
            part = partial_grouped(xp, mp, g.mu, g.P, g.logdet, g._circ(), g.log2pi)
            return self.mix(part.to(self.W.dtype), mp)
        vw: Optional[Tensor] = None
        vc: Optional[Tensor] = None
        if self.has_visibility:
            vw, vc = self.vis_w64, self.vis_c64
        return partial_schur(xp, mp, g.mu[0], g.P[0], g.logdet[0], self.log_w64, vw, vc, g.log2pi, self.W.dtype,
                             self.cut)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        """``x [R, D]`` (or ``[T, B, D]``: frames time-major), ``mask`` of x's shape, bool ->
        state log-emissions ``[R, K N]`` (``R = T B``)."""
        if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
            kernel_check("MixtureEmissions.forward", x=x, mask=mask, D=self.gauss.D)
        g = self.gauss
        D = x.shape[-1]
        if g.has_circular:  # wrapped residuals: no quadratic-feature form
            x, mask = x.reshape(-1, D), mask.reshape(-1, D)
            return self.mix(g(x, mask), mask)
        if x.dim() == 2 and not torch.jit.is_scripting() and torch.compiler.is_compiling():
            return self._frame_cond(x, mask)
        xc, vis = self.prepare(x, mask)
        rows, part = self.partial(x.reshape(-1, D), mask.reshape(-1, D))
        if torch.jit.is_scripting() or not torch.compiler.is_compiling():
            if rows.shape[0] > 0:  # only the fully observed rows go through the full product
                return self._observed_rows(xc.reshape(-1, D), vis, mask.reshape(-1, D), rows, part)
        out = self.full_rows(xc, vis)
        return out.index_put((rows,), part)

    def _observed_rows(self, xc: Tensor, vis: Optional[Tensor], mask: Tensor, rows: Tensor, part: Tensor) -> Tensor:
        """Eagerly and in TorchScript: ``[R, K N]`` from the partly observed rows' scores ``part``
        at ``rows`` and the product of the fully observed rows alone (a partly observed row's
        full product would be overwritten)."""
        full = mask.all(-1).nonzero().squeeze(1)
        v: Optional[Tensor] = None
        if vis is not None:
            v = vis.reshape(-1, vis.shape[-1]).index_select(0, full)
        out = torch.empty(xc.shape[0], part.shape[1], dtype=part.dtype, device=part.device)
        out.index_copy_(0, full, self._blocks(xc.index_select(0, full), v))
        return out.index_copy_(0, rows, part)

    @torch.jit.unused
    def _frame_cond(self, x: Tensor, mask: Tensor) -> Tensor:
        """The ``torch.export`` form for one frame of each stream, ``x, mask [B, D]``: a
        ``cond`` on whether any entry is hidden, so a fully observed frame costs one product
        and a partly observed one the exact marginal of every row (``B`` is small when
        streaming). Written for few graph nodes (a small frame costs the interpreter's per-node
        overhead more than arithmetic): the features as one outer product, the constant row as
        the bias of one ``addmm``, the mixture as one ``logsumexp``."""
        g = self.gauss
        dt = self.W.dtype
        xz = torch.where(mask, x, 0.0)
        xc = (xz if xz.dtype == dt else xz.to(dt)) - g.centre
        B, D = xc.shape
        F0 = g.iu0.shape[0] + D
        quad = xc.index_select(1, g.iu0) * xc.index_select(1, g.iu1)
        W = self.W
        if self.has_visibility:
            phi = torch.cat([quad, xc, mask[:, 0::2].to(dt)], 1)
            Wr = torch.cat([W[:F0], W[F0 + 1:]], 0)
        else:
            phi = torch.cat([quad, xc], 1)
            Wr = W[:F0]
        full = torch.logsumexp(torch.addmm(W[F0], phi, Wr).view(B, self.M, self.K * self.N), 1)

        def with_hidden(x_: Tensor, m_: Tensor, full_: Tensor) -> Tensor:
            hidden = (~m_).any(-1, keepdim=True)
            if g.D > 62:
                part = partial_embedded(g._prep(x_, m_), m_, g.mu, g.P, g.logdet, g._circ(), g.log2pi, stand_in=False)
            else:  # fully observed rows take a stand-in mask (their scores are not used)
                ms = torch.where(hidden, m_, (torch.arange(g.D, device=m_.device) > 0).unsqueeze(0))
                part = partial_grouped_graph(g._prep(x_, ms), ms, g.mu, g.P, g.logdet, g._circ(), g.log2pi)
            return torch.where(hidden, self.mix(part.to(dt), m_), full_)

        def observed(x_: Tensor, m_: Tensor, full_: Tensor) -> Tensor:
            return full_.clone()

        return torch.cond((~mask).any(), with_hidden, observed, (x, mask, full))

    @torch.jit.unused
    def scan_scores(self, hmm: HMMForward, x: Tensor, mask: Tensor, lengths: Tensor) -> Tensor:
        """The ``torch.export`` form of the whole scorer: ``x, mask [T, B, D]`` (time-major),
        ``lengths [B]`` -> ``[B, K]``, one ``scan`` over the frames whose step scores one frame
        of every sequence (one cache-sized block, the partly observed rows' exact values
        substituted from a table) and advances the forward recursion. No ``[T, B, K N]``
        tensor is materialized."""
        T, B, D = x.shape
        K, N, KN = self.K, self.N, self.K * self.N
        dt = self.W.dtype
        if self.gauss.has_circular:
            return hmm.forward_tb(self(x, mask).view(T, B, K, N), lengths)
        xc, vis = self.prepare(x, mask)
        rows, part = self.partial(x.reshape(-1, D), mask.reshape(-1, D))
        table = torch.cat([torch.zeros(1, KN, dtype=dt, device=x.device), part], 0)  # row 0: unused
        slot = torch.zeros(T * B, dtype=torch.long, device=x.device)
        slot = slot.index_put((rows,), torch.arange(1, rows.shape[0] + 1, device=x.device)).view(T, B)
        vs = torch.zeros_like(xc[..., :1]) if vis is None else vis
        has_vis = vis is not None
        g, W, M, cut = self.gauss, self.W, self.M, self.cut

        def frame(x_t: Tensor, v_t: Tensor, s_t: Tensor) -> Tensor:
            full = mixture_block(x_t, v_t if has_vis else None, W, g.iu0, g.iu1, M, cut)
            return torch.where((s_t > 0).unsqueeze(-1), table.index_select(0, s_t), full).view(-1, K, N)

        return hmm.scan_frames(frame, [xc, vs, slot], (lengths - 1).unsqueeze(1)).to(dt)
