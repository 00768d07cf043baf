"""rigid.py: the pose convention in closed form, round trips, gimbal lock, rigidity checks."""
import math

import pytest
import torch
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from torchmimesis.rigid import (check_rigid, invert_transform, matrix_to_pose, nearest_rotation,
                                pose_to_matrix, transform_points, yaw_error_deg)

F64 = torch.float64


def _pose(*v):
    return torch.tensor(v, dtype=F64)


def test_rest_pose_is_upright_profile():
    R = pose_to_matrix(_pose(0, 0, 0, 0, 0, 0))[:3, :3]
    # D x (forward) -> image right, D y (left) -> away from the camera, D z (up) -> image up
    assert R.tolist() == [[1, 0, 0], [0, 0, -1], [0, 1, 0]]


def test_yaw_closed_forms():
    fwd = lambda a: pose_to_matrix(_pose(0, 0, 0, a, 0, 0))[:3, 0]
    assert torch.allclose(fwd(90), _pose(0, 0, 1), atol=1e-15)        # back to the camera
    assert torch.allclose(fwd(-90), _pose(0, 0, -1), atol=1e-15)      # facing the camera
    assert torch.allclose(fwd(180), _pose(-1, 0, 0), atol=1e-15)
    up = pose_to_matrix(_pose(0, 0, 0, 37, 0, 0))[:3, 2]
    assert torch.allclose(up, _pose(0, -1, 0), atol=1e-15)            # yaw keeps him upright


def test_pitch_and_roll_closed_forms():
    b = 30.0
    up = pose_to_matrix(_pose(0, 0, 0, 0, b, 0))[:3, 2]
    rb = math.radians(b)
    assert torch.allclose(up, _pose(0, -math.cos(rb), math.sin(rb)), atol=1e-15)   # leans away: camera looks up
    g = 20.0
    up = pose_to_matrix(_pose(0, 0, 0, 0, 0, g))[:3, 2]
    rg = math.radians(g)
    # camera rolled clockwise -> up vector turns counter-clockwise in the image (towards -x)
    assert torch.allclose(up, _pose(-math.sin(rg), -math.cos(rg), 0), atol=1e-15)


def test_against_scipy_euler():
    a, b, g = 40.0, -25.0, 15.0
    M = Rotation.from_euler("YXZ", [a, b, g], degrees=True).as_matrix()   # intrinsic y-x-z
    R0 = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=F64)
    R = torch.from_numpy(M).T @ R0
    T = pose_to_matrix(_pose(0.1, 0.2, 3.0, a, b, g))
    assert torch.allclose(T[:3, :3], R, atol=1e-14)
    assert T[:3, 3].tolist() == pytest.approx([0.1, 0.2, 3.0])


@settings(max_examples=200, deadline=None)
@given(st.floats(-179.9, 180), st.floats(-89.9, 89.9), st.floats(-179.9, 180),
       st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5))
def test_round_trip(a, b, g, x, y, z):
    pose = _pose(x, y, z, a, b, g)
    back = matrix_to_pose(pose_to_matrix(pose))
    assert torch.allclose(back[:3], pose[:3], atol=1e-12)
    d = (back[3:] - pose[3:] + 180) % 360 - 180
    assert bool((d.abs() < 1e-7).all()), (back, pose)


def test_gimbal_lock():
    for b in (90.0, -90.0):
        T = pose_to_matrix(_pose(0, 0, 1, 30, b, 25))
        p = matrix_to_pose(T)
        assert p[4].item() == pytest.approx(b)
        assert p[5].item() == 0
        assert torch.allclose(pose_to_matrix(p), T, atol=1e-12)


def test_batched_and_differentiable():
    pose = torch.randn(4, 3, 6, dtype=F64) * 20
    T = pose_to_matrix(pose)
    assert T.shape == (4, 3, 4, 4)
    p = pose[0, :1].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(pose_to_matrix, (p,))


def test_transform_and_invert():
    T = pose_to_matrix(_pose(0.3, -0.1, 2.0, 10, 20, 30))
    p = torch.randn(5, 3, dtype=F64)
    q = transform_points(T, p)
    assert torch.allclose(q, p @ T[:3, :3].T + T[:3, 3], atol=1e-14)
    assert torch.allclose(transform_points(invert_transform(T), q), p, atol=1e-12)
    assert torch.allclose(invert_transform(T) @ T, torch.eye(4, dtype=F64), atol=1e-12)
    assert torch.allclose(transform_points(T, p[0]), q[0])


def test_yaw_error():
    T1 = pose_to_matrix(_pose(0, 0, 2, 30, 10, 5))
    T2 = pose_to_matrix(_pose(0, 0, 2, 42, 10, 5))
    assert yaw_error_deg(T2, T1).item() == pytest.approx(12.0)
    T3 = pose_to_matrix(_pose(0, 0, 2, -170, 10, 5))
    assert yaw_error_deg(T3, T1).item() == pytest.approx(160.0)


def test_nearest_rotation_is_proper():
    M = torch.randn(10, 3, 3, dtype=F64)
    R = nearest_rotation(M)
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=F64).expand(10, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(10, dtype=F64))


def test_check_rigid_rejects_non_rigid():
    T = pose_to_matrix(_pose(0, 0, 1, 10, 0, 0))
    check_rigid(T)
    S = T.clone()
    S[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="not a rigid transform"):
        check_rigid(S, "T_CD")
    Refl = T.clone()
    Refl[:3, 0] *= -1
    with pytest.raises(ValueError, match="det R"):
        check_rigid(Refl)
    Row = T.clone()
    Row[3, 0] = 0.5
    with pytest.raises(ValueError, match="last row"):
        check_rigid(Row)
    with pytest.raises(ValueError, match="NaN"):
        check_rigid(torch.full((4, 4), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="not a rigid"):
        matrix_to_pose(S)


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"pose: expected shape \[\.\.\., 6\]"):
        pose_to_matrix(torch.zeros(5, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        pose_to_matrix(torch.full((6,), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="T: expected shape"):
        transform_points(torch.zeros(3, 3, dtype=F64), torch.zeros(3, dtype=F64))
    with pytest.raises(TypeError):
        pose_to_matrix(torch.zeros(6, dtype=torch.long))
