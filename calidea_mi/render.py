"""Rendering API: a Mitsuba XML scene (bundled or yours) to linear sRGB and spectral images.

>>> import tempfile
>>> from pathlib import Path
>>> import calidea_mi.render as cr
>>> result = cr.render_scene("microscope", spp=1, params={"width": 8, "height": 8}, progress=False)
>>> result.rgb.shape, result.spectral.shape          # 41 bands of 10 nm, 380 .. 780 nm
((8, 8, 3), (8, 8, 41))
>>> with tempfile.TemporaryDirectory() as tmp:
...     written = result.save(Path(tmp) / "microscope.exr", png=Path(tmp) / "microscope.png",
...                           spectral_exr=Path(tmp) / "microscope_bands.exr")
...     sorted(path.name for path in written.values())
['microscope.exr', 'microscope.png', 'microscope_bands.exr']

How colour is made (the choice, and why)
----------------------------------------
In a spectral variant (the default, ``llvm_ad_spectral``) the scene's film is replaced by a
Mitsuba ``specfilm`` of narrow box bands (default :data:`DEFAULT_BANDS_NM`: 41 bands of 10 nm
centred on 380, 390, ..., 780 nm, float32). Each band channel is the integral of the radiance
over the band; divided by the band's width it is the band mean. With the bundled scenes' emitters
of *uniform* spectral radiance 1, that mean is the reflection factor of what the pixel sees (1 =
a perfect mirror reflecting the light). The linear sRGB image is then computed from those spectra
by :func:`calidea_mi.color.spectrum_to_srgb` (colour-science: CIE 1931 2 degree observer, the
spectra viewed under D65 and adapted to sRGB's D65 white with CAT02), so a perfect white
reflector is exactly (1, 1, 1) and the colours are those of the stack seen under daylight.

Mitsuba's own ``hdrfilm`` in a spectral variant would instead show the equal-energy light itself
(a perfect reflector of a uniform emitter comes out pinkish, (1.2, 0.95, 0.91)), and its RGB
cannot give a spectral cube; so the XML files keep an ``hdrfilm`` (for ``mi.load_file`` users)
and this module swaps it. A scene whose first sensor already has a ``specfilm`` (e.g.
``flat_multilayer.xml``) keeps its bands unless ``spectral_bands`` is given.

Other variants: in RGB variants (``llvm_ad_rgb``) the scene's own film is rendered and its
linear sRGB kept (the ``multilayer`` plugin integrates its spectrum over each channel there); no
spectral cube. Mono variants give a grey image. Polarized variants
(``llvm_ad_spectral_polarized``, ``polarized=True``) track Stokes vectors through the multilayer's
Mueller matrices; the film records the intensity S0, and :attr:`RenderResult.stokes` has S0..S3
per band (S1..S3 from three more renders of the same paths, see there).

Progress and passes
-------------------
The image is rendered in passes of at most :data:`PASS_PATHS` camera paths (whole samples per
pixel), each with its own seed, merged exactly (weighted by their spp), and Mitsuba's logger
shows a progress bar (``mi.logger().log_progress``, the channel Mitsuba's own progress reporter
writes to) after each pass. Kernels are compiled by the first pass and reused.

Scene parameters
----------------
The bundled scenes declare ``<default>`` parameters (``spp``, ``width``, ``height``, angles,
sizes); ``params`` overrides them exactly as ``mi.load_file(path, **params)`` does. An unknown
key is refused with the list of the scene's parameters (:func:`scene_defaults`).
"""
from __future__ import annotations

import json
import math
import numbers
import re
import time
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .spectral import MITSUBA_RANGE_NM, band_grid
from .variants import is_spectral

__all__ = ["DEFAULT_BANDS_NM", "DEFAULT_VARIANT", "PASS_PATHS", "RenderResult", "band_grid",
           "bands_to_srgb", "render_scene", "scene_defaults", "resolve_variant"]

#: The default variant (spectral, LLVM).
DEFAULT_VARIANT = "llvm_ad_spectral"
#: Default spectral bands (start, stop, step) [nm]: band centres start..stop, each step wide.
DEFAULT_BANDS_NM = (380.0, 780.0, 10.0)
#: Most camera paths (pixels x spp) per pass.
PASS_PATHS = 1 << 21


# --------------------------------------------------------------------------------------------
# result
# --------------------------------------------------------------------------------------------

