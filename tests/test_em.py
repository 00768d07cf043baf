"""EM's reliability: bad options and data refused by name, the best iterate returned, centred
covariance statistics under offsets and scales, degenerate and real data.

References: hmmlearn (its E-step log-likelihood and its M-step, which centres the covariance on
the old means from the residuals themselves), an independent forward pass (the scoring path,
not the E-step) for the log-likelihood of the returned parameters, and the closed form of EM's
affine equivariance: the fit of ``x s + o`` is the fit of ``x`` with means ``mu s + o``,
covariances ``Sigma s^2`` and log-likelihoods shifted by ``-n_frames D log s``.
"""
import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from torchmimesis import em
from torchmimesis.em import fit_em, pad_by_symbol
from torchmimesis.em_init import init_params
from torchmimesis.em_steps import e_step, m_step
from torchmimesis.hmm import GaussianMixtureHMM
from torchmimesis.symbols import ProtoSymbols

F64 = dict(dtype=torch.float64)
PARAMS = ("startprob", "transmat", "weights", "means", "covars")


def random_walks(n=3, T=60, D=3, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(T + 7 * i, D, generator=g, **F64).cumsum(0).to(dtype) for i in range(n)]


def toy(seed=0, n=4, D=3):
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        T = int(torch.randint(25, 40, (1,), generator=g))
        t = torch.linspace(0, 1, T, **F64)[:, None]
        out.append(torch.cat([torch.sin(6 * t + d) for d in range(D)], 1)
                   + 0.1 * torch.randn(T, D, generator=g, **F64))
    return out


def total_loglik(model, seqs):
    """The returned parameters' log-likelihood by the scoring path (gmm_log_prob + forward)."""
    if isinstance(model, GaussianMixtureHMM):
        return sum(float(model.log_likelihood(s[None].to(model.means.dtype))[0]) for s in seqs)
    return sum(float(model.log_likelihood(s[None].to(model.means.dtype))[0, 0]) for s in seqs)


def assert_valid_fit(model, seqs, reg_covar, rtol=1e-9):
    """Finite, positive definite (eigenvalues >= reg_covar / 2), best iterate returned."""
    for n in PARAMS:
        assert torch.isfinite(getattr(model, n)).all(), n
    c = model.covars.double()
    ev = torch.linalg.eigvalsh(0.5 * (c + c.transpose(-1, -2)))
    assert float(ev.min()) >= 0.5 * reg_covar * (1 - 1e-3), float(ev.min())
    torch.linalg.cholesky(model.covars)
    hist = np.array(model.fit_history)
    info = model.fit_info if isinstance(model, GaussianMixtureHMM) else model.meta
    b = info["best_iteration"]
    assert info["best_log_likelihood"] == hist.max() == hist[b]
    # the history rises to its best; only a final entry may be lower (EM stopped on it)
    assert b in (len(hist) - 1, len(hist) - 2)
    assert (np.diff(hist[: b + 1]) >= -64 * np.finfo(np.float64).eps * np.abs(hist[1:b + 1])).all()
    assert info["converged"] == (info["stop_reason"] == "tolerance")
    got = total_loglik(model, seqs)
    assert abs(got - hist[b]) <= rtol * abs(hist[b]) + 1e-9, (got, hist[b])


# ----------------------------------------------------------------------------- bad options

def _fit_hmm(**kw):
    kw.setdefault("n_iter", 2)
    return GaussianMixtureHMM(3, 2, 3).fit(toy(0), progress=False, **kw)


def _fit_symbols(**kw):
    kw.setdefault("n_iter", 2)
    return ProtoSymbols.fit({"a": toy(0), "b": toy(1)}, n_states=3, n_mix=2, progress=False, **kw)


def _fit_em(**kw):
    data = toy(0)
    p = init_params(data, [0] * len(data), 1, 3, 2)
    return fit_em(data, [0] * len(data), p, progress=False, **kw)


FITS = {"GaussianMixtureHMM.fit": _fit_hmm, "ProtoSymbols.fit": _fit_symbols, "fit_em": _fit_em}
BAD_OPTIONS = [
    ("reg_covar", 0.0, ValueError), ("reg_covar", -0.5, ValueError),
    ("reg_covar", math.nan, ValueError), ("reg_covar", math.inf, ValueError),
    ("reg_covar", "1e-3", TypeError), ("reg_covar", True, TypeError),
    ("n_iter", -1, ValueError), ("n_iter", True, TypeError), ("n_iter", 2.0, TypeError),
    ("n_iter", "3", TypeError),
    ("tol", math.nan, ValueError), ("tol", -1.0, ValueError), ("tol", math.inf, ValueError),
    ("tol", "0.1", TypeError),
]


