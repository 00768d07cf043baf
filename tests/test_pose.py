"""estimate_pose: noise-free recovery (hypothesis, paper views), agreement with OpenCV solvePnP,
sequences, diagnostics, and one test per bad input."""
import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from torchmimesis.camera import Camera
from torchmimesis.kinematics import Humanoid
from torchmimesis.pose import estimate_pose, reprojection_error
from torchmimesis.rigid import (PAPER_VIEWS, pose_to_matrix, position_error, transform_points,
                                yaw_error_deg)

F64 = torch.float64
HUM = Humanoid.default()
CAM = Camera.default()
MODEL = HUM.static_marker_positions()
SIDX = HUM.static_marker_indices


def _observe(T, theta=None):
    """All 16 markers' pixels for T_CD [..., 4, 4] (zero pose unless theta)."""
    if theta is None:
        theta = torch.zeros(*T.shape[:-2], HUM.n_joints, dtype=F64)
    pts = transform_points(T, HUM.marker_positions(theta))
    return CAM.project(pts), CAM.in_view(pts)


def _pose_from_view(u, v, dist, a, b, g):
    ray = CAM.backproject(torch.tensor([u, v], dtype=F64))
    t = ray / ray.norm() * dist
    return pose_to_matrix(torch.cat([t, torch.tensor([a, b, g], dtype=F64)]))


def _random_views(seed, n):
    """n random views: waist projecting into the central image, 1-6 m, any yaw, pitch within
    25 deg, roll within 10 deg; views within 10 deg of edge-on (trunk plane through the optical
    centre: the coplanar static markers image onto a line) are re-drawn."""
    g = torch.Generator().manual_seed(seed)
    out = []
    while len(out) < n:
        r = torch.rand(6, generator=g, dtype=F64)
        T = _pose_from_view(150 + 340 * r[0].item(), 120 + 240 * r[1].item(), 1 + 5 * r[2].item(),
                            360 * r[3].item() - 180, 50 * r[4].item() - 25, 20 * r[5].item() - 10)
        c = T[:3, 3] / T[:3, 3].norm()
        if abs(float(T[:3, 0] @ c)) > np.sin(np.radians(10)):
            out.append(T)
    return torch.stack(out)


@pytest.mark.slow
@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_noise_free_recovery_random_poses(seed):
    T = _random_views(seed, 8)
    uv, vis = _observe(T)
    Te = estimate_pose(uv, vis, HUM, CAM)
    assert bool((position_error(Te, T) < 1e-6).all())
    assert bool((yaw_error_deg(Te, T) < 1e-4).all())
    assert torch.allclose(Te[:, :3, :3], T[:, :3, :3], atol=1e-6)


@pytest.mark.slow
def test_noise_free_paper_method_random_poses():
    """The paper's SOR converges slowly in the flat valley of nearly fronto-parallel views (a tilt
    of the planar trunk changes the distances only to second order): nearly all views reach
    1e-6 m within the default 1000 sweeps."""
    T = _random_views(7, 40)
    uv, vis = _observe(T)
    Te = estimate_pose(uv, vis, HUM, CAM, method="paper")
    pe, ye = position_error(Te, T), yaw_error_deg(Te, T)
    assert pe.median() < 1e-9
    assert ((pe < 1e-6) & (ye < 1e-4)).double().mean() >= 0.95


@pytest.mark.parametrize("method", ["paper", "refined"])
def test_noise_free_paper_views(method):
    T = pose_to_matrix(torch.tensor(PAPER_VIEWS, dtype=F64))
    lo, hi = HUM.joint_limits
    theta = lo + (hi - lo) * torch.rand(3, HUM.n_joints, generator=torch.Generator().manual_seed(3), dtype=F64)
    uv, vis = _observe(T, theta)
    Te, info = estimate_pose(uv, vis, HUM, CAM, method=method, return_info=True)
    assert bool((position_error(Te, T) < 1e-6).all())
    assert bool((yaw_error_deg(Te, T) < 1e-4).all())
    assert info.n_markers.tolist() == [6, 6, 6]
    assert bool((info.reprojection_rms_px < 1e-6).all())


