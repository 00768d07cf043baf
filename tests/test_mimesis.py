"""mimesis: the orchestrator end to end (pose, hypotheses, view, recognition, decoding), bad inputs.

References are independent of the code under test: ProtoSymbols' own masked forward algorithm,
imitating under each candidate pose explicitly, the bag-of-frames score recomputed with
gmm_component_log_prob and the Bernoulli term written out in NumPy, and the true poses and joint
angles of simulated observations.
"""
import dataclasses

import numpy as np
import pytest
import torch
from scenes import F64, observed, paper_view

from torchmimesis.inference import forward
from torchmimesis.mimesis import Imitation, Mimesis, MimesisConfig
from torchmimesis.rigid import position_error_mm, yaw_error_deg

MOTIONS = ["raise_arms", "squat", "punch"]

def test_end_to_end_recognizes_and_imitates(small_setup):
    T = paper_view(0)
    obs = observed(small_setup, T)
    mim = small_setup["mim"]
    for strategy in ("I", "II", "ray"):
        res = mim.imitate_batch([o[2] for o in obs], [o[3] for o in obs], strategy=strategy)
        assert [r.label for r in res] == [o[0] for o in obs], strategy
        for (label, th, uv, vis), r in zip(obs, res):
            assert isinstance(r, Imitation)
            assert r.joint_angles.shape == th.shape and r.joint_angles_paper.shape == th.shape
            assert r.states.shape == (th.shape[0],) and r.scores.shape == (len(MOTIONS),)
            assert float(position_error_mm(r.T_CD, T)) < 1.0
            assert float(yaw_error_deg(r.T_CD, T)) < 0.1
            err_c = float(torch.rad2deg((r.joint_angles - th).abs()).mean())
            err_p = float(torch.rad2deg((r.joint_angles_paper - th).abs()).mean())
            assert err_c < 10.0, (strategy, label, err_c)
            assert err_c < err_p + 0.5, (strategy, label, err_c, err_p)


def test_noisy_random_view_still_recognized(small_setup):
    from torchmimesis.viewpoints import random_views

    T = random_views(1, small_setup["humanoid"], small_setup["camera"], seed=4)[0]
    obs = observed(small_setup, T, noise_px=1.0, seed=2)
    res = small_setup["mim"].imitate_batch([o[2] for o in obs], [o[3] for o in obs], strategy="I")
    correct = sum(r.label == o[0] for r, o in zip(res, obs))
    assert correct >= len(obs) - 1
    # the six static markers are coplanar: seen nearly face-on, 1 px noise leaves a few degrees of yaw
    assert float(np.median([float(yaw_error_deg(r.T_CD, T)) for r in res])) < 5.0



def test_scores_equal_protosymbols_recognize(small_setup):
    # without the visibility evidence the scores are the masked forward algorithm of ProtoSymbols
    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0,
                  visibility_evidence=False)
    label, th, uv, vis = observed(small_setup, paper_view(0))[1]
    r = mim.imitate(uv, vis, strategy="I")
    syms = mim.view(r.T_CD, "I")[0].symbols
    x = torch.where(vis[..., None], uv, torch.zeros_like(uv)).reshape(1, uv.shape[0], -1)
    idx_, scores = syms.recognize(x, vis.repeat_interleave(2, -1)[None])
    torch.testing.assert_close(r.scores, scores[0], rtol=1e-9, atol=1e-6)
    assert int(idx_[0]) == r.index


def test_view_cache_and_padded_batch(small_setup):
    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0)
    obs = observed(small_setup, paper_view(0))[:3]
    r1 = mim.imitate_batch([o[2] for o in obs], [o[3] for o in obs])
    assert mim.views.misses == 1
    mim.imitate(obs[0][2], obs[0][3])
    assert mim.views.hits >= 1 and mim.views.misses == 1
    Tm = max(o[2].shape[0] for o in obs)
    uv = torch.full((3, Tm, 16, 2), float("nan"), dtype=F64)
    vis = torch.zeros(3, Tm, 16, dtype=torch.bool)
    lengths = torch.tensor([o[2].shape[0] for o in obs])
    for i, o in enumerate(obs):
        uv[i, : o[2].shape[0]] = o[2]
        vis[i, : o[2].shape[0]] = o[3]
    r2 = mim.imitate_batch(uv, vis, lengths=lengths)
    for a, b in zip(r1, r2):
        assert a.label == b.label
        torch.testing.assert_close(a.joint_angles, b.joint_angles)
        torch.testing.assert_close(a.states, b.states)


