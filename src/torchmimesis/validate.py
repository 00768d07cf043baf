"""Validation of HMM model parameters and of EM's options and training data.

A model that passes these checks can be scored, decoded and sampled without any repair: its
probabilities are stochastic, its covariances symmetric and positive definite (each has its own
Cholesky factor, so sampling never adds jitter). They run wherever parameters enter the library:
the :class:`~torchmimesis.hmm.GaussianMixtureHMM` and
:class:`~torchmimesis.symbols.ProtoSymbols` constructors, ``set_params``, ``load`` and
``load_state_dict``. The EM checks reject options and data for which Baum-Welch cannot return a
valid model (``reg_covar <= 0``, unknown ``update`` letters, data whose squares overflow).

``TypeError`` is raised for the wrong kind of value, ``ValueError`` for a value of the right kind
that is out of range; every message names the argument.
"""
from __future__ import annotations

import json
import math
from typing import Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from .checks import check_finite, check_float_tensor, check_int, check_number, check_tensor

__all__ = ["UPDATE_LETTERS", "check_stochastic", "check_covars", "check_psd", "check_names",
           "name_index", "symbol_indices", "check_update", "check_reg_covar", "check_n_iter",
           "check_tol", "data_limit",
           "check_data_scale", "as_param_tensor", "check_seed",
           "validate_symbol_params", "check_sequences"]

#: The parameters EM can re-estimate: startprob, transmat, means, covars, weights.
UPDATE_LETTERS = "stmcw"


def _first(bad: Tensor) -> list[int]:
    return [int(i) for i in bad.nonzero()[0].tolist()] if bad.dim() else []


def check_stochastic(p: Tensor, name: str, atol: Optional[float] = None) -> Tensor:
    """``p [..., n]`` is finite, non-negative and sums to 1 along its last dimension.

    Args:
        atol: tolerance on the sums (default 1e-6 in float64, 1e-4 below).

    Raises:
        ValueError: naming ``name``, the first offending row and the largest error.
    """
    if atol is None:
        atol = 1e-6 if p.dtype == torch.float64 else 1e-4
    if p.dim() < 1 or p.shape[-1] < 1:
        raise ValueError(f"{name} must have at least one entry along its last dimension, got "
                         f"shape {list(p.shape)}")
    if not bool(torch.isfinite(p).all()):
        raise ValueError(f"{name} must be finite (probabilities), got NaN or inf")
    if bool((p < 0).any()):
        raise ValueError(f"{name} has negative probabilities, first at index {_first(p < 0)}")
    s = p.sum(-1)
    err = (s - 1).abs()
    if bool((err > atol).any()):
        raise ValueError(f"{name} must sum to 1 along its last dimension (max error "
                         f"{float(err.max()):.3g}, first at row {_first(err > atol)})")
    return p


def _sym_tol(dtype) -> float:
    return 1e-8 if dtype == torch.float64 else 1e-4


def _check_symmetric(c: Tensor, name: str) -> Tensor:
    if c.dim() < 2 or c.shape[-1] != c.shape[-2] or c.shape[-1] < 1:
        raise ValueError(f"{name} must be [..., D, D] square matrices with D >= 1, got shape "
                         f"{list(c.shape)}")
    if not bool(torch.isfinite(c).all()):
        raise ValueError(f"{name} must be finite, got NaN or inf")
    scale = c.abs().amax(dim=(-1, -2)).clamp_min(torch.finfo(c.dtype).tiny)
    asym = (c - c.transpose(-1, -2)).abs().amax(dim=(-1, -2)) / scale
    bad = asym > _sym_tol(c.dtype)
    if bool(bad.any()):
        raise ValueError(f"{name} must be symmetric (relative asymmetry up to "
                         f"{float(asym.max()):.3g}, first at index {_first(bad)})")
    return scale


