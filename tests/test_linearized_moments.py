"""The linearized view moments (linearized_moments.py): the closed-form per-marker Jacobians
against autograd of the marker maps they linearize, and the block-wise ``A Sigma A^T``,
``cross A^T`` against the dense product with ``A = blockdiag(A_1, ..., A_K)``.
"""
from types import SimpleNamespace

import pytest
import torch

from torchmimesis.camera import Camera, cartesian_to_spherical
from torchmimesis.linearized_moments import (_image_linearization, _linearized_moments, _moving_layout,
                                             _ray_linearization, _spherical_linearization)

F64 = torch.float64


def gen(seed):
    return torch.Generator().manual_seed(seed)


def points(n, seed, dtype=F64):
    """``[n, 3]`` camera-frame points in front of the camera."""
    x = torch.randn(n, 3, generator=gen(seed), dtype=F64) * torch.tensor([0.8, 0.8, 0.3], dtype=F64)
    x[:, 2] += 3.0
    return x.to(dtype)


def autograd_jacobians(f, p):
    """Per-point Jacobians of a point-wise map ``f [n, 3] -> [n, d]`` by autograd: ``[n, d, 3]``."""
    J = torch.autograd.functional.jacobian(lambda q: f(q).sum(0), p)     # [d, n, 3]
    return J.permute(1, 0, 2)


def on_planes(lin, p):
    """A plane linearization applied to ``p [n, 3]``: ``(y [n, d], P [n, d, 3])``."""
    y, P = lin(p.T.contiguous())
    return y.T, P.permute(2, 0, 1)


@pytest.mark.parametrize("distortion", ["barrel", "none", "pincushion"])
def test_image_linearization_is_the_projection_and_its_autograd_jacobian(camera, distortion):
    p = points(200, 1)
    r_mid = float((float(camera.focal) * p[:, :2].norm(dim=-1) / p[:, 2]).median())   # radii on the plane
    # barrel: a strong wide angle; pincushion: the projectable disc holds about half the points (its
    # edge, where the Jacobian is infinite, off the median point)
    kappa = {"barrel": -0.5 / r_mid ** 2, "none": 0.0, "pincushion": 0.24 / r_mid ** 2}[distortion]
    cam = Camera(camera.focal, camera.pixel_size, camera.center, kappa, camera.image_size)
    y, P = on_planes(_image_linearization(cam), p)
    ref = cam.project(p, check=False)
    good = torch.isfinite(ref).all(-1)
    assert 0 < int(good.sum()) and (kappa <= 0) == bool(good.all())
    assert torch.equal(torch.isnan(y[:, 0]), ~good)              # NaN exactly outside the projectable disc
    torch.testing.assert_close(y[good], ref[good], rtol=1e-13, atol=1e-10)
    J = autograd_jacobians(lambda q: cam.project(q, check=False), p[good])
    torch.testing.assert_close(P[good], J, rtol=1e-11, atol=1e-9)
    torch.testing.assert_close(P[good], cam.project_jacobian(p[good]), rtol=1e-12, atol=1e-10)


def test_ray_linearization_is_the_slopes_and_their_autograd_jacobian():
    p = points(100, 2)
    y, P = on_planes(_ray_linearization, p)
    slopes = lambda q: q[:, :2] / q[:, 2:]                      # noqa: E731
    torch.testing.assert_close(y, slopes(p), rtol=0, atol=0)
    torch.testing.assert_close(P, autograd_jacobians(slopes, p), rtol=1e-13, atol=1e-14)


def test_spherical_linearization_is_eq8_and_its_autograd_jacobian():
    p = points(100, 3)
    p[0, 0] = -1e-3                                              # near the longitude's cut
    p[0, 1] = 0.0
    y, P = on_planes(_spherical_linearization, p)
    torch.testing.assert_close(y, cartesian_to_spherical(p), rtol=1e-15, atol=1e-15)
    torch.testing.assert_close(P, autograd_jacobians(cartesian_to_spherical, p), rtol=1e-12, atol=1e-12)
    # finite differences as a second reference
    eps = 1e-6
    fd = torch.stack([(cartesian_to_spherical(p + eps * e) - cartesian_to_spherical(p - eps * e)) / (2 * eps)
                      for e in torch.eye(3, dtype=F64)], -1)
    torch.testing.assert_close(P[1:], fd[1:], rtol=1e-6, atol=1e-8)


def test_spherical_linearization_is_undefined_on_the_optical_axis_only():
    p = torch.tensor([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0]], dtype=F64)
    _, P = on_planes(_spherical_linearization, p)
    torch.testing.assert_close(P[0, 0], torch.tensor([0.0, 0.0, 1.0], dtype=F64))     # d rho: defined
    assert bool(torch.isnan(P[0, 1:, :2]).all()) and bool(torch.isfinite(P[1]).all())


