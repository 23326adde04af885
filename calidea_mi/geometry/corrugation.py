"""A smooth, random, periodic corrugation field z = f(x, y) for the flat part of the shield.

The paper (Sec. III) describes the area between the dips as "not exactly flat, but bumpy, with a
corrugation the height of which can be estimated to 10-20 um". We model it as a periodic
tensor-product cubic B-spline whose control points are independent Gaussian numbers:

* smooth (C2), with exact analytic gradients (hence exact normals);
* periodic on any 2-D lattice (the spline lives in the lattice's fractional coordinates), so a
  tiled mesh stays seamless and a tracer can wrap rays;
* local: one evaluation reads 16 control points, whatever the size of the supercell;
* normalised exactly: zero mean and a prescribed RMS height over one period (through the
  B-spline Gram matrix, no sampling).

With i.i.d. control points of spacing ``Delta`` the field's autocorrelation along a lattice axis
is the degree-7 B-spline ``M7(s / Delta) / M7(0)``; it falls to 1/e at ``s = 1.18470 Delta``.
``correlation_length_um`` is that 1/e length.
"""
from __future__ import annotations

import math

import numpy as np

#: 1/e point of the normalised autocorrelation ``M7(s)/M7(0)`` of a cubic B-spline field with
#: i.i.d. control points of unit spacing (root of ``M7(s) = M7(0)/e``; checked in the tests).
CORRELATION_PER_KNOT = 1.1846958711967908

# Autocorrelation of the cubic B-spline at integer lags (= degree-7 B-spline M7(k)): the
# Gram matrix of the periodic spline basis, lags 0..3 (they sum to 1 with both signs).
_GRAM = np.array([2416.0, 1191.0, 120.0, 1.0]) / 5040.0


#: the most knots a random corrugation may have (a 1000 x 1000 grid: 8 MB of coefficients)
MAX_KNOTS = 10 ** 6


def _bspline_weights(t):
    """Uniform cubic B-spline weights and derivatives at ``t`` in [0, 1) for the control points
    ``floor - 1 .. floor + 2``; arrays of shape (4, ...)."""
    t2 = t * t
    t3 = t2 * t
    omt = 1.0 - t
    w = np.stack([omt * omt * omt, 3.0 * t3 - 6.0 * t2 + 4.0,
                  -3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0, t3]) / 6.0
    dw = np.stack([-omt * omt, 3.0 * t2 - 4.0 * t, -3.0 * t2 + 2.0 * t + 1.0, t2]) / 2.0
    return w, dw


def _periodic_gram_kernel(n: int) -> np.ndarray:
    """The Gram kernel wrapped onto ``n`` periodic knots (aliasing handled for small n)."""
    k = np.zeros(n)
    for lag, g in enumerate(_GRAM):
        k[lag % n] += g
        if lag:
            k[(-lag) % n] += g
    return k


