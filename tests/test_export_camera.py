"""The camera recognizer (the view an input) against the view recognizer built for each view,
visibility evidence and Strategy II included, eagerly, scripted and as an exported program loaded
where torchmimesis cannot be imported; the per-view grouping and the sidecar's options."""
import json
import os
import subprocess
import sys

import pytest
import torch

from torchmimesis import export as ex

from test_export import _RUNNER, _close, _site_dir, view_setup  # noqa: F401  (view_setup: a fixture)

F64 = torch.float64


@pytest.fixture(scope="module")
def cam_setup(view_setup):
    from torchmimesis.mimesis import Mimesis

    v = view_setup
    mim = Mimesis(v["symbols"], v["h"], v["cam"], conversion="unscented")
    keys = [mim.views.key_matrix(mim.views.key(T)) for T in v["views"]]  # the views the library converts for
    batches = [v["batch"](T) for T in keys]
    return dict(v, keys=keys, batches=batches)


def _views(T, B):
    return T.expand(B, 4, 4).contiguous()


@pytest.mark.parametrize("strategy", ["I", "II", "ray"])
def test_camera_recognizer_equals_view_recognizer_at_three_views(cam_setup, strategy):
    c = cam_setup
    h, cam, syms = c["h"], c["cam"], c["symbols"]
    cam_r = ex.CameraRecognizer(syms, h, cam, strategy)
    cam_32 = ex.CameraRecognizer(syms, h, cam, strategy, dtype=torch.float32)
    scripted = torch.jit.script(cam_r)
    for T, (uv, vis, L) in zip(c["keys"], c["batches"]):
        want = ex.ViewRecognizer(syms, h, cam, T, strategy, conversion="unscented")(uv, vis, L)
        Tb = _views(T, uv.shape[0])
        _close(cam_r(uv, vis, L, Tb), want, F64)
        _close(scripted(uv, vis, L, Tb), want, F64)
        want32 = ex.ViewRecognizer(syms, h, cam, T, strategy, dtype=torch.float32, conversion="unscented")(
            uv.float(), vis, L)
        _close(cam_32(uv.float(), vis, L, Tb.float()), want32, torch.float32)
        _close(cam_32(uv.float(), vis, L, Tb.float()), want, torch.float32)


def test_visibility_evidence_is_scored_and_can_be_left_out(cam_setup):
    c = cam_setup
    h, cam, syms = c["h"], c["cam"], c["symbols"]
    T, (uv, vis, L) = c["keys"][1], c["batches"][1]
    Tb = _views(T, uv.shape[0])
    with_vis = ex.CameraRecognizer(syms, h, cam, "I")(uv, vis, L, Tb)
    without = ex.CameraRecognizer(syms, h, cam, "I", visibility_evidence=False)(uv, vis, L, Tb)
    _close(without, ex.ViewRecognizer(syms, h, cam, T, "I", conversion="unscented", visibility_evidence=False)(
        uv, vis, L), F64)
    assert (with_vis - without).abs().max() > 1.0  # the evidence moves the scores by more than round-off
    # the library's visibility model of the view, folded by hand: seen markers add log p, hidden log (1 - p)
    from torchmimesis.mimesis import Mimesis
    mim = Mimesis(syms, h, cam, conversion="unscented")
    lp, lq = mim.views.compute_visibility_model(T)
    r = ex.CameraRecognizer(syms, h, cam, "I")
    vw, vc = r.views_visibility(T[None])
    G = lp.shape[0] * lp.shape[1] * lp.shape[2]
    assert torch.allclose(vw[0], (lp - lq).reshape(G, -1).t(), rtol=0, atol=1e-12)
    assert torch.allclose(vc[0], lq.reshape(G, -1).sum(-1), rtol=0, atol=1e-12)


