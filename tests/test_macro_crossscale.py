"""The two scales agree: a flat patch carrying the macro-scale BSDF (the BRDF table of the dimpled
surface), measured through Mitsuba in the spectrometer's setup (5-cm detector at 10 cm, the
reciprocal engine), reproduces the forward engine's spectrum of the dimpled surface itself."""
from pathlib import Path

import numpy as np
import xarray as xr

TABLE = Path(__file__).resolve().parents[1] / "scenes" / "shield_brdf.nc"


def _table_noise(incidence_deg, detector_half_angle_deg):
    """Standard error of the table's tabulated lobe integrated over the detector's cone (the
    macro spectrum inherits it): sqrt(sum over the bins in the cone of (stderr x psa)^2)."""
    from calidea_mi.plugins.brdf_file import projected_solid_angle
    ds = xr.load_dataset(TABLE)
    se = ds.brdf_stderr.sel(theta_i_deg=incidence_deg, phi_i_deg=0.0).values.astype(np.float64)
    psa = projected_solid_angle(ds.theta_o_edge_deg.values, ds.phi_o_edge_deg.values)
    to, po = np.radians(np.meshgrid(ds.theta_o_deg.values, ds.phi_o_deg.values, indexing="ij"))
    t = np.radians(incidence_deg)
    spec = np.array([np.sin(t) * np.cos(np.pi), 0.0, np.cos(t)])     # specular of phi_i = 0
    d = np.stack([np.sin(to) * np.cos(po), np.sin(to) * np.sin(po), np.cos(to)], axis=-1)
    inside = np.degrees(np.arccos(np.clip(d @ spec, -1, 1))) < detector_half_angle_deg
    return np.sqrt(np.sum((se * psa * inside) ** 2, axis=(1, 2)))


def test_flat_patch_with_the_macro_bsdf_reproduces_the_forward_engines_spectrum():
    """At the table's 20-deg node (source azimuth 180, folded to 0 by C4v), 20-nm bins: the
    reciprocal measurement of the macro patch equals the forward engine's spectrum of the lattice
    (illumination "cell", as the table was measured) within 4 combined standard errors (both
    measurements and the table's own Monte Carlo error) plus 1.5 % for the table's 5 x 10 deg
    bins cut by the detector's edge. Measured: |pull| <= 3.4 with the measurements' errors alone."""
    import mitsuba as mi
    from calidea_mi.spectrometer.measure import measure
    from calidea_mi.spectrometer.reciprocal import reciprocal_spectrum
    from calidea_mi.spectrometer.setup import paper_setup
    from calidea_mi.variants import use_variant
    source, detector = paper_setup(20.0, bin_width_nm=20.0)
    with use_variant("llvm_ad_spectral"):
        patch = {"patch": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(5e3),
                           "bsdf": {"type": "dimpled_multilayer", "filename": str(TABLE)}}}
        macro = reciprocal_spectrum(patch, source, detector, spp=2 ** 12, batches=4, variant="llvm_ad_spectral")
    micro = measure(20.0, engine="forward", rays=2 ** 15, batches=4, triangles_per_cell=2000,
                    bin_width_nm=20.0, illumination="cell")
    np.testing.assert_allclose(macro.wavelength_nm, micro.wavelength_nm)
    half_angle = np.degrees(np.arctan(detector.aperture_um / 2 / detector.distance_um))
    sigma = np.sqrt(macro.stderr ** 2 + micro.stderr ** 2 + _table_noise(20.0, half_angle) ** 2)
    diff = np.abs(macro.values - micro.values)
    assert np.all(diff < 4 * sigma + 0.015 * micro.values), np.c_[macro.wavelength_nm, macro.values, micro.values, sigma]
    # and the spectrum is the paper's: a Bragg peak near 520 nm at 20 deg, > 0.25
    assert 480 < micro.wavelength_nm[np.argmax(micro.values)] < 560 and micro.values.max() > 0.25