@pytest.mark.parametrize("fit", list(FITS))
@pytest.mark.parametrize("name,value,error", BAD_OPTIONS,
                         ids=[f"{n}={v!r}" for n, v, _ in BAD_OPTIONS])
def test_bad_em_options_are_refused_by_name(fit, name, value, error):
    with pytest.raises(error, match=name):
        FITS[fit](**{name: value})


@pytest.mark.parametrize("fit", ["GaussianMixtureHMM.fit", "fit_em"])
@pytest.mark.parametrize("update", ["xyz", "", "ss", "stmq", 3, None])
def test_bad_update_letters_are_refused(fit, update):
    with pytest.raises((ValueError, TypeError), match="update"):
        FITS[fit](update=update)
    with pytest.raises((ValueError, TypeError), match="update"):
        data = toy(0)
        p = init_params(data, [0] * len(data), 1, 3, 2)
        m_step(e_step(*pad_by_symbol(data, [0] * len(data), 1), *p), *p, update=update)


@pytest.mark.parametrize("fit", ["GaussianMixtureHMM.fit", "ProtoSymbols.fit"])
@pytest.mark.parametrize("seed,error", [(-1, ValueError), (1.5, TypeError), (True, TypeError),
                                        ("0", TypeError)])
def test_bad_seed_is_refused(fit, seed, error):
    with pytest.raises(error, match="seed"):
        FITS[fit](seed=seed)


@pytest.mark.parametrize("name,value,error", [
    ("n_states", 0, ValueError), ("n_states", -2, ValueError), ("n_states", True, TypeError),
    ("n_states", 2.5, TypeError), ("n_mix", 0, ValueError), ("n_mix", True, TypeError),
    ("n_mix", 2.0, TypeError), ("max_jump", 0, ValueError), ("max_jump", True, TypeError),
    ("topology", "circular", ValueError)])
def test_bad_model_sizes_are_refused(name, value, error):
    kw = {"n_states": 3, "n_mix": 2, "max_jump": 1, "topology": "left-to-right", name: value}
    with pytest.raises(error, match=name):
        ProtoSymbols.fit({"a": toy(0)}, progress=False, n_iter=1, **kw)
    with pytest.raises(error, match=name):
        GaussianMixtureHMM(kw["n_states"], kw["n_mix"], 3, topology=kw["topology"],
                           max_jump=kw["max_jump"])


@pytest.mark.parametrize("dtype", [torch.int64, torch.float16, torch.bfloat16, torch.complex128,
                                   "float64"])
def test_bad_model_dtype_is_refused(dtype):
    with pytest.raises(TypeError, match="dtype"):
        _fit_symbols(dtype=dtype)
    with pytest.raises(TypeError, match="dtype"):
        GaussianMixtureHMM(3, 2, 3, dtype=dtype)


# ----------------------------------------------------------------------------- bad data

@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.int64, torch.int32,
                                   torch.bool, torch.complex64, torch.complex128])
def test_training_data_of_another_kind_is_refused(dtype):
    x = (torch.randn(30, 3, **F64) * 3).to(dtype)
    with pytest.raises(TypeError, match=r"sequences\[0\]"):
        GaussianMixtureHMM(3, 1, 3).fit([x], progress=False)
    with pytest.raises(TypeError, match=r"dataset\['a'\]\[1\]"):
        ProtoSymbols.fit({"a": [torch.randn(30, 3, **F64), x]}, n_states=3, progress=False)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_incomplete_training_data_is_refused(value):
    x = torch.randn(30, 3, **F64)
    x[7, 2] = value
    with pytest.raises(ValueError, match=r"sequences\[1\] must be finite.*\[7, 2\]"):
        GaussianMixtureHMM(3, 1, 3).fit([torch.randn(30, 3, **F64), x], progress=False)


@pytest.mark.parametrize("dtype,big", [(torch.float64, 1e150), (torch.float64, 1e200),
                                       (torch.float64, 1e300), (torch.float32, 1e16),
                                       (torch.float32, 1e30)])
