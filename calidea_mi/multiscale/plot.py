"""A picture of one incidence's BRDF: the outgoing hemisphere in colour, per component.

Each panel is the hemisphere seen from above in projected-solid-angle coordinates
(x, y) = sin(theta_o) (cos phi_o, sin phi_o), so areas are projected solid angles and the rim is
grazing. A bin's colour is the sRGB (D65, :func:`calidea_mi.color.spectrum_to_srgb`) of its
BRDF spectrum, scaled so that the panel's 99th-percentile bin has luminance 1 (brighter ones
clip; the scale is in the title). The flat ground's exact delta lobe, at the specular direction, is a ring marker in its own
colour (it is a Dirac lobe: its weight, not a BRDF value, is in the legend).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["plot_hemisphere", "hemisphere_srgb"]


def hemisphere_srgb(wavelength_nm, f):
    """(n_t, n_p, 3) encoded sRGB of BRDF spectra ``f`` (n_wl, n_t, n_p), the 99th percentile of
    the lit bins' luminance Y scaled to 1, and that scale [1/sr]."""
    from ..color import spectrum_to_srgb, srgb_encode, spectrum_to_XYZ
    spectra = np.moveaxis(np.nan_to_num(np.asarray(f, dtype=np.float64)), 0, -1)
    Y = spectrum_to_XYZ(wavelength_nm, spectra)[..., 1]
    lit = Y[Y > 0]
    top = float(np.percentile(lit, 99)) if lit.size else 0.0
    if not top > 0:
        return np.zeros(spectra.shape[:-1] + (3,)), 0.0
    rgb = spectrum_to_srgb(wavelength_nm, spectra / top)
    return srgb_encode(np.clip(rgb, 0.0, 1.0)), top


def _quads(theta_edges_deg, phi_edges_deg, sub: int = 4):
    """Polygons of every (theta, phi) bin in projected-solid-angle coordinates."""
    polys = []
    for t0, t1 in zip(theta_edges_deg[:-1], theta_edges_deg[1:]):
        r0, r1 = math.sin(math.radians(t0)), math.sin(math.radians(t1))
        for p0, p1 in zip(phi_edges_deg[:-1], phi_edges_deg[1:]):
            a = np.radians(np.linspace(p0, p1, sub + 1))
            outer = np.column_stack([r1 * np.cos(a), r1 * np.sin(a)])
            inner = np.column_stack([r0 * np.cos(a[::-1]), r0 * np.sin(a[::-1])])
            polys.append(np.vstack([outer, inner]))
    return polys


def plot_hemisphere(ds, path, title: str | None = None) -> None:
    """Write a PNG of ``ds`` (one incidence of a BRDF Dataset): the total lobe and, when present,
    its one-, two- and three-plus-bounce parts, with the delta lobe marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from ..color import spectrum_to_srgb, srgb_encode, spectrum_to_XYZ
    wl = ds.wavelength_nm.values
    parts = [("brdf", "total (tabulated)")] + [(f"brdf_{c}", c.replace("_", " ")) for c in
                                                ("one_bounce", "two_bounce", "three_plus") if f"brdf_{c}" in ds]
    polys = _quads(ds.theta_o_edge_deg.values, ds.phi_o_edge_deg.values)
    fig, axes = plt.subplots(1, len(parts), figsize=(3.6 * len(parts), 4.0), squeeze=False)
    ti, pi = float(ds.theta_i_deg.values[0]), float(ds.phi_i_deg.values[0])
    s = math.sin(math.radians(ti))
    spec_xy = (s * math.cos(math.radians(pi + 180)), s * math.sin(math.radians(pi + 180)))
    delta = ds.delta_weight.values[0, 0]
    d_rgb = spectrum_to_srgb(wl, delta / max(float(spectrum_to_XYZ(wl, delta)[1]), 1e-300))
    d_rgb = srgb_encode(np.clip(d_rgb, 0.0, 1.0))
    for ax, (name, label) in zip(axes[0], parts):
        rgb, top = hemisphere_srgb(wl, ds[name].values[0, 0])
        ax.add_collection(PolyCollection(polys, facecolors=rgb.reshape(-1, 3), edgecolors="none"))
        ax.add_patch(plt.Circle((0, 0), 1.0, fill=False, color="0.5", lw=0.8))
        ax.plot(*spec_xy, "o", ms=10, mfc="none", mec=d_rgb, mew=2.5,
                label=f"delta lobe: weight Y={float(spectrum_to_XYZ(wl, delta)[1]):.3f}")
        ax.set_xlim(-1.05, 1.05)
        ax.set_ylim(-1.05, 1.05)
        ax.set_aspect("equal")
        ax.set_facecolor("black")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{label}\nwhite: Y = {top:.3g} /sr", fontsize=9)
    axes[0][0].legend(loc="lower left", fontsize=7, framealpha=0.6)
    fig.suptitle(title or f"BRDF at incidence theta_i = {ti:g} deg, phi_i = {pi:g} deg "
                          f"(view from above, x = sin(theta_o) cos(phi_o))", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.savefig(path, dpi=110)
    plt.close(fig)