def test_some_frames_without_static_markers_still_work(small_setup):
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    vis = vis.clone()
    vis[:10, :6] = False  # the first 10 frames lose every static marker
    uv = torch.where(vis[..., None], uv, torch.full_like(uv, float("nan")))
    r = mim.imitate(uv, vis)
    assert r.label == label
    assert r.diagnostics["pose_frames_skipped"] == 10
    assert float(position_error_mm(r.T_CD, paper_view(0))) < 1.0


# ----------------------------------------------------------------------------- bad input

def test_bad_inputs(small_setup):
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    with pytest.raises(ValueError, match=r"uv must have shape \[T, 16, 2\]"):
        mim.imitate(uv[:, :15], vis[:, :15])
    with pytest.raises(ValueError, match="visible must have shape"):
        mim.imitate(uv, vis[:, :15])
    with pytest.raises(TypeError, match="visible must be a bool"):
        mim.imitate(uv, vis.float())
    with pytest.raises(ValueError, match="every marker is hidden"):
        mim.imitate(uv, torch.zeros_like(vis))
    # too few static markers and too few markers in all for the whole-body pose, in every frame:
    # the message names the frames
    v2 = vis.clone()
    v2[:, 1:6] = False
    v2[:, 9:] = False
    with pytest.raises(ValueError, match=r"no frame has the 3 visible, non-collinear static markers.*0:1, 1:1"):
        mim.imitate(uv, v2)
    # a camera that does not match the observation's range (pixels of a 4x larger image)
    with pytest.raises(ValueError, match="camera does not match"):
        mim.imitate(uv * 4.0, vis)
    bad = uv.clone()
    bad[0, 0, 0] = float("nan")
    v3 = vis.clone()
    v3[0, 0] = True
    with pytest.raises(ValueError, match="NaN"):
        mim.imitate(bad, v3)
    with pytest.raises(ValueError, match="strategy"):
        mim.imitate(uv, vis, strategy="III")


def test_symbols_from_a_different_humanoid(small_setup):
    syms = small_setup["symbols"]
    cart = small_setup["mim"].cartesian
    h, cam = small_setup["humanoid"], small_setup["camera"]
    # cartesian symbols converted for other marker names
    other = cart.with_emissions(cart.means, cart.covars, space="cartesian", noise_covar=cart.noise_covar,
                                joint_means=cart.joint_means, joint_covars=cart.joint_covars,
                                cross_covars=cart.cross_covars,
                                meta=dict(cart.meta or {}, marker_names=[f"m{i}" for i in range(16)]))
    with pytest.raises(ValueError, match="different humanoid"):
        Mimesis(other, h, cam)
    # joint-space symbols of another dimension
    J = 12
    small = syms.with_emissions(syms.means[..., :J], syms.covars[..., :J, :J], space="joint")
    with pytest.raises(ValueError, match="different humanoid"):
        Mimesis(small, h, cam)



