"""The bad-input catalogue, part two: the models (the Gaussian scorers, the propagations, one
HMM, the proto-symbols' construction, training, scoring and generation, the pure recursions of
inference.py, the proto-symbol space, the deployable recognizers and their export) against every
class of bad input; the valid-but-unusual inputs of the models against independent references
(brute-force enumeration, the plain input). See tests/test_bad_inputs.py for the rule.
"""
from __future__ import annotations

import pytest
import torch

import torchmimesis as tm
from torchmimesis import (GaussianMixtureHMM, GaussianScorer, ProtoSymbols, check_rigid, cholesky_safe,
                          condition_gaussian, estimate_pose, gmm_component_log_prob, gmm_log_prob,
                          propagate_linearized, propagate_monte_carlo, propagate_unscented, sequence_poses,
                          visibility)
from torchmimesis import export as tm_export
from torchmimesis import inference as tm_inf
from torchmimesis import recognizers as tm_rec

from catalogue import (BOOL_CLASSES, ERR, F64, FIXED, FLOAT_CLASSES, INF, LENGTHS, NAN, Catalogue, assert_close_to,
                       context, dataset, fit_small, params, run_case, space_of, with_nan, with_params)

CAT = Catalogue()
reject, tensor_arg = CAT.reject, CAT.tensor_arg


@pytest.fixture(scope="module")
def c(tmp_path_factory):
    """The small good inputs of catalogue.context."""
    return context(tmp_path_factory.mktemp("good"))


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
for cls, (mk, m) in LENGTHS.items():
    for meth in ("log_likelihood", "recognize", "viterbi", "generate"):
        reject(f"ProtoSymbols.{meth}-lengths-{cls}",
               (lambda meth, mk: lambda c: getattr(c.syms, meth)(c.x, lengths=mk(c.x.shape[1])))(meth, mk), m)
    reject(f"GaussianMixtureHMM.log_likelihood-lengths-{cls}",
           (lambda mk: lambda c: _H(c).log_likelihood(c.x, lengths=mk(c.x.shape[1])))(mk), m)
    reject(f"Mimesis.imitate_batch-lengths-{cls}",
           (lambda mk: lambda c: c.mim.imitate_batch(c.uv[None], c.vis[None], lengths=mk(c.uv.shape[0])))(mk), m)


# --- the proto-symbols: construction and validation of the parameters


