""".. _sensor-telecentric:

Telecentric microscope objective (``telecentric``)
--------------------------------------------------

A reflection microscope's objective, object-side telecentric: every pixel looks at its point of
the focal plane (an orthographic field, like Mitsuba's ``orthographic``: the sensor's local x, y
in [-1, 1] (y scaled by the film's aspect) mapped by ``to_world``), and collects light arriving
from directions within the cone of half-angle asin(NA) around the optical axis: the chief rays
are parallel. The aperture is filled uniformly in its pupil coordinates (sin theta cos phi,
sin theta sin phi) (Abbe's sine condition): directions are uniform on the disk of radius NA in
that plane. Rays pass through the focal plane at ``focus_distance`` from the sensor along the
axis, so points off that plane blur by about 2 NA x their distance from it. NA = 0 is Mitsuba's
``orthographic`` sensor (tested: the same rays).

The lighting "through the objective" of a reflection microscope (Koehler epi-illumination) is a
cone of directions within the same NA around the axis: a distant disk emitter of angular radius
asin(NA) (the bundled microscope scenes do this; see their ``numerical_aperture``).

.. list-table:: Parameters
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - ``numerical_aperture``
     - float
     - NA = sin of the collection cone's half-angle, in [0, 1) (default 0: orthographic)
   * - ``focus_distance``
     - float
     - distance from the sensor plane to the focal plane along the axis, world units (default 0)
   * - ``near_clip``, ``far_clip``
     - float
     - ray extent beyond the sensor plane (default 1e-2, 1e4)
   * - ``to_world``
     - transform
     - as ``orthographic`` (scale x, y: the field's half-widths)

XML::

    <sensor type="telecentric">
        <float name="numerical_aperture" value="0.25"/>
        <float name="focus_distance" value="500"/>
        <transform name="to_world">
            <scale x="200" y="200" z="1"/>
            <lookat origin="0, 0, 500" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <film type="hdrfilm"/>
    </sensor>
"""
from __future__ import annotations

import math

from ._common import PluginError

PLUGIN = "telecentric"
PARAMETERS = ("numerical_aperture", "focus_distance", "near_clip", "far_clip")


def _float(props, key, default, lo, hi):
    if key not in props:
        return default
    v = props[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v < hi:
        raise PluginError(f"{PLUGIN}: parameter '{key}' must be a number in [{lo:g}, {hi:g}), got {v!r}")
    return float(v)


def make(mi):
    """The ``telecentric`` sensor class for variant module ``mi``."""
    import drjit as dr

    class TelecentricSensor(mi.Sensor):
        def __init__(self, props):
            mi.Sensor.__init__(self, props)
            self.na = _float(props, "numerical_aperture", 0.0, 0.0, 1.0)
            self.focus = _float(props, "focus_distance", 0.0, 0.0, math.inf)
            self.near = _float(props, "near_clip", 1e-2, 0.0, math.inf)
            self.far = _float(props, "far_clip", 1e4, self.near, math.inf)
            if not self.far > self.near:        # (equal clips rendered black; orthographic refuses them)
                raise PluginError(f"{PLUGIN}: parameter 'far_clip' must be > near_clip ({self.near:g}), got {self.far:g}")
            self.m_needs_sample_3 = self.na > 0
            film = self.film()
            size, crop, offset = film.size(), film.crop_size(), film.crop_offset()
            self.aspect = float(size[0]) / max(float(size[1]), 1.0)
            # sample2 spans the film's crop window: its share and offset of the whole film (as
            # Mitsuba's orthographic sensor maps it; the whole field had been squeezed into the window)
            w, h = max(float(size[0]), 1.0), max(float(size[1]), 1.0)      # (a film of 0 pixels: refused later)
            self.crop_share = (float(crop[0]) / w, float(crop[1]) / h)
            self.crop_start = (float(offset[0]) / w, float(offset[1]) / h)

        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            wavelengths, weight = self.sample_wavelengths(dr.zeros(mi.SurfaceInteraction3f), sample1, active)
            to_world = self.world_transform()
            fx = self.crop_start[0] + sample2.x * self.crop_share[0]           # [0, 1] over the whole film
            fy = self.crop_start[1] + sample2.y * self.crop_share[1]
            local = mi.Point3f(1.0 - 2.0 * fx, (1.0 - 2.0 * fy) / self.aspect, 0.0)
            origin = to_world @ local
            ex = dr.normalize(to_world @ mi.Vector3f(1, 0, 0))
            ey = dr.normalize(to_world @ mi.Vector3f(0, 1, 0))
            ez = dr.normalize(to_world @ mi.Vector3f(0, 0, 1))
            if self.na > 0:
                pupil = mi.warp.square_to_uniform_disk_concentric(sample3) * self.na
                cos_t = dr.safe_sqrt(1.0 - dr.squared_norm(pupil))
                d = ex * pupil.x + ey * pupil.y + ez * cos_t
                # through the focal-plane point on this pixel's chief ray
                origin = origin + ez * self.focus - d * (self.focus / cos_t)
                scale = 1.0 / cos_t
            else:
                d, scale = ez, 1.0
            ray = mi.Ray3f(origin + d * (self.near * scale), d, time, wavelengths)
            ray.maxt = (self.far - self.near) * scale
            return ray, weight

        def sample_ray_differential(self, time, sample1, sample2, sample3, active=True):
            ray, weight = self.sample_ray(time, sample1, sample2, sample3, active)
            return mi.RayDifferential3f(ray), weight

        def bbox(self):
            return mi.ScalarBoundingBox3f()

        def to_string(self):
            return f"TelecentricSensor[numerical_aperture = {self.na:g}, focus_distance = {self.focus:g}]"

    TelecentricSensor.__name__ = TelecentricSensor.__qualname__ = "TelecentricSensor"
    return TelecentricSensor
