"""The spectral BRDF of the dimpled surface for one incidence (:func:`brdf`), measured by the
forward engine on the infinite lattice with a :class:`~.goniometer.Goniometer`.

A wide collimated beam (``illumination="cell"``: rays uniform over one cell of the infinite
lattice) arrives from (theta_i, phi_i); every escaping ray lands in an outgoing-direction bin
with its spectrum (the paper's tree of rays: dips, multiple bounces, light re-emerging from the
substrate). Per unit incident power, the power in bin B is the integral of f cos(theta_o) over
B, so the bin's mean BRDF is that power over the bin's projected solid angle [1/sr]. The flat
ground's mirror reflection is a Dirac lobe: it is not tabulated but kept exact,
``delta_weight = flat_share x R_stack(theta_i, lambda)`` (unpolarized): every part of the flat
ground is lit and seen (the dips lie below it, so nothing shadows it), and the share is the
mesh's own (the flat triangles' area over the cell's). The Monte Carlo's estimate of the same
lobe (the goniometer's delta bin) is kept as ``delta_weight_mc``: it checks the bookkeeping.

The result is one incidence of the BRDF file (docs/brdf.rst): see
:mod:`calidea_mi.multiscale.table` for the file and the table over incidence.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..geometry.mesh import MEASURE_TRIANGLES_PER_CELL
from ..validate import boolean, finite_number, one_of, ray_count, whole_number
from ..variants import POLARIZATIONS
from .goniometer import FLAT_TOLERANCE_UM, Goniometer, HemisphereBins
from .symmetry import lattice_symmetry, sector_of

__all__ = ["brdf", "BrdfSetup", "FORMAT", "COMPONENTS", "METHODS"]

FORMAT = "calidea_mi.brdf/1"
#: per-bounce parts of the tabulated lobe (optional variables ``brdf_<component>``)
COMPONENTS = ("one_bounce", "two_bounce", "three_plus")
#: how a BRDF is measured (``BrdfSetup.method``)
METHODS = ("monte_carlo", "analytic", "hybrid")
_QUADRATURE = ("quadrature error estimate on a bin's finest grid: the larger of |midpoint rule - corner rule| and "
               "a third of the midpoint rule's change from half the cells, raised to the bin's largest relative one "
               "over its wavelengths (Duffy's at the retro-reflection: the changes from half its squares along "
               "each axis)")
#: what a file's ``*_stderr`` variables are, per method (its ``error`` attribute)
ERRORS = {"monte_carlo": "standard error over the independent batches", "analytic": _QUADRATURE,
          "hybrid": "the closed form's air light: " + _QUADRATURE + "; added in quadrature to the substrate "
                    "light's standard error over the independent batches of the Monte Carlo"}


#: shallower dips are refused (10 x the goniometer's FLAT_TOLERANCE_UM; a tester: dips 0.03 um
#: deep lost their light into the delta bin, and the closed form gave their lobe 0 +- 0 at
#: normal incidence)
MIN_DIP_DEPTH_UM = 0.5
#: a file's coordinate along ``theta_o_deg``: how many azimuth bins make one cell of each row
#: (:meth:`~.goniometer.HemisphereBins.phi_cells`; a bin's value is its cell's mean); files
#: before it: 1 everywhere
CELLS = "phi_o_cell_bins"
#: the dims of a file's ``paths`` (detected paths of each outgoing bin's cell: Monte Carlo and hybrid files)
PATHS_DIMS = ("theta_i_deg", "phi_i_deg", "theta_o_deg", "phi_o_deg")
#: a Monte Carlo bin's error bar from fewer detected paths than this is unreliable (the batches'
#: spread of a few hits: it can be far too small, or zero); :func:`check_paths` warns of strong
#: bins that rest on fewer
MIN_PATHS = 10
#: the bins :func:`check_paths` looks at: above this share of the lobe's peak (the issue's
#: accuracy target is set on them)
STRONG_SHARE = 0.01
#: ... where one Monte Carlo path moves the bin's f by more than this share of it
ONE_PATH_SHARE = 0.01


@dataclass(frozen=True)
class BrdfSetup:
    """What a BRDF measurement depends on besides the incidence (checked; see :func:`brdf`).

    Attributes
    ----------
    stack : Stack (default the paper's), surface : DimpleLattice (default the paper's; one cell,
        no corrugation), flat : measure the flat stack instead (a pure delta lobe).
    triangles_per_cell, preset : the cell's mesh (default 20000 triangles; ``"paper"``: 352).
    normals : {"geometric", "shading"} or None
        Facet normals (exact mirrors: reciprocal, but a faceted cell's lobe is a set of spikes)
        or interpolated exact normals (a smooth lobe); default shading, geometric for a preset.
    theta_step_deg, phi_step_deg : outgoing bin widths [deg] (theta's must divide 90; phi's the
        lattice symmetry's sector, 90 or 60 deg, or be 360).
    wavelength_min_nm, wavelength_max_nm, bin_width_nm : wavelength bins [nm].
    polarization : {"stokes", "average"} the engine's model (the light is unpolarized).
    method : {"monte_carlo", "analytic", "hybrid"}
        The forward engine on the mesh (default), the dips' closed form
        (:mod:`~calidea_mi.multiscale.analytic`: exact spherical caps, no noise; only where no
        light comes back out of the substrate: an absorbing one, or ``transmission=False``), or
        for a lossless substrate the closed form plus the engine's Monte Carlo of the light that
        went through the substrate (:mod:`~calidea_mi.multiscale.hybrid`).
    """

    stack: object = None
    surface: object = None
    flat: bool = False
    triangles_per_cell: int = MEASURE_TRIANGLES_PER_CELL
    preset: str | None = None
    normals: str | None = None
    theta_step_deg: float = 2.0
    phi_step_deg: float = 2.0
    wavelength_min_nm: float = 380.0
    wavelength_max_nm: float = 780.0
    bin_width_nm: float = 5.0
    polarization: str = "stokes"
    method: str = "monte_carlo"

    def __post_init__(self):
        from ..geometry import DimpleLattice
        from ..optics import Stack
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen dataclass
        put("stack", Stack.paper() if self.stack is None else self.stack)
        if not isinstance(self.stack, Stack):
            raise TypeError(f"stack must be a Stack, got {type(self.stack).__name__}")
        put("surface", DimpleLattice.paper() if self.surface is None else self.surface)
        if not isinstance(self.surface, DimpleLattice):
            raise TypeError(f"surface must be a DimpleLattice, got {type(self.surface).__name__}")
        if not isinstance(self.flat, bool):
            raise TypeError(f"flat must be True or False, got {self.flat!r}")
        if self.preset is not None:
            from ..geometry.mesh import PRESETS
            one_of("preset", self.preset, sorted(PRESETS))
        if self.surface.corrugation is not None or self.surface.n_cells != 1:
            raise ValueError("the BRDF needs one periodic cell with a flat ground (no corrugation_um, cells=(1, 1))")
        if not self.flat and self.surface.dip_depth_um < MIN_DIP_DEPTH_UM:
            raise ValueError(f"dips {self.surface.dip_depth_um:g} um deep (depth_um, or radius_um for hemispheres) "
                             f"are too shallow for the BRDF (at least {MIN_DIP_DEPTH_UM:g} um): the goniometer "
                             f"takes the light leaving within {FLAT_TOLERANCE_UM:g} um of the ground along the "
                             f"mirror direction for the flat ground's, and the closed form's grid misses so narrow "
                             f"a lobe; measure flat=True")
        from ..geometry.mesh import min_triangles_per_cell
        put("triangles_per_cell", whole_number("triangles_per_cell", self.triangles_per_cell,
                                               min_triangles_per_cell(self.surface.lattice)))
        self._check_mesh()
        HemisphereBins(self.theta_step_deg, self.phi_step_deg)          # checks the steps
        sector_deg = sector_of(self.symmetry)
        bins_per_sector = sector_deg / self.phi_step_deg
        if (not self.flat and abs(bins_per_sector - round(bins_per_sector)) > 1e-6      # (flat: no lobe to fold)
                and abs(self.phi_step_deg - 360.0) > 1e-9):
            raise ValueError(f"phi_step_deg must divide {sector_deg:g} deg ({self.symmetry}, which the plugin folds "
                             f"incidences by, then maps the outgoing bins onto bins) or be 360, got "
                             f"{self.phi_step_deg!r}")
        finite_number("bin_width_nm", self.bin_width_nm, 0.0, strict_min=True)
        lo = finite_number("wavelength_min_nm", self.wavelength_min_nm, 0.0, strict_min=True)
        finite_number("wavelength_max_nm", self.wavelength_max_nm, lo, strict_min=True)
        one_of("polarization", self.polarization, POLARIZATIONS)
        one_of("method", self.method, METHODS)
        if self.normals is not None:
            one_of("normals", self.normals, ("geometric", "shading"))

    def _check_mesh(self) -> None:
        """Refuse a mesh setting that would be ignored: a count with a preset (which fixes the
        mesh), a preset or count with a flat sample (which has none). (A count equal to the
        default cannot be told from none: the store's id keeps the field either way.)"""
        count = self.triangles_per_cell != MEASURE_TRIANGLES_PER_CELL
        if self.flat and (self.preset is not None or count):
            given = f"preset={self.preset!r}" if self.preset is not None else f"triangles_per_cell={self.triangles_per_cell}"
            raise ValueError(f"{given}: a flat sample has no mesh (drop it, or drop flat=True to measure the dips)")
        if self.preset is not None and count:
            raise ValueError(f"preset={self.preset!r} fixes the mesh: drop triangles_per_cell={self.triangles_per_cell}")

    @property
    def symmetry(self) -> str:
        """The lattice's point group, which a table folds its incidences by (C4v, C6v; a flat
        sample has no lattice: C4v, the file's default)."""
        return "C4v" if self.flat else lattice_symmetry(self.surface.lattice)

    @property
    def directions(self) -> HemisphereBins:
        """The outgoing bins, their cells tiling the symmetry's sector."""
        return HemisphereBins(self.theta_step_deg, self.phi_step_deg, sector_of(self.symmetry))

    def spectral_bins(self):
        from ..spectral import SpectralBins
        return SpectralBins.uniform(self.wavelength_min_nm, self.wavelength_max_nm, self.bin_width_nm)

    def nodes_per_bin(self) -> int:
        """The wavelength nodes each bin is averaged on (the forward engine's rule for the
        bins and the stack: :func:`~calidea_mi.spectrometer.forward.nodes_per_bin`)."""
        from ..spectrometer.forward import nodes_per_bin
        return nodes_per_bin(self.spectral_bins(), [self.stack])

    @property
    def mesh_normals(self) -> str:
        """The mesh's normals as used: ``normals``, else shading, geometric for a preset."""
        return self.normals or ("geometric" if self.preset else "shading")

    def sample(self):
        """(ForwardSample, flat share of the cell, triangles per cell) in the active JIT variant."""
        from ..spectrometer.sample import ForwardSample
        if self.flat:
            return ForwardSample.flat(self.stack), 1.0, 2
        from ..geometry import build_mesh
        from ..geometry.mesh import FLAT, mesh_info
        kw = {"preset": self.preset} if self.preset else {"triangles_per_cell": self.triangles_per_cell}
        smooth = self.mesh_normals == "shading"
        sample = ForwardSample.from_lattice(self.surface, self.stack, smooth_normals=smooth, **kw)
        mesh = build_mesh(self.surface, smooth_normals=smooth, **kw)
        part = mesh_info(mesh)["face_part"]
        share = float(mesh.area_faces[part == FLAT].sum() / self.surface.periodic_cell().area_um2)
        return sample, share, int(len(mesh.faces))


#: the longest path a BRDF follows unless told, by every method (the engine's own default, 16,
#: cut 1.3e-4 of the power at 390-400 nm on the paper's dips, 3.7 errors of the albedo at 2^18
#: rays, 15 deg, and the closed form's 16 missed 3 % of the three-bounce-and-more lobe at normal
#: incidence, 3 of its errors; 24 still cut 1.9e-5 at 382.5 nm with the transmitted light off,
#: at 3 errors; 32 cuts 3e-6, for no measurable time at 2^20 rays, the closed form's table 4.4
#: min as at 16)
MAX_BOUNCES = 32


def with_defaults(setup, options: dict) -> dict:
    """``options`` with the BRDF's own defaults for the engine and the closed form
    (``max_bounces``: MAX_BOUNCES) where they are not given."""
    if "max_bounces" in options:
        return dict(options)
    return dict(options, max_bounces=MAX_BOUNCES)


def setup_with(setup, options: dict) -> BrdfSetup:
    """``setup`` (a :class:`BrdfSetup`, or None: the default) with the BrdfSetup fields found in
    ``options`` applied; those are removed from ``options`` (the rest go to the engine)."""
    import dataclasses
    if setup is not None and not isinstance(setup, BrdfSetup):
        raise TypeError(f"setup must be a BrdfSetup, got {type(setup).__name__}")
    names = {f.name for f in dataclasses.fields(BrdfSetup)}
    fields = {k: options.pop(k) for k in list(options) if k in names}
    return BrdfSetup(**fields) if setup is None else dataclasses.replace(setup, **fields)


def brdf(incidence_deg: float = 15.0, azimuth_deg: float = 0.0, *, rays: int = 2 ** 20, batches: int = 8,
         seed: int = 0, setup: BrdfSetup | None = None, components: bool = True, progress: bool = False,
         **options):
    """The spectral BRDF of the dimpled surface (or the flat stack) for one incidence.

    Parameters
    ----------
    incidence_deg, azimuth_deg : float
        Direction towards the light [deg]: polar angle in [0, 90), azimuth from +x.
    rays, batches, seed : int
        Source rays over the cell, in ``batches`` independent batches (the error bars); not
        used by ``method="analytic"`` (its error bars estimate the quadrature's error).
    setup : BrdfSetup, optional
        Stack, surface, mesh, direction and wavelength bins, polarization model. Or give its
        fields as keywords (``preset="paper"``, ``theta_step_deg=10``, ``flat=True``, ...).
    components : bool
        Also return ``brdf_one_bounce`` / ``brdf_two_bounce`` / ``brdf_three_plus``.
    **options
        BrdfSetup fields, else forward-engine options (``max_bounces``, ``collapse``, ...).

    Returns
    -------
    xarray.Dataset
        The BRDF file's variables (docs/brdf.rst) with length-1 ``theta_i_deg`` and
        ``phi_i_deg``; by Monte Carlo also ``delta_weight_mc`` (+ stderr), its estimate of the
        flat specular share, and the forward engine's ledger in the attributes; by Monte Carlo
        and hybrid ``paths``, the detected paths behind each outgoing bin's value (its cell's:
        every bin holds its cell's mean, ``phi_o_cell_bins``), and the attribute
        ``few_path_bins``, how many bins :func:`check_paths` warned of.
    """
    setup = setup_with(setup, options)
    options = with_defaults(setup, options)
    theta = finite_number("incidence_deg", incidence_deg, 0.0, 90.0, strict_max=True)
    phi = finite_number("azimuth_deg", azimuth_deg)
    batches = whole_number("batches", batches, 2)          # the error bars need two batches
    rays = ray_count("rays", rays, batches, batches=batches)
    seed = whole_number("seed", seed, 0)
    components = boolean("components", components)
    if setup.method == "analytic":
        from .analytic import analytic_brdf
        return analytic_brdf(theta, phi, setup, components, options)
    if setup.method == "hybrid":
        from .hybrid import hybrid_brdf
        return hybrid_brdf(theta, phi, rays, batches, seed, setup, components, progress, options)
    _check_engine_options(options)
    check_memory(setup, batches, options.get("wavelengths_per_bin"))
    from ..variants import require_jit_variant, use_variant
    with use_variant(require_jit_variant()):
        return _measure(theta, phi, rays, batches, seed, setup, components, progress, options)


def check_memory(setup: BrdfSetup, batches: int, per_bin: int | None = None) -> None:
    """Refuse, before any work, a measurement whose per-batch spectra (4 components x
    direction bins x wavelength nodes, float64) would not fit in 80 % of this machine's memory.
    Measured peaks (2^14 rays, 8 batches, 5 nm): 0.8 GiB at 2-deg bins, 2.3 GiB at 1 deg; the
    estimate, one copy x (batches / 2 + 2), is above both (0.9 and 4.0 GiB)."""
    from .. import resources
    n_dir = len(setup.directions) + 1                    # + the goniometer's "missed" bin
    n_nodes = len(setup.spectral_bins()) * (per_bin or setup.nodes_per_bin())   # the engine's Gauss-Legendre nodes
    need = 8.0 * 4 * n_dir * n_nodes * (batches / 2 + 2)
    have = resources.physical_memory_bytes()
    if need > 0.8 * have:
        raise ValueError(f"theta_step_deg {setup.theta_step_deg:g} and phi_step_deg {setup.phi_step_deg:g} with "
                         f"bin_width_nm {setup.bin_width_nm:g} give {n_dir} outgoing bins x {n_nodes} wavelength "
                         f"nodes: the per-batch spectra need ~{need / 2 ** 30:.1f} GiB of this machine's "
                         f"{have / 2 ** 30:.0f} GiB; use coarser steps, wider bins or fewer batches")


#: forward-engine options the measurement sets itself
_FIXED_OPTIONS = ("sample", "source", "detector", "directions", "illumination", "polarization", "progress", "paths",
                  "entry_density")


def _check_engine_options(options: dict) -> None:
    """Refuse, before any work, keywords that are neither BrdfSetup fields nor options of the
    forward engine (or that the measurement fixes itself), naming them and what is allowed, and
    values the engine would refuse."""
    import dataclasses

    from ..spectrometer.forward import check_engine_options, engine_options
    allowed = engine_options(fixed=_FIXED_OPTIONS)
    bad = [k for k in options if k not in allowed]
    if bad:
        fields = ", ".join(f.name for f in dataclasses.fields(BrdfSetup))
        raise TypeError(f"unknown or fixed option {bad[0]!r}: give BrdfSetup fields ({fields}) or forward-engine "
                        f"options ({', '.join(allowed)})")
    check_engine_options(options)                        # (their values: before a table's store)


def engine_for(theta, phi, setup: BrdfSetup, options: dict, progress: bool = False) -> tuple:
    """(the forward engine measuring ``setup``'s BRDF at one incidence, the mesh's flat share,
    triangles per cell): a
    wide beam over one cell (``illumination="cell"``) into a goniometer of ``setup``'s
    outgoing bins; ``options`` go to the engine. In the active JIT variant."""
    from ..spectrometer.forward import ForwardEngine
    from ..spectrometer.setup import Detector, Source
    sample, share, triangles = setup.sample()
    source = Source(incidence_deg=theta, azimuth_deg=phi, polarization="unpolarized")
    a = source.axis
    gonio = Goniometer(setup.directions, (-a[0], -a[1], a[2]), flat_z_um=0.0)
    engine = ForwardEngine(sample, source, Detector(bins=setup.spectral_bins()), directions=gonio,
                           illumination="cell", polarization=setup.polarization, progress=progress, **options)
    return engine, share, triangles


def _measure(theta, phi, rays, batches, seed, setup: BrdfSetup, components, progress, options):
    from ..spectrometer.forward import bin_mean_reflectance
    from ..spectrometer.spectrum import merge_batches
    t0 = time.perf_counter()
    engine, share, triangles = engine_for(theta, phi, setup, options, progress)
    run = engine.run_binned(rays, batches, seed, progress=progress)
    R = bin_mean_reflectance(setup.stack, setup.spectral_bins(), theta, engine.per_bin)
    lobes, albedo_stderr = lobes_of_run(run, setup, components)
    paths, effective = paths_of_run(run, setup)
    lobes = floor_by_paths(lobes, effective)
    few = check_paths(lobes["brdf"][0], lobes["brdf"][0], effective, setup.directions, theta, phi, run.rays)
    if not setup.flat and not np.any(np.asarray(effective) > 0):
        import warnings
        from ..spectrometer.forward import AccuracyWarning
        warnings.warn(no_paths_message(f"BRDF at incidence ({theta:g}, {phi:g}) deg:", run.rays), AccuracyWarning,
                      stacklevel=3)
    delta_mc = merge_batches(np.asarray(run.totals, dtype=np.float64)[:, 0, -1])
    ds = one_incidence(setup, theta, phi, lobes, share * R, share, albedo_stderr, options,
                       {"delta_weight_mc": delta_mc[0], "delta_weight_mc_stderr": delta_mc[1]}, paths)
    ds.attrs.update(triangles_per_cell=triangles, rays_per_incidence=int(run.rays), seed=int(seed),
                    few_path_bins=few, wall_s=round(time.perf_counter() - t0, 3), **_ledger_attrs(run))
    return ds


def _ledger_attrs(run) -> dict:
    """The power ledger's shares (of the traced source power: the rays' weights) as
    ``ledger_<fate>`` attributes. The ledger books each ray's band-mean intensity, the one its
    collapse test uses: exact for one reflection, the product of band means for more, so it
    is not the spectral albedo (15 deg, 50-nm bins: detected 0.099 against 0.107)."""
    n = max(run.rays, 1)
    power = run.ledger.source_power(n)
    out = {f"ledger_{k}": float(v) / power for k, v in run.ledger.flux.items()}
    out["ledger_unaccounted"] = float(run.ledger.unaccounted(n))
    out["partial"] = int(bool(run.partial))
    return out


def lobes_of_run(run, setup: BrdfSetup, components: bool) -> tuple:
    """(``{"brdf": (mean, stderr), "brdf_<component>": ...}`` (n_wl, n_t, n_p), the albedo's
    standard error (n_wl)) of a :class:`~calidea_mi.spectrometer.forward.BinnedRun`: each
    batch's bins pooled into their cells (:meth:`~.goniometer.HemisphereBins.pooled`), then
    the batches merged (:func:`~calidea_mi.spectrometer.spectrum.merge_batches`)."""
    from ..spectrometer.spectrum import merge_batches
    dirs = setup.directions
    tot = np.asarray(run.totals, dtype=np.float64)                        # (B, 4, n_dir + 1, n_wl)
    B, n_wl = tot.shape[0], tot.shape[-1]
    lobe = tot[:, :, :-1].reshape(B, 4, dirs.n_theta, dirs.n_phi, n_wl).transpose(0, 1, 4, 2, 3)
    f = lobe / dirs.projected_solid_angle()                               # (B, 4, n_wl, n_t, n_p)
    dirs.pooled(f, out=f)
    names = ["brdf"] + [f"brdf_{c}" for c in COMPONENTS] * bool(components)
    return ({name: merge_batches(f[:, c]) for c, name in enumerate(names)},
            merge_batches(lobe[:, 0].sum(axis=(2, 3)))[1])


def paths_of_run(run, setup: BrdfSetup) -> tuple:
    """(the detected paths behind each outgoing bin's estimate over all the run's batches:
    those of its cell (:meth:`~.goniometer.HemisphereBins.phi_cells`), their effective number
    by weight (:func:`~calidea_mi.spectrometer.forward.effective_paths`)), each (n_t, n_p), the
    delta bin left out."""
    from ..spectrometer.forward import effective_paths
    dirs = setup.directions
    shape = (dirs.n_theta, dirs.n_phi)
    paths = np.asarray(run.paths, dtype=np.int64).sum(axis=0)[:-1].reshape(shape)
    weights = np.asarray(run.path_weights, dtype=np.float64).sum(axis=0)[:, :-1].reshape((2,) + shape)
    return dirs.pooled(paths, total=True), effective_paths(dirs.pooled(weights, total=True))


def floor_by_paths(lobes: dict, effective) -> dict:
    """``lobes`` (name -> (mean, stderr), (n_wl, n_t, n_p)) with every bin's error bar at least
    one of its paths' share of its mean, |mean| / n (``effective`` (n_t, n_p) paths by weight;
    none: unchanged). A few paths spread over quasi-random batches can land alike in each (a
    tester: 3 in each of 8 batches gave 0.00254 +- 4.5e-6 where the truth is 0.00279, z = 55):
    the batches' spread then says nothing, and no estimate from n paths is known better than
    one of them. The floor is below the spread where that is honest (1/n against ~1/sqrt(n))."""
    n = np.asarray(effective, dtype=np.float64)[None]
    share = np.where(n > 0, 1.0 / np.maximum(n, 1e-300), 0.0)
    return {name: (mean, np.maximum(err, np.abs(mean) * share).astype(np.asarray(err).dtype))
            for name, (mean, err) in lobes.items()}


def check_paths(f, mc_f, paths, dirs, theta, phi, rays) -> int:
    """Warn (AccuracyWarning) of the (wavelength, direction) bins above ``STRONG_SHARE`` of the
    lobe's peak whose Monte Carlo part rests on fewer than ``MIN_PATHS`` paths while one such
    path moves the bin's f by more than ``ONE_PATH_SHARE``: their error bars are unreliable (a
    few hits' spread; in a hybrid, also a substrate part 0 +- 0 where no path was seen: a Monte
    Carlo bin without paths has f = 0 and cannot be judged here). ``f`` the lobe, ``mc_f`` its
    Monte Carlo part (n_wl, n_t, n_p), ``paths`` (n_t, n_p) the effective numbers of paths of
    each bin's cell (by weight: ten paths of which one outweighs the rest count about one),
    ``dirs`` the :class:`~.goniometer.HemisphereBins`. One path's f is the bin's own mean over
    its paths, or where its cell saw none the run's mean path spread over the cell. A run that
    saw no path at all is not warned of here (the hybrid's pilot warns of it). Returns how
    many bins."""
    f, mc_f, paths = (np.asarray(a, dtype=np.float64) for a in (f, mc_f, paths))
    cells = dirs.phi_cells()[:, None]
    cell_psa = dirs.projected_solid_angle() * cells
    peak = np.nanmax(f) if f.size else 0.0
    total = (paths / cells).sum()                                          # each cell once
    if not peak > 0 or total == 0:
        return 0
    mean_path = (mc_f * cell_psa / cells).sum(axis=(1, 2)) / total         # (n_wl) power of a mean path
    one = np.where(paths > 0, mc_f / np.maximum(paths, 1), mean_path[:, None, None] / cell_psa)
    few = (f > STRONG_SHARE * peak) & (paths < MIN_PATHS) & (one > ONE_PATH_SHARE * f)
    n = int(np.count_nonzero(few))
    if n:
        import warnings
        from ..spectrometer.forward import AccuracyWarning
        warnings.warn(few_paths_message(f"BRDF at incidence ({theta:g}, {phi:g}) deg: {n}", rays), AccuracyWarning,
                      stacklevel=4)
    return n


def relative_errors(ds, strong=None) -> np.ndarray:
    """The error bar / f of a BRDF file's (wavelength, direction) bins above ``STRONG_SHARE`` of
    their own incidence's peak (``strong``: :func:`strong_bins`, if the caller has it), the bins
    the issue's accuracy target is set on (1-D; empty for a lobe that is 0 everywhere, a flat
    sample's)."""
    dims = ("theta_i_deg", "phi_i_deg", "wavelength_nm", "theta_o_deg", "phi_o_deg")
    f, e = (ds[v].transpose(*dims).values for v in ("brdf", "brdf_stderr"))   # (as stored: a 2-deg table is GBs)
    strong = strong_bins(ds) if strong is None else strong
    return e[strong].astype(np.float64) / f[strong]


def empty_lobe_text(ds) -> str:
    """Why a BRDF file's tabulated lobe is 0 everywhere: a flat sample's (the delta lobe only),
    a Monte Carlo that saw no path (too few rays: said so, not passed off as flat), or a lobe
    that is dark."""
    if ds.attrs.get("sample") == "flat":
        return "the tabulated lobe is 0 everywhere (a flat sample's delta lobe only)"
    if "paths" in ds.variables and not int(ds["paths"].sum()):
        return (f"the tabulated lobe is 0 everywhere: no Monte Carlo path was seen in "
                f"{ds.attrs.get('rays_per_incidence')} rays per incidence (too few rays, not a dark lobe)")
    return "the tabulated lobe is 0 everywhere"


def strong_bins(ds) -> np.ndarray:
    """(theta_i, phi_i, wavelength, theta_o, phi_o) bool: f above ``STRONG_SHARE`` of its
    incidence's peak."""
    f = ds["brdf"].transpose("theta_i_deg", "phi_i_deg", "wavelength_nm", "theta_o_deg", "phi_o_deg").values
    return f > STRONG_SHARE * np.max(f, axis=(2, 3, 4), keepdims=True)


#: the words of :func:`check_paths`' warning a table filters out of its points (it warns once,
#: for all of them: :func:`~calidea_mi.multiscale.table.brdf_table`)
FEW_PATHS = "rest on fewer than"
#: the words of the warning that a dimpled sample's run saw no path at all (a table says it once)
NO_PATHS = "left the dips into a direction bin"


def no_paths_message(what: str, rays: int) -> str:
    """The warning of a Monte Carlo lobe that saw no path, of one incidence or a table's
    (``what``: where)."""
    return (f"{what} none of the {rays} rays {NO_PATHS}, so the tabulated lobe is 0 for want of rays, not "
            f"because it is dark; use more rays")


def few_paths_message(what: str, rays: int) -> str:
    """The warning of bins on too few paths, of one incidence or a table (``what``: where, and
    how many bins)."""
    return (f"{what} (wavelength, direction) bins above {STRONG_SHARE:.0%} of the peak {FEW_PATHS} {MIN_PATHS} "
            f"Monte Carlo paths, one of which moves them by more than {ONE_PATH_SHARE:.0%}: their error bars "
            f"are unreliable (the file's 'paths' says which bins); use more rays than {rays}")


def one_incidence(setup: BrdfSetup, theta, phi, lobes: dict, delta, share, albedo_stderr, options: dict,
                  extra=None, paths=None):
    """The BRDF file's Dataset of one incidence, whatever measured it: ``lobes`` name -> (mean,
    error) arrays (n_wl, n_t, n_p) (``brdf`` and optionally its components), ``delta`` the
    mirror lobe's weight (n_wl), ``albedo = delta + sum(brdf x projected solid angle)`` with
    ``albedo_stderr``; ``options`` the engine options it was measured with; ``extra``
    per-wavelength variables (n_wl) of the method; ``paths`` (n_t, n_p) a Monte Carlo's
    detected paths of each outgoing bin's cell (:func:`paths_of_run`)."""
    import xarray as xr
    dims5 = ("theta_i_deg", "phi_i_deg", "wavelength_nm", "theta_o_deg", "phi_o_deg")
    dims3 = dims5[:3]
    data = {}
    for name, (mean, err) in lobes.items():
        data[name] = (dims5, np.asarray(mean)[None, None].astype(np.float32))
        data[name + "_stderr"] = (dims5, np.asarray(err)[None, None].astype(np.float32))
    delta = np.asarray(delta, dtype=np.float64)
    albedo = delta + (np.asarray(lobes["brdf"][0]) * setup.directions.projected_solid_angle()).sum(axis=(1, 2))
    data["delta_weight"] = (dims3, delta[None, None])
    data["albedo"] = (dims3, albedo[None, None])
    data["albedo_stderr"] = (dims3, np.asarray(albedo_stderr)[None, None])
    for name, values in (extra or {}).items():
        data[name] = (dims3, np.asarray(values)[None, None])
    if paths is not None:
        paths = np.asarray(paths, dtype=np.int64)
        if paths.size and paths.max() > np.iinfo(np.int32).max:
            raise OverflowError(f"a bin's {int(paths.max())} paths do not fit the file's int32 'paths'")
        data["paths"] = (PATHS_DIMS, paths.astype(np.int32)[None, None])
    data["flat_share"] = ((), float(share))
    ds = xr.Dataset(data, coords=file_coords(setup, [theta], [phi]))
    ds.attrs.update(file_attrs(setup, options))
    return ds


def file_coords(setup: BrdfSetup, theta_i_deg, phi_i_deg) -> dict:
    """The BRDF file's coordinates (incidences, wavelength and outgoing bins with their edges),
    each on its own dimension, float64; and :data:`CELLS` along ``theta_o_deg``."""
    bins, dirs = setup.spectral_bins(), setup.directions
    coords = {"theta_i_deg": theta_i_deg, "phi_i_deg": phi_i_deg, "wavelength_nm": bins.centers_nm,
              "wavelength_edge_nm": bins.edges, "theta_o_deg": dirs.theta_deg, "phi_o_deg": dirs.phi_deg,
              "theta_o_edge_deg": dirs.theta_edges_deg, "phi_o_edge_deg": dirs.phi_edges_deg}
    coords = {k: (k, np.asarray(v, dtype=np.float64)) for k, v in coords.items()}
    coords[CELLS] = ("theta_o_deg", dirs.phi_cells().astype(np.int32))
    return coords


def file_attrs(setup: BrdfSetup, options: dict) -> dict:
    """The BRDF file's attributes: what it was measured from, how, with which engine options
    (``engine_options``, JSON: ``transmission=False`` drops the substrate's light from the lobe,
    and a file must say so)."""
    from .. import __version__
    from ..studies.parameters import canonical_json
    s = setup.surface
    flat = setup.flat
    return {"format": FORMAT, "symmetry": setup.symmetry, "lattice": "none" if flat else str(s.lattice),
            "stack_json": setup.stack.to_json(indent=None),
            "radius_um": 0.0 if flat else float(s.radius_um), "period_um": 100.0 if flat else float(s.period_um),
            "depth_um": 0.0 if flat else float(s.dip_depth_um), "sample": "flat" if flat else "dimple lattice",
            "illumination": "cell", "polarization": "unpolarized", "polarization_model": setup.polarization,
            "method": setup.method,
            "normals": "exact spheres" if setup.method == "analytic" or flat else setup.mesh_normals,
            "error": ERRORS[setup.method],
            "engine_options": canonical_json(dict(options)),
            "wavelength_nodes_per_bin": int(options.get("wavelengths_per_bin") or setup.nodes_per_bin()),
            "calidea_mi_version": __version__,
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
