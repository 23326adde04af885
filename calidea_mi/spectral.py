"""Wavelength grids, one owner: Mitsuba's spectral range, detector bins, band grids, specfilms.

Mitsuba samples wavelengths in [MI_CIE_MIN, MI_CIE_MAX] = 360-830 nm; every grid a plugin,
table or film uses must lie inside it, and this module is where that range is written.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .validate import finite_number

__all__ = ["MITSUBA_RANGE_NM", "MEASURE_RANGE_NM", "MAX_BIN_NM", "SpectralBins", "band_grid", "interpolation_matrix",
           "mitsuba_wavelengths"]

#: Mitsuba's spectral range [nm] (MI_CIE_MIN, MI_CIE_MAX): bands, tables and films lie inside.
MITSUBA_RANGE_NM = (360.0, 830.0)
#: the spectrometer's wavelength range [nm] (the paper's; bins, BRDFs and fits default to it)
MEASURE_RANGE_NM = (380.0, 780.0)
#: the widest detector bin [nm] a command takes: one over the whole range (the CLI's --bin-nm
#: and fit's bin_width_nm; fit's CLI had stopped at 100 where cm.fit took 400)
MAX_BIN_NM = MEASURE_RANGE_NM[1] - MEASURE_RANGE_NM[0]
#: most bins of :meth:`SpectralBins.uniform` (0.004-nm bins over 380-780 nm): refused before the
#: edges are allocated (a 1e-6-nm width asked for 4e8 of them and the process was killed)
MAX_BINS = 100_000


def interpolation_matrix(x, xp) -> np.ndarray:
    """Matrix M (len(x), len(xp)) with ``M @ f == np.interp(x, xp, f)`` for every f: one
    spectrum's samples on grid ``xp`` carried to grid ``x`` as a linear map (colour weights,
    a fit's model bins to the measured wavelengths)."""
    x, xp = np.asarray(x, dtype=np.float64), np.asarray(xp, dtype=np.float64)
    j = np.clip(np.searchsorted(xp, x, side="right") - 1, 0, len(xp) - 2)
    t = np.clip((x - xp[j]) / (xp[j + 1] - xp[j]), 0.0, 1.0)
    M = np.zeros((len(x), len(xp)))
    rows = np.arange(len(x))
    M[rows, j] = 1.0 - t
    M[rows, j + 1] += t
    return M


def mitsuba_wavelengths(step_nm: float = 1.0) -> np.ndarray:
    """A grid over Mitsuba's spectral range [nm], both ends included."""
    lo, hi = MITSUBA_RANGE_NM
    n = int(round((hi - lo) / step_nm)) + 1
    return np.linspace(lo, hi, n)


