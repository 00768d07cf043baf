"""The scoring-only forward recursion of the exported recognizers (:class:`HMMForward`),
tensor-only: in place eagerly and in TorchScript, a ``scan`` in a ``torch.export`` graph, with
the same numbers as :func:`torchmimesis.inference.log_likelihood`.

Shapes: ``K`` HMMs of ``N`` states, ``B`` sequences of ``T`` frames; the forward variables are
``[B, K, N]``.
"""
from __future__ import annotations

import math
from typing import List, Optional, Tuple

import torch
from torch import Tensor, nn

from .inference import _lse, normalize_step, transition_band

__all__ = ["HMMForward"]


class HMMForward(nn.Module):
    """The scoring-only forward recursion of ``K`` HMMs on state log-emissions, tensor-only.

    Args:
        log_pi: ``[K, N]``; log_A: ``[K, N, N]``.
        band: ``(dmin, dmax)`` of a banded ``log_A`` (left-to-right models) or None (dense).

    ``forward(log_b [B, T, K, N], lengths [B]) -> [B, K]`` (and :meth:`forward_tb` on time-major
    ``[T, B, K, N]``), each sequence's log-likelihood read at its last frame (frames beyond
    ``lengths`` are ignored). The forward variables ``[B, K, N]`` are carried max-normalized and
    the log-normalizer summed in float64. Eagerly and in TorchScript the recursion runs in
    place, -inf carried as the most negative finite float (a band slab of -inf terms then
    needs no mask); a ``torch.export`` graph runs it as a ``scan`` of the out-of-place step.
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
        self.register_buffer("band", bw.transpose(1, 2).contiguous())  # [W, 1, K, N]
        self.lo = float(torch.finfo(log_A.dtype).min)
        self.cut = 80.0 if log_A.dtype == torch.float32 else 700.0

    def transition(self, a: Tensor) -> Tensor:
        """``[B, K, N] -> [B, K, N]``: one step of the transition (log space, exact at -inf)."""
        if self.dense:
            return _lse(a.unsqueeze(-1) + self.log_A, dim=-2)
        return transition_band(a, self.band, self.dmin, self.dmax)

    def start(self, lb0: Tensor) -> Tuple[Tensor, Tensor]:
        """First frame ``lb0 [B, K, N]``: ``(alpha_hat, log-normalizer [B, K] float64)``."""
        a, m = normalize_step(self.log_pi + lb0)
        return a, m.to(torch.float64)

    def step(self, a: Tensor, c: Tensor, lb_t: Tensor) -> Tuple[Tensor, Tensor]:
        a2, m = normalize_step(self.transition(a) + lb_t)
        return a2, c + m.to(torch.float64)

    def score(self, a: Tensor, c: Tensor) -> Tensor:
        """``log p(frames so far)`` ``[B, K]`` from a carried ``(alpha_hat, log-normalizer)``."""
        return _lse(a).to(torch.float64) + c

    def forward(self, log_b: Tensor, lengths: Tensor) -> Tensor:
        return self.forward_tb(log_b.transpose(0, 1), lengths)

    def forward_tb(self, lbt: Tensor, lengths: Tensor) -> Tensor:
        """``lbt [T, B, K, N]`` (any strides), ``lengths [B]`` -> ``[B, K]``."""
        last = (lengths - 1).unsqueeze(1)  # [B, 1]
        if torch.jit.is_scripting():
            ll = self._loop(lbt, last)
        elif torch.compiler.is_compiling():
            ll = self._scan(lbt, last)
        else:
            ll = self._loop(lbt, last)
        return ll.to(lbt.dtype)

    def _band_inplace(self, a: Tensor, lb_t: Tensor) -> Tensor:
        """One banded step ``logsumexp_i(a_i + log_A_ij) + lb_t`` on ``a [B, K, N]`` (entries
        >= ``lo``; ``a`` itself is not written), in place on its slabs."""
        N = a.shape[-1]
        ap = torch.nn.functional.pad(a, [self.dmax, -self.dmin], value=self.lo)
        ys = [ap[..., q:q + N] + self.band[q] for q in range(self.dmax - self.dmin + 1)]
        mx = ys[0]
        for y in ys[1:]:
            mx = torch.maximum(mx, y)
        mx = mx.clamp(min=self.lo)
        s = ys[0].sub_(mx).clamp_(min=-self.cut).exp_()
        for y in ys[1:]:
            s.add_(y.sub_(mx).clamp_(min=-self.cut).exp_())
        return s.log_().add_(mx).add_(lb_t)

    def start_lo(self, lb0: Tensor) -> Tuple[Tensor, Tensor]:
        """As :meth:`start`, -inf carried as ``lo``."""
        a = (self.log_pi + lb0).clamp(min=self.lo)
        m = a.amax(-1, keepdim=True)
        return a - m, m.squeeze(-1).to(torch.float64)

    def step_lo(self, a: Tensor, c: Tensor, lb_t: Tensor) -> Tuple[Tensor, Tensor]:
        """As :meth:`step`, -inf carried as ``lo`` (``a`` is not written)."""
        if self.dense:
            a = (_lse(a.unsqueeze(-1) + self.log_A, dim=-2) + lb_t).clamp(min=self.lo)
        else:
            a = self._band_inplace(a, lb_t)
        m = a.amax(-1, keepdim=True).clamp(min=self.lo)
        return a - m, c + m.squeeze(-1).to(torch.float64)

    def stream_step(self, a: Tensor, first: Tensor) -> Tensor:
        """The prediction ``logsumexp_i(a_i + log_A_ij)`` of ``a [B, K, N]`` (``log_pi`` where
        ``first [B, 1, 1]``) as one dense reduction over ``[B, K, N, N]`` (few graph nodes:
        the form for one frame of a few streams)."""
        return torch.where(first, self.log_pi, torch.logsumexp(a.unsqueeze(-1) + self.log_A, -2))

    def finish(self, a: Tensor, c: Tensor) -> Tensor:
        """The log-likelihood ``[B, K]`` (float64) of a carried state; -inf where no path explains
        the frames (the carried ``lo``)."""
        ll = torch.logsumexp(a, -1).to(torch.float64) + c
        return ll.masked_fill(ll <= 0.5 * self.lo, -math.inf)

    def _loop(self, lbt: Tensor, last: Tensor) -> Tensor:
        a, c = self.start_lo(lbt[0])
        ll = torch.where(last == 0, self.finish(a, c), torch.zeros_like(c))
        for t in range(1, lbt.shape[0]):
            a, c = self.step_lo(a, c, lbt[t])
            end = last == t
            if bool(end.any()):
                ll = torch.where(end, self.finish(a, c), ll)
        return ll

    @torch.jit.unused
    def scan_frames(self, frame, xs: List[Tensor], last: Tensor) -> Tensor:
        """The forward recursion as one ``scan`` (the ``torch.export`` form): ``frame(*inputs)``
        gives a frame's state log-emissions ``[B, K, N]`` from its slices of ``xs`` (each
        ``[T, ...]``); ``last [B, 1]`` the last frame of each sequence -> ``[B, K]`` float64.

        Each sequence's state stops changing after its last frame (so the likelihood is read
        once, at the end, instead of at every frame)."""
        from torch._higher_order_ops.scan import scan

        a, c = self.start_lo(frame(*[x[0] for x in xs]))
        # two padding frames: the scan then runs at least twice for every T >= 1 (a scan of
        # length 0 or 1 specializes the exported graph); frames past the end are never used
        xs1 = [torch.cat([x, x[:1], x[:1]], 0)[1:] for x in xs]
        ts = torch.arange(1, xs1[0].shape[0] + 1, device=a.device)

        def body(carry: List[Tensor], inp: List[Tensor]):
            a_, c_ = carry
            t = inp[-1]
            a2, c2 = self.step_lo(a_, c_, frame(*inp[:-1]))
            live = last >= t  # [B, 1]
            a2 = torch.where(live.unsqueeze(-1), a2, a_)
            c2 = torch.where(live, c2, c_)
            return (a2.contiguous(), c2.contiguous()), t.new_zeros(())

        (a, c), _ = scan(body, (a.contiguous(), c.contiguous()), xs1 + [ts])
        return self.finish(a, c)

    @torch.jit.unused
    def _scan(self, lbt: Tensor, last: Tensor) -> Tensor:
        return self.scan_frames(lambda lb_t: lb_t, [lbt], last)
