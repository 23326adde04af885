"""Benchmark: dimple mesh build, and Mitsuba BVH build and ray casting on the meshes.

For 1, 10 and 100 cells x 1e3, 1e4, 1e5 triangles per cell (combinations above --max-total
triangles are skipped, 1e7 by default), prints:

* build: wall time of ``build_mesh`` (best of a few runs) and its peak traced memory
  (``tracemalloc``, a separate run);
* to_mi: ``to_mitsuba`` (arrays into an ``mi.Mesh``, in memory);
* bvh: ``mi.load_dict`` of a scene holding the mesh (Embree's BVH build);
* rays/s: ``scene.ray_intersect`` on a batch of --rays rays (default 1e6) aimed at the patch,
  after one warm-up batch (kernel compilation excluded), best of 3;
* hit: fraction of rays that hit (all should).

Anchor: the paper's 352-triangle cell, first row, in the same process; ``vs352`` is each row's
ray rate relative to it.

    .venv/bin/python benchmarks/bench_geometry.py [--rays 1000000] [--max-total 1e7]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

from calidea_mi.geometry import DimpleLattice, build_mesh, to_mitsuba  # noqa: E402

SHAPES = {1: (1, 1), 10: (5, 2), 100: (10, 10)}


def best_time(fn, repeat):
    best = np.inf
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def peak_memory_mb(fn):
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2 ** 20


def make_rays(surface, n, rng):
    """Rays from z = 30 um over the patch, within 45 deg of -z, aimed inside the patch."""
    lo, hi = surface.bounds_um
    target = rng.uniform(lo[:2] + 0.05 * (hi[:2] - lo[:2]), hi[:2] - 0.05 * (hi[:2] - lo[:2]),
                         (n, 2))
    th = np.radians(rng.uniform(0, 45, n))
    ph = rng.uniform(0, 2 * np.pi, n)
    d = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])
    o = np.column_stack([target - d[:, :2] / -d[:, 2:] * 30.0, np.full(n, 30.0)])
    f = lambda a: mi.Float(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    ray = mi.Ray3f(mi.Point3f(f(o[:, 0]), f(o[:, 1]), f(o[:, 2])),
                   mi.Vector3f(f(d[:, 0]), f(d[:, 1]), f(d[:, 2])))
    dr.eval(ray)
    return ray


def cast(scene, ray):
    si = scene.ray_intersect(ray)
    valid = si.is_valid()
    dr.eval(si.t, valid)
    dr.sync_thread()
    return valid


def row(cells, tri, rays, rng):
    shape = SHAPES.get(cells, (cells, 1))
    surface = DimpleLattice.paper(cells=shape)
    total = cells * tri
    repeat = 3 if total <= 1e6 else 1
    t_build, mesh = best_time(lambda: build_mesh(surface, triangles_per_cell=tri), repeat)
    mem = peak_memory_mb(lambda: build_mesh(surface, triangles_per_cell=tri))
    t_mi, mm = best_time(lambda: to_mitsuba(mesh), 1)
    t_bvh, scene = best_time(lambda: mi.load_dict({"type": "scene", "cell": mm}), 1)
    ray = make_rays(surface, rays, rng)
    cast(scene, ray)  # warm-up: kernel compilation
    t_cast, valid = best_time(lambda: cast(scene, ray), 3)
    hit = float(np.mean(np.array(valid)))
    return dict(cells=f"{cells} ({shape[0]}x{shape[1]})", tri=tri, total=len(mesh.faces),
                build=t_build, mem=mem, to_mi=t_mi, bvh=t_bvh, rps=rays / t_cast, hit=hit)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rays", type=float, default=1e6)
    p.add_argument("--max-total", type=float, default=1e7,
                   help="skip combinations with more triangles in all (default 1e7)")
    p.add_argument("--variant", default="llvm_ad_rgb")
    args = p.parse_args(argv)
    mi.set_variant(args.variant)
    rays = int(args.rays)
    rng = np.random.default_rng(1)
    print(f"# calidea_mi geometry benchmark: mitsuba {mi.__version__} {args.variant}, "
          f"{os.cpu_count()} CPUs, {rays:.0e} rays per batch")
    head = (f"{'cells':>12} {'tri/cell':>9} {'triangles':>10} {'build s':>8} {'peak MB':>8} "
            f"{'to_mi s':>8} {'bvh s':>7} {'Mrays/s':>8} {'vs352':>6} {'hit':>6}")
    print(head)
    print("-" * len(head))
    combos = [(1, 352)] + [(c, t) for c in (1, 10, 100) for t in (1000, 10_000, 100_000)]
    skipped = []
    anchor = None
    for cells, tri in combos:
        if cells * tri > args.max_total:
            skipped.append(f"{cells} x {tri}")
            continue
        r = row(cells, tri, rays, rng)
        anchor = anchor or r["rps"]
        print(f"{r['cells']:>12} {r['tri']:>9} {r['total']:>10} {r['build']:>8.3f} "
              f"{r['mem']:>8.1f} {r['to_mi']:>8.3f} {r['bvh']:>7.3f} {r['rps'] / 1e6:>8.2f} "
              f"{r['rps'] / anchor:>6.2f} {r['hit']:>6.3f}")
    if skipped:
        print(f"# skipped (over {args.max_total:.0e} triangles): {', '.join(skipped)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
