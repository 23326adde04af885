"""Optical materials: complex refractive index n + ik as a function of vacuum wavelength.

Every material answers ``nk(wavelength_nm)`` with NumPy (complex128, float64 reference) and
``nk_drjit(wavelength_nm)`` with Dr.Jit arrays (for the Mitsuba plugins), from one set of
parameters. ``k >= 0`` means absorbing (time convention exp(-i omega t), see
:mod:`calidea_mi.optics.solver`). Wavelengths are vacuum wavelengths in nanometres.

Built-in names (``material("chitin")``): ``chitin`` (n = 1.56, the paper's value, Sec. IV),
``chitin_pillars`` (n = 1.40, the paper's effective index of the pillar/air layer), ``air``,
``vacuum``, ``bk7`` and ``fused_silica`` (Sellmeier, Schott / Malitson coefficients).
:data:`MITSUBA_IORS` is Mitsuba's own table of named constant indices (``dielectric``'s
``int_ior="bk7"`` is 1.5046, not the dispersive ``bk7`` above): the plugins' ``int_ior`` /
``ext_ior`` accept those names, as ``dielectric`` does.
"""
from __future__ import annotations

import csv
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = [
    "Material", "ConstantIndex", "Cauchy", "Sellmeier", "Tabulated",
    "material", "as_material", "builtin_names", "check_wavelengths", "register_material",
    "register_material_type", "MITSUBA_IORS", "mitsuba_ior",
]


def check_wavelengths(wavelength_nm: Any, name: str = "wavelength_nm") -> np.ndarray:
    """Return ``wavelength_nm`` as a float64 array, refusing non-finite or non-positive values, and
    what is not numbers (:func:`~calidea_mi.validate.number_array`)."""
    from ..validate import number_array
    wl = number_array(name, wavelength_nm)
    bad = ~np.isfinite(wl) | (wl <= 0)
    if np.any(bad):
        raise ValueError(f"{name} must be finite and > 0 nm, got {float(wl[bad].flat[0])!r}")
    return wl


