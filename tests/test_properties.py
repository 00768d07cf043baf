"""Property-based tests (hypothesis) over the public entry points, each against an independent
reference: brute-force enumeration of state paths and a NumPy/SciPy forward algorithm for the
likelihoods, the closed-form camera for the projections, OpenCV's solvePnP and the ground truth
for the poses; on arbitrary input the entry points either succeed with finite results or raise
ValueError/TypeError, and the loaders refuse any bytes with a ValueError naming the file.

The examples are derandomized (the ``ci`` profile of conftest.py) and bounded per test, so a run
is deterministic.
"""
from __future__ import annotations

import itertools
import math
import string

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, event, given, settings, strategies as st
from scipy.linalg import solve_triangular
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from torchmimesis import (Camera, Humanoid, Mimesis, ProtoSymbols, estimate_pose, load_beh, observe,
                          pose_to_matrix)
from torchmimesis.checks import check_int, check_lengths, check_number

F64 = torch.float64
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


# ------------------------------------------------------------------------------ references

def _random_symbols(rng, K, N, M, D, dtype=F64):
    """Random stochastic A, pi, c and SPD covariances (no topology zeros)."""
    A = rng.dirichlet(np.ones(N), size=(K, N))
    pi = rng.dirichlet(np.ones(N), size=K)
    w = rng.dirichlet(np.ones(M), size=(K, N))
    mu = rng.normal(size=(K, N, M, D))
    L = rng.normal(size=(K, N, M, D, D)) * 0.5
    cov = L @ np.swapaxes(L, -1, -2) + 0.3 * np.eye(D)
    t = lambda a: torch.tensor(a, dtype=dtype)  # noqa: E731
    return ProtoSymbols(t(pi), t(A), t(w), t(mu), t(cov), names=[f"s{k}" for k in range(K)])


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
    s = _random_symbols(rng, K, N, M, D)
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
    s = _random_symbols(rng, 2, 3, 2, 3)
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


# ------------------------------------------------------------------------------ observe

@pytest.fixture(scope="module")
def body():
    return Humanoid.default(), Camera.default()


def _project_ref(cam, p):
    """The camera's closed form (eq 2-4) in NumPy: ``p [..., 3]`` in {C} -> pixels."""
    f, su, sv = float(cam.focal), *cam.pixel_size.tolist()
    cu, cv = cam.center.tolist()
    kappa = float(cam.kappa)
    d = f * p[..., :2] / p[..., 2:3]
    r2 = (d ** 2).sum(-1, keepdims=True)
    q = np.sqrt(1 - 4 * kappa * r2)
    return 2 * d / (1 + q) / np.array([su, sv]) + np.array([cu, cv])


poses = st.tuples(st.floats(-0.5, 0.5), st.floats(-0.4, 0.4), st.floats(2.0, 6.0), st.floats(-180, 180),
                  st.floats(-10, 10), st.floats(-10, 10))


@settings(max_examples=25, **SETTINGS)
@given(pose=poses, seed=st.integers(0, 2 ** 31 - 1), T=st.integers(1, 5), noise=st.sampled_from([0.0, 0.7]))
def test_observe_projects_visible_markers(body, pose, seed, T, noise):
    """Visible markers sit at the closed-form projection of R p + t (plus the seeded noise);
    hidden ones are NaN; every visible pixel is finite."""
    h, cam = body
    lo, hi = h.joint_limits
    lo, hi = lo.clamp(-1.0, 1.0), hi.clamp(-1.0, 1.0)
    g = torch.Generator().manual_seed(seed)
    theta = lo + (hi - lo) * torch.rand(T, h.n_joints, generator=g, dtype=F64)
    T_CD = pose_to_matrix(torch.tensor(pose, dtype=F64))
    gen = torch.Generator().manual_seed(seed)
    uv, vis = observe(h, theta, T_CD, cam, noise_px=noise, generator=gen)
    assert uv.shape == (T, h.n_markers, 2) and vis.shape == (T, h.n_markers) and vis.dtype == torch.bool
    p = h.marker_positions(theta).numpy() @ T_CD[:3, :3].numpy().T + T_CD[:3, 3].numpy()
    ref = _project_ref(cam, p)
    v = vis.numpy()
    assert np.isnan(uv.numpy()[~v]).all()
    assert np.isfinite(uv.numpy()[v]).all()
    assert (p[..., 2][v] > 0).all()
    err = np.abs(uv.numpy()[v] - ref[v])
    assert err.size == 0 or err.max() < (1e-6 if noise == 0 else 8 * noise)
    if noise == 0:  # a visible marker is inside the image
        W, H = cam.image_size
        assert ((ref[v] >= -0.5) & (ref[v] <= np.array([W, H]) - 0.5)).all()