def test_one_conversion_per_distinct_view(cam_setup, monkeypatch):
    """A batch of one view converts once; a mixed batch once per distinct view, each sequence
    scored under its own."""
    from torchmimesis.camera_recognizers import distinct_views

    c = cam_setup
    r = ex.CameraRecognizer(c["symbols"], c["h"], c["cam"], "I")
    calls = []
    inner = r.view_gaussians
    monkeypatch.setattr(r, "view_gaussians", lambda T: calls.append(T.shape[0]) or inner(T))
    (uv0, vis0, L0), (uv2, vis2, L2) = c["batches"][0], c["batches"][2]
    B = uv0.shape[0]
    r(uv0, vis0, L0, _views(c["keys"][0], B))
    assert calls == [1]
    which = torch.arange(B) % 2 == 1
    uvm = torch.where(which[:, None, None, None], uv2, uv0)
    vism = torch.where(which[:, None, None], vis2, vis0)
    Lm = torch.where(which, L2, L0)
    Tm = torch.where(which[:, None, None], _views(c["keys"][2], B), _views(c["keys"][0], B))
    calls.clear()
    got = r(uvm, vism, Lm, Tm)
    assert calls == [2]
    _close(got[~which], r(uv0, vis0, L0, _views(c["keys"][0], B))[~which], F64)
    _close(got[which], r(uv2, vis2, L2, _views(c["keys"][2], B))[which], F64)
    first, slot = distinct_views(Tm)
    assert first.tolist() == [0, 1] and slot.tolist() == which.long().tolist()
    bad = Tm.clone()
    bad[3, 0, 0] = float("nan")  # equal to no view, not even itself: its own slot
    first, slot = distinct_views(bad)
    assert first.tolist() == [0, 1, 3] and int(slot[3]) == 2


