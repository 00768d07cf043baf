"""The bad-input catalogue: every public entry point against every class of bad input.

Each case is one call with one bad argument (the others good). The expected outcome is either
a ``ValueError`` / ``TypeError`` whose message names the argument, or, for an input that is
valid but unusual (an empty batch, a fully masked frame, a file with another extension), a
result checked against an independent reference (a closed form, NumPy, the same call on the
plain input). The classes:

- tensors: not a tensor, complex, integer / bool dtype, float16, wrong rank, wrong size,
  NaN, +-inf, empty (T = 0, B = 0, K = 0);
- sequence lengths: float, list of floats, bool, out of ``[1, T]``, wrong count;
- poses ``T_CD``: wrong last row, not orthonormal, a reflection, too few for the batch;
- scalar options: bool, NaN, inf, negative, out of range, unknown names, unknown options;
- files: missing, a folder, empty, truncated, random bytes, text, a pickled ``.pt``, another
  format behind a known extension, a checksum mismatch, missing keys, unreadable;
- URDF text with a DOCTYPE or ENTITY, at every entry point;
- the command line: exit status 2, one line on stderr naming the file or option, no
  traceback, no file left behind.
"""
from __future__ import annotations

import io
import json
import math
import os
import pickle
import struct
import subprocess
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import torchmimesis as tm
from torchmimesis import (Camera, GaussianMixtureHMM, GaussianScorer, Humanoid, Mimesis, MimesisConfig,
                          ProtoSymbols, cartesian_to_spherical, check_rigid, cholesky_safe,
                          condition_gaussian, convert_for_view, estimate_pose, gmm_component_log_prob,
                          gmm_log_prob, invert_transform, load_beh, load_motion_dir, matrix_to_pose,
                          observe, pose_to_matrix, position_error_mm, propagate_linearized,
                          propagate_monte_carlo, propagate_unscented, sequence_poses, symbols_to_cartesian,
                          symbols_to_image, symbols_to_spherical, symbols_transform, synthetic_motions,
                          transform_points, visibility, yaw_error_deg)

NAN, INF = float("nan"), float("inf")
ERR = (ValueError, TypeError)
F64 = torch.float64
ASSETS = Path(tm.__file__).resolve().parent / "assets"
ARM_URDF = Path(__file__).resolve().parent / "data" / "arm.urdf"


# ------------------------------------------------------------------------------ the fixture

def _rigid(yaw_deg=20.0, t=(0.1, -0.2, 3.0)):
    a = math.radians(yaw_deg)
    T = torch.eye(4, dtype=F64)
    T[:3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=F64)
    T[:3, 3] = torch.tensor(t, dtype=F64)
    return T


@pytest.fixture(scope="module")
def c(tmp_path_factory):
    """Small good inputs for every entry point: two joint-space symbols (3 states, 1 mixture,
    fitted on 20 frames of two synthetic motions), the bundled humanoid and camera, one
    observation of 12 frames from the paper's first view, a saved symbol file."""
    from torchmimesis.simulate import paper_views

    torch.manual_seed(0)
    h = Humanoid.default()
    cam = Camera.default()
    ds = synthetic_motions(seed=0, n_patterns=2, motions=["squat", "punch"])
    ds = {k: [v[:20] for v in vs] for k, vs in ds.items()}
    syms = ProtoSymbols.fit(ds, n_states=3, n_mix=1, n_iter=3, progress=False)
    T_CD = paper_views()[0]
    theta = ds["squat"][0][:12]
    uv, vis = observe(h, theta, T_CD, cam)
    mim = Mimesis(syms, h, cam)
    p_D = h.marker_positions(theta)
    p_C = transform_points(T_CD, p_D)
    # a small D = 3 model for the pure HMM / Gaussian functions
    g = torch.Generator().manual_seed(1)
    K, N, M, D = 2, 3, 2, 3
    A = torch.rand(K, N, D, D, generator=g, dtype=F64)
    small = SimpleNamespace(
        x=torch.randn(2, 5, D, generator=g, dtype=F64),
        mask=torch.ones(2, 5, D, dtype=torch.bool),
        weights=torch.full((K, N, M), 1.0 / M, dtype=F64),
        means=torch.randn(K, N, M, D, generator=g, dtype=F64),
        covars=(A @ A.mT + torch.eye(D, dtype=F64))[:, :, None].expand(K, N, M, D, D).contiguous(),
    )
    cart = mim.cartesian
    d = tmp_path_factory.mktemp("good")
    return SimpleNamespace(h=h, cam=cam, syms=syms, ds=ds, T_CD=T_CD, theta=theta, uv=uv, vis=vis, mim=mim,
                           p_D=p_D, p_C=p_C, small=small, cart=cart,
                           x=ds["squat"][0][None, :10].clone(), uv_ok=uv[vis],
                           beh=_write_beh(d / "m" / "squat1.beh", ds["squat"][0]),
                           file=syms.save(d / "s.safetensors"))


# ------------------------------------------------------------------------------ tensor classes

def _nan(v):
    v = v.clone()
    v.reshape(-1)[0] = NAN
    return v


def _inf(v):
    v = v.clone()
    v.reshape(-1)[0] = -INF
    return v


#: name -> mutation of a good real tensor into a bad one of that class
FLOAT_CLASSES = {
    "list": lambda v: v.tolist(),
    "numpy": lambda v: v.numpy(),
    "complex": lambda v: v.to(torch.complex128),
    "int64": lambda v: v.round().long(),
    "bool": lambda v: v != 0,
    "float16": lambda v: v.half(),
    "nan": _nan,
    "inf": _inf,
}

BOOL_CLASSES = {
    "list": lambda v: v.tolist(),
    "float": lambda v: v.double(),
    "int64": lambda v: v.long(),
    "shape": lambda v: v[..., :-1],
}

CASES: list = []  # (id, call(c) -> anything, match, check): see test_rejects


def reject(id_, call, match, check=None):
    """A case: ``call(c)`` raises ValueError/TypeError naming ``match``; or, when ``check`` is
    given, it may instead return a result that ``check(c, result)`` accepts. A bare name is
    matched as a whole word (``p`` must not match the ``p`` of "expected")."""
    import re
    if re.fullmatch(r"\w+", match):
        match = rf"\b{match}\b"
    CASES.append(pytest.param(call, match, check, id=id_))


def _close(a, b):
    """``a`` equals the reference ``b`` (tensors to 1e-3 relative, recursively)."""
    if isinstance(b, torch.Tensor):
        assert isinstance(a, torch.Tensor) and a.shape == b.shape
        if a.dtype == torch.bool or b.dtype == torch.bool or not b.is_floating_point():
            assert torch.equal(a, b)
        else:
            torch.testing.assert_close(a.double(), b.double(), rtol=1e-3, atol=1e-3, equal_nan=True)
    elif isinstance(b, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _close(x, y)
    elif isinstance(b, ProtoSymbols):
        _close(a.means, b.means)
        _close(a.covars, b.covars)
    elif isinstance(b, GaussianMixtureHMM):
        _close(a.means, b.means)
    elif isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-3, abs_tol=1e-3) or (math.isnan(a) and math.isnan(b))


def _has_nan(r):
    """Some value of the result is NaN or infinite (the non-finite input was not made finite)."""
    if isinstance(r, torch.Tensor):
        return bool((~torch.isfinite(r)).any()) if r.is_floating_point() else False
    if isinstance(r, (tuple, list)):
        return any(_has_nan(x) for x in r)
    return False


def tensor_arg(prefix, name, good, call, *, classes=FLOAT_CLASSES, skip=(), shapes=None, match=None,
               nan="reject"):
    """One case per class of bad tensor for argument ``name`` of one entry point.

    ``good(c)`` builds the good value, ``call(c, v)`` makes the call with ``v`` in its place,
    ``shapes`` adds ``{class: mutation}`` of the shape (wrong rank, wrong size). float16 may be
    refused, or accepted with the result of the same values in the good dtype (float16 to
    float64 is exact). ``nan="propagate"``: a pure function may instead return NaN for a NaN
    input (never a finite number made up); ``nan="false"``: a predicate may answer False."""
    muts = dict(classes)
    muts.update(shapes or {})
    for cls, mut in muts.items():
        if cls in skip:
            continue
        check = None
        if cls == "float16" and classes is FLOAT_CLASSES:
            check = (lambda good: lambda c, r: _close(r, call(c, good(c).half().to(good(c).dtype))))(good)
        elif cls in ("nan", "inf") and nan == "propagate":
            check = lambda c, r: _has_nan(r) or _pytest_fail("a non-finite input gave an all-finite result")
        elif cls in ("nan", "inf") and nan == "false":
            check = lambda c, r: (not bool(r.reshape(-1)[0])) or _pytest_fail("a NaN point was called visible")
        reject(f"{prefix}-{name}-{cls}", (lambda mut: lambda c: call(c, mut(good(c))))(mut), match or name, check)


def _pytest_fail(msg):
    pytest.fail(msg)


RANK0 = {"rank0": lambda v: v.reshape(-1)[0], "size": lambda v: v[..., :-1]}
FIXED = {"rank+1": lambda v: v[None], "rank-1": lambda v: v[0], "size": lambda v: v[..., :-1]}

# --- the camera
for meth, name, good in [("project", "p", lambda c: c.p_C), ("in_view", "p", lambda c: c.p_C),
                         ("project_jacobian", "p", lambda c: c.p_C),
                         ("backproject", "uv", lambda c: c.uv_ok), ("pixel_in_image", "uv", lambda c: c.uv_ok),
                         ("undistort_pixels", "uv", lambda c: c.uv_ok),
                         ("distort_pixels", "uv_ideal", lambda c: c.uv_ok)]:
    pred = meth in ("in_view", "pixel_in_image")
    tensor_arg(f"Camera.{meth}", name, good, (lambda meth: lambda c, v: getattr(c.cam, meth)(v))(meth),
               shapes=RANK0, skip=("bool",) if pred else (),
               nan="false" if pred else "reject" if meth in ("project", "backproject") else "propagate")
tensor_arg("cartesian_to_spherical", "p", lambda c: c.p_C, lambda c, v: cartesian_to_spherical(v), shapes=RANK0,
           nan="propagate")

# --- rigid transforms
tensor_arg("pose_to_matrix", "pose", lambda c: torch.tensor([0.1, 0.2, 3.0, 10.0, 5.0, 2.0], dtype=F64),
           lambda c, v: pose_to_matrix(v), shapes=RANK0)
for fn in (matrix_to_pose, invert_transform, check_rigid):
    tensor_arg(fn.__name__, "T", lambda c: c.T_CD, (lambda fn: lambda c, v: fn(v))(fn),
               shapes={"rank1": lambda v: v[0], "size": lambda v: v[:3]},
               nan="propagate" if fn is invert_transform else "reject")
tensor_arg("transform_points", "T", lambda c: c.T_CD, lambda c, v: transform_points(v, c.p_D),
           shapes={"size": lambda v: v[:3]}, skip=("bool",), nan="propagate")
tensor_arg("transform_points", "p", lambda c: c.p_D, lambda c, v: transform_points(c.T_CD, v), shapes=RANK0,
           nan="propagate")
# the error metrics read the NaN transforms of failed estimates (estimate_pose(on_invalid="nan")): NaN in, NaN out
def _at(i, j, value):
    def f(T):
        T = T.clone()
        T[i, j] = value
        return T
    return f


for fn, (i, j) in ((position_error_mm, (0, 3)), (yaw_error_deg, (0, 0))):  # an entry the metric reads
    bad = {"size": lambda v: v[:3], "nan": _at(i, j, NAN), "inf": _at(i, j, -INF)}
    tensor_arg(fn.__name__, "T_est", lambda c: c.T_CD, (lambda fn: lambda c, v: fn(v, c.T_CD))(fn),
               shapes=bad, nan="propagate")
    tensor_arg(fn.__name__, "T_true", lambda c: c.T_CD, (lambda fn: lambda c, v: fn(c.T_CD, v))(fn),
               shapes=bad, nan="propagate")

# --- the simulator
tensor_arg("observe", "joint_angles", lambda c: c.theta, lambda c, v: observe(c.h, v, c.T_CD, c.cam), shapes=FIXED)
tensor_arg("observe", "T_CD", lambda c: c.T_CD, lambda c, v: observe(c.h, c.theta, v, c.cam),
           shapes={"rank+1": lambda v: v[None], "size": lambda v: v[:3]})
tensor_arg("visibility", "p_D", lambda c: c.p_D, lambda c, v: visibility(v, c.T_CD, c.cam, humanoid=c.h),
           shapes=FIXED, nan="false")
tensor_arg("visibility", "T_CD", lambda c: c.T_CD, lambda c, v: visibility(c.p_D, v, c.cam, humanoid=c.h),
           shapes={"size": lambda v: v[:3]})

# --- the body
for meth in ("marker_positions", "marker_jacobian"):
    tensor_arg(f"Humanoid.{meth}", "theta", lambda c: c.theta, (lambda meth: lambda c, v: getattr(c.h, meth)(v))(meth),
               shapes={"size": lambda v: v[..., :-1], "rank0": lambda v: v.reshape(-1)[0]})

# --- Gaussian scoring
S = lambda c: c.small  # noqa: E731
tensor_arg("gmm_component_log_prob", "x", lambda c: S(c).x,
           lambda c, v: gmm_component_log_prob(v, S(c).means, S(c).covars), shapes=FIXED)
tensor_arg("gmm_component_log_prob", "means", lambda c: S(c).means,
           lambda c, v: gmm_component_log_prob(S(c).x, v, S(c).covars), shapes=FIXED)
tensor_arg("gmm_component_log_prob", "covars", lambda c: S(c).covars,
           lambda c, v: gmm_component_log_prob(S(c).x, S(c).means, v), shapes=FIXED)
tensor_arg("gmm_component_log_prob", "mask", lambda c: S(c).mask,
           lambda c, v: gmm_component_log_prob(S(c).x, S(c).means, S(c).covars, mask=v), classes=BOOL_CLASSES)
tensor_arg("gmm_log_prob", "weights", lambda c: S(c).weights,
           lambda c, v: gmm_log_prob(S(c).x, v, S(c).means, S(c).covars), shapes=FIXED)
tensor_arg("gmm_log_prob", "x", lambda c: S(c).x,
           lambda c, v: gmm_log_prob(v, S(c).weights, S(c).means, S(c).covars), shapes=FIXED)
tensor_arg("gmm_log_prob", "covars", lambda c: S(c).covars,
           lambda c, v: gmm_log_prob(S(c).x, S(c).weights, S(c).means, v), shapes=FIXED)
tensor_arg("gmm_log_prob", "mask", lambda c: S(c).mask,
           lambda c, v: gmm_log_prob(S(c).x, S(c).weights, S(c).means, S(c).covars, mask=v), classes=BOOL_CLASSES)
tensor_arg("cholesky_safe", "covars", lambda c: S(c).covars, lambda c, v: cholesky_safe(v),
           shapes={"rank1": lambda v: v[0, 0, 0, 0], "size": lambda v: v[..., :-1]})
tensor_arg("GaussianScorer", "means", lambda c: S(c).means, lambda c, v: GaussianScorer(v, S(c).covars),
           shapes={"size": lambda v: v[..., :-1]})
tensor_arg("GaussianScorer", "covars", lambda c: S(c).covars, lambda c, v: GaussianScorer(S(c).means, v),
           shapes={"size": lambda v: v[..., :-1]})