# ------------------------------------------------------------------------------ estimate_pose

# yaw 0 is the profile view (the static markers lie in the body's plane): keep at least 20 degrees from it
front_poses = st.tuples(st.floats(-0.5, 0.5), st.floats(-0.4, 0.4), st.floats(2.0, 6.0),
                        st.one_of(st.floats(20, 160), st.floats(-160, -20)), st.floats(-10, 10), st.floats(-10, 10))


@settings(max_examples=25, **SETTINGS)
@given(pose=front_poses, method=st.sampled_from(["refined", "paper"]))
def test_estimate_pose_recovers_a_rigid_pose(body, pose, method):
    """From the noiseless pixels of the visible static markers the pose is the true one, and
    OpenCV's solvePnP on the undistorted pixels finds the same."""
    h, cam = body
    T_CD = pose_to_matrix(torch.tensor(pose, dtype=F64))
    uv, vis = observe(h, torch.zeros(1, h.n_joints, dtype=F64), T_CD, cam)
    s_idx = h.static_marker_indices
    assume(int(vis[0, s_idx].sum()) >= 4)
    T = estimate_pose(uv, vis, h, cam, method=method)[0]
    tol_t = 1e-5 if method == "refined" else 5e-2
    np.testing.assert_allclose(T[:3, 3].numpy(), T_CD[:3, 3].numpy(), atol=tol_t)
    np.testing.assert_allclose(T[:3, :3].numpy(), T_CD[:3, :3].numpy(), atol=tol_t * 10)
    cv2 = pytest.importorskip("cv2")
    v = vis[0, s_idx].numpy()
    model = h.static_marker_positions().numpy()[v]
    ray = cam.backproject(uv[0, s_idx][vis[0, s_idx]]).numpy()
    img = (ray[:, :2] / ray[:, 2:3]).astype(np.float64)
    R0, _ = cv2.Rodrigues(T[:3, :3].numpy())
    ok, rvec, tvec = cv2.solvePnP(model, img, np.eye(3), None, rvec=R0.copy(), tvec=T[:3, 3].numpy().copy(),
                                  useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    if method == "refined":
        np.testing.assert_allclose(tvec.ravel(), T[:3, 3].numpy(), atol=1e-5)


# ------------------------------------------------------------------------------ imitate

@pytest.fixture(scope="module")
def recognizer(body):
    from torchmimesis.synthetic import synthetic_motions

    h, cam = body
    ds = synthetic_motions(seed=0, n_patterns=2, motions=["squat", "punch"])
    ds = {k: [v[:20] for v in vs] for k, vs in ds.items()}
    syms = ProtoSymbols.fit(ds, n_states=3, n_mix=1, n_iter=3, progress=False)
    return Mimesis(syms, h, cam), ds


@pytest.mark.slow
@settings(max_examples=30, **SETTINGS)
@given(pose=poses, seed=st.integers(0, 2 ** 31 - 1), T=st.integers(1, 12), p_hide=st.floats(0, 1),
       noise=st.sampled_from([0.0, 1.0, 5.0]), strategy=st.sampled_from(["I", "II", "ray"]),
       garbage=st.sampled_from([np.nan, np.inf, 1e9, 0.0]))
def test_imitate_is_finite_or_refuses(body, recognizer, pose, seed, T, p_hide, noise, strategy, garbage):
    """Any observation (random pose, visibility, noise; anything where hidden) gives a finite
    imitation of one of the symbols, or a ValueError/TypeError, never another exception."""
    h, cam = body
    mim, ds = recognizer
    g = torch.Generator().manual_seed(seed)
    theta = ds["squat"][0][:T]
    uv, vis = observe(h, theta, pose_to_matrix(torch.tensor(pose, dtype=F64)), cam, noise_px=noise, generator=g)
    hide = torch.rand(vis.shape, generator=g, dtype=F64) < p_hide
    vis = vis & ~hide
    uv = torch.where(vis[..., None], uv, torch.full_like(uv, float(garbage)))
    try:
        r = mim.imitate(uv, vis, strategy=strategy)
    except (ValueError, TypeError) as e:
        assert str(e)
        event("refused")
        return
    event("imitated")
    assert r.label in mim.names
    assert r.joint_angles.shape == (T, h.n_joints) and torch.isfinite(r.joint_angles).all()
    assert torch.isfinite(r.scores).all() and torch.isfinite(r.T_CD).all()


# ------------------------------------------------------------------------------ loaders

@settings(max_examples=60, **SETTINGS)
@given(blob=st.binary(max_size=600), keep=st.integers(0, 4000))
def test_symbols_load_any_bytes(tmp_path_factory, blob, keep):
    """ProtoSymbols.load on random bytes, or on a prefix of a good file followed by random bytes,
    raises ValueError naming the file (or loads, for an untouched good file)."""
    d = tmp_path_factory.mktemp("load")
    good = _good_blob()
    data = good[:keep] + blob
    p = d / "f.safetensors"
    p.write_bytes(data)
    if data == good:
        ProtoSymbols.load(p)
        return
    with pytest.raises(ValueError, match="f.safetensors"):
        ProtoSymbols.load(p)


_GOOD: list = []


def _good_blob():
    if not _GOOD:
        s = _random_symbols(np.random.default_rng(0), 2, 2, 1, 2)
        import tempfile
        from pathlib import Path
        with tempfile.TemporaryDirectory() as d:
            _GOOD.append(s.save(Path(d) / "g.safetensors").read_bytes())
    return _GOOD[0]


beh_text = st.lists(st.one_of(
    st.sampled_from(["#dof 20", "#num_of_poses 2", "#num_of_poses x", "#angle_type 1", "#angle_type 0",
                     "#sampling_time 33", "#label kick", "#label", "#type_tag", "", "nan", "1e999"]),
    st.lists(st.sampled_from(["33", "0.1", "-1", "x", "nan", "inf", "", "1e308"]), min_size=1, max_size=23)
    .map(",".join),
    st.text(string.printable, max_size=40)), max_size=8).map("\n".join)


@settings(max_examples=80, **SETTINGS)
@given(text=beh_text)
def test_load_beh_any_text(tmp_path_factory, text):
    """load_beh on any text returns finite angles with one row per frame and 20 columns, or
    raises ValueError naming the file."""
    p = tmp_path_factory.mktemp("beh") / "m1.beh"
    p.write_text(text)
    try:
        label, theta = load_beh(p)
    except ValueError as e:
        assert "m1.beh" in str(e), e
        return
    assert theta.dim() == 2 and theta.shape[1] == 20 and theta.shape[0] >= 1
    assert torch.isfinite(theta).all() and isinstance(label, str) and label


@settings(max_examples=40, **SETTINGS)
@given(blob=st.binary(max_size=300))
def test_load_beh_any_bytes(tmp_path_factory, blob):
    p = tmp_path_factory.mktemp("behb") / "b.beh"
    p.write_bytes(blob)
    try:
        load_beh(p)
    except ValueError as e:
        assert "b.beh" in str(e), e


@settings(max_examples=40, **SETTINGS)
@given(blob=st.binary(max_size=300), suffix=st.sampled_from([".npz", ".pt", ".safetensors", ".npy"]))
def test_load_observation_any_bytes(tmp_path_factory, blob, suffix):
    """The recognize command's observation reader refuses any bytes with a ValueError naming the file."""
    from torchmimesis.data import load_observation

    p = tmp_path_factory.mktemp("obs") / f"o{suffix}"
    p.write_bytes(blob)
    with pytest.raises(ValueError, match=f"o{suffix}"):
        load_observation(str(p))


@settings(max_examples=40, **SETTINGS)
@given(text=st.text(max_size=200))
def test_humanoid_any_urdf_text(text):
    """Humanoid on arbitrary text builds a body or raises ValueError/TypeError, never another exception."""
    try:
        Humanoid(text, ["waist"], [])
    except (ValueError, TypeError) as e:
        assert str(e)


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

    s = _random_symbols(np.random.default_rng(3), 3, 3, 2, 2)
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


# ------------------------------------------------------------------------------ the command line

@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    s = _random_symbols(np.random.default_rng(5), 2, 2, 1, 20)
    s.save(d / "s.safetensors")
    return d


def _cli_run(argv, cwd, capsys):
    import os

    from torchmimesis.cli import main

    old = os.getcwd()
    os.chdir(cwd)
    try:
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
    finally:
        os.chdir(old)
    return rc, capsys.readouterr()


@settings(max_examples=40, **SETTINGS)
@given(blob=st.binary(max_size=400), suffix=st.sampled_from([".npz", ".pt", ".safetensors", ".npy", ".txt", ""]),
       command=st.sampled_from(["recognize", "export"]))
def test_cli_any_input_file_is_one_line(cli_dir, capsys, blob, suffix, command):
    """Any bytes as the observation (recognize) or the symbols (export): exit 2, one line on
    stderr naming the file, no traceback, nothing left in the folder."""
    import shutil
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory(dir=cli_dir) as d:
        d = Path(d)
        shutil.copy(cli_dir / "s.safetensors", d / "s.safetensors")
        name = f"in{suffix}"
        (d / name).write_bytes(blob)
        before = sorted(p.name for p in d.iterdir())
        argv = (["recognize", "--json", "s.safetensors", name, "--out", "r.npz"] if command == "recognize"
                else ["export", "--json", name, "x.json"])
        rc, cap = _cli_run(argv, d, capsys)
        lines = [ln for ln in cap.err.splitlines() if ln.strip()]
        assert "Traceback" not in cap.err
        assert rc == 2, (rc, cap.err)
        assert len(lines) == 1 and name in lines[0], cap.err
        assert sorted(p.name for p in d.iterdir()) == before


# ------------------------------------------------------------------------------ sampling

@settings(max_examples=15, **SETTINGS)
@given(seed=st.integers(0, 2 ** 31 - 1), D=st.integers(1, 3))
def test_sample_has_the_model_moments(seed, D):
    """Frames sampled from a one-state, one-component symbol have its mean and covariance
    (within five standard errors): sampling adds no jitter of its own."""
    rng = np.random.default_rng(seed)
    s = _random_symbols(rng, 1, 1, 1, D)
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


# ------------------------------------------------------------------------------ more loaders

json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-10 ** 6, 10 ** 6),
                                     st.floats(allow_nan=False), st.text(max_size=5)),
                           lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                   st.dictionaries(st.text(max_size=5), inner, max_size=3)),
                           max_leaves=8)
