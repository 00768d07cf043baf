"""mimesis: observation simulator (occlusion), the Mimesis pipeline end to end, bad inputs.

References are independent of the code under test: brute-force sampling of segment distances and
of sight lines against capsules, explicit sub-block Gaussian algebra in NumPy for the masked
densities and the conditioned generation, hand-built scenes with known visibility.
"""
import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from torchmimesis.mimesis import (HEAD_RADIUS, OCCLUSION_TOL, SIGHT_MARGIN, Imitation, Mimesis, ViewScorer,
                                  body_capsules, observe, occluded, position_error_mm,
                                  point_segment_distance, segment_segment_distance, visibility, visibility_log_probs, yaw_error_deg)

F64 = torch.float64
NAMES = ["waist", "chest", "l_shoulder", "r_shoulder", "l_hip", "r_hip", "l_elbow", "r_elbow",
         "l_wrist", "r_wrist", "l_knee", "r_knee", "l_ankle", "r_ankle", "l_toe", "r_toe"]
BONES = [("waist", "chest"), ("waist", "l_hip"), ("waist", "r_hip"), ("chest", "l_shoulder"),
         ("chest", "r_shoulder"), ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"),
         ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"), ("l_hip", "l_knee"), ("l_knee", "l_ankle"),
         ("l_ankle", "l_toe"), ("r_hip", "r_knee"), ("r_knee", "r_ankle"), ("r_ankle", "r_toe")]
# arms hanging at the sides; the contract's trunk layout
REST = {
    "waist": (0, 0, 0), "chest": (0, 0, 0.35), "l_shoulder": (0, 0.19, 0.48), "r_shoulder": (0, -0.19, 0.48),
    "l_hip": (0, 0.09, 0), "r_hip": (0, -0.09, 0), "l_elbow": (0, 0.21, 0.18), "r_elbow": (0, -0.21, 0.18),
    "l_wrist": (0, 0.22, -0.07), "r_wrist": (0, -0.22, -0.07), "l_knee": (0, 0.09, -0.41),
    "r_knee": (0, -0.09, -0.41), "l_ankle": (0, 0.09, -0.82), "r_ankle": (0, -0.09, -0.82),
    "l_toe": (0.15, 0.09, -0.87), "r_toe": (0.15, -0.09, -0.87),
}


class TableHumanoid:
    """A stand-in humanoid whose 'joint angles' select one of a few hand-built marker layouts:
    theta[..., 0] = index of the layout (the other 19 entries are ignored)."""

    n_joints = 20
    n_markers = 16
    dtype = F64
    device = torch.device("cpu")
    marker_names = NAMES
    static_marker_names = NAMES[:6]
    static_marker_indices = torch.arange(6)
    bones = BONES

    def __init__(self, layouts):
        self.layouts = torch.stack([torch.tensor([lay[n] for n in NAMES], dtype=F64) for lay in layouts])

    def marker_positions(self, theta):
        return self.layouts[theta[..., 0].round().long()]

    def static_marker_positions(self):
        return self.layouts[0, :6]

    def head_position(self):
        return torch.tensor([0.0, 0.0, 0.70], dtype=F64)


R0 = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]], dtype=F64)  # facing the camera


def view(yaw_deg=0.0, t=(0.0, 0.2, 3.0)):
    """T_CD of an upright demonstrator turned by yaw (deg) about his vertical axis, waist at t in {C}."""
    a = math.radians(yaw_deg)
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=F64)
    T = torch.eye(4, dtype=F64)
    T[:3, :3] = R0 @ Rz
    T[:3, 3] = torch.tensor(t, dtype=F64)
    return T


@pytest.fixture(scope="module")
def camera():
    from torchmimesis.camera import Camera

    return Camera.default()


def theta_of(layout_index, T=1):
    th = torch.zeros(T, 20, dtype=F64)
    th[:, 0] = layout_index
    return th


def idx(name):
    return NAMES.index(name)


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
    from torchmimesis.mimesis import _sight_and_marker_distances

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
    for args, name in (((torch.zeros(4, 2), x, x), "p"), ((x, [0.0, 0, 0], x), "q0"), ((x, x, torch.zeros(())), "q1")):
        with pytest.raises(ValueError, match=f"{name} must be a"):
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
    with pytest.raises(ValueError, match="noise_px"):
        observe(h, theta_of(0), view(), camera, noise_px=-1.0)


# ------------------------------------------------------------------------- scoring pieces

