"""Angle-wavelength maps of a sweep: the reflectance and each bounce component against incidence,
with the paper's Eq. 2 (flat mirror: falls with angle) and Eq. 5 (double reflection inside a
dip: rises with angle) overlaid, the reverse iridescence as a picture."""
from __future__ import annotations

import numpy as np

from .parameters import PARAMETERS

__all__ = ["sweep_stack", "angle_wavelength_map", "select_map"]

_PANELS = (("reflectance", "reflectance"), ("one_bounce", "one bounce"), ("two_bounce", "two bounces"),
           ("three_plus", "three or more"))


def sweep_stack(ds):
    """The stack of a sweep (or of the selected point of a stack sweep): its ``stack`` attribute,
    else :meth:`Stack.paper` with the stack parameters found in the attributes and coordinates."""
    from ..optics import Stack
    if "stack" in ds.attrs:
        import json
        return Stack.from_dict(json.loads(ds.attrs["stack"]))
    kwargs = {}
    for name, p in PARAMETERS.items():
        if p.group != "stack":
            continue
        if name in ds.coords and ds[name].ndim == 0:
            kwargs[p.target] = ds[name].item()
        elif name in ds.attrs:
            kwargs[p.target] = ds.attrs[name]
    return Stack.paper(**kwargs)


def select_map(ds, selection: dict, name: str = "selection"):
    """The (incidence_deg, wavelength_nm) slice of ``ds``: ``selection`` fixes the other dims."""
    if "incidence_deg" not in ds.dims:
        raise ValueError(f"the sweep has no incidence_deg dimension (dims: {', '.join(ds.dims)}); "
                         f"an angle-wavelength map needs one")
    for key, value in selection.items():
        if key not in ds.dims or key in ("incidence_deg", "wavelength_nm"):
            fixable = [d for d in ds.dims if d not in ("incidence_deg", "wavelength_nm")]
            what = f"fixable: {', '.join(fixable)}" if fixable else \
                f"its dimensions are {', '.join(ds.dims)}, the map's axes: nothing to fix"
            raise ValueError(f"{name} {key}={value}: not a swept dimension to fix ({what})")
        if value not in ds[key].values:
            raise ValueError(f"{name} {key}={value}: not in the sweep ({', '.join(map(str, ds[key].values))})")
    ds = ds.sel(selection)
    extra = [d for d in ds.dims if d not in ("incidence_deg", "wavelength_nm")]
    if extra:
        raise ValueError(f"the sweep also varies {', '.join(extra)}: fix it with {name} "
                         + " ".join(f"{d}={ds[d].values[0]}" for d in extra))
    return ds


def _cell_edges(*centres) -> list[np.ndarray]:
    """Cell edges about each axis's centres (halfway between them; a single centre: +-1, as
    matplotlib's "nearest" shading cannot size it and drew nothing, with no word)."""
    out = []
    for c in centres:
        c = np.asarray(c, dtype=np.float64)
        if c.size == 1:
            out.append(c[0] + np.array([-1.0, 1.0]))
            continue
        mid = 0.5 * (c[1:] + c[:-1])
        out.append(np.concatenate([[2 * c[0] - mid[0]], mid, [2 * c[-1] - mid[-1]]]))
    return out


def angle_wavelength_map(ds, title: str | None = None):
    """A matplotlib Figure: one panel per variable (reflectance and the components it has),
    incidence on x, wavelength on y, the Eq. 2 and Eq. 5 curves overlaid."""
    from matplotlib.figure import Figure

    from ..bragg import bragg_wavelength_nm, double_reflection_wavelength_nm, period_and_mean_index
    panels = [(v, label) for v, label in _PANELS if v in ds and np.isfinite(ds[v].values).any()]
    theta = ds["incidence_deg"].values
    wl = ds["wavelength_nm"].values
    a, n = period_and_mean_index(sweep_stack(ds))
    curve_t = np.linspace(theta.min(), theta.max(), 200)
    eq2 = bragg_wavelength_nm(a, n, curve_t)
    eq5 = double_reflection_wavelength_nm(a, n, curve_t)
    fig = Figure(figsize=(3.6 * len(panels), 3.6), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (var, label) in zip(axes, panels):
        z = ds[var].transpose("wavelength_nm", "incidence_deg").values
        mesh = ax.pcolormesh(*_cell_edges(theta, wl), z, shading="flat", cmap="magma")
        fig.colorbar(mesh, ax=ax, shrink=0.85)
        ax.plot(curve_t, eq2, color="cyan", lw=1.2, label="Eq. 2 (flat)")
        ax.plot(curve_t, eq5, color="lime", lw=1.2, ls="--", label="Eq. 5 (double)")
        ax.set_ylim(wl.min(), wl.max())
        ax.set_xlabel("incidence [deg]")
        ax.set_title(label)
    axes[0].set_ylabel("wavelength [nm]")
    axes[0].legend(loc="lower left", fontsize=7)
    if title:
        fig.suptitle(title)
    return fig
