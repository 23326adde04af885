"""``calidea plot``: the angle-wavelength map of a sweep store (reflectance and each bounce
component against incidence, with the paper's Eq. 2 and Eq. 5 curves), as PNG."""
from __future__ import annotations

import sys
from pathlib import Path

HELP = "draw the angle-wavelength map of a sweep store (from calidea sweep) as PNG"


def add_arguments(p) -> None:
    """The flags of ``calidea plot`` (``calidea plot -h`` lists them)."""
    p.add_argument("store", help="a sweep store (folder written by calidea sweep)")
    p.add_argument("--out", help="PNG path (default: the store's name with .png)")
    p.add_argument("--sel", action="append", default=[], metavar="NAME=VALUE",
                   help="fix another swept dimension, e.g. radius_um=44 (repeatable)")


def run(args) -> int:
    """Run ``calidea plot`` on the parsed ``args``; returns the exit status."""
    from ..files import atomic_path, check_outputs
    from ..studies import open_sweep
    from ..studies.maps import angle_wavelength_map, select_map
    from . import _common
    from .sweep import _value
    if not args.store.strip():                 # (Path("") is the current folder)
        raise ValueError("the store is empty: give the folder calidea sweep wrote (e.g. calidea plot sweep.zarr)")
    if not Path(args.store).exists():
        raise ValueError(f"store {args.store!r} does not exist (give the folder calidea sweep wrote)")
    _common.with_suffix("--out", args.out, (".png",), " (the map is a PNG image)")
    out = Path(args.out) if args.out else Path(args.store.rstrip("/")).with_suffix(".png")
    check_outputs({"--out": out}, inputs={"store": args.store})
    selection = {}
    for text in args.sel:
        key, eq, value = text.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"--sel {text!r}: expected NAME=VALUE")
        if key.strip() in selection:          # (the last one was drawn, the title saying neither)
            raise ValueError(f"--sel {text!r}: {key.strip()} is selected twice; give one value per parameter")
        selection[key.strip()] = _value(value.strip())
    ds = open_sweep(args.store, "store")
    missing = int((~ds["done"].values).sum())
    if missing == ds["done"].size:
        raise ValueError(f"store {args.store!r} has no measured point yet (its sweep was stopped before the first): "
                         f"rerun the sweep to fill it")
    ds = select_map(ds, selection, "--sel")
    fig = angle_wavelength_map(ds, title=Path(args.store).name)
    with atomic_path(out, "--out") as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    note = f" ({missing} points not measured yet: blank)" if missing else ""
    print(f"wrote {out}{note}", file=sys.stderr)
    return 0
