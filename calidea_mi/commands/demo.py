"""``calidea demo``: the main job (README command one)."""
from __future__ import annotations

import argparse

HELP = "the main job: the paper's stack, rendered and measured (writes into --out)"


def add_arguments(p) -> None:
    p.add_argument("--out", default="out", help="output folder (default: out)")


def run(args) -> int:
    from . import stack as stack_cmd

    print("== the paper's 12-layer Bragg mirror: reflectance table")
    stack_cmd.run(argparse.Namespace(stack=None, incidence=[0.0, 15.0, 45.0],
                                     wavelengths=[380.0, 780.0, 10.0],
                                     polarization="unpolarized", csv=None))
    return 0
