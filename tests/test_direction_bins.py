"""The forward engine's direction-bin protocol (the goniometer's hook): binning the detected
rays by any per-ray rule must split, not change, what one aperture collects."""
import numpy as np
import pytest

import calidea_mi as cm
from calidea_mi.geometry import DimpleLattice
from calidea_mi.spectrometer import Detector, ForwardEngine, ForwardSample, SpectralBins, Source
from calidea_mi.spectrometer.detection import DetectorFrame

PAPER = cm.Stack.paper()
BINS = SpectralBins.uniform(400, 700, 10)


class HalfPlanes:
    """The aperture, with its detections split by the sign of the ray's y position (bin 1: y > 0)
    or of its direction's y (``by="direction"``)."""

    direction_bins = 2

    def __init__(self, mi, detector, source, by="position"):
        self.frame, self.by = DetectorFrame(mi, detector, source), by

    def detect(self, mi, x, d, e1, escaping):
        import drjit as dr
        got, c2, s2, _ = self.frame.detect(mi, x, d, e1, escaping)
        side = (x.y if self.by == "position" else d.y) > 0
        return got, c2, s2, dr.select(side, mi.UInt32(1), mi.UInt32(0))


def _engines(sample, by, **options):
    import mitsuba as mi
    src, det = Source(incidence_deg=15.0), Detector(bins=BINS)
    plain = ForwardEngine(sample, src, det, **options)
    binned = ForwardEngine(sample, src, det, directions=HalfPlanes(mi, det, src, by), **options)
    return plain, binned


def test_bins_of_a_flat_sample_split_the_beam_in_halves(jit):
    """A flat stack: each half of the (mirror-symmetric) hexagonal beam sends half the light,
    and the two bins add up to the one aperture's R_flat."""
    plain, binned = _engines(ForwardSample.flat(PAPER), "position")
    one = plain.run(rays=8192, batches=2, seed=3)
    run = binned.run_binned(rays=8192, batches=2, seed=3)
    assert run.totals.shape == (2, 4, 2, len(BINS))
    total = run.totals[:, 0].mean(axis=0)                     # (2 bins, wavelengths)
    np.testing.assert_allclose(total.sum(axis=0), one.values, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(total[1] / total.sum(axis=0), 0.5, atol=5e-3)
    assert run.ledger.counts["detected"] == one.meta["n_detected"]


def test_bins_of_the_dimples_add_up_per_component(jit):
    """On the dimpled cell (one- and multi-bounce paths, both accumulations), binning by the
    outgoing direction's side splits every component exactly; the sides are mirror images of
    each other for a beam in the xz plane, so each gets about half."""
    sample = ForwardSample.from_lattice(DimpleLattice.paper(), PAPER, preset="paper")
    plain, binned = _engines(sample, "direction")
    one = plain.run(rays=2 ** 14, batches=4, seed=5)
    run = binned.run_binned(rays=2 ** 14, batches=4, seed=5)
    mean = run.totals.mean(axis=0)                            # (4, 2, wavelengths)
    np.testing.assert_allclose(mean[0].sum(axis=0), one.values, rtol=1e-6, atol=1e-9)
    for i, name in enumerate(("one_bounce", "two_bounce", "three_plus"), start=1):
        np.testing.assert_allclose(mean[i].sum(axis=0), one.components[name], rtol=1e-6, atol=1e-9)
    assert one.components["two_bounce"].max() > 1e-3          # the multi-bounce path was exercised
    assert np.all(mean[2, 0] > 0) and np.all(mean[2, 1] > 0)


def test_run_refuses_a_binned_engine(jit):
    _, binned = _engines(ForwardSample.flat(PAPER), "position")
    with pytest.raises(ValueError, match="run_binned"):
        binned.run(rays=64, batches=1)