def test_agrees_with_solvepnp_noise_free():
    g = torch.Generator().manual_seed(1)
    Ts = [_pose_from_view(200 + 240 * float(torch.rand(1, generator=g)), 150 + 180 * float(torch.rand(1, generator=g)),
                          2 + 3 * float(torch.rand(1, generator=g)), a, 10.0, 0.0) for a in (-150, -60, 30, 120)]
    T = torch.stack(Ts)
    uv, vis = _observe(T)
    Te = estimate_pose(uv, vis, HUM, CAM)
    K = CAM.intrinsic_matrix().numpy()
    und = CAM.undistort_pixels(uv[:, SIDX]).numpy()
    for i in range(T.shape[0]):
        ok, rvec, tvec = cv2.solvePnP(MODEL.numpy(), und[i], K, None, flags=cv2.SOLVEPNP_SQPNP)
        assert ok
        R, _ = cv2.Rodrigues(rvec)
        assert np.allclose(Te[i, :3, :3].numpy(), R, atol=1e-6)
        assert np.allclose(Te[i, :3, 3].numpy(), tvec[:, 0], atol=1e-6)


def test_noise_refined_beats_paper_and_reprojects_better():
    T = _pose_from_view(300, 250, 2.5, 30, -10, 0).expand(64, 4, 4)
    uv, vis = _observe(T)
    uv = uv + 0.5 * torch.randn(uv.shape, generator=torch.Generator().manual_seed(0), dtype=F64)
    Tp, ip = estimate_pose(uv, vis, HUM, CAM, method="paper", return_info=True)
    Tr, ir = estimate_pose(uv, vis, HUM, CAM, method="refined", return_info=True)
    assert bool((ir.reprojection_rms_px <= ip.reprojection_rms_px + 1e-9).all())
    assert position_error(Tr, T).median() < position_error(Tp, T).median()
    # LM minimises the reprojection error: its RMS matches what reprojection_error reports
    d = reprojection_error(Tr, uv, vis, HUM, CAM)
    assert torch.allclose(d.pow(2).mean(-1).sqrt(), ir.reprojection_rms_px, rtol=1e-9)


def test_three_markers_without_the_paper_triple_use_kabsch():
    T = _pose_from_view(330, 220, 2.0, -40, 5, 0)
    uv, vis = _observe(T)
    vis = torch.zeros_like(vis)
    vis[SIDX[[1, 2, 3]]] = True                            # chest + both shoulders only
    for method in ("paper", "refined"):
        Te, info = estimate_pose(uv, vis, HUM, CAM, method=method, return_info=True)
        assert position_error(Te, T).item() < 1e-6
        assert info.n_markers.item() == 3


def test_batched_shapes_and_static_only_input():
    T = pose_to_matrix(torch.tensor(PAPER_VIEWS, dtype=F64)).expand(2, 3, 4, 4)
    uv, vis = _observe(T)
    Te = estimate_pose(uv, vis, HUM, CAM)
    assert Te.shape == (2, 3, 4, 4)
    Ts = estimate_pose(uv[..., SIDX, :], vis[..., SIDX], HUM, CAM)
    assert torch.allclose(Ts, Te, atol=1e-9)


def test_sequence_reduce_skips_bad_frames_and_averages_noise():
    T = _pose_from_view(320, 240, 3.0, 60, -5, 0)
    Tn = 40
    uv, vis = _observe(T.expand(Tn, 4, 4))
    g = torch.Generator().manual_seed(2)
    uv = uv + 1.0 * torch.randn(uv.shape, generator=g, dtype=F64)
    vis = vis.clone()
    vis[:5] = False                                        # five frames without static markers
    uv[:5] = float("nan")
    with pytest.raises(ValueError, match="fewer than three"):
        estimate_pose(uv, vis, HUM, CAM)
    Tf = estimate_pose(uv, vis, HUM, CAM, on_invalid="nan")
    assert bool(torch.isnan(Tf[:5]).all()) and bool(torch.isfinite(Tf[5:]).all())
    Ts, info = estimate_pose(uv[None], vis[None], HUM, CAM, reduce="sequence", return_info=True)
    assert Ts.shape == (1, 4, 4) and info.n_frames.tolist() == [35]
    per_frame = position_error(Tf[5:], T).median()
    assert position_error(Ts[0], T) < per_frame
    Tsp = estimate_pose(uv[None], vis[None], HUM, CAM, method="paper", reduce="sequence")
    assert position_error(Tsp[0], T) < 0.2


