"""What the ``calidea`` commands share: the flag vocabulary, checks of CLI values (naming the
flag), memory estimates, output handling, and the settings recorded in every output.

The vocabulary (one meaning per flag in every command):

- ``--incidence DEG [DEG ...]``: one or more angles [deg];
  ``--incidence-range START STOP STEP``: the angles START, START + STEP, ... up to STOP
  (STOP included when it falls on the grid).
- ``--wavelengths NM [NM ...]``: sample wavelengths [nm]; ``--wavelength-range START STOP STEP``
  likewise.
- counts (``--rays``, ``--triangles``, ``--batches``) accept ``1e6``-style numbers.
"""
from __future__ import annotations

import contextlib
import math
import re
from pathlib import Path

import numpy as np

from .. import resources
from ..validate import MAX_SEED, finite_number, ray_count, reworded, whole_number, whole_text

#: most points of a printed grid (--wavelength-range, --incidence-range)
MAX_GRID_POINTS = 100_000
#: bytes per mesh triangle while a sample is built (measured: 150 B for build_mesh, 210 B for a
#: forward-engine sample at 1e6 triangles; rounded up)
BYTES_PER_TRIANGLE = 256
#: bytes per (wavelength, angle) entry of ``Stack.reflectance`` per layer (complex temporaries)
BYTES_PER_R_ENTRY = 64


# ----------------------------------------------------------------------- parsing and checks
def number(flag: str, value, minimum=None, maximum=None, strict_min=False, strict_max=False) -> float:
    """A CLI value (str or number) as a finite float, or a ValueError naming ``flag``."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ValueError(f"{flag} must be a number, got {value!r}") from None
    return finite_number(flag, value, minimum, maximum, strict_min, strict_max)


def count(flag: str, value, minimum: int = 1, maximum: int | None = None) -> int:
    """A whole number such as ``1e6`` within ``[minimum, maximum]``, naming ``flag``."""
    return whole_number(flag, value, minimum, maximum)


def seed(value, flag: str = "--seed") -> int:
    """A run's seed: a whole number in [0, :data:`calidea_mi.validate.MAX_SEED`]."""
    return whole_number(flag, value, 0, MAX_SEED)


def rays(value, flag: str = "--rays", batches: int | None = None, batches_flag: str = "--batches",
         default=None) -> int:
    """Source rays (or samples) of one run: 1 .. :data:`calidea_mi.validate.MAX_RAYS`, and where
    ``batches`` (the checked count of ``batches_flag``) is given, at least one per batch and a
    multiple of it (:func:`~calidea_mi.validate.ray_count`). ``value`` None (not typed) is
    ``default``, rounded down to a multiple of ``batches``: the user asked for no exact count."""
    if value is None:
        n = ray_count(flag, default, 1)
        if batches is not None and n >= batches:
            n -= n % batches
        return n
    try:
        n = ray_count(flag, value, 1)
    except ValueError as e:
        raise ValueError(str(e).replace("different seeds", "different --seed")) from None
    if batches is not None and n < batches:
        fewer = f" or fewer {batches_flag}" if batches_flag.startswith("-") else ""
        raise ValueError(f"{flag} {whole_text(n)} is fewer than {batches_flag} {whole_text(batches)}: every batch "
                         f"needs at least one ray (give more {flag}{fewer})")
    if batches is not None:
        ray_count(flag, n, 1, batches, batches_flag)
    return n


def check_memory(what: str, nbytes: float) -> None:
    """Refuse work whose estimated memory ``nbytes`` exceeds 80 % of the available memory;
    ``what`` names the flags and values that ask for it."""
    free = resources.available_memory_bytes()
    if nbytes > 0.8 * free:
        raise ValueError(f"{what} needs about {_gib(nbytes)} of memory, more than the "
                         f"{_gib(free)} available; ask for less")


def _gib(nbytes: float) -> str:
    return f"{nbytes / 2 ** 30:.3g} GiB" if nbytes >= 2 ** 28 else f"{nbytes / 2 ** 20:.3g} MiB"


def triangles(value, cells: int = 1, lattice: str = "square", flag: str = "--triangles") -> int:
    """Triangles per cell: at least the lattice's minimum, and a mesh of ``cells`` such cells
    that fits in memory."""
    from ..geometry import min_triangles_per_cell

    lo = min_triangles_per_cell(lattice)
    n = whole_number(flag, value, lo, 2 ** 31 - 1)
    check_memory(f"{flag} {n:.3g}" + (f" x {cells} cells" if cells > 1 else ""),
                 float(n) * cells * BYTES_PER_TRIANGLE)
    return n


