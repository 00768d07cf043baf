"""Pure HMM inference on log-emission tensors: forward, backward, posteriors, Viterbi.

Every function works on a batch of ``B`` sequences scored against ``K`` HMMs of ``N`` states at
once (the ``K`` proto-symbols share one shape), in log space throughout (never scaled alpha),
with per-sequence ``lengths`` for padded batches.

Shapes:
    log_b   ``[B, T, K, N]``  log p(x_t | state n of model k), one entry per frame.
    log_pi  ``[K, N]``        log initial-state probabilities.
    log_A   ``[K, N, N]``     log transition probabilities, ``log_A[k, i, j] = log P(j | i)``.
    lengths ``[B]``           integer lengths in ``[1, T]``; ``None`` means every sequence has ``T``.

Padding: frames ``t >= lengths[b]`` are ignored (their ``log_b`` may hold anything, NaN included);
``log_alpha``, ``log_beta`` and ``log_gamma`` are ``-inf`` there and Viterbi paths are ``-1``.
The log-likelihood of sequence ``b`` is read at its own last frame ``lengths[b] - 1``.

Precision: alpha and beta are carried max-normalized (an O(1) log-vector per step plus a
running shift, summed in float64), so float32 posteriors stay exact at T = 10,000, where the
absolute log-alpha values reach 1e5 and float32 resolves only ~0.01.

Speed: the time loop is sequential, but each step is one batched op over ``B, K, N``, with one
of two exact kernels picked from the finite pattern of ``log_A``:
  * banded (left-to-right models: ``log_A`` is -inf outside ``dmin <= j - i <= dmax`` with band
    width ``W <= N / 2``): a logsumexp over ``W`` shifted copies, O(K B N W) per step;
  * dense (ergodic models): the max-shifted matrix product ``log(exp(a - max a) @ exp(log_A)) +
    max a``, one ``bmm`` per step. Where that product underflows for a reachable state (the likely
    states cannot reach a state the data will need) the entry is recomputed with the exact
    logsumexp, so the result always equals the logsumexp recursion.
The kernel can also be chosen explicitly (``kernel="band"`` / ``"dense"``; both are exact).

Tensor-only kernels (for modules that are exported with ``torch.export`` or TorchScript, where
no Python branch may depend on a tensor's values): :func:`band_offsets` / :func:`band_weights`
(computed once, from the model), :func:`transition_band` and :func:`transition_dense` (one
exact transition step each, the dense one a plain logsumexp over ``[K, B, N, N]``) and
:func:`normalize_step` (the max-normalization that keeps carried forward variables O(1)).
:func:`log_likelihood` is the scoring-only forward pass: it keeps one ``[K, B, N]`` row instead
of the whole alpha tensor. Viterbi is the max-plus recursion on the same kernels. Expected
transition counts need no time loop: each
``exp(alpha_t(i) + log_A(i, j) + log_b_{t+1}(j) + beta_{t+1}(j) - loglik)`` is a probability,
summed over time in chunks (banded) or as one ``bmm`` over time (dense, with an exact per-row
fallback). Exponents that cannot matter are floored before ``exp``: float32 ``exp`` of
arguments below about -87 (denormal results) is ~40x slower on CPU.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from .checks import LengthsLike, check_lengths

__all__ = ["forward", "backward", "log_likelihood", "posteriors", "viterbi", "check_lengths", "KERNELS",
           "band_offsets", "band_weights", "transition_band", "transition_dense", "normalize_step"]


# ----------------------------------------------------------------------------- checks
def _check_float(name: str, t, ndim: int) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
    if t.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(t.shape)}")


def _check_model(log_b: Tensor, log_pi: Optional[Tensor], log_A: Tensor) -> Tuple[int, int, int, int]:
    _check_float("log_b", log_b, 4)
    B, T, K, N = log_b.shape
    if T < 1:
        raise ValueError(f"log_b must have at least one frame, got shape {tuple(log_b.shape)}")
    _check_float("log_A", log_A, 3)
    if tuple(log_A.shape) != (K, N, N):
        raise ValueError(f"log_A must have shape [K, N, N] = [{K}, {N}, {N}] to match log_b, "
                         f"got {tuple(log_A.shape)}")
    params = [("log_A", log_A)]
    if log_pi is not None:
        _check_float("log_pi", log_pi, 2)
        if tuple(log_pi.shape) != (K, N):
            raise ValueError(f"log_pi must have shape [K, N] = [{K}, {N}] to match log_b, "
                             f"got {tuple(log_pi.shape)}")
        params.append(("log_pi", log_pi))
    for name, p in params:
        if p.dtype != log_b.dtype:
            raise TypeError(f"{name} has dtype {p.dtype} but log_b has {log_b.dtype}")
        if p.device != log_b.device:
            raise ValueError(f"{name} is on {p.device} but log_b is on {log_b.device}")
        if torch.isnan(p).any() or (p == math.inf).any():
            raise ValueError(f"{name} contains NaN or +inf")
    return B, T, K, N


def _check_values(log_b: Tensor, lengths: LengthsLike) -> Tuple[Tensor, Tensor, bool]:
    """``(lengths [B], valid [B, T], padding_bad)``: a ValueError for NaN or +inf in ``log_b``
    on a frame inside lengths; ``padding_bad`` when padding holds such values."""
    B, T, K, N = log_b.shape
    lengths = check_lengths(lengths, B, T, log_b.device)
    valid = torch.arange(T, device=log_b.device)[None, :] < lengths[:, None]  # [B, T]
    total = log_b.detach().sum()  # one pass: NaN or +inf anywhere shows up here
    bad_anywhere = bool(torch.isnan(total) | (total == math.inf))
    if bad_anywhere:
        bad = torch.isnan(log_b) | (log_b == math.inf)
        if bool((bad & valid[:, :, None, None]).any()):
            raise ValueError("log_b contains NaN or +inf on a frame inside lengths")
    return lengths, valid, bad_anywhere


def _prepare(log_b: Tensor, lengths: LengthsLike):
    """Checks ``log_b`` on valid frames, zeroes padding; returns (lb [T, K, B, N], lengths, valid [B, T])."""
    lengths, valid, bad = _check_values(log_b, lengths)
    zero = torch.zeros((), dtype=log_b.dtype, device=log_b.device)
    if bad:
        log_b = torch.where(torch.isnan(log_b) | (log_b == math.inf), zero, log_b)
    if not bool(valid.all()):
        log_b = torch.where(valid[:, :, None, None], log_b, zero)
    lb = log_b.permute(1, 2, 0, 3).contiguous()  # [T, K, B, N]
    return lb, lengths, valid


# ----------------------------------------------------------------------------- kernels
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
    """The transition step ``log_A`` as an operator on ``[K, B, N]`` log-vectors.

    Two exact kernels:
      * "band": log_A is -inf outside a band of diagonals ``dmin <= j - i <= dmax`` of width
        ``W <= N / 2`` (left-to-right models with a maximum jump): each step is a logsumexp over
        ``W`` shifted views, ``O(K B N W)`` work, exact at any dynamic range.
      * "dense": the max-shifted matrix product ``log(exp(a - max a) @ exp(log_A)) + max a``
        (one bmm), with an exact logsumexp recomputation of the step wherever the product
        underflowed for a reachable state.
    """

    def __init__(self, log_A: Tensor, kernel: Optional[str] = None):
        K, N, _ = log_A.shape
        self.log_A = log_A
        self.N = N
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
            self.reach = torch.isfinite(log_A).to(log_A.dtype)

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
    def fw(self, a: Tensor) -> Tensor:
        """``logsumexp_i(a[k, b, i] + log_A[k, i, j])`` -> ``[K, B, N]``."""
        if self.mode == "band":
            return self._lse_slabs(self._slabs_fw(a))
        return self._dense(a, transpose=False)

    def bw(self, v: Tensor) -> Tensor:
        """``logsumexp_j(log_A[k, i, j] + v[k, b, j])`` -> ``[K, B, N]``."""
        if self.mode == "band":
            return self._lse_slabs(self._slabs_bw(v))
        return self._dense(v, transpose=True)

    def vit(self, delta: Tensor) -> Tuple[Tensor, Tensor]:
        """``max_i(delta_i + log_A[i, j])`` and the argmax ``i`` (lowest index on ties)."""
        if self.mode == "band":
            ys = self._slabs_fw(delta)  # q ascending = source ascending
            best = ys[0]
            q = torch.zeros(best.shape, dtype=torch.long, device=delta.device)
            for k, y in enumerate(ys[1:], 1):
                better = y > best
                best = torch.where(better, y, best)
                q = torch.where(better, torch.full_like(q, k), q)
            src = torch.arange(self.N, device=delta.device) - self.dmax + q
            return best, src
        scores = delta.unsqueeze(-1) + self.log_A.unsqueeze(1)  # [K, B, N(from), N(to)]
        return scores.max(dim=-2)

    def xi_terms(self, a: Tensor, v: Tensor) -> Tensor:
        """``exp(a_i + log_A_ij + v_j)`` summed over the leading (time) axis of ``a, v [c, K, B, N]``,
        returned as ``[K, B, N, N]``."""
        if self.mode == "band":
            e = torch.stack([_exp0(a + y).sum(0) for y in self._slabs_bw(v)], -1)  # [K, B, N, W]
            K, B, N, W = e.shape
            out = torch.zeros((K, B, N, N), dtype=e.dtype, device=e.device)
            return out.scatter_add(-1, self.j_b.expand(K, B, N, W), e)
        lx = a.unsqueeze(-1) + self.log_A[None, :, None] + v.unsqueeze(-2)  # [c, K, B, N, N]
        return _exp0(lx).sum(0)

    def xi_chunk_cost(self) -> int:
        return self.W if self.mode == "band" else self.N

    def _dense(self, a: Tensor, transpose: bool) -> Tensor:
        M = self.A.transpose(1, 2) if transpose else self.A
        m = _shift(a)
        # exponents floored at -cut (fast path): each adds at most exp(-cut) * A_ij to a sum
        s = torch.bmm(_expc(a - m), M)
        out = _safe_log(s) + m
        # below thresh the floor (or true underflow) may matter: redo those entries exactly
        thresh = self.N * math.exp(-_cut(s.dtype)) / torch.finfo(s.dtype).eps
        low = s.detach() < thresh
        if bool(low.any()):
            # reachable: some finite a_i with a finite transition (a 0/1 matmul)
            reach = self.reach.transpose(1, 2) if transpose else self.reach
            reachable = torch.bmm(torch.isfinite(a.detach()).to(s.dtype), reach) > 0
            out = out.masked_fill(low & ~reachable, -math.inf)
            redo = low & reachable
            if bool(redo.any()):
                lm = self.log_A.transpose(1, 2) if transpose else self.log_A
                exact = _lse(a.unsqueeze(-1) + lm.unsqueeze(1), dim=-2)  # [K, B, N]
                out = torch.where(redo, exact, out)
        return out


# ----------------------------------------------------------------------------- tensor-only kernels
def band_offsets(log_A: Tensor) -> Optional[Tuple[int, int]]:
    """``(dmin, dmax)``: the diagonals ``dmin <= j - i <= dmax`` (0 included) that hold every
    finite entry of ``log_A [K, N, N]``, when that band is at most ``N / 2`` wide; else ``None``
    (the dense kernel is the faster one)."""
    _check_float("log_A", log_A, 3)
    N = log_A.shape[-1]
    ii, jj = torch.isfinite(log_A).any(0).nonzero(as_tuple=True)
    offs = (jj - ii).tolist() or [0]
    dmin, dmax = min(min(offs), 0), max(max(offs), 0)
    return (dmin, dmax) if (dmax - dmin + 1) * 2 <= N else None


def band_weights(log_A: Tensor, dmin: int, dmax: int) -> Tensor:
    """``[W, K, 1, N]`` with slab ``q`` holding ``log_A[k, j - dmax + q, j]`` (-inf outside the
    matrix), ``W = dmax - dmin + 1``: the operand of :func:`transition_band`."""
    _check_float("log_A", log_A, 3)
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


# ----------------------------------------------------------------------------- recursions
def _acc_dtype(dtype):
    return torch.float64 if dtype in (torch.float16, torch.bfloat16, torch.float32) else dtype


def _forward_hat(lb: Tensor, log_pi: Tensor, log_A: Tensor, op: Optional[_Trans] = None):
    """Max-normalized forward pass on ``lb [T, K, B, N]``.

    Returns ``alpha_hat [T, K, B, N]`` (each row's max is 0, or all -inf) and the per-step
    shifts ``m [T, K, B]`` so that ``log_alpha_t = alpha_hat_t + sum_{s <= t} m_s``. Keeping
    alpha_hat O(1) is what keeps float32 posteriors exact at T = 10,000 (absolute log-alpha
    values reach 1e5 there, where float32 resolves only ~0.01).
    """
    op = op or _Trans(log_A)
    a = log_pi.unsqueeze(1) + lb[0]
    m = _shift(a)
    a = a - m
    hats, shifts = [a], [m.squeeze(-1)]
    for t in range(1, lb.shape[0]):
        a = op.fw(a) + lb[t]
        m = _shift(a)
        a = a - m
        hats.append(a)
        shifts.append(m.squeeze(-1))
    return torch.stack(hats, 0), torch.stack(shifts, 0)


def _backward_hat(lb: Tensor, log_A: Tensor, lengths: Tensor, op: Optional[_Trans] = None):
    """Max-normalized backward pass: ``log_beta_t = beta_hat_t + sum_{s >= t} S_s``.

    Returns ``beta_hat [T, K, B, N]`` (0 at and after each sequence's last frame) and ``S [T, K, B]``
    (0 at and after the last frame).
    """
    T, K, B, N = lb.shape
    op = op or _Trans(log_A)
    zero = torch.zeros((), dtype=lb.dtype, device=lb.device)
    at_end = (torch.arange(T, device=lb.device)[:, None] >= (lengths - 1)[None, :])  # [T, B]
    bt = torch.zeros((K, B, N), dtype=lb.dtype, device=lb.device)
    hats, shifts = [bt], [torch.zeros((K, B), dtype=lb.dtype, device=lb.device)]
    for t in range(T - 2, -1, -1):
        raw = op.bw(lb[t + 1] + bt)
        S = _shift(raw)
        end = at_end[t][None, :, None]
        bt = torch.where(end, zero, raw - S)
        hats.append(bt)
        shifts.append(torch.where(end, zero, S).squeeze(-1))
    hats.reverse()
    shifts.reverse()
    return torch.stack(hats, 0), torch.stack(shifts, 0)


def _cumsum(x: Tensor, dim: int, reverse: bool = False) -> Tensor:
    acc = x.to(_acc_dtype(x.dtype))
    if reverse:
        acc = acc.flip(dim).cumsum(dim).flip(dim)
    else:
        acc = acc.cumsum(dim)
    return acc.to(x.dtype)


# ----------------------------------------------------------------------------- public API
def _forward_loglik(lb: Tensor, log_pi: Tensor, log_A: Tensor, lengths: Tensor,
                    op: _Trans) -> Tensor:
    """Scoring-only forward pass on ``lb [T, K, B, N]``: keeps one ``[K, B, N]`` row, reads each
    sequence's loglik at its last frame. Returns ``[B, K]``. Differentiable (the general path)."""
    T = lb.shape[0]
    last = (lengths - 1)[None, :]  # [1, B]
    ends = set((lengths - 1).tolist())  # frames where some sequence ends
    a = log_pi.unsqueeze(1) + lb[0]
    m = _shift(a)
    a = a - m
    C = m.squeeze(-1).to(_acc_dtype(a.dtype))  # [K, B] running sum of shifts
    ll = torch.zeros(C.shape, dtype=a.dtype, device=a.device)
    if 0 in ends:
        ll = torch.where(last == 0, _lse(a) + C.to(a.dtype), ll)
    for t in range(1, T):
        a = op.fw(a) + lb[t]
        m = _shift(a)
        a = a - m
        C = C + m.squeeze(-1)
        if t in ends:
            ll = torch.where(last == t, _lse(a) + C.to(a.dtype), ll)
    return ll.transpose(0, 1)


def _band_loglik(lbt: Tensor, log_pi: Tensor, op: _Trans, lengths: Tensor) -> Tensor:
    """The scoring-only forward pass of the band kernel without autograd, on ``lbt [T, B, K, N]``
    (any strides; time-major, so ``lbt[t]`` is one frame of every sequence). Returns ``[B, K]``.

    The same recursion as :func:`_forward_loglik`, in place and with -inf carried as the most
    negative finite float ``lo``: a slab whose terms are all -inf then needs no mask (its shift is
    ``lo``, its sum ``W exp(-cut)``, its log ``lo`` again), and a sentinel term next to a finite
    one is floored at ``exp(-cut)`` like every other negligible term. A log-likelihood at or below
    ``lo / 2`` (a sequence that no path explains) is returned as -inf.
    """
    T, B, K, N = lbt.shape
    dtype = lbt.dtype
    lo = torch.finfo(dtype).min
    cut = _cut(dtype)
    band = op.Dfw.transpose(1, 2)  # [W, 1, K, N]: broadcasts over [B, K, N]
    last = (lengths - 1)[:, None]  # [B, 1]
    ends = set((lengths - 1).tolist())
    a = log_pi + lbt[0]                                                    # [B, K, N]
    m = a.amax(-1, keepdim=True).clamp_(min=lo)
    a = a - m
    C = m.squeeze(-1).to(_acc_dtype(dtype))                                # [B, K]
    ll = torch.zeros((B, K), dtype=dtype, device=lbt.device)

    def read(ll, t):
        return torch.where(last == t, torch.logsumexp(a, -1) + C.to(dtype), ll)

    if 0 in ends:
        ll = read(ll, 0)
    for t in range(1, T):
        ap = F.pad(a, (op.dmax, -op.dmin), value=lo)
        ys = [ap[..., q:q + N] + band[q] for q in range(op.W)]
        mx = ys[0]
        for y in ys[1:]:
            mx = torch.maximum(mx, y)
        mx = mx.clamp_(min=lo)
        s = ys[0].sub_(mx).clamp_(min=-cut).exp_()
        for y in ys[1:]:
            s = s.add_(y.sub_(mx).clamp_(min=-cut).exp_())
        a = s.log_().add_(mx).add_(lbt[t])
        m = a.amax(-1, keepdim=True).clamp_(min=lo)
        a = a.sub_(m)
        C = C + m.squeeze(-1)
        if t in ends:
            ll = read(ll, t)
    return ll.masked_fill(ll <= 0.5 * lo, -math.inf)


def _loglik(log_b: Tensor, log_pi: Tensor, log_A: Tensor, lengths: LengthsLike,
            kernel: Optional[str]) -> Tensor:
    """``[B, K]`` log-likelihoods of ``log_b [B, T, K, N]`` (checked here): the in-place band
    pass when no gradient is needed (it reads ``log_b`` time-major as it lies, padding never
    enters a result), else the general differentiable pass."""
    op = _Trans(log_A, kernel)
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in (log_b, log_pi, log_A))
    if op.mode == "band" and not grad:
        lengths, _, _ = _check_values(log_b, lengths)
        return _band_loglik(log_b.transpose(0, 1), log_pi, op, lengths)
    lb, lengths, _ = _prepare(log_b, lengths)
    return _forward_loglik(lb, log_pi, log_A, lengths, op).to(log_b.dtype)


def forward(log_b: Tensor, log_pi: Tensor, log_A: Tensor,
            lengths: LengthsLike = None, *, return_alpha: bool = True,
            kernel: Optional[str] = None) -> Tuple[Optional[Tensor], Tensor]:
    """Forward recursion in log space.

    ``log_alpha[b, t, k, n] = log p(x_0..x_t, s_t = n | model k)``.

    Args:
        log_b: ``[B, T, K, N]`` log emission densities.
        log_pi: ``[K, N]`` log initial-state probabilities.
        log_A: ``[K, N, N]`` log transition matrix (row = from, column = to).
        lengths: ``[B]`` integer lengths in ``[1, T]`` or ``None``.
        return_alpha: ``False`` skips building ``log_alpha`` (returned as ``None``): the scoring
            path (:func:`log_likelihood`), about 2x faster and O(B K N) memory.
        kernel: the transition kernel, ``"band"``, ``"dense"`` or ``None`` (picked from the
            finite pattern of ``log_A``); both are exact, so this only changes the speed.

    Returns:
        (log_alpha ``[B, T, K, N]`` (-inf on padding), loglik ``[B, K]``), where
        ``loglik[b, k] = logsumexp_n log_alpha[b, lengths[b] - 1, k, n]``.
        Differentiable; ``d loglik / d log_b`` equals the state posteriors.

    Raises:
        ValueError / TypeError: shape, dtype or device mismatch, bad lengths, NaN on a valid frame.
    """
    B, T, K, N = _check_model(log_b, log_pi, log_A)
    _check_kernel(kernel)
    if not return_alpha:
        return None, _loglik(log_b, log_pi, log_A, lengths, kernel)
    lb, lengths, valid = _prepare(log_b, lengths)
    op = _Trans(log_A, kernel)
    hat, m = _forward_hat(lb, log_pi, log_A, op)
    C = _cumsum(m, 0)  # [T, K, B]
    ar = torch.arange(B, device=log_b.device)
    last = lengths - 1
    loglik = (_lse(hat[last, :, ar]) + C[last, :, ar]).to(log_b.dtype)  # [B, K]
    log_alpha = (hat + C.unsqueeze(-1)).permute(2, 0, 1, 3)  # [B, T, K, N]
    if not bool(valid.all()):
        ninf = torch.full((), -math.inf, dtype=log_b.dtype, device=log_b.device)
        log_alpha = torch.where(valid[:, :, None, None], log_alpha, ninf)
    return log_alpha, loglik


def log_likelihood(log_b: Tensor, log_pi: Tensor, log_A: Tensor, lengths: LengthsLike = None,
                   *, kernel: Optional[str] = None) -> Tensor:
    """``log p(x_b | model k)`` of every sequence against every model: the scoring-only forward
    pass (one ``[K, B, N]`` row is kept, no ``log_alpha`` is built).

    Args:
        log_b: ``[B, T, K, N]`` log emission densities.
        log_pi: ``[K, N]`` log initial-state probabilities.
        log_A: ``[K, N, N]`` log transition matrix.
        lengths: ``[B]`` integer lengths in ``[1, T]`` or ``None``.
        kernel: ``"band"``, ``"dense"`` or ``None`` (automatic), as in :func:`forward`.

    Returns:
        loglik ``[B, K]``, equal to ``forward(...)[1]``.
    """
    return forward(log_b, log_pi, log_A, lengths, return_alpha=False, kernel=kernel)[1]


def backward(log_b: Tensor, log_A: Tensor, lengths: LengthsLike = None, *,
             kernel: Optional[str] = None) -> Tensor:
    """Backward recursion in log space.

    ``log_beta[b, t, k, n] = log p(x_{t+1}..x_{L-1} | s_t = n, model k)`` with ``L = lengths[b]``
    (so ``log_beta`` is 0 at each sequence's last frame).

    Args:
        log_b: ``[B, T, K, N]`` log emission densities.
        log_A: ``[K, N, N]`` log transition matrix.
        lengths: ``[B]`` integer lengths in ``[1, T]`` or ``None``.
        kernel: ``"band"``, ``"dense"`` or ``None`` (automatic), as in :func:`forward`.

    Returns:
        log_beta ``[B, T, K, N]``, -inf on padding.
    """
    B, T, K, N = _check_model(log_b, None, log_A)
    _check_kernel(kernel)
    lb, lengths, valid = _prepare(log_b, lengths)
    hat, S = _backward_hat(lb, log_A, lengths, _Trans(log_A, kernel))
    # log_beta_t = beta_hat_t + sum_{s >= t} S_s
    C = _cumsum(S, 0, reverse=True)
    log_beta = (hat + C.unsqueeze(-1)).permute(2, 0, 1, 3)
    ninf = torch.full((), -math.inf, dtype=log_b.dtype, device=log_b.device)
    return torch.where(valid[:, :, None, None], log_beta, ninf)


def posteriors(log_b: Tensor, log_pi: Tensor, log_A: Tensor,
               lengths: LengthsLike = None, *, chunk_elems: int = 1 << 24,
               kernel: Optional[str] = None) -> Tuple[Tensor, Tensor, Tensor]:
    """State posteriors and expected transition counts (the E-step of Baum-Welch).

    Computed from the max-normalized recursions, so every quantity is O(1) in log space and
    float32 stays exact for long sequences.

    Args:
        log_b: ``[B, T, K, N]`` log emission densities.
        log_pi: ``[K, N]`` log initial-state probabilities.
        log_A: ``[K, N, N]`` log transition matrix.
        lengths: ``[B]`` integer lengths in ``[1, T]`` or ``None``.
        chunk_elems: memory bound (elements) of the ``[B, chunk, K, N, N]`` block used for xi.
        kernel: ``"band"``, ``"dense"`` or ``None`` (automatic), as in :func:`forward`.

    Returns:
        log_gamma ``[B, T, K, N]``: ``log P(s_t = n | x, model k)``, -inf on padding;
        xi_sum ``[B, K, N, N]``: ``sum_{t < L-1} P(s_t = i, s_{t+1} = j | x, model k)`` (linear space);
        loglik ``[B, K]``.
        A sequence that model ``k`` cannot produce (loglik = -inf) gets log_gamma = -inf and
        xi_sum = 0 for that ``k`` (it contributes no statistics).
    """
    B, T, K, N = _check_model(log_b, log_pi, log_A)
    _check_kernel(kernel)
    lb, lengths, valid = _prepare(log_b, lengths)
    dtype, device = log_b.dtype, log_b.device
    op = _Trans(log_A, kernel)
    ahat, m = _forward_hat(lb, log_pi, log_A, op)
    bhat, S = _backward_hat(lb, log_A, lengths, op)
    ar = torch.arange(B, device=device)
    last = lengths - 1
    C = _cumsum(m, 0)
    loglik = (_lse(ahat[last, :, ar]) + C[last, :, ar]).to(dtype)  # [B, K]
    finite = torch.isfinite(loglik)
    ninf = torch.full((), -math.inf, dtype=dtype, device=device)
    # gamma_t is proportional to alpha_hat_t * beta_hat_t; normalize per frame
    g = ahat + bhat  # [T, K, B, N]
    G = _lse(g).unsqueeze(-1)  # [T, K, B, 1]
    G = torch.where(torch.isfinite(G), G, torch.zeros_like(G))
    log_gamma = (g - G).permute(2, 0, 1, 3)
    ok = valid[:, :, None, None] & finite[:, None, :, None]
    log_gamma = torch.where(ok, log_gamma, ninf)

    xi_sum = torch.zeros((B, K, N, N), dtype=dtype, device=device)
    if T > 1:
        # xi_t(i, j) = exp(alpha_hat_t(i) + log_A(i, j) + b_{t+1}(j) + beta_hat_{t+1}(j) - G_t - S_t),
        # a probability (<= 1): no overflow. Only transitions t -> t+1 with t + 1 < L count.
        ok_next = (torch.arange(1, T, device=device)[:, None] < lengths[None, :])[:, None, :] \
            & finite.t()[None]  # [T-1, K, B]
        shift = (G[:-1].squeeze(-1) + S[:-1])  # [T-1, K, B]
        a = torch.where(ok_next[..., None], ahat[:-1] - shift[..., None], ninf)  # [T-1, K, B, N]
        v = lb[1:] + bhat[1:]  # [T-1, K, B, N]
        if op.mode == "dense":
            acc = _xi_dense(a, v, log_A, op.A, chunk_elems)
        else:
            per_t = B * K * N * op.xi_chunk_cost()
            step = max(1, int(chunk_elems // max(per_t, 1)))
            acc = torch.zeros((K, B, N, N), dtype=dtype, device=device)
            for s in range(0, T - 1, step):
                e = min(T - 1, s + step)
                acc = acc + op.xi_terms(a[s:e], v[s:e])
        xi_sum = acc.permute(1, 0, 2, 3)
    return log_gamma, xi_sum, loglik


def _xi_dense(a: Tensor, v: Tensor, log_A: Tensor, A: Tensor, chunk_elems: int) -> Tensor:
    """``sum_t exp(a_t(i) + log_A(i, j) + v_t(j))`` for ``a, v [T', K, B, N]`` -> ``[K, B, N, N]``.

    Fast path, one bmm over time: ``xi_t = c_t * P_t(i) A(i, j) Q_t(j)`` with ``P = exp(a - max a)``,
    ``Q = exp(v - max v)`` (both <= 1) and ``c_t = exp(max a + max v)``. Because the terms of one
    step sum to 1, ``c_t >= 1 / N^2``; where ``c_t <= e^30`` every term lost to the exponent floor is
    below ``e^(30 - cut)``, negligible. Rows ``(k, b)`` with a larger ``c_t`` (the likely states
    cannot reach the likely next states) are recomputed term by term.
    """
    Tm, K, B, N = a.shape
    dtype = a.dtype
    mu = a.detach().amax(-1, keepdim=True).nan_to_num(nan=0.0, neginf=0.0)
    nu = v.detach().amax(-1, keepdim=True).nan_to_num(nan=0.0, neginf=0.0)
    logc = (mu + nu).squeeze(-1)  # [T', K, B]
    live = torch.isfinite(a).any(-1)  # steps that count
    logc = torch.where(live, logc, torch.full_like(logc, -math.inf))
    P = _exp0(a - mu) * torch.exp(logc.clamp(max=30.0)).unsqueeze(-1)  # [T', K, B, N]
    Q = _exp0(v - nu)
    Pm = P.permute(1, 2, 3, 0).reshape(K * B, N, Tm)
    Qm = Q.permute(1, 2, 0, 3).reshape(K * B, Tm, N)
    acc = torch.bmm(Pm, Qm).view(K, B, N, N) * A[:, None]
    flag = (logc > 30.0).any(0)  # [K, B]
    if bool(flag.any()):
        kk, bb = flag.nonzero(as_tuple=True)
        a_s, v_s = a[:, kk, bb], v[:, kk, bb]  # [T', R, N]
        lA = log_A[kk]  # [R, N, N]
        step = max(1, int(chunk_elems // max(kk.numel() * N * N, 1)))
        exact = torch.zeros((kk.numel(), N, N), dtype=dtype, device=a.device)
        for s in range(0, Tm, step):
            lx = a_s[s:s + step, :, :, None] + lA[None] + v_s[s:s + step, :, None, :]
            exact = exact + _exp0(lx).sum(0)
        acc = acc.index_put((kk, bb), exact)
    return acc


def viterbi(log_b: Tensor, log_pi: Tensor, log_A: Tensor,
            lengths: LengthsLike = None, *, kernel: Optional[str] = None) -> Tuple[Tensor, Tensor]:
    """Most likely state path (max-plus recursion) for every sequence against every model.

    Args:
        log_b: ``[B, T, K, N]`` log emission densities.
        log_pi: ``[K, N]`` log initial-state probabilities.
        log_A: ``[K, N, N]`` log transition matrix.
        lengths: ``[B]`` integer lengths in ``[1, T]`` or ``None``.
        kernel: ``"band"``, ``"dense"`` or ``None`` (automatic), as in :func:`forward`.

    Returns:
        path ``[B, K, T]`` (long; ``-1`` on padding) and best_log_prob ``[B, K]``
        (the joint log-probability of the path and the observations; -inf when model ``k``
        cannot produce the sequence, in which case the path is arbitrary but valid-shaped).
        Ties are broken towards the lowest state index.
    """
    B, T, K, N = _check_model(log_b, log_pi, log_A)
    _check_kernel(kernel)
    lb, lengths, valid = _prepare(log_b, lengths)
    device = log_b.device
    idx_dtype = torch.int16 if N < 2 ** 15 else torch.int64
    delta = log_pi.unsqueeze(1) + lb[0]  # [K, B, N]
    op = _Trans(log_A, kernel)
    last = (lengths - 1)  # [B]
    final = torch.where((last == 0)[None, :, None], delta, torch.zeros_like(delta))
    psis = []
    for t in range(1, T):
        best, arg = op.vit(delta)
        psis.append(arg.to(idx_dtype))
        delta = best + lb[t]
        final = torch.where((last == t)[None, :, None], delta, final)
    best_log_prob, state = final.max(dim=-1)  # [K, B]
    path = torch.full((T, K, B), -1, dtype=torch.long, device=device)
    for t in range(T - 1, -1, -1):
        # before a sequence's last frame follow the back-pointers; at or after it keep the argmax
        if t < T - 1:
            prev = psis[t].gather(-1, state.unsqueeze(-1)).squeeze(-1).long()  # [K, B]
            state = torch.where((t < last)[None, :], prev, state)
        path[t] = torch.where((t <= last)[None, :], state, torch.full_like(state, -1))
    return path.permute(2, 1, 0).contiguous(), best_log_prob.transpose(0, 1).contiguous()
