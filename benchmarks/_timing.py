"""Shared helpers of the benchmarks: best-of-N wall time after warm-up, and a machine line.

Not part of the package (benchmarks/ is not installed); the bench_*.py scripts import it from
their own folder.
"""
from __future__ import annotations

import os
import platform
import time
from importlib import metadata
from typing import Any, Callable


def best_of(fn: Callable[[], Any], repeat: int = 5, warmup: int = 1,
            max_seconds: float | None = None) -> tuple[float, Any]:
    """Best wall time [s] of ``fn()`` over ``repeat`` timed calls after ``warmup`` untimed ones.

    ``time.perf_counter`` around each call; ``fn`` must force its own completion (return NumPy
    arrays, ``dr.eval`` ...). With ``max_seconds``, stops repeating once that much time has been
    spent in timed calls (at least one timed call always runs). Returns (best seconds, the
    result of the last call).
    """
    out = None
    for _ in range(max(0, warmup)):
        out = fn()
    best = float("inf")
    spent = 0.0
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t0
        best = min(best, dt)
        spent += dt
        if max_seconds is not None and spent >= max_seconds:
            break
    return best, out


def version(dist: str) -> str:
    """Installed version of distribution ``dist``, or ``-`` when it is absent."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "-"


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_line(dists: tuple[str, ...] = ("numpy", "drjit", "mitsuba")) -> str:
    """One line naming the machine (cores, CPU model, Python) and package versions."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    versions = ", ".join(f"{d} {version(d)}" for d in dists)
    return (f"# machine: {usable} usable cores ({os.cpu_count()} CPUs), {cpu_model()}, "
            f"Python {platform.python_version()}, {platform.system()} {platform.machine()}\n"
            f"# versions: {versions}")


def fmt_rate(x: float) -> str:
    """An evaluations-per-second (or similar) figure in 3 significant digits, e-notation."""
    return "-" if x is None or x != x else f"{x:.2e}"


def cpu_busy_others(interval_s: float = 0.5) -> float:
    """CPU time [cores] used by processes other than this one over ``interval_s`` (Linux
    /proc/stat minus this process's own time), or NaN where /proc is not readable."""
    def total_busy():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        idle = v[3] + (v[4] if len(v) > 4 else 0)
        return sum(v[:8]) - idle
    try:
        tick = os.sysconf("SC_CLK_TCK")
        own0 = sum(os.times()[:2])
        b0 = total_busy()
        time.sleep(interval_s)
        b1 = total_busy()
        own1 = sum(os.times()[:2])
        return max(0.0, (b1 - b0) / tick - (own1 - own0)) / interval_s
    except (OSError, ValueError):
        return float("nan")


def load_line(when: str) -> str:
    """'# load (when): ...' with a warning when other processes keep the cores busy: timings
    (multi-threaded engines first) are then not to be trusted, rerun on an idle machine."""
    others = cpu_busy_others()
    try:
        la = os.getloadavg()[0]
    except OSError:
        la = float("nan")
    cores = os.cpu_count() or 1
    warn = ""
    if others == others and others > 0.25:
        warn = f"  WARNING: other processes are using {others:.1f} of {cores} cores: timings are unreliable"
    return f"# load ({when}): 1-min load average {la:.2f}, other processes {others:.2f} cores{warn}"
