"""gaussian_scorer.py (the module holding fixed Gaussians' factors) against NumPy on the observed
sub-vectors (explicit sub-block solves) and against gaussian.gmm_component_log_prob."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from torchmimesis.gaussian import cholesky_safe, gmm_component_log_prob, wrap_angle
from torchmimesis.gaussian_scorer import GaussianScorer
from torchmimesis.scorer_factors import quadratic_pairs, wrap_shifts

from test_gaussian import _params  # the random mixtures both files score


def _np_marginal(r, S, m):
    """log N(r_o; 0, S_oo) for the observed set m (0 when nothing is observed)."""
    o = np.flatnonzero(m)
    if o.size == 0:
        return 0.0
    Soo = S[np.ix_(o, o)]
    return -0.5 * (r[o] @ np.linalg.solve(Soo, r[o]) + np.linalg.slogdet(Soo)[1]
                   + o.size * math.log(2 * math.pi))


def _np_paper(r, S, m):
    if not m.any():
        return 0.0
    rz = np.where(m, r, 0.0)
    D = r.size
    return -0.5 * (rz @ np.linalg.solve(S, rz) + np.linalg.slogdet(S)[1] + D * math.log(2 * math.pi))


def _np_scorer_reference(x, mu, S, mask, missing, circ=None):
    B, T, D = x.shape
    lead = mu.shape[:-1]
    out = np.zeros((B, T) + lead)
    for b in range(B):
        for t in range(T):
            for idx in np.ndindex(*lead):
                r = x[b, t] - mu[idx]
                if circ is not None:
                    r = np.where(circ, np.remainder(r + np.pi, 2 * np.pi) - np.pi, r)
                f = _np_marginal if missing == "marginal" else _np_paper
                out[(b, t) + idx] = f(r, S[idx], mask[b, t])
    return out


@pytest.mark.parametrize("missing", ["marginal", "paper"])
def test_scorer_equals_numpy_and_gmm_component_log_prob(missing):
    w, mu, cov = _params(2, 3, 2, 6, 5, offset=1.0)
    g = torch.Generator().manual_seed(2)
    x = torch.randn(3, 6, 6, generator=g, dtype=torch.float64) + 1.0
    mask = torch.rand(3, 6, 6, generator=g) > 0.35
    mask[0, 0] = False
    mask[0, 1] = True
    x = torch.where(mask, x, torch.full_like(x, float("nan")))  # masked values are never read
    scorer = GaussianScorer(mu, cov)
    got = scorer.component_log_prob(x, mask, missing=missing)
    assert got.shape == (3, 6, 2, 3, 2)
    ref = _np_scorer_reference(x.numpy(), mu.numpy(), cov.numpy(), mask.numpy(), missing)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(got, gmm_component_log_prob(x, mu, cov, mask, missing),
                               rtol=1e-9, atol=1e-9)
    if missing == "marginal":  # forward is the marginal rule, tensors in and out
        torch.testing.assert_close(scorer(x, mask), got, rtol=0, atol=0)
    assert torch.all(got[0, 0] == 0)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.05, 2.0), st.sampled_from(["marginal", "paper"]),
       st.sampled_from([torch.float64, torch.float32]))
def test_scorer_circular_dims_equal_wrapped_numpy(seed, spread, missing, dtype):
    """Longitudes (every other dim) near the atan2 cut, means off their branch: the reference
    wraps each residual explicitly; float32 stays close to the float64 reference."""
    g = torch.Generator().manual_seed(seed)
    K, N, M, D = 2, 2, 2, 6
    circ = torch.zeros(D, dtype=torch.bool)
    circ[0::2] = True
    A = torch.randn(K, N, M, D, D, generator=g, dtype=torch.float64) * 0.3
    S = A @ A.transpose(-1, -2) + 0.05 * torch.eye(D, dtype=torch.float64)
    mu = torch.randn(K, N, M, D, generator=g, dtype=torch.float64)
    mu[..., 0::2] = math.pi + spread * torch.randn(K, N, M, 3, generator=g, dtype=torch.float64)
    mu[0, 0, 0, 0] += 2 * math.pi
    x = torch.randn(2, 7, D, generator=g, dtype=torch.float64)
    x[..., 0::2] = wrap_angle(2 * math.pi + spread * torch.randn(2, 7, 3, generator=g, dtype=torch.float64))
    x[1, :, 0::2] = 0.1 * torch.randn(7, 3, generator=g, dtype=torch.float64)
    mask = torch.rand(2, 7, D, generator=g) > 0.3
    mask[0, 0] = False
    got = GaussianScorer(mu.to(dtype), S.to(dtype), circular=circ).component_log_prob(
        x.to(dtype), mask, missing=missing)
    assert got.dtype == dtype
    ref = _np_scorer_reference(x.numpy(), mu.numpy(), S.numpy(), mask.numpy(), missing, circ.numpy())
    tol = 1e-7 if dtype == torch.float64 else 2e-3
    np.testing.assert_allclose(got.double().numpy(), ref, rtol=tol, atol=tol)


def test_scorer_float32_on_pixel_scale_data():
    """Pixel coordinates ~300 with 0.5-2 px spreads: float32 must not cancel."""
    g = torch.Generator().manual_seed(1)
    K, N, M, D = 2, 3, 2, 32
    A = torch.randn(K, N, M, D, D, generator=g, dtype=torch.float64)
    S = 0.05 * A @ A.transpose(-1, -2) + 0.25 * torch.eye(D, dtype=torch.float64)
    mu = 320.0 + 100.0 * torch.randn(K, N, M, D, generator=g, dtype=torch.float64)
    x = mu[0, 1, 0] + torch.randn(2, 9, D, generator=g, dtype=torch.float64)
    mask = torch.rand(2, 9, D, generator=g) > 0.3
    ref = torch.from_numpy(_np_scorer_reference(x.numpy(), mu.numpy(), S.numpy(), mask.numpy(),
                                                "marginal"))
    got = GaussianScorer(mu.float(), S.float()).component_log_prob(x.float(), mask)
    near = ref > -1e4
    assert near.any()
    assert float((got.double() - ref)[near].abs().max()) < 0.05


def test_scorer_mask_cache_reused_bounded_and_cleared_on_to():
    w, mu, cov = _params(1, 2, 2, 5, 3)
    x = torch.randn(2, 8, 5, dtype=torch.float64)
    mask = torch.ones(2, 8, 5, dtype=torch.bool)
    mask[:, ::2, 1] = False
    mask[1, 1:3, 3:] = False
    n_masks = len(torch.unique(mask.reshape(-1, 5), dim=0))
    scorer = GaussianScorer(mu, cov)
    first = scorer(x, mask)
    assert len(scorer._mask_cache) == n_masks
    cached = {k: v[1] for k, v in scorer._mask_cache.items()}
    again = scorer(x, mask)
    assert len(scorer._mask_cache) == n_masks
    assert all(scorer._mask_cache[k][1] is v for k, v in cached.items())  # reused, not rebuilt
    torch.testing.assert_close(again, first, rtol=0, atol=0)
    scorer.component_log_prob(x, mask, missing="paper")  # another rule, other entries
    assert len(scorer._mask_cache) == 2 * n_masks
    # moved or cast: the cache is cleared and the buffers follow
    scorer.to(torch.float32)
    assert len(scorer._mask_cache) == 0 and scorer.P.dtype == torch.float32
    out32 = scorer(x.float(), mask)
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), first, rtol=1e-4, atol=1e-3)
    assert all(v[1] is None or v[1].dtype == torch.float32 for v in scorer._mask_cache.values())
    scorer.double()
    assert len(scorer._mask_cache) == 0
    assert {n for n, _ in scorer.named_buffers()} == {"mu", "P", "logdet"}  # None buffers skipped
    # a bound on the cached entries keeps at least the newest mask
    small = GaussianScorer(mu, cov, mask_cache_numel=0)
    torch.testing.assert_close(small(x, mask), first, rtol=1e-12, atol=1e-12)
    assert len(small._mask_cache) == 1
    scorer.clear_cache()
    assert len(scorer._mask_cache) == 0


def test_scorer_state_dict_holds_the_factors():
    w, mu, cov = _params(1, 1, 2, 3, 4)
    circ = torch.tensor([True, False, False])
    s = GaussianScorer(mu, cov, circular=circ)
    sd = s.state_dict()
    assert set(sd) == {"mu", "P", "logdet", "circular", "ref"}
    torch.testing.assert_close(sd["P"], torch.linalg.inv(cov.reshape(-1, 3, 3)))


def test_scorer_bad_input():
    w, mu, cov = _params(1, 2, 1, 3, 0)
    with pytest.raises(TypeError, match="means"):
        GaussianScorer(mu.numpy(), cov)
    with pytest.raises(ValueError, match="covars"):
        GaussianScorer(mu, cov[..., :2])
    with pytest.raises(TypeError, match="covars"):
        GaussianScorer(mu, cov.float())
    with pytest.raises(ValueError, match="means"):
        GaussianScorer(mu.clone().fill_(float("nan")), cov)
    with pytest.raises(ValueError, match="covars"):
        GaussianScorer(mu, cov.clone().fill_(float("inf")))
    with pytest.raises(ValueError, match="not positive definite"):
        GaussianScorer(mu, -cov)
    with pytest.raises(TypeError, match="circular"):
        GaussianScorer(mu, cov, circular=torch.zeros(3))
    with pytest.raises(ValueError, match="circular"):
        GaussianScorer(mu, cov, circular=torch.zeros(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask_cache_numel"):
        GaussianScorer(mu, cov, mask_cache_numel=-1)
    s = GaussianScorer(mu, cov)
    x = torch.randn(1, 4, 3, dtype=torch.float64)
    m = torch.ones(1, 4, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="x"):
        s(x[0], m[0])
    with pytest.raises(ValueError, match="D = 2"):
        s(x[..., :2], m[..., :2])
    with pytest.raises(ValueError, match="mask"):
        s(x, m.float())
    with pytest.raises(ValueError, match="mask"):
        s(x, m[:, :2])
    with pytest.raises(ValueError, match="missing"):
        s.component_log_prob(x, m, missing="zero")
    with pytest.raises(ValueError, match="chunk_frames"):
        s.component_log_prob(x, m, chunk_frames=0)
    x_bad = x.clone()
    x_bad[0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        s(x_bad, m)
    m2 = m.clone()
    m2[0, 1, 2] = False
    assert torch.isfinite(s(x_bad, m2)).all()  # masked NaN is never read


def _decoupled_covariances(G: int, D: int, dec, g):
    """``[G, D, D]`` random SPD covariances whose ``dec`` dimensions carry only their own variance
    (zero off the diagonal, as a view's static marker images)."""
    A = torch.randn(G, D, D, generator=g, dtype=torch.float64)
    S = A @ A.mT + 0.5 * torch.eye(D, dtype=torch.float64)
    keep = (~dec[:, None] & ~dec[None, :]) | torch.eye(D, dtype=torch.bool)
    return torch.where(keep, S, torch.zeros_like(S))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_scorer_with_decoupled_dimensions_equals_numpy(dtype):
    """Covariances whose some dimensions carry only their own variance (as a view's static marker
    images do): hiding those leaves them out of the per-mask factorization; the densities must
    still equal the explicit sub-block solves, whichever dimensions are hidden."""
    g = torch.Generator().manual_seed(5)
    G, D = 4, 7
    dec = torch.tensor([False, True, False, False, True, True, False])
    S = _decoupled_covariances(G, D, dec, g)
    mu = torch.randn(G, D, generator=g, dtype=torch.float64)
    x = torch.randn(2, 40, D, generator=g, dtype=torch.float64)
    mask = torch.rand(2, 40, D, generator=g) > 0.4
    mask[0, 0] = ~dec  # only decoupled dims hidden
    mask[0, 1] = dec  # only coupled dims hidden
    mask[0, 2] = False
    scorer = GaussianScorer(mu.to(dtype), S.to(dtype))
    assert scorer._decoupled_dims().tolist() == dec.tolist()
    got = scorer(x.to(dtype), mask)
    ref = _np_scorer_reference(x.numpy(), mu.numpy(), S.numpy(), mask.numpy(), "marginal")
    tol = 1e-9 if dtype == torch.float64 else 1e-3
    np.testing.assert_allclose(got.double().numpy(), ref, rtol=tol, atol=tol)
    # the cached factors of a mask hiding decoupled dims factorize only the coupled hidden ones
    m = torch.ones(D, dtype=torch.bool)
    m[[0, 1, 4]] = False
    entry = scorer._mask_factors(m, "marginal")
    assert entry[0].tolist() == [0] and entry[1].shape == (G, 1, 3) and entry[6].tolist() == [2, 3, 6]


@pytest.mark.parametrize("missing", ["marginal", "paper"])
def test_scorer_of_unsymmetric_or_singular_covariances_equals_numpy_of_the_factored_ones(missing):
    """Covariances that are not exactly symmetric are scored as their symmetric part, and a
    singular one with the jitter of cholesky_safe, whether or not the others are symmetric (only
    exactly symmetric, finite, positive definite batches skip the symmetrizing copy)."""
    w, mu, cov = _params(1, 3, 2, 5, 6, offset=1.0)
    mu, cov = mu.reshape(6, 5), cov.reshape(6, 5, 5)
    g = torch.Generator().manual_seed(4)
    x = torch.randn(2, 8, 5, generator=g, dtype=torch.float64) + 1.0
    mask = torch.rand(2, 8, 5, generator=g) > 0.4
    E = 1e-3 * torch.randn(6, 5, 5, generator=g, dtype=torch.float64)
    for S in (cov + E - E.mT, cov):
        S = S.clone()
        v = torch.randn(5, generator=g, dtype=torch.float64)
        S[2] = torch.outer(v, v)  # rank 1: jittered
        Sf = cholesky_safe(S)
        Sf = Sf @ Sf.mT
        got = GaussianScorer(mu, S).component_log_prob(x, mask, missing=missing)
        ref = _np_scorer_reference(x.numpy(), mu.numpy(), Sf.numpy(), mask.numpy(), missing)
        # the jittered one is conditioned about 1e10: its reference agrees to about 1e-6
        np.testing.assert_allclose(got[..., 2].numpy(), ref[..., 2], rtol=1e-4)
        np.testing.assert_allclose(np.delete(got.numpy(), 2, -1), np.delete(ref, 2, -1), rtol=1e-8, atol=1e-8)
    sym = 0.5 * (cov + E + (cov + E).mT)
    got = GaussianScorer(mu, cov + E).component_log_prob(x, mask, missing=missing)
    ref = _np_scorer_reference(x.numpy(), mu.numpy(), sym.numpy(), mask.numpy(), missing)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_solve_observed_equals_numpy_sub_block_solves(dtype):
    """S_oo^-1 r_o from the per-mask factors, decoupled dimensions among the hidden ones or not,
    equals NumPy's solve on the observed sub-block (zero on the hidden dims and empty masks)."""
    g = torch.Generator().manual_seed(8)
    G, D, F = 5, 7, 30
    dec = torch.tensor([False, True, False, False, True, False, False])
    S = _decoupled_covariances(G, D, dec, g)
    mu = torch.randn(G, D, generator=g, dtype=torch.float64)
    r = torch.randn(F, D, generator=g, dtype=torch.float64)
    mask = torch.rand(F, D, generator=g) > 0.4
    mask[0], mask[1], mask[2] = False, ~dec, dec
    comps = torch.randint(0, G, (F,), generator=g)
    scorer = GaussianScorer(mu.to(dtype), S.to(dtype))
    r_bad = torch.where(mask, r, torch.full_like(r, float("nan")))  # hidden entries are never read
    got = scorer.solve_observed(r_bad.to(dtype), mask, comps).double().numpy()
    for f in range(F):
        o = np.flatnonzero(mask[f].numpy())
        want = np.zeros(D)
        if o.size:
            want[o] = np.linalg.solve(S[comps[f]].numpy()[np.ix_(o, o)], r[f].numpy()[o])
        tol = 1e-10 if dtype == torch.float64 else 2e-3
        np.testing.assert_allclose(got[f], want, rtol=tol, atol=tol)


def test_solve_observed_bad_input():
    s = GaussianScorer(torch.zeros(2, 3, dtype=torch.float64), torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    r, m, c = torch.zeros(4, 3, dtype=torch.float64), torch.ones(4, 3, dtype=torch.bool), torch.zeros(4, dtype=torch.long)
    assert s.solve_observed(r, m, c).shape == (4, 3)
    with pytest.raises(ValueError, match="D = 2"):
        s.solve_observed(r[:, :2], m[:, :2], c)
    with pytest.raises(TypeError, match="mask"):
        s.solve_observed(r, m.double(), c)
    with pytest.raises(TypeError, match="comps"):
        s.solve_observed(r, m, c.double())
    with pytest.raises(ValueError, match="comps"):
        s.solve_observed(r, m, c + 2)
    with pytest.raises(ValueError, match="NaN"):
        s.solve_observed(torch.full_like(r, float("nan")), m, c)
    with pytest.raises(TypeError, match="r"):
        s.solve_observed(r.numpy(), m, c)


def test_scorer_of_diagonal_and_run_decoupled_covariances_equals_numpy():
    """Covariances whose decoupled dimensions are all of them (diagonal) or leave one run of
    coupled ones (as a view's moving markers) are factorized block by block: the densities equal
    NumPy's sub-block solves, and the precision's decoupled rows are exact zeros off the diagonal
    (the scorer moved to another dtype finds the same dimensions in its precision)."""
    g = torch.Generator().manual_seed(9)
    G, D = 4, 6
    A = torch.randn(G, D, D, generator=g, dtype=torch.float64)
    full = A @ A.mT + 0.5 * torch.eye(D, dtype=torch.float64)
    x = torch.randn(2, 12, D, generator=g, dtype=torch.float64)
    mask = torch.rand(2, 12, D, generator=g) > 0.4
    mu = torch.randn(G, D, generator=g, dtype=torch.float64)
    for dec in (torch.ones(D, dtype=torch.bool), torch.tensor([True, True, False, False, False, False])):
        keep = (~dec[:, None] & ~dec[None, :]) | torch.eye(D, dtype=torch.bool)
        S = torch.where(keep, full, torch.zeros_like(full))
        scorer = GaussianScorer(mu, S)
        for missing in ("marginal", "paper"):
            ref = _np_scorer_reference(x.numpy(), mu.numpy(), S.numpy(), mask.numpy(), missing)
            np.testing.assert_allclose(scorer.component_log_prob(x, mask, missing=missing).numpy(), ref,
                                       rtol=1e-10, atol=1e-10)
        assert scorer._decoupled_dims().tolist() == dec.tolist()
        assert scorer.float()._decoupled_dims().tolist() == dec.tolist()


def test_scorer_loaded_state_dict_scores_with_the_loaded_factors():
    """A scorer that has scored (its per-mask factors, P mu and decoupled dimensions cached) and
    then loads another scorer's state dict scores as that one (its NumPy reference)."""
    _, mu_a, cov_a = _params(1, 2, 2, 4, 1)
    _, mu_b, cov_b = _params(1, 2, 2, 4, 2)
    cov_a = cov_a.clone()
    cov_a[..., 0, 1:] = 0.0
    cov_a[..., 1:, 0] = 0.0  # dim 0 decoupled in a only
    g = torch.Generator().manual_seed(3)
    x = torch.randn(1, 10, 4, generator=g, dtype=torch.float64)
    mask = torch.rand(1, 10, 4, generator=g) > 0.3
    a, b = GaussianScorer(mu_a, cov_a), GaussianScorer(mu_b, cov_b)
    a(x, mask)
    a.load_state_dict(b.state_dict())
    ref = _np_scorer_reference(x.numpy(), mu_b.numpy(), cov_b.numpy(), mask.numpy(), "marginal")
    np.testing.assert_allclose(a(x, mask).numpy(), ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("block", [False, True])
def test_quadratic_pairs_equal_the_dense_form(block):
    """The packed form (pairs i <= j, off-diagonal weights doubled) is x^T P x of the dense P, with
    the pairs read from the decoupled dims (a block diagonal P) or from P's nonzeros."""
    g = torch.Generator().manual_seed(3)
    G, D = 5, 7
    A = torch.randn(G, D, D, generator=g, dtype=torch.float64)
    P = A @ A.mT + torch.eye(D, dtype=torch.float64)
    dec = torch.tensor([False, True, False, False, True, False, False]) if block else torch.zeros(D, dtype=torch.bool)
    keep = (~dec[:, None] & ~dec[None, :]) | torch.eye(D, dtype=torch.bool)
    P = torch.where(keep, P, torch.zeros_like(P))
    x = 10.0 * torch.randn(9, D, generator=g, dtype=torch.float64)
    dense = torch.einsum("fd,gde,fe->fg", x, P, x)
    for d in (dec if block else None, None):
        pairs, w = quadratic_pairs(P, d)
        assert pairs.numel() == (D - int(dec.sum())) * (D - int(dec.sum()) + 1) // 2 + int(dec.sum())
        feats = (x.unsqueeze(-1) * x.unsqueeze(-2)).reshape(9, D * D)[:, pairs]
        torch.testing.assert_close(feats @ w.T, dense, rtol=1e-12, atol=1e-9)


def test_wrap_shifts_take_far_longitude_residuals_into_the_cut():
    """r + d equals wrap_angle(r) on the longitudes returned, d is 0 where hidden, and the
    longitudes left out hold no residual at least pi from a mean."""
    g = torch.Generator().manual_seed(8)
    G, D, f = 6, 6, 11
    circ = torch.tensor([True, False, True, False, True, False])
    mu = wrap_angle(3.0 * torch.randn(G, D, generator=g, dtype=torch.float64))
    mu[:, 4] = 0.1 * torch.randn(G, generator=g, dtype=torch.float64)
    xm = wrap_angle(3.0 * torch.randn(f, D, generator=g, dtype=torch.float64))
    xm[:, 4] = 0.1 * torch.randn(f, generator=g, dtype=torch.float64)  # near every mean
    ms = torch.rand(f, D, generator=g) > 0.3
    xm = torch.where(ms, xm, torch.zeros((), dtype=xm.dtype))
    d, wd = wrap_shifts(xm, ms, mu, circ)
    assert wd.tolist() == [0, 2]
    r = xm[:, wd].unsqueeze(1) - mu[:, wd]
    obs = ms[:, wd].unsqueeze(1).expand_as(r)
    torch.testing.assert_close((r + d)[obs], wrap_angle(r)[obs], rtol=0, atol=1e-12)
    assert torch.all(d[~obs] == 0) and torch.all(d.abs()[obs] <= 2 * math.pi + 1e-12)
    assert ((xm[:, 4, None] - mu[:, 4]).abs() < math.pi).all()
    assert wrap_shifts(xm[:, [4]], ms[:, [4]], mu[:, [4]], circ[[4]]) == (None, None)
