"""view: the symbols converted for one view, their scorer, the visibility model and the view cache.

(The scorer itself, GaussianScorer, is tested in test_gaussian_scorer.py.) References: explicit sub-block
Gaussian algebra in NumPy (with wrapped longitudes), an independent
Monte Carlo draw through observe() for the visibility model, and a NumPy forward recursion over
Gaussian-mixture plus Bernoulli emissions.
"""

import numpy as np
import pytest
import torch
from scenes import F64, np_marginal_logpdf, observed, paper_view

from torchmimesis.mimesis import Mimesis
from torchmimesis.occlusion import observe

def _np_forward_loglik(log_b, log_pi, log_A):
    """log p(x_1..T) by the log-space forward recursion, in NumPy: log_b [T, N]."""
    from scipy.special import logsumexp

    la = log_pi + log_b[0]
    for t in range(1, log_b.shape[0]):
        la = logsumexp(la[:, None] + log_A, axis=0) + log_b[t]
    return float(logsumexp(la))


def test_visibility_model_matches_an_independent_monte_carlo(small_setup):
    """Each Gaussian's seen-probabilities for a view against a fresh draw put through observe()."""
    from torchmimesis.gaussian import cholesky_safe

    h, cam = small_setup["humanoid"], small_setup["camera"]
    mim = Mimesis(small_setup["symbols"], h, cam, noise_px=1.0, visibility_samples=400, seed=5)
    T = paper_view(1)
    lp, _ = mim.views.compute_visibility_model(T)
    cart = mim.cartesian
    g = torch.Generator().manual_seed(123)
    K, N, M = cart.joint_means.shape[:3]
    diffs = []
    for k, n, m in [(0, 0, 0), (1, 3, 1), (K - 1, N - 1, M - 1), (K - 1, 2, 0)]:
        L = cholesky_safe(cart.joint_covars[k, n, m].to(F64))
        th = cart.joint_means[k, n, m].to(F64) + torch.randn(400, L.shape[0], generator=g, dtype=F64) @ L.T
        _, vis = observe(h, th, T, cam)
        diffs.append((lp[k, n, m].exp() - vis.double().mean(0)).abs())
    d = torch.cat(diffs)
    assert float(d.max()) < 0.15 and float(d.mean()) < 0.03


def test_visibility_evidence_scores_equal_explicit_forward(small_setup):
    """Scores with the visibility evidence = NumPy forward over (masked GMM + Bernoulli) emissions."""
    from scipy.special import logsumexp

    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0)
    T = paper_view(1)
    label, th, uv, vis = observed(small_setup, T)[2]
    assert (~vis).any()
    r = mim.imitate_batch([uv], [vis], T_CD=[T])[0]
    view, _, _ = mim.view(T, "I")
    syms = view.symbols
    lp, lq = (t.numpy() for t in mim.visibility_model(T))
    S = (syms.covars + syms.noise_covar).numpy()
    mu = syms.means.numpy()
    logw = np.log(syms.weights.numpy())
    x = torch.where(vis[..., None], uv, torch.zeros_like(uv)).reshape(uv.shape[0], -1).numpy()
    m = vis.repeat_interleave(2, -1).numpy()
    v = vis.numpy()
    K, N, M = mu.shape[:3]
    for k in range(K):
        lb = np.zeros((uv.shape[0], N))
        for t in range(uv.shape[0]):
            for n in range(N):
                c = [logw[k, n, j] + np_marginal_logpdf(x[t], mu[k, n, j], S[k, n, j], m[t])
                     + np.where(v[t], lp[k, n, j], lq[k, n, j]).sum() for j in range(M)]
                lb[t, n] = logsumexp(c)
        with np.errstate(divide="ignore"):  # left-to-right: log 0 = -inf off the band
            ref = _np_forward_loglik(lb, np.log(syms.startprob[k].numpy()), np.log(syms.transmat[k].numpy()))
        assert abs(float(r.scores[k]) - ref) < 1e-6 * max(1.0, abs(ref)), (k, float(r.scores[k]), ref)


