"""What the bad-input catalogue (tests/test_bad_*.py) shares: the small good inputs every case
starts from, the mutations that turn a good value into a bad one of each class, and the
:class:`Catalogue` of cases with the one rule that judges them.

A case is one call with one bad argument (the others good). It must raise ``ValueError`` or
``TypeError`` whose message names the argument; or, where a case carries a ``check``, it may
instead return a result that the check compares with an independent reference (a closed form,
the same call on the plain input).
"""
from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import torchmimesis as tm
from torchmimesis import (Camera, GaussianMixtureHMM, Humanoid, Mimesis, ProtoSymbols, observe,
                          synthetic_motions, transform_points)

NAN, INF = float("nan"), float("inf")
ERR = (ValueError, TypeError)
F64 = torch.float64
ASSETS = Path(tm.__file__).resolve().parent / "assets"


# ------------------------------------------------------------------------------ the good inputs

def context(d: Path) -> SimpleNamespace:
    """Small good inputs for every entry point, files written in ``d``: two joint-space symbols
    (3 states, 1 mixture, fitted on 20 frames of two synthetic motions) and their Mimesis, the
    bundled humanoid and camera, one observation of 12 frames from the paper's first view, a
    small D = 3 mixture model, a saved symbol file and a ``.beh`` file."""
    from torchmimesis.viewpoints import paper_views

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
    return SimpleNamespace(h=h, cam=cam, syms=syms, ds=ds, T_CD=T_CD, theta=theta, uv=uv, vis=vis, mim=mim,
                           p_D=p_D, p_C=transform_points(T_CD, p_D), small=small, cart=mim.cartesian,
                           x=ds["squat"][0][None, :10].clone(), uv_ok=uv[vis],
                           beh=write_beh(d / "m" / "squat1.beh", ds["squat"][0]),
                           file=syms.save(d / "s.safetensors"))


def write_beh(path: Path, theta, label=None) -> Path:
    """A ``.beh`` file of the joint angles ``theta [T, 20]`` (full header, 17 digits)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = "\n".join("33," + ",".join(f"{v:.17g}" for v in r) for r in theta.tolist())
    head = f"#dof 20\n#num_of_poses {theta.shape[0]}\n#sampling_time 33\n#angle_type 1\n"
    if label:
        head += f"#label {label}\n"
    path.write_text(head + rows + "\n")
    return path


def params(c) -> dict:
    """Copies of the good symbols' five parameter tensors."""
    return {k: getattr(c.syms, k).clone() for k in ("startprob", "transmat", "weights", "means", "covars")}


def with_params(c, **kw) -> ProtoSymbols:
    """ProtoSymbols of the good parameters with some replaced (``names=`` too)."""
    p = params(c)
    p.update(kw)
    return ProtoSymbols(p["startprob"], p["transmat"], p["weights"], p["means"], p["covars"],
                        names=kw.pop("names", c.syms.names))


def dataset(c) -> dict:
    """A copy of the good dataset (two classes of two 20-frame sequences)."""
    return {k: [s.clone() for s in v] for k, v in c.ds.items()}


def fit_small(c, data=None, **kw) -> ProtoSymbols:
    """ProtoSymbols.fit with small options (3 states, 1 mixture, 2 iterations) unless given."""
    kw = dict(dict(n_states=3, n_mix=1, n_iter=2, progress=False), **kw)
    return ProtoSymbols.fit(dataset(c) if data is None else data, **kw)


def space_of(c):
    """The SymbolSpace of the good symbols (built once)."""
    if not hasattr(c, "space"):
        c.space = tm.SymbolSpace.fit(c.syms, n_samples=4, n_frames=8)
    return c.space


# ------------------------------------------------------------------------------ random models

def random_symbols(rng, K, N, M, D, dtype=F64):
    """Random stochastic A, pi, c and SPD covariances (no topology zeros)."""
    A = rng.dirichlet(np.ones(N), size=(K, N))
    pi = rng.dirichlet(np.ones(N), size=K)
    w = rng.dirichlet(np.ones(M), size=(K, N))
    mu = rng.normal(size=(K, N, M, D))
    L = rng.normal(size=(K, N, M, D, D)) * 0.5
    cov = L @ np.swapaxes(L, -1, -2) + 0.3 * np.eye(D)
    t = lambda a: torch.tensor(a, dtype=dtype)  # noqa: E731
    return ProtoSymbols(t(pi), t(A), t(w), t(mu), t(cov), names=[f"s{k}" for k in range(K)])


# ------------------------------------------------------------------------------ file permissions

_DROP = ["setpriv", "--bounding-set=-dac_override,-dac_read_search", "--inh-caps=-dac_override,-dac_read_search"]


def unprivileged():
    """The command prefix of a process that file permissions apply to (root bypasses them), or
    None when there is none (root without setpriv)."""
    if os.geteuid() != 0:
        return []
    import shutil
    return _DROP if shutil.which("setpriv") else None


