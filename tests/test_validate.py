"""Bad values given to the Python API are refused with one line naming the parameter and the
value, before anything large is allocated."""
from __future__ import annotations

import tracemalloc

import pytest

from calidea_mi.spectral import MAX_BINS, SpectralBins


def _peak_bytes(call) -> int:
    """Peak memory Python allocated while ``call()`` ran (it is expected to raise)."""
    tracemalloc.start()
    try:
        with pytest.raises(ValueError) as info:
            call()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    call.error = str(info.value)
    return peak


def test_too_many_bins_are_refused_before_their_edges_exist():
    call = lambda: SpectralBins.uniform(380.0, 780.0, 1e-6)  # noqa: E731: 4e8 bins, 13 GB as a tuple
    assert _peak_bytes(call) < 2 ** 20
    assert call.error == ("width_nm 1e-06 gives 4e+08 bins over 380-780 nm; at most 100000 "
                          "(width_nm >= 0.004)")
    assert len(SpectralBins.uniform(380.0, 780.0, 400.0 / MAX_BINS)) == MAX_BINS  # the limit itself
    for bad, name in (("nan", "start_nm"), (float("inf"), "start_nm")):
        with pytest.raises(ValueError, match=f"{name} must be a finite number, got"):
            SpectralBins.uniform(bad, 780.0, 5.0)
