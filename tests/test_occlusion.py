"""occlusion: segment distances, the capsule occlusion test, visibility and the observation simulator.

References are independent of the code under test: brute-force sampling of segment distances and
of sight lines against capsules, hand-built scenes with known visibility, the pixel bounds written
out by hand, and closed forms for the Bernoulli visibility probabilities.
"""

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scenes import F64, REST, TableHumanoid, idx, paper_view, theta_of, view

from torchmimesis.occlusion import (OCCLUSION_TOL, SIGHT_MARGIN, body_capsules, observe, occluded,
                                    point_segment_distance, segment_segment_distance, visibility,
                                    visibility_log_probs)

# ------------------------------------------------------------------------------ geometry

def _brute_segment_distance(p0, p1, q0, q1, n=801):
    s = torch.linspace(0, 1, n, dtype=F64)[:, None]
    a = p0 + s * (p1 - p0)
    b = q0 + s * (q1 - q0)
    return float(torch.cdist(a, b).min())


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=12, max_size=12), st.sampled_from(["general", "point_p", "point_q",
                                                                              "parallel", "both_points"]))
# a sub-micron segment touching a point segment (found by hypothesis in CI): it must not be
# treated as a point at its first end by an absolute length threshold
@example(c=[0.0, 0.0, 1.192092896e-07] + [0.0] * 9, kind="general")
def test_segment_distance_matches_brute_force(c, kind):
    P = torch.tensor(c, dtype=F64).reshape(4, 3)
    if kind == "point_p":
        P[1] = P[0]
    elif kind == "point_q":
        P[3] = P[2]
    elif kind == "parallel":
        P[3] = P[2] + 0.7 * (P[1] - P[0])
    elif kind == "both_points":
        P[1], P[3] = P[0], P[2]
    d = float(segment_segment_distance(P[0], P[1], P[2], P[3]))
    ref = _brute_segment_distance(P[0], P[1], P[2], P[3])
    # the brute force samples the segments: it is an upper bound within the grid spacing
    step = (float((P[1] - P[0]).norm()) + float((P[3] - P[2]).norm())) / 800
    assert d <= ref + 1e-9
    assert d >= ref - step - 1e-9


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=9, max_size=9), st.sampled_from(["general", "point_q", "on_line"]))
def test_point_segment_distance_matches_brute_force_and_the_segment_form(c, kind):
    P = torch.tensor(c, dtype=F64).reshape(3, 3)
    if kind == "point_q":
        P[2] = P[1]
    elif kind == "on_line":
        P[0] = P[1] + 1.7 * (P[2] - P[1])
    d = float(point_segment_distance(P[0], P[1], P[2]))
    ref = _brute_segment_distance(P[0], P[0], P[1], P[2])
    step = float((P[2] - P[1]).norm()) / 800
    assert d <= ref + 1e-9 and d >= ref - step - 1e-9
    assert d == pytest.approx(float(segment_segment_distance(P[0], P[0], P[1], P[2])), rel=1e-9, abs=1e-12)