def _real(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


class Material:
    """Base class: a refractive index n + ik over a wavelength range [nm]."""

    name: str = "material"
    #: Wavelength range [nm] where the material is defined; ``None`` means everywhere.
    wavelength_range_nm: tuple[float, float] | None = None
    #: Whether a ``dr.freeze``-recorded kernel may evaluate it (no uploaded tables).
    freezable: bool = True

    def nk(self, wavelength_nm: Any) -> np.ndarray:
        """Complex index n + ik (complex128) at ``wavelength_nm`` [nm], broadcast shape."""
        wl = check_wavelengths(wavelength_nm)
        self._check_range(wl)
        return self._nk(wl)

    def nk_drjit(self, wavelength_nm: Any):
        """Complex index as a :class:`~calidea_mi.optics.cmath.DrComplex` of Dr.Jit arrays.

        No range check happens inside a kernel: callers check the range once (e.g. a plugin
        against Mitsuba's wavelength range) with :meth:`check_range`.
        """
        raise NotImplementedError

    def is_constant(self) -> bool:
        """True when the index does not depend on wavelength."""
        return False

    def prepare_drjit(self, float_type) -> None:
        """Upload any table this material needs as ``float_type`` arrays, ahead of tracing
        (a recorded or frozen kernel may not copy host data)."""

    def check_range(self, lo_nm: float, hi_nm: float, who: str = "material") -> None:
        """Raise ``ValueError`` unless the material is defined on [lo_nm, hi_nm]."""
        self._check_range(np.array([lo_nm, hi_nm]), who)

    def _check_range(self, wl: np.ndarray, who: str | None = None) -> None:
        rng = self.wavelength_range_nm
        if rng is None or wl.size == 0:
            return
        lo, hi = float(np.min(wl)), float(np.max(wl))
        if lo < rng[0] or hi > rng[1]:
            bad = lo if lo < rng[0] else hi
            raise ValueError(
                f"{who or 'wavelength_nm'}: {bad:g} nm is outside the range of material "
                f"{self.name!r} ({rng[0]:g}-{rng[1]:g} nm)")

    def _nk(self, wl: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def to_json(self) -> Any:
        """JSON form (see :func:`as_material`)."""
        raise NotImplementedError


@dataclass(frozen=True)
class ConstantIndex(Material):
    """A non-dispersive index n + ik (``k >= 0``)."""

    n: float
    k: float = 0.0
    name: str = field(default="", compare=False)

    def __post_init__(self):
        n = _real(self.n, "index n")
        k = _real(self.k, "index k")
        if n < 0:
            raise ValueError(f"index n must be >= 0, got {n!r}")
        if k < 0:
            raise ValueError(f"index k must be >= 0 (k > 0 absorbs), got {k!r}")
        if n == 0 and k == 0:
            raise ValueError("index n + ik must not be 0")
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "k", k)
        if not self.name:
            object.__setattr__(self, "name", f"{n:g}" if k == 0 else f"{n:g}+{k:g}i")

    def _nk(self, wl):
        return np.full(wl.shape, complex(self.n, self.k))

    def nk_drjit(self, wavelength_nm):
        from .cmath import DrComplex
        return DrComplex(self.n, self.k)

    def is_constant(self) -> bool:
        return True

    def to_json(self):
        return self.n if self.k == 0 else [self.n, self.k]


@dataclass(frozen=True)
class Cauchy(Material):
    """Cauchy dispersion n(l) = A + B / l^2 + C / l^4 with l in micrometres, constant k."""

    A: float
    B: float = 0.0
    C: float = 0.0
    k: float = 0.0
    name: str = field(default="cauchy", compare=False)
    wavelength_range_nm: tuple[float, float] | None = None

    def __post_init__(self):
        for p in ("A", "B", "C", "k"):
            object.__setattr__(self, p, _real(getattr(self, p), f"cauchy {p}"))
        if self.k < 0:
            raise ValueError(f"cauchy k must be >= 0, got {self.k!r}")
        _check_range_param(self)
        lo, hi = self.wavelength_range_nm or (200.0, 20000.0)
        # n is quadratic in u = 1 / l^2: its least value in the range is at an end or at the vertex
        # u = -B / 2C (the ends alone passed A=1, B=-1.2, C=0.3, whose n is -0.2 at 707 nm)
        u_ends = sorted((1.0 / (hi * 1e-3) ** 2, 1.0 / (lo * 1e-3) ** 2))
        u_test = list(u_ends)
        if self.C != 0 and u_ends[0] < -self.B / (2 * self.C) < u_ends[1]:
            u_test.append(-self.B / (2 * self.C))
        n_test = np.array([self.A + u * (self.B + u * self.C) for u in u_test])
        if np.any(n_test <= 0):
            worst = u_test[int(np.argmin(n_test))]
            raise ValueError(f"cauchy coefficients give n <= 0 in its range ({float(n_test.min()):.3g} at "
                             f"{1e3 / math.sqrt(worst):.4g} nm): A={self.A}, B={self.B}, C={self.C}")

    def _n(self, wl_nm):
        inv2 = 1.0 / (wl_nm * 1e-3) ** 2
        return self.A + inv2 * (self.B + inv2 * self.C)

    def _nk(self, wl):
        return self._n(wl) + 1j * self.k

    def nk_drjit(self, wavelength_nm):
        from .cmath import DrComplex
        inv2 = 1.0 / (wavelength_nm * 1e-3) ** 2
        return DrComplex(self.A + inv2 * (self.B + inv2 * self.C), self.k)

    def to_json(self):
        d = {"type": "cauchy", "A": self.A, "B": self.B, "C": self.C, "k": self.k}
        if self.wavelength_range_nm:
            d["range_nm"] = list(self.wavelength_range_nm)
        return d


@dataclass(frozen=True)
class Sellmeier(Material):
    """Sellmeier dispersion n^2(l) = 1 + sum_i B_i l^2 / (l^2 - C_i), l in um, C_i in um^2."""

    B: tuple[float, ...]
    C: tuple[float, ...]
    k: float = 0.0
    name: str = field(default="sellmeier", compare=False)
    wavelength_range_nm: tuple[float, float] | None = None

    def __post_init__(self):
        B = tuple(_real(b, "sellmeier B") for b in self.B)
        C = tuple(_real(c, "sellmeier C") for c in self.C)
        if len(B) != len(C) or not B:
            raise ValueError(f"sellmeier B and C must have the same non-zero length, got {len(B)} and {len(C)}")
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "k", _real(self.k, "sellmeier k"))
        if self.k < 0:
            raise ValueError(f"sellmeier k must be >= 0, got {self.k!r}")
        _check_range_param(self)
        lo, hi = self.wavelength_range_nm or (200.0, 20000.0)
        poles = [1e3 * math.sqrt(c) for b, c in zip(B, C) if b != 0 and c > 0 and lo <= 1e3 * math.sqrt(c) <= hi]
        if poles:          # (the band of n^2 < 0 below a weak pole is narrower than the grid's steps)
            raise ValueError(f"sellmeier coefficients have a resonance at {poles[0]:g} nm, inside {lo:g}-{hi:g} nm "
                             f"(n is infinite there); set range_nm to where the formula holds")
        grid = np.geomspace(lo, hi, 257)
        if np.any(self._n2(grid) <= 0):
            raise ValueError(f"sellmeier coefficients give n^2 <= 0 between {lo:g} and {hi:g} nm "
                             "(a resonance C_i inside the range?); set range_nm")

    def _n2(self, wl_nm):
        l2 = (wl_nm * 1e-3) ** 2
        n2 = 1.0
        for b, c in zip(self.B, self.C):
            n2 = n2 + b * l2 / (l2 - c)
        return n2

    def _nk(self, wl):
        return np.sqrt(self._n2(wl)) + 1j * self.k

    def nk_drjit(self, wavelength_nm):
        import drjit as dr
        from .cmath import DrComplex
        return DrComplex(dr.sqrt(self._n2(wavelength_nm)), self.k)

    def to_json(self):
        d = {"type": "sellmeier", "B": list(self.B), "C": list(self.C), "k": self.k}
        if self.wavelength_range_nm:
            d["range_nm"] = list(self.wavelength_range_nm)
        return d


