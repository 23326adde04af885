"""The forward engine's per-process cache of response tables: an incidence sweep builds its
table once, and a cached table gives the same spectrum as a freshly built one."""
import numpy as np

import calidea_mi as cm
from calidea_mi.spectrometer import Detector, ForwardEngine, ForwardSample, SpectralBins, Source
from calidea_mi.spectrometer import forward

BINS = SpectralBins.uniform(400, 700, 10)


def _engine(stack, theta=15.0, bins=BINS):
    return ForwardEngine(ForwardSample.flat(stack), Source(incidence_deg=theta), Detector(bins=bins))


def test_engines_of_one_stack_share_their_table_and_others_do_not(jit):
    forward._TABLE_CACHE.clear()
    a = _engine(cm.Stack.paper(), 15.0)
    b = _engine(cm.Stack.paper(), 45.0)                 # another incidence: the same table
    assert b.table is a.table and b.band is a.band
    thinner = cm.Stack.paper(thickness_nm=85.0)
    c = _engine(thinner)
    d = _engine(cm.Stack.paper(), bins=SpectralBins.uniform(400, 700, 20))
    assert c.table is not a.table and d.table is not a.table
    assert not np.array_equal(c.table.values, a.table.values)
    assert len(forward._TABLE_CACHE) <= forward.TABLE_CACHE_SIZE


def test_a_cached_table_gives_the_spectrum_of_a_fresh_one(jit):
    forward._TABLE_CACHE.clear()
    fresh = _engine(cm.Stack.paper(), 30.0).run(rays=4096, batches=2)
    _engine(cm.Stack.paper(), 15.0)
    cached = _engine(cm.Stack.paper(), 30.0)
    assert cached.setup_s < 0.5
    again = cached.run(rays=4096, batches=2)
    np.testing.assert_array_equal(again.values, fresh.values)
    np.testing.assert_allclose(again.values, again.flat, atol=2e-6)   # the flat sample's R, exactly
