"""Fitting HMMs to a data set: the checks of the data and options, the starting parameters
(in one process, or over the ranks of a process group) and the EM loop of
:func:`torchmimesis.em.fit_em`.

- :func:`fit_symbols` trains K proto-symbols from ``{name: sequences}``, all K in one batched
  EM pass per iteration (:meth:`torchmimesis.symbols.ProtoSymbols.fit`);
- :func:`fit_hmm` trains one HMM from its sequences, from the k-means initialization or from
  its current parameters (:meth:`torchmimesis.hmm.GaussianMixtureHMM.fit`).

Both return stacked parameters (``startprob [K, N]``, ..., ``covars [K, N, M, D, D]``) and EM's
history; the modules hold them. The distributed part is :mod:`torchmimesis.distributed`.
"""
from __future__ import annotations

import torch

from .checks import check_choice, check_device, check_float_dtype, check_int
from .chunking import parse_memory
from .conversion_steps import SPACES
from .distributed import prepare_fit, rank_and_size, resolve_group
from .em import check_topology, fit_em, min_frames
from .em_init import init_params
from .validate import (check_n_iter, check_names, check_reg_covar, check_seed, check_sequences,
                       check_tol, check_update)

__all__ = ["fit_symbols", "fit_hmm"]


def fit_symbols(dataset: dict, n_states: int = 20, n_mix: int = 3,
                topology: str = "left-to-right", max_jump: int = 1, n_iter: int = 20,
                tol: float = 1e-4, seed: int = 0, reg_covar: float = 1e-3, progress: bool = True,
                space: str = "joint", dtype=torch.float64, device=None, meta: dict | None = None,
                process_group=None, callback=None, resume: dict | None = None, max_memory=None):
    """Train one HMM per class, all K together in one batched EM pass per iteration.

    Args:
        dataset: ``{name: sequences}`` with non-empty string names; each class's
            sequences are a list of ``[T_i, D]`` float32/float64 tensors, one ``[T, D]``
            tensor (one sequence) or one ``[S, T, D]`` tensor (S sequences of equal
            length); one D for every sequence.
        n_states, n_mix: N and M (integers >= 1).  topology, max_jump: see
            :class:`~torchmimesis.hmm.GaussianMixtureHMM`.
        n_iter: most M-steps (integer >= 0).  tol: relative tolerance on the total
            log-likelihood.
        seed: k-means seed (same seed -> same model).  reg_covar: > 0, added to
            covariance diagonals.  progress: tqdm bar (rank 0 only).  dtype/device: of
            the model (float32 or float64, default float64; default device: the data's).
        space: tag of the symbols' space (checked here, recorded by the caller).
        meta: entries added to (or replacing) the recorded ``meta``.
        process_group: ``None`` (train on the union of every rank's ``dataset`` when
            ``torch.distributed`` is initialised with several ranks, else on this
            ``dataset``), ``False`` (this process's data only) or a ``ProcessGroup``. In a
            distributed fit each rank passes its shard (a symbol may have an empty list on
            a rank), the statistics are all-reduced once per iteration, the initialization
            is computed on rank 0 from the union and broadcast, and every rank returns the
            same parameters: those of the single-process fit on the union taken in rank
            order (see :mod:`torchmimesis.distributed`). ``meta["distributed"]`` then
            records ``world_size`` and ``allreduce_bytes_per_iteration``.
        callback, resume: per-iteration state out and a state to continue from (checkpoints;
            see :func:`torchmimesis.em.fit_em`).
        max_memory: None (one E-step over every sequence) or a budget such as ``"512MB"``:
            the E-step of each iteration runs in chunks of sequences within it.

    Returns:
        ``(params, names, meta, history, history_per_symbol)``: the best iterate of EM (never
        worse than any evaluated one) as the stacked ``(startprob, transmat, weights, means,
        covars)``, the K names, and the total log-likelihood of the parameters after 0, 1, ...
        M-steps (list) and per symbol (``[len(history), K]``). ``meta`` records the options and
        EM's outcome: ``converged`` (True only when the tolerance was met without a decrease),
        ``stop_reason`` (``"tolerance"``, ``"decrease"`` or ``"n_iter"``), ``best_iteration``
        (index into the history of the returned parameters), ``best_log_likelihood`` (the
        maximum of the history), ``n_iterations`` (M-steps done) and ``n_sequences`` per class.

    Raises:
        TypeError / ValueError: a dataset that is not a dict of such sequences (complex,
            integer, float16, NaN, values whose squares overflow ``dtype``), options out
            of range (``reg_covar <= 0``, ``n_iter < 0``, non-integer ``n_states``),
            sequences too short for a left-to-right model, or an EM failure with its cause.
            In a distributed fit every rank raises when any rank's input is bad, when a rank
            holds no sequence or no rank holds one of a symbol, or when the ranks disagree
            on the names, the dimension, the dtype or an option (checked before the first
            iteration, so no rank waits forever).
    """
    group = resolve_group(process_group)
    try:
        check_topology(topology, max_jump, n_states)
        check_int(n_mix, "n_mix", low=1)
        n_iter, tol, reg_covar = check_n_iter(n_iter), check_tol(tol), check_reg_covar(reg_covar)
        seed = check_seed(seed)
        check_float_dtype(dtype)
        check_choice(space, "space", SPACES)
        if device is not None:
            device = check_device(device)
        if max_memory is not None:
            parse_memory(max_memory)
        names, seqs, syms, counts = _training_data(dataset, n_states, topology, max_jump, dtype,
                                                   allow_empty=group is not None)
        error = None
    except (TypeError, ValueError) as e:
        if group is None:
            raise
        names, seqs, syms, counts, error = None, [], [], {}, e
    K = len(names) if names else 0
    init = lambda s, k: init_params(s, k, K, n_states, n_mix, topology, max_jump,  # noqa: E731
                                    seed=seed, reg_covar=reg_covar, dtype=dtype,
                                    device=device if device is not None else s[0].device)
    options = {"n_states": n_states, "n_mix": n_mix, "topology": topology,
               "max_jump": max_jump, "n_iter": n_iter, "tol": tol, "seed": seed,
               "reg_covar": reg_covar, "space": space}
    params, reduce, counts, comm, progress = _starting_params(
        group, error, names, seqs, syms, counts, options, n_states, n_mix, dtype, device, init,
        "ProtoSymbols.fit", progress)
    extra = {} if group is None else {"distributed": comm}
    params, hist, hist_k, info = fit_em(seqs, syms, params, n_iter=n_iter, tol=tol,
                                        reg_covar=reg_covar, progress=progress,
                                        desc=f"EM {K} symbols", reduce=reduce,
                                        callback=callback, resume=resume,
                                        max_memory=max_memory)
    m = {"topology": topology, "max_jump": max_jump, "n_iter": n_iter, "tol": tol,
         "seed": seed, "reg_covar": reg_covar, **info, "n_sequences": counts, **extra}
    m.update(meta or {})
    return params, names, m, hist, hist_k


