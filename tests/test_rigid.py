"""rigid.py: the pose convention in closed form, round trips, gimbal lock, rigidity checks."""
import math

import pytest
import torch
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from torchmimesis.rigid import (check_rigid, invert_transform, matrix_to_pose, nearest_rotation,
                                pose_to_matrix, position_error, position_error_mm, skew,
                                transform_points, yaw_error_deg)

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


@pytest.mark.parametrize("T,msg", [
    (torch.eye(3, dtype=F64), r"T_CD: expected a \[4, 4\]"),
    (torch.eye(4, dtype=F64)[None], r"T_CD: expected a \[4, 4\]"),
    (torch.diag(torch.tensor([2.0, 2.0, 2.0, 1.0], dtype=F64)), "R\\^T R"),
    (torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=F64)), "det R = -1"),
    (torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], dtype=F64), "last row"),
    (torch.full((4, 4), float("nan"), dtype=F64), "finite"),
])
def test_non_rigid_transforms_are_refused(T, msg):
    with pytest.raises(ValueError, match=msg):
        check_rigid(T, "T_CD", batched=False)


def test_check_rigid_batched_dtype_device_and_type():
    T = pose_to_matrix(torch.tensor([[0, 0, 1, 10, 0, 0], [0.1, 0, 2, -30, 20, 5]], dtype=F64))
    assert check_rigid(T) is T                                   # [B, 4, 4] accepted by default
    bad = T.clone()
    bad[1, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="T: not a rigid transform"):
        check_rigid(bad)
    with pytest.raises(ValueError, match=r"T: expected shape \[\.\.\., 4, 4\]"):
        check_rigid(torch.eye(3, dtype=F64))
    with pytest.raises(ValueError, match="T_CD: dtype torch.float32 does not match"):
        check_rigid(T[0].float(), "T_CD", dtype=F64)
    with pytest.raises(ValueError, match="T_CD: on meta"):
        check_rigid(torch.eye(4, dtype=F64, device="meta"), "T_CD", device="cpu")
    with pytest.raises(TypeError, match="T_CD: expected a torch.Tensor"):
        check_rigid([[1.0, 0, 0, 0]] * 4, "T_CD")
    with pytest.raises(TypeError, match="T: expected a real floating-point tensor"):
        check_rigid(torch.eye(4, dtype=torch.long))
    # the tolerance: a 1e-5 deviation passes at atol=1e-4, not at the float64 default 1e-6
    near = T[0].clone()
    near[0, 0] += 1e-5
    check_rigid(near, atol=1e-4)
    with pytest.raises(ValueError, match="tolerance 1e-06"):
        check_rigid(near)


def test_skew_is_the_cross_product_matrix():
    g = torch.Generator().manual_seed(0)
    w = torch.randn(4, 5, 3, generator=g, dtype=F64)
    v = torch.randn(4, 5, 3, generator=g, dtype=F64)
    K = skew(w)
    assert K.shape == (4, 5, 3, 3)
    torch.testing.assert_close((K @ v[..., None])[..., 0], torch.linalg.cross(w, v), rtol=0, atol=1e-15)
    torch.testing.assert_close(K.transpose(-1, -2), -K, rtol=0, atol=0)
    x, y, z = 1.0, 2.0, 3.0
    assert skew(torch.tensor([x, y, z], dtype=F64)).tolist() == [[0, -z, y], [z, 0, -x], [-y, x, 0]]
    # exp(skew(a k)) is the rotation by angle a about the unit axis k (scipy's rotation vector)
    k = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    rv = 0.7 * k / k.norm()
    torch.testing.assert_close(torch.matrix_exp(skew(rv)),
                               torch.tensor(Rotation.from_rotvec(rv.numpy()).as_matrix()), rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match=r"w: expected shape \[\.\.\., 3\]"):
        skew(torch.zeros(4, dtype=F64))
    with pytest.raises(TypeError, match="w"):
        skew([1.0, 2.0, 3.0])


def test_position_error_mm_closed_form():
    a = pose_to_matrix(_pose(0.1, 0.2, 1.0, 30, 10, 0))
    b = pose_to_matrix(_pose(0.1 + 0.003, 0.2 - 0.004, 1.0, -60, 0, 5))   # a 3-4-5 triangle: 5 mm
    assert abs(float(position_error_mm(a, b)) - 5.0) < 1e-10
    assert abs(float(position_error(a, b)) - 0.005) < 1e-13
    batch = torch.stack([a, b])
    torch.testing.assert_close(position_error_mm(batch, a.expand(2, 4, 4)),
                               torch.tensor([0.0, 5.0], dtype=F64), rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match=r"T_true: expected shape"):
        position_error_mm(a, torch.eye(3, dtype=F64))
    with pytest.raises(TypeError, match="T_est"):
        position_error_mm([0.0], a)


