"""The fused scorer against the unfused reference (``gmm_log_prob`` then the forward pass) and
against brute force; the per-model cache and its invalidation."""
import math

import pytest
import torch

from torchmimesis.fused_scoring import ScoringModel, _reach_widths, cached_scoring_model
from torchmimesis.gaussian import gmm_log_prob
from torchmimesis.hmm import score
from torchmimesis.inference import log_likelihood
from torchmimesis.symbols import ProtoSymbols

F64 = dict(dtype=torch.float64)


def left_to_right(K, N, M, D, seed, max_jump=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    f = dict(dtype=torch.float64)
    A = torch.zeros(K, N, N, **f)
    for i in range(N):
        hi = min(N, i + max_jump + 1)
        A[:, i, i:hi] = torch.rand(K, hi - i, generator=g, **f) + 0.1
    A = A / A.sum(-1, keepdim=True)
    pi = torch.zeros(K, N, **f)
    pi[:, 0] = 1.0
    w = torch.softmax(torch.randn(K, N, M, generator=g, **f), -1)
    mu = 2.0 * torch.randn(K, N, M, D, generator=g, **f)
    Q = torch.randn(K, N, M, D, D, generator=g, **f)
    cov = Q @ Q.transpose(-1, -2) / D + 0.5 * torch.eye(D, **f)
    return [t.to(dtype) for t in (pi, A, w, mu, cov)]


def unfused(x, lengths, pi, A, w, mu, cov):
    lb = gmm_log_prob(x, w, mu, cov)
    return log_likelihood(lb, torch.log(pi), torch.log(A), lengths)


def data(B, T, D, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return 2.0 * torch.randn(B, T, D, generator=g, dtype=torch.float64).to(dtype)


@pytest.mark.parametrize("max_jump", [1, 2])
@pytest.mark.parametrize("chunk_rows", [None, 7, 40])
def test_equals_the_unfused_pass(max_jump, chunk_rows):
    """Blocks of one frame (chunk_rows < B, split into sub-blocks), of several frames, and the
    default; lengths shorter than T; narrow early frames (left-to-right from state 0)."""
    params = left_to_right(2, 8, 2, 3, seed=max_jump, max_jump=max_jump)
    x = data(11, 23, 3, seed=1)
    lengths = torch.tensor([23, 1, 5, 17, 23, 2, 9, 8, 23, 12, 3])
    sm = ScoringModel(*params)
    assert sm.usable and sm.widths  # the early frames are narrowed
    for L in (None, lengths):
        got = sm.log_likelihood(x, L, chunk_rows=chunk_rows)
        ref = unfused(x, L, *params)
        assert torch.allclose(got, ref, rtol=1e-12, atol=0)


def test_float32_stays_close_to_float64():
    params = left_to_right(3, 10, 3, 4, seed=2)
    x = data(6, 30, 4, seed=3)
    ref = ScoringModel(*params).log_likelihood(x, None)
    got = ScoringModel(*[p.float() for p in params]).log_likelihood(x.float(), None)
    assert got.dtype == torch.float32
    assert float(((got.double() - ref) / ref).abs().max()) < 1e-5


def test_reach_widths_against_matrix_powers():
    """widths[t] = 1 + the highest state some model occupies with non-zero probability at t."""
    pi, A, *_ = left_to_right(2, 9, 1, 1, seed=4, max_jump=2)
    pi[1] = 0.0
    pi[1, 2] = 1.0     # the second model starts in state 2
    A[0, 0, 1:] = 0.0  # the first model's first state never leaves
    A[0, 0, 0] = 1.0
    widths = _reach_widths(pi, A)
    p = pi.clone()
    for t in range(len(widths) + 1):
        brute = int((p > 0).any(0).nonzero().max()) + 1
        assert brute == (widths[t] if t < len(widths) else 9)  # after the list: every state
        p = torch.einsum("kn,knm->km", p, A)
    assert widths[0] == 3 and len(widths) == 3  # model 1: 3, 5, 7, then 9


def test_minus_inf_cases_match_the_unfused_pass():
    """A zero-weight component, a state no path reaches (a zero column of transmat) and
    sequences that no path explains (no self loops, a last state that leads nowhere: longer than
    N frames) give the reference's values, -inf included."""
    pi, A, w, mu, cov = left_to_right(2, 6, 2, 2, seed=5)
    w[0, 1] = torch.tensor([1.0, 0.0], **F64)
    A[1, :, 3] = 0.0
    A[1] = A[1] / A[1].sum(-1, keepdim=True).clamp(min=1e-300)
    A[0] = torch.diag(torch.ones(5, **F64), 1)
    x = data(4, 9, 2, seed=6)
    lengths = torch.tensor([9, 4, 6, 7])
    got = ScoringModel(pi, A, w, mu, cov).log_likelihood(x, lengths)
    ref = unfused(x, lengths, pi, A, w, mu, cov)
    assert torch.equal(torch.isinf(got), torch.isinf(ref)) and bool(torch.isinf(got[:, 0]).any())
    fin = torch.isfinite(ref)
    assert torch.allclose(got[fin], ref[fin], rtol=1e-12, atol=0)


def test_dense_models_and_masks_take_the_unfused_path():
    pi, A, w, mu, cov = left_to_right(2, 4, 2, 2, seed=7)
    A = torch.full_like(A, 0.25)
    assert not ScoringModel(pi, A, w, mu, cov).usable
    x = data(3, 5, 2, seed=8)
    assert torch.allclose(score(x, None, None, pi, A, w, mu, cov), unfused(x, None, pi, A, w, mu, cov),
                          rtol=1e-12, atol=0)


def test_overflow_is_left_to_the_unfused_path():
    pi, A, w, mu, cov = [p.float() for p in left_to_right(1, 4, 1, 2, seed=9)]
    cov = cov * 1e-30
    x = torch.full((2, 3, 2), 1e5)
    assert ScoringModel(pi, A, w, mu, cov).log_likelihood(x, None) is None


def test_cache_is_kept_and_dropped_on_change():
    pi, A, w, mu, cov = left_to_right(2, 6, 2, 3, seed=10)
    ps = ProtoSymbols(pi, A, w, mu, cov, names=["a", "b"])
    x = data(3, 12, 3, seed=11)
    first = ps._scoring_model()
    assert ps._scoring_model() is first
    ll = ps.log_likelihood(x)
    with torch.no_grad():
        ps.means[0, 0, 0] += 1.0  # in place: the version counter moves
    assert ps._scoring_model() is not first
    moved = ps.log_likelihood(x)
    assert not torch.allclose(moved, ll)
    fresh = ProtoSymbols(ps.startprob, ps.transmat, ps.weights, ps.means.clone(), ps.covars,
                         names=["a", "b"])
    assert torch.allclose(moved, fresh.log_likelihood(x), rtol=1e-13, atol=0)
    ps32 = ps.float()  # new buffers: a new model, in the new dtype
    assert ps32._scoring_model().dtype == torch.float32
    assert ps32.log_likelihood(x.float()).dtype == torch.float32


def test_cache_rebuilds_for_other_tensors_and_inference_tensors():
    class Owner:
        pass
    o = Owner()
    a, b = torch.zeros(2), torch.zeros(2)
    built = []
    make = lambda: built.append(1) or len(built)  # noqa: E731
    assert cached_scoring_model(o, (a,), make) == 1
    assert cached_scoring_model(o, (a,), make) == 1
    assert cached_scoring_model(o, (b,), make) == 2   # another tensor
    b.add_(1.0)
    assert cached_scoring_model(o, (b,), make) == 3   # changed in place
    with torch.inference_mode():
        c = torch.zeros(2)
    assert cached_scoring_model(o, (c,), make) == 4
    assert cached_scoring_model(o, (c,), make) == 5   # no version counter: never kept


def test_bad_inputs_name_the_argument():
    pi, A, w, mu, cov = left_to_right(1, 4, 2, 2, seed=12)
    with pytest.raises(TypeError, match="startprob"):
        ScoringModel(pi.numpy(), A, w, mu, cov)
    with pytest.raises(TypeError, match="weights"):
        ScoringModel(pi, A, w.long(), mu, cov)
    with pytest.raises(ValueError, match="transmat"):
        ScoringModel(pi, A[:, :3, :3], w, mu, cov)
    with pytest.raises(ValueError, match="covars"):
        ScoringModel(pi, A, w, mu, cov[..., 0])
    nan = mu.clone()
    nan[0, 0, 0, 0] = math.nan
    assert not ScoringModel(pi, A, w, nan, cov).usable  # the unfused path names it


def test_single_hmm_cache_follows_its_parameters():
    from torchmimesis.hmm import GaussianMixtureHMM
    pi, A, w, mu, cov = (p[0] for p in left_to_right(1, 6, 2, 3, seed=13))
    h = GaussianMixtureHMM.from_params(pi, A, w, mu, cov)
    x = data(2, 10, 3, seed=14)
    ll = h.log_likelihood(x)
    assert torch.allclose(ll, unfused(x, None, pi[None], A[None], w[None], mu[None],
                                      cov[None])[:, 0], rtol=1e-12, atol=0)
    with torch.no_grad():
        h.means.mul_(0.5)
    moved = h.log_likelihood(x)
    ref = unfused(x, None, pi[None], A[None], w[None], 0.5 * mu[None], cov[None])[:, 0]
    assert torch.allclose(moved, ref, rtol=1e-12, atol=0) and not torch.allclose(moved, ll)
