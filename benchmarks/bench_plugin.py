"""Benchmark: render time of the ``multilayer`` plugin against Mitsuba's built-in ``dielectric``.

The same scene in one run, in ``llvm_ad_spectral`` and ``llvm_ad_spectral_polarized``: a sphere
(radius 1) standing on a 6 x 6 rectangle, both carrying the BSDF under test, under a constant
environment of uniform spectral radiance 1, seen by a 512 x 512 perspective camera, 32 spp
(``independent`` sampler, box filter), ``path`` integrator with max_depth 8. The BSDF is the
built-in ``dielectric`` (int_ior 1.56, the anchor) or ``multilayer`` with ``Stack.paper()``,
``method`` = table / exact, ``transmission`` on / off.

Each configuration: load the scene (the plugin builds its tables here), render once to compile
(same spp and resolution); then every configuration of the variant is rendered once per round,
3 interleaved rounds with new seeds, best round kept (``np.asarray`` of the image forces
completion). A second anchor, the built-in ``conductor`` with eta 1.56, k 0, reflects like the
dielectric without a transmitted lobe: the fair comparison for ``transmission`` off. Mpaths/s = 512 x 512 x 32
camera paths / best render time; ``x diel`` = render time / the dielectric's (the target:
<= 1.3 for the table path). ``kernel ops`` is the size of the render megakernel (Dr.Jit kernel
history), and ``sides`` tells how the plugin evaluates the front / back side (a side's table is
refused when its measured interpolation error exceeds the plugin's tolerance).

Also: the ResponseTable of ``Stack.paper()`` (build time, measured max interpolation error), and
``calidea_mi.flat_spectrum(Stack.paper(), 15, spp=N)`` for N = 2^12 .. 2^18: wall time (cold:
first call at that N, including kernel compilation; warm: a second call, another seed) and the
max relative error against the optics core's bin-averaged R (5 nm bins).

    .venv/bin/python benchmarks/bench_plugin.py [--quick]
"""
from __future__ import annotations

import argparse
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


def megakernel_ops() -> int:
    hist = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
    return max((int(k.get("operation_count", 0)) for k in hist), default=0)


def sides_of(scene) -> str:
    """'table/exact' etc. for the plugin on the first shape (front/back), '-' for a built-in."""
    try:
        resp = scene.shapes()[0].bsdf().response
    except Exception:
        return "-"
    if resp.method != "table":
        return "exact/exact" if resp.transmission else "exact/none"
    kinds = ["table" if t is not None else "exact" for t in resp.tables]
    return "/".join(kinds + (["none"] if not resp.transmission else []))


def bench_renders(res, spp, quick):
    """All configurations of a variant are loaded and warmed up first, then timed in
    interleaved rounds (one render of each per round, new seed each round), so that a slow
    drift of the machine's speed biases no ratio; each configuration's best round counts."""
    import calidea_mi as cm
    from calidea_mi.scenes import multilayer_bsdf
    stack = cm.Stack.paper()
    n_paths = res * res * spp
    configs = [("dielectric (built-in)", lambda: {"type": "dielectric", "int_ior": 1.56, "ext_ior": 1.0}),
               ("conductor (built-in)", lambda: {"type": "conductor", "eta": 1.56, "k": 0.0})]
    for method in ("table", "exact"):
        for trans in (True, False):
            configs.append((f"multilayer {method}, T {'on' if trans else 'off'}",
                            lambda m=method, t=trans: multilayer_bsdf(stack, method=m, transmission=t)))
    rounds = 1 if quick else 3
    results = {}
    for variant in VARIANTS:
        mi.set_variant(variant)
        cm.register_plugins(variant)
        loaded = []
        for name, make in configs:
            t0 = time.perf_counter()
            scene = mi.load_dict(scene_dict(make(), res, spp))
            t_load = time.perf_counter() - t0
            dr.set_flag(dr.JitFlag.KernelHistory, True)
            t_first, _ = render_s(scene, spp, 0)
            ops = megakernel_ops()
            dr.set_flag(dr.JitFlag.KernelHistory, False)
            loaded.append(dict(name=name, scene=scene, load=t_load, first=t_first, ops=ops, times=[], img=None))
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