def check_covars(c: Tensor, name: str) -> Tensor:
    """``c [..., D, D]`` is finite, symmetric (relative tolerance 1e-8 in float64, 1e-4 below)
    and positive definite: its Cholesky factorization succeeds without jitter.

    Raises:
        ValueError: naming ``name``, how many matrices fail and the first one's index.
    """
    _check_symmetric(c, name)
    _, info = torch.linalg.cholesky_ex(0.5 * (c + c.transpose(-1, -2)))
    bad = info != 0
    if bool(bad.any()):
        raise ValueError(f"{name} must be positive definite: {int(bad.sum())} of "
                         f"{bad.numel()} matrices are not (Cholesky fails), first at index "
                         f"{_first(bad)}")
    return c


def check_psd(c: Tensor, name: str) -> Tensor:
    """``c [..., D, D]`` is finite, symmetric and positive SEMI-definite (the covariances of a
    converted set, singular where markers depend on fewer joints than they have coordinates):
    eigenvalues down to ``-1000 D eps`` times the matrix's largest entry count as zero.

    Raises:
        ValueError: naming ``name`` and the first matrix with a negative eigenvalue.
    """
    scale = _check_symmetric(c, name)
    D = c.shape[-1]
    tol = 1000.0 * D * torch.finfo(c.dtype).eps
    eye = torch.eye(D, dtype=c.dtype, device=c.device)
    shifted = 0.5 * (c + c.transpose(-1, -2)) + (tol * scale)[..., None, None] * eye
    _, info = torch.linalg.cholesky_ex(shifted)
    bad = info != 0
    if bool(bad.any()):
        raise ValueError(f"{name} must be positive semi-definite: {int(bad.sum())} of "
                         f"{bad.numel()} matrices have a negative eigenvalue, first at index "
                         f"{_first(bad)}")
    return c


def check_names(names, K: int, name: str = "names") -> list[str]:
    """``names`` is a sequence of ``K`` distinct, non-empty strings (not one string).

    Raises:
        TypeError: a string, a non-sequence, or an entry that is not a string.
        ValueError: not ``K`` entries, an empty entry, or repeated entries.
    """
    if isinstance(names, (str, bytes)) or not isinstance(names, Sequence):
        raise TypeError(f"{name} must be a list of {K} strings (one per symbol), got "
                        f"{type(names).__name__}")
    names = list(names)
    for i, n in enumerate(names):
        if not isinstance(n, str):
            raise TypeError(f"{name}[{i}] must be a string, got {n!r} ({type(n).__name__})")
        if not n:
            raise ValueError(f"{name}[{i}] is empty: every symbol needs a name")
    if len(names) != K:
        raise ValueError(f"{name} has {len(names)} entries, expected K = {K}")
    if len(set(names)) != K:
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"{name} must be distinct, got {names} (repeated: {dup})")
    return names


def name_index(names: list[str], name: str) -> int:
    """Index of a symbol name in ``names`` (ValueError listing the names when unknown)."""
    try:
        return names.index(name)
    except ValueError:
        raise ValueError(f"unknown symbol {name!r}; known: {names}") from None


def symbol_indices(symbol, names: list[str], B: int, device) -> Tensor:
    """``symbol`` as ``[B]`` long indices into the K ``names``: one name or index for every
    sequence, or B of them (a list or tuple of names or indices, or an integer tensor).

    Raises:
        ValueError: an unknown name (the message lists the names), not ``[B]``, or an index
            outside ``[0, K)``.  TypeError: float or bool indices.
    """
    K = len(names)
    if isinstance(symbol, str):
        symbol = [name_index(names, symbol)] * B
    elif isinstance(symbol, int):
        symbol = [symbol] * B
    elif isinstance(symbol, (list, tuple)):
        symbol = [name_index(names, s) if isinstance(s, str) else int(s) for s in symbol]
    symbol = torch.as_tensor(symbol, device=device)
    if symbol.dtype.is_floating_point or symbol.dtype == torch.bool:
        raise TypeError(f"symbol must hold integer indices or names, got {symbol.dtype}")
    if tuple(symbol.shape) != (B,):
        raise ValueError(f"symbol must have shape [B] = [{B}], got {list(symbol.shape)}")
    if bool((symbol < 0).any()) or bool((symbol >= K).any()):
        raise ValueError(f"symbol indices must lie in [0, {K - 1}]")
    return symbol.long()