@pytest.mark.parametrize("stride", [0, 4])
def test_mirrored_pose_hypothesis_equals_imitating_both_poses_explicitly(small_setup, stride):
    """pose_hypotheses scores the mirrored pose without decoding it: the result must equal imitating
    under each candidate pose explicitly (known poses, no hypotheses) and keeping the likelier;
    with the screen (stride > 0) a mirror whose bag-of-frames score is below the kept pose's is
    not a candidate."""
    from torchmimesis.sequence_pose import mirror_pose, refine_pose_with_motion
    from torchmimesis.viewpoints import random_views

    s0 = small_setup["mim"]
    h, cam = small_setup["humanoid"], small_setup["camera"]
    mim = Mimesis(small_setup["symbols"], h, cam, noise_px=1.0, mirror_screen_stride=stride)
    T = random_views(1, h, cam, seed=4)[0]
    obs = observed(small_setup, T, noise_px=1.0, seed=3)
    uvs, viss = [o[2] for o in obs], [o[3] for o in obs]
    poses, _ = mim.estimate_poses(uvs, viss)
    res = mim.imitate_batch(uvs, viss, strategy="I")
    assert mim.pose_hypotheses and s0.mirror_screen_stride == 4  # the default screens
    n_tried = n_out = 0
    for (uv, vis), T0, r in zip(zip(uvs, viss), poses, res):
        _, rms0 = refine_pose_with_motion(T0, uv, vis, None, h, cam, noise_px=mim.noise_px, iterations=0,
                                          return_rms=True)
        T1, rms1 = refine_pose_with_motion(mirror_pose(T0), uv, vis, None, h, cam, noise_px=mim.noise_px,
                                           iterations=6, return_rms=True)
        cands = [T0]
        plausible = rms1 < 1.5 * rms0 + 2.0 * max(mim.noise_px, 0.1) and float(yaw_error_deg(T1, T0)) > 2.0
        if plausible:
            n_tried += 1
            out = stride > 0 and _np_bag_score(mim, uv, vis, T1, "I", stride) < _np_bag_score(mim, uv, vis, T0, "I", stride)
            n_out += out
            assert bool(r.diagnostics.get("pose_mirror_screened_out", False)) == out
            if not out:
                cands.append(T1)
        assert bool(r.diagnostics.get("pose_mirror_tried", False)) == plausible
        ref = [mim.imitate_batch([uv], [vis], strategy="I", T_CD=[Tc])[0] for Tc in cands]
        best = max(range(len(ref)), key=lambda j: ref[j].diagnostics["log_likelihood"])
        e = ref[best]
        assert bool(r.diagnostics.get("pose_mirror_chosen", False)) == (best == 1)
        assert r.label == e.label
        torch.testing.assert_close(r.T_CD, e.T_CD, rtol=0, atol=1e-12)
        torch.testing.assert_close(r.scores, e.scores, rtol=1e-9, atol=1e-6)
        assert torch.equal(r.states, e.states)
        torch.testing.assert_close(r.joint_angles, e.joint_angles, rtol=0, atol=1e-9)
        torch.testing.assert_close(r.joint_angles_paper, e.joint_angles_paper, rtol=0, atol=1e-12)
    assert n_tried > 0  # the check exercised the mirrored path
    if stride:
        assert n_out > 0  # ... and the screen
    assert mim.seconds_converting > 0 and mim.views.misses > 0



@pytest.mark.parametrize("strategy", ["I", "II"])
def test_the_screens_bounds_take_the_exact_screens_decisions(small_setup, strategy):
    """The screen rules a mirror out from an upper bound of its score (no visibility model) and,
    for Strategy II, a lower bound of the kept pose's ray-space score (its best states converted
    alone) before the exact scores: its decisions are those of the exact scores."""
    from torchmimesis.sequence_pose import mirror_pose, refine_pose_with_motion
    from torchmimesis.viewpoints import random_views

    h, cam = small_setup["humanoid"], small_setup["camera"]
    mim = Mimesis(small_setup["symbols"], h, cam, noise_px=1.0, conversion="unscented")
    n_tried = 0
    for seed in (4, 9):
        T = random_views(1, h, cam, seed=seed)[0]
        obs = observed(small_setup, T, noise_px=1.0, seed=3)
        uvs, viss = [o[2] for o in obs], [o[3] for o in obs]
        poses, _ = mim.estimate_poses(uvs, viss)
        res = mim.imitate_batch(uvs, viss, strategy=strategy)
        for uv, vis, T0, r in zip(uvs, viss, poses, res):
            if not r.diagnostics.get("pose_mirror_tried"):
                continue
            n_tried += 1
            T1 = refine_pose_with_motion(mirror_pose(T0), uv, vis, None, h, cam, noise_px=mim.noise_px,
                                         iterations=6)
            out = _np_bag_score(mim, uv, vis, T1, strategy, 4) < _np_bag_score(mim, uv, vis, T0, strategy, 4)
            assert bool(r.diagnostics.get("pose_mirror_screened_out", False)) == out
    assert n_tried > 0


def _np_bag_score(mim, uv, vis, T_CD, strategy, stride):
    """Reference bag-of-frames score: every stride-th frame's best log emission over all symbols and
    states, by the independent ``gaussian.gmm_component_log_prob`` plus the Bernoulli visibility
    term written out from ``visibility_model`` (NumPy sums)."""
    from torchmimesis.gaussian import gmm_component_log_prob

    space = "ray" if strategy == "II" else strategy
    syms = mim.view(T_CD, space)[0].symbols
    x, m = mim.observation_features(uv[::stride], vis[::stride], space)
    S = syms.covars + syms.noise_covar
    comp = gmm_component_log_prob(x[None], syms.means, S, m[None])[0]  # [T, K, N, M]
    lp, lq = mim.visibility_model(T_CD)  # [K, N, M, n]
    v = vis[::stride].numpy().astype(bool)  # [T, n]
    lpn, lqn = lp.numpy(), lq.numpy()
    vterm = np.stack([np.where(vt, lpn, lqn).sum(-1) for vt in v])  # [T, K, N, M]
    log_b = torch.logsumexp(comp + torch.from_numpy(vterm) + torch.log(syms.weights), dim=-1)  # [T, K, N]
    return float(log_b.flatten(1).max(-1).values.sum())


