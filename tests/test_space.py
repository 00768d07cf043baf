"""The proto-symbol space: distances between HMMs, the MDS map, locating observations, synthesis.

References are independent of the code under test: the closed-form Gaussian KL and Bhattacharyya
distances in NumPy, numerical integration (scipy) for the mixture bound, a NumPy classical MDS,
scipy.optimize for the out-of-sample placement, scipy.linalg's logm/expm for the log-Euclidean
covariances.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy import integrate, linalg, optimize

from torchmimesis.hmm import GaussianMixtureHMM
from torchmimesis.space import SymbolSpace, stack_symbols
from torchmimesis.space_math import (blend_symbols, classical_mds, locate_points, mixture_bhattacharyya,
                                     mds_stress)
from torchmimesis.symbols import ProtoSymbols

F64 = torch.float64


# ----------------------------------------------------------------------------- models

def random_symbols(K=4, N=4, M=2, D=3, seed=0, spread=1.5, names=None):
    """K left-to-right HMMs whose state means walk away from each other."""
    g = torch.Generator().manual_seed(seed)
    base = spread * torch.randn(K, 1, 1, D, generator=g, dtype=F64)
    step = torch.randn(K, 1, 1, D, generator=g, dtype=F64)
    t = torch.linspace(0, 1, N, dtype=F64)[None, :, None, None]
    means = base + step * t + 0.3 * torch.randn(K, N, M, D, generator=g, dtype=F64)
    Q = torch.randn(K, N, M, D, D, generator=g, dtype=F64)
    covars = 0.2 * (Q @ Q.transpose(-1, -2) / D + 0.5 * torch.eye(D, dtype=F64))
    stay = 0.6 + 0.3 * torch.rand(K, N, generator=g, dtype=F64)
    A = torch.zeros(K, N, N, dtype=F64)
    i = torch.arange(N)
    A[:, i, i] = stay
    A[:, i[:-1], i[1:]] = 1 - stay[:, :-1]
    A[:, -1, -1] = 1.0
    pi = torch.zeros(K, N, dtype=F64)
    pi[:, 0] = 1.0
    w = torch.rand(K, N, M, generator=g, dtype=F64) + 0.5
    w = w / w.sum(-1, keepdim=True)
    names = names or [f"s{k}" for k in range(K)]
    return ProtoSymbols(pi, A, w, means, covars, names, meta={"topology": "left-to-right", "max_jump": 1})


def gaussian_symbols(mus, covs, names=None):
    """Single-state, single-component HMMs (i.i.d. Gaussian frames)."""
    mus = torch.as_tensor(np.asarray(mus), dtype=F64)
    covs = torch.as_tensor(np.asarray(covs), dtype=F64)
    K, D = mus.shape
    return ProtoSymbols(torch.ones(K, 1, dtype=F64), torch.ones(K, 1, 1, dtype=F64), torch.ones(K, 1, 1, dtype=F64),
                        mus[:, None, None], covs[:, None, None], names or [f"g{k}" for k in range(K)])


def np_kl(m1, S1, m2, S2):
    D = len(m1)
    S2i = np.linalg.inv(S2)
    d = m2 - m1
    return 0.5 * (np.trace(S2i @ S1) + d @ S2i @ d - D + np.log(np.linalg.det(S2) / np.linalg.det(S1)))


def np_bhattacharyya(m1, S1, m2, S2):
    S = 0.5 * (S1 + S2)
    d = m1 - m2
    return d @ np.linalg.solve(S, d) / 8 + 0.5 * np.log(np.linalg.det(S) / np.sqrt(np.linalg.det(S1) * np.linalg.det(S2)))


@pytest.fixture(scope="module")
def syms():
    return random_symbols()


@pytest.fixture(scope="module")
def space(syms):
    return SymbolSpace.fit(syms, n_samples=24, n_frames=30)


# ----------------------------------------------------------------------------- distances

def test_kl_converges_to_gaussian_closed_form():
    rng = np.random.default_rng(0)
    mus = rng.normal(size=(3, 2))
    covs = []
    for _ in range(3):
        q = rng.normal(size=(2, 2))
        covs.append(q @ q.T + 0.5 * np.eye(2))
    sp = SymbolSpace.fit(gaussian_symbols(mus, covs), n_samples=200, n_frames=50, seed=3)
    D, se = sp.distances.numpy(), sp.standard_errors.numpy()
    for a in range(3):
        for b in range(3):
            if a == b:
                continue
            ref = 0.5 * (np_kl(mus[a], covs[a], mus[b], covs[b]) + np_kl(mus[b], covs[b], mus[a], covs[a]))
            assert abs(D[a, b] - ref) < 4 * se[a, b] + 1e-12, (a, b, D[a, b], ref, se[a, b])
            assert se[a, b] < 0.05 * ref + 0.01


def test_kl_properties_and_order_invariance(syms, space):
    D = space.distances
    assert torch.all(D.diagonal() == 0)
    assert torch.equal(D, D.T)
    assert bool((D >= 0).all())
    assert torch.equal(SymbolSpace.fit(syms, n_samples=24, n_frames=30).distances, D)  # seeded
    perm = [2, 0, 3, 1]
    p = ProtoSymbols(syms.startprob[perm], syms.transmat[perm], syms.weights[perm], syms.means[perm],
                     syms.covars[perm], [syms.names[i] for i in perm])
    Dp = SymbolSpace.fit(p, n_samples=24, n_frames=30).distances
    torch.testing.assert_close(Dp, D[perm][:, perm], atol=1e-9, rtol=1e-9)
    assert not torch.equal(SymbolSpace.fit(syms, n_samples=24, n_frames=30, seed=1).distances, D)


def test_bhattacharyya_single_components_closed_form():
    """M = 1: the state distances are the Gaussian closed form; weights are the mean expected occupancy."""
    s = random_symbols(K=3, N=3, M=1, D=2, seed=4)
    sp = SymbolSpace.fit(s, distance="bhattacharyya", n_frames=25)
    pi, A = s.startprob.numpy(), s.transmat.numpy()
    occ = []
    for k in range(3):
        p, acc = pi[k], np.zeros(3)
        for _ in range(25):
            acc += p
            p = p @ A[k]
        occ.append(acc / 25)
    mu, cov = s.means.numpy()[:, :, 0], s.covars.numpy()[:, :, 0]
    for a in range(3):
        for b in range(3):
            ref = sum(0.5 * (occ[a][i] + occ[b][i]) * np_bhattacharyya(mu[a, i], cov[a, i], mu[b, i], cov[b, i])
                      for i in range(3))
            assert abs(float(sp.distances[a, b]) - ref) < 1e-9 * max(1.0, ref)
    D = sp.distances
    assert torch.equal(D, D.T) and bool((D >= 0).all()) and torch.all(D.diagonal() == 0)


def test_mixture_bhattacharyya_bounds_the_integral():
    """1-D mixtures: the bound on the coefficient is below the integral of sqrt(f g) (numerical quadrature),
    tight for a mixture against itself."""
    rng = np.random.default_rng(1)
    for _ in range(4):
        w1, w2 = rng.dirichlet([1, 1, 1]), rng.dirichlet([1, 1])
        m1, m2 = rng.normal(size=3) * 2, rng.normal(size=2) * 2
        v1, v2 = rng.uniform(0.2, 1.5, 3), rng.uniform(0.2, 1.5, 2)

        def f(x, w, m, v):
            return float(np.sum(w * np.exp(-0.5 * (x - m) ** 2 / v) / np.sqrt(2 * np.pi * v)))

        bc = integrate.quad(lambda x: np.sqrt(f(x, w1, m1, v1) * f(x, w2, m2, v2)), -30, 30, limit=200)[0]
        t = lambda a: torch.tensor(a, dtype=F64)  # noqa: E731
        d = float(mixture_bhattacharyya(t(w1), t(m1)[:, None], t(v1)[:, None, None], t(w2), t(m2)[:, None],
                                        t(v2)[:, None, None], n_iter=200))
        assert d >= -np.log(bc) - 1e-9
        assert d <= -np.log(bc) + 0.7  # a useful bound, not a vacuous one
        self_d = float(mixture_bhattacharyya(t(w1), t(m1)[:, None], t(v1)[:, None, None], t(w1), t(m1)[:, None],
                                             t(v1)[:, None, None]))
        assert 0.0 <= self_d < 1e-12


def test_component_bhattacharyya_every_pair_closed_form():
    """All M1 x M2 component pairs from one batched factorisation equal the NumPy closed form pair by pair."""
    from torchmimesis.space_math import component_bhattacharyya

    rng = np.random.default_rng(6)
    mu1, mu2 = rng.normal(size=(5, 2, 3)), rng.normal(size=(5, 3, 3))
    q1, q2 = rng.normal(size=(5, 2, 3, 3)), rng.normal(size=(5, 3, 3, 3))
    c1 = q1 @ np.swapaxes(q1, -1, -2) + 0.3 * np.eye(3)
    c2 = q2 @ np.swapaxes(q2, -1, -2) + 0.3 * np.eye(3)
    t = lambda a: torch.tensor(a, dtype=F64)  # noqa: E731
    got = component_bhattacharyya(t(mu1), t(c1), t(mu2), t(c2)).numpy()
    assert got.shape == (5, 2, 3)
    for n in range(5):
        for i in range(2):
            for j in range(3):
                assert abs(got[n, i, j] - np_bhattacharyya(mu1[n, i], c1[n, i], mu2[n, j], c2[n, j])) < 1e-10
    same = component_bhattacharyya(t(mu1), t(c1), t(mu1), t(c1)).numpy()
    assert np.all(np.diagonal(same, axis1=-2, axis2=-1) == 0.0)  # a component against itself: exactly 0
    bad = t(np.broadcast_to(-np.eye(3), (5, 2, 3, 3)).copy())
    with pytest.raises(ValueError, match="covariances"):
        component_bhattacharyya(t(mu1), bad, t(mu1), bad, torch.zeros(5, 2, dtype=F64), torch.zeros(5, 2, dtype=F64))


def test_distances_order_invariant_bhattacharyya(syms):
    D = SymbolSpace.fit(syms, distance="bhattacharyya").distances
    perm = [3, 1, 0, 2]
    p = ProtoSymbols(syms.startprob[perm], syms.transmat[perm], syms.weights[perm], syms.means[perm],
                     syms.covars[perm], [syms.names[i] for i in perm])
    torch.testing.assert_close(SymbolSpace.fit(p, distance="bhattacharyya").distances, D[perm][:, perm],
                               atol=1e-8, rtol=1e-8)


def test_hmms_of_other_shapes_are_padded_exactly():
    s = random_symbols(K=2, N=5, M=3, D=2, seed=7)
    h0 = s.hmm(0)
    small = random_symbols(K=1, N=3, M=1, D=2, seed=8).hmm(0)
    stacked, ns, nm = stack_symbols({"big": h0, "small": small})
    assert ns == [5, 3] and nm == [3, 1]
    x = torch.randn(3, 12, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    ll = stacked.log_likelihood(x)
    torch.testing.assert_close(ll[:, 0], h0.log_likelihood(x), atol=1e-10, rtol=0)
    torch.testing.assert_close(ll[:, 1], small.log_likelihood(x), atol=1e-10, rtol=0)
    sp = SymbolSpace.fit({"big": h0, "small": small}, n_samples=8, n_frames=20)
    assert sp.dim == 1 and float(sp.distances[0, 1]) > 0


# ----------------------------------------------------------------------------- the map

def np_classical_mds(D2):
    K = D2.shape[0]
    J = np.eye(K) - 1.0 / K
    B = -0.5 * J @ D2 @ J
    lam, V = np.linalg.eigh(B)
    order = np.argsort(lam)[::-1]
    return lam[order], V[:, order] * np.sqrt(np.clip(lam[order], 0, None))


def test_classical_mds_matches_numpy_and_recovers_euclidean_points():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(7, 3))
    D2 = ((X[:, None] - X[None]) ** 2).sum(-1)
    Y, lam, b = classical_mds(torch.tensor(D2))
    lam_ref, Y_ref = np_classical_mds(D2)
    assert Y.shape == (7, 3)
    np.testing.assert_allclose(lam.numpy(), lam_ref, atol=1e-10)
    np.testing.assert_allclose(np.abs(Y.numpy()), np.abs(Y_ref[:, :3]), atol=1e-9)
    E = ((Y[:, None] - Y[None]) ** 2).sum(-1).numpy()
    np.testing.assert_allclose(E, D2, atol=1e-9)
    assert mds_stress(torch.tensor(D2).sqrt(), Y) < 1e-9
    np.testing.assert_allclose(b.numpy(), (Y ** 2).sum(-1).numpy(), atol=1e-9)


def test_space_attributes_and_stress(space):
    K = 4
    assert space.names == ["s0", "s1", "s2", "s3"]
    assert space.coordinates.shape == (K, space.dim) and 1 <= space.dim <= K - 1
    assert space.eigenvalues.shape == (K,)
    lam_ref, _ = np_classical_mds(space.distances.numpy())
    np.testing.assert_allclose(space.eigenvalues.numpy(), lam_ref, atol=1e-8)
    E = torch.cdist(space.coordinates, space.coordinates)
    d = space.distances.sqrt()
    iu = np.triu_indices(K, 1)
    ref = np.sqrt(((d.numpy() - E.numpy())[iu] ** 2).sum() / (d.numpy()[iu] ** 2).sum())
    assert abs(space.stress - ref) < 1e-12
    assert SymbolSpace.fit(space.symbols, dim=1, n_samples=24, n_frames=30).coordinates.shape == (K, 1)


def test_identical_symbols_do_not_break_the_map():
    s = random_symbols(K=3, seed=5)
    dup = ProtoSymbols(torch.cat([s.startprob, s.startprob[:1]]), torch.cat([s.transmat, s.transmat[:1]]),
                       torch.cat([s.weights, s.weights[:1]]), torch.cat([s.means, s.means[:1]]),
                       torch.cat([s.covars, s.covars[:1]]), ["a", "b", "c", "a2"])
    for distance in ("kl", "bhattacharyya"):
        sp = SymbolSpace.fit(dup, distance=distance, n_samples=8, n_frames=20)
        assert float(sp.distances[0, 3]) == 0.0
        assert torch.isfinite(sp.coordinates).all()
        Y = sp.coordinates
        if distance == "bhattacharyya":
            torch.testing.assert_close(Y[0], Y[3], atol=1e-7, rtol=0)
        else:  # each copy's samples are its own: the two rows differ by Monte Carlo noise only
            assert float((Y[0] - Y[3]).norm()) < 0.25 * float((Y[0] - Y[1:3]).norm(dim=-1).min())
        p = sp.locate(torch.randn(2, 4, dtype=F64), [10, 10])
        assert torch.isfinite(p).all()
    same = ProtoSymbols(s.startprob[[0, 0]], s.transmat[[0, 0]], s.weights[[0, 0]], s.means[[0, 0]],
                        s.covars[[0, 0]], ["x", "y"])
    sp = SymbolSpace.fit(same, n_samples=4, n_frames=10)
    assert sp.dim == 1 and torch.all(sp.coordinates == 0)
    assert torch.isfinite(sp.locate(torch.zeros(1, 2, dtype=F64), [5])).all()


# ----------------------------------------------------------------------------- locating

def test_locate_is_the_least_squares_minimiser(space):
    """Gower's placement equals a brute-force minimiser of the linearised least squares over (y, r)."""
    Y, b = space.coordinates.numpy(), space.b.numpy()
    rng = np.random.default_rng(3)
    scores = rng.normal(size=(3, 4)) * 20 - 100
    T = np.array([20, 35, 50])
    pts = space.locate(torch.tensor(scores), torch.tensor(T)).numpy()
    for i in range(3):
        d2 = -scores[i] / T[i] + 7.0  # any constant: the observation's own log-likelihood is unknown

        def obj(z):
            y, r = z[:-1], z[-1]
            return float(((-2 * Y @ y + r - (d2 - b)) ** 2).sum())

        res = optimize.minimize(obj, np.zeros(Y.shape[1] + 1), method="BFGS", options={"gtol": 1e-12})
        np.testing.assert_allclose(pts[i], res.x[:-1], atol=1e-5)