def bench_table():
    from calidea_mi.optics import Stack
    from calidea_mi.optics.table import ResponseTable
    from calidea_mi._llvm import llvm_problem
    print("\n## ResponseTable(Stack.paper()): default grid 360-830 nm x 0.25 nm, 512 cos nodes "
          f"(built with the {'Dr.Jit' if llvm_problem() is None else 'NumPy'} float64 solver)")
    head = f"{'side':<28} {'mode':<12} {'build s':>8} {'error s':>8} {'max |table - exact| per channel'}"
    print(head)
    print("-" * (len(head) + 30))
    for side, stack in (("front (from air)", Stack.paper()), ("back (from substrate)", Stack.paper().reversed())):
        for mode in ("unpolarized", "polarized"):
            ResponseTable(stack, mode=mode)  # warm-up (kernel recording)
            t0 = time.perf_counter()
            table = ResponseTable(stack, mode=mode)
            t_build = time.perf_counter() - t0
            t0 = time.perf_counter()
            err = table.max_error()
            t_err = time.perf_counter() - t0
            errs = ", ".join(f"{k} {v:.1e}" for k, v in err.items())
            print(f"{side:<28} {mode:<12} {t_build:>8.3f} {t_err:>8.3f} {errs}")
    from calidea_mi.plugins._common import TABLE_TOLERANCE
    print(f"# the plugin uses a side's table only if its max error (4096 probes) is <= {TABLE_TOLERANCE:g}; "
          "otherwise that side runs the exact recursion")


def bench_flat(quick):
    import calidea_mi as cm
    from calidea_mi.spectrometer import SpectralBins
    stack = cm.Stack.paper()
    ref = SpectralBins.uniform(380.0, 780.0, 5.0).average(lambda w: stack.reflectance(w, 15.0))
    print("\n## flat_spectrum(Stack.paper(), 15 deg, spp=N), llvm_ad_spectral, 80 bins of 5 nm, vs the "
          "optics core's bin-averaged R")
    print("# its ldsampler rounds N up to a power of 4 ('used'): odd powers of 2 run as the next even one")
    head = (f"{'method':<7} {'N':>5} {'used':>5} {'cold s':>7} {'warm s':>7} {'max rel err':>11} "
            f"{'max abs err':>11} {'mean rel err':>12}")
    print(head)
    print("-" * len(head))
    exps = (12, 14, 16, 18) if quick else range(12, 19)
    level = mi.log_level()
    mi.set_log_level(mi.LogLevel.Error)  # the sampler's rounding warning, once per odd power
    try:
        for method in ("table", "exact"):
            for k in exps:
                n = 2 ** k
                used = 2 * ((k + 1) // 2)
                t0 = time.perf_counter()
                cm.flat_spectrum(stack, 15.0, spp=n, method=method, seed=0)
                cold = time.perf_counter() - t0
                t0 = time.perf_counter()
                _, v = cm.flat_spectrum(stack, 15.0, spp=n, method=method, seed=1)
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
    p.add_argument("--quick", action="store_true", help="128x128, one timed round, fewer flat runs")
    args = p.parse_args(argv)
    t_start = time.perf_counter()
    mi.set_variant(VARIANTS[0])
    import calidea_mi  # noqa: F401  (registers the plugins)
    print("# calidea_mi plugin benchmark: multilayer BSDF vs the built-in dielectric")
    print(machine_line(("numpy", "drjit", "mitsuba")))
    print(load_line("start"))
    print(f"# Dr.Jit LLVM threads {dr.thread_count()}; render times exclude compilation (a warm-up render "
          "first; '1st s' shows it, and may be served by Dr.Jit's on-disk kernel cache of an earlier run)")
    res = 128 if args.quick else 512
    spp = 32
    ratios = bench_renders(res, spp, args.quick)
    bench_table()
    bench_flat(args.quick)
    print("\n## Target: multilayer method='table' render time <= "
          f"{TARGET_RATIO}x the built-in dielectric's")
    fallback = False
    for (variant, name), (r, rc, sides) in ratios.items():
        if "table" in name:
            print(f"{variant:<28} {name:<24} {r:>5.2f}x dielectric -> {'MET' if r <= TARGET_RATIO else 'MISSED'}"
                  f"   ({rc:.2f}x conductor; sides {sides})")
            fallback |= "exact" in sides
    if fallback:
        print("# a table path with an 'exact' side runs the layer recursion there for every interaction "
              "(its table was refused: see the back-side error above)")
    print(load_line("end"))
    print(f"# total wall time {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
