"""EM over shards with torch.distributed (gloo, CPU, float64), in spawned processes.

Reference: the single-process fit on the union of the shards, computed in this (parent)
process. Every distributed fit must equal it to 1e-10 for every split of the sequences over
the ranks (even, uneven, a rank with no sequence of some symbol, interleaved), every rank must
hold the same bits, and bad inputs (a rank without data, ranks that disagree on the names, the
dimension or an option, a bad input on one rank only) must raise on every rank without a hang
(the process group has a short timeout, so a hang would fail the test as a timeout error).
"""
import datetime
import os
import pickle

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from torchmimesis.distributed import (agree, resolve_group, shard, shard_dataset, stats_nbytes,
                                      stats_numel)
from torchmimesis.hmm import GaussianMixtureHMM
from torchmimesis.symbols import ProtoSymbols

NAMES = ("a", "b", "c")
OPTS = dict(n_states=3, n_mix=2, n_iter=4, tol=float("-inf"), seed=0, progress=False,
            dtype=torch.float64)
PARAMS = ("startprob", "transmat", "weights", "means", "covars")
TIMEOUT = datetime.timedelta(seconds=60)


def toy_dataset(D=3, counts=(5, 4, 3), seed=0):
    """Three symbols of smooth noisy curves, 12-20 frames each (deterministic)."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, (name, n) in enumerate(zip(NAMES, counts)):
        seqs = []
        for _ in range(n):
            T = int(torch.randint(12, 21, (1,), generator=g))
            t = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
            base = torch.cat([torch.sin((3 + k) * t + d) for d in range(D)], 1)
            seqs.append(base + 0.1 * torch.randn(T, D, generator=g, dtype=torch.float64))
        out[name] = seqs
    return out


def split_by_counts(dataset, per_rank):
    """``per_rank[r][name]`` consecutive sequences of each symbol for rank r."""
    shards = [{} for _ in per_rank]
    for name, seqs in dataset.items():
        pos = 0
        for r, c in enumerate(per_rank):
            shards[r][name] = seqs[pos:pos + c[name]]
            pos += c[name]
        assert pos == len(seqs)
    return shards


def split_by_index(dataset, world, rule):
    """Rank r gets the sequences i of each symbol with ``rule(i) == r`` (in index order)."""
    return [{n: [s for i, s in enumerate(v) if rule(i) == r] for n, v in dataset.items()}
            for r in range(world)]


def union(shards):
    """The single-process data set the distributed fit trains on: rank order within a symbol."""
    return {n: [s for sh in shards for s in sh[n]] for n in shards[0]}


def splits(world):
    ds = toy_dataset()
    out = {"even": [shard_dataset(ds, r, world) for r in range(world)]}
    if world == 2:
        out["uneven, rank 1 without b"] = split_by_counts(ds, [{"a": 1, "b": 4, "c": 1},
                                                               {"a": 4, "b": 0, "c": 2}])
        out["rank 0 only a"] = split_by_counts(ds, [{"a": 5, "b": 0, "c": 0},
                                                    {"a": 0, "b": 4, "c": 3}])
        out["interleaved"] = split_by_index(ds, 2, lambda i: i % 2)
    else:
        out["uneven, a symbol on one rank"] = split_by_counts(
            ds, [{"a": 3, "b": 0, "c": 1}, {"a": 1, "b": 4, "c": 0}, {"a": 1, "b": 0, "c": 2}])
        out["reversed blocks"] = split_by_index(ds, 3, lambda i: 2 - i % 3)
    return out


def bad_cases(rank):
    """(name, this rank's dataset, options override) for inputs that must raise everywhere."""
    ds = toy_dataset()
    good = shard_dataset(ds, rank, 2)
    other_names = dict(good)
    if rank == 1:
        other_names = {("d" if n == "c" else n): v for n, v in good.items()}
    return [
        ("no data on rank 1", good if rank == 0 else {n: [] for n in NAMES}, {}),
        ("empty dict on rank 1", good if rank == 0 else {}, {}),
        ("names differ", other_names, {}),
        ("dimension differs", good if rank == 0 else shard_dataset(toy_dataset(D=4), 1, 2), {}),
        ("n_states differs", good, {"n_states": 3 if rank == 0 else 4}),
        ("NaN on rank 0", {n: [torch.full_like(v[0], float("nan"))] + v[1:] for n, v in good.items()}
         if rank == 0 else good, {}),
        ("no rank holds c", {"a": good["a"], "b": good["b"], "c": []}, {}),
    ]


def _worker(rank, world, store, out_dir, with_bad):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world,
                            timeout=TIMEOUT)
    res = {"fits": {}, "errors": {}}
    try:
        for name, shards in splits(world).items():
            sym = ProtoSymbols.fit(shards[rank], **OPTS)
            res["fits"][name] = ({p: getattr(sym, p).clone() for p in PARAMS},
                                 list(sym.fit_history), sym.meta["distributed"],
                                 sym.meta["n_sequences"])
        if with_bad:
            for name, data, over in bad_cases(rank):
                try:
                    ProtoSymbols.fit(data, **{**OPTS, **over})
                    res["errors"][name] = None
                except (ValueError, TypeError) as e:
                    res["errors"][name] = f"{type(e).__name__}: {e}"
            # an E-step that fails on rank 1 at iteration 2 stops both ranks there
            import torchmimesis.em as em
            real, calls = em.e_step, []

            def failing(*a, **k):
                calls.append(1)
                if rank == 1 and len(calls) == 3:
                    raise ValueError("injected failure")
                return real(*a, **k)

            em.e_step = failing
            try:
                ProtoSymbols.fit(shard_dataset(toy_dataset(), rank, world), **OPTS)
                res["errors"]["E-step fails on rank 1"] = None
            except ValueError as e:
                res["errors"]["E-step fails on rank 1"] = f"ValueError: {e}"
            finally:
                em.e_step = real
            # a fit that works after the errors: the group is still usable
            sym = ProtoSymbols.fit(shard_dataset(toy_dataset(), rank, world), **OPTS)
            res["after errors"] = {p: getattr(sym, p).clone() for p in PARAMS}
        # one HMM on uneven shards of symbol a: 1 sequence on rank 0, 4 on rank 1
        a = toy_dataset()["a"]
        mine = a[:1] if rank == 0 else a[1:]
        if world == 2:
            h = GaussianMixtureHMM(3, 2, 3).fit(mine, n_iter=4, tol=float("-inf"), progress=False)
            res["hmm"] = {p: getattr(h, p).clone() for p in PARAMS}
        # an explicitly local fit under the initialised group
        res["local"] = ProtoSymbols.fit(toy_dataset(), process_group=False, **OPTS).means.clone()
        res["continued"] = _continue(rank, world)
    finally:
        dist.destroy_process_group()
    with open(os.path.join(out_dir, f"rank{rank}.pkl"), "wb") as f:
        pickle.dump(res, f)