def test_visibility_model_is_shared_by_nearby_views(small_setup):
    """Views within visibility_resolution reuse one model; a farther view gets its own."""
    from torchmimesis.rigid import pose_to_matrix

    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0,
                  visibility_resolution=(0.03, 3.0))
    p = torch.tensor([0.0, 0.3, 1.0, 90.0, -45.0, 0.0], dtype=F64)
    a = mim.visibility_model(pose_to_matrix(p))
    b = mim.visibility_model(pose_to_matrix(p + torch.tensor([0.02, 0.0, -0.02, 2.5, -2.0, 1.0], dtype=F64)))
    assert a is b and len(mim.views._vis) == 1
    c = mim.visibility_model(pose_to_matrix(p + torch.tensor([0.0, 0.0, 0.0, 10.0, 0.0, 0.0], dtype=F64)))
    assert c is not a and len(mim.views._vis) == 2
    ref = mim.views.compute_visibility_model(pose_to_matrix(p + torch.tensor([0.0, 0.0, 0.0, 10.0, 0.0, 0.0], dtype=F64)))
    torch.testing.assert_close(c[0], ref[0])


def test_view_model_emissions_equal_explicit_marginals_in_every_space(small_setup):
    """ViewModel.forward for Strategy I, II (rho dropped, longitudes wrapped) and ray against the
    NumPy marginal densities of the converted symbols plus the Bernoulli visibility term."""
    from scipy.special import logsumexp

    mim = small_setup["mim"]
    T = paper_view(1)
    label, th, uv, vis = observed(small_setup, T, noise_px=1.0, seed=1)[0]
    uv, vis = uv[:12], vis[:12]
    lp, lq = (t.numpy() for t in mim.visibility_model(T))
    v = vis.numpy()
    for strategy in ("I", "II", "ray"):
        view, _, _ = mim.view(T, strategy)
        syms = view.symbols
        x, m = mim.observation_features(uv, vis, strategy)
        xs, ms = view.select(x[None], m[None])
        comp, log_b = view(xs, ms, torch.tensor([x.shape[0]]))
        D0 = syms.means.shape[-1]
        keep = np.array([d for d in range(D0) if not (strategy == "II" and d % 3 == 0)])
        S = syms.scoring_covars().numpy()[..., keep[:, None], keep]
        mu = syms.means.numpy()[..., keep]
        xn, mn = x.numpy()[:, keep], m.numpy()[:, keep]
        circ = np.zeros(keep.size, dtype=bool)
        if strategy == "II":
            circ[0::2] = True
        logw = np.log(syms.weights.numpy())
        for t in range(0, x.shape[0], 5):
            for (k, n, c) in [(0, 0, 0), (1, 2, 1), (2, 5, 0)]:
                r = xn[t] - mu[k, n, c]
                r = np.where(circ, np.remainder(r + np.pi, 2 * np.pi) - np.pi, r)
                ref = np_marginal_logpdf(r, np.zeros(keep.size), S[k, n, c], mn[t]) \
                    + np.where(v[t], lp[k, n, c], lq[k, n, c]).sum()
                assert abs(float(comp[0, t, k, n, c]) - ref) < 1e-7 * max(1.0, abs(ref)), (strategy, t, k, n, c)
            lb_ref = logsumexp(comp[0, t].numpy() + logw, axis=-1)
            np.testing.assert_allclose(log_b[0, t].numpy(), lb_ref, rtol=1e-12, atol=1e-9)


def test_view_cache_keys_lru_and_move(small_setup):
    """Views are keyed by the rounded pose, the least recently used is dropped beyond cache_size,
    and moving the cache drops every view (nothing stale survives a .to())."""
    from torchmimesis.rigid import matrix_to_pose, pose_to_matrix

    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0,
                  cache_size=2, visibility_evidence=False)
    views = mim.views
    T0 = paper_view(0)
    a, key, hit = mim.view(T0, "I")
    assert not hit and views.misses == 1
    torch.testing.assert_close(matrix_to_pose(views.key_matrix(key)), matrix_to_pose(T0), rtol=0, atol=1e-3)
    nudged = pose_to_matrix(matrix_to_pose(T0) + torch.tensor([1e-4, 0, 0, 0.005, 0, 0], dtype=F64))
    b, key_b, hit = mim.view(nudged, "I")
    assert hit and b is a and key_b == key  # within the key's resolution: the same view
    mim.view(paper_view(1), "I")
    mim.view(paper_view(2), "I")  # three views, cache_size 2: the first is dropped
    assert not mim.view(T0, "I")[2]
    assert views.misses == 4 and views.seconds_converting > 0
    assert mim.view(T0, "ray")[0].space == "ray"
    n_vis = len(views._vis)
    views.drop_views()
    assert not mim.view(T0, "I")[2] and len(views._vis) == n_vis
    views.to("cpu")
    assert views.misses == 0 and not mim.view(T0, "I")[2]


