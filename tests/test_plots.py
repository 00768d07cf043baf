"""Skeleton strips (render_motions), the observation-beside-imitation figure (render_imitation),
the one skeleton drawer they share, and the `torchmimesis render` command."""
import json
import math
import os
import stat
import subprocess
import sys

import pytest
import torch

from torchmimesis.cli import main
from torchmimesis.plots import (bone_indices, draw_skeleton, render_imitation, render_motions, safe_file_name,
                                skeleton_frames)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def humanoid():
    from torchmimesis.kinematics import Humanoid
    return Humanoid.default()


def _tiny():
    t = torch.linspace(0, 1, 6, dtype=torch.float64)[:, None]
    squat = torch.zeros(6, 20, dtype=torch.float64)
    squat[:, [2, 12]] = -1.2 * t  # hips flex
    squat[:, [3, 13]] = 1.2 * t   # knees flex
    squat[:, [6, 16]] = 1.4       # arms hang
    return {"squat": [squat], "zero": [torch.zeros(3, 20, dtype=torch.float64)]}


def test_render_writes_one_png_per_motion(tmp_path, humanoid):
    files = render_motions(_tiny(), humanoid, tmp_path / "out", n_frames=4, dpi=40, progress=False)
    assert [f.name for f in files] == ["squat.png", "zero.png"]
    for f in files:
        data = f.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 2000
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["squat.png", "zero.png"]  # no temporary file


def test_pngs_are_readable_by_others(tmp_path, humanoid):
    old = os.umask(0o022)
    try:
        files = render_motions(_tiny(), humanoid, tmp_path, n_frames=2, dpi=30, progress=False)
    finally:
        os.umask(old)
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o644


def test_render_imitation(tmp_path, humanoid):
    from torchmimesis.camera import Camera
    from torchmimesis.occlusion import observe
    from torchmimesis.viewpoints import paper_views

    theta = _tiny()["squat"][0]
    uv, vis = observe(humanoid, theta, paper_views()[0], Camera.default())
    old = os.umask(0o022)
    try:
        path = render_imitation(uv, vis, theta + 0.05, humanoid, tmp_path / "fig" / "imitation.png",
                                theta_observed=theta, n_frames=3, dpi=30)
    finally:
        os.umask(old)
    assert path.read_bytes()[:8] == PNG_MAGIC and stat.S_IMODE(path.stat().st_mode) == 0o644
    assert [p.name for p in path.parent.iterdir()] == ["imitation.png"]
    with pytest.raises(ValueError, match="uv"):
        render_imitation(uv[..., 0], vis, theta, humanoid, tmp_path / "x.png")
    with pytest.raises(ValueError, match="visible"):
        render_imitation(uv, vis[:, :3], theta, humanoid, tmp_path / "x.png")
    with pytest.raises(ValueError, match="theta"):
        render_imitation(uv, vis, theta[:2], humanoid, tmp_path / "x.png")
    with pytest.raises(ValueError, match="n_frames"):
        render_imitation(uv, vis, theta, humanoid, tmp_path / "x.png", n_frames=0)
    assert not (tmp_path / "x.png").exists()


class _Axes:
    """Records ax.plot calls."""

    def __init__(self):
        self.lines = []

    def plot(self, *xyz, color=None, **kw):
        self.lines.append(([[float(v) for v in c] for c in xyz], color, kw))


