"""Proto-symbol conversions between spaces (convert.py, projection.py, view_conversion.py).

References are independent of the code under test: closed forms for affine and rigid maps, big
plain Monte Carlo runs (propagate.py, tested on its own in test_propagate.py), finite
differences, sample moments of transformed samples.
"""
import math

import pytest
import torch
from hypothesis import given, settings, strategies as st

from torchmimesis import convert as cv
from torchmimesis.conversion_cache import get_cache
from torchmimesis.convert import symbols_to_cartesian, symbols_transform, convert_for_view
from torchmimesis.projection import longitude_center, symbols_to_image, symbols_to_spherical, wrap_spherical
from torchmimesis.view_conversion import view_emissions
from torchmimesis.propagate import propagate_monte_carlo

F64 = torch.float64


def gen(seed):
    return torch.Generator().manual_seed(seed)


def rel(a, b):
    return ((a - b).norm() / b.norm()).item()


# --------------------------------------------------------------------------------------------
# fixtures: humanoid, camera, symbols
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def humanoid():
    from torchmimesis.kinematics import Humanoid
    return Humanoid.default()


@pytest.fixture(scope="module")
def camera():
    from torchmimesis.camera import Camera
    return Camera.default()


def rot(yaw, pitch=0.0, roll=0.0):
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))
    Rz = torch.tensor([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]], dtype=F64)
    Ry = torch.tensor([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]], dtype=F64)
    Rx = torch.tensor([[1, 0, 0], [0, cr, -sr], [0, sr, cr]], dtype=F64)
    return Rz @ Ry @ Rx


def view(yaw=0.3, dist=3.5):
    """T_CD for a camera `dist` metres in front of the demonstrator looking at it, yawed."""
    # camera axes in {D}: the camera looks along -x_D (toward the demonstrator's front) ...
    # columns: x_C = y_D (image right = demonstrator's left), y_C = -z_D (down), z_C = -x_D
    R_DC = torch.tensor([[0, 0, -1], [1, 0, 0], [0, -1, 0]], dtype=F64)
    R_DC = rot(yaw) @ R_DC
    c_D = rot(yaw) @ torch.tensor([dist, 0.0, 0.1], dtype=F64)
    T = torch.eye(4, dtype=F64)
    T[:3, :3] = R_DC.T
    T[:3, 3] = -R_DC.T @ c_D
    return T


def make_symbols(means, covars, space="joint", noise_covar=None):
    from torchmimesis.symbols import ProtoSymbols
    K, N, M = means.shape[:3]
    startprob = torch.full((K, N), 1.0 / N, dtype=means.dtype)
    transmat = torch.full((K, N, N), 1.0 / N, dtype=means.dtype)
    weights = torch.full((K, N, M), 1.0 / M, dtype=means.dtype)
    return ProtoSymbols(startprob, transmat, weights, means, covars,
                        names=[f"s{k}" for k in range(K)], space=space, noise_covar=noise_covar)


def joint_symbols(humanoid, K=2, N=2, M=1, var=0.015, seed=0):
    """Small joint-space symbol set around random in-limit poses, covariance `var` rad^2 per joint
    (with random correlations)."""
    J = humanoid.n_joints
    g = gen(seed)
    lo, hi = humanoid.joint_limits
    lo, hi = lo.clamp(-1.0, 1.0), hi.clamp(-1.0, 1.0)
    u = torch.rand(K, N, M, J, generator=g, dtype=F64)
    means = lo + 0.25 * (hi - lo) + 0.5 * (hi - lo) * u
    A = torch.randn(K, N, M, J, J, generator=g, dtype=F64)
    C = A @ A.mT / J
    d = C.diagonal(dim1=-2, dim2=-1).sqrt()
    corr = C / (d[..., :, None] * d[..., None, :])
    covars = var * (0.7 * corr + 0.3 * torch.eye(J, dtype=F64))
    return make_symbols(means, covars)



# --------------------------------------------------------------------------------------------
# symbol conversions on the humanoid
# --------------------------------------------------------------------------------------------

class CountingHumanoid:
    """The humanoid with a counter on forward kinematics."""

    def __init__(self, h):
        self.h, self.calls, self.max_rows = h, 0, 0
        self.n_joints, self.n_markers, self.dtype, self.device = h.n_joints, h.n_markers, h.dtype, h.device

    def marker_positions(self, theta):
        self.calls += 1
        self.max_rows = max(self.max_rows, theta.reshape(-1, theta.shape[-1]).shape[0])
        return self.h.marker_positions(theta)


def fd_jacobian(f, x, eps=1e-6):
    """Central finite differences of a row-wise map: x [G, J] -> [G, D, J]."""
    cols = []
    for j in range(x.shape[1]):
        e = torch.zeros_like(x)
        e[:, j] = eps
        cols.append((f(x + e) - f(x - e)) / (2 * eps))
    return torch.stack(cols, -1)


def blockdiag_R(T, K=16):
    return torch.block_diag(*([T[:3, :3]] * K))


@pytest.mark.parametrize("method", ["jacobian", "monte_carlo", "unscented"])
def test_to_cartesian_keeps_hmm_and_joint_parameters(humanoid, method):
    sym = joint_symbols(humanoid, K=2, N=2, M=2, var=1e-4)
    out = symbols_to_cartesian(sym, humanoid, method, n_samples=300, generator=gen(0))
    assert out.space == "cartesian"
    assert out.means.shape == (2, 2, 2, 48) and out.covars.shape == (2, 2, 2, 48, 48)
    torch.testing.assert_close(out.joint_means, sym.means)
    torch.testing.assert_close(out.joint_covars, sym.covars)
    assert out.cross_covars.shape == (2, 2, 2, 20, 48)
    for name in ("startprob", "transmat", "weights"):
        torch.testing.assert_close(getattr(out, name), getattr(sym, name))
    # the mean pose's markers are close to the FK of the mean at this small covariance
    fk_mean = humanoid.marker_positions(sym.means).flatten(-2)
    assert (out.means - fk_mean).abs().max() < 2e-3


def test_linearized_equals_monte_carlo_on_the_humanoid_at_small_covariance(humanoid):
    sym = joint_symbols(humanoid, K=2, N=2, var=1e-4, seed=3)
    lin = symbols_to_cartesian(sym, humanoid, "jacobian")
    mc = symbols_to_cartesian(sym, humanoid, "monte_carlo", n_samples=2000, generator=gen(1))
    assert rel(lin.means, mc.means) < 1e-3
    assert rel(lin.covars, mc.covars) < 0.03
    assert rel(lin.cross_covars, mc.cross_covars) < 0.03
    # the linearized covariance is J S J^T with J from finite differences of FK (independent)
    m = sym.means.reshape(-1, 20)
    Jd = fd_jacobian(lambda t: humanoid.marker_positions(t).flatten(-2), m)
    S = sym.covars.reshape(-1, 20, 20)
    torch.testing.assert_close(lin.covars.reshape(-1, 48, 48), Jd @ S @ Jd.mT, rtol=1e-6, atol=1e-12)
    torch.testing.assert_close(lin.cross_covars.reshape(-1, 20, 48), S @ Jd.mT, rtol=1e-6, atol=1e-12)