def test_locate_places_each_symbol_at_its_point(space):
    """A symbol's own divergences (log-likelihood differences) place it at its point."""
    D = space.distances
    scores = -D * 40.0 + 3.0
    pts = space.locate(scores, [40] * 4)
    torch.testing.assert_close(pts, space.coordinates, atol=1e-8, rtol=0)


def test_locate_motion_finds_the_generating_symbol(syms, space):
    g = torch.Generator().manual_seed(11)
    xs, labels = [], []
    for k in range(4):
        for _ in range(3):
            xs.append(syms.sample(k, 40, generator=g)[0])
            labels.append(k)
    pts = space.locate_motion(torch.stack(xs))
    assert space.nearest(pts).tolist() == labels
    loc = locate_points(syms.log_likelihood(torch.stack(xs)) / 40, space.coordinates, space.eigenvalues[:space.dim],
                        space.b)
    torch.testing.assert_close(loc, pts)


# ----------------------------------------------------------------------------- synthesis

def test_one_hot_weights_reproduce_the_parent(syms, space):
    g = torch.Generator().manual_seed(0)
    x = torch.stack([syms.sample(2, 30, generator=g)[0] for _ in range(4)])
    h = space.synthesize({"s2": 1.0})
    torch.testing.assert_close(h.log_likelihood(x), syms.hmm(2).log_likelihood(x), atol=1e-10, rtol=0)
    h2 = space.synthesize([0.0, 0.0, 1.0, 0.0])
    torch.testing.assert_close(h2.log_likelihood(x), syms.hmm(2).log_likelihood(x), atol=1e-10, rtol=0)