def test_mirror_screen_scores_match_reference_and_bound_the_forward_loglik(small_setup):
    """mirror_screen_scores against an independent reference (another scorer, the visibility term
    written out), for I and ray (and II, screened in ray space); the score is an upper bound on
    every symbol's forward log-likelihood of the subsampled sequence."""
    from torchmimesis.sequence_pose import mirror_pose
    from torchmimesis.viewpoints import random_views

    mim = small_setup["mim"]
    h, cam = small_setup["humanoid"], small_setup["camera"]
    T = random_views(1, h, cam, seed=5)[0]
    label, th, uv, vis = observed(small_setup, T, noise_px=1.0, seed=2)[0]
    T0 = mim.estimate_poses([uv], [vis])[0][0]
    T1 = mirror_pose(T0)
    for strategy, stride in (("I", 4), ("ray", 3), ("II", 1)):
        a0, a1 = mim.mirror_screen_scores(uv, vis, T0, T1, strategy=strategy, stride=stride)
        assert a0 == pytest.approx(_np_bag_score(mim, uv, vis, T0, strategy, stride), rel=1e-9, abs=1e-6)
        assert a1 == pytest.approx(_np_bag_score(mim, uv, vis, T1, strategy, stride), rel=1e-9, abs=1e-6)
        space = "ray" if strategy == "II" else strategy
        view = mim.view(T0, space)[0]
        x, m = mim.observation_features(uv[::stride], vis[::stride], space)
        L = torch.tensor([x.shape[0]])
        _, log_b = view(*view.select(x[None], m[None]), L)
        _, ll = forward(log_b, mim.log_pi, mim.log_A, L, return_alpha=False)
        assert float(ll.max()) <= a0 + 1e-9


def test_mirror_screen_bad_input(small_setup):
    mim = small_setup["mim"]
    h, cam = small_setup["humanoid"], small_setup["camera"]
    for bad, err in ((-1, ValueError), (1.5, TypeError), (True, TypeError), ("4", TypeError)):
        with pytest.raises(err, match="mirror_screen_stride"):
            Mimesis(small_setup["symbols"], h, cam, mirror_screen_stride=bad)
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    T0 = paper_view(0)
    for bad, err in ((0, ValueError), (-2, ValueError), (2.0, TypeError)):
        with pytest.raises(err, match="stride"):
            mim.mirror_screen_scores(uv, vis, T0, T0, stride=bad)
    with pytest.raises(ValueError, match="strategy"):
        mim.mirror_screen_scores(uv, vis, T0, T0, strategy="III")
    with pytest.raises(ValueError, match="uv"):
        mim.mirror_screen_scores(uv[..., :1], vis, T0, T0)




def test_smoothing_keeps_recognition_and_accuracy(small_setup):
    T = paper_view(0)
    obs = observed(small_setup, T, noise_px=1.0, seed=9)[:3]
    base = small_setup["mim"].imitate_batch([o[2] for o in obs], [o[3] for o in obs])
    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0, smoothing=1.5)
    res = mim.imitate_batch([o[2] for o in obs], [o[3] for o in obs])
    for (label, th, uv, vis), r, r0 in zip(obs, res, base):
        assert r.label == label and torch.equal(r.states, r0.states)
        err = float(torch.rad2deg((r.joint_angles - th).abs()).mean())
        err0 = float(torch.rad2deg((r0.joint_angles - th).abs()).mean())
        assert err < err0 + 1.0, (err, err0)


