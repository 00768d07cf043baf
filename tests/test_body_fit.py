"""The demonstrator's body fitted with the pose: the segment ratios against the generating body,
the imitation through it, the known heights and bad input."""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchmimesis.body import SEGMENTS, body_height, camera_height, segment_lengths
from torchmimesis.body_fit import body_from_ratios, body_markers, check_known_heights, fit_segments
from torchmimesis.body_refine import refine_joint_angles
from torchmimesis.kinematics import Humanoid
from torchmimesis.mimesis import Mimesis
from torchmimesis.occlusion import observe
from torchmimesis.rigid import pose_to_matrix

#: Ratios of a demonstrator to the model (mean 1: one camera cannot tell the common scale).
TRUE_RATIOS = (1.07, 0.94, 1.05, 0.95, 1.04, 0.95)


@pytest.fixture(scope="module")
def model():
    return Humanoid.default()


def _ratios_of(body, model):
    a, b = segment_lengths(body), segment_lengths(model)
    return torch.tensor([a[k] / b[k] for k in SEGMENTS], dtype=torch.float64)


def _view(yaw=-30.0, dist=3.5):
    return pose_to_matrix(torch.tensor([0.05, 0.15, dist, yaw, 2.0, 0.0], dtype=torch.float64))


def test_body_markers_are_the_generating_body(model):
    """Markers are affine in the ratios: the affine form equals the rewritten body's kinematics."""
    lo, hi = model.joint_limits
    g = torch.Generator().manual_seed(3)
    th = lo + (hi - lo) * torch.rand(30, model.n_joints, generator=g, dtype=torch.float64)
    r = torch.tensor(TRUE_RATIOS, dtype=torch.float64)
    body = body_from_ratios(model, dict(zip(SEGMENTS, TRUE_RATIOS)))
    torch.testing.assert_close(_ratios_of(body, model), r, rtol=0, atol=1e-12)
    torch.testing.assert_close(body_markers(model, th, r), body.marker_positions(th), rtol=0, atol=1e-12)


def test_fit_segments_recovers_the_true_ratios(small_setup, model):
    """Under the true motion, the fitted ratios and pose are the generating body's."""
    cam = small_setup["camera"]
    body = body_from_ratios(model, dict(zip(SEGMENTS, TRUE_RATIOS)))
    th = torch.cat([small_setup["test"]["raise_arms"][0], small_setup["test"]["squat"][0]])
    T = _view()
    uv, vis = observe(body, th, T, cam, noise_px=0.5, generator=torch.Generator().manual_seed(0))
    T0 = pose_to_matrix(torch.tensor([0.08, 0.12, 3.4, -27.0, 0.0, 1.0], dtype=torch.float64))
    f = fit_segments(uv, vis, th, model, cam, T0, noise_px=0.5)
    assert bool(f["supported"].all())
    truth = torch.tensor(TRUE_RATIOS, dtype=torch.float64)
    # a width seen at 30 degrees trades with the yaw: 2 % is what half a pixel leaves of it
    torch.testing.assert_close(f["ratios"], truth, rtol=0, atol=0.025)
    assert bool(((f["ratios"] - truth).abs() < 3 * f["ratio_std"]).all())     # the std is the estimate's spread
    torch.testing.assert_close(f["T_CD"][:3, 3], T[:3, 3], rtol=0, atol=0.05)
    assert f["rms_px"] < 0.8 < f["rms_px_model"]
    # noiseless: the truth up to the prior's pull on the common scale
    uv0, vis0 = observe(body, th, T, cam)
    f0 = fit_segments(uv0, vis0, th, model, cam, T0, noise_px=0.5)
    torch.testing.assert_close(f0["ratios"], truth, rtol=0, atol=0.012)
    assert f0["rms_px"] < 0.05
    # the camera height in the body's units, with the true body and pose
    assert f["camera_height"] == pytest.approx(camera_height(T, body), abs=0.05)