def test_draw_skeleton_colours_sides_and_skips_hidden_bones(humanoid):
    names = list(humanoid.marker_names)
    bones = bone_indices(humanoid)
    assert len(bones) == len(humanoid.bones) and all(0 <= a < len(names) and 0 <= b < len(names) for a, b in bones)
    p = humanoid.marker_positions(torch.zeros(20, dtype=torch.float64))
    ax = _Axes()
    draw_skeleton(ax, p, bones, names=names, lw=2.0)
    assert len(ax.lines) == len(bones)
    for (a, b), (xyz, col, kw) in zip(bones, ax.lines):
        assert len(xyz) == 3 and xyz[0] == [float(p[a, 0]), float(p[b, 0])] and kw == {"lw": 2.0}
        sides = {names[a][:2], names[b][:2]} & {"r_", "l_"}
        assert col == {frozenset(): "0.35", frozenset({"r_"}): "tab:blue",
                       frozenset({"l_"}): "tab:orange"}.get(frozenset(sides), col)
    vis = torch.ones(len(names), dtype=torch.bool)
    vis[names.index("r_wrist")] = False
    ax = _Axes()
    draw_skeleton(ax, p[:, :2], bones, color="k", visible=vis)
    hidden = sum(1 for a, b in bones if names.index("r_wrist") in (a, b))
    assert hidden >= 1 and len(ax.lines) == len(bones) - hidden and {c for _, c, _ in ax.lines} == {"k"}
    with pytest.raises(ValueError, match="points"):
        draw_skeleton(ax, p[:, :1], bones, color="k")
    with pytest.raises(ValueError, match="names"):
        draw_skeleton(ax, p, bones)


def test_safe_file_name():
    assert safe_file_name("raise_arms") == "raise_arms"
    assert safe_file_name("deep squat/2") == "deep_squat_2"
    assert safe_file_name("") == "motion"


def test_skeleton_frames_ground_modes(humanoid):
    theta = _tiny()["squat"][0]
    raw, _ = skeleton_frames(theta, humanoid, ground="none")
    torch.testing.assert_close(raw, humanoid.marker_positions(theta))
    names = list(humanoid.marker_names)
    feet = [names.index(n) for n in ("l_ankle", "r_ankle", "l_toe", "r_toe")]
    floor, _ = skeleton_frames(theta, humanoid, ground="floor")
    torch.testing.assert_close(floor[:, feet, 2].amin(1), torch.zeros(6, dtype=torch.float64))
    torch.testing.assert_close(floor[..., :2], raw[..., :2])  # a vertical shift only
    flat, _ = skeleton_frames(theta, humanoid, ground="flat")
    # a symmetric squat with the ankles at zero tilts the foot by hip + knee = 0: no pitch
    torch.testing.assert_close(flat, floor)
    # a pure hip flexion of the legs is a forward lean of the trunk over flat feet: the
    # chest ends up ahead of the waist by sin(lean) * chest height
    lean = torch.zeros(1, 20, dtype=torch.float64)
    lean[:, [2, 12]] = -0.5
    pts, _ = skeleton_frames(lean, humanoid, ground="flat")
    chest = pts[0, names.index("chest")] - pts[0, names.index("waist")]
    h = float(humanoid.marker_positions(torch.zeros(20, dtype=torch.float64))[names.index("chest"), 2])
    assert math.isclose(float(chest[0]), h * math.sin(0.5), abs_tol=1e-9)
    assert math.isclose(float(chest[2]), h * math.cos(0.5), abs_tol=1e-9)


def test_render_bad_input(tmp_path, humanoid):
    with pytest.raises(ValueError, match="dataset"):
        render_motions({}, humanoid, tmp_path, progress=False)
    with pytest.raises(ValueError, match="theta"):
        render_motions({"a": [torch.zeros(5, 19)]}, humanoid, tmp_path, progress=False)
    with pytest.raises(ValueError, match="ground"):
        skeleton_frames(torch.zeros(2, 20), humanoid, ground="sky")
    with pytest.raises(ValueError, match="n_frames"):
        render_motions(_tiny(), humanoid, tmp_path, n_frames=0, progress=False)
    with pytest.raises(ValueError, match="no patterns"):
        render_motions({"a": []}, humanoid, tmp_path, progress=False)


