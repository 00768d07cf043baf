"""GaussianMixtureHMM and the pure EM functions, against hmmlearn, scipy and closed forms."""
import math
import warnings

import numpy as np
import pytest
import torch

from torchmimesis.em import allowed_transitions, fit_em, pad_by_symbol
from torchmimesis.em_init import init_params
from torchmimesis.em_steps import e_step, m_step, own_component_log_prob, sum_stats
from torchmimesis.generation import expected_state_path
from torchmimesis.hmm import GaussianMixtureHMM

hmmlearn_hmm = pytest.importorskip("hmmlearn.hmm")
F64 = dict(dtype=torch.float64)


def random_model(N, M, D, seed, topology="ergodic", max_jump=1, spread=3.0):
    """A random HMM (numpy arrays, hmmlearn shapes) with well-conditioned SPD covariances."""
    rng = np.random.default_rng(seed)
    allowed = allowed_transitions(N, topology, max_jump).numpy()
    A = rng.dirichlet(np.ones(N), size=N) * allowed + 1e-300 * 0
    A = A * allowed
    A = A / A.sum(1, keepdims=True)
    pi = rng.dirichlet(np.ones(N)) if topology == "ergodic" else np.eye(N)[0]
    w = rng.dirichlet(np.ones(M) * 2, size=N)
    mu = rng.normal(size=(N, M, D)) * spread
    Q = rng.normal(size=(N, M, D, D))
    cov = Q @ np.swapaxes(Q, -1, -2) / D + 0.5 * np.eye(D)
    return pi, A, w, mu, cov


def to_hmmlearn(pi, A, w, mu, cov, **kw):
    h = hmmlearn_hmm.GMMHMM(n_components=len(pi), n_mix=w.shape[1], covariance_type="full",
                            init_params="", **kw)
    h.startprob_, h.transmat_, h.weights_, h.means_, h.covars_ = pi, A, w, mu, cov
    h.n_features = mu.shape[-1]
    return h


def sample_seqs(h, lengths, seed):
    return [h.sample(L, random_state=seed + i)[0] for i, L in enumerate(lengths)]


def pad(seqs):
    T = max(len(s) for s in seqs)
    x = torch.zeros(len(seqs), T, seqs[0].shape[1], **F64)
    for i, s in enumerate(seqs):
        x[i, : len(s)] = torch.as_tensor(s)
    return x, torch.tensor([len(s) for s in seqs])


def from_np(pi, A, w, mu, cov, **kw):
    t = lambda a: torch.as_tensor(a, **F64)  # noqa: E731
    return GaussianMixtureHMM.from_params(t(pi), t(A), t(w), t(mu), t(cov), **kw)


# ----------------------------------------------------------------------------- parity: scoring

@pytest.mark.parametrize("topology,seed", [("ergodic", 0), ("ergodic", 1), ("left-to-right", 2)])
def test_loglik_and_viterbi_equal_hmmlearn(topology, seed):
    N, M, D = 4, 3, 3
    params = random_model(N, M, D, seed, topology=topology, max_jump=2)
    ref = to_hmmlearn(*params)
    seqs = sample_seqs(ref, [7, 12, 3, 9], seed=10 * seed)
    x, lengths = pad(seqs)
    hmm = from_np(*params)
    ll = hmm.log_likelihood(x, lengths=lengths)
    path = hmm.viterbi(x, lengths=lengths)
    for i, s in enumerate(seqs):
        want = ref.score(s)
        assert abs(float(ll[i]) - want) <= 1e-8 * abs(want), (float(ll[i]), want)
        lp, states = ref.decode(s, algorithm="viterbi")
        assert path[i, : len(s)].tolist() == states.tolist()
        assert (path[i, len(s):] == -1).all()


