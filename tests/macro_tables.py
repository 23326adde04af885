"""Synthetic BRDF tables in the ``calidea_mi.brdf/1`` format, with closed-form bin averages, for
the macro-scale plugin's tests.

The lobe: f = a(lambda, theta_i) / pi x G(theta_o) x (1 + c4 cos k phi_o + c2 cos 2 (phi_o - phi_i)),
G = (m + 2) / 2 cos^m theta_o, so that its albedo is exactly a(lambda, theta_i) (G is normalized
in projected solid angle, the cosines integrate to zero over phi_o), and it is invariant under the
square lattice's C4v operations (k = 4) or the hexagonal one's C6v (``order=6``: k = 6) applied to
both directions. The delta lobe: flat_share x R_stack.
"""
from __future__ import annotations

import numpy as np

from calidea_mi.optics import Stack

M = 4           # G's exponent
C4, C2 = 0.3, 0.3


def lobe_albedo(wavelength_nm, theta_i_deg):
    """a(lambda, theta_i): the tabulated lobe's albedo (a yellow-green bump that shifts blue)."""
    wl, th = np.broadcast_arrays(np.asarray(wavelength_nm, float), np.asarray(theta_i_deg, float))
    return 0.25 + 0.2 * np.exp(-((wl - 560.0 + 2.0 * th) / 50.0) ** 2)


def _theta_mean(e0, e1):
    """Mean of G over [e0, e1] in projected solid angle (closed form)."""
    c0, c1 = np.cos(e0), np.cos(e1)
    return (c0 ** (M + 2) - c1 ** (M + 2)) / (np.sin(e1) ** 2 - np.sin(e0) ** 2)


def _cos_mean(k, shift, p0, p1):
    """Mean of cos(k phi + shift) over [p0, p1]."""
    return (np.sin(k * p1 + shift) - np.sin(k * p0 + shift)) / (k * (p1 - p0))


def analytic_brdf(theta_i_deg, phi_i_deg, wavelength_nm, theta_edge_deg, phi_edge_deg, order: int = 4):
    """The lobe averaged over each outgoing bin: (n_ti, n_pi, n_wl, n_to, n_po)."""
    te, pe = np.radians(theta_edge_deg), np.radians(phi_edge_deg)
    g = _theta_mean(te[:-1], te[1:])                                    # (n_to,)
    pi_ = np.radians(np.asarray(phi_i_deg, float))
    az = (1 + C4 * _cos_mean(order, 0.0, pe[None, :-1], pe[None, 1:])
          + C2 * _cos_mean(2, -2 * pi_[:, None], pe[None, :-1], pe[None, 1:]))      # (n_pi, n_po)
    a = lobe_albedo(np.asarray(wavelength_nm)[None, :], np.asarray(theta_i_deg)[:, None])   # (n_ti, n_wl)
    return (a[:, None, :, None, None] / np.pi * g[None, None, None, :, None] * az[None, :, None, None, :])


def point_brdf(theta_i_deg, phi_i_deg, wavelength_nm, theta_o_deg, phi_o_deg):
    """The lobe itself at one direction pair (not bin-averaged)."""
    to, po, pi_ = np.radians(theta_o_deg), np.radians(phi_o_deg), np.radians(phi_i_deg)
    g = (M + 2) / 2 * np.cos(to) ** M
    return lobe_albedo(wavelength_nm, theta_i_deg) / np.pi * g * (1 + C4 * np.cos(4 * po) + C2 * np.cos(2 * (po - pi_)))


def reciprocal_point(theta_i_deg, phi_i_deg, wavelength_nm, theta_o_deg, phi_o_deg):
    """A reciprocal, C4v-invariant lobe: f(i, o) = f(o, i) =
    A(lambda) / pi cos^M theta_i cos^M theta_o (1 + C4 cos 4 phi_i + C4 cos 4 phi_o + C2 cos 2 (phi_o - phi_i))."""
    ti, to = np.radians(theta_i_deg), np.radians(theta_o_deg)
    pi_, po = np.radians(phi_i_deg), np.radians(phi_o_deg)
    az = 1 + C4 * np.cos(4 * pi_) + C4 * np.cos(4 * po) + C2 * np.cos(2 * (po - pi_))
    return lobe_albedo(wavelength_nm, 0.0) / np.pi * (np.cos(ti) * np.cos(to)) ** M * az