def run_ranks(tmp_path, world, with_bad=False):
    store = tmp_path / "store"
    mp.start_processes(_worker, args=(world, str(store), str(tmp_path), with_bad), nprocs=world,
                       join=True, start_method="spawn")
    out = []
    for r in range(world):
        with open(tmp_path / f"rank{r}.pkl", "rb") as f:
            out.append(pickle.load(f))
    return out


@pytest.fixture(scope="module")
def ranks(tmp_path_factory):
    """``ranks(world)``: every rank's results of :func:`_worker` (the bad inputs on 2 ranks), its
    processes spawned once per world size for this module (a spawned rank imports torch anew)."""
    done = {}

    def get(world):
        if world not in done:
            done[world] = run_ranks(tmp_path_factory.mktemp(f"world{world}"), world, with_bad=world == 2)
        return done[world]
    return get


def max_diff(a: dict, b) -> float:
    return max(float((a[p] - getattr(b, p)).abs().max()) for p in PARAMS)


def check_parity(results, world):
    ref_cache = {}
    for name, shards in splits(world).items():
        ref = ProtoSymbols.fit(union(shards), **OPTS)
        ref_cache[name] = ref
        p0, hist0, comm0, counts0 = results[0]["fits"][name]
        assert max_diff(p0, ref) < 1e-10, name
        assert max(abs(a - b) for a, b in zip(hist0, ref.fit_history)) < 1e-8 * abs(ref.fit_history[-1])
        assert counts0 == {n: len(v) for n, v in union(shards).items()}
        K, N, M, D = ref.means.shape
        # the communication is the statistics' size: the same for every split
        assert comm0 == {"world_size": world,
                         "allreduce_bytes_per_iteration": stats_nbytes(K, N, M, D, world_size=world)}
        for r in range(1, world):
            pr = results[r]["fits"][name][0]
            for p in PARAMS:       # every rank holds the same bits
                assert torch.equal(pr[p], p0[p]), (name, r, p)
    return ref_cache