@dataclass(frozen=True, eq=False)
class Tabulated(Material):
    """Tabulated n, k, linearly interpolated in wavelength; refuses wavelengths off the table."""

    wavelength_nm: np.ndarray
    n: np.ndarray
    k: np.ndarray
    name: str = "tabulated"
    source: str | None = None
    freezable = False  # its tables are Dr.Jit variables created outside the kernel

    def __post_init__(self):
        wl = np.asarray(self.wavelength_nm, dtype=np.float64).ravel()
        n = np.asarray(self.n, dtype=np.float64).ravel()
        k = np.asarray(self.k, dtype=np.float64).ravel()
        if not (wl.size == n.size == k.size) or wl.size < 2:
            raise ValueError(f"tabulated material {self.name!r}: wavelength, n and k need the same "
                             f"length >= 2, got {wl.size}, {n.size}, {k.size}")
        if not (np.all(np.isfinite(wl)) and np.all(np.isfinite(n)) and np.all(np.isfinite(k))):
            raise ValueError(f"tabulated material {self.name!r}: non-finite value in the table")
        if np.any(wl <= 0) or np.any(np.diff(wl) <= 0):
            raise ValueError(f"tabulated material {self.name!r}: wavelengths must be > 0 and strictly increasing")
        if np.any(n < 0) or np.any(k < 0) or np.any((n == 0) & (k == 0)):
            raise ValueError(f"tabulated material {self.name!r}: needs n >= 0, k >= 0, n + ik != 0")
        for attr, v in (("wavelength_nm", wl), ("n", n), ("k", k)):
            v.setflags(write=False)
            object.__setattr__(self, attr, v)
        object.__setattr__(self, "wavelength_range_nm", (float(wl[0]), float(wl[-1])))

    @classmethod
    def from_csv(cls, path: str | Path, name: str | None = None, wavelength_unit: str = "nm") -> "Tabulated":
        """Read a CSV with columns wavelength, n, k (header line optional; ``#`` comments).

        ``wavelength_unit`` is ``"nm"`` or ``"um"``.
        """
        scale = {"nm": 1.0, "um": 1e3}.get(wavelength_unit)
        if scale is None:
            raise ValueError(f"wavelength_unit must be 'nm' or 'um', got {wavelength_unit!r}")
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"tabulated material: no such CSV file {str(path)!r}")
        rows = []
        with path.open(newline="") as fh:
            for i, row in enumerate(csv.reader(fh)):
                if not row or row[0].lstrip().startswith("#"):
                    continue
                try:
                    vals = [float(x) for x in row[:3]]
                except ValueError:
                    if not rows:  # header line
                        continue
                    raise ValueError(f"{path}: line {i + 1}: not numbers: {row!r}") from None
                if len(vals) == 2:
                    vals.append(0.0)
                if len(vals) != 3:
                    raise ValueError(f"{path}: line {i + 1}: need wavelength, n[, k], got {row!r}")
                rows.append(vals)
        arr = np.array(rows, dtype=np.float64).reshape(-1, 3)
        return cls(arr[:, 0] * scale, arr[:, 1], arr[:, 2], name=name or path.stem, source=str(path))

    def _nk(self, wl):
        return (np.interp(wl, self.wavelength_nm, self.n)
                + 1j * np.interp(wl, self.wavelength_nm, self.k))

    def nk_drjit(self, wavelength_nm):
        import drjit as dr
        from .cmath import DrComplex
        if dr.depth_v(wavelength_nm) > 1:  # a Mitsuba Spectrum: one lane per wavelength
            lanes = [self.nk_drjit(wavelength_nm[i]) for i in range(len(wavelength_nm))]
            Spectrum = type(wavelength_nm)
            return DrComplex(Spectrum(*[c.re for c in lanes]), Spectrum(*[c.im for c in lanes]))
        Float = type(wavelength_nm)
        UInt = dr.uint32_array_t(Float)
        table_wl, table_n, table_k = self._tables(Float)
        size = len(self.wavelength_nm)
        wl = dr.clip(wavelength_nm, float(self.wavelength_nm[0]), float(self.wavelength_nm[-1]))
        idx = UInt(dr.binary_search(0, size - 2, lambda i: dr.gather(Float, table_wl, i + 1) < wl))
        x0 = dr.gather(Float, table_wl, idx)
        w = (wl - x0) / (dr.gather(Float, table_wl, idx + 1) - x0)

        def lerp(table):
            return dr.lerp(dr.gather(Float, table, idx), dr.gather(Float, table, idx + 1), w)

        return DrComplex(lerp(table_n), lerp(table_k))

    def prepare_drjit(self, float_type) -> None:
        self._tables(float_type)

    def _tables(self, Float):
        cache = self.__dict__.setdefault("_drjit_tables", {})
        if Float not in cache:
            import drjit as dr
            tables = tuple(Float(x) for x in (self.wavelength_nm, self.n, self.k))
            dr.eval(tables)
            cache[Float] = tables
        return cache[Float]

    def to_json(self):
        """The table itself, in nm (not its CSV's path: a path relative to where the stack was
        read from broke when the JSON was saved elsewhere, and a table read in um came back as
        nm)."""
        return {"type": "tabulated", "name": self.name, "wavelength_nm": self.wavelength_nm.tolist(),
                "n": self.n.tolist(), "k": self.k.tolist()}


