"""Benchmark: render time of the ``multilayer`` plugin against Mitsuba's built-in ``dielectric``.

The same scene in one run, in ``llvm_ad_spectral`` and ``llvm_ad_spectral_polarized``: a sphere
(radius 1) standing on a 6 x 6 rectangle, both carrying the BSDF under test, under a constant
environment of uniform spectral radiance 1, seen by a 512 x 512 perspective camera, 32 spp
(``independent`` sampler, box filter), ``path`` integrator with max_depth 8. The BSDF is the
built-in ``dielectric`` (int_ior 1.56, the anchor) or ``multilayer`` with ``Stack.paper()``,
``method`` = table / exact, ``transmission`` on / off.

Each configuration: load the scene (the plugin builds its tables here), render once to compile
(same spp and resolution); then every configuration of the variant is rendered once per round, 3
(``--rounds``) interleaved rounds with new seeds, best round kept (``np.asarray`` of the image
forces completion). A second anchor, the built-in ``conductor`` with eta 1.56, k 0, reflects
like the dielectric without a transmitted lobe: the fair comparison for ``transmission`` off.
Mpaths/s = 512 x 512 x 32 camera paths / best render time; ``x diel`` = render time / the
dielectric's (the target: <= 1.3 for the table path). ``kernel ops`` is the size of the render
megakernel (Dr.Jit kernel history) with only that configuration's scene alive (see
:func:`alone_kernel_ops`), and ``sides`` tells how the plugin evaluates the front / back side (a
side's table is refused when its measured interpolation error exceeds the plugin's tolerance).

Also: the ResponseTable of ``Stack.paper()`` (build time, measured max interpolation error), and
``calidea_mi.flat_spectrum(Stack.paper(), 15, spp=N)`` for N = 2^12 .. 2^18: wall time (cold:
first call at that N, including kernel compilation; warm: a second call, another seed) and the
max relative error against the optics core's bin-averaged R (5 nm bins).

The table section also measures the substrate side on its ``CriticalAxis`` (light that gets
out; beyond the critical angle the plugin runs the exact recursion where the table misses the
bound) and the error at 805 angles packed within +-0.02 in cos of the critical angle.

``--levers`` adds, to the same interleaved rounds, the table configuration (transmission on)
with one of its levers undone at load time: ``bilinear`` interpolation in wavelength instead
of stochastic (two rows gathered per wavelength instead of one), ``float32`` storage instead of 16-bit codes,
nodes uniform in ``wavelength`` (1881) instead of in wavenumber (817), and (polarized) a
``joined back table`` (the substrate side's own CriticalAxis table) instead of the front table
by reciprocity, and ``all`` (the plugin as it was before them); ``unaligned``: the table uploaded from
NumPy's own buffer instead of 64-byte aligned memory (:mod:`calidea_mi.jit_arrays`). The table section prints each table's size against the L2 cache.

``--quick`` (about 2 minutes on 2 shared cores): 128 x 128, 3 rounds, the table and built-in
configurations only, polarized tables, two flat runs. ``--variant`` picks the variants (repeat
it, e.g. ``--variant cuda_ad_spectral --variant cuda_ad_spectral_polarized`` on a GPU); the
flat runs use the first unpolarized one.

    .venv/bin/python benchmarks/bench_plugin.py [--quick] [--levers] [--rounds N] [--variant NAME ...]
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

from _timing import load_line, machine_line  # noqa: E402

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

TARGET_RATIO = 1.3
VARIANTS = ("llvm_ad_spectral", "llvm_ad_spectral_polarized")


def scene_dict(bsdf: dict, res: int, spp: int) -> dict:
    T = mi.ScalarTransform4f
    return {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 8},
        "sensor": {"type": "perspective", "fov": 40.0,
                   "to_world": T().look_at(origin=[0, -4.5, 2.2], target=[0, 0, 0.3], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": spp}},
        "env": {"type": "constant", "radiance": {"type": "uniform", "value": 1.0}},
        "sphere": {"type": "sphere", "center": [0, 0, 1], "radius": 1.0, "bsdf": bsdf},
        "floor": {"type": "rectangle", "to_world": T().scale([3, 3, 1]), "bsdf": bsdf},
    }


def render_s(scene, spp, seed):
    t0 = time.perf_counter()
    img = mi.render(scene, spp=spp, seed=seed)
    arr = np.asarray(img)
    dr.sync_thread()
    return time.perf_counter() - t0, arr


def alone_kernel_ops(make, lever) -> int:
    """The render megakernel's size for the BSDF ``make()`` with no other scene alive: a
    virtual call traces every live instance of its domain, so while all configurations are
    loaded (the timed rounds) each megakernel holds the code of every BSDF (all configurations
    pay alike; only the size shown here is the configuration's own)."""
    import gc
    with lever_undone(lever):
        scene = mi.load_dict(scene_dict(make(), 16, 1))
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    render_s(scene, 1, 0)
    ops = megakernel_ops()
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    del scene
    gc.collect()
    return ops


def megakernel_ops() -> int:
    hist = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
    return max((int(k.get("operation_count", 0)) for k in hist), default=0)


def sides_of(scene) -> str:
    """How the plugin on the first shape serves its front/back side: 'table', 'exact',
    'recip' (the back from the front table by reciprocity), 'table+tir' (a CriticalAxis table,
    the exact recursion beyond the critical angle) or 'none'; '-' for a built-in."""
    try:
        resp = scene.shapes()[0].bsdf().response
    except Exception:
        return "-"
    if resp.method != "table":
        return "exact/exact" if resp.transmission else "exact/none"
    front = "table" if resp.tables[0] is not None else "exact"
    if not resp.transmission:
        back = "none"
    elif resp.back_by_reciprocity:
        back = "recip"
    elif resp.tables[1] is None:
        back = "exact"
    else:
        back = "table+tir" if resp.back_exact_below > 0 else "table"
    return f"{front}/{back}"


@contextlib.contextmanager
def lever_undone(lever):
    """While loading: the multilayer plugin with ``lever`` undone (None: as it is)."""
    from calidea_mi.optics.table import ResponseTable
    import calidea_mi.plugins._common as common
    import calidea_mi.plugins.multilayer as multilayer
    import calidea_mi.optics.table as table_module
    saved = (ResponseTable.quantize, multilayer.parse_stack, common.LayerResponse._reciprocal_possible)
    saved_upload = table_module.to_jit

    def wavelength_grid(*a, **k):
        return {**saved[1](*a, **k), "table_wavelength_axis": "wavelength"}
    try:
        if lever in ("float32", "all"):
            ResponseTable.quantize = lambda self: self
        if lever in ("wavelength", "all"):
            multilayer.parse_stack = wavelength_grid
        if lever == "joined back table" or (lever == "all" and mi.is_polarized):
            common.LayerResponse._reciprocal_possible = lambda self: False
        if lever == "unaligned":      # NumPy's own (16-byte aligned) buffer, as before jit_arrays
            table_module.to_jit = lambda array_type, v, dtype=np.float32: array_type(
                np.ascontiguousarray(v, dtype=dtype).ravel())
        yield
    finally:
        table_module.to_jit = saved_upload
        ResponseTable.quantize, multilayer.parse_stack, common.LayerResponse._reciprocal_possible = saved


LEVERS = ("bilinear", "float32", "wavelength", "joined back table", "all", "unaligned")


def lever_of(name: str) -> str | None:
    """The lever a configuration named ``name`` undoes (None: the plugin as it is)."""
    return next((x for x in LEVERS if name.endswith(", " + x)), None)


def bench_renders(res, spp, quick, variants, levers=False, rounds=3):
    """All configurations of a variant are loaded and warmed up first, then timed in
    interleaved rounds (one render of each per round, new seed each round), so that a slow
    drift of the machine's speed biases no ratio; each configuration's best round counts."""
    import calidea_mi as cm
    from calidea_mi.scenes import multilayer_bsdf
    stack = cm.Stack.paper()
    n_paths = res * res * spp
    configs = [("dielectric (built-in)", lambda: {"type": "dielectric", "int_ior": 1.56, "ext_ior": 1.0}),
               ("conductor (built-in)", lambda: {"type": "conductor", "eta": 1.56, "k": 0.0})]
    for method in (("table",) if quick else ("table", "exact")):
        for trans in (True, False):
            configs.append((f"multilayer {method}, T {'on' if trans else 'off'}",
                            lambda m=method, t=trans: multilayer_bsdf(stack, method=m, transmission=t)))
    for lever in LEVERS if levers else ():
        interpolation = "bilinear" if lever in ("bilinear", "all") else "stochastic"
        configs.append((f"T on, {lever}", lambda i=interpolation: {
            **multilayer_bsdf(stack, method="table", transmission=True), "table_interpolation": i}))
    results = {}
    for variant in variants:
        mi.set_variant(variant)
        cm.register_plugins(variant)
        # unpolarized: the back side came by reciprocity already before the joined table's lever
        kept = [(name, make) for name, make in configs
                if not (name.endswith("joined back table") and not variant.endswith("polarized"))]
        ops = {name: alone_kernel_ops(make, lever_of(name)) for name, make in kept}
        loaded = []
        for name, make in kept:
            t0 = time.perf_counter()
            with lever_undone(lever_of(name)):
                scene = mi.load_dict(scene_dict(make(), res, spp))
            t_load = time.perf_counter() - t0
            t_first, _ = render_s(scene, spp, 0)
            loaded.append(dict(name=name, scene=scene, load=t_load, first=t_first, ops=ops[name], times=[], img=None))
        for r in range(rounds):
            for c in loaded:
                dt, c["img"] = render_s(c["scene"], spp, 1 + r)
                c["times"].append(dt)
        print(f"\n## {variant}: {res}x{res}, {spp} spp = {n_paths / 1e6:.2f} Mpaths per render, "
              f"best of {rounds} interleaved rounds")
        head = (f"{'BSDF':<26} {'load s':>7} {'1st s':>7} {'render s':>9} {'Mpaths/s':>9} {'x diel':>7} "
                f"{'x cond':>7} {'kernel ops':>10} {'sides':>12} {'mean px':>8}")
        print(head)
        print("-" * len(head))
        diel = min(loaded[0]["times"])
        cond = min(loaded[1]["times"])
        for c in loaded:
            best = min(c["times"])
            results[(variant, c["name"])] = (best / diel, best / cond, sides_of(c["scene"]))
            print(f"{c['name']:<26} {c['load']:>7.2f} {c['first']:>7.2f} {best:>9.3f} {n_paths / best / 1e6:>9.2f} "
                  f"{best / diel:>7.2f} {best / cond:>7.2f} {c['ops']:>10} {sides_of(c['scene']):>12} "
                  f"{float(np.mean(c['img'])):>8.4f}")
        print("# conductor: eta 1.56, k 0: the same Fresnel reflection as the dielectric, no transmitted lobe "
              "(the built-in analogue of 'T off')")
        del loaded
    return results


def l2_bytes_per_core() -> int:
    """This machine's level-2 cache per core (Linux sysfs; 1 MiB when it cannot be read): the
    table sizes are printed against it, as lookups beyond it miss (sessions ran on machines with
    1 and 2 MiB)."""
    base = "/sys/devices/system/cpu/cpu0/cache"
    try:
        for index in sorted(os.listdir(base)):
            with open(os.path.join(base, index, "level")) as f:
                if f.read().strip() != "2":
                    continue
            with open(os.path.join(base, index, "size")) as f:
                text = f.read().strip().upper()
            scale = {"K": 2 ** 10, "M": 2 ** 20}.get(text[-1], 1)
            return int(text.rstrip("KM")) * scale
    except (OSError, ValueError):
        pass
    return 2 ** 20


L2_BYTES = l2_bytes_per_core()


def bench_table(quick):
    """Build time, size as gathered and measured error of the response tables of Stack.paper()
    as the plugin builds them (16-bit values, nodes uniform in wavenumber), and the back side's
    own tables (used when reciprocity does not apply, e.g. absorbing layers)."""
    from calidea_mi.optics import Stack
    from calidea_mi.optics.table import ResponseTable
    from calidea_mi._llvm import llvm_problem
    print("\n## ResponseTable(Stack.paper()) as the plugin builds it: 360-830 nm, nodes uniform in 1 / wavelength "
          "(0.25 nm step at 360 nm: 817 nodes), 512 cos nodes, 16-bit values "
          f"(built with the {'Dr.Jit' if llvm_problem() is None else 'NumPy'} float64 solver)")
    head = (f"{'table':<34} {'mode':<12} {'build s':>8} {'gathered':>18} "
            f"{'max |table - exact| (max over channels)'}")
    print(head)
    print("-" * (len(head) + 30))
    front, back = Stack.paper(), Stack.paper().reversed()
    cos_c = float(np.sqrt(1 - (1 / 1.56) ** 2))
    errors = {}
    cases = [("front (T off: R / R, rr)", front, "unpolarized", "cos", 1),
             ("front (T off: R / R, rr)", front, "polarized", "cos", 2),
             ("both sides, reciprocity (T on)", front, "unpolarized", "cos", 1),
             ("both sides, reciprocity (T on)", front, "reciprocal", "cos", 4),
             ("back, uniform in cos", back, "polarized", "cos", 4),
             ("back, CriticalAxis", back, "polarized", "critical", 4)]
    for side, stack, mode, axis, words in cases:
        if quick and mode == "unpolarized":
            continue
        t0 = time.perf_counter()
        table = ResponseTable(stack, mode=mode, axis=axis, wavelength_axis="wavenumber").quantize()
        t_build = time.perf_counter() - t0
        size = len(table.wavelength_nm) * table.n_cos * words * 4
        parts = {"all": (0.0, 1.0)} if stack is front else {"out": (cos_c, 1.0), "tir": (0.0, cos_c)}
        errs = {k: max(table.max_error(n_probe=4096, cos_range=r).values()) for k, r in parts.items()}
        if stack is back or mode == "reciprocal":
            errs.update(_near_kink_errors(table, stack is back, cos_c))
        errors[(side, mode)] = errs
        print(f"{side:<34} {mode:<12} {t_build:>8.3f} {size / 2 ** 20:>6.2f} MiB ({size / L2_BYTES:>4.2f} L2) "
              + ", ".join(f"{k} {v:.1e}" for k, v in errs.items()))
    from calidea_mi.plugins._common import TABLE_TOLERANCE
    print(f"# out: cos theta >= cos_c = {cos_c:.4f} (light gets out), tir: beyond the critical angle. The plugin uses "
          f"a table where its max error (4096 probes) is <= {TABLE_TOLERANCE:g}, else the exact recursion "
          "(polarized back side beyond the critical angle: guided modes of the layers turn the phase of "
          "conj(r_s) r_p too fast for a table). 'gathered': the 16-bit words a lookup gathers (two channels "
          "per word; one channel: both cos nodes of a cell per word); the old float32 tables of all "
          "channels on 1881 nodes were 7.3 MiB (spectral) and 2 x 29 MiB (polarized, joined)")
    return errors


def _near_kink_errors(table, own_axis, cos_c):
    """Max error of the substrate side's 8 polarized channels at 64 wavelengths x 805 angles
    within +-0.02 in cos of the critical angle: from its own table (``own_axis``) or from a
    ``reciprocal`` front table at the exterior angle (where light gets out)."""
    from calidea_mi.optics import Stack
    from calidea_mi.optics.table import conjugate_cos, exact_channels
    from calidea_mi.spectral import MITSUBA_RANGE_NM
    back = Stack.paper().reversed()
    wl = np.random.default_rng(0).uniform(*MITSUBA_RANGE_NM, 64)[:, None]
    cos = cos_c + np.linspace(-0.02, 0.02, 805)[None, :]
    exact = exact_channels(back, wl, cos, "polarized")
    out = cos[0] >= cos_c
    if own_axis:
        approx = table.lookup(wl, cos)
        return {"near kink, out": float(np.max(np.abs(approx - exact)[:, out])),
                "near kink, tir": float(np.max(np.abs(approx - exact)[:, ~out]))}
    cos_ext = conjugate_cos(back, cos[:, out])
    v = table.lookup(wl, cos_ext)
    approx = np.stack([v[..., 0], v[..., 1], v[..., 6], v[..., 7], 1 - v[..., 0], 1 - v[..., 1], v[..., 4], v[..., 5]], -1)
    return {"back near kink, out": float(np.max(np.abs(approx - exact[:, out])))}


def bench_flat(quick, variant):
    import calidea_mi as cm
    from calidea_mi.spectrometer import SpectralBins
    stack = cm.Stack.paper()
    ref = SpectralBins.uniform(380.0, 780.0, 5.0).average(lambda w: stack.reflectance(w, 15.0))
    print(f"\n## flat_spectrum(Stack.paper(), 15 deg, spp=N), {variant}, 80 bins of 5 nm, vs the "
          "optics core's bin-averaged R")
    print("# its ldsampler rounds N up to a power of 4 ('used'): odd powers of 2 run as the next even one")
    head = (f"{'method':<7} {'N':>5} {'used':>5} {'cold s':>7} {'warm s':>7} {'max rel err':>11} "
            f"{'max abs err':>11} {'mean rel err':>12}")
    print(head)
    print("-" * len(head))
    exps = (12, 16) if quick else range(12, 19)
    level = mi.log_level()
    mi.set_log_level(mi.LogLevel.Error)  # the sampler's rounding warning, once per odd power
    try:
        for method in ("table", "exact"):
            for k in exps:
                n = 2 ** k
                used = 2 * ((k + 1) // 2)
                t0 = time.perf_counter()
                cm.flat_spectrum(stack, 15.0, spp=n, method=method, seed=0, variant=variant)
                cold = time.perf_counter() - t0
                t0 = time.perf_counter()
                _, v = cm.flat_spectrum(stack, 15.0, spp=n, method=method, seed=1, variant=variant)
                warm = time.perf_counter() - t0
                rel = (v - ref) / ref
                print(f"{method:<7} {'2^' + str(k):>5} {'2^' + str(used):>5} {cold:>7.2f} {warm:>7.2f} "
                      f"{np.max(np.abs(rel)):>11.2e} {np.max(np.abs(v - ref)):>11.2e} {np.mean(rel):>+12.2e}")
    finally:
        mi.set_log_level(level)
    print("# min R over the bins = {:.4f} (at {:.1f} nm): a relative error there is |dR| / {:.4f}".format(
        float(ref.min()), 382.5 + 5 * int(np.argmin(ref)), float(ref.min())))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help="128x128, table and built-in configurations only, polarized tables, two flat runs")
    p.add_argument("--levers", action="store_true",
                   help="also time the table configuration with each of its levers undone (same rounds)")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3; best kept)")
    p.add_argument("--variant", action="append", default=None, metavar="NAME",
                   help=f"a Mitsuba variant to time (repeat for several; default {', '.join(VARIANTS)})")
    args = p.parse_args(argv)
    variants = args.variant or list(VARIANTS)
    for v in variants:
        if v not in mi.variants() or not ("spectral" in v and v.startswith(("llvm_", "cuda_"))):
            p.error(f"--variant must be a JIT spectral variant of this Mitsuba "
                    f"({', '.join(x for x in mi.variants() if 'spectral' in x and not x.startswith('scalar'))}), "
                    f"got {v!r}")
    t_start = time.perf_counter()
    mi.set_variant(variants[0])
    import calidea_mi  # noqa: F401  (registers the plugins)
    print("# calidea_mi plugin benchmark: multilayer BSDF vs the built-in dielectric")
    print(machine_line(("numpy", "drjit", "mitsuba")))
    print(load_line("start"))
    print(f"# Dr.Jit LLVM threads {dr.thread_count()}; render times exclude compilation (a warm-up render "
          "first; '1st s' shows it, and may be served by Dr.Jit's on-disk kernel cache of an earlier run)")
    res = 128 if args.quick else 512
    spp = 32
    if args.rounds < 1:
        p.error(f"--rounds must be >= 1, got {args.rounds}")
    ratios = bench_renders(res, spp, args.quick, variants, args.levers, args.rounds)
    errors = bench_table(args.quick)
    flat_variant = next((v for v in variants if not v.endswith("polarized")), None)
    if flat_variant is not None:
        bench_flat(args.quick, flat_variant)
    print_targets(ratios, errors)
    print(load_line("end"))
    print(f"# total wall time {time.perf_counter() - t_start:.0f} s")
    return 0