def dense_blockdiag(A):
    """``A [G, K, d, 3]`` -> the dense ``[G, dK, 3K]`` block-diagonal matrix."""
    G, K, d, _ = A.shape
    out = torch.zeros(G, K * d, K * 3, dtype=A.dtype)
    for k in range(K):
        out[:, k * d:(k + 1) * d, k * 3:(k + 1) * 3] = A[:, k]
    return out


def moments(G, K, J, zero, seed, dtype=F64):
    """Random PSD ``Sigma [G, 3K, 3K]`` and ``cross [G, J, 3K]`` whose ``zero`` markers' rows and
    columns are exactly zero (as the static markers of a converted set)."""
    g = gen(seed)
    L = torch.randn(G, 3 * K + J, 3 * K + J, generator=g, dtype=F64)
    C = L @ L.mT / (3 * K + J)
    keep = torch.ones(3 * K + J, dtype=F64)
    for k in zero:
        keep[J + 3 * k:J + 3 * k + 3] = 0
    C = C * keep[:, None] * keep[None, :]
    return C[:, J:, J:].contiguous().to(dtype), C[:, :J, J:].contiguous().to(dtype)


@pytest.mark.parametrize("zero", [(), (0, 1, 2, 3), (0, 3, 4), tuple(range(6))], ids=["none", "run", "scattered", "all"])
@pytest.mark.parametrize("d", [2, 3])
def test_block_moments_equal_the_dense_sandwich(zero, d):
    G, K, J = 7, 6, 4
    Sigma, cross = moments(G, K, J, zero, seed=5)
    A = torch.randn(G, K, d, 3, generator=gen(6), dtype=F64)
    B = dense_blockdiag(A)
    S_y, c_y, finite = _linearized_moments(None, A.permute(1, 2, 3, 0).contiguous(), Sigma, cross)
    assert finite
    torch.testing.assert_close(S_y, B @ Sigma @ B.mT, rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(c_y, cross @ B.mT, rtol=1e-13, atol=1e-14)
    assert torch.equal(S_y, S_y.mT)                             # symmetric to the last bit
    for k in zero:                                               # the zero markers' rows: exact zeros
        assert bool((S_y[:, k * d:(k + 1) * d] == 0).all()) and bool((c_y[..., k * d:(k + 1) * d] == 0).all())


def test_block_moments_without_cross_covariances_and_in_float32():
    G, K = 5, 4
    Sigma, cross = moments(G, K, 3, (1,), seed=7)
    A = torch.randn(G, K, 2, 3, generator=gen(8), dtype=F64)
    B = dense_blockdiag(A)
    S_y, c_y, _ = _linearized_moments(None, A.permute(1, 2, 3, 0).contiguous(), Sigma, cross[:, :0])
    assert c_y.shape == (G, 0, 2 * K)
    torch.testing.assert_close(S_y, B @ Sigma @ B.mT, rtol=1e-13, atol=1e-14)
    S32, c32, _ = _linearized_moments(None, A.float().permute(1, 2, 3, 0).contiguous(), Sigma.float(), cross.float())
    assert S32.dtype == torch.float32
    torch.testing.assert_close(S32, (B @ Sigma @ B.mT).float(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(c32, (cross @ B.mT).float(), rtol=1e-5, atol=1e-5)


def test_non_finite_blocks_are_reported():
    Sigma, cross = moments(3, 2, 2, (), seed=9)
    Sigma[1, 4, 4] = float("inf")
    A = torch.randn(2, 2, 3, 3, generator=gen(10), dtype=F64)
    assert _linearized_moments(None, A, Sigma, cross)[2] is False


def test_the_moving_layout_is_kept_and_follows_the_covariances():
    Sigma, cross = moments(4, 5, 3, (0, 2), seed=11)
    sym = SimpleNamespace(covars=Sigma.clone(), cross_covars=cross.clone())
    lay = _moving_layout(sym, sym.covars, sym.cross_covars)
    assert lay[0].tolist() == [1, 3, 4]
    assert _moving_layout(sym, sym.covars, sym.cross_covars) is lay        # kept on the set
    A = torch.randn(5, 2, 3, 4, generator=gen(12), dtype=F64)
    before = _linearized_moments(sym, A, sym.covars, sym.cross_covars)[0]
    with torch.no_grad():
        sym.covars.mul_(2.0)                                              # in place: laid out again
    lay2 = _moving_layout(sym, sym.covars, sym.cross_covars)
    assert lay2 is not lay
    torch.testing.assert_close(_linearized_moments(sym, A, sym.covars, sym.cross_covars)[0], 2 * before)
    sym.cross_covars = cross[:, :, :].clone()
    sym.cross_covars[:, :, 0] = 1.0                                       # marker 0 moves now
    assert _moving_layout(sym, sym.covars, sym.cross_covars)[0].tolist() == [0, 1, 3, 4]
