"""EM over shards of the data on several processes with ``torch.distributed``.

Each rank holds its own sequences (its shard); the model is trained on the union of every
rank's shard. The E-step statistics of :mod:`torchmimesis.em` are additive, so one
iteration is: every rank computes the statistics of its shard, ONE ``all_reduce`` (sum) of
the flattened statistics, then the same M-step on every rank. The bytes sent per iteration are
the size of the statistics (:func:`stats_nbytes`), which depend on the model's shape
``(K, N, M, D)`` and not on how much data a rank holds.

Before the first iteration:

1. every rank checks its own inputs and the ranks exchange a summary (symbol names, dimension,
   dtype, options, sequence counts, and any local error) with one ``all_gather_object``
   (:func:`agree`): a rank whose inputs are bad, a rank with no data at all, or ranks that
   disagree raise the same clear ``ValueError`` on EVERY rank, so no rank is left waiting in a
   collective;
2. the initialization (uniform segmentation + seeded k-means, :func:`torchmimesis.em_init.init_params`)
   runs on rank 0 over the union of the shards, gathered there once, and its parameters are
   broadcast (:func:`initial_params`). k-means++ seeding draws actual frames by their
   distances, so the initialization cannot be rebuilt exactly from reduced statistics; running
   it once on the gathered frames makes the distributed fit equal the single-process fit on the
   same union, and broadcasting makes every rank start from the same bits. The union is taken
   in rank order (rank 0's sequences of each symbol first), which is the single-process data
   set when the shards are consecutive slices of each symbol's list.

A failure inside an iteration on one rank (a non-finite E-step) is announced to the others
through the same all-reduce (one flag per rank), so every rank stops at the same iteration.

Every function takes an optional ``process_group`` (``None``: the default group).
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from torch import Tensor

from .checks import check_int

#: The statistics that are summed over ranks (``shift`` is a function of the parameters only,
#: the same on every rank).
REDUCED_KEYS = ("start", "trans", "post", "sum_x", "sum_xx", "loglik", "n_seq", "n_frames")


def _dist():
    import torch.distributed as dist
    return dist


def is_active() -> bool:
    """True when ``torch.distributed`` is available and its default group is initialised."""
    dist = _dist()
    return dist.is_available() and dist.is_initialized()


def resolve_group(process_group=None):
    """The group a fit trains over, or None for a single-process fit.

    Args:
        process_group: ``None`` (the default group when ``torch.distributed`` is initialised with
            more than one rank, else a single-process fit), ``False`` (a single-process fit even
            under an initialised group), or a ``ProcessGroup``.

    Raises:
        TypeError: anything else.  ValueError: a group given while ``torch.distributed`` is not
            initialised.
    """
    if process_group is False:
        return None
    if process_group is None:
        if not is_active():
            return None
        dist = _dist()
        return dist.group.WORLD if dist.get_world_size() > 1 else None
    dist = _dist()
    if not dist.is_available() or not isinstance(process_group, dist.ProcessGroup):
        raise TypeError(f"process_group must be None, False or a torch.distributed ProcessGroup, "
                        f"got {type(process_group).__name__}")
    if not dist.is_initialized():
        raise ValueError("process_group was given but torch.distributed is not initialised "
                         "(call torch.distributed.init_process_group first)")
    return process_group


def rank_and_size(group) -> tuple[int, int]:
    """``(rank in group, group size)``; ``(0, 1)`` for ``group=None`` (single process)."""
    if group is None:
        return 0, 1
    dist = _dist()
    return dist.get_rank(group), dist.get_world_size(group)


def _global_rank(group, rank: int) -> int:
    dist = _dist()
    if group is None or group is dist.group.WORLD:
        return rank
    return dist.get_global_rank(group, rank)


def _comm_device(group, like: torch.device) -> torch.device:
    """Where collective buffers live: the CUDA device for NCCL, else the CPU."""
    dist = _dist()
    backend = dist.get_backend(group)
    if backend == "nccl":
        return like if like.type == "cuda" else torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


# ----------------------------------------------------------------------------- agreement

def _describe(v) -> str:
    s = repr(v)
    return s if len(s) <= 200 else s[:197] + "..."


def agree(summary: dict, error: BaseException | None, group, what: str = "fit") -> list[dict]:
    """All-gather every rank's ``summary`` (and local error) and check that the ranks agree.

    Args:
        summary: picklable dict of what every rank must share (names, dim, dtype, options),
            plus ``"n_sequences"`` (this rank's count; may differ between ranks). Keys listed in
            ``summary["per_rank"]`` may differ too.
        error: the exception this rank's own checks raised, or None.
        group: the process group.

    Returns:
        Every rank's summary, in rank order.

    Raises:
        ValueError (TypeError for a rank's own TypeError), on every rank: some rank's checks
            failed (the message names the rank and its error), a rank holds no sequence at all,
            or the ranks disagree (the message names the field and both values).
    """
    rank, size = rank_and_size(group)
    msg = None if error is None else (type(error).__name__, str(error))
    gathered: list = [{"summary": summary, "error": msg}] * size
    if group is not None:
        _dist().all_gather_object(gathered, gathered[rank], group=group)
    for r, g in enumerate(gathered):
        if g["error"] is not None:
            kind, text = g["error"]
            if r == rank and error is not None:
                raise type(error)(f"rank {r} of {size}: {text}") from error
            raise ValueError(f"distributed {what}: rank {r} of {size} refused its input "
                             f"({kind}: {text})")
    sums = [g["summary"] for g in gathered]
    for r, s in enumerate(sums):
        if s.get("n_sequences", 0) == 0:
            raise ValueError(f"distributed {what}: rank {r} of {size} holds no sequence at all; "
                             f"every rank needs at least one (shard the data so that each rank "
                             f"gets some, or use fewer ranks)")
    free = set(sums[0].get("per_rank", ())) | {"n_sequences", "per_rank"}
    for r, s in enumerate(sums[1:], 1):
        for key in sorted(set(sums[0]) | set(s)):
            if key in free:
                continue
            a, b = sums[0].get(key), s.get(key)
            if a != b:
                raise ValueError(f"distributed {what}: the ranks disagree on {key}: rank 0 has "
                                 f"{_describe(a)}, rank {r} has {_describe(b)}; every rank must "
                                 f"train the same model")
    return sums


# ----------------------------------------------------------------------------- initialization

def gather_to_root(obj, group) -> list | None:
    """Every rank's picklable ``obj`` on rank 0 of ``group`` (rank order); None elsewhere."""
    rank, size = rank_and_size(group)
    out = [None] * size if rank == 0 else None
    _dist().gather_object(obj, out, dst=_global_rank(group, 0), group=group)
    return out


def broadcast_tensors(tensors: Sequence[Tensor] | None, shapes: Sequence[tuple], dtype, device,
                      group) -> list[Tensor]:
    """Rank 0's ``tensors`` on every rank (one flat broadcast).

    Args:
        tensors: on rank 0 the tensors to send (of ``shapes``); ignored elsewhere.
        shapes, dtype, device: of the tensors every rank receives.
    """
    rank, _ = rank_and_size(group)
    dev = _comm_device(group, torch.device(device))
    n = [math.prod(s) for s in shapes]
    if rank == 0:
        flat = torch.cat([t.reshape(-1).to(dtype) for t in tensors]).to(dev)
    else:
        flat = torch.empty(sum(n), dtype=dtype, device=dev)
    _dist().broadcast(flat, src=_global_rank(group, 0), group=group)
    flat = flat.to(device)
    return [p.view(s).clone() for p, s in zip(flat.split(n), shapes)]


def param_shapes(K: int, N: int, M: int, D: int) -> list[tuple]:
    """Shapes of ``(startprob, transmat, weights, means, covars)`` stacked over K."""
    return [(K, N), (K, N, N), (K, N, M), (K, N, M, D), (K, N, M, D, D)]


def initial_params(sequences: Sequence[Tensor], symbols: Sequence[int], shape: tuple,
                   init: Callable, dtype, device, group) -> tuple[Tensor, ...]:
    """The initialization of the union of the shards, computed on rank 0 and broadcast.

    Args:
        sequences, symbols: this rank's ``[T_i, D]`` sequences and their symbol indices.
        shape: ``(K, N, M, D)``.
        init: ``init(all_sequences, all_symbols) -> params`` (rank 0 only), e.g. a partial of
            :func:`torchmimesis.em_init.init_params`.

    Returns:
        ``(startprob [K, N], transmat [K, N, N], weights [K, N, M], means [K, N, M, D],
        covars [K, N, M, D, D])``, the same bits on every rank.
    """
    local = ([s.detach().cpu() for s in sequences], [int(k) for k in symbols])
    parts = gather_to_root(local, group)
    params = None
    if parts is not None:
        seqs = [s for p in parts for s in p[0]]
        syms = [k for p in parts for k in p[1]]
        params = init(seqs, syms)
    return tuple(broadcast_tensors(params, param_shapes(*shape), dtype, device, group))


# ----------------------------------------------------------------------------- statistics

def stats_numel(K: int, N: int, M: int, D: int) -> int:
    """Number of values in the reduced statistics of a ``(K, N, M, D)`` model (integers >= 1)."""
    for name, v in (("K", K), ("N", N), ("M", M), ("D", D)):
        check_int(v, name, low=1)
    return K * N + K * N * N + K * N * M + K * N * M * D + K * N * M * D * D + 3 * K


def stats_nbytes(K: int, N: int, M: int, D: int, dtype=torch.float64, world_size: int = 1) -> int:
    """Bytes each rank contributes to the per-iteration all-reduce: the statistics plus one
    failure flag per rank. Independent of the amount of data."""
    item = torch.empty((), dtype=dtype).element_size()
    return (stats_numel(K, N, M, D) + world_size) * item


class StatsReducer:
    """Sums E-step statistics over the ranks of a group, once per iteration (a callable for
    :func:`torchmimesis.em.fit_em`'s ``reduce``).

    Args:
        shape: ``(K, N, M, D)``.  dtype, device: of the statistics.  group: the process group.

    Attributes:
        nbytes: bytes of one all-reduce (:func:`stats_nbytes`).
        calls: all-reduces done so far.
    """

    def __init__(self, shape: tuple, dtype, device, group):
        self.shape, self.dtype, self.device, self.group = tuple(shape), dtype, device, group
        self.rank, self.world_size = rank_and_size(group)
        self.nbytes = stats_nbytes(*shape, dtype=dtype, world_size=self.world_size)
        self.calls = 0

    def _allreduce(self, flat: Tensor) -> Tensor:
        dev = _comm_device(self.group, torch.device(self.device))
        buf = flat.to(dev)
        _dist().all_reduce(buf, group=self.group)
        self.calls += 1
        return buf.to(self.device)

    def _flags(self, failed: bool) -> Tensor:
        f = torch.zeros(self.world_size, dtype=self.dtype, device=self.device)
        if failed:
            f[self.rank] = 1.0
        return f

    def fail(self, iteration: int) -> None:
        """Tell the other ranks that this rank's E-step failed at ``iteration`` (the caller then
        raises its own error)."""
        numel = stats_numel(*self.shape)
        self._allreduce(torch.cat([torch.zeros(numel, dtype=self.dtype, device=self.device),
                                   self._flags(True)]))

    def __call__(self, stats: dict[str, Tensor], iteration: int = 0) -> dict[str, Tensor]:
        """The statistics summed over the ranks (``shift`` kept: every rank has the same).

        Raises:
            ValueError: another rank's E-step failed at this iteration (its own error is raised
                there).
        """
        parts = [stats[k].reshape(-1).to(self.dtype) for k in REDUCED_KEYS]
        flat = self._allreduce(torch.cat(parts + [self._flags(False)]))
        flags = flat[-self.world_size:]
        failed = (flags > 0).nonzero().flatten().tolist()
        if failed:
            raise ValueError(f"distributed EM stopped at iteration {iteration}: the E-step failed "
                             f"on rank(s) {failed} of {self.world_size} (their error says why)")
        out = {}
        pos = 0
        for k in REDUCED_KEYS:
            n = stats[k].numel()
            out[k] = flat[pos:pos + n].view(stats[k].shape).to(stats[k].dtype)
            pos += n
        out["shift"] = stats["shift"]
        return out


def prepare_fit(group, error: BaseException | None, names: list | None, sequences: list,
                symbols: list, counts: dict, options: dict, n_states: int, n_mix: int, dtype,
                device, init: Callable, what: str = "fit"):
    """Everything a distributed fit does before its first iteration.

    Args:
        error: this rank's own check error (or None); ``names``, ``sequences`` (``[T_i, D]``),
            ``symbols`` (their indices) and ``counts`` (``{name: n}``) this rank's checked shard.
        options: the training options every rank must share.
        init: ``init(all_sequences, all_symbols) -> params``, run on rank 0 over the union.

    Returns:
        ``(params, reducer, counts, info)``: the broadcast initial parameters, a
        :class:`StatsReducer`, the global ``{name: n}`` and ``{"world_size",
        "allreduce_bytes_per_iteration"}``.

    Raises:
        ValueError / TypeError on every rank: see :func:`agree`; also no rank holding a sequence
            of some symbol.
    """
    rank, size = rank_and_size(group)
    D = int(sequences[0].shape[1]) if sequences else None
    summary = {"symbol names": names, "dimension D": D, "dtype": str(dtype), "options": options,
               "n_sequences": len(sequences), "counts": counts, "per_rank": ("counts",)}
    sums = agree(summary, error, group, what=what)
    total = {n: sum(s["counts"].get(n, 0) for s in sums) for n in names}
    absent = [n for n in names if total[n] == 0]
    if absent:
        raise ValueError(f"distributed {what}: no rank holds a sequence of {absent}; every "
                         f"symbol needs at least one")
    device = device if device is not None else sequences[0].device
    shape = (len(names), n_states, n_mix, D)
    params = initial_params(sequences, symbols, shape, init, dtype, device, group)
    reducer = StatsReducer(shape, dtype, device, group)
    return params, reducer, total, {"world_size": size,
                                    "allreduce_bytes_per_iteration": reducer.nbytes}


# ----------------------------------------------------------------------------- sharding

def shard(items: Sequence, rank: int, world_size: int) -> list:
    """Rank ``rank``'s consecutive slice of ``items`` (sizes differ by at most one; the first
    ``len(items) % world_size`` ranks get one more). Concatenating the shards in rank order
    gives ``items`` back, so a fit over these shards equals the single-process fit.

    Raises:
        TypeError / ValueError: ``world_size`` not an integer >= 1, ``rank`` not in
            ``[0, world_size)``.
    """
    world_size = check_int(world_size, "world_size", low=1)
    rank = check_int(rank, "rank", low=0, high=world_size - 1)
    n = len(items)
    base, extra = divmod(n, world_size)
    start = rank * base + min(rank, extra)
    return list(items[start:start + base + (1 if rank < extra else 0)])


def shard_dataset(dataset: dict, rank: int, world_size: int) -> dict:
    """``{name: shard(sequences, rank, world_size)}`` for every symbol (a rank may get an empty
    list for a symbol with fewer sequences than ranks).

    Raises:
        TypeError: ``dataset`` is not a dict; see :func:`shard` for ``rank`` and ``world_size``.
    """
    if not isinstance(dataset, dict):
        raise TypeError(f"dataset must be a dict {{name: [sequences]}}, got {type(dataset).__name__}")
    return {k: shard(list(v), rank, world_size) for k, v in dataset.items()}
