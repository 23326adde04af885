"""Colour of spectra, through colour-science only.

Reflectance factors (or radiances relative to a unit emitter) sampled on a wavelength grid
[nm] become CIE XYZ, xy chromaticity, linear or encoded sRGB, dominant wavelength and
excitation purity, and an ISCC-NBS colour name in the vocabulary of Kelly's *Universal Color
Language* (the paper's ref. [10]: "yellow green", "bluish green", ...).

Normalisation: a spectrum is a *reflectance factor* seen under an illuminant (default ``"D65"``;
``"E"`` for equal energy), with colour-science's convention ``k = 1 / sum(S(l) ybar(l) dl)``,
i.e. ``Y = 1`` for the perfect reflecting diffuser (``R(l) = 1``). Every value here is on that
scale 1 (colour-science's ``domain_range_scale("1")``), not on the percent scale.

Batches: ``values`` may have any leading shape ``(..., N)`` with the wavelengths on the last
axis (a spectral image is ``(H, W, N)``). colour-science's tristimulus integration is linear in
the spectrum for a fixed grid, so the XYZ of every spectrum on one grid is ``values @ W`` with a
``(N, 3)`` *weighting matrix* ``W`` built once per (grid, illuminant, observer, method) by
colour-science itself (:func:`weighting_matrix`): row ``i`` is ``colour.sd_to_XYZ`` of the
``i``-th unit spectrum, so ``values @ W`` equals ``colour.sd_to_XYZ`` spectrum by spectrum
(interpolation, ASTM E308 weighting tables, range extrapolation and ``k`` included).

>>> import colour, numpy as np, calidea_mi.color as cc
>>> wl = np.arange(380.0, 781.0, 5.0)
>>> band = np.exp(-0.5 * ((wl - 560.0) / 30.0) ** 2)
>>> cc.spectrum_to_XYZ(wl, band).round(4).tolist()          # under D65; Y = 1 for a perfect white
[0.3908, 0.5864, 0.0251]
>>> cc.spectrum_to_srgb(wl, np.ones_like(wl)).round(3).tolist()  # linear sRGB of a perfect white
[1.0, 1.0, 1.0]
>>> cc.iscc_nbs_name(wl, 0.5 * band).hue_name                # the paper's main band, Fig. 4
'yellow green'

colour-science directly: :func:`integrable_sd` (and ``MeasuredSpectrum.to_sd()``) give an SD
that ``colour.sd_to_XYZ`` integrates as it is. Its default illuminant is E, calidea_mi's D65:

>>> sd = cc.integrable_sd(wl, band)
>>> D65 = colour.SDS_ILLUMINANTS["D65"]
>>> (colour.sd_to_XYZ(sd, illuminant=D65) / 100).round(4).tolist()
[0.3908, 0.5864, 0.0251]
"""
from __future__ import annotations

import functools
import json
import math
import warnings
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np

import colour
from colour.colorimetry import MSDS_CMFS_STANDARD_OBSERVER, handle_spectral_arguments
from colour.notation import munsell as _munsell

from .spectral import interpolation_matrix

__all__ = [
    "DEFAULT_OBSERVER", "ISCC_NBS_SOURCE", "DominantWavelength", "IsccNbsCategory",
    "IsccNbsName", "XYZ_to_srgb", "XYZ_to_xy", "dominant_wavelength", "illuminant_sd",
    "integrable_sd", "iscc_nbs_category", "iscc_nbs_name", "spectrum_to_XYZ", "spectrum_to_srgb",
    "spectrum_to_xy", "srgb_decode", "srgb_encode", "weighting_matrix", "white_point",
]

#: The CIE 1931 2 degree standard observer, colour-science's name for it.
DEFAULT_OBSERVER = "CIE 1931 2 Degree Standard Observer"

#: Where the ISCC-NBS colour-name blocks come from (see ``calidea_mi/data/iscc_nbs.json``).
ISCC_NBS_SOURCE = (
    "K. L. Kelly and D. B. Judd, COLOR: Universal Language and Dictionary of Names, NBS Special "
    "Publication 440 (1976), Sec. 13, colour-name charts pp. 16-31; transcription "
    "github.com/bstreiff/iscc-nbs-colors (CC0-1.0)")

#: sRGB's nominal white (CIE 1931 2 degree, D65), the target of chromatic adaptation.
SRGB_WHITE_XY = (0.3127, 0.3290)

_METHODS = ("auto", "ASTM E308", "Integration")
_ASTM_INTERVALS = (1.0, 5.0, 10.0, 20.0)
_CHUNK = 1 << 18  # spectra per matrix product, bounds the float64 temporaries of big images


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------

def _grid(wavelength_nm: Any, name: str = "wavelength_nm") -> np.ndarray:
    from .validate import number_array
    wl = number_array(name, wavelength_nm)          # (strings and booleans were read as numbers)
    if wl.ndim != 1 or wl.size < 2:
        raise ValueError(f"{name} must be a 1-D array of at least 2 wavelengths [nm], got shape "
                         f"{wl.shape}")
    bad = ~np.isfinite(wl) | (wl <= 0)
    if bad.any():
        raise ValueError(f"{name} must be finite and > 0 nm, got {float(wl[bad][0])!r}")
    if np.any(np.diff(wl) <= 0):
        i = int(np.flatnonzero(np.diff(wl) <= 0)[0])
        raise ValueError(f"{name} must be strictly increasing, got {wl[i]!r} then {wl[i + 1]!r}")
    return wl


