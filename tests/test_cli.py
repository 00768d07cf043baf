"""The torchmimesis command line: every subcommand's help, simulate / train / recognize / export on
tiny motion folders (seconds each), the camera file of recognize, the files the commands write
(readable by others, nothing left behind by a failed write). The error contract (one line per
error, exit statuses, --debug, strict JSON) is tested in test_cli_errors.py."""
import argparse
import json
import os
import stat
import subprocess
import sys

import numpy as np
import pytest

from torchmimesis.cli import build_parser, main

COMMANDS = ("simulate", "train", "recognize", "render", "export", "space")
MOTIONS = ("raise_arms", "squat")


def _write_beh_folder(root, n_patterns=4, labels=None):
    """A .beh motion folder of the synthetic raise_arms and squat (``labels`` renames them)."""
    from torchmimesis.synthetic import synthetic_motions

    ds = synthetic_motions(seed=0, n_patterns=n_patterns, motions=list(MOTIONS))
    for motion, pats in ds.items():
        label = (labels or {}).get(motion, motion)
        folder = root / motion
        folder.mkdir(parents=True, exist_ok=True)
        for i, th in enumerate(pats):
            rows = "".join("33," + ",".join(f"{v:.12f}" for v in r.tolist()) + "\n" for r in th)
            (folder / f"{motion}{i}.beh").write_text(
                f"#dof\t20\n#num_of_poses\t{th.shape[0]}\n#angle_type\t1\n#label\t{label}\n" + rows)
    return root


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """``(folder, symbols)``: two motions of four patterns, and 4-state symbols trained on them."""
    old = os.umask(0o022)
    root = tmp_path_factory.mktemp("tiny")
    data = _write_beh_folder(root / "mdb")
    sym = root / "sym.safetensors"
    assert main(["train", "--json", "--data", str(data), "--out", str(sym), "--n-states", "4", "--n-mix", "1",
                 "--n-iter", "3"]) == 0
    os.umask(old)
    return data, sym


def _json_out(capsys, argv):
    capsys.readouterr()
    rc = main(argv)
    out = capsys.readouterr().out
    assert rc == 0, out
    return json.loads(out)


def _readable_by_others(path):
    mode = stat.S_IMODE(os.stat(path).st_mode)
    return mode & stat.S_IROTH and mode & stat.S_IRGRP


@pytest.fixture
def umask022():
    old = os.umask(0o022)
    yield
    os.umask(old)


# ------------------------------------------------------------------------------------ help

def _subparsers():
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return parser, action.choices


@pytest.mark.parametrize("command", COMMANDS)
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--seed", "--device", "--json"):
        assert opt in text


def test_every_subcommand_has_a_description_and_every_option_a_help():
    parser, subs = _subparsers()
    assert set(subs) == set(COMMANDS)
    for name, p in subs.items():
        assert p.description and len(p.description) > 80, name
        for a in p._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            assert a.help and a.help != argparse.SUPPRESS, (name, a.dest)


def test_top_level_help_is_plain_text(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "``" not in text and ":func:" not in text
    for command in COMMANDS:
        assert command in text


def test_help_imports_neither_torch_nor_matplotlib():
    code = ("import sys; from torchmimesis.cli import build_parser; p = build_parser()\n"
            "for c in ('simulate', 'train', 'recognize', 'render', 'export'):\n"
            "    try: p.parse_args([c, '--help'])\n"
            "    except SystemExit: pass\n"
            "print(sorted(m for m in ('torch', 'matplotlib', 'numpy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.parametrize("option", ["--recognition-noise-px", "--train-fraction", "--n-states", "--n-mix",
                                    "--n-iter", "--max-patterns", "--motions", "--quiet"])
