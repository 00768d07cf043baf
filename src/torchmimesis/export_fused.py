"""The joint recognizer's scorer without the emission tensor, tensor-only: the algorithm of
:mod:`torchmimesis.fused_scoring` (the library's eager scorer of complete data) in the form
the exported recognizers take.

:class:`FusedScores` scores ``x [B, T, D]`` against ``K`` banded mixture HMMs of ``N`` states,
``M`` components: a block of frames at a time is turned into quadratic features, one matrix
product and the mixture logsumexp give that block's state log-emissions, and the forward
recursion takes its steps on them while they are in cache; the ``[B, T, K N]`` emission
tensor is never built. What :mod:`torchmimesis.fused_scoring` works out per call is fixed at
construction here:

* the weight matrix with its columns state-major (``[F, M, N, K]``), so the states a frame
  needs are a prefix ``n < width`` of each mixture slot, one matrix per distinct width (the
  widths: :func:`~torchmimesis.fused_scoring._reach_widths` of the start and transition
  zeros, rounded up to quarters of ``N``), all in one buffer;
* the band of ``log A`` laid out for the ``[B, N, K]`` forward variable, and whether a step is
  the two-term one (``max + log(1 + exp(min - max))``, -inf carried as ``lo / 4``).

Partly observed frames take the recognizer's masked path (:meth:`MixtureEmissions.partial`:
their exact marginals, grouped by mask), computed before the recursion; a frame with such rows
has them substituted into its block. Frames past a sequence's length count as fully observed
zeros and are never read.

Eagerly and in TorchScript the frames go through in blocks of ``max(1, 1024 // B)`` frames
(1024 rows, 65536 on a GPU) with in-place steps; a ``torch.export`` graph (dynamic ``B`` and
``T``) holds one ``scan`` per run of frames of one width, each step scoring one frame of every
sequence, the input padded by frames that are never read so that every run exists whatever
``T``.
"""
from __future__ import annotations

import math
from typing import List, Tuple

import torch
from torch import Tensor, nn

from .export_forward import HMMForward
from .export_kernels import MixtureEmissions
from .export_mixture import _quad_features_into
from .recognizer_base import _check_frames

__all__ = ["FusedScores", "NoFusedScores", "fused_applies"]


def fused_applies(emit: MixtureEmissions, hmm: HMMForward) -> bool:
    """Whether :class:`FusedScores` takes these emissions and recursion: a banded transition
    matrix, no wrapped (longitude) dims and no visibility evidence."""
    return not hmm.dense and not emit.gauss.has_circular and not emit.has_visibility


