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
of two exact kernels (:mod:`torchmimesis.transitions`) picked from the finite pattern of ``log_A``:
  * banded (left-to-right models: ``log_A`` is -inf outside ``dmin <= j - i <= dmax`` with band
    width ``W <= N / 2``): a logsumexp over ``W`` shifted copies, O(K B N W) per step;
  * dense (ergodic models): the max-shifted matrix product ``log(exp(a - max a) @ exp(log_A)) +
    max a``, one ``bmm`` per step. Where that product underflows for a reachable state (the likely
    states cannot reach a state the data will need) the step only marks the pair ``(k, b)`` in a
    flag kept on the device; after the time loop the flag is read once and the marked pairs alone
    are rerun with the exact logsumexp kernel, so the result always equals the logsumexp
    recursion and the loop reads nothing back to the host (no GPU synchronisation per frame).
The kernel can also be chosen explicitly (``kernel="band"`` / ``"dense"``; both are exact).
Tensor-only kernels for exported modules live in :mod:`torchmimesis.transitions` and are
importable from here too.

:func:`log_likelihood` is the scoring-only forward pass: it keeps one ``[K, B, N]`` row instead
of the whole alpha tensor. Viterbi is the max-plus recursion on the same kernels (it needs no
fallback: a max cannot underflow). Expected transition counts need no time loop: each
``exp(alpha_t(i) + log_A(i, j) + log_b_{t+1}(j) + beta_{t+1}(j) - loglik)`` is a probability,
summed over time in chunks (banded) or as one ``bmm`` over time (dense, with an exact per-row
fallback decided by one read-back per call). Exponents that cannot matter are floored before
``exp``: float32 ``exp`` of arguments below about -87 (denormal results) is ~40x slower on CPU.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from .checks import LengthsLike, check_float_tensor, check_lengths
from .transitions import (KERNELS, _check_kernel, _cut, _exp0, _lse, _shift, _Trans,
                          band_offsets, band_weights, normalize_step, transition_band, transition_dense)

__all__ = ["forward", "backward", "log_likelihood", "posteriors", "viterbi", "check_lengths", "KERNELS",
           "band_offsets", "band_weights", "transition_band", "transition_dense", "normalize_step"]


# ----------------------------------------------------------------------------- checks
def _check_model(log_b: Tensor, log_pi: Optional[Tensor], log_A: Tensor) -> Tuple[int, int, int, int]:
    check_float_tensor(log_b, "log_b", ndim=4, shape="[B, T, K, N]")
    B, T, K, N = log_b.shape
    if T < 1:
        raise ValueError(f"log_b must have at least one frame, got shape {tuple(log_b.shape)}")
    check_float_tensor(log_A, "log_A", ndim=3, shape="[K, N, N]")
    if tuple(log_A.shape) != (K, N, N):
        raise ValueError(f"log_A must have shape [K, N, N] = [{K}, {N}, {N}] to match log_b, "
                         f"got {tuple(log_A.shape)}")
    params = [("log_A", log_A)]
    if log_pi is not None:
        check_float_tensor(log_pi, "log_pi", ndim=2, shape="[K, N]")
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


# ----------------------------------------------------------------------------- recursions
def _acc_dtype(dtype):
    return torch.float64 if dtype in (torch.float16, torch.bfloat16, torch.float32) else dtype


def _last(lengths: Tensor) -> Tensor:
    """Each row's last frame: ``[1, B]`` from ``lengths [B]``, or ``[K, B]`` from per-model
    lengths ``[K, B]`` (the exact rerun of some rows, one model per row)."""
    return lengths - 1 if lengths.dim() == 2 else (lengths - 1)[None, :]


def _mark(flag: Optional[Tensor], need: Optional[Tensor], keep: Optional[Tensor]) -> Optional[Tensor]:
    """``flag | (need & keep)``: the rows ``(k, b)`` ``[K, B]`` with a possibly inexact step on
    a frame that counts, accumulated on the device (nothing is read back here)."""
    if need is None:
        return flag
    if keep is not None:
        need = need & keep
    return need if flag is None else flag | need