# ---------------------------------------------------------------------------------- bad inputs
def _one_view():
    T = _pose_from_view(320, 240, 2.0, 30, 0, 0)
    uv, vis = _observe(T)
    return uv, vis.clone()


def test_fewer_than_three_static_markers_names_frames():
    uv, vis = _one_view()
    uv, vis = uv.expand(4, 16, 2).clone(), vis.expand(4, 16).clone()
    vis[2, SIDX[2:]] = False                               # frame 2 keeps waist + chest
    with pytest.raises(ValueError, match=r"fewer than three visible static markers at frames \[2\]"):
        estimate_pose(uv, vis, HUM, CAM)


def test_collinear_static_markers():
    uv, vis = _one_view()
    vis[:] = False
    vis[SIDX[[0, 4, 5]]] = True                            # waist + both hips: collinear in {D}
    with pytest.raises(ValueError, match="collinear"):
        estimate_pose(uv, vis, HUM, CAM)


def test_coincident_static_markers():
    uv, vis = _one_view()
    uv[SIDX[1]] = uv[SIDX[0]]
    with pytest.raises(ValueError, match="coincident"):
        estimate_pose(uv, vis, HUM, CAM)


def test_rays_that_miss():
    uv, vis = _one_view()
    uv[SIDX[2]] = torch.tensor([319.5 + 600.0, 239.5], dtype=F64)   # beyond the 471 px horizon
    with pytest.raises(ValueError, match="rays that miss"):
        estimate_pose(uv, vis, HUM, CAM)


def test_nan_pixels_marked_visible():
    uv, vis = _one_view()
    uv[SIDX[3]] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf pixels marked visible"):
        estimate_pose(uv, vis, HUM, CAM)
    vis[SIDX[3]] = False                                   # hidden NaN pixels are fine
    estimate_pose(uv, vis, HUM, CAM)


def test_non_rigid_transform():
    uv, vis = _one_view()
    T = torch.eye(4, dtype=F64)
    T[0, 0] = 2.0
    with pytest.raises(ValueError, match="not a rigid transform"):
        reprojection_error(T, uv, vis, HUM, CAM)


def test_bad_shapes_and_types():
    uv, vis = _one_view()
    with pytest.raises(ValueError, match="uv: expected"):
        estimate_pose(uv[:7], vis[:7], HUM, CAM)
    with pytest.raises(ValueError, match="visible: expected shape"):
        estimate_pose(uv, vis[:5], HUM, CAM)
    with pytest.raises(TypeError, match="visible: expected a bool"):
        estimate_pose(uv, vis.float(), HUM, CAM)
    with pytest.raises(TypeError, match="dtype"):
        estimate_pose(uv.float(), vis, HUM, CAM)
    with pytest.raises(ValueError, match="method"):
        estimate_pose(uv, vis, HUM, CAM, method="magic")


def test_stand_in_model_with_any_static_markers():
    """Any object exposing the three static-marker attributes works (non-coplanar markers too)."""
    class StandIn:
        static_marker_names = ["a", "b", "c", "d"]
        static_marker_indices = torch.tensor([0, 1, 2, 3])
        n_markers = 4

        def static_marker_positions(self):
            return torch.tensor([[0, 0, 0], [0.1, 0.2, 0], [0, -0.1, 0.3], [0.2, 0.1, 0.25]], dtype=F64)

    m = StandIn()
    T = _pose_from_view(300, 200, 2.0, 70, 10, 5)
    uv = CAM.project(transform_points(T, m.static_marker_positions()))
    Te = estimate_pose(uv, torch.ones(4, dtype=torch.bool), m, CAM)
    assert position_error(Te, T).item() < 1e-6 and yaw_error_deg(Te, T).item() < 1e-4


