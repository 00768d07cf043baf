"""train/train.py: configuration, logs, checkpoints, a resume that ends with the same bytes as the
uninterrupted run, refusals of another run's checkpoint, and the model-card section."""
import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("train_script", REPO / "train" / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def argv(tmp, name="m", run="run", *extra):
    return ["--out", str(tmp / "models" / f"{name}.safetensors"), "--run-dir", str(tmp / run),
            "--max-patterns", "2", "--n-states", "3", "--n-mix", "1", "--n-iter", "4",
            "--tol=-inf", "--checkpoint-every", "1", "--quiet", *extra]


def test_resume_after_an_interruption_ends_with_the_same_bytes(script, tmp_path, monkeypatch):
    assert script.main(argv(tmp_path, "full", "run_full")) == 0
    full = (tmp_path / "models" / "full.safetensors").read_bytes()
    lines = (tmp_path / "run_full" / "log.jsonl").read_text().splitlines()
    assert [json.loads(s)["iteration"] for s in lines] == [0, 1, 2, 3, 4]
    assert (tmp_path / "run_full" / "em_curve.png").read_bytes()[:4] == b"\x89PNG"

    real = script.write_checkpoint

    def interrupt(path, state, config, log):
        real(path, state, config, log)
        if state["iteration"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(script, "write_checkpoint", interrupt)
    args = argv(tmp_path, "full", "run_cut")
    out = tmp_path / "models" / "full.safetensors"
    out.unlink()
    with pytest.raises(KeyboardInterrupt):
        script.main(args)
    assert not out.exists()                       # nothing written after the interruption
    monkeypatch.undo()
    assert script.main(args + ["--resume"]) == 0
    assert out.read_bytes() == full               # bit for bit the uninterrupted run
    lines = (tmp_path / "run_cut" / "log.jsonl").read_text().splitlines()
    assert [json.loads(s)["iteration"] for s in lines] == [0, 1, 2, 3, 4]


def test_resume_refuses_other_data_or_configuration(script, tmp_path):
    base = argv(tmp_path, "m", "run", "--n-iter", "1")
    assert script.main(base) == 0
    with pytest.raises(ValueError, match=r"n_states: checkpoint 3, this run 4"):
        script.main(base + ["--n-states", "4", "--resume"])
    other = [a if a != "2" else "3" for a in base]            # --max-patterns 3: other data
    with pytest.raises(ValueError, match=r"train_fingerprint.*max_patterns"):
        script.main(other + ["--resume"])
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        script.main(argv(tmp_path, "m", "elsewhere") + ["--resume"])


def test_config_file_and_model_card(script, tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"n_states": 3, "n_mix": 1, "n_iter": 1, "max_patterns": 2}))
    common = ["--config", str(cfg), "--out", str(tmp_path / "models" / "c.safetensors"),
              "--run-dir", str(tmp_path / "r"), "--quiet"]
    assert script.main(common) == 0
    assert script.main(common + ["--n-iter", "2"]) == 0       # flags override the file
    readme = (tmp_path / "models" / "README.md").read_text()
    assert readme.count("## c.safetensors") == 1              # the section is replaced
    assert "2 iterations" in readme and "SHA-256 of the file" in readme
    cfg.write_text(json.dumps({"n_stats": 3}))
    with pytest.raises(SystemExit):
        script.main(common)
    with pytest.raises(SystemExit):
        script.main(["--n-mix", "0", "--quiet"])


def test_bundled_regeneration_is_the_subcommand(script):
    """``train.py --bundled`` runs ``torchmimesis train --bundled``, so the bundled file cannot
    drift from what the subcommand makes; the script's own options are listed by --help."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, str(REPO / "train" / "train.py"), "--bundled", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("usage: torchmimesis train")
    assert "--bundled" in out.stdout
    text = script.build_parser().format_help()
    assert "--resume" in text and "--bundled" in text and "--config" in text


def _torchrun():
    """The torchrun launcher: on PATH, else beside this interpreter (a venv not activated)."""
    import shutil
    import sys

    found = shutil.which("torchrun")
    if found:
        return found
    beside = Path(sys.executable).parent / "torchrun"
    return str(beside) if beside.is_file() else None


@pytest.mark.slow
def test_torchrun_two_processes_equal_one_process(tmp_path):
    """``torchrun --nproc-per-node 2 train/train.py`` (gloo, each rank a consecutive slice of every
    motion's patterns, 3 patterns: 2 on rank 0, 1 on rank 1) trains the symbols of the
    one-process run of the same script to 1e-10 with the same EM curve, prints the all-reduce
    size, and reports once (rank 0), writing the same files as one process."""
    import os
    import subprocess
    import sys

    import torch

    from torchmimesis.distributed import stats_nbytes
    from torchmimesis.symbols import ProtoSymbols

    launcher = _torchrun()
    if launcher is None:
        pytest.skip("torchrun is not on PATH")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    common = ["--max-patterns", "3", "--n-states", "3", "--n-mix", "2", "--n-iter", "3",
              "--tol=-inf", "--checkpoint-every", "0", "--quiet"]

    def launch(cmd, name):
        out = subprocess.run(cmd + ["--out", str(tmp_path / name / "m.safetensors"),
                                    "--run-dir", str(tmp_path / name / "run")] + common,
                             capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
        return out.stdout

    script = str(REPO / "train" / "train.py")
    one = launch([sys.executable, script], "one")
    two = launch([launcher, "--standalone", "--nproc-per-node", "2", script], "two")
    a = ProtoSymbols.load(tmp_path / "one" / "m.safetensors")
    b = ProtoSymbols.load(tmp_path / "two" / "m.safetensors")
    assert a.names == b.names
    for p in ("startprob", "transmat", "weights", "means", "covars"):
        assert float((getattr(a, p) - getattr(b, p)).abs().max()) < 1e-10, p
    assert b.meta["n_sequences"] == a.meta["n_sequences"] == {n: 3 for n in a.names}
    K, N, M, D = a.means.shape
    assert f"all-reduce per EM iteration: {stats_nbytes(K, N, M, D, torch.float64, 2)} bytes" in two
    assert "all-reduce" not in one
    assert two.count("trained ") == 1                          # rank 0 reports, once
    for run in ("one", "two"):
        lines = [json.loads(s) for s in (tmp_path / run / "run" / "log.jsonl").read_text().splitlines()]
        assert [ln["iteration"] for ln in lines] == [0, 1, 2, 3]
    h1 = [json.loads(s)["log_likelihood"] for s in (tmp_path / "one" / "run" / "log.jsonl").read_text().splitlines()]
    h2 = [json.loads(s)["log_likelihood"] for s in (tmp_path / "two" / "run" / "log.jsonl").read_text().splitlines()]
    assert max(abs(x - y) for x, y in zip(h1, h2)) < 1e-8 * abs(h1[-1])
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["README.md", "m.safetensors", "run"]
