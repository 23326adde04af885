"""Image files: OpenEXR images (RGB and spectral) and PNG previews (CSV tables: :mod:`calidea_mi.files`).

EXR goes through the ``OpenEXR`` Python package (3.x: ``OpenEXR.File`` with a header dict and
a dict of channels holding NumPy arrays). Pixels are written as 32-bit float unless
``half=True`` is asked for; the default ZIP compression is lossless, so a float32 image reads
back bit for bit. Files are written atomically (:func:`calidea_mi.files.atomic_path`); RGB
channels are linear sRGB and say so (the ``chromaticities`` attribute); a damaged or truncated
file is refused with one line.

Spectral images follow the channel naming of Fichet, Pacanowski and Wilkie, "An OpenEXR Layout
for Spectral Images", JCGT 10(3), 1 (2021), which colour-science reads too
(``colour.io.read_spectral_image_Fichet2021``): one channel per band, ``S0.<wavelength>nm`` for
emissive images (radiance; Stokes component S0, and ``S1.`` .. ``S3.`` for polarized ones, with
``polarisationHandedness``) and ``T.<wavelength>nm`` for reflective ones (reflectance or
transmittance factors, such as calidea_mi's rendered band means), the decimal separator being a comma because ``.``
separates EXR layers. Wavelengths are zero-padded to 4 integer digits with 2 decimals, so that
EXR's alphabetical channel order is the wavelength order: 400 nm -> ``S0.0400,00nm``,
1064.5 nm -> ``S0.1064,50nm``. The header also carries ``spectralLayoutVersion = "1.0"`` and the
band wavelengths as a float vector ``wavelengths_nm``.

>>> import tempfile
>>> from pathlib import Path
>>> import numpy as np
>>> from calidea_mi import io as cio
>>> tmp = tempfile.TemporaryDirectory()
>>> folder = Path(tmp.name)
>>> rgb = np.full((2, 3, 3), 0.5, dtype=np.float32)          # (H, W, 3) linear sRGB
>>> cio.write_rgb_exr(folder / "out.exr", rgb).name
'out.exr'
>>> wl = np.array([450.0, 550.0, 650.0])                      # band centres [nm]
>>> _ = cio.write_spectral_exr(folder / "spec.exr", wl, np.ones((2, 3, 3)), kind="reflective")
>>> names, arrays, header = cio.read_exr(folder / "spec.exr")
>>> names
('T.0450,00nm', 'T.0550,00nm', 'T.0650,00nm')
>>> spec = cio.read_spectral_exr(folder / "spec.exr")
>>> spec.wavelength_nm.tolist(), spec.image.shape, spec.component
([450.0, 550.0, 650.0], (2, 3, 3), 'T')
>>> tmp.cleanup()
"""
from __future__ import annotations

import contextlib
import ctypes
import io as _io
import math
import numbers
import os
import re
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, NamedTuple, Sequence

import numpy as np

from .files import atomic_path

__all__ = [
    "SRGB_CHROMATICITIES", "ChannelInfo", "ExrImage", "SpectralImage", "exr_info", "list_channels",
    "parse_spectral_channel_name", "read_exr", "read_spectral_exr",
    "spectral_channel_name", "write_exr", "write_png_preview", "write_rgb_exr",
    "write_spectral_exr",
]

#: Compression names -> OpenEXR enum member names. zip, zips, piz, rle, none are lossless;
#: pxr24 (float32 -> 24 bit), b44, b44a (half only) and dwaa, dwab are lossy.
COMPRESSIONS = {
    "none": "NO_COMPRESSION", "rle": "RLE_COMPRESSION", "zips": "ZIPS_COMPRESSION",
    "zip": "ZIP_COMPRESSION", "piz": "PIZ_COMPRESSION", "pxr24": "PXR24_COMPRESSION",
    "b44": "B44_COMPRESSION", "b44a": "B44A_COMPRESSION", "dwaa": "DWAA_COMPRESSION",
    "dwab": "DWAB_COMPRESSION",
}
LOSSLESS = ("none", "rle", "zips", "zip", "piz")