def test_unseen_segments_keep_the_model_length(small_setup, model):
    """Arms never visible: their ratios are not supported and stay 1."""
    cam = small_setup["camera"]
    body = body_from_ratios(model, dict(zip(SEGMENTS, TRUE_RATIOS)))
    th = small_setup["test"]["squat"][0]
    T = _view()
    uv, vis = observe(body, th, T, cam, noise_px=0.5, generator=torch.Generator().manual_seed(1))
    arms = [model.marker_names.index(n) for n in ("l_elbow", "r_elbow", "l_wrist", "r_wrist")]
    vis[:, arms] = False
    uv[:, arms] = float("nan")
    f = fit_segments(uv, vis, th, model, cam, T, noise_px=0.5)
    sup = dict(zip(SEGMENTS, f["supported"].tolist()))
    assert not sup["forearm"] and not sup["upper_arm"]
    assert float(f["ratios"][SEGMENTS.index("forearm")]) == 1.0 and sup["thigh"] and sup["shank"]


def test_refine_joint_angles_under_the_true_body_reprojects_at_the_noise(small_setup, model):
    """The per-frame MAP from the state means reprojects the markers at about the pixel noise."""
    mim = small_setup["mim"]
    cam = small_setup["camera"]
    th = small_setup["test"]["raise_arms"][0]
    T = _view()
    uv, vis = observe(model, th, T, cam, noise_px=1.0, generator=torch.Generator().manual_seed(2))
    r = mim.imitate_batch([uv], [vis], T_CD=[T])[0]
    C = mim.cartesian
    k = r.index
    start = mim.joint_state_means[k, r.states]
    out, rms = refine_joint_angles(uv, vis, start, r.states, T, model, cam, C.joint_means[k], C.joint_covars[k],
                                   torch.log(C.weights[k]), noise_px=1.0)
    assert float(rms) < 1.6
    err0 = float((start - th).abs().mean())
    assert float((out - th).abs().mean()) < 0.7 * err0
    with pytest.raises(ValueError, match="theta"):
        refine_joint_angles(uv, vis, start[:, :3], r.states, T, model, cam, C.joint_means[k], C.joint_covars[k],
                            torch.log(C.weights[k]))
    with pytest.raises(ValueError, match="states"):
        refine_joint_angles(uv, vis, start, r.states[:-1], T, model, cam, C.joint_means[k], C.joint_covars[k],
                            torch.log(C.weights[k]))


@pytest.fixture(scope="module")
def bundled():
    """The bundled symbols of the nine synthetic motions and their held-out patterns."""
    from torchmimesis.camera import Camera
    from torchmimesis.symbols import ProtoSymbols
    from torchmimesis.training import BUNDLED_CONFIG, bundled_symbols_path, load_dataset, split_dataset

    _, test = split_dataset(load_dataset(None, seed=0), BUNDLED_CONFIG["train_fraction"], seed=0)
    return {"symbols": ProtoSymbols.load(bundled_symbols_path()), "test": test, "camera": Camera.default()}


@pytest.fixture(scope="module")
def fitted(bundled, model):
    """A demonstrator 1.1 times the model with ``TRUE_RATIOS`` walking, imitated with ``body_fit``."""
    cam = bundled["camera"]
    s = 1.1
    body = body_from_ratios(model, dict(zip(SEGMENTS, TRUE_RATIOS))).scaled(s)
    mim = Mimesis(bundled["symbols"], model, cam, noise_px=1.0, body_fit=True)
    th = bundled["test"]["walk"][0]
    T = _view(yaw=-20.0, dist=3.8)
    uv, vis = observe(body, th, T, cam, noise_px=1.0, generator=torch.Generator().manual_seed(4))
    return {"mim": mim, "body": body, "scale": s, "theta": th, "T": T, "uv": uv, "vis": vis}


def test_imitation_carries_the_fitted_body(fitted, bundled, model):
    f = fitted
    r = f["mim"].imitate(f["uv"], f["vis"])
    assert r.label == "walk"
    b = r.body
    assert b["fitted"] and r.diagnostics["body_fitted"] and b["scale"] is None and b["from"] is None
    assert isinstance(b["humanoid"], Humanoid) and set(b["segments"]) == set(SEGMENTS)
    got = torch.tensor([b["ratios"][k] for k in SEGMENTS], dtype=torch.float64)
    truth = torch.tensor(TRUE_RATIOS, dtype=torch.float64)
    # the ratios up to the common scale one camera cannot tell, under the generated motion
    err = got / got.mean() - truth / truth.mean()
    assert float(err.abs().max()) < 0.05 and float(err.norm()) < 0.6 * float((truth - 1.0).norm())
    torch.testing.assert_close(_ratios_of(b["humanoid"], model), got, rtol=0, atol=1e-9)
    assert b["reprojection_rms_px"] < b["model_reprojection_rms_px"]
    # the model body's imitation of the same sequence
    plain = Mimesis(bundled["symbols"], model, bundled["camera"], noise_px=1.0).imitate(f["uv"], f["vis"])
    assert plain.body is None and plain.label == "walk"
    assert float((r.joint_angles - f["theta"]).abs().mean()) < 0.9 * float((plain.joint_angles - f["theta"]).abs().mean())


