"""What a fit is fitted to: one or more measured spectra (wavelength, value, optional standard
error, incidence angle)."""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..validate import finite_number

__all__ = ["Measurement", "as_measurements"]


@dataclass(frozen=True)
class Measurement:
    """One measured spectrum.

    Attributes
    ----------
    wavelength_nm : (n,) increasing wavelengths [nm]
    values : (n,) reflection factor
    stderr : (n,) or None, standard errors (None: unknown, estimated from the fit's residuals)
    incidence_deg : float, source incidence [deg]
    """

    wavelength_nm: np.ndarray
    values: np.ndarray
    stderr: np.ndarray | None
    incidence_deg: float

    def __post_init__(self):
        self._check_and_set()

    def _check_and_set(self, where: str = "measurement", rows=None, value_name: str = "values"):
        """Check the arrays (naming ``where``, the column and the first bad point: ``rows`` the
        file's line numbers, else the index) and store them as float arrays."""
        wl = np.asarray(self.wavelength_nm, dtype=np.float64).ravel()
        v = np.asarray(self.values, dtype=np.float64).ravel()
        if wl.size < 2 or v.shape != wl.shape:
            raise ValueError(f"{where}: wavelength_nm ({wl.size}) and {value_name} ({v.size}) must be two or "
                             "more points of the same length")
        _check_points(wl, v, where, rows, value_name)
        if wl[-1] < 20.0:                  # (a spectrum in micrometres fitted as nanometres warned only by its chi^2)
            warnings.warn(f"{where}: wavelength_nm spans {wl[0]:g}-{wl[-1]:g}: micrometres? calidea_mi's wavelengths "
                          f"are in nm (multiply by 1000)", stacklevel=4)
        object.__setattr__(self, "wavelength_nm", wl)
        object.__setattr__(self, "values", v)
        if self.stderr is not None:
            s = np.asarray(self.stderr, dtype=np.float64).ravel()
            if s.shape != wl.shape or np.all(np.isnan(s)):
                s = None
            else:
                bad = np.flatnonzero(~(np.isfinite(s) & (s > 0)))
                if bad.size:
                    raise ValueError(f"{where}: stderr at {_at(bad[0], rows)} is {float(s[bad[0]])!r}; it must be positive "
                                     "and finite where given (drop the column to estimate the noise from the residuals)")
            object.__setattr__(self, "stderr", s)
        finite_number("incidence_deg", self.incidence_deg, 0.0, 90.0, strict_max=True)
        object.__setattr__(self, "incidence_deg", float(self.incidence_deg))

    @classmethod
    def from_csv(cls, path, incidence_deg: float | None = None) -> "Measurement":
        """A CSV with ``wavelength_nm`` and ``reflectance`` (or ``value``) columns, optional
        ``stderr``; the incidence from ``incidence_deg`` or the file's ``# incidence_deg=`` line."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"measurement file {str(path)!r} does not exist")
        cols, meta, rows = _read_columns(path)
        value_key = next((k for k in ("reflectance", "value", "values") if k in cols), None)
        if "wavelength_nm" not in cols or value_key is None:
            raise ValueError(f"{path}: needs columns wavelength_nm and reflectance (or value); got {sorted(cols)}")
        if incidence_deg is None:
            if "incidence_deg" not in meta:
                raise ValueError(f"{path}: no '# incidence_deg=' line; give the incidence (--incidence)")
            try:
                incidence_deg = float(meta["incidence_deg"])
            except ValueError:
                raise ValueError(f"{path}: its '# incidence_deg=' line gives {meta['incidence_deg']!r}, not a number; "
                                 f"fix it or give the incidence (--incidence)") from None
        else:
            _warn_if_other_incidence(str(path), incidence_deg, meta.get("incidence_deg"))
        stderr = cols.get("stderr")
        if stderr is not None and (np.all(~np.isfinite(stderr)) or np.all(stderr == 0)):
            stderr = None
        m = object.__new__(cls)
        for k, v in (("wavelength_nm", cols["wavelength_nm"]), ("values", cols[value_key]), ("stderr", stderr),
                     ("incidence_deg", incidence_deg)):
            object.__setattr__(m, k, v)
        m._check_and_set(str(path), rows, value_key)
        return m

    @classmethod
    def from_spectrum(cls, spectrum, incidence_deg: float | None = None) -> "Measurement":
        """From a :class:`~calidea_mi.spectrometer.MeasuredSpectrum` (its meta's incidence)."""
        inc = incidence_deg if incidence_deg is not None else spectrum.meta.get("incidence_deg")
        if incidence_deg is not None:
            _warn_if_other_incidence("the spectrum", incidence_deg, spectrum.meta.get("incidence_deg"))
        if inc is None:
            raise ValueError("measurement: the spectrum's meta has no incidence_deg; pass incidence_deg")
        s = np.asarray(spectrum.stderr, dtype=np.float64)
        ok = np.all(np.isfinite(s)) and np.all(s > 0)
        return cls(spectrum.wavelength_nm, spectrum.values, s if ok else None, float(inc))


def _warn_if_other_incidence(what: str, given, recorded) -> None:
    """Warn where an incidence given for a measurement differs from the one it records (a fit at
    45 deg of a spectrum measured at 15 is silently another fit)."""
    try:
        differs = recorded is not None and abs(float(given) - float(recorded)) > 1e-9
    except (TypeError, ValueError):
        return                                  # the given one is checked (and refused) later
    if differs:
        warnings.warn(f"{what} records incidence_deg={float(recorded):g}; fitting it at the incidence given, "
                      f"{float(given):g} deg", stacklevel=3)


def _at(i: int, rows=None) -> str:
    """Where point ``i`` is: the file's line (``rows``) or the array index."""
    return f"line {rows[i]}" if rows is not None else f"index {i}"


def _check_points(wl, v, where: str, rows=None, value_name: str = "values") -> None:
    """Refuse the first non-finite or non-positive wavelength, wavelength not above the one before
    (unsorted or duplicate) and non-finite value, naming ``where``, the column and the point."""
    bad = np.flatnonzero(~np.isfinite(wl) | (wl <= 0))
    if bad.size:
        raise ValueError(f"{where}: wavelength_nm at {_at(bad[0], rows)} is {float(wl[bad[0]])!r}; it must be positive "
                         "and finite")
    bad = np.flatnonzero(np.diff(wl) <= 0)
    if bad.size:
        i = bad[0] + 1
        raise ValueError(f"{where}: wavelength_nm at {_at(i, rows)} is {wl[i]:g}, not above the {wl[i - 1]:g} before "
                         "it; wavelengths must be increasing (sorted, no duplicates)")
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        raise ValueError(f"{where}: {value_name} at {_at(bad[0], rows)} is {float(v[bad[0]])!r}; values must be finite")


def _read_columns(path: Path):
    """Columns, ``# key=value`` lines and each data row's line number of a CSV (header first or
    after the comments); a cell that is no number is refused naming the line and column."""
    from ..files import csv_lines
    lines, meta = csv_lines(path, complete=False)      # (a measurement's CSV may lack the final newline)
    if not lines:
        raise ValueError(f"{path}: no data")
    names = [c.strip() for c in lines[0][1].split(",")]
    if len(set(names)) != len(names):        # (the last of two 'reflectance' columns was fitted)
        raise ValueError(f"{path}: duplicate column names in the header {names}")
    rows = []
    for lineno, line in lines[1:]:
        cells = line.split(",")
        if len(cells) != len(names):
            raise ValueError(f"{path} line {lineno}: {len(cells)} cells, but the header has {len(names)} columns")
        rows.append([_cell(path, lineno, name, x) for name, x in zip(names, cells)])
    count = meta.get("rows")
    if count is not None and count.isdigit() and int(count) != len(rows):     # (a calidea CSV, cut short)
        raise ValueError(f"{path}: {len(rows)} table rows, the file says rows={count} (truncated file?)")
    arr = np.array(rows, dtype=np.float64).reshape(len(rows), len(names))
    return {n: arr[:, i] for i, n in enumerate(names)}, meta, [n for n, _ in lines[1:]]


def _cell(path: Path, lineno: int, column: str, text: str) -> float:
    """One CSV cell as a float (blank: NaN), or a ValueError naming the file, line and column."""
    if not text.strip():
        return np.nan
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{path} line {lineno}, column {column}: {text.strip()!r} is not a number") from None


def as_measurements(measurement, incidence_deg=None, name: str = "measurement") -> list[Measurement]:
    """One or several measurements from Measurement, MeasuredSpectrum, a CSV path, a
    ``(wavelength, value[, stderr])`` tuple, a dict with those keys, or a list of these; a
    list that gives one file (or object) twice is refused, naming ``name``."""
    if isinstance(measurement, list):
        incs = incidence_deg if isinstance(incidence_deg, (list, tuple)) else [incidence_deg] * len(measurement)
        if len(incs) != len(measurement):
            raise ValueError(f"incidence_deg: {len(incs)} angles for {len(measurement)} measurements")
        _given_once(measurement, name)
        return [m for x, inc in zip(measurement, incs) for m in as_measurements(x, inc)]
    if isinstance(measurement, Measurement):
        return [measurement]
    if isinstance(measurement, (str, Path)):
        return [Measurement.from_csv(measurement, incidence_deg)]
    if hasattr(measurement, "wavelength_nm") and hasattr(measurement, "meta"):
        return [Measurement.from_spectrum(measurement, incidence_deg)]
    if isinstance(measurement, dict):
        missing = [k for k in ("wavelength_nm", "values") if k not in measurement]
        if missing:
            raise ValueError(f"measurement: a dict needs keys wavelength_nm and values (stderr, incidence_deg "
                             f"optional); missing {', '.join(missing)} in {sorted(measurement)}")
        inc = measurement.get("incidence_deg", incidence_deg)
        return [Measurement(measurement["wavelength_nm"], measurement["values"], measurement.get("stderr"),
                            _need_incidence(inc))]
    if isinstance(measurement, tuple) and len(measurement) in (2, 3):
        return [Measurement(measurement[0], measurement[1], measurement[2] if len(measurement) == 3 else None,
                            _need_incidence(incidence_deg))]
    raise TypeError(f"measurement must be a Measurement, MeasuredSpectrum, CSV path, (wavelength, value[, stderr]) "
                    f"tuple or a list of them, got {type(measurement).__name__}")


def _given_once(items: list, name: str) -> None:
    """Refuse a file (the same file, however spelled) or an object given twice: counted as two
    independent measurements, its error bars would shrink by 1/sqrt(2) for nothing."""
    from ..files import same_file
    for j, b in enumerate(items):
        for a in items[:j]:
            paths = isinstance(a, (str, Path)) and isinstance(b, (str, Path))
            if (paths and same_file(a, b)) or a is b:
                shown = f"the file {str(b)!r}" if paths else f"item {j} (the same object as an earlier one)"
                raise ValueError(f"{name}: {shown} is given twice; each measurement counts once "
                                 f"(twice would shrink the error bars as if it were new data)")


def _need_incidence(inc):
    if inc is None:
        raise ValueError("incidence_deg is needed for a measurement given as arrays")
    return inc