def _spectra(values: Any, n: int, name: str = "values") -> np.ndarray:
    try:
        v = np.asarray(values)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be an array of numbers, got "
                        f"{type(values).__name__}") from None
    if v.dtype.kind not in "biuf":
        raise TypeError(f"{name} must be an array of real numbers, got dtype {v.dtype}")
    if v.ndim == 0 or v.shape[-1] != n:
        raise ValueError(f"{name} must have the wavelengths on its last axis: expected shape "
                         f"(..., {n}) to match wavelength_nm, got {v.shape}")
    finite = np.isfinite(v)
    if not finite.all():
        idx = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(f"{name} must be finite, got {v[idx]!r} at index {idx} "
                         f"({int((~finite).sum())} non-finite entries)")
    return v


def _observer(observer: Any) -> str:
    if not isinstance(observer, str):
        raise TypeError(f"observer must be a colour-science standard observer name, got "
                        f"{observer!r}")
    if observer not in MSDS_CMFS_STANDARD_OBSERVER:
        raise ValueError(f"observer {observer!r} is unknown; use one of "
                         f"{sorted(k for k in MSDS_CMFS_STANDARD_OBSERVER.keys() if ' ' in k)}")
    return MSDS_CMFS_STANDARD_OBSERVER[observer].name


def _method(method: Any) -> str:
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    return method


class _quiet:
    """colour-science's own warnings (shape alignment, MacAdam limits) off inside a block."""

    def __enter__(self):
        self._w = warnings.catch_warnings()
        self._w.__enter__()
        for category in (colour.utilities.ColourWarning, colour.utilities.ColourUsageWarning,
                         colour.utilities.ColourRuntimeWarning, RuntimeWarning):
            warnings.simplefilter("ignore", category)
        return self

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


# --------------------------------------------------------------------------------------------
# illuminants, weighting matrix, XYZ
# --------------------------------------------------------------------------------------------

def illuminant_sd(illuminant: Any = "D65") -> colour.SpectralDistribution:
    """The relative spectral power distribution of an illuminant.

    Parameters
    ----------
    illuminant : str or colour.SpectralDistribution
        A name in ``colour.SDS_ILLUMINANTS`` (``"D65"``, ``"E"``, ``"C"``, ``"A"``, ``"D50"``,
        ...) or a spectral distribution [relative power vs nm], returned as is.

    Returns
    -------
    colour.SpectralDistribution
    """
    if isinstance(illuminant, colour.SpectralDistribution):
        return illuminant
    if not isinstance(illuminant, str):
        raise TypeError(f"illuminant must be a name or a colour.SpectralDistribution, got "
                        f"{illuminant!r}")
    if illuminant not in colour.SDS_ILLUMINANTS:
        raise ValueError(f"illuminant {illuminant!r} is unknown to colour-science; e.g. 'D65', "
                         f"'E', 'C', 'A', 'D50' (all: colour.SDS_ILLUMINANTS)")
    return colour.SDS_ILLUMINANTS[illuminant]


def _cmfs(observer: str):
    """The observer's CMFs on colour-science's default shape (360-780 nm, 1 nm), as
    ``colour.sd_to_XYZ`` takes them when called without ``cmfs``."""
    with _quiet():
        cmfs, _ = handle_spectral_arguments(cmfs_default=observer, issue_runtime_warnings=False)
    return cmfs


#: the illuminant SDs given as objects, by their cache key: rebuilt from values alone, an SD lost
#: its own interpolator (FL11's linear one became Sprague: Y 0.1 % off colour-science's)
_ILLUMINANT_SDS: dict = {}


def _illuminant_key(illuminant: Any):
    sd = illuminant_sd(illuminant)
    if isinstance(illuminant, str):
        return ("name", sd.name)
    key = ("sd", tuple(sd.wavelengths.tolist()), tuple(sd.values.tolist()),
           *(repr(x) for x in (sd.interpolator, sd.interpolator_kwargs, sd.extrapolator, sd.extrapolator_kwargs)))
    if key not in _ILLUMINANT_SDS:
        if len(_ILLUMINANT_SDS) >= 64:               # (as many as the matrix cache keeps)
            _ILLUMINANT_SDS.clear()
            _weighting_matrix_cached.cache_clear()
        _ILLUMINANT_SDS[key] = sd.copy()
    return key


@functools.lru_cache(maxsize=64)
def _weighting_matrix_cached(wl: tuple, illum_key: tuple, observer: str, method: str) -> np.ndarray:
    wavelengths = np.array(wl)
    if illum_key[0] == "name":
        illum = colour.SDS_ILLUMINANTS[illum_key[1]]
    else:
        illum = _ILLUMINANT_SDS[illum_key]
    cmfs = _cmfs(observer)
    rows = np.empty((len(wavelengths), 3))
    with _quiet(), colour.domain_range_scale("1"):
        for i, unit in enumerate(np.eye(len(wavelengths))):  # once per grid, not per spectrum
            rows[i] = colour.sd_to_XYZ(colour.SpectralDistribution(unit, wavelengths),
                                       cmfs=cmfs, illuminant=illum, method=method)
    rows.setflags(write=False)
    return rows