def test_runs_on_device(device):
    cam, hum = CAM.to(device=device), HUM.to(device=device)
    T = pose_to_matrix(torch.tensor(PAPER_VIEWS, dtype=F64))
    uv, vis = _observe(T)
    Te, info = estimate_pose(uv.to(device), vis.to(device), hum, cam, return_info=True)
    assert Te.device.type == device.type
    assert bool((position_error(Te.cpu(), T) < 1e-6).all())


# ----------------------------------------------------------------------------- classes of bad input
def _obs0():
    h, cam = Humanoid.default(), Camera.default()
    T = pose_to_matrix(torch.tensor(PAPER_VIEWS[0], dtype=torch.float64))
    p = transform_points(T, h.marker_positions(torch.zeros(4, h.n_joints, dtype=torch.float64)))
    return h, cam, cam.project(p), torch.ones(4, h.n_markers, dtype=torch.bool)


def test_zero_frames_give_an_empty_result_per_frame_and_an_error_per_sequence():
    h, cam, uv, vis = _obs0()
    T = estimate_pose(uv[:0], vis[:0], h, cam)
    assert T.shape == (0, 4, 4)
    with pytest.raises(ValueError, match=r"reduce='sequence' needs at least one frame \(T >= 1\)"):
        estimate_pose(uv[:0], vis[:0], h, cam, reduce="sequence")
    with pytest.raises(ValueError, match="at least one frame"):
        estimate_pose(uv[None, :0], vis[None, :0], h, cam, reduce="sequence")


@pytest.mark.parametrize("reduce", ["frame", "sequence"])
@pytest.mark.parametrize("kind,err,msg", [
    ("complex_uv", TypeError, "uv: expected a floating-point tensor"), ("int_uv", TypeError, "uv: expected"),
    ("int_visible", TypeError, "visible: expected a bool"), ("nan_visible", ValueError, "NaN or inf pixels"),
    ("float32_uv", TypeError, "dtype"),
])
def test_estimate_pose_refuses_observations_of_the_wrong_kind(reduce, kind, err, msg):
    h, cam, uv, vis = _obs0()
    if kind == "complex_uv":
        uv = uv.to(torch.complex128)
    elif kind == "int_uv":
        uv = uv.round().long()
    elif kind == "int_visible":
        vis = vis.long()
    elif kind == "nan_visible":
        uv = uv.clone()
        uv[1, 2] = float("nan")
    else:
        uv = uv.float()
    with pytest.raises(err, match=msg):
        estimate_pose(uv, vis, h, cam, reduce=reduce)


def test_nan_pixels_are_allowed_where_hidden():
    h, cam, uv, vis = _obs0()
    T0 = estimate_pose(uv, vis, h, cam)
    uv2, vis2 = uv.clone(), vis.clone()
    uv2[:, 10], vis2[:, 10] = float("nan"), False          # a limb marker, not static
    torch.testing.assert_close(estimate_pose(uv2, vis2, h, cam), T0, rtol=0, atol=0)


@pytest.mark.parametrize("name,value,err", [
    ("omega", 2.0, ValueError), ("omega", float("nan"), ValueError), ("omega", True, TypeError),
    ("sor_tol", -1.0, ValueError), ("max_sweeps", 0, ValueError), ("max_sweeps", 2.5, TypeError),
    ("lm_iterations", -1, ValueError), ("lm_iterations", 1.0, TypeError), ("return_info", 1, TypeError),
    ("method", "pnp", ValueError), ("reduce", "time", ValueError), ("on_invalid", "skip", ValueError),
])
def test_estimate_pose_refuses_bad_options(name, value, err):
    h, cam, uv, vis = _obs0()
    with pytest.raises(err, match=name):
        estimate_pose(uv, vis, h, cam, **{name: value})


