"""``calidea info``: what a file holds. An EXR image: size, channels, header attributes,
statistics. A BRDF file (``.nc``, ``.zarr``): its grids, what it was measured from and how, its
albedo and how good its error bars are (the issue's 2 % target where f is above 1 % of an
incidence's peak), and where they rest on few Monte Carlo paths."""
from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile

import numpy as np

HELP = ("describe EXR images (channels, header attributes, min/max/mean) and BRDF files (grids, source, "
        "albedo, error bars)")


def add_arguments(p) -> None:
    """The flags of ``calidea info`` (``calidea info -h`` lists them)."""
    p.add_argument("paths", nargs="+", metavar="FILE", help="EXR image(s) or BRDF file(s) (.nc, .zarr) to describe")
    p.add_argument("--part", type=int, default=0, help="part of a multi-part file (default 0)")
    p.add_argument("--no-stats", action="store_true",
                   help="skip the per-channel min/max/mean columns")


def _format_value(value, limit: int = 100) -> str:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, float):
        text = f"{value:.6g}"
    elif isinstance(value, (list, tuple)):
        items = [_format_value(v, limit) for v in value]
        text = "[" + ", ".join(items) + "]"
        if len(value) > 8:
            text = f"[{', '.join(items[:3])}, ..., {', '.join(items[-2:])}] ({len(value)} values)"
    elif isinstance(value, str):
        text = value
    else:  # OpenEXR enums (Compression.ZIP_COMPRESSION, ...) print by their name
        text = str(getattr(value, "name", value))
    return text if len(text) <= limit else text[:limit - 3] + "..."


def channel_stats(pixels: np.ndarray) -> tuple[float, float, float, int]:
    """(min, max, mean, number of non-finite pixels) over the finite pixels of a channel."""
    a = np.asarray(pixels, dtype=np.float64)
    finite = np.isfinite(a)
    bad = int(a.size - finite.sum())
    if bad == a.size:
        return math.nan, math.nan, math.nan, bad
    f = a[finite]
    return float(f.min()), float(f.max()), float(f.mean()), bad


def describe(path, part: int = 0, stats: bool = True) -> str:
    """The text ``calidea info`` prints for one file."""
    from ..io import exr_info, parse_spectral_channel_name

    infos, arrays, header, n_parts = exr_info(path, part)
    (x0, y0), (x1, y1) = (np.asarray(a) for a in header["dataWindow"])
    width, height = int(x1 - x0 + 1), int(y1 - y0 + 1)
    comp = _format_value(header.get("compression", "?"))
    lines = [f"{path}: {width} x {height} pixels, {len(infos)} channels, "
             f"compression {comp}" + (f", part {part} of {n_parts}" if n_parts > 1 else "")]
    name_w = max([len("channel")] + [len(c.name) for c in infos])
    head = f"  {'channel':<{name_w}}  {'type':<5}  {'size':>11}"
    if stats:
        head += f"  {'min':>12}  {'max':>12}  {'mean':>12}"
    lines.append(head)
    spectral = []
    for c in infos:
        size = f"{c.width}x{c.height}"
        if (c.x_sampling, c.y_sampling) != (1, 1):
            size += f"/{c.x_sampling}:{c.y_sampling}"
        row = f"  {c.name:<{name_w}}  {c.pixel_type:<5}  {size:>11}"
        if stats:
            lo, hi, mean, bad = channel_stats(arrays[c.name])
            row += f"  {lo:12.6g}  {hi:12.6g}  {mean:12.6g}"
            if bad:
                row += f"  ({bad} non-finite)"
        lines.append(row)
        parsed = parse_spectral_channel_name(c.name)
        if parsed is not None:
            spectral.append(parsed)
    if spectral:
        comps = sorted({s[0] for s in spectral})
        wl = sorted(s[1] for s in spectral)
        lines.append(f"  spectral: {len(spectral)} bands ({', '.join(comps)}), "
                     f"{wl[0]:g} .. {wl[-1]:g} nm")
    lines.append("  header:")
    for key in sorted(header):
        lines.append(f"    {key} = {_format_value(header[key])}")
    return "\n".join(lines)


@contextlib.contextmanager
def _c_output_captured():
    """Collect what C/C++ code writes to file descriptors 1 and 2 while the block runs (OpenEXR
    prints warnings about damaged files there); yields a list that then holds that text."""
    captured: list[str] = []
    saved = []
    with tempfile.TemporaryFile(mode="w+b") as sink:
        try:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(AttributeError, ValueError, OSError):
                    stream.flush()
            for fd in (1, 2):
                saved.append((fd, os.dup(fd)))
                os.dup2(sink.fileno(), fd)
        except OSError:  # no such descriptors (embedded): nothing to capture
            pass
        try:
            yield captured
        finally:
            for fd, copy in saved:
                os.dup2(copy, fd)
                os.close(copy)
            sink.seek(0)
            captured.append(sink.read().decode(errors="replace"))