def test_view_model_moves_with_to(small_setup):
    """A view model is an nn.Module: .to(dtype) moves every buffer and its scorer's factors, and the
    scores follow (float32 close to float64)."""
    mim = small_setup["mim"]
    T = paper_view(0)
    view, _, _ = mim.view(T, "I")
    label, th, uv, vis = observed(small_setup, T)[0]
    x, m = mim.observation_features(uv, vis, "I")
    L = torch.tensor([x.shape[0]])
    comp64, _ = view(x[None], m[None], L)
    import copy

    v32 = copy.deepcopy(view).to(torch.float32)
    assert v32.means.dtype == torch.float32 and v32.log_seen.dtype == torch.float32
    comp32, _ = v32(x[None].float(), m[None], L)
    near = comp64 > comp64.amax((-1, -2, -3), keepdim=True) - 50.0
    assert float((comp32.double() - comp64)[near].abs().max()) < 0.05


def test_view_model_bad_input(small_setup):
    from torchmimesis.view import ViewModel, noise_for_strategy, observation_features

    mim = small_setup["mim"]
    view, _, _ = mim.view(paper_view(0), "I")
    with pytest.raises(ValueError, match="missing"):
        ViewModel(view.symbols, missing="zero")
    with pytest.raises(ValueError, match="strategy"):
        mim.view(paper_view(0), "III")
    with pytest.raises(ValueError, match="strategy"):
        mim.observation_features(torch.zeros(3, 16, 2, dtype=F64), torch.ones(3, 16, dtype=torch.bool), "pixels")
    with pytest.raises(ValueError, match=r"visible must have shape \[3, 16\]"):
        observation_features(torch.zeros(3, 16, 2, dtype=F64), torch.ones(3, 15, dtype=torch.bool), "I",
                             mim.camera)
    with pytest.raises(ValueError, match="strategy"):
        noise_for_strategy("III", 1.0, mim.camera)
    # the ray and eq-8 noise is the pixel noise over the focal length in pixels (180 px here)
    assert noise_for_strategy("ray", 1.8, mim.camera) == pytest.approx(0.01)


# ----------------------------------------------------------------------------- classes of bad input
@pytest.mark.parametrize("name,value,err", [
    ("noise_px", 0.0, ValueError), ("noise_px", float("nan"), ValueError), ("noise_px", True, TypeError),
    ("cache_size", 0, ValueError), ("cache_size", 1.5, TypeError), ("cache_resolution", (0.0, 1.0), ValueError),
    ("cache_resolution", (1e-300, 1.0), ValueError), ("cache_resolution", 1.0, TypeError),
    ("visibility_resolution", (1.0, 720.0), ValueError), ("visibility_samples", 0, ValueError),
    ("visibility_evidence", 1, TypeError), ("seed", -1, ValueError), ("seed", 0.5, TypeError),
    ("missing", "zero", ValueError), ("conversion", "exact", ValueError), ("n_particles", 0, ValueError),
])
def test_view_cache_refuses_bad_options(small_setup, name, value, err):
    from torchmimesis.view import ViewCache

    mim = small_setup["mim"]
    kw = dict(noise_px=1.0)
    kw[name] = value
    with pytest.raises(err, match=name):
        ViewCache(mim.cartesian, mim.humanoid, mim.camera, **kw)


@pytest.mark.parametrize("entry", ["key", "get", "visibility_model", "compute_visibility_model", "check_view"])
@pytest.mark.parametrize("kind,err", [("last_row", ValueError), ("complex", TypeError), ("int", TypeError),
                                      ("nan", ValueError), ("list", TypeError), ("batched", ValueError)])