def _np_marginal_logpdf(x, mu, S, m):
    o = np.flatnonzero(m)
    if o.size == 0:
        return 0.0
    r = x[o] - mu[o]
    Soo = S[np.ix_(o, o)]
    _, logdet = np.linalg.slogdet(Soo)
    return -0.5 * (r @ np.linalg.solve(Soo, r) + logdet + o.size * math.log(2 * math.pi))


def test_view_scorer_equals_explicit_marginals():
    g = torch.Generator().manual_seed(0)
    K, N, M, D = 2, 3, 2, 8
    A = torch.randn(K, N, M, D, D, generator=g, dtype=F64)
    S = A @ A.transpose(-1, -2) + 0.2 * torch.eye(D, dtype=F64)
    mu = torch.randn(K, N, M, D, generator=g, dtype=F64)
    x = torch.randn(2, 5, D, generator=g, dtype=F64)
    mask = torch.rand(2, 5, D, generator=g) > 0.4
    mask[0, 0] = False
    mask[0, 1] = True
    got = ViewScorer(mu, S).component_log_prob(x, mask)
    Sn, mun, xn, mn = S.numpy(), mu.numpy(), x.numpy(), mask.numpy()
    for b in range(2):
        for t in range(5):
            for k in range(K):
                for n in range(N):
                    for c in range(M):
                        ref = _np_marginal_logpdf(xn[b, t], mun[k, n, c], Sn[k, n, c], mn[b, t])
                        assert abs(float(got[b, t, k, n, c]) - ref) < 1e-8


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.05, 2.0), st.sampled_from(["marginal", "paper"]))
def test_view_scorer_wrapped_longitudes_equal_explicit_marginals(seed, spread, missing):
    """Longitude dims (every other one) near the atan2 cut: observations on both sides of it, means
    outside [-pi, pi); the reference wraps each residual explicitly (NumPy)."""
    g = torch.Generator().manual_seed(seed)
    K, N, M, D = 2, 2, 2, 6
    circ = torch.zeros(D, dtype=torch.bool)
    circ[0::2] = True
    A = torch.randn(K, N, M, D, D, generator=g, dtype=F64) * 0.3
    S = A @ A.transpose(-1, -2) + 0.05 * torch.eye(D, dtype=F64)
    mu = torch.randn(K, N, M, D, generator=g, dtype=F64)
    mu[..., 0::2] = math.pi + spread * torch.randn(K, N, M, 3, generator=g, dtype=F64)  # around the cut
    mu[0, 0, 0, 0] += 2 * math.pi  # a mean two pi away from its branch
    x = torch.randn(2, 7, D, generator=g, dtype=F64)
    x[..., 0::2] = torch.remainder(math.pi + spread * torch.randn(2, 7, 3, generator=g, dtype=F64) + math.pi,
                                   2 * math.pi) - math.pi  # observed in [-pi, pi)
    x[1, :, 0::2] = 0.1 * torch.randn(7, 3, generator=g, dtype=F64)  # a sequence far from the cut
    mask = torch.rand(2, 7, D, generator=g) > 0.3
    mask[0, 0] = False
    got = ViewScorer(mu, S, circular=circ).component_log_prob(x, mask, missing=missing)
    Sn, mun, xn, mn = S.numpy(), mu.numpy(), x.numpy(), mask.numpy()
    cn = circ.numpy()
    for b in range(2):
        for t in range(7):
            for k in range(K):
                for n in range(N):
                    for c in range(M):
                        r = xn[b, t] - mun[k, n, c]
                        r = np.where(cn, np.remainder(r + np.pi, 2 * np.pi) - np.pi, r)
                        o = np.flatnonzero(mn[b, t])
                        if o.size == 0:
                            ref = 0.0
                        elif missing == "marginal":
                            ref = _np_marginal_logpdf(r, np.zeros(D), Sn[k, n, c], mn[b, t])
                        else:  # the paper's rule: hidden residuals set to 0 in the full density
                            rz = np.where(mn[b, t], r, 0.0)
                            _, logdet = np.linalg.slogdet(Sn[k, n, c])
                            ref = -0.5 * (rz @ np.linalg.solve(Sn[k, n, c], rz) + logdet + D * math.log(2 * math.pi))
                        assert abs(float(got[b, t, k, n, c]) - ref) < 1e-7 * max(1.0, abs(ref))


