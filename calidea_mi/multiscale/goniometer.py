"""The goniometer: the forward engine's detector replaced by a hemisphere of outgoing-direction
bins, every escaping ray detected (Appendix: "the full bidirectional reflectance distribution
function of the multiscale surface").

The bins are uniform in the polar angle theta_o (edges 0..90 deg) and the azimuth phi_o (edges
0..360 deg), as the BRDF file fixes them (docs/brdf.rst, :mod:`calidea_mi.multiscale.brdf`).
One extra bin, the last, receives the flat ground's specular paths (one reflection on the flat
part of the cell, escaping): they form the exact delta lobe, which the BRDF keeps apart, so the
Monte Carlo must not smear them into a tabulated bin. They are told by what only they have: a
ray that escapes exactly along the specular direction of the beam (to float32 rounding) from
a point not below the flat ground's plane (its last origin: the hit point lifted off the
surface, or, after a wrap across the cell's side, a point on its way up). A dip reflects into
the specular direction only where its normal is +z: at its bottom, far below the flat plane
(and a ray leaving a dip cannot wrap before it has risen out of it, through its opening, which
lies inside the cell); paths through the substrate that come back out through the flat ground
are refracted, not mirrored, and reach the exact specular direction only on a set of measure
zero.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..optics.polarization import rotation_cos_sin
from ..validate import finite_number

__all__ = ["HemisphereBins", "Goniometer", "SPECULAR_COS_TOLERANCE"]

#: 1 - cos of the largest angle between a flat-ground reflection and the exact specular
#: direction in float32 (rounding of the normalised reflected direction: ~1e-7)
SPECULAR_COS_TOLERANCE = 2e-6


#: most outgoing direction bins of a goniometer: theta_step_deg=1e-9 made Dr.Jit fail on its 32-bit
#: bin indices ("drjit.minimum(<drjit.llvm.ad.Int>): Could not initialize element ...")
MAX_OUTGOING_BINS = 2 ** 20


def projected_solid_angle(theta_edge_deg, phi_edge_deg) -> np.ndarray:
    """(n_theta, n_phi) projected solid angle [sr] of the outgoing bins between these edges:
    (sin^2 of the theta edges' difference) / 2 x the azimuth width."""
    s2 = np.sin(np.radians(np.asarray(theta_edge_deg, dtype=np.float64))) ** 2
    return np.outer(0.5 * np.diff(s2), np.diff(np.radians(np.asarray(phi_edge_deg, dtype=np.float64))))


@dataclass(frozen=True)
class HemisphereBins:
    """Outgoing-direction bins uniform in theta_o over [0, 90] and phi_o over [0, 360) [deg].

    Bin ``k = i_theta * n_phi + i_phi``; its projected solid angle is
    ``0.5 (sin^2 theta_1 - sin^2 theta_0) (phi_1 - phi_0)`` [sr] (the BRDF file's definition).
    """

    theta_step_deg: float = 2.0
    phi_step_deg: float = 2.0
    #: the lattice symmetry's sector [deg] that cells near the pole tile (90: C4v, 60: C6v)
    sector_deg: float = 90.0

    def __post_init__(self):
        for name in ("theta_step_deg", "phi_step_deg"):
            finite_number(name, getattr(self, name), 0.0, 90.0 if name[0] == "t" else 360.0, strict_min=True)
        finite_number("sector_deg", self.sector_deg, 0.0, 360.0, strict_min=True)
        for name, span in (("theta_step_deg", 90.0), ("phi_step_deg", 360.0)):
            n = span / getattr(self, name)
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"{name} must divide {span:g} deg into whole bins, got {getattr(self, name)!r}")
        n_bins = self.n_theta * self.n_phi
        if n_bins > MAX_OUTGOING_BINS:  # before Dr.Jit's 32-bit bin indices overflow
            raise ValueError(f"theta_step_deg {self.theta_step_deg:g} and phi_step_deg {self.phi_step_deg:g} give "
                             f"{n_bins:.3g} outgoing bins; at most {MAX_OUTGOING_BINS} (e.g. 0.5 and 0.5 deg)")

    @property
    def n_theta(self) -> int:
        return int(round(90.0 / self.theta_step_deg))

    @property
    def n_phi(self) -> int:
        return int(round(360.0 / self.phi_step_deg))

    def __len__(self) -> int:
        return self.n_theta * self.n_phi

    @property
    def theta_edges_deg(self) -> np.ndarray:
        return np.linspace(0.0, 90.0, self.n_theta + 1)

    @property
    def phi_edges_deg(self) -> np.ndarray:
        return np.linspace(0.0, 360.0, self.n_phi + 1)

    @property
    def theta_deg(self) -> np.ndarray:
        e = self.theta_edges_deg
        return 0.5 * (e[1:] + e[:-1])

    @property
    def phi_deg(self) -> np.ndarray:
        e = self.phi_edges_deg
        return 0.5 * (e[1:] + e[:-1])

    def projected_solid_angle(self) -> np.ndarray:
        """(n_theta, n_phi) projected solid angle of each bin [sr]; they sum to pi."""
        return projected_solid_angle(self.theta_edges_deg, self.phi_edges_deg)

    def phi_cells(self) -> np.ndarray:
        """(n_theta,) how many neighbouring azimuth bins make one cell of each theta row: the
        most whose arc at the row's middle, k phi_step sin(theta), is no wider than the finer
        of the two steps (the theta step, and the azimuth bin's arc at the horizon: a finer
        azimuth grid than theta grid is kept where its bins are not narrower than asked), among
        the k that tile the lattice symmetry's sector (k phi_step divides ``sector_deg``: its
        mirrors map cells onto cells). At 2 x 2 deg, C4v (90 deg): 45 bins in the polar row, 15,
        9, 5, 5, 5, 3 x 4, then 1 from 20 deg on; C6v (60 deg): 30, 15, 10, 6, 6, 5, 3 x 4, 2 x 5,
        then 1 from 30 deg on.

        A bin's value in a BRDF file is its cell's mean. The grid is uniform in (theta, phi), so
        near the pole its azimuth bins are far narrower than the stated resolution (2 deg of
        theta: the polar row's bins span 0.03 deg of arc, 2e-5 sr); pooling them resolves every
        direction to about the theta step, and puts 45x the Monte Carlo's paths behind a polar
        bin (the paper's lossless dips at 15 deg, 2^20 rays: worst error bar 5.7 % -> 1.4 %)."""
        per_sector = self.sector_deg / self.phi_step_deg
        if abs(per_sector - round(per_sector)) > 1e-6:
            return np.ones(self.n_theta, dtype=np.int64)
        n = int(round(per_sector))
        ks = np.array([k for k in range(1, n + 1) if n % k == 0])
        arc = np.radians(self.phi_step_deg) * np.sin(np.radians(self.theta_deg))
        widest = np.radians(min(self.theta_step_deg, self.phi_step_deg))
        fits = ks[None, :] * arc[:, None] <= widest * (1.0 + 1e-9)
        return np.max(np.where(fits, ks[None, :], 1), axis=1).astype(np.int64)

    def pooled(self, values, total: bool = False, out=None) -> np.ndarray:
        """``values`` (..., n_theta, n_phi) with every bin replaced by the mean of its cell
        (:meth:`phi_cells`), or with ``total`` by the cell's sum; into ``out`` if given (it may
        be ``values`` itself: a Monte Carlo's batches of a 2-deg grid are ~0.3 GB). A bin's
        projected solid angle is its row's, so the cell's mean BRDF is the mean of its bins'
        and the power of each row is kept."""
        values = np.asarray(values)
        if out is None:
            out = np.empty(values.shape, dtype=values.dtype if total else np.result_type(values.dtype, np.float64))
        for i, k in enumerate(self.phi_cells()):
            row = values[..., i, :]
            cell = row.reshape(row.shape[:-1] + (-1, int(k))).sum(axis=-1)
            out[..., i, :] = np.repeat(cell if total else cell / k, k, axis=-1)
        return out

    def index(self, theta_deg, phi_deg) -> tuple[np.ndarray, np.ndarray]:
        """(i_theta, i_phi) of directions (NumPy): phi taken modulo 360, theta clipped to [0, 90]."""
        it = np.clip(np.floor(np.asarray(theta_deg) / self.theta_step_deg).astype(int), 0, self.n_theta - 1)
        ip = np.floor(np.mod(phi_deg, 360.0) / self.phi_step_deg).astype(int) % self.n_phi
        return it, ip