def print_targets(ratios, errors):
    """The issue's targets: render time ratios (same run) and the table errors near the kink."""
    from calidea_mi.plugins._common import TABLE_TOLERANCE
    print(f"\n## Target: multilayer method='table', transmission on, render time <= {TARGET_RATIO}x the "
          "built-in dielectric's (ratios from the rounds above)")
    for (variant, name), (r, rc, sides) in ratios.items():
        if name.startswith("multilayer table"):
            print(f"{variant:<28} {name:<24} {r:>5.2f}x dielectric -> {'MET' if r <= TARGET_RATIO else 'MISSED'}"
                  f"   ({rc:.2f}x conductor; sides {sides})")
    print(f"## Target: table error <= {TABLE_TOLERANCE:g} where the plugin uses a table")
    for (side, mode), errs in errors.items():
        if "uniform" in side:
            continue
        used = {k: v for k, v in errs.items() if not k.endswith("tir")}
        worst = max(used.values())
        print(f"{side:<32} {mode:<12} max {worst:.1e} -> {'MET' if worst <= TABLE_TOLERANCE else 'MISSED'}"
              + ("   (beyond the critical angle: exact recursion, table error there "
                 f"{max(v for k, v in errs.items() if k.endswith('tir')):.1e})" if len(used) < len(errs) else ""))


if __name__ == "__main__":
    sys.exit(main())