def test_blend_moments_and_positive_definite_extrapolation(syms):
    N = syms.n_states
    for wa in (-0.5, 0.3, 0.5, 1.5):
        c = torch.tensor([wa, 1 - wa, 0.0, 0.0], dtype=F64)
        pi, A, w, mu, cov = blend_symbols(c, syms.startprob, syms.transmat, syms.weights, syms.means, syms.covars,
                                          [2] * 4)
        assert w.shape == (N, 4) and bool(torch.linalg.cholesky_ex(cov)[1].eq(0).all())
        assert bool((A >= 0).all()) and torch.allclose(A.sum(-1), torch.ones(N, dtype=F64))
        ref_A = np.clip(wa * syms.transmat[0].numpy() + (1 - wa) * syms.transmat[1].numpy(), 0, None)
        np.testing.assert_allclose(A.numpy(), ref_A / ref_A.sum(-1, keepdims=True), atol=1e-12)
        for i in range(N):
            mm, SS = [], []
            for k in (0, 1):
                wk, mk, ck = (syms.weights[k, i].numpy(), syms.means[k, i].numpy(), syms.covars[k, i].numpy())
                m = wk @ mk
                S = sum(wk[j] * (ck[j] + np.outer(mk[j] - m, mk[j] - m)) for j in range(2))
                mm.append(m)
                SS.append(S)
            m_ref = wa * mm[0] + (1 - wa) * mm[1]
            S_ref = linalg.expm(wa * linalg.logm(SS[0]) + (1 - wa) * linalg.logm(SS[1])).real
            wi, mi, ci = w[i].numpy(), mu[i].numpy(), cov[i].numpy()
            m_got = wi @ mi
            S_got = sum(wi[j] * (ci[j] + np.outer(mi[j] - m_got, mi[j] - m_got)) for j in range(4))
            np.testing.assert_allclose(m_got, m_ref, atol=1e-9)
            np.testing.assert_allclose(S_got, S_ref, atol=1e-9)