def test_view_scorer_float32_on_pixel_scale_data_stays_close_to_float64():
    """Pixel coordinates ~300 with 0.5-2 px spreads: float32 must not cancel (residual path)."""
    g = torch.Generator().manual_seed(1)
    K, N, M, D = 2, 3, 2, 32
    A = torch.randn(K, N, M, D, D, generator=g, dtype=F64)
    S = 0.05 * A @ A.transpose(-1, -2) + 0.25 * torch.eye(D, dtype=F64)
    mu = 320.0 + 100.0 * torch.randn(K, N, M, D, generator=g, dtype=F64)
    x = mu[0, 1, 0] + torch.randn(2, 9, D, generator=g, dtype=F64)
    mask = torch.rand(2, 9, D, generator=g) > 0.3
    ref = ViewScorer(mu, S).component_log_prob(x, mask)
    got = ViewScorer(mu.float(), S.float()).component_log_prob(x.float(), mask)
    near = ref > -1e4  # the components the frames are drawn from (far ones only need to stay far)
    assert near.any()
    assert float((got.double() - ref)[near].abs().max()) < 0.05


# ------------------------------------------------------------------------- end to end

MOTIONS = ["raise_arms", "squat", "punch"]


@pytest.fixture(scope="module")
def small_setup():
    from torchmimesis.camera import Camera
    from torchmimesis.data import synthetic_motions
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.simulate import split_dataset, train_symbols

    ds = synthetic_motions(seed=1, n_patterns=6, motions=MOTIONS)
    train, test = split_dataset(ds, 2.0 / 3.0, seed=0)
    syms = train_symbols(train, n_states=6, n_mix=2, n_iter=10, seed=0, progress=False)
    h = Humanoid.default()
    cam = Camera.default()
    mim = Mimesis(syms, h, cam, noise_px=1.0)
    return {"symbols": syms, "humanoid": h, "camera": cam, "mim": mim, "test": test, "train": train}


def _observed(setup, T_CD, noise_px=0.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for label, seqs in setup["test"].items():
        for th in seqs:
            uv, vis = observe(setup["humanoid"], th, T_CD, setup["camera"], noise_px=noise_px, generator=g)
            out.append((label, th, uv, vis))
    return out


def _paper_view(i):
    from torchmimesis.simulate import paper_views

    return paper_views()[i]


def test_end_to_end_recognizes_and_imitates(small_setup):
    T = _paper_view(0)
    obs = _observed(small_setup, T)
    mim = small_setup["mim"]
    for strategy in ("I", "II", "ray"):
        res = mim.imitate_batch([o[2] for o in obs], [o[3] for o in obs], strategy=strategy)
        assert [r.label for r in res] == [o[0] for o in obs], strategy
        for (label, th, uv, vis), r in zip(obs, res):
            assert isinstance(r, Imitation)
            assert r.joint_angles.shape == th.shape and r.joint_angles_paper.shape == th.shape
            assert r.states.shape == (th.shape[0],) and r.scores.shape == (len(MOTIONS),)
            assert float(position_error_mm(r.T_CD, T)) < 1.0
            assert float(yaw_error_deg(r.T_CD, T)) < 0.1
            err_c = float(torch.rad2deg((r.joint_angles - th).abs()).mean())
            err_p = float(torch.rad2deg((r.joint_angles_paper - th).abs()).mean())
            assert err_c < 10.0, (strategy, label, err_c)
            assert err_c < err_p + 0.5, (strategy, label, err_c, err_p)


def test_noisy_random_view_still_recognized(small_setup):
    from torchmimesis.simulate import random_views

    T = random_views(1, small_setup["humanoid"], small_setup["camera"], seed=4)[0]
    obs = _observed(small_setup, T, noise_px=1.0, seed=2)
    res = small_setup["mim"].imitate_batch([o[2] for o in obs], [o[3] for o in obs], strategy="I")
    correct = sum(r.label == o[0] for r, o in zip(res, obs))
    assert correct >= len(obs) - 1
    # the six static markers are coplanar: seen nearly face-on, 1 px noise leaves a few degrees of yaw
    assert float(np.median([float(yaw_error_deg(r.T_CD, T)) for r in res])) < 5.0


def test_conditioned_generation_equals_explicit_sub_block_algebra(small_setup):
    """Recompute one sequence's conditioned joint angles with NumPy sub-blocks on its Viterbi path."""
    mim = small_setup["mim"]
    T = _paper_view(0)
    label, th, uv, vis = _observed(small_setup, T)[0]
    r = mim.imitate(uv, vis, strategy="I")
    syms, _, _ = mim.symbols_for_view(r.T_CD, "I")
    S = (syms.covars + syms.noise_covar).numpy()
    mu, cc, jm = syms.means.numpy(), syms.cross_covars.numpy(), syms.joint_means.numpy()
    logw = np.log(syms.weights.numpy())
    x = uv.reshape(uv.shape[0], -1).numpy()
    m = vis.repeat_interleave(2, -1).numpy()
    k = r.index
    for t in range(0, uv.shape[0], 7):
        s = int(r.states[t])
        o = np.flatnonzero(m[t])
        lp, means = [], []
        for c in range(mu.shape[2]):
            Soo = S[k, s, c][np.ix_(o, o)]
            res = x[t, o] - mu[k, s, c, o]
            lp.append(logw[k, s, c] + _np_marginal_logpdf(x[t], mu[k, s, c], S[k, s, c], m[t]))
            means.append(jm[k, s, c] + cc[k, s, c][:, o] @ np.linalg.solve(Soo, res))
        lp = np.array(lp)
        w = np.exp(lp - lp.max())
        w /= w.sum()
        ref = (w[:, None] * np.array(means)).sum(0)
        np.testing.assert_allclose(r.joint_angles[t].numpy(), ref, atol=1e-7)
        paper = (syms.weights[k, s].numpy()[:, None] * jm[k, s]).sum(0)
        np.testing.assert_allclose(r.joint_angles_paper[t].numpy(), paper, atol=1e-12)


def test_scores_equal_protosymbols_recognize(small_setup):
    # without the visibility evidence the scores are the masked forward algorithm of ProtoSymbols
    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0,
                  visibility_evidence=False)
    label, th, uv, vis = _observed(small_setup, _paper_view(0))[1]
    r = mim.imitate(uv, vis, strategy="I")
    syms, _, _ = mim.symbols_for_view(r.T_CD, "I")
    x = torch.where(vis[..., None], uv, torch.zeros_like(uv)).reshape(1, uv.shape[0], -1)
    idx_, scores = syms.recognize(x, vis.repeat_interleave(2, -1)[None])
    torch.testing.assert_close(r.scores, scores[0], rtol=1e-9, atol=1e-6)
    assert int(idx_[0]) == r.index


