"""The goniometer against closed forms (issue 14's physics checks): the one- and two-bounce
lobes of the paper's hemispherical dips (/tests/dip_closed_form.py: classical mirror-sphere
cross-sections, visibility through the opening, the stack's R_s and R_p at the local angle).

The forward engine traces the 20000-triangle cell (shading normals) with the goniometer; the
transmitted light is switched off so that every two-event path is a reflection inside a dip.
Two bounces inside a sphere share one plane of incidence and one angle, so unpolarized light
comes out with (R_s^2 + R_p^2) / 2: the engine's Stokes model must give that, its s/p average
per hit ((R_s + R_p) / 2)^2, and each must be refuted by the other's closed form (the paper's
point that the average is measurably wrong inside a dimple).

Compared in bins where every sub-direction of the closed form's quadrature has its path (no
visibility edge inside the bin) and the lobe is above 5 % of its peak: z = (MC - closed form) /
stderr over 16 batches, averaged over a bin's wavelengths (which share the engine's geometric
noise), has at most the variance of Student's t with 15 degrees of freedom, mean z^2 = 15 / 13.
"""

import numpy as np
import pytest

import dip_closed_form as cf
from brdf_cells import one_per_cell, summed_error
from student_t import mean_t_squared_bound
from calidea_mi.multiscale import BrdfSetup, brdf
from calidea_mi.spectrometer.forward import gauss_legendre_nodes, nodes_per_bin

BINS = dict(theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=50.0)
BATCHES = 16
PER_AXIS = 12                                               # closed-form quadrature per bin axis


@pytest.fixture(scope="module")
def runs(jit):
    """{(theta_i, phi_i, model): BRDF Dataset} for the paper's beam angle and an off-axis one."""
    out = {}
    for k, (theta, phi) in enumerate(((15.0, 0.0), (45.0, 30.0))):
        for model in ("stokes", "average"):
            out[theta, phi, model] = brdf(theta, phi, rays=2 ** 18, batches=BATCHES, seed=k, transmission=False,
                                          polarization=model, **BINS)
    return out


def closed_form(theta, phi, bounces, model):
    """(bin-averaged f (n_wl, n_t, n_p), every sub-direction of a bin has its path, none has
    (both (n_t, n_p))), each bin its cell's."""
    setup = BrdfSetup(**BINS)
    dirs = setup.directions
    nodes, w = gauss_legendre_nodes(setup.spectral_bins(), nodes_per_bin(setup.spectral_bins()))
    o = cf.bin_directions(dirs.theta_edges_deg, dirs.phi_edges_deg, PER_AXIS)
    n_t, n_p, k, _ = o.shape
    surface = setup.surface
    f, exists = cf.lobe(setup.stack, nodes, w, theta, phi, o.reshape(-1, 3), surface.radius_um,
                        surface.period_um, bounces, model, nodes_per_bin(setup.spectral_bins()))
    f = f.reshape(-1, n_t, n_p, k).mean(axis=-1)
    exists = exists.reshape(n_t, n_p, k)
    # a file's bin holds its cell's mean (HemisphereBins.phi_cells: here the polar row's bins in 3s)
    full, none = (dirs.pooled(m.astype(float)) == 1.0 for m in (exists.all(axis=-1), ~exists.any(axis=-1)))
    return dirs.pooled(f), full, none


def _z(ds, name, f, full):
    """z of the Monte Carlo lobe ``name`` against ``f`` per direction bin where ``full`` and f > 5 %
    of its peak: averaged over the bin's wavelengths (they share the engine's geometric noise,
    so the wavelengths of one bin are not independent draws)."""
    mc, err = ds[name].values[0, 0], ds[name + "_stderr"].values[0, 0]
    cells = one_per_cell(ds.phi_o_cell_bins.values, ds.sizes["phi_o_deg"])      # each cell once
    sel = np.broadcast_to(full & cells, f.shape) & (f > 0.05 * f.max())
    assert np.all(err[sel] > 0)
    counted = sel.sum(axis=0)
    bins = counted > 0
    assert bins.sum() >= 10, bins.sum()                    # enough bins for the pooled statistic
    z = np.where(sel, (mc - f) / np.where(sel, err, 1.0), 0.0)
    return z.sum(axis=0)[bins] / counted[bins]


def _bound(n):
    """Upper bound on mean z^2 over n direction bins (t, 15 dof): exceeded by chance with
    probability 1e-4."""
    return mean_t_squared_bound(int(n), BATCHES - 1)


@pytest.mark.parametrize("theta,phi", [(15.0, 0.0), (45.0, 30.0)])
def test_one_bounce_lobe_is_the_mirror_spheres(runs, theta, phi):
    """One bounce: f = (R^2 / 4) R_stack(theta_loc) / (a^2 cos theta_i cos theta_o) where the
    path exists; its albedo (every bin) agrees within 3 standard errors, and where no one-bounce
    path exists the engine puts less than 2 % of the lobe's peak (facets blur the edge)."""
    ds = runs[theta, phi, "stokes"]
    f, full, none = closed_form(theta, phi, 1, "stokes")
    z = _z(ds, "brdf_one_bounce", f, full)
    assert np.mean(z ** 2) < _bound(len(z)), np.mean(z ** 2)
    psa = BrdfSetup(**BINS).directions.projected_solid_angle()
    mc = ds.brdf_one_bounce.values[0, 0]
    err = ds.brdf_one_bounce_stderr.values[0, 0]
    albedo, albedo_err = (mc * psa).sum(axis=(1, 2)), summed_error(err * psa, ds.phi_o_cell_bins.values)
    assert np.all(np.abs(albedo - (f * psa).sum(axis=(1, 2))) < 3 * albedo_err)
    assert none.sum() >= 10                                 # the rim hides part of the hemisphere
    assert np.all(mc[:, none] < 0.02 * f.max(axis=(1, 2))[:, None])

@pytest.mark.parametrize("theta,phi", [(15.0, 0.0), (45.0, 30.0)])
def test_two_bounce_lobe_needs_the_stokes_vector(runs, theta, phi):
    """Two bounces: the Stokes model matches (R_s^2 + R_p^2) / 2 and the s/p average matches
    ((R_s + R_p) / 2)^2, each within Student's t; each is refuted by the other closed form."""
    for model, other in (("stokes", "average"), ("average", "stokes")):
        ds = runs[theta, phi, model]
        f, full, _ = closed_form(theta, phi, 2, model)
        z = _z(ds, "brdf_two_bounce", f, full)
        assert np.mean(z ** 2) < _bound(len(z)), (model, np.mean(z ** 2))
        g, _, _ = closed_form(theta, phi, 2, other)
        z_other = _z(ds, "brdf_two_bounce", g, full)
        assert np.mean(z_other ** 2) > 10 * _bound(len(z_other)), (model, np.mean(z_other ** 2))