def test_generate_is_the_expected_motion_of_the_blend(space):
    y = space.generate({"s0": 0.5, "s1": 0.5}, 25)
    assert y.shape == (25, 3)
    h = space.synthesize({"s0": 0.5, "s1": 0.5})
    # NumPy reference: frame j shows the state mean of the median state of P(s_t) = pi A^t, t = (j + 1/2) H / 25
    H = h.expected_trajectory()[0].shape[0]
    pi, A = h.startprob.numpy(), h.transmat.numpy()
    med = [int(np.searchsorted(np.cumsum(pi @ np.linalg.matrix_power(A, t)), 0.5 - 1e-12)) for t in range(H)]
    path = [med[min(H - 1, int(np.floor((j + 0.5) * H / 25)))] for j in range(25)]
    mean_h = (h.weights[..., None] * h.means).sum(-2).numpy()
    np.testing.assert_allclose(y.numpy(), mean_h[path], atol=1e-12, rtol=0)
    assert all(b - a >= 0 for a, b in zip(path, path[1:]))  # left-to-right: the path never goes back
    s = space.symbols
    state_mean = lambda k: (s.weights[k][..., None] * s.means[k]).sum(-2)  # noqa: E731
    torch.testing.assert_close((h.weights[..., None] * h.means).sum(-2), 0.5 * (state_mean(0) + state_mean(1)))