class PeriodicCorrugation:
    """A periodic cubic B-spline height field on a 2-D lattice.

    Parameters
    ----------
    basis_um : array_like, shape (2, 2)
        The two period vectors (rows) [um]; the field satisfies
        ``f(p + i * basis[0] + j * basis[1]) = f(p)`` for integers i, j.
    coefficients_um : array_like, shape (nu, nv)
        Control points [um] on the knot grid in fractional coordinates.
    """

    def __init__(self, basis_um, coefficients_um):
        self.basis_um = np.array(basis_um, dtype=float).reshape(2, 2)
        self.coefficients_um = np.array(coefficients_um, dtype=float)
        if self.coefficients_um.ndim != 2 or min(self.coefficients_um.shape) < 1:
            raise ValueError("coefficients_um must be a non-empty 2-D array, got shape "
                             f"{self.coefficients_um.shape}")
        # p = u * b0 + v * b1  ->  (u, v) = p @ inv(B) with B rows b0, b1
        self._inv = np.linalg.inv(self.basis_um)
        for a in (self.basis_um, self._inv):
            a.setflags(write=False)
        self.coefficients_um.setflags(write=False)

    @classmethod
    def random(cls, basis_um, rms_um: float, correlation_length_um: float,
               rng: np.random.Generator) -> "PeriodicCorrugation":
        """A random field with zero mean and RMS height ``rms_um`` over one period [um].

        The knot spacing is ``correlation_length_um / CORRELATION_PER_KNOT``, rounded so that an
        integer number of knots (at least 4) fits each period vector.
        """
        basis = np.array(basis_um, dtype=float).reshape(2, 2)
        spacing = correlation_length_um / CORRELATION_PER_KNOT
        knots = [np.linalg.norm(b) / spacing for b in basis]
        if not all(np.isfinite(knots)) or np.prod([max(4.0, k) for k in knots]) > MAX_KNOTS:
            # (before any allocation: a tester's 1e-9-um correlation length asked for more than
            # the address space; 0.01 um grew past 13 GB)
            raise ValueError(f"corrugation_length_um {correlation_length_um:g} over a {np.linalg.norm(basis[0]):g}-um "
                             f"patch needs {np.prod([max(4.0, k) for k in knots]):.3g} knots; at most {MAX_KNOTS:.3g} "
                             f"(corrugation_length_um >= {correlation_length_um * math.sqrt(np.prod(knots) / MAX_KNOTS):.3g})")
        shape = tuple(max(4, int(round(k))) for k in knots)
        c = rng.standard_normal(shape)
        c -= c.mean()
        rms = cls._rms_of(c)
        if rms > 0:
            c *= rms_um / rms
        return cls(basis, c)

    @staticmethod
    def _rms_of(c: np.ndarray) -> float:
        """Exact RMS over one period of the spline with control points ``c`` (mean removed)."""
        nu, nv = c.shape
        ku = np.fft.fft(_periodic_gram_kernel(nu)).real
        kv = np.fft.fft(_periodic_gram_kernel(nv)).real
        conv = np.fft.ifft2(np.fft.fft2(c) * ku[:, None] * kv[None, :]).real
        mean = c.mean()
        return float(np.sqrt(max(np.mean(c * conv) - mean * mean, 0.0)))

    @property
    def rms_um(self) -> float:
        """RMS height over one period [um] (exact)."""
        return self._rms_of(self.coefficients_um)

    @property
    def bounds_um(self) -> tuple[float, float]:
        """Rigorous (min, max) of the field [um] (a B-spline lies in its control points' hull)."""
        return float(self.coefficients_um.min()), float(self.coefficients_um.max())

    def __call__(self, x, y, derivatives: bool = False):
        """Evaluate the field at (x, y) [um].

        Returns ``f`` [um], or ``(f, df/dx, df/dy)`` if ``derivatives`` (gradients are
        dimensionless), with the broadcast shape of x and y.
        """
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        bad = ~(np.isfinite(x) & np.isfinite(y))
        if bad.any():  # NaN out, no cast warnings
            out = self(np.where(bad, 0.0, x), np.where(bad, 0.0, y), derivatives)
            if not derivatives:
                return np.where(bad, np.nan, out)
            return tuple(np.where(bad, np.nan, o) for o in out)
        nu, nv = self.coefficients_um.shape
        uf = (x * self._inv[0, 0] + y * self._inv[1, 0]) * nu
        vf = (x * self._inv[0, 1] + y * self._inv[1, 1]) * nv
        iu = np.floor(uf)
        iv = np.floor(vf)
        wu, dwu = _bspline_weights(uf - iu)
        wv, dwv = _bspline_weights(vf - iv)
        iu = iu.astype(np.int64)
        iv = iv.astype(np.int64)
        c = self.coefficients_um
        f = np.zeros(x.shape)
        fu = np.zeros(x.shape) if derivatives else None
        fv = np.zeros(x.shape) if derivatives else None
        for a in range(4):
            ia = (iu + (a - 1)) % nu
            for b in range(4):
                cab = c[ia, (iv + (b - 1)) % nv]
                f += wu[a] * wv[b] * cab
                if derivatives:
                    fu += dwu[a] * wv[b] * cab
                    fv += wu[a] * dwv[b] * cab
        if not derivatives:
            return f
        fu *= nu
        fv *= nv
        # grad_p f = inv(B) @ (df/du, df/dv) with (u, v) = p @ inv(B)
        fx = self._inv[0, 0] * fu + self._inv[0, 1] * fv
        fy = self._inv[1, 0] * fu + self._inv[1, 1] * fv
        return f, fx, fy
