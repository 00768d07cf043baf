"""Train proto-symbols from a motion folder (or the synthetic nine motions) and save them.

    python train/train.py --bundled                      # regenerate the bundled file
        (models/synthetic_symbols.safetensors: the synthetic nine motions, seeded two-thirds
        split, 20 states, 3 mixtures; what `torchmimesis simulate` loads when it matches)
    python train/train.py --data path/to/mdb --out models/mdb.safetensors
    python train/train.py --help                         # every option (same as `torchmimesis train`)

A thin wrapper around `torchmimesis train` (src/torchmimesis/cli/train.py), so the script and the
subcommand cannot drift apart. Training is deterministic for a given --seed.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from torchmimesis.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["train"] + sys.argv[1:]))
