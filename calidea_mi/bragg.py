"""The paper's closed forms for a Bragg mirror (Sec. IV-V): Eq. 1-2 (iridescence of the flat
mirror) and Eq. 4-5 (the "reverse" iridescence of the double reflection inside a dip)."""
from __future__ import annotations

import numpy as np

from .optics import Stack

__all__ = ["bragg_wavelength_nm", "double_reflection_angle_deg", "double_reflection_wavelength_nm",
           "period_and_mean_index"]


def bragg_wavelength_nm(period_nm: float, n_mean: float, gamma_deg=0.0):
    """Eq. 2: lambda(gamma) = 2 a sqrt(n^2 - sin^2 gamma), gamma the local incidence [deg]."""
    g = np.deg2rad(gamma_deg)
    return 2.0 * period_nm * np.sqrt(n_mean ** 2 - np.sin(g) ** 2)


def double_reflection_angle_deg(theta_deg):
    """Eq. 4: the local incidence of the symmetric double reflection, gamma = 45 - theta / 2."""
    return 45.0 - 0.5 * np.asarray(theta_deg, dtype=np.float64)


def double_reflection_wavelength_nm(period_nm: float, n_mean: float, theta_deg):
    """Eq. 5: lambda = 2 a sqrt((2 n^2 - 1) / 2 + sin(theta) / 2): grows with theta."""
    t = np.deg2rad(theta_deg)
    return 2.0 * period_nm * np.sqrt((2 * n_mean ** 2 - 1) / 2 + np.sin(t) / 2)


def period_and_mean_index(stack: Stack, period_layers: int = 2) -> tuple[float, float]:
    """Period a [nm] and thickness-weighted mean index of a periodic stack's first period
    (the paper's a and n-bar; real parts of the indices at 550 nm)."""
    layers = stack.layers[:period_layers]
    if len(layers) < period_layers:
        raise ValueError(f"the stack has fewer than {period_layers} layers")
    a = sum(l.thickness_nm for l in layers)
    if a <= 0:
        raise ValueError("the period has zero thickness")
    n = sum(l.thickness_nm * float(l.material.nk(550.0).real) for l in layers) / a
    return a, n