def test_view_keys_refuse_a_T_CD_that_is_not_rigid(small_setup, entry, kind, err):
    """The view cache's keys round the pose of T_CD: a non-rigid, complex, integer or NaN T_CD
    is refused before it could become a key (never cast, never an overflow)."""
    from torchmimesis.view import check_view

    views = small_setup["mim"].views
    T = paper_view(0)
    T = {"last_row": lambda: torch.cat([T[:3], torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=F64)]),
         "complex": lambda: T.to(torch.complex128), "int": T.long, "nan": lambda: torch.full_like(T, float("nan")),
         "list": T.tolist, "batched": lambda: T[None]}[kind]()
    call = {"key": views.key, "get": lambda t: views.get(t, "I"), "visibility_model": views.visibility_model,
            "compute_visibility_model": views.compute_visibility_model, "check_view": check_view}[entry]
    with pytest.raises(err, match="T_CD|T_view"):
        call(T)


@pytest.mark.parametrize("kind,err,msg", [
    ("complex_uv", TypeError, "uv must be real"), ("int_uv", TypeError, "uv must be a float32 or float64"),
    ("int_visible", TypeError, "visible must be a bool"), ("shape", ValueError, r"uv must have shape \[\.\.\., K, 2\]"),
])
def test_observation_features_refuse_the_wrong_kind(small_setup, kind, err, msg):
    from torchmimesis.view import observation_features

    cam = small_setup["camera"]
    uv, vis = torch.zeros(3, 16, 2, dtype=F64), torch.ones(3, 16, dtype=torch.bool)
    uv, vis = {"complex_uv": (uv.to(torch.complex128), vis), "int_uv": (uv.long(), vis), "int_visible": (uv, vis.long()),
               "shape": (uv[..., :1], vis)}[kind]
    for strategy in ("I", "II", "ray"):
        with pytest.raises(err, match=msg):
            observation_features(uv, vis, strategy, cam)
    with pytest.raises(TypeError, match="dtype"):
        observation_features(torch.zeros(3, 16, 2, dtype=F64), torch.ones(3, 16, dtype=torch.bool), "I", cam,
                             dtype=torch.int64)


def test_noise_for_strategy_refuses_bad_noise(small_setup):
    from torchmimesis.view import noise_for_strategy

    cam = small_setup["camera"]
    for bad, err in ((-1.0, ValueError), (float("nan"), ValueError), ("1", TypeError), (True, TypeError)):
        with pytest.raises(err, match="noise_px"):
            noise_for_strategy("ray", bad, cam)


def test_view_model_methods_refuse_bad_input(small_setup):
    from torchmimesis.view import ViewModel

    mim = small_setup["mim"]
    for strategy, D0 in (("I", 32), ("II", 48), ("ray", 32)):
        view, key, _ = mim.view(paper_view(0), strategy)
        x, m = torch.zeros(1, 3, D0, dtype=F64), torch.ones(1, 3, D0, dtype=torch.bool)
        xs, ms = view.select(x, m)
        comp, log_b = view(xs, ms, [3])                          # lengths as a list of ints
        assert torch.equal(log_b, view(xs, ms, torch.tensor([3]))[1])
        with pytest.raises(ValueError, match=rf"x must have shape \[\.\.\., {D0}\]"):
            view.select(x[..., :-1], m[..., :-1])
        with pytest.raises(TypeError, match="x must be real"):
            view.select(x.to(torch.complex128), m)
        with pytest.raises(TypeError, match="mask must be a bool"):
            view.select(x, m.double())
        with pytest.raises(TypeError, match="lengths must hold integers"):
            view(xs, ms, [2.5])
        with pytest.raises(ValueError, match="lengths must be <= T = 3"):
            view(xs, ms, [4])
        with pytest.raises(ValueError, match="x must have shape"):
            view(xs[..., :-1], ms[..., :-1], [3])
        with pytest.raises(TypeError, match="mask"):
            view.visibility_log_prob(ms.long())
        with pytest.raises(TypeError, match="key must be a tuple of 6 ints"):
            mim.views.key_matrix(key[:5])
    with pytest.raises(ValueError, match="observation space"):
        ViewModel(mim.cartesian)
    with pytest.raises(TypeError, match="visibility must be"):
        ViewModel(view.symbols, visibility=torch.zeros(3))


# ------------------------------------------------------------------ a new view in one step

