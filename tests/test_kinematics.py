"""Tests of torchmimesis.kinematics.Humanoid.

References, all independent of the code under test:
* `_ref_fk`: a per-configuration numpy FK over the URDF read here with ElementTree (4x4 products,
  rotations from scipy's Rotation), following the URDF convention T_child = T_parent Origin Rot(axis, q);
* closed forms for the planar two-link arm of tests/data/arm.urdf;
* central finite differences, and the joint-axis Jacobian w_j x (p - o_j) built from
  pytorch-kinematics' own frame transforms;
* pytorch-kinematics `forward_kinematics_tensor` for the fast path (hypothesis over random angles).
"""
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings, HealthCheck
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from torchmimesis import kinematics as kin
from torchmimesis.kinematics import Humanoid

REPO = Path(__file__).resolve().parents[1]
URDF = REPO / "src" / "torchmimesis" / "assets" / "humanoid.urdf"
ARM = Path(__file__).resolve().parent / "data" / "arm.urdf"
ARM_MARKERS = ["base_mark", "tip", "fore", "rim", "carriage"]
PK_TOL = 1e-6          # pytorch-kinematics keeps URDF constants at float32 precision (~2e-8 m here)

CONTRACT_MARKERS = ["waist", "chest", "l_shoulder", "r_shoulder", "l_hip", "r_hip",
                    "l_elbow", "r_elbow", "l_wrist", "r_wrist",
                    "l_knee", "r_knee", "l_ankle", "r_ankle", "l_toe", "r_toe"]


@pytest.fixture(scope="module")
def hum():
    return Humanoid.default()


@pytest.fixture(scope="module")
def arm():
    return Humanoid.from_urdf(ARM, ARM_MARKERS, ["base_mark"])


# ----------------------------------------------------------------------------- reference FK
def _read_tree(path):
    root = ET.parse(path).getroot()
    joints = {}
    for j in root.findall("joint"):
        o = j.find("origin")
        a = j.find("axis")
        joints[j.find("child").get("link")] = dict(
            name=j.get("name"), type=j.get("type"), parent=j.find("parent").get("link"),
            xyz=np.array([float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]),
            rpy=np.array([float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]),
            axis=np.array([float(v) for v in (a.get("xyz") if a is not None else "1 0 0").split()]))
    movable = [j.get("name") for j in root.findall("joint") if j.get("type") != "fixed"]
    return joints, movable


def _ref_fk(path, q, link):
    """4x4 world transform of `link` for one configuration q (numpy, model joint order)."""
    joints, movable = _read_tree(path)
    qd = dict(zip(movable, q))
    T = np.eye(4)
    cur = link
    chain = []
    while cur in joints:
        chain.append(joints[cur])
        cur = joints[cur]["parent"]
    for j in reversed(chain):
        O = np.eye(4)
        O[:3, :3] = Rotation.from_euler("xyz", j["rpy"]).as_matrix()   # extrinsic x, y, z = URDF rpy
        O[:3, 3] = j["xyz"]
        M = np.eye(4)
        k = j["axis"] / np.linalg.norm(j["axis"])
        if j["type"] in ("revolute", "continuous"):
            M[:3, :3] = Rotation.from_rotvec(k * qd[j["name"]]).as_matrix()
        elif j["type"] == "prismatic":
            M[:3, 3] = k * qd[j["name"]]
        T = T @ O @ M
    return T


def _ref_markers(path, q, markers):
    return np.stack([_ref_fk(path, q, m)[:3, 3] for m in markers])


def _rand_theta(h, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = h.joint_limits
    lo = torch.where(torch.isfinite(lo), lo, torch.full_like(lo, -math.pi))
    hi = torch.where(torch.isfinite(hi), hi, torch.full_like(hi, math.pi))
    return lo + (hi - lo) * torch.rand(n, h.n_joints, generator=g, dtype=h.dtype)


# ----------------------------------------------------------------------------- model and contract
def test_default_dimensions(hum):
    assert hum.n_joints == 20 and len(hum.joint_names) == 20 and len(set(hum.joint_names)) == 20
    assert hum.marker_names == CONTRACT_MARKERS and hum.n_markers == 16
    assert hum.static_marker_names == CONTRACT_MARKERS[:6]
    assert hum.static_marker_indices.dtype == torch.long
    assert hum.static_marker_indices.tolist() == [0, 1, 2, 3, 4, 5]
    assert hum.dtype == torch.float64 and hum.device.type == "cpu"
    lo, hi = hum.joint_limits
    assert lo.shape == hi.shape == (20,) and bool((lo < hi).all())
    _, movable = _read_tree(URDF)
    assert movable == hum.joint_names          # theta columns = URDF document order
    joints, _ = _read_tree(URDF)
    assert all(j["type"] == "revolute" for j in joints.values() if j["name"] in movable)


def test_bundled_urdf_is_safe_text():
    data = URDF.read_bytes()
    assert b"<!DOCTYPE" not in data.upper() and b"<!ENTITY" not in data.upper()


def test_trunk_markers_follow_the_contract_frame(hum):
    """{D}: origin at the waist, l_hip (0,+w,0), r_hip (0,-w,0), chest (0,0,+h), shoulders (0,+-s,h_s)."""
    p = hum.static_marker_positions()
    waist, chest, lsh, rsh, lhip, rhip = p
    assert torch.equal(waist, torch.zeros(3, dtype=torch.float64))
    w = float(lhip[1])
    assert w > 0.05 and torch.allclose(lhip, torch.tensor([0.0, w, 0.0], dtype=torch.float64), atol=0)
    assert torch.allclose(rhip, torch.tensor([0.0, -w, 0.0], dtype=torch.float64), atol=0)
    assert chest[0] == 0 and chest[1] == 0 and chest[2] > 0.2
    assert lsh[0] == 0 and rsh[0] == 0 and lsh[1] > 0 and float(rsh[1]) == -float(lsh[1])
    assert float(lsh[2]) == float(rsh[2]) > float(chest[2])
    head = hum.head_position()
    assert head.shape == (3,) and float(head[2]) > float(lsh[2])
    # static markers do not move with theta
    th = _rand_theta(hum, 5)
    assert torch.equal(hum.marker_positions(th)[:, hum.static_marker_indices], p.expand(5, 6, 3))


def test_adult_proportions(hum):
    """About 1.7 m from the lowest foot marker (plus a toe-to-sole allowance) to the head point;
    straight legs at the zero pose, arms horizontal and mirror-symmetric."""
    p = hum.marker_positions(torch.zeros(20, dtype=torch.float64))
    i = {n: k for k, n in enumerate(hum.marker_names)}
    assert torch.allclose(p[i["l_wrist"], 2], p[i["l_shoulder"], 2])            # arms horizontal
    assert torch.allclose(p[i["r_wrist"], 2], p[i["r_shoulder"], 2])
    leg = float(p[i["l_hip"], 2] - p[i["l_ankle"], 2])
    arm = float((p[i["l_wrist"]] - p[i["l_shoulder"]]).norm())
    assert 0.75 < leg < 0.95
    assert 0.45 < arm < 0.65
    assert torch.allclose(p[i["l_wrist"]] * torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64), p[i["r_wrist"]])
    top = float(hum.head_position()[2]) + 0.11                                  # head point to crown
    floor = float(p[:, 2].min()) - 0.03
    assert 1.6 < top - floor < 1.8