def _frame_widths(log_pi: Tensor, log_A: Tensor) -> List[int]:
    """The states frame ``t`` needs (a prefix), for the frames before every state can be
    occupied, rounded up to quarters of ``N``."""
    from .fused_scoring import _reach_widths
    N = log_pi.shape[-1]
    q = -(-N // 4)
    reach = _reach_widths(torch.isfinite(log_pi).to(torch.float32), torch.isfinite(log_A).to(torch.float32))
    return [min(N, -(-w // q) * q) for w in reach]


def _mixture_lse_into(Z: Tensor, out: Tensor, cut: float) -> None:
    """Mixture logsumexp of ``Z [r, M, c]`` (M slabs, in place on ``Z``) into ``out [r, c]``, each
    term's exponent clamped at ``-cut`` (the maximum by pairs of slabs: faster than a reduction
    over the middle dim)."""
    M = Z.shape[1]
    if M == 1:
        out.copy_(Z[:, 0])
        return
    m = torch.maximum(Z[:, 0], Z[:, 1])
    for j in range(2, M):
        torch.maximum(m, Z[:, j], out=m)
    e = Z.sub_(m.unsqueeze(1)).clamp_(min=-cut).exp_()
    torch.add(e[:, 0], e[:, 1], out=out)
    for j in range(2, M):
        out.add_(e[:, j])
    out.log_().add_(m)


def _mixture_lse(Z: Tensor, cut: float) -> Tensor:
    """Mixture logsumexp of ``Z [r, M, c]`` (in place on ``Z``) -> ``[r, c]``, as
    :func:`_mixture_lse_into` computes it, each operation a fresh tensor or in place (the form a
    ``torch.export`` graph keeps)."""
    M = Z.shape[1]
    if M == 1:
        return Z[:, 0]
    m = torch.maximum(Z[:, 0], Z[:, 1])
    for j in range(2, M):
        m = torch.maximum(m, Z[:, j])
    e = Z.sub_(m.unsqueeze(1)).clamp_(min=-cut).exp_()
    lb = e[:, 0] + e[:, 1]
    for j in range(2, M):
        lb.add_(e[:, j])
    return lb.log_().add_(m)


def _band_step_into(ap: Tensor, a: Tensor, ys: List[Tensor], band: Tensor, pair: bool, lo: float,
                   cut: float) -> None:
    """The band transition of the padded forward variable ``ap [B, N + Wd - 1, K]`` into its
    window ``a [B, N, K]``, in place: ``band [Wd, 1, N, K]`` the band of ``log A``, ``ys``: ``Wd``
    scratch tensors of ``a``'s shape, ``pair``: the two-term step (every term ``>= lo / 2``),
    ``lo`` the dtype's lowest value, exponents clamped at ``-cut``."""
    N = a.shape[1]
    n_band = band.shape[0]
    for q in range(n_band):
        torch.add(ap[:, q:q + N], band[q], out=ys[q])
    if pair:
        # logsumexp(y0, y1) = max + log(1 + exp(min - max)); every term >= lo / 2
        y0, y1 = ys[0], ys[1]
        mx = torch.maximum(y0, y1, out=a)
        d = torch.minimum(y0, y1, out=y0).sub_(mx).clamp_(min=-cut).exp_().log1p_()
        a.add_(d)
        return
    if n_band == 1:
        a.copy_(ys[0])
        return
    mx = torch.maximum(ys[0], ys[1], out=a)
    for y in ys[2:]:
        torch.maximum(mx, y, out=mx)
    mx.clamp_(min=lo)
    s = ys[0].sub_(mx).clamp_(min=-cut).exp_()
    for y in ys[1:]:
        s.add_(y.sub_(mx).clamp_(min=-cut).exp_())
    a.add_(s.log_())


def _band_advance(a: Tensor, lb: Tensor, band: Tensor, dmax: int, pair: bool, lo: float, cut: float) -> Tensor:
    """One step of the forward variable ``a [B, N, K]`` (not written) with the frame's
    log-emissions ``lb [B, N, K]`` (written) -> ``[B, N, K]``: the band transition of
    :func:`_band_step_into` (``dmax`` the band's largest offset) with fresh tensors, in place where
    it can be (the form a ``torch.export`` graph keeps)."""
    B, N, K = a.shape
    n_band = band.shape[0]
    S = 0.25 * lo if pair else lo
    parts = []
    if dmax > 0:
        parts.append(torch.full((B, dmax, K), S, dtype=a.dtype, device=a.device))
    parts.append(a)
    if n_band - 1 - dmax > 0:
        parts.append(torch.full((B, n_band - 1 - dmax, K), S, dtype=a.dtype, device=a.device))
    ap = torch.cat(parts, 1)
    ys = [ap[:, q:q + N] + band[q] for q in range(n_band)]
    if n_band == 1:
        return ys[0].add_(lb)
    mx = torch.maximum(ys[0], ys[1])
    for y in ys[2:]:
        mx = torch.maximum(mx, y)
    if pair:
        # the two terms less their maximum: one is 0, so their sum is min - max exactly
        d = ys[0].sub_(mx).add_(ys[1].sub_(mx)).clamp_(min=-cut).exp_().log1p_()
        return d.add_(mx).add_(lb)
    mx = mx.clamp_(min=lo)
    s = ys[0].sub_(mx).clamp_(min=-cut).exp_()
    for y in ys[1:]:
        s.add_(y.sub_(mx).clamp_(min=-cut).exp_())
    return s.log_().add_(mx).add_(lb)


class NoFusedScores(nn.Module):
    """The stand-in of :class:`FusedScores` in a recognizer whose models it does not take (a
    module of the same signature, for TorchScript); never called."""

    def forward(self, x: Tensor, mask: Tensor, lengths: Tensor) -> Tensor:
        raise ValueError("the fused scorer does not take these models (a dense transition matrix, wrapped "
                         "dims or visibility evidence)")


class FusedScores(nn.Module):
    """Whole-sequence scores of banded mixture HMMs without the emission tensor.

    Args:
        emit: the :class:`MixtureEmissions` of the ``K N M`` components (no wrapped dims, no
            visibility evidence); kept as a submodule for its masked path.
        hmm: the banded :class:`HMMForward` of the ``K`` models.

    ``forward(x [B, T, D], mask [B, T, D] bool, lengths [B] long) -> [B, K]``, equal to the
    forward pass of ``hmm`` on the state log-emissions of ``emit`` (the inputs' shapes checked
    by the caller).

    Raises:
        TypeError: ``emit`` or ``hmm`` of the wrong type.
        ValueError: a dense ``hmm``, wrapped dims or visibility evidence in ``emit``, or ``emit``
            and ``hmm`` of different sizes.
    """

    def __init__(self, emit: MixtureEmissions, hmm: HMMForward):
        if not isinstance(emit, MixtureEmissions):
            raise TypeError(f"emit must be a MixtureEmissions, got {type(emit).__name__}")
        if not isinstance(hmm, HMMForward):
            raise TypeError(f"hmm must be an HMMForward, got {type(hmm).__name__}")
        if not fused_applies(emit, hmm):
            raise ValueError("emit and hmm must have a banded transition matrix, no wrapped dims and no "
                             "visibility evidence")
        K, N, M = emit.K, emit.N, emit.M
        if tuple(hmm.log_pi.shape) != (K, N):
            raise ValueError(f"hmm must have K = {K} models of N = {N} states to match emit, got "
                             f"{list(hmm.log_pi.shape)}")
        super().__init__()
        self.emit = emit
        self.K, self.N, self.M = K, N, M
        W = emit.W  # [F, M K N], columns (m, k, n)
        F_ = W.shape[0]
        self.D = emit.gauss.D
        Wnk = W.view(F_, M, K, N).permute(0, 1, 3, 2)  # [F, M, N, K]
        widths = _frame_widths(hmm.log_pi, hmm.log_A)
        stages: List[int] = []
        for n in widths + [N]:
            if n not in stages:
                stages.append(n)
        # one [F, cols] block per width, its columns padded with zeros to a multiple of 16 (the
        # matrix product runs markedly faster on such rows), all in one flat buffer
        blocks = []
        where: List[Tuple[int, int]] = []
        off = 0
        for n in stages:
            C = M * n * K
            cols = -(-C // 16) * 16
            blk = torch.zeros(F_, cols, dtype=W.dtype, device=W.device)
            blk[:, :C] = Wnk[:, :, :n].reshape(F_, C)
            blocks.append(blk.reshape(-1))
            where.append((off, cols))
            off += F_ * cols
        self.register_buffer("Wflat", torch.cat(blocks))
        self.n_features = F_
        #: per frame before every state can be occupied: its width, its block's offset and columns
        self.widths: List[int] = widths
        self.offsets: List[int] = [where[stages.index(n)][0] for n in widths]
        self.columns: List[int] = [where[stages.index(n)][1] for n in widths]
        self.full_offset, self.full_columns = where[stages.index(N)]
        self.register_buffer("centre", emit.gauss.centre.clone())
        self.register_buffer("iu0", emit.gauss.iu0.clone())
        self.register_buffer("iu1", emit.gauss.iu1.clone())
        dt = W.dtype
        self.lo = float(torch.finfo(dt).min)
        self.cut = 80.0 if dt == torch.float32 else 700.0
        band = hmm.band.permute(0, 1, 3, 2).to(dt)  # [Wd, 1, N, K]
        self.n_band = band.shape[0]
        self.dmax = hmm.dmax
        self.pair = self.n_band == 2
        if self.pair:  # -inf as lo / 4: the sum of two terms stays finite
            band = band.clamp(min=0.25 * self.lo)
        self.register_buffer("band", band.contiguous())
        self.register_buffer("log_pi", hmm.log_pi.to(dt).t().contiguous())  # [N, K]

    # ------------------------------------------------------------------ shared
    def _fill(self) -> float:
        """The stand-in of -inf in the forward variable."""
        return 0.25 * self.lo if self.pair else self.lo

    def _inputs(self, x: Tensor, mask: Tensor, lengths: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(xc [T, B, D], rows [r], part [r, N, K], keep [T, B, D])``: the centred frames
        time-major (hidden entries and padding zeroed), the partly observed rows (time-major
        indices ``t B + b``) and their state log-emissions, state-major."""
        T = x.shape[1]
        pad = (torch.arange(T, device=x.device).unsqueeze(0) >= lengths.unsqueeze(1)).unsqueeze(-1)  # [B, T, 1]
        keep = (mask | pad).transpose(0, 1)
        ok = (mask & ~pad).transpose(0, 1)
        dt = self.Wflat.dtype
        xt = x.transpose(0, 1)
        xc = torch.where(ok, xt, torch.zeros((), dtype=x.dtype, device=x.device)).to(dt) - self.centre
        D = self.D
        rows, part = self.emit.partial(xt.reshape(-1, D), keep.reshape(-1, D))
        part = part.view(-1, self.K, self.N).transpose(1, 2)
        return xc, rows, part, keep

    @torch.jit.unused
    def _check_eager(self, x: Tensor, mask: Tensor, lengths: Tensor) -> None:
        """Eagerly: a ValueError naming the input (a graph checks its inputs itself)."""
        if x.dim() != 3 or x.shape[2] != self.D:
            raise ValueError(f"x must have shape [B, T, D] with D = {self.D}, got {list(x.shape)}")
        if tuple(mask.shape) != tuple(x.shape):
            raise ValueError(f"mask must have the shape of x {list(x.shape)}, got {list(mask.shape)}")
        if lengths.dim() != 1 or lengths.shape[0] != x.shape[0]:
            raise ValueError(f"lengths must have shape [B] with B = {x.shape[0]}, got {list(lengths.shape)}")

    def _finish(self, ll: Tensor) -> Tensor:
        return ll.masked_fill(ll <= 0.125 * self.lo, -math.inf).to(self.Wflat.dtype)

    def forward(self, x: Tensor, mask: Tensor, lengths: Tensor) -> Tensor:
        if not torch.jit.is_scripting() and not torch.compiler.is_compiling():
            self._check_eager(x, mask, lengths)
        _check_frames(x, mask, lengths, self.D)
        if torch.jit.is_scripting():
            return self._loop(x, mask, lengths)
        if torch.compiler.is_compiling():
            return self._graph(x, mask, lengths)
        return self._loop(x, mask, lengths)

    # ------------------------------------------------------------------ eager and TorchScript
    def _stage(self, t: int) -> Tuple[int, int, int]:
        """``(n, offset, columns)`` of frame ``t``: its width and its weights' block."""
        if t < len(self.widths):
            return self.widths[t], self.offsets[t], self.columns[t]
        return self.N, self.full_offset, self.full_columns

    def _weights(self, off: int, cols: int) -> Tensor:
        return self.Wflat[off:off + self.n_features * cols].view(self.n_features, cols)

    def _loop(self, x: Tensor, mask: Tensor, lengths: Tensor) -> Tensor:
        B, T, D = x.shape
        K, N, M = self.K, self.N, self.M
        dt, dev = self.Wflat.dtype, x.device
        xc, rows, part, _ = self._inputs(x, mask, lengths)
        xt = xc.permute(2, 0, 1).contiguous()  # [D, T, B]
        r_t = torch.div(rows, B, rounding_mode="floor")
        r_b = rows - r_t * B
        n_part: List[int] = torch.bincount(r_t, minlength=T).tolist()
        ends: List[int] = torch.zeros(T, dtype=torch.long, device=dev).index_fill_(
            0, (lengths - 1).clamp(min=0, max=T - 1), 1).tolist()
        last = (lengths - 1).unsqueeze(1)  # [B, 1]
        chunk = 65536 if x.is_cuda else 1024
        f = max(1, chunk // B)  # frames per block
        R0 = B * min(f, T)
        phi = torch.empty(self.n_features, R0, dtype=dt, device=dev)
        zbuf = torch.empty(min(R0, chunk) * self.full_columns, dtype=dt, device=dev)
        buf = torch.empty(R0 * N * K, dtype=dt, device=dev)
        S = self._fill()
        ap = torch.full((B, N + self.n_band - 1, K), S, dtype=dt, device=dev)
        a = ap[:, self.dmax:self.dmax + N]
        ys = [torch.empty(B, N, K, dtype=dt, device=dev) for q in range(self.n_band)]
        C = torch.zeros(B, K, dtype=torch.float64, device=dev)
        ll = torch.zeros(B, K, dtype=torch.float64, device=dev)
        po = 0
        for t0 in range(0, T, f):
            t1 = min(T, t0 + f)
            n, off, cols = self._stage(t0)
            for t in range(t0 + 1, t1):
                n_t, off_t, cols_t = self._stage(t)
                if n_t > n:
                    n, off, cols = n_t, off_t, cols_t
            Wn = self._weights(off, cols)
            xb = xt[:, t0:t1].reshape(D, -1)  # [D, (t1 - t0) B], time-major
            R = xb.shape[1]
            ph = phi[:, :R]
            _quad_features_into(xb, ph)
            lb = buf[:R * n * K].view(R, n * K)
            for s in range(0, R, chunk):
                r = min(chunk, R - s)
                Z = torch.mm(ph[:, s:s + r].t(), Wn, out=zbuf[:r * cols].view(r, cols))
                _mixture_lse_into(Z[:, :M * n * K].view(r, M, n * K), lb[s:s + r], self.cut)
            lbv = lb.view(t1 - t0, B, n, K)
            for t in range(t0, t1):
                lb_t = lbv[t - t0]
                c = n_part[t]
                if c > 0:  # the frame's partly observed rows: their exact marginals
                    lb_t.index_copy_(0, r_b[po:po + c], part[po:po + c, :n])
                    po += c
                if t == 0:
                    a.copy_(self.log_pi)
                    a[:, :n].add_(lb_t)
                    a.clamp_(min=S)
                else:
                    _band_step_into(ap, a, ys, self.band, self.pair, self.lo, self.cut)
                    a[:, :n].add_(lb_t)
                m = a.amax(1, keepdim=True).clamp_(min=self.lo)  # [B, 1, K]
                a.sub_(m)
                C.add_(m.squeeze(1).to(torch.float64))
                if ends[t] > 0:
                    ll = torch.where(last == t, torch.logsumexp(a, 1).to(torch.float64) + C, ll)
        return self._finish(ll)

    # ------------------------------------------------------------------ torch.export
    @torch.jit.unused
    def _frame(self, x_t: Tensor, s_t: Tensor, table: Tensor, n: int, off: int, cols: int) -> Tensor:
        """One frame of every sequence, ``x_t [B, D]`` centred, ``s_t [B]`` its rows' slots in
        ``table [r + 1, N, K]`` (0: fully observed) -> ``[B, N, K]`` (states ``>= n`` zero).
        In place where it can be (the exported program keeps in-place operations, and a fresh
        tensor per operation costs more than the operation on rows of this size)."""
        B = x_t.shape[0]
        K, N, M = self.K, self.N, self.M
        xt = x_t.t().contiguous()  # [D, B]
        phi = torch.cat([xt.index_select(0, self.iu0) * xt.index_select(0, self.iu1), xt,
                         torch.ones(1, B, dtype=xt.dtype, device=xt.device)], 0)
        Z = torch.mm(phi.t(), self._weights(off, cols))[:, :M * n * K].view(B, M, n * K)
        lb = _mixture_lse(Z, self.cut).view(B, n, K)
        lb = torch.where((s_t > 0).view(B, 1, 1), table.index_select(0, s_t)[:, :n], lb)
        if n < N:
            lb = torch.cat([lb, torch.zeros(B, N - n, K, dtype=lb.dtype, device=lb.device)], 1)
        return lb

    @torch.jit.unused
    def _graph_step(self, a: Tensor, c: Tensor, x_t: Tensor, s_t: Tensor, t: Tensor, table: Tensor,
                    last: Tensor, n: int, off: int, cols: int) -> Tuple[Tensor, Tensor]:
        """Frame ``t`` into the carried ``(a [B, N, K], c [B, K] float64)``; a sequence's state
        stops at its last frame (``last [B, 1]``)."""
        a2 = _band_advance(a, self._frame(x_t, s_t, table, n, off, cols), self.band, self.dmax, self.pair,
                          self.lo, self.cut)
        m = a2.amax(1, keepdim=True).clamp_(min=self.lo)
        live = last >= t  # [B, 1]
        return (torch.where(live.unsqueeze(-1), a2.sub_(m), a),
                torch.where(live, c + m.squeeze(1).to(torch.float64), c))

    @torch.jit.unused
    def _graph(self, x: Tensor, mask: Tensor, lengths: Tensor) -> Tensor:
        from torch._higher_order_ops.scan import scan

        B, T, D = x.shape
        K, N = self.K, self.N
        dt, dev = self.Wflat.dtype, x.device
        xc, rows, part, _ = self._inputs(x, mask, lengths)
        table = torch.cat([torch.zeros(1, N, K, dtype=dt, device=dev), part.to(dt)], 0)  # row 0: unused
        slot = torch.zeros(T * B, dtype=torch.long, device=dev)
        slot = slot.index_put((rows,), torch.arange(1, rows.shape[0] + 1, device=dev)).view(T, B)
        nw = len(self.widths)
        t0 = max(nw, 1)  # the first frame of the scan
        # the first t0 frames (unrolled) and the rest (the scan), each padded with frames that
        # are never read: the unrolled ones exist whatever T, the scan runs at least twice
        # (a scan of length 0 or 1 would specialize the graph)
        # (sizes written so that the graph's shape checks hold for every T >= 1)
        xp = torch.cat([xc, torch.zeros(t0, B, D, dtype=dt, device=dev)], 0)  # [T + t0, B, D]
        sp = torch.cat([slot, torch.zeros(t0, B, dtype=torch.long, device=dev)], 0)
        head_x, head_s = xp[:t0], sp[:t0]
        tail_t = torch.arange(torch.sym_max(T - t0, 0) + 2, device=dev) + t0  # frame numbers
        at = tail_t.clamp(max=T + t0 - 1)
        tail_x, tail_s = xp.index_select(0, at), sp.index_select(0, at)
        last = (lengths - 1).unsqueeze(1)  # [B, 1]
        S = self._fill()
        n0, off0, cols0 = self._stage(0)
        a = self._frame(head_x[0], head_s[0], table, n0, off0, cols0).add_(self.log_pi).clamp_(min=S)
        m = a.amax(1, keepdim=True).clamp_(min=self.lo)
        a = a.sub_(m)
        c = m.squeeze(1).to(torch.float64)
        # the frames before every state can be occupied, unrolled at their widths (one scan
        # per width would trace one body several times, which specializes B); then one scan
        for t in range(1, nw):
            n, off, cols = self._stage(t)
            a, c = self._graph_step(a, c, head_x[t], head_s[t], torch.full((), t, dtype=torch.long, device=dev),
                                    table, last, n, off, cols)
        N_, full, full_cols = self.N, self.full_offset, self.full_columns

        def body(carry: List[Tensor], inp: List[Tensor]):
            x_t, s_t, t = inp
            a2, c2 = self._graph_step(carry[0], carry[1], x_t, s_t, t, table, last, N_, full, full_cols)
            return (a2.contiguous(), c2.contiguous()), t.new_zeros(())

        (a, c), _ = scan(body, (a.contiguous(), c.contiguous()), [tail_x, tail_s, tail_t])
        ll = torch.logsumexp(a, 1).to(torch.float64) + c
        return self._finish(ll)
