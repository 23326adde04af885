"""BRDFs of a hexagonal lattice of dips: its C6v symmetry (rotations by 60 deg, mirrors every
30 deg), which its table folds incidences by; the square lattice's C4v is not its symmetry, and
the measurement shows it (tests/test_macro_plugin.py checks the plugin's C6v fold)."""
import numpy as np
import pytest

from brdf_cells import one_per_cell, remapped
from calidea_mi.geometry import DimpleLattice
from calidea_mi.multiscale import BrdfSetup, brdf
from calidea_mi.multiscale.symmetry import apply_fold, fold_azimuth, lattice_symmetry, sector_of
from calidea_mi.multiscale.table import brdf_table, load_brdf_table, write_brdf
from student_t import mean_t_squared_bound

HEX = DimpleLattice(lattice="hexagonal")
#: nearest-neighbour directions of each lattice [deg] (DimpleLattice.lattice_vectors_um)
NEIGHBOURS = {"square": np.arange(0.0, 360.0, 90.0), "hexagonal": np.arange(0.0, 360.0, 60.0)}


@pytest.mark.parametrize("phi, folded, sign, shift", [
    (10.0, 10.0, 1, 0), (50.0, 10.0, -1, 60), (70.0, 10.0, 1, 300), (110.0, 10.0, -1, 120),
    (-20.0, 20.0, -1, 0), (30.0, 30.0, 1, 0), (90.0, 30.0, 1, 300), (200.0, 20.0, 1, 180)])
def test_fold_azimuth_c6v(phi, folded, sign, shift):
    """With a 60-deg sector, fold_azimuth is a C6v operation (phi -> sign phi + shift) landing in
    [0, 30]: a rotation by whole sectors, then the mirror at 30 deg where the rest is above it."""
    f, s, t = fold_azimuth(phi, sector_deg=60.0)
    assert (float(f), float(s), float(t)) == (folded, sign, shift)


@pytest.mark.parametrize("lattice", ["square", "hexagonal"])
def test_every_fold_maps_the_lattice_onto_itself(lattice):
    """The operation that folds any incidence is one of the lattice's own symmetries: it maps the
    nearest-neighbour directions onto themselves. The square lattice's operations do not all
    map the hexagonal lattice onto itself (rotations by 90 deg, the x = y mirror)."""
    sector = sector_of(lattice_symmetry(lattice))
    n = NEIGHBOURS[lattice]
    for phi in np.linspace(-400.0, 400.0, 163):
        _, sign, shift = fold_azimuth(phi, sector_deg=sector)
        image = np.sort(np.round(apply_fold(n, sign, shift), 9) % 360.0)
        np.testing.assert_allclose(image, n, atol=1e-9)
    wrong = [phi for phi in np.linspace(0.0, 360.0, 73)
             if not np.allclose(np.sort(np.round(apply_fold(NEIGHBOURS["hexagonal"], *fold_azimuth(phi)[1:]), 9)
                                        % 360.0), NEIGHBOURS["hexagonal"])]
    assert len(wrong) > 20


def test_hexagonal_cells_tile_a_sixth_of_the_hemisphere():
    """At 2 x 2 deg a hexagonal BRDF's polar row pools 30 azimuth bins (60 deg, one C6v sector:
    its arc at 1 deg, 1.05 deg, fits the 2-deg step; a square lattice pools 45, a quadrant);
    every cell count tiles a 60-deg sector, and from 30 deg on each bin is its own cell."""
    hexagonal = BrdfSetup(surface=HEX).directions
    square = BrdfSetup().directions
    cells = hexagonal.phi_cells()
    assert cells[0] == 30 and square.phi_cells()[0] == 45
    assert np.all(30 % cells == 0)
    assert np.all(cells[hexagonal.theta_deg > 30.0] == 1)