def test_zero_pose_matches_urdf_numbers(hum):
    """Zero pose: every marker is the sum of the URDF origins along its chain (all rpy are 0)."""
    joints, _ = _read_tree(URDF)
    assert all(not j["rpy"].any() for j in joints.values())
    expected = []
    for m in hum.marker_names:
        s, cur = np.zeros(3), m
        while cur in joints:
            s += joints[cur]["xyz"]
            cur = joints[cur]["parent"]
        expected.append(s)
    got = hum.marker_positions(torch.zeros(20, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(got, np.array(expected), atol=1e-15)


@pytest.mark.parametrize("j", range(20))
def test_single_joint_rotation_by_hand(hum, j):
    """Turning one joint by a: markers below it rotate about its axis through its origin
    (Rodrigues by scipy from the URDF's axis at the zero pose); every other marker stays."""
    joints, movable = _read_tree(URDF)
    name = movable[j]
    child = next(c for c, v in joints.items() if v["name"] == name)
    origin = np.zeros(3)
    cur = child
    while cur in joints:
        origin += joints[cur]["xyz"]
        cur = joints[cur]["parent"]
    axis = joints[child]["axis"] / np.linalg.norm(joints[child]["axis"])      # world = local at zero pose
    a = 0.7 if j % 2 else -0.45
    R = Rotation.from_rotvec(axis * a).as_matrix()
    p0 = hum.marker_positions(torch.zeros(20, dtype=torch.float64)).numpy()
    th = torch.zeros(20, dtype=torch.float64)
    th[j] = a
    got = hum.marker_positions(th).numpy()
    for k, m in enumerate(hum.marker_names):
        below, cur = False, m
        while cur in joints:
            below |= joints[cur]["name"] == name
            cur = joints[cur]["parent"]
        want = origin + R @ (p0[k] - origin) if below else p0[k]
        np.testing.assert_allclose(got[k], want, atol=1e-12, err_msg=f"{name} -> {m}")


def test_random_poses_against_reference_fk(hum):
    th = _rand_theta(hum, 4, seed=1)
    got = hum.marker_positions(th).numpy()
    for b in range(4):
        np.testing.assert_allclose(got[b], _ref_markers(URDF, th[b].numpy(), hum.marker_names), atol=1e-12)


def test_second_urdf_closed_form(arm):
    """Planar 2-link arm: tip = (0, 0, 0.1) + (l1 cos q1 + l2 cos(q1+q2), l1 sin q1 + l2 sin(q1+q2), 0)."""
    assert arm.joint_names == ["shoulder", "slider", "elbow", "wheel_spin"]
    assert arm.n_markers == 5 and arm.static_marker_names == ["base_mark"]
    lo, hi = arm.joint_limits
    assert lo.tolist()[:3] == [-3.0, -0.5, -2.5] and math.isinf(lo[3]) and math.isinf(hi[3])
    th = torch.tensor([[0.3, 0.1, -1.1, 2.0], [-2.0, -0.4, 2.2, -5.0]], dtype=torch.float64)
    p = arm.marker_positions(th)
    for b in range(2):
        q1, q2 = float(th[b, 0]), float(th[b, 2])
        tip = [0.3 * math.cos(q1) + 0.2 * math.cos(q1 + q2), 0.3 * math.sin(q1) + 0.2 * math.sin(q1 + q2), 0.1]
        fore = [0.3 * math.cos(q1), 0.3 * math.sin(q1), 0.1]
        assert torch.allclose(p[b, 1], torch.tensor(tip, dtype=torch.float64), atol=1e-14)
        assert torch.allclose(p[b, 2], torch.tensor(fore, dtype=torch.float64), atol=1e-14)
        assert torch.allclose(p[b, 0], torch.tensor([0.05, 0, 0], dtype=torch.float64), atol=0)
        # prismatic branch and continuous wheel with rpy offsets against the reference FK
        np.testing.assert_allclose(p[b].numpy(), _ref_markers(ARM, th[b].numpy(), ARM_MARKERS), atol=1e-12)
    assert set(arm.bones) == {("fore", "tip"), ("base_mark", "fore"), ("carriage", "rim"), ("base_mark", "carriage")}


def test_joint_limits_contain_every_real_frame(hum, mdb_dir):
    lo, hi = hum.joint_limits
    files = sorted(Path(mdb_dir).glob("*/*.beh"))
    assert files
    n = 0
    for f in files:
        lines = f.read_text().splitlines()
        n_poses = int(next(line.split()[1] for line in lines if line.startswith("#num_of_poses")))
        rows = [line.split(",") for line in lines if line.strip() and not line.startswith("#")]
        # the header's pose count; 10 ashibum files carry one uncounted trailing artefact row (a copy
        # of the row before with r_shoulder_twist - 2 pi), which load_beh drops as well
        assert len(rows) in (n_poses, n_poses + 1), f
        q = torch.tensor([[float(v) for v in r[1:]] for r in rows[:n_poses]], dtype=torch.float64)
        assert q.shape[1] == 20, f
        assert bool((q >= lo).all() and (q <= hi).all()), f"{f}: frames outside the joint limits"
        n += q.shape[0]
    assert n > 6000


# ----------------------------------------------------------------------------- fast path vs pytorch-kinematics
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 9))
def test_fast_path_matches_pytorch_kinematics(hum, seed, n):
    th = _rand_theta(hum, n, seed)
    a = hum.marker_positions(th)
    b = hum.marker_positions(th, method="pytorch_kinematics")
    assert a.shape == b.shape == (n, 16, 3)
    assert (a - b).abs().max() < PK_TOL


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1))
def test_fast_path_matches_pytorch_kinematics_second_urdf(arm, seed):
    th = _rand_theta(arm, 6, seed)
    assert (arm.marker_positions(th) - arm.marker_positions(th, method="pytorch_kinematics")).abs().max() < PK_TOL


