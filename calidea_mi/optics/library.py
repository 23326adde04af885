"""Dispersive literature materials, each with its source, and a reader of refractiveindex.info files.

The constant indices of the paper (``chitin`` = 1.56, ``chitin_pillars`` = 1.40) stay in
:mod:`calidea_mi.optics.materials`; this module adds measured dispersion and absorption as
published, registered as built-in names (``material("melanin_stavenga")``, or
``layer_0_material="melanin_stavenga"`` in a plugin):

===================== ========================================================================
``chitin_leertouwer``  Cauchy n = 1.517 + 8.80e3 nm^2 / l^2, k = 0 (butterfly wing chitin;
                       Leertouwer, Wilts & Stavenga 2011, Opt. Express 19, 24061)
``melanin_stavenga``   n = 1.648 + 2.37e4 nm^2 / l^2, k = 0.56 exp(-l / 270 nm)
                       (Stavenga et al. 2015, Materials Today: Proceedings; see below)
``water_daimon``       4-term Sellmeier, distilled water at 20.0 C, 182-1129 nm
                       (Daimon & Masumura 2007, Appl. Opt. 46, 3811)
``silver_jc``          tabulated n, k, 368-821 nm (Johnson & Christy 1972, Phys. Rev. B 6, 4370)
``gold_jc``            tabulated n, k, 368-821 nm (Johnson & Christy 1972)
``bk7``                Schott N-BK7 Sellmeier (already in :mod:`~calidea_mi.optics.materials`)
``fused_silica``       Malitson 1965 Sellmeier (already in :mod:`~calidea_mi.optics.materials`)
===================== ========================================================================

:func:`read_refractiveindex_yaml` turns a file of the refractiveindex.info database (downloaded
by the user; nothing is fetched at run time) into a material: ``tabulated nk / n / k`` entries
and ``formula 1`` to ``formula 9`` (:class:`RefractiveIndexFormula`). Wavelengths in those files
are in micrometres; every material here answers in nanometres, like the rest of calidea_mi.

Checks of the typed numbers against a second statement (tests/test_library.py):
chitin's Cauchy fit against the same paper's measured n = 1.572, 1.552, 1.541 at 400, 500,
600 nm; water's coefficients as other copies of Daimon & Masumura's 20.0 C fit state them, and
n_D = 1.3333 (handbook: 1.3330) with Abbe number 55.7; the metal tables against the values
quoted for Johnson & Christy at 633 nm (see the CSV headers). The melanin coefficients and
the pinpoint of the 2015 reference could not be checked offline: the fit gives n(400 nm) =
1.796, as other work quoting Stavenga's melanin fit (~1.79 at 400 nm) states.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
import numpy as np

from ..spectral import MITSUBA_RANGE_NM
from .materials import (Cauchy, Material, Sellmeier, Tabulated, _real, material, register_material,
                        register_material_type)

__all__ = ["CauchyExponential", "RefractiveIndexFormula", "read_refractiveindex_yaml", "LIBRARY",
           "library_names", "DATA_DIR"]

#: Folder of the shipped tables (``calidea_mi/data``).
DATA_DIR = Path(__file__).resolve().parent.parent / "data"


@dataclass(frozen=True)
class CauchyExponential(Material):
    """n(l) = A + B / l^2 and k(l) = a exp(-l / b), l the vacuum wavelength [nm].

    The form Stavenga and co-workers fit to pigmented biological tissue (melanin): a Cauchy
    real part and an exponentially decaying absorption.

    Parameters
    ----------
    A : float
        Index at infinite wavelength.
    B_nm2 : float
        Cauchy coefficient [nm^2].
    k_amplitude : float
        a, the extinction extrapolated to l = 0 (>= 0).
    k_decay_nm : float
        b, the decay length of k [nm] (> 0).
    wavelength_range_nm : (float, float) or None
        Where the fit may be used [nm].
    """

    A: float
    B_nm2: float = 0.0
    k_amplitude: float = 0.0
    k_decay_nm: float = 1.0
    name: str = field(default="cauchy_exponential", compare=False)
    wavelength_range_nm: tuple[float, float] | None = None
    source: str = field(default="", compare=False)

    def __post_init__(self):
        for p in ("A", "B_nm2", "k_amplitude", "k_decay_nm"):
            object.__setattr__(self, p, _real(getattr(self, p), f"{self.name} {p}"))
        if self.k_amplitude < 0 or self.k_decay_nm <= 0:
            raise ValueError(f"{self.name}: needs k_amplitude >= 0 and k_decay_nm > 0, got "
                             f"{self.k_amplitude!r} and {self.k_decay_nm!r}")
        _set_range(self, self.wavelength_range_nm)
        lo, hi = self.wavelength_range_nm or (200.0, 20000.0)
        if np.any(self._nk(np.array([lo, hi])).real <= 0):
            raise ValueError(f"{self.name}: A={self.A}, B_nm2={self.B_nm2} give n <= 0 in {lo:g}-{hi:g} nm")

    def _nk(self, wl):
        return self.A + self.B_nm2 / wl ** 2 + 1j * (self.k_amplitude * np.exp(-wl / self.k_decay_nm))

    def nk_drjit(self, wavelength_nm):
        import drjit as dr
        from .cmath import DrComplex
        return DrComplex(self.A + self.B_nm2 / dr.square(wavelength_nm),
                         self.k_amplitude * dr.exp(-wavelength_nm / self.k_decay_nm))

    def to_json(self):
        d = {"type": "cauchy_exponential", "A": self.A, "B_nm2": self.B_nm2,
             "k_amplitude": self.k_amplitude, "k_decay_nm": self.k_decay_nm, "name": self.name}
        if self.wavelength_range_nm:
            d["range_nm"] = list(self.wavelength_range_nm)
        return d


def _set_range(mat, rng):
    if rng is None:
        return
    lo, hi = (float(x) for x in rng)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"{mat.name}: wavelength range must be (lo, hi) with 0 < lo < hi, got {rng!r}")
    object.__setattr__(mat, "wavelength_range_nm", (lo, hi))


# ---------------------------------------------------------------- refractiveindex.info formulas
#: formula number -> (what it gives, minimum coefficient count, whether the tail is in pairs)
_FORMULAS = {1: ("n2", 1, True), 2: ("n2", 1, True), 3: ("n2", 1, True), 4: ("n2", 5, True),
             5: ("n", 1, True), 6: ("n", 1, True), 7: ("n", 1, False), 8: ("n2", 1, False),
             9: ("n2", 1, False)}
_MAX_COEFFS = {7: 6, 8: 4, 9: 6}


def _formula_poles_nm(number: int, c) -> list[float]:
    """Wavelengths [nm] where formula ``number`` divides by zero (its terms with a non-zero
    numerator; formula 7's fixed 1 / (lambda^2 - 0.028) always)."""
    def at(l2):                                    # (a pole at lambda^2 = l2 [um^2], if real)
        return [1e3 * math.sqrt(l2)] if isinstance(l2, float) and l2 > 0 else []
    tail = list(zip(c[1::2], c[2::2]))
    if number in (1, 2):
        return [p for b, r in tail if b != 0 for p in at(float(r * r if number == 1 else r))]
    if number == 4:
        poles = []
        for a, base, e in [(c[1], c[3], c[4])] + ([(c[5], c[7], c[8])] if len(c) > 5 else []):
            try:
                v = base ** e                         # (a negative base to an even power is real)
            except (ZeroDivisionError, OverflowError):
                continue
            if a != 0 and not isinstance(v, complex):
                poles += at(float(v))
        return poles
    if number == 6:
        return [p for a, b in tail if a != 0 and b > 0 for p in at(1.0 / b)]
    if number == 7:
        return at(0.028)
    if number in (8, 9):
        poles = at(float(c[2])) if c[1] != 0 else []
        if number == 9 and len(c) > 5 and c[3] != 0 and c[5] <= 0:      # (lambda - C5)^2 + C6 = 0
            poles += [1e3 * (c[4] + s * math.sqrt(-c[5])) for s in (-1.0, 1.0) if c[4] + s * math.sqrt(-c[5]) > 0]
        return poles
    return []


def _formula(number: int, c, lam, power):
    """The refractiveindex.info dispersion formula ``number`` at ``lam`` [um]: n, or n^2 (see
    :data:`_FORMULAS`); ``power(x, y)`` is the array library's x**y. Coefficients ``c`` are
    C1.. of the database's formula sheet, 0-based here."""
    l2 = lam * lam
    tail = lambda start: zip(c[start::2], c[start + 1::2])  # noqa: E731
    if number in (1, 2):
        out = 1.0 + c[0]
        for b, r in tail(1):
            out = out + b * l2 / (l2 - (r * r if number == 1 else r))
        return out
    if number in (3, 5):
        out = c[0] + 0.0 * lam
        for a, e in tail(1):
            out = out + a * power(lam, e)
        return out
    if number == 4:
        out = c[0] + c[1] * power(lam, c[2]) / (l2 - c[3] ** c[4])
        if len(c) > 5:
            out = out + c[5] * power(lam, c[6]) / (l2 - c[7] ** c[8])
        for a, e in tail(9):
            out = out + a * power(lam, e)
        return out
    if number == 6:
        out = 1.0 + c[0]
        for a, b in tail(1):
            out = out + a / (b - 1.0 / l2)
        return out
    if number == 7:
        d = 1.0 / (l2 - 0.028)
        return c[0] + c[1] * d + c[2] * d * d + c[3] * l2 + c[4] * l2 * l2 + c[5] * l2 * l2 * l2
    if number == 8:
        x = c[0] + c[1] * l2 / (l2 - c[2]) + c[3] * l2
        return (1.0 + 2.0 * x) / (1.0 - x)
    # 9
    return c[0] + c[1] / (l2 - c[2]) + c[3] * (lam - c[4]) / ((lam - c[4]) ** 2 + c[5])


def _formula_coefficients(number: int, coefficients) -> tuple[float, ...]:
    if number not in _FORMULAS:
        raise ValueError(f"formula must be 1..9 (refractiveindex.info), got {number!r}")
    c = [float(x) for x in coefficients]
    _, least, pairs = _FORMULAS[number]
    most = _MAX_COEFFS.get(number)
    if len(c) < least or (most is not None and len(c) > most) or not all(map(math.isfinite, c)):
        raise ValueError(f"formula {number}: {len(c)} coefficients, need {least}"
                         f"{f'..{most}' if most else ' or more'} finite numbers")
    if number == 4:
        c += [0.0] * max(0, 9 - len(c))  # a missing second term is a zero term
        if (len(c) - 9) % 2:
            raise ValueError(f"formula 4: after C1..C9 the coefficients come in pairs, got {len(c)}")
    elif pairs and (len(c) - 1) % 2:
        raise ValueError(f"formula {number}: after C1 the coefficients come in pairs, got {len(c)}")
    if most is not None:
        c += [0.0] * (most - len(c))
    return tuple(c)


@dataclass(frozen=True, eq=False)
class RefractiveIndexFormula(Material):
    """A dispersion formula of the refractiveindex.info database (``formula 1`` .. ``formula 9``).

    Parameters
    ----------
    formula : int
        The database's formula number: 1 Sellmeier, 2 Sellmeier-2, 3 polynomial,
        4 RefractiveIndex.INFO, 5 Cauchy, 6 gases, 7 Herzberger, 8 Retro, 9 Exotic (see the
        database's ``formulas`` sheet; l in micrometres there, as in ``coefficients``).
    coefficients : sequence of float
        C1, C2, ... of that formula, for l in micrometres.
    wavelength_range_nm : (float, float)
        Where the formula is valid [nm] (the file's ``wavelength_range``, converted).
    k_table : Tabulated or None
        Extinction k from a ``tabulated k`` entry (its ``n`` column is ignored); None: k = 0.
    """

    formula: int
    coefficients: tuple
    wavelength_range_nm: tuple[float, float] | None = None
    k_table: Tabulated | None = None
    name: str = "formula"
    source: str = ""

    def __post_init__(self):
        object.__setattr__(self, "coefficients", _formula_coefficients(self.formula, self.coefficients))
        if self.wavelength_range_nm is None:
            raise ValueError(f"{self.name}: a formula material needs its wavelength range")
        _set_range(self, self.wavelength_range_nm)
        if self.k_table is not None:
            lo = max(self.wavelength_range_nm[0], self.k_table.wavelength_range_nm[0])
            hi = min(self.wavelength_range_nm[1], self.k_table.wavelength_range_nm[1])
            if not lo < hi:
                raise ValueError(f"{self.name}: the k table ({self.k_table.wavelength_range_nm}) does not "
                                 f"overlap the formula's range ({self.wavelength_range_nm}) [nm]")
            object.__setattr__(self, "wavelength_range_nm", (lo, hi))
            object.__setattr__(self, "freezable", False)
        lo, hi = self.wavelength_range_nm
        inside = [p for p in _formula_poles_nm(self.formula, self.coefficients) if lo <= p <= hi]
        if inside:         # (the band of n^2 < 0 below a weak pole is narrower than the grid's steps)
            raise ValueError(f"{self.name}: formula {self.formula} has a resonance at {inside[0]:g} nm, inside "
                             f"{lo:g}-{hi:g} nm (n is infinite there)")
        grid = np.geomspace(*self.wavelength_range_nm, 257)
        with np.errstate(all="ignore"):
            v = _formula(self.formula, self.coefficients, grid * 1e-3, np.power)
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"{self.name}: formula {self.formula} gives no real index > 0 somewhere in "
                             f"{self.wavelength_range_nm[0]:g}-{self.wavelength_range_nm[1]:g} nm")

    def _n(self, lam_um, sqrt, power):
        v = _formula(self.formula, self.coefficients, lam_um, power)
        return sqrt(v) if _FORMULAS[self.formula][0] == "n2" else v

    def _nk(self, wl):
        n = self._n(wl * 1e-3, np.sqrt, np.power)
        k = self.k_table._nk(wl).imag if self.k_table is not None else 0.0
        return n + 1j * k

    def nk_drjit(self, wavelength_nm):
        import drjit as dr
        from .cmath import DrComplex
        n = self._n(wavelength_nm * 1e-3, dr.sqrt, dr.power)
        k = self.k_table.nk_drjit(wavelength_nm).im if self.k_table is not None else 0.0
        return DrComplex(n, k)

    def prepare_drjit(self, float_type) -> None:
        if self.k_table is not None:
            self.k_table.prepare_drjit(float_type)

    def to_json(self):
        d = {"type": "refractiveindex_formula", "formula": self.formula, "name": self.name,
             "coefficients": list(self.coefficients), "range_nm": list(self.wavelength_range_nm)}
        if self.k_table is not None:
            d["k_table"] = {"wavelength_nm": self.k_table.wavelength_nm.tolist(), "k": self.k_table.k.tolist()}
        return d