def _resolve_method(wl: np.ndarray, method: str) -> str:
    if method != "auto":
        return method
    steps = np.diff(wl)
    uniform = np.allclose(steps, steps[0], rtol=0.0, atol=1e-9 * max(1.0, float(wl[-1])))
    if uniform and any(abs(steps[0] - s) < 1e-9 for s in _ASTM_INTERVALS):
        return "ASTM E308"
    return "Integration"


def weighting_matrix(wavelength_nm: Any, illuminant: Any = "D65",
                     observer: str = DEFAULT_OBSERVER, method: str = "auto") -> np.ndarray:
    """Tristimulus weighting matrix ``W`` [N x 3] of a wavelength grid: ``XYZ = values @ W``.

    Row ``i`` is ``colour.sd_to_XYZ`` (scale 1) of the unit spectrum that is 1 at
    ``wavelength_nm[i]`` and 0 elsewhere. colour-science's integration is linear in the
    spectrum (its interpolation, ASTM E308 tables and extrapolation are all linear), so
    ``values @ W == colour.sd_to_XYZ(SpectralDistribution(values, wavelength_nm), ...)`` for
    every spectrum on this grid; ``W.sum(axis=0)`` is the perfect reflector's XYZ (Y = 1).

    The observer's colour matching functions are taken on colour-science's default shape,
    360-780 nm at 1 nm (``colour.SPECTRAL_SHAPE_DEFAULT``), as ``colour.sd_to_XYZ`` takes them
    when called without ``cmfs``: samples outside 360-780 nm do not count, and a grid that does
    not reach 360 or 780 nm is extended with its end values (colour-science's constant
    extrapolation), so a flat spectrum stays flat.

    Parameters
    ----------
    wavelength_nm : array_like, shape (N,)
        Strictly increasing sample wavelengths [nm].
    illuminant : str or colour.SpectralDistribution
        See :func:`illuminant_sd`. Default ``"D65"``.
    observer : str
        A colour-science standard observer. Default the CIE 1931 2 degree observer.
    method : {"auto", "ASTM E308", "Integration"}
        colour-science's ``sd_to_XYZ`` method. ``"auto"``: ASTM E308 on uniform grids of 1, 5,
        10 or 20 nm (the intervals that practice defines; at 1 and 5 nm it is plain
        integration), ``"Integration"`` otherwise (the spectrum interpolated to 1 nm: Sprague
        on uniform grids, cubic spline on irregular ones, CIE 167:2005).

    Returns
    -------
    numpy.ndarray, shape (N, 3), read-only
        Cached per (grid, illuminant, observer, method).
    """
    wl = _grid(wavelength_nm)
    observer = _observer(observer)
    seen = _cmfs(observer).wavelengths
    if wl[-1] <= seen[0] or wl[0] >= seen[-1]:          # (an IndexError deep in colour-science)
        raise ValueError(f"wavelength_nm spans {wl[0]:g}-{wl[-1]:g} nm, outside what the observer sees "
                         f"({seen[0]:g}-{seen[-1]:g} nm): such a spectrum has no colour")
    requested = _method(method)
    resolved = _resolve_method(wl, requested)
    key = _illuminant_key(illuminant)
    try:
        return _weighting_matrix_cached(tuple(wl.tolist()), key, observer, resolved)
    except (ValueError, TypeError, AssertionError) as e:
        # colour-science 0.4 cannot interpolate some grids (e.g. the band centres 382.5, 387.5,
        # ... nm of 5-nm bands): with method "auto", integrate their linear interpolation on
        # whole nanometres; an explicitly requested method is not substituted
        grid = np.arange(math.ceil(wl[0]), math.floor(wl[-1]) + 1.0, 1.0)
        if grid.size < 2 or requested != "auto":
            raise ValueError(f"wavelength_nm: colour-science cannot integrate on this grid "
                             f"({wl[0]:g}..{wl[-1]:g} nm, {wl.size} samples, method {resolved!r}): {e}"
                             ) from e
        fine = _weighting_matrix_cached(tuple(grid.tolist()), key, observer, _resolve_method(grid, requested))
        return interpolation_matrix(grid, wl).T @ fine


def _colour_integrates(wl: np.ndarray) -> bool:
    """Whether colour-science's "Integration" takes this grid (else :func:`weighting_matrix`
    integrates its linear interpolation on whole nanometres)."""
    try:
        _weighting_matrix_cached(tuple(wl.tolist()), _illuminant_key("D65"), DEFAULT_OBSERVER, "Integration")
    except (ValueError, TypeError, AssertionError):
        return False
    return True


