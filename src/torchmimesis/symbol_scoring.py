"""Scoring a stack of proto-symbols (:class:`~torchmimesis.symbols.ProtoSymbols`, whose scoring
methods these are): the masked forward algorithm against every symbol, the recognized symbol
(eq 26) and the Viterbi path under one, with the covariances ``covars + noise_covar``.

A batch larger than the working-memory budget is scored in chunks of sequences (one batch's
results; :mod:`torchmimesis.chunking`); the parameter work of scoring (factorizations,
quadratic weights) is kept on the symbols until a parameter is replaced or changed in place
(:func:`~torchmimesis.fused_scoring.cached_scoring_model`). The math is the pure functions of
:mod:`torchmimesis.hmm`.
"""
from __future__ import annotations

import math

from torch import Tensor

from .chunking import rows_per_chunk, score_in_chunks, scoring_bytes_per_frame, scoring_fixed_bytes
from .fused_scoring import ScoringModel, cached_scoring_model
from .hmm import check_observations, decode, score, unobserved
from .validate import symbol_indices

__all__ = ["log_likelihood", "recognize", "viterbi", "chunk_rows", "scoring_model"]


def _check_symbols(symbols) -> None:
    if not all(hasattr(symbols, a) for a in ("startprob", "transmat", "weights", "means", "scoring_covars")):
        raise TypeError(f"symbols must be ProtoSymbols, got {type(symbols).__name__}")


def _checked(symbols, x, mask, lengths):
    return check_observations(x, mask, lengths, symbols.dim, symbols.means,
                              owner=f"the symbols (space {symbols.space!r})")


def scoring_model(symbols) -> ScoringModel:
    """The parameter work of scoring ``symbols`` (factorizations, quadratic weights), kept on
    them until a parameter is replaced or changed in place (:func:`cached_scoring_model`)."""
    _check_symbols(symbols)
    s = symbols
    return cached_scoring_model(
        s, (s.startprob, s.transmat, s.weights, s.means, s.covars, s.noise_covar),
        lambda: ScoringModel(s.startprob, s.transmat, s.weights, s.means, s.scoring_covars()))


def chunk_rows(symbols, x, max_memory) -> int | None:
    """Sequences per chunk when scoring ``x [B, T, D]`` under ``symbols`` exceeds ``max_memory``
    (bytes or a string such as ``"512MB"``; None: 512 MiB), else None."""
    _check_symbols(symbols)
    batch = isinstance(x, Tensor) and x.dim() == 3
    shape = (symbols.n_symbols, symbols.n_states, symbols.n_mix, symbols.dim)
    itemsize = symbols.means.element_size()
    rows = rows_per_chunk(scoring_bytes_per_frame(*shape, itemsize) * (x.shape[1] if batch else 1),
                          max_memory, fixed_bytes=scoring_fixed_bytes(*shape, itemsize, symbols.means.device))
    return rows if batch and x.shape[0] > rows else None


def log_likelihood(symbols, x: Tensor, mask: Tensor | None = None, lengths: Tensor | None = None,
                   missing: str = "marginal", max_memory=None) -> Tensor:
    """Masked forward algorithm against every symbol.

    Args:
        symbols: the :class:`~torchmimesis.symbols.ProtoSymbols`.
        x: ``[B, T, D]``; entries where ``mask`` is False may be anything (NaN included).
        mask: ``[B, T, D]`` bool, True = observed; missing dims are marginalized out exactly
            (``missing="paper"``: the paper's x - mu = 0 rule). A frame with every dimension
            masked contributes log-probability 0.
        lengths: ``[B]`` in ``[1, T]``; frames beyond are padding and ignored.
        max_memory: working-memory budget (bytes, or a string such as ``"512MB"``; default
            512 MiB, see :mod:`torchmimesis.chunking`): a larger batch is scored in chunks of
            sequences, with the results of one batch.

    Returns:
        ``[B, K]`` log p(x | lambda_k); exactly 0 for every symbol on a sequence with no
        observed value (the probability of observing nothing is 1).

    Raises:
        TypeError / ValueError: bad observations (named ``x``, ``mask``, ``lengths``); also a
            ``max_memory`` too small for one sequence (errors found in a chunk name it,
            ``x[i:j]: ...``).
    """
    rows = chunk_rows(symbols, x, max_memory)
    if rows is not None:
        return score_in_chunks(lambda a, b, c: log_likelihood(symbols, a, b, c, missing, math.inf),
                               x, mask, lengths, rows)
    x, mask, lengths = _checked(symbols, x, mask, lengths)
    return score(x, mask, lengths, symbols.startprob, symbols.transmat, symbols.weights, symbols.means,
                 symbols.scoring_covars(), missing=missing, model=lambda: scoring_model(symbols))


def recognize(symbols, x: Tensor, mask: Tensor | None = None, lengths: Tensor | None = None,
              missing: str = "marginal", max_memory=None) -> tuple[Tensor, Tensor]:
    """``(index [B], scores [B, K])``: the most likely symbol (eq 26) and all log-likelihoods.

    Args: as :func:`log_likelihood` (``max_memory`` included).

    Raises:
        ValueError: as :func:`log_likelihood`; also a sequence with no observed value inside its
            length (mask False everywhere): every symbol explains it equally, so no symbol can be
            recognized; the message lists those sequences.
    """
    rows = chunk_rows(symbols, x, max_memory)
    if rows is not None:
        scores = score_in_chunks(lambda a, b, c: recognize(symbols, a, b, c, missing, math.inf)[1],
                                 x, mask, lengths, rows)
        return scores.argmax(-1), scores
    x, mask, lengths = _checked(symbols, x, mask, lengths)
    none = unobserved(mask, lengths, x.shape[0], x.shape[1])
    if none is not None:
        idx = none.nonzero().squeeze(-1).tolist()
        shown = ", ".join(f"x[{i}]" for i in idx[:10]) + (" ..." if len(idx) > 10 else "")
        raise ValueError(f"{len(idx)} sequence(s) have no observed value (mask is False on "
                         f"every frame inside lengths): {shown}; a wholly unobserved "
                         f"sequence cannot be recognized")
    scores = score(x, mask, lengths, symbols.startprob, symbols.transmat, symbols.weights, symbols.means,
                   symbols.scoring_covars(), missing=missing, model=lambda: scoring_model(symbols))
    return scores.argmax(-1), scores


def viterbi(symbols, x: Tensor, mask: Tensor | None = None, lengths: Tensor | None = None, symbol=None,
            missing: str = "marginal") -> tuple[Tensor, Tensor, Tensor, Tensor | None, Tensor | None]:
    """Most likely state path of each sequence under one symbol.

    Args:
        symbols, x, mask, lengths: as :func:`log_likelihood`.
        symbol: ``[B]`` indices (or one index / name, or a list of names); None = the
            recognized symbol of each sequence (:func:`recognize`).

    Returns:
        ``(path [B, T], symbol [B], x, mask, lengths)``: long state indices (-1 on padding),
        the symbol of each path, and the checked observations.

    Raises:
        TypeError / ValueError: as :func:`recognize`; an unknown symbol name or index.
    """
    _check_symbols(symbols)
    x, mask, lengths = _checked(symbols, x, mask, lengths)
    if symbol is None:
        symbol = recognize(symbols, x, mask, lengths, missing=missing)[0]
    symbol = symbol_indices(symbol, symbols.names, x.shape[0], x.device)
    path = decode(x, mask, lengths, symbol, symbols.startprob, symbols.transmat, symbols.weights,
                  symbols.means, symbols.scoring_covars(), missing=missing)
    return path, symbol, x, mask, lengths
