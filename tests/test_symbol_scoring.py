"""symbol_scoring and symbols.stack_hmms: the forward score, the recognized symbol and the Viterbi
path against brute force over every state path (densities from scipy), the same in memory-bounded
chunks, the kept parameter work, and bad inputs."""
import itertools

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from torchmimesis import symbol_scoring as ss
from torchmimesis.hmm import GaussianMixtureHMM
from torchmimesis.symbols import ProtoSymbols, stack_hmms

K, N, M, D, T = 2, 2, 2, 2, 4


def _symbols(seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    pi = r(K, N) + 0.1
    A = r(K, N, N) + 0.1
    w = r(K, N, M) + 0.1
    mu = 2.0 * torch.randn(K, N, M, D, generator=g, dtype=torch.float64)
    L = torch.tril(0.3 * torch.randn(K, N, M, D, D, generator=g, dtype=torch.float64))
    cov = L @ L.transpose(-1, -2) + 0.5 * torch.eye(D, dtype=torch.float64)
    return ProtoSymbols(pi / pi.sum(-1, keepdim=True), A / A.sum(-1, keepdim=True), w / w.sum(-1, keepdim=True),
                        mu, cov, names=["a", "b"], space="joint")


def _brute(s, x):
    """``(log p(x | k) [K], best path [K][T])`` over all N^T state paths, NumPy and scipy."""
    pi, A, w = s.startprob.numpy(), s.transmat.numpy(), s.weights.numpy()
    mu, cov = s.means.numpy(), s.covars.numpy()
    xs = x.numpy()
    out, best = [], []
    for k in range(K):
        b = np.array([[np.log(sum(w[k, n, m] * multivariate_normal(mu[k, n, m], cov[k, n, m]).pdf(xs[t])
                                  for m in range(M))) for n in range(N)] for t in range(T)])
        lps = {}
        for path in itertools.product(range(N), repeat=T):
            lp = np.log(pi[k, path[0]]) + b[0, path[0]]
            for t in range(1, T):
                lp += np.log(A[k, path[t - 1], path[t]]) + b[t, path[t]]
            lps[path] = lp
        v = np.array(list(lps.values()))
        out.append(v.max() + np.log(np.exp(v - v.max()).sum()))
        best.append(list(max(lps, key=lps.get)))
    return np.array(out), best


def test_scores_recognition_and_paths_equal_brute_force():
    s = _symbols()
    x = 1.5 * torch.randn(3, T, D, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    ll = ss.log_likelihood(s, x)
    idx, scores = ss.recognize(s, x)
    path, sym, _, _, _ = ss.viterbi(s, x, symbol=[1, 0, 1])
    for i in range(3):
        ref, best = _brute(s, x[i])
        np.testing.assert_allclose(ll[i].numpy(), ref, rtol=1e-10)
        assert int(idx[i]) == int(ref.argmax())
        assert path[i].tolist() == best[[1, 0, 1][i]]
    torch.testing.assert_close(scores, ll, rtol=0, atol=0)
    assert sym.tolist() == [1, 0, 1]
    auto, sym2, _, _, _ = ss.viterbi(s, x)                      # None: the recognized symbol
    assert sym2.tolist() == idx.tolist()
    torch.testing.assert_close(s.log_likelihood(x), ll, rtol=0, atol=0)
    assert torch.equal(s.viterbi(x), auto)


def test_chunks_give_one_batchs_results():
    from torchmimesis.chunking import scoring_bytes_per_frame, scoring_fixed_bytes

    s = _symbols()
    x = torch.randn(40, T, D, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    one = ss.log_likelihood(s, x)
    assert ss.chunk_rows(s, x, 1 << 30) is None                 # 40 short sequences fit in 1 GiB
    shape = (K, N, M, D)
    budget = scoring_fixed_bytes(*shape, 8, s.means.device) + 7 * T * scoring_bytes_per_frame(*shape, 8)
    assert ss.chunk_rows(s, x, budget) == 7
    torch.testing.assert_close(ss.log_likelihood(s, x, max_memory=budget), one, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(ss.recognize(s, x, max_memory=budget)[1], one, rtol=1e-12, atol=1e-12)


def test_scoring_model_is_kept_until_a_parameter_changes():
    s = _symbols()
    first = ss.scoring_model(s)
    assert ss.scoring_model(s) is first and s._scoring_model() is first
    with torch.no_grad():
        s.means.add_(0.0)                                       # changed in place: rebuilt
    assert ss.scoring_model(s) is not first


def test_bad_inputs():
    s = _symbols()
    x = torch.randn(2, T, D, dtype=torch.float64)
    for f in (ss.log_likelihood, ss.recognize, ss.viterbi):
        with pytest.raises(TypeError, match="symbols must be ProtoSymbols"):
            f({"a": 1}, x)
        with pytest.raises(ValueError, match="x"):
            f(s, x[..., :1])
    with pytest.raises(TypeError, match="symbols must be ProtoSymbols"):
        ss.scoring_model(object())
    with pytest.raises(TypeError, match="symbols must be ProtoSymbols"):
        ss.chunk_rows(None, x, None)
    with pytest.raises(ValueError, match=r"no observed value .*x\[1\]"):
        ss.recognize(s, x, torch.tensor([True, False])[:, None, None].expand(2, T, D).clone())
    with pytest.raises(ValueError, match="max_memory"):
        ss.log_likelihood(s, x, max_memory=-1)


def test_stack_hmms_stacks_and_refuses_other_shapes():
    s = _symbols()
    hmms = [s.hmm(k) for k in range(K)]
    params, meta = stack_hmms(hmms, {"note": 1})
    for a, p in zip(("startprob", "transmat", "weights", "means", "covars"), params):
        assert torch.equal(p, getattr(s, a)), a
    assert meta["note"] == 1 and meta["topology"] == hmms[0].topology and meta["max_jump"] == hmms[0].max_jump
    back = ProtoSymbols.from_hmms(hmms, ["a", "b"])
    torch.testing.assert_close(back.log_likelihood(torch.zeros(1, T, D, dtype=torch.float64)),
                               s.log_likelihood(torch.zeros(1, T, D, dtype=torch.float64)), rtol=0, atol=0)
    with pytest.raises(ValueError, match="hmms is empty"):
        stack_hmms([])
    with pytest.raises(TypeError, match=r"hmms\[1\] must be a GaussianMixtureHMM"):
        stack_hmms([hmms[0], "b"])
    with pytest.raises(TypeError, match=r"hmms\[0\] must be a GaussianMixtureHMM"):
        stack_hmms(["a", hmms[0]])
    other = GaussianMixtureHMM(3, M, D, topology="ergodic")
    with pytest.raises(ValueError, match=r"hmms\[1\] has \(n_states, n_mix, dim\) = \(3, 2, 2\), expected \(2, 2, 2\)"):
        stack_hmms([hmms[0], other])