def test_point_segment_distance_broadcasts():
    g = torch.Generator().manual_seed(0)
    p, q0, q1 = (torch.randn(s, generator=g, dtype=F64) for s in ((5, 1, 3), (1, 4, 3), (1, 4, 3)))
    d = point_segment_distance(p, q0, q1)
    assert d.shape == (5, 4)
    torch.testing.assert_close(d, segment_segment_distance(p, p, q0, q1), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_batched_sight_and_marker_distances_equal_the_segment_forms(dtype):
    """occluded's batched distances (dot products as matmuls) against segment_segment_distance and
    point_segment_distance elementwise, markers 1-5 m from the camera, capsules among them, with a
    point capsule (the head) and a marker at the camera."""
    from torchmimesis.occlusion import _sight_and_marker_distances

    g = torch.Generator().manual_seed(0)
    T, K, C = 7, 16, 14
    p = torch.randn(T, K, 3, generator=g, dtype=F64) * 0.5 + torch.tensor([0.0, 0.0, 3.0], dtype=F64)
    qa = torch.randn(T, C, 3, generator=g, dtype=F64) * 0.5 + torch.tensor([0.0, 0.0, 3.0], dtype=F64)
    qb = qa + torch.randn(T, C, 3, generator=g, dtype=F64) * 0.3
    qb[:, 3] = qa[:, 3]  # a sphere
    p[:, 5] = 0.0  # at the camera
    end = p * 0.99
    d, dm = _sight_and_marker_distances(end.to(dtype), p.to(dtype), qa.to(dtype), qb.to(dtype))
    ref = segment_segment_distance(torch.zeros_like(end).unsqueeze(2), end.unsqueeze(2), qa.unsqueeze(1), qb.unsqueeze(1))
    ref_m = point_segment_distance(p.unsqueeze(2), qa.unsqueeze(1), qb.unsqueeze(1))
    atol = 1e-9 if dtype == torch.float64 else 2e-4  # metres (float32: the expanded squares at 3 m)
    torch.testing.assert_close(d.double(), ref, rtol=0, atol=atol)
    torch.testing.assert_close(dm.double(), ref_m, rtol=0, atol=atol)


def test_point_segment_distance_bad_input():
    x = torch.zeros(4, 3, dtype=F64)
    for args, name, err in (((torch.zeros(4, 2, dtype=F64), x, x), "p", ValueError),
                            ((x, [0.0, 0, 0], x), "q0", TypeError), ((x, x, torch.zeros((), dtype=F64)), "q1", ValueError)):
        with pytest.raises(err, match=f"{name} must be a"):
            point_segment_distance(*args)


def test_occlusion_matches_brute_force_sight_lines(camera):
    """Random joint angles on the real humanoid: the vectorized test equals sampling each sight line."""
    from torchmimesis.kinematics import Humanoid

    h = Humanoid.default()
    lo, hi = h.joint_limits
    g = torch.Generator().manual_seed(3)
    th = lo + (hi - lo) * torch.rand(40, 20, generator=g, dtype=F64)
    caps = body_capsules(h)
    T = view(yaw_deg=37.0, t=(0.1, 0.2, 2.5))
    pC = h.marker_positions(th) @ T[:3, :3].T + T[:3, 3]
    extra = (caps["extra_D"] @ T[:3, :3].T + T[:3, 3]).expand(40, -1, 3)
    got = occluded(pC, extra, caps)
    # brute force: points along each shortened sight segment, distance to each capsule axis
    pts = torch.cat([pC, extra], 1)
    qa, qb = pts[:, caps["a"]], pts[:, caps["b"]]  # [T, C, 3]
    s = torch.linspace(0, 1, 3001, dtype=F64)
    dist = pC.norm(dim=-1, keepdim=True)
    end = pC * (1 - SIGHT_MARGIN / dist)
    line = s[None, None, :, None] * end[:, :, None, :]  # [T, K, S, 3]
    ab = qb - qa
    # point-segment distances [T, K, S, C]
    w = line[:, :, :, None, :] - qa[:, None, None]
    tt = ((w * ab[:, None, None]).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)[:, None, None]).clamp(0, 1)
    d = (w - tt[..., None] * ab[:, None, None]).norm(dim=-1).min(2).values  # [T, K, C]
    r = caps["radius"]
    w0 = pC[:, :, None, :] - qa[:, None]
    t0 = ((w0 * ab[:, None]).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)[:, None]).clamp(0, 1)
    d_marker = (w0 - t0[..., None] * ab[:, None]).norm(dim=-1)  # [T, K, C]
    blocked = (d < r - OCCLUSION_TOL) & ~caps["attached"] & (d_marker >= r)
    ref = blocked.any(-1)
    # sampling resolution: ignore sight lines that graze a capsule within 2 mm of its surface
    near = (((d - (r - OCCLUSION_TOL)).abs() < 2e-3) | ((d_marker - r).abs() < 1e-9)) & ~caps["attached"]
    clear = ~near.any(-1)
    assert bool(ref.any()) and bool((~ref).any())
    assert torch.equal(got[clear], ref[clear])


# ------------------------------------------------------------------------ hand-built scenes

def test_wrist_behind_the_trunk_is_hidden(camera):
    behind = dict(REST, l_elbow=(-0.2, 0.15, 0.3), l_wrist=(-0.25, 0.0, 0.3))  # left hand behind the back
    h = TableHumanoid([REST, behind])
    uv, vis = observe(h, theta_of(1), view(0.0), camera)
    assert not vis[0, idx("l_wrist")]
    assert torch.isnan(uv[0, idx("l_wrist")]).all()
    assert vis[0, idx("r_wrist")] and vis[0, idx("chest")] and vis[0, idx("waist")]
    # seen from behind the same wrist is in plain view
    uv, vis = observe(h, theta_of(1), view(180.0), camera)
    assert vis[0, idx("l_wrist")]
    # without the occlusion model it is visible from the front too
    uv, vis = observe(h, theta_of(1), view(0.0), camera, occlusion=False)
    assert vis[0].all()


