"""The bad-input catalogue, part one: the camera pipeline (the camera, rigid transforms, the
simulator, the body and its URDF text, the conversions of the symbols, pose estimation, the
recognizer and its options, the synthetic motions and the loaders' options) against every class
of bad input.

Each case is one call with one bad argument (the others good); it must raise ``ValueError`` or
``TypeError`` whose message names the argument, or (a case with a check) return what an
independent reference gives. The classes: not a tensor, complex, integer / bool dtype, float16,
wrong rank or size, NaN, +-inf, empty (T = 0, B = 0, K = 0); sequence lengths that are floats,
bools, out of ``[1, T]`` or not one per sequence; ``T_CD`` with a wrong last row, not
orthonormal, a reflection, too few for the batch; options that are bools, NaN, inf, negative,
out of range, unknown names or unknown options; URDF text with a DOCTYPE or ENTITY. The shared
machinery is tests/catalogue.py; the models are tests/test_bad_models.py, the files
tests/test_bad_files.py, the command line tests/test_bad_cli.py.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torchmimesis as tm
from torchmimesis import (Camera, Humanoid, Mimesis, MimesisConfig, ProtoSymbols, cartesian_to_spherical,
                          check_rigid, convert_for_view, estimate_pose, invert_transform, load_beh, load_motion_dir,
                          matrix_to_pose, observe, pose_to_matrix, position_error_mm, sequence_poses,
                          symbols_to_cartesian, symbols_to_image, symbols_to_spherical, symbols_transform,
                          synthetic_motions, transform_points, visibility, yaw_error_deg)

from catalogue import (BAD_URDF, BOOL_CLASSES, ERR, F64, FIXED, INF, NAN, RANK0, URDF, Catalogue, assert_close_to,
                       context, fit_small, marker_lists, params, run_case, with_nan)

CAT = Catalogue()
reject, tensor_arg = CAT.reject, CAT.tensor_arg


@pytest.fixture(scope="module")
def c(tmp_path_factory):
    """The small good inputs of catalogue.context."""
    return context(tmp_path_factory.mktemp("good"))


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
reject("Mimesis.imitate_batch-T_CD-nan", lambda c: c.mim.imitate_batch([c.uv], [c.vis], T_CD=with_nan(c.T_CD)[None]),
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
reject("Mimesis-symbols-wrong-dim", lambda c: Mimesis(ProtoSymbols(*params(c).values(), names=c.syms.names).hmm(0), c.h,
                                                      c.cam), "symbols")
reject("Mimesis-symbols-K0", lambda c: Mimesis(_k0(c), c.h, c.cam), r"symbols|K")
reject("Mimesis-symbols-image-space", lambda c: Mimesis(convert_for_view(c.cart, c.T_CD, c.cam), c.h, c.cam),
       r"symbols|space")
reject("Mimesis-humanoid-bogus", lambda c: Mimesis(c.syms, "h", c.cam), "humanoid")
reject("Mimesis-camera-bogus", lambda c: Mimesis(c.syms, c.h, "cam"), "camera")


def _k0(c):
    """Zero symbols: rejected at construction, or a Mimesis over none is rejected."""
    p = {k: v[:0] for k, v in params(c).items()}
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
for kind, text in BAD_URDF.items():
    reject(f"Humanoid-urdf_text-{kind}", (lambda text: lambda c: Humanoid(text, *marker_lists()))(text), r"urdf|DOCTYPE|ENTITY")
    reject(f"Humanoid-urdf_bytes-{kind}", (lambda text: lambda c: Humanoid(text.encode(), *marker_lists()))(text),
           r"urdf|DOCTYPE|ENTITY")
reject("Humanoid-urdf_text-int", lambda c: Humanoid(3, *marker_lists()), "urdf")
reject("Humanoid-markers-unknown", lambda c: Humanoid(URDF, ["bogus"], []), "markers")
reject("Humanoid-markers-string", lambda c: Humanoid(URDF, "waist", []), "markers")
reject("Humanoid-markers-empty", lambda c: Humanoid(URDF, [], []), "markers")
reject("Humanoid-markers-duplicate", lambda c: Humanoid(URDF, ["waist", "waist"], []), "markers")
reject("Humanoid-static-not-marker", lambda c: Humanoid(URDF, ["waist"], ["chest"]), "static_markers")
reject("Humanoid-static-moving", lambda c: Humanoid(URDF, marker_lists()[0], ["l_wrist"]), "static_markers")
reject("Humanoid-head-unknown", lambda c: Humanoid(URDF, *marker_lists(), head="bogus"), "head")
reject("Humanoid-bones-bad", lambda c: Humanoid(URDF, *marker_lists(), bones=[("waist",)]), "bones")
reject("Humanoid-dtype-int", lambda c: Humanoid(URDF, *marker_lists(), dtype=torch.int64), "dtype")


# --- the synthetic motions
for opt, values in {"seed": [1.5, True, "0"], "n_patterns": [0, -1, 1.5, True, "3"],
                    "frames": [(0, 10), (10, 5), (-1, 5), 1.5, (1.5, 3), "ab"], "noise": [-1.0, NAN, INF, True],
                    "motions": [["bogus"], [], "squat"], "dtype": [torch.int64, torch.float16]}.items():
    for v in values:
        reject(f"synthetic_motions-{opt}-{v!r}", (lambda opt, v: lambda c: synthetic_motions(**{opt: v}))(opt, v), opt)


# --- loader options
for v in (0, -1, 1.5, True, "20"):
    reject(f"load_beh-dof-{v!r}", (lambda v: lambda c: load_beh(c.beh, dof=v))(v), "dof")
    reject(f"load_motion_dir-dof-{v!r}", (lambda v: lambda c: load_motion_dir(c.beh.parent, dof=v))(v), "dof")
for v in (torch.int64, torch.bool, torch.complex128, "float64"):
    reject(f"load_beh-dtype-{v!r}", (lambda v: lambda c: load_beh(c.beh, dtype=v))(v), "dtype")
    reject(f"load_motion_dir-dtype-{v!r}", (lambda v: lambda c: load_motion_dir(c.beh.parent, dtype=v))(v), "dtype")
reject("load_beh-path-int", lambda c: load_beh(3), "path")
reject("load_motion_dir-directory-int", lambda c: load_motion_dir(3), "directory")
reject("load_beh-device-bogus", lambda c: load_beh(c.beh, device="bogus"), "device")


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
reject("Mimesis.visibility_model-T_CD-nan", lambda c: c.mim.visibility_model(with_nan(c.T_CD)), "T_CD")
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


@pytest.mark.parametrize("call, match, check", CAT.cases)
def test_rejects(c, call, match, check):
    """The call raises ValueError or TypeError and the message names the argument (or, for a
    case with a ``check``, returns a result the independent reference accepts)."""
    run_case(c, call, match, check)


# ------------------------------------------------------------------------------ valid but unusual

def test_empty_points_project_to_empty(c):
    assert c.cam.project(c.p_C[:0]).shape == (0, 16, 2)
    assert transform_points(c.T_CD, c.p_D[:0]).shape == (0, 16, 3)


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


def test_imitate_given_pose_equals_estimated(c):
    """imitate_batch with the true T_CD recognizes as with the estimated pose (a noiseless view)."""
    a = c.mim.imitate_batch([c.uv], [c.vis], T_CD=c.T_CD[None])[0]
    b = c.mim.imitate(c.uv, c.vis)
    assert a.label == b.label
    assert torch.isfinite(a.joint_angles).all()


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


def test_numpy_scalar_options_are_numbers(c):
    """NumPy integers and floats are accepted as options, as the equal Python numbers."""
    a = fit_small(c, n_states=np.int64(3), n_mix=np.int32(1), n_iter=np.int64(2), reg_covar=np.float64(1e-3))
    b = fit_small(c, n_states=3, n_mix=1, n_iter=2, reg_covar=1e-3)
    assert_close_to(a, b)
    m = Mimesis(c.syms, c.h, c.cam, noise_px=np.float32(1.0), cache_size=np.int64(8))
    assert m.imitate(c.uv, c.vis).label == c.mim.imitate(c.uv, c.vis).label
    T1 = estimate_pose(c.uv, c.vis, c.h, c.cam, lm_iterations=np.int64(50))
    torch.testing.assert_close(T1, estimate_pose(c.uv, c.vis, c.h, c.cam))


def test_in_view_of_nan_is_false(c):
    """A NaN point or pixel is not in view (the predicates never call NaN visible)."""
    p = with_nan(c.p_C)
    assert not bool(c.cam.in_view(p)[0, 0])
    assert not bool(c.cam.pixel_in_image(with_nan(c.uv_ok))[0])