def _check_range_param(mat):
    rng = mat.wavelength_range_nm
    if rng is None:
        return
    lo, hi = (float(x) for x in rng)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"{mat.name}: range_nm must be (lo, hi) with 0 < lo < hi, got {rng!r}")
    object.__setattr__(mat, "wavelength_range_nm", (lo, hi))


_BUILTINS: dict[str, Material] = {
    "chitin": ConstantIndex(1.56, name="chitin"),
    "chitin_pillars": ConstantIndex(1.40, name="chitin_pillars"),
    "air": ConstantIndex(1.0, name="air"),
    "vacuum": ConstantIndex(1.0, name="vacuum"),
    # Schott N-BK7 catalogue coefficients, valid 300-2500 nm.
    "bk7": Sellmeier((1.03961212, 0.231792344, 1.01046945),
                     (0.00600069867, 0.0200179144, 103.560653),
                     name="bk7", wavelength_range_nm=(300.0, 2500.0)),
    # Malitson (1965) fused silica, valid 210-3710 nm.
    "fused_silica": Sellmeier((0.6961663, 0.4079426, 0.8974794),
                              (0.0684043 ** 2, 0.1162414 ** 2, 9.896161 ** 2),
                              name="fused_silica", wavelength_range_nm=(210.0, 3710.0)),
}


