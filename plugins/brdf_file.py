"""Reading a BRDF table file (``calidea_mi.brdf/1``, see BRDF_FORMAT in the docs) for the
``dimpled_multilayer`` plugin: validation with one-line errors, the C4v fold of a direction pair
into the table's fundamental domain, and the per-node sampling weights.

NumPy only; the plugin uploads the arrays to Dr.Jit. Nothing here does optics: the delta lobe's
R_stack comes from :mod:`calidea_mi.optics` (through the plugin's response table).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from calidea_mi.optics import Stack

FORMAT = "calidea_mi.brdf/1"
DIMS = ("theta_i_deg", "phi_i_deg", "wavelength_nm", "theta_o_deg", "phi_o_deg")
REQUIRED = ("brdf", "delta_weight", "flat_share", "theta_o_edge_deg", "phi_o_edge_deg")


class BrdfFileError(ValueError):
    """A missing or invalid BRDF table file; the message names the plugin, parameter and file."""


def open_dataset(path: Path, who: str):
    """The file as an xarray Dataset (NetCDF or Zarr), or a one-line :class:`BrdfFileError`."""
    import xarray as xr
    if not path.exists():
        raise BrdfFileError(f"{who}: parameter 'filename': no such file {str(path)!r}")
    try:
        if path.suffix == ".zarr" or path.is_dir():
            return xr.open_zarr(path).load()
        return xr.load_dataset(path)
    except Exception as e:   # any reader failure: not a table
        raise BrdfFileError(f"{who}: parameter 'filename': {str(path)!r} is not a NetCDF/Zarr "
                            f"BRDF table ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None


def projected_solid_angle(theta_edge_deg, phi_edge_deg) -> np.ndarray:
    """Projected solid angle (n_to, n_po) of the outgoing bins [sr]."""
    s2 = np.sin(np.radians(np.asarray(theta_edge_deg, dtype=np.float64))) ** 2
    dphi = np.radians(np.diff(np.asarray(phi_edge_deg, dtype=np.float64)))
    return 0.5 * np.diff(s2)[:, None] * dphi[None, :]


class BrdfTable:
    """A validated BRDF table (the arrays the plugin needs, float64 unless stated).

    Attributes
    ----------
    theta_i_deg, phi_i_deg, wavelength_nm : numpy.ndarray
        Incidence nodes and wavelength bin centres.
    theta_o_edge_deg, phi_o_edge_deg : numpy.ndarray
        Outgoing bin edges.
    brdf : numpy.ndarray
        (n_ti, n_pi, n_wl, n_to, n_po) tabulated lobe [1/sr].
    delta_weight : numpy.ndarray
        (n_ti, n_pi, n_wl) the specular delta lobe's reflectance.
    flat_share : float
    stack : Stack or None
        The stack the table was made with (``stack_json``), for the exact delta lobe.
    psa : numpy.ndarray
        (n_to, n_po) projected solid angle of each outgoing bin [sr].
    """

    def __init__(self, path, who: str = "dimpled_multilayer"):
        self.path = Path(path)
        ds = open_dataset(self.path, who)
        _check_dataset(ds, self.path, who)
        self.theta_i_deg = np.asarray(ds["theta_i_deg"], dtype=np.float64)
        self.phi_i_deg = np.asarray(ds["phi_i_deg"], dtype=np.float64)
        self.wavelength_nm = np.asarray(ds["wavelength_nm"], dtype=np.float64)
        self.theta_o_edge_deg = np.asarray(ds["theta_o_edge_deg"], dtype=np.float64)
        self.phi_o_edge_deg = np.asarray(ds["phi_o_edge_deg"], dtype=np.float64)
        self.brdf = np.asarray(ds["brdf"].transpose(*DIMS), dtype=np.float64)
        self.delta_weight = np.asarray(ds["delta_weight"].transpose(*DIMS[:3]), dtype=np.float64)
        self.flat_share = float(ds["flat_share"])
        text = ds.attrs.get("stack_json")
        self.stack = Stack.from_json(text) if text else None
        self.psa = projected_solid_angle(self.theta_o_edge_deg, self.phi_o_edge_deg)
        _check_values(self, who)

    @property
    def shape(self) -> tuple:
        return self.brdf.shape

    def lobe_albedo(self) -> np.ndarray:
        """(n_ti, n_pi, n_wl) albedo of the tabulated lobe: sum of brdf x projected solid angle."""
        return np.einsum("abwtp,tp->abw", self.brdf, self.psa)

    def sampling_weights(self) -> np.ndarray:
        """(n_ti, n_pi, n_to, n_po) what each bin gets of a node's tabulated lobe, averaged over
        wavelength: brdf x projected solid angle. Positive wherever brdf is at any wavelength."""
        return np.einsum("abwtp,tp->abtp", self.brdf, self.psa) / self.brdf.shape[2]

    def channel_brdf(self, weights) -> np.ndarray:
        """(n_ti, n_pi, k, n_to, n_po) the lobe integrated over wavelength with ``weights`` (k,
        n_wl) per channel (RGB: the colour-matching weights at the table's wavelengths)."""
        return np.einsum("cw,abwtp->abctp", np.asarray(weights, dtype=np.float64), self.brdf)


def _check_dataset(ds, path: Path, who: str) -> None:
    """Format, variables and dimensions, or a one-line error."""
    def fail(what):
        raise BrdfFileError(f"{who}: parameter 'filename': {str(path)!r} {what}")
    fmt = ds.attrs.get("format")
    if fmt != FORMAT:
        fail(f"is not a {FORMAT} table (format attribute = {fmt!r})")
    missing = [v for v in REQUIRED if v not in ds.variables]
    if missing:
        fail(f"lacks the variable(s) {', '.join(missing)}")
    if set(ds["brdf"].dims) != set(DIMS):
        fail(f"has brdf dims {tuple(ds['brdf'].dims)}, expected {DIMS}")
    if set(ds["delta_weight"].dims) != set(DIMS[:3]):
        fail(f"has delta_weight dims {tuple(ds['delta_weight'].dims)}, expected {DIMS[:3]}")


def _check_values(t: BrdfTable, who: str) -> None:
    """Grids increasing and inside their ranges, values finite and non-negative."""
    def fail(what):
        raise BrdfFileError(f"{who}: parameter 'filename': {str(t.path)!r}: {what}")
    for name in ("theta_i_deg", "phi_i_deg", "wavelength_nm", "theta_o_edge_deg", "phi_o_edge_deg"):
        v = getattr(t, name)
        if not np.all(np.isfinite(v)) or np.any(np.diff(v) <= 0):
            fail(f"{name} must be finite and increasing, got {v.tolist()}")
    if t.theta_i_deg[0] < 0 or t.theta_i_deg[-1] >= 90:
        fail(f"theta_i_deg must lie in [0, 90), got {t.theta_i_deg.tolist()}")
    if t.phi_i_deg[0] < 0 or t.phi_i_deg[-1] > 45:
        fail(f"phi_i_deg must lie in [0, 45] (C4v), got {t.phi_i_deg.tolist()}")
    te, pe = t.theta_o_edge_deg, t.phi_o_edge_deg
    if abs(te[0]) > 1e-6 or abs(te[-1] - 90) > 1e-6:
        fail(f"theta_o_edge_deg must run from 0 to 90, got {te[0]:g}..{te[-1]:g}")
    if abs(pe[0]) > 1e-6 or abs(pe[-1] - 360) > 1e-6 or np.ptp(np.diff(pe)) > 1e-6:
        fail(f"phi_o_edge_deg must be uniform from 0 to 360, got {pe[0]:g}..{pe[-1]:g}")
    if t.brdf.shape[3:] != t.psa.shape:
        fail(f"brdf has {t.brdf.shape[3:]} outgoing bins but the edges give {t.psa.shape}")
    for name in ("brdf", "delta_weight"):
        v = getattr(t, name)
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            fail(f"{name} must be finite and >= 0")
    if not 0 <= t.flat_share <= 1:
        fail(f"flat_share must be in [0, 1], got {t.flat_share}")
    if t.stack is None and np.any(t.delta_weight > 0):
        fail("has a delta lobe but no stack_json attribute (the stack to evaluate it)")


def fold_c4v(phi_i_deg, phi_o_deg):
    """The C4v operation that maps the incidence azimuth into [0, 45], applied to both azimuths
    (NumPy; the plugin has the same in Dr.Jit): returns (folded phi_i, folded phi_o in [0, 360))."""
    pi = np.mod(phi_i_deg, 360.0)
    k = np.floor(pi / 90.0)
    pi_r = pi - 90.0 * k
    po_r = phi_o_deg - 90.0 * k
    mirror = pi_r > 45.0
    return np.where(mirror, 90.0 - pi_r, pi_r), np.mod(np.where(mirror, 90.0 - po_r, po_r), 360.0)