def integrable_sd(wavelength_nm: Any, values: Any, name: str = "calidea_mi spectrum"
                  ) -> colour.SpectralDistribution:
    """One spectrum as a ``colour.SpectralDistribution`` that ``colour.sd_to_XYZ`` integrates as
    it is (its default method, ASTM E308, takes only 1, 5, 10 or 20 nm grids), with the XYZ
    that :func:`spectrum_to_XYZ` (method ``"auto"``) gives for the same samples.

    - A uniform grid of whole nanometres 1, 5, 10 or 20 nm apart: the samples as they are.
    - A grid 1, 5, 10 or 20 nm apart off whole nanometres (the centres 382.5, 387.5, ... of
      5-nm bins, which colour-science cannot integrate): linearly interpolated onto whole
      nanometres from ``ceil(first)`` to ``floor(last)``, as :func:`weighting_matrix` does.
    - Any other grid: interpolated onto those whole nanometres by colour-science's own
      interpolator (Sprague on uniform grids, cubic spline on irregular ones), as its
      ``"Integration"`` method does; the XYZ agree exactly when the grid starts and ends on
      whole nanometres. A grid colour-science cannot integrate (the centres of 25-nm bins):
      linearly, as :func:`weighting_matrix` then does (the two had differed by 6 % in Z).

    The illuminant is not part of the SD: colour-science's default is E (equal energy),
    calidea_mi's D65; pass ``illuminant=colour.SDS_ILLUMINANTS["D65"]`` for the same XYZ.
    """
    wl = _grid(wavelength_nm)
    v = np.asarray(_spectra(values, wl.size), dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"values must be one spectrum of shape ({wl.size},), got {v.shape}")
    astm = _resolve_method(wl, "auto") == "ASTM E308"
    if astm and np.all(wl == np.round(wl)):
        return colour.SpectralDistribution(v, wl, name=name)
    grid = np.arange(math.ceil(wl[0]), math.floor(wl[-1]) + 1.0, 1.0)
    if grid.size < 2:
        raise ValueError(f"wavelength_nm {wl[0]:g}..{wl[-1]:g} nm spans less than 2 whole nanometres")
    if not astm and _colour_integrates(wl):  # as weighting_matrix: colour-science's own interpolator
        with _quiet():
            sd = colour.SpectralDistribution(v, wl, name=name).interpolate(
                colour.SpectralShape(grid[0], grid[-1], 1.0))
        return sd
    return colour.SpectralDistribution(np.interp(grid, wl, v), grid, name=name)


def spectrum_to_XYZ(wavelength_nm: Any, values: Any, illuminant: Any = "D65",
                    observer: str = DEFAULT_OBSERVER, method: str = "auto") -> np.ndarray:
    """CIE XYZ [scale 1: Y = 1 for the perfect reflector] of one or many spectra.

    Parameters
    ----------
    wavelength_nm : array_like, shape (N,)
        Sample wavelengths [nm], strictly increasing.
    values : array_like, shape (..., N)
        Reflectance factors [1] (or radiances relative to a unit emitter), wavelengths on the
        last axis; e.g. a spectral image ``(H, W, N)``.
    illuminant, observer, method
        See :func:`weighting_matrix`.

    Returns
    -------
    numpy.ndarray, shape (..., 3), float64
        Equal to ``colour.sd_to_XYZ(...) / 100`` spectrum by spectrum, computed as one matrix
        product with :func:`weighting_matrix` (no Python loop over spectra).
    """
    W = weighting_matrix(wavelength_nm, illuminant, observer, method)
    v = _spectra(values, W.shape[0])
    flat = v.reshape(-1, W.shape[0])
    out = np.empty((flat.shape[0], 3))
    for start in range(0, flat.shape[0], _CHUNK):
        out[start:start + _CHUNK] = flat[start:start + _CHUNK] @ W
    return out.reshape(v.shape[:-1] + (3,))


def white_point(illuminant: Any = "D65", observer: str = DEFAULT_OBSERVER,
                wavelength_nm: Any = None, method: str = "auto") -> np.ndarray:
    """XYZ [scale 1] of the perfect reflecting diffuser under ``illuminant`` (Y = 1).

    On ``wavelength_nm`` (the grid of the spectra at hand) if given, else on colour-science's
    own 1 nm grid of the observer. Returns shape (3,).
    """
    observer = _observer(observer)
    if wavelength_nm is not None:
        return weighting_matrix(wavelength_nm, illuminant, observer, method).sum(axis=0)
    cmfs = _cmfs(observer)
    ones = colour.SpectralDistribution(np.ones(len(cmfs.wavelengths)), cmfs.wavelengths)
    with _quiet(), colour.domain_range_scale("1"):
        return np.asarray(colour.sd_to_XYZ(ones, cmfs=cmfs, illuminant=illuminant_sd(illuminant)))


def XYZ_to_xy(XYZ: Any) -> np.ndarray:
    """CIE xy chromaticity of XYZ (``colour.XYZ_to_xy``); shape (..., 3) -> (..., 2).

    A black stimulus (X + Y + Z = 0) gives (0, 0), as colour-science returns it.
    """
    XYZ = _spectra(XYZ, 3, "XYZ")
    with _quiet():
        return np.asarray(colour.XYZ_to_xy(XYZ))