def test_chunked_batches_equal_one_pass(hum, monkeypatch):
    th = _rand_theta(hum, 23, seed=3)
    whole = hum.marker_positions(th)
    jac = hum.marker_jacobian(th, method="analytic")
    monkeypatch.setattr(kin, "_CPU_CHUNK", 5)
    monkeypatch.setattr(kin, "_JAC_CHUNK", 4)
    assert torch.equal(hum.marker_positions(th), whole)
    tg = th.clone().requires_grad_(True)                      # the graph-keeping chunked branch
    pg = hum.marker_positions(tg)
    assert torch.equal(pg.detach(), whole)
    (g,) = torch.autograd.grad(pg[:, 8, 0].sum(), tg)         # d l_wrist.x / d theta, row by row
    assert torch.allclose(g, jac[:, 24, :], atol=1e-13)
    assert torch.allclose(hum.marker_jacobian(th), jac, atol=1e-13)
    assert torch.equal(hum.marker_jacobian(th, method="analytic"), jac)
    assert (whole - hum.marker_positions(th, method="pytorch_kinematics")).abs().max() < PK_TOL


def test_batching_over_leading_dims(hum):
    th = _rand_theta(hum, 24, seed=4)
    p = hum.marker_positions(th)
    J = hum.marker_jacobian(th)
    th4 = th.reshape(2, 3, 4, 20)
    assert torch.equal(hum.marker_positions(th4), p.reshape(2, 3, 4, 16, 3))
    assert torch.allclose(hum.marker_jacobian(th4), J.reshape(2, 3, 4, 48, 20), atol=1e-15)
    one = hum.marker_positions(th[5])
    assert one.shape == (16, 3) and torch.allclose(one, p[5], atol=1e-15)
    assert hum.marker_jacobian(th[5]).shape == (48, 20)
    assert hum.marker_positions(th[:0]).shape == (0, 16, 3)
    assert hum.marker_positions(th4, method="pytorch_kinematics").shape == (2, 3, 4, 16, 3)


def test_float32_model(hum):
    h32 = hum.to(dtype=torch.float32)
    assert h32.dtype == torch.float32 and hum.dtype == torch.float64
    th = _rand_theta(hum, 8, seed=5)
    p32 = h32.marker_positions(th.float())
    assert p32.dtype == torch.float32
    assert (p32.double() - hum.marker_positions(th)).abs().max() < 1e-5
    assert h32.joint_limits[0].dtype == torch.float32


# ----------------------------------------------------------------------------- Jacobians
def _fd_jacobian(h, th, eps=1e-6):
    cols = []
    for j in range(h.n_joints):
        e = torch.zeros_like(th)
        e[..., j] = eps
        cols.append(((h.marker_positions(th + e) - h.marker_positions(th - e)) / (2 * eps)).reshape(*th.shape[:-1], -1))
    return torch.stack(cols, -1)


@pytest.mark.parametrize("method", ["fast", "analytic", "pytorch_kinematics"])
def test_jacobian_matches_finite_differences(hum, method):
    th = _rand_theta(hum, 3, seed=6)
    J = hum.marker_jacobian(th, method=method)
    assert J.shape == (3, 48, 20)
    tol = 1e-7 if method != "pytorch_kinematics" else 1e-6
    assert (J - _fd_jacobian(hum, th)).abs().max() < tol
    assert (J[:, :18] == 0).all()              # the six static markers never move