@dataclass
class RenderResult:
    """A rendered image.

    Attributes
    ----------
    rgb : numpy.ndarray, shape (H, W, 3), float32
        Linear sRGB (D65 white; a perfect reflector of the unit light is (1, 1, 1)). Saturated
        colours may have components < 0 (outside the sRGB gamut); they are kept.
    spectral : numpy.ndarray, shape (H, W, N), float32, or None
        Band means of the radiance [relative to a unit-radiance emitter: a reflection factor],
        spectral variants only.
    wavelength_nm : numpy.ndarray, shape (N,), or None
        Band centres [nm] (SRF centroids for a scene's own specfilm bands).
    band_width_nm : numpy.ndarray, shape (N,), or None
        Band widths [nm] (integral of each band's SRF).
    stokes : numpy.ndarray, shape (4, H, W, N), float32, or None
        Polarized spectral variants: the Stokes vector S0..S3 of each band mean (``stokes[0]``
        is ``spectral``), in the sensor's frame as Mitsuba's ``stokes`` integrator gives it
        (reference axis the image's horizontal: S1 > 0 is horizontal linear polarization;
        S3 > 0 right circular, Chipman et al.). Mitsuba's own ``stokes`` integrator only
        gives RGB per component (and its AOVs cannot go to a ``specfilm``), so each of S1,
        S2, S3 is one more render of the same paths (same seeds) whose film records that
        component: 4x the render time.
    metadata : dict
        scene, variant, spp, seed, passes, width, height, params, bands_nm, film, rgb_from,
        load_s (XML to scene), render_s (the passes), wall_s (everything) [s], software.
    """

    rgb: np.ndarray
    spectral: np.ndarray | None = None
    wavelength_nm: np.ndarray | None = None
    band_width_nm: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)
    stokes: np.ndarray | None = None

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    def exr_attributes(self) -> dict:
        """The metadata as EXR header attributes (``calidea.*``: str, int, float, vectors)."""
        m = self.metadata
        attrs = {
            "calidea.scene": str(m.get("scene", "")),
            "calidea.variant": str(m.get("variant", "")),
            "calidea.spp": int(m.get("spp", 0)),
            "calidea.seed": int(m.get("seed", 0)),
            "calidea.passes": int(m.get("passes", 1)),
            "calidea.params": json.dumps(m.get("params", {}), sort_keys=True),
            "calidea.film": str(m.get("film", "")),
            "calidea.rgb_from": str(m.get("rgb_from", "")),
            "calidea.wall_s": float(m.get("wall_s", 0.0)),
            "calidea.software": str(m.get("software", "")),
        }
        if self.wavelength_nm is not None:
            attrs["calidea.spectral_quantity"] = ("band mean of the radiance relative to a "
                                                  "unit-radiance emitter (reflection factor)")
        if self.stokes is not None:
            attrs["calidea.stokes_frame"] = ("sensor frame: reference axis the image's "
                                             "horizontal (S1 > 0 horizontal), as Mitsuba's "
                                             "stokes integrator")
        if m.get("bands_nm") is not None:
            attrs["calidea.bands_nm"] = [float(x) for x in m["bands_nm"]]
        return attrs

    def save(self, path_exr, spectral_exr=None, png=None, exposure_stops: float = 0.0,
             tonemap: str = "clip") -> dict:
        """Write the image files, each atomically; the paths are checked before any is written
        (:func:`calidea_mi.files.check_outputs`: writable, not a folder, not the same file).

        Parameters
        ----------
        path_exr : str or pathlib.Path or None
            Linear float32 sRGB EXR (channels R, G, B; sRGB ``chromaticities``; metadata as
            ``calidea.*`` attributes).
        spectral_exr : str or pathlib.Path, optional
            Multichannel spectral EXR (:func:`calidea_mi.io.write_spectral_exr`, Fichet et al.
            layout), plus R, G, B. The band means are reflection factors (relative to the
            unit-radiance emitters; viewed under D65 for the RGB), so they are ``T.<wl>nm``
            (reflective) channels; a polarized render gives the Stokes radiance relative to
            the emitters instead, ``S0.<wl>nm`` .. ``S3.<wl>nm`` (emissive) channels.
        png : str or pathlib.Path, optional
            8-bit sRGB preview (:func:`calidea_mi.io.write_png_preview`).
        exposure_stops : float
            Preview exposure [photographic stops] (``2 ** exposure_stops`` before tone mapping).
        tonemap : {"clip", "reinhard"}
            Preview tone mapping.

        Returns
        -------
        dict
            ``{"exr": Path, "spectral_exr": Path, "png": Path}`` for the files written.

        Raises
        ------
        ValueError
            ``spectral_exr`` for a render without a spectral image (non-spectral variant);
            :class:`calidea_mi.files.OutputError` for paths that cannot be written.
        """
        from . import io
        from .files import check_outputs

        if spectral_exr is not None and self.spectral is None:
            raise ValueError(f"spectral_exr={str(spectral_exr)!r}: this render has no "
                             f"spectral image (variant {self.metadata.get('variant')!r}; "
                             f"use a spectral variant)")
        check_outputs({"path_exr": path_exr, "spectral_exr": spectral_exr, "png": png})
        written = {}
        attrs = self.exr_attributes()
        if path_exr is not None:
            written["exr"] = io.write_rgb_exr(path_exr, self.rgb, attributes=attrs)
        if spectral_exr is not None:
            polarized = self.stokes is not None
            written["spectral_exr"] = io.write_spectral_exr(
                spectral_exr, self.wavelength_nm, self.spectral,
                kind="emissive" if polarized else "reflective", rgb=self.rgb, attributes=attrs,
                polarization=self.stokes[1:] if polarized else None)
        if png is not None:
            written["png"] = io.write_png_preview(png, self.rgb, exposure_stops, tonemap)
        return written


