"""Run every ``benchmarks/bench_*.py`` in turn, each as a subprocess of this same Python.

Prints each script's output as it comes (one at a time: they time themselves on every core),
then a summary; exits non-zero if any script fails. ``make bench`` runs this.

    .venv/bin/python benchmarks/run_all.py [-k NAME ...] [-- ARGS passed to every script]

``-k optics`` runs only scripts whose name contains "optics"; ``--quick`` passes ``--quick`` (a
smoke run) to the scripts that define that option; arguments after ``--`` go to every script.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("-k", action="append", default=[], metavar="NAME",
                   help="only scripts whose file name contains NAME (repeatable)")
    p.add_argument("--quick", action="store_true", help="pass --quick to the scripts that accept it")
    p.add_argument("--timeout", type=float, default=1800.0, help="per script [s] (default 1800)")
    args = p.parse_args(argv)
    scripts = sorted(HERE.glob("bench_*.py"))
    if args.k:
        scripts = [s for s in scripts if any(k in s.name for k in args.k)]
    if not scripts:
        print("run_all: no benchmarks/bench_*.py script matched", file=sys.stderr)
        return 2
    summary = []
    for script in scripts:
        quick = ["--quick"] if args.quick and '"--quick"' in script.read_text() else []
        cmd = [sys.executable, str(script), *quick, *extra]
        print(f"\n{'=' * 100}\n== {script.name}  ({' '.join(cmd[1:])})\n{'=' * 100}", flush=True)
        t0 = time.perf_counter()
        try:
            # output streams straight through (no capture): long scripts show progress
            rc = subprocess.run(cmd, cwd=HERE.parent, timeout=args.timeout).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
        summary.append((script.name, rc, time.perf_counter() - t0))
    print(f"\n{'=' * 100}\n== summary")
    failed = 0
    for name, rc, dt in summary:
        ok = rc == 0
        failed += not ok
        print(f"{name:<32} {'ok' if ok else f'FAILED ({rc})':<14} {dt:>8.1f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