#: The EXR ``chromaticities`` of linear sRGB: red, green, blue and white (D65) CIE 1931 xy
#: (IEC 61966-2-1; ITU-R BT.709 primaries).
SRGB_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)

#: Spectral channel prefixes of the Fichet et al. (2021) layout.
SPECTRAL_KINDS = {"emissive": "S0", "reflective": "T"}

# A Fichet (2021) spectral channel: component S0..S3 or T, a number with an optional comma
# decimal part and exponent, an optional SI prefix, then the unit (m or Hz).
_SPECTRAL_RE = re.compile(
    r"^(?P<component>S[0-3]|T)\.(?P<number>\d*,?\d*(?:[eE][-+]?\d+)?)"
    r"(?P<prefix>Y|Z|E|P|T|G|M|k|h|da|d|c|m|u|n|p|f|a|z|y)?(?P<unit>m|Hz)$")
_SI_EXPONENT = {"Y": 24, "Z": 21, "E": 18, "P": 15, "T": 12, "G": 9, "M": 6, "k": 3, "h": 2,
                "da": 1, "": 0, "d": -1, "c": -2, "m": -3, "u": -6, "n": -9, "p": -12,
                "f": -15, "a": -18, "z": -21, "y": -24}
_SPEED_OF_LIGHT = 299792458.0  # [m/s]

_RESERVED_ATTRIBUTES = ("channels", "dataWindow", "displayWindow", "compression", "type",
                        "lineOrder", "pixelAspectRatio", "screenWindowCenter",
                        "screenWindowWidth", "tiles", "chunkCount", "name", "version")


def _openexr():
    import OpenEXR
    return OpenEXR


def _path(path: Any, name: str = "path") -> Path:
    if not isinstance(path, (str, Path)):
        raise TypeError(f"{name} must be a str or pathlib.Path, got {path!r}")
    return Path(path)


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------

def _attribute_value(key: str, value: Any):
    """A Python/NumPy value in a form the OpenEXR binding stores (and reads back)."""
    if key == "chromaticities":  # the binding stores a tuple of 8 floats as EXR chromaticities
        arr = np.asarray(value, dtype=np.float64).ravel()
        if arr.shape != (8,) or not np.isfinite(arr).all():
            raise ValueError(f"attributes['chromaticities'] must be 8 finite numbers (red, green, "
                             f"blue, white xy), got {value!r}")
        return tuple(float(x) for x in arr)
    if isinstance(value, str):
        return value
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, numbers.Integral):
        value = int(value)
        if not -2**31 <= value < 2**31:
            raise ValueError(f"attributes[{key!r}] = {value} does not fit EXR's 32-bit int")
        return value
    if isinstance(value, numbers.Real):
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"attributes[{key!r}] must be finite, got {value!r}")
        return value  # stored as a 32-bit EXR float
    if isinstance(value, (list, tuple, np.ndarray)):
        arr = np.asarray(value)
        if arr.ndim == 1 and arr.size and all(isinstance(x, str) for x in value):
            return [str(x) for x in value]
        if arr.dtype.kind in "biuf" and arr.ndim == 1 and arr.size:
            arr = arr.astype(np.float32)
            if not np.isfinite(arr).all():
                raise ValueError(f"attributes[{key!r}] must be finite, got {value!r}")
            return arr  # an EXR float vector
    raise TypeError(f"attributes[{key!r}] must be a str, int, float, or a non-empty 1-D sequence "
                    f"of numbers or of str, got {type(value).__name__}: {value!r}")


def _header(attributes: Mapping[str, Any] | None, compression: str) -> dict:
    OpenEXR = _openexr()
    if not isinstance(compression, str) or compression.lower() not in COMPRESSIONS:
        raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}")
    header = {"compression": getattr(OpenEXR, COMPRESSIONS[compression.lower()]),
              "type": OpenEXR.scanlineimage}
    if attributes is None:
        return header
    if not isinstance(attributes, Mapping):
        raise TypeError(f"attributes must be a mapping name -> value, got {attributes!r}")
    for key, value in attributes.items():
        if not isinstance(key, str) or not key:
            raise TypeError(f"attributes keys must be non-empty str, got {key!r}")
        if key in _RESERVED_ATTRIBUTES:
            raise ValueError(f"attributes[{key!r}] is a reserved EXR attribute; use the "
                             f"writer's own arguments (compression=...) instead")
        header[key] = _attribute_value(key, value)
    return header


