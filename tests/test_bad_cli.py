"""The bad-input catalogue, part four: the command line. Every bad argument, file or option is
exit status 2 with exactly one line on stderr naming the file or option, no traceback and no
file left behind in the working folder; Ctrl-C is status 130 and leaves nothing; label-derived
file names stay inside the output folder.
"""
from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from catalogue import NAN, context, run_as, unprivileged, write_beh


@pytest.fixture(scope="module")
def c(tmp_path_factory):
    """The small good inputs of catalogue.context."""
    return context(tmp_path_factory.mktemp("good"))


# ------------------------------------------------------------------------------ the command line

def _cli(argv, capsys, cwd: Path, monkeypatch):
    """Run ``torchmimesis argv`` in-process in ``cwd``: (status, stdout, stderr)."""
    from torchmimesis.cli import main

    monkeypatch.chdir(cwd)
    argv = [str(a) for a in argv]
    if "--json" not in argv:
        argv.insert(1, "--json")  # no progress bars on stderr
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 2
    out, err = capsys.readouterr()
    return rc, out, err


def _tree(d: Path) -> set:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


def _cli_files(c, d: Path) -> dict:
    """The inputs the CLI cases refer to, written in ``d``."""
    f = {}
    f["good_syms"] = c.syms.save(d / "good.safetensors")
    (d / "folder.safetensors").mkdir()
    (d / "text.safetensors").write_text("not symbols\n")
    (d / "trunc.safetensors").write_bytes(f["good_syms"].read_bytes()[:100])
    uv, vis = c.uv.clone(), c.vis.clone()
    np.savez(d / "obs.npz", uv=uv.numpy(), visible=vis.numpy())
    np.savez(d / "nouv.npz", visible=vis.numpy())
    np.savez(d / "uvshape.npz", uv=uv[:, :5].numpy(), visible=vis[:, :5].numpy())
    np.savez(d / "uvcomplex.npz", uv=uv.numpy().astype(complex), visible=vis.numpy())
    np.save(d / "plain.npy", uv.numpy())
    os.replace(d / "plain.npy", d / "renamed.npz")
    (d / "text.pt").write_text("uv = [1, 2, 3]\n")
    torch.save({"uv": uv, "visible": vis}, d / "good.pt")
    with open(d / "pickled.pt", "wb") as fh:
        pickle.dump({"uv": uv.numpy(), "visible": vis.numpy()}, fh)
    torch.save({"visible": vis}, d / "nouv.pt")
    torch.save([uv], d / "list.pt")
    from safetensors.torch import save_file
    save_file({"uv": uv.contiguous(), "visible": vis.contiguous()}, d / "obs.safetensors")
    (d / "obstrunc.safetensors").write_bytes((d / "obs.safetensors").read_bytes()[:50])
    save_file({"visible": vis.contiguous()}, d / "nouv.safetensors")
    (d / "folder.npz").mkdir()
    (d / "cam-bad.json").write_text("{not json")
    (d / "cam-list.json").write_text("[1, 2]")
    (d / "cam-missing.json").write_text(json.dumps({"focal": 1e-3}))
    cam = dict(focal=0.9e-3, pixel_size=[5e-6, 5e-6], center=[319.5, 239.5], kappa=-1.8e5, image_size=[640, 480])
    (d / "cam-negative.json").write_text(json.dumps(dict(cam, focal=-1.0)))
    (d / "cam-unknown.json").write_text(json.dumps(dict(cam, bogus=1)))
    (d / "cam-string.json").write_text(json.dumps(dict(cam, focal="x")))
    (d / "cam-nan.json").write_text(json.dumps(dict(cam, kappa=NAN)))
    (d / "emptydir").mkdir()
    write_beh(d / "onebeh" / "squat" / "squat1.beh", c.ds["squat"][0])
    write_beh(d / "badbeh" / "squat" / "squat1.beh", c.ds["squat"][0])
    (d / "badbeh" / "squat" / "squat2.beh").write_text("#dof 20\n33,1,2\n")
    for lab in ("squat", "punch"):
        for i, th in enumerate(c.ds[lab]):
            write_beh(d / "twobeh" / lab / f"{lab}{i + 1}.beh", th)
    (d / "afile").write_text("x")
    return f