def test_masked_equals_hmmlearn_on_the_observed_dims():
    """A mask hiding the same dims in every frame = hmmlearn on the marginal (sub-block) model."""
    N, M, D = 3, 2, 4
    pi, A, w, mu, cov = random_model(N, M, D, 5)
    seqs = sample_seqs(to_hmmlearn(pi, A, w, mu, cov), [8, 5], seed=3)
    x, lengths = pad(seqs)
    keep = [0, 2, 3]
    mask = torch.zeros_like(x, dtype=torch.bool)
    mask[..., keep] = True
    x = torch.where(mask, x, torch.full_like(x, float("nan")))
    ll = from_np(pi, A, w, mu, cov).log_likelihood(x, mask=mask, lengths=lengths)
    sub = to_hmmlearn(pi, A, w, mu[..., keep], cov[..., keep, :][..., keep])
    for i, s in enumerate(seqs):
        want = sub.score(s[:, keep])
        assert abs(float(ll[i]) - want) <= 1e-8 * abs(want)


def test_fully_masked_frame_contributes_zero():
    """Reference: hmmlearn's own forward pass on its frame log-likelihoods with that row set to 0."""
    from hmmlearn import _hmmc
    N, M, D = 3, 2, 2
    pi, A, w, mu, cov = random_model(N, M, D, 7)
    ref = to_hmmlearn(pi, A, w, mu, cov)
    s = sample_seqs(ref, [6], seed=1)[0]
    lattice = ref._compute_log_likelihood(s)
    lattice[2] = 0.0
    want, _ = _hmmc.forward_log(ref.startprob_, ref.transmat_, lattice)
    x = torch.as_tensor(s)[None].clone()
    mask = torch.ones_like(x, dtype=torch.bool)
    mask[0, 2] = False
    x[0, 2] = float("nan")
    got = float(from_np(pi, A, w, mu, cov).log_likelihood(x, mask=mask))
    assert abs(got - want) <= 1e-8 * abs(want)


def test_own_component_log_prob_matches_scipy():
    from scipy.stats import multivariate_normal
    pi, A, w, mu, cov = random_model(3, 2, 4, 11)
    mu2 = mu + 1.0
    means = torch.as_tensor(np.stack([mu, mu2]), **F64)
    covs = torch.as_tensor(np.stack([cov, cov[::-1].copy()]), **F64)
    X = torch.randn(2, 5, 2, 4, **F64, generator=torch.Generator().manual_seed(0))
    got = own_component_log_prob(X, means, covs)
    for s in range(2):
        for k in range(2):
            for n in range(3):
                for m in range(2):
                    want = multivariate_normal(means[k, n, m].numpy(), covs[k, n, m].numpy()
                                               ).logpdf(X[s, :, k].numpy())
                    np.testing.assert_allclose(got[s, :, k, n, m].numpy(), want, rtol=1e-10)


# ----------------------------------------------------------------------------- parity: EM