_TYPES: dict[str, Any] = {}  # extra dict "type"s: name -> builder(dict, base_dir) -> Material


def register_material(mat: Material) -> None:
    """Make ``mat`` a built-in, by its (lower-case) ``name``; a name taken refuses."""
    key = mat.name.strip().lower()
    if key in _BUILTINS and _BUILTINS[key] is not mat:
        raise ValueError(f"material name {mat.name!r} is already a built-in material")
    _BUILTINS[key] = mat


def register_material_type(kind: str, builder) -> None:
    """Let :func:`as_material` build dicts ``{"type": kind, ...}`` with ``builder(dict, base_dir)``."""
    _TYPES[kind.lower()] = builder


#: Mitsuba 3's named indices of refraction (``dielectric``'s ``int_ior`` / ``ext_ior`` names), as
#: in Mitsuba's ``include/mitsuba/render/ior.h`` (float32 there, so written as float32 here).
MITSUBA_IORS: dict[str, float] = {name: float(np.float32(n)) for name, n in {
    "vacuum": 1.0, "helium": 1.000036, "hydrogen": 1.000132, "air": 1.000277, "carbon dioxide": 1.00045,
    "water": 1.3330, "acetone": 1.36, "ethanol": 1.361, "carbon tetrachloride": 1.461, "glycerol": 1.4729,
    "benzene": 1.501, "silicone oil": 1.52045, "bromine": 1.661, "water ice": 1.31, "fused quartz": 1.458,
    "pyrex": 1.470, "acrylic glass": 1.49, "polypropylene": 1.49, "bk7": 1.5046, "sodium chloride": 1.544,
    "amber": 1.55, "pet": 1.5750, "diamond": 2.419}.items()}


def mitsuba_ior(name: str) -> float | None:
    """The index Mitsuba's ``dielectric`` gives the name ``name`` (case-insensitive), or None."""
    return MITSUBA_IORS.get(name.strip().lower()) if isinstance(name, str) else None


def builtin_names() -> list[str]:
    """Names accepted by :func:`material`."""
    return sorted(_BUILTINS)


def material(name: str) -> Material:
    """A built-in material by name (case-insensitive)."""
    if not isinstance(name, str):
        raise TypeError(f"material name must be a string, got {name!r}")
    try:
        return _BUILTINS[name.strip().lower()]
    except KeyError:
        raise ValueError(f"unknown material {name!r}; built-in materials: {', '.join(builtin_names())}") from None


