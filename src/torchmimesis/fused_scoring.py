"""Scoring without the emission tensor: mixture densities made block by block in time and
consumed by the forward pass as they come, with the parameter work cached per model.

:func:`torchmimesis.hmm.score` on complete data (no mask) with a banded transition matrix and
no gradient runs here. The result is that of ``gmm_log_prob`` followed by
``inference.log_likelihood``; what differs is what is computed and kept:

* The parameter work (float64 Cholesky factors of the ``C = K N M`` covariances, the quadratic
  weights ``W [F, C]`` of :mod:`torchmimesis.gaussian` with the log mixture weights folded into
  the constant feature, the band of ``log A``) lives in a :class:`ScoringModel`, built once per
  set of parameters: :func:`cached_scoring_model` keeps it on its owner (a ``ProtoSymbols``)
  and builds it again when a parameter tensor is replaced (``.to()``, assignment) or changed in
  place (its version counter moves).
* Frames are turned into quadratic features a block of frames at a time (``chunk_rows`` frames,
  or one frame of every sequence when the batch is larger), one matmul and the mixture
  logsumexp per block give that block's ``log_b``, and the forward recursion takes its steps
  on it while it is in cache. The ``[B, T, K, N]`` emission tensor is never built.
* A state that no model can occupy at frame ``t`` (with ``startprob`` and ``transmat`` zeros:
  a left-to-right model starting in its first state holds at most ``t + 1`` states at frame
  ``t``) needs no emission there: its forward variable is ``-inf`` whatever the emission.
  The weights' columns are ordered state-major (``[F, M, N, K]``), so the states a frame needs
  are a prefix ``n < width``; early frames use a narrower matmul (widths rounded up to quarters
  of ``N``, so a handful of weight matrices are ever sliced).

The forward pass is the in-place band recursion of :func:`torchmimesis.inference._band_loglik`
(``-inf`` carried as the most negative finite float ``lo``), laid out ``[B, N, K]``, the
frames' features built from one time-major copy ``[D, T, B]`` of the centred batch. With two
band terms (a left-to-right model with jumps of one state) a step is
``max + log(1 + exp(min - max))``, the larger term contributing exactly 1, with ``-inf``
carried as ``lo / 4`` so that no sum of two terms overflows: three passes fewer per step.
Overflowing densities (NaN or +inf) are noticed through one running sum on the device, read
once after the loop; the caller then scores the batch the unfused way, which names the cause.
"""
from __future__ import annotations

import math
from typing import Callable, Optional, Sequence

import torch
from torch import Tensor

from .checks import check_float_tensor
from .chunking import SCORING_BLOCK_FRAMES, SCORING_BLOCK_FRAMES_ACCELERATOR
from .gaussian import _LOG2PI, _chol_inverse, _features_t, _lse_slabs, _param_dtype, _quad_weights
from .transitions import _Trans, _cut, band_logsumexp

__all__ = ["ScoringModel", "cached_scoring_model"]


def _reach_widths(startprob: Tensor, transmat: Tensor) -> list:
    """``widths[t]``: one more than the highest state that some model can occupy at frame ``t``
    (``startprob [K, N]``, ``transmat [K, N, N]``), for the frames before every state can be
    occupied; later frames need all ``N``."""
    N = startprob.shape[-1]
    step = (transmat > 0).to(torch.float32)                                # [K, N, N]
    reach = (startprob > 0).to(torch.float32)                              # [K, N]
    idx = torch.arange(1, N + 1, device=startprob.device, dtype=torch.float32)
    widths = []
    for _ in range(N):   # a prefix that does not reach N within N frames is kept at that point
        w = int((reach.amax(0) * idx).amax())
        if w >= N:
            break
        widths.append(w)
        reach = (torch.bmm(reach[:, None], step)[:, 0] > 0).to(torch.float32)
    return widths