def test_simulate_has_no_study_options(option, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", option, "1"])
    assert exc.value.code == 2


# ------------------------------------------------------------------------------- simulate

def test_simulate_trains_on_a_folder_json_schema(tiny, capsys):
    data, _ = tiny
    d = _json_out(capsys, ["simulate", "--json", "--data", str(data)])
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
    assert d["symbols_source"] == "trained" and d["n_states"] == 20 and d["n_mix"] == 3
    assert d["data"] == str(data.resolve())


def test_simulate_random_views_one_strategy_and_figures(tiny, capsys, tmp_path, umask022):
    data, sym = tiny
    d = _json_out(capsys, ["simulate", "--json", "--data", str(data), "--symbols", str(sym), "--views", "random:1",
                           "--noise-px", "1", "--strategy", "I", "--out", str(tmp_path)])
    assert set(d["strategies"]) == {"I"} and d["views"] == "random:1" and d["noise_px"] == 1.0
    assert d["symbols_source"] == "file" and d["n_states"] == 4
    pngs = sorted(p.name for p in tmp_path.iterdir())
    assert pngs == ["mimesis_I_raise_arms.png", "mimesis_I_squat.png"]  # nothing else (no temporary file)
    assert sorted(d["figures"]) == sorted(str(tmp_path / p) for p in pngs)
    for p in pngs:
        assert (tmp_path / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert _readable_by_others(tmp_path / p)


def test_simulate_and_render_name_files_alike(tmp_path, capsys):
    """A label that is not a file name is sanitised the same way by simulate --out and render."""
    from torchmimesis.plots import safe_file_name

    data = _write_beh_folder(tmp_path / "odd", n_patterns=3, labels={"squat": "deep.squat/2"})
    sym = tmp_path / "sym.safetensors"
    assert main(["train", "--json", "--data", str(data), "--out", str(sym), "--n-states", "3", "--n-mix", "1",
                 "--n-iter", "1"]) == 0
    d = _json_out(capsys, ["simulate", "--json", "--data", str(data), "--symbols", str(sym), "--strategy", "I",
                           "--out", str(tmp_path / "sim")])
    files = _json_out(capsys, ["render", "--json", "--data", str(data), "--out", str(tmp_path / "render"),
                               "--frames", "2"])
    assert safe_file_name("deep.squat/2") == "deep_squat_2"
    assert sorted(os.path.basename(f) for f in files) == ["deep_squat_2.png", "raise_arms.png"]
    assert sorted(os.path.basename(f) for f in d["figures"]) == ["mimesis_I_deep_squat_2.png",
                                                                 "mimesis_I_raise_arms.png"]


def test_simulate_text_table(tiny, capsys):
    data, sym = tiny
    capsys.readouterr()
    rc = main(["simulate", "--data", str(data), "--symbols", str(sym)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "Table I" in out and "0.71" in out and "8.87" in out and "5.42" in out and "96.0" in out
    assert "confusion, strategy I" in out and "confusion, strategy II" in out
    header = out.split("confusion, strategy I ")[1].splitlines()[1].split()
    assert header == list(MOTIONS)  # full motion names, not cut
    last = out.strip().splitlines()[-1]
    assert last.startswith("total time ") and " s " in last


def test_bundled_symbols_match_simulate():
    """simulate's default run loads the bundled file from models/ (it matches the split it draws)."""
    from torchmimesis.training import (BUNDLED_CONFIG, _config_matches, bundled_config, bundled_symbols_path,
                                       load_dataset, split_dataset, train_config)
    from torchmimesis.symbols import ProtoSymbols

    path = bundled_symbols_path()
    assert path.is_file() and path.parent.name == "models"
    train, _ = split_dataset(load_dataset(None), BUNDLED_CONFIG["train_fraction"], seed=0)
    meta = ProtoSymbols.load(path).meta
    assert _config_matches(meta, bundled_config(train))
    assert _config_matches(meta, train_config(None, train))
    assert not _config_matches(meta, train_config(None, train, split_seed=1))


def test_load_dataset_bad_input(tmp_path):
    from torchmimesis.training import load_dataset
    from torchmimesis.viewpoints import parse_views

    with pytest.raises(FileNotFoundError, match="data"):
        load_dataset(str(tmp_path / "nowhere"))
    (tmp_path / "afile").write_text("x")
    with pytest.raises(NotADirectoryError, match="data: .* is a file, expected a motion folder"):
        load_dataset(str(tmp_path / "afile"))
    for bad, exc in (("", ValueError), (3, ValueError)):
        with pytest.raises(exc, match="data"):
            load_dataset(bad)
    with pytest.raises(ValueError, match="max_patterns"):
        load_dataset(None, max_patterns=0)
    with pytest.raises(ValueError, match="motions"):
        load_dataset(None, motions=["fly"])
    with pytest.raises(ValueError, match="views"):
        parse_views("random:0", None, None, seed=0)
    with pytest.raises(ValueError, match="views"):
        parse_views("sideways", None, None, seed=0)


def test_random_views_bad_input():
    from torchmimesis.camera import Camera
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.viewpoints import random_views

    h, cam = Humanoid.default(), Camera.default()
    assert random_views(2, h, cam, seed=1).shape == (2, 4, 4)
    for kwargs, match in (({"n": 0}, "n"), ({"distance": (3.0, 2.0)}, "distance"), ({"distance": (0.0, 2.0)}, "distance"),
                          ({"distance": (1.0, float("inf"))}, "distance"), ({"min_visible": 17}, "min_visible")):
        kwargs = dict({"n": 1}, **kwargs)
        with pytest.raises(ValueError, match=match):
            random_views(kwargs.pop("n"), h, cam, **kwargs)


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"train_fraction": 0.0}, ValueError, "train_fraction"), ({"train_fraction": 1.5}, ValueError, "train_fraction"),
    ({"train_fraction": float("nan")}, ValueError, "train_fraction"), ({"seed": -1}, ValueError, "seed"),
    ({"seed": 1.5}, TypeError, "seed"),
])
def test_split_dataset_bad_input(kwargs, exc, match):
    import torch

    from torchmimesis.training import split_dataset

    with pytest.raises(exc, match=match):
        split_dataset({"a": [torch.zeros(3, 20)] * 3}, **kwargs)


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"n_states": 0}, ValueError, "n_states"), ({"n_mix": 1.5}, TypeError, "n_mix"), ({"n_iter": -1}, ValueError, "n_iter"),
    ({"train": {"a": []}}, ValueError, "train"), ({"train": {}}, ValueError, "train"),
])
def test_train_symbols_bad_input(kwargs, exc, match):
    import torch

    from torchmimesis.training import train_symbols

    train = kwargs.pop("train", {"a": [torch.zeros(5, 20)]})
    with pytest.raises(exc, match=match):
        train_symbols(train, progress=False, **kwargs)