def test_data_whose_squares_overflow_is_refused_naming_the_cause(dtype, big):
    x = torch.randn(30, 3, **F64) * big
    with pytest.raises(ValueError, match=r"sequences\[0\] has values up to .* overflows"):
        GaussianMixtureHMM(3, 1, 3, dtype=dtype).fit([x.to(dtype)], progress=False)
    with pytest.raises(ValueError, match=r"dataset\['a'\]\[0\] has values up to .* overflows"):
        ProtoSymbols.fit({"a": [x.to(dtype)]}, n_states=3, dtype=dtype, progress=False)


@pytest.mark.parametrize("dtype,big", [(torch.float64, 1e140), (torch.float32, 1e14)])
def test_data_just_below_the_limit_trains(dtype, big):
    """Large but representable magnitudes give a valid model (no 'log_b contains NaN')."""
    seqs = [s * big for s in random_walks(dtype=dtype)]
    reg = 1e-3 * big ** 2
    hmm = GaussianMixtureHMM(4, 2, 3, dtype=dtype).fit(seqs, n_iter=5, reg_covar=reg,
                                                       progress=False)
    assert torch.isfinite(hmm.means).all() and torch.isfinite(hmm.covars).all()
    torch.linalg.cholesky(hmm.covars.double())


@pytest.mark.parametrize("bad,error,match", [
    ("not a list", TypeError, "list"), (3, TypeError, "list"), ({"a": 1}, TypeError, "list"),
    ([torch.zeros(5)], ValueError, r"\[T, D\]"), (torch.zeros(2, 3, 4, 5), ValueError, r"\[T, D\]"),
    ([[1.0, 2.0]], TypeError, "Tensor")])
def test_bad_sequence_containers_are_refused(bad, error, match):
    with pytest.raises(error, match=match):
        GaussianMixtureHMM(3, 1, 3).fit(bad, progress=False)


@pytest.mark.parametrize("key", [0, "", None])
def test_bad_class_names_are_refused(key):
    with pytest.raises(TypeError, match="dataset keys must be non-empty strings"):
        ProtoSymbols.fit({key: toy(0)}, n_states=3, progress=False)


def test_a_3d_tensor_class_is_its_equal_length_sequences():
    """``{name: Tensor[S, T, D]}`` is S sequences of T frames: the same model as the list, and
    counted as S in meta["n_sequences"]."""
    g = torch.Generator().manual_seed(3)
    t = torch.linspace(0, 1, 30, **F64)[None, :, None]
    batch = torch.sin(6 * t + torch.arange(3, **F64)) + 0.1 * torch.randn(4, 30, 3, generator=g, **F64)
    other = toy(2)
    a = ProtoSymbols.fit({"a": batch, "b": other}, n_states=3, n_mix=2, n_iter=3, progress=False)
    b = ProtoSymbols.fit({"a": list(batch), "b": other}, n_states=3, n_mix=2, n_iter=3,
                         progress=False)
    assert a.meta["n_sequences"] == {"a": 4, "b": len(other)}
    for n in PARAMS:
        assert torch.equal(getattr(a, n), getattr(b, n))


# ----------------------------------------------------------------------------- best iterate

def test_a_decrease_stops_em_and_the_best_iterate_is_returned(monkeypatch):
    """An M-step that makes the model worse (its means moved far away) at the third step: EM
    stops on the decrease, is not converged, and returns the iterate before it."""
    real = em.m_step
    calls = []

    def worse_on_third(stats, *params, **kw):
        out = list(real(stats, *params, **kw))
        calls.append(1)
        if len(calls) == 3:
            out[3] = out[3] + 5.0
        return tuple(out)

    monkeypatch.setattr(em, "m_step", worse_on_third)
    data = toy(1)
    hmm = GaussianMixtureHMM(4, 2, 3).fit(data, n_iter=10, tol=-math.inf, progress=False)
    hist = hmm.fit_history
    assert len(hist) == 4 and hist[3] < hist[2]
    assert hmm.fit_info == {"converged": False, "stop_reason": "decrease", "best_iteration": 2,
                            "best_log_likelihood": hist[2], "n_iterations": 3}
    assert not hmm.converged
    assert_valid_fit(hmm, data, 1e-3)
    calls.clear()
    ps = ProtoSymbols.fit({"a": data}, n_states=4, n_mix=2, n_iter=10, tol=-math.inf,
                          progress=False)
    assert ps.meta["stop_reason"] == "decrease" and ps.meta["converged"] is False
    assert_valid_fit(ps, data, 1e-3)