camera_docs = st.fixed_dictionaries({}, optional={k: json_values for k in
                                                  ("focal", "pixel_size", "center", "kappa", "image_size", "x")})


@settings(max_examples=60, **SETTINGS)
@given(doc=st.one_of(camera_docs, json_values))
def test_load_camera_any_json(tmp_path_factory, doc):
    """The camera file reader on any JSON value builds a camera or raises ValueError naming the file."""
    import json

    from torchmimesis.cli.recognize import load_camera

    p = tmp_path_factory.mktemp("cam") / "cam.json"
    p.write_text(json.dumps(doc))
    try:
        cam = load_camera(str(p))
    except ValueError as e:
        assert "cam.json" in str(e), e
        return
    assert isinstance(cam, Camera) and float(cam.focal) > 0


@settings(max_examples=40, **SETTINGS)
@given(blob=st.binary(max_size=400))
def test_from_urdf_any_bytes(tmp_path_factory, blob):
    """Humanoid.from_urdf on any bytes raises ValueError/TypeError (or builds a body), never another exception."""
    p = tmp_path_factory.mktemp("urdf") / "r.urdf"
    p.write_bytes(blob)
    try:
        Humanoid.from_urdf(p, ["waist"])
    except (ValueError, TypeError) as e:
        assert str(e)