def test_two_ranks_equal_single_process_and_bad_inputs_raise_everywhere(ranks):
    results = ranks(2)
    check_parity(results, 2)
    expect = {
        "no data on rank 1": "rank 1 of 2 holds no sequence at all",
        "empty dict on rank 1": "dataset is empty",
        "names differ": "disagree on symbol names",
        "dimension differs": "disagree on dimension D",
        "n_states differs": "disagree on options",
        "NaN on rank 0": "NaN",
        "no rank holds c": "no rank holds a sequence of ['c']",
    }
    for name, text in expect.items():
        for r in range(2):
            msg = results[r]["errors"][name]
            assert msg is not None and text in msg, (name, r, msg)
    assert "stopped at iteration 2: the E-step failed on rank(s) [1]" in \
        results[0]["errors"]["E-step fails on rank 1"]
    assert "not finite at iteration 2" in results[1]["errors"]["E-step fails on rank 1"]
    assert "injected failure" in results[1]["errors"]["E-step fails on rank 1"]
    # the rank whose own input is bad keeps its error type and says which rank it is
    assert results[0]["errors"]["NaN on rank 0"].startswith("ValueError: rank 0 of 2:")
    assert "rank 0 of 2 refused its input" in results[1]["errors"]["NaN on rank 0"]
    ref = ProtoSymbols.fit(toy_dataset(), **OPTS)
    h = GaussianMixtureHMM(3, 2, 3).fit(toy_dataset()["a"], n_iter=4, tol=float("-inf"),
                                        progress=False)
    for r in range(2):
        assert max_diff(results[r]["hmm"], h) < 1e-10
        assert max_diff(results[r]["after errors"], ref) < 1e-10
        assert torch.equal(results[r]["local"], ref.means)     # process_group=False: local fit


def test_three_ranks_equal_single_process(ranks):
    check_parity(ranks(3), 3)


# ----------------------------------------------------------------------------- continuing a fit

#: Uneven splits of the 5 sequences of symbol a for an HMM continued from given parameters.
HMM_SPLITS = {2: ([1, 4], [4, 1]), 3: ([1, 1, 3], [3, 1, 1])}
#: Options of the symbol sets continued from a mid-run state (:func:`gapped_splits`).
CONT_OPTS = dict(n_states=3, n_mix=2, n_iter=5, tol=float("-inf"), seed=0, progress=False,
                 dtype=torch.float64)


def start_hmm(seed):
    """Given starting parameters: a 1-iteration fit of symbol a (``seed`` picks other ones)."""
    return GaussianMixtureHMM(3, 2, 3).fit(toy_dataset()["a"], n_iter=1, seed=seed,
                                           progress=False, process_group=False)


def mid_run_state(dataset):
    """The single-process EM state of ``dataset`` after 2 M-steps (what a checkpoint holds)."""
    states = []
    ProtoSymbols.fit(dataset, process_group=False, callback=states.append,
                     **{**CONT_OPTS, "n_iter": 2})
    return states[-1]


def gapped_splits(world):
    """The splits of :func:`splits` in which some rank holds no sequence of some symbol."""
    return {name: shards for name, shards in splits(world).items()
            if any(len(sh[n]) == 0 for sh in shards for n in NAMES)}


def hmm_parts(world, counts):
    a = toy_dataset()["a"]
    pos = [sum(counts[:r]) for r in range(world + 1)]
    return [a[pos[r]:pos[r + 1]] for r in range(world)]


def _continue(rank, world):
    """This rank's fits continued from given parameters, under the initialised process group."""
    res = {"hmm": {}, "symbols": {}}
    for counts in HMM_SPLITS[world]:
        for update in ("stmcw", "mc"):
            # only rank 0's starting parameters count: the others start elsewhere on purpose
            h = start_hmm(seed=0 if rank == 0 else 1 + rank)
            h.fit(hmm_parts(world, counts)[rank], n_iter=4, tol=float("-inf"), init=False,
                  update=update, progress=False)
            res["hmm"][(tuple(counts), update)] = {p: getattr(h, p).clone() for p in PARAMS}
    for name, shards in gapped_splits(world).items():
        state = mid_run_state(union(shards))
        sym = ProtoSymbols.fit(shards[rank], resume=state, **CONT_OPTS)
        res["symbols"][name] = ({p: getattr(sym, p).clone() for p in PARAMS},
                                list(sym.fit_history))
    return res