def spectrum_to_xy(wavelength_nm: Any, values: Any, illuminant: Any = "D65",
                   observer: str = DEFAULT_OBSERVER, method: str = "auto") -> np.ndarray:
    """CIE xy chromaticity of one or many spectra; shape (..., N) -> (..., 2)."""
    return XYZ_to_xy(spectrum_to_XYZ(wavelength_nm, values, illuminant, observer, method))


# --------------------------------------------------------------------------------------------
# sRGB
# --------------------------------------------------------------------------------------------

def srgb_encode(linear: Any) -> np.ndarray:
    """sRGB transfer function (IEC 61966-2-1), ``colour.cctf_encoding(..., "sRGB")``."""
    with _quiet(), colour.domain_range_scale("reference"):
        return np.asarray(colour.cctf_encoding(np.asarray(linear, dtype=np.float64),
                                               function="sRGB"))


def srgb_decode(encoded: Any) -> np.ndarray:
    """Inverse sRGB transfer function, ``colour.cctf_decoding(..., "sRGB")``."""
    with _quiet(), colour.domain_range_scale("reference"):
        return np.asarray(colour.cctf_decoding(np.asarray(encoded, dtype=np.float64),
                                               function="sRGB"))


def XYZ_to_srgb(XYZ: Any, white_xy: Any = SRGB_WHITE_XY, encoded: bool = False,
                chromatic_adaptation: str | None = "CAT02", clip: bool = False) -> np.ndarray:
    """sRGB of XYZ [scale 1] through ``colour.XYZ_to_sRGB``.

    Parameters
    ----------
    XYZ : array_like, shape (..., 3)
    white_xy : array_like, shape (2,)
        Chromaticity of the scene white (the illuminant the XYZ were computed under); it is
        adapted to sRGB's D65 with ``chromatic_adaptation`` so that it displays as white.
    encoded : bool
        False: linear sRGB (for EXR); True: sRGB transfer function applied (for PNG).
    chromatic_adaptation : str or None
        colour-science's transform name ("CAT02", "Bradford", "Von Kries", ...); None: none.
    clip : bool
        Clip the result to [0, 1].

    Returns
    -------
    numpy.ndarray, shape (..., 3)
        Out-of-gamut colours have components < 0 or > 1 unless ``clip``.
    """
    from .validate import boolean
    encoded, clip = boolean("encoded", encoded), boolean("clip", clip)
    XYZ = _spectra(XYZ, 3, "XYZ")
    white = np.asarray(white_xy, dtype=np.float64)
    if white.shape != (2,) or not np.isfinite(white).all():
        raise ValueError(f"white_xy must be a finite chromaticity pair (x, y), got {white_xy!r}")
    with _quiet(), colour.domain_range_scale("reference"):
        rgb = np.asarray(colour.XYZ_to_sRGB(XYZ, illuminant=white,
                                            chromatic_adaptation_transform=chromatic_adaptation,
                                            apply_cctf_encoding=False))
    if clip:
        rgb = np.clip(rgb, 0.0, 1.0)
    return srgb_encode(rgb) if encoded else rgb


def spectrum_to_srgb(wavelength_nm: Any, values: Any, illuminant: Any = "D65",
                     observer: str = DEFAULT_OBSERVER, encoded: bool = False,
                     chromatic_adaptation: str | None = "CAT02", clip: bool = False,
                     method: str = "auto") -> np.ndarray:
    """sRGB of one or many spectra; shape (..., N) -> (..., 3).

    The XYZ under ``illuminant`` (:func:`spectrum_to_XYZ`) are adapted from the white of that
    illuminant on the same grid (:func:`white_point`) to sRGB's D65, so the perfect reflector
    gives (1, 1, 1) and a flat reflectance ``r`` gives (r, r, r) in linear sRGB. Other
    parameters as in :func:`XYZ_to_srgb`.
    """
    from .validate import boolean
    encoded, clip = boolean("encoded", encoded), boolean("clip", clip)
    XYZ = spectrum_to_XYZ(wavelength_nm, values, illuminant, observer, method)
    white = white_point(illuminant, observer, wavelength_nm, method)
    white_xy = white[:2] / white.sum()
    return XYZ_to_srgb(XYZ, white_xy, encoded=encoded,
                       chromatic_adaptation=chromatic_adaptation, clip=clip)


# --------------------------------------------------------------------------------------------
# dominant wavelength
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DominantWavelength:
    """Dominant (or complementary) wavelength of stimuli relative to a white.

    Attributes
    ----------
    wavelength_nm : float or numpy.ndarray
        Dominant wavelength [nm]; for purples (``complementary``) the complementary wavelength
        [nm], positive. NaN for a stimulus at the white point. colour-science finds it on the
        observer's 1 nm spectral locus, so it is an integer number of nm.
    complementary : bool or numpy.ndarray
        True where the line white -> stimulus meets the line of purples.
    excitation_purity : float or numpy.ndarray
        ``colour.excitation_purity`` [1]: 0 at the white, 1 on the spectral locus.
    xy : numpy.ndarray, shape (..., 2)
        Chromaticity of the stimuli.
    white_xy : numpy.ndarray, shape (2,)
        Chromaticity of the white (the illuminant on the spectra's grid).
    """

    wavelength_nm: Any
    complementary: Any
    excitation_purity: Any
    xy: np.ndarray
    white_xy: np.ndarray


