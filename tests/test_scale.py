"""Scoring at scale: memory budgets, chunked batches and streams.

References: an independent NumPy/SciPy forward algorithm (exact marginalization of the masked
dimensions with ``scipy.stats.multivariate_normal`` on the observed block, ``logsumexp``
recursions) on a few sequences, and the unchunked batch.
"""
import math

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from torchmimesis.chunking import (DEFAULT_MAX_MEMORY, parse_memory, rows_per_chunk,
                                   scoring_bytes_per_frame, stream_log_likelihood,
                                   stream_recognize)
from torchmimesis.symbols import ProtoSymbols


@pytest.fixture(scope="module")
def symbols():
    g = torch.Generator().manual_seed(3)
    data = {}
    for k, name in enumerate(("a", "b", "c")):
        seqs = []
        for _ in range(4):
            T = int(torch.randint(10, 16, (1,), generator=g))
            t = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
            seqs.append(torch.cat([torch.sin((2 + k) * t + d) for d in range(3)], 1)
                        + 0.1 * torch.randn(T, 3, generator=g, dtype=torch.float64))
        data[name] = seqs
    return ProtoSymbols.fit(data, n_states=3, n_mix=2, n_iter=3, progress=False)


def batch(B=23, T=14, D=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, T, D, generator=g, dtype=torch.float64)
    mask = torch.rand(B, T, D, generator=g) > 0.25
    lengths = torch.randint(4, T + 1, (B,), generator=g)
    x[~mask] = float("nan")               # never read where unobserved
    return x, mask, lengths


def numpy_loglik(sym, x, mask, L):
    """log p(x[:L] | symbol k) for every k, by the textbook forward recursion."""
    pi, A, w = sym.startprob.numpy(), sym.transmat.numpy(), sym.weights.numpy()
    mu, S = sym.means.numpy(), sym.scoring_covars().numpy()
    K, N, M, D = mu.shape
    out = []
    with np.errstate(divide="ignore"):
        for k in range(K):
            lb = np.zeros((L, N))
            for t in range(L):
                o = mask[t]
                if not o.any():
                    continue
                for n in range(N):
                    lb[t, n] = logsumexp([np.log(w[k, n, m]) + multivariate_normal.logpdf(
                        x[t, o], mu[k, n, m, o], S[k, n, m][np.ix_(o, o)]) for m in range(M)])
            a = np.log(pi[k]) + lb[0]
            for t in range(1, L):
                a = logsumexp(a[:, None] + np.log(A[k]), axis=0) + lb[t]
            out.append(logsumexp(a))
    return np.array(out)


def test_parse_memory_units_and_bad_values():
    assert parse_memory(None) == DEFAULT_MAX_MEMORY
    assert parse_memory("512MB") == 512 * 10 ** 6
    assert parse_memory("1.5 GiB") == int(1.5 * 2 ** 30)
    assert parse_memory("2k") == 2000 and parse_memory(4096) == 4096
    assert parse_memory(math.inf) > 10 ** 18
    for bad in ("lots", "512 XB", "", "-1MB"):
        with pytest.raises(ValueError, match="max_memory"):
            parse_memory(bad)
    for bad in (0, -5, float("nan")):
        with pytest.raises(ValueError, match="max_memory must be a positive"):
            parse_memory(bad)
    for bad in (True, [1], b"1MB"):
        with pytest.raises(TypeError, match="max_memory"):
            parse_memory(bad)


def test_budget_smaller_than_one_sequence(symbols):
    with pytest.raises(ValueError, match="smaller than the working memory of one sequence"):
        rows_per_chunk(10_000, 100)
    x, mask, lengths = batch()
    with pytest.raises(ValueError, match="max_memory"):
        symbols.log_likelihood(x, mask, lengths, max_memory="1KB")
    with pytest.raises(ValueError, match="max_memory"):
        symbols.recognize(x, mask, lengths, max_memory=10)
    with pytest.raises(TypeError, match="max_memory"):
        symbols.log_likelihood(x, mask, lengths, max_memory=True)