tensor_arg("GaussianScorer.forward", "x", lambda c: S(c).x,
           lambda c, v: GaussianScorer(S(c).means.reshape(-1, 3), S(c).covars.reshape(-1, 3, 3))(v, S(c).mask),
           shapes={"size": lambda v: v[..., :-1]})
_CG = lambda c: dict(mean_a=torch.zeros(2, dtype=F64), mean_b=torch.zeros(3, dtype=F64),  # noqa: E731
                     cov_ab=torch.full((2, 3), 0.1, dtype=F64), cov_bb=torch.eye(3, dtype=F64),
                     x_b=torch.ones(3, dtype=F64))
for arg in ("mean_a", "mean_b", "cov_ab", "cov_bb", "x_b"):
    tensor_arg("condition_gaussian", arg, (lambda arg: lambda c: _CG(c)[arg])(arg),
               (lambda arg: lambda c, v: condition_gaussian(**dict(_CG(c), **{arg: v})))(arg),
               shapes={"size": lambda v: v[..., :-1]}, nan="propagate" if arg != "cov_bb" else "reject",
               match={"mean_a": "mean_a|cov_ab", "mean_b": "mean_b|cov_bb"}.get(arg, arg))

# --- propagation
_F = lambda th: th[:, :2] * 2.0  # noqa: E731
for fn in (propagate_linearized, propagate_monte_carlo, propagate_unscented):
    kw = {"n_samples": 50} if fn is propagate_monte_carlo else {}
    tensor_arg(fn.__name__, "means", lambda c: torch.zeros(2, 3, dtype=F64),
               (lambda fn, kw: lambda c, v: fn(_F, v, torch.eye(3, dtype=F64).expand(2, 3, 3), **kw))(fn, kw),
               shapes=FIXED)
    tensor_arg(fn.__name__, "covars", lambda c: torch.eye(3, dtype=F64).expand(2, 3, 3).clone(),
               (lambda fn, kw: lambda c, v: fn(_F, torch.zeros(2, 3, dtype=F64), v, **kw))(fn, kw),
               shapes=FIXED)

# --- one HMM and the proto-symbols: scoring
_H = lambda c: c.syms.hmm(0)  # noqa: E731
for meth in ("log_likelihood", "viterbi"):
    tensor_arg(f"GaussianMixtureHMM.{meth}", "x", lambda c: c.x,
               (lambda meth: lambda c, v: getattr(_H(c), meth)(v))(meth), shapes=FIXED)
for meth in ("log_likelihood", "recognize", "viterbi", "generate", "log_emissions"):
    call = (lambda meth: lambda c, v: getattr(c.syms, meth)(v))(meth)
    tensor_arg(f"ProtoSymbols.{meth}", "x", lambda c: c.x, call, shapes=FIXED)
    if meth != "log_emissions":
        tensor_arg(f"ProtoSymbols.{meth}", "mask", lambda c: torch.ones_like(c.x, dtype=torch.bool),
                   (lambda meth: lambda c, v: getattr(c.syms, meth)(c.x, mask=v))(meth), classes=BOOL_CLASSES)

# --- sequence lengths
LENGTHS = {
    "float": (lambda T: torch.tensor([T * 0.5]), "lengths"),
    "float-list": (lambda T: [T * 0.5], "lengths"),
    "bool": (lambda T: torch.tensor([True]), "lengths"),
    "bool-list": (lambda T: [True], "lengths"),
    "complex": (lambda T: torch.tensor([T + 0j]), "lengths"),
    "zero": (lambda T: torch.tensor([0]), "lengths"),
    "negative": (lambda T: torch.tensor([-1]), "lengths"),
    "too-long": (lambda T: torch.tensor([T + 1]), "lengths"),
    "wrong-count": (lambda T: torch.tensor([T, T]), "lengths"),
    "2-d": (lambda T: torch.tensor([[T]]), "lengths"),
    "string": (lambda T: "3", "lengths"),
    "int": (lambda T: T, "lengths"),
}
for cls, (mk, m) in LENGTHS.items():
    for meth in ("log_likelihood", "recognize", "viterbi", "generate"):
        reject(f"ProtoSymbols.{meth}-lengths-{cls}",
               (lambda meth, mk: lambda c: getattr(c.syms, meth)(c.x, lengths=mk(c.x.shape[1])))(meth, mk), m)
    reject(f"GaussianMixtureHMM.log_likelihood-lengths-{cls}",
           (lambda mk: lambda c: _H(c).log_likelihood(c.x, lengths=mk(c.x.shape[1])))(mk), m)
    reject(f"Mimesis.imitate_batch-lengths-{cls}",
           (lambda mk: lambda c: c.mim.imitate_batch(c.uv[None], c.vis[None], lengths=mk(c.uv.shape[0])))(mk), m)

# --- the proto-symbols: construction and validation of the parameters
_P = lambda c: {k: getattr(c.syms, k).clone() for k in ("startprob", "transmat", "weights", "means", "covars")}  # noqa


def _with(c, **kw):
    p = _P(c)
    p.update(kw)
    return ProtoSymbols(p["startprob"], p["transmat"], p["weights"], p["means"], p["covars"],
                        names=kw.pop("names", c.syms.names))


for arg in ("startprob", "transmat", "weights", "means", "covars"):
    tensor_arg("ProtoSymbols", arg, (lambda arg: lambda c: getattr(c.syms, arg).clone())(arg),
               (lambda arg: lambda c, v: _with(c, **{arg: v}))(arg),
               shapes={"size": lambda v: v[..., :-1], "rank+1": lambda v: v[None]},
               match=r"means|covars" if arg == "means" else arg)


def _covars_bad(kind):
    def f(c):
        cov = c.syms.covars.clone()
        if kind == "non-symmetric":
            cov[0, 0, 0, 0, 1] += 0.5
        elif kind == "negative-definite":
            cov = -cov
        elif kind == "zero":
            cov[0, 0, 0] = 0.0
        elif kind == "indefinite":
            cov[0, 0, 0, 0, 0] = -1.0
        return _with(c, covars=cov)
    return f


for kind in ("non-symmetric", "negative-definite", "zero", "indefinite"):
    reject(f"ProtoSymbols-covars-{kind}", _covars_bad(kind), "covars")
reject("ProtoSymbols-startprob-not-summing-to-1", lambda c: _with(c, startprob=c.syms.startprob * 0.5), "startprob")
reject("ProtoSymbols-transmat-negative", lambda c: _with(c, transmat=c.syms.transmat - 0.1), "transmat")
reject("ProtoSymbols-weights-nan", lambda c: _with(c, weights=_nan(c.syms.weights)), "weights")
reject("ProtoSymbols-K0", lambda c: _with(c, **{k: v[:0] for k, v in _P(c).items()}, names=[]), r"K|symbol|means")
reject("ProtoSymbols-names-count", lambda c: _with(c, names=["a"]), "names")
reject("ProtoSymbols-names-duplicate", lambda c: _with(c, names=["a", "a"]), "names")
reject("ProtoSymbols-names-string", lambda c: _with(c, names="ab"), "names")
reject("ProtoSymbols-space-unknown", lambda c: ProtoSymbols(*_P(c).values(), names=c.syms.names, space="bogus"),
       "space")
reject("ProtoSymbols-meta-not-json", lambda c: ProtoSymbols(*_P(c).values(), names=c.syms.names, meta={"a": object()}),
       "meta")
reject("ProtoSymbols-means-float16-all", lambda c: ProtoSymbols(*[v.half() for v in _P(c).values()],
                                                                names=c.syms.names), r"means|dtype|float")

# --- the proto-symbols: training
_D = lambda c: {k: [s.clone() for s in v] for k, v in c.ds.items()}  # noqa: E731


def _fit(c, data=None, **kw):
    kw = dict(dict(n_states=3, n_mix=1, n_iter=2, progress=False), **kw)
    return ProtoSymbols.fit(_D(c) if data is None else data, **kw)


def _seq(mut):
    def f(c):
        d = _D(c)
        d["squat"][0] = mut(d["squat"][0])
        return _fit(c, d)
    return f


for cls, mut in dict(FLOAT_CLASSES, **{"rank3": lambda v: v[None], "rank1": lambda v: v[0],
                                       "D-mismatch": lambda v: v[:, :-1], "T0": lambda v: v[:0]}).items():
    reject(f"ProtoSymbols.fit-dataset-{cls}", _seq(mut), "dataset")
reject("ProtoSymbols.fit-dataset-list", lambda c: _fit(c, list(c.ds.values())), "dataset")
reject("ProtoSymbols.fit-dataset-empty", lambda c: _fit(c, {}), "dataset")
reject("ProtoSymbols.fit-dataset-empty-class", lambda c: _fit(c, {"a": [], "b": c.ds["punch"]}), "dataset")
reject("ProtoSymbols.fit-dataset-too-short", lambda c: _fit(c, {"a": [c.ds["squat"][0][:2]]}), r"dataset|frames")
reject("ProtoSymbols.fit-dataset-huge-values", lambda c: _fit(c, {k: [s * 1e170 for s in v] for k, v in c.ds.items()}),
       r"dataset|finite|large|scale")
BAD_OPTS = {
    "n_states": [0, -1, 2.5, True, "3", None],
    "n_mix": [0, -2, 1.5, True, "2", None],
    "n_iter": [-1, 2.5, True, "5"],
    "tol": [-1.0, NAN, INF, True, "x"],
    "reg_covar": [0.0, -0.5, NAN, INF, True, "1e-3"],
    "topology": ["bogus", 3, None],
    "max_jump": [0, -1, 1.5, True],
    "seed": [-1, 1.5, True, "0"],
    "dtype": [torch.int64, torch.float16, "float64", torch.complex128],
}
for opt, values in BAD_OPTS.items():
    for v in values:
        reject(f"ProtoSymbols.fit-{opt}-{v!r}", (lambda opt, v: lambda c: _fit(c, **{opt: v}))(opt, v), opt)
for opt, values in {"n_states": [0, 2.5, True], "n_mix": [0, True, 1.5], "dim": [0, -1, True, 2.0],
                    "topology": ["bogus"], "max_jump": [0, True], "dtype": [torch.int64, torch.float16]}.items():
    for v in values:
        kw = dict(dict(n_states=3, n_mix=1, dim=3), **{opt: v})
        reject(f"GaussianMixtureHMM-{opt}-{v!r}", (lambda kw: lambda c: GaussianMixtureHMM(**kw))(kw), opt)
_G = lambda: GaussianMixtureHMM(2, 1, 3)  # noqa: E731
_Q = [torch.randn(10, 3, dtype=F64, generator=torch.Generator().manual_seed(0))]
for opt, v in [("update", "xyz"), ("update", ""), ("update", 3), ("reg_covar", 0.0), ("reg_covar", -1.0),
               ("reg_covar", NAN), ("n_iter", -1), ("tol", NAN), ("n_iter", True)]:
    reject(f"GaussianMixtureHMM.fit-{opt}-{v!r}", (lambda opt, v: lambda c: _G().fit(_Q, progress=False, **{opt: v}))(opt, v),
           opt)
for cls, mut in FLOAT_CLASSES.items():
    if cls in ("list", "numpy"):
        continue
    reject(f"GaussianMixtureHMM.fit-sequences-{cls}",
           (lambda mut: lambda c: _G().fit([mut(_Q[0])], progress=False))(mut), "sequences")

# --- the proto-symbols: generation
for v in (0, -1, 1.5, True, "3", None):
    reject(f"ProtoSymbols.sample-n_frames-{v!r}", (lambda v: lambda c: c.syms.sample(0, v))(v), "n_frames")
for v in ("bogus", 5, -1, 1.5, True, [0, 1]):
    reject(f"ProtoSymbols.sample-symbol-{v!r}", (lambda v: lambda c: c.syms.sample(v, 5))(v), r"symbol")
reject("ProtoSymbols.sample-emit-bogus", lambda c: c.syms.sample(0, 5, emit="bogus"), "emit")
reject("ProtoSymbols.sample-generator-bogus", lambda c: c.syms.sample(0, 5, generator=3), "generator")
reject("ProtoSymbols.generate-method-bogus", lambda c: c.syms.generate(c.x, method="bogus"), "method")
for meth in ("log_likelihood", "recognize", "generate", "viterbi"):
    reject(f"ProtoSymbols.{meth}-missing-bogus", (lambda meth: lambda c: getattr(c.syms, meth)(c.x, missing="bogus"))(meth),
           "missing")
reject("ProtoSymbols.viterbi-symbol-out-of-range", lambda c: c.syms.viterbi(c.x, symbol=7), "symbol")
reject("ProtoSymbols.viterbi-symbol-float", lambda c: c.syms.viterbi(c.x, symbol=torch.tensor([0.0])), "symbol")
reject("ProtoSymbols.hmm-unknown", lambda c: c.syms.hmm("bogus"), r"symbol|bogus")
reject("ProtoSymbols.hmm-index", lambda c: c.syms.hmm(9), "symbol")
reject("ProtoSymbols.x-D-mismatch", lambda c: c.syms.log_likelihood(c.x[..., :5]), r"\bx\b|D")

# --- the conversions
reject("symbols_to_cartesian-symbols-not-symbols", lambda c: symbols_to_cartesian("s", c.h), "symbols|ProtoSymbols")
reject("symbols_to_cartesian-method-bogus", lambda c: symbols_to_cartesian(c.syms, c.h, method="bogus"), "method")
reject("symbols_to_cartesian-n_samples-0", lambda c: symbols_to_cartesian(c.syms, c.h, method="monte_carlo",
                                                                           n_samples=0), "n_samples")
reject("symbols_to_cartesian-noise_m-negative", lambda c: symbols_to_cartesian(c.syms, c.h, noise_m=-1.0), "noise_m")
reject("symbols_to_cartesian-noise_m-nan", lambda c: symbols_to_cartesian(c.syms, c.h, noise_m=NAN), "noise_m")
reject("symbols_to_cartesian-wrong-space", lambda c: symbols_to_cartesian(c.cart, c.h), r"symbols|space")
reject("symbols_to_cartesian-humanoid-bogus", lambda c: symbols_to_cartesian(c.syms, "h"), "humanoid")
tensor_arg("symbols_transform", "T_CD", lambda c: c.T_CD, lambda c, v: symbols_transform(c.cart, v),
           shapes={"size": lambda v: v[:3], "rank+1": lambda v: v[None]})
tensor_arg("convert_for_view", "T_CD", lambda c: c.T_CD, lambda c, v: convert_for_view(c.cart, v, c.cam),
           shapes={"size": lambda v: v[:3]})
reject("convert_for_view-space-bogus", lambda c: convert_for_view(c.cart, c.T_CD, c.cam, space="bogus"), "space")
reject("convert_for_view-no-camera", lambda c: convert_for_view(c.cart, c.T_CD, None), "camera")
reject("symbols_transform-joint-space", lambda c: symbols_transform(c.syms, c.T_CD), r"symbols|space")