def test_median_state_path_follows_the_state_distribution():
    """A chain that jumps over state 1 in 40 % of its sequences still passes through it: at each frame the
    path is the median of P(s_t) (brute force over sampled chains), not the most likely successor's path."""
    A = torch.tensor([[0.8, 0.08, 0.12, 0.0], [0.0, 0.8, 0.2, 0.0], [0.0, 0.0, 0.8, 0.2], [0.0, 0.0, 0.0, 1.0]], dtype=F64)
    pi = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64)
    from torchmimesis.generation import expected_state_path
    from torchmimesis.space_math import median_state_path

    assert 1 not in expected_state_path(pi, A).tolist()
    path = median_state_path(pi, A)
    H = path.shape[0]
    rng = np.random.default_rng(0)
    runs = np.zeros((4000, H), dtype=int)
    for r in range(4000):
        s = 0
        for t in range(H):
            runs[r, t] = s
            s = rng.choice(4, p=A[s].numpy())
    ref = np.median(runs, axis=0)
    assert 1 in path.tolist()
    assert np.mean(np.abs(path.numpy() - ref) <= 0.5) > 0.9  # Monte Carlo median, ties at the state boundaries
    assert median_state_path(pi, A, 7).shape == (7,)
    with pytest.raises(ValueError, match="n_frames"):
        median_state_path(pi, A, 0)