def test_view_cache_and_padded_batch(small_setup):
    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0)
    obs = _observed(small_setup, _paper_view(0))[:3]
    r1 = mim.imitate_batch([o[2] for o in obs], [o[3] for o in obs])
    assert mim.cache_misses == 1
    mim.imitate(obs[0][2], obs[0][3])
    assert mim.cache_hits >= 1 and mim.cache_misses == 1
    Tm = max(o[2].shape[0] for o in obs)
    uv = torch.full((3, Tm, 16, 2), float("nan"), dtype=F64)
    vis = torch.zeros(3, Tm, 16, dtype=torch.bool)
    lengths = torch.tensor([o[2].shape[0] for o in obs])
    for i, o in enumerate(obs):
        uv[i, : o[2].shape[0]] = o[2]
        vis[i, : o[2].shape[0]] = o[3]
    r2 = mim.imitate_batch(uv, vis, lengths=lengths)
    for a, b in zip(r1, r2):
        assert a.label == b.label
        torch.testing.assert_close(a.joint_angles, b.joint_angles)
        torch.testing.assert_close(a.states, b.states)


def test_some_frames_without_static_markers_still_work(small_setup):
    mim = small_setup["mim"]
    label, th, uv, vis = _observed(small_setup, _paper_view(0))[0]
    vis = vis.clone()
    vis[:10, :6] = False  # the first 10 frames lose every static marker
    uv = torch.where(vis[..., None], uv, torch.full_like(uv, float("nan")))
    r = mim.imitate(uv, vis)
    assert r.label == label
    assert r.diagnostics["pose_frames_skipped"] == 10
    assert float(position_error_mm(r.T_CD, _paper_view(0))) < 1.0


# ----------------------------------------------------------------------------- bad input

def test_bad_inputs(small_setup):
    mim = small_setup["mim"]
    label, th, uv, vis = _observed(small_setup, _paper_view(0))[0]
    with pytest.raises(ValueError, match=r"uv must have shape \[T, 16, 2\]"):
        mim.imitate(uv[:, :15], vis[:, :15])
    with pytest.raises(ValueError, match="visible must have shape"):
        mim.imitate(uv, vis[:, :15])
    with pytest.raises(TypeError, match="visible must be a bool"):
        mim.imitate(uv, vis.float())
    with pytest.raises(ValueError, match="every marker is hidden"):
        mim.imitate(uv, torch.zeros_like(vis))
    # too few static markers in every frame: the message names the frames
    v2 = vis.clone()
    v2[:, 1:6] = False
    with pytest.raises(ValueError, match=r"no frame has the 3 visible, non-collinear static markers.*0:1, 1:1"):
        mim.imitate(uv, v2)
    # a camera that does not match the observation's range (pixels of a 4x larger image)
    with pytest.raises(ValueError, match="camera does not match"):
        mim.imitate(uv * 4.0, vis)
    bad = uv.clone()
    bad[0, 0, 0] = float("nan")
    v3 = vis.clone()
    v3[0, 0] = True
    with pytest.raises(ValueError, match="NaN"):
        mim.imitate(bad, v3)
    with pytest.raises(ValueError, match="strategy"):
        mim.imitate(uv, vis, strategy="III")