@settings(max_examples=40, **SETTINGS)
@given(blob=st.binary(max_size=400))
def test_space_load_any_bytes(tmp_path_factory, space3, blob):
    """SymbolSpace.load on any bytes raises ValueError naming the file."""
    from torchmimesis import SymbolSpace

    p = tmp_path_factory.mktemp("sp") / "m.safetensors"
    p.write_bytes(blob)
    with pytest.raises(ValueError, match="m.safetensors"):
        SymbolSpace.load(p, space3.symbols)


@settings(max_examples=40, **SETTINGS)
@given(doc=json_values)
def test_export_sidecar_any_json(tmp_path_factory, doc):
    """export.read_sidecar on any JSON sidecar raises ValueError naming the sidecar or the file."""
    import json

    from torchmimesis import export

    d = tmp_path_factory.mktemp("side")
    (d / "m.pt").write_bytes(b"model")
    (d / "m.pt.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"m\.pt"):
        export.read_sidecar(d / "m.pt")


@pytest.mark.slow
@settings(max_examples=10, **SETTINGS)
@given(seed=st.integers(0, 2 ** 31 - 1), lengths=st.lists(st.integers(2, 10), min_size=1, max_size=3),
       pose=front_poses)
def test_imitate_batch_padded_equals_one_by_one(body, recognizer, seed, lengths, pose):
    """A padded batch with lengths gives, sequence by sequence, what imitate gives on each
    sequence alone (padding is never read)."""
    h, cam = body
    mim, ds = recognizer
    T_CD = pose_to_matrix(torch.tensor(pose, dtype=F64))
    seqs = [observe(h, ds["punch"][i % 2][: L], T_CD, cam) for i, L in enumerate(lengths)]
    Tm = max(lengths)
    uv = torch.full((len(seqs), Tm, h.n_markers, 2), float(seed % 7) * 100.0, dtype=F64)
    vis = torch.zeros(len(seqs), Tm, h.n_markers, dtype=torch.bool)
    for b, (u, v) in enumerate(seqs):
        uv[b, : u.shape[0]], vis[b, : v.shape[0]] = torch.nan_to_num(u, nan=-5.0), v
    try:
        one = [mim.imitate(u, v) for u, v in seqs]
    except (ValueError, TypeError):
        with pytest.raises((ValueError, TypeError)):
            mim.imitate_batch(uv, vis, lengths=torch.tensor(lengths))
        return
    got = mim.imitate_batch(uv, vis, lengths=torch.tensor(lengths))
    for r, ref in zip(got, one):
        assert r.label == ref.label
        torch.testing.assert_close(r.scores, ref.scores, rtol=1e-9, atol=1e-6)
        torch.testing.assert_close(r.joint_angles, ref.joint_angles, rtol=1e-7, atol=1e-7)
