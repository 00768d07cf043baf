"""Export the deployment recognizers of the bundled proto-symbols into models/ (float32).

    python train/export_models.py              # all of them
    python train/export_models.py --only joint # one (joint, camera, streaming)

Writes, each with its JSON sidecar (OUT.json): ``joint_recognizer.pt2`` / ``.pt`` (scores
joint-space frames), ``streaming_recognizer.pt2`` / ``.pt`` (the same one frame per call) and
``camera_recognizer.pt2`` (2D markers of any view, the view ``T_CD`` an input; Strategy I,
unscented conversion, 1 px noise, visibility evidence). A thin wrapper around ``torchmimesis export`` (src/torchmimesis/
cli/export.py), so the script and the subcommand cannot drift apart. The export is deterministic:
the graphs and weights depend only on the bundled symbols.
"""
import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from torchmimesis.cli import main  # noqa: E402

#: name -> (recognizer, suffixes)
MODELS = {"joint": ("joint", (".pt2", ".pt")), "streaming": ("streaming", (".pt2", ".pt")),
          "camera": ("camera", (".pt2",))}


def run(only=None, out_dir=ROOT / "models") -> int:
    from torchmimesis.training import bundled_symbols_path

    symbols = str(bundled_symbols_path())
    for name, (kind, suffixes) in MODELS.items():
        if only and name != only:
            continue
        for suffix in suffixes:
            out = Path(out_dir) / f"{name}_recognizer{suffix}"
            status = main(["export", symbols, str(out), "--recognizer", kind, "--dtype", "float32"])
            if status:
                return status
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=sorted(MODELS), help="export one recognizer only")
    p.add_argument("--out-dir", default=str(ROOT / "models"), help="folder to write to (default models/)")
    a = p.parse_args()
    sys.exit(run(a.only, a.out_dir))
