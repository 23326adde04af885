"""Benchmark: rendering the microscope scene with ``multilayer`` against Mitsuba's built-ins.

``scenes/microscope.xml`` (5 x 5 dimple cells, 50,000 triangles with smooth normals, the
paper's 12-layer mirror with ``transmission`` off, a 10-degree disk light 3 degrees off the
normal, orthographic camera) at 512 x 512 and 64 spp, through the public API
(:func:`calidea_mi.render.render_scene`: specfilm of 41 bands 380-780 nm, passes of 2^21 paths,
sRGB through calidea_mi.color), in ``llvm_ad_spectral`` and ``llvm_ad_spectral_polarized``,
with the mirror's BSDF replaced by

* ``dielectric`` (int_ior 1.56): the anchor the brief asks for. It also refracts: on this
  one-sided sheet, the transmitted rays wander under the surface and come out elsewhere, so it
  traces more (and different) bounces;
* ``conductor`` (eta 1.56, k 0): reflects like the dielectric without a transmitted lobe, the
  fair anchor for ``multilayer`` with ``transmission`` off.

Times: one Python process per variant renders every configuration once cold (scene load,
kernel compilation or Dr.Jit's on-disk kernel cache, render: ``cold s``), then ``--repeat``
interleaved rounds of warm renders (new seeds), so that a shared machine's drifting load hits
all configurations alike; the best ``render_s`` (the passes of ``mi.render``: ``render s``) and
``wall_s`` (everything: XML, PLY, BVH, the plugin's reflectance table, render, colour conversion:
``wall s``) are kept. ``Mpaths/s`` = 512 x 512 x 64 / render s. ``x diel`` / ``x cond``: render
time over the anchor's, same variant.

Peak memory: each configuration again in its own process (one cold render), its peak resident
set from ``os.wait4``'s ``ru_maxrss`` (``peak MiB``), and that minus an import-only process
(Python, Mitsuba, Dr.Jit, calidea_mi, the variant set: ``+MiB``); ``mem x ...`` are ratios of
peak MiB.

    .venv/bin/python benchmarks/bench_render.py [--quick] [--res 512] [--spp 64] [--repeat 3]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from _timing import machine_line  # noqa: E402

VARIANTS = ("llvm_ad_spectral", "llvm_ad_spectral_polarized")
BSDFS = ("multilayer", "dielectric", "conductor")
SCENE = ROOT / "scenes" / "microscope.xml"


def scene_with(bsdf: str, folder: Path) -> Path:
    """microscope.xml with its BSDF replaced by a built-in (``multilayer``: the file itself)."""
    if bsdf == "multilayer":
        return SCENE
    tree = ET.parse(SCENE)
    root = tree.getroot()
    old = root.find("bsdf")
    new = ET.Element("bsdf", {"type": bsdf, "id": old.get("id")})
    if bsdf == "dielectric":
        ET.SubElement(new, "float", {"name": "int_ior", "value": "1.56"})
        ET.SubElement(new, "float", {"name": "ext_ior", "value": "1.0"})
    else:
        ET.SubElement(new, "spectrum", {"name": "eta", "value": "1.56"})
        ET.SubElement(new, "spectrum", {"name": "k", "value": "0"})
    root.insert(list(root).index(old), new)
    root.remove(old)
    path = folder / f"microscope_{bsdf}.xml"
    tree.write(path)
    return path


def _render(path, args, variant, seed):
    from calidea_mi.render import render_scene
    params = dict(width=args.res, height=args.res, mesh=str(ROOT / "scenes" / "dimples_5x5.ply"))
    return render_scene(path, spp=args.spp, variant=variant, params=params, seed=seed,
                        progress=False)


def child(args) -> int:
    """One child process; prints one JSON line.

    ``--child memory --bsdf B``: one cold render of configuration B (its peak RSS is measured
    by the parent); ``--bsdf none``: import only. ``--child time``: every BSDF of the variant,
    a cold render each, then ``--repeat`` interleaved rounds of warm renders.
    """
    import mitsuba as mi
    mi.set_variant(args.variant)
    import calidea_mi  # noqa: F401
    if args.child == "memory":
        if args.bsdf == "none":
            print(json.dumps({}))
            return 0
        with tempfile.TemporaryDirectory() as tmp:
            r = _render(scene_with(args.bsdf, Path(tmp)), args, args.variant, 0)
        print(json.dumps({"cold_wall_s": r.metadata["wall_s"]}))
        return 0
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        paths = {b: scene_with(b, Path(tmp)) for b in BSDFS}
        for b in BSDFS:
            r = _render(paths[b], args, args.variant, 0)
            out[b] = {"cold_wall_s": r.metadata["wall_s"], "render_s": [], "wall_s": [],
                      "load_s": [], "passes": r.metadata["passes"],
                      "mean_G": float(r.rgb[..., 1].mean())}
        for i in range(args.repeat):
            for b in BSDFS:
                r = _render(paths[b], args, args.variant, i + 1)
                for k in ("render_s", "wall_s", "load_s"):
                    out[b][k].append(r.metadata[k])
    print(json.dumps(out))
    return 0


def run_child(mode: str, variant: str, bsdf: str, args) -> tuple[dict, float]:
    """Run one child; its JSON result and its own peak RSS [MiB] (``os.wait4``)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", mode, "--variant", variant,
           "--bsdf", bsdf, "--res", str(args.res), "--spp", str(args.spp),
           "--repeat", str(args.repeat)]
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err,
                                env=dict(os.environ, PYTHONPATH=str(ROOT)))
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        text, errors = out.read(), err.read()
    if proc.returncode != 0:
        raise RuntimeError(f"{mode} {variant} / {bsdf} failed (exit {proc.returncode}):\n{errors}")
    return json.loads(text.strip().splitlines()[-1]), usage.ru_maxrss / 1024.0  # Linux: KiB


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--repeat", type=int, default=3,
                   help="interleaved rounds of warm renders (default 3)")
    p.add_argument("--quick", action="store_true", help="smoke run: 128 x 128, 8 spp, 1 repeat")
    p.add_argument("--child", choices=["time", "memory"], help=argparse.SUPPRESS)
    p.add_argument("--variant", default=VARIANTS[0], help=argparse.SUPPRESS)
    p.add_argument("--bsdf", default="multilayer", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.res, args.spp, args.repeat = 128, 8, 1
    if args.child:
        return child(args)

    print(machine_line())
    paths = args.res * args.res * args.spp
    print(f"# scene: scenes/microscope.xml, {args.res} x {args.res}, {args.spp} spp "
          f"({paths / 1e6:.1f} M camera paths), render_scene (41 bands); times: one process "
          f"per variant, {args.repeat} interleaved rounds, best kept; peak memory: one process "
          f"per configuration (a cold render)")
    header = (f"{'variant':<28} {'bsdf':<11} {'cold s':>7} {'load s':>7} {'render s':>9} "
              f"{'Mpaths/s':>9} {'wall s':>7} {'x diel':>7} {'x cond':>7} {'peak MiB':>9} "
              f"{'+MiB':>7} {'mem x diel':>10} {'mem x cond':>10}")
    print(header)
    print("-" * len(header))
    for variant in VARIANTS:
        _, base = run_child("memory", variant, "none", args)
        mem = {b: run_child("memory", variant, b, args)[1] for b in BSDFS}
        times, _ = run_child("time", variant, "-", args)
        best = {b: min(times[b]["render_s"]) for b in BSDFS}
        for b in BSDFS:
            r = times[b]
            tx = {a: best[b] / best[a] for a in ("dielectric", "conductor")}
            mx = {a: mem[b] / mem[a] for a in ("dielectric", "conductor")}
            print(f"{variant:<28} {b:<11} {r['cold_wall_s']:7.2f} {min(r['load_s']):7.2f} "
                  f"{best[b]:9.2f} {paths / best[b] / 1e6:9.2f} {min(r['wall_s']):7.2f} "
                  f"{tx['dielectric']:7.2f} {tx['conductor']:7.2f} {mem[b]:9.0f} "
                  f"{mem[b] - base:7.0f} {mx['dielectric']:10.2f} {mx['conductor']:10.2f}")
        print(f"{'':<28} (import-only process: {base:.0f} MiB; mean G of the image: "
              + ", ".join(f"{b} {times[b]['mean_G']:.4f}" for b in BSDFS) + ")")
    return 0


if __name__ == "__main__":
    sys.exit(main())
