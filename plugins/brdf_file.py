"""The ``dimpled_multilayer`` plugin's view of a BRDF table file (``calidea_mi.brdf/1``): the
arrays it needs, as float64 NumPy, and the per-node sampling weights.

Reading and validating the file is :func:`calidea_mi.multiscale.table.load_brdf_table`'s (one
owner, one set of one-line errors); the lattice symmetry's fold is
:func:`calidea_mi.multiscale.symmetry.fold_azimuth` (NumPy and Dr.Jit). Nothing here does optics:
the delta lobe's R_stack comes from :mod:`calidea_mi.optics` (through the plugin's response table).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from calidea_mi.multiscale.goniometer import projected_solid_angle
from calidea_mi.multiscale.symmetry import sector_of
from calidea_mi.multiscale.table import DIMS, BrdfFileError, load_brdf_table
from calidea_mi.optics import Stack

__all__ = ["BrdfFileError", "BrdfTable", "projected_solid_angle"]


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
    symmetry : str
        The lattice's point group its incidences are folded by (``"C4v"``, ``"C6v"``), and
        ``sector_deg`` its rotation's angle (90, 60).
    psa : numpy.ndarray
        (n_to, n_po) projected solid angle of each outgoing bin [sr].
    """

    def __init__(self, path, who: str = "dimpled_multilayer"):
        self.path = Path(path)
        ds = load_brdf_table(self.path, f"{who}: parameter 'filename'")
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
        self.symmetry = str(ds.attrs.get("symmetry", "C4v"))
        self.sector_deg = sector_of(self.symmetry)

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
