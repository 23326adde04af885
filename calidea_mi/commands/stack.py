"""``calidea stack``: reflectance table of a multilayer (the paper's by default), with each
angle's peak wavelength found on a fine evaluation (not the printed grid)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..validate import reworded
from . import _common

HELP = "print R(lambda) of a stack (JSON file, default: the paper's 12-layer mirror) and its peaks"

POLARIZATIONS = ("unpolarized", "s", "p")
#: the coarse search step [nm] and the final resolution [nm] of :func:`peak_wavelength_nm`
PEAK_SEARCH_STEP_NM = 0.5
PEAK_RESOLUTION_NM = 0.001


def add_arguments(p) -> None:
    """The flags of ``calidea stack`` (``calidea stack -h`` lists them)."""
    p.add_argument("--stack", metavar="FILE.json", help="stack JSON file (default: the paper's stack)")
    _common.add_incidence(p, default=[0.0, 15.0, 45.0])
    _common.add_wavelengths(p, range_default=[380.0, 780.0, 20.0])
    p.add_argument("--polarization", default="unpolarized", choices=POLARIZATIONS)
    p.add_argument("--csv", metavar="FILE.csv", help="also write the table as CSV (settings and peaks in its header)")


def reflectance_table(stack, wavelengths_nm, angles_deg, polarization="unpolarized") -> np.ndarray:
    """R as an array (len(wavelengths), len(angles))."""
    return np.asarray(stack.reflectance(np.asarray(wavelengths_nm)[:, None], np.asarray(angles_deg),
                                        polarization=polarization), dtype=np.float64)


def peak_wavelength_nm(stack, angle_deg: float, lo_nm: float, hi_nm: float,
                       polarization: str = "unpolarized") -> float:
    """Wavelength [nm] of the maximum of R in [lo_nm, hi_nm], to :data:`PEAK_RESOLUTION_NM`.

    A search every :data:`PEAK_SEARCH_STEP_NM` finds the highest sample; a grid at the final
    resolution over the two steps around it gives the peak. Independent of any printed grid.
    """
    if hi_nm <= lo_nm:
        return float(lo_nm)

    def best(wl):
        return wl[int(np.argmax(reflectance_table(stack, wl, [angle_deg], polarization)[:, 0]))]

    n = int(np.ceil((hi_nm - lo_nm) / PEAK_SEARCH_STEP_NM)) + 1
    coarse = best(np.linspace(lo_nm, hi_nm, n))
    step = (hi_nm - lo_nm) / (n - 1)
    a, b = max(lo_nm, coarse - step), min(hi_nm, coarse + step)
    fine = np.linspace(a, b, int(round((b - a) / PEAK_RESOLUTION_NM)) + 1)
    return float(best(fine))


def load_stack(path):
    """The stack of ``--stack`` (the paper's if None)."""
    from ..optics import Stack
    if path is None:
        return Stack.paper()
    if Path(path).is_dir():
        raise ValueError(f"--stack {str(path)!r} is a folder; give a stack JSON file")
    try:
        return Stack.load(path)
    except (ValueError, TypeError) as e:
        raise reworded(e, f"--stack {str(path)!r}: {e}") from e


def check_table_size(stack, wavelengths_nm, angles_deg) -> None:
    """Refuse a table whose evaluation would not fit in memory (naming the flags)."""
    entries = len(wavelengths_nm) * len(angles_deg) * max(1, len(stack.layers))
    _common.check_memory(f"{len(wavelengths_nm)} wavelengths x {len(angles_deg)} angles "
                         f"(--wavelengths/--wavelength-range, --incidence)",
                         entries * _common.BYTES_PER_R_ENTRY)


def print_table(stack, wavelengths_nm, angles_deg, polarization: str = "unpolarized",
                file=None) -> tuple[np.ndarray, np.ndarray]:
    """Print the R table and the fine peaks of each angle; returns (R, peaks_nm)."""
    file = file or sys.stdout
    R = reflectance_table(stack, wavelengths_nm, angles_deg, polarization)
    lo, hi = float(np.min(wavelengths_nm)), float(np.max(wavelengths_nm))
    peaks = np.array([peak_wavelength_nm(stack, a, lo, hi, polarization) for a in angles_deg])
    print(f"# {len(stack.layers)} layers, incident {stack.incident.name}, substrate "
          f"{stack.substrate.name}; {polarization} reflectance", file=file)
    print("wavelength_nm " + " ".join(f"R({a:g}deg)".rjust(11) for a in angles_deg), file=file)
    for w, row in zip(wavelengths_nm, R):
        print(f"{w:13.1f} " + " ".join(f"{x:11.5f}" for x in row), file=file)
    print("peak_nm       " + " ".join(f"{p:11.2f}" for p in peaks)
          + f"   (maximum in {lo:g}-{hi:g} nm, to {PEAK_RESOLUTION_NM:g} nm)", file=file)
    return R, peaks


def column_name(angle_deg: float) -> str:
    """The CSV column of an angle: ``R_22p5deg`` (a name pandas and genfromtxt keep as it is)."""
    return f"R_{angle_deg:g}deg".replace(".", "p").replace("-", "m")


def write_csv(path, wavelengths_nm, angles_deg, R, peaks_nm, meta: dict | None = None):
    """The table as CSV through :func:`calidea_mi.files.write_table_csv`, the peaks in its header
    (one column per angle: :func:`run` refuses angles whose columns collide)."""
    from .. import files
    columns = {"wavelength_nm": wavelengths_nm}
    columns.update({column_name(a): R[:, i] for i, a in enumerate(angles_deg)})
    meta = dict(meta or {})
    meta.update({"peak_nm_" + column_name(a)[2:]: f"{p:.3f}" for a, p in zip(angles_deg, peaks_nm)})
    return files.write_table_csv(path, columns, meta=meta, name="--csv")


def run(args) -> int:
    """Run ``calidea stack`` on the parsed ``args``; returns the exit status."""
    from .. import files

    stack = load_stack(args.stack)
    angles = _common.incidence_angles(args)
    wl = _common.wavelengths_nm(args)
    check_table_size(stack, wl, angles)
    if args.csv is None:
        print_table(stack, wl, angles, args.polarization)
        return 0
    _common.with_suffix("--csv", args.csv, (".csv",))
    _common.distinct_angles(_common.incidence_flag(args), angles, column_name, "CSV column")
    files.check_outputs({"--csv": args.csv}, inputs={"--stack": args.stack})
    with files.output_lock(args.csv, "--csv"):
        R, peaks = print_table(stack, wl, angles, args.polarization)
        write_csv(args.csv, wl, angles, R, peaks, meta=_common.settings_meta(args))
    print(f"wrote {args.csv}", file=sys.stderr)
    return 0
