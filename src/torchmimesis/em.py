"""Baum-Welch (EM) for K Gaussian-mixture HMMs with full covariances, batched over the symbols.

Pure functions on *stacked* parameters of K symbols at once (``startprob [K, N]``,
``transmat [K, N, N]``, ``weights [K, N, M]``, ``means [K, N, M, D]``, ``covars [K, N, M, D, D]``),
used by both :class:`torchmimesis.hmm.GaussianMixtureHMM` (K = 1) and
:class:`torchmimesis.symbols.ProtoSymbols`:

- :func:`pad_by_symbol` lays variable-length sequences that each belong to one symbol out as one
  padded tensor ``X [S, T, K, D]`` (slot ``s`` of symbol ``k``) with ``lengths [S, K]``
  (0 = empty slot), so the E-step of all K symbols is ONE batched pass in which every sequence is
  scored only under its own symbol (:func:`torchmimesis.em_steps.own_component_log_prob`).
- the E-step (:func:`torchmimesis.em_steps.e_step`) returns ADDITIVE sufficient statistics
  (:func:`torchmimesis.em_steps.sum_stats`): statistics of two halves of a data set summed equal
  those of the whole, so the E-step runs in chunks of sequences (``max_memory``) and over the
  ranks of a process group (one all-reduce per iteration, :mod:`torchmimesis.distributed`). The
  moments are taken about a per-symbol shift (the mean of its component means), so the
  covariances stay accurate under any constant offset of the data.
- the M-step (:func:`torchmimesis.em_steps.m_step`) maps statistics to parameters (exact maximum
  likelihood, plus ``reg_covar`` on the covariance diagonal, like scikit-learn's ``reg_covar`` /
  hmmlearn's ``min_covar``; every covariance positive definite).
- the initialization (:func:`torchmimesis.em_init.init_params`): a uniform segmentation of each
  sequence into the N states, then a seeded k-means per state for the M components.
- :func:`fit_em` runs the loop (relative-tolerance convergence, a stop on any decrease, the
  best iterate returned, tqdm progress bar, a per-iteration callback and a resumable state).

The topology helpers shared by both classes live here too; the checks of data and options in
:mod:`torchmimesis.validate`.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from .checks import check_choice, check_int
from .em_steps import e_step, m_step, sum_stats
from .validate import check_n_iter, check_reg_covar, check_tol, check_update, data_limit

TOPOLOGIES = ("left-to-right", "ergodic")


# ----------------------------------------------------------------------------- checks

def check_topology(topology: str, max_jump: int, n_states: int) -> None:
    """``topology`` is known and ``max_jump``, ``n_states`` are integers >= 1 (not bools).

    Raises:
        ValueError: an unknown topology or a value below 1.  TypeError: not an integer.
    """
    check_choice(topology, "topology", TOPOLOGIES)
    check_int(max_jump, "max_jump", low=1)
    check_int(n_states, "n_states", low=1)


def min_frames(n_states: int, topology: str, max_jump: int) -> int:
    """Fewest frames in which a sequence can pass through all ``n_states`` states.

    1 for an ergodic topology; ``1 + ceil((N - 1) / max_jump)`` for left-to-right.
    """
    if topology == "ergodic":
        return 1
    return 1 + math.ceil((n_states - 1) / max_jump)


def allowed_transitions(n_states: int, topology: str = "left-to-right", max_jump: int = 1,
                        device=None) -> Tensor:
    """Bool ``[N, N]``: transitions the topology allows (left-to-right: ``i -> i..i+max_jump``)."""
    check_topology(topology, max_jump, n_states)
    if topology == "ergodic":
        return torch.ones(n_states, n_states, dtype=torch.bool, device=device)
    i = torch.arange(n_states, device=device)
    d = i[None, :] - i[:, None]
    return (d >= 0) & (d <= max_jump)


# ----------------------------------------------------------------------------- layout

def pad_by_symbol(sequences: Sequence[Tensor], symbols: Sequence[int] | Tensor, n_symbols: int,
                  dtype=None, device=None) -> tuple[Tensor, Tensor]:
    """Lay sequences out per symbol in one padded tensor.

    Args:
        sequences: S_total tensors ``[T_i, D]``.
        symbols: the symbol index (``0..K-1``) of each sequence.
        n_symbols: K.

    Returns:
        ``X [S, T, K, D]`` (``X[s, :, k]`` is the s-th sequence of symbol k, zero padded) and
        ``lengths [S, K]`` long (0 where symbol k has fewer than s + 1 sequences).
    """
    symbols = [int(k) for k in (symbols.tolist() if isinstance(symbols, Tensor) else symbols)]
    if len(symbols) != len(sequences):
        raise ValueError(f"symbols has {len(symbols)} entries for {len(sequences)} sequences")
    dtype = dtype or sequences[0].dtype
    device = device or sequences[0].device
    counts = [0] * n_symbols
    slot = []
    for k in symbols:
        if not 0 <= k < n_symbols:
            raise ValueError(f"symbol index {k} outside 0..{n_symbols - 1}")
        slot.append(counts[k])
        counts[k] += 1
    S = max(counts)
    T = max(s.shape[0] for s in sequences)
    D = sequences[0].shape[1]
    X = torch.zeros(S, T, n_symbols, D, dtype=dtype, device=device)
    lengths = torch.zeros(S, n_symbols, dtype=torch.long, device=device)
    for seq, k, s in zip(sequences, symbols, slot):
        X[s, : seq.shape[0], k] = seq.to(dtype=dtype, device=device)
        lengths[s, k] = seq.shape[0]
    return X, lengths


# ----------------------------------------------------------------------------- EM loop

def _e_step_chunks(X: Tensor, lengths: Tensor, params, rows: int) -> dict[str, Tensor]:
    """:func:`e_step` over chunks of ``rows`` sequence slots (each cut to its longest sequence),
    summed; one call when ``rows`` covers every slot."""
    if rows >= X.shape[0]:
        return e_step(X, lengths, *params)
    parts = []
    for i in range(0, X.shape[0], rows):
        lc = lengths[i:i + rows]
        parts.append(e_step(X[i:i + rows, :int(lc.max())], lc, *params))
    return sum_stats(*parts)


def _nonfinite_cause(X: Tensor, lengths: Tensor, params, it: int, reg_covar: float) -> str:
    """Why an E-step gave a non-finite log-likelihood, for the error message."""
    valid = torch.arange(X.shape[1], device=X.device)[None, :, None] < lengths[:, None, :]
    amax = float(torch.where(valid[..., None], X.abs(), torch.zeros((), dtype=X.dtype,
                                                                    device=X.device)).max())
    covars = params[4]
    ev = torch.linalg.eigvalsh(0.5 * (covars + covars.transpose(-1, -2)))
    lo, hi = float(ev[..., 0].min()), float(ev[..., -1].max())
    return (f"EM's log-likelihood is not finite at iteration {it}: the data reach "
            f"{amax:.3g} in magnitude (limit {data_limit(X.dtype):.2g} in {X.dtype}) and the "
            f"covariances' eigenvalues span [{lo:.3g}, {hi:.3g}] with reg_covar = {reg_covar:g}; "
            f"rescale the data or raise reg_covar")


def fit_em(sequences: Sequence[Tensor], symbols: Sequence[int], params, n_iter: int = 20,
           tol: float = 1e-4, reg_covar: float = 1e-3, progress: bool = True,
           update: str = "stmcw", desc: str = "EM", reduce=None, callback=None,
           resume: dict | None = None, max_memory=None):
    """Baum-Welch for K symbols at once (one padded batch, one batched E-step per iteration).

    Each iteration evaluates the current parameters (E-step) and, unless it stops, re-estimates
    them (M-step). It stops when

    - the total log-likelihood gain is below ``tol * |previous|`` (``"tolerance"``: converged),
    - the log-likelihood decreased (``"decrease"``: not converged; EM's fixed-point map then
      works against the likelihood, through rounding or the ``reg_covar`` term),
    - or ``n_iter`` M-steps are done (``"n_iter"``: the last parameters are still evaluated).

    A change within rounding (``64 eps |loglik|``) counts as no change. The parameters returned
    are always the best iterate of the history, never worse than any evaluated one.

    Args:
        params: initial ``(startprob, transmat, weights, means, covars)`` stacked over K
            (``[K, N]``, ``[K, N, N]``, ``[K, N, M]``, ``[K, N, M, D]``, ``[K, N, M, D, D]``).
        n_iter: most M-steps (an integer >= 0; 0 evaluates the initial parameters only).
        tol: relative tolerance (``-inf``: never stop on it).
        reg_covar: > 0, added to every covariance diagonal.
        update: letters of ``"stmcw"``, the parameters re-estimated.
        reduce: None, or a :class:`torchmimesis.distributed.StatsReducer` that sums each
            iteration's statistics over the ranks of a process group (``sequences`` are then
            this rank's shard and every decision uses the reduced log-likelihood, so every rank
            takes the same steps).
        callback: None, or ``callback(state)`` called after every M-step with the loop's state,
            a dict: ``iteration`` (M-steps done), ``params`` (the new parameters, to be evaluated
            next), ``history``, ``per_symbol`` (list of ``[K]``), ``best`` and
            ``best_iteration`` (e.g. to write a checkpoint).
        resume: such a state: the loop continues from it exactly as it would have gone on
            (``params`` is then ignored), so a run resumed from a checkpoint ends with the same
            bits as an uninterrupted one.
        max_memory: None (one E-step over the whole padded batch), or a budget (bytes or a
            string such as ``"512MB"``): the E-step then runs over chunks of sequence slots whose
            working memory fits it (:func:`torchmimesis.chunking.em_bytes_per_frame`) and sums
            their additive statistics, equal to the one-batch statistics up to rounding.

    Returns:
        ``(params, history, per_symbol_history, info)``: ``history[i]`` is the total
        log-likelihood of the parameters after ``i`` M-steps (``history[0]``: the initial ones;
        hmmlearn's ``monitor_.history`` holds the same values without the last), so it has up to
        ``n_iter + 1`` entries; ``per_symbol_history [len(history), K]``; ``info`` a dict with
        ``converged`` (True only when the tolerance was met without a decrease),
        ``stop_reason`` (``"tolerance"``, ``"decrease"`` or ``"n_iter"``), ``best_iteration``
        (the index into ``history`` of the returned parameters), ``best_log_likelihood``
        (``history[best_iteration]``, the maximum) and ``n_iterations`` (M-steps done).

    Raises:
        TypeError / ValueError: ``n_iter`` not an integer >= 0, ``tol`` NaN, ``reg_covar`` not a
            finite number > 0, ``update`` not letters of ``"stmcw"``, or an E-step whose
            log-likelihood is not finite (the message gives the data's magnitude and the
            covariances' eigenvalue range).
    """
    n_iter = check_n_iter(n_iter)
    tol = check_tol(tol)
    reg_covar = check_reg_covar(reg_covar)
    check_update(update)
    K = params[0].shape[0]
    X, lengths = pad_by_symbol(sequences, symbols, K, dtype=params[3].dtype,
                               device=params[3].device)
    rows = X.shape[0]
    if max_memory is not None:
        from .chunking import em_bytes_per_frame, rows_per_chunk
        per_row = em_bytes_per_frame(K, params[0].shape[1], params[2].shape[2], X.shape[3]) * X.shape[1] * K
        rows = rows_per_chunk(per_row, max_memory)
    noise = 64.0 * torch.finfo(X.dtype).eps
    history: list[float] = []
    per_symbol: list[Tensor] = []
    best, best_it, stop = params, 0, "n_iter"
    if resume is not None:
        history, per_symbol = list(resume["history"]), list(resume["per_symbol"])
        best, best_it, params = resume["best"], int(resume["best_iteration"]), resume["params"]
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_iter + 1, initial=len(history), desc=desc, leave=False)
    try:
        for it in range(len(history), n_iter + 1):
            try:
                stats = _e_step_chunks(X, lengths, params, rows)
            except Exception as e:
                if reduce is not None:        # the other ranks stop at this iteration too
                    reduce.fail(it)
                if not isinstance(e, ValueError):
                    raise
                raise ValueError(_nonfinite_cause(X, lengths, params, it, reg_covar)
                                 + f" ({e})") from None
            if reduce is not None:
                stats = reduce(stats, it)
            ll = float(stats["loglik"].sum())
            if not math.isfinite(ll):
                raise ValueError(_nonfinite_cause(X, lengths, params, it, reg_covar))
            per_symbol.append(stats["loglik"].detach().cpu())
            history.append(ll)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loglik=f"{ll:.6g}")
            if it == 0:
                best, best_it = params, 0
            else:
                best_ll = history[best_it]
                gain = ll - best_ll
                if abs(gain) <= noise * abs(best_ll):
                    gain = 0.0
                if gain < 0:
                    stop = "decrease"
                    break
                if ll >= best_ll:
                    best, best_it = params, it
                if gain < tol * abs(history[it - 1]):
                    stop = "tolerance"
                    break
            if it == n_iter:
                break
            params = m_step(stats, *params, reg_covar=reg_covar, update=update)
            if callback is not None:
                callback({"iteration": it + 1, "params": params, "history": list(history),
                          "per_symbol": list(per_symbol), "best": best,
                          "best_iteration": best_it})
    finally:
        if bar is not None:
            bar.close()
    hist_k = torch.stack(per_symbol)
    info = {"converged": stop == "tolerance", "stop_reason": stop, "best_iteration": best_it,
            "best_log_likelihood": history[best_it], "n_iterations": len(history) - 1}
    return best, history, hist_k, info
