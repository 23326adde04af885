"""The forward engine's tree phase (:mod:`calidea_mi.spectrometer.tree`): its lane split (the
one shared with the optics phase) and its Snell refraction (through the optics' owner)."""
from __future__ import annotations

import numpy as np
import pytest

from calidea_mi.spectrometer import path_optics, tree


@pytest.mark.parametrize("n", [1, 2, 3, 7, 4096, 2 ** 20 + 1, 2 ** 31 + 5])
def test_split_lanes_is_divmod_up_to_2_to_the_32(jit, n):
    """Quotient and remainder of every lane, at the edges of each array (0, n - 1, n, n + 1),
    at random and at the top of the UInt32 range, equal NumPy's integer divmod."""
    rng = np.random.default_rng(n)
    edges = np.concatenate([k * n + np.array([-1, 0, 1]) for k in range(1, 5)])
    lanes = np.concatenate([[0, 1, 2 ** 31, 2 ** 32 - 2, 2 ** 32 - 1], edges,
                            rng.integers(0, 2 ** 32, 10000)])
    lanes = lanes[(lanes >= 0) & (lanes < 2 ** 32)].astype(np.uint32)
    q, r = tree.split_lanes(jit, jit.UInt32(lanes), n)
    np.testing.assert_array_equal(np.asarray(q), lanes // n)
    np.testing.assert_array_equal(np.asarray(r), lanes % n)


def test_the_optics_phase_splits_lanes_with_the_trees_split():
    assert path_optics.split_lanes is tree.split_lanes
    assert not hasattr(path_optics, "_lane_split") and not hasattr(tree, "_segment")


ETA = [(1.0, 1.56), (1.33, 1.0)]          # (exterior, substrate) of two stacks


def _cos2_t(mi, stack, back, cos):
    cos = np.asarray(cos, dtype=np.float32)
    return np.asarray(tree.refracted_cos_squared(ETA, mi.UInt32(np.full(cos.size, stack, np.uint32)),
                                                 mi.Bool(np.full(cos.size, back)), mi.Float(cos)))


@pytest.mark.parametrize("stack,back", [(0, False), (0, True), (1, False), (1, True)])
def test_refracted_cos_obeys_snell_per_stack_and_side(jit, stack, back):
    """cos^2 theta_t = 1 - (n1 / n2)^2 (1 - cos^2 theta_i) (float64) per lane's stack and side,
    <= 0 exactly where light is totally reflected."""
    n_ext, n_sub = ETA[stack]
    n1, n2 = (n_sub, n_ext) if back else (n_ext, n_sub)
    cos = np.random.default_rng(stack + 2 * back).uniform(0.0, 1.0, 20000).astype(np.float32)
    want = 1.0 - (n1 / n2) ** 2 * (1.0 - cos.astype(np.float64) ** 2)
    got = _cos2_t(jit, stack, back, cos)
    np.testing.assert_allclose(got, want, atol=5e-7)
    clear = np.abs(want) > 1e-6
    np.testing.assert_array_equal(got[clear] > 0, want[clear] > 0)


def test_refraction_out_of_the_denser_side_is_accurate_at_the_critical_angle(jit):
    """Just inside the escape cone of the substrate (n 1.56 into air) cos theta_t is small and
    1 - eta^2 sin^2 cancels in float32 (the tree's inline formula erred by 17 % there); the
    owner's form keeps cos theta_t to float32 precision."""
    cos_c = np.sqrt(1.0 - (1.0 / 1.56) ** 2)
    cos = (cos_c + np.geomspace(1e-6, 1e-2, 200)).astype(np.float32)
    want = np.sqrt(1.0 - 1.56 ** 2 * (1.0 - cos.astype(np.float64) ** 2))
    got = np.sqrt(_cos2_t(jit, 0, True, cos))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert np.all(_cos2_t(jit, 0, True, np.float32(cos_c - np.geomspace(1e-6, 1e-1, 50))) <= 0)