def test_located_blend_position_along_its_pair(space, syms):
    """In a map of K - 1 axes and no negative eigenvalue, a point's position along the segment from a to b is
    ``1/2 + (ell_b - ell_a) / (2 D_ab)`` (ell: per-frame log-likelihoods): the projection computed in NumPy."""
    assert space.dim == space.n_symbols - 1
    Y = space.coordinates.numpy()
    g = torch.Generator().manual_seed(5)
    x = torch.stack([syms.sample(k, 30, generator=g)[0] for k in range(4)])
    ell = (syms.log_likelihood(x) / 30).numpy()
    pts = space.locate_motion(x).numpy()
    for a, b in ((0, 1), (1, 3), (2, 0)):
        D = float(space.distances[a, b])
        t = (pts - Y[a]) @ (Y[b] - Y[a]) / ((Y[b] - Y[a]) @ (Y[b] - Y[a]))
        np.testing.assert_allclose(t, 0.5 + (ell[:, b] - ell[:, a]) / (2 * D), atol=1e-8)


def test_point_to_weights_round_trip(space):
    Y = space.coordinates
    w = space.point_to_weights(0.5 * (Y[0] + Y[1]))
    assert abs(sum(w.values()) - 1.0) < 1e-12
    torch.testing.assert_close(sum(v * Y[space.names.index(n)] for n, v in w.items()), 0.5 * (Y[0] + Y[1]))
    if space.dim + 1 >= 2:
        assert abs(w.get("s0", 0) - 0.5) < 1e-8 and abs(w.get("s1", 0) - 0.5) < 1e-8
    space.synthesize(w)


# ----------------------------------------------------------------------------- files

def test_save_load_round_trip_and_other_symbols_refused(tmp_path, syms, space):
    p = space.save(tmp_path / "space.safetensors")
    sp2 = SymbolSpace.load(p, syms)
    torch.testing.assert_close(sp2.coordinates, space.coordinates)
    torch.testing.assert_close(sp2.distances, space.distances)
    assert sp2.distance == "kl" and abs(sp2.stress - space.stress) < 1e-15
    other = random_symbols(seed=9)
    with pytest.raises(ValueError, match="other symbols"):
        SymbolSpace.load(p, other)
    renamed = ProtoSymbols(syms.startprob, syms.transmat, syms.weights, syms.means, syms.covars, ["a", "b", "c", "d"])
    with pytest.raises(ValueError, match="other symbols"):
        SymbolSpace.load(p, renamed)
    bad = tmp_path / "bad.safetensors"
    syms.save(bad)
    with pytest.raises(ValueError, match="not a torchmimesis SymbolSpace"):
        SymbolSpace.load(bad, syms)
    with pytest.raises(FileNotFoundError, match="not found"):
        SymbolSpace.load(tmp_path / "missing.safetensors", syms)
    (tmp_path / "junk.safetensors").write_bytes(b"not a file")
    with pytest.raises(ValueError, match="safetensors"):
        SymbolSpace.load(tmp_path / "junk.safetensors", syms)


