"""The lattice's point group, which a BRDF table folds its incidences by.

A lattice of circular dips is invariant under the rotations that map the lattice onto itself and
under the mirrors through its axes, and so is its BRDF: f(g i, g o) = f(i, o) for every g of the
group. Square lattice (a1 = (a, 0), a2 = (0, a)): C4v, rotations by 90 deg and mirrors every
45 deg. Hexagonal lattice (a1 = (a, 0), a2 = (a/2, a sqrt(3)/2), nearest neighbours every 60 deg):
C6v, rotations by 60 deg and mirrors every 30 deg. A group's *sector* is its rotation's angle; an
incidence azimuth folds into half of it ([0, 45] or [0, 30] deg, the fundamental domain), and a
table's outgoing cells must tile a sector so that the group maps cells onto cells.

One definition for the table's NumPy code and the plugin's Dr.Jit code (``dr``: the ``drjit``
module).
"""
from __future__ import annotations

import numpy as np

__all__ = ["SYMMETRIES", "LATTICE_SYMMETRY", "lattice_symmetry", "sector_of", "domain_of", "fold_azimuth",
           "apply_fold", "unapply_fold"]

#: symmetry -> its sector [deg]: the rotation that maps the lattice onto itself
SYMMETRIES = {"C4v": 90.0, "C6v": 60.0}
#: lattice (DimpleLattice.lattice) -> its symmetry
LATTICE_SYMMETRY = {"square": "C4v", "hexagonal": "C6v"}


def lattice_symmetry(lattice: str) -> str:
    """The point group of a ``lattice`` of circular dips ("square": C4v, "hexagonal": C6v)."""
    try:
        return LATTICE_SYMMETRY[str(lattice).lower()]
    except KeyError:
        raise ValueError(f"lattice must be one of {', '.join(LATTICE_SYMMETRY)}, got {lattice!r}") from None


def sector_of(symmetry: str) -> float:
    """The rotation angle of ``symmetry`` [deg] (90 for C4v, 60 for C6v)."""
    try:
        return SYMMETRIES[symmetry]
    except KeyError:
        raise ValueError(f"symmetry must be one of {', '.join(SYMMETRIES)}, got {symmetry!r}") from None


def domain_of(symmetry: str) -> float:
    """The upper end of the incidence azimuth's fundamental domain [0, sector / 2] [deg]."""
    return sector_of(symmetry) / 2.0


def fold_azimuth(phi_deg, dr=None, sector_deg: float = 90.0):
    """(folded, sign, shift): the group's operation ``phi -> sign * phi + shift`` (mod 360) that
    brings the azimuth ``phi_deg`` into [0, sector_deg / 2] [deg] (90: C4v, 60: C6v): a rotation
    by a whole number of sectors, then the mirror at sector_deg / 2 where the rest lies above it.
    The outgoing azimuth maps the same way (:func:`apply_fold`). NumPy arrays, or Dr.Jit ones
    with ``dr``."""
    if sector_deg not in SYMMETRIES.values():
        raise ValueError(f"sector_deg must be one of {', '.join(f'{v:g}' for v in SYMMETRIES.values())} (the C4v "
                         f"and C6v lattices' rotations), got {sector_deg!r}")
    floor, select = (np.floor, np.where) if dr is None else (dr.floor, dr.select)
    phi = np.asarray(phi_deg, dtype=np.float64) if dr is None else phi_deg
    phi = phi - 360.0 * floor(phi / 360.0)
    k = floor(phi / sector_deg)
    lower = phi - sector_deg * k <= 0.5 * sector_deg
    sign = select(lower, 1.0, -1.0)
    shift = select(lower, 360.0 - sector_deg * k, sector_deg * (k + 1))
    shift = shift - 360.0 * floor(shift / 360.0)
    return apply_fold(phi, sign, shift, dr), sign, shift


def apply_fold(phi_deg, sign, shift, dr=None):
    """``sign * phi + shift`` wrapped into [0, 360) [deg] (NumPy, or Dr.Jit with ``dr``)."""
    floor = np.floor if dr is None else dr.floor
    x = sign * phi_deg + shift
    return x - 360.0 * floor(x / 360.0)


def unapply_fold(phi_folded_deg, sign, shift, dr=None):
    """The inverse of :func:`apply_fold` (sign is +-1): ``sign * (phi - shift)`` in [0, 360)."""
    floor = np.floor if dr is None else dr.floor
    x = sign * (phi_folded_deg - shift)
    return x - 360.0 * floor(x / 360.0)