# ----------------------------------------------------------------------------- classes of bad input
def _rigid_entries():
    from torchmimesis import rigid as rg

    T = pose_to_matrix(torch.tensor([0.1, 0.2, 1.0, 30.0, -10.0, 5.0], dtype=torch.float64))
    return {
        "matrix_to_pose": ("T", lambda x: rg.matrix_to_pose(x)), "check_rigid": ("T", lambda x: rg.check_rigid(x)),
        "transform_points": ("T", lambda x: rg.transform_points(x, torch.zeros(2, 3, dtype=torch.float64))),
        "invert_transform": ("T", rg.invert_transform), "yaw_error_deg": ("T_est", lambda x: rg.yaw_error_deg(x, T)),
        "yaw_error_deg_true": ("T_true", lambda x: rg.yaw_error_deg(T, x)),
        "position_error": ("T_est", lambda x: rg.position_error(x, T)),
        "position_error_mm": ("T_true", lambda x: rg.position_error_mm(T, x)),
    }


@pytest.mark.parametrize("entry", sorted(_rigid_entries()))
@pytest.mark.parametrize("kind", ["complex", "int", "bool", "float16", "list", "shape"])
def test_every_transform_function_refuses_the_wrong_kind(entry, kind):
    """Complex, integer, bool, float16, non-tensor or misshapen transforms: TypeError / ValueError
    naming the argument (never a silent cast, never an internal torch error)."""
    name, fn = _rigid_entries()[entry]
    T = torch.eye(4, dtype=torch.float64)
    bad = {"complex": T.to(torch.complex128), "int": T.long(), "bool": T > 0, "float16": T.half(), "list": T.tolist(),
           "shape": T[:3]}[kind]
    err = ValueError if kind == "shape" else TypeError
    with pytest.raises(err, match=f"^{name}: "):
        fn(bad)


@pytest.mark.parametrize("fn,args", [
    ("pose_to_matrix", lambda: (torch.zeros(6, dtype=torch.complex128),)),
    ("make_transform", lambda: (torch.eye(3, dtype=torch.complex128), torch.zeros(3, dtype=torch.float64))),
    ("make_transform", lambda: (torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.long))),
    ("nearest_rotation", lambda: (torch.eye(3).long(),)),
    ("skew", lambda: (torch.zeros(3, dtype=torch.complex64),)),
])
def test_builders_refuse_complex_and_integer_input(fn, args):
    from torchmimesis import rigid as rg

    with pytest.raises(TypeError, match="real floating-point"):
        getattr(rg, fn)(*args())


@pytest.mark.parametrize("which", ["T_est", "T_true"])
@pytest.mark.parametrize("value", [float("inf"), -float("inf"), float("nan")])
def test_yaw_error_of_a_non_finite_rotation_is_nan(which, value):
    """A failed (non-finite) estimate never reads as a finite yaw error."""
    from torchmimesis.rigid import yaw_error_deg

    T = pose_to_matrix(torch.tensor([0.0, 0.3, 1.0, -45.0, 0.0, 0.0], dtype=torch.float64))
    bad = T.clone()
    bad[0, 1] = value
    err = yaw_error_deg(bad, T) if which == "T_est" else yaw_error_deg(T, bad)
    assert torch.isnan(err)
    assert float(yaw_error_deg(T, T)) == 0.0


def test_check_rigid_messages_name_the_argument_and_what_was_found():
    T = torch.eye(4, dtype=torch.float64)
    T[3] = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"T_CD: not a rigid transform: the last row deviates from \(0, 0, 0, 1\)"):
        check_rigid(T, "T_CD")
    T = torch.diag(torch.tensor([2.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"T_CD: not a rigid transform: R\^T R deviates"):
        check_rigid(T, "T_CD")
    T = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"T_CD: not a rigid transform: det R = -1"):
        check_rigid(T, "T_CD")


@pytest.mark.parametrize("atol", [-1.0, float("nan"), float("inf"), True, "1e-6"])
def test_check_rigid_refuses_a_bad_tolerance(atol):
    with pytest.raises(ValueError, match="atol"):
        check_rigid(torch.eye(4, dtype=torch.float64), atol=atol)
