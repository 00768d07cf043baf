"""Scoring inputs of any size within a memory budget: chunks of a batch, and streams.

The forward algorithm scores every sequence independently, so a batch ``x [B, T, D]`` can be
scored in chunks of rows whose results, concatenated, are those of the whole batch. The chunk
size comes from a memory budget (``max_memory``: bytes, or a string such as ``"512MB"``,
``"2 GiB"``), less the working memory of a call that does not grow with the batch
(:func:`scoring_fixed_bytes`), divided by an estimate of the working memory per sequence
(:func:`scoring_bytes_per_frame` times the frames). :func:`stream_log_likelihood` does the same
for an iterable of sequences of different lengths (a generator, a folder read file by file):
it holds one chunk at a time and yields one result per sequence, in order.
"""
from __future__ import annotations

import math
import re
from typing import Callable, Iterable, Iterator

import torch
from torch import Tensor

from .checks import check_device, check_int, check_lengths

#: The default budget of working memory for scoring (bytes).
DEFAULT_MAX_MEMORY = 512 * 2 ** 20

_UNITS = {"": 1, "b": 1, "k": 10 ** 3, "kb": 10 ** 3, "m": 10 ** 6, "mb": 10 ** 6, "g": 10 ** 9,
          "gb": 10 ** 9, "t": 10 ** 12, "tb": 10 ** 12, "kib": 2 ** 10, "mib": 2 ** 20,
          "gib": 2 ** 30, "tib": 2 ** 40}


def parse_memory(value, name: str = "max_memory") -> int:
    """A memory budget in bytes.

    Args:
        value: None (:data:`DEFAULT_MAX_MEMORY`), a positive int or float (bytes; ``math.inf``:
            no limit), or a string: a number and a unit of ``B, KB, MB, GB, TB`` (powers of
            1000; ``K, M, G, T`` too) or ``KiB, MiB, GiB, TiB`` (powers of 1024),
            case-insensitive, e.g. ``"512MB"``, ``"1.5 GiB"``.

    Returns:
        Bytes (an int; a very large int for ``math.inf``).

    Raises:
        TypeError: a bool or another type.  ValueError: a non-positive or NaN number, or a
            string that is not a number and a unit.
    """
    if value is None:
        return DEFAULT_MAX_MEMORY
    if isinstance(value, bool):
        raise TypeError(f"{name} must be a number of bytes or a string such as '512MB', got {value!r}")
    if isinstance(value, str):
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", value)
        if not m or m.group(2).lower() not in _UNITS:
            raise ValueError(f"{name} must be a number and a unit such as '512MB' or '2GiB' "
                             f"(B, KB, MB, GB, TB, KiB, MiB, GiB, TiB), got {value!r}")
        number = float(m.group(1)) * _UNITS[m.group(2).lower()]
    elif isinstance(value, (int, float)):
        number = float(value)
    else:
        raise TypeError(f"{name} must be a number of bytes or a string such as '512MB', got "
                        f"{type(value).__name__}")
    if math.isnan(number) or number <= 0:
        raise ValueError(f"{name} must be a positive number of bytes, got {value!r}")
    return 2 ** 62 if math.isinf(number) else int(number)


def _sizes(*sizes) -> tuple:
    return tuple(check_int(v, n, low=1) for v, n in zip(sizes, ("n_symbols", "n_states", "n_mix", "dim")))


def scoring_bytes_per_frame(n_symbols: int, n_states: int, n_mix: int, dim: int,
                            itemsize: int = 8) -> int:
    """Working memory of scoring one frame against K symbols that grows with the batch (an upper
    estimate, in bytes).

    Per frame the scorer holds the masked, centred and mask-sorted copies of the frame, its
    observed entries and the integer key of its mask pattern (``D`` values each, about six in
    all) and the state log-densities with their scattered copy and the forward pass's rows
    (``K N`` values, a few copies), in the scoring dtype (``itemsize`` bytes a value):
    ``itemsize (6 D + 4 K N)``. The quadratic features and the component log-densities
    (``D(D+1)/2 + D + 1`` and ``K N M`` values a frame) only ever exist for one block of frames
    at a time: see :func:`scoring_fixed_bytes`. Measured peaks grow by 2.7 KB a frame at
    K, N, M, D = 9, 20, 3, 32 in float32 (3.6 KB estimated) and stay below the estimate for
    other shapes, masked or not, in float32 and float64.
    """
    K, N, M, D = _sizes(n_symbols, n_states, n_mix, dim)
    return check_int(itemsize, "itemsize", low=1) * (6 * D + 4 * K * N)