def test_config_is_frozen_checked_and_read_as_attributes(small_setup):
    args = (small_setup["symbols"], small_setup["humanoid"], small_setup["camera"])
    cfg = MimesisConfig(noise_px=2.0, smoothing=1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.noise_px = 3.0
    mim = Mimesis(*args, config=cfg, strategy="ray")
    assert mim.config.strategy == "ray" and mim.noise_px == 2.0 and mim.smoothing == 1.0
    assert cfg.scoring_noise_px == 2.0 and MimesisConfig(noise_px=0.0).scoring_noise_px == 0.5
    with pytest.raises(AttributeError, match="no attribute"):
        mim.not_an_option
    bad = {"visibility_samples": 0, "visibility_resolution": (0.0, 3.0),
           "noise_px": float("nan"), "smoothing": -1.0, "min_noise_px": 0.0, "n_particles": 0,
           "strategy": "III", "conversion": "exact", "pose_method": "pnp", "missing": "zero", "seed": -1,
           "mirror_screen_stride": -1}
    for name, value in bad.items():
        with pytest.raises(ValueError, match=name):
            Mimesis(*args, **{name: value})
    # the wrong kind of value (a float count, a string or int flag, one number for two): TypeError
    for name, value in {"cache_resolution": (1e-3,), "cache_size": 2.5, "pose_hypotheses": "yes",
                        "visibility_evidence": 1}.items():
        with pytest.raises(TypeError, match=name):
            Mimesis(*args, **{name: value})
    # options tried and not adopted are not options
    for name in ("recognition_noise_px", "visibility_weight", "generation", "refine_joints", "pose_refinement",
                 "scorer", "view_conversion"):
        with pytest.raises(TypeError, match="unknown option"):
            Mimesis(*args, **{name: 1})
    with pytest.raises(TypeError, match="config must be a MimesisConfig"):
        Mimesis(*args, config={"noise_px": 1.0})


def test_given_poses_and_lengths_bad_input(small_setup):
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    with pytest.raises(ValueError, match="T_CD must hold one"):
        mim.imitate_batch([uv, uv], [vis, vis], T_CD=[paper_view(0)])
    with pytest.raises(TypeError, match="lengths"):
        mim.imitate_batch(uv[None], vis[None], lengths=torch.tensor([2.5]))
    with pytest.raises(ValueError, match="lengths"):
        mim.imitate_batch(uv[None], vis[None], lengths=torch.tensor([uv.shape[0] + 1]))
    with pytest.raises(ValueError, match="non-empty lists"):
        mim.imitate_batch([], [])


def test_to_moves_the_recognizer_and_rebuilds_its_views(small_setup, device):
    """After .to(device) the caches are rebuilt there and every output equals the CPU result."""
    T = paper_view(0)
    label, th, uv, vis = observed(small_setup, T)[0]
    mim = Mimesis(small_setup["symbols"], small_setup["humanoid"], small_setup["camera"], noise_px=1.0)
    r0 = mim.imitate(uv, vis)
    assert mim.views.misses == 1
    mim.to(device)
    assert mim.views.misses == 0 and mim.cartesian.means.device.type == device.type
    r1 = mim.imitate(uv.to(device), vis.to(device))
    assert r1.label == r0.label and r1.joint_angles.device.type == device.type
    torch.testing.assert_close(r1.joint_angles.cpu(), r0.joint_angles, rtol=0, atol=1e-9)
    torch.testing.assert_close(r1.scores.cpu(), r0.scores, rtol=1e-10, atol=1e-8)


# ----------------------------------------------------------------------------- classes of bad input
# Each class of input is tried on every entry point that takes it; every error is a TypeError
# (the wrong kind of value) or a ValueError (the right kind, out of range) naming the argument.

_BAD_OPTIONS = [  # (option, value, error): every one refused when the recognizer is built
    ("missing", "bogus", ValueError), ("smoothing", -1, ValueError), ("smoothing", float("nan"), ValueError),
    ("smoothing", float("inf"), ValueError), ("smoothing", True, TypeError), ("min_noise_px", -1, ValueError),
    ("min_noise_px", 0.0, ValueError), ("min_noise_px", float("nan"), ValueError), ("noise_px", float("nan"), ValueError),
    ("noise_px", float("inf"), ValueError), ("noise_px", -1.0, ValueError), ("noise_px", "1", TypeError),
    ("noise_px", 1 + 1j, TypeError), ("cache_size", -1, ValueError), ("cache_size", 0, ValueError),
    ("cache_size", True, TypeError), ("cache_size", 2.0, TypeError), ("cache_resolution", (0, 0), ValueError),
    ("cache_resolution", (1e200, 0.02), ValueError), ("cache_resolution", (5e-4, 1e200), ValueError),
    ("cache_resolution", (1e-300, 0.02), ValueError), ("cache_resolution", (float("nan"), 0.02), ValueError),
    ("cache_resolution", 0.5, TypeError), ("cache_resolution", "ab", TypeError),
    ("visibility_resolution", (0.03, -3.0), ValueError), ("visibility_resolution", (0.03, 400.0), ValueError),
    ("visibility_samples", 0, ValueError), ("visibility_samples", True, TypeError),
    ("visibility_samples", 10 ** 9, ValueError), ("n_particles", 0, ValueError), ("n_particles", True, TypeError),
    ("n_particles", 2000.0, TypeError), ("n_particles", 10 ** 9, ValueError), ("pose_hypotheses", 1, TypeError),
    ("pose_hypotheses", None, TypeError), ("mirror_screen_stride", -1, ValueError),
    ("mirror_screen_stride", True, TypeError), ("seed", 1.5, TypeError), ("seed", True, TypeError),
    ("seed", "0", TypeError), ("seed", -1, ValueError), ("progress", 1, TypeError),
    ("visibility_evidence", "no", TypeError), ("strategy", "iii", ValueError), ("strategy", None, ValueError),
    ("conversion", "exact", ValueError), ("pose_method", None, ValueError),
]


@pytest.mark.parametrize("name,value,err", _BAD_OPTIONS, ids=[f"{n}={v!r}" for n, v, _ in _BAD_OPTIONS])
@pytest.mark.parametrize("how", ["kwargs", "config"])
def test_every_bad_option_is_refused_at_construction(small_setup, name, value, err, how):
    """Out-of-range, non-finite and wrong-kind options raise when the recognizer (or its config)
    is built, naming the option; none is accepted to fail later."""
    args = (small_setup["symbols"], small_setup["humanoid"], small_setup["camera"])
    with pytest.raises(err, match=name):
        if how == "kwargs":
            Mimesis(*args, **{name: value})
        else:
            MimesisConfig(**{name: value})


@pytest.mark.parametrize("name", ["recognition_noise_px", "pose_refinement", "visibility_weight", "view_conversion",
                                  "scorer", "generation", "refine_joints"])
def test_options_not_in_the_api_say_they_do_not_exist(small_setup, name):
    args = (small_setup["symbols"], small_setup["humanoid"], small_setup["camera"])
    assert name not in {f.name for f in dataclasses.fields(MimesisConfig)}
    with pytest.raises(TypeError, match=rf"unknown option\(s\) \['{name}'\]: no such option exists"):
        Mimesis(*args, **{name: 1})
    with pytest.raises(TypeError, match=name):
        MimesisConfig(**{name: 1})


def test_noise_px_zero_is_a_noiseless_observation(small_setup):
    """noise_px = 0 is allowed (noiseless observations); scoring then assumes min_noise_px."""
    args = (small_setup["symbols"], small_setup["humanoid"], small_setup["camera"])
    assert Mimesis(*args, noise_px=0.0).config.scoring_noise_px == 0.5


def _bad_T(kind: str) -> object:
    T = paper_view(0).clone()
    if kind == "last_row":
        T[3] = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=F64)
    elif kind == "not_orthonormal":
        T[:3, :3] *= 2.0
    elif kind == "reflection":
        T[:3, 0] *= -1.0
    elif kind == "nan":
        T[0, 3] = float("nan")
    elif kind == "inf":
        T[1, 3] = float("inf")
    elif kind == "complex":
        T = T.to(torch.complex128)
    elif kind == "int":
        T = T.round().long()
    elif kind == "bool":
        T = T != 0
    elif kind == "shape":
        T = T[:3]
    elif kind == "batched":
        T = T[None]
    elif kind == "list":
        T = T.tolist()
    return T


