"""The pose from the whole body, for views that hide or flatten the trunk."""
from __future__ import annotations

import pytest
import torch

from torchmimesis.body_pose import MIN_BODY_MARKERS, poses_or_whole_body, trunk_edge_on, whole_body_pose
from torchmimesis.camera import Camera
from torchmimesis.kinematics import Humanoid
from torchmimesis.occlusion import observe
from torchmimesis.rigid import pose_to_matrix, position_error_mm, yaw_error_deg
from torchmimesis.sequence_pose import sequence_poses
from torchmimesis.synthetic import synthetic_motions


@pytest.fixture(scope="module")
def scene():
    h, cam = Humanoid.default(), Camera.default()
    th = synthetic_motions(seed=0, n_patterns=1, motions=["walk"])["walk"][0]
    T = pose_to_matrix(torch.tensor([0.1, 0.2, 3.0, 10.0, 3.0, 0.0], dtype=torch.float64))   # near the right side
    uv, vis = observe(h, th, T, cam, noise_px=1.0, generator=torch.Generator().manual_seed(0))
    vis = vis.clone()
    vis[:, h.static_marker_indices] = False      # the trunk hidden: no static-marker pose
    vis[:, h.static_marker_indices[0]] = True    # but the waist
    uv = torch.where(vis.unsqueeze(-1), uv, torch.full_like(uv, float("nan")))
    return h, cam, th, T, uv, vis


def test_whole_body_pose_under_the_true_motion(scene):
    h, cam, th, T, uv, vis = scene
    with pytest.raises(ValueError, match="no frame has the 3 visible"):
        sequence_poses([uv], [vis], h, cam)
    Te, rms = whole_body_pose(uv, vis, th, h, cam, limb_sigma_m=0.03)
    assert float(position_error_mm(Te, T)) < 30.0 and float(yaw_error_deg(Te, T)) < 2.0 and rms < 3.0


def test_poses_or_whole_body_alternates_and_reports(scene):
    h, cam, th, T, uv, vis = scene
    calls = []

    def static(u, v):
        return sequence_poses(u, v, h, cam)

    def imitate(u, v, T_CD):          # a perfect imitation: the motion performed
        calls.append(T_CD)
        return th

    poses, diags = poses_or_whole_body([uv], [vis], static, imitate, th.mean(0), h, cam, noise_px=1.0)
    assert diags[0]["pose_method"] == "whole_body" and len(calls) == diags[0]["pose_rounds"] == 2
    assert float(position_error_mm(poses[0], T)) < 30.0 and float(yaw_error_deg(poses[0], T)) < 2.0
    # a sequence the static markers pose is passed through as it was
    _, full = observe(h, th, T, cam)
    uv2, _ = observe(h, th, T, cam)
    p2, d2 = poses_or_whole_body([uv2], [full], static, imitate, th.mean(0), h, cam)
    torch.testing.assert_close(p2[0], static([uv2], [full])[0][0])
    assert d2[0]["pose_method"] in ("planar", "static_markers") and d2[0]["pose_trunk_edge_on"] is True   # 10 deg from the profile


def test_whole_body_pose_raises_below_the_bound(scene):
    h, cam, th, T, uv, vis = scene
    few = torch.zeros_like(vis)
    few[:, [0, 1] + list(range(6, 6 + MIN_BODY_MARKERS - 3))] = True   # two static markers, four in all
    uv_f = torch.where(few.unsqueeze(-1), torch.nan_to_num(uv, nan=100.0), torch.full_like(uv, float("nan")))
    with pytest.raises(ValueError, match=f"needs {MIN_BODY_MARKERS} visible markers"):
        whole_body_pose(uv_f, few, th, h, cam)
    with pytest.raises(ValueError, match=r"^uv\[1\]: .*needs"):
        poses_or_whole_body([uv, uv_f], [vis, few], lambda u, v: sequence_poses(u, v, h, cam),
                            lambda u, v, T_: th, th.mean(0), h, cam)
    with pytest.raises(ValueError, match="theta"):
        whole_body_pose(uv, vis, th[:, :3], h, cam)
    with pytest.raises(ValueError, match="n_yaw"):
        whole_body_pose(uv, vis, th, h, cam, n_yaw=0)


def test_trunk_edge_on():
    h = Humanoid.default()
    side = pose_to_matrix(torch.tensor([0.0, 0.2, 3.0, 0.0, 0.0, 0.0], dtype=torch.float64))
    front = pose_to_matrix(torch.tensor([0.0, 0.2, 3.0, -90.0, 0.0, 0.0], dtype=torch.float64))
    assert trunk_edge_on(side, h) and not trunk_edge_on(front, h)
    with pytest.raises(ValueError, match="limit_deg"):
        trunk_edge_on(side, h, limit_deg=-1.0)


def test_imitate_poses_a_hidden_trunk_from_the_whole_body(small_setup):
    """Mimesis.imitate on a view whose static markers do not give a pose: the whole body does,
    the motion is recognized, and the diagnostics say which way the pose was found."""
    from scenes import observed

    h, mim = small_setup["humanoid"], small_setup["mim"]
    T = pose_to_matrix(torch.tensor([0.1, 0.2, 3.0, -60.0, 3.0, 0.0], dtype=torch.float64))
    ok = 0
    items = observed(small_setup, T, noise_px=1.0)[::2]       # one pattern of each motion
    for label, th, uv, vis in items:
        vis = vis.clone()
        vis[:, h.static_marker_indices[1:]] = False              # only the waist of the trunk
        uv = torch.where(vis.unsqueeze(-1), uv, torch.full_like(uv, float("nan")))
        r = mim.imitate(uv, vis)
        assert r.diagnostics["pose_method"] == "whole_body"
        ok += r.label == label
    assert ok >= len(items) - 1