#: DimpleLattice parameter -> the flag of :func:`add_dip_geometry` that sets it
GEOMETRY_FLAGS = {"period_um": "--period-um", "radius_um": "--radius-um", "depth_um": "--depth-um",
                  "lattice": "--lattice"}


def add_dip_geometry(p) -> None:
    """The dimple lattice's flags (``calidea mesh``, ``calidea brdf``); defaults: the paper's."""
    p.add_argument("--period-um", metavar="UM", help="lattice period a [um] (default 133)")
    p.add_argument("--radius-um", metavar="UM", help="dip radius r [um] (default 44)")
    p.add_argument("--depth-um", metavar="UM", help="dip depth [um], <= radius (default: radius, a hemisphere)")
    p.add_argument("--lattice", choices=["square", "hexagonal"], help="default: square")


def dip_geometry(args) -> dict:
    """The geometry flags given (:func:`add_dip_geometry`) as DimpleLattice keywords, each a
    finite number named by its flag (the ranges are DimpleLattice's to check: its messages say
    why, e.g. depth in (0, radius], and :data:`GEOMETRY_FLAGS` names them)."""
    given = {k: getattr(args, k) for k in GEOMETRY_FLAGS if getattr(args, k, None) is not None}
    return {k: v if k == "lattice" else number(GEOMETRY_FLAGS[k], v) for k, v in given.items()}


def refuse_mesh_on_flat(flat_flag: str, mesh_flags: dict) -> None:
    """Refuse a mesh flag given (``{flag: value or None}``) with a flat measurement (``flat_flag``
    names how it was asked for): the flat stack has no mesh, the value would be recorded and
    ignored."""
    given = [f"{flag} {value}" for flag, value in mesh_flags.items() if value is not None]
    if given:
        raise ValueError(f"{given[0]}: {flat_flag} measures the flat stack, which has no mesh (drop one)")


def check_preset(preset, triangles_flag: str | None, preset_flag: str = "--preset") -> None:
    """Refuse a mesh ``preset`` together with a triangle count (``triangles_flag``: the flag that
    gave one, or None): the preset fixes the mesh, so the count would be ignored."""
    if preset and triangles_flag:
        raise ValueError(f"{preset_flag} {preset} fixes the mesh (352 triangles per cell); drop {triangles_flag}")


def grid(flag: str, values, max_points: int = MAX_GRID_POINTS) -> np.ndarray:
    """``(start, stop, step)`` -> START, START + STEP, ... <= STOP (STOP included when it falls
    on the grid within 1e-9 of a step), each to 15 significant digits: 0.1 0.3 0.1 is 0.1, 0.2,
    0.3 as typed (0.30000000000000004 was stored, and a store of --incidence 0.3 refused)."""
    start, stop, step = (number(flag, v) for v in values)
    if not step > 0:
        raise ValueError(f"{flag} START STOP STEP needs STEP > 0, got {step:g}")
    if stop < start:
        raise ValueError(f"{flag} START STOP STEP needs START <= STOP, got {start:g} > {stop:g}")
    n = math.floor((stop - start) / step + 1e-9) + 1
    if n > max_points:
        raise ValueError(f"{flag} {start:g} {stop:g} {step:g} gives {n:.3g} points (the grid alone needs "
                         f"{_gib(8.0 * n)}); at most {max_points}")
    return np.array([float(f"{x:.15g}") for x in start + step * np.arange(n)])


def add_incidence(p, default: list, range_default: list | None = None, what: str = "") -> None:
    """``--incidence DEG [DEG ...]`` and ``--incidence-range START STOP STEP`` (either)."""
    g = p.add_mutually_exclusive_group()
    shown = " ".join(f"{a:g}" for a in default) if range_default is None else \
        "--incidence-range " + " ".join(f"{a:g}" for a in range_default)
    g.add_argument("--incidence", nargs="+", metavar="DEG",
                   help=f"incidence angle(s) [deg], space- or comma-separated{what} (default {shown})")
    g.add_argument("--incidence-range", nargs=3, metavar=("START", "STOP", "STEP"),
                   help="incidence angles START..STOP (included when on the grid) by STEP [deg]")
    p.set_defaults(_incidence_default=default, _incidence_range_default=range_default)


def incidence_flag(args) -> str:
    """The flag that gave the angles: ``--incidence-range`` if it (or its default) did."""
    if args.incidence is None and (args.incidence_range is not None
                                   or args._incidence_range_default is not None):
        return "--incidence-range"
    return "--incidence"


