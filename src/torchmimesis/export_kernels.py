"""Tensor-only building blocks of the exported recognizers: masked Gaussian scoring, the forward
recursion over a whole sequence, the camera model and the in-graph view conversion.

Everything here runs under ``torch.export`` (no Python branch on a tensor's values; the time loop
is a ``scan``) and under TorchScript (the time loop is a plain loop), and gives the same numbers
as the library's eager stages (:class:`~torchmimesis.gaussian.GaussianScorer`,
:func:`~torchmimesis.inference.log_likelihood`, :func:`~torchmimesis.camera.project_points`,
the unscented view conversion of :mod:`torchmimesis.convert`).

Shapes: ``R`` rows (frames), ``G = K * N * M`` Gaussians of ``D`` dims, ``K`` symbols of ``N``
states, ``B`` sequences of ``T`` frames, ``S`` sigma points.

Missing dimensions are marginalized exactly. A fully observed frame costs one row of a matrix
product (the quadratic form as a linear map of the frame's features
``[x_i x_j (i <= j), x_i, 1]``). A partly observed frame needs the precision's hidden block:
eagerly and in TorchScript the frames are grouped by their mask (one small Cholesky per distinct
mask, as the library's scorer does); in a ``torch.export`` graph, which cannot loop over a
data-dependent number of groups, each partly observed frame gets its own factorization of the
embedded hidden block ``H P H + (I - H)`` (``O(G D^3)`` work and ``O(G D^2)`` memory per such
frame).
"""
from __future__ import annotations

import math
from typing import List, Optional, Tuple

import torch
from torch import Tensor, nn

from .inference import _lse, normalize_step, transition_band, transition_dense

__all__ = ["MaskedGaussians", "HMMForward", "pixels_to_features", "project", "wrap_angle", "quad_weights",
           "features", "residuals", "partial_embedded", "partial_grouped", "partial_rows"]

_LOG2PI = math.log(2.0 * math.pi)