#: Frames the mixture scorer turns into quadratic features at a time, per device type.
SCORING_BLOCK_FRAMES = {"cpu": 1024}
#: The block on other devices (CUDA).
SCORING_BLOCK_FRAMES_ACCELERATOR = 65536


def scoring_fixed_bytes(n_symbols: int, n_states: int, n_mix: int, dim: int,
                        itemsize: int = 8, device="cpu") -> int:
    """Working memory of one scoring call that does not grow with the batch (an upper estimate,
    in bytes).

    The quadratic features and the component log-densities of one block of frames
    (``D(D+1)/2 + D + 1 + K N M`` values a frame; 1,024 frames on the CPU, 65,536 on CUDA) in
    the scoring dtype, and the float64 parameter work of one mask pattern: the precisions, their
    factors and Schur complements and the quadratic weights (``K N M (3 D^2 + D(D+1)/2 + D + 1)``
    values).

    Raises:
        TypeError / ValueError: sizes or ``itemsize`` not integers >= 1, ``device`` not a
            device.
    """
    K, N, M, D = _sizes(n_symbols, n_states, n_mix, dim)
    itemsize = check_int(itemsize, "itemsize", low=1)
    kind = check_device(device).type
    block = SCORING_BLOCK_FRAMES.get(kind, SCORING_BLOCK_FRAMES_ACCELERATOR)
    features = D * (D + 1) // 2 + D + 1
    C = K * N * M
    return itemsize * block * (features + C) + 8 * C * (3 * D * D + features)


def em_bytes_per_frame(n_symbols: int, n_states: int, n_mix: int, dim: int) -> int:
    """Working memory of the E-step per padded frame slot of one symbol (an upper estimate, in
    bytes): the quadratic features of the centred frame and the moments' operands
    (``D(D+1)/2 + D + 1``), the component densities and responsibilities (``N M``, a few
    copies) and the forward, backward and posterior rows (``N``, several), in float64."""
    _, N, M, D = _sizes(n_symbols, n_states, n_mix, dim)
    features = D * (D + 1) // 2 + D + 1
    return 8 * (features + 4 * N * M + 10 * N + D)


def rows_per_chunk(bytes_per_row: int, max_memory, name: str = "max_memory",
                   fixed_bytes: int = 0) -> int:
    """How many sequences of ``bytes_per_row`` fit in the budget beside ``fixed_bytes`` (the
    working memory of a call that does not grow with the batch).

    Raises:
        ValueError: the budget is smaller than one sequence (the message gives both).
    """
    budget = parse_memory(max_memory, name)
    fixed = max(0, int(fixed_bytes))
    rows = max(0, budget - fixed) // max(1, int(bytes_per_row))
    if rows < 1:
        need = int(bytes_per_row) + fixed
        part = f", of which {fixed} do not grow with the batch" if fixed else ""
        raise ValueError(f"{name} = {max_memory!r} ({budget} bytes) is smaller than the working "
                         f"memory of one sequence ({need} bytes{part}); raise it")
    return int(rows)


def score_in_chunks(score: Callable, x: Tensor, mask: Tensor | None, lengths, rows: int) -> Tensor:
    """``score(x[i:j], mask[i:j], lengths[i:j])`` over chunks of ``rows`` sequences, concatenated.

    Each chunk keeps only the frames up to its longest sequence. An error in a chunk names it
    (``x[i:j]: ...``).

    Args:
        score: maps ``(x [b, T', D], mask or None, lengths [b] or None)`` to ``[b, ...]``.
        x: ``[B, T, D]``; mask ``[B, T, D]`` or None; lengths ``[B]`` or None.
    """
    B, T = x.shape[0], x.shape[1]
    if lengths is not None:
        lengths = check_lengths(lengths, B, T, x.device)
    out = []
    for i in range(0, B, rows):
        j = min(B, i + rows)
        lc = None if lengths is None else lengths[i:j]
        Tc = T if lc is None else int(lc.max())
        mc = None if mask is None else mask[i:j, :Tc]
        try:
            out.append(score(x[i:j, :Tc], mc, lc))
        except (TypeError, ValueError) as e:
            raise type(e)(f"x[{i}:{j}]: {e}") from None
    return torch.cat(out)


# ----------------------------------------------------------------------------- streams