def split_commas(values, flag: str):
    """``["0,15", "30", "45 60"]`` -> ``["0", "15", "30", "45", "60"]``: a list flag takes its
    values space- or comma-separated, a quoted ``"45 60"`` too (None stays None). An empty
    entry (``10,,20``, ``10,``, ``""``) is refused, naming ``flag``: it is a value left out, not a gap."""
    if values is None:
        return None
    joined = " ".join(map(str, values)).strip()
    parts = re.split(r"\s*,\s*|\s+", joined) if joined else []
    if "" in parts or any(not str(v).strip() for v in values):      # (an unset "$VAR": 15 "")
        raise ValueError(f"{flag} {joined!r} has an empty entry (a comma with no value on one side); give each value")
    return parts


def incidence_angles(args) -> np.ndarray:
    """The angles [deg] of ``--incidence`` (space- or comma-separated) or ``--incidence-range``,
    each in [0, 90), none given twice."""
    if args.incidence is not None:
        flag, angles = "--incidence", [number("--incidence", a) for a in split_commas(args.incidence, "--incidence")]
    elif args.incidence_range is not None:
        flag, angles = "--incidence-range", grid("--incidence-range", args.incidence_range)
    elif args._incidence_range_default is not None:
        flag, angles = "--incidence-range", grid("--incidence-range", args._incidence_range_default)
    else:
        flag, angles = "--incidence", list(args._incidence_default)
    angles = np.asarray(angles, dtype=np.float64)
    bad = angles[(angles < 0) | (angles >= 90)]
    if bad.size:
        raise ValueError(f"{flag} angles must be in [0, 90) deg, got {bad[0]:g}")
    distinct_angles(flag, angles)
    return angles


def distinct_angles(flag: str, angles, label=float, what: str = "") -> None:
    """Refuse an angle given twice, and two angles with the same ``label(angle)`` (the file or
    column ``what`` named with ``{angle:g}``): one output would silently replace the other."""
    seen: dict = {}
    for a in map(float, angles):
        key = label(a)
        if key in seen and seen[key] == a:
            raise ValueError(f"{flag} repeats {a:g}: give each angle once")
        if key in seen:
            raise ValueError(f"{flag} {seen[key]:.10g} and {a:.10g} both give the {what} {key!r}: "
                             f"give angles that differ in their first 6 significant digits")
        seen[key] = a


