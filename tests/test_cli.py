"""The simulate / train / recognize / export subcommands on tiny configurations (seconds each)."""
import json

import numpy as np
import pytest
import torch

from torchmimesis.cli import main

TINY = ["--motions", "raise_arms,squat", "--max-patterns", "4", "--n-states", "4", "--n-mix", "1",
        "--n-iter", "3"]


def _json_out(capsys, argv):
    rc = main(argv)
    out = capsys.readouterr().out
    assert rc == 0, out
    return json.loads(out)


@pytest.mark.parametrize("command", ["simulate", "train", "recognize", "export"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--seed", "--device", "--json"):
        assert opt in text


def test_simulate_json_schema(capsys):
    d = _json_out(capsys, ["simulate", "--json"] + TINY)
    assert set(d) >= {"strategies", "n_test_sequences", "views", "noise_px", "seconds"}
    assert set(d["strategies"]) == {"I", "II"}
    for s, m in d["strategies"].items():
        for key in ("position_error_mm", "yaw_error_deg", "joint_angle_error_deg", "recognition_rate"):
            assert isinstance(m[key], float), (s, key)
        assert 0.0 <= m["recognition_rate"] <= 1.0
        assert m["position_error_mm"] < 5.0 and m["yaw_error_deg"] < 1.0
        conf = np.array(m["confusion"])
        assert conf.shape == (2, 2) and conf.sum() + m["n_failed"] == d["n_test_sequences"]
    # 2 motions x (4 - round(2/3 * 4) = 1) held-out patterns x 3 paper views
    assert d["n_test_sequences"] == 6 and d["views"] == "paper" and d["noise_px"] == 0.0
    assert d["symbols_source"] == "trained"


def test_simulate_random_views_one_strategy_and_figures(capsys, tmp_path):
    d = _json_out(capsys, ["simulate", "--json", "--views", "random:1", "--noise-px", "1", "--strategy", "I",
                           "--out", str(tmp_path)] + TINY)
    assert set(d["strategies"]) == {"I"} and d["views"] == "random:1" and d["noise_px"] == 1.0
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert len(pngs) >= 1 and all(p.startswith("mimesis_I_") for p in pngs)


def test_simulate_text_table(capsys):
    rc = main(["simulate", "--quiet"] + TINY)
    out = capsys.readouterr().out
    assert rc == 0
    assert "Table I" in out and "0.71" in out and "8.87" in out and "5.42" in out and "96.0" in out
    assert "confusion, strategy I" in out and "confusion, strategy II" in out


def test_train_recognize_export_roundtrip(capsys, tmp_path):
    from torchmimesis.camera import Camera
    from torchmimesis.data import synthetic_motions
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.mimesis import observe
    from torchmimesis.simulate import paper_views

    sym = tmp_path / "sym.safetensors"
    d = _json_out(capsys, ["train", "--json", "--out", str(sym), "--n-states", "4", "--n-mix", "1", "--n-iter", "3",
                           "--max-patterns", "3"])
    assert sym.is_file() and len(d["names"]) == 9 and d["n_states"] == 4
    th = synthetic_motions(seed=0, motions=["squat"])["squat"][0]  # a training pattern of the tiny model
    uv, vis = observe(Humanoid.default(), th, paper_views()[0], Camera.default())
    obs = tmp_path / "obs.npz"
    np.savez(obs, uv=uv.numpy(), visible=vis.numpy())
    out = tmp_path / "imitation.npz"
    r = _json_out(capsys, ["recognize", str(sym), str(obs), "--json", "--out", str(out)])
    assert r["label"] == "squat" and set(r["scores"]) == set(d["names"])
    z = np.load(out)
    assert z["joint_angles"].shape == (th.shape[0], 20)
    for ext in ("json", "npz"):
        e = _json_out(capsys, ["export", str(sym), str(tmp_path / f"sym.{ext}"), "--json"])
        assert e["names"] == d["names"] and e["space"] == "joint"
    doc = json.loads((tmp_path / "sym.json").read_text())
    assert np.asarray(doc["means"]).shape == (9, 4, 1, 20)
    assert np.load(tmp_path / "sym.npz")["covars"].shape == (9, 4, 1, 20, 20)


def test_bad_arguments(capsys, tmp_path):
    assert main(["simulate", "--views", "sideways"] + TINY) == 2
    assert "--views" in capsys.readouterr().err
    assert main(["simulate", "--data", str(tmp_path / "nowhere")] + TINY[2:]) == 2
    assert main(["recognize", str(tmp_path / "no.safetensors"), str(tmp_path / "no.npz")]) == 2
    sym = tmp_path / "s.safetensors"
    main(["train", "--json", "--out", str(sym), "--n-states", "3", "--n-mix", "1", "--n-iter", "1",
          "--max-patterns", "2"])
    capsys.readouterr()
    assert main(["export", str(sym), str(tmp_path / "s.txt")]) == 2
    assert "json or .npz" in capsys.readouterr().err