def test_known_camera_height_gives_the_scale_and_a_contradicting_height_warns(fitted):
    f = fitted
    hc = camera_height(f["T"], f["body"])
    r = f["mim"].imitate(f["uv"], f["vis"], camera_height=hc)
    b = r.body
    assert b["from"] == "camera_height" and b["scale"] == pytest.approx(f["scale"] * float(torch.tensor(TRUE_RATIOS).mean()), rel=0.06)
    # one camera's tilt error moves the camera height a few per cent: the height within 10 %
    assert b["height_m"] == pytest.approx(body_height(f["body"]), rel=0.1)
    assert body_height(b["humanoid"]) == pytest.approx(b["height_m"], rel=1e-9)
    assert float((r.T_CD[:3, 3] - f["T"][:3, 3]).norm()) < 0.1 * float(f["T"][:3, 3].norm())
    free = f["mim"].imitate(f["uv"], f["vis"])              # the same fit, in the body's own units
    torch.testing.assert_close(r.T_CD[:3, 3], b["scale"] * free.T_CD[:3, 3])
    ok = f["mim"].imitate(f["uv"], f["vis"], camera_height=hc, height=body_height(f["body"]))
    assert "warning" not in ok.body and "body_warning" not in ok.diagnostics
    assert abs(ok.body["height_m"] - body_height(f["body"])) < 3 * ok.body["height_std_m"]
    odd = f["mim"].imitate(f["uv"], f["vis"], camera_height=hc, height=1.4)
    assert "contradicts" in odd.body["warning"] and odd.diagnostics["body_warning"] == odd.body["warning"]
    by_height = f["mim"].imitate(f["uv"], f["vis"], height=body_height(f["body"]))
    assert by_height.body["from"] == "height" and by_height.body["height_m"] == pytest.approx(body_height(f["body"]))


def test_a_known_height_without_the_fit_still_gives_the_body(small_setup, fitted):
    """``height`` alone: the scale it gives, through the same fit."""
    f = fitted
    r = small_setup["mim"].imitate(f["uv"], f["vis"], height=1.9)
    assert r.body["height_m"] == pytest.approx(1.9) and r.body["scale"] > 1.0


def test_body_fit_bad_input(small_setup, fitted, model):
    f = fitted
    mim = f["mim"]
    for kw, match in (({"camera_height": -1.0}, "camera_height"), ({"height": float("nan")}, "height"),
                      ({"height": 0.2}, "height"), ({"camera_height": 1e3}, "camera_height")):
        with pytest.raises(ValueError, match=match):
            mim.imitate(f["uv"], f["vis"], **kw)
    with pytest.raises(TypeError, match="height"):
        mim.imitate(f["uv"], f["vis"], height=True)
    with pytest.raises(ValueError, match="one value per sequence"):
        mim.imitate_batch([f["uv"]], [f["vis"]], height=[1.7, 1.8])
    assert check_known_heights([None, 1.5], 1.7, 2) == ([None, 1.5], [1.7, 1.7])
    with pytest.raises(TypeError, match="body_fit"):
        Mimesis(small_setup["symbols"], model, small_setup["camera"], body_fit="yes")
    with pytest.raises(ValueError, match="body_fit"):
        Mimesis(small_setup["mim"].cartesian, model, small_setup["camera"], body_fit=True)
    with pytest.raises(ValueError, match="unknown segment"):
        body_from_ratios(model, {"neck": 1.1})
    with pytest.raises(ValueError, match="thigh"):
        body_from_ratios(model, {"thigh": -1.0})
    th = f["theta"]
    with pytest.raises(ValueError, match="theta"):
        fit_segments(f["uv"], f["vis"], th[:-1], model, small_setup["camera"], f["T"])
    with pytest.raises(ValueError, match="ratio_sigma"):
        fit_segments(f["uv"], f["vis"], th, model, small_setup["camera"], f["T"], ratio_sigma=0.0)
    behind = f["T"].clone()
    behind[2, 3] = -3.0
    with pytest.raises(ValueError, match="behind the camera"):
        fit_segments(f["uv"], f["vis"], th, model, small_setup["camera"], behind)