def wrap_angle(a: Tensor) -> Tensor:
    """Angles wrapped into ``[-pi, pi)`` (any shape)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def quad_weights(mu: Tensor, P: Tensor, logdet: Tensor, iu0: Tensor, iu1: Tensor, log2pi: float) -> Tuple[Tensor, Tensor]:
    """``(Wq [..., F, G], centre [..., D])`` with ``phi(x - centre) @ Wq`` the log-density of a
    fully observed frame under each Gaussian (``mu [..., G, D]``, ``P [..., G, D, D]``,
    ``logdet [..., G]``; ``phi`` the features ``[x_i x_j (i <= j), x_i, 1]``)."""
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
    ones = torch.ones(xc.shape[:-1], dtype=xc.dtype, device=xc.device).unsqueeze(-1)
    return torch.cat([xc.index_select(-1, iu0) * xc.index_select(-1, iu1), xc, ones], dim=-1)


def residuals(x: Tensor, m: Tensor, mu: Tensor, circular: Optional[Tensor]) -> Tensor:
    """``x, m [R, D]``, ``mu [R or 1, G, D]`` -> ``[R, G, D]`` residuals of the observed dims (0
    where hidden), longitudes (``circular [D]``) wrapped into ``[-pi, pi)``."""
    r = x.unsqueeze(1) - mu
    if circular is not None:
        r = torch.where(circular, wrap_angle(r), r)
    return torch.where(m.unsqueeze(1), r, torch.zeros_like(r))


def partial_embedded(x: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor,
                     circular: Optional[Tensor], log2pi: float, per_row: bool = False) -> Tensor:
    """Log-densities of partly observed rows, one factorization of the embedded hidden block
    ``H P H + (I - H)`` per row and Gaussian (graph-friendly): ``x, m [R, D]`` with
    ``mu [R or 1, G, D]``, ``P [R or 1, G, D, D]``, ``logdet [R or 1, G]`` (``per_row``: one set
    of Gaussians per row) -> ``[R, G]``."""
    # one fully observed stand-in row, dropped at the end, so the graph never factorizes an
    # empty batch (its size is data-dependent and may be zero)
    x = torch.cat([x, torch.zeros(1, x.shape[1], dtype=x.dtype, device=x.device)], 0)
    m = torch.cat([m, torch.ones(1, m.shape[1], dtype=m.dtype, device=m.device)], 0)
    if per_row:
        G, D = P.shape[1], P.shape[2]
        eye = torch.eye(D, dtype=P.dtype, device=P.device).expand(1, G, D, D)
        mu = torch.cat([mu, torch.zeros(1, G, D, dtype=mu.dtype, device=mu.device)], 0)
        P = torch.cat([P, eye], 0)
        logdet = torch.cat([logdet, torch.zeros(1, G, dtype=logdet.dtype, device=logdet.device)], 0)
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
    return torch.where(n_obs > 0, val, torch.zeros_like(val))[:-1]


def partial_grouped(x: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor,
                    circular: Optional[Tensor], log2pi: float) -> Tensor:
    """As :func:`partial_embedded` for one set of Gaussians (``mu [1, G, D]``, ``P [1, G, D, D]``,
    ``logdet [1, G]``), the rows grouped by their mask: one small Cholesky of the hidden block
    per distinct mask (loops, so eager and TorchScript only): ``[R, G]``."""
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


def partial_rows(x: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor,
                 circular: Optional[Tensor], log2pi: float) -> Tensor:
    """:func:`partial_grouped` eagerly and in TorchScript, :func:`partial_embedded` in a
    ``torch.export`` graph (which cannot loop over the distinct masks)."""
    if torch.jit.is_scripting():
        return partial_grouped(x, m, mu, P, logdet, circular, log2pi)
    if torch.compiler.is_compiling():
        return partial_embedded(x, m, mu, P, logdet, circular, log2pi)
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


class HMMForward(nn.Module):
    """The scoring-only forward recursion of ``K`` HMMs on state log-emissions, tensor-only.

    Args:
        log_pi: ``[K, N]``; log_A: ``[K, N, N]``.
        band: ``(dmin, dmax)`` of a banded ``log_A`` (left-to-right models) or None (dense).

    ``forward(log_b [B, T, K, N], lengths [B]) -> [B, K]``, each sequence's log-likelihood read
    at its last frame (frames beyond ``lengths`` are ignored). The forward variables are carried
    max-normalized and the log-normalizer summed in float64.
    """

    def __init__(self, log_pi: Tensor, log_A: Tensor, band: Optional[Tuple[int, int]]):
        super().__init__()
        from .inference import band_weights
        self.register_buffer("log_pi", log_pi.clone())
        self.register_buffer("log_A", log_A.clone())
        self.dense = band is None
        self.dmin = 0 if band is None else int(band[0])
        self.dmax = 0 if band is None else int(band[1])
        bw = band_weights(log_A, self.dmin, self.dmax) if band is not None else log_A[None, :, None, :1]
        self.register_buffer("band", bw)

    def transition(self, a: Tensor) -> Tensor:
        """``[K, B, N] -> [K, B, N]``: one step of the transition (log space)."""
        if self.dense:
            return transition_dense(a, self.log_A)
        return transition_band(a, self.band, self.dmin, self.dmax)

    def start(self, lb0: Tensor) -> Tuple[Tensor, Tensor]:
        """First frame ``lb0 [K, B, N]``: ``(alpha_hat, log-normalizer [K, B] float64)``."""
        a, m = normalize_step(self.log_pi.unsqueeze(1) + lb0)
        return a, m.to(torch.float64)

    def step(self, a: Tensor, c: Tensor, lb_t: Tensor) -> Tuple[Tensor, Tensor]:
        a2, m = normalize_step(self.transition(a) + lb_t)
        return a2, c + m.to(torch.float64)

    def score(self, a: Tensor, c: Tensor) -> Tensor:
        """``log p(frames so far)`` ``[K, B]`` from a carried ``(alpha_hat, log-normalizer)``."""
        return _lse(a).to(torch.float64) + c

    def forward(self, log_b: Tensor, lengths: Tensor) -> Tensor:
        lb = log_b.permute(1, 2, 0, 3).contiguous()  # [T, K, B, N]
        a, c = self.start(lb[0])
        last = (lengths - 1).unsqueeze(0)  # [1, B]
        ll = torch.where(last == 0, self.score(a, c), torch.zeros_like(c))
        if torch.jit.is_scripting():
            ll = self._loop(lb, a, c, ll, last)
        else:
            ll = self._scan(lb, a, c, ll, last) if torch.compiler.is_compiling() else self._loop(lb, a, c, ll, last)
        return ll.transpose(0, 1).to(log_b.dtype)

    def _loop(self, lb: Tensor, a: Tensor, c: Tensor, ll: Tensor, last: Tensor) -> Tensor:
        for t in range(1, lb.shape[0]):
            a, c = self.step(a, c, lb[t])
            ll = torch.where(last == t, self.score(a, c), ll)
        return ll

    @torch.jit.unused
    def _scan(self, lb: Tensor, a: Tensor, c: Tensor, ll: Tensor, last: Tensor) -> Tensor:
        from torch._higher_order_ops.scan import scan

        # two padding frames: the scan then runs at least twice for every T >= 1 (a scan of
        # length 0 or 1 specializes the exported graph); frames past the end are never read
        pad = torch.zeros_like(lb[:1])
        xs = torch.cat([lb, pad, pad], 0)[1:]
        ts = torch.arange(1, xs.shape[0] + 1, device=lb.device)

        def body(carry: List[Tensor], inp: List[Tensor]):
            a_, c_, ll_ = carry
            lb_t, t = inp
            a_, c_ = self.step(a_, c_, lb_t)
            ll_ = torch.where(last == t, self.score(a_, c_), ll_)
            return (a_.contiguous(), c_.contiguous(), ll_.contiguous()), t.new_zeros(())

        (_, _, ll), _ = scan(body, (a.contiguous(), c.contiguous(), ll.contiguous()), (xs, ts))
        return ll


# ----------------------------------------------------------------------------- camera
def project(p: Tensor, focal: Tensor, pixel_size: Tensor, center: Tensor, kappa: Tensor) -> Tensor:
    """Eq 2-4: ``p [..., 3]`` camera-frame points -> distorted pixels ``[..., 2]`` (NaN outside
    the camera's domain), as :func:`torchmimesis.camera.project_points` with ``check=False``."""
    z = p[..., 2]
    front = z > 0
    zs = torch.where(front, z, torch.ones_like(z))
    dxy = focal * p[..., :2] / zs.unsqueeze(-1)
    r2 = (dxy * dxy).sum(-1)
    disc = 1 - 4 * kappa * r2
    ok = front & (disc >= 0)
    q = torch.sqrt(torch.where(ok, disc, torch.ones_like(disc)))
    uv = 2 * dxy / ((1 + q).unsqueeze(-1) * pixel_size) + center
    return torch.where(ok.unsqueeze(-1), uv, torch.full_like(uv, float("nan")))


def _backproject(uv: Tensor, focal: Tensor, pixel_size: Tensor, center: Tensor, kappa: Tensor) -> Tensor:
    """Eq 5-7: pixels ``[..., 2]`` -> rays ``[..., 3]`` on the plane z = focal."""
    t = (uv - center) * pixel_size
    den = 1 + kappa * (t * t).sum(-1)
    ok = den > 0
    den = torch.where(ok, den, torch.ones_like(den))
    dxy = t / den.unsqueeze(-1)
    dxy = torch.where(ok.unsqueeze(-1), dxy, torch.full_like(dxy, float("nan")))
    f = focal.expand(dxy.shape[:-1]).to(dxy.dtype)
    return torch.cat([dxy, f.unsqueeze(-1)], dim=-1)


def pixels_to_features(uv: Tensor, visible: Tensor, strategy: str, focal: Tensor, pixel_size: Tensor,
                       center: Tensor, kappa: Tensor) -> Tuple[Tensor, Tensor]:
    """Marker pixels in a strategy's scored space, as :func:`torchmimesis.view.observation_features`
    followed by the view model's selection (rho dropped in Strategy II).

    Args:
        uv: ``[..., K, 2]`` pixels (anything where hidden); visible: bool ``[..., K]``.
        strategy: "I" (pixels), "II" (``(theta, phi)`` of eq 8 per marker) or "ray" (``(x/z, y/z)``).

    Returns:
        ``(x [..., 2K], mask [..., 2K])``; hidden entries are 0 and masked.
    """
    vis = visible.unsqueeze(-1)
    dt = focal.dtype
    uv0 = torch.where(vis, uv.to(dt), torch.zeros_like(uv, dtype=dt))
    if strategy == "I":
        x = uv0
    else:
        uv0 = torch.where(vis, uv0, center.expand(uv0.shape))
        rays = _backproject(uv0, focal, pixel_size, center, kappa)
        if strategy == "II":
            rx, ry, rz = rays[..., 0], rays[..., 1], rays[..., 2]
            x = torch.stack([torch.atan2(ry, rx), torch.atan2(torch.sqrt(rx * rx + ry * ry), rz)], -1)
        else:
            x = rays[..., :2] / rays[..., 2:3]
    m = vis.expand(x.shape)
    x = torch.where(m, x, torch.zeros_like(x))
    return x.flatten(-2), m.flatten(-2)