def test_a_saved_space_has_the_same_bytes_every_time_and_a_checksum(tmp_path, syms, space):
    """Two saves give identical bytes (sorted tensors and metadata); a flipped data byte is found
    by the SHA-256 the file carries (hashlib recomputes it here)."""
    import hashlib
    import json
    import struct

    a = space.save(tmp_path / "a.safetensors").read_bytes()
    b = space.save(tmp_path / "b.safetensors").read_bytes()
    assert a == b
    (n,) = struct.unpack("<Q", a[:8])
    md = json.loads(a[8:8 + n])["__metadata__"]
    assert md["data_sha256"] == hashlib.sha256(a[8 + n:]).hexdigest()
    flipped = bytearray(a)
    flipped[-3] ^= 0xFF
    (tmp_path / "c.safetensors").write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="checksum"):
        SymbolSpace.load(tmp_path / "c.safetensors", syms)


def test_plots_write_pngs(tmp_path, space):
    pts = space.coordinates[[0, 1]] + 0.01
    p = space.plot(tmp_path / "map.png", observations=(pts, ["s0", "s1"]))
    assert p.read_bytes()[:4] == b"\x89PNG"


# ----------------------------------------------------------------------------- bad input

def test_bad_inputs(syms, space):
    with pytest.raises(ValueError, match="distance"):
        SymbolSpace.fit(syms, distance="euclid")
    for dim in (0, 4):
        with pytest.raises(ValueError, match="dim"):
            SymbolSpace.fit(syms, dim=dim)
    with pytest.raises(TypeError, match="dim"):
        SymbolSpace.fit(syms, dim=1.5)
    with pytest.raises(ValueError, match="n_samples"):
        SymbolSpace.fit(syms, n_samples=1)
    with pytest.raises(TypeError, match="symbols"):
        SymbolSpace.fit([1, 2])
    with pytest.raises(ValueError, match="at least two"):
        SymbolSpace.fit(ProtoSymbols(syms.startprob[:1], syms.transmat[:1], syms.weights[:1], syms.means[:1],
                                     syms.covars[:1], ["one"]))
    with pytest.raises(ValueError, match="sum to 1"):
        space.synthesize({"s0": 0.5, "s1": 0.4})
    with pytest.raises(ValueError, match="unknown symbols"):
        space.synthesize({"s0": 0.5, "nope": 0.5})
    with pytest.raises(ValueError, match="K = 4"):
        space.synthesize([0.5, 0.5])
    with pytest.raises(TypeError, match="weights"):
        space.synthesize("s0")
    with pytest.raises(ValueError, match="finite"):
        space.synthesize({"s0": float("nan"), "s1": 1.0})
    with pytest.raises(ValueError, match="scores"):
        space.locate(torch.full((2, 4), float("nan"), dtype=F64), [3, 3])
    with pytest.raises(ValueError, match="K = 4"):
        space.locate(torch.zeros(2, 3, dtype=F64), [3, 3])
    with pytest.raises(TypeError, match="scores"):
        space.locate(torch.zeros(2, 4, dtype=torch.long), [3, 3])
    with pytest.raises(ValueError, match="lengths"):
        space.locate(torch.zeros(2, 4, dtype=F64), [3])
    with pytest.raises(TypeError, match="lengths"):
        space.locate(torch.zeros(2, 4, dtype=F64), [3.0, 2.0])
    with pytest.raises(ValueError, match="x"):
        space.locate_motion(torch.zeros(2, 5, 7, dtype=F64))
    for bad in (float("nan"), float("-inf")):
        with pytest.raises(ValueError, match="points"):
            space.nearest(torch.full((1, space.dim), bad, dtype=F64))
    with pytest.raises(ValueError, match="point"):
        space.point_to_weights([0.0] * (space.dim + 1))
    with pytest.raises(ValueError, match="n_frames"):
        space.generate({"s0": 1.0}, 0)
    ergodic = ProtoSymbols(syms.startprob, torch.full_like(syms.transmat, 0.25), syms.weights, syms.means,
                           syms.covars, syms.names)
    with pytest.raises(ValueError, match="left-to-right"):
        SymbolSpace.fit(ergodic, distance="bhattacharyya")


def test_synthesis_needs_one_number_of_states():
    a = random_symbols(K=1, N=4, M=2, D=2, seed=1).hmm(0)
    b = random_symbols(K=1, N=3, M=2, D=2, seed=2).hmm(0)
    sp = SymbolSpace.fit({"a": a, "b": b}, n_samples=4, n_frames=12)
    with pytest.raises(ValueError, match="number of states"):
        sp.synthesize({"a": 0.5, "b": 0.5})
    with pytest.raises(ValueError, match="number of states"):
        SymbolSpace.fit({"a": a, "b": b}, distance="bhattacharyya")
    sp.synthesize({"a": 1.0})
    with pytest.raises(TypeError, match="GaussianMixtureHMM"):
        SymbolSpace.fit({"a": a, "b": "b"})
    c = GaussianMixtureHMM(3, 1, 3)
    with pytest.raises(ValueError, match="dim"):
        SymbolSpace.fit({"a": a, "c": c})


