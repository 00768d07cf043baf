"""Bad inputs of the public kernels of torchmimesis.export_kernels: each raises a clear
TypeError or ValueError naming the kernel and the argument when called eagerly (before any
export), and the checks stay out of the scripted and exported graphs."""
import math

import pytest
import torch

from torchmimesis import export_kernels as ek

F64 = torch.float64


def _gauss(G=4, D=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    mu = torch.randn(G, D, generator=g, dtype=F64)
    X = torch.randn(G, D, D, generator=g, dtype=F64)
    S = X @ X.mT + torch.eye(D, dtype=F64)
    L = torch.linalg.cholesky(S)
    P = torch.cholesky_inverse(L)
    logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return mu, P, logdet


def _iu(D):
    iu = torch.triu_indices(D, D)
    return iu[0], iu[1]


def _nan(t):
    t = t.clone().contiguous()
    t.view(-1)[0] = float("nan")
    return t


def test_good_inputs_pass_and_match_the_direct_density():
    """The checked kernels still compute: the features' product equals the Gaussian log-density."""
    mu, P, logdet = _gauss()
    iu0, iu1 = _iu(3)
    x = torch.randn(5, 3, dtype=F64)
    Wq, centre = ek.quad_weights(mu, P, logdet, iu0, iu1, math.log(2 * math.pi))
    got = ek.features(x - centre, iu0, iu1) @ Wq
    r = x[:, None] - mu
    want = -0.5 * ((torch.einsum("rgd,gde->rge", r, P) * r).sum(-1) + logdet + 3 * math.log(2 * math.pi))
    assert torch.allclose(got, want, atol=1e-10)


@pytest.mark.parametrize("kernel, args, err, msg", [
    ("wrap_angle", lambda g: (torch.ones(3, dtype=torch.long),), TypeError, "wrap_angle: a must be"),
    ("quad_weights", lambda g: (g["mu"][0], g["P"], g["logdet"], *g["iu"], 1.8), ValueError, "quad_weights: mu must"),
    ("quad_weights", lambda g: (g["mu"], g["P"][:, :2], g["logdet"], *g["iu"], 1.8), ValueError, "P must have shape"),
    ("quad_weights", lambda g: (g["mu"], g["P"], g["logdet"][:2], *g["iu"], 1.8), ValueError, "logdet must have shape"),
    ("quad_weights", lambda g: (_nan(g["mu"]), g["P"], g["logdet"], *g["iu"], 1.8), ValueError, "mu contains NaN"),
    ("quad_weights", lambda g: (g["mu"], g["P"], g["logdet"], g["iu"][0].float(), g["iu"][1], 1.8), TypeError,
     "iu0 must be a 1-D int64"),
    ("quad_weights", lambda g: (g["mu"].int(), g["P"], g["logdet"], *g["iu"], 1.8), TypeError, "mu must be a float"),
    ("features", lambda g: (torch.ones(2, 4, dtype=F64), *g["iu"]), ValueError, "upper-triangle indices of D = 4"),
    ("features", lambda g: (_nan(torch.ones(2, 3, dtype=F64)), *g["iu"]), ValueError, "features: xc contains NaN"),
    ("residuals", lambda g: (g["x"], g["m"].float(), g["mu"][None], None), TypeError, "residuals: m must be a bool"),
    ("residuals", lambda g: (g["x"], g["m"], g["mu"][None, :, :2], None), ValueError, "mu must have shape"),
    ("residuals", lambda g: (g["x"], g["m"], g["mu"][None], torch.ones(2, dtype=torch.bool)), ValueError,
     "circular must have shape"),
    ("partial_embedded", lambda g: (_nan(g["x"]), g["m"], g["mu"][None], g["P"][None], g["logdet"][None], None, 1.8),
     ValueError, "partial_embedded: x contains NaN"),
    ("partial_embedded", lambda g: (g["x"], g["m"], g["mu"][None], g["P"][None], g["logdet"][None], None, 1.8, True),
     ValueError, "per_row needs one set"),
    ("partial_grouped", lambda g: (g["x"], g["m"][:, :2], g["mu"][None], g["P"][None], g["logdet"][None], None, 1.8),
     ValueError, "partial_grouped: m must have shape"),
    ("partial_grouped", lambda g: (g["x"], g["m"], g["mu"], g["P"], g["logdet"], None, 1.8), ValueError,
     "partial_grouped: mu must have shape"),
    ("partial_rows", lambda g: (g["x"], g["m"], g["mu"][None], g["P"][None], g["logdet"][None], None, "x"),
     TypeError, "log2pi"),
    ("partial_schur", lambda g: (g["x"].float(), g["m"], g["mu"], g["P"], g["logdet"], g["log_w"], None, None, 1.8,
                                 F64, 700.0), TypeError, "partial_schur: x must be float64"),
    ("partial_schur", lambda g: (g["x"], g["m"], g["mu"], g["P"], g["logdet"], g["log_w"][:1], None, None, 1.8,
                                 F64, 700.0), ValueError, "log_w must be"),
    ("partial_schur", lambda g: (g["x"], g["m"], g["mu"], g["P"], g["logdet"], g["log_w"], torch.zeros(2, 4, dtype=F64),
                                 None, 1.8, F64, 700.0), ValueError, "vis_w and vis_c must both"),
    ("partial_schur", lambda g: (g["x"], g["m"], g["mu"], _nan(g["P"]), g["logdet"], g["log_w"], None, None, 1.8,
                                 F64, 700.0), ValueError, "P contains NaN"),
    ("partial_schur_graph", lambda g: (g["x"], g["m"], g["mu"], g["P"], g["logdet"], g["log_w"], None, None, 1.8,
                                       F64, -1.0), ValueError, "cut"),
    ("fold_mixture", lambda g: (g["Wq"], g["log_w"][:, :, :1]), ValueError, "fold_mixture: log_w must be"),
    ("fold_mixture", lambda g: (g["Wq"][0], g["log_w"]), ValueError, "fold_mixture: Wq must have shape"),
    ("fold_mixture", lambda g: (g["Wq"], g["log_w"], torch.zeros(2, 3, dtype=F64), torch.zeros(4, dtype=F64)),
     ValueError, "must have G = 4"),
    ("mixture_block", lambda g: (g["xc"], None, g["W"][:-1], *g["iu"], 2, 80.0), ValueError,
     "mixture_block: W must have shape"),
    ("mixture_block", lambda g: (g["xc"], None, g["W"].float(), *g["iu"], 2, 80.0), TypeError, "W must have xc's dtype"),
    ("mixture_block", lambda g: (_nan(g["xc"]), None, g["W"], *g["iu"], 2, 80.0), ValueError, "xc contains NaN"),
    ("mixture_block", lambda g: (g["xc"], None, g["W"], *g["iu"], 0, 80.0), ValueError, "mixture_block: M"),
    ("mixture_blocks", lambda g: (g["xc"], torch.ones(1, 2, dtype=F64), g["W"], *g["iu"], 2, 80.0), ValueError,
     "extra must have xc's 5 rows"),
    ("mixture_blocks", lambda g: (g["xc"][0], None, g["W"], *g["iu"], 2, 80.0), ValueError,
     "mixture_blocks: xc must have shape"),
])
def test_kernels_reject_bad_inputs(kernel, args, err, msg):
    mu, P, logdet = _gauss()
    iu = _iu(3)
    x = torch.randn(5, 3, dtype=F64)
    m = torch.rand(5, 3, generator=torch.Generator().manual_seed(1)) > 0.4
    x = torch.where(m, x, torch.zeros_like(x))
    log_w = torch.log(torch.full((2, 1, 2), 0.5, dtype=F64))
    Wq, centre = ek.quad_weights(mu, P, logdet, *iu, math.log(2 * math.pi))
    g = {"mu": mu, "P": P, "logdet": logdet, "iu": iu, "x": x, "m": m, "log_w": log_w, "Wq": Wq,
         "W": ek.fold_mixture(Wq, log_w), "xc": x - centre}
    with pytest.raises(err, match=msg):
        getattr(ek, kernel)(*args(g))


def test_modules_reject_bad_inputs():
    mu, P, logdet = _gauss()
    with pytest.raises(ValueError, match="MaskedGaussians: P must have shape"):
        ek.MaskedGaussians(mu, P[:, :2, :2], logdet)
    with pytest.raises(ValueError, match="MaskedGaussians: logdet contains NaN"):
        ek.MaskedGaussians(mu, P, _nan(logdet))
    with pytest.raises(TypeError, match="MaskedGaussians: circular must be a bool"):
        ek.MaskedGaussians(mu, P, logdet, circular=torch.ones(3))
    gauss = ek.MaskedGaussians(mu, P, logdet)
    x = torch.randn(2, 3, dtype=F64)
    mask = torch.ones(2, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"MaskedGaussians.forward: x must have shape \[R, D\] or \[T, B, D\] with D = 3"):
        gauss(x[:, :2], mask[:, :2])
    with pytest.raises(TypeError, match="MaskedGaussians.forward: mask must be a bool"):
        gauss(x, mask.float())
    with pytest.raises(ValueError, match="x contains NaN or inf where mask is True"):
        gauss(_nan(x), mask)
    hidden = mask.clone()
    hidden[0, 0] = False
    gauss(torch.where(hidden, x, torch.full_like(x, float("nan"))), hidden)  # NaN where hidden is allowed
    lw = torch.log(torch.full((2, 1, 2), 0.5, dtype=F64))
    with pytest.raises(ValueError, match="MixtureEmissions: log_w must be"):
        ek.MixtureEmissions(gauss, lw[:1], None, F64)
    with pytest.raises(TypeError, match="MixtureEmissions: vis must be"):
        ek.MixtureEmissions(gauss, lw, torch.zeros(2, 1, 2, 1), F64)
    with pytest.raises(ValueError, match="vis log_hidden must have shape"):
        ek.MixtureEmissions(gauss, lw, (torch.zeros(2, 1, 2, 1, dtype=F64), torch.zeros(1, 1, 2, 1, dtype=F64)), F64)
    em = ek.MixtureEmissions(gauss, lw, None, F64)
    with pytest.raises(ValueError, match="MixtureEmissions.forward: x must have shape"):
        em(x[:, :2], mask[:, :2])
    with pytest.raises(ValueError, match="MixtureEmissions.forward: mask must have shape"):
        em(x, mask[:1])


def test_checks_stay_out_of_scripted_and_exported_graphs():
    """A scripted module compiles without the checks and an exported program holds no trace of
    them (its guards are torch's own)."""
    mu, P, logdet = _gauss()
    gauss = ek.MaskedGaussians(mu, P, logdet)
    em = ek.MixtureEmissions(gauss, torch.log(torch.full((2, 1, 2), 0.5, dtype=F64)), None, F64)
    x = torch.randn(4, 3, dtype=F64)
    mask = torch.rand(4, 3, generator=torch.Generator().manual_seed(0)) > 0.3
    want = em(x, mask)
    assert torch.allclose(torch.jit.script(em)(x, mask), want, atol=1e-10)
    ep = torch.export.export(em, (x, torch.ones_like(mask)))
    assert "kernel_check" not in str(ep.graph)
    assert torch.allclose(ep.module()(x, torch.ones_like(mask)), em(x, torch.ones_like(mask)), atol=1e-10)
