"""Forward models of a fit: spectrum and exact Jacobian as functions of the parameter vector.

* :class:`FlatModel`: the flat stack's unpolarized R at each measurement's incidence (optionally
  the mean over each wavelength bin, Gauss-Legendre nodes), Jacobian by the solver's adjoint (:mod:`.ad`).
* :class:`~calidea_mi.fitting.paths.DimpledModel` (in :mod:`.paths`): the dimpled surface
  through recorded ray paths.

Every model maps x -> (prediction (n,), jacobian (n, P)) over the concatenated measurements,
with ``scale * R + background`` applied here.
"""
from __future__ import annotations

import numpy as np

from .ad import response_and_jacobian

__all__ = ["FlatModel", "apply_scale_background"]


def apply_scale_background(params, x, values, jac):
    """``scale * values + background`` and its Jacobian (P, n) -> (n, P)."""
    p = params.named(x)
    scale = p.get("scale", 1.0)
    out = scale * values + p.get("background", 0.0)
    J = scale * jac
    for j, name in enumerate(params.free):
        if name == "scale":
            J[j] = values
        elif name == "background":
            J[j] = 1.0
    return out, J.T


class FlatModel:
    """The flat stack seen by each measurement (unpolarized source, specular detector).

    Parameters
    ----------
    measurements : list of Measurement
    bin_width_nm : float or None
        None: R at the measured wavelengths; a width: the mean over a bin of that width
        centred there (Gauss-Legendre nodes, as many as the forward engine's bins of that width:
        :func:`~calidea_mi.spectrometer.forward.nodes_per_bin`).
    """

    kind = "flat"

    def __init__(self, measurements, bin_width_nm: float | None = None):
        wl, cos, self.groups = [], [], []
        from ..spectrometer.forward import nodes_for_width
        x, w = ((np.array([0.0]), np.array([1.0])) if bin_width_nm is None
                else np.polynomial.legendre.leggauss(nodes_for_width(bin_width_nm)))
        self.node_weights = (w / w.sum()) if bin_width_nm is not None else w
        half = 0.0 if bin_width_nm is None else 0.5 * float(bin_width_nm)
        for m in measurements:
            nodes = (m.wavelength_nm[:, None] + half * x[None, :]).ravel()
            wl.append(nodes)
            cos.append(np.full(nodes.shape, np.cos(np.radians(m.incidence_deg))))
            self.groups.append(len(m.wavelength_nm))
        self.wl, self.cos = np.concatenate(wl), np.concatenate(cos)
        self.per_point = len(x)

    def evaluate(self, params, x, jacobian: bool = True):
        """Model (n,) and Jacobian (n, P) (None without ``jacobian``)."""
        v, J = response_and_jacobian(params, x, self.wl, self.cos, "R", jacobian=jacobian)
        k = self.per_point
        v = (v[:, 0].reshape(-1, k) * self.node_weights).sum(axis=1)
        if J is None:
            J = np.zeros((len(params.free), len(v)))
        else:
            J = (J[:, :, 0].reshape(len(params.free), -1, k) * self.node_weights).sum(axis=2)
        out, Jt = apply_scale_background(params, x, v, J)
        return out, (Jt if jacobian else None)