@pytest.fixture(scope="module")
def hexagonal_runs(jit):
    """BRDFs of the hexagonal lattice at theta_i 75 deg (where light crosses between dips, so the
    lattice shows): phi_i 10, its C6v images 50 (mirror at 30 deg) and 70 (rotation by 60), and
    its C4v image 100 (rotation by 90), which is not the lattice's."""
    smooth = dict(surface=HEX, triangles_per_cell=4000, theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=50.0)
    return {q: brdf(75.0, q, rays=2 ** 18, batches=16, seed=seed, **smooth)
            for q, seed in ((10.0, 1), (50.0, 2), (70.0, 3), (100.0, 5))}


def _z(runs, q: float, sector: float):
    """z per well-resolved outgoing cell between phi_i = 10 and phi_i = q mapped onto its grid by
    the fold of ``sector``: band-integrated (the noise is geometric: errors add linearly)."""
    ref = runs[10.0]
    f, e = remapped(ref, runs[q], q, sector)
    f, e = f.sum(axis=0), e.sum(axis=0)
    r, re = ref.brdf.values[0, 0].sum(axis=0), ref.brdf_stderr.values[0, 0].sum(axis=0)
    ok = (r > 5 * re) & (f > 5 * e) & one_per_cell(ref.phi_o_cell_bins.values, f.shape[-1])
    return (f - r)[ok] / np.hypot(re, e)[ok]


@pytest.mark.slow
def test_c6v_images_agree_and_c4v_images_do_not(hexagonal_runs):
    """The hexagonal lattice's BRDF is C6v-symmetric: its images by a mirror at 30 deg and a
    60-deg rotation agree with it within error bars, cell by cell. Its image by the square
    lattice's rotation does not (measured: mean z^2 8.0, the x = y mirror's 8.8, against 0.9
    and 1.0): folding it by C4v would be wrong."""
    for q in (50.0, 70.0):
        z = _z(hexagonal_runs, q, 60.0)
        assert z.size >= 60
        assert np.max(np.abs(z)) < 5, (q, np.max(np.abs(z)))
        assert np.mean(z ** 2) < mean_t_squared_bound(z.size, 15), (q, np.mean(z ** 2))
    z = _z(hexagonal_runs, 100.0, 90.0)
    assert np.mean(z ** 2) > 2 * mean_t_squared_bound(z.size, 15), np.mean(z ** 2)


@pytest.mark.filterwarnings("ignore:BRDF table.*rest on fewer than")      # (1024 rays: expected)
def test_hexagonal_table_is_folded_by_c6v(tmp_path, jit):
    """A hexagonal lattice's table takes incidence azimuths in [0, 30] and says C6v; its file
    reads back with its cells; an azimuth beyond 30 deg or an outgoing step that does not divide
    60 deg is refused before any work, naming the value."""
    kw = dict(rays=2 ** 10, batches=2, theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=200.0,
              surface=HEX, triangles_per_cell=2000)
    ds = brdf_table([45.0], [0.0, 30.0], **kw)
    assert ds.attrs["symmetry"] == "C6v" and ds.attrs["lattice"] == "hexagonal"
    back = load_brdf_table(write_brdf(ds, tmp_path / "hex.nc"))
    np.testing.assert_array_equal(back.brdf.values, ds.brdf.values)
    # the polar row (0-10 deg; a 30-deg bin spans 2.6 deg of arc there): 2 bins make a cell, a
    # C6v sector's 60 deg (C4v's rule would pool 3, a quadrant's 90); single bins from 10 deg on
    assert back.phi_o_cell_bins.values.tolist() == [2] + [1] * 8
    with pytest.raises(ValueError, match=r"phi_i_deg must be finite values in \[0, 30\], got 0, 45"):
        brdf_table([45.0], [0.0, 45.0], **kw)
    with pytest.raises(ValueError, match="phi_step_deg must divide 60 deg .* got 45"):
        brdf_table([45.0], [0.0], **{**kw, "phi_step_deg": 45.0})
    with pytest.raises(ValueError, match="phi_step_deg must divide 60 deg .* got 45"):     # (one incidence too)
        brdf(20.0, 10.0, **{**kw, "phi_step_deg": 45.0})
    flat = brdf(20.0, 10.0, rays=2 ** 8, batches=2, flat=True, theta_step_deg=30.0, phi_step_deg=20.0,
                bin_width_nm=200.0)                          # (a flat sample has no lobe to fold)
    assert flat.attrs["lattice"] == "none"
    load_brdf_table(write_brdf(flat, tmp_path / "flat.nc"))
    square = brdf_table([45.0], [0.0, 30.0], **{**kw, "surface": DimpleLattice(), "phi_step_deg": 90.0})
    assert square.attrs["symmetry"] == "C4v" and square.attrs["lattice"] == "square"
    # a file that says hexagonal but C4v, or C6v with 4 azimuth bins (90 deg each), is refused
    for bad, words in ((ds.assign_attrs(symmetry="C4v"), "says lattice 'hexagonal' but symmetry 'C4v'"),
                       (square.assign_attrs(symmetry="C6v", lattice="hexagonal").sel(phi_i_deg=[0.0]),
                        "has 4 azimuth bins: a C6v file needs a multiple of 6")):
        with pytest.raises(ValueError, match=words):
            write_brdf(bad, tmp_path / "bad.nc")