@pytest.mark.parametrize("method", ["fast", "analytic", "pytorch_kinematics"])
def test_jacobian_second_urdf_finite_differences(arm, method):
    th = _rand_theta(arm, 4, seed=7)
    J = arm.marker_jacobian(th, method=method)
    assert J.shape == (4, 15, 4)
    assert (J - _fd_jacobian(arm, th)).abs().max() < 1e-6


def _axis_jacobian_from_pk(h, th):
    """Independent joint-axis Jacobian: column j of marker m is w_j x (p_m - o_j) for ancestor
    joints, with the joint child-link frames from pytorch-kinematics and axes from the URDF file."""
    joints, movable = _read_tree(URDF)
    chain = h.chain
    child_of = {v["name"]: c for c, v in joints.items()}
    T = chain.forward_kinematics_tensor(th[:, [h.joint_names.index(n) for n in chain.get_joint_parameter_names()]])
    idx = chain.frame_to_idx
    B = th.shape[0]
    J = torch.zeros(B, 16, 3, 20, dtype=th.dtype)
    for k, m in enumerate(h.marker_names):
        p = T[idx[m], :, :3, 3]
        cur = m
        while cur in joints:
            jn = joints[cur]
            if jn["type"] != "fixed":
                Tj = T[idx[child_of[jn["name"]]]]
                w = Tj[:, :3, :3] @ torch.tensor(jn["axis"] / np.linalg.norm(jn["axis"]), dtype=th.dtype)
                J[:, k, :, movable.index(jn["name"])] = torch.linalg.cross(w, p - Tj[:, :3, 3], dim=-1)
            cur = jn["parent"]
    return J.reshape(B, 48, 20)


def test_jacobian_matches_joint_axis_jacobian(hum):
    th = _rand_theta(hum, 5, seed=8)
    ref = _axis_jacobian_from_pk(hum, th)
    for method in ("fast", "analytic", "pytorch_kinematics"):
        assert (hum.marker_jacobian(th, method=method) - ref).abs().max() < PK_TOL, method


def test_fast_path_gradcheck_and_functorch(arm, hum):
    th = _rand_theta(arm, 2, seed=9).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: arm.marker_positions(t), (th,))
    # the fast path also works under vmap / jacrev (pytorch-kinematics 0.10 does not)
    q = _rand_theta(hum, 3, seed=10)
    f = lambda t: hum._positions_fast(t).reshape(-1)
    Jr = torch.func.vmap(torch.func.jacrev(f))(q)
    assert torch.allclose(Jr, hum.marker_jacobian(q, method="analytic"), atol=1e-13)


