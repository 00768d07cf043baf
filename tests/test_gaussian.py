"""gaussian.py against scipy.stats.multivariate_normal and NumPy on the observed sub-vectors."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from scipy.stats import multivariate_normal as mvn

from torchmimesis.gaussian import (cholesky_safe, condition_gaussian,
                                   gmm_component_log_prob, gmm_log_prob, group_masks,
                                   stacked_component_log_prob, wrap_angle)
from torchmimesis.gaussian_scorer import GaussianScorer


def _params(K, N, M, D, seed, dtype=torch.float64, offset=0.0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    mu = (torch.randn(K, N, M, D, generator=g, dtype=torch.float64) + offset) * scale
    Aq = torch.randn(K, N, M, D, D, generator=g, dtype=torch.float64)
    cov = (Aq @ Aq.transpose(-1, -2) / D + 0.3 * torch.eye(D, dtype=torch.float64)) * scale ** 2
    w = torch.rand(K, N, M, generator=g, dtype=torch.float64) + 0.1
    w = w / w.sum(-1, keepdim=True)
    return w.to(dtype), mu.to(dtype), cov.to(dtype)


def _scipy_component(x, mu, cov, mask):
    B, T, D = x.shape
    K, N, M = mu.shape[:3]
    out = np.zeros((B, T, K, N, M))
    for b in range(B):
        for t in range(T):
            o = mask[b, t].numpy() if mask is not None else np.ones(D, bool)
            if not o.any():
                continue
            for k in range(K):
                for n in range(N):
                    for m in range(M):
                        out[b, t, k, n, m] = mvn(mu[k, n, m].double().numpy()[o],
                                                 cov[k, n, m].double().numpy()[np.ix_(o, o)]
                                                 ).logpdf(x[b, t].double().numpy()[o])
    return torch.from_numpy(out)


@settings(max_examples=20, deadline=None)
@given(B=st.integers(1, 2), T=st.integers(1, 3), D=st.integers(1, 6), K=st.integers(1, 2),
       N=st.integers(1, 2), M=st.integers(1, 2), seed=st.integers(0, 10_000), p_obs=st.floats(0.0, 1.0),
       method=st.sampled_from(["quadratic", "whitened"]))
def test_marginal_matches_scipy(B, T, D, K, N, M, seed, p_obs, method):
    w, mu, cov = _params(K, N, M, D, seed, offset=3.0)
    g = torch.Generator().manual_seed(seed + 7)
    x = torch.randn(B, T, D, generator=g, dtype=torch.float64) * 2 + 3.0
    mask = torch.rand(B, T, D, generator=g) < p_obs
    x = torch.where(mask, x, torch.full_like(x, float("nan")))  # missing values are never read
    ref = _scipy_component(x, mu, cov, mask)
    out = gmm_component_log_prob(x, mu, cov, mask, method=method)
    torch.testing.assert_close(out, ref, rtol=1e-9, atol=1e-9)
    mix = gmm_log_prob(x, w, mu, cov, mask, method=method)
    ref_mix = torch.logsumexp(ref + w.log(), -1)
    ref_mix[~mask.any(-1)] = 0.0
    torch.testing.assert_close(mix, ref_mix, rtol=1e-9, atol=1e-9)


def test_unmasked_matches_scipy_float32_realistic_scale():
    """Image-space scale (hundreds of pixels, a few pixels of spread): float32 stays ~1e-5 relative."""
    w, mu, cov = _params(2, 3, 2, 32, 1, offset=0.0, scale=4.0)
    mu = mu + 300.0
    x = (mu[0, 1, 0] + torch.randn(4, 5, 32, dtype=torch.float64) * 4.0)
    ref = _scipy_component(x, mu, cov, None)
    out = gmm_component_log_prob(x.float(), mu.float(), cov.float())
    torch.testing.assert_close(out.double(), ref, rtol=2e-5, atol=2e-3)
    out64 = gmm_component_log_prob(x, mu, cov)
    torch.testing.assert_close(out64, ref, rtol=1e-10, atol=1e-9)


def test_paper_rule_hand_computation():
    """missing="paper": residual zeroed on missing dims, full covariance and normalizer."""
    mu = torch.tensor([[[[1.0, 2.0, 3.0]]]], dtype=torch.float64)
    cov = torch.tensor([[[[[2.0, 0.5, 0.0], [0.5, 1.0, 0.3], [0.0, 0.3, 1.5]]]]], dtype=torch.float64)
    x = torch.tensor([[[2.0, 0.0, 5.0]]], dtype=torch.float64)
    mask = torch.tensor([[[True, False, True]]])
    # the residual (1, 0, 2) with the missing one zeroed; det and inverse by hand (cofactors), independent of torch.linalg
    a, b, c, d, e, f = 2.0, 0.5, 0.0, 1.0, 0.3, 1.5
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    inv00 = (d * f - e * e) / det
    inv22 = (a * d - b * b) / det
    inv02 = (b * e - c * d) / det
    maha = inv00 * 1.0 + inv22 * 4.0 + 2 * inv02 * 2.0
    ref = -0.5 * (maha + math.log(det) + 3 * math.log(2 * math.pi))
    for method in ("quadratic", "whitened"):
        out = gmm_component_log_prob(x, mu, cov, mask, missing="paper", method=method)
        assert abs(out.item() - ref) < 1e-12
    marg = gmm_component_log_prob(x, mu, cov, mask)
    ref_m = mvn([1.0, 3.0], [[2.0, 0.0], [0.0, 1.5]]).logpdf([2.0, 5.0])
    assert abs(marg.item() - ref_m) < 1e-12
    assert abs(out.item() - marg.item()) > 0.1  # the two rules differ


def test_all_masked_frame_is_zero():
    w, mu, cov = _params(2, 2, 3, 4, 0)
    x = torch.randn(1, 3, 4, dtype=torch.float64)
    mask = torch.ones(1, 3, 4, dtype=torch.bool)
    mask[0, 1] = False
    x[0, 1] = float("nan")
    for missing in ("marginal", "paper"):
        comp = gmm_component_log_prob(x, mu, cov, mask, missing)
        assert torch.all(comp[0, 1] == 0)
        lp = gmm_log_prob(x, w * 0.9, mu, cov, mask, missing)  # even with unnormalized weights
        assert torch.all(lp[0, 1] == 0)
        assert torch.isfinite(lp).all()


def test_grouping_equals_per_frame():
    """Many frames, few distinct masks: same result as scoring each frame alone."""
    w, mu, cov = _params(2, 3, 2, 6, 3)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 10, 6, generator=g, dtype=torch.float64)
    pool = torch.rand(4, 6, generator=g) < 0.6
    mask = pool[torch.randint(0, 4, (3, 10), generator=g)]
    for missing in ("marginal", "paper"):
        out = gmm_component_log_prob(x, mu, cov, mask, missing)
        for b in range(3):
            for t in range(10):
                one = gmm_component_log_prob(x[b:b + 1, t:t + 1], mu, cov, mask[b:b + 1, t:t + 1], missing)
                torch.testing.assert_close(out[b, t], one[0, 0], rtol=1e-12, atol=1e-12)


def test_group_masks():
    m = torch.tensor([[1, 0, 1], [0, 0, 0], [1, 0, 1], [1, 1, 1]], dtype=torch.bool)
    unique, order, counts = group_masks(m)
    assert unique.shape[0] == 3 and counts.sum() == 4
    start = 0
    for g, n in enumerate(counts.tolist()):
        rows = order[start:start + n]
        start += n
        assert torch.all(m[rows] == unique[g])
    big = torch.rand(50, 70) < 0.5  # > 62 dims: the unique(dim=0) path
    big[10] = big[3]
    unique, order, counts = group_masks(big)
    assert unique.shape[0] == 49


def test_gradients_finite():
    w, mu, cov = _params(1, 2, 2, 3, 4)
    mu = mu.clone().requires_grad_(True)
    cov = cov.clone().requires_grad_(True)
    x = torch.randn(2, 3, 3, dtype=torch.float64, requires_grad=True)
    mask = torch.tensor([True, False, True]).expand(2, 3, 3).clone()
    mask[0, 0] = False
    for missing in ("marginal", "paper"):
        lp = gmm_log_prob(x, w, mu, cov, mask, missing)
        g = torch.autograd.grad(lp.sum(), (x, mu, cov))
        for t in g:
            assert torch.isfinite(t).all()
        assert torch.all(g[0][~mask] == 0)
    # and they are right: gradcheck on the unmasked quadratic path
    torch.autograd.gradcheck(lambda x_, m_: gmm_log_prob(x_, w, m_, cov.detach()),
                             (x.detach().clone().requires_grad_(True), mu.detach().clone().requires_grad_(True)))


def test_cholesky_safe_jitter_and_error():
    v = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    singular = torch.outer(v, v)[None]  # rank 1
    with pytest.raises(torch.linalg.LinAlgError):
        torch.linalg.cholesky(singular)
    L = cholesky_safe(singular)
    torch.testing.assert_close(L @ L.transpose(-1, -2), singular, atol=1e-6, rtol=0)
    good = torch.eye(3, dtype=torch.float64)[None] * 2
    torch.testing.assert_close(cholesky_safe(good), torch.linalg.cholesky(good))
    neg = -torch.eye(3, dtype=torch.float64)[None]
    with pytest.raises(ValueError, match="positive definite"):
        cholesky_safe(neg)
    with pytest.raises(ValueError, match="covars"):
        cholesky_safe(torch.full((3, 3), float("nan"), dtype=torch.float64))


def test_condition_gaussian_matches_dense_formula():
    g = torch.Generator().manual_seed(0)
    A_, Bd = 3, 4
    Q = torch.randn(A_ + Bd, A_ + Bd, generator=g, dtype=torch.float64)
    S = Q @ Q.T + torch.eye(A_ + Bd, dtype=torch.float64)
    mean = torch.randn(A_ + Bd, generator=g, dtype=torch.float64)
    xb = torch.randn(Bd, generator=g, dtype=torch.float64)
    mask = torch.tensor([True, False, True, True])
    cm, cc = condition_gaussian(mean[:A_], mean[A_:], S[:A_, A_:], S[A_:, A_:], xb, mask,
                                cov_aa=S[:A_, :A_])
    o = torch.arange(Bd)[mask] + A_
    Sao, Soo = S[:A_][:, o], S[o][:, o]
    ref_m = mean[:A_] + Sao @ torch.from_numpy(np.linalg.solve(Soo.numpy(), (xb[mask] - mean[o]).numpy()))
    ref_c = S[:A_, :A_] - Sao @ torch.from_numpy(np.linalg.solve(Soo.numpy(), Sao.T.numpy()))
    torch.testing.assert_close(cm, ref_m)
    torch.testing.assert_close(cc, ref_c)
    # batched, unmasked, and without cov_aa (the reduction term)
    cm2, red = condition_gaussian(mean[:A_].expand(2, A_), mean[A_:], S[:A_, A_:], S[A_:, A_:],
                                  xb.expand(2, Bd))
    full_red = S[:A_, A_:] @ torch.linalg.solve(S[A_:, A_:], S[A_:, :A_])
    torch.testing.assert_close(red[1], full_red)
    # all masked: the prior
    cm3, red3 = condition_gaussian(mean[:A_], mean[A_:], S[:A_, A_:], S[A_:, A_:], xb * float("nan"),
                                   torch.zeros(Bd, dtype=torch.bool))
    torch.testing.assert_close(cm3, mean[:A_])
    assert torch.all(red3 == 0)


# ----------------------------------------------------------------------------- bad input
def _ok():
    w, mu, cov = _params(1, 2, 2, 3, 0)
    return torch.randn(2, 4, 3, dtype=torch.float64), w, mu, cov


def test_bad_wrong_D():
    x, w, mu, cov = _ok()
    with pytest.raises(ValueError, match="means"):
        gmm_log_prob(x[..., :2], w, mu, cov)


def test_bad_covars_shape():
    x, w, mu, cov = _ok()
    with pytest.raises(ValueError, match="covars"):
        gmm_component_log_prob(x, mu, cov[..., :2])


def test_bad_weights_shape():
    x, w, mu, cov = _ok()
    with pytest.raises(ValueError, match="weights"):
        gmm_log_prob(x, w[:, :1], mu, cov)


def test_bad_nan_observed():
    x, w, mu, cov = _ok()
    x[0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="x contains NaN"):
        gmm_log_prob(x, w, mu, cov)
    mask = torch.ones_like(x, dtype=torch.bool)
    with pytest.raises(ValueError, match="x contains NaN"):
        gmm_log_prob(x, w, mu, cov, mask)
    mask[0, 1, 2] = False
    assert torch.isfinite(gmm_log_prob(x, w, mu, cov, mask)).all()


def test_bad_mask_dtype():
    x, w, mu, cov = _ok()
    with pytest.raises(ValueError, match="mask"):
        gmm_log_prob(x, w, mu, cov, torch.ones_like(x))


def test_bad_mask_shape():
    x, w, mu, cov = _ok()
    with pytest.raises(ValueError, match="mask"):
        gmm_log_prob(x, w, mu, cov, torch.ones(2, 4, 2, dtype=torch.bool))


def test_bad_missing_rule():
    x, w, mu, cov = _ok()
    with pytest.raises(ValueError, match="missing"):
        gmm_log_prob(x, w, mu, cov, missing="zero")


def test_bad_x_ndim():
    x, w, mu, cov = _ok()
    with pytest.raises(ValueError, match="x"):
        gmm_component_log_prob(x[0], mu, cov)


def test_bad_dtype_mismatch():
    x, w, mu, cov = _ok()
    with pytest.raises(TypeError, match="means"):
        gmm_component_log_prob(x.float(), mu, cov)


def test_zero_weight_component():
    """A component with weight 0 drops out exactly (its -inf log weight rides in the matmul)."""
    w, mu, cov = _params(1, 2, 3, 4, 8)
    w = w.clone()
    w[0, 0] = torch.tensor([0.0, 0.25, 0.75], dtype=torch.float64)
    x = torch.randn(2, 3, 4, dtype=torch.float64)
    ref = torch.logsumexp(_scipy_component(x, mu, cov, None) + w.log(), -1)
    for dt in (torch.float64, torch.float32):
        out = gmm_log_prob(x.to(dt), w.to(dt), mu.to(dt), cov.to(dt))
        assert torch.isfinite(out).all()
        torch.testing.assert_close(out.double(), ref, rtol=1e-5 if dt == torch.float32 else 1e-10,
                                   atol=1e-4 if dt == torch.float32 else 1e-10)


def test_state_with_every_weight_zero_is_impossible_not_an_overflow():
    """A state whose weights are all 0 has log-density -inf on every frame (not NaN, not an
    error); the other states keep their scipy values."""
    w, mu, cov = _params(2, 2, 3, 4, 9)
    w = w.clone()
    w[1, 0] = 0.0
    x = torch.randn(2, 3, 4, dtype=torch.float64)
    ref = torch.logsumexp(_scipy_component(x, mu, cov, None) + w.log(), -1)
    for dt in (torch.float64, torch.float32):
        out = gmm_log_prob(x.to(dt), w.to(dt), mu.to(dt), cov.to(dt)).double()
        assert torch.all(out[:, :, 1, 0] == -math.inf)
        live = torch.ones(2, 2, dtype=torch.bool)
        live[1, 0] = False
        torch.testing.assert_close(out[:, :, live], ref[:, :, live],
                                   rtol=1e-5 if dt == torch.float32 else 1e-10,
                                   atol=1e-4 if dt == torch.float32 else 1e-10)


@settings(max_examples=15, deadline=None)
@given(D=st.integers(1, 6), M=st.integers(1, 2), seed=st.integers(0, 10_000), p_obs=st.floats(0.0, 1.0),
       method=st.sampled_from(["quadratic", "whitened"]))
def test_paper_rule_matches_numpy(D, M, seed, p_obs, method):
    """missing="paper" against numpy: r = mask * (x - mu), full covariance, full normalizer."""
    w, mu, cov = _params(2, 2, M, D, seed, offset=1.0)
    g = torch.Generator().manual_seed(seed + 3)
    x = torch.randn(2, 3, D, generator=g, dtype=torch.float64) + 1.0
    mask = torch.rand(2, 3, D, generator=g) < p_obs
    out = gmm_component_log_prob(x, mu, cov, mask, "paper", method=method)
    ref = np.zeros(tuple(out.shape))
    for b in range(2):
        for t in range(3):
            m = mask[b, t].numpy()
            if not m.any():
                continue
            for idx in np.ndindex(2, 2, M):
                S = cov[idx].numpy()
                r = m * (x[b, t].numpy() - mu[idx].numpy())
                ref[(b, t) + idx] = -0.5 * (r @ np.linalg.solve(S, r) + np.linalg.slogdet(S)[1]
                                            + D * np.log(2 * np.pi))
    torch.testing.assert_close(out, torch.from_numpy(ref), rtol=1e-9, atol=1e-9)


# ----------------------------------------------------------------------------- stacked kernel
def test_stacked_component_log_prob_matches_scipy():
    """Each group of frames under its own components; the features are those of X - centre."""
    w, mu, cov = _params(2, 3, 2, 4, 11)
    X = torch.randn(2, 7, 4, dtype=torch.float64) + 0.5
    lp, phi, centre = stacked_component_log_prob(X, mu.reshape(2, 6, 4), cov.reshape(2, 6, 4, 4))
    for k in range(2):
        for c in range(6):
            n, m = divmod(c, 2)
            ref = mvn(mu[k, n, m].numpy(), cov[k, n, m].numpy()).logpdf(X[k].numpy())
            np.testing.assert_allclose(lp[k, :, c].numpy(), ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(centre, mu.reshape(2, 6, 4).mean(1))
    xc = X - centre[:, None]
    assert phi.shape == (2, 7, 10 + 4 + 1)
    torch.testing.assert_close(phi[..., 10:14], xc)
    torch.testing.assert_close(phi[..., :4], xc[..., :1] * xc)  # first row of the upper triangle
    assert torch.all(phi[..., -1] == 1)


def test_stacked_component_log_prob_bad_input():
    w, mu, cov = _params(2, 1, 2, 3, 0)
    X = torch.randn(2, 5, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="means"):
        stacked_component_log_prob(X, mu.reshape(2, 2, 3)[:1], cov.reshape(2, 2, 3, 3)[:1])
    with pytest.raises(ValueError, match="covars"):
        stacked_component_log_prob(X, mu.reshape(2, 2, 3), cov.reshape(2, 2, 3, 3)[..., :2])
    with pytest.raises(ValueError, match="X"):
        stacked_component_log_prob(X[0], mu.reshape(2, 2, 3), cov.reshape(2, 2, 3, 3))


def test_wrap_angle():
    a = torch.tensor([-math.pi, math.pi, 3 * math.pi + 0.1, -0.2, 7.0], dtype=torch.float64)
    w = wrap_angle(a)
    assert bool(((w >= -math.pi) & (w < math.pi)).all())
    torch.testing.assert_close(torch.cos(w), torch.cos(a))
    torch.testing.assert_close(torch.sin(w), torch.sin(a))
    torch.testing.assert_close(w[3], a[3])


# ----------------------------------------------------------------------------- bad input kinds

@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.int64, torch.complex128])
def test_cholesky_safe_refuses_other_dtypes(dtype):
    with pytest.raises(TypeError, match="covars must be"):
        cholesky_safe(torch.eye(3, dtype=torch.float64).to(dtype))


@pytest.mark.parametrize("name", ["mean_a", "mean_b", "cov_ab", "cov_bb"])
@pytest.mark.parametrize("bad", ["nan", "inf", "float16", "complex"])
def test_condition_gaussian_names_the_bad_argument(name, bad):
    args = {"mean_a": torch.zeros(2, dtype=torch.float64), "mean_b": torch.zeros(3, dtype=torch.float64),
            "cov_ab": torch.zeros(2, 3, dtype=torch.float64), "cov_bb": torch.eye(3, dtype=torch.float64),
            "x_b": torch.ones(3, dtype=torch.float64)}
    t = args[name].clone()
    if bad in ("nan", "inf"):
        t.view(-1)[0] = float(bad)
        error = ValueError
    else:
        t = t.to(torch.float16 if bad == "float16" else torch.complex128)
        error = TypeError
    args[name] = t
    with pytest.raises(error, match=name):
        condition_gaussian(**args)


@pytest.mark.parametrize("value,error", [(-1.0, ValueError), (True, TypeError), (math.nan, ValueError),
                                         (math.inf, ValueError), ("0.1", TypeError)])
def test_a_bad_variance_floor_is_refused_by_name(value, error):
    """A negative floor could make a positive definite matrix indefinite."""
    x = torch.zeros(1, 2, 2, dtype=torch.float64)
    mu = torch.zeros(1, 1, 1, 2, dtype=torch.float64)
    cov = torch.eye(2, dtype=torch.float64).expand(1, 1, 1, 2, 2)
    w = torch.ones(1, 1, 1, dtype=torch.float64)
    calls = [lambda: cholesky_safe(torch.eye(2, dtype=torch.float64), value),
             lambda: gmm_component_log_prob(x, mu, cov, floor=value),
             lambda: gmm_log_prob(x, w, mu, cov, floor=value),
             lambda: condition_gaussian(mu[0, 0, 0], mu[0, 0, 0], cov[0, 0, 0], cov[0, 0, 0],
                                        x[0, 0], floor=value)]
    for call in calls:
        with pytest.raises(error, match="floor"):
            call()


@pytest.mark.parametrize("value,error", [(0, ValueError), (-1, ValueError), (1.5, TypeError),
                                         (True, TypeError)])
def test_bad_integer_options_are_refused_by_name(value, error):
    x = torch.zeros(1, 2, 2, dtype=torch.float64)
    mu = torch.zeros(1, 1, 1, 2, dtype=torch.float64)
    cov = torch.eye(2, dtype=torch.float64).expand(1, 1, 1, 2, 2)
    w = torch.ones(1, 1, 1, dtype=torch.float64)
    with pytest.raises(error, match="chunk_rows"):
        gmm_component_log_prob(x, mu, cov, chunk_rows=value)
    with pytest.raises(error, match="chunk_rows"):
        gmm_log_prob(x, w, mu, cov, chunk_rows=value)
    with pytest.raises(error, match="chunk_frames"):
        GaussianScorer(mu[0, 0], cov[0, 0]).component_log_prob(x, chunk_frames=value)
    if value != 0:                       # 0 jitter attempts and 0 cached entries are valid
        with pytest.raises(error, match="max_tries"):
            cholesky_safe(torch.eye(2, dtype=torch.float64), max_tries=value)
        with pytest.raises(error, match="mask_cache_numel"):
            GaussianScorer(mu[0, 0], cov[0, 0], mask_cache_numel=value)
