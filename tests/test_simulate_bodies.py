"""The simulation of people: demonstrators drawn around the model body, side views, and the
figures Table I gains for them (scale-normalised position error, height error)."""
from __future__ import annotations

import argparse
import json
import math

import pytest
import torch

from torchmimesis.body import body_height, camera_height, estimate_height
from torchmimesis.camera import Camera
from torchmimesis.cli import main
from torchmimesis.cli.simulate import scale_range, views_spec
from torchmimesis.kinematics import Humanoid
from torchmimesis.simulate import observe_dataset
from torchmimesis.viewpoints import parse_views, random_views
from torchmimesis.synthetic import synthetic_motions


@pytest.fixture(scope="module")
def model():
    return Humanoid.default()


def _yaw_deg(T):
    """The demonstrator's yaw in the camera (alpha of rigid.pose_to_matrix): the angle of {D} x in
    the camera's x-z plane (0: his right side faces the camera, -90: his front)."""
    x = T[:3, 0]
    return math.degrees(math.atan2(float(-x[2]), float(x[0]))) * -1.0


def test_side_views_are_within_20_degrees_of_a_side(model):
    cam = Camera.default()
    V = random_views(40, model, cam, seed=3, side=True)
    for T in V:
        x = T[:3, :3] @ torch.tensor([1.0, 0.0, 0.0], dtype=T.dtype)      # {D} forward, in {C}
        ray = T[:3, 3] / T[:3, 3].norm()                                    # camera -> waist
        # the forward axis is within 20 deg of perpendicular to the line of sight (plus the
        # +-10 deg camera pitch and the off-centre shift)
        assert abs(math.degrees(math.asin(abs(float(x @ ray))))) < 20.0 + 12.0
    seen = {round(_yaw_deg(T) / 180.0) % 2 for T in V}
    assert seen == {0, 1}                                                   # both sides drawn
    # the default views (side=False): the same random numbers, any yaw
    torch.testing.assert_close(random_views(3, model, cam, seed=0), random_views(3, model, cam, seed=0, side=False))
    T, name = parse_views("side:2", model, cam, seed=0)
    assert T.shape == (2, 4, 4) and name == "side:2"


def test_views_and_scale_specs_bad_input(model):
    assert views_spec("side:3") == "side:3"
    for bad in ("side:0", "side:x", "sides:3"):
        with pytest.raises(argparse.ArgumentTypeError, match="side:N"):
            views_spec(bad)
    assert scale_range("0.85:1.15") == (0.85, 1.15) and scale_range("1.1") == (1.1, 1.1)
    for bad in ("0.4:1.2", "0.9:2", "1.2:0.9", "a:b", "1:2:3"):
        with pytest.raises(argparse.ArgumentTypeError, match="LOW:HIGH"):
            scale_range(bad)
    with pytest.raises(ValueError, match="views"):
        parse_views("side:0", model, Camera.default(), seed=0)
    with pytest.raises(TypeError, match="side"):
        random_views(1, model, Camera.default(), side="yes")
    with pytest.raises(ValueError, match="body_scale"):
        observe_dataset({"a": []}, torch.eye(4, dtype=torch.float64)[None], model, Camera.default(),
                        body_scale=(0.3, 1.0))
    with pytest.raises(ValueError, match="known_camera_height"):
        estimate_height(torch.eye(4, dtype=torch.float64), model, -1.0)


def test_estimate_height_closed_form(model):
    """A body s times the model, seen from T: the model-body pose is T with its translation / s,
    and the known camera height gives back s and s times the model's height."""
    cam = Camera.default()
    T = random_views(1, model, cam, seed=2)[0]
    for s in (0.85, 1.15):
        body = model.scaled(s)
        T_model = T.clone()
        T_model[:3, 3] /= s
        scale, height = estimate_height(T_model, model, camera_height(T, body))
        assert scale == pytest.approx(s, rel=1e-12)
        assert height == pytest.approx(body_height(body), rel=1e-12)


def test_observe_dataset_draws_seeded_bodies(model):
    cam = Camera.default()
    test = {k: v[:1] for k, v in synthetic_motions(seed=0, n_patterns=2, motions=["squat", "raise_arms"]).items()}
    V = random_views(2, model, cam, seed=0)
    a = observe_dataset(test, V, model, cam, noise_px=1.0, seed=0, body_scale=(0.85, 1.15), body_jitter=0.05)
    b = observe_dataset(test, V, model, cam, noise_px=1.0, seed=0, body_scale=(0.85, 1.15), body_jitter=0.05)
    assert len(a) == 4
    scales = [it["body_scale"] for it in a]
    assert scales == [it["body_scale"] for it in b] and len(set(scales)) == 4
    assert all(0.8 < s < 1.2 for s in scales)
    for x, y in zip(a, b):
        assert torch.equal(x["visible"], y["visible"])
    plain = observe_dataset(test, V, model, cam, noise_px=1.0, seed=0)
    assert "body_scale" not in plain[0]


def test_simulate_cli_bodies_adds_the_body_figures(tmp_path, capsys):
    from test_cli import _write_beh_folder

    data = _write_beh_folder(tmp_path / "mdb", n_patterns=3)
    sym = tmp_path / "sym.safetensors"
    assert main(["train", "--json", "--data", str(data), "--out", str(sym), "--n-states", "4", "--n-mix", "1",
                 "--n-iter", "2"]) == 0
    capsys.readouterr()
    assert main(["simulate", "--json", "--data", str(data), "--symbols", str(sym), "--views", "side:1",
                 "--noise-px", "1", "--strategy", "I", "--body-scale", "0.9:1.1", "--body-jitter", "0.05"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["views"] == "side:1" and d["body_scale"] == [0.9, 1.1] and d["body_jitter"] == 0.05
    m = d["strategies"]["I"]
    assert m["n_sequences"] == d["n_test_sequences"]
    if m["n_failed"] < m["n_sequences"]:
        assert math.isfinite(m["position_error_scaled_mm"]) and "height_error_mm" in m
    with pytest.raises(SystemExit):
        main(["simulate", "--body-scale", "0.4:1.0"])
    with pytest.raises(SystemExit):
        main(["simulate", "--body-jitter", "0.5"])


def test_evaluate_fits_drawn_bodies(small_setup):
    """Drawn bodies are imitated through their fitted bodies (counted), the model body on request;
    the fit does not raise and brings Strategy II's joint angles closer to the truth."""
    from torchmimesis.simulate import evaluate

    h, cam = small_setup["humanoid"], small_setup["camera"]
    test = {k: v[:1] for k, v in small_setup["test"].items()}
    V = random_views(1, h, cam, seed=3)
    items = observe_dataset(test, V, h, cam, noise_px=1.0, seed=0, body_scale=(0.9, 1.1), body_jitter=0.05)
    fit = evaluate(small_setup["mim"], items, ("II",), progress=False)["II"]
    for it in items:
        it.pop("results", None)
    plain = evaluate(small_setup["mim"], items, ("II",), progress=False, body_fit=False)["II"]
    assert fit["n_failed"] == 0 and fit["n_body_fitted"] >= 1 and "n_body_fitted" not in plain
    assert all(it["results"]["II"].body is None for it in items)
    assert fit["joint_angle_error_deg"] < plain["joint_angle_error_deg"]
    assert math.isfinite(fit["height_error_mm"])
