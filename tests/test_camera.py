"""Camera: division-model projection (eq 2-4), its exact inverse (eq 5-7), in_view, spherical (eq 8)."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from torchmimesis.camera import Camera, cartesian_to_spherical, spherical_to_cartesian
from torchmimesis.rigid import PAPER_VIEWS, pose_to_matrix, transform_points

F64 = torch.float64


def _cam(kappa=-1.8e5):
    return Camera(focal=0.9e-3, pixel_size=(5e-6, 6e-6), center=(320.0, 240.0), kappa=kappa,
                  image_size=(640, 480))


def _reference_project(p, f, su, sv, cu, cv, kappa):
    """Independent numpy reference: pinhole, then distort by solving the division model
    r = rd / (1 + kappa rd^2) for rd with np.roots (the root nearest r)."""
    x, y, z = p
    dx, dy = f * x / z, f * y / z
    r = math.hypot(dx, dy)
    if r == 0:
        rd = 0.0
    else:
        roots = np.roots([kappa * r, -1.0, r])          # kappa r rd^2 - rd + r = 0
        roots = roots[np.isreal(roots)].real
        rd = roots[np.argmin(abs(roots - r))]
    s = rd / r if r > 0 else 1.0
    return dx * s / su + cu, dy * s / sv + cv


def test_project_matches_division_model_reference():
    cam = _cam()
    pts = torch.tensor([[0.3, -0.2, 1.0], [1.0, 0.8, 0.6], [-0.5, 0.1, 2.0], [0.0, 0.0, 3.0]], dtype=F64)
    uv = cam.project(pts)
    for p, q in zip(pts.tolist(), uv.tolist()):
        ref = _reference_project(p, 0.9e-3, 5e-6, 6e-6, 320.0, 240.0, -1.8e5)
        assert q == pytest.approx(ref, abs=1e-9)


def test_kappa_zero_is_pinhole():
    cam = Camera(2e-3, 1e-5, (100.0, 50.0), 0.0, (200, 100))
    p = torch.tensor([0.1, -0.2, 2.0], dtype=F64)
    assert cam.project(p).tolist() == pytest.approx([100 + 2e-3 * 0.05 / 1e-5, 50 - 2e-3 * 0.1 / 1e-5])


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-3, 3), y=st.floats(-3, 3), z=st.floats(0.05, 10),
       kappa=st.sampled_from([-1.8e5, -2e4, 0.0, 2e4]))
def test_projection_round_trip(x, y, z, kappa):
    cam = _cam(kappa)
    p = torch.tensor([x, y, z], dtype=F64)
    if kappa > 0:
        r2 = (0.9e-3 / z) ** 2 * (x * x + y * y)
        if 1 - 4 * kappa * r2 < 0:
            with pytest.raises(ValueError, match="projectable disc"):
                cam.project(p)
            return
    ray = cam.backproject(cam.project(p))
    assert ray[2].item() == pytest.approx(0.9e-3)
    back = ray * (z / ray[2])
    assert torch.allclose(back, p, rtol=1e-9, atol=1e-9 * (1 + abs(x) + abs(y)))


@settings(max_examples=100, deadline=None)
@given(u=st.floats(-0.5, 639.5), v=st.floats(-0.5, 479.5), depth=st.floats(0.1, 10))
def test_backprojection_round_trip(u, v, depth):
    cam = Camera.default()
    uv = torch.tensor([u, v], dtype=F64)
    ray = cam.backproject(uv)
    assert torch.allclose(cam.project(ray * depth), uv, atol=1e-7)


def test_gradcheck_project_and_backproject():
    cam = _cam()
    p = torch.tensor([[0.3, -0.2, 1.0], [1.0, 0.8, 0.6]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(cam.project, (p,))
    uv = torch.tensor([[100.0, 400.0], [500.0, 30.0]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(cam.backproject, (uv,))
    # also in the calibration parameters
    from torchmimesis.camera import project_points
    f = torch.tensor(0.9e-3, dtype=F64, requires_grad=True)
    k = torch.tensor(-1.8e5, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda f, k: project_points(p.detach(), f, cam.pixel_size, cam.center, k), (f, k))


def test_project_jacobian_against_autograd():
    cam = _cam()
    p = torch.tensor([[0.3, -0.2, 1.0], [1.0, 0.8, 0.6], [0.0, 0.0, 2.0]], dtype=F64)
    J = cam.project_jacobian(p)
    for i in range(3):
        Ja = torch.autograd.functional.jacobian(cam.project, p[i])
        assert torch.allclose(J[i], Ja, rtol=1e-9, atol=1e-9)


def test_undistort_and_intrinsics_match_pinhole():
    cam = Camera.default()
    p = torch.tensor([[0.4, -0.3, 1.2], [-1.0, 0.5, 2.0]], dtype=F64)
    ideal = p @ cam.intrinsic_matrix().T
    ideal = ideal[:, :2] / ideal[:, 2:]
    und = cam.undistort_pixels(cam.project(p))
    assert torch.allclose(und, ideal, atol=1e-9)
    assert torch.allclose(cam.distort_pixels(und), cam.project(p), atol=1e-9)


def test_in_view_cases():
    cam = Camera.default()
    p = torch.tensor([[0.0, 0.0, 1.0],        # on the axis
                      [0.0, 0.0, -1.0],       # behind
                      [0.0, 0.0, 0.0],        # at the centre
                      [5.0, 0.0, 1.0],        # in front but beyond the image's right edge
                      [0.0, 1.0, 1.0],        # 45 deg down: inside (vertical half-FOV ~61 deg)
                      [0.0, 3.0, 1.0],        # 72 deg down: below the image
                      [float("nan"), 0.0, 1.0]], dtype=F64)
    assert cam.in_view(p).tolist() == [True, False, False, False, True, False, False]


def test_default_camera_sees_the_paper_views():
    from torchmimesis.kinematics import Humanoid
    hum, cam = Humanoid.default(), Camera.default()
    T = pose_to_matrix(torch.tensor(PAPER_VIEWS, dtype=F64))
    pts = transform_points(T, hum.marker_positions(torch.zeros(3, hum.n_joints, dtype=F64)))
    assert bool(cam.in_view(pts).all())                       # every marker, every view, zero pose
    head = transform_points(T, hum.head_position().expand(3, 1, 3))
    assert bool(cam.in_view(head).all())
    lo, hi = hum.joint_limits
    g = torch.Generator().manual_seed(0)
    th = lo + (hi - lo) * torch.rand(50, 3, hum.n_joints, generator=g, dtype=F64)
    frac = cam.in_view(transform_points(T, hum.marker_positions(th))).double().mean((0, 2))
    assert bool((frac > 0.9).all()), frac
    # upright: the head is above the waist in the image in every view
    uv = cam.project(pts)
    assert bool((uv[:, 1, 1] < uv[:, 0, 1]).all())


def test_spherical_against_closed_form():
    p = torch.tensor([[1.0, 1.0, math.sqrt(2.0)], [0.0, -2.0, 0.0], [-1.0, 0.0, -1.0]], dtype=F64)
    s = cartesian_to_spherical(p)
    assert s[0].tolist() == pytest.approx([2.0, math.pi / 4, math.pi / 4])
    assert s[1].tolist() == pytest.approx([2.0, -math.pi / 2, math.pi / 2])
    assert s[2].tolist() == pytest.approx([math.sqrt(2), math.pi, 3 * math.pi / 4])
    assert cartesian_to_spherical(p, positive_longitude=True)[1, 1].item() == pytest.approx(1.5 * math.pi)
    g = torch.Generator().manual_seed(1)
    q = torch.randn(100, 3, generator=g, dtype=F64)
    sq = cartesian_to_spherical(q)
    assert bool((sq[:, 1] > -math.pi).all() and (sq[:, 1] <= math.pi).all())
    assert bool((sq[:, 2] >= 0).all() and (sq[:, 2] <= math.pi).all())
    assert torch.allclose(spherical_to_cartesian(sq), q, atol=1e-12)


def test_device_and_dtype_follow(device):
    cam = Camera.default(device=device)
    p = torch.tensor([[0.1, 0.2, 1.0]], dtype=F64, device=device)
    assert cam.project(p).device.type == device.type
    c32 = cam.to(dtype=torch.float32)
    assert c32.project(p.float()).dtype == torch.float32


# ---------------------------------------------------------------------------------- bad inputs
def test_bad_point_shape():
    with pytest.raises(ValueError, match=r"p: expected shape \[\.\.\., 3\]"):
        Camera.default().project(torch.zeros(4, 2, dtype=F64))


def test_points_behind_camera_raise():
    with pytest.raises(ValueError, match="behind the camera"):
        Camera.default().project(torch.tensor([0.0, 0.0, -1.0], dtype=F64))
    out = Camera.default().project(torch.tensor([[0.0, 0.0, -1.0], [0, 0, 1.0]], dtype=F64), check=False)
    assert torch.isnan(out[0]).all() and torch.isfinite(out[1]).all()


def test_positive_kappa_outside_disc_raises():
    cam = _cam(kappa=1e5)                     # disc radius 1/(2 sqrt(kappa)) = 1.58 mm on the plane
    with pytest.raises(ValueError, match="projectable disc"):
        cam.project(torch.tensor([3.0, 0.0, 1.0], dtype=F64))


def test_pixels_beyond_backprojectable_disc_raise():
    cam = Camera.default()
    with pytest.raises(ValueError, match="backprojectable disc"):
        cam.backproject(torch.tensor([319.5 + 500.0, 239.5], dtype=F64))


def test_nan_inputs_raise():
    cam = Camera.default()
    with pytest.raises(ValueError, match="NaN"):
        cam.project(torch.tensor([float("nan"), 0.0, 1.0], dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        cam.backproject(torch.tensor([float("nan"), 0.0], dtype=F64))


def test_dtype_mismatch_raises():
    with pytest.raises(TypeError, match="dtype"):
        Camera.default().project(torch.zeros(3, dtype=torch.float32) + 1)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="focal"):
        Camera(-1.0, 1e-5, (1, 1), 0.0, (2, 2))
    with pytest.raises(ValueError, match="pixel_size"):
        Camera(1e-3, (1e-5, 0.0), (1, 1), 0.0, (2, 2))
    with pytest.raises(ValueError, match="center"):
        Camera(1e-3, 1e-5, (1, 1, 1), 0.0, (2, 2))
    with pytest.raises((TypeError, ValueError), match="image_size"):
        Camera(1e-3, 1e-5, (1, 1), 0.0, (640.5, 480))


# ----------------------------------------------------------------------------- classes of bad input
def _camera_entries():
    from torchmimesis.camera import backproject_pixels, project_points

    c = _cam()
    k = (c.focal, c.pixel_size, c.center, c.kappa)
    return {
        "project": (3, lambda x: c.project(x)), "backproject": (2, lambda x: c.backproject(x)),
        "in_view": (3, c.in_view), "pixel_in_image": (2, c.pixel_in_image),
        "undistort_pixels": (2, lambda x: c.undistort_pixels(x)), "distort_pixels": (2, lambda x: c.distort_pixels(x)),
        "project_jacobian": (3, c.project_jacobian), "project_points": (3, lambda x: project_points(x, *k)),
        "backproject_pixels": (2, lambda x: backproject_pixels(x, *k)),
        "cartesian_to_spherical": (3, cartesian_to_spherical), "spherical_to_cartesian": (3, spherical_to_cartesian),
    }


@pytest.mark.parametrize("entry", sorted(_camera_entries()))
@pytest.mark.parametrize("kind", ["complex", "int", "bool", "list", "last_dim"])
def test_every_camera_function_refuses_points_of_the_wrong_kind(entry, kind):
    """Complex (never cast to the real part), integer, bool, non-tensor or misshapen input: a
    TypeError / ValueError naming the argument, from every function of the camera model."""
    n, fn = _camera_entries()[entry]
    x = torch.full((4, n), 0.5, dtype=torch.float64)
    bad = {"complex": x.to(torch.complex128), "int": x.long(), "bool": x > 0, "list": x.tolist(),
           "last_dim": torch.zeros(4, n + 1, dtype=torch.float64)}[kind]
    err = ValueError if kind == "last_dim" else TypeError
    with pytest.raises(err, match=r"^(p|uv|uv_ideal|s): "):
        fn(bad)


def test_distort_pixels_nan_names_uv_ideal():
    c = _cam()
    with pytest.raises(ValueError, match="uv_ideal: 1 NaN or inf"):
        c.distort_pixels(torch.tensor([[float("nan"), 240.0]], dtype=torch.float64))
    assert torch.isnan(c.distort_pixels(torch.tensor([[float("nan"), 240.0]], dtype=torch.float64), check=False)).all()


@pytest.mark.parametrize("name,value,err", [
    ("focal", True, TypeError), ("focal", 1e-3 + 1j, TypeError), ("focal", "1", TypeError), ("focal", None, TypeError),
    ("focal", torch.tensor(1e-3 + 0j), TypeError), ("focal", float("nan"), ValueError), ("focal", -1e-3, ValueError),
    ("pixel_size", (5e-6, True), TypeError), ("pixel_size", (5e-6, 0.0), ValueError), ("center", (1, 2, 3), ValueError),
    ("kappa", float("inf"), ValueError), ("image_size", (640.5, 480), TypeError), ("image_size", (True, 480), TypeError),
    ("image_size", (0, 480), ValueError), ("image_size", 640, TypeError), ("dtype", torch.float16, TypeError),
    ("dtype", torch.int64, TypeError), ("device", "bogus", ValueError),
])
def test_camera_constructor_refuses_bad_parameters(name, value, err):
    kw = dict(focal=0.9e-3, pixel_size=(5e-6, 5e-6), center=(319.5, 239.5), kappa=-1.8e5, image_size=(640, 480))
    kw[name] = value
    with pytest.raises(err, match=name):
        Camera(**kw)


def test_camera_default_refuses_a_bogus_device():
    with pytest.raises(ValueError, match="device: cannot use 'bogus'"):
        Camera.default(device="bogus")


def test_camera_parameters_keep_float64_precision():
    """Python floats go straight to float64 (never through float32)."""
    c = Camera(focal=0.9e-3, pixel_size=(5e-6, 6e-6), center=(320.1, 240.7), kappa=-1.8e5, image_size=(640, 480))
    assert float(c.pixel_size[1]) == 6e-6 and float(c.center[0]) == 320.1 and float(c.focal) == 0.9e-3


@pytest.mark.parametrize("kw,err", [({"dtype": torch.int64}, TypeError), ({"dtype": torch.float16}, TypeError),
                                    ({"dtype": torch.complex128}, TypeError), ({"device": "bogus"}, ValueError)])
def test_camera_to_refuses_a_dtype_or_device_it_cannot_compute_in(kw, err):
    with pytest.raises(err, match=next(iter(kw))):
        _cam().to(**kw)
    assert _cam().to(dtype=torch.float32).dtype == torch.float32