# --------------------------------------------------------------------------------------------
# bands, variants, scene files
# --------------------------------------------------------------------------------------------

def resolve_variant(variant: str = DEFAULT_VARIANT, polarized: bool = False) -> str:
    """The Mitsuba variant to use: ``variant``, turned into its ``_polarized`` sibling if
    ``polarized``; ValueError naming the variant if Mitsuba does not have it."""
    import mitsuba as mi

    from .validate import boolean
    if not isinstance(variant, str) or not variant:
        raise TypeError(f"variant must be a Mitsuba variant name (str), got {variant!r}")
    if boolean("polarized", polarized) and not variant.endswith("_polarized"):
        variant = variant + "_polarized"
    if variant not in mi.variants():
        raise ValueError(f"variant {variant!r} is not available; Mitsuba has: "
                         f"{', '.join(mi.variants())}")
    return variant


def _scene_file(path_or_name) -> Path:
    from .scenes import scene_path

    if not isinstance(path_or_name, (str, Path)):
        raise TypeError(f"scene must be a path or a bundled scene name, got {path_or_name!r}")
    p = Path(path_or_name)
    if p.is_file():
        return p.resolve()
    return scene_path(str(path_or_name)).resolve()


def scene_defaults(path_or_name) -> dict:
    """The ``<default name=... value=...>`` parameters of a scene file: name -> default (str)."""
    root = _parse(_scene_file(path_or_name))
    return {d.get("name"): d.get("value") for d in root.iter("default")}


def _parse(path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValueError(f"scene {str(path)!r} is not well-formed XML: {e}") from None


def _param_value(key: str, value) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, numbers.Real):
        if isinstance(value, numbers.Integral):
            return str(int(value))
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"params[{key!r}] must be finite, got {value!r}")
        return repr(v)
    if isinstance(value, str):
        return value
    raise TypeError(f"params[{key!r}] must be a number, bool or str, got "
                    f"{type(value).__name__}: {value!r}")


def _check_params(path: Path, root: ET.Element, params: Mapping) -> dict:
    if not isinstance(params, Mapping):
        raise TypeError(f"params must be a mapping name -> value, got {type(params).__name__}")
    defaults = {d.get("name"): d.get("value") for d in root.iter("default")}
    out = {}
    for key, value in params.items():
        if not isinstance(key, str) or key not in defaults:
            known = ", ".join(f"{k}={v}" for k, v in defaults.items()) or "none"
            raise ValueError(f"unknown scene parameter {key!r} for {path.name}; its parameters "
                             f"are: {known}")
        out[key] = _param_value(key, value)
    return out


_FILM_KEEP = ("width", "height", "crop_offset_x", "crop_offset_y", "crop_width", "crop_height",
              "sample_border")


