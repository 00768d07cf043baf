"""sequence_pose: one pose per sequence from the coplanar static markers, and the mirrored hypothesis.

References: scipy's least squares over every frame's pixels, estimate_pose, closed-form facts of
the mirror (an involution keeping the waist), noise-free views recovered exactly.
"""
import math

import numpy as np
import pytest
import torch
from scenes import F64, NAMES, REST, view

from torchmimesis.occlusion import observe
from torchmimesis.rigid import position_error_mm, yaw_error_deg

def test_mirror_pose_is_an_involution_with_near_equal_reprojection(camera):
    from torchmimesis.sequence_pose import mirror_pose

    T = view(yaw_deg=12.0, t=(0.2, 0.1, 4.0))
    M = mirror_pose(T)
    torch.testing.assert_close(mirror_pose(M), T, atol=1e-10, rtol=0)
    assert torch.allclose(M[:3, 3], T[:3, 3])
    assert abs(float(torch.det(M[:3, :3])) - 1.0) < 1e-12
    assert float(yaw_error_deg(M, T)) > 5.0  # a different yaw ...
    model = torch.tensor([REST[n] for n in NAMES[:6]], dtype=F64)
    a = camera.project(model @ T[:3, :3].T + T[:3, 3])
    b = camera.project(model @ M[:3, :3].T + M[:3, 3])
    assert float((a - b).norm(dim=-1).max()) < 3.0  # ... that the coplanar static markers barely tell apart