def test_frontal_rest_pose_all_visible_and_side_view_hides_far_side(camera):
    h = TableHumanoid([REST])
    uv, vis = observe(h, theta_of(0), view(0.0), camera)
    assert vis.all()
    # his right side towards the camera (yaw 90: the demonstrator turned to his left)
    uv, vis = observe(h, theta_of(0), view(90.0), camera)
    for far in ("l_shoulder", "l_hip", "l_wrist", "l_knee", "l_ankle"):
        assert not vis[0, idx(far)], far
    for near in ("r_shoulder", "r_elbow", "r_wrist", "r_knee", "r_ankle", "r_toe"):  # (the hanging arm hides r_hip)
        assert vis[0, idx(near)], near


def test_marker_behind_the_camera_and_outside_the_image(camera):
    h = TableHumanoid([REST])
    # the camera 5 cm in front of the waist: the toes (15 cm forward) are behind it
    uv, vis = observe(h, theta_of(0), view(0.0, t=(0.0, 0.0, 0.05)), camera, occlusion=False)
    assert not vis[0, idx("l_toe")] and not vis[0, idx("r_toe")]
    assert torch.isnan(uv[0, idx("l_toe")]).all()
    # far to the side: nothing in the image
    uv, vis = observe(h, theta_of(0), view(0.0, t=(20.0, 0.0, 3.0)), camera)
    assert not vis.any() and torch.isnan(uv).all()
    # partly out of the image: low in the frame, the feet fall below the bottom edge
    uv, vis = observe(h, theta_of(0), view(0.0, t=(0.0, 0.9, 1.0)), camera, occlusion=False)
    inside = camera.in_view(h.marker_positions(theta_of(0))[0] @ view(0.0, t=(0.0, 0.9, 1.0))[:3, :3].T
                            + torch.tensor([0.0, 0.9, 1.0], dtype=F64))
    assert torch.equal(vis[0], inside) and bool((~inside).any()) and bool(inside.any())


def test_observe_noise_is_seeded_and_has_the_requested_spread(camera):
    h = TableHumanoid([REST])
    th = theta_of(0, T=400)
    clean, vis = observe(h, th, view(0.0), camera)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a, _ = observe(h, th, view(0.0), camera, noise_px=1.5, generator=g1)
    b, _ = observe(h, th, view(0.0), camera, noise_px=1.5, generator=g2)
    assert torch.equal(a, b)
    err = (a - clean)[vis]
    assert abs(float(err.std()) - 1.5) < 0.05 and abs(float(err.mean())) < 0.05


def test_observe_bad_inputs(camera):
    h = TableHumanoid([REST])
    with pytest.raises(ValueError, match="joint_angles"):
        observe(h, torch.zeros(5, 19, dtype=F64), view(), camera)
    with pytest.raises(TypeError, match="joint_angles"):
        observe(h, np.zeros((5, 20)), view(), camera)
    bad = view().clone()
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="rigid"):
        observe(h, theta_of(0), bad, camera)
    with pytest.raises(ValueError, match="T_CD"):
        observe(h, theta_of(0), torch.eye(3, dtype=F64), camera)
    bad = view().clone()
    bad[3] = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=F64)
    with pytest.raises(ValueError, match="T_CD.*last row"):
        observe(h, theta_of(0), bad, camera)
    with pytest.raises(TypeError, match="T_CD"):
        observe(h, theta_of(0), view().numpy(), camera)
    with pytest.raises(ValueError, match="noise_px"):
        observe(h, theta_of(0), view(), camera, noise_px=-1.0)