def check_update(update) -> str:
    """``update`` is a non-empty string of distinct letters from ``"stmcw"`` (startprob,
    transmat, means, covars, weights), the parameters EM re-estimates.

    Raises:
        TypeError: not a string.  ValueError: empty, an unknown or a repeated letter.
    """
    if not isinstance(update, str):
        raise TypeError(f"update must be a string of letters from {UPDATE_LETTERS!r}, got "
                        f"{update!r} ({type(update).__name__})")
    unknown = sorted(set(update) - set(UPDATE_LETTERS))
    if not update or unknown or len(set(update)) != len(update):
        why = (f"unknown letters {unknown}" if unknown else
               "an empty string" if not update else "repeated letters")
        raise ValueError(f"update must be a non-empty string of distinct letters from "
                         f"{UPDATE_LETTERS!r} (s: startprob, t: transmat, m: means, c: covars, "
                         f"w: weights), got {update!r} ({why})")
    return update


def check_reg_covar(reg_covar) -> float:
    """``reg_covar`` is a finite number > 0: without it a collapsing component makes a singular
    covariance, and EM's log-likelihood unbounded."""
    return check_number(reg_covar, "reg_covar", low=0.0, low_open=True)


def check_n_iter(n_iter) -> int:
    """``n_iter`` is an integer >= 0 (the most M-steps; 0 evaluates the initial model only)."""
    return check_int(n_iter, "n_iter", low=0)


def check_tol(tol) -> float:
    """``tol`` is a finite number >= 0 (the relative gain below which EM has converged), or
    ``-math.inf`` (never stop on the gain: run all ``n_iter`` iterations unless it decreases)."""
    v = check_number(tol, "tol", finite=False)
    if v == -math.inf:
        return v
    return check_number(tol, "tol", low=0.0)


def data_limit(dtype) -> float:
    """Largest magnitude of data that EM and scoring accept in ``dtype``: ``1e-4`` times the
    square root of the largest float (about 1.3e150 in float64, 1.8e15 in float32), so squares
    and their sums over many frames and dimensions stay finite."""
    return math.sqrt(torch.finfo(dtype).max) * 1e-4


def check_data_scale(x: Tensor, name: str, dtype, where: Optional[Tensor] = None) -> Tensor:
    """Every (observed, where ``where`` is given) value of ``x`` is below :func:`data_limit`.

    Raises:
        ValueError: naming ``name``, the largest magnitude and the limit.
    """
    if x.numel() == 0:
        return x
    a = x.detach().abs()
    if where is not None:
        a = torch.where(where, a, torch.zeros((), dtype=a.dtype, device=a.device))
    amax = float(a.max())
    lim = data_limit(dtype)
    if amax >= lim:
        raise ValueError(f"{name} has values up to {amax:.3g} in magnitude: the Gaussian "
                         f"statistics square the data, which overflows {str(dtype).replace('torch.', '')} "
                         f"above about {lim:.2g}; rescale the data (e.g. to metres or radians)")
    return x


def as_param_tensor(v, name: str, shape: tuple, dtype, device) -> Tensor:
    """A real parameter given as a tensor, array or nested list -> ``dtype`` on ``device``,
    of exactly ``shape`` and finite.

    Raises:
        TypeError: complex or bool values, or something that is not numbers.
        ValueError: another shape, NaN or inf.
    """
    if not isinstance(v, Tensor):
        try:                 # through NumPy: a list of floats stays float64 (torch: float32)
            a = np.asarray(v)
            if a.dtype.kind not in "biufc":
                raise TypeError(f"dtype {a.dtype}")
            v = torch.from_numpy(a)
        except (TypeError, ValueError, RuntimeError) as e:
            raise TypeError(f"{name} must be a real tensor of shape {list(shape)}, got "
                            f"{type(v).__name__} ({e})") from None
    if v.is_complex() or v.dtype == torch.bool:
        raise TypeError(f"{name} must hold real numbers, got dtype {v.dtype}")
    if tuple(v.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(v.shape)}")
    v = v.to(dtype=dtype, device=device)
    check_float_tensor(v, name, finite=True, dtypes=(dtype,))
    return v


