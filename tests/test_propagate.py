"""Moment propagation of Gaussians through batched maps (propagate.py).

References are independent of the code under test: closed forms for affine maps and for the
polar map, big plain Monte Carlo runs, finite differences, sample moments of the particles.
"""
import math

import pytest
import torch
from hypothesis import given, settings, strategies as st

from torchmimesis import propagate as pg
from torchmimesis.propagate import (
    batched_jacobian, propagate_linearized, propagate_monte_carlo, propagate_unscented,
)

F64 = torch.float64


def gen(seed):
    return torch.Generator().manual_seed(seed)


def spd(G, J, scale, seed, dtype=F64):
    g = gen(seed)
    A = torch.randn(G, J, J, generator=g, dtype=dtype)
    return scale * (A @ A.mT / J + 0.2 * torch.eye(J, dtype=dtype))


def polar(x):
    """(r, a) -> (r cos a, r sin a): the classic map where linearization fails at large variance."""
    return torch.stack([x[..., 0] * torch.cos(x[..., 1]), x[..., 0] * torch.sin(x[..., 1])], -1)


def rel(a, b):
    return ((a - b).norm() / b.norm()).item()



# --------------------------------------------------------------------------------------------
# pure propagation
# --------------------------------------------------------------------------------------------

@settings(max_examples=15, deadline=None)
@given(G=st.integers(1, 4), J=st.integers(1, 6), D=st.integers(1, 7), seed=st.integers(0, 10_000),
       method=st.sampled_from(["jacobian", "monte_carlo", "unscented"]))
