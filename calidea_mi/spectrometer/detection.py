"""The forward engine's detector (Appendix, "detector element"): which escaping rays cross its
aperture, and the rotation of their Stokes reference axis into the detector's 's' axis (for the
analyzer)."""
from __future__ import annotations

import math

from ..optics.polarization import rotation_cos_sin
from .setup import Detector, Source

__all__ = ["DetectorFrame", "inside_aperture"]


def inside_aperture(lu, lv, det: Detector):
    """Whether points (lu, lv) of the detector plane [um] fall inside its hexagon or disk."""
    R = det.radius_um
    if det.shape == "disk":
        return lu * lu + lv * lv <= R * R
    inside = lu == lu
    apothem = R * math.sqrt(3) / 2
    for k in range(6):
        a = math.radians(30 + 60 * k)
        inside &= lu * math.cos(a) + lv * math.sin(a) <= apothem
    return inside


class DetectorFrame:
    """The detector's plane in world space for one source: centre and axes u, v = 's', w, kept
    as Python floats (constants of the kernels; Dr.Jit arrays of width 1 here were widened in
    place by ``dr.dot`` on a later call, a Dr.Jit 1.5 quirk this avoids).

    The forward engine's detector protocol: ``direction_bins`` (how many outgoing-direction
    bins the detector has; the aperture is one) and :meth:`detect`. A goniometer implements the
    same two to bin escaping rays by direction (``ForwardEngine(..., directions=...)``)."""

    direction_bins = 1

    def __init__(self, mi, detector: Detector, source: Source):
        self.detector = detector
        self.center = tuple(float(x) for x in detector.center_um(source))
        self.u, self.v, self.w = (tuple(float(x) for x in a) for a in detector.frame(source))

    @staticmethod
    def _dot(a, axis):
        return a.x * axis[0] + a.y * axis[1] + a.z * axis[2]

    def detect(self, mi, x, d, e1, escaping):
        """(detected mask, cos 2 phi, sin 2 phi, direction bin) for rays at true positions ``x``
        travelling along ``d`` with reference axes ``e1``; only ``escaping`` rays can be
        detected. The aperture's one direction bin is 0."""
        import drjit as dr
        dw = self._dot(d, self.w)
        t_d = (sum(c * w for c, w in zip(self.center, self.w)) - self._dot(x, self.w)) / dw
        hpt = x + t_d * d - mi.Vector3f(*self.center)
        got = escaping & (dw > 0) & (t_d > 0) & inside_aperture(self._dot(hpt, self.u), self._dot(hpt, self.v),
                                                                self.detector)
        ref = dr.normalize(mi.Vector3f(*self.v) - self._dot(d, self.v) * d)
        c2, s2 = rotation_cos_sin(dr.dot(ref, e1), dr.dot(ref, dr.cross(d, e1)))
        return got, c2, s2, dr.zeros(mi.UInt32, dr.width(got))
