"""Other demonstrators: scaled bodies and bodies of other proportions (closed forms), and the
occlusion model that sees them as it sees the model (the static markers stay in view)."""
from __future__ import annotations

import math
import re

import pytest
import torch

from torchmimesis.body import (SEGMENTS, body_height, body_scale, check_scale_range, random_body, scaled_urdf,
                               segment_lengths)
from torchmimesis.camera import Camera
from torchmimesis.kinematics import MARKER_NAMES, STATIC_MARKER_NAMES, Humanoid
from torchmimesis.occlusion import body_capsules, observe, visibility
from torchmimesis.viewpoints import random_views

BUNDLED = None


def _bundled_text():
    from importlib import resources

    return resources.files("torchmimesis").joinpath("assets", "humanoid.urdf").read_text()


def _scaled_file(tmp_path, f):
    """The bundled URDF with every origin offset times f, written with a plain regex (independent
    of `scaled_urdf`)."""
    text = re.sub(r'(?<=<origin )xyz="([^"]*)"',
                  lambda m: 'xyz="%s"' % " ".join(repr(float(x) * f) for x in m.group(1).split()), _bundled_text())
    path = tmp_path / f"scaled_{f}.urdf"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def model():
    return Humanoid.default()


def _random_theta(h, n, seed=0):
    lo, hi = h.joint_limits
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(n, h.n_joints, generator=g, dtype=torch.float64)


def _pairwise(p):
    return (p[..., :, None, :] - p[..., None, :, :]).norm(dim=-1)


def test_scaled_marker_distances_scale_exactly(model):
    th = _random_theta(model, 50)
    for f in (0.85, 1.1, 1.15):
        h = model.scaled(f)
        torch.testing.assert_close(_pairwise(h.marker_positions(th)), f * _pairwise(model.marker_positions(th)),
                                   rtol=0, atol=1e-12)
        assert h.bones == model.bones and h.joint_names == model.joint_names
        torch.testing.assert_close(h.head_position(), f * model.head_position())
        assert body_scale(h) == pytest.approx(f, abs=1e-12)
        assert body_height(h) == pytest.approx(f * body_height(model), abs=1e-12)


def test_body_scale_is_one_for_the_bundled_body(model, tmp_path):
    assert body_scale(model) == 1.0
    same = Humanoid.from_urdf(_scaled_file(tmp_path, 1.0), MARKER_NAMES, STATIC_MARKER_NAMES)
    assert body_scale(same) == 1.0


def test_with_segment_lengths_closed_form(model):
    th = _random_theta(model, 40, seed=1)
    new = {"upper_arm": 0.33, "forearm": 0.22, "thigh": 0.45, "shank": 0.38, "trunk_width": 0.42,
           "trunk_height": 0.52}
    h = model.with_segment_lengths(**new)
    p, p0 = h.marker_positions(th), model.marker_positions(th)
    ix = {n: i for i, n in enumerate(MARKER_NAMES)}

    def dist(q, a, b):
        return (q[:, ix[a]] - q[:, ix[b]]).norm(dim=-1)

    for seg, (a, b) in {"upper_arm": ("shoulder", "elbow"), "forearm": ("elbow", "wrist"),
                        "thigh": ("hip", "knee"), "shank": ("knee", "ankle")}.items():
        for side in "lr":
            torch.testing.assert_close(dist(p, f"{side}_{a}", f"{side}_{b}"),
                                       torch.full((40,), new[seg], dtype=torch.float64), rtol=0, atol=1e-12)
    for side in "lr":      # the foot is not a named segment: ankle to toe kept
        torch.testing.assert_close(dist(p, f"{side}_ankle", f"{side}_toe"), dist(p0, f"{side}_ankle", f"{side}_toe"))
    torch.testing.assert_close(dist(p, "l_shoulder", "r_shoulder")[0], torch.tensor(0.42, dtype=torch.float64))
    # the trunk's lateral offsets by one ratio (hips too), its vertical ones by another
    torch.testing.assert_close(dist(p, "l_hip", "r_hip")[0], torch.tensor(0.18 * 0.42 / 0.38, dtype=torch.float64))
    torch.testing.assert_close(dist(p, "waist", "chest")[0], torch.tensor(0.35 * 0.52 / 0.48, dtype=torch.float64))
    got = segment_lengths(h)
    for k in SEGMENTS:
        assert got[k] == pytest.approx(new[k], abs=1e-12)
    # one segment alone leaves the others as they were
    only = model.with_segment_lengths(thigh=0.5)
    assert segment_lengths(only) == pytest.approx(dict(segment_lengths(model), thigh=0.5), abs=1e-12)