def run_as(prefix, code, cwd):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(prefix + [sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=300)


# ------------------------------------------------------------------------------ URDF text

URDF = (ASSETS / "humanoid.urdf").read_text()
_ENTITY = '<?xml version="1.0"?>\n<!DOCTYPE robot [<!ENTITY z "0.5">]>\n'
_LAUGHS = ('<?xml version="1.0"?>\n<!DOCTYPE lolz [<!ENTITY lol "lol">'
           + "".join(f'<!ENTITY lol{i} "{("&lol%s;" % (i - 1 if i > 1 else "")) * 10}">' for i in range(1, 6))
           + "]>\n")
_BODY = URDF.split("?>", 1)[1] if URDF.lstrip().startswith("<?xml") else URDF
#: kind -> URDF text every entry must refuse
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


def marker_lists():
    """(markers, static markers) of the bundled humanoid."""
    h = Humanoid.default()
    return list(h.marker_names), list(h.static_marker_names)


# ------------------------------------------------------------------------------ the classes

def with_nan(v):
    """``v`` with its first entry NaN."""
    v = v.clone()
    v.reshape(-1)[0] = NAN
    return v


def with_inf(v):
    """``v`` with its first entry -inf."""
    v = v.clone()
    v.reshape(-1)[0] = -INF
    return v


#: class -> mutation of a good real tensor into a bad one of that class
FLOAT_CLASSES = {
    "list": lambda v: v.tolist(),
    "numpy": lambda v: v.numpy(),
    "complex": lambda v: v.to(torch.complex128),
    "int64": lambda v: v.round().long(),
    "bool": lambda v: v != 0,
    "float16": lambda v: v.half(),
    "nan": with_nan,
    "inf": with_inf,
}

#: class -> mutation of a good bool mask into a bad one
BOOL_CLASSES = {
    "list": lambda v: v.tolist(),
    "float": lambda v: v.double(),
    "int64": lambda v: v.long(),
    "shape": lambda v: v[..., :-1],
}

#: shape mutations of an argument with leading batch dimensions ``[..., n]``
RANK0 = {"rank0": lambda v: v.reshape(-1)[0], "size": lambda v: v[..., :-1]}
#: shape mutations of an argument of a fixed number of dimensions
FIXED = {"rank+1": lambda v: v[None], "rank-1": lambda v: v[0], "size": lambda v: v[..., :-1]}

#: class -> (lengths for T padded frames and one sequence, what the message names)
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


def assert_close_to(a, b):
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
            assert_close_to(x, y)
    elif isinstance(b, ProtoSymbols):
        assert_close_to(a.means, b.means)
        assert_close_to(a.covars, b.covars)
    elif isinstance(b, GaussianMixtureHMM):
        assert_close_to(a.means, b.means)
    elif isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-3, abs_tol=1e-3) or (math.isnan(a) and math.isnan(b))


def non_finite(r) -> bool:
    """Some value of the result is NaN or infinite (the non-finite input was not made finite)."""
    if isinstance(r, torch.Tensor):
        return bool((~torch.isfinite(r)).any()) if r.is_floating_point() else False
    if isinstance(r, (tuple, list)):
        return any(non_finite(x) for x in r)
    return False


class Catalogue:
    """The cases of one test module: ``reject`` adds one, ``tensor_arg`` one per class of bad
    tensor; ``cases`` are the ``pytest.param(call, match, check)`` for :func:`run_case`."""

    def __init__(self):
        self.cases: list = []

    def reject(self, id_, call, match, check=None):
        """A case: ``call(c)`` raises ValueError/TypeError naming ``match``; or, when ``check``
        is given, it may instead return a result that ``check(c, result)`` accepts. A bare name
        is matched as a whole word (``p`` must not match the ``p`` of "expected")."""
        if re.fullmatch(r"\w+", match):
            match = rf"\b{match}\b"
        self.cases.append(pytest.param(call, match, check, id=id_))

    def tensor_arg(self, prefix, name, good, call, *, classes=FLOAT_CLASSES, skip=(), shapes=None, match=None,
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
                check = (lambda good: lambda c, r: assert_close_to(r, call(c, good(c).half().to(good(c).dtype))))(good)
            elif cls in ("nan", "inf") and nan == "propagate":
                check = lambda c, r: non_finite(r) or pytest.fail("a non-finite input gave an all-finite result")
            elif cls in ("nan", "inf") and nan == "false":
                check = lambda c, r: (not bool(r.reshape(-1)[0])) or pytest.fail("a NaN point was called visible")
            self.reject(f"{prefix}-{name}-{cls}", (lambda mut: lambda c: call(c, mut(good(c))))(mut), match or name,
                        check)


def run_case(c, call, match, check):
    """The rule of every case (see :meth:`Catalogue.reject`)."""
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
