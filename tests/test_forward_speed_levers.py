"""The forward engine's speed levers change nothing a user can see beyond the error bars: the
multi-bounce paths' shared wavelength nodes (``split_nodes``), and kernels that compile once,
not once per chunk."""
import numpy as np
import pytest

import calidea_mi as cm
from calidea_mi.geometry import DimpleLattice
from calidea_mi.spectrometer import Detector, ForwardEngine, ForwardSample, Source, SpectralBins

NARROW = SpectralBins.uniform(500, 540, 1)         # 1-nm bins: two nodes 0.6 nm apart


@pytest.fixture(scope="module")
def paper_cell(jit):
    return ForwardSample.from_lattice(DimpleLattice.paper(), cm.Stack.paper(), preset="paper")


def test_split_nodes_moves_the_spectrum_by_a_fraction_of_its_error_bars(paper_cell):
    """Each multi-bounce path at one of its bin's two nodes (weighted 2): the one-bounce part
    is untouched, the total moves by well under its error bars, and the result still does
    not depend on the chunk size (a path's node follows its source ray, not its chunk)."""
    src = Source(incidence_deg=15.0)
    on = ForwardEngine(paper_cell, src, Detector(bins=NARROW))
    off = ForwardEngine(paper_cell, src, Detector(bins=NARROW), split_nodes=False)
    assert on.split_nodes and not off.split_nodes
    a, b = (e.run(rays=2 ** 14, batches=4, seed=5) for e in (on, off))
    assert a.meta["split_nodes"] and not b.meta["split_nodes"]
    np.testing.assert_array_equal(a.components["one_bounce"], b.components["one_bounce"])
    assert np.any(a.components["two_bounce"] != b.components["two_bounce"])       # the lever acts
    assert np.abs(a.values - b.values).max() <= 0.25 * b.stderr.max()
    chunked = ForwardEngine(paper_cell, src, Detector(bins=NARROW), chunk_rays=1000).run(rays=2 ** 14, batches=4,
                                                                                          seed=5)
    np.testing.assert_allclose(chunked.values, a.values, rtol=1e-5, atol=1e-9)
    # wide bins: the two nodes differ, the lever stays off
    assert not ForwardEngine(paper_cell, src, Detector(bins=SpectralBins.uniform(500, 540, 10))).split_nodes


def test_split_nodes_with_exact_tables_do_not_depend_on_the_node_chunking(paper_cell):
    """With the exact recursion (no table meets a 1e-12 bound) the paths' nodes and the nodes
    evaluated exactly must agree however the node slots are chunked: counted from a chunk's
    start, odd-start chunks read never-evaluated (zero) nodes and every odd bin lost 20-23 % of
    its two-bounce light, in every batch alike (no error bar saw it)."""
    src = Source(incidence_deg=15.0)
    bins = SpectralBins.uniform(500, 510, 1)
    engine = ForwardEngine(paper_cell, src, Detector(bins=bins), table_bound=1e-12)
    assert engine.split_nodes and engine.exact_tables
    whole = engine.run(rays=4096, batches=2, seed=5)
    engine.optics.chunk_elems = 1              # one node slot per chunk: odd slot starts
    chunked = engine.run(rays=4096, batches=2, seed=5)
    np.testing.assert_allclose(chunked.components["two_bounce"], whole.components["two_bounce"], rtol=1e-6)
    np.testing.assert_allclose(chunked.values, whole.values, rtol=1e-6)


def test_node_parity_splits_every_batch_evenly():
    """Each pair of source rays gets one of each node, so a batch of any even size has as many
    rays at either node (a plain hash of the number left a surplus of +523 at 2^20 in every
    batch: each node's share off by 1e-3 the same way in all batches)."""
    from calidea_mi.spectrometer.path_optics import node_parity
    for n in (2 ** 12, 2 ** 18, 2 ** 20, 1000):
        assert int(node_parity(np.arange(n)).sum()) == n // 2