@pytest.mark.parametrize("kwargs, match", [({"strategies": ("I", "IV")}, "strategies"), ({"strategies": ()}, "strategies"),
                                           ({"noise_px": -1.0}, "noise_px"), ({"smoothing": float("nan")}, "smoothing"),
                                           ({"seed": -3}, "seed")])
def test_run_simulation_bad_input_before_any_work(kwargs, match):
    from torchmimesis.simulate import run_simulation

    with pytest.raises(ValueError, match=match):
        run_simulation(data="/nonexistent/folder", progress=False, **kwargs)


# ---------------------------------------------------------------- train / recognize / export

def _observation(tmp_path):
    from torchmimesis.camera import Camera
    from torchmimesis.synthetic import synthetic_motions
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.occlusion import observe
    from torchmimesis.viewpoints import paper_views

    th = synthetic_motions(seed=0, n_patterns=4, motions=["squat"])["squat"][0]  # a training pattern
    uv, vis = observe(Humanoid.default(), th, paper_views()[0], Camera.default())
    obs = tmp_path / "obs.npz"
    np.savez(obs, uv=uv.numpy(), visible=vis.numpy())
    return th, obs


def test_train_recognize_export_roundtrip(tiny, capsys, tmp_path, umask022):
    data, _ = tiny
    sym = tmp_path / "sym.safetensors"
    d = _json_out(capsys, ["train", "--json", "--out", str(sym), "--n-states", "4", "--n-mix", "1", "--n-iter", "3",
                           "--max-patterns", "3"])
    assert sym.is_file() and len(d["names"]) == 9 and d["n_states"] == 4
    assert d["train_config"]["max_patterns"] == 3 and d["path"] == str(sym)
    th, obs = _observation(tmp_path)
    out = tmp_path / "imitation.npz"
    r = _json_out(capsys, ["recognize", str(sym), str(obs), "--json", "--out", str(out)])
    assert r["label"] == "squat" and set(r["scores"]) == set(d["names"]) and r["out"] == str(out)
    z = np.load(out)
    assert z["joint_angles"].shape == (th.shape[0], 20) and z["T_CD"].shape == (4, 4)
    for ext in ("json", "npz"):
        e = _json_out(capsys, ["export", str(sym), str(tmp_path / f"sym.{ext}"), "--json"])
        assert e["names"] == d["names"] and e["space"] == "joint"
    doc = json.loads((tmp_path / "sym.json").read_text())
    assert np.asarray(doc["means"]).shape == (9, 4, 1, 20)
    assert np.load(tmp_path / "sym.npz")["covars"].shape == (9, 4, 1, 20, 20)
    for f in (out, tmp_path / "sym.json", tmp_path / "sym.npz"):
        assert _readable_by_others(f), f
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_trained_symbols_are_readable_by_others(tiny, umask022):
    """The symbol file that train writes (the bundled one included) is readable by every user."""
    _, sym = tiny
    assert _readable_by_others(sym)