def _formula_from_dict(d: dict, base_dir) -> RefractiveIndexFormula:
    d = dict(d)
    unknown = set(d) - {"formula", "coefficients", "range_nm", "k_table", "name"}
    if unknown:
        raise ValueError(f"refractiveindex_formula: unknown key(s) {sorted(unknown)}")
    k = d.get("k_table")
    table = None
    if k is not None:
        table = Tabulated(k["wavelength_nm"], np.ones(len(k["k"])), k["k"], name=f"{d.get('name', 'formula')} k")
    return RefractiveIndexFormula(int(d["formula"]), tuple(d["coefficients"]), tuple(d["range_nm"]),
                                  table, name=d.get("name", "formula"))


def _yaml_from_dict(d: dict, base_dir) -> Material:
    d = dict(d)
    if set(d) - {"yaml", "name"} or "yaml" not in d:
        raise ValueError(f"refractiveindex_yaml: needs key 'yaml' (a file path) and optionally 'name', got {sorted(d)}")
    path = Path(d["yaml"])
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    return read_refractiveindex_yaml(path, name=d.get("name"))


# ---------------------------------------------------------------- the YAML reader
def read_refractiveindex_yaml(path: str | Path, name: str | None = None) -> Material:
    """A material from a refractiveindex.info database file (YAML; wavelengths in um).

    Reads the ``DATA`` list: at most one real-part entry (``formula 1`` .. ``formula 9``,
    ``tabulated n`` or ``tabulated nk``) and at most one extinction entry (``tabulated k``, or
    the k of ``tabulated nk``). Tabulated parts become a :class:`Tabulated` (n and k on the
    union of their grids, which keeps both piecewise-linear curves exactly), a formula a
    :class:`RefractiveIndexFormula`. The material refuses wavelengths outside the range where
    all its parts are defined. A bad file raises a one-line ``ValueError`` naming the file.

    Parameters
    ----------
    path : str or Path
        The ``.yml`` file.
    name : str, optional
        Material name (default: the file's stem).
    """
    import yaml
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise ValueError(f"{where}: no such refractiveindex.info file")
    try:
        doc = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{where}: not a readable YAML file ({first})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("DATA"), list) or not doc["DATA"]:
        raise ValueError(f"{where}: not a refractiveindex.info file (needs a non-empty 'DATA' list)")
    name = name or path.stem
    source = f"{where}" + (f" ({' '.join(str(doc['REFERENCES']).split())})" if doc.get("REFERENCES") else "")
    try:
        return _material_from_entries(doc["DATA"], name, source)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{where}: {e}") from None