def test_visibility_equals_pixel_bounds_and_occlusion_on_sampled_configurations(camera):
    """visibility() (chunked) against its definition written out here: the pixel inside the
    image (bounds by hand on the projection) and in front of the camera, and not occluded
    (`occluded` has its own brute-force sight-line test)."""
    from torchmimesis.synthetic import synthetic_motions
    from torchmimesis.kinematics import Humanoid

    h = Humanoid.default()
    caps = body_capsules(h)
    th = torch.cat([s[::5] for v in synthetic_motions(seed=3, n_patterns=2).values() for s in v])
    p_D = h.marker_positions(th)
    W, H = camera.image_size
    for i in range(3):
        T = paper_view(i)
        p_C = p_D @ T[:3, :3].T + T[:3, 3]
        uv = camera.project(p_C, check=False)
        inside = (p_C[..., 2] > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] >= -0.5) \
            & (uv[..., 1] < H - 0.5)
        extra = (caps["extra_D"] @ T[:3, :3].T + T[:3, 3]).expand(p_C.shape[0], -1, 3)
        ref = inside & ~occluded(p_C, extra, caps)
        vis = visibility(p_D, T, camera, humanoid=h, chunk=17)
        assert torch.equal(vis, ref)
        assert (~vis).any() and vis.any()
        assert torch.equal(visibility(p_D, T, camera, occlusion=False), inside)
        # observe reports the same mask
        assert torch.equal(observe(h, th, T, camera)[1], ref)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 30), st.integers(1, 6), st.floats(0.01, 3.0), st.integers(0, 10_000))
def test_visibility_log_probs_closed_form(S, K, prior, seed):
    rng = np.random.default_rng(seed)
    v = rng.random((2, 3, S, K)) < rng.random((2, 3, 1, K))
    lp, lq = visibility_log_probs(torch.from_numpy(v), prior=prior)
    p = (v.sum(-2) + prior) / (S + 2 * prior)
    np.testing.assert_allclose(lp.numpy(), np.log(p), rtol=1e-12)
    np.testing.assert_allclose(lq.numpy(), np.log(1 - p), rtol=1e-12, atol=1e-15)


def test_visibility_bad_inputs(camera):
    T = paper_view(0)
    with pytest.raises(ValueError, match="p_D"):
        visibility(torch.zeros(4, 16, 2, dtype=F64), T, camera, occlusion=False)
    with pytest.raises(ValueError, match="T_CD"):
        visibility(torch.zeros(4, 16, 3, dtype=F64), torch.eye(3, dtype=F64), camera, occlusion=False)
    with pytest.raises(ValueError, match="capsules"):
        visibility(torch.zeros(4, 16, 3, dtype=F64), T, camera)
    with pytest.raises(TypeError, match="visible"):
        visibility_log_probs(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="prior"):
        visibility_log_probs(torch.zeros(3, 4, dtype=torch.bool), prior=0.0)



# ----------------------------------------------------------------------------- classes of bad input
def test_observe_with_zero_frames_is_an_empty_observation(camera):
    """T = 0: an empty result (uv [0, K, 2], visible [0, K]), not an internal error."""
    from torchmimesis.kinematics import Humanoid

    h = Humanoid.default()
    uv, vis = observe(h, torch.zeros(0, 20, dtype=F64), paper_view(0), camera, noise_px=1.0,
                      generator=torch.Generator().manual_seed(0))
    assert uv.shape == (0, 16, 2) and vis.shape == (0, 16) and vis.dtype == torch.bool
    assert visibility(torch.zeros(0, 16, 3, dtype=F64), paper_view(0), camera, humanoid=h).shape == (0, 16)


@pytest.mark.parametrize("kind,err,msg", [
    ("complex", TypeError, "joint_angles.*real"), ("int", TypeError, "joint_angles must be a float32 or float64"),
    ("bool", TypeError, "joint_angles must be a float32 or float64"), ("nan", ValueError, "joint_angles must be finite"),
    ("inf", ValueError, "joint_angles must be finite"), ("shape", ValueError, r"joint_angles must have shape \[T, 20\]"),
    ("list", TypeError, "joint_angles must be a torch.Tensor"),
])
def test_observe_refuses_joint_angles_of_the_wrong_kind(camera, kind, err, msg):
    from torchmimesis.kinematics import Humanoid

    th = torch.zeros(3, 20, dtype=F64)
    th = {"complex": lambda: th.to(torch.complex128), "int": th.long, "bool": lambda: th > 0,
          "nan": lambda: torch.full_like(th, float("nan")), "inf": lambda: torch.full_like(th, float("inf")),
          "shape": lambda: th[:, :19], "list": th.tolist}[kind]()
    with pytest.raises(err, match=msg):
        observe(Humanoid.default(), th, paper_view(0), camera)


