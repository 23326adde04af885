"""The result of a measurement: a binned reflection-factor spectrum with error bars and its parts."""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..files import read_table_csv, write_table_csv

__all__ = ["MeasuredSpectrum", "merge_batches"]

CSV_COLUMNS = ("wavelength_nm", "reflectance", "stderr", "flat", "one_bounce", "two_bounce", "three_plus")


@dataclass
class MeasuredSpectrum:
    """Reflection factor per wavelength bin (the fraction of the source's power that reaches the
    detector), with its standard error from independent batches.

    Attributes
    ----------
    wavelength_nm : (n,) bin centres [nm]
    values : (n,) reflection factor
    stderr : (n,) standard error of ``values`` (0 where the estimate has no noise)
    flat : (n,) or None, the flat stack's R at the source's incidence (the paper's dashed line)
    components : dict name -> (n,) parts of ``values`` (e.g. one_bounce, two_bounce, three_plus)
    component_stderr : dict name -> (n,) standard error of each component (where known)
    meta : dict, settings and timings (engine, rays, batches, seed, wall_s, partial, ...)
    """

    wavelength_nm: np.ndarray
    values: np.ndarray
    stderr: np.ndarray
    flat: np.ndarray | None = None
    components: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    component_stderr: dict = field(default_factory=dict)

    def __post_init__(self):
        self.wavelength_nm = _column("wavelength_nm", self.wavelength_nm)
        n = self.wavelength_nm.shape
        if (len(self.wavelength_nm) < 1 or not np.all(np.diff(self.wavelength_nm) > 0)
                or not self.wavelength_nm[0] > 0):
            raise ValueError(f"wavelength_nm must be finite, positive and increasing, got {_brief(self.wavelength_nm)}")
        self.values = _column("values", self.values, n)
        self.stderr = _column("stderr", self.stderr, n, error=True)
        if self.flat is not None:
            self.flat = _column("flat", self.flat, n)
        self.components = {k: _column(f"components[{k!r}]", v, n) for k, v in dict(self.components).items()}
        self.component_stderr = {k: _column(f"component_stderr[{k!r}]", v, n, error=True)
                                 for k, v in dict(self.component_stderr).items()}
        unknown = set(self.component_stderr) - set(self.components)
        if unknown:
            raise ValueError(f"component_stderr has entries without a component: {sorted(unknown)}")

    @property
    def partial(self) -> bool:
        return bool(self.meta.get("partial", False))

    def to_numpy(self) -> np.ndarray:
        """(n, 2 + ...) array: wavelength, value, stderr, then flat and components if present."""
        cols = [self.wavelength_nm, self.values, self.stderr]
        if self.flat is not None:
            cols.append(self.flat)
        cols += list(self.components.values())
        return np.column_stack(cols)

    def peak_nm(self, which: str | None = None, window_nm: tuple | None = None) -> float:
        """Wavelength of the maximum of ``values`` (or of a component), optionally in a window."""
        have = (["flat"] if self.flat is not None else []) + list(self.components)
        if which is not None and which not in have:
            raise ValueError(f"peak_nm: which={which!r} is not a part of this spectrum; it has: "
                             f"{', '.join(map(repr, have)) or 'no parts'} (or None: the values)")
        y = self.values if which is None else (self.flat if which == "flat" else self.components[which])
        wl = self.wavelength_nm
        if window_nm is not None and not (isinstance(window_nm, (tuple, list, np.ndarray)) and len(window_nm) == 2):
            raise TypeError(f"peak_nm: window_nm must be (low, high) in nm, got {window_nm!r}")
        mask = np.ones_like(wl, dtype=bool) if window_nm is None else (wl >= window_nm[0]) & (wl <= window_nm[1])
        if not mask.any():
            raise ValueError(f"peak_nm: window_nm={window_nm!r} holds no bin centre "
                             f"({wl[0]:g} to {wl[-1]:g} nm)")
        return float(wl[mask][np.argmax(y[mask])])

    def to_csv(self, path: str | Path, name: str = "path") -> Path:
        """Write the spectrum as CSV, atomically (:func:`calidea_mi.files.write_table_csv`).

        Columns ``wavelength_nm,reflectance,stderr,flat,one_bounce,two_bounce,three_plus``
        (parts this spectrum lacks are empty fields), then ``<component>_stderr`` for the
        components whose standard error is known; ``meta`` as ``# key=value`` lines below the
        header. ``name`` is the flag or parameter named in errors. Returns the path.
        """
        n = len(self.wavelength_nm)
        empty = np.full(n, np.nan)
        columns = {"wavelength_nm": self.wavelength_nm, "reflectance": self.values,
                   "stderr": self.stderr, "flat": empty if self.flat is None else self.flat}
        for comp in CSV_COLUMNS[4:]:
            columns[comp] = self.components.get(comp, empty)
        extra = sorted(set(self.components) - set(CSV_COLUMNS))
        columns.update({comp: self.components[comp] for comp in extra})
        columns.update({f"{comp}_stderr": self.component_stderr[comp]
                        for comp in (*CSV_COLUMNS[4:], *extra) if comp in self.component_stderr})
        return write_table_csv(path, columns, self.meta, name=name)

    @classmethod
    def from_csv(cls, path: str | Path) -> "MeasuredSpectrum":
        """Read a file written by :meth:`to_csv`. Refuses, with one line naming the file, a
        truncated file (:func:`calidea_mi.files.read_table_csv`) and an inconsistent one:
        wavelengths not increasing, a reflectance that is not finite, a negative standard
        error, a part filled in some rows only. ``meta`` values come back as numbers and
        booleans where they read as such."""
        cols, meta = read_table_csv(path, required=CSV_COLUMNS[:3])
        meta.pop("rows", None)
        wl, values, stderr = cols["wavelength_nm"], cols["reflectance"], cols["stderr"]
        if not np.all(np.isfinite(values)):    # the constructor's check, named as the file's column
            raise ValueError(f"{path}: reflectance has empty or non-finite entries (inconsistent file)")
        parts = {}
        for key, col in cols.items():
            if key in CSV_COLUMNS[:3] or np.all(np.isnan(col)):
                continue
            if np.any(np.isnan(col)):
                raise ValueError(f"{path}: column {key!r} is filled in some rows only (inconsistent file)")
            parts[key] = col
        flat = parts.pop("flat", None)
        comp_err = {k[:-len("_stderr")]: v for k, v in parts.items() if k.endswith("_stderr")}
        comps = {k: v for k, v in parts.items() if not k.endswith("_stderr")}
        try:
            return cls(wl, values, stderr, flat, comps, {k: _meta_value(v) for k, v in meta.items()},
                       comp_err)
        except ValueError as e:
            raise ValueError(f"{path}: {e} (inconsistent file)") from None

    def to_sd(self, name: str = "calidea_mi spectrum"):
        """The reflection factor as a ``colour.SpectralDistribution`` that colour-science
        integrates as it is: ``colour.sd_to_XYZ(res.to_sd(), illuminant=D65)`` equals
        ``100 * calidea_mi.color.spectrum_to_XYZ(res.wavelength_nm, res.values)``
        (:func:`calidea_mi.color.integrable_sd`: half-nanometre bin centres are linearly
        interpolated onto whole nanometres). Mind the illuminant: colour-science's default is
        E (equal energy), calidea_mi's D65; pass ``illuminant=colour.SDS_ILLUMINANTS["D65"]``.
        """
        from ..color import integrable_sd
        return integrable_sd(self.wavelength_nm, self.values, name)


    # ------------------------------------------------------------------ sweeps (labelled, merged)
    def to_xarray(self):
        """The spectrum as an ``xarray.Dataset`` over ``wavelength_nm``: ``reflectance``,
        ``stderr``, ``flat`` and each component with its ``<name>_stderr`` (NaN where
        unknown); ``meta`` as attributes (numbers, strings and booleans)."""
        import xarray as xr
        n = len(self.wavelength_nm)
        nan = np.full(n, np.nan)
        data = {"reflectance": self.values, "stderr": self.stderr,
                "flat": self.flat if self.flat is not None else nan}
        for name in dict.fromkeys([*CSV_COLUMNS[4:], *self.components]):
            data[name] = self.components.get(name, nan)
            data[f"{name}_stderr"] = self.component_stderr.get(name, nan)
        attrs = {k: v for k, v in self.meta.items() if isinstance(v, (str, bool, int, float))}
        ds = xr.Dataset({k: ("wavelength_nm", np.asarray(v, dtype=np.float64)) for k, v in data.items()},
                        coords={"wavelength_nm": self.wavelength_nm}, attrs=attrs)
        ds["wavelength_nm"].attrs["units"] = "nm"
        for k in data:
            ds[k].attrs["units"] = "1"
        return ds

    @classmethod
    def merge(cls, *spectra: "MeasuredSpectrum") -> "MeasuredSpectrum":
        """One estimate from runs of the same point with different seeds: the mean weighted by
        each run's rays, with ``stderr = sqrt(sum_i (n_i / N)^2 stderr_i^2)`` (independent runs).

        k runs of N rays give the same estimate, statistically, as one run of kN rays. The runs
        must share the wavelength grid, the flat reference and every ``meta`` entry that
        defines the measurement (all but :data:`RUN_META`: engine, polarization, sample, ...),
        must each say how many rays they traced, and must not share a seed (merged runs
        included: ``meta['seeds']`` lists them), so that none is counted twice.
        """
        if len(spectra) == 1 and not isinstance(spectra[0], MeasuredSpectrum):
            spectra = tuple(spectra[0])
        if not spectra or not all(isinstance(s, MeasuredSpectrum) for s in spectra):
            raise TypeError("merge needs one or more MeasuredSpectrum")
        first = spectra[0]
        for s in spectra[1:]:
            if s.wavelength_nm.shape != first.wavelength_nm.shape or not np.allclose(
                    s.wavelength_nm, first.wavelength_nm, rtol=ROUND_TRIP, atol=0.0):
                raise ValueError("merge: the spectra have different wavelength grids")
            if (s.flat is None) != (first.flat is None) or (
                    s.flat is not None and not np.allclose(s.flat, first.flat, rtol=ROUND_TRIP, atol=1e-12)):
                raise ValueError("merge: the spectra have different flat references (not the same point)")
            _check_same_point(first.meta, s.meta)
        seeds = [seed for s in spectra for seed in _run_seeds(s.meta)]
        if len(spectra) > 1 and None not in seeds and len(set(map(str, seeds))) < len(seeds):
            raise ValueError(f"merge: runs with the same seed are not independent (a run merged twice?), got "
                             f"seeds {seeds}")
        if len(spectra) > 1 and not all("rays" in s.meta for s in spectra):
            raise ValueError("merge: every run must record its rays (meta 'rays') to be weighted by them, got "
                             f"{[s.meta.get('rays') for s in spectra]}")
        rays = np.array([float(s.meta.get("rays", 1)) for s in spectra])
        w = rays / rays.sum()

        def mean(arrays):
            return sum(wi * np.asarray(x) for wi, x in zip(w, arrays))

        def error(arrays):
            return np.sqrt(sum((wi * np.asarray(x)) ** 2 for wi, x in zip(w, arrays)))

        values, stderr = mean([s.values for s in spectra]), error([s.stderr for s in spectra])
        comps, comp_err = {}, {}
        for name in first.components:
            if all(name in s.components for s in spectra):
                comps[name] = mean([s.components[name] for s in spectra])
                if all(name in s.component_stderr for s in spectra):
                    comp_err[name] = error([s.component_stderr[name] for s in spectra])
        meta = dict(first.meta)
        meta.update(rays=int(rays.sum()), batches=sum(int(s.meta.get("batches", 0)) for s in spectra),
                    seeds=" ".join(map(str, seeds)), merged=len(spectra),
                    partial=any(s.partial for s in spectra))
        meta.pop("seed", None)
        return cls(first.wavelength_nm, values, stderr, first.flat, comps, meta, comp_err)