def _material_from_entries(entries: list, name: str, source: str) -> Material:
    real, imag = None, None
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or not isinstance(entry.get("type"), str):
            raise ValueError(f"DATA entry {i + 1} has no 'type'")
        kind = " ".join(entry["type"].split()).lower()
        if kind == "tabulated nk":
            part = ("nk", _table(entry, 3, i))
            gives = ("real", "imag")
        elif kind in ("tabulated n", "tabulated k"):
            part = (kind[-1], _table(entry, 2, i))
            gives = ("real",) if kind.endswith("n") else ("imag",)
        elif kind.startswith("formula "):
            part = ("formula", _formula_entry(entry, kind, i))
            gives = ("real",)
        else:
            raise ValueError(f"DATA entry {i + 1}: unknown type {entry['type']!r} (allowed: tabulated nk, "
                             "tabulated n, tabulated k, formula 1..9)")
        for g in gives:
            if (real if g == "real" else imag) is not None:
                raise ValueError(f"DATA entry {i + 1}: a second {'n' if g == 'real' else 'k'} source")
        if "real" in gives:
            real = part
        if "imag" in gives:
            imag = part
    if real is None:
        raise ValueError("no real part n (a formula, 'tabulated n' or 'tabulated nk' entry)")
    return _combine(real, imag, name, source)


