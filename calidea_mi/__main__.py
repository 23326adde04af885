"""``python -m calidea_mi ...``: the ``calidea`` command (the same entry point)."""
import sys

from .cli import main

if __name__ == "__main__":          # (imported by Sphinx's autosummary, it must not run)
    sys.exit(main())