class ScoringModel:
    """The parameter work of scoring K stacked mixture HMMs, done once.

    Args:
        startprob ``[K, N]``, transmat ``[K, N, N]``, weights ``[K, N, M]``, means
        ``[K, N, M, D]``, covars ``[K, N, M, D, D]`` (the scoring covariances), all of one float
        dtype and device (validated parameters).

    ``usable`` is False when the fused pass does not apply (a dense transition matrix, or a
    parameter the unfused path would reject: it then raises the error).

    Raises:
        TypeError: a parameter that is not a float32 or float64 tensor.
        ValueError: a parameter with the wrong number of dimensions or a shape that does not
            match ``means``.
    """

    def __init__(self, startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor,
                 covars: Tensor):
        for name, t, nd, shp in (("startprob", startprob, 2, "[K, N]"),
                                 ("transmat", transmat, 3, "[K, N, N]"),
                                 ("weights", weights, 3, "[K, N, M]"),
                                 ("means", means, 4, "[K, N, M, D]"),
                                 ("covars", covars, 5, "[K, N, M, D, D]")):
            check_float_tensor(t, name, ndim=nd, shape=shp)
        K, N, M, D = means.shape
        for name, t, want in (("startprob", startprob, (K, N)), ("transmat", transmat, (K, N, N)),
                              ("weights", weights, (K, N, M)), ("covars", covars, (K, N, M, D, D))):
            if tuple(t.shape) != want:
                raise ValueError(f"{name} must have shape {list(want)} to match means "
                                 f"{list(means.shape)}, got {list(t.shape)}")
        self.shape = (K, N, M, D)
        self.dtype, self.device = means.dtype, means.device
        self.usable = False
        params = (startprob, transmat, weights, means, covars)
        if any(p.dtype != self.dtype or p.device != self.device for p in params):
            return
        op = _Trans(torch.log(transmat))  # the band first: a dense model costs one host read here
        if op.mode != "band":
            return
        ok = torch.stack([torch.isfinite(p).all() for p in params] + [(weights >= 0).all()]).all()
        if not bool(ok):                  # one host read for every check
            return
        pd = _param_dtype(self.dtype)
        C = K * N * M
        mu = means.reshape(C, D).to(pd)
        _, P, logdet = _chol_inverse(covars.reshape(C, D, D).to(pd), 0.0)
        centre = mu.mean(0)  # centring keeps the float32 quadratic form accurate
        W = _quad_weights(mu - centre, P, logdet + D * _LOG2PI)            # [F, C], (k, n, m)
        W[-1] += torch.log(weights.to(pd)).reshape(C)  # log weights on the constant feature
        # columns state-major, [F, M, N, K]: a frame's needed states are a prefix of each slab
        self._W = W.view(-1, K, N, M).permute(0, 3, 2, 1).contiguous()
        self._stages = {}
        self.centre = centre.to(self.dtype)
        self.live = bool((weights > 0).any(-1).all())  # every state has a component
        self.log_pi = torch.log(startprob).t().contiguous()                # [N, K]
        self.band = op.Dfw.permute(0, 2, 3, 1).contiguous()               # [W, 1, N, K]
        self.band_pair = self.band.clamp(min=0.25 * torch.finfo(self.dtype).min)
        self.dmin, self.dmax = op.dmin, op.dmax
        q = -(-N // 4)
        self.widths = [min(N, -(-w // q) * q) for w in _reach_widths(startprob, transmat)]
        self.usable = True

    def _weights(self, n: int) -> Tensor:
        """``[F, M * n * K]`` in the scoring dtype: the columns of states ``< n``."""
        if n not in self._stages:
            F_, M, _, K = self._W.shape
            self._stages[n] = self._W[:, :, :n].reshape(F_, M * n * K).to(self.dtype)
        return self._stages[n]

    def width(self, t: int) -> int:
        """States needed at frame ``t``: a prefix of this length."""
        return self.widths[t] if t < len(self.widths) else self.shape[1]

    def log_likelihood(self, x: Tensor, lengths: Optional[Tensor],
                       chunk_rows: Optional[int] = None) -> Optional[Tensor]:
        """``[B, K]`` log-likelihoods of complete frames ``x [B, T, D]`` (``lengths [B]`` or
        None), or None when a density overflowed somewhere (NaN or +inf: the unfused path
        then names the cause)."""
        K, N, M, D = self.shape
        B, T, _ = x.shape
        dtype, device = self.dtype, self.device
        if chunk_rows is None:
            chunk_rows = SCORING_BLOCK_FRAMES.get(device.type, SCORING_BLOCK_FRAMES_ACCELERATOR)
        lo = torch.finfo(dtype).min
        cut = _cut(dtype)
        Wd, dmin, dmax = self.band.shape[0], self.dmin, self.dmax
        if lengths is None:
            lengths = torch.full((B,), T, dtype=torch.long, device=device)
        last = (lengths - 1)[:, None]                                      # [B, 1]
        ends = set((lengths - 1).tolist())
        f = max(1, chunk_rows // B)                    # frames per block
        xt = (x - self.centre).permute(2, 1, 0).contiguous()             # [D, T, B]
        buf = torch.empty(B * min(f, T) * N * K, dtype=dtype, device=device)
        total = torch.zeros((), dtype=dtype, device=device)  # NaN / +inf anywhere shows here
        # two band terms (a left-to-right model with jumps of one state) take the two-term
        # step below, which carries -inf as S = lo / 4: any two such terms add up to a finite
        # float. The forward variable [B, N, K] lives in a padded buffer whose pad rows stay -inf.
        pair = Wd == 2 and self.live
        S = 0.25 * lo
        band = self.band_pair if pair else self.band
        ap = torch.full((B, N + Wd - 1, K), S if pair else lo, dtype=dtype, device=device)
        a = ap[:, dmax:dmax + N]
        ll = torch.zeros((B, K), dtype=dtype, device=device)
        C = None
        for t0 in range(0, T, f):
            t1 = min(T, t0 + f)
            n = max(self.width(t) for t in range(t0, t1))
            Wn = self._weights(n)
            cols = xt[:, t0:t1].reshape(D, -1)                 # [D, (t1 - t0) B], time-major
            R = cols.shape[1]
            lb = buf[:R * n * K].view(R, n * K)
            for s in range(0, R, chunk_rows):
                Z = _features_t(cols[:, s:s + chunk_rows]) @ Wn            # [r, M n K]
                if self.live:
                    _lse_slabs(Z.view(-1, M, n * K), lb[s:s + chunk_rows])
                else:
                    lb[s:s + chunk_rows] = _lse_slabs(Z.view(-1, M, n * K))
            total = total + lb.sum()
            lbv = lb.view(t1 - t0, B, n, K)
            for i, t in enumerate(range(t0, t1)):
                if t == 0:
                    a.copy_(self.log_pi)
                    a[:, :n].add_(lbv[i])
                    if pair:
                        a.clamp_(min=S)
                elif pair:
                    # logsumexp(y0, y1) = max + log(1 + exp(min - max)); every term >= lo / 2
                    y0 = ap[:, :N] + band[0]
                    y1 = ap[:, 1:] + band[1]
                    mx = torch.maximum(y0, y1)
                    d = torch.minimum(y0, y1, out=y0).sub_(mx).clamp_(min=-cut).exp_()
                    torch.add(d.add_(1.0).log_(), mx, out=a)
                    a[:, :n].add_(lbv[i])
                else:
                    band_logsumexp(ap, band, N, 1, lo, cut, out=a)
                    a[:, :n].add_(lbv[i])
                m = a.amax(1, keepdim=True).clamp_(min=lo)                 # [B, 1, K]
                a.sub_(m)
                C = m[:, 0].to(torch.float64) if C is None else C + m[:, 0]
                if t in ends:
                    ll = torch.where(last == t, torch.logsumexp(a, 1) + C.to(dtype), ll)
        tot = float(total)
        if math.isnan(tot) or tot == math.inf:
            return None
        return ll.masked_fill(ll <= 0.125 * lo, -math.inf)  # no path: the sentinel


def _key(sources: Sequence[Optional[Tensor]]):
    return tuple((t, t._version, t.data_ptr()) if t is not None else (None, 0, 0) for t in sources)


def cached_scoring_model(owner, sources: Sequence[Optional[Tensor]],
                         build: Callable[[], ScoringModel]) -> ScoringModel:
    """The :class:`ScoringModel` kept on ``owner``, or ``build()`` (kept) when one of the
    parameter tensors ``sources`` is another tensor, moved, or was changed in place since.

    The key holds the tensors themselves (so a freed one cannot be mistaken for a new one at
    the same address), their version counters and data pointers."""
    try:
        key = _key(sources)
    except RuntimeError:  # inference tensors have no version counter: nothing to cache on
        return build()
    hit = owner.__dict__.get("_scoring_model_cache")
    if hit is not None and len(hit[0]) == len(key) and all(
            a is b and va == vb and pa == pb for (a, va, pa), (b, vb, pb) in zip(hit[0], key)):
        return hit[1]
    model = build()
    owner.__dict__["_scoring_model_cache"] = (key, model)
    return model