def _specfilm(old: ET.Element | None, centres: np.ndarray, widths: np.ndarray) -> ET.Element:
    """A ``specfilm`` element: the old film's size, crop and filter, and one box band per
    (centre, width)."""
    film = ET.Element("film", {"type": "specfilm"})
    if old is not None:
        for child in old:
            if child.get("name") in _FILM_KEEP or child.tag == "rfilter":
                film.append(child)
    ET.SubElement(film, "string", {"name": "component_format", "value": "float32"})
    for i, (c, w) in enumerate(zip(centres, widths)):
        lo, hi = float(c - w / 2), float(c + w / 2)
        ET.SubElement(film, "spectrum", {"name": f"band_{i:04d}", "value": f"{lo!r}:1, {hi!r}:1"})
    return film


def _specfilm_bands(film: ET.Element, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Centroids and SRF integrals [nm] of a specfilm's bands (in channel = name order)."""
    bands = []
    for child in film:
        if child.tag != "spectrum":
            continue
        name, value = child.get("name"), child.get("value")
        try:
            pairs = [tuple(float(x) for x in item.split(":")) for item in value.split(",")]
            wl, srf = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
            if len(wl) < 2 or np.any(np.diff(wl) <= 0):
                raise ValueError
        except (AttributeError, ValueError, IndexError):
            raise ValueError(f"{path.name}: specfilm band {name!r} must be a list "
                             f"'wavelength:value, ...' (increasing wavelengths), got {value!r}"
                             ) from None
        area = float(np.sum(0.5 * (srf[1:] + srf[:-1]) * np.diff(wl)))
        moment = float(np.sum(0.5 * (srf[1:] * wl[1:] + srf[:-1] * wl[:-1]) * np.diff(wl)))
        if not area > 0:
            raise ValueError(f"{path.name}: specfilm band {name!r} has a zero response")
        bands.append((name, moment / area, area))
    if not bands:
        raise ValueError(f"{path.name}: its specfilm has no bands")
    bands.sort()
    return np.array([b[1] for b in bands]), np.array([b[2] for b in bands])


@contextmanager
def _search_path(mi, folder: Path):
    """Prepend ``folder`` to Mitsuba's file resolver (so a scene loaded from a string finds its
    meshes), restoring the resolver afterwards."""
    fr = mi.file_resolver()
    old = [str(fr[i]) for i in range(len(fr))]
    fr.prepend(str(folder))
    try:
        yield
    finally:
        fr.clear()
        for p in old:
            fr.append(p)


def _fmt_time(s: float) -> str:
    return f"{s:.1f}s" if s < 60 else f"{int(s // 60)}m {s % 60:.0f}s"


class _Progress:
    """A progress bar through Mitsuba's logger (where Mitsuba's own ProgressReporter writes)."""

    def __init__(self, mi, label: str, enabled: bool):
        self.logger = mi.logger() if enabled else None
        self.label = label
        self.t0 = time.perf_counter()

    def update(self, fraction: float):
        if self.logger is None:
            return
        elapsed = time.perf_counter() - self.t0
        eta = elapsed * (1 - fraction) / fraction if fraction > 0 else float("nan")
        eta_s = _fmt_time(eta) if math.isfinite(eta) else "?"
        fill = int(round(40 * fraction))
        line = (f"\r{self.label} [{'=' * fill}{' ' * (40 - fill)}] "
                f"({_fmt_time(elapsed)}, ETA: {eta_s})  ")
        if fraction >= 1:
            line += "\n"
        self.logger.log_progress(100.0 * fraction, self.label, line, eta_s, None)


def _pass_plan(spp: int, pixels: int, takes=None) -> list[int]:
    """spp per pass: equal passes of at most PASS_PATHS paths (a divisor of spp if one fits).
    ``takes(n)``: the count the scene's sampler takes for n (None: any); a sampler that rounds
    (ldsampler: powers of 4) gets only passes it takes as they are, or one pass."""
    cap = max(1, PASS_PATHS // max(pixels, 1))
    if spp <= cap:
        return [spp]
    if takes is not None:
        fits = [d for d in range(1, cap + 1) if spp % d == 0 and takes(d) == d]
        return [fits[-1]] * (spp // fits[-1]) if fits else [spp]
    per = max(d for d in range(1, cap + 1) if spp % d == 0)
    if per < cap // 2:  # no good divisor: equal passes and a shorter last one
        per = cap
    n, rest = divmod(spp, per)
    return [per] * n + ([rest] if rest else [])


def _sampler_rounding(mi, root: ET.Element):
    """``takes(n)``: the samples per pixel the scene's sampler takes when asked for n (Mitsuba's
    ldsampler, stratified, multijitter and orthogonal round to their patterns, and said so in
    coloured log lines, twice, while the render reported the count asked for), asked of the
    sampler itself with Mitsuba's log quiet; None for the independent sampler (any count)."""
    sampler = root.find(".//sensor/sampler")
    kind = "independent" if sampler is None else sampler.get("type", "independent")
    if kind == "independent":
        return None
    cache: dict = {}

    def takes(n: int) -> int:
        if n not in cache:
            logger = mi.logger()
            level = logger.log_level()
            logger.set_log_level(mi.LogLevel.Error)
            try:
                cache[n] = int(mi.load_dict({"type": kind, "sample_count": int(n)}).sample_count())
            finally:
                logger.set_log_level(level)
        return cache[n]
    takes.kind = kind
    return takes


def _pass_seed(seed: int, i: int) -> int:
    return (seed * 0x9E3779B1 + i * 0x85EBCA77 + i) & 0xFFFFFFFF


def _stokes_integrator(mi, nested, component: int):
    """An integrator that traces ``nested``'s paths and hands the film Stokes component
    ``component`` (1, 2 or 3) of the radiance, in the sensor's frame, in place of S0: a
    ``specfilm`` then records that component per band, weighted as it weights S0.

    The frame is that of Mitsuba's ``stokes`` integrator (src/integrators/stokes.cpp): the
    Stokes basis of ``-ray.d`` rotated onto ``cross(ray.d, sensor up)``.
    """
    import drjit as dr

    class StokesComponent(mi.SamplingIntegrator):
        def __init__(self):
            super().__init__(mi.Properties())

        def sample(self, scene, sampler, ray, medium=None, active=True):
            spec, valid, _ = nested.sample(scene, sampler, ray, medium, active)
            up = scene.sensors()[0].world_transform() @ mi.Vector3f(0.0, 1.0, 0.0)
            to_sensor = mi.mueller.rotate_stokes_basis(
                -ray.d, mi.mueller.stokes_basis(-ray.d), dr.cross(ray.d, up))
            stokes = to_sensor @ spec  # column 0: the Stokes vector of unpolarized emission
            out = dr.zeros(mi.Spectrum)
            out[0, 0] = stokes[component, 0]
            return out, valid, []

        def aov_names(self):
            return []

    return StokesComponent()


def _render_stokes(mi, scene, spp: int, seed: int) -> np.ndarray:
    """(3, H, W, C) film channels of S1, S2, S3: the scene's paths again, same seed."""
    nested = scene.integrator()
    planes = []
    for k in (1, 2, 3):
        img = np.asarray(mi.render(scene, integrator=_stokes_integrator(mi, nested, k), spp=spp,
                                   seed=seed), dtype=np.float64)
        planes.append(img if img.ndim == 3 else img[..., None])
    return np.stack(planes)


def bands_to_srgb(centres_nm, cube) -> tuple[np.ndarray, str]:
    """Linear sRGB (..., 3) of band means ``cube`` (..., N) at ``centres_nm`` (N,), viewed under
    D65 (:func:`calidea_mi.color.spectrum_to_srgb`; grids colour-science cannot interpolate,
    such as half-integer band centres, are integrated through their linear interpolation on
    whole nanometres there).

    Returns
    -------
    (rgb, how) : numpy.ndarray, str
        ``how`` names the conversion (recorded in the render's metadata).
    """
    from . import color

    c = np.asarray(centres_nm, dtype=np.float64)
    return color.spectrum_to_srgb(c, np.asarray(cube, dtype=np.float64), illuminant="D65"), "spectrum_to_srgb"


# --------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------

def _load_error(path: Path, loaded_params: dict, error: RuntimeError) -> str:
    """One line for a scene Mitsuba could not load. A Python plugin's load-time check reaches
    us wrapped by Mitsuba (its parser location, then the Python traceback): keep the plugin's
    own message, its last line without the exception's class name."""
    text = str(error)
    if "Traceback (most recent call last)" in text:
        last = [line for line in text.strip().splitlines() if line.strip()][-1].strip()
        return f"{str(path)!r}: {re.sub(r'^[A-Za-z_][A-Za-z0-9_.]*: ', '', last, count=1)}{_given(loaded_params)}"
    return f"Mitsuba could not load {str(path)!r} with params {loaded_params}: {text}"


#: bytes per pixel and band of a render held in memory (film, developed image, NumPy copies)
BYTES_PER_PIXEL_BAND = 32


def check_film_size(width: int, height: int, n_bands: int, what: str) -> None:
    """Refuse a film of no pixels, or one whose pixels (``n_bands`` bands, plus 4 channels)
    would need more than 80 % of the available memory; ``what`` names where the size came from."""
    from . import resources
    if width < 1 or height < 1:
        raise ValueError(f"{what}: the film is {width} x {height} pixels; width and height must be >= 1")
    nbytes = float(width) * height * (n_bands + 4) * BYTES_PER_PIXEL_BAND
    free = resources.available_memory_bytes()
    if nbytes > 0.8 * free:
        raise ValueError(f"{what}: a film of {width} x {height} pixels with {n_bands} bands needs about "
                         f"{nbytes / 2 ** 30:.3g} GiB of memory, more than the {free / 2 ** 30:.3g} GiB available")


def _given(loaded_params: dict) -> str:
    """`` (params: k=v, ...)`` naming what the caller set, for a message about the loaded scene."""
    return f" (params: {', '.join(f'{k}={v}' for k, v in loaded_params.items())})" if loaded_params else ""


def check_loaded_scene(mi, scene, name: str, loaded_params: dict) -> None:
    """Refuse, before rendering, a loaded scene whose image could only be black: no emitter, an
    emitter on a shape of no area (a light of radius 0), a sensor whose ``to_world`` collapses a
    direction (a scale of 0) or is not finite. Mitsuba renders all of these without a word."""
    emitters = scene.emitters()
    if not emitters:
        raise ValueError(f"scene {name} has no emitter: its image would be black{_given(loaded_params)}")
    for emitter in emitters:
        shape = emitter.get_shape()
        if shape is None:
            continue
        area = float(np.asarray(shape.surface_area()).ravel()[0])
        if not (math.isfinite(area) and area > 0):
            raise ValueError(f"scene {name}: the light on shape {shape.id() or type(shape).__name__!r} has an area of "
                             f"{area:g}: it emits nothing{_given(loaded_params)}")
    for sensor in scene.sensors():
        m = np.asarray(sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
        if not np.all(np.isfinite(m)) or abs(np.linalg.det(m[:3, :3])) <= 1e-300:
            raise ValueError(f"scene {name}: the sensor's to_world collapses the view (a scale of 0, or not "
                             f"finite){_given(loaded_params)}")


def warn_if_blank(image: np.ndarray, name: str, loaded_params: dict) -> None:
    """Warn when no light reached the sensor (every pixel exactly 0: a light behind the sample,
    a camera inside it), or when pixels are not finite."""
    import warnings
    bad = int(np.count_nonzero(~np.isfinite(image).all(axis=-1))) if image.ndim == 3 else int(np.count_nonzero(
        ~np.isfinite(image)))
    if bad:
        warnings.warn(f"scene {name}: {bad} pixel(s) are NaN or infinite{_given(loaded_params)}", stacklevel=4)
    elif not np.any(image):
        warnings.warn(f"scene {name}: every pixel is black, no light reached the sensor: check where the light and "
                      f"the camera are{_given(loaded_params)}", stacklevel=4)


def _load_and_render(mi, path: Path, root: ET.Element, loaded_params: dict, spp, seed: int,
                     progress: bool, n_bands: int = 3):
    """Load the (edited) scene in the active variant and render it in passes; returns the
    image (H, W, C) float64 and (load_s, render_s, spp, width, height, pass plan)."""
    from . import register_plugins
    register_plugins(mi.variant())
    takes = _sampler_rounding(mi, root)
    if spp is None and str(loaded_params.get("spp", "")).isdigit():          # (-D spp=N)
        spp = int(loaded_params["spp"])
    if spp is not None and takes is not None and takes(int(spp)) != int(spp):
        import warnings
        warnings.warn(f"the scene's sampler ({takes.kind}) takes {takes(int(spp))} samples per pixel, not the "
                      f"{int(spp)} asked for (its pattern's count): rendering {takes(int(spp))}", stacklevel=4)
        spp = takes(int(spp))
        if "spp" in loaded_params:
            loaded_params = dict(loaded_params, spp=str(spp))
    text = ET.tostring(root, encoding="unicode")
    t_load = time.perf_counter()
    with _search_path(mi, path.parent):
        try:
            scene = mi.load_string(text, **loaded_params)
        except RuntimeError as e:
            raise ValueError(_load_error(path, loaded_params, e)) from None
    load_s = time.perf_counter() - t_load
    check_loaded_scene(mi, scene, path.name, loaded_params)
    mi_sensor = scene.sensors()[0]
    total_spp = int(spp) if spp is not None else int(mi_sensor.sampler().sample_count())
    size = mi_sensor.film().crop_size()
    W, H = int(size[0]), int(size[1])
    given = [f"{k}={loaded_params[k]}" for k in ("width", "height") if k in loaded_params]
    check_film_size(W, H, n_bands, f"scene {path.name}" + (f" with params {', '.join(given)}" if given else ""))
    plan = _pass_plan(total_spp, W * H, takes)
    from .variants import MIN_POLARIZED_SPP
    if mi.is_polarized and min(n * W * H for n in plan) < MIN_POLARIZED_SPP:
        raise ValueError(f"scene {path.name}: a polarized render of {W} x {H} pixels at spp={min(plan)} is one "
                         f"sample a pass, which crashes inside Dr.Jit: give spp >= {MIN_POLARIZED_SPP} or a larger film")
    bar = _Progress(mi, f"Rendering {path.stem}", progress)
    bar.update(0.0)
    t_render = time.perf_counter()
    acc = stokes_acc = None
    done = 0
    polarized_spectral = mi.is_spectral and mi.is_polarized
    from ._cli_interrupt import raise_if_interrupted
    for i, n in enumerate(plan):
        raise_if_interrupted()                          # (a Ctrl-C that a plugin's callback swallowed)
        pass_seed = _pass_seed(int(seed), i)
        img = np.asarray(mi.render(scene, spp=n, seed=pass_seed), dtype=np.float64)
        acc = img * n if acc is None else acc + img * n
        if polarized_spectral:  # S1..S3 per band, along the same paths
            s123 = _render_stokes(mi, scene, n, pass_seed) * n
            stokes_acc = s123 if stokes_acc is None else stokes_acc + s123
        done += n
        bar.update(done / total_spp)
    stokes = None if stokes_acc is None else stokes_acc / total_spp
    warn_if_blank(acc, path.name, loaded_params)
    return acc / total_spp, stokes, (load_s, time.perf_counter() - t_render, total_spp, W, H, plan)


def render_scene(path_or_name, spp: int | None = None, variant: str = DEFAULT_VARIANT,
                 params: Mapping[str, Any] | None = None, spectral_bands=None, seed: int = 0,
                 progress: bool = True, polarized: bool = False) -> RenderResult:
    """Render a scene file to linear sRGB (and a spectral cube in spectral variants).

    Parameters
    ----------
    path_or_name : str or pathlib.Path
        An XML file, or the name of a bundled scene (``"microscope"``,
        ``"microscope_lateral45"``, ``"flat_multilayer"``, ``"shield_patch"``;
        :func:`calidea_mi.scenes.scene_path`).
    spp : int, optional
        Samples per pixel (default: the scene's sampler, i.e. its ``spp`` parameter).
    variant : str
        Mitsuba variant (default ``llvm_ad_spectral``); spectral variants give the spectral cube.
    params : mapping, optional
        Overrides of the scene's ``<default>`` parameters (``{"width": 128, "light_polar_deg":
        5}``), as ``mi.load_file(path, **params)`` takes them; unknown keys are refused.
    spectral_bands : (start, stop, step), optional
        Band centres start..stop and width = step [nm] of the specfilm (spectral variants;
        default :data:`DEFAULT_BANDS_NM`, or the scene's own specfilm bands if it has one).
    seed : int
        Base seed (pass i renders with a seed hashed from (seed, i)).
    progress : bool
        Show Mitsuba's progress bar.
    polarized : bool
        Use the ``_polarized`` sibling of ``variant`` (``llvm_ad_spectral_polarized``).

    Returns
    -------
    RenderResult

    Raises
    ------
    ValueError
        Unknown scene name, unknown scene parameter, bad bands, a variant Mitsuba lacks,
        ``spectral_bands`` with a non-spectral variant, or a scene Mitsuba cannot load (its
        message included).
    """
    import mitsuba as mi

    from .variants import use_variant

    from .validate import boolean
    t_start = time.perf_counter()
    progress = boolean("progress", progress)
    path = _scene_file(path_or_name)
    variant = resolve_variant(variant, polarized)
    _check_seed_spp(seed, spp)
    root = _parse(path)
    loaded_params = _check_params(path, root, params or {})
    if spp is not None and "spp" in scene_defaults(path):
        loaded_params["spp"] = str(int(spp))
    spectral = is_spectral(variant)
    if spectral_bands is not None and not spectral:
        raise ValueError(f"spectral_bands={spectral_bands!r} needs a spectral variant, got "
                         f"variant {variant!r}")
    film = _prepare_film(root, path, spectral, spectral_bands)
    with use_variant(variant):
        image, stokes_mean, scene_info = _load_and_render(mi, path, root, loaded_params, spp, seed, progress,
                                                          3 if film["centres"] is None else len(film["centres"]))
    return _result(mi, path, variant, seed, loaded_params, film, image, stokes_mean, scene_info, t_start)


def _check_seed_spp(seed, spp) -> None:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= seed < 2**32:
        raise ValueError(f"seed must be an integer in [0, 2^32), got {seed!r}")
    from .validate import MAX_SPP, whole_number
    if spp is not None:
        whole_number("spp", spp, 1, MAX_SPP)


def _prepare_film(root: ET.Element, path: Path, spectral: bool, spectral_bands) -> dict:
    """Swap the scene's film for a specfilm of the requested bands (spectral variants; a scene's
    own specfilm keeps its bands); returns what the result needs to know about the film."""
    sensor = next(root.iter("sensor"), None)
    if sensor is None:
        raise ValueError(f"scene {path.name} has no <sensor>")
    film = sensor.find("film")
    film_type = film.get("type") if film is not None else "hdrfilm"
    if not spectral:
        return dict(type=film_type, used=film_type, centres=None, widths=None, bands_nm=None)
    if film_type == "specfilm" and spectral_bands is None:
        centres, widths = _specfilm_bands(film, path)
        return dict(type=film_type, used="specfilm", centres=centres, widths=widths, bands_nm=None)
    centres, widths = band_grid(DEFAULT_BANDS_NM if spectral_bands is None else spectral_bands)
    new = _specfilm(film, centres, widths)
    if film is not None:
        sensor.remove(film)
    sensor.append(new)
    return dict(type=film_type, used="specfilm", centres=centres, widths=widths,
                bands_nm=(float(centres[0]), float(centres[-1]), float(widths[0])))


def _result(mi, path, variant, seed, loaded_params, film: dict, image, stokes_mean, scene_info,
            t_start) -> RenderResult:
    """The RenderResult of a rendered image: sRGB (from the band means in spectral variants),
    the spectral cube and Stokes bands, and the metadata."""
    import drjit as dr

    from . import __version__
    load_s, render_s, total_spp, W, H, plan = scene_info
    if image.ndim == 2:
        image = image[..., None]
    centres, widths = film["centres"], film["widths"]
    stokes = spectral_img = None
    if centres is not None:
        if image.shape[2] < len(centres):
            raise ValueError(f"{path.name}: the film returned {image.shape[2]} channels for "
                             f"{len(centres)} bands")
        cube = image[..., :len(centres)] / widths
        rgb, how = bands_to_srgb(centres, cube)
        spectral_img = cube.astype(np.float32)
        if stokes_mean is not None:
            s123 = stokes_mean[..., :len(centres)] / widths
            stokes = np.concatenate([cube[None], s123]).astype(np.float32)
        rgb_from = (f"calidea_mi.color {how} of the band means (CIE 1931 2 deg, viewed under "
                    f"D65, CAT02 to sRGB D65)")
    else:
        rgb = image[..., :3] if image.shape[2] >= 3 else np.repeat(image[..., :1], 3, axis=2)
        rgb_from = f"Mitsuba {film['type']} ({variant})"
    meta = {
        "scene": str(path), "variant": variant, "spp": total_spp, "seed": int(seed),
        "passes": len(plan), "width": W, "height": H, "params": dict(loaded_params),
        "bands_nm": film["bands_nm"], "film": film["used"], "rgb_from": rgb_from,
        "stokes": stokes is not None, "load_s": round(load_s, 3), "render_s": round(render_s, 3),
        "wall_s": round(time.perf_counter() - t_start, 3),
        "software": f"calidea_mi {__version__}, Mitsuba {mi.__version__}, Dr.Jit {dr.__version__}",
    }
    return RenderResult(rgb=np.ascontiguousarray(rgb, dtype=np.float32), spectral=spectral_img,
                        wavelength_nm=None if centres is None else np.asarray(centres, float),
                        band_width_nm=None if widths is None else np.asarray(widths, float),
                        metadata=meta, stokes=stokes)