def test_exported_camera_files_run_without_torchmimesis(cam_setup, tmp_path):
    """The .pt2 camera recognizers (Strategy I with visibility evidence in float64 and float32,
    Strategy II) loaded by plain torch where torchmimesis cannot be imported, at the three views
    and on a batch mixing them, against the view recognizers."""
    c = cam_setup
    h, cam, syms = c["h"], c["cam"], c["symbols"]
    cases = {}
    mixed_T = torch.cat([_views(T, 2) for T in c["keys"]])
    mixed = tuple(torch.cat([b[i][:2] for b in c["batches"]]) for i in range(3))
    for strategy, dt in (("I", F64), ("II", F64), ("I", torch.float32)):
        r = ex.CameraRecognizer(syms, h, cam, strategy, dtype=dt)
        ins, wants = [], []
        for T, (uv, vis, L) in zip(c["keys"], c["batches"]):
            ins.append((uv.to(dt), vis, L, _views(T, uv.shape[0]).to(dt)))
            wants.append((ex.ViewRecognizer(syms, h, cam, T, strategy, conversion="unscented")(uv, vis, L),))
        ins.append((mixed[0].to(dt), mixed[1], mixed[2], mixed_T.to(dt)))
        wants.append((torch.cat([ex.ViewRecognizer(syms, h, cam, T, strategy, conversion="unscented")(
            b[0][:2], b[1][:2], b[2][:2]) for T, b in zip(c["keys"], c["batches"])]),))
        name = f"camera-{strategy}-{str(dt)[6:]}"
        uv, vis, L, Tb = ins[0]
        p, side = ex.save(r, tmp_path / f"{name}.pt2", example=(uv[:2, :3], vis[:2, :3], L[:2].clamp(max=3), Tb[:2]))
        cases[name] = {"path": str(p), "streaming": False, "inputs": ins, "expected": wants}
        info = json.loads(side.read_text())
        assert info["strategy"] == strategy and info["options"]["visibility_evidence"] is True
    torch.save(cases, tmp_path / "cases.pt")
    script = tmp_path / "runner.py"
    script.write_text(_RUNNER)
    env = {k: v_ for k, v_ in os.environ.items() if not k.startswith("PYTHON")}
    run = subprocess.run([sys.executable, "-I", "-S", str(script), _site_dir(), str(tmp_path / "cases.pt")],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    res = json.loads(run.stdout.strip().splitlines()[-1])
    assert res["hidden"] is True
    for name, worst in res["worst"].items():
        assert worst <= (1e-4 if name.endswith("float32") else 1e-9), (name, worst)


def test_camera_recognizer_rejects_bad_options(cam_setup):
    c = cam_setup
    h, cam, syms = c["h"], c["cam"], c["symbols"]
    with pytest.raises(ValueError, match="conversion must be 'unscented'"):
        ex.CameraRecognizer(syms, h, cam, "I", conversion="jacobian")
    with pytest.raises(ValueError, match="missing must be 'marginal'"):
        ex.CameraRecognizer(syms, h, cam, "I", missing="paper")
    with pytest.raises(ValueError, match="strategy"):
        ex.CameraRecognizer(syms, h, cam, "III")
    with pytest.raises(TypeError, match="visibility_evidence"):
        ex.CameraRecognizer(syms, h, cam, "I", visibility_evidence="yes")
    r = ex.CameraRecognizer(syms, h, cam, "I")
    bad = c["keys"][0].clone()
    bad[0, 3] = float("nan")
    with pytest.raises(ValueError, match="T_CD contains NaN"):
        r.check_views(bad[None])


def test_sidecar_records_the_options_and_load_checks_them(cam_setup, tmp_path):
    c = cam_setup
    r = ex.CameraRecognizer(c["symbols"], c["h"], c["cam"], "ray", noise_px=1.5, visibility_samples=8)
    uv, vis, L = c["batches"][0]
    p, side = ex.save(r, tmp_path / "cam.pt", format="torchscript",
                      example=(uv[:2, :3], vis[:2, :3], L[:2].clamp(max=3), _views(c["keys"][0], 2)))
    info = json.loads(side.read_text())
    assert info["options"] == {"noise_px": 1.5, "scoring_noise_px": 1.5, "min_noise_px": 0.5,
                               "conversion": "unscented", "visibility_evidence": True, "visibility_samples": 8,
                               "seed": 0, "missing": "marginal", "strategy": "ray"}
    # the options rebuild the module: the same scores
    opts = {k: v for k, v in info["options"].items() if k not in ("scoring_noise_px", "strategy")}
    again = ex.CameraRecognizer(c["symbols"], c["h"], c["cam"], info["strategy"], **opts)
    Tb = _views(c["keys"][0], uv.shape[0])
    _close(again(uv, vis, L, Tb), r(uv, vis, L, Tb), F64)
    m, _ = ex.load(p, noise_px=1.5, strategy="ray", visibility_evidence=True, recognizer="CameraRecognizer")
    _close(m(uv, vis, L, Tb), r(uv, vis, L, Tb), F64)
    with pytest.raises(ValueError, match=r"noise_px is 1.5 but 1.0 was expected"):
        ex.load(p, noise_px=1.0)
    with pytest.raises(ValueError, match="strategy is 'ray' but 'I' was expected"):
        ex.load(p, strategy="I")
    with pytest.raises(TypeError, match="unknown expectation 'noise'"):
        ex.load(p, noise=1.0)
    for key, bad, msg in (("visibility_evidence", "yes", "option visibility_evidence must be bool"),
                          ("noise_px", True, "option noise_px must be"),
                          ("strategy", "I", "differs from the sidecar's strategy")):
        edited = dict(info, options=dict(info["options"], **{key: bad}))
        side.write_text(json.dumps(edited))
        with pytest.raises(ValueError, match=msg):
            ex.load(p)
    side.write_text(json.dumps(dict(info, recognizer="Nope")))
    with pytest.raises(ValueError, match="recognizer 'Nope'"):
        ex.read_sidecar(p)


def test_cli_exports_a_camera_recognizer_with_its_options(tmp_path):
    from torchmimesis.cli import main
    from torchmimesis.training import bundled_symbols_path

    out = tmp_path / "camera.pt"
    assert main(["export", str(bundled_symbols_path()), str(out), "--recognizer", "camera", "--strategy", "II",
                 "--noise-px", "2", "--no-visibility-evidence"]) == 0
    info = json.loads((tmp_path / "camera.pt.json").read_text())
    assert info["strategy"] == "II" and info["options"]["noise_px"] == 2.0
    assert info["options"]["visibility_evidence"] is False
    m, _ = ex.load(out, strategy="II", noise_px=2.0, visibility_evidence=False)
    assert m is not None