# --- poses T_CD: not rigid
BAD_RIGID = {
    "last-row": lambda T: torch.cat([T[:3], torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=T.dtype)]),
    "scaled": lambda T: torch.cat([torch.cat([2 * T[:3, :3], T[:3, 3:]], 1), T[3:]]),
    "reflection": lambda T: T @ torch.diag(torch.tensor([-1.0, 1, 1, 1], dtype=T.dtype)),
    "shear": lambda T: T + torch.tensor([[0, 0.3, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], dtype=T.dtype),
    "zeros": lambda T: torch.zeros_like(T),
}
for kind, mut in BAD_RIGID.items():
    reject(f"observe-T_CD-{kind}", (lambda mut: lambda c: observe(c.h, c.theta, mut(c.T_CD), c.cam))(mut), "T_CD")
    reject(f"visibility-T_CD-{kind}", (lambda mut: lambda c: visibility(c.p_D, mut(c.T_CD), c.cam, humanoid=c.h))(mut),
           "T_CD")
    reject(f"check_rigid-{kind}", (lambda mut: lambda c: check_rigid(mut(c.T_CD)))(mut), r"\bT\b")
    reject(f"matrix_to_pose-{kind}", (lambda mut: lambda c: matrix_to_pose(mut(c.T_CD)))(mut), r"\bT\b")
    reject(f"symbols_transform-T_CD-{kind}", (lambda mut: lambda c: symbols_transform(c.cart, mut(c.T_CD)))(mut), "T_CD")
    reject(f"Mimesis.imitate_batch-T_CD-{kind}",
           (lambda mut: lambda c: c.mim.imitate_batch([c.uv], [c.vis], T_CD=mut(c.T_CD)[None]))(mut), "T_CD")
reject("Mimesis.imitate_batch-T_CD-too-few",
       lambda c: c.mim.imitate_batch([c.uv, c.uv], [c.vis, c.vis], T_CD=c.T_CD[None]), "T_CD")
reject("Mimesis.imitate_batch-T_CD-too-many",
       lambda c: c.mim.imitate_batch([c.uv], [c.vis], T_CD=torch.stack([c.T_CD, c.T_CD])), "T_CD")
reject("Mimesis.imitate_batch-T_CD-not-tensor", lambda c: c.mim.imitate_batch([c.uv], [c.vis], T_CD=[c.T_CD.tolist()]),
       "T_CD")
reject("Mimesis.imitate_batch-T_CD-3x4", lambda c: c.mim.imitate_batch([c.uv], [c.vis], T_CD=c.T_CD[None, :3]), "T_CD")
reject("Mimesis.imitate_batch-T_CD-nan", lambda c: c.mim.imitate_batch([c.uv], [c.vis], T_CD=_nan(c.T_CD)[None]),
       "T_CD")
reject("Mimesis.imitate_batch-T_CD-complex",
       lambda c: c.mim.imitate_batch([c.uv], [c.vis], T_CD=c.T_CD[None].to(torch.complex128)), "T_CD")
reject("Mimesis.imitate_batch-T_CD-int", lambda c: c.mim.imitate_batch([c.uv], [c.vis], T_CD=c.T_CD[None].long()),
       "T_CD")

# --- pose estimation
tensor_arg("estimate_pose", "uv", lambda c: c.uv, lambda c, v: estimate_pose(v, c.vis, c.h, c.cam),
           shapes={"size": lambda v: v[..., :1], "markers": lambda v: v[:, :5], "rank1": lambda v: v[0, 0]})
tensor_arg("estimate_pose", "visible", lambda c: c.vis, lambda c, v: estimate_pose(c.uv, v, c.h, c.cam),
           classes=BOOL_CLASSES)
for opt, values in {"method": ["bogus", None, 1], "reduce": ["bogus", None], "on_invalid": ["bogus", None],
                    "omega": [0.0, 2.0, -1.0, NAN, INF, True, "1.2"], "sor_tol": [-1.0, NAN, True],
                    "max_sweeps": [0, -1, 1.5, True], "lm_iterations": [-1, 1.5, True, NAN],
                    "return_info": ["yes", 1]}.items():
    for v in values:
        reject(f"estimate_pose-{opt}-{v!r}", (lambda opt, v: lambda c: estimate_pose(c.uv, c.vis, c.h, c.cam,
                                                                                     **{opt: v}))(opt, v), opt)
reject("estimate_pose-camera-bogus", lambda c: estimate_pose(c.uv, c.vis, c.h, "cam"), "camera")
reject("estimate_pose-camera-float32", lambda c: estimate_pose(c.uv, c.vis, c.h, c.cam.to(dtype=torch.float32)),
       r"uv|camera|dtype")
reject("estimate_pose-no-static-visible",
       lambda c: estimate_pose(c.uv, c.vis & False, c.h, c.cam), r"visible|static|frames")
reject("estimate_pose-T0-sequence", lambda c: estimate_pose(c.uv[:0], c.vis[:0], c.h, c.cam, reduce="sequence"),
       r"uv|frame|empty")
tensor_arg("sequence_poses", "uv", lambda c: c.uv, lambda c, v: sequence_poses([v], [c.vis], c.h, c.cam),
           shapes={"size": lambda v: v[..., :1], "rank1": lambda v: v[0]})
tensor_arg("sequence_poses", "visible", lambda c: c.vis, lambda c, v: sequence_poses([c.uv], [v], c.h, c.cam),
           classes=BOOL_CLASSES)
reject("sequence_poses-method-bogus", lambda c: sequence_poses([c.uv], [c.vis], c.h, c.cam, method="bogus"), "method")
reject("sequence_poses-count-mismatch", lambda c: sequence_poses([c.uv, c.uv], [c.vis], c.h, c.cam), r"uv|visible")
reject("sequence_poses-empty-list", lambda c: sequence_poses([], [], c.h, c.cam), r"uv|empty")

# --- the recognizer: imitate
tensor_arg("Mimesis.imitate", "uv", lambda c: c.uv, lambda c, v: c.mim.imitate(v, c.vis),
           shapes={"size": lambda v: v[..., :1], "markers": lambda v: v[:, :5], "rank+1": lambda v: v[None],
                   "rank-1": lambda v: v[0]})
tensor_arg("Mimesis.imitate", "visible", lambda c: c.vis, lambda c, v: c.mim.imitate(c.uv, v), classes=BOOL_CLASSES)
reject("Mimesis.imitate-T0", lambda c: c.mim.imitate(c.uv[:0], c.vis[:0]), r"uv|frame")
reject("Mimesis.imitate-all-hidden", lambda c: c.mim.imitate(c.uv, c.vis & False), r"visible|hidden")
reject("Mimesis.imitate-strategy-bogus", lambda c: c.mim.imitate(c.uv, c.vis, strategy="bogus"), "strategy")
reject("Mimesis.imitate-strategy-int", lambda c: c.mim.imitate(c.uv, c.vis, strategy=1), "strategy")
reject("Mimesis.imitate-uv-far-outside", lambda c: c.mim.imitate(c.uv * 100, c.vis), r"uv|camera|image")
tensor_arg("Mimesis.imitate_batch", "uv", lambda c: c.uv[None], lambda c, v: c.mim.imitate_batch(v, c.vis[None]),
           shapes={"size": lambda v: v[..., :1], "rank-1": lambda v: v[0, 0]})
reject("Mimesis.imitate_batch-B0", lambda c: c.mim.imitate_batch(c.uv[:0][None][:0], c.vis[None][:0]),
       r"uv|empty|sequence")
reject("Mimesis.imitate_batch-empty-lists", lambda c: c.mim.imitate_batch([], []), r"uv|empty")
reject("Mimesis.imitate_batch-list-count", lambda c: c.mim.imitate_batch([c.uv, c.uv], [c.vis]), r"uv|visible")
reject("Mimesis.imitate_batch-visible-shape", lambda c: c.mim.imitate_batch(c.uv[None], c.vis[None, :, :5]),
       "visible")
reject("Mimesis.imitate_batch-not-list", lambda c: c.mim.imitate_batch(3, 4), r"uv")

# --- the recognizer: options
MIM_OPTS = {
    "strategy": ["bogus", 1, None],
    "noise_px": [-1.0, NAN, INF, True, "1"],
    "conversion": ["bogus", None],
    "n_particles": [0, -1, 2.5, True],
    "smoothing": [-1.0, NAN, INF, True, "0"],
    "pose_method": ["bogus", None],
    "missing": ["bogus", None],
    "cache_size": [0, -1, 1.5, True],
    "cache_resolution": [(0, 0), (-1, 1), (NAN, 1), (INF, 1), 5, (1, 2, 3), (True, 1), "ab"],
    "min_noise_px": [0.0, -1.0, NAN, INF, True],
    "pose_hypotheses": [1, "yes", None],
    "mirror_screen_stride": [-1, 1.5, True],
    "visibility_evidence": [1, "no"],
    "visibility_samples": [0, -1, True, 1.5],
    "visibility_resolution": [(0, 0), (-1, 1), (NAN, 1), 3],
    "seed": [-1, 1.5, True, "0"],
    "progress": [1, "no"],
}
for opt, values in MIM_OPTS.items():
    for v in values:
        reject(f"Mimesis-{opt}-{v!r}", (lambda opt, v: lambda c: Mimesis(c.syms, c.h, c.cam, **{opt: v}))(opt, v), opt)
        reject(f"MimesisConfig-{opt}-{v!r}", (lambda opt, v: lambda c: MimesisConfig(**{opt: v}))(opt, v), opt)


def _finite_imitation(c, r):
    assert torch.isfinite(r.joint_angles).all() and torch.isfinite(r.scores).all() and r.label in c.syms.names


# extreme but finite options: a finite imitation, or refused at once naming the option
for opt, v in [("noise_px", 1e200), ("min_noise_px", 1e200), ("noise_px", 1e-300), ("smoothing", 1e308),
               ("smoothing", 1e-300), ("cache_resolution", (1e-300, 1e-300)), ("cache_resolution", (1e300, 1e300)),
               ("visibility_resolution", (1e300, 1e300)), ("n_particles", 1), ("visibility_samples", 1),
               ("mirror_screen_stride", 10 ** 9), ("cache_size", 1)]:
    reject(f"Mimesis.imitate-{opt}-{v!r}",
           (lambda opt, v: lambda c: Mimesis(c.syms, c.h, c.cam, **{opt: v}).imitate(c.uv, c.vis))(opt, v), opt,
           check=_finite_imitation)
for opt in ("recognition_noise_px", "pose_refinement", "visibility_weight", "bogus"):
    reject(f"Mimesis-unknown-option-{opt}", (lambda opt: lambda c: Mimesis(c.syms, c.h, c.cam, **{opt: 1.0}))(opt), opt)
reject("Mimesis-config-not-config", lambda c: Mimesis(c.syms, c.h, c.cam, config={"noise_px": 1.0}), "config")
reject("Mimesis-symbols-not-symbols", lambda c: Mimesis("s", c.h, c.cam), "symbols")
reject("Mimesis-symbols-wrong-dim", lambda c: Mimesis(ProtoSymbols(*_P(c).values(), names=c.syms.names).hmm(0), c.h,
                                                      c.cam), "symbols")
reject("Mimesis-symbols-K0", lambda c: Mimesis(_k0(c), c.h, c.cam), r"symbols|K")
reject("Mimesis-symbols-image-space", lambda c: Mimesis(convert_for_view(c.cart, c.T_CD, c.cam), c.h, c.cam),
       r"symbols|space")
reject("Mimesis-humanoid-bogus", lambda c: Mimesis(c.syms, "h", c.cam), "humanoid")
reject("Mimesis-camera-bogus", lambda c: Mimesis(c.syms, c.h, "cam"), "camera")


def _k0(c):
    """Zero symbols: rejected at construction, or a Mimesis over none is rejected."""
    p = {k: v[:0] for k, v in _P(c).items()}
    return ProtoSymbols(*p.values(), names=[])


# --- observe's scalar options
for v in (-1.0, NAN, INF, True, "1"):
    reject(f"observe-noise_px-{v!r}", (lambda v: lambda c: observe(c.h, c.theta, c.T_CD, c.cam, noise_px=v))(v), "noise_px")
reject("observe-humanoid-bogus", lambda c: observe("h", c.theta, c.T_CD, c.cam), "humanoid")
reject("observe-camera-bogus", lambda c: observe(c.h, c.theta, c.T_CD, "cam"), "camera")
reject("observe-occlusion-str", lambda c: observe(c.h, c.theta, c.T_CD, c.cam, occlusion="no"), "occlusion")
reject("observe-generator-bogus", lambda c: observe(c.h, c.theta, c.T_CD, c.cam, noise_px=1.0, generator=3), "generator")

# --- the camera's construction
_CAM = dict(focal=0.9e-3, pixel_size=(5e-6, 5e-6), center=(319.5, 239.5), kappa=-1.8e5, image_size=(640, 480))
for opt, values in {"focal": [0.0, -1.0, NAN, INF, "f", True, (1, 2), 1j],
                    "pixel_size": [0.0, -1e-6, (NAN, 1e-6), (1e-6,), (1e-6, 1e-6, 1e-6), "p", 1j],
                    "center": [(NAN, 1), (INF, 1), (1,), "c", (1j, 1)],
                    "kappa": [NAN, INF, (1, 2), "k", 1j],
                    "image_size": [(0, 480), (-640, 480), (640.5, 480), 640, (640,), "640x480", (True, 480), None],
                    "dtype": [torch.int64, torch.complex128, "float64"]}.items():
    for v in values:
        reject(f"Camera-{opt}-{v!r}", (lambda opt, v: lambda c: Camera(**dict(_CAM, **{opt: v})))(opt, v), opt)
for meth in ("default",):
    for v in (torch.int64, torch.bool, "x"):
        reject(f"Camera.{meth}-dtype-{v!r}", (lambda v: lambda c: Camera.default(dtype=v))(v), "dtype")
        reject(f"Humanoid.{meth}-dtype-{v!r}", (lambda v: lambda c: Humanoid.default(dtype=v))(v), "dtype")
reject("Camera.default-device-bogus", lambda c: Camera.default(device="bogus"), "device")
reject("Humanoid.default-device-bogus", lambda c: Humanoid.default(device="bogus"), "device")
reject("Camera.project-behind", lambda c: c.cam.project(-c.p_C), r"\bp\b|behind|front")
reject("Camera.project-float32", lambda c: c.cam.project(c.p_C.float()), r"\bp\b|dtype")

# --- the humanoid: URDF text at every entry
URDF = (ASSETS / "humanoid.urdf").read_text()
_ENTITY = '<?xml version="1.0"?>\n<!DOCTYPE robot [<!ENTITY z "0.5">]>\n'
_LAUGHS = ('<?xml version="1.0"?>\n<!DOCTYPE lolz [<!ENTITY lol "lol">'
           + "".join(f'<!ENTITY lol{i} "{("&lol%s;" % (i - 1 if i > 1 else "")) * 10}">' for i in range(1, 6))
           + "]>\n")
