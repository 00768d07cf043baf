"""The command line's error contract: every error is one line on stderr naming the file or option
and what was expected, exit status 2 (3 for an internal error, 130 when interrupted, 141 when
stdout closes early, 1 for a failed target); --debug adds the traceback; options, the device and
the output folder are checked before any work; nothing is left behind by a failed or interrupted
write; label-derived file names stay inside --out; --json is strict JSON."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from test_cli import _json_out, _observation, _status, _write_beh_folder
from torchmimesis.cli import main


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """``(folder, symbols)``: two motions of four patterns, and 4-state symbols trained on them."""
    root = tmp_path_factory.mktemp("tiny")
    data = _write_beh_folder(root / "mdb")
    sym = root / "sym.safetensors"
    assert main(["train", "--json", "--data", str(data), "--out", str(sym), "--n-states", "4", "--n-mix", "1",
                 "--n-iter", "3"]) == 0
    return data, sym


def _run(argv, capsys):
    """``(status, stdout, stderr lines)`` of ``torchmimesis argv`` run in this process."""
    capsys.readouterr()
    status = _status(argv)
    out, err = capsys.readouterr()
    return status, out, [ln for ln in err.splitlines() if ln.strip()]


def _raiser(exc):
    def run(args):
        raise exc
    return run


ERRORS = [
    # (exception raised by a command, exit status, words of the one-line message)
    (PermissionError(13, "Permission denied", "/data/ro/s.safetensors"), 2,
     ["/data/ro/s.safetensors", "permission denied"]),
    (IsADirectoryError(21, "Is a directory", "models/sym"), 2, ["models/sym", "is a directory"]),
    (FileExistsError(17, "File exists", "out/x"), 2, ["out/x", "file exists"]),
    (NotADirectoryError(20, "Not a directory", "afile/x.npz"), 2, ["afile/x.npz", "not a directory"]),
    (OSError(28, "No space left on device", "out/x.npz"), 2, ["out/x.npz", "no space left"]),
    (OSError(5, "Input/output error"), 2, ["error: input/output error"]),
    (OSError(18, "Invalid cross-device link", "a.tmp", None, "b"), 2, ["a.tmp -> b", "cross-device"]),
    (FileNotFoundError("data: motion folder 'mdb' not found"), 2, ["data: motion folder 'mdb' not found"]),
    (ValueError("obs.npz: 'uv' must have shape [T, K, 2],\n  got [3]"), 2, ["obs.npz", "got [3]"]),
    (TypeError("dtype must be torch.float32 or torch.float64"), 2, ["dtype must be"]),
    (MemoryError(), 2, ["out of memory"]),
    (KeyboardInterrupt(), 130, ["interrupted"]),
    (RuntimeError("shape mismatch in bmm"), 3, ["internal error", "RuntimeError", "shape mismatch", "--debug"]),
    (KeyError("uv"), 3, ["internal error", "KeyError", "--debug"]),
    (ZeroDivisionError("division by zero"), 3, ["internal error", "ZeroDivisionError"]),
]


@pytest.mark.parametrize("exc, status, words", ERRORS, ids=[type(e[0]).__name__ for e in ERRORS])
@pytest.mark.parametrize("command", ["train", "render"])
def test_every_error_is_one_line_with_its_status(command, exc, status, words, capsys, monkeypatch):
    import importlib

    monkeypatch.setattr(importlib.import_module(f"torchmimesis.cli.{command}"), "run", _raiser(exc))
    rc, out, err = _run([command], capsys)
    assert rc == status
    assert len(err) == 1, err
    assert err[0].startswith(f"torchmimesis {command}: error: ")
    for w in words:
        assert w in err[0], (w, err[0])
    assert out == ""


@pytest.mark.parametrize("where", ["global", "subcommand"])
@pytest.mark.parametrize("exc, status", [(ValueError("bad --n-iter"), 2), (RuntimeError("a bug"), 3),
                                         (KeyboardInterrupt(), 130)])
def test_debug_shows_the_traceback_then_the_line(where, exc, status, capsys, monkeypatch):
    import torchmimesis.cli.train as train

    monkeypatch.setattr(train, "run", _raiser(exc))
    argv = ["--debug", "train"] if where == "global" else ["train", "--debug"]
    rc, _, err = _run(argv, capsys)
    assert rc == status
    assert err[0].startswith("Traceback (most recent call last)")
    assert err[-1].startswith("torchmimesis train: error: ")
    rc, _, err = _run(["train"], capsys)
    assert rc == status and len(err) == 1 and "Traceback" not in err[0]


def test_an_error_closes_open_progress_bars(capsys, monkeypatch):
    import torchmimesis.cli.train as train
    from tqdm.auto import tqdm

    bars = []

    def run(args):
        bars.append(tqdm(total=10, desc="EM", leave=True))
        bars[-1].update(3)
        raise ValueError("data: a bad pattern")

    monkeypatch.setattr(train, "run", run)
    rc, _, err = _run(["train"], capsys)
    assert rc == 2 and err[-1] == "torchmimesis train: error: data: a bad pattern"
    assert bars[0] not in list(type(bars[0])._instances)


def test_a_closed_stdout_ends_quietly(capsys, monkeypatch):
    import torchmimesis.cli.train as train

    monkeypatch.setattr(train, "run", _raiser(BrokenPipeError(32, "Broken pipe")))
    rc, out, err = _run(["train"], capsys)
    assert rc == 141 and err == []


def test_a_failed_target_is_status_1(capsys, monkeypatch):
    import torchmimesis.cli.train as train
    from torchmimesis.cli.common import EXIT_TARGET_FAILED

    monkeypatch.setattr(train, "run", lambda args: EXIT_TARGET_FAILED)
    assert _run(["train"], capsys)[0] == 1


OPTIONS = [
    # (argv, the option named, what the message says is expected)
    (["train", "--n-iter", "-1"], "--n-iter", "integer >= 1"),
    (["train", "--n-iter", "0"], "--n-iter", "integer >= 1"),
    (["train", "--n-iter", "2.5"], "--n-iter", "integer >= 1"),
    (["train", "--n-states", "0"], "--n-states", "integer >= 1"),
    (["train", "--n-mix", "-3"], "--n-mix", "integer >= 1"),
    (["train", "--max-patterns", "0"], "--max-patterns", "integer >= 1"),
    (["train", "--train-fraction", "-1"], "--train-fraction", "(0, 1]"),
    (["train", "--train-fraction", "0"], "--train-fraction", "(0, 1]"),
    (["train", "--train-fraction", "1.5"], "--train-fraction", "(0, 1]"),
    (["train", "--train-fraction", "nan"], "--train-fraction", "(0, 1]"),
    (["train", "--train-fraction", "half"], "--train-fraction", "(0, 1]"),
    (["train", "--seed", "-1"], "--seed", "integer in [0,"),
    (["train", "--seed", str(2 ** 64)], "--seed", "integer in [0,"),
    (["simulate", "--noise-px", "-0.5"], "--noise-px", ">= 0"),
    (["simulate", "--noise-px", "inf"], "--noise-px", ">= 0"),
    (["simulate", "--smoothing", "nan"], "--smoothing", ">= 0"),
    (["simulate", "--views", "random:0"], "--views", "random:N"),
    (["simulate", "--views", "random:x"], "--views", "random:N"),
    (["simulate", "--views", "sideways"], "--views", "random:N"),
    (["recognize", "s.safetensors", "o.npz", "--noise-px", "-1"], "--noise-px", ">= 0"),
    (["recognize", "s.safetensors", "o.npz", "--out", "imitation.txt"], "--out", "ending in .npz"),
    (["render", "--frames", "0"], "--frames", "integer >= 1"),
    (["render", "--pattern", "-1"], "--pattern", "integer >= 0"),
    (["train", "--no-such-option"], "--no-such-option", "unrecognized"),
    (["recognize"], "symbols", "required"),
]


@pytest.mark.parametrize("argv, option, expected", OPTIONS, ids=[" ".join(o[0]) for o in OPTIONS])
def test_out_of_range_options_are_refused_up_front(argv, option, expected, capsys, tmp_path, monkeypatch):
    """argparse refuses the value before anything runs: one line naming the option, status 2."""
    monkeypatch.chdir(tmp_path)
    rc, out, err = _run(argv, capsys)
    assert rc == 2 and out == ""
    assert len(err) == 1, err
    assert err[0].startswith("torchmimesis") and ": error: " in err[0]
    assert option in err[0] and expected in err[0], err[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("device, words", [("bogus", ["'bogus' is not a torch device"]),
                                           ("", ["is not a torch device"]),
                                           ("cuda:x", ["is not a torch device"]),
                                           ("meta", ["'meta' is not supported"]),
                                           ("cuda", ["CUDA is not available"]),
                                           ("cuda:0", ["CUDA is not available"])])
@pytest.mark.parametrize("command", ["train", "simulate", "render"])
def test_device_is_checked_up_front(command, device, words, capsys, tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.chdir(tmp_path)
    rc, out, err = _run([command, "--device", device], capsys)
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith(f"torchmimesis {command}: error: --device")
    for w in words:
        assert w in err[0], err[0]
    assert list(tmp_path.iterdir()) == []


def test_device_beyond_the_visible_gpus(monkeypatch):
    import torch

    from torchmimesis.cli.common import check_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match=r"--device cuda:3: only 1 CUDA device\(s\) visible"):
        check_device("cuda:3")
    assert check_device("cpu") == torch.device("cpu")


@pytest.mark.parametrize("obj, text", [
    ({"a": float("nan"), "b": [1.0, float("inf"), -float("inf")], "c": (2, "x")},
     '{"a": null, "b": [1.0, null, null], "c": [2, "x"]}'),
    ({"n": 3, "t": True, "none": None, "f": 0.1}, '{"n": 3, "t": true, "none": null, "f": 0.1}'),
])
def test_json_output_is_strict(obj, text):
    from torchmimesis.cli.common import dumps_json

    assert dumps_json(obj) == text


def test_simulate_json_is_valid_when_a_figure_is_undefined(capsys, monkeypatch):
    """A metric with no sequence behind it (NaN) is printed as null, never as bare NaN."""
    import torchmimesis.simulate as sim

    metrics = {"position_error_mm": float("nan"), "recognition_rate": 0.0, "n_failed": 3, "confusion": [[0]]}
    monkeypatch.setattr(sim, "run_simulation", lambda **kw: {"strategies": {"I": metrics}})
    rc, out, err = _run(["simulate", "--json"], capsys)
    assert rc == 0 and err == []

    def no_constants(name):
        raise AssertionError(f"not JSON: {name}")

    d = json.loads(out, parse_constant=no_constants)
    assert d["strategies"]["I"]["position_error_mm"] is None and d["strategies"]["I"]["n_failed"] == 3


def test_simulate_with_an_empty_test_split(tmp_path, capsys):
    """A folder whose motions have one pattern each leaves nothing to test: status 2, not NaN."""
    data = _write_beh_folder(tmp_path / "one", n_patterns=1)
    rc, out, err = _run(["simulate", "--json", "--data", str(data)], capsys)
    assert rc == 2 and out == "" and len(err) == 1
    assert "no test pattern" in err[0] and "fewer than two patterns" in err[0]


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory, tiny):
    """A folder of malformed inputs for recognize."""
    import pickle

    import torch
    from safetensors.torch import save_file

    d = tmp_path_factory.mktemp("bad")
    uv = np.zeros((4, 16, 2))
    np.savez(d / "nouv.npz", visible=np.ones((4, 16), bool))
    np.save(d / "plain.npy", uv)
    os.replace(d / "plain.npy", d / "renamed.npz")
    (d / "text.pt").write_text("hello world\n")
    with open(d / "pickled.pt", "wb") as fh:
        pickle.dump({"uv": uv}, fh)
    save_file({"uv": torch.zeros(4, 16, 2)}, str(d / "full.safetensors"))
    (d / "trunc.safetensors").write_bytes((d / "full.safetensors").read_bytes()[:60])
    np.savez(d / "complex.npz", uv=uv + 1j)
    (d / "folder.npz").mkdir()
    (d / "symdir").mkdir()
    (d / "afile").write_text("x")
    return d


RECOGNIZE_FILES = [
    # (symbols, observation, words of the message); "SYM" is the good symbol file
    ("SYM", "nouv.npz", ["nouv.npz", "no 'uv'", "found ['visible']"]),
    ("SYM", "renamed.npz", ["renamed.npz", "single NumPy array"]),
    ("SYM", "text.pt", ["text.pt", "not a readable torch .pt file"]),
    ("SYM", "pickled.pt", ["pickled.pt", "refused", "could run code"]),
    ("SYM", "trunc.safetensors", ["trunc.safetensors", "not a readable safetensors file"]),
    ("SYM", "complex.npz", ["complex.npz", "'uv' must be real"]),
    ("SYM", "folder.npz", ["folder.npz", "is a folder"]),
    ("SYM", "missing.npz", ["missing.npz", "no such observation file"]),
    ("SYM", "afile", ["afile", "unknown observation file type"]),
    ("symdir", "nouv.npz", ["symdir"]),
    ("afile", "nouv.npz", ["afile"]),
]


@pytest.mark.parametrize("symbols, observation, words", RECOGNIZE_FILES,
                         ids=[f"{a}-{b}" for a, b, _ in RECOGNIZE_FILES])
def test_recognize_malformed_files(tiny, bad_files, symbols, observation, words, capsys):
    _, sym = tiny
    before = sorted(p.name for p in bad_files.iterdir())
    symbols = str(sym) if symbols == "SYM" else str(bad_files / symbols)
    rc, out, err = _run(["recognize", symbols, str(bad_files / observation), "--out",
                         str(bad_files / "r.npz")], capsys)
    assert rc == 2 and out == "" and len(err) == 1, err
    assert err[0].startswith("torchmimesis recognize: error: ")
    for w in words:
        assert w in err[0], (w, err[0])
    assert sorted(p.name for p in bad_files.iterdir()) == before


def _fail_write(monkeypatch, exc):
    """Make the atomic write fail halfway, after the temporary file exists."""
    import torchmimesis.files as files

    def fsync(fd):
        raise exc

    monkeypatch.setattr(files.os, "fsync", fsync)


@pytest.mark.parametrize("exc, status, word", [(KeyboardInterrupt(), 130, "interrupted"),
                                               (OSError(28, "No space left on device"), 2, "no space left")])
@pytest.mark.parametrize("command", ["recognize", "train"])
def test_interrupted_or_failed_write_leaves_nothing(command, tiny, tmp_path, capsys, monkeypatch, exc, status,
                                                    word):
    data, sym = tiny
    _, obs = _observation(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    dest = out / ("r.npz" if command == "recognize" else "s.safetensors")
    argv = ([command, str(sym), str(obs), "--out", str(dest)] if command == "recognize" else
            [command, "--json", "--data", str(data), "--n-states", "2", "--n-mix", "1", "--n-iter", "1", "--out",
             str(dest)])
    _fail_write(monkeypatch, exc)
    rc, stdout, err = _run(argv, capsys)
    assert rc == status and len(err) == 1 and word in err[0], err
    assert stdout == "" and list(out.iterdir()) == []
    if status == 2:
        assert str(dest) in err[0]  # the destination is named, not the temporary file


@pytest.mark.parametrize("argv, named", [
    (["train", "--out", "OUT/s.safetensors"], "OUT"),
    (["recognize", "SYM", "OBS", "--out", "OUT/r.npz"], "OUT"),
    (["simulate", "--out", "OUT/figs"], "OUT"),
    (["render", "--out", "OUT/png"], "OUT"),
])
def test_read_only_out_folder_is_refused_before_the_work(argv, named, tiny, tmp_path, capsys, monkeypatch):
    """The folder check happens first: one line naming the folder, status 2, nothing written."""
    import torchmimesis.files as files

    _, sym = tiny
    _, obs = _observation(tmp_path)
    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    monkeypatch.setattr(files.os, "access", lambda p, mode: False if str(p) == str(ro) else real_access(p, mode))
    argv = [a.replace("OUT", str(ro)).replace("SYM", str(sym)).replace("OBS", str(obs)) for a in argv]
    rc, out, err = _run(argv, capsys)
    assert rc == 2 and len(err) == 1, err
    assert str(ro) in err[0] and "permission denied" in err[0]
    assert list(ro.iterdir()) == []


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_out_folder_for_real(tiny, tmp_path, capsys):
    _, sym = tiny
    _, obs = _observation(tmp_path)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        rc, _, err = _run(["recognize", str(sym), str(obs), "--out", str(ro / "r.npz")], capsys)
    finally:
        ro.chmod(0o755)
    assert rc == 2 and len(err) == 1 and str(ro) in err[0]
    assert list(ro.iterdir()) == []


@pytest.mark.parametrize("argv, named", [
    (["train", "--out", "AFILE/s.safetensors"], "AFILE"),
    (["train", "--out", "FOLDER"], "FOLDER"),
    (["recognize", "SYM", "OBS", "--out", "AFILE/r.npz"], "AFILE"),
    (["simulate", "--out", "AFILE"], "AFILE"),
    (["render", "--out", "AFILE"], "AFILE"),
])
def test_out_path_that_cannot_be_a_file_or_folder(argv, named, tiny, tmp_path, capsys):
    _, sym = tiny
    _, obs = _observation(tmp_path)
    (tmp_path / "afile").write_text("x")
    (tmp_path / "folder").mkdir()
    subs = {"AFILE": str(tmp_path / "afile"), "FOLDER": str(tmp_path / "folder"), "SYM": str(sym), "OBS": str(obs)}
    for k, v in subs.items():
        argv = [a.replace(k, v) for a in argv]
    before = sorted(p.name for p in tmp_path.iterdir())
    rc, _, err = _run(argv, capsys)
    assert rc == 2 and len(err) == 1, err
    assert subs[named] in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_unreadable_beh_is_named(tmp_path, capsys, monkeypatch):
    from pathlib import Path

    data = _write_beh_folder(tmp_path / "mdb", n_patterns=2)
    bad = data / "squat" / "squat1.beh"
    real = Path.read_text

    def read_text(self, *a, **k):
        if self == bad:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "read_text", read_text)
    rc, _, err = _run(["train", "--data", str(data), "--out", str(tmp_path / "s.safetensors")], capsys)
    assert rc == 2 and len(err) == 1 and str(bad) in err[0] and "permission denied" in err[0]
    assert not (tmp_path / "s.safetensors").exists()


@pytest.mark.parametrize("labels", [{"raise_arms": "kick/../../x", "squat": "../../y"},
                                    {"raise_arms": "a/b", "squat": "a_b"}])
def test_simulate_out_names_stay_inside_the_folder(tmp_path, capsys, labels):
    """Labels read from the data never name a file outside --out, and two labels never share one."""
    work = tmp_path / "work"
    data = _write_beh_folder(work / "mdb", n_patterns=3, labels=labels)
    sym = work / "sym.safetensors"
    assert main(["train", "--json", "--data", str(data), "--out", str(sym), "--n-states", "3", "--n-mix", "1",
                 "--n-iter", "1"]) == 0
    out = work / "a" / "b" / "figs"
    before = {str(p) for p in tmp_path.rglob("*")}
    d = _json_out(capsys, ["simulate", "--json", "--data", str(data), "--symbols", str(sym), "--strategy", "I",
                           "--out", str(out)])
    new = {str(p) for p in tmp_path.rglob("*")} - before
    assert len(d["figures"]) == 2 and len(set(d["figures"])) == 2
    assert new == {str(out.parent.parent), str(out.parent), str(out)} | set(d["figures"])
    for f in d["figures"]:
        assert os.path.dirname(f) == str(out) and os.path.basename(f).startswith("mimesis_I_")


def test_the_installed_command_prints_one_line(tiny, bad_files):
    """The same contract from a real process (``python -m torchmimesis.cli``): one line, status 2."""
    _, sym = tiny
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "torchmimesis.cli", "recognize", str(sym), str(bad_files / "text.pt")],
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and "text.pt" in r.stderr and "Traceback" not in r.stderr