def check_seed(seed) -> int:
    """``seed`` is an integer in ``[0, 2**63 - 1]`` (a ``torch.Generator`` seed)."""
    return check_int(seed, "seed", low=0, high=2 ** 63 - 1)


def _check_tensor(v, name: str, shape: tuple, ref: Tensor) -> None:
    if not isinstance(v, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {list(shape)}, got "
                        f"{type(v).__name__}")
    if tuple(v.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(v.shape)}")
    if v.dtype != ref.dtype:
        raise TypeError(f"{name} has dtype {v.dtype}, expected {ref.dtype} (as means)")
    if v.device != ref.device:
        raise ValueError(f"{name} is on {v.device}, expected {ref.device} (as means)")
    if not bool(torch.isfinite(v).all()):
        raise ValueError(f"{name} contains NaN or inf")


def validate_symbol_params(startprob, transmat, weights, means, covars, names, noise_covar=None,
                           joint_means=None, joint_covars=None, cross_covars=None,
                           meta=None) -> dict:
    """Check the parameters of K stacked proto-symbols (:class:`~torchmimesis.symbols.ProtoSymbols`).

    Args:
        startprob ``[K, N]``, transmat ``[K, N, N]``, weights ``[K, N, M]``,
        means ``[K, N, M, D]``, covars ``[K, N, M, D, D]``: float32/float64 tensors of one
        dtype and device, K, N, M, D >= 1.
        names: K distinct non-empty strings.
        noise_covar ``[D, D]``, joint_means ``[K, N, M, J]``, joint_covars ``[K, N, M, J, J]``,
        cross_covars ``[K, N, M, J, D]``: optional.  meta: a JSON-serialisable dict or None.

    Rules: finite; stochastic ``startprob``, ``transmat`` rows, ``weights``; ``covars``
    symmetric positive definite, or with a ``noise_covar`` positive semi-definite and
    ``covars + noise_covar`` positive definite; ``noise_covar`` symmetric positive
    semi-definite; ``joint_covars`` symmetric positive definite.

    Returns:
        The parameters by name, ``names`` as a list.

    Raises:
        TypeError / ValueError: the first check that fails, naming the parameter.
    """
    if not isinstance(means, Tensor) or means.dim() != 4:
        raise ValueError(f"means must be a tensor [K, N, M, D], got "
                         f"{list(means.shape) if isinstance(means, Tensor) else type(means).__name__}")
    if means.is_complex() or means.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"means must be a float32 or float64 tensor, got dtype {means.dtype}")
    K, N, M, D = means.shape
    if min(K, N, M, D) < 1:
        raise ValueError(f"means must have K, N, M, D >= 1 (at least one symbol, state, "
                         f"component and dimension), got shape {list(means.shape)}")
    req = {"startprob": (startprob, (K, N)), "transmat": (transmat, (K, N, N)),
           "weights": (weights, (K, N, M)), "means": (means, (K, N, M, D)),
           "covars": (covars, (K, N, M, D, D))}
    for name, (v, shape) in req.items():
        _check_tensor(v, name, shape, means)
    check_stochastic(startprob, "startprob")
    check_stochastic(transmat, "transmat")
    check_stochastic(weights, "weights")
    names = check_names(names, K)
    if noise_covar is not None:
        _check_tensor(noise_covar, "noise_covar", (D, D), means)
        check_psd(noise_covar, "noise_covar")
        check_psd(covars, "covars")
        try:
            check_covars(covars + noise_covar, "covars + noise_covar")
        except ValueError as e:
            raise ValueError(f"{e} (the scoring covariances; give a noise_covar > 0)") from None
    else:
        try:
            check_covars(covars, "covars")
        except ValueError as e:
            raise ValueError(f"{e} (a set without noise_covar is scored with covars itself)"
                             ) from None
    J = None
    if joint_means is not None:
        if not isinstance(joint_means, Tensor) or joint_means.dim() != 4 \
                or tuple(joint_means.shape[:3]) != (K, N, M):
            raise ValueError(f"joint_means must have shape [K, N, M, J] = [{K}, {N}, {M}, J], "
                             f"got {list(getattr(joint_means, 'shape', []))}")
        J = joint_means.shape[-1]
        _check_tensor(joint_means, "joint_means", (K, N, M, J), means)
    if joint_covars is not None:
        if J is None:
            raise ValueError("joint_covars given without joint_means")
        _check_tensor(joint_covars, "joint_covars", (K, N, M, J, J), means)
        check_covars(joint_covars, "joint_covars")
    if cross_covars is not None:
        if J is None:
            raise ValueError("cross_covars given without joint_means")
        _check_tensor(cross_covars, "cross_covars", (K, N, M, J, D), means)
    if meta is not None:
        if not isinstance(meta, dict):
            raise TypeError(f"meta must be a dict, got {type(meta).__name__}")
        try:
            json.dumps(meta, sort_keys=True)
        except (TypeError, ValueError) as e:
            raise ValueError(f"meta must be JSON-serialisable: {e}") from None
    return {"startprob": startprob, "transmat": transmat, "weights": weights, "means": means,
            "covars": covars, "noise_covar": noise_covar, "joint_means": joint_means,
            "joint_covars": joint_covars, "cross_covars": cross_covars, "names": names}


