"""The transition step of an HMM in log space, as an operator on ``[K, B, N]`` log-vectors.

``K`` models of ``N`` states share one shape; ``log_A [K, N, N]`` holds
``log_A[k, i, j] = log P(j | i)``. One step forward is ``logsumexp_i(a[k, b, i] + log_A[k, i, j])``,
one step backward ``logsumexp_j(log_A[k, i, j] + v[k, b, j])``, Viterbi's step the same with max.

Kernels (:class:`_Trans`, picked from the finite pattern of ``log_A``):
  * "band" (left-to-right models: ``log_A`` is -inf outside ``dmin <= j - i <= dmax`` with band
    width ``W <= N / 2``): a logsumexp over ``W`` shifted copies, ``O(K B N W)`` per step, exact
    at any dynamic range;
  * "dense" (ergodic models): the max-shifted matrix product ``log(exp(a - max a) @ exp(log_A))
    + max a``, one ``bmm`` per step. It is exact except where the product fell below
    ``N exp(-cut) / eps`` for a reachable state (the likely states cannot reach a state the data
    will need). Such a step is not repaired in place: :meth:`_Trans.fw` and :meth:`_Trans.bw`
    also return a ``[K, B]`` bool of the rows ``(k, b)`` where the step may be inexact, read by
    nobody during the time loop. The recursions OR it over time and, after the loop, rerun the
    flagged rows with the exact logsumexp kernel (:meth:`_Trans.exact`), so the loop reads
    nothing back to the host (no per-frame GPU synchronisation) and a row never flagged has had
    only exact steps. A model whose every transition probability is at least ``N exp(-cut) /
    eps`` can never be flagged (the most likely state alone keeps each sum above the bound) and
    skips the check entirely;
  * "exact": ``logsumexp`` over ``[K, B, N, N]`` (:func:`transition_dense`), the redo of the
    flagged rows.

Tensor-only kernels (for modules exported with ``torch.export`` or TorchScript, where no Python
branch may depend on a tensor's values): :func:`band_offsets` / :func:`band_weights` (computed
once, from the model), :func:`transition_band` and :func:`transition_dense` (one exact step
each) and :func:`normalize_step` (the max-normalization that keeps carried forward variables
O(1)).

Exponents that cannot matter are floored before ``exp``: float32 ``exp`` of arguments below about
-87 (denormal results) is ~40x slower on CPU.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from .checks import check_float_tensor

__all__ = ["KERNELS", "band_offsets", "band_weights", "transition_band", "transition_dense",
           "normalize_step"]


def _safe_log(s: Tensor) -> Tensor:
    """log(s) with log(0) = -inf and, under autograd, a zero (not NaN) gradient there."""
    if not s.requires_grad:
        return torch.log(s)
    pos = s > 0
    return torch.where(pos, torch.log(torch.where(pos, s, torch.ones_like(s))),
                       torch.full_like(s, -math.inf))


def _shift(a: Tensor, dim: int = -1) -> Tensor:
    """Max of ``a`` over ``dim`` (kept, detached), 0 where the slice is all -inf."""
    return a.detach().amax(dim, keepdim=True).nan_to_num(nan=0.0, neginf=0.0)


def _cut(dtype: torch.dtype) -> float:
    """Most negative exponent worth evaluating: below it ``exp`` is negligible next to 1 and
    hits the very slow denormal/underflow path of the CPU (about 40x slower on a typical x86 CPU)."""
    return 700.0 if dtype == torch.float64 else 80.0


def band_logsumexp(ap: Tensor, band, n: int, dim: int, lo: float, cut: float,
                   out: Optional[Tensor] = None) -> Tensor:
    """One step of the band recursion: ``logsumexp_q (ap.narrow(dim, q, n) + band[q])`` over the
    ``len(band)`` diagonals, in place on its temporaries (no autograd), written into ``out`` when
    given. ``ap`` is the padded forward variable, ``lo`` the most negative finite float standing
    for -inf (every slab's shift is at least ``lo``), ``cut`` the floor of the exponents."""
    ys = [ap.narrow(dim, q, n) + band[q] for q in range(len(band))]
    mx = ys[0]
    for y in ys[1:]:
        mx = torch.maximum(mx, y)
    mx = mx.clamp_(min=lo)
    s = ys[0].sub_(mx).clamp_(min=-cut).exp_()
    for y in ys[1:]:
        s = s.add_(y.sub_(mx).clamp_(min=-cut).exp_())
    s = s.log_()
    return s.add_(mx) if out is None else torch.add(s, mx, out=out)


def _expc(z: Tensor) -> Tensor:
    """``exp(max(z, -cut))``: exact to ``exp(-cut)`` absolute, never denormal."""
    return torch.exp(z.clamp(min=-_cut(z.dtype)))


def _exp0(z: Tensor) -> Tensor:
    """``exp(z)`` with every ``z < -cut`` (and -inf) giving exactly 0, on the fast path."""
    c = _cut(z.dtype)
    return torch.exp(z.clamp(min=-c)).masked_fill(z < -c, 0.0)


def _lse(x: Tensor, dim: int = -1) -> Tensor:
    """logsumexp with -inf for all -inf slices and finite (zero) gradients there.

    The max term contributes exactly 1 to the shifted sum, so flooring the other exponents at
    ``-cut`` changes the result by less than the float epsilon.
    """
    m_raw = x.detach().amax(dim)
    m = m_raw.nan_to_num(nan=0.0, neginf=0.0)
    out = torch.log(_expc(x - m.unsqueeze(dim)).sum(dim)) + m
    return out.masked_fill(m_raw == -math.inf, -math.inf)


KERNELS = ("band", "dense")


def _check_kernel(kernel: Optional[str]) -> None:
    if kernel is not None and kernel not in KERNELS:
        raise ValueError(f"kernel must be None (automatic), 'band' or 'dense', got {kernel!r}")


class _Trans:
    """The transition step ``log_A [K, N, N]`` as an operator on ``[K, B, N]`` log-vectors.

    ``fw`` and ``bw`` return ``(step, need)``: the step ``[K, B, N]`` and ``need``, ``None`` when
    the step is exact, else a bool ``[K, B]`` that is True where the row may be inexact (the
    dense kernel's underflow; see the module docstring). ``checks`` says whether ``need`` can
    ever be a tensor; ``exact(kk)`` is the exact operator on the models ``kk``.
    """

    def __init__(self, log_A: Tensor, kernel: Optional[str] = None):
        K, N, _ = log_A.shape
        self.log_A = log_A
        self.N = N
        self.checks = False
        if kernel == "exact":
            self.mode = "exact"
            return
        fin = torch.isfinite(log_A).any(0)  # [N, N]
        ii, jj = fin.nonzero(as_tuple=True)
        offs = sorted(set((jj - ii).tolist())) or [0]
        width = max(max(offs), 0) - min(min(offs), 0) + 1
        mode = kernel or ("band" if width * 2 <= N else "dense")
        self.mode = mode
        dev = log_A.device
        ninf = torch.full((), -math.inf, dtype=log_A.dtype, device=dev)
        if mode == "band":
            # offsets d = j - i in [dmin, dmax] (0 included); W = band width
            self.dmin, self.dmax = min(min(offs), 0), max(max(offs), 0)
            W = self.W = self.dmax - self.dmin + 1
            q = torch.arange(W, device=dev)
            ar = torch.arange(N, device=dev)
            # forward window q of destination j holds source i = j - dmax + q
            i_f = ar[:, None] - self.dmax + q[None, :]
            ok_f = (i_f >= 0) & (i_f < N)
            self.Dfw = torch.where(ok_f, log_A[:, i_f.clamp(0, N - 1), ar[:, None].expand(N, W)], ninf)
            # backward window q of source i holds destination j = i + dmin + q
            j_b = ar[:, None] + self.dmin + q[None, :]
            ok_b = (j_b >= 0) & (j_b < N)
            self.Dbw = torch.where(ok_b, log_A[:, ar[:, None].expand(N, W), j_b.clamp(0, N - 1)], ninf)
            self.Dfw = self.Dfw.permute(2, 0, 1).unsqueeze(2).contiguous()  # [W, K, 1, N]
            self.Dbw = self.Dbw.permute(2, 0, 1).unsqueeze(2).contiguous()
            self.i_f = i_f.clamp(0, N - 1)  # [N, W] source of each (j, q)
            self.j_b = j_b.clamp(0, N - 1)  # [N, W] destination of each (i, q)
        else:
            self.A = torch.exp(log_A)
            # below this a sum of the product may have lost more than eps to the exponent floor
            self.thresh = N * math.exp(-_cut(log_A.dtype)) / torch.finfo(log_A.dtype).eps
            # the max-shifted state contributes exp(0) * A[i, j] to every sum: with every
            # A[i, j] >= thresh no sum of a live row falls below the bound
            self.checks = not bool((self.A >= self.thresh).all())
            finite = torch.isfinite(log_A)
            # 0/1 reachability, needed only by the check and only when some transition is impossible
            self.reach = None if not self.checks or bool(finite.all()) else finite.to(log_A.dtype)

    def exact(self, kk: Tensor) -> "_Trans":
        """The exact (logsumexp) operator on the models ``kk [R]``: ``log_A[kk] [R, N, N]``."""
        return _Trans(self.log_A[kk], "exact")

    # -- band helpers: W slabs [..., N] (a loop over the band, each slab a contiguous op)
    def _slabs_fw(self, a: Tensor):
        """Slab q: ``a[..., j - dmax + q] + log_A[j - dmax + q, j]`` (-inf outside)."""
        ap = F.pad(a, (self.dmax, -self.dmin), value=-math.inf)
        N = self.N
        return [ap[..., q:q + N] + self.Dfw[q] for q in range(self.W)]

    def _slabs_bw(self, v: Tensor):
        """Slab q: ``log_A[i, i + dmin + q] + v[..., i + dmin + q]`` (-inf outside)."""
        vp = F.pad(v, (-self.dmin, self.dmax), value=-math.inf)
        N = self.N
        return [vp[..., q:q + N] + self.Dbw[q] for q in range(self.W)]

    @staticmethod
    def _lse_slabs(ys) -> Tensor:
        m_raw = ys[0].detach()
        for y in ys[1:]:
            m_raw = torch.maximum(m_raw, y.detach())
        m = m_raw.nan_to_num(nan=0.0, neginf=0.0)
        s = _expc(ys[0] - m)
        for y in ys[1:]:
            s = s + _expc(y - m)
        return (torch.log(s) + m).masked_fill(m_raw == -math.inf, -math.inf)

    # -- operators
    def fw(self, a: Tensor) -> Tuple[Tensor, Optional[Tensor]]:
        """``logsumexp_i(a[k, b, i] + log_A[k, i, j])`` -> ``([K, B, N], need)``."""
        if self.mode == "band":
            return self._lse_slabs(self._slabs_fw(a)), None
        if self.mode == "exact":
            return transition_dense(a, self.log_A), None
        return self._dense(a, transpose=False)

    def bw(self, v: Tensor) -> Tuple[Tensor, Optional[Tensor]]:
        """``logsumexp_j(log_A[k, i, j] + v[k, b, j])`` -> ``([K, B, N], need)``."""
        if self.mode == "band":
            return self._lse_slabs(self._slabs_bw(v)), None
        if self.mode == "exact":
            return transition_dense(v, self.log_A.transpose(1, 2)), None
        return self._dense(v, transpose=True)

    def xi_terms(self, a: Tensor, v: Tensor) -> Tensor:
        """Band kernel: ``exp(a_i + log_A_ij + v_j)`` summed over the leading (time) axis of
        ``a, v [c, K, B, N]``, returned as ``[K, B, N, N]``."""
        e = torch.stack([_exp0(a + y).sum(0) for y in self._slabs_bw(v)], -1)  # [K, B, N, W]
        K, B, N, W = e.shape
        out = torch.zeros((K, B, N, N), dtype=e.dtype, device=e.device)
        return out.scatter_add(-1, self.j_b.expand(K, B, N, W), e)

    def _dense(self, a: Tensor, transpose: bool) -> Tuple[Tensor, Optional[Tensor]]:
        M = self.A.transpose(1, 2) if transpose else self.A
        m_raw = a.detach().amax(-1, keepdim=True)  # [K, B, 1], -inf for a row with no mass
        m = m_raw.nan_to_num(nan=0.0, neginf=0.0)
        # exponents floored at -cut (fast path): each adds at most exp(-cut) * A_ij to a sum;
        # adding the raw max keeps a row with no mass at -inf
        s = torch.bmm(_expc(a - m), M)
        out = _safe_log(s) + m_raw
        if not self.checks:
            return out, None
        low = s.detach() < self.thresh
        if self.reach is None:  # every transition possible: each state of a live row is reachable
            return out, low.any(-1) & (m_raw[..., 0] > -math.inf)
        # reachable: some finite a_i with a finite transition (a 0/1 matmul); the floor gives the
        # others a small positive sum, but their probability is exactly 0
        reach = self.reach.transpose(1, 2) if transpose else self.reach
        reachable = torch.bmm(torch.isfinite(a.detach()).to(s.dtype), reach) > 0
        return out.masked_fill(~reachable, -math.inf), (low & reachable).any(-1)


# ----------------------------------------------------------------------------- tensor-only kernels
def band_offsets(log_A: Tensor) -> Optional[Tuple[int, int]]:
    """``(dmin, dmax)``: the diagonals ``dmin <= j - i <= dmax`` (0 included) that hold every
    finite entry of ``log_A [K, N, N]``, when that band is at most ``N / 2`` wide; else ``None``
    (the dense kernel is the faster one)."""
    check_float_tensor(log_A, "log_A", ndim=3, shape="[K, N, N]")
    N = log_A.shape[-1]
    ii, jj = torch.isfinite(log_A).any(0).nonzero(as_tuple=True)
    offs = (jj - ii).tolist() or [0]
    dmin, dmax = min(min(offs), 0), max(max(offs), 0)
    return (dmin, dmax) if (dmax - dmin + 1) * 2 <= N else None


def band_weights(log_A: Tensor, dmin: int, dmax: int) -> Tensor:
    """``[W, K, 1, N]`` with slab ``q`` holding ``log_A[k, j - dmax + q, j]`` (-inf outside the
    matrix), ``W = dmax - dmin + 1``: the operand of :func:`transition_band`."""
    check_float_tensor(log_A, "log_A", ndim=3, shape="[K, N, N]")
    N = log_A.shape[-1]
    W = dmax - dmin + 1
    ar = torch.arange(N, device=log_A.device)
    i_f = ar[:, None] - dmax + torch.arange(W, device=log_A.device)[None, :]  # [N(j), W]
    ok = (i_f >= 0) & (i_f < N)
    ninf = torch.full((), -math.inf, dtype=log_A.dtype, device=log_A.device)
    D = torch.where(ok, log_A[:, i_f.clamp(0, N - 1), ar[:, None].expand(N, W)], ninf)  # [K, N, W]
    return D.permute(2, 0, 1).unsqueeze(2).contiguous()


def transition_band(a: Tensor, band: Tensor, dmin: int, dmax: int) -> Tensor:
    """``logsumexp_i(a[k, b, i] + log_A[k, i, j])`` for a banded ``log_A`` given as
    ``band = band_weights(log_A, dmin, dmax) [W, K, 1, N]``; ``a [K, B, N] -> [K, B, N]``.
    Exact, tensor-only (the band is a static property of the model)."""
    N = a.shape[-1]
    ap = F.pad(a, (dmax, -dmin), value=-math.inf)
    y = ap[..., 0:N] + band[0]
    m_raw = y
    ys = [y]
    for q in range(1, dmax - dmin + 1):
        y = ap[..., q:q + N] + band[q]
        ys.append(y)
        m_raw = torch.maximum(m_raw, y)
    m = torch.where(m_raw == -math.inf, torch.zeros_like(m_raw), m_raw).detach()
    c = _cut(a.dtype)
    s = torch.exp((ys[0] - m).clamp(min=-c))
    for y in ys[1:]:
        s = s + torch.exp((y - m).clamp(min=-c))
    return (torch.log(s) + m).masked_fill(m_raw == -math.inf, -math.inf)


def transition_dense(a: Tensor, log_A: Tensor) -> Tensor:
    """``logsumexp_i(a[k, b, i] + log_A[k, i, j])``: ``a [K, B, N]``, ``log_A [K, N, N]`` ->
    ``[K, B, N]``; exact at any dynamic range, tensor-only (``O(K B N^2)`` memory)."""
    return _lse(a.unsqueeze(-1) + log_A.unsqueeze(1), dim=-2)


def normalize_step(a: Tensor) -> Tuple[Tensor, Tensor]:
    """``(a - m, m)`` with ``m [K, B]`` the max of ``a [K, B, N]`` over states (0 where every
    state is -inf): the carried forward variable stays O(1) and ``m`` is added to the running
    log-normalizer."""
    m = _shift(a)
    return a - m, m.squeeze(-1)

