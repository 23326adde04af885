"""Benchmark: the optics core's transfer-matrix solver against the established anchors.

One run, the same workloads through every engine:

* ours, NumPy float64 (the reference), and Dr.Jit LLVM float32 and float64, through the public
  ``Stack.reflectance`` (NumPy in, NumPy out; the Dr.Jit kernels are warmed up first: the first
  calls trace and record a ``dr.freeze`` kernel). One ``reflectance(..., "unpolarized")`` call
  computes R_s and R_p over the whole grid, i.e. 2 x n_wl x n_angles evaluations;
* ``tmm`` (``tmm.coh_tmm``, one Python call per evaluation): a random subset of the grid is
  timed and the rate extrapolated;
* ``tmm_fast`` (torch, CPU): its vectorised ``coh_tmm`` over wavelengths x angles, s then p;
* PyMoosh: ``spectrum_S_list`` (scattering matrices) and ``spectrum_A_list`` (Abeles), both
  vectorised over wavelengths, one call per (angle, polarization); timed on a subset of the
  angles and extrapolated (the rate is per evaluation either way);
* a naive NumPy Abeles characteristic-matrix loop (written here, ~30 lines: vectorised over
  wavelengths x angles, a Python loop over layers, complex128), the plain-textbook anchor.

An *evaluation* is one (wavelength, angle, polarization) reflectance. Workloads: W1 = the
paper's stack (``Stack.paper()``, 12 x 90 nm, 1.56 / 1.40 on 1.56, from air), 401 wavelengths
380-780 nm x 90 angles 0-89 deg x s, p (72,180 evaluations); W2 = 200 layers, 101 wavelengths,
same angles (18,180 evaluations). Every engine's max |R - R_ref| is against our NumPy float64
result on the points it computed.

Then a stability table: finite and correct R and T on hard cases, against our float64 (itself
checked here against the 60-digit mpmath oracle of tests/reference_tmm.py).

    .venv/bin/python benchmarks/bench_optics.py [--quick]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

from _timing import best_of, fmt_rate, load_line, machine_line  # noqa: E402

from calidea_mi.optics import Layer, Stack  # noqa: E402

TARGET_DRJIT_RATE = 3e7      # evaluations/s, W1, Dr.Jit float32
TARGET_DRJIT_ERR = 1e-5      # max |dR| of float32 against float64


# ----------------------------------------------------------------------------------- problem
def outer_lists(stack: Stack):
    """(n_list incl. incident and substrate [complex], layer thicknesses [nm])."""
    def nk(m):
        return complex(m.n, m.k)
    n = [nk(stack.incident)] + [nk(l.material) for l in stack.layers] + [nk(stack.substrate)]
    return np.array(n, dtype=complex), np.array([l.thickness_nm for l in stack.layers], dtype=float)


# ----------------------------------------------------------------------------------- engines
def naive_abeles(n_list, d_nm, wl_nm, ang_deg, pol):
    """Textbook Abeles characteristic matrices (Macleod's tilted admittances), vectorised over
    ``wl_nm`` (W, 1) x ``ang_deg`` (A,), a Python loop over layers, complex128. Returns R, T."""
    wl = np.asarray(wl_nm, dtype=float)
    k0 = 2.0 * np.pi / wl
    s0 = n_list[0].real * np.sin(np.radians(np.asarray(ang_deg, dtype=float)))

    def admittance(n):
        q = np.sqrt(n * n - s0 * s0 + 0j)                     # n cos(theta)
        q = np.where(q.imag < 0, -q, q)
        return q, (q if pol == "s" else n * n / q)             # s: n cos, p: n / cos

    with np.errstate(all="ignore"):
        _, y0 = admittance(n_list[0])
        _, ys = admittance(n_list[-1])
        shape = np.broadcast_shapes(k0.shape, s0.shape)
        m11 = np.ones(shape, complex)
        m12 = np.zeros(shape, complex)
        m21 = np.zeros(shape, complex)
        m22 = np.ones(shape, complex)
        for n, d in zip(n_list[1:-1], d_nm):
            q, y = admittance(n)
            delta = k0 * q * d
            c, s = np.cos(delta), np.sin(delta)
            a12, a21 = 1j * s / y, 1j * y * s
            m11, m12, m21, m22 = m11 * c + m12 * a21, m11 * a12 + m12 * c, m21 * c + m22 * a21, m21 * a12 + m22 * c
        B = m11 + m12 * ys
        C = m21 + m22 * ys
        den = y0 * B + C
        R = np.abs((y0 * B - C) / den) ** 2
        T = 4.0 * y0.real * ys.real / np.abs(den) ** 2
    return np.broadcast_to(R, shape), np.broadcast_to(T, shape)


def tmm_point(n_list, d_nm, wl, ang, pol):
    import tmm
    d = [np.inf] + list(d_nm) + [np.inf]
    out = tmm.coh_tmm(pol, list(n_list), d, math.radians(ang), float(wl))
    return out["R"], out["T"]


def tmm_fast_grid(n_list, d_nm, wl_nm, ang_deg, pol):
    """tmm_fast's coh_tmm over wavelengths (W,) x angles (A,): returns R, T shaped (W, A)."""
    import tmm_fast
    wl = np.asarray(wl_nm, dtype=float).ravel()
    N = np.repeat(np.asarray(n_list, dtype=complex)[:, None], len(wl), axis=1)     # (L, W)
    T = np.concatenate([[np.inf], d_nm, [np.inf]])                                 # nm, like wl
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = tmm_fast.coh_tmm(pol, N, T, np.radians(np.asarray(ang_deg, float).ravel()), wl, device="cpu")
    return np.asarray(out["R"]).T, np.asarray(out["T"]).T                         # (A, W) -> (W, A)


def pymoosh_structure(n_list, d_nm):
    import PyMoosh as pm
    eps = []
    types = []
    for n in n_list:
        e = complex(n) ** 2
        e = e.real if e.imag == 0 else e
        if e not in eps:
            eps.append(e)
        types.append(eps.index(e))
    return pm.Structure(eps, types, [0.0] + list(d_nm) + [0.0], verbose=False)


def pymoosh_grid(struct, wl_nm, ang_deg, pol, method):
    """One PyMoosh vectorised call per angle: R, T shaped (W, A)."""
    import PyMoosh as pm
    f = pm.spectrum_S_list if method == "S" else pm.spectrum_A_list
    wl = np.asarray(wl_nm, dtype=float).ravel()
    R = np.empty((len(wl), len(ang_deg)))
    T = np.empty((len(wl), len(ang_deg)))
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        for j, a in enumerate(ang_deg):
            out = f(struct, math.radians(a), 0 if pol == "s" else 1, wl.copy())  # it reshapes its input
            R[:, j] = np.real(np.asarray(out[2])).ravel()
            T[:, j] = np.real(np.asarray(out[3])).ravel()
    return R, T


# ----------------------------------------------------------------------------------- workloads
class Row:
    def __init__(self, name, rate, timed, err=None, note=""):
        self.name, self.rate, self.timed, self.err, self.note = name, rate, timed, err, note


def run_workload(label, stack, wl, ang, tmm_points, pm_angle_step, repeat):
    n_list, d_nm = outer_lists(stack)
    W, A = len(wl), len(ang)
    n_eval = 2 * W * A
    wl_col = wl[:, None]
    ref = {p: stack.reflectance(wl_col, ang, p) for p in ("s", "p")}
    rows = []

    def maxerr(got, ref_arrays):
        return max(float(np.max(np.abs(g - r))) if np.all(np.isfinite(g)) else float("nan")
                   for g, r in zip(got, ref_arrays))

    # ours: NumPy float64
    t, _ = best_of(lambda: stack.reflectance(wl_col, ang, "unpolarized"), repeat=repeat, warmup=1)
    rows.append(Row("ours NumPy float64", n_eval / t, f"full {n_eval}", 0.0, "reference"))

    # ours: Dr.Jit LLVM (3 warm-up calls: trace, record the frozen kernel, first replay)
    for prec, tag in (("single", "float32"), ("double", "float64")):
        fn = lambda prec=prec: stack.reflectance(wl_col, ang, "unpolarized", backend="drjit", precision=prec)  # noqa: E731
        t, _ = best_of(fn, repeat=3 * repeat, warmup=3)
        got = [stack.reflectance(wl_col, ang, p, backend="drjit", precision=prec) for p in ("s", "p")]
        rows.append(Row(f"ours Dr.Jit LLVM {tag}", n_eval / t, f"full {n_eval}", maxerr(got, [ref["s"], ref["p"]])))

    # tmm: a random subset, one call per evaluation
    rng = np.random.default_rng(12345)
    iw = rng.integers(0, W, tmm_points)
    ia = rng.integers(0, A, tmm_points)
    ip = rng.integers(0, 2, tmm_points)
    pols = ("s", "p")

    def tmm_subset():
        return np.array([tmm_point(n_list, d_nm, wl[i], ang[j], pols[k])[0] for i, j, k in zip(iw, ia, ip)])

    t, got = best_of(tmm_subset, repeat=2, warmup=0)
    ref_sub = np.where(ip == 0, ref["s"][iw, ia], ref["p"][iw, ia])
    rows.append(Row("tmm 0.2 (per evaluation)", tmm_points / t, f"{tmm_points} random",
                    float(np.max(np.abs(got - ref_sub))), "extrapolated"))

    # tmm_fast: full grid, s then p
    def tmm_fast_both():
        return [tmm_fast_grid(n_list, d_nm, wl, ang, p)[0] for p in pols]

    # its run time scatters by up to 5x from call to call here (torch allocations): best of up to 5
    t, got = best_of(tmm_fast_both, repeat=max(repeat, 5), warmup=1, max_seconds=12.0)
    rows.append(Row("tmm_fast (torch CPU)", n_eval / t, f"full {n_eval}", maxerr(got, [ref["s"], ref["p"]])))

    # PyMoosh: a subset of the angles, one vectorised call per (angle, polarization)
    struct = pymoosh_structure(n_list, d_nm)
    sub = np.arange(0, A, pm_angle_step)
    n_sub = 2 * W * len(sub)
    for method, name in (("S", "PyMoosh S-matrix (vect. wl)"), ("A", "PyMoosh Abeles (vect. wl)")):
        fn = lambda method=method: [pymoosh_grid(struct, wl, ang[sub], p, method)[0] for p in pols]  # noqa: E731
        t, got = best_of(fn, repeat=2, warmup=0)
        rows.append(Row(name, n_sub / t, f"{len(sub)}/{A} angles", maxerr(got, [ref["s"][:, sub], ref["p"][:, sub]]),
                        "extrapolated"))

    # the naive anchor
    t, got = best_of(lambda: [naive_abeles(n_list, d_nm, wl_col, ang, p)[0] for p in pols], repeat=repeat, warmup=1)
    rows.append(Row("naive NumPy Abeles loop", n_eval / t, f"full {n_eval}", maxerr(got, [ref["s"], ref["p"]])))

    rate = {r.name: r.rate for r in rows}
    anchors = {"tmm": rate["tmm 0.2 (per evaluation)"], "tmm_fast": rate["tmm_fast (torch CPU)"],
               "PyMoosh": max(rate["PyMoosh S-matrix (vect. wl)"], rate["PyMoosh Abeles (vect. wl)"]),
               "naive": rate["naive NumPy Abeles loop"]}

    print(f"\n## {label}: {len(stack)} layers, {W} wavelengths x {A} angles x s,p = {n_eval} evaluations")
    head = (f"{'engine':<30} {'eval/s':>9} {'timed on':>16} {'x tmm':>8} {'x tmm_fast':>10} "
            f"{'x PyMoosh':>9} {'x naive':>8} {'max|dR|':>9}  note")
    print(head)
    print("-" * len(head))
    for r in rows:
        ratios = " ".join(f"{r.rate / anchors[k]:>{w}.2f}" for k, w in
                          (("tmm", 8), ("tmm_fast", 10), ("PyMoosh", 9), ("naive", 8)))
        err = "ref" if r.note == "reference" else ("NaN" if r.err != r.err else f"{r.err:.1e}")
        print(f"{r.name:<30} {fmt_rate(r.rate):>9} {r.timed:>16} {ratios} {err:>9}  {r.note if r.note != 'reference' else ''}")
    return rate, {r.name: r.err for r in rows}, anchors


# ----------------------------------------------------------------------------------- stability
CRIT_DEG = math.degrees(math.asin(1 / 1.56))
CASES = {
    # name: (stack, wavelength [nm], angle [deg])
    "30x1um silver": (Stack([Layer((0.05, 3.0) if i % 2 == 0 else 1.5, 1000) for i in range(30)], 1.0, 1.5),
                      500.0, 30.0),
    "100um gap 60deg": (Stack([Layer(1.0, 1e5)], 1.56, 1.56), 500.0, 60.0),
    "crit. angle in gap": (Stack([Layer(1.0, 100)], 1.56, 1.56), 500.0, CRIT_DEG),
    "5um absorber 2+1i": (Stack([Layer((2, 1), 5000)], 1.0, 1.5), 500.0, 30.0),
    "90 deg (paper)": (Stack.paper(), 550.0, 90.0),
}


def _ours(backend, precision):
    def f(stack, n_list, d_nm, wl, ang):
        a = stack.amplitudes(np.array([wl]), np.array([ang]), backend=backend, precision=precision)
        return [float(getattr(a, k)[0]) for k in ("R_s", "R_p", "T_s", "T_p")]
    return f


def _tmm(stack, n_list, d_nm, wl, ang):
    s = tmm_point(n_list, d_nm, wl, ang, "s")
    p = tmm_point(n_list, d_nm, wl, ang, "p")
    return [s[0], p[0], s[1], p[1]]


def _tmm_fast(stack, n_list, d_nm, wl, ang):
    s = tmm_fast_grid(n_list, d_nm, [wl], [ang], "s")
    p = tmm_fast_grid(n_list, d_nm, [wl], [ang], "p")
    return [float(s[0][0, 0]), float(p[0][0, 0]), float(s[1][0, 0]), float(p[1][0, 0])]


def _pymoosh(method):
    def f(stack, n_list, d_nm, wl, ang):
        st = pymoosh_structure(n_list, d_nm)
        s = pymoosh_grid(st, [wl], [ang], "s", method)
        p = pymoosh_grid(st, [wl], [ang], "p", method)
        return [float(s[0][0, 0]), float(p[0][0, 0]), float(s[1][0, 0]), float(p[1][0, 0])]
    return f


def _naive(stack, n_list, d_nm, wl, ang):
    s = naive_abeles(n_list, d_nm, np.array([[wl]]), np.array([ang]), "s")
    p = naive_abeles(n_list, d_nm, np.array([[wl]]), np.array([ang]), "p")
    return [float(s[0][0, 0]), float(p[0][0, 0]), float(s[1][0, 0]), float(p[1][0, 0])]


def _oracle(stack, wl, ang):
    """(R_s, R_p, T_s, T_p) from tests/reference_tmm.py (60-digit mpmath), or None."""
    try:
        sys.path.insert(0, os.path.join(HERE, "..", "tests"))
        import mpmath as mp
        from reference_tmm import reference
    except ImportError:
        return None
    n0 = stack.incident.n
    q0 = mp.mpf(0) if ang >= 90 else mp.mpf(n0) * mp.cos(mp.radians(mp.mpf(ang)))
    layers = [(complex(l.material.n, l.material.k), l.thickness_nm) for l in stack.layers]
    sub = complex(stack.substrate.n, stack.substrate.k)
    s = reference(wl, n0, q0, layers, sub, "s")
    p = reference(wl, n0, q0, layers, sub, "p")
    return [s[2], p[2], s[3], p[3]]


def verdict(got, ref, tol):
    got = np.asarray(got, dtype=float)
    if not np.all(np.isfinite(got)):
        return "NaN"
    dR = float(np.max(np.abs(got[:2] - np.asarray(ref[:2]))))
    dT = float(np.max(np.abs(got[2:] - np.asarray(ref[2:]))))
    if dR > tol:
        return f"wrong (|dR|={dR:.1e})"
    if dT > tol:
        return f"wrong (|dT|={dT:.1e})"
    return "ok"


def stability_table():
    engines = [("ours NumPy float64 *", _ours("numpy", "double"), 1e-10),
               ("ours Dr.Jit float32", _ours("drjit", "single"), 3e-5),
               ("ours Dr.Jit float64", _ours("drjit", "double"), 1e-6),
               ("tmm 0.2", _tmm, 1e-6),
               ("tmm_fast", _tmm_fast, 1e-6),
               ("PyMoosh S-matrix", _pymoosh("S"), 1e-6),
               ("PyMoosh Abeles", _pymoosh("A"), 1e-6),
               ("naive NumPy Abeles", _naive, 1e-6)]
    refs = {}
    for name, (stack, wl, ang) in CASES.items():
        refs[name] = _ours("numpy", "double")(stack, None, None, wl, ang)
    oracle = {name: _oracle(stack, wl, ang) for name, (stack, wl, ang) in CASES.items()}
    print("\n## Stability: finite and correct R, T (s and p) on hard cases")
    print("# against our NumPy float64; * = our float64 itself against the 60-digit oracle "
          "(tests/reference_tmm.py).\n# tolerance on |dR|, |dT|: 3e-5 for float32, 1e-6 for float64 "
          "engines (1e-10 for ours vs the oracle)")
    for name, (stack, wl, ang) in CASES.items():
        print(f"#   {name:<20} {len(stack)} layer(s), {wl:g} nm, {ang:.6g} deg, "
              f"incident {stack.incident.n:g}, substrate {complex(stack.substrate.n, stack.substrate.k):g}; "
              f"R_s = {refs[name][0]:.6g}, T_s = {refs[name][2]:.3g}")
    width = 21
    head = f"{'engine':<22}" + "".join(f" {c:>{width}}" for c in CASES)
    print(head)
    print("-" * len(head))
    printed = {}
    for ename, fn, tol in engines:
        cells = []
        for cname, (stack, wl, ang) in CASES.items():
            n_list, d_nm = outer_lists(stack)
            ref = refs[cname]
            if ename.endswith("*"):
                ref = oracle[cname]
                if ref is None:
                    cells.append("(no mpmath)")
                    continue
            captured = io.StringIO()
            try:
                with warnings.catch_warnings(), np.errstate(all="ignore"), contextlib.redirect_stdout(captured):
                    warnings.simplefilter("ignore")
                    got = fn(stack, n_list, d_nm, wl, ang)
                cells.append(verdict(got, ref, tol))
            except Exception as e:  # an anchor that raises is reported, not fatal
                cells.append(f"error {type(e).__name__}"[:width])
            for line in captured.getvalue().splitlines():
                if line.strip():
                    printed.setdefault((ename, line.strip()), cname)
        print(f"{ename:<22}" + "".join(f" {c:>{width}}" for c in cells))
    for (ename, line), cname in printed.items():
        print(f"# {ename} printed (first at '{cname}'): {line}")
    print("# |dT| is absolute: e.g. a transmittance of 1e-31 where the truth is 1e-57 counts as ok")


# ----------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats and evaluations (a smoke run)")
    args = p.parse_args(argv)
    t_start = time.perf_counter()
    import drjit as dr
    import torch
    torch_threads = torch.get_num_threads()
    print("# calidea_mi optics benchmark: transfer-matrix solver vs tmm, tmm_fast, PyMoosh, naive Abeles")
    print(machine_line(("numpy", "drjit", "torch", "tmm", "tmm-fast", "pymoosh")))
    print(load_line("start"))
    print(f"# threads: Dr.Jit LLVM pool {dr.thread_count()}, torch {torch_threads}, NumPy/tmm/PyMoosh 1 "
          "(pure NumPy ufuncs)")
    print("# timing: time.perf_counter, best of several repeats after warm-up; 'x A' = eval/s / eval/s of A "
          "(PyMoosh = its faster path); max|dR| vs our NumPy float64 on the points each engine computed")
    print("# ours: one reflectance(wl[:, None], angles, 'unpolarized') call computes R_s and R_p on the "
          "grid (NumPy in/out, conversions included)")
    repeat = 2 if args.quick else 5
    wl1 = np.linspace(380.0, 780.0, 401)
    wl2 = np.linspace(380.0, 780.0, 101)
    ang = np.arange(90.0)
    r1, e1, a1 = run_workload("W1 paper stack", Stack.paper(), wl1, ang, 500 if args.quick else 2000,
                              9 if args.quick else 3, repeat)
    r2, e2, a2 = run_workload("W2 200 layers", Stack.paper(n_layers=200), wl2, ang, 200 if args.quick else 600,
                              15 if args.quick else 6, max(2, repeat - 2))
    stability_table()

    print("\n## Targets")
    rate32, err32 = r1["ours Dr.Jit LLVM float32"], e1["ours Dr.Jit LLVM float32"]
    ok1 = rate32 >= TARGET_DRJIT_RATE and err32 <= TARGET_DRJIT_ERR
    print(f"W1 Dr.Jit float32 >= {TARGET_DRJIT_RATE:.0e} eval/s with max|dR| <= {TARGET_DRJIT_ERR:.0e} vs float64: "
          f"{rate32:.2e} eval/s, max|dR| = {err32:.1e} -> {'MET' if ok1 else 'MISSED'}")
    all_ok = ok1
    for label, rates, anchors in (("W1", r1, a1), ("W2", r2, a2)):
        ours = rates["ours NumPy float64"]
        best_name = max(anchors, key=anchors.get)
        ok = all(ours > v for v in anchors.values())
        all_ok &= ok
        print(f"{label} NumPy float64 ahead of every anchor: {ours:.2e} eval/s vs fastest anchor {best_name} "
              f"{anchors[best_name]:.2e} ({ours / anchors[best_name]:.2f}x) -> {'MET' if ok else 'MISSED'}")
    print(load_line("end"))
    print(f"# total wall time {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