@pytest.mark.parametrize("name,value,err", [
    ("noise_px", -1.0, ValueError), ("noise_px", float("nan"), ValueError), ("noise_px", float("inf"), ValueError),
    ("noise_px", True, TypeError), ("noise_px", "1", TypeError), ("noise_px", 1j, TypeError),
    ("occlusion", "no", TypeError), ("occlusion", 1, TypeError), ("generator", 0, TypeError),
])
def test_observe_refuses_bad_options(camera, name, value, err):
    from torchmimesis.kinematics import Humanoid

    with pytest.raises(err, match=name):
        observe(Humanoid.default(), torch.zeros(3, 20, dtype=F64), paper_view(0), camera, **{name: value})


@pytest.mark.parametrize("fn", ["observe", "visibility"])
@pytest.mark.parametrize("kind", ["last_row", "complex", "int", "nan", "not_orthonormal", "shape"])
def test_T_CD_is_checked_as_a_rigid_transform(camera, fn, kind):
    from torchmimesis.kinematics import Humanoid

    h = Humanoid.default()
    T = paper_view(0).clone()
    if kind == "last_row":
        T[3] = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=F64)
    elif kind == "complex":
        T = T.to(torch.complex128)
    elif kind == "int":
        T = T.long()
    elif kind == "nan":
        T[0, 0] = float("nan")
    elif kind == "not_orthonormal":
        T[:3, :3] *= 1.1
    else:
        T = T[None]
    err = TypeError if kind in ("complex", "int") else ValueError
    with pytest.raises(err, match="T_CD"):
        if fn == "observe":
            observe(h, torch.zeros(2, 20, dtype=F64), T, camera)
        else:
            visibility(torch.zeros(2, 16, 3, dtype=F64), T, camera, humanoid=h)


def test_wrong_objects_for_humanoid_camera_and_capsules(camera):
    from torchmimesis.kinematics import Humanoid

    h = Humanoid.default()
    th = torch.zeros(2, 20, dtype=F64)
    with pytest.raises(TypeError, match="humanoid must be a Humanoid"):
        observe("h", th, paper_view(0), camera)
    with pytest.raises(TypeError, match="camera must be a torchmimesis Camera"):
        observe(h, th, paper_view(0), "cam")
    with pytest.raises(TypeError, match="camera must be a torchmimesis Camera"):
        visibility(torch.zeros(2, 16, 3, dtype=F64), paper_view(0), None, humanoid=h)
    with pytest.raises(TypeError, match="capsules must be the dict"):
        visibility(torch.zeros(2, 16, 3, dtype=F64), paper_view(0), camera, capsules={"a": 1})
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        visibility(torch.zeros(2, 16, 3, dtype=F64), paper_view(0), camera, humanoid=h, chunk=0)
    with pytest.raises(TypeError, match="p_D must be real"):
        visibility(torch.zeros(2, 16, 3, dtype=torch.complex128), paper_view(0), camera, humanoid=h)
    caps = body_capsules(h)
    p = torch.zeros(2, 16, 3, dtype=F64)
    with pytest.raises(ValueError, match="extra_C"):
        occluded(p, torch.zeros(3, 1, 3, dtype=F64), caps)
    with pytest.raises(TypeError, match="p_C must be a float32 or float64"):
        occluded(p.long(), torch.zeros(2, 1, 3, dtype=F64), caps)
    with pytest.raises(ValueError, match="margin"):
        occluded(p, torch.zeros(2, 1, 3, dtype=F64), caps, margin=-1.0)


@pytest.mark.parametrize("fn", ["segment_segment_distance", "point_segment_distance"])
@pytest.mark.parametrize("kind,err", [("complex", TypeError), ("int", TypeError), ("shape", ValueError)])
def test_distance_helpers_refuse_points_of_the_wrong_kind(fn, kind, err):
    from torchmimesis import occlusion as occ

    x = torch.zeros(4, 3, dtype=F64)
    bad = {"complex": x.to(torch.complex128), "int": x.long(), "shape": x[:, :2]}[kind]
    args = (bad, x, x, x) if fn == "segment_segment_distance" else (bad, x, x)
    with pytest.raises(err, match=f"{fn}: p"):
        getattr(occ, fn)(*args)