def _exact_rows(flag: Optional[Tensor], outs: Tuple[Tensor, ...], run) -> Tuple[Tensor, ...]:
    """``outs`` (each ``[T, K, B, ...]``) with the rows ``(k, b)`` flagged in ``flag [K, B]``
    replaced by ``run(kk, bb)``: the same tensors for those rows alone, rerun with the exact
    kernel and laid out as ``R`` models of one sequence each (``[T, R, 1, ...]``).

    A row never flagged had only exact steps, so after the rerun every row equals the exact
    recursion. The one read-back of ``flag`` here replaces one per frame."""
    if flag is None or not bool(flag.any()):
        return outs
    kk, bb = flag.nonzero(as_tuple=True)
    return tuple(o.movedim(0, 2).index_put((kk, bb), n.movedim(0, 2)[:, 0]).movedim(2, 0)
                 for o, n in zip(outs, run(kk, bb)))


def _forward_hat(lb: Tensor, log_pi: Tensor, log_A: Tensor, op: Optional[_Trans] = None,
                 lengths: Optional[Tensor] = None):
    """Max-normalized forward pass on ``lb [T, K, B, N]``.

    Returns ``alpha_hat [T, K, B, N]`` (each row's max is 0, or all -inf) and the per-step
    shifts ``m [T, K, B]`` so that ``log_alpha_t = alpha_hat_t + sum_{s <= t} m_s``. Keeping
    alpha_hat O(1) is what keeps float32 posteriors exact at T = 10,000 (absolute log-alpha
    values reach 1e5 there, where float32 resolves only ~0.01). ``lengths [B]`` (optional)
    only spares the exact rerun of rows whose inexact steps all lie on padding.
    """
    op = op or _Trans(log_A)
    T = lb.shape[0]
    live = None
    if op.checks and lengths is not None:
        live = torch.arange(T, device=lb.device)[:, None, None] <= _last(lengths)[None]  # [T, 1, B]
    a = log_pi.unsqueeze(1) + lb[0]
    m = _shift(a)
    a = a - m
    hats, shifts, flag = [a], [m.squeeze(-1)], None
    for t in range(1, T):
        y, need = op.fw(a)
        flag = _mark(flag, need, None if live is None else live[t])
        a = y + lb[t]
        m = _shift(a)
        a = a - m
        hats.append(a)
        shifts.append(m.squeeze(-1))
    return _exact_rows(flag, (torch.stack(hats, 0), torch.stack(shifts, 0)), lambda kk, bb: _forward_hat(
        lb[:, kk, bb].unsqueeze(2), log_pi[kk], log_A[kk], op.exact(kk)))