def reciprocal_brdf(theta_i_deg, phi_i_deg, wavelength_nm, theta_edge_deg, phi_edge_deg):
    """:func:`reciprocal_point` averaged over each outgoing bin in projected solid angle (closed
    form): (n_ti, n_pi, n_wl, n_to, n_po)."""
    te, pe = np.radians(theta_edge_deg), np.radians(phi_edge_deg)
    g = _theta_mean(te[:-1], te[1:]) * 2 / (M + 2)                      # mean of cos^M theta_o
    pi_ = np.radians(np.asarray(phi_i_deg, float))[:, None]
    az = (1 + C4 * np.cos(4 * pi_) + C4 * _cos_mean(4, 0.0, pe[None, :-1], pe[None, 1:])
          + C2 * _cos_mean(2, -2 * pi_, pe[None, :-1], pe[None, 1:]))               # (n_pi, n_po)
    a = lobe_albedo(np.asarray(wavelength_nm), 0.0) / np.pi                          # (n_wl,)
    ci = np.cos(np.radians(np.asarray(theta_i_deg, float))) ** M                     # (n_ti,)
    return (ci[:, None, None, None, None] * az[None, :, None, None, :] * a[None, None, :, None, None]
            * g[None, None, None, :, None])


def synthetic_dataset(theta_i_deg=(0.0, 20.0, 40.0, 60.0), phi_i_deg=(0.0, 15.0, 30.0, 45.0),
                      wl_edges_nm=np.arange(380.0, 781.0, 20.0), n_theta_o=9, n_phi_o=24,
                      flat_share=0.6, stack: Stack | None = None, theta_o_edge_deg=None,
                      reciprocal: bool = False, order: int = 4):
    """An xarray Dataset in the BRDF table format (see the format document); ``reciprocal``:
    the lobe of :func:`reciprocal_brdf` instead of :func:`analytic_brdf`; ``order`` 6: a C6v
    table (its incidence azimuths must then lie in [0, 30])."""
    import xarray as xr
    stack = Stack.paper() if stack is None else stack
    ti, pi_ = np.asarray(theta_i_deg, float), np.asarray(phi_i_deg, float)
    we = np.asarray(wl_edges_nm, float)
    wl = 0.5 * (we[1:] + we[:-1])
    te = np.linspace(0, 90, n_theta_o + 1) if theta_o_edge_deg is None else np.asarray(theta_o_edge_deg, float)
    pe = np.linspace(0, 360, n_phi_o + 1)
    brdf = reciprocal_brdf(ti, pi_, wl, te, pe) if reciprocal else analytic_brdf(ti, pi_, wl, te, pe, order)
    # the format's delta lobe: flat_share x R averaged over each wavelength bin (201 points)
    fine = we[:-1, None] + (we[1:] - we[:-1])[:, None] * np.linspace(0.0, 1.0, 201)[None, :]   # (n_wl, 201)
    R = np.trapezoid(stack.reflectance(fine[None], ti[:, None, None]), fine[None], axis=-1) / np.diff(we)[None, :]
    delta = np.broadcast_to(flat_share * R[:, None, :], (len(ti), len(pi_), len(wl))).copy()
    psa = 0.5 * np.diff(np.sin(np.radians(te)) ** 2)[:, None] * np.radians(np.diff(pe))[None, :]
    albedo = delta + np.einsum("abwtp,tp->abw", brdf, psa)
    dims = ("theta_i_deg", "phi_i_deg", "wavelength_nm", "theta_o_deg", "phi_o_deg")
    ds = xr.Dataset(
        {"brdf": (dims, brdf.astype(np.float32)), "brdf_stderr": (dims, np.zeros(brdf.shape, np.float32)),
         "delta_weight": (dims[:3], delta), "albedo": (dims[:3], albedo),
         "albedo_stderr": (dims[:3], np.zeros(albedo.shape)), "flat_share": ((), flat_share),
         "wavelength_edge_nm": (("wavelength_edge",), we), "theta_o_edge_deg": (("theta_o_edge",), te),
         "phi_o_edge_deg": (("phi_o_edge",), pe)},
        coords={"theta_i_deg": ti, "phi_i_deg": pi_, "wavelength_nm": wl,
                "theta_o_deg": 0.5 * (te[1:] + te[:-1]), "phi_o_deg": 0.5 * (pe[1:] + pe[:-1])},
        attrs={"format": "calidea_mi.brdf/1", "symmetry": {4: "C4v", 6: "C6v"}[order],
               "stack_json": stack.to_json(None),
               "illumination": "cell", "polarization": "unpolarized"})
    return ds


def write_synthetic(path, **kwargs):
    """Write :func:`synthetic_dataset` to ``path`` (NetCDF) and return the path."""
    synthetic_dataset(**kwargs).to_netcdf(path, engine="h5netcdf")
    return path