def test_cli_brdf_measures_another_lattice_and_refuses_bad_geometry(tmp_path, jit, capsys):
    """``calidea brdf --lattice hexagonal --period-um 120 --radius-um 40``: the file is that
    lattice's (C6v, its period and radius, the flat share of its cell); an azimuth beyond its
    [0, 30] domain is refused with the folded one to measure; bad geometry flags get one line
    naming the flag, before any work."""
    from calidea_mi.cli import main
    out = tmp_path / "h.nc"
    fast = ["--theta-step", "15", "--phi-step", "30", "--bin-nm", "100", "--rays", "4096", "--batches", "2",
            "--triangles", "2000", "--quiet", "--no-plot"]
    geometry = ["--lattice", "hexagonal", "--period-um", "120", "--radius-um", "40"]
    assert main(["brdf", "--incidence", "20", "--azimuth", "25", "--out", str(out)] + fast + geometry) == 0
    ds = load_brdf_table(out)
    assert ds.attrs["symmetry"] == "C6v" and ds.attrs["lattice"] == "hexagonal"
    assert (ds.attrs["period_um"], ds.attrs["radius_um"]) == (120.0, 40.0)
    # the flat share is the hexagonal cell's, sqrt(3)/2 a^2, less the dip (up to the rim polygon)
    assert 1 - np.pi * 40.0 ** 2 / (np.sqrt(3) / 2 * 120.0 ** 2) < float(ds.flat_share) < 0.85
    capsys.readouterr()
    cases = ((["--azimuth", "40"] + geometry, "--azimuth", "[0, 30]", "measure 20 instead"),
             (["--azimuth", "40"], None, None, None),                   # (square: within [0, 45])
             (["--period-um", "abc"], "--period-um", "must be a number", None),
             (["--radius-um", "70", "--period-um", "120"], "--radius-um", "70", None),
             (["--preset", "paper", "--lattice", "hexagonal"], "--preset paper", "--lattice", None),
             (["--flat", "--lattice", "hexagonal"], "--flat", "drop --lattice", None),
             (geometry + ["--phi-step", "45"], "--phi-step", "must divide 60 deg", None),
             (["--depth-um", "50"], "--depth-um", "(0, --radius-um = 44]", None))
    for k, (argv, flag, words, folded) in enumerate(cases):
        target = tmp_path / f"x{k}.nc"
        rc = main(["brdf", "--incidence", "20", "--out", str(target)]
                  + (fast if "--preset" not in argv else fast[:-4] + fast[-2:]) + argv)
        err = capsys.readouterr().err.strip()
        if flag is None:
            assert rc == 0 and target.exists(), err
            continue
        assert rc == 2 and len(err.splitlines()) == 1 and flag in err and words in err, err
        assert folded is None or folded in err, err
        assert not target.exists()