def read_description(path, part: int = 0, stats: bool = True) -> str:
    """:func:`describe`, with a damaged or truncated file refused in one line (what OpenEXR
    printed about it folded into the message)."""
    with _c_output_captured() as noise:
        try:
            text, error = describe(path, part, stats), None
        except (ValueError, OSError, RuntimeError) as e:
            text, error = None, e
    if error is None:
        return text
    said = " ".join(line.strip() for line in "".join(noise).splitlines() if line.strip())
    damaged = "part must be in [0, 0)" in str(error) or said
    if damaged:
        raise ValueError(f"{path}: damaged or truncated EXR file (no readable part"
                         + (f"; OpenEXR: {said[:200]}" if said else "") + ")") from error
    raise error


def _grid_text(values, unit: str) -> str:
    """``0 .. 87.5 deg (36, step 2.5)``, or the one value."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 1:
        return f"{v[0]:g} {unit}"
    steps = np.diff(v)
    step = f", step {steps[0]:g}" if np.allclose(steps, steps[0]) else ", uneven"
    return f"{v[0]:g} .. {v[-1]:g} {unit} ({len(v)}{step})"


def _error_text(ds, strong, rel) -> list[str]:
    """The error bars against the issue's target: the worst and 99th-percentile error bar / f
    over the (wavelength, direction) bins above 1 % of their incidence's peak (``strong``, with
    their error bars / f ``rel``), how many are above 2 %, and (Monte Carlo and hybrid files)
    how many rest on fewer than 10 paths."""
    from ..multiscale.brdf import MIN_PATHS, STRONG_SHARE, empty_lobe_text
    dims = ("theta_i_deg", "phi_i_deg", "wavelength_nm", "theta_o_deg", "phi_o_deg")
    if not rel.size:
        return ["  " + empty_lobe_text(ds)]
    lines = [f"  error bar / f where f > {STRONG_SHARE:.0%} of its incidence's peak ({int(strong.sum())} bin values): "
             f"worst {rel.max():.2%}, 99th percentile {np.quantile(rel, 0.99):.2%}, "
             f"{int(np.count_nonzero(rel > 0.02))} above 2 %"]
    if "paths" in ds.variables:
        paths = ds["paths"].transpose(*dims[:2], *dims[3:]).values[:, :, None]
        few = int(np.count_nonzero(strong & (paths < MIN_PATHS)))
        which = "substrate paths (the hybrid's Monte Carlo part)" if ds.attrs.get("method") == "hybrid" else "paths"
        lines.append(f"  Monte Carlo {which}: {few} of those bin values have fewer than {MIN_PATHS} detected behind "
                     f"them" + (" (where they decide, their error bars are unreliable)" if few else ""))
        warned = (ds["few_path_bins"].values if "few_path_bins" in ds.variables
                  else ds.attrs.get("few_path_bins"))
        if warned is not None:       # (the measurement's count: paths by their importance weights)
            lines.append(f"  the measurement warned of {int(np.sum(warned))} bin values on fewer than {MIN_PATHS} "
                         f"paths counted by their weights ((sum w)^2 / sum w^2) that one path moves by more than "
                         f"1 %")
    return lines


def describe_brdf(path) -> str:
    """The text ``calidea info`` prints for a BRDF file (read and checked by
    :func:`~calidea_mi.multiscale.table.load_brdf_table`)."""
    import json

    from ..multiscale.brdf import relative_errors, strong_bins
    from ..multiscale.table import load_brdf_table
    ds = load_brdf_table(path)
    a = ds.attrs
    n_i = ds.sizes["theta_i_deg"] * ds.sizes["phi_i_deg"]
    lines = [f"{path}: BRDF file ({a.get('format')}), method {a.get('method', 'monte_carlo')}, {n_i} incidence"
             f"{'s' if n_i != 1 else ''}, symmetry {a.get('symmetry', 'C4v')}"]
    lines.append(f"  theta_i {_grid_text(ds.theta_i_deg.values, 'deg')}; "
                 f"phi_i {_grid_text(ds.phi_i_deg.values, 'deg')}")
    wl = ds["wavelength_edge_nm"].values
    nodes = a.get("wavelength_nodes_per_bin")
    lines.append(f"  wavelength: {ds.sizes['wavelength_nm']} bins, {wl[0]:g} .. {wl[-1]:g} nm"
                 + (f" ({nodes} nodes per bin)" if nodes is not None else ""))
    te, pe = ds["theta_o_edge_deg"].values, ds["phi_o_edge_deg"].values
    cells = ds["phi_o_cell_bins"].values if "phi_o_cell_bins" in ds.variables else None
    rows = 0 if cells is None else int(np.count_nonzero(cells > 1))
    pooled = "" if cells is None else (
        "; each bin its cell's mean: " + ", ".join(str(int(k)) for k in cells[cells > 1]) + " azimuth bins a cell in "
        + ("the polar row" if rows == 1 else f"the first {rows} rows") if rows else "; no cells")
    lines.append(f"  outgoing: {len(te) - 1} x {len(pe) - 1} bins ({np.diff(te)[0]:g} x {np.diff(pe)[0]:g} deg)"
                 + (pooled or "; single bins (made before cells)"))
    sample = a.get("sample", "?")
    if sample == "flat":
        lines.append("  sample: the flat stack")
    else:
        lines.append(f"  sample: {sample}{', ' + a['lattice'] if a.get('lattice') else ''}, dips r = "
                     f"{float(a.get('radius_um', 0)):g} um, period "
                     f"{float(a.get('period_um', 0)):g} um, depth {float(a.get('depth_um', 0)):g} um; flat share "
                     f"{float(ds['flat_share']):.4f}; "
                     + ("exact spheres" if a.get("method") == "analytic" else
                        f"{a.get('triangles_per_cell', '?')} triangles" + (f", normals {a['normals']}"
                                                                             if a.get("normals") else "")))
    with contextlib.suppress(ValueError, KeyError, TypeError):
        stack = json.loads(a["stack_json"])
        lines.append(f"  stack: {len(stack.get('layers', []))} layers, incident {stack.get('incident')}, substrate "
                     f"{stack.get('substrate')}")
    how = ("the closed form, no rays" if a.get("method") == "analytic" else
           f"{a.get('rays_per_incidence', '?')} rays per incidence, seed {a.get('seed', '?')}")
    lines.append(f"  measured: {how}, engine options {a.get('engine_options', '{}')}, "
                 f"{a.get('polarization_model', '?')} model; calidea_mi {a.get('calidea_mi_version', '?')}, "
                 f"{a.get('created_utc', '?')}")
    albedo, delta = ds["albedo"].values, ds["delta_weight"].values
    lines.append(f"  albedo {np.min(albedo):.4g} .. {np.max(albedo):.4g} (of it the flat ground's delta lobe "
                 f"{np.min(delta):.4g} .. {np.max(delta):.4g})")
    strong = strong_bins(ds)
    rel = relative_errors(ds, strong)
    lines += _error_text(ds, strong, rel)
    if a.get("error") and rel.size:
        lines.append(f"  error bars are: {a['error']}")
    return "\n".join(lines)


def _is_brdf(path) -> bool:
    """A NetCDF file or a Zarr folder (whatever its name) is read as a BRDF file."""
    from pathlib import Path
    p = Path(str(path))
    return p.suffix.lower() in (".nc", ".zarr") or p.is_dir()


def run(args) -> int:
    """Run ``calidea info`` on the parsed ``args``; returns the exit status: 2 if a file could
    not be described (its one-line error on stderr; the files after it are still described)."""
    import sys

    from .. import _cli_interrupt
    from ..cli import EXPECTED, one_line
    from . import _common
    failed, shown = 0, 0
    if args.part and all(_is_brdf(p) for p in args.paths):     # (mixed: --part is the EXRs')
        raise ValueError(f"--part {args.part} is for multi-part EXR files; {', '.join(map(repr, args.paths))} "
                         f"name{'s' if len(args.paths) == 1 else ''} BRDF files (.nc, .zarr)")
    for path in args.paths:
        try:
            with _common.flag_names({}, leading={"part": "--part"}):
                text = describe_brdf(path) if _is_brdf(path) else read_description(path, args.part,
                                                                                    stats=not args.no_stats)
        except EXPECTED as e:
            if len(args.paths) == 1 or getattr(args, "debug", False) or _cli_interrupt.was_interrupted():
                raise            # (the command's own handling: one file's error, --debug, Ctrl-C)
            failed += 1
            print(f"calidea info: error: {one_line(e)}", file=sys.stderr)
            continue
        print(("\n" if shown else "") + text)
        shown += 1
    return 2 if failed else 0