def test_symbols_from_a_different_humanoid(small_setup):
    syms = small_setup["symbols"]
    cart = small_setup["mim"].cartesian
    h, cam = small_setup["humanoid"], small_setup["camera"]
    # cartesian symbols converted for other marker names
    other = cart.with_emissions(cart.means, cart.covars, space="cartesian", noise_covar=cart.noise_covar,
                                joint_means=cart.joint_means, joint_covars=cart.joint_covars,
                                cross_covars=cart.cross_covars,
                                meta=dict(cart.meta or {}, marker_names=[f"m{i}" for i in range(16)]))
    with pytest.raises(ValueError, match="different humanoid"):
        Mimesis(other, h, cam)
    # joint-space symbols of another dimension
    J = 12
    small = syms.with_emissions(syms.means[..., :J], syms.covars[..., :J, :J], space="joint")
    with pytest.raises(ValueError, match="different humanoid"):
        Mimesis(small, h, cam)


def test_mirror_pose_is_an_involution_with_near_equal_reprojection(camera):
    from torchmimesis.pose import mirror_pose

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
    from torchmimesis.pose import refine_pose_with_motion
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


def test_generation_options_and_pose_refinement(small_setup):
    T = _paper_view(0)
    obs = _observed(small_setup, T, noise_px=1.0, seed=9)[:3]
    base = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0)
    ref = base.imitate_batch([o[2] for o in obs], [o[3] for o in obs])
    for kw in ({"generation": "posterior"}, {"smoothing": 1.5}, {"refine_joints": True}, {"pose_refinement": 1},
               {"recognition_noise_px": 4.0}, {"scorer": "emissions"}):
        mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0, **kw)
        res = mim.imitate_batch([o[2] for o in obs], [o[3] for o in obs])
        for (label, th, uv, vis), r, r0 in zip(obs, res, ref):
            assert r.label == label, kw
            err = float(torch.rad2deg((r.joint_angles - th).abs()).mean())
            err0 = float(torch.rad2deg((r0.joint_angles - th).abs()).mean())
            assert err < err0 + 1.0, (kw, err, err0)
            if kw == {"scorer": "emissions"}:  # the two scorers agree
                torch.testing.assert_close(r.scores, r0.scores, rtol=1e-8, atol=1e-6)
    with pytest.raises(ValueError, match="generation"):
        Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], generation="mode")


def test_refine_joints_map_equals_scipy_least_squares_on_its_objective(camera):
    """refine_joints_map minimizes |proj(T fk(theta)) - uv|^2 / sigma^2 over the visible markers
    plus the prior's Mahalanobis term, per frame: against scipy's least_squares on that objective
    (hidden markers, one with a NaN pixel, carry no residual)."""
    from scipy.optimize import least_squares

    from torchmimesis.kinematics import Humanoid
    from torchmimesis.mimesis import refine_joints_map
    from torchmimesis.rigid import pose_to_matrix

    h = Humanoid.default()
    T = pose_to_matrix(torch.tensor([0.1, 0.2, 2.5, -60.0, 8.0, 3.0], dtype=F64))
    g = torch.Generator().manual_seed(4)
    Tn, J = 3, h.n_joints
    mu = 0.15 * torch.randn(Tn, J, generator=g, dtype=F64)
    A = torch.randn(Tn, J, J, generator=g, dtype=F64) * 0.05
    C = A @ A.transpose(-1, -2) + 0.01 * torch.eye(J, dtype=F64)
    th_true = mu + 0.05 * torch.randn(Tn, J, generator=g, dtype=F64)
    uv = camera.project(h.marker_positions(th_true) @ T[:3, :3].T + T[:3, 3]) \
        + torch.randn(Tn, h.n_markers, 2, generator=g, dtype=F64)
    vis = torch.rand(Tn, h.n_markers, generator=g) > 0.25
    uv[0, 3] = float("nan")  # a hidden marker whose pixel is unknown
    vis[0, 3] = False
    got = refine_joints_map(mu.clone(), uv, vis, T, h, camera, mu, C, noise_px=1.0, iterations=30)
    lo, hi = (v.numpy() for v in h.joint_limits)
    for t in range(Tn):
        Lp = np.linalg.cholesky(np.linalg.inv(C[t].numpy()))  # P = Lp Lp^T
        o = vis[t].numpy()

        def resid(q):
            pc = h.marker_positions(torch.from_numpy(q)[None])[0] @ T[:3, :3].T + T[:3, 3]
            r_img = (camera.project(pc).numpy() - uv[t].numpy())[o].ravel()
            return np.concatenate([r_img, Lp.T @ (q - mu[t].numpy())])

        ref = least_squares(resid, mu[t].numpy(), bounds=(lo, hi), xtol=1e-14, ftol=1e-14, gtol=1e-14)
        np.testing.assert_allclose(got[t].numpy(), ref.x, atol=1e-6)