def _table(entry: dict, columns: int, i: int) -> np.ndarray:
    data = entry.get("data")
    if not isinstance(data, str):
        raise ValueError(f"DATA entry {i + 1} ({entry['type']}): 'data' must be a block of numbers")
    rows = []
    for j, line in enumerate(data.strip().splitlines()):
        parts = line.split()
        try:
            values = [float(x) for x in parts]
        except ValueError:
            raise ValueError(f"DATA entry {i + 1} ({entry['type']}): data line {j + 1} is not numbers: "
                             f"{line.strip()!r}") from None
        if len(values) != columns or not all(map(math.isfinite, values)):
            raise ValueError(f"DATA entry {i + 1} ({entry['type']}): data line {j + 1} needs {columns} "
                             f"finite numbers, got {line.strip()!r}")
        rows.append(values)
    if len(rows) < 2:
        raise ValueError(f"DATA entry {i + 1} ({entry['type']}): needs at least 2 data lines")
    table = np.array(rows)
    table[:, 0] *= 1e3  # um -> nm
    return table


def _numbers(value, what: str, i: int) -> list[float]:
    items = value.split() if isinstance(value, str) else value
    try:
        return [float(x) for x in items]
    except (TypeError, ValueError):
        raise ValueError(f"DATA entry {i + 1}: '{what}' must be numbers, got {value!r}") from None