for arg in ("startprob", "transmat", "weights", "means", "covars"):
    tensor_arg("ProtoSymbols", arg, (lambda arg: lambda c: getattr(c.syms, arg).clone())(arg),
               (lambda arg: lambda c, v: with_params(c, **{arg: v}))(arg),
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
        return with_params(c, covars=cov)
    return f


for kind in ("non-symmetric", "negative-definite", "zero", "indefinite"):
    reject(f"ProtoSymbols-covars-{kind}", _covars_bad(kind), "covars")
reject("ProtoSymbols-startprob-not-summing-to-1", lambda c: with_params(c, startprob=c.syms.startprob * 0.5), "startprob")
reject("ProtoSymbols-transmat-negative", lambda c: with_params(c, transmat=c.syms.transmat - 0.1), "transmat")
reject("ProtoSymbols-weights-nan", lambda c: with_params(c, weights=with_nan(c.syms.weights)), "weights")
reject("ProtoSymbols-K0", lambda c: with_params(c, **{k: v[:0] for k, v in params(c).items()}, names=[]), r"K|symbol|means")
reject("ProtoSymbols-names-count", lambda c: with_params(c, names=["a"]), "names")
reject("ProtoSymbols-names-duplicate", lambda c: with_params(c, names=["a", "a"]), "names")
reject("ProtoSymbols-names-string", lambda c: with_params(c, names="ab"), "names")
reject("ProtoSymbols-space-unknown", lambda c: ProtoSymbols(*params(c).values(), names=c.syms.names, space="bogus"),
       "space")
reject("ProtoSymbols-meta-not-json", lambda c: ProtoSymbols(*params(c).values(), names=c.syms.names, meta={"a": object()}),
       "meta")
reject("ProtoSymbols-means-float16-all", lambda c: ProtoSymbols(*[v.half() for v in params(c).values()],
                                                                names=c.syms.names), r"means|dtype|float")


# --- the proto-symbols: training

def _seq(mut):
    def f(c):
        d = dataset(c)
        d["squat"][0] = mut(d["squat"][0])
        return fit_small(c, d)
    return f


for cls, mut in dict(FLOAT_CLASSES, **{"rank3": lambda v: v[None], "rank1": lambda v: v[0],
                                       "D-mismatch": lambda v: v[:, :-1], "T0": lambda v: v[:0]}).items():
    reject(f"ProtoSymbols.fit-dataset-{cls}", _seq(mut), "dataset")
reject("ProtoSymbols.fit-dataset-list", lambda c: fit_small(c, list(c.ds.values())), "dataset")
reject("ProtoSymbols.fit-dataset-empty", lambda c: fit_small(c, {}), "dataset")
reject("ProtoSymbols.fit-dataset-empty-class", lambda c: fit_small(c, {"a": [], "b": c.ds["punch"]}), "dataset")
reject("ProtoSymbols.fit-dataset-too-short", lambda c: fit_small(c, {"a": [c.ds["squat"][0][:2]]}), r"dataset|frames")
reject("ProtoSymbols.fit-dataset-huge-values", lambda c: fit_small(c, {k: [s * 1e170 for s in v] for k, v in c.ds.items()}),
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
        reject(f"ProtoSymbols.fit-{opt}-{v!r}", (lambda opt, v: lambda c: fit_small(c, **{opt: v}))(opt, v), opt)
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


# --- ProtoSymbols.load and save options
for v in (torch.int64, torch.float16, torch.complex128, torch.bool, "float64"):
    reject(f"ProtoSymbols.load-dtype-{v!r}", (lambda v: lambda c: ProtoSymbols.load(c.file, dtype=v))(v), "dtype")
reject("ProtoSymbols.load-device-bogus", lambda c: ProtoSymbols.load(c.file, device="bogus"), "device")
reject("ProtoSymbols.load-path-int", lambda c: ProtoSymbols.load(3), "path")
reject("ProtoSymbols.save-path-int", lambda c: c.syms.save(3), "path")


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


# --- the proto-symbol space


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
           lambda c, v: space_of(c).locate(v, [c.x.shape[1]]), shapes=FIXED, skip=("float16",))
for cls, (mk, m) in LENGTHS.items():
    if cls in ("too-long",):
        continue
    reject(f"SymbolSpace.locate-lengths-{cls}",
           (lambda mk: lambda c: space_of(c).locate(c.syms.log_likelihood(c.x), mk(c.x.shape[1])))(mk), m)
    reject(f"SymbolSpace.locate_motion-lengths-{cls}",
           (lambda mk: lambda c: space_of(c).locate_motion(c.x, lengths=mk(c.x.shape[1])))(mk), m)
tensor_arg("SymbolSpace.locate_motion", "x", lambda c: c.x, lambda c, v: space_of(c).locate_motion(v), shapes=FIXED,
           skip=("float16",))
tensor_arg("SymbolSpace.nearest", "points", lambda c: space_of(c).coordinates.clone(),
           lambda c, v: space_of(c).nearest(v), shapes={"rank-1": lambda v: v[0], "rank+1": lambda v: v[None]},
           skip=("float16",))
for kind, w in {"not-summing": {"squat": 0.3}, "nan": {"squat": NAN, "punch": 1.0}, "unknown": {"bogus": 1.0},
                "string": "squat", "count": [1.0], "bool": {"squat": True}, "tensor-2d": torch.ones(1, 2) / 2,
                "inf": [INF, -INF], "none": None}.items():
    reject(f"SymbolSpace.synthesize-weights-{kind}", (lambda w: lambda c: space_of(c).synthesize(w))(w), "weights")
    reject(f"SymbolSpace.generate-weights-{kind}", (lambda w: lambda c: space_of(c).generate(w))(w), "weights")
for v in (0, -1, True, 2.5):
    reject(f"SymbolSpace.generate-n_frames-{v!r}",
           (lambda v: lambda c: space_of(c).generate({"squat": 0.5, "punch": 0.5}, v))(v), "n_frames")
for kind, pt in {"string": "ab", "nan": [NAN], "size": [0.0, 0.0, 0.0], "complex": [1j], "2d": [[0.0]]}.items():
    reject(f"SymbolSpace.point_to_weights-point-{kind}", (lambda pt: lambda c: space_of(c).point_to_weights(pt))(pt),
           "point")
reject("SymbolSpace.point_to_weights-n_nearest-0", lambda c: space_of(c).point_to_weights([0.0], n_nearest=0),
       "n_nearest")


# --- the deployable recognizers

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
reject("ProtoSymbols-names-empty-string", lambda c: with_params(c, names=["", "b"]), "names")
reject("ProtoSymbols-names-none", lambda c: with_params(c, names=None), "names")
reject("ProtoSymbols.fit-dataset-empty-name", lambda c: fit_small(c, {"": c.ds["squat"], "b": c.ds["punch"]}), "dataset")
reject("ProtoSymbols.fit-dataset-int-name", lambda c: fit_small(c, {1: c.ds["squat"], "b": c.ds["punch"]}), "dataset")
reject("ProtoSymbols.index-unknown", lambda c: c.syms.index("bogus"), r"symbol|bogus")


# --- the pure HMM recursions (log space: -inf is a zero probability and valid, +inf and NaN are not)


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


# --- parameters that enter after construction: load_state_dict, set_params
def _state(c, **kw):
    sd = {k: v.clone() for k, v in c.syms.state_dict().items()}
    sd.update(kw)
    s = with_params(c)
    s.load_state_dict(sd)
    return s


for kind, mut in {"negative": lambda v: -v, "nan": with_nan, "asymmetric": lambda v: v + torch.triu(torch.ones_like(v), 1),
                  "zero": lambda v: v * 0}.items():
    reject(f"ProtoSymbols.load_state_dict-covars-{kind}",
           (lambda mut: lambda c: _state(c, covars=mut(c.syms.covars.clone())))(mut), "covars")
    reject(f"GaussianMixtureHMM.set_params-covars-{kind}",
           (lambda mut: lambda c: _H(c).set_params(_H(c).startprob, _H(c).transmat, _H(c).weights, _H(c).means,
                                                   mut(_H(c).covars.clone())))(mut), "covars")
reject("ProtoSymbols.load_state_dict-transmat-not-stochastic", lambda c: _state(c, transmat=c.syms.transmat * 3),
       "transmat")
reject("GaussianMixtureHMM.set_params-weights-negative",
       lambda c: _H(c).set_params(_H(c).startprob, _H(c).transmat, -_H(c).weights, _H(c).means, _H(c).covars), "weights")


@pytest.mark.parametrize("call, match, check", CAT.cases)
def test_rejects(c, call, match, check):
    """The call raises ValueError or TypeError and the message names the argument (or, for a
    case with a ``check``, returns a result the independent reference accepts)."""
    run_case(c, call, match, check)


# ------------------------------------------------------------------------------ valid but unusual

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
    a = fit_small(c, {"a": torch.stack(c.ds["squat"]), "b": c.ds["punch"]})
    b = fit_small(c, {"a": list(c.ds["squat"]), "b": c.ds["punch"]})
    assert_close_to(a, b)
    assert a.fit_history == pytest.approx(b.fit_history)
    assert a.meta["n_sequences"]["a"] == len(c.ds["squat"])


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
