"""The response table's compact storage: 16-bit fixed-point values (packed two per 32-bit
word on Dr.Jit) and a wavelength grid uniform in wavenumber."""
import numpy as np
import pytest

from calidea_mi.optics import Stack
from calidea_mi.optics.table import CHANNEL_RANGES, QUANT_STEPS, ResponseTable, exact_channels
from conftest import mitsuba_variant

PAPER = Stack.paper()
SMALL = dict(wavelength_range_nm=(400.0, 430.0), cos_samples=64)


def test_quantized_values_lie_on_the_16_bit_grid_within_half_a_step():
    for mode in ("unpolarized", "polarized"):
        table = ResponseTable(PAPER, mode=mode, **SMALL)
        before = table.values.copy()
        table.quantize()
        for c, name in enumerate(table.channels):
            lo, hi = CHANNEL_RANGES[name]
            step = (hi - lo) / QUANT_STEPS
            codes = (table.values[..., c] - lo) / step
            np.testing.assert_allclose(codes, np.round(codes), atol=1e-6)
            assert np.max(np.abs(table.values[..., c] - before[..., c])) <= 0.5 * step * (1 + 1e-9)
            # the grid resolves the channel: not everything rounded to one code
            assert len(np.unique(np.round(codes))) > 100, name


@pytest.mark.parametrize("channels", [(1,), (0, 1), (0, 1, 2), (0, 1, 2, 3), tuple(range(8)), (6, 7)])
def test_packed_drjit_lookup_equals_the_numpy_lookup(channels):
    """Dr.Jit gathers the packed 16-bit words of the requested channels (one channel: both cos
    nodes of a cell in one word; several: two channels per word) and gets NumPy's bilinear
    interpolation of the same quantized values, from either table of a joined pair."""
    mode = "polarized" if max(channels) > 1 else "unpolarized"
    front = ResponseTable(PAPER, mode=mode, wavelength_axis="wavenumber", **SMALL).quantize()
    back = ResponseTable(PAPER.reversed(), mode=mode, wavelength_axis="wavenumber", **SMALL).quantize()
    joined = ResponseTable.joined([front, back])
    rng = np.random.default_rng(3)
    wl, cos = rng.uniform(400.0, 430.0, 500), rng.uniform(0.0, 1.0, 500)
    side = rng.integers(0, 2, 500)
    with mitsuba_variant("llvm_ad_spectral") as mi:
        joined.prepare_drjit(mi.Float, channels)
        got = joined.lookup_drjit(mi.Float(wl), mi.Float(cos), mi.UInt32(side), channels)
        got = np.stack([np.array(g) for g in got], axis=-1)
    ref = np.where(side[:, None] == 0, joined.lookup(wl, cos, 0), joined.lookup(wl, cos, 1))[:, list(channels)]
    # float32 cell weights: 511 x 6e-8 of a cell, times a channel's change over a cell (< 0.1)
    np.testing.assert_allclose(got, ref, atol=5e-6)


@pytest.mark.parametrize("channel_offset", [0, 4])
def test_node_drjit_lookup_equals_the_numpy_lookup(channel_offset):
    """The lookup at wavelength nodes (the optics phase's; the table uploaded cos-major) gets
    NumPy's interpolation in cos of the same node, table and channels: from either table of a
    joined pair, at the last cos cell too, with the transmission channels by offset."""
    tables = [ResponseTable(s, mode="polarized", **SMALL) for s in (PAPER, PAPER.reversed())]
    joined = ResponseTable.joined(tables)
    rng = np.random.default_rng(5)
    n = 700
    node = rng.integers(0, len(joined.wavelength_nm), n)
    cos = np.concatenate([rng.uniform(0.0, 1.0, n - 2), [0.0, 1.0]])
    side = rng.integers(0, 2, n)
    with mitsuba_variant("llvm_ad_spectral") as mi:
        got = joined.lookup_node_drjit(mi.UInt32(node), mi.Float(cos), mi.UInt32(side), range(4), channel_offset)
        got = np.stack([np.array(g) for g in got], axis=-1)
    ref = np.where(side[:, None] == 0, joined.lookup_node(node, cos, 0), joined.lookup_node(node, cos, 1))
    np.testing.assert_allclose(got, ref[:, channel_offset:channel_offset + 4], atol=5e-6)
    # not a copy of one row: the nodes and the two tables differ
    assert np.ptp(ref[:, 0]) > 0.1