def fit_hmm(sequences, current, topology: str, max_jump: int, n_iter: int = 20,
            tol: float = 1e-4, seed: int = 0, progress: bool = True, reg_covar: float = 1e-3,
            init: bool = True, update: str = "stmcw", process_group=None):
    """Baum-Welch of one HMM on a list of ``[T_i, D]`` sequences (one padded batch).

    Args:
        sequences: list of ``[T_i, D]`` float32/float64 tensors, or one ``[T, D]`` tensor
            (one sequence), or one ``[S, T, D]`` tensor (S sequences of equal length).
        current: the model's parameters stacked as one symbol (``startprob [1, N]``, ...,
            ``covars [1, N, M, D, D]``): its shape, dtype and device, and the start with
            ``init=False``.
        topology, max_jump: the model's (see :class:`~torchmimesis.hmm.GaussianMixtureHMM`).
        n_iter: most M-steps (integer >= 0).  tol: relative convergence tolerance.
        seed: seeds the k-means initialization (same seed -> same model).
        progress: tqdm bar.  reg_covar: > 0, added to every covariance diagonal.
        init: False starts from ``current`` (hmmlearn's ``init_params=""``).
        update: which parameters EM re-estimates (hmmlearn's ``params``: letters of
            ``"stmcw"``).
        process_group: ``None`` (under an initialised ``torch.distributed`` with several
            ranks: train on the union of every rank's ``sequences``), ``False`` (this
            process's sequences only) or a ``ProcessGroup``; as in :func:`fit_symbols` (the
            starting parameters are rank 0's, broadcast, also with ``init=False``).

    Returns:
        ``(params, history, info)``: the best iterate of EM (never worse than any evaluated
        one) stacked as ``current``, the log-likelihood of the parameters after 0, 1, ...
        M-steps, and EM's outcome (``converged``, ``stop_reason``, ``best_iteration``,
        ``best_log_likelihood``, ``n_iterations``; see :func:`torchmimesis.em.fit_em`).

    Raises:
        TypeError / ValueError: bad sequences (see :func:`torchmimesis.validate.check_sequences`:
            complex, integer, float16, NaN, values whose squares overflow), ``n_iter``,
            ``tol``, ``reg_covar`` <= 0, ``update``, ``seed``, or sequences too short for a
            left-to-right model.
    """
    N, M, D = current[3].shape[1:]
    group = resolve_group(process_group)
    try:
        n_iter, tol = check_n_iter(n_iter), check_tol(tol)
        reg_covar = check_reg_covar(reg_covar)
        check_update(update)
        seed = check_seed(seed)
        seqs = check_sequences(sequences, "sequences", D, dtype=current[3].dtype)
        need = min_frames(N, topology, max_jump)
        shortest = min(s.shape[0] for s in seqs)
        if init and shortest < need:
            raise ValueError(
                f"n_states={N} needs sequences of at least {need} frames with a "
                f"left-to-right topology and max_jump={max_jump} (it cannot skip "
                f"states), but the shortest sequence has {shortest}: use fewer states, a "
                f"larger max_jump or topology='ergodic'")
        error = None
    except (TypeError, ValueError) as e:
        if group is None:
            raise
        seqs, error = [], e
    f = dict(dtype=current[3].dtype, device=current[3].device)
    syms = [0] * len(seqs)
    start = lambda s, k: (init_params(s, k, 1, N, M, topology, max_jump,  # noqa: E731
                                      seed=seed, reg_covar=reg_covar, **f) if init else current)
    options = {"n_states": N, "n_mix": M, "topology": topology,
               "max_jump": max_jump, "n_iter": n_iter, "tol": tol, "seed": seed,
               "reg_covar": reg_covar, "init": init, "update": update}
    params, reduce, _, _, progress = _starting_params(
        group, error, ["hmm"], seqs, syms, {"hmm": len(seqs)}, options, N, M, f["dtype"],
        f["device"], start, "GaussianMixtureHMM.fit", progress)
    params, hist, _, info = fit_em(seqs, syms, params, n_iter=n_iter, tol=tol,
                                   reg_covar=reg_covar, progress=progress, update=update,
                                   reduce=reduce)
    return params, hist, info