#: how far below the ground a ray may leave and still count as the flat ground's mirror light
#: (float rounding of the hit point; dips must be deeper: brdf.MIN_DIP_DEPTH_UM)
FLAT_TOLERANCE_UM = 0.05


class Goniometer:
    """The forward engine's detector protocol (``direction_bins``, ``detect``) for a hemisphere
    of :class:`HemisphereBins`, plus one last bin for the flat ground's specular paths.

    Parameters
    ----------
    bins : HemisphereBins
    specular : (3,) unit vector
        The specular direction of the beam (the mirror image of the source axis).
    flat_z_um : float or None
        Height of the flat ground (z = 0 for a dimple lattice); None: no delta bin is told
        apart (every escaping ray is tabulated).
    z_tolerance_um : float
        How far below ``flat_z_um`` a ray's origin may lie and still count as leaving the flat
        ground (float rounding of the hit point; dips' bottoms are micrometres deeper).
    """

    def __init__(self, bins: HemisphereBins, specular, flat_z_um: float | None = 0.0,
                 z_tolerance_um: float = FLAT_TOLERANCE_UM):
        self.bins = bins
        self.specular = tuple(float(x) for x in np.asarray(specular, dtype=np.float64) / np.linalg.norm(specular))
        self.flat_z_um = None if flat_z_um is None else float(flat_z_um)
        self.z_tolerance_um = float(z_tolerance_um)
        #: hemisphere bins, then the delta bin
        self.direction_bins = len(bins) + 1
        self.delta_bin = len(bins)

    def detect(self, mi, x, d, e1, escaping):
        """(got, cos 2 phi, sin 2 phi, bin) of rays at positions ``x`` along ``d`` (reference
        axes ``e1``): every ``escaping`` ray is detected; the Stokes reference of a detected
        ray becomes its 's' axis about +z (perpendicular to the plane of d and z)."""
        import drjit as dr
        b = self.bins
        theta = dr.acos(dr.clip(d.z, -1.0, 1.0))
        phi = dr.atan2(d.y, d.x)
        phi = dr.select(phi < 0, phi + 2 * math.pi, phi)
        it = dr.clip(mi.Int32(theta * (1.0 / math.radians(b.theta_step_deg))), 0, b.n_theta - 1)
        ip = dr.clip(mi.Int32(phi * (1.0 / math.radians(b.phi_step_deg))), 0, b.n_phi - 1)
        k = mi.UInt32(it * b.n_phi + ip)
        if self.flat_z_um is not None:
            # opaque: the incidence is not baked into the kernel, which is then reused by every
            # incidence of a table (no recompilation per point)
            sx, sy, sz = (dr.opaque(mi.Float, c) for c in self.specular)
            along = d.x * sx + d.y * sy + d.z * sz
            delta = (x.z > self.flat_z_um - self.z_tolerance_um) & (along > 1.0 - SPECULAR_COS_TOLERANCE)
            k = dr.select(delta, mi.UInt32(self.delta_bin), k)
        s_axis = mi.Vector3f(-d.y, d.x, 0.0)          # z x d
        n = dr.norm(s_axis)
        s_axis = dr.select(n > 1e-7, s_axis / dr.maximum(n, 1e-30), mi.Vector3f(0.0, 1.0, 0.0))
        c2, s2 = rotation_cos_sin(dr.dot(s_axis, e1), dr.dot(s_axis, dr.cross(d, e1)))
        return escaping, c2, s2, k
