"""This machine's memory, the one owner of that query: what the memory refusals of the engines
(:mod:`calidea_mi.spectrometer.forward`, :mod:`calidea_mi.multiscale.brdf`) and of the CLI
(:mod:`calidea_mi.commands._common`) compare their estimates with.

Tests that must not depend on the machine replace these functions on this module
(``monkeypatch.setattr(resources, "physical_memory_bytes", ...)``): every caller looks them up
here at call time.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

__all__ = ["physical_memory_bytes", "available_memory_bytes"]

#: assumed physical memory [bytes] where the system does not say (non-POSIX)
FALLBACK_BYTES = 8 * 2 ** 30


def physical_memory_bytes() -> int:
    """The machine's physical memory [bytes] (``sysconf``; 8 GiB where it is unknown)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return FALLBACK_BYTES


def available_memory_bytes() -> int:
    """Memory the system can give now [bytes] (``MemAvailable`` of ``/proc/meminfo``; the
    physical memory where that is unknown)."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return physical_memory_bytes()