_T_KINDS = {"last_row": ValueError, "not_orthonormal": ValueError, "reflection": ValueError, "nan": ValueError,
            "inf": ValueError, "complex": TypeError, "int": TypeError, "bool": TypeError, "shape": ValueError,
            "batched": ValueError, "list": TypeError}
_T_ENTRIES = {
    "imitate_batch": lambda mim, uv, vis, T: mim.imitate_batch([uv], [vis], T_CD=[T]),
    "view": lambda mim, uv, vis, T: mim.view(T),
    "views.key": lambda mim, uv, vis, T: mim.views.key(T),
    "visibility_model": lambda mim, uv, vis, T: mim.visibility_model(T),
    "mirror_screen_scores": lambda mim, uv, vis, T: mim.mirror_screen_scores(uv, vis, paper_view(0), T),
    "bag_score": lambda mim, uv, vis, T: mim.bag_score(*mim.observation_features(uv, vis, "I"), T, "I"),
    "observe": lambda mim, uv, vis, T: __import__("torchmimesis.occlusion", fromlist=["observe"]).observe(
        mim.humanoid, torch.zeros(2, 20, dtype=F64), T, mim.camera),
}


@pytest.mark.parametrize("entry", sorted(_T_ENTRIES))
@pytest.mark.parametrize("kind", sorted(_T_KINDS))
def test_T_CD_that_is_not_a_rigid_transform_is_refused_everywhere(small_setup, entry, kind):
    """A last row other than (0, 0, 0, 1), a rotation that is not orthonormal (or a reflection), NaN,
    inf, complex / integer / bool values, the wrong shape: one clear error naming T_CD, on every
    entry a pose takes (never a silent cast or a result from a non-rigid map)."""
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    with pytest.raises(_T_KINDS[kind], match="T_CD|T_mirror"):
        _T_ENTRIES[entry](mim, uv, vis, _bad_T(kind))


