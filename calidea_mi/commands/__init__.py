"""Sub-commands of the ``calidea`` CLI (see :mod:`calidea_mi.cli`)."""
