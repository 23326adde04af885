"""Complex arithmetic for the two back ends of the solver.

The transfer-matrix formulation in :mod:`calidea_mi.optics.solver` is written once against a
small set of operations (``sqrt_passive``, ``exp``, ``expm1_ratio``, ``select``, ``abs2``,
``real``). :class:`NumpyOps` maps them onto NumPy's native complex dtype; :class:`DrJitOps` onto
:class:`DrComplex`, a (re, im) pair of Dr.Jit arrays of any shape (``Float``, ``Float64`` or a
Mitsuba ``Spectrum`` whose lanes are wavelengths), so that one traced kernel carries every
wavelength of a path and stays differentiable.
"""
from __future__ import annotations

import numpy as np

__all__ = ["DrComplex", "NumpyOps", "DrJitOps"]


class NumpyOps:
    """Operations on NumPy complex arrays (float64 reference)."""

    @staticmethod
    def complex(re, im=0.0):
        return np.asarray(re) + 1j * np.asarray(im)

    @staticmethod
    def sqrt_passive(z):
        """Square root on the passive branch: Im >= 0, and Re >= 0 where Im == 0."""
        q = np.sqrt(z)
        flip = q.imag < 0
        return np.where(flip, -q, q) if np.any(flip) else q

    @staticmethod
    def exp(z):
        return np.exp(z)

    @staticmethod
    def mul_i(z):
        return 1j * z

    @staticmethod
    def expm1_ratio(x):
        """(exp(x) - 1, (exp(x) - 1) / x) with the ratio's limit 1 at x = 0, both accurate."""
        e1 = np.expm1(x)
        # below |x| = 1e-5 the series 1 + x/2 + x^2/6 is exact to rounding; it also keeps
        # subnormal x (a 1e-308 nm layer) away from an overflowing division
        small = np.abs(x.real) + np.abs(x.imag) < 1e-5
        if np.any(small):
            series = 1.0 + x * (0.5 + x * (1.0 / 6.0))
            return e1, np.where(small, series, e1 / np.where(small, 1.0, x))
        return e1, e1 / x

    @staticmethod
    def select(mask, a, b):
        return np.where(mask, a, b)

    @staticmethod
    def abs2(z):
        return z.real * z.real + z.imag * z.imag

    @staticmethod
    def real(z):
        return np.real(z)

    @staticmethod
    def is_zero(z):
        return z == 0


def _is_drjit(x) -> bool:
    return not isinstance(x, (int, float))


class DrComplex:
    """A complex number as a pair of Dr.Jit arrays (or Python floats), with +, -, *, /."""

    __slots__ = ("re", "im")

    def __init__(self, re, im=0.0):
        self.re = re
        self.im = im

    def __repr__(self):
        return f"DrComplex({self.re!r}, {self.im!r})"

    @staticmethod
    def _parts(other):
        if isinstance(other, DrComplex):
            return other.re, other.im
        if isinstance(other, complex):
            return other.real, other.imag
        return other, 0.0

    def __add__(self, other):
        re, im = self._parts(other)
        return DrComplex(self.re + re, self.im + im)

    __radd__ = __add__

    def __sub__(self, other):
        re, im = self._parts(other)
        return DrComplex(self.re - re, self.im - im)

    def __rsub__(self, other):
        re, im = self._parts(other)
        return DrComplex(re - self.re, im - self.im)

    def __neg__(self):
        return DrComplex(-self.re, -self.im)

    def __mul__(self, other):
        if isinstance(other, DrComplex):
            return DrComplex(self.re * other.re - self.im * other.im,
                             self.re * other.im + self.im * other.re)
        re, im = self._parts(other)
        if isinstance(other, complex):
            return DrComplex(self.re * re - self.im * im, self.re * im + self.im * re)
        return DrComplex(self.re * other, self.im * other)

    __rmul__ = __mul__

    def __truediv__(self, other):
        if isinstance(other, DrComplex):
            return self * other.reciprocal()
        if isinstance(other, complex):
            return self * (1.0 / other)
        inv = 1.0 / other
        return DrComplex(self.re * inv, self.im * inv)

    def __rtruediv__(self, other):
        return DrComplex(*self._parts(other)) / self

    def reciprocal(self):
        """1 / z, scaled by max(|Re|, |Im|) so that neither tiny nor huge |z| over/underflows."""
        import drjit as dr
        if not _is_drjit(self.re) and not _is_drjit(self.im):
            z = 1.0 / complex(self.re, self.im)
            return DrComplex(z.real, z.imag)
        scale = dr.maximum(dr.abs(self.re), dr.abs(self.im))
        inv_scale = 1.0 / scale
        c, d = self.re * inv_scale, self.im * inv_scale
        inv = inv_scale / (c * c + d * d)
        return DrComplex(c * inv, -d * inv)

    def conj(self):
        return DrComplex(self.re, -self.im)

    def mul_i(self):
        """i * z."""
        return DrComplex(-self.im, self.re)

    @property
    def real(self):
        return self.re

    @property
    def imag(self):
        return self.im