def test_static_refinement_equals_full_least_squares_over_every_frame(camera):
    """refine_pose_with_motion without a motion reduces the frames to count-weighted mean pixels;
    its pose and RMS must equal scipy's least squares over every frame's static pixels."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    from torchmimesis.kinematics import Humanoid
    from torchmimesis.sequence_pose import refine_pose_with_motion
    from torchmimesis.rigid import pose_to_matrix

    h = Humanoid.default()
    T_true = pose_to_matrix(torch.tensor([0.1, 0.2, 2.5, -60.0, 8.0, 3.0], dtype=F64))
    g = torch.Generator().manual_seed(3)
    Tn, K = 30, h.n_markers
    p_D = h.marker_positions(torch.zeros(Tn, h.n_joints, dtype=F64))
    uv = camera.project(p_D @ T_true[:3, :3].T + T_true[:3, 3]) + 1.5 * torch.randn(Tn, K, 2, generator=g, dtype=F64)
    vis = torch.rand(Tn, K, generator=g) > 0.3
    sidx = h.static_marker_indices
    model = h.static_marker_positions().numpy()
    obs = [(int(np.flatnonzero(sidx.numpy() == k)[0]), uv[t, k].numpy()) for t in range(Tn) for k in sidx.tolist()
           if vis[t, k]]
    mi = np.array([o[0] for o in obs])
    U = np.array([o[1] for o in obs])

    def resid(q):
        R = Rotation.from_rotvec(q[:3]).as_matrix()
        pc = torch.from_numpy(model[mi] @ R.T + q[3:])
        return (camera.project(pc).numpy() - U).ravel()

    T0 = pose_to_matrix(torch.tensor([0.12, 0.18, 2.6, -57.0, 6.0, 1.0], dtype=F64))
    q0 = np.concatenate([Rotation.from_matrix(T0[:3, :3].numpy()).as_rotvec(), T0[:3, 3].numpy()])
    ref = least_squares(resid, q0, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    T_ref = np.eye(4)
    T_ref[:3, :3] = Rotation.from_rotvec(ref.x[:3]).as_matrix()
    T_ref[:3, 3] = ref.x[3:]
    T_got, rms = refine_pose_with_motion(T0, uv, vis, None, h, camera, noise_px=1.5, iterations=30, return_rms=True)
    np.testing.assert_allclose(T_got.numpy(), T_ref, atol=1e-8)
    rms_ref = math.sqrt(np.mean(resid(ref.x).reshape(-1, 2).__pow__(2).sum(-1)))
    assert abs(rms - rms_ref) < 1e-8
    # no iterations: the RMS of the given pose (within-marker scatter included)
    _, rms_t = refine_pose_with_motion(T_true, uv, vis, None, h, camera, iterations=0, return_rms=True)
    q_t = np.concatenate([Rotation.from_matrix(T_true[:3, :3].numpy()).as_rotvec(), T_true[:3, 3].numpy()])
    assert abs(rms_t - math.sqrt(np.mean(resid(q_t).reshape(-1, 2).__pow__(2).sum(-1)))) < 1e-10

def test_so3_exp_equals_the_matrix_exponential_and_refuses_bad_input():
    """Rodrigues' closed form against torch.matrix_exp of the skew matrix, float64, from the
    Taylor branch (|w| < 1e-8) to angles near pi, batched."""
    from torchmimesis.rigid import skew, so3_exp

    g = torch.Generator().manual_seed(5)
    d = torch.randn(7, 3, generator=g, dtype=F64)
    d = d / d.norm(dim=-1, keepdim=True)
    mags = torch.tensor([0.0, 1e-12, 3e-9, 2e-8, 1e-4, 0.7, 3.1], dtype=F64)
    w = (d * mags[:, None]).reshape(7, 1, 3).expand(7, 2, 3) * torch.tensor([1.0, -1.0], dtype=F64)[:, None]
    got = so3_exp(w)
    assert got.shape == (7, 2, 3, 3)
    torch.testing.assert_close(got, torch.matrix_exp(skew(w)), atol=2e-15, rtol=0)
    torch.testing.assert_close(got[0, 0], torch.eye(3, dtype=F64), atol=0, rtol=0)
    with pytest.raises(TypeError, match="w"):
        so3_exp(torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match=r"w: expected shape \[\.\.\., 3\]"):
        so3_exp(torch.zeros(2, 4, dtype=F64))


def test_refinement_jacobian_matches_autograd_and_central_differences(camera):
    """The analytic Jacobian of the weighted reprojection residuals with respect to the
    left-multiplied pose increment, against autograd through so3_exp and the projection, and
    against central differences, float64."""
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.rigid import so3_exp
    from torchmimesis.sequence_pose import _residual_jacobian

    h = Humanoid.default()
    T = view(yaw_deg=-35.0, t=(0.3, -0.2, 3.0))
    g = torch.Generator().manual_seed(2)
    P = h.marker_positions(0.3 * torch.randn(1, h.n_joints, generator=g, dtype=F64))[0]  # [K, 3]
    U = camera.project(P @ T[:3, :3].T + T[:3, 3]) + torch.randn(P.shape[0], 2, generator=g, dtype=F64)
    w = torch.rand(P.shape[0], generator=g, dtype=F64) + 0.5
    R, t = T[:3, :3], T[:3, 3]

    def resid(xi):
        pc = P @ (so3_exp(xi[:3]) @ R).T + t + xi[3:]
        return ((camera.project(pc, check=False) - U) * w[:, None]).reshape(-1)

    pr = P @ R.T
    J = _residual_jacobian(camera, pr, pr + t, w)
    assert J.shape == (2 * P.shape[0], 6)
    xi0 = torch.full((6,), 1e-30, dtype=F64)  # off the exact zero, where |w| has no derivative
    torch.testing.assert_close(J, torch.autograd.functional.jacobian(resid, xi0), atol=1e-9, rtol=1e-9)
    eps = 1e-6
    E = torch.eye(6, dtype=F64) * eps
    J_fd = torch.stack([(resid(E[i]) - resid(-E[i])) / (2 * eps) for i in range(6)], -1)
    torch.testing.assert_close(J, J_fd, atol=1e-5, rtol=1e-6)


def test_motion_refinement_is_a_stationary_point_of_its_weighted_least_squares(camera):
    """With a motion, the limb markers' weights follow the pose (their depth); the refined pose
    must be where scipy's least squares with those weights held fixed stays."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    from torchmimesis.kinematics import Humanoid
    from torchmimesis.rigid import pose_to_matrix
    from torchmimesis.sequence_pose import refine_pose_with_motion

    h = Humanoid.default()
    T_true = pose_to_matrix(torch.tensor([0.1, 0.2, 3.0, -20.0, 5.0, 2.0], dtype=F64))
    g = torch.Generator().manual_seed(4)
    Tn = 12
    theta = 0.4 * torch.randn(Tn, h.n_joints, generator=g, dtype=F64)
    p_D = h.marker_positions(theta)
    uv = camera.project(p_D @ T_true[:3, :3].T + T_true[:3, 3]) + torch.randn(Tn, h.n_markers, 2, generator=g,
                                                                             dtype=F64)
    vis = torch.rand(Tn, h.n_markers, generator=g) > 0.2
    T0 = pose_to_matrix(torch.tensor([0.13, 0.17, 3.1, -26.0, 7.0, 0.0], dtype=F64))
    T_got = refine_pose_with_motion(T0, uv, vis, theta, h, camera, noise_px=1.0, iterations=40)
    static = torch.zeros(h.n_markers, dtype=torch.bool)
    static[h.static_marker_indices] = True
    P, U = p_D[vis].numpy(), uv[vis].numpy()
    is_static = static.expand_as(vis)[vis].numpy()
    f_px = float(camera.focal) / float(camera.pixel_size.reshape(-1)[0])
    z = (P @ T_got[:3, :3].numpy().T + T_got[:3, 3].numpy())[:, 2]
    w = np.where(is_static, 1.0, 1.0 / np.sqrt(1.0 + (f_px * 0.03 / z) ** 2))

    def resid(q):
        pc = torch.from_numpy(P @ Rotation.from_rotvec(q[:3]).as_matrix().T + q[3:])
        return ((camera.project(pc).numpy() - U) * w[:, None]).ravel()

    q0 = np.concatenate([Rotation.from_matrix(T_got[:3, :3].numpy()).as_rotvec(), T_got[:3, 3].numpy()])
    ref = least_squares(resid, q0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    T_ref = np.eye(4)
    T_ref[:3, :3] = Rotation.from_rotvec(ref.x[:3]).as_matrix()
    T_ref[:3, 3] = ref.x[3:]
    np.testing.assert_allclose(T_got.numpy(), T_ref, atol=1e-8)
    assert float(position_error_mm(T_got, T_true)) < 50.0


def test_planar_pose_recovers_noise_free_views_and_matches_estimate_pose(camera):
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.sequence_pose import mirror_pose, planar_pose
    from torchmimesis.pose import estimate_pose
    from torchmimesis.viewpoints import random_views

    h = Humanoid.default()
    th = torch.zeros(8, 20, dtype=F64)
    for T in random_views(4, h, camera, seed=11):
        uv, vis = observe(h, th, T, camera, occlusion=False)
        uv0 = torch.where(vis[..., None], uv, torch.zeros_like(uv))
        Tp = planar_pose(uv0, vis, h, camera)
        if float(yaw_error_deg(Tp, T)) > 1.0:  # the other solution of the planar ambiguity
            Tp = mirror_pose(Tp)
        assert float(position_error_mm(Tp, T)) < 1e-3 and float(yaw_error_deg(Tp, T)) < 1e-4
        g = torch.Generator().manual_seed(1)
        uvn, visn = observe(h, th.repeat(8, 1), T, camera, noise_px=0.5, occlusion=False, generator=g)
        uvn0 = torch.where(visn[..., None], uvn, torch.zeros_like(uvn))
        Tn = planar_pose(uvn0, visn, h, camera)
        Te = estimate_pose(uvn0, visn, h, camera, reduce="sequence")
        if float(yaw_error_deg(Tn, Te)) > 5.0:
            Tn = mirror_pose(Tn)
        assert float(position_error_mm(Tn, Te)) < 30.0 and float(yaw_error_deg(Tn, Te)) < 2.0
    # fewer than four static markers ever seen: no planar estimate
    uv, vis = observe(h, th, random_views(1, h, camera, seed=11)[0], camera, occlusion=False)
    vis[:, :3] = False
    assert planar_pose(torch.where(vis[..., None], uv, torch.zeros_like(uv)), vis, h, camera) is None


def test_three_marker_pose_is_a_p3p_solution_and_matches_estimate_pose(camera):
    """Three static markers in every frame: the pose reprojects them exactly, is one of OpenCV's
    P3P solutions on the undistorted rays (noise-free), equals the iterative per-sequence
    estimate on noisy frames (to its tolerance), and sequence_poses uses it."""
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.pose import estimate_pose
    from torchmimesis.rigid import make_transform
    from torchmimesis.sequence_pose import sequence_poses, three_marker_pose
    from torchmimesis.viewpoints import random_views

    h = Humanoid.default()
    th = torch.zeros(8, 20, dtype=F64)
    sidx = h.static_marker_indices
    model = h.static_marker_positions()
    keep = [0, 2, 4]  # of the six static markers: three non-collinear ones
    hide = [int(sidx[j]) for j in range(6) if j not in keep]
    cv2 = pytest.importorskip("cv2")
    for T in random_views(4, h, camera, seed=5):
        uv, vis = observe(h, th, T, camera, occlusion=False)
        vis[:, hide] = False
        uv0 = torch.where(vis[..., None], uv, torch.zeros_like(uv))
        Tp, rms = three_marker_pose(uv0, vis, h, camera)
        assert rms < 1e-6
        P = model[keep]
        pr = camera.project(P @ Tp[:3, :3].T + Tp[:3, 3])
        assert float((pr - uv[0, sidx[keep]]).norm(dim=-1).max()) < 1e-6
        rays = camera.backproject(uv[0, sidx[keep]])
        xy = (rays[:, :2] / rays[:, 2:3]).numpy()
        n, rvecs, tvecs = cv2.solveP3P(P.numpy(), xy, np.eye(3), None, flags=cv2.SOLVEPNP_P3P)
        sols = [make_transform(torch.from_numpy(cv2.Rodrigues(r)[0]), torch.from_numpy(t.ravel()))
                for r, t in zip(rvecs, tvecs)]
        assert n >= 1 and min(float((S - Tp).abs().max()) for S in sols) < 1e-6
        g = torch.Generator().manual_seed(1)
        uvn, visn = observe(h, th.repeat(8, 1), T, camera, noise_px=0.5, occlusion=False, generator=g)
        visn[:, hide] = False
        uvn0 = torch.where(visn[..., None], uvn, torch.zeros_like(uvn))
        Tn, rms_n = three_marker_pose(uvn0, visn, h, camera)
        Te, info = estimate_pose(uvn0, visn, h, camera, reduce="sequence", return_info=True)
        # both fit the averaged pixels exactly (the least squares' floor), so the same RMS; three
        # points may have several such poses, and the pose is one of P3P's on the averaged rays
        assert abs(rms_n - float(info.reprojection_rms_px)) < 1e-9
        mean_px = uvn[:, sidx[keep]].mean(0)
        rays = camera.backproject(mean_px)
        xy = (rays[:, :2] / rays[:, 2:3]).numpy()
        n, rvecs, tvecs = cv2.solveP3P(P.numpy(), xy, np.eye(3), None, flags=cv2.SOLVEPNP_P3P)
        sols = [make_transform(torch.from_numpy(cv2.Rodrigues(r)[0]), torch.from_numpy(t.ravel()))
                for r, t in zip(rvecs, tvecs)]
        assert min(float((S - Tn).abs().max()) for S in sols) < 1e-6
        assert min(float((S - Te).abs().max()) for S in sols) < 1e-6
        Ts, d = sequence_poses([uvn0], [visn], h, camera)
        assert d[0]["pose_solver"] == "three_marker"
        torch.testing.assert_close(Ts[0], three_marker_pose(uvn0, visn, h, camera)[0], rtol=0, atol=1e-12)
    # different static markers in different frames, or none usable: no three-marker estimate
    vis2 = vis.clone()
    vis2[0, sidx[1]] = True
    vis2[0, sidx[0]] = False
    assert three_marker_pose(uv0, vis2, h, camera) is None
    assert three_marker_pose(uv0, torch.zeros_like(vis), h, camera) is None
    with pytest.raises(ValueError, match="iterations"):
        three_marker_pose(uv0, vis, h, camera, iterations=-1)


def test_sequence_poses_and_the_pose_stage(camera):
    """sequence_poses on a batch equals each sequence alone, the stage's forward equals it, and the
    pose of a noise-free view is exact (up to the planar mirror)."""
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.sequence_pose import PoseEstimator, mirror_pose, sequence_poses
    from torchmimesis.viewpoints import random_views

    h = Humanoid.default()
    th = torch.zeros(6, 20, dtype=F64)
    views = random_views(3, h, camera, seed=2)
    obs = [observe(h, th, T, camera, occlusion=False) for T in views]
    uv = [torch.where(v[..., None], u, torch.zeros_like(u)) for u, v in obs]
    vis = [v for _, v in obs]
    poses, diags = sequence_poses(uv, vis, h, camera)
    for b, T in enumerate(views):
        alone = sequence_poses([uv[b]], [vis[b]], h, camera)[0][0]
        torch.testing.assert_close(poses[b], alone, rtol=0, atol=1e-12)
        torch.testing.assert_close(PoseEstimator(h, camera)(uv[b], vis[b]), alone, rtol=0, atol=1e-12)
        Tp = poses[b] if float(yaw_error_deg(poses[b], T)) < 1.0 else mirror_pose(poses[b])
        assert float(position_error_mm(Tp, T)) < 1e-3
        assert diags[b]["pose_frames"] == 6
    for method in ("refined", "paper"):
        Tm = sequence_poses(uv[:1], vis[:1], h, camera, method=method)[0][0]
        assert torch.isfinite(Tm).all()


def test_sequence_poses_bad_input(camera):
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.sequence_pose import PoseEstimator, sequence_poses

    h = Humanoid.default()
    uv = torch.zeros(4, 16, 2, dtype=F64)
    vis = torch.zeros(4, 16, dtype=torch.bool)
    with pytest.raises(ValueError, match="method"):
        sequence_poses([uv], [vis], h, camera, method="pnp")
    with pytest.raises(ValueError, match="method"):
        PoseEstimator(h, camera, method="pnp")
    vis[:, :2] = True  # two static markers: never enough
    with pytest.raises(ValueError, match=r"uv\[0\]: visible: no frame has the 3 visible.*0:2, 1:2"):
        sequence_poses([uv, uv], [vis, vis], h, camera)


def test_pose_helpers_bad_input(camera):
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.sequence_pose import mirror_hypotheses, mirror_pose, robust_mean_pose, sequence_poses

    h = Humanoid.default()
    uv, vis = torch.zeros(4, 16, 2, dtype=F64), torch.ones(4, 16, dtype=torch.bool)
    with pytest.raises(ValueError, match="non-empty lists"):
        sequence_poses([], [], h, camera)
    with pytest.raises(TypeError, match=r"visible\[0\]"):
        sequence_poses([uv], [vis.float()], h, camera)
    with pytest.raises(ValueError, match="one entry per sequence"):
        mirror_hypotheses([view()], [uv, uv], [vis, vis], h, camera)
    with pytest.raises(ValueError, match="noise_px"):
        mirror_hypotheses([view()], [uv], [vis], h, camera, noise_px=float("nan"))
    with pytest.raises(ValueError, match="iterations"):
        mirror_hypotheses([view()], [uv], [vis], h, camera, iterations=-1)
    with pytest.raises(ValueError, match="Ts"):
        robust_mean_pose(torch.zeros(0, 4, 4, dtype=F64))
    with pytest.raises(ValueError, match=r"T: expected a \[4, 4\]"):
        mirror_pose(torch.eye(3, dtype=F64))


# ----------------------------------------------------------------------------- classes of bad input
def _seq_entries(h, camera):
    from torchmimesis.sequence_pose import (PoseEstimator, mirror_hypotheses, planar_pose, refine_pose_with_motion,
                                            sequence_poses, three_marker_pose)

    T0 = view()
    return {
        "sequence_poses": lambda u, v: sequence_poses([u], [v], h, camera),
        "planar_pose": lambda u, v: planar_pose(u, v, h, camera),
        "three_marker_pose": lambda u, v: three_marker_pose(u, v, h, camera),
        "refine_pose_with_motion": lambda u, v: refine_pose_with_motion(T0, u, v, None, h, camera),
        "mirror_hypotheses": lambda u, v: mirror_hypotheses([T0], [u], [v], h, camera),
        "PoseEstimator": lambda u, v: PoseEstimator(h, camera)(u, v),
    }


@pytest.mark.parametrize("entry", ["sequence_poses", "planar_pose", "three_marker_pose", "refine_pose_with_motion",
                                   "mirror_hypotheses",
                                   "PoseEstimator"])
@pytest.mark.parametrize("kind,err,msg", [
    ("complex", TypeError, "uv.*real"), ("int", TypeError, "uv.*float32 or float64"),
    ("int_visible", TypeError, "visible.*bool"), ("no_frames", ValueError, "at least one frame"),
    ("nan_visible", ValueError, "finite"), ("shape", ValueError, "shape"),
])
def test_every_pose_helper_refuses_observations_of_the_wrong_kind(camera, entry, kind, err, msg):
    from torchmimesis.kinematics import Humanoid

    h = Humanoid.default()
    uv, vis = torch.full((4, 16, 2), 300.0, dtype=F64), torch.ones(4, 16, dtype=torch.bool)
    if kind == "complex":
        uv = uv.to(torch.complex128)
    elif kind == "int":
        uv = uv.long()
    elif kind == "int_visible":
        vis = vis.long()
    elif kind == "no_frames":
        uv, vis = uv[:0], vis[:0]
    elif kind == "nan_visible":
        uv[0, 0, 0] = float("nan")
    else:
        uv, vis = uv[:, :15], vis[:, :15]
    with pytest.raises(err, match=msg):
        _seq_entries(h, camera)[entry](uv, vis)


def test_pose_helpers_refuse_bad_options_and_poses(camera):
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.sequence_pose import (PoseEstimator, mirror_hypotheses, mirror_pose, refine_pose_with_motion,
                                            robust_mean_pose, sequence_poses)

    h = Humanoid.default()
    uv, vis = torch.full((4, 16, 2), 300.0, dtype=F64), torch.ones(4, 16, dtype=torch.bool)
    T = view()
    bad_T = T.clone()
    bad_T[3] = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=F64)
    with pytest.raises(ValueError, match="T: not a rigid transform"):
        mirror_pose(bad_T)
    with pytest.raises(TypeError, match="T"):
        mirror_pose(T.to(torch.complex128))
    with pytest.raises(ValueError, match="Ts: not a rigid transform"):
        robust_mean_pose(bad_T[None])
    with pytest.raises(ValueError, match="T0: not a rigid transform"):
        refine_pose_with_motion(bad_T, uv, vis, None, h, camera)
    with pytest.raises(ValueError, match=r"theta must have shape \[4, 20\]"):
        refine_pose_with_motion(T, uv, vis, torch.zeros(3, 20, dtype=F64), h, camera)
    with pytest.raises(TypeError, match="theta"):
        refine_pose_with_motion(T, uv, vis, torch.zeros(4, 20, dtype=torch.complex128), h, camera)
    for name, value, err in (("noise_px", -1.0, ValueError), ("limb_sigma_m", 0.0, ValueError),
                             ("iterations", 1.5, TypeError), ("return_rms", 1, TypeError)):
        with pytest.raises(err, match=name):
            refine_pose_with_motion(T, uv, vis, None, h, camera, **{name: value})
    with pytest.raises(TypeError, match="poses must be a list"):
        mirror_hypotheses(T, [uv], [vis], h, camera)
    with pytest.raises(TypeError, match="noise_px"):
        mirror_hypotheses([T], [uv], [vis], h, camera, noise_px="1")
    with pytest.raises(TypeError, match="uv and visible must be lists"):
        sequence_poses(uv, vis, h, camera)
    with pytest.raises(TypeError, match="dtype"):
        sequence_poses([uv], [vis], h, camera, dtype=torch.int64)
    with pytest.raises(ValueError, match="method"):
        PoseEstimator(h, camera, method="pnp")
    with pytest.raises(TypeError, match="dtype"):
        PoseEstimator(h, camera, dtype=torch.float16)
