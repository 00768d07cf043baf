"""``python -m torchmimesis.cli``: the same as the ``torchmimesis`` command."""
import sys

from . import main

sys.exit(main())