def _dominant_from_xy(xy: np.ndarray, white_xy: np.ndarray, observer: str, black=False) -> DominantWavelength:
    """``black`` (bool or array like xy's leading shape): no light, so no hue: NaN wavelength and
    purity (colour-science's xy (0, 0) for black gave 477 nm at purity 1.48, above the locus)."""
    cmfs = MSDS_CMFS_STANDARD_OBSERVER[observer]
    with _quiet():
        wl, _, _ = colour.dominant_wavelength(xy, white_xy, cmfs)
        purity = np.asarray(colour.excitation_purity(xy, white_xy, cmfs), dtype=np.float64)
    wl = np.asarray(wl, dtype=np.float64)
    at_white = np.all(np.abs(xy - white_xy) < 1e-12, axis=-1)
    comp = (wl < 0) & ~at_white & ~np.asarray(black)
    wl = np.where(at_white | black, np.nan, np.abs(wl))
    purity = np.where(black, np.nan, np.where(at_white, 0.0, purity))
    if xy.ndim == 1:
        return DominantWavelength(float(wl), bool(comp), float(purity), xy, white_xy)
    return DominantWavelength(wl, comp, purity, xy, white_xy)


def dominant_wavelength(wavelength_nm: Any, values: Any, illuminant: Any = "D65",
                        observer: str = DEFAULT_OBSERVER, method: str = "auto"
                        ) -> DominantWavelength:
    """Dominant wavelength, excitation purity and complementary flag of spectra.

    ``colour.dominant_wavelength`` and ``colour.excitation_purity`` of the spectra's xy
    (under ``illuminant``) relative to the white of ``illuminant`` on the same grid
    (CIE 15:2004 definitions). ``values`` of shape (N,) give scalars, (..., N) arrays. A black
    spectrum has no dominant wavelength: NaN (and NaN purity).
    """
    observer = _observer(observer)
    XYZ = spectrum_to_XYZ(wavelength_nm, values, illuminant, observer, method)
    white = white_point(illuminant, observer, wavelength_nm, method)
    return _dominant_from_xy(XYZ_to_xy(XYZ), white[:2] / white.sum(), observer, black=XYZ.sum(axis=-1) <= 0)


# --------------------------------------------------------------------------------------------
# ISCC-NBS colour names
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class IsccNbsCategory:
    """One ISCC-NBS colour-name block (Kelly & Judd 1976).

    Attributes
    ----------
    number : int
        Centroid number 1..267.
    name : str
        Level-3 name, with modifier: "vivid yellow green", "brilliant bluish green", ...
    hue_name : str
        Level-2 name (29 names): "yellow green", "bluish green", "greenish blue", ...
    basic_name : str
        Level-1 name (13 names): "yellow green", "green", "blue", ...
    """

    number: int
    name: str
    hue_name: str
    basic_name: str

    def __str__(self) -> str:
        return self.name


@dataclass(frozen=True)
class IsccNbsName:
    """The ISCC-NBS name of a reflectance spectrum, with how it was found.

    Attributes
    ----------
    name, hue_name, basic_name, number
        As in :class:`IsccNbsCategory` (level 3, level 2, level 1, centroid number).
    method : str
        ``"munsell"``: the colour's own Munsell renotation looked up in the ISCC-NBS charts.
        ``"dominant_wavelength"``: the colour lies outside colour-science's Munsell renotation
        gamut (very saturated), named by its dominant wavelength (see :func:`iscc_nbs_name`).
    munsell : str or None
        Munsell notation of the colour (method ``"munsell"``), else None.
    munsell_gamut_limit : str or None
        Method ``"dominant_wavelength"``: Munsell notation of the most saturated colour of the
        same dominant wavelength and luminance factor that the renotation covers; else None.
    dominant_wavelength_nm : float
        Relative to illuminant C (x, y = 0.31006, 0.31616) [nm]; the complementary wavelength
        for purples; NaN for a neutral.
    complementary : bool
    excitation_purity : float
        Relative to illuminant C [1].
    xyY : tuple of float
        CIE 1931 xy and luminance factor Y [scale 1] under illuminant C.
    """

    name: str
    hue_name: str
    basic_name: str
    number: int
    method: str
    munsell: str | None
    munsell_gamut_limit: str | None
    dominant_wavelength_nm: float
    complementary: bool
    excitation_purity: float
    xyY: tuple

    def __str__(self) -> str:
        return self.name


@functools.lru_cache(maxsize=1)
def _iscc_nbs_table():
    text = resources.files("calidea_mi").joinpath("data/iscc_nbs.json").read_text(encoding="utf-8")
    data = json.loads(text)
    cats = {row[0]: IsccNbsCategory(row[0], row[1], row[3], row[5]) for row in data["names"]}
    inf = math.inf
    blocks = np.array([[inf if x is None else float(x) for x in row] for row in data["blocks"]])
    return cats, blocks


def _astm_hue(hue: float, code: float) -> float:
    h = float(_munsell.hue_to_ASTM_hue(np.array([hue, code])))
    return h + 100.0 if h < 1.0 else h