_BODY = URDF.split("?>", 1)[1] if URDF.lstrip().startswith("<?xml") else URDF
BAD_URDF = {
    "entity": _ENTITY + _BODY,
    "entity-used": _ENTITY + _BODY.replace('xyz="0 0 0"', 'xyz="0 0 &z;"', 1),
    "doctype-only": '<?xml version="1.0"?>\n<!DOCTYPE robot>\n' + _BODY,
    "billion-laughs": _LAUGHS + _BODY,
    "external-entity": '<?xml version="1.0"?>\n<!DOCTYPE robot [<!ENTITY x SYSTEM "file:///etc/passwd">]>\n' + _BODY,
    "not-xml": "this is not a URDF",
    "empty": "",
    "not-robot": "<?xml version='1.0'?><html/>",
    "truncated": URDF[: len(URDF) // 2],
}
_MK = lambda: (list(Humanoid.default().marker_names), list(Humanoid.default().static_marker_names))  # noqa: E731
for kind, text in BAD_URDF.items():
    reject(f"Humanoid-urdf_text-{kind}", (lambda text: lambda c: Humanoid(text, *_MK()))(text), r"urdf|DOCTYPE|ENTITY")
    reject(f"Humanoid-urdf_bytes-{kind}", (lambda text: lambda c: Humanoid(text.encode(), *_MK()))(text),
           r"urdf|DOCTYPE|ENTITY")
reject("Humanoid-urdf_text-int", lambda c: Humanoid(3, *_MK()), "urdf")
reject("Humanoid-markers-unknown", lambda c: Humanoid(URDF, ["bogus"], []), "markers")
reject("Humanoid-markers-string", lambda c: Humanoid(URDF, "waist", []), "markers")
reject("Humanoid-markers-empty", lambda c: Humanoid(URDF, [], []), "markers")
reject("Humanoid-markers-duplicate", lambda c: Humanoid(URDF, ["waist", "waist"], []), "markers")
reject("Humanoid-static-not-marker", lambda c: Humanoid(URDF, ["waist"], ["chest"]), "static_markers")
reject("Humanoid-static-moving", lambda c: Humanoid(URDF, _MK()[0], ["l_wrist"]), "static_markers")
reject("Humanoid-head-unknown", lambda c: Humanoid(URDF, *_MK(), head="bogus"), "head")
reject("Humanoid-bones-bad", lambda c: Humanoid(URDF, *_MK(), bones=[("waist",)]), "bones")
reject("Humanoid-dtype-int", lambda c: Humanoid(URDF, *_MK(), dtype=torch.int64), "dtype")

# --- the synthetic motions
for opt, values in {"seed": [1.5, True, "0"], "n_patterns": [0, -1, 1.5, True, "3"],
                    "frames": [(0, 10), (10, 5), (-1, 5), 1.5, (1.5, 3), "ab"], "noise": [-1.0, NAN, INF, True],
                    "motions": [["bogus"], [], "squat"], "dtype": [torch.int64, torch.float16]}.items():
    for v in values:
        reject(f"synthetic_motions-{opt}-{v!r}", (lambda opt, v: lambda c: synthetic_motions(**{opt: v}))(opt, v), opt)

# --- loader options
for v in (0, -1, 1.5, True, "20"):
    reject(f"load_beh-dof-{v!r}", (lambda v: lambda c: load_beh(_a_beh(c), dof=v))(v), "dof")
    reject(f"load_motion_dir-dof-{v!r}", (lambda v: lambda c: load_motion_dir(_a_beh(c).parent, dof=v))(v), "dof")
for v in (torch.int64, torch.bool, torch.complex128, "float64"):
    reject(f"load_beh-dtype-{v!r}", (lambda v: lambda c: load_beh(_a_beh(c), dtype=v))(v), "dtype")
    reject(f"load_motion_dir-dtype-{v!r}", (lambda v: lambda c: load_motion_dir(_a_beh(c).parent, dtype=v))(v), "dtype")
reject("load_beh-path-int", lambda c: load_beh(3), "path")
reject("load_motion_dir-directory-int", lambda c: load_motion_dir(3), "directory")
reject("load_beh-device-bogus", lambda c: load_beh(_a_beh(c), device="bogus"), "device")


def _a_beh(c):
    """One good .beh file."""
    return c.beh


def _write_beh(path, theta, label=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = "\n".join("33," + ",".join(f"{v:.17g}" for v in r) for r in theta.tolist())
    head = f"#dof 20\n#num_of_poses {theta.shape[0]}\n#sampling_time 33\n#angle_type 1\n"
    if label:
        head += f"#label {label}\n"
    path.write_text(head + rows + "\n")
    return path


# --- ProtoSymbols.load and save options
for v in (torch.int64, torch.float16, torch.complex128, torch.bool, "float64"):
    reject(f"ProtoSymbols.load-dtype-{v!r}", (lambda v: lambda c: ProtoSymbols.load(_good_file(c), dtype=v))(v), "dtype")
reject("ProtoSymbols.load-device-bogus", lambda c: ProtoSymbols.load(_good_file(c), device="bogus"), "device")
reject("ProtoSymbols.load-path-int", lambda c: ProtoSymbols.load(3), "path")
reject("ProtoSymbols.save-path-int", lambda c: c.syms.save(3), "path")


def _good_file(c):
    """One good symbol file."""
    return c.file


# --- the conversions to image and spherical space
_CAMSYM = lambda c: symbols_transform(c.cart, c.T_CD)  # noqa: E731
for opt, v in [("method", "bogus"), ("noise_px", -1.0), ("noise_px", NAN), ("n_samples", 0), ("n_samples", True),
               ("max_dropped", -0.1), ("max_dropped", 2.0), ("max_dropped", NAN)]:
    reject(f"symbols_to_image-{opt}-{v!r}", (lambda opt, v: lambda c: symbols_to_image(_CAMSYM(c), c.cam, **{opt: v}))(opt, v),
           opt)
for opt, v in [("param", "bogus"), ("method", "bogus"), ("noise_rad", -1.0), ("noise_rad", INF), ("n_samples", 0),
               ("max_dropped", -1.0)]:
    reject(f"symbols_to_spherical-{opt}-{v!r}", (lambda opt, v: lambda c: symbols_to_spherical(_CAMSYM(c), **{opt: v}))(opt, v),
           opt)
reject("symbols_to_image-camera-bogus", lambda c: symbols_to_image(_CAMSYM(c), "cam"), "camera")
reject("symbols_to_image-joint-space", lambda c: symbols_to_image(c.syms, c.cam), r"symbols|space")
reject("symbols_to_spherical-joint-space", lambda c: symbols_to_spherical(c.syms), r"symbols|space")
reject("symbols_to_image-symbols-not-symbols", lambda c: symbols_to_image("s", c.cam), r"symbols|ProtoSymbols")

# --- one HMM and the proto-symbols: generation and expected trajectories
for v in (0, -1, 2.5, True):
    reject(f"GaussianMixtureHMM.sample-n_frames-{v!r}", (lambda v: lambda c: _H(c).sample(v))(v), "n_frames")
    reject(f"GaussianMixtureHMM.expected_trajectory-n_frames-{v!r}",
           (lambda v: lambda c: _H(c).expected_trajectory(v))(v), "n_frames")
    reject(f"ProtoSymbols.expected_trajectory-n_frames-{v!r}",
           (lambda v: lambda c: c.syms.expected_trajectory(0, v))(v), "n_frames")
reject("ProtoSymbols.expected_trajectory-emit-bogus", lambda c: c.syms.expected_trajectory(0, 5, emit="bogus"), "emit")
reject("GaussianMixtureHMM.generate-method-bogus", lambda c: _H(c).generate(c.x, method="bogus"), "method")
tensor_arg("GaussianMixtureHMM.from_params", "covars", lambda c: _H(c).covars.clone(),
           lambda c, v: GaussianMixtureHMM.from_params(_H(c).startprob, _H(c).transmat, _H(c).weights, _H(c).means, v),
           shapes={"size": lambda v: v[..., :-1]})
reject("GaussianMixtureHMM.from_params-covars-negative",
       lambda c: GaussianMixtureHMM.from_params(_H(c).startprob, _H(c).transmat, _H(c).weights, _H(c).means,
                                                -_H(c).covars), "covars")
reject("GaussianMixtureHMM.from_params-transmat-not-stochastic",
       lambda c: GaussianMixtureHMM.from_params(_H(c).startprob, _H(c).transmat * 2, _H(c).weights, _H(c).means,
                                                _H(c).covars), "transmat")

# --- the body, more
reject("Humanoid.marker_positions-method-bogus", lambda c: c.h.marker_positions(c.theta, method="bogus"), "method")
reject("Humanoid.marker_positions-float32", lambda c: c.h.marker_positions(c.theta.float()), r"theta|dtype")
reject("Humanoid.to-dtype-int", lambda c: c.h.to(dtype=torch.int64), "dtype")
reject("Camera.to-dtype-int", lambda c: c.cam.to(dtype=torch.int64), "dtype")
reject("Camera.backproject-outside-disc", lambda c: c.cam.backproject(torch.tensor([[1e5, 1e5]], dtype=F64)), "uv")

# --- the recognizer's stages
reject("ViewModel-symbols-joint-space", lambda c: tm.ViewModel(c.syms), r"symbols|space|cross")
reject("ViewModel-missing-bogus", lambda c: tm.ViewModel(convert_for_view(c.cart, c.T_CD, c.cam), missing="bogus"),
       "missing")
reject("ViewModel-symbols-not-symbols", lambda c: tm.ViewModel("s"), r"symbols|ProtoSymbols")
reject("Mimesis.view-T_CD-not-rigid", lambda c: c.mim.view(c.T_CD * 2), "T_CD")
reject("Mimesis.view-strategy-bogus", lambda c: c.mim.view(c.T_CD, "bogus"), "strategy")
reject("Mimesis.visibility_model-T_CD-nan", lambda c: c.mim.visibility_model(_nan(c.T_CD)), "T_CD")
for opt, v in [("noise_px", 0.0), ("noise_px", -1.0), ("noise_px", NAN), ("conversion", "bogus"), ("cache_size", 0),
               ("missing", "bogus"), ("cache_resolution", (0, 0)), ("visibility_samples", 0), ("seed", -1)]:
    reject(f"ViewCache-{opt}-{v!r}",
           (lambda opt, v: lambda c: tm.ViewCache(c.cart, c.h, c.cam, **dict(dict(noise_px=1.0), **{opt: v})))(opt, v), opt)
reject("ViewCache.get-T_CD-not-rigid", lambda c: c.mim.views.get(c.T_CD * 2, "I"), "T_CD")
reject("Decoder-smoothing-negative", lambda c: tm.Decoder(c.mim.view(c.T_CD)[0], c.mim.log_pi, c.mim.log_A,
                                                          c.mim.joint_state_means, smoothing=-1.0), "smoothing")
reject("Decoder-smoothing-nan", lambda c: tm.Decoder(c.mim.view(c.T_CD)[0], c.mim.log_pi, c.mim.log_A,
                                                     c.mim.joint_state_means, smoothing=NAN), "smoothing")
reject("Mimesis.estimate_poses-count-mismatch", lambda c: c.mim.estimate_poses([c.uv, c.uv], [c.vis]), r"uv|visible")


# --- the proto-symbol space
def _space(c):
    if not hasattr(c, "_space"):
        c._space = tm.SymbolSpace.fit(c.syms, n_samples=4, n_frames=8)
    return c._space


for opt, values in {"dim": [0, -1, 2, True, 1.5], "distance": ["bogus", None], "n_samples": [1, 0, True, 2.5],
                    "n_frames": [0, -1, True], "seed": [-1, True, 1.5]}.items():
    for v in values:
        reject(f"SymbolSpace.fit-{opt}-{v!r}",
               (lambda opt, v: lambda c: tm.SymbolSpace.fit(c.syms, **dict(dict(n_samples=4, n_frames=8), **{opt: v})))(opt, v),
               opt)
reject("SymbolSpace.fit-one-symbol", lambda c: tm.SymbolSpace.fit({"a": c.syms.hmm(0)}, n_samples=4, n_frames=8),
       "symbols")
reject("SymbolSpace.fit-symbols-not-symbols", lambda c: tm.SymbolSpace.fit("s"), "symbols")
tensor_arg("SymbolSpace.locate", "scores", lambda c: c.syms.log_likelihood(c.x),
           lambda c, v: _space(c).locate(v, [c.x.shape[1]]), shapes=FIXED, skip=("float16",))
for cls, (mk, m) in LENGTHS.items():
    if cls in ("too-long",):
        continue
    reject(f"SymbolSpace.locate-lengths-{cls}",
           (lambda mk: lambda c: _space(c).locate(c.syms.log_likelihood(c.x), mk(c.x.shape[1])))(mk), m)
    reject(f"SymbolSpace.locate_motion-lengths-{cls}",
           (lambda mk: lambda c: _space(c).locate_motion(c.x, lengths=mk(c.x.shape[1])))(mk), m)
tensor_arg("SymbolSpace.locate_motion", "x", lambda c: c.x, lambda c, v: _space(c).locate_motion(v), shapes=FIXED,
           skip=("float16",))
tensor_arg("SymbolSpace.nearest", "points", lambda c: _space(c).coordinates.clone(),
           lambda c, v: _space(c).nearest(v), shapes={"rank-1": lambda v: v[0], "rank+1": lambda v: v[None]},
           skip=("float16",))
for kind, w in {"not-summing": {"squat": 0.3}, "nan": {"squat": NAN, "punch": 1.0}, "unknown": {"bogus": 1.0},
                "string": "squat", "count": [1.0], "bool": {"squat": True}, "tensor-2d": torch.ones(1, 2) / 2,
                "inf": [INF, -INF], "none": None}.items():
    reject(f"SymbolSpace.synthesize-weights-{kind}", (lambda w: lambda c: _space(c).synthesize(w))(w), "weights")
    reject(f"SymbolSpace.generate-weights-{kind}", (lambda w: lambda c: _space(c).generate(w))(w), "weights")
for v in (0, -1, True, 2.5):
    reject(f"SymbolSpace.generate-n_frames-{v!r}",
           (lambda v: lambda c: _space(c).generate({"squat": 0.5, "punch": 0.5}, v))(v), "n_frames")
for kind, pt in {"string": "ab", "nan": [NAN], "size": [0.0, 0.0, 0.0], "complex": [1j], "2d": [[0.0]]}.items():
    reject(f"SymbolSpace.point_to_weights-point-{kind}", (lambda pt: lambda c: _space(c).point_to_weights(pt))(pt),
           "point")
reject("SymbolSpace.point_to_weights-n_nearest-0", lambda c: _space(c).point_to_weights([0.0], n_nearest=0),
       "n_nearest")

# --- the deployable recognizers
from torchmimesis import export as tm_export  # noqa: E402
from torchmimesis import recognizers as tm_rec  # noqa: E402

for cls_name in ("JointRecognizer", "StreamingRecognizer"):
    reject(f"{cls_name}-symbols-not-symbols", (lambda n: lambda c: getattr(tm_rec, n)("s"))(cls_name),
           r"symbols|ProtoSymbols")
    reject(f"{cls_name}-dtype-int", (lambda n: lambda c: getattr(tm_rec, n)(c.syms, dtype=torch.int64))(cls_name),
           "dtype")
    reject(f"{cls_name}-dtype-float16", (lambda n: lambda c: getattr(tm_rec, n)(c.syms, dtype=torch.float16))(cls_name),
           "dtype")
for cls_name in ("ViewRecognizer", "StreamingViewRecognizer", "ViewDecoder"):
    reject(f"{cls_name}-T_CD-not-rigid",
           (lambda n: lambda c: getattr(tm_rec, n)(c.cart, c.h, c.cam, c.T_CD * 2))(cls_name), "T_CD")
    reject(f"{cls_name}-strategy-bogus",
           (lambda n: lambda c: getattr(tm_rec, n)(c.cart, c.h, c.cam, c.T_CD, strategy="bogus"))(cls_name), "strategy")
    reject(f"{cls_name}-camera-bogus",
           (lambda n: lambda c: getattr(tm_rec, n)(c.cart, c.h, "cam", c.T_CD))(cls_name), "camera")
for cls_name in ("CameraRecognizer", "StreamingCameraRecognizer"):
    reject(f"{cls_name}-strategy-bogus",
           (lambda n: lambda c: getattr(tm_rec, n)(c.syms, c.h, c.cam, strategy="bogus"))(cls_name), "strategy")
    reject(f"{cls_name}-cartesian-symbols",
           (lambda n: lambda c: getattr(tm_rec, n)(c.cart, c.h, c.cam))(cls_name), "symbols")
reject("export.save-module-bogus", lambda c: tm_export.save("m", "x.pt2"), "module")
reject("export.save-format-bogus", lambda c: tm_export.save(tm_rec.JointRecognizer(c.syms), "x.pt2", format="bogus"),
       "format")
reject("export.save-suffix-wrong", lambda c: tm_export.save(tm_rec.JointRecognizer(c.syms), "x.onnx"), "path")
reject("export.save-example-wrong-count",
       lambda c: tm_export.save(tm_rec.JointRecognizer(c.syms), "x.pt2", example=(c.x,)), "example")
reject("export.save-example-one-sequence",
       lambda c: tm_export.save(tm_rec.JointRecognizer(c.syms), "x.pt2",
                                example=(c.x, torch.ones_like(c.x, dtype=torch.bool), torch.tensor([10]))), "example")
reject("export.save-camera-without-example",
       lambda c: tm_export.save(tm_rec.CameraRecognizer(c.syms, c.h, c.cam), "x.pt2"), "example")
for v in (1, 0, -1, True, 2.5):
    reject(f"export.example_inputs-B-{v!r}",
           (lambda v: lambda c: tm_export.example_inputs(tm_rec.JointRecognizer(c.syms), B=v))(v), r"\bB\b")
reject("export.example_inputs-module-bogus", lambda c: tm_export.example_inputs("m"), "module")


# --- another device ("meta": no data, so any use of it in the math fails): where the inputs must
# be on the model's device, the mismatch is named
META = lambda v: v.to("meta")  # noqa: E731
reject("ProtoSymbols.log_likelihood-x-device", lambda c: c.syms.log_likelihood(META(c.x)), r"\bx\b.*(device|meta)")
reject("ProtoSymbols.log_likelihood-mask-device",
       lambda c: c.syms.log_likelihood(c.x, mask=META(torch.ones_like(c.x, dtype=torch.bool))), r"mask.*(device|meta)")
reject("Camera.project-p-device", lambda c: c.cam.project(META(c.p_C)), r"\bp\b.*(device|meta)")
reject("Camera.backproject-uv-device", lambda c: c.cam.backproject(META(c.uv_ok)), r"uv.*(device|meta)")
reject("estimate_pose-uv-device", lambda c: estimate_pose(META(c.uv), META(c.vis), c.h, c.cam), r"uv|device")
reject("gmm_log_prob-x-device", lambda c: gmm_log_prob(META(S(c).x), S(c).weights, S(c).means, S(c).covars), r"\bx\b|device")
reject("check_rigid-device", lambda c: check_rigid(c.T_CD, device="meta"), r"\bT\b.*(device|meta)")

# --- names
reject("ProtoSymbols-names-empty-string", lambda c: _with(c, names=["", "b"]), "names")
reject("ProtoSymbols-names-none", lambda c: _with(c, names=None), "names")
reject("ProtoSymbols.fit-dataset-empty-name", lambda c: _fit(c, {"": c.ds["squat"], "b": c.ds["punch"]}), "dataset")
reject("ProtoSymbols.fit-dataset-int-name", lambda c: _fit(c, {1: c.ds["squat"], "b": c.ds["punch"]}), "dataset")
reject("ProtoSymbols.index-unknown", lambda c: c.syms.index("bogus"), r"symbol|bogus")


# --- the pure HMM recursions (log space: -inf is a zero probability and valid, +inf and NaN are not)
from torchmimesis import inference as tm_inf  # noqa: E402


def _lb(c):
    return torch.log_softmax(torch.randn(2, 4, 2, 3, generator=torch.Generator().manual_seed(0), dtype=F64), -1)


def _lpi(c):
    return torch.log(torch.tensor([[1.0, 0.0, 0.0], [0.5, 0.5, 0.0]], dtype=F64))


def _lA(c):
    return torch.log(torch.tensor([[[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]]] * 2, dtype=F64))


def _pinf(v):
    v = v.clone()
    v.reshape(-1)[-1] = INF
    return v


_INF_OPTS = {"inf": _pinf}
for fn in ("forward", "log_likelihood", "posteriors", "viterbi"):
    f = getattr(tm_inf, fn)
    tensor_arg(f"inference.{fn}", "log_b", _lb, (lambda f: lambda c, v: f(v, _lpi(c), _lA(c)))(f),
               shapes=dict(FIXED, **_INF_OPTS))
    tensor_arg(f"inference.{fn}", "log_pi", _lpi, (lambda f: lambda c, v: f(_lb(c), v, _lA(c)))(f),
               shapes=dict({"size": lambda v: v[..., :-1], "rank+1": lambda v: v[None]}, **_INF_OPTS),
               skip=("int64", "bool"))
    tensor_arg(f"inference.{fn}", "log_A", _lA, (lambda f: lambda c, v: f(_lb(c), _lpi(c), v))(f),
               shapes=dict({"size": lambda v: v[..., :-1], "rank-1": lambda v: v[0]}, **_INF_OPTS),
               skip=("int64", "bool"))
    for cls, (mk, m) in dict(LENGTHS, **{"wrong-count": (lambda T: torch.tensor([T] * 3), "lengths")}).items():
        reject(f"inference.{fn}-lengths-{cls}", (lambda f, mk: lambda c: f(_lb(c), _lpi(c), _lA(c), mk(4)))(f, mk), m)
    reject(f"inference.{fn}-kernel-bogus", (lambda f: lambda c: f(_lb(c), _lpi(c), _lA(c), kernel="bogus"))(f), "kernel")
reject("inference.forward-K-mismatch", lambda c: tm_inf.forward(_lb(c), _lpi(c)[:1], _lA(c)), r"log_pi|K")
reject("inference.forward-N-mismatch", lambda c: tm_inf.forward(_lb(c)[..., :2], _lpi(c), _lA(c)), r"log_b|N")
reject("inference.forward-dtype-mismatch", lambda c: tm_inf.forward(_lb(c).float(), _lpi(c), _lA(c)), r"dtype|log_")
tensor_arg("inference.backward", "log_b", _lb, lambda c, v: tm_inf.backward(v, _lA(c)), shapes=dict(FIXED, **_INF_OPTS))
tensor_arg("inference.backward", "log_A", _lA, lambda c, v: tm_inf.backward(_lb(c), v),
           shapes=dict({"size": lambda v: v[..., :-1]}, **_INF_OPTS), skip=("int64", "bool"))


# --- options of the pure functions
_GC = lambda c, **kw: gmm_component_log_prob(S(c).x, S(c).means, S(c).covars, **kw)  # noqa: E731
for opt, values in {"method": ["bogus", None], "missing": ["bogus", None], "floor": [-1.0, NAN, INF, True],
                    "chunk_rows": [0, -1, 1.5, True]}.items():
    for v in values:
        reject(f"gmm_component_log_prob-{opt}-{v!r}", (lambda opt, v: lambda c: _GC(c, **{opt: v}))(opt, v), opt)
        reject(f"gmm_log_prob-{opt}-{v!r}",
               (lambda opt, v: lambda c: gmm_log_prob(S(c).x, S(c).weights, S(c).means, S(c).covars, **{opt: v}))(opt, v),
               opt)
reject("gmm_log_prob-weights-negative", lambda c: gmm_log_prob(S(c).x, -S(c).weights, S(c).means, S(c).covars), "weights")
for opt, values in {"floor": [-1.0, NAN, INF, True], "max_tries": [-1, 1.5, True]}.items():
    for v in values:
        reject(f"cholesky_safe-{opt}-{v!r}", (lambda opt, v: lambda c: cholesky_safe(S(c).covars, **{opt: v}))(opt, v), opt)
reject("cholesky_safe-not-positive-definite", lambda c: cholesky_safe(-S(c).covars, max_tries=1), "covars")
for v in (-1.0, NAN, True):
    reject(f"condition_gaussian-floor-{v!r}", (lambda v: lambda c: condition_gaussian(**_CG(c), floor=v))(v), "floor")
tensor_arg("condition_gaussian", "mask_b", lambda c: torch.ones(3, dtype=torch.bool),
           lambda c, v: condition_gaussian(**_CG(c), mask_b=v), classes=BOOL_CLASSES)
for opt, values in {"circular": [torch.ones(2, dtype=torch.bool), torch.ones(3), "x"],
                    "mask_cache_numel": [-1, 1.5, True]}.items():
    for v in values:
        reject(f"GaussianScorer-{opt}-{type(v).__name__}{getattr(v, 'shape', '')}-{v!r}"[:80],
               (lambda opt, v: lambda c: GaussianScorer(S(c).means, S(c).covars, **{opt: v}))(opt, v), opt)
for fn, opt, v in [(propagate_linearized, "chunk_size", 0), (propagate_linearized, "chunk_size", True),
                   (propagate_monte_carlo, "n_samples", 0), (propagate_monte_carlo, "n_samples", -5),
                   (propagate_monte_carlo, "n_samples", 1.5), (propagate_unscented, "alpha", 0.0),
                   (propagate_unscented, "alpha", NAN), (propagate_unscented, "beta", INF),
                   (propagate_unscented, "kappa", NAN), (propagate_unscented, "chunk_size", 0)]:
    kw = {"n_samples": 50} if fn is propagate_monte_carlo and opt != "n_samples" else {}
    reject(f"{fn.__name__}-{opt}-{v!r}",
           (lambda fn, opt, v, kw: lambda c: fn(_F, torch.zeros(2, 3, dtype=F64), torch.eye(3, dtype=F64).expand(2, 3, 3),
                                                 **dict(kw, **{opt: v})))(fn, opt, v, kw), opt)
reject("propagate_linearized-f-not-callable",
       lambda c: propagate_linearized("f", torch.zeros(2, 3, dtype=F64), torch.eye(3, dtype=F64).expand(2, 3, 3)), r"\bf\b")
reject("propagate_linearized-f-wrong-rows",
       lambda c: propagate_linearized(lambda th: th[:1], torch.zeros(2, 3, dtype=F64),
                                      torch.eye(3, dtype=F64).expand(2, 3, 3)), r"\bf\b|rows|shape")
reject("propagate_linearized-covars-not-psd",
       lambda c: propagate_linearized(_F, torch.zeros(2, 3, dtype=F64), -torch.eye(3, dtype=F64).expand(2, 3, 3)),
       "covars")
for opt, v in [("occlusion", "no"), ("chunk", 0), ("chunk", -1), ("chunk", 1.5)]:
    reject(f"visibility-{opt}-{v!r}", (lambda opt, v: lambda c: visibility(c.p_D, c.T_CD, c.cam, humanoid=c.h,
                                                                          **{opt: v}))(opt, v), opt)
reject("visibility-no-humanoid", lambda c: visibility(c.p_D, c.T_CD, c.cam), r"humanoid|capsules")
reject("check_rigid-atol-negative", lambda c: check_rigid(c.T_CD, atol=-1.0), "atol")
reject("check_rigid-atol-nan", lambda c: check_rigid(c.T_CD, atol=NAN), "atol")
reject("sequence_poses-dtype-int", lambda c: sequence_poses([c.uv], [c.vis], c.h, c.cam, dtype=torch.int64), "dtype")
reject("estimate_pose-humanoid-bogus", lambda c: estimate_pose(c.uv, c.vis, "h", c.cam), "humanoid")


@pytest.mark.parametrize("call, match, check", CASES)
def test_rejects(c, call, match, check):
    """The call raises ValueError or TypeError and the message names the argument (or, for a
    case with a ``check``, returns a result the independent reference accepts)."""
    import re
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if check is None:
            with pytest.raises(ERR, match=match):
                call(c)
            return
        try:
            r = call(c)
        except ERR as e:
            assert re.search(match, str(e)), f"message does not name {match!r}: {e}"
            return
        check(c, r)


# ------------------------------------------------------------------------------ bad files

def _st_blob(tensors, metadata=None):
    from safetensors.torch import save
    return save(tensors, metadata=metadata)


def _bad_symbol_files(c, d: Path) -> dict:
    """name -> path of a file that ProtoSymbols.load must refuse (the file named in the message)."""
    good = _good_file(c).read_bytes()
    (n,) = struct.unpack("<Q", good[:8])
    files = {}

    def put(name, data):
        p = d / name
        if isinstance(data, str):
            p.write_text(data)
        else:
            p.write_bytes(data)
        files[name] = p

    put("empty.safetensors", b"")
    put("seven-bytes.safetensors", good[:7])
    put("truncated-header.safetensors", good[: 8 + n // 2])
    put("truncated-data.safetensors", good[:-10])
    put("extra-bytes.safetensors", good + b"\0" * 16)
    put("random.safetensors", bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)))
    put("text.safetensors", "hello, this is not a tensor file\n")
    put("json.safetensors", json.dumps({"startprob": [1.0]}))
    put("huge-header.safetensors", struct.pack("<Q", 2 ** 62) + b"{}")
    put("header-not-object.safetensors", struct.pack("<Q", 2) + b"[]")
    put("header-not-utf8.safetensors", struct.pack("<Q", 4) + b"\xff\xfe\xfd\xfc")
    flipped = bytearray(good)
    flipped[-1] ^= 0xFF
    put("checksum.safetensors", bytes(flipped))
    put("no-metadata.safetensors", _st_blob({"a": torch.zeros(2)}))
    put("other-format.safetensors", _st_blob({"a": torch.zeros(2)}, {"format": "something.else"}))
    tensors = {k: v.contiguous() for k, v in c.syms._tensors().items()}
    md = {"format": "torchmimesis.ProtoSymbols", "format_version": "1", "names": json.dumps(c.syms.names),
          "space": "joint", "shapes": json.dumps({k: list(v.shape) for k, v in tensors.items()}), "meta": "{}"}
    put("newer-version.safetensors", _st_blob(tensors, dict(md, format_version="99")))
    put("bad-version.safetensors", _st_blob(tensors, dict(md, format_version="one")))
    put("missing-covars.safetensors", _st_blob({k: v for k, v in tensors.items() if k != "covars"}, md))
    put("bad-names.safetensors", _st_blob(tensors, dict(md, names="not json")))
    put("names-count.safetensors", _st_blob(tensors, dict(md, names=json.dumps(["a"]))))
    put("bad-space.safetensors", _st_blob(tensors, dict(md, space="bogus")))
    put("no-names.safetensors", _st_blob(tensors, {k: v for k, v in md.items() if k != "names"}))
    bad_cov = dict(tensors, covars=-tensors["covars"])
    put("negative-covars.safetensors", _st_blob(bad_cov, md))
    asym = tensors["covars"].clone()
    asym[0, 0, 0, 0, 1] += 1.0
    put("asymmetric-covars.safetensors", _st_blob(dict(tensors, covars=asym), md))
    nanc = tensors["means"].clone()
    nanc.reshape(-1)[0] = NAN
    put("nan-means.safetensors", _st_blob(dict(tensors, means=nanc), md))
    put("int-tensors.safetensors", _st_blob({k: (v * 100).long() for k, v in tensors.items()}, md))
    put("f16-tensors.safetensors", _st_blob({k: v.half() for k, v in tensors.items()}, md))
    k0 = {k: v[:0] for k, v in tensors.items()}
    put("K0.safetensors", _st_blob(k0, dict(md, names="[]", shapes=json.dumps({k: list(v.shape) for k, v in k0.items()}))))
    buf = io.BytesIO()
    torch.save({"startprob": tensors["startprob"]}, buf)
    put("pickled.safetensors", buf.getvalue())
    buf = io.BytesIO()
    np.savez(buf, a=np.zeros(3))
    put("npz.safetensors", buf.getvalue())
    return files


SYMBOL_FILE_KINDS = ["empty", "seven-bytes", "truncated-header", "truncated-data", "extra-bytes", "random", "text",
                     "json", "huge-header", "header-not-object", "header-not-utf8", "checksum", "no-metadata",
                     "other-format", "newer-version", "bad-version", "missing-covars", "bad-names", "names-count",
                     "bad-space", "no-names", "negative-covars", "asymmetric-covars", "nan-means", "int-tensors",
                     "f16-tensors", "K0", "pickled", "npz"]


@pytest.mark.parametrize("kind", SYMBOL_FILE_KINDS)
def test_symbols_load_refuses_bad_file(c, tmp_path, kind):
    """A bad symbol file gives one ValueError naming the file, never another exception."""
    p = _bad_symbol_files(c, tmp_path)[f"{kind}.safetensors"]
    with pytest.raises(ValueError, match=p.name):
        ProtoSymbols.load(p)


@pytest.mark.parametrize("kind", ["missing", "folder"])
def test_symbols_load_missing_or_folder(tmp_path, kind):
    p = tmp_path / "nope.safetensors"
    if kind == "folder":
        p.mkdir()
    with pytest.raises((ValueError, FileNotFoundError, IsADirectoryError), match=p.name):
        ProtoSymbols.load(p)


@pytest.mark.parametrize("suffix", [".pt", ".bin", ""])
def test_symbols_load_any_extension(c, tmp_path, suffix):
    """The format is read from the content, not the extension: a good file renamed loads equal."""
    p = tmp_path / f"renamed{suffix}"
    p.write_bytes(_good_file(c).read_bytes())
    s = ProtoSymbols.load(p)
    for k in ("startprob", "transmat", "weights", "means", "covars"):
        assert torch.equal(getattr(s, k), getattr(c.syms, k))
    assert s.names == c.syms.names


def test_symbols_load_dtype_float32(c):
    """A float32 load of a float64 file is the rounded float64 parameters."""
    s = ProtoSymbols.load(_good_file(c), dtype=torch.float32)
    assert s.means.dtype == torch.float32
    assert torch.equal(s.means, c.syms.means.float())


def test_symbols_save_to_folder(c):
    """Saving onto a folder is refused naming it (an OSError of the file system is fine)."""
    with pytest.raises((ValueError, OSError), match=r"folder|directory|" + c.file.parent.name):
        c.syms.save(c.file.parent)
    assert c.file.parent.is_dir()


def test_symbols_save_is_byte_reproducible(c, tmp_path):
    """The same symbols saved twice (and a reloaded copy saved again) give the same bytes."""
    a = c.syms.save(tmp_path / "a.safetensors").read_bytes()
    b = c.syms.save(tmp_path / "b.safetensors").read_bytes()
    s = ProtoSymbols.load(tmp_path / "a.safetensors")
    s.meta = dict(reversed(list(s.meta.items())))
    r = s.save(tmp_path / "c.safetensors").read_bytes()
    assert a == b == r


def test_symbols_save_leaves_nothing_on_failure(c, tmp_path, monkeypatch):
    """A failure while writing (here a KeyboardInterrupt in fsync) leaves no file behind."""
    import torchmimesis.files as files

    def boom(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(files.os, "fsync", boom)
    with pytest.raises(KeyboardInterrupt):
        c.syms.save(tmp_path / "x.safetensors")
    assert list(tmp_path.iterdir()) == []


def _bad_beh(d: Path, c) -> dict:
    good = _write_beh(d / "good.beh", c.ds["squat"][0][:5]).read_text()
    lines = good.splitlines()
    files = {
        "empty": "",
        "header-only": "\n".join(lines[:4]) + "\n",
        "dof-mismatch": good.replace("#dof 20", "#dof 19"),
        "dof-not-int": good.replace("#dof 20", "#dof twenty"),
        "poses-mismatch": good.replace("#num_of_poses 5", "#num_of_poses 3"),
        "poses-zero": good.replace("#num_of_poses 5", "#num_of_poses 0"),
        "angle-type": good.replace("#angle_type 1", "#angle_type 0"),
        "sampling-negative": good.replace("#sampling_time 33", "#sampling_time -1"),
        "short-row": good + "33,1,2,3\n",
        "long-row": good.replace(lines[-1], lines[-1] + ",1,2"),
        "nan-row": good.replace(lines[-1], "33," + ",".join(["nan"] * 20)),
        "inf-row": good.replace(lines[-1], "33," + ",".join(["inf"] * 20)),
        "not-a-number": good.replace(lines[-1], "33," + ",".join(["x"] * 20)),
        "header-after-rows": good + "#dof 20\n",
        "label-empty": good.replace("#dof 20", "#label\n#dof 20"),
        "binary": bytes(range(256)) * 4,
        "latin1": good.encode() + "#é".encode("latin-1"),
        "npz": None,
    }
    out = {}
    for k, v in files.items():
        p = d / f"{k}.beh"
        if v is None:
            buf = io.BytesIO()
            np.savez(buf, a=np.zeros(3))
            v = buf.getvalue()
        p.write_bytes(v if isinstance(v, bytes) else v.encode())
        out[k] = p
    return out


BEH_KINDS = ["empty", "header-only", "dof-mismatch", "dof-not-int", "poses-mismatch", "poses-zero", "angle-type",
             "sampling-negative", "short-row", "long-row", "nan-row", "inf-row", "not-a-number", "header-after-rows",
             "label-empty", "binary", "latin1", "npz"]


@pytest.mark.parametrize("kind", BEH_KINDS)
def test_load_beh_refuses_bad_file(c, tmp_path, kind):
    p = _bad_beh(tmp_path, c)[kind]
    with pytest.raises(ValueError, match=p.name):
        load_beh(p)


@pytest.mark.parametrize("kind", BEH_KINDS)
def test_load_motion_dir_refuses_bad_file(c, tmp_path, kind):
    """One bad file among good ones: the folder's load fails naming that file."""
    _write_beh(tmp_path / "squat" / "squat1.beh", c.ds["squat"][0][:5])
    src = _bad_beh(tmp_path / "src", c)[kind]
    dst = tmp_path / "squat" / f"squat2-{kind}.beh"
    dst.write_bytes(src.read_bytes())
    with pytest.raises(ValueError, match=dst.name):
        load_motion_dir(tmp_path / "squat")


@pytest.mark.parametrize("kind", ["missing", "folder"])
def test_load_beh_missing_or_folder(tmp_path, kind):
    p = tmp_path / "x.beh"
    if kind == "folder":
        p.mkdir()
    with pytest.raises((ValueError, FileNotFoundError, IsADirectoryError), match="x.beh"):
        load_beh(p)


@pytest.mark.parametrize("kind", ["missing", "a-file", "empty-folder"])
def test_load_motion_dir_bad_folder(c, tmp_path, kind):
    p = tmp_path / "mdb"
    if kind == "a-file":
        _write_beh(p, c.ds["squat"][0][:5])
    elif kind == "empty-folder":
        p.mkdir()
    with pytest.raises((ValueError, FileNotFoundError, NotADirectoryError), match="mdb"):
        load_motion_dir(p)


def test_load_beh_matches_numpy(c, tmp_path):
    """A good file reads back what NumPy reads from its rows (the reference parser)."""
    p = _write_beh(tmp_path / "kick3.beh", c.ds["squat"][0][:7])
    label, theta = load_beh(p)
    ref = np.loadtxt(p, delimiter=",", comments="#")[:, 1:]
    assert label == "kick"
    np.testing.assert_array_equal(theta.numpy(), ref)


def test_load_beh_float32_is_rounded_float64(c, tmp_path):
    p = _write_beh(tmp_path / "a.beh", c.ds["squat"][0][:7])
    assert torch.equal(load_beh(p, dtype=torch.float32)[1], load_beh(p)[1].float())


_DROP = ["setpriv", "--bounding-set=-dac_override,-dac_read_search", "--inh-caps=-dac_override,-dac_read_search"]


def _unprivileged():
    """The command prefix of a process that file permissions apply to (root bypasses them), or
    None when there is none (root without setpriv)."""
    if os.geteuid() != 0:
        return []
    import shutil
    return _DROP if shutil.which("setpriv") else None


def _run_as(prefix, code, cwd):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(prefix + [sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=300)


@pytest.mark.parametrize("what", ["beh", "motion-subfolder", "symbols"])
def test_unreadable_file_is_named(c, tmp_path, what):
    """An unreadable file or sub-folder is an error naming it (never skipped in silence)."""
    uid = _unprivileged()
    if uid is None:
        pytest.skip("no unprivileged process to read with")
    _write_beh(tmp_path / "mdb" / "squat" / "squat1.beh", c.ds["squat"][0][:5])
    _write_beh(tmp_path / "mdb" / "punch" / "punch1.beh", c.ds["punch"][0][:5])
    c.syms.save(tmp_path / "s.safetensors")
    if what == "beh":
        target, code = tmp_path / "mdb" / "squat" / "squat1.beh", "load_beh('mdb/squat/squat1.beh')"
        os.chmod(target, 0)
    elif what == "motion-subfolder":
        target, code = tmp_path / "mdb" / "punch", "load_motion_dir('mdb')"
        os.chmod(target, 0)
    else:
        target, code = tmp_path / "s.safetensors", "ProtoSymbols.load('s.safetensors')"
        os.chmod(target, 0)
    prog = ("import sys\nfrom torchmimesis import load_beh, load_motion_dir, ProtoSymbols\n"
            f"try:\n    {code}\nexcept (ValueError, TypeError, PermissionError) as e:\n"
            "    print(type(e).__name__, e)\n    sys.exit(3)\nprint('no error')\n")
    r = _run_as(uid, prog, tmp_path)
    assert r.returncode == 3, (r.stdout, r.stderr)
    assert target.name in r.stdout


# ------------------------------------------------------------------------------ URDF files

@pytest.mark.parametrize("kind", list(BAD_URDF))
def test_from_urdf_refuses_bad_file(tmp_path, kind):
    p = tmp_path / f"{kind}.urdf"
    p.write_text(BAD_URDF[kind])
    with pytest.raises(ValueError, match=r"path|DOCTYPE|ENTITY|urdf"):
        Humanoid.from_urdf(p, *_MK())


@pytest.mark.parametrize("kind", ["missing", "folder", "int"])
def test_from_urdf_bad_path(tmp_path, kind):
    p = tmp_path / "x.urdf"
    if kind == "folder":
        p.mkdir()
    with pytest.raises(ERR, match="path"):
        Humanoid.from_urdf(3 if kind == "int" else p, *_MK())


def test_humanoid_text_equals_file():
    """The constructor on the URDF text and from_urdf on the file build the same body."""
    a = Humanoid(URDF, *_MK())
    b = Humanoid.from_urdf(ASSETS / "humanoid.urdf", *_MK())
    th = torch.linspace(-0.3, 0.3, 20, dtype=F64)[None]
    assert torch.equal(a.marker_positions(th), b.marker_positions(th))


# ------------------------------------------------------------------------------ valid but unusual

def test_empty_points_project_to_empty(c):
    assert c.cam.project(c.p_C[:0]).shape == (0, 16, 2)
    assert transform_points(c.T_CD, c.p_D[:0]).shape == (0, 16, 3)


def test_fully_masked_frames_score_zero(c):
    """Every dimension masked in every frame: log p = 0 under every symbol (nothing observed)."""
    mask = torch.zeros_like(c.x, dtype=torch.bool)
    ll = c.syms.log_likelihood(torch.full_like(c.x, NAN), mask=mask)
    torch.testing.assert_close(ll, torch.zeros_like(ll), atol=1e-9, rtol=0)


def test_recognize_nothing_observed(c):
    """recognize with nothing observed does not pick a label from rounding noise: it raises."""
    with pytest.raises(ValueError, match="mask"):
        c.syms.recognize(c.x, mask=torch.zeros_like(c.x, dtype=torch.bool))


def test_nan_where_masked_is_ignored(c):
    """NaN in masked entries gives the score of any other value there."""
    mask = torch.ones_like(c.x, dtype=torch.bool)
    mask[0, 2, :5] = False
    x = c.x.clone()
    x[~mask] = NAN
    x0 = c.x.clone()
    x0[~mask] = 123.0
    torch.testing.assert_close(c.syms.log_likelihood(x, mask), c.syms.log_likelihood(x0, mask))


def test_lengths_list_equals_tensor(c):
    x = torch.cat([c.x, c.x]).clone()
    a = c.syms.log_likelihood(x, lengths=[10, 6])
    b = c.syms.log_likelihood(x, lengths=torch.tensor([10, 6]))
    ref = c.syms.log_likelihood(c.x[:, :6])
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a[1], ref[0])


def test_empty_batch_scores_empty(c):
    """B = 0: an empty [0, K] result or a clear error naming x."""
    try:
        ll = c.syms.log_likelihood(c.x[:0])
    except ERR as e:
        assert "x" in str(e)
    else:
        assert ll.shape == (0, c.syms.n_symbols)


def test_observe_empty_sequence(c):
    """T = 0: an empty observation or a clear error naming joint_angles."""
    try:
        uv, vis = observe(c.h, c.theta[:0], c.T_CD, c.cam)
    except ERR as e:
        assert "joint_angles" in str(e)
    else:
        assert uv.shape == (0, 16, 2) and vis.shape == (0, 16)


def test_estimate_pose_empty_frames(c):
    """T = 0 per frame: an empty [0, 4, 4] result or a clear error naming uv."""
    try:
        T = estimate_pose(c.uv[:0], c.vis[:0], c.h, c.cam)
    except ERR as e:
        assert "uv" in str(e)
    else:
        assert T.shape == (0, 4, 4)


def test_float_lengths_never_truncated(c):
    """Float lengths are refused rather than truncated (2.7 frames is not 2)."""
    with pytest.raises(TypeError, match="lengths"):
        c.syms.log_likelihood(c.x, lengths=torch.tensor([2.7]))


def test_complex_never_silently_real(c):
    """A complex x is refused: its imaginary part would otherwise be dropped."""
    with pytest.raises(TypeError, match="x"):
        c.syms.log_likelihood(c.x.to(torch.complex128) + 1j)


def test_fit_3d_class_is_its_sequences(c):
    """A class given as one [S, T, D] tensor is S sequences: the model of the list of them."""
    a = _fit(c, {"a": torch.stack(c.ds["squat"]), "b": c.ds["punch"]})
    b = _fit(c, {"a": list(c.ds["squat"]), "b": c.ds["punch"]})
    _close(a, b)
    assert a.fit_history == pytest.approx(b.fit_history)
    assert a.meta["n_sequences"]["a"] == len(c.ds["squat"])


def test_imitate_given_pose_equals_estimated(c):
    """imitate_batch with the true T_CD recognizes as with the estimated pose (a noiseless view)."""
    a = c.mim.imitate_batch([c.uv], [c.vis], T_CD=c.T_CD[None])[0]
    b = c.mim.imitate(c.uv, c.vis)
    assert a.label == b.label
    assert torch.isfinite(a.joint_angles).all()


def test_log_zero_probabilities_are_valid(c):
    """-inf in log_b, log_pi and log_A is a zero probability: the likelihood equals the brute-force
    sum over the paths that avoid it."""
    import itertools
    lb, lpi, lA = _lb(c), _lpi(c), _lA(c)
    lb = lb.clone()
    lb[0, 1, 0, 1] = -INF
    got = tm_inf.log_likelihood(lb, lpi, lA)
    B, T, K, N = lb.shape
    ref = torch.full((B, K), -INF, dtype=F64)
    for b, k in itertools.product(range(B), range(K)):
        terms = []
        for path in itertools.product(range(N), repeat=T):
            v = lpi[k, path[0]] + lb[b, 0, k, path[0]]
            for t in range(1, T):
                v = v + lA[k, path[t - 1], path[t]] + lb[b, t, k, path[t]]
            terms.append(v)
        ref[b, k] = torch.logsumexp(torch.stack(terms), 0)
    torch.testing.assert_close(got, ref)


def test_strided_inputs_equal_contiguous(c):
    """Non-contiguous views (a transposed copy, a stepped slice, an expanded tensor) give the
    values of their contiguous copies."""
    xt = c.x.transpose(1, 2).contiguous().transpose(1, 2)
    assert not xt.is_contiguous()
    torch.testing.assert_close(c.syms.log_likelihood(xt), c.syms.log_likelihood(c.x))
    x2 = torch.cat([c.x, c.x], 1)[:, ::2]
    torch.testing.assert_close(c.syms.log_likelihood(x2), c.syms.log_likelihood(x2.contiguous()))
    pe = c.p_C[:1].expand(4, -1, -1)
    torch.testing.assert_close(c.cam.project(pe), c.cam.project(pe.contiguous()))
    uv = c.uv.transpose(0, 1).contiguous().transpose(0, 1)
    torch.testing.assert_close(estimate_pose(uv, c.vis, c.h, c.cam), estimate_pose(c.uv, c.vis, c.h, c.cam))


def test_requires_grad_inputs(c):
    """Inputs that require grad give the same values and finite gradients."""
    x = c.x.clone().requires_grad_()
    ll = c.syms.log_likelihood(x)
    torch.testing.assert_close(ll.detach(), c.syms.log_likelihood(c.x))
    ll.sum().backward()
    assert torch.isfinite(x.grad).all()
    p = c.p_C.clone().requires_grad_()
    c.cam.project(p).sum().backward()
    assert torch.isfinite(p.grad).all()


def test_numpy_scalar_options_are_numbers(c):
    """NumPy integers and floats are accepted as options, as the equal Python numbers."""
    a = _fit(c, n_states=np.int64(3), n_mix=np.int32(1), n_iter=np.int64(2), reg_covar=np.float64(1e-3))
    b = _fit(c, n_states=3, n_mix=1, n_iter=2, reg_covar=1e-3)
    _close(a, b)
    m = Mimesis(c.syms, c.h, c.cam, noise_px=np.float32(1.0), cache_size=np.int64(8))
    assert m.imitate(c.uv, c.vis).label == c.mim.imitate(c.uv, c.vis).label
    T1 = estimate_pose(c.uv, c.vis, c.h, c.cam, lm_iterations=np.int64(50))
    torch.testing.assert_close(T1, estimate_pose(c.uv, c.vis, c.h, c.cam))


def test_in_view_of_nan_is_false(c):
    """A NaN point or pixel is not in view (the predicates never call NaN visible)."""
    p = _nan(c.p_C)
    assert not bool(c.cam.in_view(p)[0, 0])
    assert not bool(c.cam.pixel_in_image(_nan(c.uv_ok))[0])


# ------------------------------------------------------------------------------ the command line

def _cli(argv, capsys, cwd: Path, monkeypatch):
    """Run ``torchmimesis argv`` in-process in ``cwd``: (status, stdout, stderr)."""
    from torchmimesis.cli import main

    monkeypatch.chdir(cwd)
    argv = [str(a) for a in argv]
    if "--json" not in argv:
        argv.insert(1, "--json")  # no progress bars on stderr
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 2
    out, err = capsys.readouterr()
    return rc, out, err


def _tree(d: Path) -> set:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


def _cli_files(c, d: Path) -> dict:
    """The inputs the CLI cases refer to, written in ``d``."""
    f = {}
    f["good_syms"] = c.syms.save(d / "good.safetensors")
    (d / "folder.safetensors").mkdir()
    (d / "text.safetensors").write_text("not symbols\n")
    (d / "trunc.safetensors").write_bytes(f["good_syms"].read_bytes()[:100])
    uv, vis = c.uv.clone(), c.vis.clone()
    np.savez(d / "obs.npz", uv=uv.numpy(), visible=vis.numpy())
    np.savez(d / "nouv.npz", visible=vis.numpy())
    np.savez(d / "uvshape.npz", uv=uv[:, :5].numpy(), visible=vis[:, :5].numpy())
    np.savez(d / "uvcomplex.npz", uv=uv.numpy().astype(complex), visible=vis.numpy())
    np.save(d / "plain.npy", uv.numpy())
    os.replace(d / "plain.npy", d / "renamed.npz")
    (d / "text.pt").write_text("uv = [1, 2, 3]\n")
    torch.save({"uv": uv, "visible": vis}, d / "good.pt")
    with open(d / "pickled.pt", "wb") as fh:
        pickle.dump({"uv": uv.numpy(), "visible": vis.numpy()}, fh)
    torch.save({"visible": vis}, d / "nouv.pt")
    torch.save([uv], d / "list.pt")
    from safetensors.torch import save_file
    save_file({"uv": uv.contiguous(), "visible": vis.contiguous()}, d / "obs.safetensors")
    (d / "obstrunc.safetensors").write_bytes((d / "obs.safetensors").read_bytes()[:50])
    save_file({"visible": vis.contiguous()}, d / "nouv.safetensors")
    (d / "folder.npz").mkdir()
    (d / "cam-bad.json").write_text("{not json")
    (d / "cam-list.json").write_text("[1, 2]")
    (d / "cam-missing.json").write_text(json.dumps({"focal": 1e-3}))
    cam = dict(focal=0.9e-3, pixel_size=[5e-6, 5e-6], center=[319.5, 239.5], kappa=-1.8e5, image_size=[640, 480])
    (d / "cam-negative.json").write_text(json.dumps(dict(cam, focal=-1.0)))
    (d / "cam-unknown.json").write_text(json.dumps(dict(cam, bogus=1)))
    (d / "cam-string.json").write_text(json.dumps(dict(cam, focal="x")))
    (d / "cam-nan.json").write_text(json.dumps(dict(cam, kappa=NAN)))
    (d / "emptydir").mkdir()
    _write_beh(d / "onebeh" / "squat" / "squat1.beh", c.ds["squat"][0])
    _write_beh(d / "badbeh" / "squat" / "squat1.beh", c.ds["squat"][0])
    (d / "badbeh" / "squat" / "squat2.beh").write_text("#dof 20\n33,1,2\n")
    for lab in ("squat", "punch"):
        for i, th in enumerate(c.ds[lab]):
            _write_beh(d / "twobeh" / lab / f"{lab}{i + 1}.beh", th)
    (d / "afile").write_text("x")
    return f


T_SMALL = ["--n-states", "2", "--n-mix", "1", "--n-iter", "1"]
CLI_CASES = [
    # (id, argv, what the one stderr line names)
    ("train-n-iter-negative", ["train", *T_SMALL[:4], "--n-iter", "-1", "--out", "o.safetensors"], "--n-iter"),
    ("train-n-states-zero", ["train", "--n-states", "0", "--n-mix", "1", "--n-iter", "1"], "--n-states"),
    ("train-n-mix-zero", ["train", "--n-states", "2", "--n-mix", "0", "--n-iter", "1"], "--n-mix"),
    ("train-fraction-negative", ["train", *T_SMALL, "--train-fraction", "-1"], "--train-fraction"),
    ("train-fraction-zero", ["train", *T_SMALL, "--train-fraction", "0"], "--train-fraction"),
    ("train-fraction-two", ["train", *T_SMALL, "--train-fraction", "2"], "--train-fraction"),
    ("train-fraction-nan", ["train", *T_SMALL, "--train-fraction", "nan"], "--train-fraction"),
    ("train-max-patterns-zero", ["train", *T_SMALL, "--max-patterns", "0"], "--max-patterns"),
    ("train-max-patterns-negative", ["train", *T_SMALL, "--max-patterns", "-2"], "--max-patterns"),
    ("train-data-missing", ["train", *T_SMALL, "--data", "nope"], "nope"),
    ("train-data-file", ["train", *T_SMALL, "--data", "afile"], "afile"),
    ("train-data-empty", ["train", *T_SMALL, "--data", "emptydir"], "emptydir"),
    ("train-data-bad-beh", ["train", *T_SMALL, "--data", "badbeh"], "squat2.beh"),
    ("train-out-folder", ["train", *T_SMALL, "--out", "emptydir"], "emptydir"),
    ("train-out-under-file", ["train", *T_SMALL, "--out", "afile/x.safetensors"], "afile"),
    ("train-device-bogus", ["train", *T_SMALL, "--device", "bogus"], "--device"),
    ("train-bundled-with-data", ["train", "--bundled", "--data", "onebeh"], "--bundled"),
    ("recognize-symbols-missing", ["recognize", "nope.safetensors", "obs.npz"], "nope.safetensors"),
    ("recognize-symbols-folder", ["recognize", "folder.safetensors", "obs.npz"], "folder.safetensors"),
    ("recognize-symbols-text", ["recognize", "text.safetensors", "obs.npz"], "text.safetensors"),
    ("recognize-symbols-truncated", ["recognize", "trunc.safetensors", "obs.npz"], "trunc.safetensors"),
    ("recognize-obs-missing", ["recognize", "good.safetensors", "nope.npz"], "nope.npz"),
    ("recognize-obs-folder", ["recognize", "good.safetensors", "folder.npz"], "folder.npz"),
    ("recognize-obs-no-uv-npz", ["recognize", "good.safetensors", "nouv.npz"], "nouv.npz"),
    ("recognize-obs-no-uv-pt", ["recognize", "good.safetensors", "nouv.pt"], "nouv.pt"),
    ("recognize-obs-no-uv-safetensors", ["recognize", "good.safetensors", "nouv.safetensors"], "nouv.safetensors"),
    ("recognize-obs-text-pt", ["recognize", "good.safetensors", "text.pt"], "text.pt"),
    ("recognize-obs-pickled-pt", ["recognize", "good.safetensors", "pickled.pt"], "pickled.pt"),
    ("recognize-obs-list-pt", ["recognize", "good.safetensors", "list.pt"], "list.pt"),
    ("recognize-obs-truncated-safetensors", ["recognize", "good.safetensors", "obstrunc.safetensors"],
     "obstrunc.safetensors"),
    ("recognize-obs-npy-renamed-npz", ["recognize", "good.safetensors", "renamed.npz"], "renamed.npz"),
    ("recognize-obs-uv-shape", ["recognize", "good.safetensors", "uvshape.npz"], r"uvshape.npz|uv"),
    ("recognize-obs-uv-complex", ["recognize", "good.safetensors", "uvcomplex.npz"], r"uvcomplex.npz|uv"),
    ("recognize-obs-unknown-suffix", ["recognize", "good.safetensors", "afile"], "afile"),
    ("recognize-camera-missing", ["recognize", "good.safetensors", "obs.npz", "--camera", "nope.json"], "nope.json"),
    ("recognize-camera-bad-json", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-bad.json"],
     "cam-bad.json"),
    ("recognize-camera-list", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-list.json"],
     "cam-list.json"),
    ("recognize-camera-missing-field", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-missing.json"],
     "cam-missing.json"),
    ("recognize-camera-negative-focal", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-negative.json"],
     "cam-negative.json"),
    ("recognize-camera-unknown-field", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-unknown.json"],
     "cam-unknown.json"),
    ("recognize-camera-string", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-string.json"],
     "cam-string.json"),
    ("recognize-camera-nan", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-nan.json"], "cam-nan.json"),
    ("recognize-camera-folder", ["recognize", "good.safetensors", "obs.npz", "--camera", "emptydir"], "emptydir"),
    ("recognize-noise-negative", ["recognize", "good.safetensors", "obs.npz", "--noise-px", "-1"], "noise"),
    ("recognize-noise-nan", ["recognize", "good.safetensors", "obs.npz", "--noise-px", "nan"], "noise"),
    ("recognize-noise-inf", ["recognize", "good.safetensors", "obs.npz", "--noise-px", "inf"], "noise"),
    ("recognize-device-bogus", ["recognize", "good.safetensors", "obs.npz", "--device", "bogus"], "--device"),
    ("recognize-out-folder", ["recognize", "good.safetensors", "obs.npz", "--out", "emptydir"], "emptydir"),
    ("recognize-out-under-file", ["recognize", "good.safetensors", "obs.npz", "--out", "afile/r.npz"], "afile"),
    ("export-symbols-missing", ["export", "nope.safetensors", "x.json"], "nope.safetensors"),
    ("export-symbols-text", ["export", "text.safetensors", "x.json"], "text.safetensors"),
    ("export-symbols-folder", ["export", "folder.safetensors", "x.npz"], "folder.safetensors"),
    ("export-out-suffix", ["export", "good.safetensors", "x.txt"], "x.txt"),
    ("export-out-folder-json", ["export", "good.safetensors", "emptydir"], "emptydir"),
    ("export-out-under-file", ["export", "good.safetensors", "afile/x.json"], "afile"),
    ("export-out-under-file-npz", ["export", "good.safetensors", "afile/x.npz"], "afile"),
    ("simulate-views-bogus", ["simulate", "--views", "bogus"], "--views"),
    ("simulate-views-random-zero", ["simulate", "--views", "random:0"], "--views"),
    ("simulate-views-random-negative", ["simulate", "--views", "random:-3"], "--views"),
    ("simulate-views-random-text", ["simulate", "--views", "random:x"], "--views"),
    ("simulate-noise-negative", ["simulate", "--noise-px", "-1"], "--noise-px"),
    ("simulate-noise-nan", ["simulate", "--noise-px", "nan"], "--noise-px"),
    ("simulate-smoothing-negative", ["simulate", "--smoothing", "-1"], "--smoothing"),
    ("simulate-smoothing-nan", ["simulate", "--smoothing", "nan"], "--smoothing"),
    ("simulate-symbols-missing", ["simulate", "--symbols", "nope.safetensors"], "nope.safetensors"),
    ("simulate-symbols-text", ["simulate", "--symbols", "text.safetensors"], "text.safetensors"),
    ("simulate-data-missing", ["simulate", "--data", "nope"], "nope"),
    ("simulate-data-empty", ["simulate", "--data", "emptydir"], "emptydir"),
    ("simulate-data-one-pattern", ["simulate", "--data", "onebeh"], r"onebeh|test|split|pattern"),
    ("simulate-device-bogus", ["simulate", "--device", "bogus"], "--device"),
    ("simulate-out-file", ["simulate", "--out", "afile"], "afile"),
    ("space-symbols-missing", ["space", "nope.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5"], "nope.safetensors"),
    ("space-symbols-text", ["space", "text.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5"], "text.safetensors"),
    ("space-symbols-folder", ["space", "folder.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5"], "folder.safetensors"),
    ("space-dim-zero", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--dim", "0"], "--dim"),
    ("space-dim-too-big", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--dim", "5"], "dim"),
    ("space-samples-one", ["space", "good.safetensors", "--data", "twobeh", "--samples", "1"], "--samples"),
    ("space-frames-zero", ["space", "good.safetensors", "--data", "twobeh", "--frames", "0"], "--frames"),
    ("space-blend-syntax", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--blend", "xyz"], "--blend"),
    ("space-blend-nan", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--blend", "squat:nan,punch:1"], "blend"),
    ("space-blend-unknown", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--blend", "bogus:1"], r"blend|bogus"),
    ("space-blend-not-summing", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--blend", "squat:0.3"], r"blend|sum"),
    ("space-data-missing", ["space", "good.safetensors", "--data", "nope"], "nope"),
    ("space-data-other-labels", ["space", "good.safetensors", "--data", "onebeh", "--samples", "4", "--frames", "5"],
     r"onebeh|squat|punch|label|test|split"),
    ("space-out-folder", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--out", "emptydir"], "emptydir"),
    ("space-out-under-file", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--out", "afile/m.png"], "afile"),
    ("space-device-bogus", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--device", "bogus"], "--device"),
    ("render-frames-zero", ["render", "--frames", "0", "--data", "onebeh"], "--frames"),
    ("render-frames-negative", ["render", "--frames", "-1", "--data", "onebeh"], "--frames"),
    ("render-pattern-negative", ["render", "--pattern", "-1", "--data", "onebeh"], "--pattern"),
    ("render-data-missing", ["render", "--data", "nope"], "nope"),
    ("render-data-empty", ["render", "--data", "emptydir"], "emptydir"),
    ("render-out-file", ["render", "--data", "onebeh", "--out", "afile"], "afile"),
    ("render-device-bogus", ["render", "--data", "onebeh", "--device", "bogus"], "--device"),
]


@pytest.mark.parametrize("argv, names", [pytest.param(a, n, id=i) for i, a, n in CLI_CASES])
def test_cli_rejects(c, tmp_path, capsys, monkeypatch, argv, names):
    """Exit status 2, exactly one line on stderr naming the file or option, no traceback, and no
    file left behind in the working folder."""
    _cli_files(c, tmp_path)
    before = _tree(tmp_path)
    rc, out, err = _cli(argv, capsys, tmp_path, monkeypatch)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert rc == 2, (rc, err)
    assert len(lines) == 1, err
    assert lines[0].startswith("torchmimesis "), lines
    import re
    assert re.search(names, lines[0]), lines[0]
    assert _tree(tmp_path) == before, _tree(tmp_path) ^ before


def test_cli_debug_shows_traceback(c, tmp_path, capsys, monkeypatch):
    """--debug prints the traceback of a failure (for a bug report)."""
    _cli_files(c, tmp_path)
    rc, out, err = _cli(["recognize", "good.safetensors", "text.pt", "--debug"], capsys, tmp_path, monkeypatch)
    assert rc != 0 and "Traceback" in err


@pytest.mark.parametrize("what", ["out-read-only", "beh-unreadable"])
def test_cli_permission_errors(c, tmp_path, what):
    """PermissionError (a read-only --out folder, an unreadable .beh) is one line, status 2."""
    uid = _unprivileged()
    if uid is None:
        pytest.skip("no unprivileged process to run with")
    _cli_files(c, tmp_path)
    (tmp_path / "ro").mkdir()
    if what == "out-read-only":
        os.chmod(tmp_path / "ro", 0o555)
        argv, names = ["recognize", "--json", "good.safetensors", "obs.npz", "--out", "ro/r.npz"], "ro"
    else:
        os.chmod(tmp_path / "onebeh" / "squat" / "squat1.beh", 0)
        argv, names = ["train", "--json", *T_SMALL, "--data", "onebeh"], "squat1.beh"
    before = _tree(tmp_path)
    prog = f"import sys\nfrom torchmimesis.cli import main\nsys.exit(main({argv!r}))\n"
    r = _run_as(uid, prog, tmp_path)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and names in lines[0], r.stderr
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("label", ["kick/../../x", "../x", "a\\b", "", ".", "..", "con", "a" * 300, "k\x00ick",
                                   "\u00e9t\u00e9", "a b"])
def test_label_file_names_are_sanitised(tmp_path, label):
    """A label becomes a file name inside the folder, whatever it holds."""
    from torchmimesis.files import safe_file_name
    name = safe_file_name(label)
    assert name and "/" not in name and "\\" not in name and "\x00" not in name and not name.startswith(".")
    assert (tmp_path / (name + ".png")).resolve().parent == tmp_path.resolve()


def test_cli_render_labels_stay_inside_out(c, tmp_path, capsys, monkeypatch):
    """Labels such as 'kick/../../x' become file names inside --out: nothing is written elsewhere."""
    for i, lab in enumerate(["kick/../../x", "../up", "a b"]):
        _write_beh(tmp_path / "data" / f"m{i}" / f"m{i}.beh", c.ds["squat"][0][:6], label=lab)
    before = _tree(tmp_path)
    rc, out, err = _cli(["render", "--data", "data", "--out", "out", "--frames", "2"], capsys, tmp_path, monkeypatch)
    assert rc == 0, err
    new = _tree(tmp_path) - before
    assert new and all(p == "out" or p.startswith("out/") for p in new), new
    assert len([p for p in new if p.endswith(".png")]) == 3


@pytest.mark.parametrize("command", ["export-json", "export-npz", "recognize-out", "train"])
def test_cli_interrupt_leaves_nothing(c, tmp_path, capsys, monkeypatch, command):
    """Ctrl-C while a file is being written: exit status 130, one line, no file left behind."""
    import torchmimesis.files as files

    _cli_files(c, tmp_path)
    before = _tree(tmp_path)

    def interrupted(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(files.os, "fsync", interrupted)
    argv = {"export-json": ["export", "good.safetensors", "x.json"],
            "export-npz": ["export", "good.safetensors", "x.npz"],
            "recognize-out": ["recognize", "good.safetensors", "obs.npz", "--out", "r.npz"],
            "train": ["train", *T_SMALL, "--data", "twobeh", "--out", "t.safetensors"]}[command]
    rc, out, err = _cli(argv, capsys, tmp_path, monkeypatch)
    assert rc == 130, err
    assert "Traceback" not in err and len([ln for ln in err.splitlines() if ln.strip()]) == 1, err
    assert _tree(tmp_path) == before, _tree(tmp_path) ^ before


# ------------------------------------------------------------------------------ more files

def _obs_files(c, d: Path) -> dict:
    """name -> (path, what the ValueError names) of observation files the reader must refuse."""
    from safetensors.torch import save_file
    uv, vis = c.uv.numpy(), c.vis.numpy()
    out = {}

    def npz(name, **arrays):
        np.savez(d / name, **arrays)
        out[name] = d / name

    npz("no-uv.npz", visible=vis)
    npz("uv-bool.npz", uv=uv > 0)
    npz("uv-rank2.npz", uv=uv[:, :, 0])
    npz("uv-last3.npz", uv=np.concatenate([uv, uv[..., :1]], -1))
    npz("uv-T0.npz", uv=uv[:0])
    npz("uv-K0.npz", uv=uv[:, :0])
    npz("uv-strings.npz", uv=np.array([["a", "b"]]))
    npz("visible-shape.npz", uv=uv, visible=vis[:, :5])
    npz("visible-values.npz", uv=uv, visible=vis.astype(float) * 2)
    npz("nan-visible.npz", uv=np.where(vis[..., None], np.nan, uv), visible=vis)
    npz("uv-complex.npz", uv=uv.astype(complex), visible=vis)
    (d / "pickled.npz").write_bytes(b"\x80\x04K\x01.")
    out["pickled.npz"] = d / "pickled.npz"
    buf = io.BytesIO()
    np.save(buf, np.array([{"uv": 1}], dtype=object), allow_pickle=True)
    import zipfile
    with zipfile.ZipFile(d / "object-array.npz", "w") as z:
        z.writestr("uv.npy", buf.getvalue())
    out["object-array.npz"] = d / "object-array.npz"
    save_file({"visible": torch.tensor(vis)}, d / "no-uv.safetensors")
    out["no-uv.safetensors"] = d / "no-uv.safetensors"
    save_file({"uv": torch.tensor(uv)[:, :, 0].contiguous()}, d / "uv-rank2.safetensors")
    out["uv-rank2.safetensors"] = d / "uv-rank2.safetensors"
    torch.save({"uv": torch.tensor(uv), "visible": torch.tensor(vis)[:, :3]}, d / "visible-shape.pt")
    out["visible-shape.pt"] = d / "visible-shape.pt"
    torch.save(torch.tensor(uv), d / "bare-tensor.pt")
    out["bare-tensor.pt"] = d / "bare-tensor.pt"
    with open(d / "pickled-class.pt", "wb") as fh:
        pickle.dump(SimpleNamespace(uv=1), fh)
    out["pickled-class.pt"] = d / "pickled-class.pt"
    (d / "obs.txt").write_text("uv")
    out["obs.txt"] = d / "obs.txt"
    return out


OBS_KINDS = ["no-uv.npz", "uv-bool.npz", "uv-rank2.npz", "uv-last3.npz", "uv-T0.npz", "uv-K0.npz", "uv-strings.npz",
             "visible-shape.npz", "visible-values.npz", "nan-visible.npz", "uv-complex.npz", "pickled.npz",
             "object-array.npz", "no-uv.safetensors", "uv-rank2.safetensors", "visible-shape.pt", "bare-tensor.pt",
             "pickled-class.pt", "obs.txt"]


@pytest.mark.parametrize("name", OBS_KINDS)
def test_load_observation_refuses_bad_file(c, tmp_path, name):
    """Observation files: one ValueError naming the file (never a pickle executed)."""
    from torchmimesis.data import load_observation
    p = _obs_files(c, tmp_path)[name]
    with pytest.raises(ValueError, match=p.name):
        load_observation(p)


def test_load_observation_n_markers(c, tmp_path):
    from torchmimesis.data import load_observation
    np.savez(tmp_path / "o.npz", uv=c.uv.numpy(), visible=c.vis.numpy())
    with pytest.raises(ValueError, match="o.npz"):
        load_observation(tmp_path / "o.npz", n_markers=5)
    uv, vis = load_observation(tmp_path / "o.npz", n_markers=16)
    assert torch.equal(vis, c.vis) and torch.equal(torch.isnan(uv), torch.isnan(c.uv))
    torch.testing.assert_close(uv[vis], c.uv[vis])


@pytest.mark.parametrize("suffix", [".npz", ".pt", ".safetensors"])
def test_load_observation_formats_agree(c, tmp_path, suffix):
    """The three formats give the same observation; without 'visible' it is where uv is finite."""
    from safetensors.torch import save_file
    from torchmimesis.data import load_observation
    p = tmp_path / f"o{suffix}"
    if suffix == ".npz":
        np.savez(p, uv=c.uv.numpy())
    elif suffix == ".pt":
        torch.save({"uv": c.uv}, p)
    else:
        save_file({"uv": c.uv.contiguous()}, p)
    uv, vis = load_observation(p)
    assert torch.equal(vis, c.vis)
    torch.testing.assert_close(uv[vis], c.uv[vis])


@pytest.fixture(scope="module")
def space_file(c, tmp_path_factory):
    d = tmp_path_factory.mktemp("space")
    return _space(c).save(d / "space.safetensors")


@pytest.mark.parametrize("kind", ["missing", "folder", "empty", "random", "truncated", "symbols-file", "text",
                                  "other-symbols"])
def test_space_load_refuses_bad_file(c, tmp_path, space_file, kind):
    """SymbolSpace.load: a bad file, or a space of other symbols, is refused naming the file or
    the symbols (FileNotFoundError / IsADirectoryError for a missing path or a folder)."""
    p = tmp_path / "s.safetensors"
    symbols = c.syms
    if kind == "folder":
        p.mkdir()
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "random":
        p.write_bytes(bytes(range(256)) * 3)
    elif kind == "truncated":
        p.write_bytes(space_file.read_bytes()[:-20])
    elif kind == "symbols-file":
        p.write_bytes(c.file.read_bytes())
    elif kind == "text":
        p.write_text("a space")
    elif kind == "other-symbols":
        p.write_bytes(space_file.read_bytes())
        symbols = _fit(c, seed=3, n_iter=1)
    exc = (FileNotFoundError, IsADirectoryError, ValueError) if kind in ("missing", "folder") else ValueError
    with pytest.raises(exc, match=r"s\.safetensors|symbols"):
        tm.SymbolSpace.load(p, symbols)


def test_space_save_load_round_trip(c, space_file):
    s = tm.SymbolSpace.load(space_file, c.syms)
    torch.testing.assert_close(s.coordinates, _space(c).coordinates)
    torch.testing.assert_close(s.distances, _space(c).distances)


@pytest.fixture(scope="module")
def exported(c, tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    return tm_export.save(tm_rec.JointRecognizer(c.syms), d / "j.pt", format="torchscript")


@pytest.mark.parametrize("kind", ["no-sidecar", "sidecar-not-json", "sidecar-other-format", "sidecar-newer",
                                  "model-changed", "renamed-suffix", "sidecar-wrong-sha", "missing-model"])
def test_export_load_refuses_bad_file(c, tmp_path, exported, kind):
    """export.load checks the model file against its sidecar before loading it."""
    model, side = exported
    p = tmp_path / "j.pt"
    p.write_bytes(model.read_bytes())
    sp = tmp_path / "j.pt.json"
    sp.write_text(side.read_text())
    info = json.loads(side.read_text())
    if kind == "no-sidecar":
        sp.unlink()
    elif kind == "sidecar-not-json":
        sp.write_text("{not json")
    elif kind == "sidecar-other-format":
        sp.write_text(json.dumps(dict(info, format="other")))
    elif kind == "sidecar-newer":
        sp.write_text(json.dumps(dict(info, format_version=99)))
    elif kind == "model-changed":
        p.write_bytes(model.read_bytes() + b"\0")
    elif kind == "renamed-suffix":
        p2 = tmp_path / "j.pt2"
        p.rename(p2)
        sp.rename(tmp_path / "j.pt2.json")
        p = p2
    elif kind == "sidecar-wrong-sha":
        sp.write_text(json.dumps(dict(info, sha256="0" * 64)))
    elif kind == "missing-model":
        p.unlink()
    with pytest.raises((ValueError, FileNotFoundError), match=r"j\.pt"):
        tm_export.load(p)


def test_export_round_trip_scores(c, exported):
    """The loaded file scores as the symbols do (the reference: ProtoSymbols.log_likelihood)."""
    fn, info = tm_export.load(exported[0])
    x = torch.cat([c.x, c.x])
    mask = torch.ones_like(x, dtype=torch.bool)
    mask[1, 3:, :4] = False
    L = torch.tensor([10, 7])
    torch.testing.assert_close(fn(x, mask, L), c.syms.log_likelihood(x, mask, L))
    assert info.get("names", c.syms.names) == c.syms.names