@pytest.mark.slow
@pytest.mark.parametrize("world", [2, 3])
def test_continuing_from_given_parameters_equals_single_process(ranks, world):
    """``GaussianMixtureHMM.fit(init=False)`` on uneven shards and ``ProtoSymbols.fit(resume=)``
    on shards where a rank holds no sequence of some symbol equal the single-process fit of the
    union from the same parameters (rank 0's, broadcast) to 1e-10, with the same bits on every
    rank."""
    results = [r["continued"] for r in ranks(world)]
    a = toy_dataset()["a"]
    for counts in HMM_SPLITS[world]:
        for update in ("stmcw", "mc"):
            ref = start_hmm(seed=0).fit(a, n_iter=4, tol=float("-inf"), init=False, update=update,
                                        progress=False)
            key = (tuple(counts), update)
            p0 = results[0]["hmm"][key]
            assert max_diff(p0, ref) < 1e-10, key
            for r in range(1, world):
                for p in PARAMS:
                    assert torch.equal(results[r]["hmm"][key][p], p0[p]), (key, r, p)
            if update == "mc":       # the parameters EM does not update stay rank 0's start
                start = start_hmm(seed=0)
                for p in ("startprob", "transmat", "weights"):
                    assert torch.equal(p0[p], getattr(start, p)), (key, p)
    assert gapped_splits(world)
    for name, shards in gapped_splits(world).items():
        ref = ProtoSymbols.fit(union(shards), **CONT_OPTS)          # the uninterrupted fit
        p0, hist0 = results[0]["symbols"][name]
        assert max_diff(p0, ref) < 1e-10, name
        assert len(hist0) == len(ref.fit_history)
        assert max(abs(a - b) for a, b in zip(hist0, ref.fit_history)) < 1e-8 * abs(ref.fit_history[-1])
        for r in range(1, world):
            for p in PARAMS:
                assert torch.equal(results[r]["symbols"][name][0][p], p0[p]), (name, r, p)


# ----------------------------------------------------------------------------- without processes

def test_shards_are_consecutive_slices():
    items = list(range(7))
    parts = [shard(items, r, 3) for r in range(3)]
    assert parts == [[0, 1, 2], [3, 4], [5, 6]]
    assert shard(items[:1], 2, 3) == []
    ds = toy_dataset()
    assert union([shard_dataset(ds, r, 4) for r in range(4)]) == ds


def test_bytes_per_iteration_count_the_statistics():
    K, N, M, D = 9, 20, 3, 20
    n = K * N + K * N * N + K * N * M + K * N * M * D + K * N * M * D * D + 3 * K
    assert stats_numel(K, N, M, D) == n
    assert stats_nbytes(K, N, M, D, torch.float64, world_size=2) == (n + 2) * 8
    assert stats_nbytes(K, N, M, D, torch.float32) == (n + 1) * 4


def test_resolve_group_without_init():
    assert not dist.is_initialized()
    assert resolve_group(None) is None and resolve_group(False) is None
    with pytest.raises(TypeError, match="process_group"):
        resolve_group("world")


def test_single_process_fit_unchanged_by_the_option():
    ds = toy_dataset()
    a = ProtoSymbols.fit(ds, **OPTS)
    b = ProtoSymbols.fit(ds, process_group=False, **OPTS)
    for p in PARAMS:
        assert torch.equal(getattr(a, p), getattr(b, p))
    assert "distributed" not in a.meta


def test_agree_names_the_rank_and_field():
    base = {"symbol names": ["a"], "n_sequences": 1}
    assert agree(base, None, None) == [base]
    with pytest.raises(ValueError, match="rank 0 of 1 holds no sequence"):
        agree({**base, "n_sequences": 0}, None, None)
    with pytest.raises(TypeError, match="rank 0 of 1: bad"):
        agree(base, TypeError("bad"), None)