@pytest.mark.parametrize("reduce", ["frame", "sequence"])
def test_too_few_static_markers_says_how_many_were_visible_and_how_many_are_needed(reduce):
    h, cam, uv, vis = _obs0()
    vis = vis.clone()
    vis[:, 2:6] = False                                     # two of the six static markers left
    with pytest.raises(ValueError) as e:
        estimate_pose(uv, vis, h, cam, reduce=reduce)
    msg = str(e.value)
    assert ("found 2 of the 6 static markers visible; 3 are needed" in msg if reduce == "frame"
            else "at most 2 of the 6 static markers visible in a frame" in msg and "need at least one frame with three" in msg)


def test_reprojection_error_refuses_a_non_rigid_T_CD():
    h, cam, uv, vis = _obs0()
    T = pose_to_matrix(torch.tensor(PAPER_VIEWS[0], dtype=torch.float64)).clone()
    T[3] = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    with pytest.raises(ValueError, match="T_CD: not a rigid transform"):
        reprojection_error(T, uv, vis, h, cam)
    with pytest.raises(TypeError, match="T_CD"):
        reprojection_error(T.to(torch.complex128), uv, vis, h, cam)


def test_pure_pose_pieces_refuse_bad_input():
    from torchmimesis.pose_frame import frame_from_three, kabsch
    from torchmimesis.pose_scales import rough_scale, sor_scales

    N, S = 2, 6
    rays = torch.ones(N, S, 3, dtype=torch.float64)
    mask = torch.ones(N, S, dtype=torch.bool)
    D = torch.ones(S, S, dtype=torch.float64)
    model = torch.zeros(S, 3, dtype=torch.float64)
    k0 = torch.ones(N, dtype=torch.float64)
    for call, err, msg in [
        (lambda: rough_scale(rays.to(torch.complex128), D, mask), TypeError, "rays"),
        (lambda: rough_scale(rays, D, mask.double()), TypeError, "mask"),
        (lambda: rough_scale(rays, D[:5], mask), ValueError, "model_dist"),
        (lambda: sor_scales(rays, D, mask, k0[:1]), ValueError, "k0"),
        (lambda: sor_scales(rays, D, mask, k0, omega=2.0), ValueError, "omega"),
        (lambda: sor_scales(rays, D, mask, k0, max_sweeps=0), ValueError, "max_sweeps"),
        (lambda: sor_scales(rays, D, mask, k0, rescale=1), TypeError, "rescale"),
        (lambda: sor_scales(rays, D, mask, k0, exact_sweeps=1.0), TypeError, "exact_sweeps"),
        (lambda: kabsch(model.long(), rays, mask), TypeError, "model"),
        (lambda: kabsch(model[:5], rays, mask), ValueError, "model"),
        (lambda: kabsch(model, rays[..., :2], mask), ValueError, "points"),
        (lambda: frame_from_three(model[0], model[1].to(torch.complex128), model[2]), TypeError, "p1"),
        (lambda: frame_from_three(model[0], model[1], model[2, :2]), ValueError, "p2"),
    ]:
        with pytest.raises(err, match=msg):
            call()


def test_pose_functions_refuse_objects_that_are_not_a_humanoid_or_camera():
    h, cam, uv, vis = _obs0()
    T = pose_to_matrix(torch.tensor(PAPER_VIEWS[0], dtype=torch.float64))
    with pytest.raises(TypeError, match="humanoid: expected a Humanoid"):
        estimate_pose(uv, vis, "h", cam)
    with pytest.raises(TypeError, match="humanoid: expected a Humanoid"):
        reprojection_error(T, uv, vis, "h", cam)
    with pytest.raises(TypeError, match="camera: expected a torchmimesis Camera"):
        reprojection_error(T, uv, vis, h, "cam")
    with pytest.raises(TypeError, match="visible must be a bool"):
        reprojection_error(T, uv, vis.long(), h, cam)
    with pytest.raises(TypeError, match="uv must be real"):
        reprojection_error(T, uv.to(torch.complex128), vis, h, cam)