@pytest.mark.parametrize("topology", ["left-to-right", "ergodic"])
def test_history_counts_every_evaluated_iterate(topology):
    """``fit_history[i]`` is the log-likelihood after i M-steps; without convergence the last
    M-step's parameters are evaluated too (n_iter + 1 entries) and returned when best."""
    data = toy(2)
    hmm = GaussianMixtureHMM(4, 2, 3, topology=topology).fit(data, n_iter=6, tol=-math.inf,
                                                             progress=False)
    assert len(hmm.fit_history) == 7
    assert hmm.fit_info["stop_reason"] == "n_iter" and not hmm.converged
    assert hmm.fit_info["best_iteration"] == 6 and hmm.fit_info["n_iterations"] == 6
    assert_valid_fit(hmm, data, 1e-3)


def test_a_decrease_from_reg_covar_stops_em():
    """reg_covar = 1e-3 is a tenth of these data's noise variance: EM's regularized map then
    lowers the likelihood after iteration 36 (and keeps lowering it). EM stops there and
    returns iteration 36, not a later, worse one."""
    data = toy(3)
    hmm = GaussianMixtureHMM(4, 2, 3).fit(data, n_iter=300, tol=1e-6, progress=False)
    h = hmm.fit_history
    assert hmm.fit_info["stop_reason"] == "decrease" and not hmm.converged
    assert h[-1] < h[-2] and hmm.fit_info["best_iteration"] == len(h) - 2
    assert_valid_fit(hmm, data, 1e-3)


def test_convergence_means_the_tolerance_was_met():
    data = toy(0)
    hmm = GaussianMixtureHMM(4, 2, 3).fit(data, n_iter=300, tol=1e-6, progress=False)
    h = hmm.fit_history
    assert hmm.converged and hmm.fit_info["stop_reason"] == "tolerance"
    assert 0 <= h[-1] - h[-2] < 1e-6 * abs(h[-2])
    assert_valid_fit(hmm, data, 1e-3)


def test_n_iter_zero_evaluates_the_initial_model():
    data = toy(4)
    p = init_params(data, [0] * len(data), 1, 4, 2)
    out, hist, hist_k, info = fit_em(data, [0] * len(data), p, n_iter=0, progress=False)
    assert len(hist) == 1 and hist_k.shape == (1, 1) and info["best_iteration"] == 0
    for a, b in zip(out, p):
        assert torch.equal(a, b)


def test_returned_log_likelihood_equals_hmmlearn_score():
    """The log-likelihood EM reports for the returned parameters is hmmlearn's score of them."""
    hmmlearn_hmm = pytest.importorskip("hmmlearn.hmm")
    data = toy(5)
    hmm = GaussianMixtureHMM(3, 2, 3, topology="ergodic").fit(data, n_iter=5, progress=False)
    ref = hmmlearn_hmm.GMMHMM(n_components=3, n_mix=2, covariance_type="full", init_params="")
    ref.startprob_, ref.transmat_ = hmm.startprob.numpy(), hmm.transmat.numpy()
    ref.weights_, ref.means_, ref.covars_ = hmm.weights.numpy(), hmm.means.numpy(), hmm.covars.numpy()
    ref.n_features = 3
    want = sum(ref.score(s.numpy()) for s in data)
    assert abs(hmm.fit_info["best_log_likelihood"] - want) <= 1e-9 * abs(want)


# ----------------------------------------------------------------------------- offsets, scales

