"""``calidea render``: render an XML scene to a linear sRGB EXR (+ spectral EXR, PNG preview).

    calidea render scenes/microscope.xml --spp 64 --out image.exr \\
        [--variant llvm_ad_spectral] [--polarized] [--spectral-exr bands.exr] \\
        [--bands 400 700 10] [--png preview.png] [--param key=value ...] [--list-params]

Mitsuba's own flags work where they make sense: ``-D name=value`` (= ``--param``), ``-o FILE``
(= ``--out``), ``-m VARIANT`` (= ``--variant``); e.g.
``calidea render scenes/microscope.xml -m llvm_ad_spectral -D width=256 -o image.exr``.
(Mitsuba's C++ executable cannot load the Python plugins, so ``mitsuba scene.xml`` fails.)

Spectral by default (``llvm_ad_spectral``): the film becomes a specfilm of narrow bands and the
sRGB image is computed from the spectra through :mod:`calidea_mi.color` (see
:mod:`calidea_mi.render`). ``calidea info image.exr`` lists what was written.
"""
from __future__ import annotations

from ..validate import MAX_SPP      # (the one owner of the limit: the CLI's --spp, -D spp)
from . import _common

HELP = "render an XML scene (bundled name or file) to a linear sRGB EXR, spectral EXR and PNG"