def test_planar_pose_recovers_noise_free_views_and_matches_estimate_pose(camera):
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.pose import mirror_pose, planar_pose
    from torchmimesis.pose import estimate_pose
    from torchmimesis.simulate import random_views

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


@pytest.mark.parametrize("stride", [0, 4])
def test_mirrored_pose_hypothesis_equals_imitating_both_poses_explicitly(small_setup, stride):
    """pose_hypotheses scores the mirrored pose without decoding it: the result must equal imitating
    under each candidate pose explicitly (known poses, no hypotheses) and keeping the likelier;
    with the screen (stride > 0) a mirror whose bag-of-frames score is below the kept pose's is
    not a candidate."""
    from torchmimesis.pose import mirror_pose, refine_pose_with_motion
    from torchmimesis.simulate import random_views

    s0 = small_setup["mim"]
    h, cam = small_setup["humanoid"], small_setup["camera"]
    mim = Mimesis(small_setup["symbols"], h, cam, noise_px=1.0, mirror_screen_stride=stride)
    T = random_views(1, h, cam, seed=4)[0]
    obs = _observed(small_setup, T, noise_px=1.0, seed=3)
    uvs, viss = [o[2] for o in obs], [o[3] for o in obs]
    poses, _ = mim.estimate_poses(uvs, viss)
    res = mim.imitate_batch(uvs, viss, strategy="I")
    assert mim.pose_hypotheses and s0.mirror_screen_stride == 4  # the default screens
    n_tried = n_out = 0
    for (uv, vis), T0, r in zip(zip(uvs, viss), poses, res):
        _, rms0 = refine_pose_with_motion(T0, uv, vis, None, h, cam, noise_px=mim.noise_px, iterations=0,
                                          return_rms=True)
        T1, rms1 = refine_pose_with_motion(mirror_pose(T0), uv, vis, None, h, cam, noise_px=mim.noise_px,
                                           iterations=6, return_rms=True)
        cands = [T0]
        plausible = rms1 < 1.5 * rms0 + 2.0 * max(mim.noise_px, 0.1) and float(yaw_error_deg(T1, T0)) > 2.0
        if plausible:
            n_tried += 1
            out = stride > 0 and _np_bag_score(mim, uv, vis, T1, "I", stride) < _np_bag_score(mim, uv, vis, T0, "I", stride)
            n_out += out
            assert bool(r.diagnostics.get("pose_mirror_screened_out", False)) == out
            if not out:
                cands.append(T1)
        assert bool(r.diagnostics.get("pose_mirror_tried", False)) == plausible
        ref = [mim.imitate_batch([uv], [vis], strategy="I", T_CD=[Tc])[0] for Tc in cands]
        best = max(range(len(ref)), key=lambda j: ref[j].diagnostics["log_likelihood"])
        e = ref[best]
        assert bool(r.diagnostics.get("pose_mirror_chosen", False)) == (best == 1)
        assert r.label == e.label
        torch.testing.assert_close(r.T_CD, e.T_CD, rtol=0, atol=1e-12)
        torch.testing.assert_close(r.scores, e.scores, rtol=1e-9, atol=1e-6)
        assert torch.equal(r.states, e.states)
        torch.testing.assert_close(r.joint_angles, e.joint_angles, rtol=0, atol=1e-9)
        torch.testing.assert_close(r.joint_angles_paper, e.joint_angles_paper, rtol=0, atol=1e-12)
    assert n_tried > 0  # the check exercised the mirrored path
    if stride:
        assert n_out > 0  # ... and the screen
    assert mim.seconds_converting > 0 and mim.cache_misses > 0