def test_one_em_step_under_an_offset_equals_hmmlearn():
    """Data offset by 1e6: the M-step (reg_covar = 0) against hmmlearn's, which forms the
    covariance from the residuals about the OLD means (ours is the exact ML one, so the two
    differ by (mu_new - mu_old)(mu_new - mu_old)^T), and the E-step log-likelihood."""
    hmmlearn_hmm = pytest.importorskip("hmmlearn.hmm")
    rng = np.random.default_rng(0)
    N, M, D, off = 3, 2, 2, 1e6
    seqs = [rng.normal(size=(40, D)).cumsum(0) * 0.3 + off for _ in range(3)]
    X = np.concatenate(seqs)
    pi, A = np.full(N, 1 / N), np.full((N, N), 1 / N)
    w = np.full((N, M), 1 / M)
    mu = X[rng.choice(len(X), N * M, replace=False)].reshape(N, M, D)
    cov = np.broadcast_to(np.cov(X.T) + 0.1 * np.eye(D), (N, M, D, D)).copy()
    ref = hmmlearn_hmm.GMMHMM(n_components=N, n_mix=M, covariance_type="full", init_params="",
                              n_iter=1, tol=-np.inf, params="stmcw", min_covar=0.0)
    ref.startprob_, ref.transmat_, ref.weights_, ref.means_, ref.covars_ = pi, A, w, mu, cov
    ref.n_features = D
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref.fit(X, lengths=[len(s) for s in seqs])
    t = [torch.as_tensor(p, **F64)[None] for p in (pi, A, w, mu, cov)]
    stats = e_step(*pad_by_symbol([torch.as_tensor(s) for s in seqs], [0, 0, 0], 1), *t)
    assert abs(float(stats["loglik"][0]) - ref.monitor_.history[0]) <= 1e-9 * abs(ref.monitor_.history[0])
    _, _, w2, mu2, cv2 = m_step(stats, *t, reg_covar=0.0)
    np.testing.assert_allclose(w2[0].numpy(), ref.weights_, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(mu2[0].numpy(), ref.means_, rtol=1e-12, atol=1e-7)
    dm = ref.means_ - mu
    np.testing.assert_allclose(cv2[0].numpy() + dm[..., :, None] * dm[..., None, :], ref.covars_,
                               rtol=1e-6, atol=1e-8)


OFFSET_SCALE = ([(torch.float64, o, s) for o in (0.0, 1e3, 1e6, 1e8) for s in (1e-6, 1.0, 1e6)]
                + [(torch.float32, o, s) for o in (0.0, 1e2, 1e4) for s in (1e-6, 1.0, 1e6)])


def _data_rounding(dtype, offset, scale):
    """How well x s + o still holds x: its rounding relative to the data's unit spread."""
    return torch.finfo(dtype).eps * (1.0 + offset / scale)


@pytest.mark.parametrize("dtype,offset,scale", OFFSET_SCALE,
                         ids=[f"{str(d)[6:]}-o{o:g}-s{s:g}" for d, o, s in OFFSET_SCALE])
def test_offsets_and_scales(dtype, offset, scale):
    """Random walks, 3 sequences, 4 states, 2 mixtures, under x s + o: a valid model, and (where
    x s + o still represents x) the transformed fit of x."""
    base = random_walks()
    reg = 1e-3
    seqs = [(x * scale + offset).to(dtype) for x in base]
    hmm = GaussianMixtureHMM(4, 2, 3, dtype=dtype).fit(seqs, n_iter=8, reg_covar=reg * scale ** 2,
                                                       tol=-math.inf, progress=False)
    assert_valid_fit(hmm, [s.double() for s in seqs], reg * scale ** 2,
                     rtol=1e-9 if dtype == torch.float64 else 1e-4)
    rel = _data_rounding(dtype, offset, scale)
    if rel > 2e-3:
        return                                   # the data no longer hold x: validity only
    ref = GaussianMixtureHMM(4, 2, 3).fit(base, n_iter=8, reg_covar=reg, tol=-math.inf,
                                          progress=False)
    tol = max(1e3 * rel, 1e-10) if dtype == torch.float64 else 1e-3 + rel
    assert len(hmm.fit_history) == len(ref.fit_history)
    np.testing.assert_allclose(hmm.transmat.double(), ref.transmat, atol=tol * 10, rtol=0)
    np.testing.assert_allclose(hmm.weights.double(), ref.weights, atol=tol * 10, rtol=0)
    np.testing.assert_allclose((hmm.means.double() - offset) / scale, ref.means, atol=tol * 30,
                               rtol=0)
    np.testing.assert_allclose(hmm.covars.double() / scale ** 2, ref.covars, atol=tol * 30,
                               rtol=tol)
    n_frames = sum(s.shape[0] for s in base)
    shift = -n_frames * 3 * math.log(scale)
    np.testing.assert_allclose(np.array(hmm.fit_history) - shift, ref.fit_history, rtol=tol,
                               atol=tol * 10)


# ----------------------------------------------------------------------------- degenerate, real

def _degenerate(case):
    g = torch.Generator().manual_seed(0)
    if case == "constant_joint":
        return [torch.cat([torch.randn(30, 2, generator=g, **F64), torch.full((30, 1), 0.3, **F64)], 1)
                for _ in range(3)], dict(n_states=5)
    if case == "identical_sequences":
        s = torch.randn(25, 3, generator=g, **F64).cumsum(0)
        return [s.clone() for _ in range(4)], dict(n_states=4)
    if case == "fewer_frames_than_states":
        return [torch.randn(3, 3, generator=g, **F64), torch.randn(2, 3, generator=g, **F64)], \
            dict(n_states=6, topology="ergodic")
    if case == "one_sequence":
        return [torch.randn(40, 3, generator=g, **F64).cumsum(0)], dict(n_states=4)
    if case == "constant_sequence":
        return [torch.full((20, 3), 2.5, **F64)], dict(n_states=3)
    if case == "offset_constant_joint":
        return [torch.cat([torch.randn(30, 2, generator=g, **F64), torch.full((30, 1), 1e7, **F64)], 1)
                for _ in range(3)], dict(n_states=4)
    if case == "tiny_scale":
        return [1e-6 * torch.randn(30, 3, generator=g, **F64).cumsum(0) + 1e3 for _ in range(3)], \
            dict(n_states=4)
    raise KeyError(case)


DEGENERATE = ["constant_joint", "identical_sequences", "fewer_frames_than_states", "one_sequence",
              "constant_sequence", "offset_constant_joint", "tiny_scale"]


@pytest.mark.parametrize("case", DEGENERATE)
@pytest.mark.parametrize("reg_covar", [1e-3, 1e-8])
def test_degenerate_sets_give_a_valid_model(case, reg_covar):
    data, kw = _degenerate(case)
    hmm = GaussianMixtureHMM(kw["n_states"], 2, 3, topology=kw.get("topology", "left-to-right"))
    hmm.fit(data, n_iter=10, reg_covar=reg_covar, progress=False)
    assert_valid_fit(hmm, data, reg_covar, rtol=1e-7)
    ps = ProtoSymbols.fit({"a": data, "b": [d.flip(0) for d in data]}, n_mix=2, n_iter=10,
                          reg_covar=reg_covar, progress=False, **kw)
    for k, name in enumerate(ps.names):
        assert torch.isfinite(ps.means[k]).all()
    torch.linalg.cholesky(ps.covars)
    assert ps.meta["best_log_likelihood"] == max(ps.fit_history)


def test_real_motion_set_gives_a_valid_model(mdb_dir):
    from torchmimesis.data import load_motion_dir
    data = load_motion_dir(mdb_dir)
    names = sorted(data)[:3]
    ds = {n: data[n][:4] for n in names}
    for reg in (1e-3, 1e-6):
        ps = ProtoSymbols.fit(ds, n_states=6, n_mix=2, n_iter=6, reg_covar=reg, progress=False)
        for n in PARAMS:
            assert torch.isfinite(getattr(ps, n)).all(), n
        ev = torch.linalg.eigvalsh(ps.covars)
        assert float(ev.min()) >= 0.5 * reg
        hist = ps.fit_history
        b = ps.meta["best_iteration"]
        assert ps.meta["best_log_likelihood"] == max(hist) == hist[b]
        got = sum(float(ps.log_likelihood(s[None])[0, k]) for k, n in enumerate(ps.names)
                  for s in ds[n])
        assert abs(got - hist[b]) <= 1e-8 * abs(hist[b])


# ----------------------------------------------------------------------------- property


@settings(max_examples=20, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), offset=st.floats(-1e8, 1e8), log_scale=st.floats(-6, 6),
       n_states=st.integers(1, 5), n_mix=st.integers(1, 3), ergodic=st.booleans())
def test_any_offset_and_scale_gives_a_valid_model(seed, offset, log_scale, n_states, n_mix,
                                                  ergodic):
    """Whatever the offset, scale and model size: finite, positive definite, best iterate."""
    scale = 10.0 ** log_scale
    seqs = [x * scale + offset for x in random_walks(n=2, T=20, D=2, seed=seed)]
    reg = 1e-3 * scale ** 2
    hmm = GaussianMixtureHMM(n_states, n_mix, 2, topology="ergodic" if ergodic else "left-to-right")
    hmm.fit(seqs, n_iter=4, reg_covar=reg, progress=False, seed=seed)
    assert_valid_fit(hmm, seqs, reg, rtol=1e-6)