def add_arguments(p) -> None:
    """The flags of ``calidea render`` (``calidea render -h`` lists them)."""
    from ..render import DEFAULT_BANDS_NM, DEFAULT_VARIANT

    p.add_argument("scene", help="scene XML file, or a bundled scene name (microscope, "
                                 "microscope_lateral45, flat_multilayer, shield_patch)")
    p.add_argument("--out", "-o", help="linear float32 sRGB EXR to write (channels R, G, B)")
    p.add_argument("--spp", metavar="N", help="samples per pixel (default: the scene's spp)")
    p.add_argument("--variant", "-m", default=DEFAULT_VARIANT,
                   help=f"Mitsuba variant (default {DEFAULT_VARIANT})")
    p.add_argument("--polarized", action="store_true",
                   help="use the variant's _polarized sibling (llvm_ad_spectral_polarized): light reflected "
                        "twice or more keeps s and p apart (unpolarized variants average them at each "
                        "reflection: the dips' blue ring ~17 %% too dark)")
    p.add_argument("--spectral-exr", metavar="BANDS.exr",
                   help="also write the spectral image (one T.<wavelength>nm channel per band; S0..S3 if polarized)")
    p.add_argument("--bands", type=float, nargs=3, metavar=("START", "STOP", "STEP"),
                   help="band centres START..STOP and width STEP [nm] (default "
                        f"{' '.join(f'{b:g}' for b in DEFAULT_BANDS_NM)}; a scene with its own "
                        "specfilm keeps its bands)")
    p.add_argument("--png", metavar="PREVIEW.png", help="also write a tone-mapped PNG preview")
    p.add_argument("--exposure", default="0", metavar="STOPS",
                   help="PNG preview exposure [stops] (default 0)")
    p.add_argument("--tonemap", default="clip", choices=["clip", "reinhard"],
                   help="PNG preview tone mapping (default clip)")
    p.add_argument("--param", "-p", "-D", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene <default> parameter (repeatable), e.g. -D width=256")
    p.add_argument("--seed", default="0", metavar="N", help="base seed (default 0)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.add_argument("--list-params", action="store_true",
                   help="print the scene's parameters and their defaults, then exit")


def parse_params(items) -> dict:
    """``["key=value", ...]`` -> ``{"key": "value"}``; ValueError naming a malformed item."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--param expects KEY=VALUE, got {item!r}")
        if key in out:
            raise ValueError(f"--param {key} given twice ({out[key]!r} and {value!r})")
        out[key] = value.strip()
    return out


#: scene parameters that are counts (pixels, samples, path depth), checked before Mitsuba sees them
COUNT_PARAMS = {"width": 1, "height": 1, "spp": 1, "max_depth": -1}
#: most preview exposure [stops], either sign: beyond it every pixel is black or white (and 2**1e308 overflows)
MAX_EXPOSURE_STOPS = 64.0


def check_params(params: dict, defaults: dict) -> dict:
    """Check ``-D`` values the CLI can judge: counts (width, height, spp, max_depth) are whole
    numbers in range, and a parameter whose default is a number gets a finite number."""
    for key, value in params.items():
        flag = f"-D/--param {key}"
        if key in COUNT_PARAMS:
            n = _common.count(flag, value, COUNT_PARAMS[key], MAX_SPP if key == "spp" else 2 ** 31 - 1)
            if key == "max_depth" and n == 0:
                raise ValueError(f"{flag} must be -1 (no limit) or >= 1, got 0")
            params[key] = str(n)
        elif key in defaults and _is_number(defaults[key]):
            _common.number(flag, value)
    return params


def _is_number(text) -> bool:
    try:
        float(text)
    except (TypeError, ValueError):
        return False
    return True


def check_memory(params: dict, defaults: dict, bands) -> None:
    """Refuse an image whose pixels would not fit in memory (naming -D width / height)."""
    from ..render import BYTES_PER_PIXEL_BAND, DEFAULT_BANDS_NM

    w, h = (int(float(params.get(k, defaults.get(k, 0)) or 0)) for k in ("width", "height"))
    start, stop, step = bands or DEFAULT_BANDS_NM
    n_bands = int(round((stop - start) / step)) + 1 if step > 0 else 1
    _common.check_memory(f"an image of -D width={w} x height={h} with {n_bands} bands",
                         float(w) * h * (n_bands + 4) * BYTES_PER_PIXEL_BAND)


def run(args) -> int:
    """Run ``calidea render`` on the parsed ``args``; returns the exit status."""
    from .. import files
    from ..render import render_scene, scene_defaults

    if args.list_params:
        for key, value in scene_defaults(args.scene).items():
            print(f"{key} = {value}")
        return 0
    if not (args.out or args.spectral_exr or args.png):
        raise ValueError("nothing to write: give --out IMAGE.exr (and/or --spectral-exr, --png)")
    _common.with_suffix("--out", args.out, (".exr",), " (a linear sRGB OpenEXR image)")
    _common.with_suffix("--spectral-exr", args.spectral_exr, (".exr",), " (a spectral OpenEXR image)")
    _common.with_suffix("--png", args.png, (".png",))
    if args.spectral_exr:                                # (found only after the render)
        from ..render import resolve_variant
        from ..variants import is_spectral
        with _common.flag_names({"variant": "-m/--variant"}):
            variant = resolve_variant(args.variant, args.polarized)
        if not is_spectral(variant):
            raise ValueError(f"--spectral-exr needs a spectral variant (e.g. -m llvm_ad_spectral), got -m {variant}")
    exposure = _common.number("--exposure", args.exposure, -MAX_EXPOSURE_STOPS, MAX_EXPOSURE_STOPS)
    outputs = files.check_outputs({"--out": args.out, "--spectral-exr": args.spectral_exr,
                                   "--png": args.png}, inputs={"the scene": args.scene})
    defaults = scene_defaults(args.scene)
    params = check_params(parse_params(args.param), defaults)
    spp = None if args.spp is None else _common.count("--spp", args.spp, 1, MAX_SPP)
    if spp is not None and "spp" in params:  # render_scene lets --spp win: -D spp was ignored
        raise ValueError(f"--spp {spp} and -D/--param spp={params['spp']} both set the samples per pixel; give one")
    seed = _common.seed(args.seed)
    bands = {"spectral_bands": "--bands"}
    if args.bands is not None:
        from ..spectral import band_grid
        with _common.flag_names(bands):
            band_grid(args.bands)
    check_memory(params, defaults, args.bands)
    with _common.locks(outputs), _common.flag_names(bands):
        result = render_scene(args.scene, spp=spp, variant=args.variant, params=params,
                              spectral_bands=args.bands, seed=seed, progress=not args.quiet,
                              polarized=args.polarized)
        written = result.save(outputs.get("--out"), spectral_exr=outputs.get("--spectral-exr"),
                              png=outputs.get("--png"), exposure_stops=exposure,
                              tonemap=args.tonemap)
    m = result.metadata
    print(f"rendered {m['scene']} ({m['width']}x{m['height']}, {m['spp']} spp, {m['variant']}, "
          f"{m['passes']} pass{'es' if m['passes'] != 1 else ''}) in {m['wall_s']:.1f} s")
    for kind, path in written.items():
        print(f"  wrote {kind}: {path}")
    return 0