def test_model_body_fits_ratios_within_their_noise_of_one(small_setup, model):
    """A demonstrator of the model's proportions: every fitted ratio within three stds of 1."""
    cam = small_setup["camera"]
    th = torch.cat([small_setup["test"]["raise_arms"][0], small_setup["test"]["squat"][0]])
    T = _view(yaw=25.0)
    uv, vis = observe(model, th, T, cam, noise_px=1.0, generator=torch.Generator().manual_seed(5))
    f = fit_segments(uv, vis, th, model, cam, T, noise_px=1.0)
    assert bool(((f["ratios"] - 1.0).abs() < 3 * f["ratio_std"] + 1e-3).all())


def test_a_sequence_that_cannot_be_fitted_keeps_the_model_body(fitted):
    """An imitation whose pose puts markers behind the camera: no fit, the model body, no raise."""
    from torchmimesis.body_fit import estimate_bodies

    f = fitted
    r = f["mim"].imitate(f["uv"], f["vis"])
    bad = dataclasses.replace(r, T_CD=f["T"].clone())
    bad.T_CD[2, 3] = -1.0
    out = estimate_bodies(f["mim"], [(f["uv"], f["vis"])], [bad], "I")[0]
    assert out.body["fitted"] is False and "behind the camera" in out.diagnostics["body_fit_error"]
    assert torch.equal(out.joint_angles, bad.joint_angles) and out.body["scale"] is None


def test_height_from_a_known_camera_height_against_the_drawn_bodies(bundled, model):
    """Drawn demonstrators (scale 0.85-1.15, 5 % segment jitter) seen from random views: the height
    a known camera height gives through the fitted body, against each drawn body's own height.
    The model body's pose (static markers) is the reference the fitted path must not fall behind."""
    from torchmimesis.body import estimate_height, random_body

    cam = bundled["camera"]
    mim = Mimesis(bundled["symbols"], model, cam, noise_px=1.0, body_fit=True)
    plain = Mimesis(bundled["symbols"], model, cam, noise_px=1.0)
    views = [_view(yaw, dist) for yaw, dist in ((-20.0, 3.2), (-70.0, 4.0), (-130.0, 3.6), (25.0, 4.4), (160.0, 3.0),
                                                (-95.0, 3.8))]
    g, gb = torch.Generator().manual_seed(5), torch.Generator().manual_seed(6)
    fit_err, model_err = [], []
    for motion, T in zip(("walk", "kick", "punch", "squat", "raise_arms", "throw"), views):
        body, _ = random_body(model, (0.85, 1.15), 0.05, generator=gb)
        uv, vis = observe(body, bundled["test"][motion][0], T, cam, noise_px=1.0, generator=g)
        hc = camera_height(T, body)
        r = mim.imitate(uv, vis, camera_height=hc)
        assert r.body["from"] == "camera_height"
        fit_err.append(abs(r.body["height_m"] - body_height(body)) / body_height(body))
        # the metric pose puts the camera at the known height above the fitted body's floor
        assert camera_height(r.T_CD, r.body["humanoid"]) == pytest.approx(hc, rel=1e-9)
        p = plain.imitate(uv, vis)
        model_err.append(abs(estimate_height(p.T_CD, model, hc)[1] - body_height(body)) / body_height(body))
    fit_err, model_err = torch.tensor(fit_err), torch.tensor(model_err)
    # the camera's height error is the pose's tilt times the distance, magnified by body height /
    # camera height (about 2 for a camera at the waist): a few per cent typically, 20-30 % at worst
    assert float(fit_err.median()) < 0.04 and float(fit_err.mean()) < 0.1
    assert float(fit_err.mean()) <= float(model_err.mean()) and float(fit_err.median()) <= float(model_err.median())