def _backward_hat(lb: Tensor, log_A: Tensor, lengths: Tensor, op: Optional[_Trans] = None):
    """Max-normalized backward pass: ``log_beta_t = beta_hat_t + sum_{s >= t} S_s``.

    Returns ``beta_hat [T, K, B, N]`` (0 at and after each sequence's last frame) and ``S [T, K, B]``
    (0 at and after the last frame). ``lengths``: ``[B]``, or ``[K, B]`` per model and row.
    """
    T, K, B, N = lb.shape
    op = op or _Trans(log_A)
    zero = torch.zeros((), dtype=lb.dtype, device=lb.device)
    at_end = torch.arange(T, device=lb.device)[:, None, None] >= _last(lengths)[None]  # [T, 1|K, B]
    inside = ~at_end if op.checks else None
    bt = torch.zeros((K, B, N), dtype=lb.dtype, device=lb.device)
    hats, shifts, flag = [bt], [torch.zeros((K, B), dtype=lb.dtype, device=lb.device)], None
    for t in range(T - 2, -1, -1):
        raw, need = op.bw(lb[t + 1] + bt)
        flag = _mark(flag, need, None if inside is None else inside[t])
        S = _shift(raw)
        end = at_end[t][..., None]
        bt = torch.where(end, zero, raw - S)
        hats.append(bt)
        shifts.append(torch.where(end, zero, S).squeeze(-1))
    hats.reverse()
    shifts.reverse()
    return _exact_rows(flag, (torch.stack(hats, 0), torch.stack(shifts, 0)), lambda kk, bb: _backward_hat(
        lb[:, kk, bb].unsqueeze(2), log_A[kk], lengths[bb][:, None], op.exact(kk)))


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
    sequence's loglik at its last frame (``lengths [B]``, or ``[K, B]`` per model and row).
    Returns ``[K, B]``. Differentiable (the general path)."""
    T = lb.shape[0]
    last = _last(lengths)  # [1|K, B]
    ends = set(last.flatten().tolist())  # frames where some sequence ends
    live = torch.arange(T, device=lb.device)[:, None, None] <= last[None] if op.checks else None
    a = log_pi.unsqueeze(1) + lb[0]
    m = _shift(a)
    a = a - m
    C = m.squeeze(-1).to(_acc_dtype(a.dtype))  # [K, B] running sum of shifts
    ll = torch.zeros(C.shape, dtype=a.dtype, device=a.device)
    flag = None
    if 0 in ends:
        ll = torch.where(last == 0, _lse(a) + C.to(a.dtype), ll)
    for t in range(1, T):
        y, need = op.fw(a)
        flag = _mark(flag, need, None if live is None else live[t])
        a = y + lb[t]
        m = _shift(a)
        a = a - m
        C = C + m.squeeze(-1)
        if t in ends:
            ll = torch.where(last == t, _lse(a) + C.to(a.dtype), ll)
    return _exact_rows(flag, (ll[None],), lambda kk, bb: (_forward_loglik(
        lb[:, kk, bb].unsqueeze(2), log_pi[kk], log_A[kk], lengths[bb][:, None], op.exact(kk))[None],))[0][0]


def _band_loglik(lbt: Tensor, log_pi: Tensor, op: _Trans, lengths: Tensor) -> Tensor:
    """The scoring-only forward pass of the band kernel without autograd, on ``lbt [T, B, K, N]``
    (any strides; time-major, so ``lbt[t]`` is one frame of every sequence). Returns ``[B, K]``.

    The same recursion as :func:`_forward_loglik`, in place and with -inf carried as the most
    negative finite float ``lo``: a window whose terms are all -inf then needs no mask (its shift
    is ``lo``, its sum ``W exp(-cut)``, its log ``lo`` again), and a sentinel term next to a finite
    one is floored at ``exp(-cut)`` like every other negligible term. A log-likelihood at or below
    ``lo / 2`` (a sequence that no path explains) is returned as -inf.
    """
    T, B, K, N = lbt.shape
    dtype = lbt.dtype
    lo = torch.finfo(dtype).min
    cut = _cut(dtype)
    band = op.Dfw[:, :, 0].transpose(0, 1)  # [K, W, N]: window q of state j holds source j - dmax + q
    last = (lengths - 1)[:, None]  # [B, 1]
    ends = set((lengths - 1).tolist())
    # the carried a in the middle of a buffer padded with lo: the band's W diagonals are one
    # strided window of it ([B, K, W, N]), so a step is one sum, one max and one exp over the window
    buf = torch.full((B, K, op.dmax + N - op.dmin), lo, dtype=dtype, device=lbt.device)
    a = buf[..., op.dmax:op.dmax + N]
    a0 = log_pi + lbt[0]                                                   # [B, K, N]
    m = a0.amax(-1, keepdim=True).clamp_(min=lo)
    torch.sub(a0, m, out=a)
    C = m.squeeze(-1).to(_acc_dtype(dtype))                                # [B, K]
    ll = torch.zeros((B, K), dtype=dtype, device=lbt.device)

    def read(ll, t, a, C):  # the log-likelihoods of the sequences whose last frame is t
        return torch.where(last == t, torch.logsumexp(a, -1) + C.to(dtype), ll)

    if 0 in ends:
        ll = read(ll, 0, a, C)
    for t in range(1, T):
        y = buf.unfold(-1, N, 1) + band                                    # [B, K, W, N]
        mx = y.amax(-2, keepdim=True).clamp_(min=lo)
        s = y.sub_(mx).clamp_(min=-cut).exp_().sum(-2).log_().add_(mx.squeeze(-2)).add_(lbt[t])
        m = s.amax(-1, keepdim=True).clamp_(min=lo)
        torch.sub(s, m, out=a)
        C = C + m.squeeze(-1)
        if t in ends:
            ll = read(ll, t, a, C)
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
    return _forward_loglik(lb, log_pi, log_A, lengths, op).transpose(0, 1).to(log_b.dtype)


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
    hat, m = _forward_hat(lb, log_pi, log_A, op, lengths)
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
    ahat, m = _forward_hat(lb, log_pi, log_A, op, lengths)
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
            per_t = B * K * N * op.W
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



def _viterbi_pointers(lb: Tensor, log_pi: Tensor, op: _Trans) -> Tuple[Tensor, Tensor]:
    """The max-plus recursion on ``lb [T, K, B, N]``: ``(delta [T, K, B, N], psi [T - 1, K, B, N])``
    with ``psi[t - 1]`` the best source state of each state at frame ``t`` (lowest index on ties;
    int16 below 2^15 states). Every delta lies in one buffer written in place, so a step is one
    sum of the candidates and one max into that buffer (the band kernel: the ``W`` diagonals as
    one strided window of the padded previous delta)."""
    T, K, B, N = lb.shape
    idx_dtype = torch.int16 if N < 2 ** 15 else torch.int64
    psi = torch.empty((max(T - 1, 0), K, B, N), dtype=idx_dtype, device=lb.device)
    band = op.mode == "band"
    lpad, rpad = (op.dmax, -op.dmin) if band else (0, 0)
    buf = torch.full((T, K, B, lpad + N + rpad), -math.inf, dtype=lb.dtype, device=lb.device)
    deltas = buf[..., lpad:lpad + N]
    torch.add(log_pi.unsqueeze(1), lb[0], out=deltas[0])
    if band:
        w = op.Dfw.permute(1, 2, 0, 3)  # [K, 1, W, N]: window q of state j holds source j - dmax + q
    idx = torch.empty((K, B, N), dtype=torch.long, device=lb.device)
    for t in range(1, T):
        if band:
            cand = buf[t - 1].unfold(-1, N, 1) + w  # [K, B, W, N]
        else:
            cand = deltas[t - 1].unsqueeze(-1) + op.log_A.unsqueeze(1)  # [K, B, N(from), N(to)]
        torch.max(cand, dim=-2, out=(deltas[t], idx))
        deltas[t].add_(lb[t])
        psi[t - 1].copy_(idx)
    if band and T > 1:
        # window -> source state; a state no source reaches (all -inf) points at a valid one
        src = torch.arange(N, device=lb.device, dtype=idx_dtype) - op.dmax
        psi = (psi + src).clamp_(0, N - 1)
    return deltas, psi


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
    op = _Trans(log_A, kernel)
    deltas, psi = _viterbi_pointers(lb, log_pi, op)
    last = lengths - 1  # [B]
    short = not bool(valid.all())
    if short and T > 1:
        # past a sequence's last frame its back-pointers are the identity: the backtrack then
        # carries the argmax of the last frame's delta back to that frame
        stay = (torch.arange(1, T, device=lb.device) > last[:, None]).T[:, None, :, None]  # [T-1, 1, B, 1]
        psi = torch.where(stay, torch.arange(N, device=lb.device, dtype=psi.dtype), psi)
    # each sequence's delta at its last frame
    final = deltas.permute(2, 0, 1, 3)[torch.arange(B, device=lb.device), last].transpose(0, 1)  # [K, B, N]
    best_log_prob, state = final.max(dim=-1)  # [K, B]
    path = torch.empty((T, K, B), dtype=torch.long, device=lb.device)
    path[T - 1] = state
    for t in range(T - 2, -1, -1):
        path[t] = psi[t].gather(-1, path[t + 1].unsqueeze(-1)).squeeze(-1)
    if short:
        path = path.masked_fill(~valid.T[:, None, :], -1)
    return path.permute(2, 1, 0).contiguous(), best_log_prob.transpose(0, 1).contiguous()