def as_material(spec: Any, what: str = "index", base_dir: str | Path | None = None) -> Material:
    """Build a :class:`Material` from any accepted form.

    Accepted: a :class:`Material`; a real number n; a complex number n + ik; a pair ``[n, k]``;
    a built-in name; or a dict ``{"type": "constant"|"cauchy"|"sellmeier"|"tabulated", ...}``
    (tabulated: ``"csv": path`` relative to ``base_dir``, or inline ``wavelength_nm``, ``n``,
    ``k`` lists; cauchy/sellmeier: optional ``"range_nm": [lo, hi]``).
    """
    if isinstance(spec, Material):
        return spec
    if isinstance(spec, str):
        return material(spec)
    if isinstance(spec, bool):
        raise TypeError(f"{what} must be a number, [n, k], a material name or a dict, got {spec!r}")
    if isinstance(spec, numbers.Real):
        return _constant(float(spec), 0.0, what)
    if isinstance(spec, numbers.Complex):
        return _constant(spec.real, spec.imag, what)
    if isinstance(spec, (list, tuple)) and len(spec) == 2 and all(
            isinstance(x, numbers.Real) and not isinstance(x, bool) for x in spec):
        return _constant(float(spec[0]), float(spec[1]), what)
    if isinstance(spec, dict):
        return _material_from_dict(spec, what, base_dir)
    raise TypeError(f"{what} must be a number, [n, k], a material name or a dict, got {spec!r}")


def _constant(n: float, k: float, what: str) -> ConstantIndex:
    if not (math.isfinite(n) and math.isfinite(k)):
        raise ValueError(f"{what} must be finite, got n={n!r}, k={k!r}")
    try:
        return ConstantIndex(n, k)
    except ValueError as e:
        raise ValueError(f"{what}: {e}") from None


def _material_from_dict(d: dict, what: str, base_dir) -> Material:
    d = dict(d)
    kind = str(d.pop("type", "")).lower()
    rng = d.pop("range_nm", None)
    rng = tuple(rng) if rng is not None else None
    name = d.pop("name", None)
    if kind in _TYPES:
        if name:
            d["name"] = name
        if rng is not None:
            d["range_nm"] = rng
        return _TYPES[kind](d, base_dir)
    allowed = {"constant": {"n", "k"}, "cauchy": {"A", "B", "C", "k"}, "sellmeier": {"B", "C", "k"},
               "tabulated": {"csv", "wavelength_nm", "n", "k", "wavelength_unit"}}
    if kind not in allowed:
        raise ValueError(f"{what}: unknown material type {kind!r}; allowed: {', '.join([*allowed, *_TYPES])}")
    unknown = set(d) - allowed[kind]
    if unknown:
        raise ValueError(f"{what}: unknown key(s) {sorted(unknown)} for a {kind} material; "
                         f"allowed: {sorted(allowed[kind])}")
    extra = {"name": name} if name else {}
    try:
        if kind == "constant":
            return ConstantIndex(d["n"], d.get("k", 0.0), **extra)
        if kind == "cauchy":
            return Cauchy(d["A"], d.get("B", 0.0), d.get("C", 0.0), d.get("k", 0.0),
                          wavelength_range_nm=rng, **extra)
        if kind == "sellmeier":
            return Sellmeier(tuple(d["B"]), tuple(d["C"]), d.get("k", 0.0), wavelength_range_nm=rng, **extra)
        if "csv" in d:
            path = Path(d["csv"])
            if base_dir is not None and not path.is_absolute():
                path = Path(base_dir) / path
            return Tabulated.from_csv(path, name=name, wavelength_unit=d.get("wavelength_unit", "nm"))
        scale = {"nm": 1.0, "um": 1e3}.get(d.get("wavelength_unit", "nm"))
        if scale is None:
            raise ValueError(f"{what}: wavelength_unit must be 'nm' or 'um', got {d['wavelength_unit']!r}")
        return Tabulated(np.asarray(d["wavelength_nm"], dtype=np.float64) * scale, d["n"], d["k"],
                         name=name or "tabulated")
    except KeyError as e:
        raise ValueError(f"{what}: a {kind} material needs key {e.args[0]!r}") from None