class DrJitOps:
    """Operations on :class:`DrComplex` values; ``double`` picks the series thresholds."""

    def __init__(self, double: bool):
        # |a| below which expm1(a) uses its Taylor series (truncation error < 1 ulp).
        self.series_limit = 0.1 if double else 0.3
        self.series_order = 10 if double else 8
        # |x| below which (exp(x) - 1) / x = 1 + x/2 + x^2/6 to rounding
        self.ratio_series_limit = 1e-5 if double else 2e-3

    @staticmethod
    def complex(re, im=0.0):
        return DrComplex(re, im)

    @staticmethod
    def sqrt_passive(z):
        """Stable principal square root on the passive branch (Im >= 0)."""
        import drjit as dr
        a, b = z.re, z.im
        mod = dr.sqrt(a * a + b * b)
        big = dr.sqrt(0.5 * (mod + dr.abs(a)))          # the larger of |Re|, |Im| of the root
        small = 0.5 * dr.abs(b) / dr.select(big > 0, big, 1.0)
        pos = a >= 0
        re = dr.select(pos, big, small)
        im = dr.select(pos, small, big)
        # passive media have Im(z) >= 0; for Im(z) < 0 (never for valid input) mirror the root
        re = dr.select(b < 0, -re, re)
        return DrComplex(re, im)

    @staticmethod
    def mul_i(z):
        return z.mul_i()

    @staticmethod
    def exp(z):
        import drjit as dr
        mag = dr.exp(z.re)
        s, c = dr.sincos(z.im)
        return DrComplex(mag * c, mag * s)

    def _expm1_real(self, a):
        import drjit as dr
        horner = 1.0  # expm1(a) = a (1 + a/2 (1 + a/3 (1 + ...)))
        for n in range(self.series_order, 1, -1):
            horner = 1.0 + (a * (1.0 / n)) * horner
        series = a * horner
        return dr.select(dr.abs(a) < self.series_limit, series, dr.exp(a) - 1.0)

    def expm1_ratio(self, x):
        """(exp(x) - 1, (exp(x) - 1) / x), accurate for small |x|, ratio = 1 at x = 0."""
        import drjit as dr
        a, b = x.re, x.im
        s, c = dr.sincos(b)
        s_half = dr.sin(0.5 * b)
        em1 = self._expm1_real(a)
        e1 = DrComplex(em1 * c - 2.0 * s_half * s_half, (em1 + 1.0) * s)
        # small |x|: ratio = 1 + x/2 + x^2/6 (exact to rounding), also for x = 0 and subnormals
        small = dr.abs(a) + dr.abs(b) < self.ratio_series_limit
        safe = DrComplex(dr.select(small, 1.0, a), dr.select(small, 0.0, b))
        direct = e1 / safe
        series = (x * (1.0 / 6.0) + 0.5) * x + 1.0
        return e1, DrComplex(dr.select(small, series.re, direct.re),
                             dr.select(small, series.im, direct.im))

    @staticmethod
    def select(mask, a, b):
        import drjit as dr
        if isinstance(a, DrComplex) or isinstance(b, DrComplex):
            a = a if isinstance(a, DrComplex) else DrComplex(*DrComplex._parts(a))
            b = b if isinstance(b, DrComplex) else DrComplex(*DrComplex._parts(b))
            return DrComplex(dr.select(mask, a.re, b.re), dr.select(mask, a.im, b.im))
        return dr.select(mask, a, b)

    @staticmethod
    def abs2(z):
        if isinstance(z, DrComplex):
            return z.re * z.re + z.im * z.im
        return z * z

    @staticmethod
    def real(z):
        return z.re if isinstance(z, DrComplex) else z

    @staticmethod
    def is_zero(z):
        if isinstance(z, DrComplex):
            return (z.re == 0) & (z.im == 0)
        return z == 0
