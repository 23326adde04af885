"""``python -m calidea_mi ...``: the ``calidea`` command (the same entry point)."""
import sys

from .cli import main

sys.exit(main())
