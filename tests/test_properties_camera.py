"""Property-based tests (hypothesis) of the camera pipeline: observed markers at the closed-form
projection and inside the image, poses recovered from noiseless static markers (the ground
truth and OpenCV's solvePnP), imitation finite or refused by name on any observation, and a
padded batch imitated as its sequences one by one. Derandomized and bounded (conftest.py).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, event, given, settings, strategies as st

from torchmimesis import Camera, Humanoid, Mimesis, ProtoSymbols, estimate_pose, observe, pose_to_matrix

F64 = torch.float64
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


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
    return Mimesis(syms, h, cam), ds, syms


@pytest.fixture(scope="module")
def recognizers(body, recognizer):
    """The recognizer of each conversion and option set the property draws from."""
    h, cam = body
    mim, _, syms = recognizer
    return {"jacobian": mim,
            "unscented": Mimesis(syms, h, cam, conversion="unscented"),
            "monte_carlo": Mimesis(syms, h, cam, conversion="monte_carlo", n_particles=64),
            "paper": Mimesis(syms, h, cam, missing="paper", pose_method="paper", visibility_evidence=False,
                             smoothing=2.0)}


@pytest.mark.slow
@settings(max_examples=40, **SETTINGS)
@given(pose=poses, seed=st.integers(0, 2 ** 31 - 1), T=st.integers(1, 12), p_hide=st.floats(0, 1),
       noise=st.sampled_from([0.0, 1.0, 5.0]), strategy=st.sampled_from(["I", "II", "ray"]),
       garbage=st.sampled_from([np.nan, np.inf, 1e9, 0.0]),
       which=st.sampled_from(["jacobian", "unscented", "monte_carlo", "paper"]))
def test_imitate_is_finite_or_refuses(body, recognizer, recognizers, pose, seed, T, p_hide, noise, strategy, garbage,
                                      which):
    """Any observation (random pose, visibility, noise; anything where hidden), under any
    conversion and the paper's options, gives a finite imitation of one of the symbols, or a
    ValueError/TypeError, never another exception."""
    h, cam = body
    ds = recognizer[1]
    mim = recognizers[which]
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
        event(f"refused ({which})")
        return
    event("imitated")
    assert r.label in mim.names
    assert r.joint_angles.shape == (T, h.n_joints) and torch.isfinite(r.joint_angles).all()
    assert torch.isfinite(r.scores).all() and torch.isfinite(r.T_CD).all()


@pytest.mark.slow
@settings(max_examples=10, **SETTINGS)
@given(seed=st.integers(0, 2 ** 31 - 1), lengths=st.lists(st.integers(2, 10), min_size=1, max_size=3),
       pose=front_poses)
def test_imitate_batch_padded_equals_one_by_one(body, recognizer, seed, lengths, pose):
    """A padded batch with lengths gives, sequence by sequence, what imitate gives on each
    sequence alone (padding is never read)."""
    h, cam = body
    mim, ds, _ = recognizer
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


@pytest.mark.slow
@settings(max_examples=20, **SETTINGS)
@given(seed=st.integers(0, 2 ** 31 - 1), T=st.integers(1, 4), p_vis=st.floats(0, 1),
       method=st.sampled_from(["refined", "paper"]), reduce=st.sampled_from(["frame", "sequence"]),
       spread=st.sampled_from([0.0, 1.0, 50.0, 300.0]))
def test_estimate_pose_any_pixels(body, seed, T, p_vis, method, reduce, spread):
    """Any pixels and visibility: with on_invalid="nan" a rigid pose where it is valid and NaN
    where it is not (never an exception but ValueError for pixels no ray can explain); with the
    default, a rigid pose or a ValueError naming uv / visible."""
    from torchmimesis import check_rigid

    h, cam = body
    g = torch.Generator().manual_seed(seed)
    uv = cam.center + spread * torch.randn(T, h.n_markers, 2, generator=g, dtype=F64)
    vis = torch.rand(T, h.n_markers, generator=g, dtype=F64) < p_vis
    try:
        Tn, info = estimate_pose(uv, vis, h, cam, method=method, reduce=reduce, on_invalid="nan", return_info=True,
                                 max_sweeps=60, lm_iterations=20)
    except ValueError as e:
        assert "uv" in str(e) or "visible" in str(e), e
        return
    valid = info.valid
    assert Tn.shape == ((T, 4, 4) if reduce == "frame" else (4, 4))
    Tv = Tn.reshape(-1, 4, 4)[valid.reshape(-1)]
    if Tv.numel():
        check_rigid(Tv, "T")
    assert torch.isnan(Tn.reshape(-1, 4, 4)[~valid.reshape(-1)]).all()