@pytest.mark.parametrize("given", ["fewer", "more", "tensor_fewer", "not_a_sequence"])
def test_not_one_T_CD_per_sequence_names_T_CD_and_the_batch_size(small_setup, given):
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    T = paper_view(0)
    T_CD = {"fewer": [T], "more": [T, T, T], "tensor_fewer": T[None], "not_a_sequence": 3}[given]
    err = TypeError if given == "not_a_sequence" else ValueError
    with pytest.raises(err, match="T_CD") as e:
        mim.imitate_batch([uv, uv], [vis, vis], T_CD=T_CD)
    if err is ValueError:
        assert "batch size is 2" in str(e.value)


def test_given_T_CD_list_or_tensor_or_float32_gives_the_same_result(small_setup):
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    T = paper_view(0)
    a = mim.imitate_batch([uv], [vis], T_CD=[T])[0]
    b = mim.imitate_batch([uv], [vis], T_CD=T[None])[0]
    c = mim.imitate_batch([uv], [vis], T_CD=[T.float()])[0]
    assert a.label == b.label == c.label and torch.equal(a.states, b.states)
    torch.testing.assert_close(a.scores, b.scores, rtol=0, atol=0)


_UV_KINDS = {  # (uv transform, visible transform, error, message)
    "complex_uv": (lambda u: u.to(torch.complex128), None, TypeError, "uv.*real"),
    "int_uv": (lambda u: u.nan_to_num().round().long(), None, TypeError, r"uv(\[0\])? must be a float32 or float64"),
    "bool_uv": (lambda u: u.nan_to_num() > 0, None, TypeError, r"uv(\[0\])? must be a float32 or float64"),
    "float16_uv": (lambda u: u.half(), None, TypeError, r"uv(\[0\])? must be a float32 or float64"),
    "complex_visible": (None, lambda v: v.to(torch.complex64), TypeError, r"visible(\[0\])? must be a bool"),
    "int_visible": (None, lambda v: v.long(), TypeError, r"visible(\[0\])? must be a bool"),
    "nan_where_visible": (lambda u: u.index_put((torch.tensor([0]), torch.tensor([0])),
                                                torch.tensor(float("nan"), dtype=F64)), None, ValueError, "NaN|finite"),
    "inf_where_visible": (lambda u: u.index_put((torch.tensor([1]), torch.tensor([0])),
                                                torch.tensor(float("inf"), dtype=F64)), None, ValueError, "inf|finite"),
    "no_frames": (lambda u: u[:0], lambda v: v[:0], ValueError, "at least one frame"),
    "nothing_visible": (None, lambda v: torch.zeros_like(v), ValueError, "every marker is hidden"),
}
_UV_ENTRIES = {
    "imitate": lambda mim, u, v: mim.imitate(u, v),
    "imitate_batch_list": lambda mim, u, v: mim.imitate_batch([u], [v]),
    "imitate_batch_padded": lambda mim, u, v: mim.imitate_batch(u[None], v[None]),
    "mirror_screen_scores": lambda mim, u, v: mim.mirror_screen_scores(u, v, paper_view(0), paper_view(0)),
    "estimate_poses": lambda mim, u, v: mim.estimate_poses([u], [v]),
}


@pytest.mark.parametrize("entry", sorted(_UV_ENTRIES))
@pytest.mark.parametrize("kind", sorted(_UV_KINDS))
def test_observations_of_the_wrong_kind_are_refused_everywhere(small_setup, entry, kind):
    """Complex, integer, bool or float16 pixels, a non-bool mask, NaN/inf where visible, no frames,
    nothing visible: a clear error on every entry an observation takes (complex is never silently
    cast to its real part)."""
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    fu, fv, err, msg = _UV_KINDS[kind]
    if entry == "estimate_poses" and kind == "nothing_visible":
        msg = "no frame has the 3 visible"
    u = fu(uv) if fu else uv
    v = fv(vis) if fv else vis
    if kind.endswith("_where_visible"):
        v = v.clone()
        v[:2, 0] = True
    with pytest.raises(err, match=msg):
        _UV_ENTRIES[entry](mim, u, v)