@dataclass(frozen=True)
class SpectralBins:
    """Contiguous wavelength bins [nm] of a detector's multichannel recorder."""

    edges_nm: tuple

    def __post_init__(self):
        e = np.asarray(self.edges_nm, dtype=np.float64).ravel()
        if e.size < 2 or not np.all(np.isfinite(e)) or np.any(e <= 0) or np.any(np.diff(e) <= 0):
            raise ValueError(f"edges_nm must be >= 2 finite, positive, increasing wavelengths, got {self.edges_nm!r}")
        object.__setattr__(self, "edges_nm", tuple(e.tolist()))

    @classmethod
    def uniform(cls, start_nm: float = MEASURE_RANGE_NM[0], stop_nm: float = MEASURE_RANGE_NM[1],
                width_nm: float = 5.0) -> "SpectralBins":
        """Bins of ``width_nm`` from ``start_nm`` to ``stop_nm`` (the last one may be narrower)."""
        width_nm = finite_number("width_nm", width_nm, 0.0, strict_min=True)
        start_nm, stop_nm = finite_number("start_nm", start_nm), finite_number("stop_nm", stop_nm)
        if not stop_nm > start_nm:
            raise ValueError(f"stop_nm must be > start_nm, got {start_nm!r}..{stop_nm!r}")
        n_bins = math.ceil((stop_nm - start_nm) / width_nm - 1e-9)
        if n_bins > MAX_BINS:
            raise ValueError(f"width_nm {width_nm:g} gives {n_bins:.3g} bins over {start_nm:g}-{stop_nm:g} nm; "
                             f"at most {MAX_BINS} (width_nm >= {(stop_nm - start_nm) / MAX_BINS:.3g})")
        edges = np.arange(start_nm, stop_nm + 1e-9 * width_nm, width_nm)
        if edges[-1] < stop_nm - 1e-9:
            edges = np.append(edges, stop_nm)
        return cls(tuple(edges))

    @property
    def edges(self) -> np.ndarray:
        return np.asarray(self.edges_nm)

    @property
    def centers_nm(self) -> np.ndarray:
        e = self.edges
        return 0.5 * (e[1:] + e[:-1])

    @property
    def widths_nm(self) -> np.ndarray:
        return np.diff(self.edges)

    def __len__(self) -> int:
        return len(self.edges_nm) - 1

    def average(self, function, samples_per_bin: int = 32) -> np.ndarray:
        """Mean of ``function(wavelength_nm)`` over each bin (midpoint rule)."""
        e = self.edges
        t = (np.arange(samples_per_bin) + 0.5) / samples_per_bin
        wl = e[:-1, None] + np.diff(e)[:, None] * t[None, :]
        return np.asarray(function(wl)).mean(axis=-1)

    def index(self, wavelength_nm) -> np.ndarray:
        """Bin index of each wavelength (-1 outside)."""
        i = np.searchsorted(self.edges, wavelength_nm, side="right") - 1
        return np.where((i >= 0) & (i < len(self)), i, -1)

    def specfilm(self) -> dict:
        """A Mitsuba ``specfilm`` (1x1, float32, box filter) with one box band per bin; channel
        values are integrals of radiance over the band (divide by :attr:`widths_nm`)."""
        film = {"type": "specfilm", "width": 1, "height": 1, "component_format": "float32",
                "rfilter": {"type": "box"}}
        for i, (lo, hi) in enumerate(zip(self.edges[:-1], self.edges[1:])):
            film[f"band_{i:04d}"] = {"type": "spectrum", "value": [(float(lo), 1.0), (float(hi), 1.0)]}
        return film



def band_grid(bands) -> tuple[np.ndarray, np.ndarray]:
    """Band centres and widths [nm] of ``(start, stop, step)``.

    Parameters
    ----------
    bands : (float, float, float)
        First and last band centre and the band width = spacing [nm]; ``stop - start`` must be
        a whole number of steps, and the bands ``[c - step/2, c + step/2]`` must lie inside
        Mitsuba's spectral range (:data:`MITSUBA_RANGE_NM`).

    Returns
    -------
    (centres, widths) : numpy.ndarray, numpy.ndarray
    """
    try:
        start, stop, step = (float(b) for b in bands)
    except (TypeError, ValueError):
        raise TypeError(f"spectral_bands must be (start, stop, step) in nm, got {bands!r}") from None
    if not all(math.isfinite(v) for v in (start, stop, step)) or step <= 0 or stop < start:
        raise ValueError(f"spectral_bands must have finite start <= stop and step > 0 [nm], got "
                         f"{bands!r}")
    n = (stop - start) / step
    if abs(n - round(n)) > 1e-6 * max(1.0, n):
        raise ValueError(f"spectral_bands: stop - start = {stop - start:g} nm is not a whole "
                         f"number of steps of {step:g} nm")
    n = int(round(n)) + 1
    lo, hi = start - step / 2, stop + step / 2
    if lo < MITSUBA_RANGE_NM[0] - 1e-9 or hi > MITSUBA_RANGE_NM[1] + 1e-9:
        raise ValueError(f"spectral_bands {bands!r} span {lo:g}-{hi:g} nm, outside Mitsuba's "
                         f"spectral range {MITSUBA_RANGE_NM[0]:g}-{MITSUBA_RANGE_NM[1]:g} nm")
    if n > 1000:
        raise ValueError(f"spectral_bands {bands!r} give {float(n):.4g} bands; at most 1000")
    if n < 2:       # the sRGB image integrates the spectrum: refused before rendering, not after
        raise ValueError(f"spectral_bands {bands!r} give one band; at least 2 (the sRGB image integrates over them)")
    centres = start + step * np.arange(n)
    return centres, np.full(n, step)