def _blocks_at(astm_hue: float, value: float) -> np.ndarray:
    _, B = _iscc_nbs_table()
    value = min(max(value, 0.0), 10.0)
    return B[(B[:, 0] <= astm_hue) & (astm_hue < B[:, 1]) & (B[:, 2] <= value) & (value < B[:, 3])]


def _lookup(astm_hue: float, value: float, chroma: float) -> IsccNbsCategory:
    cats, _ = _iscc_nbs_table()
    row = _blocks_at(astm_hue, value)
    if math.isinf(chroma):  # beyond the renotation: the outermost block at this hue and value
        hits = row[np.argmax(row[:, 4])][None] if len(row) else row
    else:
        hits = row[(row[:, 4] <= chroma) & (chroma < row[:, 5])]
    if len(hits) != 1:  # the blocks tile hue [1, 101) x value [0, inf) x chroma [0, inf)
        raise RuntimeError(f"ISCC-NBS table: {len(hits)} blocks at H={astm_hue} V={value} "
                           f"C={chroma}")
    return cats[int(hits[0, 6])]


def _spec_to_category(spec: np.ndarray, chroma: float | None = None) -> IsccNbsCategory:
    hue, value, c, code = (float(x) for x in spec)
    if chroma is not None:
        c = chroma
    if math.isnan(hue) or math.isnan(code) or (not math.isinf(c) and c <= 0.0):
        return _lookup(50.0, value, 0.0)  # neutral: the N blocks do not depend on hue
    return _lookup(_astm_hue(hue, code), value, c)


def iscc_nbs_category(munsell: Any) -> IsccNbsCategory:
    """The ISCC-NBS block containing a Munsell colour.

    Parameters
    ----------
    munsell : str or array_like
        Munsell notation (``"5GY 7.5/14.5"``, ``"N 5.5/"``) or colour-science specification
        ``[hue, value, chroma, code]``.

    Returns
    -------
    IsccNbsCategory
        Blocks are half-open ``[min, max)`` in hue, value and chroma (the charts name every
        block touching a boundary point; this picks the one above/clockwise).
    """
    if isinstance(munsell, str):
        text = munsell.strip()
        if text.upper().startswith("N") and " " in text:
            text = text.replace(" ", "", 1)
        try:
            spec = _munsell.munsell_colour_to_munsell_specification(text)
        except (ValueError, AssertionError, KeyError) as e:
            raise ValueError(f"munsell: cannot parse {munsell!r} as a Munsell notation: "
                             f"{e}") from None
    else:
        spec = np.asarray(munsell, dtype=np.float64)
        if spec.shape != (4,):
            raise ValueError(f"munsell must be a notation string or [hue, value, chroma, code], "
                             f"got {munsell!r}")
    spec = np.asarray(spec, dtype=np.float64)
    if not (0.0 <= spec[1] <= 10.5):
        raise ValueError(f"munsell value must be in [0, 10], got {spec[1]!r} in {munsell!r}")
    return _spec_to_category(spec)


def _try_munsell(xyY: np.ndarray) -> np.ndarray | None:
    try:
        with _quiet(), colour.domain_range_scale("reference"):
            spec = np.asarray(_munsell.xyY_to_munsell_specification(xyY), dtype=np.float64)
    except (ValueError, RuntimeError, AssertionError, ZeroDivisionError, IndexError):
        return None
    if not np.isfinite(spec[1]) or (np.isnan(spec[0]) != np.isnan(spec[2]) and spec[2] > 0):
        return None
    return spec


def _notation(spec: np.ndarray) -> str:
    with _quiet():
        return str(_munsell.munsell_specification_to_munsell_colour(spec, 1, 1, 1))


#: Bisection steps of the dominant-wavelength fallback (purity resolution 2**-7).
_FALLBACK_STEPS = 7


def _gamut_limit(xy: np.ndarray, Y: float, white: np.ndarray, dominant_nm: float) -> np.ndarray:
    """Munsell specification of the most saturated colour between ``white`` and ``xy`` (same
    Y) that the renotation covers: bisection on the excitation purity."""
    lo, hi, lo_spec = 0.0, 1.0, None
    for _ in range(_FALLBACK_STEPS):
        t = 0.5 * (lo + hi)
        trial = _try_munsell(np.array([*(white + t * (xy - white)), Y]))
        if trial is None:
            hi = t
        else:
            lo, lo_spec = t, trial
    if lo_spec is None:
        lo_spec = _try_munsell(np.array([*white, Y]))
    if lo_spec is None:
        raise ValueError(f"values: no Munsell colour found along the dominant wavelength "
                         f"{dominant_nm} nm at Y = {Y:.4g}")
    return lo_spec


def _object_colour_XYZ(wavelength_nm: Any, values: Any, method: str) -> np.ndarray:
    """XYZ [scale 1] of one reflectance spectrum under illuminant C (CIE 1931 2 degree), the
    conditions of the Munsell renotation; refuses a batch and Y > 1 (not an object colour)."""
    wl = _grid(wavelength_nm)
    v = _spectra(values, wl.size)
    if v.ndim != 1:
        raise ValueError(f"values must be one spectrum of shape ({wl.size},), got {v.shape}; "
                         f"name spectra one at a time")
    XYZ = spectrum_to_XYZ(wl, v, "C", DEFAULT_OBSERVER, method)
    Y = float(XYZ[1])
    if Y > 1.0 + 1e-9:
        raise ValueError(f"values: luminance factor Y = {Y:.4g} under illuminant C exceeds 1; "
                         f"ISCC-NBS names object colours (reflectance factors <= 1): scale the "
                         f"spectrum")
    return XYZ