def _np_bag_score(mim, uv, vis, T_CD, strategy, stride):
    """Reference bag-of-frames score: every stride-th frame's best log emission over all symbols and
    states, by the independent ``emissions.gmm_component_log_prob`` plus the Bernoulli visibility
    term written out from ``visibility_model`` (NumPy sums)."""
    from torchmimesis.emissions import gmm_component_log_prob

    space = "ray" if strategy == "II" else strategy
    syms, _, _ = mim.symbols_for_view(T_CD, space)
    x, m = mim.observation_features(uv[::stride], vis[::stride], space)
    S = syms.covars + syms.noise_covar if getattr(syms, "noise_covar", None) is not None else syms.covars
    comp = gmm_component_log_prob(x[None], syms.means, S, m[None])[0]  # [T, K, N, M]
    lp, lq = mim.visibility_model(T_CD)  # [K, N, M, n]
    v = vis[::stride].numpy().astype(bool)  # [T, n]
    lpn, lqn = lp.numpy(), lq.numpy()
    vterm = np.stack([np.where(vt, lpn, lqn).sum(-1) for vt in v])  # [T, K, N, M]
    log_b = torch.logsumexp(comp + torch.from_numpy(vterm) + torch.log(syms.weights), dim=-1)  # [T, K, N]
    return float(log_b.flatten(1).max(-1).values.sum())


def test_mirror_screen_scores_match_reference_and_bound_the_forward_loglik(small_setup):
    """mirror_screen_scores against an independent reference (another scorer, the visibility term
    written out), for I and ray (and II, screened in ray space); the score is an upper bound on
    every symbol's forward log-likelihood of the subsampled sequence."""
    from torchmimesis.pose import mirror_pose
    from torchmimesis.simulate import random_views

    mim = small_setup["mim"]
    h, cam = small_setup["humanoid"], small_setup["camera"]
    T = random_views(1, h, cam, seed=5)[0]
    label, th, uv, vis = _observed(small_setup, T, noise_px=1.0, seed=2)[0]
    T0 = mim.estimate_poses([uv], [vis])[0][0]
    T1 = mirror_pose(T0)
    for strategy, stride in (("I", 4), ("ray", 3), ("II", 1)):
        a0, a1 = mim.mirror_screen_scores(uv, vis, T0, T1, strategy=strategy, stride=stride)
        assert a0 == pytest.approx(_np_bag_score(mim, uv, vis, T0, strategy, stride), rel=1e-9, abs=1e-6)
        assert a1 == pytest.approx(_np_bag_score(mim, uv, vis, T1, strategy, stride), rel=1e-9, abs=1e-6)
        space = "ray" if strategy == "II" else strategy
        syms, _, _ = mim.symbols_for_view(T0, space)
        x, m = mim.observation_features(uv[::stride], vis[::stride], space)
        L = torch.tensor([x.shape[0]])
        ll = mim._score(syms, x[None], m[None], L)["loglik"]
        assert float(ll.max()) <= a0 + 1e-9


def test_mirror_screen_bad_input(small_setup):
    mim = small_setup["mim"]
    h, cam = small_setup["humanoid"], small_setup["camera"]
    for bad in (-1, 1.5, True, "4"):
        with pytest.raises(ValueError, match="mirror_screen_stride"):
            Mimesis(small_setup["symbols"], h, cam, mirror_screen_stride=bad)
    label, th, uv, vis = _observed(small_setup, _paper_view(0))[0]
    T0 = _paper_view(0)
    for bad in (0, -2, 2.0):
        with pytest.raises(ValueError, match="stride"):
            mim.mirror_screen_scores(uv, vis, T0, T0, stride=bad)
    with pytest.raises(ValueError, match="strategy"):
        mim.mirror_screen_scores(uv, vis, T0, T0, strategy="III")
    with pytest.raises(ValueError, match="uv"):
        mim.mirror_screen_scores(uv[..., :1], vis, T0, T0)


# ------------------------------------------------------------------ visibility evidence

def _np_forward_loglik(log_b, log_pi, log_A):
    """log p(x_1..T) by the log-space forward recursion, in NumPy: log_b [T, N]."""
    from scipy.special import logsumexp

    la = log_pi + log_b[0]
    for t in range(1, log_b.shape[0]):
        la = logsumexp(la[:, None] + log_A, axis=0) + log_b[t]
    return float(logsumexp(la))


