"""inference.py against brute-force enumeration of every state path (tiny models)."""
import itertools
import math

import pytest
import torch
from hypothesis import given, settings, strategies as st

import torchmimesis.inference as inference
from torchmimesis.inference import backward, forward, log_likelihood, posteriors, viterbi

MODES = [None, "band", "dense"]  # automatic, and each transition kernel chosen explicitly


@pytest.fixture(params=MODES, ids=["auto", "band", "dense"])
def mode(request):
    return request.param

NINF = -math.inf


def _random_model(K, N, seed, left_to_right=False, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    pi = torch.rand(K, N, generator=g, dtype=dtype) + 0.05
    A = torch.rand(K, N, N, generator=g, dtype=dtype) + 0.05
    if left_to_right:
        tri = torch.triu(torch.ones(N, N, dtype=torch.bool)) & ~torch.triu(torch.ones(N, N, dtype=torch.bool), 2)
        A = A * tri
        pi = torch.zeros(K, N, dtype=dtype)
        pi[:, 0] = 1
    pi = pi / pi.sum(-1, keepdim=True)
    A = A / A.sum(-1, keepdim=True)
    return pi.log(), A.log()


def _brute(log_b, log_pi, log_A, lengths):
    """Enumerate every path: loglik [B,K], gamma [B,T,K,N], xi_sum [B,K,N,N], best path and score."""
    B, T, K, N = log_b.shape
    ll = torch.full((B, K), NINF, dtype=torch.float64)
    gamma = torch.zeros(B, T, K, N, dtype=torch.float64)
    xi = torch.zeros(B, K, N, N, dtype=torch.float64)
    best = torch.full((B, K), NINF, dtype=torch.float64)
    bpath = torch.full((B, K, T), -1, dtype=torch.long)
    lb, lp, lA = log_b.double(), log_pi.double(), log_A.double()
    for b in range(B):
        L = int(lengths[b])
        for k in range(K):
            scores, paths = [], []
            for path in itertools.product(range(N), repeat=L):
                s = lp[k, path[0]] + lb[b, 0, k, path[0]]
                for t in range(1, L):
                    s = s + lA[k, path[t - 1], path[t]] + lb[b, t, k, path[t]]
                scores.append(s)
                paths.append(path)
            sc = torch.stack(scores)
            ll[b, k] = torch.logsumexp(sc, 0)
            w = torch.exp(sc - ll[b, k])
            for wi, path in zip(w, paths):
                for t in range(L):
                    gamma[b, t, k, path[t]] += wi
                for t in range(L - 1):
                    xi[b, k, path[t], path[t + 1]] += wi
            i = int(torch.argmax(sc))
            best[b, k] = sc[i]
            bpath[b, k, :L] = torch.tensor(paths[i])
    return ll, gamma, xi, best, bpath


@settings(max_examples=25, deadline=None)
@given(B=st.integers(1, 3), T=st.integers(1, 5), K=st.integers(1, 2), N=st.integers(1, 3),
       seed=st.integers(0, 10_000), ltr=st.booleans(), pad=st.booleans())
def test_against_brute_force(B, T, K, N, seed, ltr, pad):
    for m in MODES:
        _check_brute_force(B, T, K, N, seed, ltr, pad, m)


def _check_brute_force(B, T, K, N, seed, ltr, pad, mode):
    g = torch.Generator().manual_seed(seed + 1)
    log_pi, log_A = _random_model(K, N, seed, left_to_right=ltr)
    log_b = torch.randn(B, T, K, N, generator=g, dtype=torch.float64) * 2
    if pad:
        lengths = torch.randint(1, T + 1, (B,), generator=g)
        # garbage (even NaN) on padding must be ignored
        for b in range(B):
            log_b[b, int(lengths[b]):] = float("nan")
    else:
        lengths = torch.full((B,), T)
    ll_ref, gamma_ref, xi_ref, best_ref, path_ref = _brute(log_b, log_pi, log_A, lengths)
    la, ll = forward(log_b, log_pi, log_A, lengths, kernel=mode)
    torch.testing.assert_close(ll, ll_ref, rtol=1e-10, atol=1e-10)
    none, ll_only = forward(log_b, log_pi, log_A, lengths, return_alpha=False, kernel=mode)
    assert none is None
    torch.testing.assert_close(ll_only, ll_ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(log_likelihood(log_b, log_pi, log_A, lengths, kernel=mode), ll_ref,
                               rtol=1e-10, atol=1e-10)
    lg, xi, ll2 = posteriors(log_b, log_pi, log_A, lengths, kernel=mode)
    torch.testing.assert_close(ll2, ll_ref, rtol=1e-10, atol=1e-10)
    finite = torch.isfinite(ll_ref)
    gam = torch.exp(lg)
    torch.testing.assert_close(gam * finite[:, None, :, None], gamma_ref * finite[:, None, :, None],
                               rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(xi * finite[..., None, None], xi_ref * finite[..., None, None],
                               rtol=1e-9, atol=1e-10)
    assert torch.all(xi[:, ~torch.isfinite(log_A)] == 0)
    path, best = viterbi(log_b, log_pi, log_A, lengths, kernel=mode)
    torch.testing.assert_close(best, best_ref, rtol=1e-10, atol=1e-10)
    assert torch.equal(path[finite], path_ref[finite])
    # padding conventions
    for b in range(B):
        L = int(lengths[b])
        assert torch.all(path[b, :, L:] == -1)
        assert torch.all(la[b, L:] == NINF) and torch.all(lg[b, L:] == NINF)
        assert torch.all(la[b, :L].isfinite().any(-1) | ~finite[b][None, :])


def test_backward_last_frame_zero_and_identity(mode):
    """beta is 0 at each sequence's last frame; alpha_t + beta_t gives loglik at every t."""
    log_pi, log_A = _random_model(2, 3, 0)
    log_b = torch.randn(3, 6, 2, 3, dtype=torch.float64)
    lengths = torch.tensor([6, 4, 1])
    la, ll = forward(log_b, log_pi, log_A, lengths, kernel=mode)
    lbeta = backward(log_b, log_A, lengths, kernel=mode)
    for b, L in enumerate(lengths.tolist()):
        assert torch.all(lbeta[b, L - 1] == 0)
        for t in range(L):
            torch.testing.assert_close(torch.logsumexp(la[b, t] + lbeta[b, t], -1), ll[b])


def test_masked_emissions_brute_force(mode):
    """An all-masked frame (log_b = 0 for every state) is handled like any other frame."""
    log_pi, log_A = _random_model(1, 3, 3, left_to_right=True)
    log_b = torch.randn(2, 5, 1, 3, dtype=torch.float64)
    log_b[0, 2] = 0.0  # frame fully masked: contributes 0 for every state
    lengths = torch.tensor([5, 3])
    ll_ref, gamma_ref, xi_ref, best_ref, path_ref = _brute(log_b, log_pi, log_A, lengths)
    torch.testing.assert_close(forward(log_b, log_pi, log_A, lengths, kernel=mode)[1], ll_ref)
    lg, xi, _ = posteriors(log_b, log_pi, log_A, lengths, kernel=mode)
    torch.testing.assert_close(lg.exp(), gamma_ref)
    torch.testing.assert_close(xi, xi_ref)


def test_impossible_sequence_left_to_right(mode):
    """Strict left-to-right chain that must end in the last state: too-short sequences are -inf."""
    N = 3
    log_pi = torch.tensor([[0.0, NINF, NINF]], dtype=torch.float64)
    A = torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    log_A = A.log()[None]
    log_b = torch.zeros(2, 4, 1, N, dtype=torch.float64)
    log_b[0, 2, 0, :2] = NINF  # seq 0: only state 2 may emit frame 2 (reachable: 0, 1, 2)
    log_b[1, 1, 0, :2] = NINF  # seq 1: only state 2 may emit frame 1 (unreachable in one step)
    lengths = torch.tensor([4, 2])
    _, ll = forward(log_b, log_pi, log_A, lengths, kernel=mode)
    ll_ref = _brute(log_b, log_pi, log_A, lengths)[0]
    torch.testing.assert_close(ll, ll_ref)
    assert ll[1, 0] == NINF and torch.isfinite(ll[0, 0])
    for dt in (torch.float64, torch.float32):  # the scoring-only pass, with and without autograd
        args = (log_b.to(dt), log_pi.to(dt), log_A.to(dt), lengths)
        torch.testing.assert_close(log_likelihood(*args, kernel=mode).double(), ll_ref)
        lb = args[0].clone().requires_grad_(True)
        torch.testing.assert_close(log_likelihood(lb, *args[1:], kernel=mode).double(), ll_ref)
    lg, xi, _ = posteriors(log_b, log_pi, log_A, lengths, kernel=mode)
    assert torch.isfinite(xi).all() and torch.all(xi[1] == 0)
    assert not torch.isnan(lg).any()


def test_underflow_fallback_matches_logsumexp(mode):
    """Likely states that cannot reach the state the data needs: the matmul shortcut underflows
    (float32 range is ~88 nats) and must fall back to the exact logsumexp."""
    N, T = 4, 6
    A = torch.zeros(N, N, dtype=torch.float64)
    for i in range(N):
        A[i, i] = 0.9 if i < N - 1 else 1.0
        if i < N - 1:
            A[i, i + 1] = 0.1
    log_A = A.log()[None]
    log_pi = torch.log(torch.tensor([[0.7, 0.3, 1e-300, 1e-300]], dtype=torch.float64)).clamp_min(-700)
    log_b = torch.zeros(1, T, 1, N, dtype=torch.float64)
    log_b[0, :3, 0, 0] = 0.0
    log_b[0, :3, 0, 1:] = -150.0  # state 1 is 150 nats less likely while state 0 dominates
    log_b[0, 3:, 0, :2] = -1000.0  # later only states 2/3 explain the data
    for dt in (torch.float32, torch.float64):
        lb, lp, lA = log_b.to(dt), log_pi.to(dt), log_A.to(dt)
        ll = forward(lb, lp, lA, kernel=mode)[1]
        # reference: plain logsumexp recursion in float64
        a = lp.double()[0] + lb.double()[0, 0, 0]
        for t in range(1, T):
            a = torch.logsumexp(a[:, None] + lA.double()[0], 0) + lb.double()[0, t, 0]
        ref = torch.logsumexp(a, 0)
        assert torch.isfinite(ll).all()
        torch.testing.assert_close(ll[0, 0].double(), ref, rtol=1e-5, atol=1e-3)
        lbeta = backward(lb, lA, kernel=mode)
        torch.testing.assert_close(torch.logsumexp(lbeta[0, 0, 0].double() + lp.double()[0]
                                                   + lb.double()[0, 0, 0], 0), ref, rtol=1e-5, atol=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("ltr", [True, False], ids=["left-to-right(band)", "ergodic(dense)"])
def test_float32_stable_long_sequence(ltr):
    """T = 10,000 in float32: finite and equal to float64 to 1e-3 relative."""
    T, K, N = 10_000, 2, 5
    g = torch.Generator().manual_seed(0)
    log_pi, log_A = _random_model(K, N, 1, left_to_right=ltr)
    assert inference._Trans(log_A).mode == ("band" if ltr else "dense")
    log_b = torch.randn(2, T, K, N, generator=g, dtype=torch.float64) * 3 - 20
    lengths = torch.tensor([T, T - 1234])
    ll64 = forward(log_b, log_pi, log_A, lengths)[1]
    ll32 = forward(log_b.float(), log_pi.float(), log_A.float(), lengths)[1]
    assert torch.isfinite(ll32).all()
    torch.testing.assert_close(ll32.double(), ll64, rtol=1e-3, atol=0)
    ll32s = forward(log_b.float(), log_pi.float(), log_A.float(), lengths, return_alpha=False)[1]
    torch.testing.assert_close(ll32s.double(), ll64, rtol=1e-3, atol=0)
    lg, xi, ll = posteriors(log_b.float(), log_pi.float(), log_A.float(), lengths)
    assert torch.isfinite(xi).all()
    torch.testing.assert_close(xi.sum((-1, -2)).double(), (lengths - 1).double()[:, None].expand(2, K),
                               rtol=1e-3, atol=0)
    gsum = lg.exp().sum(-1)
    for b, L in enumerate(lengths.tolist()):
        torch.testing.assert_close(gsum[b, :L], torch.ones(L, K), rtol=1e-3, atol=1e-3)
    _, best64 = viterbi(log_b, log_pi, log_A, lengths)
    _, best32 = viterbi(log_b.float(), log_pi.float(), log_A.float(), lengths)
    torch.testing.assert_close(best32.double(), best64, rtol=1e-3, atol=0)


def test_gradients_finite_and_equal_gamma(mode):
    """d loglik / d log_b = gamma, d loglik / d log_pi = gamma_0, d loglik / d log_A = xi_sum
    (Fisher's identities), finite even with -inf transitions."""
    log_pi, log_A = _random_model(2, 3, 5, left_to_right=True)
    lb = torch.randn(2, 5, 2, 3, dtype=torch.float64)
    lengths = torch.tensor([5, 3])
    log_b = lb.clone().requires_grad_(True)
    lA = log_A.clone().requires_grad_(True)
    _, ll = forward(log_b, log_pi, lA, lengths, kernel=mode)
    ll.sum().backward()
    assert torch.isfinite(log_b.grad).all()
    lg, xi, _ = posteriors(lb, log_pi, log_A, lengths, kernel=mode)
    torch.testing.assert_close(log_b.grad, lg.exp())
    lb2 = lb.clone().requires_grad_(True)
    forward(lb2, log_pi, log_A, lengths, return_alpha=False, kernel=mode)[1].sum().backward()
    torch.testing.assert_close(lb2.grad, lg.exp())
    finite_A = torch.isfinite(log_A)
    torch.testing.assert_close(torch.where(finite_A, lA.grad, 0.0), xi.sum(0))
    assert torch.all(xi[:, ~finite_A] == 0)  # impossible transitions: exactly no counts
    # initial-state identity on an ergodic model (finite log_pi)
    log_pi2, log_A2 = _random_model(2, 3, 6)
    lp = log_pi2.clone().requires_grad_(True)
    forward(lb, lp, log_A2, lengths, kernel=mode)[1].sum().backward()
    lg2 = posteriors(lb, log_pi2, log_A2, lengths, kernel=mode)[0]
    torch.testing.assert_close(lp.grad, lg2[:, 0].exp().sum(0))


def test_float32_agrees_float64(mode):
    log_pi, log_A = _random_model(3, 4, 7)
    log_b = torch.randn(4, 30, 3, 4, dtype=torch.float64) * 5
    lengths = torch.tensor([30, 12, 1, 29])
    for fn in (forward, viterbi):
        r64 = fn(log_b, log_pi, log_A, lengths)[1]
        r32 = fn(log_b.float(), log_pi.float(), log_A.float(), lengths)[1]
        torch.testing.assert_close(r32.double(), r64, rtol=1e-5, atol=1e-4)


# ----------------------------------------------------------------------------- bad input
def _ok():
    log_pi, log_A = _random_model(2, 3, 0)
    return torch.randn(2, 4, 2, 3, dtype=torch.float64), log_pi, log_A


def test_bad_lengths_too_long():
    lb, lp, lA = _ok()
    with pytest.raises(ValueError, match="lengths"):
        forward(lb, lp, lA, torch.tensor([5, 4]))


def test_bad_lengths_below_one():
    lb, lp, lA = _ok()
    with pytest.raises(ValueError, match="lengths"):
        viterbi(lb, lp, lA, torch.tensor([0, 4]))


def test_bad_lengths_shape():
    lb, lp, lA = _ok()
    with pytest.raises(ValueError, match="lengths"):
        posteriors(lb, lp, lA, torch.tensor([4, 4, 4]))


def test_bad_lengths_float():
    lb, lp, lA = _ok()
    with pytest.raises(TypeError, match="lengths"):
        forward(lb, lp, lA, torch.tensor([4.0, 4.0]))


def test_bad_log_A_shape():
    lb, lp, lA = _ok()
    with pytest.raises(ValueError, match="log_A"):
        forward(lb, lp, lA[:, :2])


def test_bad_log_pi_shape():
    lb, lp, lA = _ok()
    with pytest.raises(ValueError, match="log_pi"):
        forward(lb, lp[:1], lA)


def test_bad_log_b_ndim():
    lb, lp, lA = _ok()
    with pytest.raises(ValueError, match="log_b"):
        forward(lb[0], lp, lA)


def test_bad_dtype_mismatch():
    lb, lp, lA = _ok()
    with pytest.raises(TypeError, match="log_A"):
        backward(lb, lA.float())


def test_nan_on_valid_frame():
    lb, lp, lA = _ok()
    lb[0, 1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="log_b"):
        forward(lb, lp, lA)
    # the same NaN on a padded frame is fine
    forward(lb, lp, lA, torch.tensor([1, 4]))


def test_masked_gmm_sequences_brute_force(mode):
    """End to end: masked GMM emissions (scipy marginals as the reference densities) through
    forward / posteriors / viterbi, with padding, against path enumeration."""
    import numpy as np
    from scipy.stats import multivariate_normal as mvn

    from torchmimesis.gaussian import gmm_log_prob

    g = torch.Generator().manual_seed(11)
    B, T, K, N, M, D = 3, 4, 2, 3, 2, 3
    log_pi, log_A = _random_model(K, N, 2, left_to_right=True)
    mu = torch.randn(K, N, M, D, generator=g, dtype=torch.float64)
    Q = torch.randn(K, N, M, D, D, generator=g, dtype=torch.float64)
    cov = Q @ Q.transpose(-1, -2) + 0.5 * torch.eye(D, dtype=torch.float64)
    w = torch.rand(K, N, M, generator=g, dtype=torch.float64) + 0.2
    w = w / w.sum(-1, keepdim=True)
    x = torch.randn(B, T, D, generator=g, dtype=torch.float64)
    mask = torch.rand(B, T, D, generator=g) < 0.6
    mask[0, 1] = False  # one frame fully masked
    lengths = torch.tensor([4, 2, 3])
    ref_b = torch.zeros(B, T, K, N, dtype=torch.float64)
    for b in range(B):
        for t in range(T):
            o = mask[b, t].numpy()
            if not o.any():
                continue
            for k in range(K):
                for n in range(N):
                    ref_b[b, t, k, n] = float(np.logaddexp.reduce([
                        np.log(float(w[k, n, m])) + mvn(mu[k, n, m].numpy()[o], cov[k, n, m].numpy()[np.ix_(o, o)]
                                                         ).logpdf(x[b, t].numpy()[o]) for m in range(M)]))
    log_b = gmm_log_prob(x, w, mu, cov, mask)
    torch.testing.assert_close(log_b, ref_b)
    ll_ref, gamma_ref, xi_ref, best_ref, path_ref = _brute(ref_b, log_pi, log_A, lengths)
    lg, xi, ll = posteriors(log_b, log_pi, log_A, lengths, kernel=mode)
    torch.testing.assert_close(ll, ll_ref)
    torch.testing.assert_close(lg.exp(), gamma_ref)
    torch.testing.assert_close(xi, xi_ref)
    path, best = viterbi(log_b, log_pi, log_A, lengths, kernel=mode)
    torch.testing.assert_close(best, best_ref)
    assert torch.equal(path, path_ref)


def test_xi_dense_fast_and_fallback_rows():
    """The one-bmm expected-transition sum equals the term-by-term sum, including rows whose
    scale factor exceeds the fast path's bound (recomputed exactly) and steps that do not count."""
    g = torch.Generator().manual_seed(3)
    Tm, K, B, N = 7, 2, 3, 4
    A = torch.rand(K, N, N, generator=g, dtype=torch.float64)
    A[0, 0, 1:] = 0.0
    A = A / A.sum(-1, keepdim=True)
    log_A = A.log()
    a = torch.randn(Tm, K, B, N, generator=g, dtype=torch.float64) - 3
    v = torch.randn(Tm, K, B, N, generator=g, dtype=torch.float64) - 3
    a[:, 1, 2] += 25.0  # mu + nu > 30 on this row: the fallback
    v[:, 1, 2] += 25.0
    a[5:, 0, 1] = -math.inf  # steps that do not count
    ref = torch.exp(a[..., :, None] + log_A[None, :, None] + v[..., None, :]).sum(0)
    out = inference._xi_dense(a, v, log_A, A, 1 << 20)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    out32 = inference._xi_dense(a.float(), v.float(), log_A.float(), A.float(), 1 << 20)
    torch.testing.assert_close(out32.double(), ref, rtol=1e-5, atol=1e-6)


def test_bad_kernel():
    log_pi, log_A = _random_model(1, 3, 0)
    log_b = torch.randn(1, 4, 1, 3, dtype=torch.float64)
    for fn, args in ((forward, (log_b, log_pi, log_A)), (log_likelihood, (log_b, log_pi, log_A)),
                     (backward, (log_b, log_A)), (posteriors, (log_b, log_pi, log_A)),
                     (viterbi, (log_b, log_pi, log_A))):
        with pytest.raises(ValueError, match="kernel"):
            fn(*args, kernel="banded")


@pytest.mark.parametrize("mode", MODES, ids=["auto", "band", "dense"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_viterbi_ties_and_padding_against_enumeration(mode, seed):
    """Six states on a band of offsets -1..1 (the automatic kernel: band), small integer scores so
    that many paths tie exactly: the best score equals the enumeration's and the path is the best
    path that is smallest read from its last frame back (lowest last state, then lowest
    predecessor), which is what lowest-index ties in the recursion and the backtrack give."""
    g = torch.Generator().manual_seed(seed)
    K, N, B, T = 2, 6, 3, 5
    off = torch.arange(N)[None, :] - torch.arange(N)[:, None]
    log_A = torch.where((off >= -1) & (off <= 1), -torch.randint(0, 2, (K, N, N), generator=g).double(), NINF)
    log_pi = -torch.randint(0, 2, (K, N), generator=g).double()
    log_pi[1, 3:] = NINF
    log_b = torch.randint(-2, 1, (B, T, K, N), generator=g).double()
    log_b[1, 2, 1] = NINF  # model 1 cannot produce sequence 1: path arbitrary but in range
    lengths = torch.tensor([T, 3, 1])
    log_b[1, 3:] = float("nan")  # padding is ignored
    path, best = viterbi(log_b, log_pi, log_A, lengths, kernel=mode)
    for b in range(B):
        L = int(lengths[b])
        assert torch.all(path[b, :, L:] == -1)
        for k in range(K):
            top, arg = NINF, None
            for p in itertools.product(range(N), repeat=L):
                s = float(log_pi[k, p[0]] + log_b[b, 0, k, p[0]])
                for t in range(1, L):
                    s += float(log_A[k, p[t - 1], p[t]] + log_b[b, t, k, p[t]])
                if s > top or (s == top and s > NINF and p[::-1] < arg[::-1]):
                    top, arg = s, p
            assert float(best[b, k]) == top
            got = path[b, k, :L]
            assert bool(((got >= 0) & (got < N)).all())
            if top > NINF:
                assert tuple(got.tolist()) == arg


# ----------------------------------------------------------------------------- tensor-only kernels
def _brute_step(a, log_A):
    """``logsumexp_i(a[k, b, i] + log_A[k, i, j])`` term by term (float64)."""
    K, B, N = a.shape
    out = torch.full((K, B, N), NINF, dtype=torch.float64)
    for k in range(K):
        for b in range(B):
            for j in range(N):
                terms = [float(a[k, b, i] + log_A[k, i, j]) for i in range(N)]
                m = max(terms)
                if m > NINF:
                    out[k, b, j] = m + math.log(sum(math.exp(t - m) for t in terms))
    return out


@pytest.mark.parametrize("left_to_right", [True, False])
def test_transition_kernels_equal_brute_force(left_to_right):
    from torchmimesis.inference import band_offsets, band_weights, transition_band, transition_dense

    _, log_A = _random_model(2, 6, seed=4, left_to_right=left_to_right)
    g = torch.Generator().manual_seed(5)
    a = torch.randn(2, 3, 6, generator=g, dtype=torch.float64) * 30.0
    a[0, 0, :] = NINF  # a row with no mass stays -inf
    a[1, 2, 2] = NINF
    want = _brute_step(a, log_A)
    assert torch.allclose(transition_dense(a, log_A), want, atol=1e-12, equal_nan=False)
    band = band_offsets(log_A)
    if left_to_right:
        assert band == (0, 1)
        got = transition_band(a, band_weights(log_A, *band), *band)
        assert torch.equal(torch.isinf(got), torch.isinf(want))
        ok = torch.isfinite(want)
        assert torch.allclose(got[ok], want[ok], atol=1e-12)
    else:
        assert band is None


def test_normalize_step_keeps_the_row_max_at_zero():
    from torchmimesis.inference import normalize_step

    a = torch.tensor([[[1e4, 1e4 - 3.0, NINF], [NINF, NINF, NINF]]], dtype=torch.float32)
    hat, m = normalize_step(a)
    assert hat[0, 0].tolist() == [0.0, -3.0, NINF] and float(m[0, 0]) == 1e4
    assert float(m[0, 1]) == 0.0 and torch.isinf(hat[0, 1]).all()


def test_band_kernels_reject_bad_log_A():
    from torchmimesis.inference import band_offsets, band_weights

    with pytest.raises(TypeError, match="log_A must be a torch.Tensor"):
        band_offsets([[0.0]])
    with pytest.raises(ValueError, match=r"log_A must have shape \[K, N, N\] \(3 dimensions\)"):
        band_weights(torch.zeros(3, 3), 0, 1)
    with pytest.raises(TypeError, match="log_A must be a float32 or float64 tensor"):
        band_offsets(torch.zeros(1, 3, 3, dtype=torch.long))


# ----------------------------------------------------------------------------- dense kernel, exact rerun
def _mixed_batch(dtype):
    """Two ergodic 3-state models whose only ways into state 2 from states 0 and 1 are exp(-750)
    (model 0: every transition finite; model 1: 0 -> 2 impossible) and a padded batch in which
    only some (model, sequence) pairs drive the max-shifted product below its bound (beyond the
    exponent floor of float64 too): sequence 1 (both models) and sequence 2 (model 0 only) need
    state 2 late after making it 1000 nats unlikely early; sequences 0 and 3, and sequence 2
    under model 1, never do."""
    g = torch.Generator().manual_seed(21)
    A = torch.tensor([[0.9, 0.1, 0.0], [0.2, 0.8, 0.0], [0.3, 0.2, 0.5]], dtype=torch.float64)
    log_A = A.log()[None].repeat(2, 1, 1)
    log_A[0, 0, 2] = log_A[0, 1, 2] = log_A[1, 1, 2] = -750.0
    log_pi = torch.tensor([[0.5, 0.3, 0.2]] * 2, dtype=torch.float64).log()
    B, T = 4, 6
    log_b = torch.randn(B, T, 2, 3, generator=g, dtype=torch.float64) * 0.5
    for b, ks in ((1, [0, 1]), (2, [0])):
        for k in ks:
            log_b[b, :3, k, 2] = -1000.0
            log_b[b, 3:, k, :2] = -2000.0
    lengths = torch.tensor([6, 6, 5, 3])
    for b in range(B):
        log_b[b, int(lengths[b]):] = float("nan")
    return log_b.to(dtype), log_pi.to(dtype), log_A.to(dtype), lengths


def _reference_recursions(log_b, log_pi, log_A, lengths):
    """log_alpha and log_beta ``[B, T, K, N]`` by the plain logsumexp recursion (float64, one
    sequence and model at a time), -inf on padding."""
    lb, lp, lA = log_b.double(), log_pi.double(), log_A.double()
    B, T, K, N = lb.shape
    la = torch.full((B, T, K, N), NINF, dtype=torch.float64)
    lbeta = la.clone()
    for b in range(B):
        L = int(lengths[b])
        for k in range(K):
            a = lp[k] + lb[b, 0, k]
            la[b, 0, k] = a
            for t in range(1, L):
                a = torch.logsumexp(a[:, None] + lA[k], 0) + lb[b, t, k]
                la[b, t, k] = a
            v = torch.zeros(N, dtype=torch.float64)
            lbeta[b, L - 1, k] = v
            for t in range(L - 2, -1, -1):
                v = torch.logsumexp(lA[k] + (lb[b, t + 1, k] + v)[None, :], 1)
                lbeta[b, t, k] = v
    return la, lbeta


@pytest.fixture
def reruns(monkeypatch):
    """The sets of (model, sequence) pairs each recursion reran with the exact kernel."""
    seen = []
    real = inference._exact_rows

    def spy(flag, outs, run):
        if flag is not None:
            seen.append({tuple(p) for p in flag.nonzero().tolist()})
        return real(flag, outs, run)

    monkeypatch.setattr(inference, "_exact_rows", spy)
    return seen


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
def test_dense_kernel_reruns_only_the_pairs_that_need_it(dtype, reruns):
    log_b, log_pi, log_A, lengths = _mixed_batch(dtype)
    op = inference._Trans(log_A)
    assert op.mode == "dense" and op.checks
    ll_ref, gamma_ref, xi_ref, best_ref, path_ref = _brute(log_b, log_pi, log_A, lengths)
    la_ref, lbeta_ref = _reference_recursions(log_b, log_pi, log_A, lengths)
    tol = dict(rtol=1e-10, atol=1e-9) if dtype == torch.float64 else dict(rtol=1e-5, atol=2e-3)
    ptol = dict(rtol=1e-9, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-4, atol=1e-5)
    assert torch.isfinite(ll_ref).all()

    pairs = {(0, 1), (1, 1), (0, 2)}                   # (model, sequence): some, not all
    la, ll = forward(log_b, log_pi, log_A, lengths)
    assert reruns == [pairs]
    torch.testing.assert_close(ll.double(), ll_ref, **tol)
    ok = torch.isfinite(la_ref)
    assert torch.equal(torch.isfinite(la), ok)
    torch.testing.assert_close(la.double()[ok], la_ref[ok], **tol)
    lbeta = backward(log_b, log_A, lengths)
    assert reruns == [pairs] * 2
    ok = torch.isfinite(lbeta_ref)
    assert torch.equal(torch.isfinite(lbeta), ok)
    torch.testing.assert_close(lbeta.double()[ok], lbeta_ref[ok], **tol)
    torch.testing.assert_close(log_likelihood(log_b, log_pi, log_A, lengths).double(), ll_ref, **tol)
    lg, xi, ll2 = posteriors(log_b, log_pi, log_A, lengths)
    assert reruns == [pairs] * 5                       # scoring pass; forward and backward
    torch.testing.assert_close(ll2.double(), ll_ref, **tol)
    torch.testing.assert_close(lg.exp().double(), gamma_ref, **ptol)
    torch.testing.assert_close(xi.double(), xi_ref, **ptol)
    path, best = viterbi(log_b, log_pi, log_A, lengths)   # a max needs no rerun
    assert len(reruns) == 5
    torch.testing.assert_close(best.double(), best_ref, **tol)
    assert torch.equal(path, path_ref)
    # autograd through the rerun rows: d loglik / d log_b = gamma
    x = log_b.clone().requires_grad_(True)
    log_likelihood(x, log_pi, log_A, lengths).sum().backward()
    torch.testing.assert_close(x.grad.double(), gamma_ref, **ptol)
    x.grad = None
    forward(x, log_pi, log_A, lengths)[1].sum().backward()
    torch.testing.assert_close(x.grad.double(), gamma_ref, **ptol)


@settings(max_examples=20, deadline=None)
@given(B=st.integers(1, 3), T=st.integers(2, 5), K=st.integers(1, 2), N=st.integers(2, 3),
       seed=st.integers(0, 10_000), f32=st.booleans())
def test_dense_kernel_with_underflowing_products_against_brute_force(B, T, K, N, seed, f32):
    """Random ergodic models with some transitions exp(-750) or impossible, and emissions that
    put some states 1000 nats down at random frames (padded, NaN on padding): whichever pairs
    the dense kernel reruns, every output equals path enumeration."""
    g = torch.Generator().manual_seed(seed)
    log_pi, log_A = _random_model(K, N, seed)
    r = torch.rand(K, N, N, generator=g)
    log_A = torch.where(r < 0.25, torch.full_like(log_A, -750.0), log_A)
    log_A = torch.where(r > 0.9, torch.full_like(log_A, NINF), log_A)
    log_A[:, :, 0] = torch.where(torch.isfinite(log_A[:, :, 0]), log_A[:, :, 0], -750.0)  # state 0 reachable
    log_b = torch.randn(B, T, K, N, generator=g, dtype=torch.float64)
    log_b = torch.where(torch.rand(B, T, K, N, generator=g) < 0.3, log_b - 1000.0, log_b)
    lengths = torch.randint(1, T + 1, (B,), generator=g)
    for b in range(B):
        log_b[b, int(lengths[b]):] = float("nan")
    dt = torch.float32 if f32 else torch.float64
    args = (log_b.to(dt), log_pi.to(dt), log_A.to(dt), lengths)
    ll_ref, gamma_ref, xi_ref, best_ref, path_ref = _brute(*args)
    tol = dict(rtol=1e-5, atol=1e-2) if f32 else dict(rtol=1e-10, atol=1e-8)
    ptol = dict(rtol=1e-4, atol=1e-5) if f32 else dict(rtol=1e-9, atol=1e-10)
    fin = torch.isfinite(ll_ref)
    la, ll = forward(*args, kernel="dense")
    assert torch.equal(torch.isfinite(ll), fin)
    torch.testing.assert_close(ll.double()[fin], ll_ref[fin], **tol)
    torch.testing.assert_close(log_likelihood(*args, kernel="dense").double()[fin], ll_ref[fin], **tol)
    lg, xi, _ = posteriors(*args, kernel="dense")
    w = fin[:, None, :, None].double()
    torch.testing.assert_close(lg.exp().double() * w, gamma_ref * w, **ptol)
    torch.testing.assert_close(xi.double() * fin[..., None, None], xi_ref * fin[..., None, None], **ptol)
    path, best = viterbi(*args, kernel="dense")
    torch.testing.assert_close(best.double()[fin], best_ref[fin], **tol)
    assert torch.equal(path[fin], path_ref[fin])