def _item(item, i: int):
    """``(x [T, D], mask [T, D] or None)`` from a stream item."""
    if isinstance(item, Tensor):
        x, mask = item, None
    elif isinstance(item, (tuple, list)) and len(item) == 2:
        x, mask = item
    else:
        raise TypeError(f"sequences[{i}] must be a [T, D] tensor or an (x [T, D], mask [T, D]) "
                        f"pair, got {type(item).__name__}")
    if not isinstance(x, Tensor) or x.dim() != 2:
        raise ValueError(f"sequences[{i}] must be a [T, D] tensor, got "
                         f"{list(x.shape) if isinstance(x, Tensor) else type(x).__name__}")
    if mask is not None and (not isinstance(mask, Tensor) or tuple(mask.shape) != tuple(x.shape)):
        raise ValueError(f"sequences[{i}]'s mask must be a bool tensor of x's shape "
                         f"{list(x.shape)}")
    return x, mask


def _pad(batch: list, dtype, device):
    B = len(batch)
    T = max(x.shape[0] for x, _ in batch)
    D = batch[0][0].shape[1]
    x = torch.zeros(B, T, D, dtype=dtype, device=device)
    masks = any(m is not None for _, m in batch)
    mask = torch.zeros(B, T, D, dtype=torch.bool, device=device) if masks else None
    for b, (xi, mi) in enumerate(batch):
        x[b, :xi.shape[0]] = xi.to(device=device, dtype=dtype)
        if mask is not None:
            mask[b, :xi.shape[0]] = True if mi is None else mi.to(device)
    lengths = torch.tensor([xi.shape[0] for xi, _ in batch], device=device)
    return x, mask, lengths


def stream_log_likelihood(symbols, sequences: Iterable, max_memory=None,
                          missing: str = "marginal") -> Iterator[Tensor]:
    """Score a stream of sequences against every symbol with bounded memory.

    Args:
        symbols: a :class:`~torchmimesis.symbols.ProtoSymbols`.
        sequences: any iterable (a generator, a folder read lazily) of ``x [T_i, D]`` tensors
            or ``(x [T_i, D], mask [T_i, D])`` pairs.
        max_memory: budget of one chunk (see :func:`parse_memory`); the chunk grows until the
            next sequence would not fit beside :func:`scoring_fixed_bytes`.

    Yields:
        ``[K]`` log-likelihoods, one per sequence, in the input's order (equal to
        ``symbols.log_likelihood`` of the padded batch of all of them).

    Raises:
        TypeError / ValueError: an item that is not a sequence (naming its index), one
            sequence larger than the budget, or the errors of ``symbols.log_likelihood``.
    """
    return _stream(symbols, sequences, max_memory, missing, recognize=False)


def _stream(symbols, sequences, max_memory, missing, recognize):
    shape = (symbols.n_symbols, symbols.n_states, symbols.n_mix, symbols.dim)
    itemsize = symbols.means.element_size()
    dtype, device = symbols.means.dtype, symbols.means.device
    per_frame = scoring_bytes_per_frame(*shape, itemsize)
    budget = parse_memory(max_memory) - scoring_fixed_bytes(*shape, itemsize, device)
    batch: list = []
    longest = start = 0
    for i, item in enumerate(sequences):
        x, mask = _item(item, i)
        need = per_frame * x.shape[0]
        if need > budget:
            total = parse_memory(max_memory)
            raise ValueError(f"max_memory = {max_memory!r} ({total} bytes) is smaller than the "
                             f"working memory of sequences[{i}] ({need + total - budget} bytes, "
                             f"{x.shape[0]} frames); raise it")
        new_longest = max(longest, x.shape[0])
        if batch and per_frame * new_longest * (len(batch) + 1) > budget:
            yield from _score_batch(symbols, batch, start, dtype, device, missing, recognize)
            batch, new_longest, start = [], x.shape[0], i
        batch.append((x, mask))
        longest = new_longest
    if batch:
        yield from _score_batch(symbols, batch, start, dtype, device, missing, recognize)


def _score_batch(symbols, batch, start, dtype, device, missing, recognize):
    x, mask, lengths = _pad(batch, dtype, device)
    try:
        if recognize:
            index, scores = symbols.recognize(x, mask, lengths, missing=missing,
                                              max_memory=math.inf)
            yield from zip(index.tolist(), scores.unbind(0))
        else:
            yield from symbols.log_likelihood(x, mask, lengths, missing=missing,
                                              max_memory=math.inf).unbind(0)
    except (TypeError, ValueError) as e:
        raise type(e)(f"sequences[{start}:{start + len(batch)}] (x[b] is sequences[{start} + b]): "
                      f"{e}") from None


def stream_recognize(symbols, sequences: Iterable, max_memory=None,
                     missing: str = "marginal") -> Iterator[tuple[int, Tensor]]:
    """:func:`stream_log_likelihood` with the recognized symbol: yields ``(index, scores [K])``.

    Raises:
        ValueError: also for a sequence with no observed value (every symbol explains it
            equally).
    """
    return _stream(symbols, sequences, max_memory, missing, recognize=True)