def _channel_array(name: str, data: Any, half: bool, check_finite: bool) -> np.ndarray:
    try:
        arr = np.asarray(data)
    except (TypeError, ValueError):
        raise TypeError(f"channel {name!r} must be an array of numbers") from None
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"channel {name!r} must hold real numbers, got dtype {arr.dtype}")
    if arr.ndim != 2 or 0 in arr.shape:
        raise ValueError(f"channel {name!r} must be a non-empty 2-D (height, width) array, got "
                         f"shape {arr.shape}")
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported just below
        out = np.ascontiguousarray(arr, dtype=np.float16 if half else np.float32)
    if check_finite:
        bad = ~np.isfinite(out)
        if bad.any():
            y, x = (int(i) for i in np.argwhere(bad)[0])
            cause = ("overflows float16" if half else "overflows float32") \
                if np.isfinite(arr[y, x]) else "is not finite"
            raise ValueError(f"channel {name!r}: pixel (y={y}, x={x}) = {arr[y, x]!r} {cause} "
                             f"({int(bad.sum())} such pixels; check_finite=False writes them)")
    return out


def write_exr(path: Any, channels: Mapping[str, Any], attributes: Mapping[str, Any] | None = None,
              compression: str = "zip", half: bool = False, check_finite: bool = True) -> Path:
    """Write named 2-D channels to a single-part scanline EXR file.

    Parameters
    ----------
    path : str or pathlib.Path
        Output file, written atomically (:func:`calidea_mi.files.atomic_path`: a failure
        midway leaves an existing file as it was).
    channels : mapping str -> array_like (H, W)
        Channel name -> pixels. Every channel has the same shape. EXR stores channels sorted
        by name, whatever the order given.
    attributes : mapping str -> value, optional
        Extra header attributes: str, int (32-bit), float (stored as 32-bit float), or 1-D
        sequences of numbers (32-bit float vector) or of str.
    compression : str
        One of :data:`COMPRESSIONS`; default ``"zip"`` (lossless).
    half : bool
        Store 16-bit half floats instead of 32-bit floats (default False: float32).
    check_finite : bool
        Refuse NaN and Inf pixels, and values that overflow the storage type (default True).

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    OpenEXR = _openexr()
    path = _path(path)
    if not isinstance(channels, Mapping) or not channels:
        raise ValueError(f"channels must be a non-empty mapping name -> (H, W) array, got "
                         f"{type(channels).__name__}")
    arrays = {}
    shape = None
    for name, data in channels.items():
        if not isinstance(name, str) or not name:
            raise TypeError(f"channel names must be non-empty str, got {name!r}")
        arr = _channel_array(name, data, half, check_finite)
        if shape is None:
            shape = arr.shape
        elif arr.shape != shape:
            raise ValueError(f"channel {name!r} has shape {arr.shape}, the others {shape}")
        arrays[name] = arr
    header = _header(attributes, compression)
    with atomic_path(path) as tmp:
        OpenEXR.File(header, arrays).write(str(tmp))
    return path


def _image_hwc(image: Any, name: str, depth: int | Sequence[int]) -> np.ndarray:
    try:
        arr = np.asarray(image)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be an array of numbers") from None
    depths = (depth,) if isinstance(depth, int) else tuple(depth)
    if arr.ndim != 3 or arr.shape[2] not in depths:
        planes = " or ".join(map(str, depths))
        raise ValueError(f"{name} must have shape (height, width, {planes}), got {arr.shape}")
    return arr


def write_rgb_exr(path: Any, rgb: Any, attributes: Mapping[str, Any] | None = None,
                  compression: str = "zip", half: bool = False, check_finite: bool = True,
                  alpha: Any = None) -> Path:
    """Write a linear RGB(A) image: channels R, G, B (and A).

    Parameters
    ----------
    rgb : array_like, shape (H, W, 3) or (H, W, 4)
        Linear (scene-referred) sRGB; a 4th plane is alpha. The header's ``chromaticities``
        say so (sRGB primaries, D65 white: :data:`SRGB_CHROMATICITIES`) unless ``attributes``
        gives other ones (e.g. another RGB space's).
    alpha : array_like, shape (H, W), optional
        Alpha channel A, if ``rgb`` has 3 planes.
    path, attributes, compression, half, check_finite
        As in :func:`write_exr`.
    """
    arr = _image_hwc(rgb, "rgb", (3, 4))
    channels = {"R": arr[..., 0], "G": arr[..., 1], "B": arr[..., 2]}
    if arr.shape[2] == 4:
        if alpha is not None:
            raise ValueError("alpha given twice: rgb has 4 planes and alpha= is set")
        channels["A"] = arr[..., 3]
    elif alpha is not None:
        channels["A"] = alpha
    attrs = dict(attributes or {})
    attrs.setdefault("chromaticities", SRGB_CHROMATICITIES)
    return write_exr(path, channels, attrs, compression, half, check_finite)


def _check_kind(kind: Any) -> str:
    if kind not in SPECTRAL_KINDS:
        raise ValueError(f"kind must be one of {sorted(SPECTRAL_KINDS)}, got {kind!r}")
    return SPECTRAL_KINDS[kind]


def spectral_channel_name(wavelength_nm: float, kind: str = "emissive", stokes: int = 0) -> str:
    """EXR channel name of one spectral band, e.g. 400 -> ``"S0.0400,00nm"``.

    Parameters
    ----------
    wavelength_nm : float
        Band wavelength [nm], in (0, 10000), written with 2 decimals.
    kind : {"emissive", "reflective"}
        ``S<stokes>.`` (radiance, Stokes component) or ``T.`` (reflectance / transmittance
        factor) prefix.
    stokes : {0, 1, 2, 3}
        Stokes component of an emissive band (``S1.``..``S3.`` for polarized images).
    """
    prefix = _check_kind(kind)
    if stokes not in (0, 1, 2, 3) or isinstance(stokes, bool) or (stokes and prefix != "S0"):
        raise ValueError(f"stokes must be 0, 1, 2 or 3 (1..3 for emissive images only), got "
                         f"{stokes!r} for kind {kind!r}")
    if stokes:
        prefix = f"S{stokes}"
    if isinstance(wavelength_nm, bool) or not isinstance(wavelength_nm, numbers.Real):
        raise TypeError(f"wavelength_nm must be a real number [nm], got {wavelength_nm!r}")
    wl = float(wavelength_nm)
    if not (math.isfinite(wl) and 0.0 < wl < 9999.995):
        raise ValueError(f"wavelength_nm must be in (0, 10000) nm, got {wavelength_nm!r}")
    return f"{prefix}.{wl:07.2f}".replace(".", ",").replace(",", ".", 1) + "nm"


def parse_spectral_channel_name(name: str) -> tuple[str, float] | None:
    """``(component, wavelength_nm)`` of a Fichet (2021) spectral channel name, else None.

    Accepts the layout's general form (``S0.550nm``, ``T.550,5nm``, ``S1.5,5e2nm``,
    ``S0.0,55um``, frequencies in Hz); ``component`` is ``"S0"``..``"S3"`` or ``"T"``.
    """
    if not isinstance(name, str):
        return None
    m = _SPECTRAL_RE.match(name)
    if m is None or m["number"] in ("", ","):
        return None
    number = float(m["number"].replace(",", "."))
    exponent = _SI_EXPONENT[m["prefix"] or ""]
    if m["unit"] == "Hz":
        hertz = number * 10.0 ** exponent
        if hertz <= 0:
            return None
        return m["component"], _SPEED_OF_LIGHT / hertz * 1e9
    shift = exponent + 9  # metres * 10**exponent -> nm, exact for "nm" (shift 0)
    return m["component"], number * 10.0 ** shift if shift >= 0 else number / 10.0 ** -shift


def _band_wavelengths(wavelength_nm: Any) -> np.ndarray:
    try:
        wl = np.asarray(wavelength_nm, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"wavelength_nm must be a 1-D array of numbers [nm], got "
                        f"{wavelength_nm!r}") from None
    if wl.ndim != 1 or wl.size == 0:
        raise ValueError(f"wavelength_nm must be a non-empty 1-D array [nm], got shape {wl.shape}")
    return wl


def _band_channels(wl: np.ndarray, image: np.ndarray, kind: str, stokes: int = 0) -> dict:
    names = [spectral_channel_name(float(w), kind, stokes) for w in wl]
    if np.any(np.diff(wl) <= 0):
        raise ValueError("wavelength_nm must be strictly increasing")
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ValueError(f"wavelength_nm: two bands round to the same channel name {dup!r} "
                         f"(0.01 nm resolution)")
    return {n: image[..., i] for i, n in enumerate(names)}


def _stokes_channels(wl: np.ndarray, polarization: Any, shape: tuple, kind: str) -> dict:
    """Channels S1.., S2.., S3.. of ``polarization`` (3, H, W, N)."""
    if SPECTRAL_KINDS.get(kind) != "S0":
        raise ValueError(f"polarization (S1..S3) needs kind='emissive' (Stokes radiance), got "
                         f"kind {kind!r}")
    arr = np.asarray(polarization)
    if arr.shape != (3, *shape):
        raise ValueError(f"polarization must have shape (3, height, width, bands) = "
                         f"{(3, *shape)} (S1, S2, S3 per band), got {arr.shape}")
    channels = {}
    for k in (1, 2, 3):
        channels.update(_band_channels(wl, arr[k - 1], kind, k))
    return channels


def write_spectral_exr(path: Any, wavelength_nm: Any, image: Any, kind: str = "emissive",
                       rgb: Any = None, attributes: Mapping[str, Any] | None = None,
                       compression: str = "zip", half: bool = False,
                       check_finite: bool = True, units: str | None = None,
                       polarization: Any = None) -> Path:
    """Write a spectral image, one channel per band (Fichet et al. 2021 layout).

    Parameters
    ----------
    wavelength_nm : array_like, shape (N,)
        Band wavelengths [nm], strictly increasing, distinct at 0.01 nm (the channel names'
        resolution), in (0, 10000).
    image : array_like, shape (H, W, N)
        Band values: radiance, Stokes S0 (``kind="emissive"``) or reflectance factors
        (``"reflective"``).
    kind : {"emissive", "reflective"}
        Channel prefix ``S0.`` or ``T.`` (see the module docstring).
    rgb : array_like, shape (H, W, 3), optional
        A linear sRGB rendering of the same image (e.g. from
        :func:`calidea_mi.color.spectrum_to_srgb`), stored as R, G, B for ordinary viewers,
        with the ``chromaticities`` attribute of sRGB (as :func:`write_rgb_exr`).
    units : str, optional
        Stored as ``emissiveUnits`` (emissive images), e.g. ``"W.m^-2.sr^-1"``.
    polarization : array_like, shape (3, H, W, N), optional
        Stokes S1, S2, S3 per band of an emissive image (channels ``S1.``, ``S2.``, ``S3.``;
        ``polarisationHandedness = "right"``: S3 > 0 is right-circular, the convention of
        Chipman et al. that Mitsuba follows).
    path, attributes, compression, half, check_finite
        As in :func:`write_exr`. ``wavelengths_nm`` and ``spectralLayoutVersion`` are set here.
    """
    prefix = _check_kind(kind)
    wl = _band_wavelengths(wavelength_nm)
    arr = _image_hwc(image, "image", wl.size)
    channels = _band_channels(wl, arr, kind)
    if polarization is not None:
        channels.update(_stokes_channels(wl, polarization, arr.shape, kind))
    attrs = dict(attributes or {})
    for key in ("wavelengths_nm", "spectralLayoutVersion", "emissiveUnits",
                "polarisationHandedness"):
        if key in attrs:
            raise ValueError(f"attributes[{key!r}] is set by write_spectral_exr itself")
    if rgb is not None:
        rgb_arr = _image_hwc(rgb, "rgb", 3)
        if rgb_arr.shape[:2] != arr.shape[:2]:
            raise ValueError(f"rgb has size {rgb_arr.shape[:2]}, image {arr.shape[:2]}")
        channels.update({"R": rgb_arr[..., 0], "G": rgb_arr[..., 1], "B": rgb_arr[..., 2]})
        attrs.setdefault("chromaticities", SRGB_CHROMATICITIES)
    attrs["spectralLayoutVersion"] = "1.0"
    attrs["wavelengths_nm"] = wl
    if polarization is not None:
        attrs["polarisationHandedness"] = "right"
    if units is not None:
        if not isinstance(units, str) or prefix != "S0":
            raise ValueError(f"units must be a str and only applies to emissive images, got "
                             f"{units!r} for kind {kind!r}")
        attrs["emissiveUnits"] = units
    return write_exr(path, channels, attrs, compression, half, check_finite)


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------

class ExrImage(NamedTuple):
    """An EXR part read back: ``names, arrays, header = read_exr(path)``.

    Attributes
    ----------
    channel_names : tuple of str
        In file order (alphabetical, as EXR stores them).
    arrays : dict str -> numpy.ndarray (H, W)
        Pixels in their stored type: float32 (FLOAT), float16 (HALF) or uint32 (UINT).
    header : dict
        Header attributes (the OpenEXR binding's values; ``channels`` left out).
    """

    channel_names: tuple
    arrays: dict
    header: dict

    def stack(self, names: Iterable[str]) -> np.ndarray:
        """Channels ``names`` stacked on a last axis, shape (H, W, len(names))."""
        names = list(names)
        missing = [n for n in names if n not in self.arrays]
        if missing:
            raise ValueError(f"channel(s) {missing} not in this image; it has "
                             f"{list(self.channel_names)}")
        return np.stack([self.arrays[n] for n in names], axis=-1)

    def rgb(self) -> np.ndarray:
        """The R, G, B channels as an (H, W, 3) array."""
        return self.stack(("R", "G", "B"))


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of an EXR header: name, pixel type ("FLOAT", "HALF", "UINT"), sampling and
    size [pixels]."""

    name: str
    pixel_type: str
    x_sampling: int
    y_sampling: int
    width: int
    height: int


@contextlib.contextmanager
def _captured_output():
    """Capture what is printed on file descriptors 1 and 2 and on Python's sys.stdout/stderr
    (the OpenEXR library and its binding report damaged files there before returning an empty
    file); yields a list that receives the text."""
    sys.stdout.flush()
    sys.stderr.flush()
    _flush_c_streams()
    text: list[str] = []
    saved = [os.dup(1), os.dup(2)]
    python_side = _io.StringIO()  # the binding also prints through Python's sys.stdout
    with tempfile.TemporaryFile() as sink, contextlib.redirect_stdout(python_side), \
            contextlib.redirect_stderr(python_side):
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield text
        finally:
            _flush_c_streams()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            sink.seek(0)
            text.append(python_side.getvalue() + sink.read().decode(errors="replace"))


def _flush_c_streams() -> None:
    """fflush(NULL): the C library's (and C++ iostream's) buffered output, written now."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - no C library to talk to
        pass


def _open(path: Any, header_only: bool):
    """An ``OpenEXR.File``; one ValueError line for a file that is truncated or not an EXR."""
    OpenEXR = _openexr()
    path = _path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{str(path)!r} is a folder, not an EXR file")
    if not path.is_file():
        raise FileNotFoundError(f"no such EXR file: {str(path)!r}")
    with _captured_output() as printed:
        try:
            f = OpenEXR.File(str(path), separate_channels=True, header_only=header_only)
            error = None
        except Exception as e:  # the binding raises RuntimeError / OpenEXR errors on bad files
            f, error = None, str(e)
    if f is not None and len(f.parts) > 0:
        return f
    lines = [line.strip() for line in (error or printed[0]).splitlines() if line.strip()]
    lines = [line for line in lines if "EXR_ERR" in line] or lines
    detail = lines[0].replace(f"{path}: ", "")[:200] if lines else "no readable part"
    raise ValueError(f"{str(path)!r} is truncated or not an EXR file ({detail})")


def _check_part(f, part: Any, path) -> int:
    if isinstance(part, bool) or not isinstance(part, numbers.Integral):
        raise TypeError(f"part must be an int, got {part!r}")
    n = len(f.parts)
    if not 0 <= part < n:
        raise ValueError(f"part must be in [0, {n}) for {str(path)!r}, got {part!r}")
    return int(part)


def _clean_header(header: dict) -> dict:
    return {k: v for k, v in header.items() if k != "channels"}


def read_exr(path: Any, part: int = 0) -> ExrImage:
    """Read every channel and the header of one part of an EXR file (scanline or tiled).

    Parameters
    ----------
    path : str or pathlib.Path
    part : int
        Part index of a multi-part file (default 0).

    Returns
    -------
    ExrImage
        ``(channel_names, arrays, header)``; pixels keep their stored type (float32 for what
        this module writes). Channels are never merged into an "RGB" array.
    """
    f = _open(path, header_only=False)
    part = _check_part(f, part, path)
    chans = f.channels(part)
    names = tuple(chans.keys())
    arrays = {n: np.asarray(chans[n].pixels) for n in names}
    return ExrImage(names, arrays, _clean_header(f.header(part)))


_PIXEL_TYPES = {np.dtype(np.float32): "FLOAT", np.dtype(np.float16): "HALF",
                np.dtype(np.uint32): "UINT"}


def _channel_infos(f, part: int) -> list[ChannelInfo]:
    header_channels = {ch.name: ch for ch in f.header(part).get("channels", [])}
    out = []
    for name, ch in f.channels(part).items():
        pix = np.asarray(ch.pixels)
        meta = header_channels.get(name, ch)
        out.append(ChannelInfo(name, _PIXEL_TYPES.get(pix.dtype, str(pix.dtype)),
                               int(meta.xSampling), int(meta.ySampling),
                               int(pix.shape[1]), int(pix.shape[0])))
    return out


def list_channels(path: Any, part: int = 0) -> list[ChannelInfo]:
    """The channels of one part of an EXR file: name, pixel type, sampling, size.

    Reads the pixels too: the OpenEXR binding only knows a channel's type from its pixels.
    """
    f = _open(path, header_only=False)
    return _channel_infos(f, _check_part(f, part, path))


def exr_info(path: Any, part: int = 0) -> tuple[list[ChannelInfo], dict, dict, int]:
    """``(channels, arrays, header, n_parts)`` of one part of an EXR file, in one read."""
    f = _open(path, header_only=False)
    part = _check_part(f, part, path)
    arrays = {n: np.asarray(c.pixels) for n, c in f.channels(part).items()}
    return _channel_infos(f, part), arrays, _clean_header(f.header(part)), len(f.parts)


@dataclass(frozen=True)
class SpectralImage:
    """A spectral EXR read back.

    Attributes
    ----------
    wavelength_nm : numpy.ndarray, shape (N,)
        Band wavelengths [nm], increasing, from the channel names (0.01 nm resolution as
        this module writes them; exact for other writers' names).
    image : numpy.ndarray, shape (H, W, N)
        Bands in wavelength order, stored type (float32 for this module's files).
    component : str
        ``"S0"`` (emissive), ``"T"`` (reflective), or ``"S1"``..``"S3"``.
    channel_names : tuple of str
        The band channels, in wavelength order.
    rgb : numpy.ndarray (H, W, 3) or None
        R, G, B channels if the file has them.
    header : dict
    """

    wavelength_nm: np.ndarray
    image: np.ndarray
    component: str
    channel_names: tuple
    rgb: np.ndarray | None
    header: dict


def read_spectral_exr(path: Any, component: str | None = None, part: int = 0) -> SpectralImage:
    """Read the spectral bands of an EXR file written in the Fichet et al. (2021) layout.

    Parameters
    ----------
    component : str, optional
        ``"S0"``, ``"S1"``, ``"S2"``, ``"S3"`` or ``"T"``; needed only if the file has several.
    path, part
        As in :func:`read_exr`.
    """
    img = read_exr(path, part)
    bands: dict[str, list[tuple[float, str]]] = {}
    for name in img.channel_names:
        parsed = parse_spectral_channel_name(name)
        if parsed is not None:
            bands.setdefault(parsed[0], []).append((parsed[1], name))
    if not bands:
        raise ValueError(f"{str(path)!r} has no spectral channels (names like 'S0.0550,00nm' or "
                         f"'T.550nm'); its channels are {list(img.channel_names)}")
    if component is None:
        if len(bands) > 1:
            raise ValueError(f"{str(path)!r} holds several spectral components "
                             f"{sorted(bands)}; pass component=")
        component = next(iter(bands))
    elif component not in bands:
        raise ValueError(f"component {component!r} not in {str(path)!r}; it has {sorted(bands)}")
    entries = sorted(bands[component])
    wl = np.array([w for w, _ in entries])
    if np.any(np.diff(wl) <= 0):
        raise ValueError(f"{str(path)!r}: two {component} channels have the same wavelength")
    names = tuple(n for _, n in entries)
    rgb = img.rgb() if all(c in img.arrays for c in "RGB") else None
    return SpectralImage(wl, img.stack(names), component, names, rgb, img.header)


# --------------------------------------------------------------------------------------------
# PNG preview
# --------------------------------------------------------------------------------------------

TONEMAPS = ("clip", "reinhard")


def write_png_preview(path: Any, rgb_linear: Any, exposure_stops: float = 0.0,
                      tonemap: str = "clip") -> Path:
    """Write an 8-bit sRGB PNG preview of a linear RGB image (matplotlib's ``imsave``).

    Parameters
    ----------
    path : str or pathlib.Path
        Output ``.png`` file.
    rgb_linear : array_like, shape (H, W, 3), (H, W, 4) or (H, W)
        Linear sRGB (a 4th plane is alpha, kept linear in [0, 1]; a 2-D array is grey).
    exposure_stops : float
        Scale by ``2 ** exposure_stops`` before tone mapping [photographic stops].
    tonemap : {"clip", "reinhard"}
        ``"clip"``: clip to [0, 1]; ``"reinhard"``: ``x / (1 + x)`` per channel.

    Notes
    -----
    The tone-mapped linear values are sRGB-encoded with
    :func:`calidea_mi.color.srgb_encode` (colour-science) and rounded to 8 bits. NaN pixels
    become 0.
    """
    import matplotlib.image

    from .color import srgb_encode

    path = _path(path)
    if isinstance(exposure_stops, bool) or not isinstance(exposure_stops, numbers.Real) \
            or not math.isfinite(exposure_stops):
        raise ValueError(f"exposure_stops must be a finite number, got {exposure_stops!r}")
    if tonemap not in TONEMAPS:
        raise ValueError(f"tonemap must be one of {TONEMAPS}, got {tonemap!r}")
    arr = np.asarray(rgb_linear, dtype=np.float64)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    arr = _image_hwc(arr, "rgb_linear", (3, 4)).copy()
    color = np.nan_to_num(arr[..., :3], nan=0.0, posinf=np.inf, neginf=0.0)
    color = np.maximum(color * 2.0 ** float(exposure_stops), 0.0)
    if tonemap == "reinhard":
        color = np.where(np.isinf(color), 1.0, color / (1.0 + color))
    color = np.clip(color, 0.0, 1.0)
    out = [srgb_encode(color)]
    if arr.shape[2] == 4:
        out.append(np.clip(np.nan_to_num(arr[..., 3:], nan=0.0), 0.0, 1.0))
    pixels = np.round(np.concatenate(out, axis=2) * 255.0).astype(np.uint8)
    with atomic_path(path) as tmp:
        matplotlib.image.imsave(str(tmp), pixels, format="png")
    return path
