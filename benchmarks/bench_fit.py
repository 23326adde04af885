"""Benchmark: fits through the recorded paths of the dimpled surface and through the flat stack.

* D: a 3-parameter stack fit (period_nm, n_low, scale) to a dimpled 15-degree spectrum: the
  paper's 352-triangle cell traced once with 2^20 rays (target: trace + fit <= 30 s on 2
  cores); the data: the forward engine with another seed (2^18 rays), 5-nm bins, true period
  186 nm and n_low 1.42. Printed: trace time, fit time (target: trace + fit <= 30 s), time
  per forward optics pass (the spectrum of a new stack from the recorded paths: the response
  at the points the paths use + the path sums) and per gradient (the whole Jacobian: the
  solver's adjoint, one pass for all stack parameters, + Dr.Jit forward AD through the path
  sums, one tangent per stack parameter; scale needs none), their ratio (target <= 3 forward
  passes in total), and where each goes (response vs path sums).
* F: a 10-parameter flat-stack fit (the thicknesses d0..d9 of the paper's 12 layers, 15 and 45
  degrees, 281 wavelengths each; target <= 2 s), from a start 2 nm off per layer.

    .venv/bin/python benchmarks/bench_fit.py
"""
from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the source tree
from _timing import best_of, machine_line  # noqa: E402


def dimpled() -> None:
    from calidea_mi.fitting import Measurement, StackParameters, fit
    from calidea_mi.fitting.paths import DimpledModel
    from calidea_mi.optics import Stack
    from calidea_mi.spectrometer import measure
    true = Stack.paper(thickness_nm=93.0, n_low=1.42)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        data = measure(15.0, rays=2 ** 18, batches=8, seed=7, stack=true, preset="paper", bin_width_nm=5.0)
        m = Measurement(data.wavelength_nm, data.values, data.stderr, 15.0)
        t0 = time.perf_counter()
        model = DimpledModel.for_measurements([m], Stack.paper(), rays=2 ** 20, seed=0, bin_width_nm=5.0)
        trace_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        r = fit(m, model, free="period_nm,n_low,scale")
        fit_s = time.perf_counter() - t0
    p = StackParameters.build(Stack.paper(), ["period_nm", "n_low", "scale"])
    x = np.array(p.start)
    fwd, _ = best_of(lambda: model.bin_spectra(p, x, jacobian=False), repeat=5)
    jac, _ = best_of(lambda: model.bin_spectra(p, x, jacobian=True), repeat=5)
    eng, paths = model.engines[0], model.paths[0]
    layout = paths.layout(model.modes(p, x))
    parts = {}
    for name, j in (("forward", False), ("gradient", True)):
        t_resp, (V, dV) = best_of(lambda: model._response(p, x, eng, layout, j), repeat=3)
        t_paths, _ = best_of(lambda: paths.spectra(V, layout, dV), repeat=3)
        parts[name] = (t_resp, t_paths)
    n_stack = 2  # scale needs no AD pass
    print(f"D  dimpled 15 deg, {model.meta['detected_paths'][0]} detected paths of 2^20 rays, "
          f"{len(model.centers_nm)} bins; response at {layout.n_points} cos points x {len(eng.nodes)} nodes "
          f"(modes {'/'.join(layout.modes)})")
    print(f"   trace once {trace_s:.1f} s, fit {fit_s:.1f} s ({r.meta['evaluations']} evaluations, "
          f"{r.meta['jacobians']} gradients), total {trace_s + fit_s:.1f} s (target <= 30 s)")
    print(f"   forward optics pass {fwd:.3f} s (response {parts['forward'][0]:.3f} + paths {parts['forward'][1]:.3f}); "
          f"gradient (3 params, {n_stack} stack parameters) {jac:.3f} s (response {parts['gradient'][0]:.3f} + paths "
          f"{parts['gradient'][1]:.3f}): {jac / fwd:.2f} forward passes (target <= 3); response gradient / response "
          f"{parts['gradient'][0] / parts['forward'][0]:.2f}, path-sum gradient / path sums "
          f"{parts['gradient'][1] / parts['forward'][1]:.2f}")
    sm = np.median(r.curves[0]["model_stderr"] / m.stderr) if "model_stderr" in r.curves[0] else float("nan")
    print(f"   fitted period {r.best['period_nm']:.4f} +/- {r.stderr[0]:.4f} nm (true 186), n_low "
          f"{r.best['n_low']:.6f} +/- {r.stderr[1]:.6f} (true 1.42), reduced chi2 {r.reduced_chi2:.2f} on {r.dof} dof "
          f"(model's own error in the weights: median sigma_model / sigma_data {sm:.2f})")


def flat() -> None:
    from calidea_mi.fitting import Measurement, fit
    from calidea_mi.optics import Layer, Stack
    rng = np.random.default_rng(0)
    true = Stack([Layer(1.56 if i % 2 == 0 else 1.40, 90.0 + rng.normal(0, 3)) for i in range(12)], 1.0, 1.56)
    wl = np.linspace(400.0, 680.0, 281)
    ms = [Measurement(wl, true.reflectance(wl, a) + rng.normal(0, 0.003, wl.shape), np.full(wl.shape, 0.003), a)
          for a in (15.0, 45.0)]
    free = [f"d{i}_nm" for i in range(10)]
    start = {f: true.layers[i].thickness_nm + 2.0 for i, f in enumerate(free)}

    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return fit(ms, "flat", free=free, start=start)

    t, r = best_of(run, repeat=3)
    err = max(abs(r.values[i] - true.layers[i].thickness_nm) / r.stderr[i] for i in range(10))
    print(f"F  flat 10-parameter fit (d0..d9, 2 angles x 281 wavelengths): {t:.2f} s "
          f"({r.meta['evaluations']} evaluations; target <= 2 s); worst |error| / sigma {err:.2f}")
    from calidea_mi.fitting import StackParameters
    from calidea_mi.fitting.models import FlatModel
    model, p = FlatModel(ms), StackParameters.build(true, free, start=start)
    x = np.array(p.start)
    fwd, _ = best_of(lambda: model.evaluate(p, x, jacobian=False), repeat=10)
    jac, _ = best_of(lambda: model.evaluate(p, x, jacobian=True), repeat=10)
    print(f"   flat forward {fwd * 1e3:.2f} ms, gradient (10 parameters, one adjoint pass) {jac * 1e3:.2f} ms: "
          f"{jac / fwd:.2f} forward passes")


if __name__ == "__main__":
    print(machine_line())
    flat()
    dimpled()
