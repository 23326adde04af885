"""The paper's experiment as objects: a source, a detector and their spectral bins (Appendix).

Geometry in micrometres, angles in degrees. The sample's mean surface is the plane z = 0 with
its normal +z; the plane of incidence is xz. A source at polar angle ``incidence_deg`` and
azimuth ``azimuth_deg`` sits on the side of the unit vector ``axis`` (from the sample to the
source) and its beam travels along ``-axis``. The specular detector sits at the mirror image.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..spectral import MEASURE_RANGE_NM, SpectralBins
from ..validate import finite_number as _finite

__all__ = ["SpectralBins", "Source", "Detector", "direction_from_angles", "paper_setup"]


def direction_from_angles(polar_deg: float, azimuth_deg: float = 0.0) -> np.ndarray:
    """Unit vector at polar angle ``polar_deg`` from +z and azimuth ``azimuth_deg`` from +x."""
    t, p = math.radians(polar_deg), math.radians(azimuth_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


@dataclass(frozen=True)
class Source:
    """A collimated (or focused) beam of hexagonal or disk cross-section (Appendix).

    Parameters
    ----------
    incidence_deg : float
        Polar angle of the source direction from the mean normal [deg], in [0, 90).
    azimuth_deg : float
        Azimuth of the source direction [deg] (0: the source is on +x; the paper's plane xz).
    radius_um : float
        Circumradius of the hexagon (or disk radius) of the beam cross-section [um].
    distance_um : float
        Distance of the source from the origin along its axis [um].
    shape : {"hexagon", "disk"}
    focus_um : float or None
        None: collimated. Otherwise the distance [um] from the source of the point all rays aim
        at (focused if between source and sample; negative = behind the source, defocused).
    polarization : {"unpolarized", "s", "p"} or (vector, vector)
        The Appendix's two orthogonal polarization vectors (unequal norms give partial
        polarization); "s" / "p" relative to the plane of incidence.
    target_um : (x, y, z)
        Where the beam axis meets the sample [um].
    """

    incidence_deg: float = 15.0
    azimuth_deg: float = 180.0
    radius_um: float = 200.0
    distance_um: float = 1e5
    shape: str = "hexagon"
    focus_um: float | None = None
    polarization: object = "unpolarized"
    target_um: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        _finite("incidence_deg", self.incidence_deg, 0.0)
        if not self.incidence_deg < 90:
            raise ValueError(f"incidence_deg must be in [0, 90), got {self.incidence_deg!r}")
        _finite("azimuth_deg", self.azimuth_deg)
        _finite("radius_um", self.radius_um, 0.0, strict_min=True)
        _finite("distance_um", self.distance_um, 0.0, strict_min=True)
        if self.shape not in ("hexagon", "disk"):
            raise ValueError(f"shape must be 'hexagon' or 'disk', got {self.shape!r}")
        if self.focus_um is not None:
            _finite("focus_um", self.focus_um)
            if self.focus_um == 0:
                raise ValueError("focus_um must be non-zero (None for a collimated beam)")
        pol = self.polarization
        if isinstance(pol, str):
            if pol not in ("unpolarized", "s", "p"):
                raise ValueError(f"polarization must be 'unpolarized', 's', 'p' or two vectors, got {pol!r}")
        else:
            try:
                a, b = (np.asarray(v, dtype=np.float64).reshape(3) for v in pol)
            except (TypeError, ValueError):
                raise ValueError(f"polarization must be 'unpolarized', 's', 'p' or two 3-vectors, got {pol!r}") from None
            if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))) or (np.linalg.norm(a) + np.linalg.norm(b)) == 0:
                raise ValueError(f"polarization vectors must be finite and not both zero, got {pol!r}")
        t = np.asarray(self.target_um, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(t)):
            raise ValueError(f"target_um must be finite, got {self.target_um!r}")
        object.__setattr__(self, "target_um", tuple(t.tolist()))

    @property
    def axis(self) -> np.ndarray:
        """Unit vector from the sample towards the source."""
        return direction_from_angles(self.incidence_deg, self.azimuth_deg)

    @property
    def beam_direction(self) -> np.ndarray:
        """Unit propagation direction of the (central) beam."""
        return -self.axis

    @property
    def area_um2(self) -> float:
        r = self.radius_um
        return 1.5 * math.sqrt(3.0) * r * r if self.shape == "hexagon" else math.pi * r * r

    @property
    def center_um(self) -> np.ndarray:
        return np.asarray(self.target_um) + self.distance_um * self.axis

    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u, v, w): w = axis, u in the plane of incidence (the 'p' direction of the beam),
        v = w x u perpendicular to it ('s')."""
        w = self.axis
        up = np.array([0.0, 0.0, 1.0])
        u = up - np.dot(up, w) * w
        if np.linalg.norm(u) < 1e-12:   # normal incidence: the plane of incidence is the azimuth's
            u = direction_from_angles(90.0, self.azimuth_deg)
        u /= np.linalg.norm(u)
        v = np.cross(w, u)
        return u, v, w

    def polarization_vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """The Appendix's two orthogonal polarization vectors in world space (unnormalized)."""
        u, v, w = self.frame()
        k = self.beam_direction
        p_dir = np.cross(v, k)            # p: in the plane of incidence, perpendicular to k
        p_dir /= np.linalg.norm(p_dir)
        if self.polarization == "unpolarized":
            return v.copy(), p_dir
        if self.polarization == "s":
            return v.copy(), np.zeros(3)
        if self.polarization == "p":
            return np.zeros(3), p_dir
        a, b = (np.asarray(x, dtype=np.float64) for x in self.polarization)
        # project onto the plane perpendicular to the beam
        a = a - np.dot(a, k) * k
        b = b - np.dot(b, k) * k
        return a, b

    def outline_um(self) -> np.ndarray:
        """Corners (N, 3) of the cross-section at the source position (hexagon: 6; disk: 64)."""
        u, v, _ = self.frame()
        n = 6 if self.shape == "hexagon" else 64
        phi = 2 * np.pi * np.arange(n) / n
        return (self.center_um[None, :] + self.radius_um * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v))

    def footprint_um(self, z_um: float) -> np.ndarray:
        """Corners (N, 2) of where a collimated beam's outline meets the plane z = ``z_um``
        (x, y [um]): r / cos(theta) long in the plane of incidence."""
        d = self.beam_direction
        corners = self.outline_um()
        return (corners + ((float(z_um) - corners[:, 2]) / d[2])[:, None] * d)[:, :2]

    def check_above(self, z_top_um: float) -> None:
        """Refuse a beam that would start at or below ``z_top_um`` (a sample's top): near
        grazing incidence the cross-section, tilted by theta, reaches down r sin(theta) from a
        centre only distance cos(theta) high (89.9 deg with the paper's 200 um at 10 cm: 26 um
        below the ground; its rays started inside the sample and 1 % of the flat stack's light
        missed the detector, with no error bar)."""
        lowest = float(np.min(self.outline_um()[:, 2]))
        if lowest > z_top_um:
            return
        t = math.radians(self.incidence_deg)
        need = (z_top_um - self.target_um[2] + self.radius_um * math.sin(t)) / math.cos(t)
        raise ValueError(f"incidence_deg={self.incidence_deg:g}: the source's beam (radius_um {self.radius_um:g} at "
                         f"distance_um {self.distance_um:g}) reaches {z_top_um - lowest:.3g} um below the sample's "
                         f"top, so its rays would start inside the sample: give distance_um > {need:.4g} or a "
                         f"smaller incidence")


