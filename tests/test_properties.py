"""Property-based tests (hypothesis) of the models, each against an independent reference:
the masked likelihood against brute-force enumeration of the state paths, EM's returned model
(finite, stochastic, positive definite, the best of its history) against a NumPy/SciPy forward
algorithm on arbitrary small and degenerate datasets, offsets and scales; sampling against the
model's moments; synthesized symbols; the shared argument checks. The camera pipeline's
properties are tests/test_properties_camera.py, the loaders' and the CLI's
tests/test_properties_files.py.

The examples are derandomized (the ``ci`` profile of conftest.py) and bounded per test, so a run
is deterministic.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, event, given, settings, strategies as st
from scipy.linalg import solve_triangular
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from torchmimesis import ProtoSymbols
from torchmimesis.checks import check_int, check_lengths, check_number

from catalogue import random_symbols

F64 = torch.float64
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


# ------------------------------------------------------------------------------ references


def _mvn_logpdf(x, mu, cov):
    """log N(x; mu, cov) of the rows of ``x [F, D]`` by a NumPy Cholesky factor."""
    L = np.linalg.cholesky(cov)
    z = solve_triangular(L, (x - mu).T, lower=True)
    return -0.5 * (z * z).sum(0) - np.log(np.diag(L)).sum() - 0.5 * len(mu) * math.log(2 * math.pi)


def _frame_logb(x, obs, w, mu, cov):
    """log sum_m w_m N(x_obs; mu_obs, cov_obs) for each state ``[N]`` (0 when nothing is observed)."""
    N, M, _ = mu.shape
    if not obs.any():
        return np.zeros(N)
    out = np.empty(N)
    for n in range(N):
        comps = [np.log(w[n, m]) + multivariate_normal.logpdf(x[obs], mu[n, m][obs], cov[n, m][np.ix_(obs, obs)])
                 for m in range(M)]
        out[n] = logsumexp(comps)
    return out


def _seq_logb(x, w, mu, cov):
    """``[T, N]`` log mixture densities of a fully observed ``x [T, D]`` (NumPy Cholesky)."""
    N, M, _ = mu.shape
    return np.stack([logsumexp(np.stack([np.log(w[n, m]) + _mvn_logpdf(x, mu[n, m], cov[n, m])
                                         for m in range(M)]), axis=0) for n in range(N)], -1)


def _params(s, k):
    g = lambda a: getattr(s, a)[k].detach().double().numpy()  # noqa: E731
    return g("startprob"), g("transmat"), g("weights"), g("means"), g("covars")


def _brute_force(s, k, x, mask, L):
    """log p(x[:L]) by enumerating every state path (N^L of them)."""
    pi, A, w, mu, cov = _params(s, k)
    N = len(pi)
    lb = np.stack([_frame_logb(x[t], mask[t], w, mu, cov) for t in range(L)])
    with np.errstate(divide="ignore"):
        lpi, lA = np.log(pi), np.log(A)
    tot = []
    for path in itertools.product(range(N), repeat=L):
        v = lpi[path[0]] + lb[0, path[0]]
        for t in range(1, L):
            v += lA[path[t - 1], path[t]] + lb[t, path[t]]
        tot.append(v)
    return logsumexp(tot)


def _forward_ref(pi, A, w, mu, cov, x):
    """NumPy forward algorithm (log space) of one fully observed sequence ``x [T, D]``."""
    lb = _seq_logb(x, w, mu, cov)
    with np.errstate(divide="ignore"):
        lpi, lA = np.log(pi), np.log(A)
    a = lpi + lb[0]
    for t in range(1, x.shape[0]):
        a = logsumexp(a[:, None] + lA, axis=0) + lb[t]
    return logsumexp(a)

# ------------------------------------------------------------------------------ log_likelihood

@settings(max_examples=40, **SETTINGS)
@given(seed=st.integers(0, 2 ** 31 - 1), K=st.integers(1, 2), N=st.integers(1, 3), M=st.integers(1, 2),
       D=st.integers(1, 3), T=st.integers(1, 4), B=st.integers(1, 3), p_obs=st.sampled_from([0.0, 0.5, 0.8, 1.0]))
def test_log_likelihood_equals_brute_force(seed, K, N, M, D, T, B, p_obs):
    """log p(x | lambda_k) of the masked forward algorithm = the sum over all N^T state paths
    of the product of transitions and observed-marginal mixture densities (missing dims
    marginalized; a frame with nothing observed contributes 1), with padding by lengths."""
    rng = np.random.default_rng(seed)
    s = random_symbols(rng, K, N, M, D)
    x = rng.normal(size=(B, T, D))
    mask = rng.random((B, T, D)) < p_obs
    lengths = rng.integers(1, T + 1, size=B)
    xt = torch.tensor(np.where(mask, x, np.nan))  # unobserved entries are NaN: they must be ignored
    got = s.log_likelihood(xt, torch.tensor(mask), torch.tensor(lengths)).numpy()
    ref = np.array([[_brute_force(s, k, x[b], mask[b], int(lengths[b])) for k in range(K)] for b in range(B)])
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    if B > 0:
        idx, scores = s.recognize(xt, torch.tensor(mask), torch.tensor(lengths)) if mask.any(-1).all() else (None, None)
        if idx is not None:
            assert (idx.numpy() == ref.argmax(-1)).all() or np.allclose(ref.max(-1), ref[np.arange(B), idx.numpy()])


@settings(max_examples=15, **SETTINGS)
@given(seed=st.integers(0, 2 ** 31 - 1), T=st.integers(1, 4))
def test_log_likelihood_float32_matches_float64(seed, T):
    """The float32 model scores within float32 accuracy of the float64 one."""
    rng = np.random.default_rng(seed)
    s = random_symbols(rng, 2, 3, 2, 3)
    s32 = ProtoSymbols(*[getattr(s, a).float() for a in ("startprob", "transmat", "weights", "means", "covars")],
                       names=s.names)
    x = torch.tensor(rng.normal(size=(2, T, 3)))
    a, b = s.log_likelihood(x), s32.log_likelihood(x.float())
    torch.testing.assert_close(b.double(), a, rtol=1e-4, atol=1e-3)


# ------------------------------------------------------------------------------ fit

@st.composite
def datasets(draw):
    """Small datasets of one or two classes, including the degenerate ones EM must survive: a
    constant joint, identical sequences, fewer frames than states, one sequence, a large
    constant offset, a tiny or huge scale."""
    seed = draw(st.integers(0, 2 ** 31 - 1))
    rng = np.random.default_rng(seed)
    D = draw(st.integers(1, 3))
    n_cls = draw(st.integers(1, 2))
    kind = draw(st.sampled_from(["plain", "constant-joint", "duplicated", "offset", "scale", "one-sequence",
                                 "short"]))
    dtype = draw(st.sampled_from([torch.float64, torch.float32]))
    offset = 0.0
    scale = 1.0
    if kind == "offset":
        offset = draw(st.sampled_from([1e2, 1e4, 1e6, 1e8] if dtype == torch.float64 else [1e2, 1e3, 1e4]))
    if kind == "scale":
        scale = draw(st.sampled_from([1e-6, 1e-3, 1e3, 1e6]))
    data = {}
    for k in range(n_cls):
        n_seq = 1 if kind == "one-sequence" else draw(st.integers(1, 3))
        seqs = []
        for i in range(n_seq):
            T = draw(st.integers(2, 4)) if kind == "short" else draw(st.integers(6, 14))
            walk = np.cumsum(rng.normal(size=(T, D)), 0) * 0.3 + k
            if kind == "constant-joint":
                walk[:, 0] = 0.25
            seqs.append(walk)
        if kind == "duplicated":
            seqs = [seqs[0]] * len(seqs)
        data[f"c{k}"] = [torch.tensor(s_ * scale + offset, dtype=dtype) for s_ in seqs]
    return data, kind, dtype


@pytest.mark.slow
@settings(max_examples=40, **SETTINGS)
@given(case=datasets(), N=st.integers(1, 4), M=st.integers(1, 2), n_iter=st.integers(1, 6),
       topology=st.sampled_from(["left-to-right", "ergodic"]))
def test_fit_returns_a_valid_model_that_is_the_best_of_its_history(case, N, M, n_iter, topology):
    """On any small dataset EM returns finite parameters, stochastic A / pi / c, symmetric
    positive definite covariances, and its log-likelihood (recomputed by a NumPy forward
    algorithm) is the best of the history it reports. Ergodic models may have more states than
    a sequence has frames."""
    data, kind, dtype = case
    shortest = min(s.shape[0] for v in data.values() for s in v)
    if topology == "left-to-right":
        assume(shortest >= N)  # it cannot skip states
    event(f"dataset: {kind}" + (", fewer frames than states" if shortest < N else ""))
    _check_fit(data, N, M, n_iter, dtype, topology)


def _check_fit(data, N, M, n_iter, dtype, topology="left-to-right"):
    s = ProtoSymbols.fit(data, n_states=N, n_mix=M, n_iter=n_iter, progress=False, dtype=dtype, reg_covar=1e-3,
                         topology=topology)
    for a in ("startprob", "transmat", "weights", "means", "covars"):
        assert torch.isfinite(getattr(s, a)).all(), a
    for a in ("startprob", "transmat", "weights"):
        p = getattr(s, a).double()
        assert (p >= 0).all()
        torch.testing.assert_close(p.sum(-1), torch.ones_like(p.sum(-1)), atol=1e-5, rtol=0)
    cov = s.covars.double()
    torch.testing.assert_close(cov, cov.mT, rtol=1e-6, atol=1e-12 * float(cov.abs().max()))
    assert float(torch.linalg.eigvalsh(0.5 * (cov + cov.mT)).min()) > 0
    hist = np.asarray(s.fit_history, dtype=float)
    assert len(hist) >= 1 and np.isfinite(hist).all()
    # the returned parameters' total log-likelihood, by an independent forward algorithm
    tot = 0.0
    for k, name in enumerate(s.names):
        pi, A, w, mu, cv = _params(s, k)
        tot += sum(_forward_ref(pi, A, w, mu, cv, seq.double().numpy()) for seq in data[name])
    tol = 1e-6 * abs(tot) + 1e-3 + (1e-3 * abs(tot) if dtype == torch.float32 else 0.0)
    assert tot >= hist.max() - tol, (tot, hist)
    assert abs(tot - hist.max()) <= tol, (tot, hist)


@pytest.mark.parametrize("dtype, offset, scale", [(torch.float64, o, 1.0) for o in (1e4, 1e6, 1e8)]
                         + [(torch.float32, o, 1.0) for o in (1e2, 1e4)]
                         + [(d, 0.0, s) for d in (torch.float64, torch.float32) for s in (1e-6, 1e-3, 1e3, 1e6)],
                         ids=lambda v: str(v).replace("torch.", ""))
@settings(max_examples=3, **SETTINGS)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_fit_survives_offsets_and_scales(dtype, offset, scale, seed):
    """Three random walks of 3 dims, 4 states and 2 mixtures, offset by up to 1e8 (float64) /
    1e4 (float32) or scaled by 1e-6 to 1e6: a valid model, the best of its history."""
    rng = np.random.default_rng(seed)
    data = {"a": [torch.tensor(np.cumsum(rng.normal(size=(30, 3)), 0) * scale + offset, dtype=dtype)
                  for _ in range(3)]}
    _check_fit(data, 4, 2, 8, dtype)


@pytest.mark.parametrize("kind", ["fewer-frames-than-states", "constant-joint", "identical-sequences",
                                  "one-sequence", "one-frame"])
@settings(max_examples=3, **SETTINGS)
@given(seed=st.integers(0, 2 ** 31 - 1), dtype=st.sampled_from([torch.float64, torch.float32]))
def test_fit_degenerate_sets(kind, seed, dtype):
    """The degenerate sets EM must survive, each with a valid model that is its best iterate."""
    rng = np.random.default_rng(seed)
    walk = lambda T: np.cumsum(rng.normal(size=(T, 3)), 0)  # noqa: E731
    topology, N = "left-to-right", 3
    if kind == "fewer-frames-than-states":
        seqs, topology, N = [walk(2), walk(3)], "ergodic", 4
    elif kind == "constant-joint":
        seqs = [walk(12), walk(10)]
        for q in seqs:
            q[:, 1] = 0.7
    elif kind == "identical-sequences":
        seqs = [walk(12)] * 3
    elif kind == "one-sequence":
        seqs = [walk(15)]
    else:
        seqs, topology, N = [walk(1), walk(1), walk(1)], "ergodic", 2
    data = {"a": [torch.tensor(q, dtype=dtype) for q in seqs], "b": [torch.tensor(walk(12) + 3, dtype=dtype)]}
    _check_fit(data, N, 2, 6, dtype, topology)

# ------------------------------------------------------------------------------ the checks

@settings(max_examples=100, **SETTINGS)
@given(v=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10 ** 6, 10 ** 6), st.booleans(),
                   st.text(max_size=3), st.none(), st.complex_numbers(max_magnitude=10)),
       low=st.one_of(st.none(), st.floats(-10, 10)), high=st.one_of(st.none(), st.floats(-10, 10)))
def test_check_number_accepts_exactly_the_finite_reals_in_range(v, low, high):
    ok = (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
          and (low is None or v >= low) and (high is None or v <= high))
    if ok:
        assert check_number(v, "opt", low=low, high=high) == float(v)
    else:
        with pytest.raises((ValueError, TypeError), match="opt"):
            check_number(v, "opt", low=low, high=high)


@settings(max_examples=100, **SETTINGS)
@given(v=st.one_of(st.integers(-100, 100), st.floats(-100, 100), st.booleans(), st.text(max_size=2)),
       low=st.one_of(st.none(), st.integers(-5, 5)))
def test_check_int_accepts_exactly_the_integers_in_range(v, low):
    ok = isinstance(v, int) and not isinstance(v, bool) and (low is None or v >= low)
    if ok:
        assert check_int(v, "n", low=low) == v
    else:
        with pytest.raises((ValueError, TypeError), match="n"):
            check_int(v, "n", low=low)


@settings(max_examples=100, **SETTINGS)
@given(lengths=st.lists(st.one_of(st.integers(-2, 8), st.floats(0, 8), st.booleans()), max_size=4),
       B=st.integers(0, 4), T=st.integers(1, 6), as_tensor=st.booleans())
def test_check_lengths_accepts_exactly_integers_in_1_T_one_per_sequence(lengths, B, T, as_tensor):
    ints = all(isinstance(v, int) and not isinstance(v, bool) for v in lengths)
    ok = ints and len(lengths) == B and all(1 <= v <= T for v in lengths)
    arg = lengths
    if as_tensor:
        if not lengths or not (ints or all(isinstance(v, float) for v in lengths)):
            return  # a mixed list is not one tensor
        arg = torch.tensor(lengths)
    if ok:
        assert check_lengths(arg, B, T).tolist() == list(lengths)
    else:
        with pytest.raises((ValueError, TypeError), match="lengths"):
            check_lengths(arg, B, T)


# ------------------------------------------------------------------------------ the space

@pytest.fixture(scope="module")
def space3():
    from torchmimesis import SymbolSpace

    s = random_symbols(np.random.default_rng(3), 3, 3, 2, 2)
    s = ProtoSymbols(s.startprob, torch.tensor([[[0.6, 0.4, 0.0], [0.0, 0.7, 0.3], [0.0, 0.0, 1.0]]] * 3, dtype=F64),
                     s.weights, s.means, s.covars, names=s.names)
    return SymbolSpace.fit(s, n_samples=4, n_frames=6)


@settings(max_examples=40, **SETTINGS)
@given(w=st.lists(st.floats(-2.0, 2.0, allow_nan=False), min_size=2, max_size=2))
def test_synthesized_symbol_is_a_valid_hmm(space3, w):
    """Any weights summing to 1 (negative ones extrapolate) give stochastic A, pi, c and
    symmetric positive definite covariances."""
    weights = [w[0], w[1], 1.0 - w[0] - w[1]]
    h = space3.synthesize(weights)
    for a in ("startprob", "transmat", "weights"):
        p = getattr(h, a)
        assert (p >= 0).all() and torch.allclose(p.sum(-1), torch.ones_like(p.sum(-1)), atol=1e-9)
    cov = h.covars
    assert torch.isfinite(cov).all() and torch.allclose(cov, cov.mT, atol=1e-9)
    assert float(torch.linalg.eigvalsh(cov).min()) > 0


@pytest.mark.parametrize("k", [0, 1, 2])
def test_synthesized_one_hot_is_the_symbol(space3, k):
    """All the weight on one symbol gives that symbol back (its scoring parameters)."""
    h = space3.synthesize([1.0 if i == k else 0.0 for i in range(3)])
    s = space3.symbols
    for a, ref in (("startprob", s.startprob[k]), ("transmat", s.transmat[k]), ("weights", s.weights[k]),
                   ("means", s.means[k]), ("covars", s.scoring_covars()[k])):
        torch.testing.assert_close(getattr(h, a), ref, rtol=1e-7, atol=1e-9)

# ------------------------------------------------------------------------------ sampling

@settings(max_examples=15, **SETTINGS)
@given(seed=st.integers(0, 2 ** 31 - 1), D=st.integers(1, 3))
def test_sample_has_the_model_moments(seed, D):
    """Frames sampled from a one-state, one-component symbol have its mean and covariance
    (within five standard errors): sampling adds no jitter of its own."""
    rng = np.random.default_rng(seed)
    s = random_symbols(rng, 1, 1, 1, D)
    n = 4000
    y, states = s.sample(0, n, generator=torch.Generator().manual_seed(seed))
    assert y.shape == (n, D) and (states == 0).all()
    mu, cov = s.means[0, 0, 0].numpy(), s.covars[0, 0, 0].numpy()
    y = y.numpy()
    sd = np.sqrt(np.diag(cov))
    np.testing.assert_array_less(np.abs(y.mean(0) - mu), 5 * sd / math.sqrt(n))
    emp = np.cov(y.T).reshape(D, D)
    se = np.sqrt((cov ** 2 + np.outer(np.diag(cov), np.diag(cov))) / n)  # of a Wishart entry
    np.testing.assert_array_less(np.abs(emp - cov), 5 * se + 1e-12)