# ----------------------------------------------------------------------------- CUDA
@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_cuda_matches_cpu(hum):
    hc = hum.to(device="cuda")
    assert hc.device.type == "cuda" and hc.static_marker_indices.device.type == "cuda"
    th = _rand_theta(hum, 300, seed=11)
    tc = th.cuda()
    for method in ("fast", "pytorch_kinematics"):
        p = hc.marker_positions(tc, method=method)
        assert p.device.type == "cuda"
        assert (p.cpu() - hum.marker_positions(th)).abs().max() < PK_TOL
    for method in ("fast", "analytic", "pytorch_kinematics"):
        J = hc.marker_jacobian(tc[:20], method=method)
        assert J.device.type == "cuda"
        assert (J.cpu() - hum.marker_jacobian(th[:20], method="analytic")).abs().max() < PK_TOL
    assert hc.static_marker_positions().device.type == "cuda"
    with pytest.raises(ValueError, match="theta.*device"):
        hc.marker_positions(th)
    big = torch.rand(2_000_000 // 4, 20, dtype=torch.float64, device="cuda")
    assert hc.marker_positions(big).shape == (500_000, 16, 3)


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("fn", ["marker_positions", "marker_jacobian"])
def test_wrong_last_dimension(hum, fn):
    with pytest.raises(ValueError, match=r"theta.*\[\.\.\., 20\]"):
        getattr(hum, fn)(torch.zeros(4, 19, dtype=torch.float64))
    with pytest.raises(ValueError, match="theta"):
        getattr(hum, fn)(torch.tensor(0.0, dtype=torch.float64))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("fn", ["marker_positions", "marker_jacobian"])
def test_nonfinite_angles(hum, fn, bad):
    th = torch.zeros(3, 20, dtype=torch.float64)
    th[1, 7] = bad
    with pytest.raises(ValueError, match="theta.*NaN or inf"):
        getattr(hum, fn)(th)


def test_dtype_mismatch(hum):
    with pytest.raises(TypeError, match="theta.*dtype"):
        hum.marker_positions(torch.zeros(20, dtype=torch.float32))
    with pytest.raises(TypeError, match="theta.*dtype"):
        hum.marker_jacobian(torch.zeros(20, dtype=torch.int64))


def test_device_mismatch(hum):
    with pytest.raises(ValueError, match="theta.*device"):
        hum.marker_positions(torch.zeros(20, dtype=torch.float64, device="meta"))


def test_not_a_tensor(hum):
    with pytest.raises(TypeError, match="theta"):
        hum.marker_positions([0.0] * 20)


def test_unknown_method(hum):
    with pytest.raises(ValueError, match="method"):
        hum.marker_positions(torch.zeros(20, dtype=torch.float64), method="magic")
    with pytest.raises(ValueError, match="method"):
        hum.marker_jacobian(torch.zeros(20, dtype=torch.float64), method="magic")


def test_unknown_marker_name():
    with pytest.raises(ValueError, match="markers: unknown link 'nose'"):
        Humanoid.from_urdf(ARM, ["tip", "nose"], [])
    with pytest.raises(ValueError, match="static_markers"):
        Humanoid.from_urdf(ARM, ["tip"], ["base_mark"])
    with pytest.raises(ValueError, match="static_markers: 'tip' moves"):
        Humanoid.from_urdf(ARM, ["tip", "base_mark"], ["tip"])
    with pytest.raises(TypeError, match="markers"):
        Humanoid.from_urdf(ARM, "tip", [])
    with pytest.raises(ValueError, match="bones"):
        Humanoid.from_urdf(ARM, ["tip", "fore"], [], bones=[("tip", "elbow_marker")])


def _write(tmp_path, text, name="x.urdf"):
    p = tmp_path / name
    p.write_text(text)
    return p


_TWO = """<robot name="r">
  <link name="a"/><link name="b"/><link name="c"/>
  {joints}
</robot>"""


def test_urdf_not_a_tree(tmp_path):
    two_parents = _TWO.format(joints="""
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint>
      <joint name="j2" type="revolute"><parent link="c"/><child link="b"/><axis xyz="0 0 1"/></joint>""")
    with pytest.raises(ValueError, match="path: link 'b' has two parent joints"):
        Humanoid.from_urdf(_write(tmp_path, two_parents), ["b"], [])
    cycle = _TWO.format(joints="""
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint>
      <joint name="j2" type="revolute"><parent link="b"/><child link="c"/><axis xyz="0 0 1"/></joint>
      <joint name="j3" type="revolute"><parent link="c"/><child link="a"/><axis xyz="0 0 1"/></joint>""")
    with pytest.raises(ValueError, match="path: .*(root|cycle)"):
        Humanoid.from_urdf(_write(tmp_path, cycle, "c.urdf"), ["b"], [])
    forest = _TWO.format(joints="""
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint>""")
    with pytest.raises(ValueError, match="path: .*exactly one root"):
        Humanoid.from_urdf(_write(tmp_path, forest, "f.urdf"), ["b"], [])


def test_urdf_lacks_named_link(tmp_path):
    missing = _TWO.format(joints="""
      <joint name="j1" type="revolute"><parent link="a"/><child link="zz"/><axis xyz="0 0 1"/></joint>""")
    with pytest.raises(ValueError, match="path: joint 'j1' names child link 'zz'"):
        Humanoid.from_urdf(_write(tmp_path, missing), ["a"], [])
    no_child = _TWO.format(joints="""
      <joint name="j1" type="revolute"><parent link="a"/><axis xyz="0 0 1"/></joint>""")
    with pytest.raises(ValueError, match="path: joint 'j1': .*child"):
        Humanoid.from_urdf(_write(tmp_path, no_child, "nc.urdf"), ["a"], [])
    unnamed = '<robot name="r"><link name="a"/><link/></robot>'
    with pytest.raises(ValueError, match="path: link #2: .*name"):
        Humanoid.from_urdf(_write(tmp_path, unnamed, "un.urdf"), ["a"], [])
    two_links = '<robot name="r"><link name="a"/><link name="a"/></robot>'
    with pytest.raises(ValueError, match="path: link 'a' is declared twice"):
        Humanoid.from_urdf(_write(tmp_path, two_links, "tl.urdf"), ["a"], [])
    with pytest.raises(ValueError, match="path: URDF declares no <link>"):
        Humanoid.from_urdf(_write(tmp_path, "<foo/>", "nr.urdf"), ["a"], [])


def test_urdf_other_malformations(tmp_path):
    with pytest.raises(ValueError, match="path: not well-formed"):
        Humanoid.from_urdf(_write(tmp_path, "<robot><link name='a'>"), ["a"], [])
    with pytest.raises(ValueError, match="path: cannot read"):
        Humanoid.from_urdf(tmp_path / "absent.urdf", ["a"], [])
    with pytest.raises(TypeError, match="path"):
        Humanoid.from_urdf(123, ["a"], [])
    floating = _TWO.format(joints="""
      <joint name="j1" type="floating"><parent link="a"/><child link="b"/></joint>
      <joint name="j2" type="revolute"><parent link="b"/><child link="c"/></joint>""")
    with pytest.raises(ValueError, match="path: joint 'j1' has type 'floating'"):
        Humanoid.from_urdf(_write(tmp_path, floating, "fl.urdf"), ["b"], [])
    bad_xyz = _TWO.format(joints="""
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/><origin xyz="0 nan 0"/></joint>
      <joint name="j2" type="revolute"><parent link="b"/><child link="c"/></joint>""")
    with pytest.raises(ValueError, match="path: joint 'j1' origin xyz"):
        Humanoid.from_urdf(_write(tmp_path, bad_xyz, "nx.urdf"), ["b"], [])
    bad_limit = _TWO.format(joints="""
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/><limit lower="x" upper="1" effort="1" velocity="1"/></joint>
      <joint name="j2" type="revolute"><parent link="b"/><child link="c"/><limit lower="1" upper="-1" effort="1" velocity="1"/></joint>""")
    with pytest.raises(ValueError, match="path: joint 'j1' limit lower: could not convert string to float"):
        Humanoid.from_urdf(_write(tmp_path, bad_limit, "bl.urdf"), ["b"], [])
    with pytest.raises(ValueError, match="path: joint 'j2' has lower limit"):
        Humanoid.from_urdf(_write(tmp_path, bad_limit.replace('lower="x"', 'lower="0"'), "bl2.urdf"), ["b"], [])
    with pytest.raises(TypeError, match="dtype"):
        Humanoid.default(dtype=torch.int32)


def test_urdf_with_external_entity_is_refused_unread(tmp_path, monkeypatch):
    """XXE: a URDF whose link name is an external entity on a local file must raise, and the
    file must never be opened (neither by us nor by pytorch-kinematics' lxml parser)."""
    secret = tmp_path / "secret.txt"
    secret.write_text("TOPSECRET")
    xxe = f"""<?xml version="1.0"?>
<!DOCTYPE robot [<!ENTITY leak SYSTEM "file://{secret}">]>
<robot name="r"><link name="a"/><link name="&leak;"/>
  <joint name="j" type="revolute"><parent link="a"/><child link="&leak;"/><axis xyz="0 0 1"/></joint>
</robot>"""
    path = _write(tmp_path, xxe)
    opened = []
    real_open = open

    def spy(file, *a, **k):
        opened.append(os.fspath(file) if isinstance(file, (str, os.PathLike)) else file)
        return real_open(file, *a, **k)

    import builtins
    import pytorch_kinematics as pk
    monkeypatch.setattr(builtins, "open", spy)
    from pytorch_kinematics.urdf_parser_py.urdf import URDF
    monkeypatch.setattr(pk, "build_chain_from_urdf", lambda *a, **k: pytest.fail("URDF reached lxml"))
    monkeypatch.setattr(URDF, "from_xml_string", classmethod(lambda *a, **k: pytest.fail("URDF reached lxml")))
    with pytest.raises(ValueError, match="path: .*DOCTYPE") as err:
        Humanoid.from_urdf(path, ["a"], [])
    assert "TOPSECRET" not in str(err.value)
    assert str(secret) not in opened
    # an internal entity (billion-laughs style) is refused the same way, also without DOCTYPE text case
    internal = '<!doctype robot [<!ENTITY x "a">]><robot name="r"><link name="&x;"/></robot>'
    with pytest.raises(ValueError, match="path: .*DOCTYPE"):
        Humanoid.from_urdf(_write(tmp_path, internal, "i.urdf"), ["a"], [])
    with pytest.raises(ValueError, match="path: .*UTF-8"):
        p = tmp_path / "u16.urdf"
        p.write_bytes(xxe.encode("utf-16"))
        Humanoid.from_urdf(p, ["a"], [])


_XXE_TEMPLATE = """<?xml version="1.0"?>
<!DOCTYPE robot [<!ENTITY leak SYSTEM "file://{secret}">]>
<robot name="r"><link name="a"/><link name="&leak;"/>
  <joint name="j" type="revolute"><parent link="a"/><child link="&leak;"/><axis xyz="0 0 1"/></joint>
</robot>"""


@pytest.fixture
def no_xml_parser(monkeypatch):
    """Fail the test if any URDF reaches an XML parser (ours or pytorch-kinematics')."""
    import pytorch_kinematics as pk
    from pytorch_kinematics.urdf_parser_py.urdf import URDF
    monkeypatch.setattr(pk, "build_chain_from_urdf", lambda *a, **k: pytest.fail("URDF reached lxml"))
    monkeypatch.setattr(URDF, "from_xml_string", classmethod(lambda *a, **k: pytest.fail("URDF reached lxml")))


@pytest.mark.parametrize("as_bytes", [False, True])
def test_constructor_refuses_entities_before_parsing(tmp_path, no_xml_parser, as_bytes):
    """The Humanoid(urdf_text, ...) constructor is a way in too: str or bytes, same refusal."""
    secret = tmp_path / "secret.txt"
    secret.write_text("TOPSECRET")
    xxe = _XXE_TEMPLATE.format(secret=secret)
    with pytest.raises(ValueError, match="urdf: .*DOCTYPE") as err:
        Humanoid(xxe.encode() if as_bytes else xxe, ["a"], [])
    assert "TOPSECRET" not in str(err.value)
    internal = '<robot name="r"><!ENTITY x "a"><link name="a"/></robot>'   # an ENTITY without DOCTYPE
    with pytest.raises(ValueError, match="urdf: .*ENTITY"):
        Humanoid(internal.encode() if as_bytes else internal, ["a"], [])


def test_constructor_refuses_other_types_and_encodings():
    with pytest.raises(TypeError, match="urdf: expected URDF text"):
        Humanoid(123, ["a"], [])
    with pytest.raises(ValueError, match="urdf: .*UTF-8"):
        Humanoid('<robot name="r"><link name="a"/></robot>'.encode("utf-16"), ["a"], [])


def test_default_refuses_entities_in_the_bundled_file(tmp_path, monkeypatch, no_xml_parser):
    """Humanoid.default() checks the package's URDF like any other (a tampered installation)."""
    pkg = tmp_path / "pkg"
    (pkg / "assets").mkdir(parents=True)
    (pkg / "assets" / "humanoid.urdf").write_text(_XXE_TEMPLATE.format(secret=tmp_path / "s.txt"))
    monkeypatch.setattr(kin.resources, "files", lambda name: pkg)
    with pytest.raises(ValueError, match="humanoid.urdf: .*DOCTYPE"):
        Humanoid.default()


def test_constructor_from_text_equals_from_urdf(arm):
    h = Humanoid(ARM.read_text(), ARM_MARKERS, ["base_mark"])
    assert h.joint_names == arm.joint_names and h.bones == arm.bones
    th = _rand_theta(arm, 5, seed=12)
    assert torch.equal(h.marker_positions(th), arm.marker_positions(th))


@pytest.mark.parametrize("which", ["humanoid", "arm"])
def test_model_agrees_with_the_pytorch_kinematics_chain(hum, arm, which):
    """What the fast FK is compiled from (the parsed tree) and pytorch-kinematics' Chain of the
    same bytes describe the same tree: the same links under the same parent joints, of the
    same types, axes, offsets (the Chain keeps them at float32) and limits."""
    h, path = (hum, URDF) if which == "humanoid" else (arm, ARM)
    joints, movable = _read_tree(path)
    chain = h.chain
    frames = {}

    def walk(frame, parent):
        frames[frame.name] = (parent, frame)
        for c in frame.children:
            walk(c, frame.name)
    walk(chain._root, None)
    assert set(frames) == set(joints) | {chain._root.name}
    model = h._urdf
    assert model.root == chain._root.name and set(model.links) == set(frames)
    for link, (parent, frame) in frames.items():
        if parent is None:
            assert link not in model.parent_joint
            continue
        j = model.parent_joint[link]
        assert (j.name, j.parent) == (frame.joint.name, parent)
        assert {"continuous": "revolute"}.get(j.type, j.type) == frame.joint.joint_type
        if j.type != "fixed":
            torch.testing.assert_close(torch.tensor(j.axis, dtype=h.dtype), frame.joint.axis, rtol=0, atol=1e-7)
        off = frame.joint.offset.get_matrix()[0]
        torch.testing.assert_close(off[:3, 3], torch.tensor(j.xyz, dtype=h.dtype), rtol=0, atol=1e-7)
        R = torch.tensor(Rotation.from_euler("xyz", j.rpy).as_matrix(), dtype=h.dtype)
        torch.testing.assert_close(off[:3, :3], R, rtol=0, atol=1e-6)
    lo, hi = h.joint_limits
    names = chain.get_joint_parameter_names()
    clo, chi = chain.get_joint_limits()
    for n, a, b in zip(names, clo, chi):
        i = h.joint_names.index(n)
        if math.isfinite(float(lo[i])):
            assert (float(lo[i]), float(hi[i])) == pytest.approx((float(a), float(b)), abs=1e-6)


# ----------------------------------------------------------------------------- installed wheel
def _run(cmd, **kw):
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    assert r.returncode == 0, f"{cmd} failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    return r.stdout


@pytest.mark.slow
def test_installed_wheel_finds_the_urdf(installed_wheel, tmp_path):
    """The wheel of the checkout (built from a copy of it and installed with pip --target once per
    run: the fixtures of tests/conftest.py) loads its URDF in a fresh interpreter."""
    target = installed_wheel
    code = ("import torchmimesis, torch; from torchmimesis import Humanoid; h = Humanoid.default(); "
            "p = h.marker_positions(torch.zeros(20, dtype=torch.float64)); "
            "print(torchmimesis.__file__); print(h.n_joints, h.n_markers, tuple(p.shape))")
    env = dict(os.environ, PYTHONPATH=str(target))
    out = _run([sys.executable, "-c", code], env=env, cwd=tmp_path).split("\n")
    assert out[0].startswith(str(target))            # the installed copy, not the source tree
    assert out[1] == "20 16 (16, 3)"


# ----------------------------------------------------------------------------- untrusted URDF text
_ROBOT = '<robot name="r"><link name="a"/><link name="b"/>' \
         '<joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>' \
         '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>'
_LAUGHS = ('<?xml version="1.0"?>\n<!DOCTYPE lolz [<!ENTITY lol "lol">'
           + "".join(f'<!ENTITY lol{i} "{("&lol%s;" % (i - 1 if i > 1 else "")) * 10}">' for i in range(1, 10))
           + ']>\n' + _ROBOT.replace('name="b"', 'name="&lol9;"'))


def _many(tag: str, n: int) -> str:
    """A URDF with n + 1 links in a chain of fixed joints (tag "link"), or with n joints between two
    links (tag "joint"; not a tree, but the count is checked first)."""
    if tag == "joint":
        joints = "".join(f'<joint name="j{i}" type="fixed"><parent link="l0"/><child link="l1"/></joint>'
                         for i in range(n))
        return f'<robot name="r"><link name="l0"/><link name="l1"/>{joints}</robot>'
    links = "".join(f'<link name="l{i}"/>' for i in range(n + 1))
    joints = "".join(f'<joint name="j{i}" type="fixed"><parent link="l{i}"/><child link="l{i + 1}"/></joint>'
                     for i in range(n))
    return f'<robot name="r">{links}{joints}</robot>'


_ATTACKS = {
    "doctype": ('<!DOCTYPE robot>' + _ROBOT, "DOCTYPE"),
    "internal_entity": ('<!DOCTYPE robot [<!ENTITY z "0.5">]>' + _ROBOT.replace('xyz="0 0 1"', 'xyz="0 0 &z;"'),
                        "DOCTYPE"),
    "entity_without_doctype": (_ROBOT.replace("<robot", '<!ENTITY z "0.5"><robot'), "ENTITY"),
    "external_entity": ('<!DOCTYPE robot [<!ENTITY leak SYSTEM "file:///etc/passwd">]>'
                        + _ROBOT.replace('name="b"', 'name="&leak;"'), "DOCTYPE"),
    "parameter_entity": ('<!DOCTYPE robot [<!ENTITY % p SYSTEM "http://example.invalid/x.dtd"> %p;]>' + _ROBOT,
                         "DOCTYPE"),
    "billion_laughs": (_LAUGHS, "DOCTYPE"),
    "oversized": (_ROBOT.replace("</robot>", "<!--" + "x" * kin.MAX_URDF_BYTES + "--></robot>"), "MAX_URDF_BYTES"),
    "too_many_links": (_many("link", kin.MAX_URDF_LINKS), "MAX_URDF_LINKS"),
    "too_many_joints": (_many("joint", kin.MAX_URDF_JOINTS + 1), "MAX_URDF_JOINTS"),
}


def _enter(entry: str, text: str, tmp_path, monkeypatch):
    """Hand URDF text to the library through one of its ways in."""
    if entry == "constructor_str":
        return Humanoid(text, ["a"], [])
    if entry == "constructor_bytes":
        return Humanoid(text.encode("utf-8"), ["a"], [])
    if entry == "from_urdf":
        p = tmp_path / "x.urdf"
        p.write_text(text)
        return Humanoid.from_urdf(p, ["a"], [])
    pkg = tmp_path / "pkg"                      # "default": a tampered installation
    (pkg / "assets").mkdir(parents=True, exist_ok=True)
    (pkg / "assets" / "humanoid.urdf").write_text(text)
    monkeypatch.setattr(kin.resources, "files", lambda name: pkg)
    return Humanoid.default()


_ENTRIES = ["constructor_str", "constructor_bytes", "from_urdf", "default"]


@pytest.mark.parametrize("entry", _ENTRIES)
@pytest.mark.parametrize("attack", sorted(_ATTACKS))
def test_every_urdf_entry_refuses_every_attack_before_parsing(entry, attack, tmp_path, monkeypatch, no_xml_parser):
    """DOCTYPE, internal / external / parameter entities, billion laughs, an oversized text and too
    many links or joints: refused with a ValueError naming the argument and the rule, on every way in,
    before any XML parser sees the text."""
    text, rule = _ATTACKS[attack]
    with pytest.raises(ValueError, match=rule) as err:
        _enter(entry, text, tmp_path, monkeypatch)
    arg = {"from_urdf": "path", "default": "humanoid.urdf"}.get(entry, "urdf")
    assert str(err.value).startswith(f"{arg}: ")


@pytest.mark.parametrize("entry", _ENTRIES)
def test_every_urdf_entry_accepts_text_within_the_limits(entry, tmp_path, monkeypatch):
    """The limits are inclusive: a URDF with exactly MAX_URDF_LINKS links loads (and a plain one)."""
    if entry == "default":
        h = _enter(entry, URDF.read_text(), tmp_path, monkeypatch)
        assert h.n_joints == 20
        return
    h = _enter(entry, _ROBOT, tmp_path, monkeypatch)
    assert h.joint_names == ["j"]
    text = _many("link", kin.MAX_URDF_LINKS - 1).replace('type="fixed"', 'type="revolute"', 1) \
        .replace('</joint>', '<axis xyz="0 0 1"/></joint>', 1)
    assert text.count("<link ") == kin.MAX_URDF_LINKS
    h = Humanoid(text, ["l0"], [])
    assert h.n_joints == 1


def test_from_urdf_reads_at_most_the_limit(tmp_path, monkeypatch):
    """A huge file is never read whole: from_urdf asks for MAX_URDF_BYTES + 1 bytes at most."""
    p = tmp_path / "big.urdf"
    p.write_bytes(b" " * (kin.MAX_URDF_BYTES + 100))
    asked = []
    real_open = open

    class Spy:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def read(self, n=-1):
            asked.append(n)
            return self.fh.read(n)

    monkeypatch.setattr(kin, "open", lambda *a, **k: Spy(real_open(*a, **k)), raising=False)
    with pytest.raises(ValueError, match="path: .*MAX_URDF_BYTES"):
        Humanoid.from_urdf(p, ["a"], [])
    assert asked and all(0 <= n <= kin.MAX_URDF_BYTES + 1 for n in asked)


def test_internal_entity_never_moves_a_marker(no_xml_parser):
    """The silent-wrong-result form of the attack: an entity used as a joint offset is refused,
    not expanded (it would move the marker by 0.5 m)."""
    text = ('<!DOCTYPE robot [<!ENTITY z "0.5">]>'
            + _ROBOT.replace('<axis', '<origin xyz="0 0 &z;"/><axis'))
    with pytest.raises(ValueError, match="urdf: .*DOCTYPE"):
        Humanoid(text, ["a", "b"], [])


@pytest.mark.parametrize("bad", [torch.complex128, torch.int64, torch.bool])
@pytest.mark.parametrize("fn", ["marker_positions", "marker_jacobian"])
def test_joint_angles_of_the_wrong_kind(hum, fn, bad):
    """Complex, integer or bool joint angles: TypeError naming theta (never a silent cast)."""
    th = torch.zeros(2, hum.n_joints, dtype=bad)
    with pytest.raises(TypeError, match="theta: expected a real floating-point tensor"):
        getattr(hum, fn)(th)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.int64, "float32"])
def test_a_humanoid_in_a_dtype_the_kinematics_cannot_keep_is_refused(dtype):
    """float16 / bfloat16 round the joint frames to ~1e-3 and break the Jacobian tests' tolerances;
    integer dtypes and strings are not dtypes of geometry at all."""
    with pytest.raises(TypeError, match="dtype must be torch.float32 or torch.float64"):
        Humanoid.default(dtype=dtype)


def test_a_float32_humanoid_agrees_with_float64():
    th = torch.linspace(-0.5, 0.5, 20, dtype=torch.float64)[None]
    p64 = Humanoid.default().marker_positions(th)
    p32 = Humanoid.default(dtype=torch.float32).marker_positions(th.float())
    torch.testing.assert_close(p32.double(), p64, rtol=0, atol=1e-5)