def _category_of_xyY(xyY: np.ndarray, munsell_white: np.ndarray, dominant_nm: float
                     ) -> tuple[IsccNbsCategory, str, np.ndarray | None, str | None]:
    """The ISCC-NBS block of a colour (xy, Y under illuminant C): through its own Munsell
    renotation, or, beyond the renotation's gamut, through the gamut limit along its dominant
    wavelength (:func:`_gamut_limit`) with the chroma unbounded.

    Returns ``(category, method, Munsell specification or None, gamut-limit notation or None)``,
    ``method`` as in :class:`IsccNbsName`.
    """
    xy, Y = xyY[:2], float(xyY[2])
    spec = _try_munsell(xyY) if Y > 0 else np.array([np.nan, 0.0, np.nan, np.nan])
    if spec is not None:
        return _spec_to_category(spec), "munsell", spec, None
    lo_spec = _gamut_limit(xy, Y, munsell_white, dominant_nm)
    # a neutral limit (hue NaN: only the white converted) gets its N block from _spec_to_category
    return (_spec_to_category(lo_spec, chroma=math.inf), "dominant_wavelength", None,
            _notation(lo_spec))


def iscc_nbs_name(wavelength_nm: Any, values: Any, method: str = "auto") -> IsccNbsName:
    """ISCC-NBS colour name of one reflectance spectrum, as the paper names its bands.

    Method
    ------
    1. XYZ of the reflectance under CIE illuminant C with the CIE 1931 2 degree observer
       (:func:`spectrum_to_XYZ`): the conditions of the Munsell renotation (Newhall, Nickerson
       and Judd, JOSA 33, 385 (1943)) on which the ISCC-NBS system is built.
    2. Munsell hue, value, chroma through colour-science
       (``colour.notation.munsell.xyY_to_munsell_specification``, ASTM D1535).
    3. The ISCC-NBS colour-name block containing that Munsell colour (:func:`iscc_nbs_category`):
       the 267 blocks of the colour-name charts of Kelly & Judd, NBS Special Publication 440
       (1976), pp. 16-31, shipped as ``calidea_mi/data/iscc_nbs.json`` (hue ranges over the
       Munsell hue circle x value x chroma; source, licence and checks inside). Level 3 is the
       name with its modifier ("vivid yellow green"), level 2 the hue name ("yellow green",
       "bluish green", ...), level 1 the basic name.

    Fallback (``method == "dominant_wavelength"``): very saturated spectra (narrow bands, as a
    Bragg mirror gives) often lie beyond the renotation data, and step 2 fails. The colour is
    then named by its dominant wavelength: keeping the luminance factor Y and the dominant
    wavelength relative to illuminant C, the chromaticity is moved towards the white of
    illuminant C (bisection on the excitation purity) to the most saturated colour that the
    renotation covers; its Munsell hue and value, with the chroma taken beyond the gamut
    (unbounded), select the block (the outermost, most saturated one at that hue and value).
    ``munsell_gamut_limit`` reports the colour used.

    Parameters
    ----------
    wavelength_nm : array_like, shape (N,)
        Sample wavelengths [nm].
    values : array_like, shape (N,)
        Reflectance factors [1] in [0, 1] (an object colour: luminance factor Y <= 1).
    method : {"auto", "ASTM E308", "Integration"}
        Tristimulus integration, as in :func:`weighting_matrix`.

    Returns
    -------
    IsccNbsName
        ``str(result)`` is the level-3 name.

    Notes
    -----
    One spectrum per call (a Munsell conversion costs ~0.2 s, a fallback ~1-2 s); not meant
    for every pixel of an image.
    """
    XYZ = _object_colour_XYZ(wavelength_nm, values, method)
    Y = float(XYZ[1])
    # the renotation's neutral (the white of every purity here): illuminant C, (0.31006, 0.31616)
    munsell_white = np.asarray(colour.CCS_ILLUMINANTS[DEFAULT_OBSERVER]["C"], dtype=np.float64)
    s = float(XYZ.sum())
    xy = XYZ[:2] / s if s > 0 else munsell_white.copy()
    dom = _dominant_from_xy(xy, munsell_white, DEFAULT_OBSERVER)
    xyY = np.array([xy[0], xy[1], max(Y, 0.0)])
    cat, used, spec, limit = _category_of_xyY(xyY, munsell_white, dom.wavelength_nm)
    return IsccNbsName(
        name=cat.name, hue_name=cat.hue_name, basic_name=cat.basic_name, number=cat.number,
        method=used, munsell=None if spec is None else _notation(spec),
        munsell_gamut_limit=limit, dominant_wavelength_nm=float(dom.wavelength_nm),
        complementary=bool(dom.complementary), excitation_purity=float(dom.excitation_purity),
        xyY=tuple(float(x) for x in xyY))