def test_visibility_equals_pixel_bounds_and_occlusion_on_sampled_configurations(camera):
    """visibility() (chunked) against its definition written out here: the pixel inside the
    image (bounds by hand on the projection) and in front of the camera, and not occluded
    (`occluded` has its own brute-force sight-line test)."""
    from torchmimesis.data import synthetic_motions
    from torchmimesis.kinematics import Humanoid

    h = Humanoid.default()
    caps = body_capsules(h)
    th = torch.cat([s[::5] for v in synthetic_motions(seed=3, n_patterns=2).values() for s in v])
    p_D = h.marker_positions(th)
    W, H = camera.image_size
    for i in range(3):
        T = _paper_view(i)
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
    T = _paper_view(0)
    with pytest.raises(ValueError, match="p_D"):
        visibility(torch.zeros(4, 16, 2, dtype=F64), T, camera, occlusion=False)
    with pytest.raises(ValueError, match="T_CD"):
        visibility(torch.zeros(4, 16, 3, dtype=F64), torch.eye(3, dtype=F64), camera, occlusion=False)
    with pytest.raises(ValueError, match="capsules"):
        visibility(torch.zeros(4, 16, 3, dtype=F64), T, camera)
    with pytest.raises(ValueError, match="visible"):
        visibility_log_probs(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="prior"):
        visibility_log_probs(torch.zeros(3, 4, dtype=torch.bool), prior=0.0)


def test_visibility_model_matches_an_independent_monte_carlo(small_setup):
    """Each Gaussian's seen-probabilities for a view against a fresh draw put through observe()."""
    from torchmimesis.emissions import cholesky_safe

    h, cam = small_setup["humanoid"], small_setup["camera"]
    mim = Mimesis(small_setup["symbols"], h, cam, noise_px=1.0, visibility_samples=400, seed=5)
    T = _paper_view(1)
    lp, _ = mim._visibility_model(T)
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

    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0,
                  visibility_weight=0.7)
    T = _paper_view(1)
    label, th, uv, vis = _observed(small_setup, T)[2]
    assert (~vis).any()
    r = mim.imitate_batch([uv], [vis], T_CD=[T])[0]
    syms, _, _ = mim.symbols_for_view(T, "I")
    lp, lq = (t.numpy() for t in syms._h6_logvis)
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
                c = [logw[k, n, j] + _np_marginal_logpdf(x[t], mu[k, n, j], S[k, n, j], m[t])
                     + 0.7 * np.where(v[t], lp[k, n, j], lq[k, n, j]).sum() for j in range(M)]
                lb[t, n] = logsumexp(c)
        with np.errstate(divide="ignore"):  # left-to-right: log 0 = -inf off the band
            ref = _np_forward_loglik(lb, np.log(syms.startprob[k].numpy()), np.log(syms.transmat[k].numpy()))
        assert abs(float(r.scores[k]) - ref) < 1e-6 * max(1.0, abs(ref)), (k, float(r.scores[k]), ref)


def test_mimesis_visibility_bad_arguments(small_setup):
    args = (small_setup["symbols"], small_setup["humanoid"], small_setup["camera"])
    with pytest.raises(ValueError, match="visibility_samples"):
        Mimesis(*args, visibility_samples=0)
    with pytest.raises(ValueError, match="visibility_weight"):
        Mimesis(*args, visibility_weight=float("nan"))
    with pytest.raises(ValueError, match="visibility_resolution"):
        Mimesis(*args, visibility_resolution=(0.0, 3.0))


def test_visibility_model_is_shared_by_nearby_views(small_setup):
    """Views within visibility_resolution reuse one model; a farther view gets its own."""
    from torchmimesis.rigid import pose_to_matrix

    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0,
                  visibility_resolution=(0.03, 3.0))
    p = torch.tensor([0.0, 0.3, 1.0, 90.0, -45.0, 0.0], dtype=F64)
    a = mim.visibility_model(pose_to_matrix(p))
    b = mim.visibility_model(pose_to_matrix(p + torch.tensor([0.02, 0.0, -0.02, 2.5, -2.0, 1.0], dtype=F64)))
    assert a is b and len(mim._vis_cache) == 1
    c = mim.visibility_model(pose_to_matrix(p + torch.tensor([0.0, 0.0, 0.0, 10.0, 0.0, 0.0], dtype=F64)))
    assert c is not a and len(mim._vis_cache) == 2
    ref = mim._visibility_model(pose_to_matrix(p + torch.tensor([0.0, 0.0, 0.0, 10.0, 0.0, 0.0], dtype=F64)))
    torch.testing.assert_close(c[0], ref[0])