def _views_for_visibility(h, cam):
    from torchmimesis.viewpoints import paper_views, random_views

    near = random_views(4, h, cam, seed=3, distance=(0.4, 1.2), min_visible=4)   # the camera inside some capsules' reach
    return torch.cat([paper_views(), random_views(6, h, cam, seed=11), near])


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_culled_visibility_equals_the_full_occlusion_test(small_setup, dtype):
    """The visibility model's test, which skips the (marker, capsule) pairs that cannot block, gives
    the booleans of occlusion.visibility (every pair tested), in float32 and float64; the float32
    bound allows for a round-off of at most 1 in 10^5 booleans."""
    from torchmimesis.occlusion import body_capsules, visibility
    from torchmimesis.sight_culling import sight_culled_visibility

    h, cam = small_setup["humanoid"], small_setup["camera"]
    g = torch.Generator().manual_seed(0)
    theta = 0.6 * torch.randn(600, h.n_joints, generator=g, dtype=F64)
    p = h.marker_positions(theta).to(dtype)
    caps = {k: (v.to(dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() else v)
            for k, v in body_capsules(h).items()}
    camd = cam.to(dtype=dtype)
    n_hidden = n_diff = n_all = 0
    for T in _views_for_visibility(h, cam):
        T = T.to(dtype)
        ref = visibility(p, T, camd, capsules=caps)
        got = sight_culled_visibility(p, T, camd, caps, chunk=256)
        n_diff += int((got != ref).sum())
        n_all += ref.numel()
        n_hidden += int((camd.in_view(p @ T[:3, :3].T + T[:3, 3]) & ~ref).sum())
    assert n_diff == 0 if dtype == F64 else n_diff <= 1e-5 * n_all
    assert n_hidden > 100  # the views do hide markers


def test_culled_visibility_reads_the_same_products_either_way(small_setup, monkeypatch):
    """The exact test's dot products formed for the passing pairs only (fused multiply-adds in
    coordinate order, the float32 batched matmul's bits on this CPU) and read from one batched
    product of every pair (the fallback where a check finds the matmul forming them otherwise)
    give the same booleans."""
    from torchmimesis import sight_culling
    from torchmimesis.occlusion import body_capsules

    h, cam = small_setup["humanoid"], small_setup["camera"]
    g = torch.Generator().manual_seed(1)
    p = h.marker_positions(0.6 * torch.randn(400, h.n_joints, generator=g, dtype=F64)).float()
    caps = {k: (v.float() if isinstance(v, torch.Tensor) and v.is_floating_point() else v)
            for k, v in body_capsules(h).items()}
    cam32 = cam.to(dtype=torch.float32)
    assert not sight_culling._fma_dots_match(F64, p.device)         # float64 reads the batched product
    views = [T.float() for T in _views_for_visibility(h, cam)]
    got = [sight_culling.sight_culled_visibility(p, T, cam32, caps, chunk=128) for T in views]
    monkeypatch.setitem(sight_culling._FMA_MATCH, (torch.float32, str(p.device)), False)
    ref = [sight_culling.sight_culled_visibility(p, T, cam32, caps, chunk=128) for T in views]
    assert all(torch.equal(a, b) for a, b in zip(got, ref))
    assert sum(int((~r).sum()) for r in ref) > 100


def _dense_reference(cart, T, cam, space, g_idx):
    """Mean, covariance and cross-covariance of the linearized map x_D -> obs(R x_D + t) for a few
    Gaussians, with the dense Jacobian of the whole 48-D map (torch.autograd.functional)."""
    from torchmimesis.marker_maps import markers_to_ray, markers_to_spherical

    D = cart.means.shape[-1]
    mu = cart.means.reshape(-1, D)
    S = cart.covars.reshape(-1, D, D)
    cr = cart.cross_covars.reshape(-1, cart.cross_covars.shape[-2], D)
    R, t = T[:3, :3], T[:3, 3]

    def to_cam(x):
        return (x.reshape(-1, 3) @ R.T + t).reshape(-1)

    out = []
    for gi in g_idx:
        if space == "image":
            def f(x):
                return cam.project(to_cam(x).reshape(-1, 3)).reshape(-1)
        elif space == "ray":
            def f(x):
                return markers_to_ray(to_cam(x))
        else:
            ref = markers_to_spherical(to_cam(mu[gi])).reshape(-1, 3)[:, 1]

            def f(x):
                return markers_to_spherical(to_cam(x), ref)
        Jf = torch.autograd.functional.jacobian(f, mu[gi])
        Jf = torch.nan_to_num(Jf)
        out.append((f(mu[gi]), Jf @ S[gi] @ Jf.T, cr[gi] @ Jf.T))
    return out


@pytest.mark.parametrize("space", ["image", "spherical", "ray"])
def test_view_emissions_equal_the_dense_linearization(small_setup, space):
    """view_conversion.view_emissions (jacobian): the per-marker blocks of the rotation and the map's
    Jacobian give the dense chain rule J Sigma_D J^T, cross_D J^T of the whole 48-D map."""
    from torchmimesis import view_conversion

    mim = small_setup["mim"]
    cart, cam = mim.cartesian, small_setup["camera"]
    T = paper_view(2)
    ve = view_conversion.view_emissions(cart, T, cam, space, method="jacobian", noise=1.0)
    D = ve.means.shape[-1]
    J = ve.cross_covars.shape[-2]
    mu, S, cr = ve.means.reshape(-1, D), ve.covars.reshape(-1, D, D), ve.cross_covars.reshape(-1, J, D)
    G = mu.shape[0]
    for gi, (m_ref, S_ref, c_ref) in zip([0, G // 2, G - 1], _dense_reference(cart, T, cam, space, [0, G // 2, G - 1])):
        if space == "spherical":   # the set's longitudes lie in one window per marker: compare modulo 2 pi
            dm = torch.remainder(mu[gi] - m_ref + torch.pi, 2 * torch.pi) - torch.pi
            assert float(dm.abs().max()) < 1e-9
        else:
            torch.testing.assert_close(mu[gi], m_ref, rtol=1e-12, atol=1e-9)
        torch.testing.assert_close(S[gi], S_ref, rtol=1e-9, atol=1e-12 * float(S_ref.abs().max()))
        torch.testing.assert_close(cr[gi], c_ref, rtol=1e-9, atol=1e-12 * float(c_ref.abs().max()))


def test_view_emissions_of_cached_sigma_points_equal_their_explicit_moments(small_setup):
    """With an unscented {D} set, a view's image moments are the weighted moments of the cached
    sigma points moved by T and projected (computed here by hand)."""
    from torchmimesis import conversion_cache, convert, view_conversion

    h, cam = small_setup["humanoid"], small_setup["camera"]
    cart = convert.symbols_to_cartesian(small_setup["symbols"], h, method="unscented")
    cache = conversion_cache.get_cache(cart)
    T = paper_view(0)
    ve = view_conversion.view_emissions(cart, T, cam, "image", noise=2.0)
    G, S_, D = cache.x_D.shape
    y = cam.project((cache.x_D.reshape(G, S_, D // 3, 3) @ T[:3, :3].T + T[:3, 3])).reshape(G, S_, -1)
    wm, wc = cache.wm, cache.wc
    mu = (wm[None, :, None] * y).sum(1)
    yc = y - mu[:, None, :]
    Sig = torch.einsum("s,gsi,gsj->gij", wc, yc, yc)
    cross = torch.einsum("s,gsi,gsj->gij", wc, cache.theta - cache.theta_mean[:, None, :], yc)
    torch.testing.assert_close(ve.means.reshape(G, -1), mu, rtol=1e-10, atol=1e-8)
    torch.testing.assert_close(ve.covars.reshape(G, D // 3 * 2, -1), Sig, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(ve.cross_covars.reshape(G, cross.shape[1], -1), cross, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(ve.noise_covar, 4.0 * torch.eye(D // 3 * 2, dtype=F64))


def test_a_views_symbol_set_is_built_on_demand_and_records_both_steps(small_setup):
    """ViewModel.symbols of a view made in one step is the validated ProtoSymbols of transform then
    to_image: the same moments, the same HMM parameters, both steps in meta."""
    from torchmimesis import convert, projection
    from torchmimesis.symbols import ProtoSymbols

    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0)
    T = paper_view(1)
    view, _, _ = mim.view(T, "I")
    assert "symbols" not in view._modules           # nothing built until asked for
    syms = view.symbols
    assert isinstance(syms, ProtoSymbols) and syms.space == "image"
    assert [s["to"] for s in syms.meta["conversions"][-2:]] == ["camera", "image"]
    T_key = mim.views.key_matrix(mim.views.key(T))
    two = projection.symbols_to_image(convert.symbols_transform(mim.cartesian, T_key), small_setup["camera"], noise_px=1.0)
    torch.testing.assert_close(syms.means, two.means, rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(syms.covars, two.covars, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(syms.transmat, mim.cartesian.transmat)
    assert view.symbols is syms                      # built once


def test_view_emissions_refuse_bad_input(small_setup):
    from torchmimesis import view_conversion
    from torchmimesis.view import ViewModel

    mim, cam = small_setup["mim"], small_setup["camera"]
    T = paper_view(0)
    with pytest.raises(ValueError, match="space 'cartesian'"):
        view_conversion.view_emissions(small_setup["symbols"], T, cam)
    with pytest.raises(ValueError, match="space"):
        view_conversion.view_emissions(mim.cartesian, T, cam, space="camera")
    with pytest.raises(ValueError, match="T_CD"):
        view_conversion.view_emissions(mim.cartesian, 2.0 * T, cam)
    with pytest.raises(TypeError, match="T_CD"):
        view_conversion.view_emissions(mim.cartesian, T.to(torch.int64), cam)
    with pytest.raises(ValueError, match="method"):
        view_conversion.view_emissions(mim.cartesian, T, cam, method="exact")
    with pytest.raises(TypeError, match="camera"):
        view_conversion.view_emissions(mim.cartesian, T, "camera")
    with pytest.raises(TypeError, match="symbols must be ProtoSymbols"):
        ViewModel({"space": "image"})


def test_a_view_built_without_its_visibility_model_gets_it_on_full_use(small_setup):
    """get(visibility=False) builds the conversion alone (its scores an upper bound of the full
    ones); the next full get adds the visibility model, and the emissions then equal those of a
    view built with it at once (the explicit sum of the Gaussian and Bernoulli terms)."""
    h, cam = small_setup["humanoid"], small_setup["camera"]
    T = paper_view(1)
    label, th, uv, vis = observed(small_setup, T)[2]
    assert (~vis).any()
    lazy = Mimesis(small_setup["symbols"], h, cam, noise_px=1.0)
    full = Mimesis(small_setup["symbols"], h, cam, noise_px=1.0)
    x, m = lazy.observation_features(uv, vis, "I")
    L = torch.tensor([uv.shape[0]])
    bare, key, hit = lazy.views.get(T, "I", visibility=False)
    assert not hit and not bare.has_visibility and len(lazy.views._vis) == 0
    comp0, _ = bare(*bare.select(x[None], m[None]), L)
    model, key2, hit = lazy.views.get(T, "I")
    assert hit and model is bare and key2 == key and model.has_visibility
    ref, _, _ = full.views.get(T, "I")
    comp, log_b = model(*model.select(x[None], m[None]), L)
    comp_ref, log_b_ref = ref(*ref.select(x[None], m[None]), L)
    torch.testing.assert_close(comp, comp_ref, rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(log_b, log_b_ref, rtol=1e-12, atol=1e-9)
    lp, lq = full.visibility_model(T)
    v = vis.to(F64)[..., None, None, None, :]
    torch.testing.assert_close(comp - comp0, (v * lp + (1 - v) * lq).sum(-1)[None], rtol=1e-9, atol=1e-9)
    assert bool((comp <= comp0 + 1e-9).all())                       # the bare scores bound the full ones
    s_full = lazy.bag_score(x, m, T, "I")
    s_bare = full.bag_score(x, m, paper_view(2), "I", visibility=False)
    s_ref = full.bag_score(x, m, paper_view(2), "I")
    assert s_bare >= s_ref - 1e-9 and s_full <= float(log_b_ref[0].flatten(1).max(-1).values.sum()) + 1e-9


def test_visibility_on_demand_refuses_bad_input(small_setup):
    mim = small_setup["mim"]
    with pytest.raises(TypeError, match="visibility must be True or False"):
        mim.views.get(paper_view(0), "I", visibility="no")
    with pytest.raises(TypeError, match="visibility must be True or False"):
        mim.bag_score(torch.zeros(2, 32, dtype=F64), torch.ones(2, 32, dtype=torch.bool), paper_view(0), "I",
                      visibility=1)
    view, _, _ = mim.view(paper_view(0), "I")
    with pytest.raises(TypeError, match="visibility must be"):
        view.attach_visibility(torch.zeros(3))
    lp = view.log_weights
    with pytest.raises(ValueError, match="log p_seen must have shape"):
        view.attach_visibility((torch.zeros(*lp.shape[:2], 16, dtype=F64), torch.zeros(*lp.shape, 16, dtype=F64)))
    with pytest.raises(TypeError, match="log p_seen"):
        view.attach_visibility((torch.zeros(*lp.shape, 16, dtype=torch.int64), torch.zeros(*lp.shape, 16, dtype=F64)))


@pytest.mark.parametrize("strategy", ["I", "ray"])
def test_a_view_of_some_states_scores_them_as_the_full_view(small_setup, strategy):
    """state_model: the chosen states' Gaussians converted alone score every frame as the full
    view model does (visibility evidence included), so a bag score over them bounds the full one
    from below."""
    h, cam = small_setup["humanoid"], small_setup["camera"]
    mim = Mimesis(small_setup["symbols"], h, cam, noise_px=1.0, conversion="unscented")
    T = paper_view(2)
    label, th, uv, vis = observed(small_setup, T)[1]
    x, m = mim.observation_features(uv, vis, strategy)
    L = torch.tensor([x.shape[0]])
    full, _, _ = mim.views.get(T, strategy)
    _, log_b = full(*full.select(x[None], m[None]), L)                    # [1, T, K, N]
    K, N = log_b.shape[-2:]
    states = [N + 2, 0, K * N - 1]
    part = mim.views.state_model(T, strategy, states)
    assert part.means.shape[:3] == (1, 3, full.means.shape[2])
    _, lb = part(*part.select(x[None], m[None]), L)                       # [1, T, 1, 3]
    ref = log_b.flatten(2)[..., states]
    torch.testing.assert_close(lb[:, :, 0], ref, rtol=1e-10, atol=1e-8)
    bag = mim.bag_score(x, m, T, strategy)
    assert float(lb[0, :, 0].max(-1).values.sum()) <= bag + 1e-8
    assert mim._bag_lower_bound(x, m, T, strategy, log_b[0]) <= bag + 1e-8


def test_a_view_of_some_states_needs_a_particle_cache(small_setup):
    mim = small_setup["mim"]                                              # linearized conversion
    assert mim.views.state_model(paper_view(0), "I", [0]) is None
    mu = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0,
                 conversion="unscented")
    assert mu.views.state_model(paper_view(0), "II", [0]) is None
    K, N = mu.views.cartesian.weights.shape[:2]
    for bad, err in (([], TypeError), ([0.5], TypeError), ([True], TypeError), ([K * N], ValueError), ([-1], ValueError)):
        with pytest.raises(err, match="states must be"):
            mu.views.state_model(paper_view(0), "I", bad)
    with pytest.raises(ValueError, match="strategy"):
        mu.views.state_model(paper_view(0), "IV", [0])


def test_culled_visibility_refuses_bad_input(small_setup):
    from torchmimesis.occlusion import body_capsules
    from torchmimesis.sight_culling import sight_culled_visibility

    h, cam = small_setup["humanoid"], small_setup["camera"]
    caps = body_capsules(h)
    p = h.marker_positions(torch.zeros(2, h.n_joints, dtype=F64))
    T = paper_view(0)
    assert sight_culled_visibility(p, T, cam, caps).shape == (2, 16)
    for args, err, msg in (((p[..., :2], T, cam, caps), ValueError, "p_D"), ((p[0], T, cam, caps), ValueError, "p_D"),
                           ((p.long(), T, cam, caps), TypeError, "p_D"), ((p, T[:3], cam, caps), ValueError, "T"),
                           ((p, "T", cam, caps), TypeError, "T"), ((p, T, cam, {"a": 1}), TypeError, "capsules")):
        with pytest.raises(err, match=msg):
            sight_culled_visibility(*args)
    with pytest.raises(ValueError, match="chunk"):
        sight_culled_visibility(p, T, cam, caps, chunk=0)