def test_recognize_text_says_where_it_wrote(tiny, capsys, tmp_path):
    _, sym = tiny
    _, obs = _observation(tmp_path)
    out = tmp_path / "sub" / "imitation.npz"
    capsys.readouterr()
    assert main(["recognize", str(sym), str(obs), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith("recognized: squat") and f"imitation written to {out}" in text
    assert out.is_file()


def _camera_doc(**change):
    doc = {"focal": 0.9e-3, "pixel_size": [5e-6, 5e-6], "center": [319.5, 239.5], "kappa": -1.8e5,
           "image_size": [640, 480]}
    doc.update(change)
    return doc


def test_recognize_camera_file(tiny, capsys, tmp_path):
    """The default camera written as a file gives the result of no --camera; another camera another."""
    _, sym = tiny
    _, obs = _observation(tmp_path)
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps(_camera_doc()))
    a = _json_out(capsys, ["recognize", str(sym), str(obs), "--json"])
    b = _json_out(capsys, ["recognize", str(sym), str(obs), "--json", "--camera", str(cam)])
    assert a == b
    cam.write_text(json.dumps(_camera_doc(focal=1.2e-3)))
    c = _json_out(capsys, ["recognize", str(sym), str(obs), "--json", "--camera", str(cam)])
    assert not np.allclose(c["pose"], a["pose"])


@pytest.mark.parametrize("doc, words", [
    ("{not json", ["not a JSON file"]),
    ("[1, 2]", ["JSON object", "list"]),
    (json.dumps({k: v for k, v in _camera_doc().items() if k != "kappa"}), ["missing ['kappa']"]),
    (json.dumps(_camera_doc(skew=0.0)), ["unknown ['skew']"]),
    (json.dumps(_camera_doc(focal=-1.0)), ["focal", "positive"]),
    (json.dumps(_camera_doc(focal="wide")), ["focal", "number"]),
    (json.dumps(_camera_doc(center=[1.0, 2.0, 3.0])), ["center", "2 values"]),
    (json.dumps(_camera_doc(image_size=[640.5, 480])), ["image_size"]),
])
def test_recognize_bad_camera_file(tiny, capsys, tmp_path, doc, words):
    _, sym = tiny
    _, obs = _observation(tmp_path)
    cam = tmp_path / "camera.json"
    cam.write_text(doc)
    capsys.readouterr()
    assert main(["recognize", str(sym), str(obs), "--camera", str(cam)]) == 2
    err = capsys.readouterr().err
    assert "--camera" in err and str(cam) in err
    for w in words:
        assert w in err, (w, err)


def test_recognize_missing_camera_file(tiny, capsys, tmp_path):
    _, sym = tiny
    _, obs = _observation(tmp_path)
    capsys.readouterr()
    assert main(["recognize", str(sym), str(obs), "--camera", str(tmp_path / "none.json")]) == 2
    assert "--camera" in capsys.readouterr().err


def test_failed_writes_leave_nothing_behind(tiny, capsys, tmp_path, monkeypatch):
    """A write that fails at the last step (the rename) leaves neither the file nor a temporary one."""
    import torchmimesis.files as files

    _, sym = tiny
    _, obs = _observation(tmp_path)
    out = tmp_path / "out"
    out.mkdir()

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(files.os, "replace", fail)
    for argv in (["export", str(sym), str(out / "s.json")], ["export", str(sym), str(out / "s.npz")],
                 ["recognize", str(sym), str(obs), "--out", str(out / "imitation.npz")],
                 ["render", "--out", str(out), "--frames", "1"]):
        capsys.readouterr()
        assert main(argv) == 2, argv
        assert "disk full" in capsys.readouterr().err
        assert list(out.iterdir()) == [], argv


def _status(argv):
    """The exit status of ``torchmimesis argv``: returned by main, or argparse's SystemExit."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def test_bad_arguments(tiny, capsys, tmp_path):
    data, sym = tiny
    assert _status(["simulate", "--views", "sideways", "--data", str(data), "--symbols", str(sym)]) == 2
    assert "views" in capsys.readouterr().err
    assert main(["simulate", "--data", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert main(["recognize", str(tmp_path / "no.safetensors"), str(tmp_path / "no.npz")]) == 2
    assert main(["export", str(sym), str(tmp_path / "s.txt")]) == 2
    assert ".json, .npz, .pt2 or .pt" in capsys.readouterr().err
    assert not (tmp_path / "s.txt").exists()
    assert main(["train", "--data", str(data), "--bundled"]) == 2
    assert "--bundled" in capsys.readouterr().err
    assert _status(["train", "--data", str(data), "--train-fraction", "0"]) == 2
    assert "--train-fraction" in capsys.readouterr().err