def _formula_entry(entry: dict, kind: str, i: int):
    try:
        number = int(kind.split()[1])
    except ValueError:
        number = -1
    if number not in _FORMULAS:
        raise ValueError(f"DATA entry {i + 1}: unknown type {entry['type']!r} (formulas are 1..9)")
    for key in ("coefficients", "wavelength_range"):
        if key not in entry:
            raise ValueError(f"DATA entry {i + 1} ({kind}): missing '{key}'")
    rng = _numbers(entry["wavelength_range"], "wavelength_range", i)
    if len(rng) != 2:
        raise ValueError(f"DATA entry {i + 1} ({kind}): wavelength_range needs 2 numbers [um], got {rng}")
    return number, _numbers(entry["coefficients"], "coefficients", i), (rng[0] * 1e3, rng[1] * 1e3)


def _combine(real, imag, name: str, source: str) -> Material:
    kind, part = real
    if kind == "formula":
        number, coeffs, rng = part
        k_table = None
        if imag is not None:
            t = imag[1]
            k_table = Tabulated(t[:, 0], np.ones(len(t)), t[:, -1], name=f"{name} k")
        return RefractiveIndexFormula(number, tuple(coeffs), rng, k_table, name=name, source=source)
    if kind == "nk":
        return Tabulated(part[:, 0], part[:, 1], part[:, 2], name=name, source=None)
    if imag is None:
        return Tabulated(part[:, 0], part[:, 1], np.zeros(len(part)), name=name)
    kt = imag[1]
    lo, hi = max(part[0, 0], kt[0, 0]), min(part[-1, 0], kt[-1, 0])
    if not lo < hi:
        raise ValueError(f"the n table ({part[0, 0]:g}-{part[-1, 0]:g} nm) and the k table "
                         f"({kt[0, 0]:g}-{kt[-1, 0]:g} nm) do not overlap")
    grid = np.union1d(part[:, 0], kt[:, 0])
    grid = grid[(grid >= lo) & (grid <= hi)]
    return Tabulated(grid, np.interp(grid, part[:, 0], part[:, 1]), np.interp(grid, kt[:, 0], kt[:, 1]),
                     name=name)