def add_wavelengths(p, range_default: list) -> None:
    """``--wavelengths NM [NM ...]`` and ``--wavelength-range START STOP STEP`` (either)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--wavelengths", nargs="+", metavar="NM", help="wavelengths [nm]")
    g.add_argument("--wavelength-range", nargs=3, metavar=("START", "STOP", "STEP"),
                   help="wavelengths START..STOP (included when on the grid) by STEP [nm] "
                        f"(default {' '.join(f'{w:g}' for w in range_default)})")
    p.set_defaults(_wavelength_range_default=range_default)


#: wavelengths [nm] the CLI accepts: soft X-ray to far infrared (a guard against typos such as
#: the old ``--wavelengths START STOP STEP`` syntax)
WAVELENGTH_LIMITS_NM = (1.0, 1e6)


def wavelengths_nm(args) -> np.ndarray:
    """The wavelengths [nm] of ``--wavelengths`` or ``--wavelength-range``."""
    lo, hi = WAVELENGTH_LIMITS_NM
    if args.wavelengths is not None:
        wl = np.array([number("--wavelengths", w) for w in args.wavelengths])
        bad = wl[(wl < lo) | (wl > hi)]
        if bad.size:
            raise ValueError(f"--wavelengths {bad[0]:g} nm is outside {lo:g}-{hi:g} nm (for a grid "
                             f"START STOP STEP use --wavelength-range)")
        return wl
    flag = "--wavelength-range"
    wl = grid(flag, args.wavelength_range or args._wavelength_range_default)
    if wl[0] < lo or wl[-1] > hi:
        raise ValueError(f"{flag} must lie within {lo:g}-{hi:g} nm, got {wl[0]:g}-{wl[-1]:g}")
    return wl


@contextlib.contextmanager
def flag_names(mapping: dict, leading: dict | None = None):
    """Re-raise a library's ValueError/TypeError with its parameter names replaced by the CLI
    flags of ``mapping`` (``{"width_nm": "--bin-nm"}``; ``method='analytic'`` reads
    ``--method analytic``, as typed), and those of ``leading`` only where the message begins
    with them (``{"store": "--store"}``: a word used in other messages too): the library keeps
    its checks, the user reads the flags they typed."""
    try:
        yield
    except (ValueError, TypeError) as e:
        text = str(e)
        for name, flag in (leading or {}).items():
            text = re.sub(rf"^{re.escape(name)}(?=[\s:=])", flag, text)
        for name, flag in mapping.items():
            text = re.sub(rf"(?<![\w-]){re.escape(name)}=(?:'([^']*)'|\[([^\]]*)\]|(?=\S))",
                          lambda m: f"{flag} " + (m.group(1) or (m.group(2) or "").replace(",", "")), text)
            text = re.sub(rf"(?<![\w-]){re.escape(name)}(?!\w)", flag, text)
        if text == str(e):
            raise
        raise reworded(e, text) from e


# ----------------------------------------------------------------------------------- outputs
def output_folder(flag: str, path) -> Path:
    """A folder for outputs (:func:`calidea_mi.files.output_folder`, naming ``flag``)."""
    from .. import files
    return files.output_folder(path, flag)


def csv_with_plot(flag: str, path) -> tuple[Path, Path]:
    """``--out X.csv`` -> (X.csv, X.png); anything but a .csv name is refused (the plot beside it
    would otherwise overwrite it or get a confusing name)."""
    if path is None or str(path).strip() == "":
        raise ValueError(f"{flag} must be a file path, got {path!r}")
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{flag} {str(p)!r} is a directory; give a file name such as "
                         f"{str(p / 'spectrum.csv')!r}")
    if p.suffix.lower() != ".csv":
        raise ValueError(f"{flag} must end in .csv (a PNG plot is written beside it), got {str(p)!r}")
    return p, p.with_suffix(".png")


def with_suffix(flag: str, path, suffixes: tuple[str, ...], what: str = ""):
    """``path`` if its name ends in one of ``suffixes`` (``(".exr",)``), else a ValueError naming
    ``flag`` and the path (a file written under a wrong suffix is unreadable by name, and may
    replace another tool's file); None stays None."""
    if path is None:
        return None
    if Path(str(path)).is_dir():
        raise ValueError(f"{flag} {str(path)!r} is a directory; give a file name ending in {suffixes[0]}")
    if Path(str(path)).suffix.lower() not in suffixes or not Path(str(path)).stem:
        allowed = " or ".join(suffixes)
        raise ValueError(f"{flag} must end in {allowed}{what}, got {str(path)!r}")
    return path


def per_angle(path: Path, angle_deg: float) -> Path:
    """``s.csv`` -> ``s_15deg.csv``."""
    return path.with_name(f"{path.stem}_{angle_deg:g}deg{path.suffix}")


@contextlib.contextmanager
def locks(outputs: dict):
    """Hold :func:`calidea_mi.files.output_lock` of every ``{flag: path}`` while the block runs."""
    from .. import files
    with contextlib.ExitStack() as stack:
        for flag, path in outputs.items():
            if path is not None:
                stack.enter_context(files.output_lock(path, flag))
        yield


def settings_meta(args) -> dict:
    """The parsed arguments as CSV ``# key=value`` entries (``cli.rays=1e6``, ...): the command
    and its full settings, seed included."""
    meta = {"command": f"calidea {args.command}"}
    for key, value in sorted(vars(args).items()):
        if key.startswith("_") or key in ("command", "debug"):
            continue
        if isinstance(value, (list, tuple)):
            value = " ".join(str(v) for v in value)
        meta[f"cli.{key}"] = value
    return meta


# ------------------------------------------------------------------------------------- peaks
def component_peak_nm(result, name: str) -> float | None:
    """The peak wavelength of component ``name`` if it is significantly above zero, else None.

    Significant: its maximum exceeds 3 x its standard error there
    (``result.component_stderr[name]``); where the error is unknown, its maximum must be
    positive and not ~0 against the total (> 1e-9 of the total's maximum)."""
    values = result.components.get(name)
    if values is None or values.size == 0 or not np.any(np.isfinite(values)):
        return None
    i = int(np.nanargmax(values))
    peak = float(values[i])
    stderr = result.component_stderr.get(name)
    if stderr is not None and np.isfinite(stderr[i]):
        if not peak > 3.0 * float(stderr[i]):
            return None
    elif not peak > 1e-9 * max(float(np.nanmax(result.values)), 1e-300):
        return None
    return float(result.wavelength_nm[i])