def test_cli_render_help():
    out = subprocess.run([sys.executable, "-m", "torchmimesis.cli", "render", "--help"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for opt in ("--data", "--out", "--seed", "--device", "--json", "--pattern", "--frames"):
        assert opt in out.stdout


def test_cli_render_json_on_a_beh_folder(tmp_path, capsys):
    d = tmp_path / "mdb" / "kick"
    d.mkdir(parents=True)
    rows = "".join("33," + ",".join(["0.1"] * 20) + "\n" for _ in range(4))
    (d / "kick0.beh").write_text("#dof\t20\n#num_of_poses\t4\n#label\tkick\n" + rows)
    rc = main(["render", "--data", str(tmp_path / "mdb"), "--out", str(tmp_path / "png"), "--json",
               "--pattern", "3", "--frames", "2"])
    assert rc == 0
    files = json.loads(capsys.readouterr().out)
    assert [p.endswith("kick.png") for p in files] == [True]
    assert (tmp_path / "png" / "kick.png").stat().st_size > 2000


def test_cli_render_bad_folder(tmp_path, capsys):
    rc = main(["render", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "png")])
    assert rc == 2
    assert "directory" in capsys.readouterr().err


# ------------------------------------------------------------------ the joint reading, in numbers
def _reading(theta, h, motion):
    """What a person reads off the strips, measured on the drawn (flat-grounded) skeleton."""
    I = {n: i for i, n in enumerate(h.marker_names)}
    p, hd = skeleton_frames(theta, h, ground="flat")
    z = p[..., 2]
    q = h.marker_positions(theta)
    out = {}
    if motion == "kick":  # a toe above the other knee
        out["toe_over_knee"] = float(torch.maximum(z[:, I["r_toe"]] - z[:, I["l_knee"]],
                                                   z[:, I["l_toe"]] - z[:, I["r_knee"]]).max())
    if motion == "squat":  # the hips drop while both feet stay on the floor
        k = int(z[:, I["waist"]].argmin())
        out["waist_drop"] = float(z[0, I["waist"]] - z[k, I["waist"]])
        out["ankles_at_depth"] = float(torch.maximum(z[k, I["l_ankle"]], z[k, I["r_ankle"]]))
    if motion in ("banzai", "raise_arms"):  # both wrists above the head
        out["wrists_over_head"] = float((torch.minimum(z[:, I["l_wrist"]], z[:, I["r_wrist"]])
                                         - hd[:, 2]).max())
    if motion in ("ashibum", "walk", "dance", "sumo_stomp"):  # the feet lift, in turn
        l, r = z[:, I["l_ankle"]], z[:, I["r_ankle"]]
        out["lift"] = float(torch.maximum(l.max() - l.min(), r.max() - r.min()))
        out["lr_corr"] = float(torch.corrcoef(torch.stack([l, r]))[0, 1])
    if motion in ("punch", "throw"):  # one arm extends forward, the other stays bent
        fwd = {a: float((q[:, I[a + "_wrist"], 0] - q[:, I[a + "_shoulder"], 0]).max()) for a in "rl"}
        a = max(fwd, key=fwd.get)
        o = "l" if a == "r" else "r"
        out["reach_forward"] = fwd[a]
        out["other_arm_min_reach"] = float((q[:, I[o + "_wrist"]] - q[:, I[o + "_shoulder"]]).norm(dim=-1).min())
    if motion == "bend_forward":  # the chest goes ahead of the waist
        out["chest_ahead"] = float((p[:, I["chest"], 0] - p[:, I["waist"], 0]).max())
    return out


# thresholds; the values measured on every pattern are in the comments
REAL_CHECKS = {
    "kick": {"toe_over_knee": (0.2, None)},                                 # 0.34-0.50 m
    "banzai": {"wrists_over_head": (0.15, None)},                           # 0.31-0.34 m
    "squat": {"waist_drop": (0.4, None), "ankles_at_depth": (None, 0.1)},   # 0.55-0.63, 0.05-0.07
    "ashibum": {"lift": (0.25, None), "lr_corr": (None, -0.3)},             # 0.40-0.46, -0.54..-0.49
    "dance": {"lift": (0.5, None), "lr_corr": (None, -0.2)},                # 0.76-0.87, -0.44..-0.38
    "punch": {"reach_forward": (0.4, None), "other_arm_min_reach": (None, 0.35)},  # 0.49-0.52, <0.19
    "throw": {"reach_forward": (0.4, None), "other_arm_min_reach": (None, 0.35)},  # 0.46-0.53, <0.27
}
SYN_CHECKS = {
    "walk": {"lift": (0.08, None), "lr_corr": (None, -0.3)},
    "raise_arms": {"wrists_over_head": (0.1, None)},
    "dance": {"lift": (0.2, None)},
    "kick": {"toe_over_knee": (0.2, None)},
    "punch": {"reach_forward": (0.4, None), "other_arm_min_reach": (None, 0.4)},
    "sumo_stomp": {"lift": (0.2, None)},
    "squat": {"waist_drop": (0.2, None), "ankles_at_depth": (None, 0.1)},
    "throw": {"reach_forward": (0.4, None)},
    "bend_forward": {"chest_ahead": (0.12, None)},
}


def _check(dataset, checks, humanoid):
    bad = []
    for motion, tests in checks.items():
        for i, theta in enumerate(dataset[motion]):
            got = _reading(theta, humanoid, motion)
            for key, (lo, hi) in tests.items():
                if (lo is not None and got[key] < lo) or (hi is not None and got[key] > hi):
                    bad.append((motion, i, key, round(got[key], 3)))
    assert not bad, bad


def test_real_motions_read_as_their_names(mdb_dir, humanoid):
    """The column reading of the URDF, checked on every real pattern (what the renders show)."""
    from torchmimesis.data import load_motion_dir
    _check(load_motion_dir(mdb_dir), REAL_CHECKS, humanoid)


def test_synthetic_motions_read_as_their_names(humanoid):
    from torchmimesis.synthetic import synthetic_motions
    _check(synthetic_motions(seed=0), SYN_CHECKS, humanoid)


@pytest.mark.parametrize("labels", [("kick/../../x", "../y"), ("a/b", "a_b"), ("A", "a"), ("", "motion")])
def test_render_file_names_stay_inside_and_distinct(tmp_path, humanoid, labels):
    """Labels that leave the folder or share a sanitised name still give one file each, inside it."""
    zero = torch.zeros(3, 20, dtype=torch.float64)
    out = tmp_path / "a" / "png"
    files = render_motions({lab: [zero] for lab in labels}, humanoid, out, n_frames=1, dpi=20, progress=False)
    assert len(files) == 2 and len({f.name.lower() for f in files}) == 2
    assert all(f.parent == out for f in files)
    assert sorted(str(p) for p in tmp_path.rglob("*")) == sorted([str(tmp_path / "a"), str(out)]
                                                                  + [str(f) for f in files])


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"pattern": -1}, ValueError, "pattern"), ({"pattern": 0.5}, TypeError, "pattern"),
    ({"n_frames": 2.0}, TypeError, "n_frames"), ({"dpi": 0}, ValueError, "dpi"),
])
def test_render_motions_bad_options(tmp_path, humanoid, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        render_motions(_tiny(), humanoid, tmp_path / "png", progress=False, **kwargs)
    assert not list(tmp_path.rglob("*.png"))


@pytest.mark.parametrize("change, exc, match", [
    ({"uv": [[0.0, 0.0]]}, TypeError, "uv"), ({"uv": "INT"}, TypeError, "uv"),
    ({"visible": "FLOAT"}, TypeError, "visible"), ({"theta_observed": "SHORT"}, ValueError, "theta_observed"),
    ({"dpi": -5}, ValueError, "dpi"),
])
def test_render_imitation_bad_input(tmp_path, humanoid, change, exc, match):
    uv = torch.rand(4, 16, 2, dtype=torch.float64) * 300
    args = {"uv": uv, "visible": torch.ones(4, 16, dtype=torch.bool), "theta": torch.zeros(4, 20, dtype=torch.float64)}
    extra = {}
    for k, v in change.items():
        if v == "INT":
            args[k] = uv.long()
        elif v == "FLOAT":
            args[k] = args[k].double()
        elif v == "SHORT":
            extra[k] = torch.zeros(2, 20, dtype=torch.float64)
        elif k in args:
            args[k] = v
        else:
            extra[k] = v
    with pytest.raises(exc, match=match):
        render_imitation(args["uv"], args["visible"], args["theta"], humanoid, tmp_path / "x.png", **extra)
    assert list(tmp_path.iterdir()) == []