# ---------------------------------------------------------------- the library
def _load_library() -> dict[str, Material]:
    """The literature materials, by name (sources in the module docstring and data files)."""
    mitsuba = MITSUBA_RANGE_NM
    lib = {
        # Leertouwer, Wilts & Stavenga (2011), Opt. Express 19, 24061: Graphium sarpedon wing
        # scales, Jamin-Lebedeff interference microscopy; their data: n = 1.572, 1.552, 1.541
        # at 400, 500, 600 nm. B = 8.80e3 nm^2 = 8.80e-3 um^2 (Cauchy takes um). Chitin is
        # transparent in the visible (no absorption published there): k = 0.
        "chitin_leertouwer": Cauchy(1.517, 8.80e-3, name="chitin_leertouwer", wavelength_range_nm=mitsuba),
        # Stavenga et al. (2015), Materials Today: Proceedings: melanin n = A + B / l^2,
        # k = a exp(-l / b) (coefficients as issue 10 states them; not checked offline).
        "melanin_stavenga": CauchyExponential(1.648, 2.37e4, 0.56, 270.0, name="melanin_stavenga",
                                              wavelength_range_nm=mitsuba,
                                              source="Stavenga et al. 2015 (melanin)"),
        # Daimon & Masumura (2007), Appl. Opt. 46, 3811: HPLC distilled water at 20.0 C.
        "water_daimon": Sellmeier((5.684027565e-1, 1.726177391e-1, 2.086189578e-2, 1.130748688e-1),
                                  (5.101829712e-3, 1.821153936e-2, 2.620722293e-2, 1.069792721e1),
                                  name="water_daimon", wavelength_range_nm=(182.0, 1129.0)),
        # Johnson & Christy (1972), Phys. Rev. B 6, 4370 (see the CSV headers).
        "silver_jc": Tabulated.from_csv(DATA_DIR / "silver_johnson_christy_1972.csv", name="silver_jc"),
        "gold_jc": Tabulated.from_csv(DATA_DIR / "gold_johnson_christy_1972.csv", name="gold_jc"),
    }
    for m in lib.values():
        register_material(m)
    lib["bk7"] = material("bk7")  # Schott N-BK7 (materials.py)
    lib["fused_silica"] = material("fused_silica")  # Malitson 1965 (materials.py)
    return lib


register_material_type("cauchy_exponential", lambda d, base_dir: CauchyExponential(
    d["A"], d.get("B_nm2", 0.0), d.get("k_amplitude", 0.0), d.get("k_decay_nm", 1.0),
    name=d.get("name", "cauchy_exponential"),
    wavelength_range_nm=tuple(d["range_nm"]) if d.get("range_nm") is not None else None))
register_material_type("refractiveindex_formula", _formula_from_dict)
register_material_type("refractiveindex_yaml", _yaml_from_dict)

#: name -> material of every literature material (the registered names plus bk7, fused_silica).
LIBRARY: dict[str, Material] = _load_library()


def library_names() -> list[str]:
    """Names of the literature materials (all accepted by :func:`~calidea_mi.optics.material`)."""
    return sorted(LIBRARY)