def test_body_bad_input(model):
    with pytest.raises(ValueError, match="unknown segment 'neck'"):
        model.with_segment_lengths(neck=0.1)
    for bad in (0.0, -0.3, math.nan, math.inf):
        with pytest.raises(ValueError, match="thigh"):
            model.with_segment_lengths(thigh=bad)
        with pytest.raises(ValueError, match="factor"):
            model.scaled(bad)
    with pytest.raises(TypeError, match="factor"):
        model.scaled("1.1")
    with pytest.raises(TypeError, match="lengths"):
        model.with_segment_lengths(thigh="long")
    with pytest.raises(ValueError, match="body_scale"):
        check_scale_range(0.4, 1.2)
    with pytest.raises(ValueError, match="body_scale"):
        check_scale_range(0.9, 2.0)
    with pytest.raises(ValueError, match="LOW <= HIGH"):
        check_scale_range(1.2, 0.9)
    with pytest.raises(ValueError, match="jitter"):
        random_body(model, (0.9, 1.1), jitter=0.6)
    with pytest.raises(TypeError, match="humanoid"):
        body_scale(object())
    with pytest.raises(ValueError, match="factor"):
        scaled_urdf(_bundled_text(), 0.0)


def test_random_body_is_seeded_and_in_range(model):
    a, sa = random_body(model, (0.85, 1.15), 0.05, torch.Generator().manual_seed(4))
    b, sb = random_body(model, (0.85, 1.15), 0.05, torch.Generator().manual_seed(4))
    assert sa == sb and 0.85 <= sa <= 1.15
    assert segment_lengths(a) == segment_lengths(b)
    ref = segment_lengths(model)
    for k, v in segment_lengths(a).items():
        assert 0.95 * sa * ref[k] - 1e-12 <= v <= 1.05 * sa * ref[k] + 1e-12


def test_from_urdf_derives_the_bundled_bones(tmp_path, model):
    """Derived drawing bones (the occlusion model's limb capsules) join each limb marker to its
    nearest proximal marker, as the bundled humanoid's explicit list does."""
    h = Humanoid.from_urdf(_scaled_file(tmp_path, 1.0), MARKER_NAMES, STATIC_MARKER_NAMES)
    assert set(map(frozenset, h.bones)) == set(map(frozenset, model.bones))


def test_scaled_body_seen_as_the_model_from_scaled_distance(model):
    """The occlusion model is sized by the body: a body scaled by f, seen from f times the
    distance, shows exactly the model's markers."""
    cam = Camera.default()
    th = _random_theta(model, 60, seed=2) * 0.5
    views = random_views(6, model, cam, seed=1, distance=(2.5, 5.0))
    for f in (0.85, 1.15):
        h = model.scaled(f)
        for T in views:
            Tf = T.clone()
            Tf[:3, 3] *= f
            v0 = visibility(model.marker_positions(th), T, cam, humanoid=model)
            v1 = visibility(h.marker_positions(th), Tf, cam, humanoid=h)
            assert float((v0 == v1).double().mean()) > 0.999
    caps = body_capsules(model.scaled(1.1))
    torch.testing.assert_close(caps["radius"], 1.1 * body_capsules(model)["radius"])


def _static_frames(h, seqs, views, cam, f):
    """Per (view, sequence): the most static markers seen in one frame (1 px noise)."""
    g = torch.Generator().manual_seed(0)
    out = []
    for T in views:
        Tf = T.clone()
        Tf[:3, 3] *= f
        for th in seqs:
            _, vis = observe(h, th, Tf, cam, noise_px=1.0, generator=g)
            out.append(int(vis[:, h.static_marker_indices].sum(-1).max()))
    return out