@dataclass(frozen=True)
class Detector:
    """A flat detector of given aperture (hexagon or disk) facing the sample.

    By default it sits in the specular direction of ``source`` (set ``polar_deg`` /
    ``azimuth_deg`` for another direction). ``analyzer_deg`` (optional) adds a linear analyzer,
    its transmission axis at that angle from the detector's 's' axis (Malus' law).
    """

    polar_deg: float | None = None
    azimuth_deg: float | None = None
    distance_um: float = 1e5
    aperture_um: float = 5e4
    shape: str = "hexagon"
    bins: SpectralBins = field(default_factory=SpectralBins.uniform)
    analyzer_deg: float | None = None

    def __post_init__(self):
        for name in ("polar_deg", "azimuth_deg", "analyzer_deg"):
            if getattr(self, name) is not None:
                _finite(name, getattr(self, name))
        if self.polar_deg is not None and not (0 <= self.polar_deg < 90):
            raise ValueError(f"polar_deg must be in [0, 90), got {self.polar_deg!r}")
        _finite("distance_um", self.distance_um, 0.0, strict_min=True)
        _finite("aperture_um", self.aperture_um, 0.0, strict_min=True)
        if self.shape not in ("hexagon", "disk"):
            raise ValueError(f"shape must be 'hexagon' or 'disk', got {self.shape!r}")
        if not isinstance(self.bins, SpectralBins):
            raise TypeError(f"bins must be SpectralBins, got {type(self.bins).__name__}")

    @property
    def radius_um(self) -> float:
        """Circumradius of the aperture (the paper's 5 cm aperture = its diameter)."""
        return 0.5 * self.aperture_um

    def axis(self, source: Source) -> np.ndarray:
        """Unit vector from the sample to the detector centre."""
        if self.polar_deg is None:
            a = source.axis
            return np.array([-a[0], -a[1], a[2]])
        return direction_from_angles(self.polar_deg,
                                     self.azimuth_deg if self.azimuth_deg is not None else source.azimuth_deg + 180.0)

    def center_um(self, source: Source) -> np.ndarray:
        return np.asarray(source.target_um) + self.distance_um * self.axis(source)

    def half_angle_deg(self) -> float:
        """Half-angle under which the aperture (inscribed radius) is seen from the sample."""
        r = self.radius_um * (math.sqrt(3) / 2 if self.shape == "hexagon" else 1.0)
        return math.degrees(math.atan2(r, self.distance_um))

    def frame(self, source: Source) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u, v, w) of the detector plane: w = axis (towards the detector), v = 's' axis.
        Along the normal, u is the limit of the oblique frames, the source's azimuth, as the
        source's own frame takes it (it had been +x: an analyzer read R_s at 0.01 deg and 0 at
        0 deg for an s beam from azimuth 90)."""
        w = self.axis(source)
        up = np.array([0.0, 0.0, 1.0])
        u = up - np.dot(up, w) * w
        if np.linalg.norm(u) < 1e-12:
            u = direction_from_angles(90.0, source.azimuth_deg)
        u /= np.linalg.norm(u)
        return u, np.cross(w, u), w


def check_polarization(engine: str, source, detector, polarization: str) -> None:
    """Refuse a polarized source or an analyzer where the model ignores them: the reciprocal
    engine (an unpolarized distant sensor, an emitter for the detector: an s beam and a crossed
    analyzer both read the unpolarized R) and the forward engine's s/p average (it carries
    intensities only: an s beam read the unpolarized R, its own flat column R_s)."""
    polarized = not (isinstance(source.polarization, str) and source.polarization == "unpolarized")
    given = [f"source polarization {source.polarization!r}"] * polarized + \
        ([f"analyzer_deg={detector.analyzer_deg:g}"] if detector.analyzer_deg is not None else [])
    if not given:
        return
    if engine == "reciprocal":
        raise ValueError(f"engine='reciprocal' measures an unpolarized source without an analyzer; {given[0]} "
                         f"would be ignored: use engine='forward'")
    if polarization == "average":
        raise ValueError(f"polarization='average' carries intensities, not polarization states; {given[0]} "
                         f"would be ignored: use polarization='stokes'")


def paper_setup(incidence_deg: float = 15.0, bin_width_nm: float = 1.0, **source_kwargs):
    """The paper's Sec. V preset: hexagonal source of radius 200 um at 10 cm, collimated, and
    a hexagonal detector of 5 cm aperture at 10 cm in the specular direction."""
    src = Source(incidence_deg=incidence_deg, radius_um=200.0, distance_um=1e5, shape="hexagon", **source_kwargs)
    det = Detector(distance_um=1e5, aperture_um=5e4, shape="hexagon",
                   bins=SpectralBins.uniform(*MEASURE_RANGE_NM, bin_width_nm))
    return src, det