def check_sequences(sequences, name: str, dim: int | None = None,
                    dtype: torch.dtype = torch.float64) -> list[Tensor]:
    """Validate training sequences: a list of ``[T_i, D]`` tensors with one D.

    Args:
        sequences: a list (or tuple) of ``[T_i, D]`` float32/float64 tensors, one ``[T, D]``
            tensor (one sequence), or one ``[S, T, D]`` tensor (S sequences of equal length).
        name: how messages name the argument.
        dim: the required D, or None (the first sequence's).
        dtype: the model's dtype, which bounds the data's magnitude (:func:`data_limit`).

    Returns:
        The sequences as a list of ``[T_i, D]`` tensors.

    Raises:
        TypeError: not tensors, or complex, integer, bool, float16 or bfloat16 tensors.
        ValueError: no sequence, a sequence of 0 frames, another D, NaN or inf (training data
            must be complete), or values so large that their squares overflow ``dtype``.
    """
    if isinstance(sequences, Tensor):
        check_tensor(sequences, name)
        if sequences.dim() == 2:
            sequences = [sequences]
        elif sequences.dim() == 3:
            sequences = list(sequences)
        else:
            raise ValueError(f"{name} must be a list of [T, D] tensors (or one [T, D] or "
                             f"[S, T, D] tensor), got a tensor of shape {list(sequences.shape)}")
    if isinstance(sequences, (str, bytes, dict)) or not hasattr(sequences, "__iter__"):
        raise TypeError(f"{name} must be a list of [T, D] tensors, got {type(sequences).__name__}")
    sequences = list(sequences)
    if len(sequences) == 0:
        raise ValueError(f"{name} is empty: expected at least one [T, D] sequence")
    out = []
    for i, s in enumerate(sequences):
        check_float_tensor(s, f"{name}[{i}]", ndim=2, shape="[T, D]")
        if s.shape[0] < 1:
            raise ValueError(f"{name}[{i}] has 0 frames: every sequence needs at least one")
        if s.shape[1] < 1:
            raise ValueError(f"{name}[{i}] has D = 0: every frame needs at least one value")
        if dim is not None and s.shape[1] != dim:
            raise ValueError(f"{name}[{i}] has D = {s.shape[1]}, expected D = {dim}")
        dim = s.shape[1]
        check_finite(s, f"{name}[{i}]")
        check_data_scale(s, f"{name}[{i}]", dtype)
        out.append(s)
    return out