def _check_bodies_keep_static_markers(tmp_path, model, seqs):
    from torchmimesis.sequence_pose import sequence_poses

    cam = Camera.default()
    views = random_views(5, model, cam, seed=5, distance=(2.5, 5.0))
    for f in (1.1, 1.15):         # larger bodies are the ones fixed-size capsules hid
        for h in (Humanoid.from_urdf(_scaled_file(tmp_path, f), MARKER_NAMES, STATIC_MARKER_NAMES), model.scaled(f)):
            got = _static_frames(h, seqs, views, cam, f)
            assert min(got) >= 3, (f, got)
    # the pose (with the model body) is found for a scaled demonstrator's sequence
    h = Humanoid.from_urdf(_scaled_file(tmp_path, 1.1), MARKER_NAMES, STATIC_MARKER_NAMES)
    T = views[0].clone()
    T[:3, 3] *= 1.1
    uv, vis = observe(h, seqs[0], T, cam, noise_px=1.0, generator=torch.Generator().manual_seed(1))
    poses, _ = sequence_poses([uv], [vis], model, cam, "refined", torch.float64, "cpu")
    assert torch.isfinite(poses[0]).all()


def test_scaled_bodies_keep_their_static_markers_synthetic(tmp_path, model):
    from torchmimesis.synthetic import synthetic_motions

    ds = synthetic_motions(seed=0)
    _check_bodies_keep_static_markers(tmp_path, model, [v[0] for v in ds.values()])


def test_scaled_bodies_keep_their_static_markers_mdb(tmp_path, model, mdb_dir):
    from torchmimesis.data import load_motion_dir

    ds = load_motion_dir(mdb_dir)
    _check_bodies_keep_static_markers(tmp_path, model, [v[0] for v in ds.values()])


def test_scale_imitation_from_a_known_height(model):
    """The model-body pose of a body s times the model is the true pose with translation / s; a
    known camera height (or demonstrator height) gives back s, the height and the metric pose."""
    from torchmimesis.body import camera_height, scale_imitation
    from torchmimesis.mimesis import Imitation

    T = random_views(1, model, Camera.default(), seed=4)[0]
    s = 1.12
    body = model.scaled(s)
    T_model = T.clone()
    T_model[:3, 3] /= s
    im = Imitation(label="a", index=0, scores=torch.zeros(1), states=torch.zeros(2, dtype=torch.long),
                   joint_angles=torch.zeros(2, 20), joint_angles_paper=torch.zeros(2, 20), T_CD=T_model)
    assert im.body is None
    got = scale_imitation(im, model, camera_height=camera_height(T, body))
    torch.testing.assert_close(got.T_CD, T)
    assert got.body["scale"] == pytest.approx(s) and got.body["height_m"] == pytest.approx(body_height(body))
    assert torch.equal(got.joint_angles, im.joint_angles) and "warning" not in got.body
    by_height = scale_imitation(im, model, height=body_height(body))
    torch.testing.assert_close(by_height.T_CD, T)
    odd = scale_imitation(im, model, camera_height=camera_height(T, body), height=1.5)
    assert "differs" in odd.body["warning"]
    with pytest.raises(ValueError, match="camera_height, height"):
        scale_imitation(im, model)
    with pytest.raises(ValueError, match="height"):
        scale_imitation(im, model, height=-1.0)


def test_estimate_height_closed_form_and_refusals(model):
    """A body s times the model seen as the model at 1/s the distance: the known camera height
    gives back s and the body's height; a pose that puts the camera at or near the floor is refused
    rather than scaled into a giant."""
    from torchmimesis.body import camera_height, estimate_height

    T = random_views(1, model, Camera.default(), seed=4)[0]
    s = 0.9
    body = model.scaled(s)
    T_model = T.clone()
    T_model[:3, 3] /= s
    got_s, got_h = estimate_height(T_model, model, camera_height(T, body))
    assert got_s == pytest.approx(s) and got_h == pytest.approx(body_height(body))
    hc = camera_height(T_model, model)
    for bad in (0.45 * hc, 2.1 * hc):
        with pytest.raises(ValueError, match="known_camera_height"):
            estimate_height(T_model, model, bad)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="known_camera_height"):
            estimate_height(T_model, model, bad)
    low = T_model.clone()
    low[:3, 3] += low[:3, :3] @ torch.tensor([0.0, 0.0, hc + 0.1], dtype=low.dtype)  # camera below the floor
    with pytest.raises(ValueError, match="T_CD"):
        estimate_height(low, model, 1.2)