@pytest.mark.slow
def test_unscented_beats_linearization_on_the_humanoid_at_large_covariance(humanoid):
    sym = joint_symbols(humanoid, K=2, N=2, var=3 * 0.015, seed=5)
    m, C = sym.means.reshape(-1, 20), sym.covars.reshape(-1, 20, 20)
    fk = lambda t: humanoid.marker_positions(t).flatten(-2)  # noqa: E731
    ref = propagate_monte_carlo(fk, m, C, 40_000, gen(2), moment_match=False)
    lin = symbols_to_cartesian(sym, humanoid, "jacobian")
    ut = symbols_to_cartesian(sym, humanoid, "unscented")
    errs = {}
    for name, r in zip(("means", "covars", "cross_covars"), ref):
        errs[name] = (rel(getattr(ut, name).reshape(r.shape), r), rel(getattr(lin, name).reshape(r.shape), r))
    assert errs["means"][0] < 0.2 * errs["means"][1], errs           # second-order mean
    assert errs["covars"][0] < errs["covars"][1], errs
    assert errs["cross_covars"][0] < 0.9 * errs["cross_covars"][1], errs
    # the covariance stays PSD despite the negative central weight of kappa = 3 - J
    assert torch.linalg.eigvalsh(ut.covars).min() > -1e-12


@pytest.mark.parametrize("method", ["jacobian", "monte_carlo", "unscented"])
def test_static_markers_have_zero_variance_before_noise_and_the_noise_after(humanoid, method):
    sym = joint_symbols(humanoid, K=1, N=2, var=0.015)
    out = symbols_to_cartesian(sym, humanoid, method, noise_m=0.02, n_samples=100, generator=gen(0))
    st_dims = torch.cat([3 * humanoid.static_marker_indices[:, None] + torch.arange(3)], 0).flatten()
    blk = out.covars[..., st_dims, :][..., :, st_dims]
    assert blk.abs().max() < 1e-24
    assert out.cross_covars[..., st_dims].abs().max() < 1e-24
    moving = torch.ones(48, dtype=torch.bool)
    moving[st_dims] = False
    assert out.covars.diagonal(dim1=-2, dim2=-1)[..., moving].min() > 1e-8
    noisy = out.covars + out.noise_covar
    torch.testing.assert_close(noisy[..., st_dims, :][..., :, st_dims],
                               (0.02 ** 2 * torch.eye(18, dtype=F64)).expand_as(blk))
    assert torch.linalg.eigvalsh(noisy).min() > 0.5 * 0.02 ** 2       # a proper density


def random_joint_gaussian_sample_set(K=2, N=2, J=3, S=40, seed=0):
    """Cartesian symbols whose moments are the sample moments of random (theta, x) samples."""
    g = gen(seed)
    G = K * N
    z = torch.randn(G, S, J + 48, generator=g, dtype=F64) @ torch.randn(J + 48, J + 48, generator=g, dtype=F64)
    z = z + torch.randn(G, 1, J + 48, generator=g, dtype=F64)
    mean = z.mean(1)
    zc = z - mean[:, None]
    cov = zc.mT @ zc / S
    sym = make_symbols(mean[:, :J].reshape(K, N, 1, J), cov[:, :J, :J].reshape(K, N, 1, J, J))
    cart = sym.with_emissions(means=mean[:, J:].reshape(K, N, 1, 48), covars=cov[:, J:, J:].reshape(K, N, 1, 48, 48),
                              space="cartesian", noise_covar=0.01 ** 2 * torch.eye(48, dtype=F64),
                              joint_means=sym.means, joint_covars=sym.covars,
                              cross_covars=cov[:, :J, J:].reshape(K, N, 1, J, 48))
    return cart, z


@settings(max_examples=10, deadline=None)
@given(yaw=st.floats(-math.pi, math.pi), pitch=st.floats(-1.5, 1.5), roll=st.floats(-math.pi, math.pi),
       t=st.lists(st.floats(-5, 5), min_size=3, max_size=3), seed=st.integers(0, 100))