def test_affine_maps_are_exact_for_every_method(G, J, D, seed, method):
    g = gen(seed)
    A = torch.randn(D, J, generator=g, dtype=F64)
    b = torch.randn(D, generator=g, dtype=F64)
    m = torch.randn(G, J, generator=g, dtype=F64)
    C = spd(G, J, 0.5, seed + 1)
    f = lambda x: x @ A.T + b  # noqa: E731
    mu, Sigma, cross = pg.propagate(f, m, C, method, n_samples=J + 5, generator=gen(seed + 2))
    torch.testing.assert_close(mu, m @ A.T + b, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(Sigma, A @ C @ A.T, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(cross, C @ A.T, rtol=1e-9, atol=1e-10)   # Cov(theta, x) = Sigma A^T


def test_plain_monte_carlo_matches_the_sample_moments_closed_form():
    # without moment matching the estimator is eq 13-14 on the particles: for an affine map its
    # moments are A m_s + b, A S_s A^T with the particles' own sample moments (recomputed here).
    G, J, D, S = 3, 4, 5, 50
    A = torch.randn(D, J, generator=gen(0), dtype=F64)
    m = torch.randn(G, J, generator=gen(1), dtype=F64)
    C = spd(G, J, 1.0, 2)
    mu, Sigma, cross, (theta, y) = propagate_monte_carlo(lambda x: x @ A.T, m, C, S, gen(3), moment_match=False,
                                                         return_particles=True)
    ms = theta.mean(1)
    tc = theta - ms[:, None]
    Ss = tc.mT @ tc / S                                       # 1/nS as in eq 14
    torch.testing.assert_close(mu, ms @ A.T)
    torch.testing.assert_close(Sigma, A @ Ss @ A.T)
    torch.testing.assert_close(cross, Ss @ A.T)
    assert (ms - m).abs().max() > 1e-6                          # it really is plain sampling


def test_linearized_equals_monte_carlo_at_small_covariance():
    m = torch.tensor([[1.0, 0.3], [2.0, -1.0]], dtype=F64)
    C = spd(2, 2, 1e-4, 0)
    ref = propagate_monte_carlo(polar, m, C, 20_000, gen(0))
    lin = propagate_linearized(polar, m, C)
    for a, b in zip(lin, ref):
        assert rel(a, b) < 0.02


def test_unscented_beats_linearization_at_large_covariance_on_a_known_map():
    m = torch.tensor([[1.0, 0.3]], dtype=F64)
    C = torch.diag(torch.tensor([0.02, 0.5], dtype=F64))[None]
    # closed form for r ~ N(m_r, s_r), a ~ N(m_a, s_a) independent: E[cos a] = e^{-s_a/2} cos m_a
    e = math.exp(-0.25)
    true_mu = torch.tensor([[e * math.cos(0.3), e * math.sin(0.3)]], dtype=F64)
    ref_mu, ref_S, ref_c = propagate_monte_carlo(polar, m, C, 200_000, gen(1), moment_match=False)
    torch.testing.assert_close(ref_mu, true_mu, atol=5e-3, rtol=0)
    lin = propagate_linearized(polar, m, C)
    ut = propagate_unscented(polar, m, C)
    for k, ref in enumerate((ref_mu, ref_S, ref_c)):
        if k == 0:
            assert (ut[0] - true_mu).norm() < 0.5 * (lin[0] - true_mu).norm()
        assert (ut[k] - ref).norm() < (0.5 if k == 0 else 0.8) * (lin[k] - ref).norm()


def test_batched_jacobian_matches_finite_differences_and_falls_back_without_vmap():
    x = torch.randn(6, 3, generator=gen(0), dtype=F64)
    W = torch.randn(4, 3, generator=gen(1), dtype=F64)
    f = lambda z: torch.sin(z @ W.T) * z[:, :1]  # noqa: E731
    Jac = batched_jacobian(f, x)
    eps = 1e-6
    fd = torch.stack([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in torch.eye(3, dtype=F64)], -1)
    torch.testing.assert_close(Jac, fd, rtol=1e-6, atol=1e-8)

    class NoVmap(torch.autograd.Function):   # old-style Function: vmap (is_grads_batched) refuses it
        @staticmethod
        def forward(ctx, z):
            ctx.save_for_backward(z)
            return z ** 3

        @staticmethod
        def backward(ctx, g):
            (z,) = ctx.saved_tensors
            return 3 * z ** 2 * g

    Jac2 = batched_jacobian(NoVmap.apply, x)
    torch.testing.assert_close(Jac2, torch.diag_embed(3 * x ** 2))


def test_monte_carlo_is_seeded_chunk_independent_and_bounded():
    m = torch.randn(5, 2, generator=gen(0), dtype=F64)
    C = spd(5, 2, 0.1, 1)
    seen = []

    def f(x):
        seen.append(x.shape[0])
        return polar(x)
    a = propagate_monte_carlo(f, m, C, 300, gen(7), chunk_size=100)
    assert max(seen) <= 100
    seen.clear()
    b = propagate_monte_carlo(f, m, C, 300, gen(7), chunk_size=10_000)
    assert len(seen) == 1
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-14)
    c = propagate_monte_carlo(f, m, C, 300, gen(8))
    assert (c[0] - a[0]).abs().max() > 0


def test_unscented_sigma_points_and_weights():
    m = torch.randn(2, 3, generator=gen(0), dtype=F64)
    C = spd(2, 3, 1.0, 1)
    pts, wm, wc = pg.sigma_points(m, C, alpha=0.5, beta=2.0, kappa=1.0)
    assert pts.shape == (2, 7, 3)
    torch.testing.assert_close(wm.sum(), torch.tensor(1.0, dtype=F64))
    torch.testing.assert_close(torch.einsum("s,gsj->gj", wm, pts), m)
    d = pts - m[:, None]
    torch.testing.assert_close(torch.einsum("s,gsj,gsk->gjk", wc[1:], d[:, 1:], d[:, 1:]), C)


def test_psd_sqrt_handles_singular_covariances():
    v = torch.randn(2, 5, 1, generator=gen(0), dtype=F64)
    C = v @ v.mT                                  # rank 1
    L = pg.psd_sqrt(C)
    torch.testing.assert_close(L @ L.mT, C, atol=1e-12, rtol=1e-10)


# --------------------------------------------------------------------------------------------
# bad inputs of the pure functions
# --------------------------------------------------------------------------------------------

def test_bad_gaussian_shapes():
    m = torch.zeros(3, 2, dtype=F64)
    with pytest.raises(ValueError, match=r"covars must be \[G, J, J\]"):
        propagate_linearized(polar, m, torch.zeros(3, 3, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"means must be \[G, J\]"):
        propagate_unscented(polar, m[0], torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match="dtype and device"):
        propagate_monte_carlo(polar, m, torch.eye(2, dtype=torch.float32).expand(3, 2, 2), 10)
    with pytest.raises(ValueError, match="finite"):
        propagate_linearized(polar, m * float("nan"), torch.eye(2, dtype=F64).expand(3, 2, 2))


def test_bad_method_and_samples():
    m, C = torch.zeros(1, 2, dtype=F64), torch.eye(2, dtype=F64)[None]
    with pytest.raises(ValueError, match="method must be one of"):
        pg.propagate(polar, m, C, "taylor")
    with pytest.raises(ValueError, match="n_samples must be >= 2"):
        propagate_monte_carlo(polar, m, C, 1)
    with pytest.raises(ValueError, match="moment_match needs n_samples > J"):
        propagate_monte_carlo(polar, m, C, 2)
    with pytest.raises(ValueError, match="chunk_size"):
        propagate_monte_carlo(polar, m, C, 10, chunk_size=0)
    with pytest.raises(ValueError, match="alpha"):
        propagate_unscented(polar, m, C, alpha=0.0)
    with pytest.raises(ValueError, match="must map"):
        propagate_linearized(lambda x: x.sum(), m, C)


# ----------------------------------------------------------------------------- classes of bad input
def _gauss_entries():
    m, C = torch.zeros(2, 2, dtype=F64), torch.eye(2, dtype=F64).expand(2, 2, 2).clone()
    return m, C, {
        "propagate_linearized": lambda m, C: propagate_linearized(polar, m, C),
        "propagate_monte_carlo": lambda m, C: propagate_monte_carlo(polar, m, C, 10),
        "propagate_unscented": lambda m, C: propagate_unscented(polar, m, C),
        "propagate": lambda m, C: pg.propagate(polar, m, C, "jacobian"),
        "sample_gaussians": lambda m, C: pg.sample_gaussians(m, C, 10),
        "sigma_points": lambda m, C: pg.sigma_points(m, C),
    }


@pytest.mark.parametrize("entry", ["propagate_linearized", "propagate_monte_carlo", "propagate_unscented", "propagate",
                                   "sample_gaussians", "sigma_points"])
@pytest.mark.parametrize("which,kind,err", [
    ("means", "complex", TypeError), ("means", "int", TypeError), ("means", "list", TypeError),
    ("means", "nan", ValueError), ("covars", "complex", TypeError), ("covars", "int", TypeError),
    ("covars", "inf", ValueError), ("covars", "shape", ValueError),
])
def test_every_propagator_refuses_gaussians_of_the_wrong_kind(entry, which, kind, err):
    m, C, entries = _gauss_entries()
    x = m if which == "means" else C
    bad = {"complex": lambda: x.to(torch.complex128), "int": x.long, "list": x.tolist,
           "nan": lambda: torch.full_like(x, float("nan")), "inf": lambda: torch.full_like(x, float("inf")),
           "shape": lambda: x[..., :1]}[kind]()
    with pytest.raises(err, match="means|covars"):
        entries[entry](bad if which == "means" else m, bad if which == "covars" else C)


@pytest.mark.parametrize("call,err,msg", [
    (lambda m, C: pg.psd_sqrt(C.to(torch.complex128)), TypeError, "covars"),
    (lambda m, C: pg.psd_sqrt(C[..., :1, :]), ValueError, "square"),
    (lambda m, C: pg.batched_jacobian(polar, m.long()), TypeError, "x"),
    (lambda m, C: pg.batched_jacobian("f", m), TypeError, "f must be a callable"),
    (lambda m, C: pg.batched_jacobian(polar, m, chunk_size=0), ValueError, "chunk_size"),
    (lambda m, C: pg.weighted_moments(m[:, None].to(torch.complex128), m[:, None]), TypeError, "theta"),
    (lambda m, C: pg.weighted_moments(m[:, None], m[:, None, :0][:, :0]), ValueError, "share G and S"),
    (lambda m, C: pg.sample_gaussians(m, C, 10, generator=3), TypeError, "generator"),
    (lambda m, C: pg.sample_gaussians(m, C, 2.5), TypeError, "n_samples"),
    (lambda m, C: pg.sigma_points(m, C, alpha=float("nan")), ValueError, "alpha"),
    (lambda m, C: pg.sigma_points(m, C, beta=True), TypeError, "beta"),
    (lambda m, C: propagate_unscented(polar, m, C, chunk_size=0), ValueError, "chunk_size"),
    (lambda m, C: propagate_linearized(polar, m, C, chunk_size=1.5), TypeError, "chunk_size"),
    (lambda m, C: propagate_monte_carlo(polar, m, C, 10.0), TypeError, "n_samples"),
])
def test_propagation_helpers_refuse_bad_input(call, err, msg):
    m, C, _ = _gauss_entries()
    with pytest.raises(err, match=msg):
        call(m, C)


@pytest.mark.parametrize("entry", ["propagate_linearized", "propagate_monte_carlo", "propagate_unscented", "propagate"])
@pytest.mark.parametrize("kind", ["negative_definite", "indefinite", "asymmetric"])
def test_every_propagator_refuses_covariances_that_are_not_psd(entry, kind):
    """A negative variance would propagate into a negative-definite output covariance."""
    m, C, entries = _gauss_entries()
    C = {"negative_definite": -C, "indefinite": torch.diag(torch.tensor([1.0, -0.5], dtype=F64)).expand(2, 2, 2),
         "asymmetric": torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=F64).expand(2, 2, 2)}[kind]
    with pytest.raises(ValueError, match="covars must be (positive semi-definite|symmetric)"):
        entries[entry](m, C)
    # singular PSD covariances (zero-variance directions) are fine
    entries[entry](m, torch.zeros(2, 2, 2, dtype=F64))