def _starting_params(group, error, names, seqs, syms, counts, options, n_states, n_mix, dtype,
                     device, init, what, progress):
    """``(params, reduce, counts, comm, progress)`` before the first EM iteration: ``init``'s
    parameters in one process; in a process group those that :func:`~torchmimesis.distributed.
    prepare_fit` agrees on and broadcasts, its reducer, the global counts and its
    communication record, and the bar on rank 0 only."""
    if group is None:
        return init(seqs, syms), None, counts, None, progress
    params, reduce, counts, comm = prepare_fit(group, error, names, seqs, syms, counts, options,
                                               n_states, n_mix, dtype, device, init, what=what)
    return params, reduce, counts, comm, progress and rank_and_size(group)[0] == 0


def _training_data(dataset, n_states: int, topology: str, max_jump: int, dtype,
                   allow_empty: bool = False):
    """Checked training data of :func:`fit_symbols`: ``(names, sequences, symbol indices,
    {name: count})``; ``allow_empty`` lets a class have no sequence (a shard of a distributed fit)."""
    if not isinstance(dataset, dict):
        raise TypeError(f"dataset must be a dict {{name: [Tensor[T, D], ...]}}, got "
                        f"{type(dataset).__name__}")
    if len(dataset) == 0:
        raise ValueError("dataset is empty: expected at least one class")
    for key in dataset:
        if not isinstance(key, str) or not key:
            raise TypeError(f"dataset keys must be non-empty strings (the symbol names), "
                            f"got {key!r} ({type(key).__name__})")
    names = check_names(list(dataset), len(dataset), "dataset keys")
    seqs, syms, D, counts = [], [], None, {}
    for k, name in enumerate(names):
        items = dataset[name]
        if isinstance(items, (list, tuple)) and len(items) == 0:
            if allow_empty:
                counts[name] = 0
                continue
            raise ValueError(f"dataset[{name!r}] is empty: every class needs at least one "
                             f"sequence")
        cs = check_sequences(items, f"dataset[{name!r}]", D, dtype=dtype)
        D = cs[0].shape[1]
        need = min_frames(n_states, topology, max_jump)
        short = min(s.shape[0] for s in cs)
        if short < need:
            raise ValueError(
                f"n_states={n_states} needs sequences of at least {need} frames with a "
                f"left-to-right topology and max_jump={max_jump} (it cannot skip states), "
                f"but dataset[{name!r}] has one of {short}: use fewer states, a larger "
                f"max_jump or topology='ergodic'")
        seqs += cs
        syms += [k] * len(cs)
        counts[name] = len(cs)
    return names, seqs, syms, counts
