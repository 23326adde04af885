"""calidea_mi.resources: the one owner of the machine-memory query, and the memory refusals of
the engines and the CLI that consult it."""
from __future__ import annotations

import os
import pathlib
import re

import pytest

import calidea_mi
from calidea_mi import resources


def test_physical_and_available_memory_are_the_systems():
    phys = resources.physical_memory_bytes()
    assert phys == os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") > 0
    assert 0 < resources.available_memory_bytes() <= phys


def test_available_memory_is_the_physical_one_where_the_system_does_not_say(monkeypatch):
    def unreadable(self, *args, **kwargs):
        raise OSError(f"{self}: no such file")
    monkeypatch.setattr(pathlib.Path, "read_text", unreadable)
    assert resources.available_memory_bytes() == resources.physical_memory_bytes()


def test_the_memory_refusals_ask_the_owner(monkeypatch):
    """The CLI's check (available memory) and the BRDF's (physical memory) take a small job on
    this machine and refuse it when the owner says the machine is tiny."""
    from calidea_mi.commands import _common
    from calidea_mi.multiscale.brdf import BrdfSetup, check_memory
    _common.check_memory("--thing 1", 2 ** 20)
    check_memory(BrdfSetup(), 8)
    monkeypatch.setattr(resources, "available_memory_bytes", lambda: 2 ** 20)
    with pytest.raises(ValueError, match="--thing 1 needs about 1 MiB of memory, more than the 1 MiB available"):
        _common.check_memory("--thing 1", 2 ** 20)
    monkeypatch.setattr(resources, "physical_memory_bytes", lambda: 2 ** 20)
    with pytest.raises(ValueError, match="per-batch spectra need .* of this machine's"):
        check_memory(BrdfSetup(), 8)


def test_no_other_module_queries_the_memory():
    """One owner: no module of calidea_mi but resources reads sysconf's page count or
    /proc/meminfo (plugins/_common.memory_budget still does: the lead's file)."""
    root = pathlib.Path(calidea_mi.__file__).parent
    query = re.compile(r"SC_PHYS_PAGES|/proc/meminfo|\b_memory_bytes\(")
    others = [p.relative_to(root) for p in root.rglob("*.py")
              if p.name != "resources.py" and query.search(p.read_text())]
    assert others == []