def _hmmlearn_em(params, seqs, n_iter):
    ref = to_hmmlearn(*params, n_iter=n_iter, tol=-np.inf, params="stmcw")
    X = np.concatenate(seqs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref.fit(X, lengths=[len(s) for s in seqs])
    return ref


@pytest.mark.parametrize("N,topology", [(3, "ergodic"), (8, "left-to-right")])
def test_one_em_step_equals_hmmlearn(N, topology):
    """hmmlearn (0.3.3) centres the full covariance statistic on the OLD means, i.e. its
    covariance is the exact ML one plus (mu_new - mu_old)(mu_new - mu_old)^T; the other
    parameters and the E-step log-likelihood are identical (dense and banded transitions)."""
    M, D = 2, 3
    params = random_model(N, M, D, 21, topology=topology)
    seqs = sample_seqs(to_hmmlearn(*params), [30, 25, 40], seed=4)
    ref = _hmmlearn_em(params, seqs, 1)
    t = [torch.as_tensor(p, **F64)[None] for p in params]
    X, lengths = pad_by_symbol([torch.as_tensor(s) for s in seqs], [0, 0, 0], 1)
    stats = e_step(X, lengths, *t)
    assert abs(float(stats["loglik"][0]) - ref.monitor_.history[0]) <= 1e-8 * abs(ref.monitor_.history[0])
    sp, tm, w, mu, cv = m_step(stats, *t, reg_covar=0.0)
    np.testing.assert_allclose(sp[0].numpy(), ref.startprob_, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(tm[0].numpy(), ref.transmat_, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(w[0].numpy(), ref.weights_, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(mu[0].numpy(), ref.means_, rtol=1e-8, atol=1e-10)
    dm = ref.means_ - params[3]
    np.testing.assert_allclose(cv[0].numpy() + dm[..., :, None] * dm[..., None, :], ref.covars_,
                               rtol=1e-8, atol=1e-10)


def test_em_follows_hmmlearn_per_iteration():
    """Several iterations from the same initial parameters: (a) replaying hmmlearn's covariance
    convention on our statistics reproduces its per-iteration log-likelihood to 1e-8; (b) our
    exact M-step gains at least as much in the first step, never decreases, and stays within
    1e-3 of hmmlearn's trajectory."""
    N, M, D, n_iter = 3, 2, 3, 8
    params = random_model(N, M, D, 23)   # enough frames per component: no collapse in 8 steps
    seqs = sample_seqs(to_hmmlearn(*params), [80, 60, 100, 70], seed=8)
    ref = _hmmlearn_em(params, seqs, n_iter)
    want = np.array(ref.monitor_.history)
    tseqs = [torch.as_tensor(s) for s in seqs]
    X, lengths = pad_by_symbol(tseqs, [0] * len(seqs), 1)
    p = [torch.as_tensor(a, **F64)[None] for a in params]
    got = []
    for _ in range(n_iter):
        stats = e_step(X, lengths, *p)
        got.append(float(stats["loglik"][0]))
        new = list(m_step(stats, *p, reg_covar=0.0))
        dm = new[3] - p[3]
        new[4] = new[4] + dm[..., :, None] * dm[..., None, :]
        p = new
    np.testing.assert_allclose(got, want, rtol=1e-8)
    # fit needs reg_covar > 0; 1e-12 is far below the data's variances (the same trajectory)
    hmm = from_np(*params).fit(tseqs, n_iter=n_iter, tol=-math.inf, init=False, reg_covar=1e-12,
                               progress=False)
    ours = np.array(hmm.fit_history)[:n_iter]     # the last entry evaluates the final M-step
    assert ours[0] == pytest.approx(want[0], rel=1e-10)
    assert ours[1] >= want[1]            # from the same start, the exact M-step gains more
    assert (np.diff(ours) >= 0).all()
    np.testing.assert_allclose(ours, want, rtol=1e-3)


# ----------------------------------------------------------------------------- EM properties

def _toy_data(seed, n=6, D=3):
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        T = int(torch.randint(25, 40, (1,), generator=g))
        t = torch.linspace(0, 1, T, **F64)[:, None]
        base = torch.cat([torch.sin(6 * t + d) for d in range(D)], 1)
        out.append(base + 0.1 * torch.randn(T, D, generator=g, **F64))
    return out


@pytest.mark.parametrize("topology", ["left-to-right", "ergodic"])
@pytest.mark.parametrize("seed", [0, 1])
def test_em_never_decreases_loglik(topology, seed):
    hist = GaussianMixtureHMM(5, 2, 3, topology=topology, max_jump=2).fit(
        _toy_data(seed), n_iter=15, tol=-math.inf, seed=seed, progress=False).fit_history
    d = np.diff(hist)
    assert (d >= -1e-9 * np.abs(hist[1:])).all(), d


def test_same_seed_same_model_and_seed_matters():
    data = _toy_data(3)
    a = GaussianMixtureHMM(4, 3, 3).fit(data, n_iter=5, seed=7, progress=False)
    b = GaussianMixtureHMM(4, 3, 3).fit(data, n_iter=5, seed=7, progress=False)
    c = GaussianMixtureHMM(4, 3, 3).fit(data, n_iter=5, seed=8, progress=False)
    for name in ("startprob", "transmat", "weights", "means", "covars"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    assert not torch.equal(a.means, c.means)
    assert a.fit_history == b.fit_history


def test_left_to_right_keeps_structural_zeros_and_converges():
    hmm = GaussianMixtureHMM(6, 2, 3, max_jump=2).fit(_toy_data(4), n_iter=200, tol=1e-6,
                                                      progress=False)
    allowed = allowed_transitions(6, "left-to-right", 2)
    assert (hmm.transmat[~allowed] == 0).all()
    assert hmm.startprob[0] == 1
    assert hmm.converged and len(hmm.fit_history) < 200


@pytest.mark.parametrize("case", ["constant_joint", "fewer_frames_than_states", "duplicates"])
def test_degenerate_data_never_nan(case):
    g = torch.Generator().manual_seed(0)
    if case == "constant_joint":
        data = [torch.cat([torch.randn(30, 2, generator=g, **F64), torch.full((30, 1), 0.3, **F64)], 1)
                for _ in range(3)]
        hmm = GaussianMixtureHMM(5, 3, 3)
    elif case == "fewer_frames_than_states":
        data = [torch.randn(3, 3, generator=g, **F64), torch.randn(2, 3, generator=g, **F64)]
        hmm = GaussianMixtureHMM(6, 2, 3, topology="ergodic")
    else:
        row = torch.randn(1, 3, generator=g, **F64)
        data = [row.expand(20, 3).clone(), torch.cat([row.expand(10, 3), row.expand(10, 3) + 1])]
        hmm = GaussianMixtureHMM(4, 3, 3)
    hmm.fit(data, n_iter=10, progress=False)
    for name in ("startprob", "transmat", "weights", "means", "covars"):
        assert torch.isfinite(getattr(hmm, name)).all(), name
    assert all(math.isfinite(h) for h in hmm.fit_history)
    x, lengths = pad(data)
    assert torch.isfinite(hmm.log_likelihood(x, lengths=lengths)).all()
    torch.linalg.cholesky(hmm.covars)  # still positive definite


def test_statistics_are_additive():
    data = _toy_data(5, n=6)
    syms = [0, 1, 0, 1, 1, 0]
    p = init_params(data, syms, 2, 4, 2, seed=0)
    whole = e_step(*pad_by_symbol(data, syms, 2), *p)
    a = e_step(*pad_by_symbol(data[:3], syms[:3], 2), *p)
    b = e_step(*pad_by_symbol(data[3:], syms[3:], 2), *p)
    summed = sum_stats(a, b)
    for k in whole:
        torch.testing.assert_close(summed[k], whole[k], rtol=1e-10, atol=1e-9)


def test_batched_symbols_equal_separate_training():
    """All K symbols in one batched pass == each symbol trained alone from the same start."""
    data = _toy_data(6, n=5)
    syms = [0, 1, 1, 0, 1]
    p = init_params(data, syms, 2, 4, 2, seed=0)
    joint, hist, hist_k, _ = fit_em(data, syms, p, n_iter=4, tol=-math.inf, progress=False)
    for k in range(2):
        own = [d for d, s in zip(data, syms) if s == k]
        pk = tuple(t[k:k + 1] for t in p)
        alone, h, _, _ = fit_em(own, [0] * len(own), pk, n_iter=4, tol=-math.inf, progress=False)
        for a, b in zip(joint, alone):
            torch.testing.assert_close(a[k:k + 1], b, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(hist_k[:, k].numpy(), h, rtol=1e-10)


def test_init_kmeans_finds_separated_components():
    """One state, 3 well separated clusters: the seeded k-means centres are the cluster means."""
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], **F64)
    x = torch.cat([c + 0.1 * torch.randn(40, 2, generator=g, **F64) for c in centres])
    x = x[torch.randperm(120, generator=g)]
    _, _, w, mu, cov = init_params([x], [0], 1, 1, 3, seed=1)
    got = mu[0, 0][torch.argsort(mu[0, 0, :, 0] + 100 * mu[0, 0, :, 1])]
    torch.testing.assert_close(got, centres, atol=0.1, rtol=0)


def test_tqdm_progress_bar(capsys):
    GaussianMixtureHMM(3, 1, 3).fit(_toy_data(0, n=2), n_iter=3, progress=True)
    assert "EM" in capsys.readouterr().err
    GaussianMixtureHMM(3, 1, 3).fit(_toy_data(0, n=2), n_iter=3, progress=False)
    assert capsys.readouterr().err == ""


# ----------------------------------------------------------------------------- generation

def test_sample_shapes_topology_and_moments():
    pi, A, w, mu, cov = random_model(4, 2, 3, 31, topology="left-to-right", max_jump=1)
    hmm = from_np(pi, A, w, mu, cov)
    x, s = hmm.sample(50, generator=torch.Generator().manual_seed(0))
    assert x.shape == (50, 3) and s.shape == (50,)
    assert s[0] == 0 and (torch.diff(s) >= 0).all() and (torch.diff(s) <= 1).all()
    # one state, one component: sample moments = the Gaussian's
    one = from_np([1.0], [[1.0]], [[1.0]], mu[:1, :1], cov[:1, :1])
    x, _ = one.sample(20000, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(x.mean(0), torch.as_tensor(mu[0, 0]), atol=0.05, rtol=0)
    torch.testing.assert_close(torch.cov(x.T), torch.as_tensor(cov[0, 0]), atol=0.05, rtol=0)


def test_expected_trajectory_uses_durations_and_means():
    A = torch.tensor([[0.75, 0.25, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]], **F64)
    states = expected_state_path(torch.tensor([1.0, 0, 0], **F64), A)
    # durations 1/(1-a_ii) = 4, 2, and the absorbing state gets the mean (3)
    assert states.tolist() == [0] * 4 + [1] * 2 + [2] * 3
    assert expected_state_path(torch.tensor([1.0, 0, 0], **F64), A, n_frames=18).tolist() == \
        [0] * 8 + [1] * 4 + [2] * 6
    mu = torch.arange(3 * 2 * 2, **F64).view(3, 2, 2)
    w = torch.tensor([[0.5, 0.5], [0.25, 0.75], [1.0, 0.0]], **F64)
    hmm = GaussianMixtureHMM.from_params(torch.tensor([1.0, 0, 0], **F64), A, w, mu,
                                         torch.eye(2, **F64).expand(3, 2, 2, 2))
    y, s = hmm.expected_trajectory()
    torch.testing.assert_close(y[0], 0.5 * mu[0, 0] + 0.5 * mu[0, 1])
    torch.testing.assert_close(y[5], 0.25 * mu[1, 0] + 0.75 * mu[1, 1])


def test_conditioned_generation_follows_the_observation():
    """States with distinct means: g(lambda, x) tracks the observed sequence far better than the
    unconditioned expected trajectory, also with 40% of the dims hidden."""
    pi, A, w, mu, cov = random_model(5, 2, 4, 41, topology="left-to-right", spread=4.0)
    cov = cov * 0.05
    ref = to_hmmlearn(pi, A, w, mu, cov)
    seq, true_states = ref.sample(60, random_state=3)
    x = torch.as_tensor(seq)[None]
    hmm = from_np(pi, A, w, mu, cov)
    g = torch.Generator().manual_seed(0)
    mask = torch.rand(x.shape, generator=g) > 0.4
    y, states = hmm.generate(x, mask=mask)
    assert states.shape == (1, 60) and y.shape == (1, 60, 4)
    assert (states[0].numpy() == true_states).mean() > 0.9
    e_cond = (y - x).pow(2).mean().sqrt()
    y0, _ = hmm.expected_trajectory(n_frames=60)
    e_free = (y0[None] - x).pow(2).mean().sqrt()
    assert e_cond < 0.5 * e_free


def test_generate_emits_in_another_space():
    """Same A, pi, c, another (mu) set: an affine map of the means commutes with the mixture
    mean and with the responsibility-weighted mean."""
    pi, A, w, mu, cov = random_model(3, 2, 3, 51)
    hmm = from_np(pi, A, w, mu, cov)
    x = torch.as_tensor(to_hmmlearn(pi, A, w, mu, cov).sample(20, random_state=0)[0])[None]
    G = torch.tensor([[1.0, 2.0, 0.0], [0.0, 1.0, -1.0]], **F64)
    other = torch.as_tensor(mu) @ G.T + 5.0                           # [N, M, 2]
    for method in ("mean", "responsibility"):
        y, s = hmm.generate(x, method=method)
        y2, s2 = hmm.generate(x, method=method, means=other)
        assert torch.equal(s, s2) and y2.shape == (1, 20, 2)
        torch.testing.assert_close(y2, y @ G.T + 5.0)


def test_conditional_generation_is_gaussian_conditioning():
    """One state, one component: E[y | x_obs] against the closed form with numpy."""
    rng = np.random.default_rng(0)
    D, J = 4, 2
    Q = rng.normal(size=(D + J, D + J))
    S = Q @ Q.T + np.eye(D + J)
    mu = rng.normal(size=D + J)
    hmm = from_np([1.0], [[1.0]], [[1.0]], mu[None, None, :D], S[None, None, :D, :D])
    x = torch.as_tensor(rng.normal(size=(1, 3, D)))
    mask = torch.tensor([[[True, False, True, True], [False, False, True, False],
                          [False, False, False, False]]])
    y, _ = hmm.generate(x, mask=mask, method="conditional",
                        means=torch.as_tensor(mu[None, None, D:]),
                        cross_covars=torch.as_tensor(S[None, None, D:, :D]))
    for t in range(3):
        o = mask[0, t].numpy()
        want = mu[D:] + S[D:, :D][:, o] @ np.linalg.solve(S[:D, :D][o][:, o], x[0, t].numpy()[o] - mu[:D][o])
        np.testing.assert_allclose(y[0, t].numpy(), want, rtol=1e-10)


# ----------------------------------------------------------------------------- bad input

def _model():
    return from_np(*random_model(3, 2, 3, 0))


def test_bad_wrong_dim():
    with pytest.raises(ValueError, match="x has D = 4"):
        _model().log_likelihood(torch.zeros(1, 5, 4, **F64))
    with pytest.raises(ValueError, match=r"sequences\[1\] has D = 2"):
        GaussianMixtureHMM(3, 1, 3).fit([torch.zeros(10, 3, **F64), torch.zeros(10, 2, **F64)],
                                        progress=False)


def test_bad_nan_where_observed():
    x = torch.zeros(1, 5, 3, **F64)
    x[0, 2, 1] = float("nan")
    mask = torch.ones_like(x, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"x contains NaN .*observed.*\[0, 2, 1\]"):
        _model().log_likelihood(x, mask=mask)
    mask[0, 2, 1] = False
    assert torch.isfinite(_model().log_likelihood(x, mask=mask)).all()


@pytest.mark.parametrize("bad", [[6], [0], [-1]])
def test_bad_lengths(bad):
    with pytest.raises(ValueError, match=r"lengths must be (>= 1|<= T = 5)"):
        _model().log_likelihood(torch.zeros(1, 5, 3, **F64), lengths=torch.tensor(bad))


def test_bad_empty_sequences():
    with pytest.raises(ValueError, match="sequences is empty"):
        GaussianMixtureHMM(3, 1, 3).fit([], progress=False)
    with pytest.raises(ValueError, match=r"sequences\[0\] has 0 frames"):
        GaussianMixtureHMM(3, 1, 3).fit([torch.zeros(0, 3, **F64)], progress=False)


def test_bad_nan_in_training_data():
    x = torch.zeros(10, 3, **F64)
    x[3, 0] = float("nan")
    with pytest.raises(ValueError, match=r"sequences\[0\] must be finite.*1 NaN"):
        GaussianMixtureHMM(3, 1, 3).fit([x], progress=False)


def test_bad_too_many_states_for_left_to_right():
    data = [torch.randn(8, 3, **F64)]
    with pytest.raises(ValueError, match="n_states=10 needs sequences of at least 10 frames"):
        GaussianMixtureHMM(10, 1, 3).fit(data, progress=False)
    GaussianMixtureHMM(10, 1, 3, max_jump=2).fit(data, n_iter=2, progress=False)   # can skip
    GaussianMixtureHMM(10, 1, 3, topology="ergodic").fit(data, n_iter=2, progress=False)


def test_bad_constructor_and_params():
    with pytest.raises(ValueError, match="topology"):
        GaussianMixtureHMM(3, 1, 3, topology="circular")
    with pytest.raises(ValueError, match="max_jump"):
        GaussianMixtureHMM(3, 1, 3, max_jump=0)
    with pytest.raises(ValueError, match="transmat must sum to 1"):
        GaussianMixtureHMM(2, 1, 1).set_params([1.0, 0], [[0.5, 0.6], [0, 1]], [[1.0], [1.0]],
                                               torch.zeros(2, 1, 1), torch.ones(2, 1, 1, 1))
    with pytest.raises(ValueError, match="covars must be positive definite"):
        GaussianMixtureHMM(2, 1, 1).set_params([1.0, 0], [[0.5, 0.5], [0, 1]], [[1.0], [1.0]],
                                               torch.zeros(2, 1, 1), -torch.ones(2, 1, 1, 1))
    with pytest.raises(ValueError, match=r"means must have shape \[2, 1, 1\]"):
        GaussianMixtureHMM(2, 1, 1).set_params([1.0, 0], [[0.5, 0.5], [0, 1]], [[1.0], [1.0]],
                                               torch.zeros(2, 1, 2), torch.ones(2, 1, 1, 1))


def test_no_import_cycle_and_no_symbols_per_call():
    """hmm.py never imports symbols.py (not even lazily): scoring, decoding, sampling and
    generation of one HMM run on the shared pure functions."""
    import subprocess
    import sys
    code = (
        "import sys, torch\n"
        "from torchmimesis.hmm import GaussianMixtureHMM\n"
        "h = GaussianMixtureHMM(3, 2, 2)\n"
        "x = torch.randn(2, 6, 2, dtype=torch.float64)\n"
        "m = torch.rand(2, 6, 2) > 0.3\n"
        "h.log_likelihood(x, m); h.viterbi(x, m); h.sample(5); h.generate(x, m)\n"
        "h.generate(x, m, method='conditional'); h.expected_trajectory(4)\n"
        "assert 'torchmimesis.symbols' not in sys.modules, sorted(sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_single_hmm_equals_its_one_symbol_stack():
    """GaussianMixtureHMM scores and decodes like ProtoSymbols.from_hmms([hmm]) (masked, padded)."""
    from torchmimesis.symbols import ProtoSymbols
    g = torch.Generator().manual_seed(4)
    seqs = [torch.randn(int(L), 3, generator=g, dtype=torch.float64) for L in (30, 25, 40)]
    hmm = GaussianMixtureHMM(4, 2, 3).fit(seqs, n_iter=3, progress=False)
    ps = ProtoSymbols.from_hmms([hmm], names=["a"])
    x = torch.randn(2, 20, 3, generator=g, dtype=torch.float64)
    mask = torch.rand(2, 20, 3, generator=g) > 0.3
    lengths = torch.tensor([20, 13])
    torch.testing.assert_close(hmm.log_likelihood(x, mask, lengths),
                               ps.log_likelihood(x, mask, lengths)[:, 0], rtol=0, atol=0)
    assert torch.equal(hmm.viterbi(x, mask, lengths), ps.viterbi(x, mask, lengths, symbol=0))
    for method in ("mean", "responsibility", "conditional"):
        y, s = hmm.generate(x, mask, lengths, method=method)
        y2, s2 = ps.generate(x, mask, lengths, symbol=0, method=method)
        torch.testing.assert_close(y, y2, rtol=0, atol=0, equal_nan=True)
        assert torch.equal(s, s2)


def test_bad_hmm_inputs():
    hmm = GaussianMixtureHMM(3, 1, 2)
    x = torch.randn(1, 5, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="D = 3"):
        hmm.log_likelihood(torch.randn(1, 5, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\[B, T, D\]"):
        hmm.viterbi(x[0])
    with pytest.raises(TypeError, match="mask"):
        hmm.log_likelihood(x, (x > 0.5).double())
    with pytest.raises(ValueError, match="method"):
        hmm.generate(x, method="posterior")
    with pytest.raises(ValueError, match="means"):
        hmm.generate(x, means=torch.zeros(2, 1, 4, dtype=torch.float64))


@pytest.mark.parametrize("name", ["startprob", "transmat", "weights", "means", "covars"])
@pytest.mark.parametrize("kind", ["complex", "bool", "text"])
def test_set_params_refuses_values_that_are_not_real(name, kind):
    """A complex parameter would lose its imaginary part in the cast: refused, naming it."""
    params = dict(zip(("startprob", "transmat", "weights", "means", "covars"),
                      (torch.as_tensor(p, **F64) for p in random_model(3, 2, 3, 0))))
    v = params[name]
    params[name] = {"complex": v.to(torch.complex128), "bool": v > 0,
                    "text": [["a"] * v.shape[-1]]}[kind]
    with pytest.raises(TypeError, match=name):
        GaussianMixtureHMM(3, 2, 3).set_params(**params)


@pytest.mark.parametrize("name,value,error", [
    ("n_states", True, TypeError), ("n_mix", True, TypeError), ("dim", True, TypeError),
    ("dim", 0, ValueError), ("n_mix", 1.0, TypeError), ("max_jump", False, TypeError)])
def test_constructor_refuses_bools_and_floats(name, value, error):
    kw = {"n_states": 3, "n_mix": 2, "dim": 3, "max_jump": 1, name: value}
    with pytest.raises(error, match=name):
        GaussianMixtureHMM(**kw)


@pytest.mark.parametrize("bad,error", [(0, ValueError), (True, TypeError), (3.0, TypeError)])
def test_sample_refuses_bad_frame_counts(bad, error):
    with pytest.raises(error, match="n_frames"):
        _model().sample(bad)
    with pytest.raises(error, match="n_frames"):
        _model().expected_trajectory(bad)


def test_lengths_as_a_list_and_complex_x():
    hmm = _model()
    x = torch.randn(2, 5, 3, **F64)
    torch.testing.assert_close(hmm.log_likelihood(x, lengths=[5, 3]),
                               hmm.log_likelihood(x, lengths=torch.tensor([5, 3])), rtol=0, atol=0)
    with pytest.raises(TypeError, match="lengths must hold integers"):
        hmm.log_likelihood(x, lengths=[5.0, 3.0])
    with pytest.raises(TypeError, match="x must be real"):
        hmm.log_likelihood(x.to(torch.complex128))


def test_overflowing_densities_name_the_cause():
    """Observations below the magnitude limit that still overflow the quadratic form against a
    tiny covariance: the message names x's magnitude and the covariances, not log_b."""
    pi, A, w, mu, cov = random_model(2, 1, 2, 0)
    hmm = from_np(pi, A, w, mu, cov * 1e-12)
    x = torch.full((1, 3, 2), 1e149, **F64)
    x[0, :, 1] = -1e149
    try:
        ll = hmm.log_likelihood(x)
    except ValueError as e:
        assert "x reaches" in str(e) and "log_b" not in str(e)
    else:
        assert not torch.isnan(ll).any()


def test_from_params_takes_tensors_and_set_params_takes_arrays_exactly():
    """from_params, a constructor, takes tensors (as ProtoSymbols does); set_params also takes
    hmmlearn's NumPy arrays and nested lists, keeping float64 values exact."""
    params = random_model(3, 2, 2, 1)
    for i, kind in enumerate(("list", "numpy")):
        args = [torch.as_tensor(p, **F64) for p in params]
        args[i * 4] = params[i * 4].tolist() if kind == "list" else params[i * 4]
        with pytest.raises(TypeError, match=("startprob", "covars")[i] + " must be a torch.Tensor"):
            GaussianMixtureHMM.from_params(*args)
    hmm = GaussianMixtureHMM(3, 2, 2, topology="ergodic").set_params(
        *(p.tolist() for p in params))
    for name, p in zip(("startprob", "transmat", "weights", "means", "covars"), params):
        assert torch.equal(getattr(hmm, name), torch.as_tensor(p, **F64)), name