def test_nan_is_allowed_where_hidden(small_setup):
    """Hidden markers' pixels are ignored: NaN (what observe gives), inf or any number there
    gives the same imitation."""
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    assert not bool(vis.all()) and bool(torch.isnan(uv[~vis]).all())
    r0 = mim.imitate(uv, vis)
    for fill in (float("inf"), 1e9, 0.0):
        r = mim.imitate(torch.where(vis.unsqueeze(-1), uv, torch.full_like(uv, fill)), vis)
        assert r.label == r0.label and torch.equal(r.states, r0.states)
        torch.testing.assert_close(r.scores, r0.scores, rtol=0, atol=0)


@pytest.mark.parametrize("lengths,err,msg", [
    ([2.5], TypeError, "integers"), (torch.tensor([2.5]), TypeError, "integers"), ([True], TypeError, "integers"),
    (torch.tensor([True]), TypeError, "integers"), ([0], ValueError, ">= 1"), ([10 ** 6], ValueError, "<= T"),
    ([5, 5], ValueError, r"shape \[1\]"), ("5", TypeError, "lengths"), (torch.tensor([[5]]), ValueError, "shape"),
])
def test_lengths_of_a_padded_batch(small_setup, lengths, err, msg):
    """Floats and bools are refused (never truncated), so are out-of-range or misshapen lengths."""
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    with pytest.raises(err, match=msg):
        mim.imitate_batch(uv[None], vis[None], lengths=lengths)


def test_lengths_as_a_list_of_ints_equal_a_tensor(small_setup):
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    T = uv.shape[0]
    U = torch.stack([uv, uv])
    V = torch.stack([vis, vis])
    a = mim.imitate_batch(U, V, lengths=[T, T - 7])
    b = mim.imitate_batch(U, V, lengths=torch.tensor([T, T - 7]))
    c = mim.imitate(uv[: T - 7], vis[: T - 7])
    assert [r.label for r in a] == [r.label for r in b]
    assert torch.equal(a[1].states, b[1].states) and torch.equal(a[1].states, c.states)
    with pytest.raises(ValueError, match="lengths is only for a padded"):
        mim.imitate_batch([uv], [vis], lengths=[T])


def test_empty_batches_are_refused(small_setup):
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    with pytest.raises(ValueError, match="B = 0"):
        mim.imitate_batch(uv[None][:0], vis[None][:0])
    with pytest.raises(ValueError, match="non-empty lists"):
        mim.imitate_batch([], [])
    with pytest.raises(TypeError, match="lists of tensors"):
        mim.imitate_batch("uv", "vis")


def test_symbols_with_no_proto_symbol_or_of_the_wrong_type(small_setup):
    """K = 0 symbols never reach the recognizer: refused where they are made, or by Mimesis."""
    h, cam, syms = small_setup["humanoid"], small_setup["camera"], small_setup["symbols"]
    with pytest.raises(ValueError, match="K|symbol|at least one"):
        Mimesis(syms.__class__(syms.startprob[:0], syms.transmat[:0], syms.weights[:0], syms.means[:0],
                               syms.covars[:0], names=[], space=syms.space), h, cam)
    with pytest.raises(TypeError, match="symbols must be ProtoSymbols"):
        Mimesis({"walk": []}, h, cam)
    with pytest.raises(TypeError, match="camera must be a torchmimesis Camera"):
        Mimesis(syms, h, "camera")


def test_pose_failure_names_how_many_static_markers_were_visible(small_setup):
    mim = small_setup["mim"]
    label, th, uv, vis = observed(small_setup, paper_view(0))[0]
    v2 = vis.clone()
    v2[:, 2:6] = False    # at most two static markers in any frame
    v2[:, 8:] = False     # and four markers in all: too few for the whole-body pose too
    with pytest.raises(ValueError, match=r"at most 2 visible in a frame\); frames \(frame:visible static markers\)"):
        mim.imitate(uv, v2)
    with pytest.raises(TypeError, match="T_CD_estimated"):
        mim.imitate_batch([uv], [vis], T_CD=[paper_view(0)], T_CD_estimated=1)
    with pytest.raises(ValueError, match=r"x must have shape \[T, D\]"):
        mim.bag_score(uv, vis, paper_view(0), "I")
    x, m = mim.observation_features(uv, vis, "I")
    with pytest.raises(TypeError, match="x must be"):
        mim.bag_score(x.tolist(), m, paper_view(0), "I")
    with pytest.raises(TypeError, match="mask must be a bool"):
        mim.bag_score(x, m.double(), paper_view(0), "I")
