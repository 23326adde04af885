"""Benchmark: rendering cost of the macro-scale ``dimpled_multilayer`` against Mitsuba's
``roughconductor`` (the target: at most 2x), same scene, same run, same variant.

The scene: a sphere (the material on a curved surface: every pixel a different incidence)
under a small spherical lamp and a dim constant environment, a perspective camera, the
``path`` integrator (max_depth 4), ``llvm_ad_spectral`` (and ``llvm_ad_rgb``). The BRDF table
is a synthetic one of realistic size (tests/macro_tables.py: 10 incidence polar angles x 4
azimuths x 41 wavelengths x 45 x 90 outgoing bins, 2 deg x 4 deg, 6.6 M values) with the
paper's 12-layer stack for the delta lobe; ``roughconductor`` is GGX alpha 0.2, eta 1.56 k 0.

Each configuration renders once cold (scene load, the plugin's table upload and response
table, kernel compilation), then ``--repeat`` interleaved warm renders (new seeds); the best
warm render time is kept. ``ratio`` = dimpled_multilayer / roughconductor, per variant, in wall
time and in the process's CPU time (``cpu ratio``: the work done, much less sensitive than wall
time to other processes on a shared machine).

    .venv/bin/python benchmarks/bench_macro.py [--quick] [--res 512] [--spp 64] [--repeat 3]

Measured before issue 14's speed work (2 shared cores, load 7-15, three runs, 512 x 512, 64 spp):
``llvm_ad_rgb`` 1.41-1.57x; ``llvm_ad_spectral`` 2.66-3.71x (wall). Profile then: tabulated
value ~40 %, sampling (a 12-step binary search over the bins' CDF) ~25 %, delta lobe ~20 %.

Then: bin sampling by an alias table (O(1), one packet gather), the spectral lobe stored as
(theta_i node pair x wavelength pair) quads (8 packet gathers per evaluation instead of 16),
the delta lobe's R as 4-corner packets of the response table (one gather per wavelength), the
per-node albedos and share in one packet, masked gathers. Same machine, 512 x 512, 64 spp, best
of 3, baseline and new alternated in the same minutes, CPU-time ratios (wall ratios agreed once
the load fell; under load, wall ratios ranged 1.5-5.9 for the same code): ``llvm_ad_spectral``
2.30 / 2.50 -> 1.99 / 2.11 (two pairs of runs); ``llvm_ad_rgb`` 1.37 -> 1.26. The spectral
target (<= 2x) is met only at the edge; what is left per evaluation: the C4v fold and polar
angle of wi and wo (atan2, acos), 4 pmf gathers, the wavelength lerp of 4 lanes.

Then (issue 14's second pass): (1) the tables are uploaded from 64-byte aligned buffers: Dr.Jit
maps a float32 NumPy buffer without copying and, unaligned (malloc's 16-byte alignment), had
turned every packet gather into 4 scalar gathers (106 of the kernel's 138 float gathers); (2)
the spectral lobe as cell records: per incidence cell (theta_i x phi_i) and bin, 8-float packets,
chunk 0 the 4 corner nodes' sampling masses + the bin's projected solid angle, then per
wavelength the 4 corners at k and k + 1: 4 packet gathers per evaluation for the value, 1 for
the pdf (were 8 + 5); (3) a sampled direction's value and pdf read the bin the alias step chose.
Same images (to 3e-8). Measured, alternating the old and new code, 2 shared cores, load 4-6, 512 x
512, 64 spp, CPU-time ratios (wall): ``llvm_ad_spectral`` 2.15 (2.13) and 2.39 (2.45) -> 1.87
(1.75) and 1.91 (1.87); ``llvm_ad_rgb`` 1.29 / 1.33 -> 1.33 / 1.24 (unchanged: its 3-channel
table is cache-resident). Not reached: 1.5x. What is left is memory, not arithmetic: with a
cache-resident table (40 bins) the same code runs at 1.34-1.47x; the benchmark's 6.6 M values
(147 MB of records) cost ~0.45 more, mostly the sampled direction's lookups (a random bin per
sample: 4 wavelength packets + 1 mass packet, each a cache miss), and the delta lobe's R_stack
(0.25 nm x 512 cos table, 15 MB, a random line per wavelength) ~0.2. Tried and not kept: 2 MB
pages (madvise) for the tables, no change; one value per node with packet gathers and a masked
second gather for odd wavelength pairs, slower (2.4x); memoizing the incidence between eval_pdf
and sample, no change (Dr.Jit's value numbering already merges it). Mitsuba 3.9's Python BSDF
trampoline does not forward ``eval_pdf_sample`` (a Python override is never called by the C++
path integrator: it calls the Python ``eval_pdf`` and ``sample``).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT / "tests"))

from _timing import machine_line  # noqa: E402

VARIANTS = ("llvm_ad_spectral", "llvm_ad_rgb")


def scene_dict(bsdf: dict, res: int, spp: int) -> dict:
    """The benchmark scene with ``bsdf`` on the sphere."""
    return {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 4},
        "sensor": {"type": "perspective", "fov": 35,
                   "to_world": _lookat([0, -4.0, 2.5], [0, 0, 0], [0, 0, 1]),
                   "sampler": {"type": "independent", "sample_count": spp},
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}}},
        "shape": {"type": "sphere", "radius": 1.0, "bsdf": bsdf},
        "lamp": {"type": "sphere", "radius": 0.15, "center": [1.5, -2.0, 3.0],
                 "emitter": {"type": "area", "radiance": {"type": "uniform", "value": 40.0}}},
        "env": {"type": "constant", "radiance": {"type": "uniform", "value": 0.05}},
    }


def _lookat(origin, target, up):
    import mitsuba as mi
    return mi.ScalarTransform4f().look_at(origin=origin, target=target, up=up)


def bsdfs(table: Path) -> dict:
    return {"dimpled_multilayer": {"type": "dimpled_multilayer", "filename": str(table)},
            "roughconductor": {"type": "roughconductor", "distribution": "ggx", "alpha": 0.2,
                               "eta": {"type": "spectrum", "value": 1.56}, "k": {"type": "spectrum", "value": 0.0}}}


def run_variant(variant: str, table: Path, res: int, spp: int, repeat: int) -> dict:
    """Cold and best warm render seconds per BSDF in ``variant``."""
    import drjit as dr
    import mitsuba as mi
    mi.set_variant(variant)
    import calidea_mi  # noqa: F401  (registers the plugins)
    scenes, out = {}, {}
    for name, b in bsdfs(table).items():
        t0 = time.perf_counter()
        scenes[name] = mi.load_dict(scene_dict(b, res, spp))
        img = mi.render(scenes[name], seed=0)
        dr.eval(img)
        dr.sync_thread()
        out[name] = {"cold_s": time.perf_counter() - t0, "best_s": float("inf"), "best_cpu_s": float("inf"),
                     "mean": float(np.mean(np.array(img)))}
    for r in range(repeat):
        for name, scene in scenes.items():
            t0, c0 = time.perf_counter(), time.process_time()
            img = mi.render(scene, seed=r + 1)
            dr.eval(img)
            dr.sync_thread()
            out[name]["best_s"] = min(out[name]["best_s"], time.perf_counter() - t0)
            out[name]["best_cpu_s"] = min(out[name]["best_cpu_s"], time.process_time() - c0)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="128 x 128, 16 spp, 1 repeat, spectral only")
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    res, spp, repeat = (128, 16, 1) if args.quick else (args.res, args.spp, args.repeat)
    variants = VARIANTS[:1] if args.quick else VARIANTS
    from macro_tables import write_synthetic
    print(machine_line())
    print(f"{res} x {res}, {spp} spp, path max_depth 4; table 10 x 4 x 41 x 45 x 90")
    print(f"{'variant':20s} {'bsdf':20s} {'cold s':>8s} {'render s':>9s} {'Mpaths/s':>9s} {'ratio':>6s} "
          f"{'cpu s':>7s} {'cpu ratio':>9s}")
    with tempfile.TemporaryDirectory() as tmp:
        table = write_synthetic(Path(tmp) / "bench.nc", theta_i_deg=np.linspace(0, 81, 10),
                                phi_i_deg=(0.0, 15.0, 30.0, 45.0), wl_edges_nm=np.arange(375.0, 786.0, 10.0),
                                n_theta_o=45, n_phi_o=90)
        for variant in variants:
            times = run_variant(variant, table, res, spp, repeat)
            anchor, cpu_anchor = times["roughconductor"]["best_s"], times["roughconductor"]["best_cpu_s"]
            for name, t in times.items():
                mpaths = res * res * spp / t["best_s"] / 1e6
                print(f"{variant:20s} {name:20s} {t['cold_s']:8.2f} {t['best_s']:9.3f} {mpaths:9.2f} "
                      f"{t['best_s'] / anchor:6.2f} {t['best_cpu_s']:7.2f} {t['best_cpu_s'] / cpu_anchor:9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