def test_a_paths_node_does_not_follow_where_its_source_ray_started():
    """The node a multi-bounce path is evaluated at must be independent of its place: the
    source's scrambled Sobol points (scipy, Gray-code order) put all even-numbered rays in one
    half of the second coordinate, so the number's low bit would give that half one node only.
    No bit of the first 11 of any coordinate may predict the node."""
    from scipy.stats import qmc

    from calidea_mi.spectrometer.path_optics import node_parity
    n = 2 ** 14
    index = np.arange(n)
    u = qmc.Sobol(3, scramble=True, seed=3).random(n)
    low = index & 1
    assert np.all(low[u[:, 1] < 0.5] == low[u[:, 1] < 0.5][0])                  # the trap
    parity = node_parity(index)
    assert set(np.unique(parity)) == {0, 1}
    for d in range(3):
        for k in range(1, 12):
            bit = np.floor(u[:, d] * 2 ** k).astype(np.int64) & 1
            # uncorrelated: |r| within 4 sigma of 0 (sigma = 1 / sqrt(n))
            assert abs(np.corrcoef(bit, parity)[0, 1]) < 4 / np.sqrt(n), (d, k)


#: run in a fresh process (below): the kernel history of the suite's long-lived workers also
#: depends on what earlier tests left (a CI run once saw two extra hashes that no run alone
#: reproduced); the claim is about the engine's code, so it is measured where nothing else ran
_KERNEL_HASHES = """
import difflib, json, sys
import drjit as dr
import mitsuba as mi
mi.set_variant(sys.argv[1])
import calidea_mi as cm
from calidea_mi.geometry import DimpleLattice
from calidea_mi.spectrometer import Detector, ForwardEngine, ForwardSample, Source, SpectralBins
cell = ForwardSample.from_lattice(DimpleLattice.paper(), cm.Stack.paper(), preset="paper")
eng = ForwardEngine(cell, Source(incidence_deg=15.0), Detector(bins=SpectralBins.uniform(500, 540, 1)))

def _text(ir):
    return ir.getvalue() if hasattr(ir, "getvalue") else str(ir or "")

def kernels(rays, seed):
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    try:
        eng.run(rays=rays, batches=2, seed=seed)
        return {k["hash"]: _text(k.get("ir")) for k in dr.kernel_history()
                if k.get("size", 0) >= 16 and 300 < (k.get("operation_count") or 0) < 700}
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)

kernels(2 ** 15, 1)       # warm-up: builds the table
first = kernels(2 ** 15, 3)
second = kernels(2 ** 14 + 78, 2)
diffs = []
for h in sorted(set(second) - set(first)):      # each new kernel against the closest old one
    ir = second[h].splitlines()
    near = max(first.values(), key=lambda old: difflib.SequenceMatcher(None, old.splitlines(), ir).ratio())
    lines = [d for d in difflib.unified_diff(near.splitlines(), ir, lineterm="", n=0) if "@drjit_" not in d]
    diffs.append("\\n".join(lines[:40]))          # (the kernel's name is its hash: always differs)
print(json.dumps({"first": len(first), "new": len(set(second) - set(first)), "diffs": diffs}))
"""


def test_event_and_optics_kernels_compile_once_whatever_the_chunk(jit):
    """Every size, offset and count enters the kernels as an opaque value and the source rays
    are uploaded aligned: a run of another size and seed launches no event or two-bounce
    kernel whose code (hash) the first run had not compiled (before: the first event and every
    multi-bounce group recompiled per chunk, ~1 s each). On failure the message shows how the
    new kernels' code differs from the nearest compiled one."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run([sys.executable, "-c", _KERNEL_HASHES, jit.variant()], cwd=root, text=True,
                          capture_output=True, timeout=600, env=dict(os.environ, PYTHONPATH=str(root)))
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["first"] >= 3                         # the event kernels, the two-bounce group
    assert got["new"] == 0, "\n\n".join(got["diffs"])