def _brief(a: np.ndarray) -> str:
    """An array on one short line (its first and last entries)."""
    flat = np.asarray(a, dtype=np.float64).ravel()       # not array2string: print options vary
    parts = [f"{x:g}" for x in flat] if flat.size <= 8 else \
        [*(f"{x:g}" for x in flat[:3]), "...", *(f"{x:g}" for x in flat[-3:])]
    return f"[{', '.join(parts)}]" if np.ndim(a) else parts[0]


def _column(name: str, value, shape=None, error: bool = False) -> np.ndarray:
    """``value`` as a 1-d float64 array (of ``shape``), finite; a standard error (``error``)
    non-negative, NaN allowed (one batch has none)."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be an array of numbers, got {value!r}") from None
    if a.ndim != 1 or (shape is not None and a.shape != shape):
        want = "a 1-d array" if shape is None else f"shape {shape} (that of wavelength_nm)"
        raise ValueError(f"{name} must be {want}, got shape {a.shape}: {_brief(a)}")
    bad = (a < 0) | np.isinf(a) if error else ~np.isfinite(a)
    if np.any(bad):
        what = "non-negative (NaN: unknown)" if error else "finite"
        raise ValueError(f"{name} must be {what}, got {_brief(a)}")
    return a


#: how far two copies of one number may differ after a CSV round trip (9 significant digits:
#: 1.4e-9 measured on a flat reference), or both rounded
ROUND_TRIP = 1e-8

#: ``meta`` entries that describe one run rather than the point measured (a merge sums or lists
#: them); so do the ledger's counts (``n_*``) and fluxes (``*_flux``), and the command line of a
#: CLI run (``command``, ``cli.*``: its --out and --seed differ by design; the point's own
#: entries say what it measured)
RUN_META = frozenset({"rays", "batches", "spp", "seed", "seeds", "merged", "partial", "wall_s", "setup_s",
                      "command"})


def _is_run_meta(key: str) -> bool:
    return key in RUN_META or key.startswith(("n_", "cli.")) or key.endswith("_flux")


def _check_same_point(a: dict, b: dict) -> None:
    """Refuse to merge runs whose meta says they measured different things (a mesh, the
    polarization model, the engine: a flat reference alone does not depend on them)."""
    for key in sorted((set(a) | set(b)) - {k for k in set(a) | set(b) if _is_run_meta(k)}):
        if key not in a or key not in b or not _same_value(a[key], b[key]):
            raise ValueError(f"merge: the runs measured different points: {key}={a.get(key)!r} against "
                             f"{b.get(key)!r}")


def _same_value(x, y) -> bool:
    """Meta values alike: numbers by value (15 and 15.0; a CSV round trip to ``ROUND_TRIP``),
    else as text."""
    if isinstance(x, numbers.Real) and isinstance(y, numbers.Real) and not isinstance(x, bool) \
            and not isinstance(y, bool):
        return math.isclose(float(x), float(y), rel_tol=ROUND_TRIP, abs_tol=0.0) or float(x) == float(y)
    return str(x) == str(y)


def _run_seeds(meta: dict) -> list:
    """The seeds of the runs in one spectrum (``seeds`` of a merge, else its ``seed``)."""
    if "seeds" in meta:
        return [None if s == "None" else s for s in str(meta["seeds"]).split()]
    return [meta.get("seed")]


def _meta_value(text: str):
    """A meta entry read back from CSV: int, float, bool or None where it reads as one."""
    special = {"True": True, "False": False, "None": None}
    if text in special:
        return special[text]
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def merge_batches(batch_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error over independent, equally sized batches (axis 0)."""
    b = np.asarray(batch_values, dtype=np.float64)
    k = b.shape[0]
    mean = b.mean(axis=0)
    if k < 2:
        return mean, np.full(mean.shape, np.nan)
    return mean, b.std(axis=0, ddof=1) / math.sqrt(k)