def test_wavenumber_grid_meets_the_bound_with_fewer_nodes():
    """Fringes are periodic in 1 / lambda: nodes uniform in wavenumber, with the 0.25 nm step
    at 360 nm, keep the paper's stack (16-bit values, polarized) within 1e-4 over Mitsuba's
    range with 2.3x fewer nodes than the uniform 0.25 nm grid."""
    table = ResponseTable(PAPER, mode="polarized", wavelength_axis="wavenumber").quantize()
    wl = table.wavelength_nm
    assert wl[0] == 360.0 and wl[-1] == 830.0
    np.testing.assert_allclose(np.diff(1.0 / wl), np.diff(1.0 / wl)[0], rtol=1e-9)
    assert wl[1] - wl[0] <= 0.25 and len(wl) == 817
    assert len(wl) * 2.3 < len(ResponseTable(PAPER, wavelength_range_nm=(360.0, 830.0), cos_samples=2).wavelength_nm)
    err = table.max_error(n_probe=4096)
    assert max(err.values()) <= 1e-4, err
    # the lookup interpolates in 1 / lambda: exact at the nodes, between them within the bound
    np.testing.assert_allclose(table.lookup(wl[5], table.cos_theta[200]),
                               exact_channels(PAPER, wl[5], table.cos_theta[200], "polarized"), atol=1.6e-5)
    with pytest.raises(ValueError, match="wavelength_axis"):
        ResponseTable(PAPER, wavelength_axis="frequency", **SMALL)


@pytest.mark.parametrize("channels, quantized", [((1,), True), ((0, 1), True), (tuple(range(8)), True),
                                                ((0, 1), False), ((0, 1, 2, 3), False)])
def test_stochastic_lookup_averages_to_the_bilinear_one(channels, quantized):
    """Stochastic interpolation picks the wavelength row above with probability w (the lerp
    weight) and, where a cos cell's two nodes are separate gathers (a float table, or several
    quantized channels), the cos node likewise. Over a K x K grid of samples (k + 1/2) / K the
    row above is taken with frequency f = floor(w K + 1/2) / K, so the mean is exactly the
    bilinear value at weights f (one quantized channel: its word holds both cos nodes, so the
    cos weight stays w). From either table of a joined pair (a table id per lane), up to the
    last wavelength cell (w = 1 at 430 nm); a Spectrum of wavelengths gets each lane's value."""
    mode = "polarized" if max(channels) > 1 else "unpolarized"
    tables = [ResponseTable(s, mode=mode, wavelength_axis="wavenumber", **SMALL) for s in (PAPER, PAPER.reversed())]
    if quantized:
        tables = [t.quantize() for t in tables]
    table = ResponseTable.joined(tables)
    rng = np.random.default_rng(7)
    n, k = 60, 32
    wl, cos = rng.uniform(400.0, 430.0, n), rng.uniform(0.0, 1.0, n)
    wl[:5] = 430.0
    side = rng.integers(0, 2, n)
    grid = (np.arange(k) + 0.5) / k
    u, v = np.tile(np.repeat(grid, k), n), np.tile(np.tile(grid, k), n)       # K x K per point
    rep = lambda x: np.repeat(x, k * k)  # noqa: E731
    with mitsuba_variant("llvm_ad_spectral") as mi:
        table.prepare_drjit(mi.Float, channels if quantized else None)
        samples = (mi.Float(u), mi.Float(v))
        got = table.lookup_drjit(mi.Float(rep(wl)), mi.Float(rep(cos)), mi.UInt32(rep(side)), channels,
                                 samples=samples)
        got = np.stack([np.array(g, dtype=np.float64) for g in got], axis=-1).reshape(n, k * k, -1)
        # the cells and weights as the kernel computes them (float32)
        (i, wi), (j, wj) = [(np.array(c), np.array(w, dtype=np.float64)) for c, w in
                            (table.wavelength_cell(mi.Float(wl)), table.cell(mi.Float(cos)))]
        lanes = mi.Spectrum(*[mi.Float(rep(x)) for x in (wl, wl[::-1], cos * 30 + 400, wl)])
        spectrum = table.lookup_drjit(lanes, mi.Float(rep(cos)), mi.UInt32(rep(side)), channels, samples=samples)
        lane1 = table.lookup_drjit(mi.Float(rep(wl[::-1])), mi.Float(rep(cos)), mi.UInt32(rep(side)), channels,
                                   samples=samples)
        for c in range(len(channels)):
            np.testing.assert_array_equal(np.array(spectrum[c])[1], np.array(lane1[c]))
    ties = lambda w: np.abs(w * k + 0.5 - np.round(w * k + 0.5)) < 1e-4  # noqa: E731
    keep = ~ties(wi) & ~ties(wj)
    freq = lambda w: np.floor(w * k + 0.5) / k  # noqa: E731
    f_cos = wj if len(channels) == 1 and quantized else freq(wj)
    vals = table.values[side][..., list(channels)]            # (n, n_wl, n_cos, channels)
    at = lambda a, b: vals[np.arange(n), a, b]  # noqa: E731
    lerp = lambda a, b, w: a + (b - a) * w[:, None]  # noqa: E731
    below = lerp(at(i, j), at(i, j + 1), f_cos)
    above = lerp(at(i + 1, j), at(i + 1, j + 1), f_cos)
    expected = lerp(below, above, freq(wi))
    assert keep.sum() > 50 and keep[:5].all()
    np.testing.assert_allclose(got.mean(axis=1)[keep], expected[keep], atol=1e-6)
    # and the samples really are spread: some lanes differ from their mean by more than 1e-3
    assert np.max(np.abs(got - got.mean(axis=1, keepdims=True))) > 1e-3
