"""flat_spectrum(method="table") loads its BSDF, and so builds its response table, once per
(variant, stack, method): an angle sweep reuses it, with the spectrum of a fresh one."""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

import calidea_mi as cm
from calidea_mi.optics.table import ResponseTable
from calidea_mi.spectrometer import reciprocal

KW = dict(spp=256, bin_width_nm=20.0, method="table")


def _count_tables(monkeypatch) -> list:
    built = []
    init = ResponseTable.__init__

    def counting(self, *args, **kwargs):
        built.append(args[0] if args else kwargs.get("stacks"))
        init(self, *args, **kwargs)

    monkeypatch.setattr(ResponseTable, "__init__", counting)
    return built


def test_a_sweep_builds_the_table_once_and_measures_what_a_fresh_one_does(monkeypatch):
    monkeypatch.setattr(reciprocal, "_FLAT_BSDFS", OrderedDict(), raising=False)
    built = _count_tables(monkeypatch)
    paper = cm.Stack.paper()
    wl, first = cm.flat_spectrum(paper, 15.0, **KW)
    assert len(built) >= 1
    n = len(built)
    again = [cm.flat_spectrum(cm.Stack.paper(), theta, **KW)[1] for theta in (15.0, 30.0, 45.0)]
    assert len(built) == n                           # an equal stack: no new table
    # the same seeds, the same BSDF: equal but for the order of the film's float32 sums over
    # Dr.Jit's threads (2e-7 seen under pytest-xdist); another table would differ by far more
    np.testing.assert_allclose(again[0], first, rtol=1e-6, atol=0)
    reciprocal._FLAT_BSDFS.clear()
    fresh = cm.flat_spectrum(paper, 45.0, **KW)[1]
    assert len(built) > n
    np.testing.assert_allclose(fresh, again[2], rtol=1e-6, atol=0)   # (the film's sums, as above)
    # and it is the flat stack's R (bin means), within the table's and the sampling's error
    ref = cm.SpectralBins.uniform(380, 780, 20.0).average(lambda w: paper.reflectance(w, 45.0))
    np.testing.assert_allclose(again[2], ref, atol=0.02)


def test_other_stacks_build_their_own_and_the_cache_is_bounded(monkeypatch):
    monkeypatch.setattr(reciprocal, "_FLAT_BSDFS", OrderedDict(), raising=False)
    monkeypatch.setattr(reciprocal, "FLAT_BSDF_CACHE_SIZE", 2, raising=False)
    built = _count_tables(monkeypatch)
    stacks = [cm.Stack.paper(thickness_nm=d) for d in (80.0, 85.0, 90.0)]
    peaks = []
    for st in stacks:
        n = len(built)
        wl, R = cm.flat_spectrum(st, 15.0, **KW)
        assert len(built) > n and len(reciprocal._FLAT_BSDFS) <= 2
        peaks.append(wl[np.argmax(R)])
    assert peaks == sorted(peaks) and peaks[0] < peaks[-1]       # thicker layers, redder peak
    n = len(built)
    cm.flat_spectrum(stacks[-1], 15.0, **KW)                      # the newest one is kept
    assert len(built) == n
    cm.flat_spectrum(stacks[0], 15.0, **KW)                       # the oldest one was dropped
    assert len(built) > n