# ----------------------------------------------------------------------------- device, CLI, real data


def test_device(device, syms):
    s = syms.to(device)
    sp = SymbolSpace.fit(s, n_samples=8, n_frames=20)
    assert sp.coordinates.device.type == device.type
    x = s.sample(1, 20, generator=torch.Generator().manual_seed(0))[0]
    assert sp.locate_motion(x[None]).device.type == device.type
    assert sp.generate({"s0": 0.5, "s1": 0.5}, 10).device.type == device.type


def test_cli_space_json(tmp_path, capsys, small_setup):
    from torchmimesis.cli import main

    path = small_setup["symbols"].save(tmp_path / "syms.safetensors")
    rc = main(["space", str(path), "--json", "--samples", "8", "--frames", "30", "--out", str(tmp_path / "m.png"),
               "--strip", str(tmp_path / "s.png"), "--blend", "squat:0.5,punch:0.5"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    K = len(res["names"])
    assert len(res["distances"]) == K and 0.0 <= res["located_share"] <= 1.0 and res["n_located"] > 0
    assert (tmp_path / "m.png").is_file() and (tmp_path / "s.png").is_file()
    capsys.readouterr()
    other = tmp_path / "other"
    other.mkdir()
    rows = "\n".join(",".join([str(33 * (t + 1))] + ["0.1"] * 20) for t in range(30))
    (other / "wave0.beh").write_text(f"#dof\t20\n#num_of_poses\t30\n#sampling_time\t33\n#angle_type\t1\n"
                                     f"#label\twave\n{rows}\n")
    for argv, option in ((["--blend", "squat:0.5,punch:0.4"], "--blend"), (["--blend", "squat:nan,punch:1"], "--blend"),
                         (["--dim", "3"], "--dim"), (["--data", str(other)], "--data")):
        assert main(["space", str(path)] + argv) == 2
        assert option in capsys.readouterr().err
    for argv in (["--dim", "0"], ["--samples", "1"], ["--frames", "0"]):
        with pytest.raises(SystemExit) as e:
            main(["space", str(path)] + argv)
        assert e.value.code == 2 and argv[0] in capsys.readouterr().err


def test_real_data_located(mdb_dir):
    from torchmimesis.training import load_dataset, split_dataset, train_symbols

    ds = load_dataset(str(mdb_dir))
    train, test = split_dataset(ds, 2.0 / 3.0, seed=0)
    syms = train_symbols(train, n_states=8, n_mix=1, n_iter=8, progress=False)
    sp = SymbolSpace.fit(syms, n_samples=16, n_frames=40)
    seqs = [(lab, x) for lab in test for x in test[lab]]
    T = max(x.shape[0] for _, x in seqs)
    X = torch.zeros(len(seqs), T, 20, dtype=F64)
    for i, (_, x) in enumerate(seqs):
        X[i, : x.shape[0]] = x
    pts = sp.locate_motion(X, lengths=[x.shape[0] for _, x in seqs])
    near = sp.nearest(pts).tolist()
    share = sum(sp.names[j] == lab for (lab, _), j in zip(seqs, near)) / len(seqs)
    assert share >= 0.85


def test_bundled_blends_are_located_between_their_parents():
    """On the bundled symbols, every 50/50 blend's expected motion is located nearer the midpoint of its two
    symbol points than either end (distances in NumPy)."""
    from torchmimesis.training import bundled_symbols_path

    sp = SymbolSpace.fit(ProtoSymbols.load(bundled_symbols_path()))
    Y, names = sp.coordinates.numpy(), sp.names
    far = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            p = sp.locate_motion(sp.generate({names[a]: 0.5, names[b]: 0.5}, 60)[None])[0].numpy()
            d_mid = np.linalg.norm(p - 0.5 * (Y[a] + Y[b]))
            if not d_mid < min(np.linalg.norm(p - Y[a]), np.linalg.norm(p - Y[b])):
                far.append((names[a], names[b]))
    assert far == []