T_SMALL = ["--n-states", "2", "--n-mix", "1", "--n-iter", "1"]
CLI_CASES = [
    # (id, argv, what the one stderr line names)
    ("train-n-iter-negative", ["train", *T_SMALL[:4], "--n-iter", "-1", "--out", "o.safetensors"], "--n-iter"),
    ("train-n-states-zero", ["train", "--n-states", "0", "--n-mix", "1", "--n-iter", "1"], "--n-states"),
    ("train-n-mix-zero", ["train", "--n-states", "2", "--n-mix", "0", "--n-iter", "1"], "--n-mix"),
    ("train-fraction-negative", ["train", *T_SMALL, "--train-fraction", "-1"], "--train-fraction"),
    ("train-fraction-zero", ["train", *T_SMALL, "--train-fraction", "0"], "--train-fraction"),
    ("train-fraction-two", ["train", *T_SMALL, "--train-fraction", "2"], "--train-fraction"),
    ("train-fraction-nan", ["train", *T_SMALL, "--train-fraction", "nan"], "--train-fraction"),
    ("train-max-patterns-zero", ["train", *T_SMALL, "--max-patterns", "0"], "--max-patterns"),
    ("train-max-patterns-negative", ["train", *T_SMALL, "--max-patterns", "-2"], "--max-patterns"),
    ("train-data-missing", ["train", *T_SMALL, "--data", "nope"], "nope"),
    ("train-data-file", ["train", *T_SMALL, "--data", "afile"], "afile"),
    ("train-data-empty", ["train", *T_SMALL, "--data", "emptydir"], "emptydir"),
    ("train-data-bad-beh", ["train", *T_SMALL, "--data", "badbeh"], "squat2.beh"),
    ("train-out-folder", ["train", *T_SMALL, "--out", "emptydir"], "emptydir"),
    ("train-out-under-file", ["train", *T_SMALL, "--out", "afile/x.safetensors"], "afile"),
    ("train-device-bogus", ["train", *T_SMALL, "--device", "bogus"], "--device"),
    ("train-bundled-with-data", ["train", "--bundled", "--data", "onebeh"], "--bundled"),
    ("recognize-symbols-missing", ["recognize", "nope.safetensors", "obs.npz"], "nope.safetensors"),
    ("recognize-symbols-folder", ["recognize", "folder.safetensors", "obs.npz"], "folder.safetensors"),
    ("recognize-symbols-text", ["recognize", "text.safetensors", "obs.npz"], "text.safetensors"),
    ("recognize-symbols-truncated", ["recognize", "trunc.safetensors", "obs.npz"], "trunc.safetensors"),
    ("recognize-obs-missing", ["recognize", "good.safetensors", "nope.npz"], "nope.npz"),
    ("recognize-obs-folder", ["recognize", "good.safetensors", "folder.npz"], "folder.npz"),
    ("recognize-obs-no-uv-npz", ["recognize", "good.safetensors", "nouv.npz"], "nouv.npz"),
    ("recognize-obs-no-uv-pt", ["recognize", "good.safetensors", "nouv.pt"], "nouv.pt"),
    ("recognize-obs-no-uv-safetensors", ["recognize", "good.safetensors", "nouv.safetensors"], "nouv.safetensors"),
    ("recognize-obs-text-pt", ["recognize", "good.safetensors", "text.pt"], "text.pt"),
    ("recognize-obs-pickled-pt", ["recognize", "good.safetensors", "pickled.pt"], "pickled.pt"),
    ("recognize-obs-list-pt", ["recognize", "good.safetensors", "list.pt"], "list.pt"),
    ("recognize-obs-truncated-safetensors", ["recognize", "good.safetensors", "obstrunc.safetensors"],
     "obstrunc.safetensors"),
    ("recognize-obs-npy-renamed-npz", ["recognize", "good.safetensors", "renamed.npz"], "renamed.npz"),
    ("recognize-obs-uv-shape", ["recognize", "good.safetensors", "uvshape.npz"], r"uvshape.npz|uv"),
    ("recognize-obs-uv-complex", ["recognize", "good.safetensors", "uvcomplex.npz"], r"uvcomplex.npz|uv"),
    ("recognize-obs-unknown-suffix", ["recognize", "good.safetensors", "afile"], "afile"),
    ("recognize-camera-missing", ["recognize", "good.safetensors", "obs.npz", "--camera", "nope.json"], "nope.json"),
    ("recognize-camera-bad-json", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-bad.json"],
     "cam-bad.json"),
    ("recognize-camera-list", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-list.json"],
     "cam-list.json"),
    ("recognize-camera-missing-field", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-missing.json"],
     "cam-missing.json"),
    ("recognize-camera-negative-focal", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-negative.json"],
     "cam-negative.json"),
    ("recognize-camera-unknown-field", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-unknown.json"],
     "cam-unknown.json"),
    ("recognize-camera-string", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-string.json"],
     "cam-string.json"),
    ("recognize-camera-nan", ["recognize", "good.safetensors", "obs.npz", "--camera", "cam-nan.json"], "cam-nan.json"),
    ("recognize-camera-folder", ["recognize", "good.safetensors", "obs.npz", "--camera", "emptydir"], "emptydir"),
    ("recognize-noise-negative", ["recognize", "good.safetensors", "obs.npz", "--noise-px", "-1"], "noise"),
    ("recognize-noise-nan", ["recognize", "good.safetensors", "obs.npz", "--noise-px", "nan"], "noise"),
    ("recognize-noise-inf", ["recognize", "good.safetensors", "obs.npz", "--noise-px", "inf"], "noise"),
    ("recognize-device-bogus", ["recognize", "good.safetensors", "obs.npz", "--device", "bogus"], "--device"),
    ("recognize-out-folder", ["recognize", "good.safetensors", "obs.npz", "--out", "emptydir"], "emptydir"),
    ("recognize-out-under-file", ["recognize", "good.safetensors", "obs.npz", "--out", "afile/r.npz"], "afile"),
    ("export-symbols-missing", ["export", "nope.safetensors", "x.json"], "nope.safetensors"),
    ("export-symbols-text", ["export", "text.safetensors", "x.json"], "text.safetensors"),
    ("export-symbols-folder", ["export", "folder.safetensors", "x.npz"], "folder.safetensors"),
    ("export-out-suffix", ["export", "good.safetensors", "x.txt"], "x.txt"),
    ("export-out-folder-json", ["export", "good.safetensors", "emptydir"], "emptydir"),
    ("export-out-under-file", ["export", "good.safetensors", "afile/x.json"], "afile"),
    ("export-out-under-file-npz", ["export", "good.safetensors", "afile/x.npz"], "afile"),
    ("simulate-views-bogus", ["simulate", "--views", "bogus"], "--views"),
    ("simulate-views-random-zero", ["simulate", "--views", "random:0"], "--views"),
    ("simulate-views-random-negative", ["simulate", "--views", "random:-3"], "--views"),
    ("simulate-views-random-text", ["simulate", "--views", "random:x"], "--views"),
    ("simulate-noise-negative", ["simulate", "--noise-px", "-1"], "--noise-px"),
    ("simulate-noise-nan", ["simulate", "--noise-px", "nan"], "--noise-px"),
    ("simulate-smoothing-negative", ["simulate", "--smoothing", "-1"], "--smoothing"),
    ("simulate-smoothing-nan", ["simulate", "--smoothing", "nan"], "--smoothing"),
    ("simulate-symbols-missing", ["simulate", "--symbols", "nope.safetensors"], "nope.safetensors"),
    ("simulate-symbols-text", ["simulate", "--symbols", "text.safetensors"], "text.safetensors"),
    ("simulate-data-missing", ["simulate", "--data", "nope"], "nope"),
    ("simulate-data-empty", ["simulate", "--data", "emptydir"], "emptydir"),
    ("simulate-data-one-pattern", ["simulate", "--data", "onebeh"], r"onebeh|test|split|pattern"),
    ("simulate-device-bogus", ["simulate", "--device", "bogus"], "--device"),
    ("simulate-out-file", ["simulate", "--out", "afile"], "afile"),
    ("space-symbols-missing", ["space", "nope.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5"], "nope.safetensors"),
    ("space-symbols-text", ["space", "text.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5"], "text.safetensors"),
    ("space-symbols-folder", ["space", "folder.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5"], "folder.safetensors"),
    ("space-dim-zero", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--dim", "0"], "--dim"),
    ("space-dim-too-big", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--dim", "5"], "dim"),
    ("space-samples-one", ["space", "good.safetensors", "--data", "twobeh", "--samples", "1"], "--samples"),
    ("space-frames-zero", ["space", "good.safetensors", "--data", "twobeh", "--frames", "0"], "--frames"),
    ("space-blend-syntax", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--blend", "xyz"], "--blend"),
    ("space-blend-nan", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--blend", "squat:nan,punch:1"], "blend"),
    ("space-blend-unknown", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--blend", "bogus:1"], r"blend|bogus"),
    ("space-blend-not-summing", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--blend", "squat:0.3"], r"blend|sum"),
    ("space-data-missing", ["space", "good.safetensors", "--data", "nope"], "nope"),
    ("space-data-other-labels", ["space", "good.safetensors", "--data", "onebeh", "--samples", "4", "--frames", "5"],
     r"onebeh|squat|punch|label|test|split"),
    ("space-out-folder", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--out", "emptydir"], "emptydir"),
    ("space-out-under-file", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--out", "afile/m.png"], "afile"),
    ("space-device-bogus", ["space", "good.safetensors", "--data", "twobeh", "--samples", "4", "--frames", "5", "--device", "bogus"], "--device"),
    ("render-frames-zero", ["render", "--frames", "0", "--data", "onebeh"], "--frames"),
    ("render-frames-negative", ["render", "--frames", "-1", "--data", "onebeh"], "--frames"),
    ("render-pattern-negative", ["render", "--pattern", "-1", "--data", "onebeh"], "--pattern"),
    ("render-data-missing", ["render", "--data", "nope"], "nope"),
    ("render-data-empty", ["render", "--data", "emptydir"], "emptydir"),
    ("render-out-file", ["render", "--data", "onebeh", "--out", "afile"], "afile"),
    ("render-device-bogus", ["render", "--data", "onebeh", "--device", "bogus"], "--device"),
]


@pytest.mark.parametrize("argv, names", [pytest.param(a, n, id=i) for i, a, n in CLI_CASES])
def test_cli_rejects(c, tmp_path, capsys, monkeypatch, argv, names):
    """Exit status 2, exactly one line on stderr naming the file or option, no traceback, and no
    file left behind in the working folder."""
    _cli_files(c, tmp_path)
    before = _tree(tmp_path)
    rc, out, err = _cli(argv, capsys, tmp_path, monkeypatch)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert rc == 2, (rc, err)
    assert len(lines) == 1, err
    assert lines[0].startswith("torchmimesis "), lines
    import re
    assert re.search(names, lines[0]), lines[0]
    assert _tree(tmp_path) == before, _tree(tmp_path) ^ before


def test_cli_debug_shows_traceback(c, tmp_path, capsys, monkeypatch):
    """--debug prints the traceback of a failure (for a bug report)."""
    _cli_files(c, tmp_path)
    rc, out, err = _cli(["recognize", "good.safetensors", "text.pt", "--debug"], capsys, tmp_path, monkeypatch)
    assert rc != 0 and "Traceback" in err


@pytest.mark.parametrize("what", ["out-read-only", "beh-unreadable"])
def test_cli_permission_errors(c, tmp_path, what):
    """PermissionError (a read-only --out folder, an unreadable .beh) is one line, status 2."""
    uid = unprivileged()
    if uid is None:
        pytest.skip("no unprivileged process to run with")
    _cli_files(c, tmp_path)
    (tmp_path / "ro").mkdir()
    if what == "out-read-only":
        os.chmod(tmp_path / "ro", 0o555)
        argv, names = ["recognize", "--json", "good.safetensors", "obs.npz", "--out", "ro/r.npz"], "ro"
    else:
        os.chmod(tmp_path / "onebeh" / "squat" / "squat1.beh", 0)
        argv, names = ["train", "--json", *T_SMALL, "--data", "onebeh"], "squat1.beh"
    before = _tree(tmp_path)
    prog = f"import sys\nfrom torchmimesis.cli import main\nsys.exit(main({argv!r}))\n"
    r = run_as(uid, prog, tmp_path)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and names in lines[0], r.stderr
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("label", ["kick/../../x", "../x", "a\\b", "", ".", "..", "con", "a" * 300, "k\x00ick",
                                   "\u00e9t\u00e9", "a b"])
def test_label_file_names_are_sanitised(tmp_path, label):
    """A label becomes a file name inside the folder, whatever it holds."""
    from torchmimesis.files import safe_file_name
    name = safe_file_name(label)
    assert name and "/" not in name and "\\" not in name and "\x00" not in name and not name.startswith(".")
    assert (tmp_path / (name + ".png")).resolve().parent == tmp_path.resolve()


def test_cli_render_labels_stay_inside_out(c, tmp_path, capsys, monkeypatch):
    """Labels such as 'kick/../../x' become file names inside --out: nothing is written elsewhere."""
    for i, lab in enumerate(["kick/../../x", "../up", "a b"]):
        write_beh(tmp_path / "data" / f"m{i}" / f"m{i}.beh", c.ds["squat"][0][:6], label=lab)
    before = _tree(tmp_path)
    rc, out, err = _cli(["render", "--data", "data", "--out", "out", "--frames", "2"], capsys, tmp_path, monkeypatch)
    assert rc == 0, err
    new = _tree(tmp_path) - before
    assert new and all(p == "out" or p.startswith("out/") for p in new), new
    assert len([p for p in new if p.endswith(".png")]) == 3


@pytest.mark.parametrize("command", ["export-json", "export-npz", "recognize-out", "train"])
def test_cli_interrupt_leaves_nothing(c, tmp_path, capsys, monkeypatch, command):
    """Ctrl-C while a file is being written: exit status 130, one line, no file left behind."""
    import torchmimesis.files as files

    _cli_files(c, tmp_path)
    before = _tree(tmp_path)

    def interrupted(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(files.os, "fsync", interrupted)
    argv = {"export-json": ["export", "good.safetensors", "x.json"],
            "export-npz": ["export", "good.safetensors", "x.npz"],
            "recognize-out": ["recognize", "good.safetensors", "obs.npz", "--out", "r.npz"],
            "train": ["train", *T_SMALL, "--data", "twobeh", "--out", "t.safetensors"]}[command]
    rc, out, err = _cli(argv, capsys, tmp_path, monkeypatch)
    assert rc == 130, err
    assert "Traceback" not in err and len([ln for ln in err.splitlines() if ln.strip()]) == 1, err
    assert _tree(tmp_path) == before, _tree(tmp_path) ^ before


@pytest.mark.parametrize("exc", [RuntimeError("boom"), AssertionError("boom"), MemoryError()])
def test_cli_internal_error_is_one_line(c, tmp_path, capsys, monkeypatch, exc):
    """An internal error (a bug) is still one line, exit 3 (2 for memory), pointing at --debug;
    nothing is left behind."""
    from torchmimesis.symbols import ProtoSymbols

    _cli_files(c, tmp_path)
    before = _tree(tmp_path)

    def broken(*args, **kwargs):
        raise exc

    monkeypatch.setattr(ProtoSymbols, "load", classmethod(lambda cls, *a, **k: broken()))
    rc, out, err = _cli(["export", "good.safetensors", "x.json"], capsys, tmp_path, monkeypatch)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err and len(lines) == 1, err
    assert rc == (2 if isinstance(exc, MemoryError) else 3), (rc, err)
    assert isinstance(exc, MemoryError) or "--debug" in lines[0]
    assert _tree(tmp_path) == before