def test_rigid_transform_of_symbols_equals_transforming_their_samples(yaw, pitch, roll, t, seed):
    cart, z = random_joint_gaussian_sample_set(seed=seed)
    J = 3
    T = torch.eye(4, dtype=F64)
    T[:3, :3] = rot(yaw, pitch, roll)
    T[:3, 3] = torch.tensor(t, dtype=F64)
    cam = symbols_transform(cart, T)
    R, t = T[:3, :3], T[:3, 3]
    xs = z[..., J:].unflatten(-1, (16, 3)) @ R.T + t                      # transform every sample
    zs = torch.cat([z[..., :J], xs.flatten(-2)], -1)
    mean = zs.mean(1)
    zc = zs - mean[:, None]
    cov = zc.mT @ zc / zs.shape[1]
    assert cam.space == "camera"
    torch.testing.assert_close(cam.means.reshape(-1, 48), mean[:, J:], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(cam.covars.reshape(-1, 48, 48), cov[:, J:, J:], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(cam.cross_covars.reshape(-1, J, 48), cov[:, :J, J:], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(cam.joint_means, cart.joint_means)
    torch.testing.assert_close(cam.noise_covar, cart.noise_covar)            # isotropic: unchanged


def test_to_image_linearized_is_the_composed_jacobian(humanoid, camera):
    sym = joint_symbols(humanoid, K=1, N=2, var=0.015, seed=1)
    T = view(yaw=0.4)
    img = symbols_to_cartesian(sym, humanoid, "jacobian").transform(T) if hasattr(sym, "to_cartesian") else \
        symbols_transform(symbols_to_cartesian(sym, humanoid, "jacobian"), T)
    img = symbols_to_image(img, camera, noise_px=1.5)
    assert img.space == "image" and img.means.shape[-1] == 32
    m = sym.means.reshape(-1, 20)
    S = sym.covars.reshape(-1, 20, 20)
    fk = lambda t: humanoid.marker_positions(t).flatten(-2)  # noqa: E731
    x_C = (fk(m).unflatten(-1, (16, 3)) @ T[:3, :3].T + T[:3, 3]).flatten(-2)
    proj = lambda x: camera.project(x.unflatten(-1, (16, 3))).flatten(-2)  # noqa: E731
    P = fd_jacobian(proj, x_C, eps=1e-7)                                 # [G, 32, 48]
    JI = P @ blockdiag_R(T) @ fd_jacobian(fk, m)                          # composed Jacobian
    torch.testing.assert_close(img.means.reshape(-1, 32), proj(x_C))
    torch.testing.assert_close(img.covars.reshape(-1, 32, 32), JI @ S @ JI.mT, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(img.cross_covars.reshape(-1, 20, 32), S @ JI.mT, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(img.noise_covar, 1.5 ** 2 * torch.eye(32, dtype=F64))


def test_a_second_view_reuses_the_cached_particles(humanoid, camera):
    ch = CountingHumanoid(humanoid)
    sym = joint_symbols(humanoid, K=1, N=2, var=0.015, seed=2)
    cart = symbols_to_cartesian(sym, ch, "monte_carlo", n_samples=500, generator=gen(4), chunk_size=256)
    n_fk = ch.calls
    assert n_fk >= 4 and ch.max_rows <= 256                              # memory-bounded FK calls
    views = [view(yaw=0.2), view(yaw=-0.7, dist=4.0)]
    imgs = [convert_for_view(cart, T, camera, space="image") for T in views]
    sph = convert_for_view(cart, views[1], space="spherical")
    ray = convert_for_view(cart, views[1], space="ray")
    assert ch.calls == n_fk                                              # no forward kinematics again
    assert all(i.meta["conversions"][-1]["cached"] for i in imgs + [sph, ray])
    # independent reference: redraw the same particles, move and project them, torch.cov moments
    m, C = sym.means.reshape(-1, 20), sym.covars.reshape(-1, 20, 20)
    fk = lambda t: humanoid.marker_positions(t).flatten(-2)  # noqa: E731
    _, _, _, (theta, x) = propagate_monte_carlo(fk, m, C, 500, gen(4), return_particles=True)
    for T, img in zip(views, imgs):
        uv = camera.project(x.unflatten(-1, (16, 3)) @ T[:3, :3].T + T[:3, 3]).flatten(-2)
        for gi in range(m.shape[0]):
            c = torch.cov(torch.cat([theta[gi], uv[gi]], -1).T, correction=0)
            torch.testing.assert_close(img.means.reshape(-1, 32)[gi], uv[gi].mean(0))
            torch.testing.assert_close(img.covars.reshape(-1, 32, 32)[gi], c[20:, 20:], rtol=1e-8, atol=1e-8)
            torch.testing.assert_close(img.cross_covars.reshape(-1, 20, 32)[gi], c[:20, 20:], rtol=1e-8, atol=1e-9)


def test_views_without_a_cache_agree_with_the_cached_particles(humanoid, camera):
    sym = joint_symbols(humanoid, K=1, N=2, var=1e-3, seed=6)
    T = view(yaw=-0.3)
    cart = symbols_to_cartesian(sym, humanoid, "monte_carlo", n_samples=3000, generator=gen(0))
    cam = symbols_transform(cart, T)
    cached = symbols_to_image(cam, camera)
    object.__setattr__(cam, "_conversion_cache", None)                  # as after save / load
    fresh = symbols_to_image(cam, camera, n_samples=3000, generator=gen(1))
    assert fresh.meta["conversions"][-1]["cached"] is False
    ut = symbols_to_image(cam, camera, method="unscented")
    lin = symbols_to_image(cam, camera, method="jacobian")
    for other in (fresh, ut, lin):
        assert rel(other.means, cached.means) < 1e-3
        assert rel(other.covars, cached.covars) < 0.05
        assert rel(other.cross_covars, cached.cross_covars) < 0.05


def test_the_particle_cache_is_never_used_stale(humanoid, camera):
    """The cache belongs to the exact means tensor it was made with: moving the set to another
    dtype (and back), or editing its means in place, drops it; the view then propagates the
    moments and says so (``cached`` False). The same dtype and device keep it."""
    sym = joint_symbols(humanoid, K=1, N=1, var=1e-3, seed=9)
    cart = symbols_to_cartesian(sym, humanoid, "monte_carlo", n_samples=200, generator=gen(0))
    assert get_cache(cart) is not None
    assert get_cache(cart.to(dtype=F64)) is not None                 # no-op move keeps it
    cart.to(dtype=torch.float32)
    assert get_cache(cart) is None
    cart.to(dtype=F64)                                                   # back: still stale
    assert get_cache(cart) is None
    cam = symbols_transform(cart, view())
    assert get_cache(cam) is None
    assert symbols_to_image(cam, camera, n_samples=300, generator=gen(1)).meta["conversions"][-1]["cached"] is False
    cart2 = symbols_to_cartesian(sym, humanoid, "unscented")
    cam2 = symbols_transform(cart2, view())
    assert get_cache(cam2) is not None
    with torch.no_grad():
        cam2.means.add_(0.01)                                            # in place: stale too
    assert get_cache(cam2) is None
    assert symbols_to_image(cam2, camera).meta["conversions"][-1]["cached"] is False


def test_ray_and_spherical_forms(humanoid):
    sym = joint_symbols(humanoid, K=1, N=2, var=1e-4, seed=7)
    T = view(yaw=0.5)
    cam_lin = symbols_transform(symbols_to_cartesian(sym, humanoid, "jacobian"), T)
    cam_mc = symbols_transform(symbols_to_cartesian(sym, humanoid, "monte_carlo", n_samples=2000, generator=gen(2)), T)
    for param, D in (("ray", 32), ("spherical", 48)):
        a = symbols_to_spherical(cam_lin, param, noise_rad=0.003)
        b = symbols_to_spherical(cam_mc, param, noise_rad=0.003)
        assert a.space == param and a.means.shape[-1] == D
        assert rel(a.means, b.means) < 1e-3 and rel(a.covars, b.covars) < 0.05
    x_C = cam_lin.means.reshape(-1, 16, 3)
    ray = symbols_to_spherical(cam_lin, "ray").means.reshape(-1, 16, 2)
    torch.testing.assert_close(ray, x_C[..., :2] / x_C[..., 2:])
    sph = symbols_to_spherical(cam_lin, "spherical", noise_rad=0.003, noise_rho_m=0.05)
    s = sph.means.reshape(-1, 16, 3)
    torch.testing.assert_close(s[..., 0], x_C.norm(dim=-1))
    torch.testing.assert_close(s[..., 1], torch.atan2(x_C[..., 1], x_C[..., 0]))
    torch.testing.assert_close(s[..., 2], torch.acos(x_C[..., 2] / x_C.norm(dim=-1)))
    torch.testing.assert_close(sph.noise_covar.diagonal()[:3], torch.tensor([0.05 ** 2, 0.003 ** 2, 0.003 ** 2], dtype=F64))


def test_spherical_longitude_is_unwrapped_across_the_cut():
    # one marker straight along -x_C (longitude +-pi): particles straddle the cut
    cart, _ = random_joint_gaussian_sample_set(K=1, N=1, S=200, seed=3)
    mu = torch.zeros(48, dtype=F64)
    mu.view(16, 3)[:] = torch.tensor([0.3, 0.2, 3.0], dtype=F64)
    mu.view(16, 3)[5] = torch.tensor([-0.5, 0.0, 3.0], dtype=F64)
    cov = 1e-4 * torch.eye(48, dtype=F64)
    cam = cart.with_emissions(means=mu.reshape(1, 1, 1, 48), covars=cov.reshape(1, 1, 1, 48, 48), space="camera",
                              noise_covar=None, joint_means=cart.joint_means, joint_covars=cart.joint_covars,
                              cross_covars=torch.zeros(1, 1, 1, 3, 48, dtype=F64))
    mc = symbols_to_spherical(cam, "spherical", "monte_carlo", n_samples=4000, generator=gen(0))
    lin = symbols_to_spherical(cam, "spherical", "jacobian")
    lon_var = mc.covars[0, 0, 0, 16, 16]                       # marker 5, longitude
    assert abs(lon_var / lin.covars[0, 0, 0, 16, 16] - 1) < 0.1   # ~ 1e-4 / 0.25, not ~ pi^2
    assert -math.pi < mc.means[0, 0, 0, 16] <= math.pi
    assert abs(abs(mc.means[0, 0, 0, 16]) - math.pi) < 0.01


@pytest.mark.parametrize("method", ["jacobian", "monte_carlo"])
def test_conversions_follow_the_device_and_dtype(humanoid, camera, device, method):
    h = humanoid.to(device=device, dtype=torch.float32)
    sym = joint_symbols(humanoid, K=1, N=2, var=0.015)
    sym32 = make_symbols(sym.means.float().to(device), sym.covars.float().to(device))
    cart = symbols_to_cartesian(sym32, h, method, n_samples=100, generator=torch.Generator(device=device).manual_seed(0))
    img = convert_for_view(cart, view().float().to(device), camera, space="ray")
    assert img.means.dtype == torch.float32 and img.means.device.type == device.type
    assert torch.isfinite(img.covars).all()


# --------------------------------------------------------------------------------------------
# bad inputs of the conversions
# --------------------------------------------------------------------------------------------

def test_to_image_on_joint_space_symbols_is_refused(humanoid, camera):
    sym = joint_symbols(humanoid, K=1, N=1)
    with pytest.raises(ValueError, match="needs symbols in space 'camera'.*space 'joint'"):
        symbols_to_image(sym, camera)


def test_to_image_on_demonstrator_frame_symbols_is_refused(humanoid, camera):
    cart = symbols_to_cartesian(joint_symbols(humanoid, K=1, N=1), humanoid)
    with pytest.raises(ValueError, match="space 'cartesian'.*transform"):
        symbols_to_image(cart, camera)
    with pytest.raises(ValueError, match="space 'cartesian'"):
        symbols_to_spherical(cart)


def test_transform_on_joint_space_symbols_is_refused(humanoid):
    with pytest.raises(ValueError, match="needs symbols in space 'cartesian'.*space 'joint'"):
        symbols_transform(joint_symbols(humanoid, K=1, N=1), view())


def test_to_cartesian_twice_is_refused(humanoid):
    cart = symbols_to_cartesian(joint_symbols(humanoid, K=1, N=1), humanoid)
    with pytest.raises(ValueError, match="needs symbols in space 'joint'.*'cartesian'"):
        symbols_to_cartesian(cart, humanoid)


def test_transform_that_is_not_rigid_is_refused(humanoid):
    cart = symbols_to_cartesian(joint_symbols(humanoid, K=1, N=1), humanoid)
    T = view()
    T[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="T_CD: not a rigid transform"):
        symbols_transform(cart, T)
    with pytest.raises(ValueError, match=r"T_CD must have shape \[4, 4\]"):
        symbols_transform(cart, view()[None])


@pytest.mark.parametrize("fn", ["symbols_transform", "convert_for_view"])
@pytest.mark.parametrize("kind,err", [("list", TypeError), ("numpy", TypeError), ("complex", TypeError),
                                      ("int", TypeError), ("last_row", ValueError), ("nan", ValueError)])
def test_T_CD_of_the_wrong_kind_is_refused(humanoid, camera, fn, kind, err):
    """Every T_CD entry of the conversions takes a float tensor only (no silent as_tensor of a list or
    an array, no cast of complex or integer values) and checks it is rigid."""
    cart = symbols_to_cartesian(joint_symbols(humanoid, K=1, N=1), humanoid)
    T = view()
    T = {"list": T.tolist, "numpy": T.numpy, "complex": lambda: T.to(torch.complex128), "int": T.long,
         "last_row": lambda: torch.cat([T[:3], torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=F64)]),
         "nan": lambda: T.clone().fill_(float("nan"))}[kind]()
    with pytest.raises(err, match="T_CD"):
        if fn == "symbols_transform":
            symbols_transform(cart, T)
        else:
            convert_for_view(cart, T, camera)


@pytest.mark.parametrize("fn", ["markers_to_ray", "markers_to_spherical"])
@pytest.mark.parametrize("kind,err", [("complex", TypeError), ("int", TypeError), ("list", TypeError),
                                      ("not_3K", ValueError)])
def test_marker_maps_refuse_the_wrong_kind(fn, kind, err):
    from torchmimesis import marker_maps

    x = torch.ones(2, 48, dtype=F64)
    bad = {"complex": x.to(torch.complex128), "int": x.long(), "list": x.tolist(), "not_3K": x[:, :47]}[kind]
    with pytest.raises(err, match="^x "):
        getattr(marker_maps, fn)(bad)


def test_rigid_transform_moments_and_wrap_spherical_refuse_bad_input():
    from torchmimesis.marker_maps import rigid_transform_moments

    mu, S = torch.zeros(2, 6, dtype=F64), torch.eye(6, dtype=F64).expand(2, 6, 6)
    T = view()
    with pytest.raises(ValueError, match="T: not a rigid transform"):
        rigid_transform_moments(2 * T, mu, S)
    with pytest.raises(TypeError, match="mu"):
        rigid_transform_moments(T, mu.to(torch.complex128), S)
    with pytest.raises(ValueError, match="Sigma must be"):
        rigid_transform_moments(T, mu, S[..., :5])
    with pytest.raises(ValueError, match="cross must be"):
        rigid_transform_moments(T, mu, S, torch.zeros(2, 3, 5, dtype=F64))
    with pytest.raises(ValueError, match="needs symbols in space 'spherical'|longitude_center needs"):
        wrap_spherical(mu, make_symbols(torch.zeros(1, 1, 1, 6, dtype=F64), torch.eye(6, dtype=F64).expand(1, 1, 1, 6, 6)))


@pytest.mark.parametrize("name,value,err", [
    ("n_samples", 0, ValueError), ("n_samples", 10.0, TypeError), ("n_samples", True, TypeError),
    ("chunk_size", 0, ValueError), ("generator", 3, TypeError), ("progress", 1, TypeError), ("cache", "y", TypeError),
    ("noise_m", True, TypeError), ("noise_m", float("nan"), ValueError), ("noise_m", "0.01", TypeError),
    ("noise_m", torch.ones(48, dtype=torch.complex128), TypeError), ("method", "exact", ValueError),
])
def test_conversion_options_are_refused_naming_them(humanoid, name, value, err):
    sym = joint_symbols(humanoid, K=1, N=1)
    with pytest.raises(err, match=name):
        symbols_to_cartesian(sym, humanoid, **{name: value})


def test_dtype_mismatches_are_refused(humanoid):
    sym = joint_symbols(humanoid, K=1, N=1)
    with pytest.raises(ValueError, match="humanoid is torch.float32.*symbols are torch.float64"):
        symbols_to_cartesian(sym, humanoid.to(dtype=torch.float32))
    cart = symbols_to_cartesian(sym, humanoid)
    with pytest.raises(ValueError, match="T_CD: dtype torch.float32 does not match"):
        symbols_transform(cart, view().float())


def test_joint_count_mismatch_is_refused(humanoid):
    sym = make_symbols(torch.zeros(1, 1, 1, 5, dtype=F64), torch.eye(5, dtype=F64).expand(1, 1, 1, 5, 5).clone())
    with pytest.raises(ValueError, match="5 joint dimensions but the humanoid has 20"):
        symbols_to_cartesian(sym, humanoid)


def test_view_behind_the_camera_is_refused(humanoid, camera):
    cart = symbols_to_cartesian(joint_symbols(humanoid, K=1, N=1), humanoid)
    T = view()
    T[2, 3] -= 10.0                                    # push the camera far forward, past the body
    with pytest.raises(ValueError, match="behind the camera"):
        convert_for_view(cart, T, camera)


def test_bad_options_are_refused(humanoid, camera):
    sym = joint_symbols(humanoid, K=1, N=1)
    with pytest.raises(ValueError, match="method must be one of"):
        symbols_to_cartesian(sym, humanoid, "particles")
    with pytest.raises(ValueError, match=r"noise_m must be a float std, a \[48\]"):
        symbols_to_cartesian(sym, humanoid, noise_m=torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match="noise_m must be >= 0"):
        symbols_to_cartesian(sym, humanoid, noise_m=-1.0)
    cam = symbols_transform(symbols_to_cartesian(sym, humanoid), view())
    with pytest.raises(ValueError, match="param must be one of 'spherical', 'ray'"):
        symbols_to_spherical(cam, "polar")
    with pytest.raises(ValueError, match="space must be one of 'image'"):
        convert_for_view(symbols_to_cartesian(sym, humanoid), view(), camera, space="joint")
    with pytest.raises(TypeError, match="expects a ProtoSymbols"):
        symbols_to_image(cam.means, camera)


def camera_set_near_the_plane(std_z):
    """Camera-space symbols: independent markers well in front, except marker 6 at z = 0.25 m
    with standard deviation std_z (part of its mass lies behind the camera)."""
    cart, _ = random_joint_gaussian_sample_set(K=1, N=1, S=200, seed=3)
    mu = torch.zeros(16, 3, dtype=F64)
    mu[:] = torch.tensor([0.1, 0.2, 3.0], dtype=F64)
    mu[6] = torch.tensor([0.0, 0.0, 0.25], dtype=F64)
    var = torch.full((16, 3), 1e-4, dtype=F64)
    var[6, 2] = std_z ** 2
    return cart.with_emissions(means=mu.reshape(1, 1, 1, 48), covars=torch.diag(var.flatten()).reshape(1, 1, 1, 48, 48),
                               space="camera", joint_means=cart.joint_means, joint_covars=cart.joint_covars,
                               cross_covars=torch.zeros(1, 1, 1, 3, 48, dtype=F64))


def test_particles_behind_the_camera_are_dropped_and_counted():
    cam = camera_set_near_the_plane(0.1)                  # P(z <= 0) = Phi(-2.5) = 0.62 %
    out = symbols_to_spherical(cam, "ray", "monte_carlo", n_samples=20_000, generator=gen(0))
    n = out.meta["conversions"][-1]["dropped_particles"]
    assert 0.004 * 20_000 < n < 0.009 * 20_000
    assert torch.isfinite(out.covars).all()
    # the other markers are independent of marker 6: their ray moments are unaffected
    torch.testing.assert_close(out.means[0, 0, 0, :2], torch.tensor([0.1 / 3.0, 0.2 / 3.0], dtype=F64), atol=1e-3, rtol=0)
    assert torch.isfinite(symbols_to_spherical(cam, "ray", "unscented").covars).all()  # sqrt(3) sigma: in front


def test_a_view_with_much_of_a_gaussian_behind_the_camera_is_refused(camera):
    cam = camera_set_near_the_plane(0.2)                  # P(z <= 0) = 10.6 % > max_dropped
    with pytest.raises(ValueError, match=r"of a Gaussian's particles lie behind the camera"):
        symbols_to_image(cam, camera, "monte_carlo", n_samples=2000, generator=gen(0))
    out = symbols_to_image(cam, camera, "monte_carlo", n_samples=2000, generator=gen(0), max_dropped=0.2)
    assert out.meta["conversions"][-1]["dropped_particles"] > 0
    with pytest.raises(ValueError, match=r"sigma points cannot be dropped"):     # at 0.25 - sqrt(3) 0.2 < 0
        symbols_to_image(cam, camera, "unscented")


def test_method_chain_on_proto_symbols_reuses_the_particles(humanoid, camera):
    ch = CountingHumanoid(humanoid)
    sym = joint_symbols(humanoid, K=1, N=1, var=0.015, seed=9)
    cart = sym.to_cartesian(ch, method="monte_carlo", n_samples=200, generator=gen(0))
    n = ch.calls
    img = cart.transform(view()).to_image(camera)
    assert ch.calls == n and img.space == "image" and img.meta["conversions"][-1]["cached"]


def test_camera_of_another_dtype_is_refused(humanoid, camera):
    cam_syms = symbols_transform(symbols_to_cartesian(joint_symbols(humanoid, K=1, N=1), humanoid), view())
    with pytest.raises(ValueError, match="camera is torch.float32"):
        symbols_to_image(cam_syms, camera.to(dtype=torch.float32))


def test_marker_space_symbols_without_joint_moments_convert_too(humanoid, camera):
    # e.g. symbols trained directly on marker positions: no joint_means / cross_covars to carry
    sym = joint_symbols(humanoid, K=1, N=2, var=1e-3, seed=4)
    lin = symbols_to_cartesian(sym, humanoid)
    # the converted covariances are rank-deficient: a marker-space set needs its noise to be scored
    bare = make_symbols(lin.means, lin.covars, space="cartesian", noise_covar=lin.noise_covar)
    assert bare.cross_covars is None
    T = view(yaw=0.2)
    for method in ("jacobian", "monte_carlo", "unscented"):
        a = symbols_to_image(symbols_transform(bare, T), camera, method, n_samples=3000, generator=gen(0))
        b = symbols_to_image(symbols_transform(lin, T), camera, method, n_samples=3000, generator=gen(0))
        assert a.cross_covars is None and a.joint_means is None
        assert rel(a.means, b.means) < 1e-3 and rel(a.covars, b.covars) < 0.05


def test_spherical_means_and_observations_share_one_longitude_window_per_marker():
    # two Gaussians whose marker 5 sits just either side of the +-pi cut (left of the image centre)
    cart, _ = random_joint_gaussian_sample_set(K=1, N=2, S=200, seed=3)
    mu = torch.zeros(2, 16, 3, dtype=F64)
    mu[:] = torch.tensor([0.3, 0.2, 3.0], dtype=F64)
    mu[0, 5] = torch.tensor([-0.5, 0.01, 3.0], dtype=F64)      # longitude ~ +3.12
    mu[1, 5] = torch.tensor([-0.5, -0.01, 3.0], dtype=F64)     # longitude ~ -3.12
    cov = (1e-6 * torch.eye(48, dtype=F64)).expand(2, 48, 48)
    cam = cart.with_emissions(means=mu.reshape(1, 2, 1, 48), covars=cov.reshape(1, 2, 1, 48, 48), space="camera",
                              joint_means=cart.joint_means, joint_covars=cart.joint_covars,
                              cross_covars=torch.zeros(1, 2, 1, 3, 48, dtype=F64))
    sph = symbols_to_spherical(cam, "spherical", "jacobian")
    lon = sph.means[0, :, 0, 16]
    assert abs(float(lon[0] - lon[1])) < 0.05                   # same side of the window, not 2 pi apart
    assert abs(abs(float(longitude_center(sph)[5])) - math.pi) < 1e-6
    obs = torch.tensor([[-0.5, -0.011, 3.0]] * 16, dtype=F64)
    raw = torch.stack([obs.norm(dim=-1), torch.atan2(obs[:, 1], obs[:, 0]),
                       torch.atan2(obs[:, :2].norm(dim=-1), obs[:, 2])], -1).flatten()
    w = wrap_spherical(raw, sph)
    assert raw[16] < 0 and abs(float(w[16] - lon[1])) < 5e-3     # observation wrapped next to the means
    torch.testing.assert_close(torch.remainder(w - raw, 2 * math.pi).reshape(16, 3)[:, 1].cos(),
                               torch.ones(16, dtype=F64))
    with pytest.raises(ValueError, match=r"x must be \[..., 48\]"):
        wrap_spherical(raw[:32], sph)
    with pytest.raises(ValueError, match="needs symbols in space 'spherical'"):
        longitude_center(cam)


def test_get_cache_and_longitude_center_refuse_other_objects():
    with pytest.raises(TypeError, match="symbols must be ProtoSymbols"):
        get_cache(3)
    with pytest.raises(ValueError, match="longitude_center needs symbols in space 'spherical'"):
        longitude_center(make_symbols(torch.zeros(1, 1, 1, 3, dtype=F64), torch.eye(3, dtype=F64).expand(1, 1, 1, 3, 3)))


def test_the_documented_paths_reach_the_projection():
    """``torchmimesis.convert`` and the package give the projection's public steps themselves."""
    import torchmimesis
    from torchmimesis import projection

    for name in ("symbols_to_image", "symbols_to_spherical", "wrap_spherical"):
        assert getattr(cv, name) is getattr(projection, name), name
    for name in ("symbols_to_image", "symbols_to_spherical", "convert_for_view", "symbols_transform"):
        assert getattr(torchmimesis, name) is getattr(cv, name), name


# --------------------------------------------------------------------------------------------
# a view from the particle cache: moving and static markers apart
# --------------------------------------------------------------------------------------------

def _np_psd(S):
    """Reference PSD projection: numpy's eigendecomposition, negative eigenvalues beyond 1e3 eps
    of the largest set to zero."""
    import numpy as np
    out = S.numpy().copy()
    for i, m in enumerate(out.reshape(-1, *out.shape[-2:])):
        w, V = np.linalg.eigh(m)
        if w.min() < -1e3 * np.finfo(m.dtype).eps * np.abs(w).max():
            out.reshape(-1, *out.shape[-2:])[i] = (V * np.clip(w, 0, None)) @ V.T
    return torch.from_numpy(out)


def _sigma_point_images(cache, cart, T, camera, space):
    """Reference images of a set's cached sigma points: every marker of every sigma point moved by
    ``T`` and mapped into ``space`` (longitudes unwrapped around each Gaussian's mean marker's) ->
    ``[G, S, D]``."""
    x = cache.x_D.unflatten(-1, (16, 3)) @ T[:3, :3].T + T[:3, 3]            # [G, S, 16, 3]
    if space == "image":
        y = camera.project(x).flatten(-2)
    elif space == "ray":
        y = (x[..., :2] / x[..., 2:3]).flatten(-2)
    else:
        from torchmimesis.camera import cartesian_to_spherical
        s = cartesian_to_spherical(x)
        ref = cartesian_to_spherical(cart.means.reshape(-1, 16, 3) @ T[:3, :3].T + T[:3, 3])[..., 1]
        lon = ref[:, None] + torch.remainder(s[..., 1] - ref[:, None] + math.pi, 2 * math.pi) - math.pi
        y = torch.stack([s[..., 0], lon, s[..., 2]], -1).flatten(-2)
    return y


@pytest.mark.parametrize("blocks", ["one", "several"])
@pytest.mark.parametrize("space", ["image", "spherical", "ray"])
def test_a_view_of_the_sigma_points_equals_their_weighted_moments(humanoid, camera, space, blocks):
    # unscented: the central weight is negative, so the covariances are PSD-projected where needed
    sym = joint_symbols(humanoid, K=2, N=2, var=0.05, seed=11)
    cart = symbols_to_cartesian(sym, humanoid, "unscented")
    cache = get_cache(cart)
    assert float(cache.wc[0]) < 0
    G, S = cache.x_D.shape[:2]
    assert G % 3 and G > 3
    T = view(yaw=0.5, dist=3.0)
    # one block of every Gaussian, or blocks of 3 (the last one shorter)
    out = view_emissions(cart, T, camera, space, chunk_size=3 * S if blocks == "several" else 1 << 15)
    # reference: every marker of every sigma point moved and mapped, moments by the formulas
    y = _sigma_point_images(cache, cart, T, camera, space)                 # [G, S, D]
    wm, wc = cache.wm, cache.wc
    mu = (wm[None, :, None] * y).sum(1)
    r = y - mu[:, None]
    Sig = torch.einsum("s,gsd,gse->gde", wc, r, r)
    cr = torch.einsum("s,gsj,gsd->gjd", wc, cache.theta - cache.theta_mean[:, None], r)
    D = y.shape[-1]
    got_mu = out.means.reshape(-1, D)
    if space == "spherical":  # one longitude window per marker for the set (wrap_spherical's)
        mu = wrap_spherical(mu, out.to_symbols())
    torch.testing.assert_close(got_mu, mu, rtol=1e-12, atol=1e-12)
    tol = 1e-10 * float(Sig.abs().max())                                  # the reference's round-off
    torch.testing.assert_close(out.covars.reshape(-1, D, D), _np_psd(0.5 * (Sig + Sig.mT)), rtol=1e-9, atol=tol)
    torch.testing.assert_close(out.cross_covars.reshape(-1, 20, D), cr, rtol=1e-9, atol=1e-10 * float(cr.abs().max()))
    # the static markers' rows and columns are exact zeros
    d = D // 16
    static = torch.cat([torch.arange(k * d, (k + 1) * d) for k in humanoid.static_marker_indices.tolist()])
    assert bool((out.covars.reshape(-1, D, D)[:, static] == 0).all())
    assert bool((out.cross_covars.reshape(-1, 20, D)[..., static] == 0).all())


@pytest.mark.parametrize("space", ["image", "spherical", "ray"])
def test_a_view_left_without_its_cross_covariances_computes_them_on_first_use(humanoid, camera, space):
    """view_emissions(cross=False) of cached sigma points: the same means and covariances bit for
    bit, Cov(theta, y) left out until asked for (by the emissions or the view model), then the
    eager values bit for bit and the weighted sums of the sigma points."""
    from torchmimesis.view import ViewModel

    cart = symbols_to_cartesian(joint_symbols(humanoid, K=2, N=2, var=0.05, seed=11), humanoid, "unscented")
    cache = get_cache(cart)
    T = view(yaw=0.5, dist=3.0)
    eager = view_emissions(cart, T, camera, space, chunk_size=3 * cache.x_D.shape[1])
    lazy = view_emissions(cart, T, camera, space, chunk_size=3 * cache.x_D.shape[1], cross=False)
    assert lazy.cross_covars is None and lazy.lazy_cross is not None
    assert torch.equal(lazy.means, eager.means) and torch.equal(lazy.covars, eager.covars)
    model, ref_model = ViewModel(lazy), ViewModel(eager)
    assert model._buffers["cross"] is None
    assert torch.equal(model.cross, ref_model.cross)
    assert model._buffers["cross"] is model.cross                        # computed once
    assert torch.equal(lazy.cross_covariances(), eager.cross_covars)
    # reference: every marker of every sigma point moved and mapped, Cov(theta, y) by the formula
    y = _sigma_point_images(cache, cart, T, camera, space)                 # [G, S, D]
    r = y - (cache.wm[None, :, None] * y).sum(1)[:, None]
    cr = torch.einsum("s,gsj,gsd->gjd", cache.wc, cache.theta - cache.theta_mean[:, None], r)
    D = y.shape[-1]
    torch.testing.assert_close(lazy.cross_covars.reshape(-1, 20, D), cr, rtol=1e-9, atol=1e-10 * float(cr.abs().max()))
    # a linearized view computes Cov(theta, y) all the same
    lin = view_emissions(cart, T, camera, space, method="jacobian", cross=False)
    assert lin.cross_covars is not None and lin.lazy_cross is None
    with pytest.raises(TypeError, match="cross"):
        view_emissions(cart, T, camera, space, cross="no")


def test_cached_moments_without_cross_covariances_keep_the_rest_bit_for_bit(humanoid, camera):
    from torchmimesis.cached_moments import _cached_view_moments
    from torchmimesis.projection import _image_planes

    cart = symbols_to_cartesian(joint_symbols(humanoid, K=2, N=2, var=0.05, seed=5), humanoid, "unscented")
    cache = get_cache(cart)
    T = view(yaw=-0.4, dist=3.2)
    mu_C = (cart.means.reshape(-1, 48).unflatten(-1, (16, 3)) @ T[:3, :3].T + T[:3, 3]).flatten(-2)

    def factory(mu):
        return lambda x: camera.project(x.unflatten(-1, (x.shape[-1] // 3, 3)), check=False).flatten(-2)
    for planes in (None, _image_planes(camera)):
        kw = dict(needs_front=True, group=4, psd=True, planes=planes)
        full = _cached_view_moments(cache, T, factory, mu_C, 2, **kw)
        part = _cached_view_moments(cache, T, factory, mu_C, 2, cross=False, **kw)
        assert part[2] is None and full[2] is not None
        assert torch.equal(part[0], full[0]) and torch.equal(part[1], full[1])


@pytest.mark.parametrize("distortion", ["barrel", "none", "pincushion"])
def test_the_plane_maps_equal_the_marker_maps(camera, distortion):
    """The coordinate-plane forms of the projection, eq 8 and the ray slopes (the particle
    cache's fast path) give the marker-major maps' values; outside the projectable disc of a
    pincushion camera the projection is NaN there too."""
    from torchmimesis.camera import Camera
    from torchmimesis.marker_maps import _ray_planes, _spherical_planes, markers_to_ray, markers_to_spherical
    from torchmimesis.projection import _image_planes

    g = gen(4)
    G, S, k = 5, 7, 4
    x = torch.randn(G, S, k, 3, generator=g, dtype=F64) * torch.tensor([1.0, 1.0, 0.3], dtype=F64)
    x[..., 2] += 2.0                                                      # in front of the camera
    x[0, 0, 0] = torch.tensor([-1.0, 1e-9, 2.0], dtype=F64)               # a longitude at the cut
    r = float(camera.focal) * x[..., :2].norm(dim=-1) / x[..., 2]          # radii on the projection plane
    r_mid = float(r.median())
    # barrel: a strong wide angle; pincushion: the disc r <= 1 / (2 sqrt(kappa)) holds half the points
    kappa = {"barrel": -0.5 / r_mid ** 2, "none": 0.0, "pincushion": 0.25 / r_mid ** 2}[distortion]
    cam = Camera(camera.focal, camera.pixel_size, camera.center, kappa, camera.image_size)
    mu = x.mean(1)                                                        # [G, k, 3]
    P, M = x.permute(3, 0, 1, 2), mu.permute(2, 0, 1)                     # planes [3, G, S, k], [3, G, k]
    ref_uv = cam.project(x, check=False)                                  # [G, S, k, 2]
    got_uv = _image_planes(cam)(P, M).permute(1, 2, 3, 0)
    assert torch.equal(torch.isnan(got_uv), torch.isnan(ref_uv))
    if kappa > 0:
        assert 0 < int(torch.isnan(ref_uv[..., 0]).sum()) < r.numel()       # some points outside the disc
    ok = ~torch.isnan(ref_uv)
    torch.testing.assert_close(got_uv[ok], ref_uv[ok], rtol=1e-13, atol=1e-10)
    torch.testing.assert_close(_ray_planes(P, M).permute(1, 2, 3, 0).flatten(-2), markers_to_ray(x.flatten(-2)),
                               rtol=1e-14, atol=1e-14)
    lon_ref = markers_to_spherical(mu.flatten(-2)).unflatten(-1, (k, 3))[..., 1]     # [G, k]
    want = markers_to_spherical(x.flatten(-2), lon_ref[:, None, :])
    torch.testing.assert_close(_spherical_planes(P, M).permute(1, 2, 3, 0).flatten(-2), want, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("space", ["image", "ray", "spherical"])
def test_cached_moments_on_planes_equal_the_marker_major_map(humanoid, camera, space):
    """The particle cache's moments with the map on coordinate planes equal those of the same map
    given marker-major (every moving marker's particles moved and mapped as [G, S, 3k]), to
    round-off, for all Gaussians and for some rows."""
    from torchmimesis.cached_moments import _cached_view_moments
    from torchmimesis.marker_maps import _ray_planes, _spherical_planes, markers_to_ray, markers_to_spherical
    from torchmimesis.projection import _image_planes

    cart = symbols_to_cartesian(joint_symbols(humanoid, K=2, N=2, var=0.05, seed=5), humanoid, "unscented")
    cache = get_cache(cart)
    T = view(yaw=-0.4, dist=3.2)
    mu_C = cart.means.reshape(-1, 48).unflatten(-1, (16, 3)) @ T[:3, :3].T + T[:3, 3]
    if space == "image":
        def factory(mu):
            return lambda x: camera.project(x.unflatten(-1, (x.shape[-1] // 3, 3)), check=False).flatten(-2)
        planes, d = _image_planes(camera), 2
    elif space == "ray":
        def factory(mu):
            return markers_to_ray
        planes, d = _ray_planes, 2
    else:
        def factory(mu):
            ref = markers_to_spherical(mu).unflatten(-1, (mu.shape[-1] // 3, 3))[..., 1]
            return lambda x: markers_to_spherical(x, ref[:, None, :])
        planes, d = _spherical_planes, 3
    rows = torch.tensor([3, 0, 2])
    for r in (None, rows):
        mu = mu_C.flatten(-2) if r is None else mu_C.flatten(-2)[r]
        kw = dict(needs_front=space != "spherical", group=4, psd=True, rows=r)
        ref = _cached_view_moments(cache, T, factory, mu, d, **kw)
        got = _cached_view_moments(cache, T, factory, mu, d, planes=planes, **kw)
        for a, b in zip(got, ref):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max()))


def test_marker_split_finds_the_static_markers(humanoid):
    from torchmimesis.cached_moments import marker_split
    sym = joint_symbols(humanoid, K=1, N=2, var=0.05, seed=3)
    cache = get_cache(symbols_to_cartesian(sym, humanoid, "unscented"))
    moving, static = marker_split(cache.x_D)
    assert static.tolist() == sorted(humanoid.static_marker_indices.tolist())
    assert sorted(moving.tolist() + static.tolist()) == list(range(16))


def test_psd_projection_checked_by_cholesky_equals_the_eigenvalue_projection():
    from torchmimesis.cached_moments import psd_project_checked
    g = gen(5)
    A = torch.randn(40, 6, 6, generator=g, dtype=F64)
    S = A @ A.mT                                                          # positive definite
    S[::3] -= 2.0 * torch.eye(6, dtype=F64)                               # some indefinite
    B = torch.randn(5, 6, 2, generator=g, dtype=F64)
    S[:5] = B @ B.mT                                                      # singular PSD
    got = psd_project_checked(S)
    torch.testing.assert_close(got, _np_psd(S), rtol=1e-10, atol=1e-12)
    pd = torch.linalg.cholesky_ex(S)[1] == 0
    assert bool((got[pd] == S[pd]).all())                                 # accepted ones untouched
    assert float(torch.linalg.eigvalsh(got).min()) > -1e-10


@pytest.mark.parametrize("bad, err", [
    ("S", TypeError), (torch.zeros(3, 3, dtype=torch.int64), TypeError), (torch.zeros(2, 3, 4, dtype=F64), ValueError),
    (torch.full((2, 2), float("nan"), dtype=F64), ValueError), (torch.zeros(3, dtype=F64), ValueError)])
def test_psd_projection_refuses_bad_input(bad, err):
    from torchmimesis.cached_moments import psd_project_checked
    with pytest.raises(err, match="S"):
        psd_project_checked(bad)


@pytest.mark.parametrize("bad, err", [
    ([1.0], TypeError), (torch.zeros(2, 3, 48, dtype=torch.int32), TypeError), (torch.zeros(2, 48, dtype=F64), ValueError),
    (torch.zeros(2, 3, 47, dtype=F64), ValueError), (torch.zeros(0, 3, 48, dtype=F64), ValueError)])
def test_marker_split_refuses_bad_input(bad, err):
    from torchmimesis.cached_moments import marker_split
    with pytest.raises(err, match="x_D"):
        marker_split(bad)
