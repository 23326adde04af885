"""Closed forms of the one- and two-bounce BRDF lobes of a hemispherical dip in a flat plane, a
test-only oracle for the forward engine's goniometer (independent of its code: NumPy only).

Inside a sphere of radius R every reflection of a path has the same local angle theta, all its
chords lie in one plane through the centre, and each bounce turns the direction by
Delta = pi - 2 theta about that plane's normal. A wide collimated beam (propagation d) lights
the cell of area a^2; per unit area across the beam, the lines hitting the sphere at impact
parameter b = R sin theta scatter into solid angle with the classical cross-section
dsigma/dOmega = b |db/dpsi| / sin psi (psi: the angle between d and o):

* one bounce: psi = Delta, dsigma/dOmega = R^2 / 4 (the mirror sphere's uniform scattering);
* two bounces: psi = 2 Delta (or 2 pi - 2 Delta, the other sense around the centre),
  dsigma/dOmega = R^2 / (16 cos(psi / 2)) for each of the two paths.

A path counts where it exists on the dip (every hit below the plane z = 0, the sphere's centre
on it) and enters and leaves through the opening (the chord before the first hit and after the
last crosses z = 0 inside the sphere). Its BRDF is dsigma/dOmega x I / (a^2 cos theta_i
cos theta_o), with I for unpolarized light: one bounce (R_s + R_p) / 2; two bounces in one plane
of incidence at one angle, (R_s^2 + R_p^2) / 2 (Stokes), against ((R_s + R_p) / 2)^2 for the
s/p average per hit. Spectra are averaged over each wavelength bin with the engine's nodes and
weights (the powers are taken per node, before the average).
"""
from __future__ import annotations

import math

import numpy as np


def propagation(theta_i_deg: float, phi_i_deg: float) -> np.ndarray:
    """The beam's propagation direction for light coming from (theta_i, phi_i)."""
    t, p = math.radians(theta_i_deg), math.radians(phi_i_deg)
    return -np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def _rotate(v, axis, angle):
    """Rodrigues rotation of rows ``v`` about the rows ``axis`` (normalized here) by ``angle``."""
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, axis=-1, keepdims=True) * (1 - c)


def _enters_and_leaves(first, d, last, o):
    """The chord into the first hit and the one out of the last cross the plane z = 0."""
    q_in = first - 2 * np.sum(first * d, axis=-1, keepdims=True) * d
    q_out = last - 2 * np.sum(last * o, axis=-1, keepdims=True) * o
    return (q_in[:, 2] > 0) & (q_out[:, 2] > 0)


def one_bounce_paths(d, o, radius_um):
    """(cos theta, dsigma/dOmega, exists) of the one-bounce path from ``d`` into each row of ``o``."""
    D = np.broadcast_to(d, o.shape)
    n = o - D
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    p = -radius_um * n                                   # the hit: its inward normal is n
    ok = (p[:, 2] < 0) & _enters_and_leaves(p, D, p, o)
    return np.sum(o * n, axis=-1), np.full(len(o), radius_um ** 2 / 4), ok


def two_bounce_paths(d, o, radius_um):
    """The two two-bounce paths (one per sense around the centre) from ``d`` into each row of
    ``o``: a list of (cos theta, dsigma/dOmega, exists)."""
    D = np.broadcast_to(d, o.shape)
    psi = np.arccos(np.clip(np.sum(o * D, axis=-1), -1.0, 1.0))
    normal = np.cross(D, o)
    sigma = radius_um ** 2 / (16 * np.cos(psi / 2))
    paths = []
    for delta, sense in ((psi / 2, 1.0), (math.pi - psi / 2, -1.0)):
        d1 = _rotate(D, sense * normal, delta)
        o2 = _rotate(d1, sense * normal, delta)
        n1 = (d1 - D) / np.linalg.norm(d1 - D, axis=-1, keepdims=True)
        n2 = (o2 - d1) / np.linalg.norm(o2 - d1, axis=-1, keepdims=True)
        p1, p2 = -radius_um * n1, -radius_um * n2
        ok = (p1[:, 2] < 0) & (p2[:, 2] < 0) & _enters_and_leaves(p1, D, p2, o)
        ok &= np.abs(o2 - o).max(axis=-1) < 1e-9          # the rotation does land on o
        paths.append((np.cos((math.pi - delta) / 2), sigma, ok))
    return paths


def bin_directions(theta_edges_deg, phi_edges_deg, per_axis: int):
    """Directions splitting every outgoing bin into per_axis^2 parts of equal projected solid
    angle (midpoints in sin^2 theta and in phi): array (n_theta, n_phi, per_axis^2, 3)."""
    te, pe = np.radians(theta_edges_deg), np.radians(phi_edges_deg)
    frac = (np.arange(per_axis) + 0.5) / per_axis
    s2 = np.sin(te[:-1, None]) ** 2 + frac * (np.sin(te[1:, None]) ** 2 - np.sin(te[:-1, None]) ** 2)
    theta = np.arcsin(np.sqrt(s2))                                    # (n_t, k)
    phi = pe[:-1, None] + frac * np.diff(pe)[:, None]                 # (n_p, k)
    T = theta[:, None, :, None]
    P = phi[None, :, None, :]
    T, P = np.broadcast_arrays(T, P)
    o = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1)
    return o.reshape(len(theta), len(phi), per_axis ** 2, 3)


def lobe(stack, nodes_nm, weights, theta_i_deg, phi_i_deg, o, radius_um, period_um, bounces: int,
         model: str = "stokes", per_bin: int = 2):
    """Bin-averaged BRDF (n_bins, n_dirs) of the ``bounces`` (1 or 2) lobe at the rows of ``o``,
    and whether a path exists there (n_dirs,); ``nodes_nm`` and ``weights``: ``per_bin`` nodes
    per wavelength bin, weights summing to 1 in each bin."""
    d = propagation(theta_i_deg, phi_i_deg)
    paths = [one_bounce_paths(d, o, radius_um)] if bounces == 1 else two_bounce_paths(d, o, radius_um)
    total = np.zeros((len(weights) // per_bin, len(o)))
    exists = np.zeros(len(o), dtype=bool)
    for cos_theta, sigma, ok in paths:
        theta_deg = np.degrees(np.arccos(np.clip(cos_theta, 0.0, 1.0)))
        Rs = stack.reflectance(nodes_nm[None, :], theta_deg[:, None], polarization="s")
        Rp = stack.reflectance(nodes_nm[None, :], theta_deg[:, None], polarization="p")
        if model == "stokes":
            power = 0.5 * (Rs ** bounces + Rp ** bounces)
        else:
            power = (0.5 * (Rs + Rp)) ** bounces
        binned = (power * weights).reshape(len(o), -1, per_bin).sum(axis=-1)     # (n_dirs, n_bins)
        total += (np.where(ok, sigma, 0.0)[:, None] * binned).T
        exists |= ok
    return total / (period_um ** 2 * math.cos(math.radians(theta_i_deg)) * o[:, 2]), exists