def test_chunks_equal_one_batch_and_numpy(symbols):
    x, mask, lengths = batch()
    per_row = scoring_bytes_per_frame(3, 3, 2, 3) * x.shape[1]
    whole = symbols.log_likelihood(x, mask, lengths, max_memory=math.inf)
    for rows in (1, 5, 22):
        chunked = symbols.log_likelihood(x, mask, lengths, max_memory=per_row * rows)
        torch.testing.assert_close(chunked, whole, rtol=1e-13, atol=1e-12)
        idx, sc = symbols.recognize(x, mask, lengths, max_memory=per_row * rows)
        torch.testing.assert_close(sc, whole, rtol=1e-13, atol=1e-12)
        assert torch.equal(idx, whole.argmax(-1))
    for b in (0, 7, 22):
        ref = numpy_loglik(symbols, x[b].numpy(), mask[b].numpy(), int(lengths[b]))
        np.testing.assert_allclose(whole[b].numpy(), ref, rtol=1e-10)


def test_chunk_errors_name_the_chunk(symbols):
    x, mask, lengths = batch()
    x[9, 0, 0], mask[9, 0, 0] = float("nan"), True
    per_row = scoring_bytes_per_frame(3, 3, 2, 3) * x.shape[1]
    with pytest.raises(ValueError, match=r"x\[5:10\]: x contains NaN"):
        symbols.log_likelihood(x, mask, lengths, max_memory=per_row * 5)


def test_stream_yields_every_sequence_in_order_within_the_budget(symbols, monkeypatch):
    g = torch.Generator().manual_seed(1)
    seqs = []
    for i in range(17):
        T = int(torch.randint(3, 20, (1,), generator=g))
        x = torch.randn(T, 3, generator=g, dtype=torch.float64)
        seqs.append(x if i % 2 else (x, torch.rand(T, 3, generator=g) > 0.3))
    per_frame = scoring_bytes_per_frame(3, 3, 2, 3)
    budget = per_frame * 60                 # a few sequences per chunk
    seen = []
    real = ProtoSymbols.log_likelihood

    def spy(self, x, *a, **k):
        seen.append(x.shape[0] * x.shape[1] * per_frame)
        return real(self, x, *a, **k)

    monkeypatch.setattr(ProtoSymbols, "log_likelihood", spy)
    out = list(stream_log_likelihood(symbols, iter(seqs), max_memory=budget))
    monkeypatch.undo()
    assert len(out) == 17 and len(seen) > 3 and max(seen) <= budget
    for i in (0, 5, 16):
        x, m = (seqs[i], torch.ones_like(seqs[i], dtype=torch.bool)) if i % 2 else seqs[i]
        ref = numpy_loglik(symbols, x.numpy(), m.numpy(), x.shape[0])
        np.testing.assert_allclose(out[i].numpy(), ref, rtol=1e-10)
    rec = list(stream_recognize(symbols, seqs, max_memory=budget))
    assert [r[0] for r in rec] == [int(s.argmax()) for s in out]


def test_stream_bad_items(symbols):
    with pytest.raises(TypeError, match=r"sequences\[1\]"):
        list(stream_log_likelihood(symbols, [torch.zeros(4, 3, dtype=torch.float64), "x"]))
    with pytest.raises(ValueError, match=r"sequences\[0\] must be a \[T, D\]"):
        list(stream_log_likelihood(symbols, [torch.zeros(2, 4, 3)]))
    with pytest.raises(ValueError, match=r"working memory of sequences\[0\]"):
        list(stream_log_likelihood(symbols, [torch.zeros(50, 3, dtype=torch.float64)],
                                   max_memory=1000))
    blind = (torch.zeros(5, 3, dtype=torch.float64), torch.zeros(5, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"sequences\[0:2\].*no observed value"):
        list(stream_recognize(symbols, [torch.zeros(5, 3, dtype=torch.float64), blind]))
