""".. _bsdf-dimpled_multilayer:

Dimpled multilayer, macro scale (``dimpled_multilayer``)
--------------------------------------------------------

The dimpled, multilayered cuticle of *Calidea panaethiopica* seen from far enough that a pixel
covers many dips: a BRDF read from a table file (``calidea_mi.brdf/1``, written by the
goniometric measurement of the forward engine; see the BRDF table format). Two lobes:

* the **delta lobe** of the flat ground between the dips: mirror reflection with weight
  (visible flat share) x R_stack(theta_i, lambda). R_stack is looked up at each path's
  wavelengths in the response table (``calidea_mi.optics.table``, 0.25 nm x 512 cosines, built
  once per stack and variant) of the stack stored in the file (``stack_json``), and the visible
  share per incidence node is the file's ``delta_weight`` / R_stack there (interpolated like the
  tabulated lobe);
* the **tabulated lobe** (everything else: the dips, multiple bounces): the file's ``brdf``,
  constant over each outgoing bin, linearly interpolated between incidence nodes (theta_i,
  phi_i) as a mixture, and between wavelength bin centres (clamped outside the table's range).
  Beyond the file's incidence nodes a path takes the nearest node's lobe (clamped): the plugin
  warns at load where they stop short of grazing, or of the folded azimuth domain, by more than
  2.5 deg or their finest step.

The lattice's symmetry (the file's ``symmetry``): the incidence azimuth is folded into the
table's [0, 45] deg (square lattice, C4v) or [0, 30] deg (hexagonal, C6v), and the outgoing
direction mapped by the same rotation / mirror. Sampling chooses the delta
lobe with probability a_d / (a_d + a_t) (the lobes' albedos averaged over wavelength and
interpolated in incidence), else an incidence node with probability proportional to its
interpolation weight times its tabulated albedo, then an outgoing bin from that node's discrete
distribution (weights: brdf x projected solid angle, averaged over wavelength; drawn through an
alias table, O(1)), then a direction
uniformly in projected solid angle within the bin; ``pdf`` is the same mixture, so ``sample``,
``eval`` and ``pdf`` agree exactly (chi^2-tested). RGB / mono variants integrate the tabulated
spectrum over each channel (D65 x sRGB colour-matching weights at the table's wavelengths) and
take the delta lobe's R_stack from the multilayer plugins' channel-weighted response table:
never one wavelength per channel. The back side (cos theta_i <= 0 or cos theta_o <= 0) is black.
JIT variants only (``llvm_*``, ``cuda_*``), not polarized (the table is unpolarized).

Directions: the table's incidence is Mitsuba's ``si.wi``. That is the direction towards the
light in importance transport (light tracing, the reciprocal spectrometer's distant sensor), as
the file format says; in radiance transport (a camera) it points to the camera, which is the same
BRDF by Helmholtz reciprocity (the brdf tests check the table's reciprocity within its errors).
The lattice's x axis is the shading frame's tangent (``dp/du``; Mitsuba's default frame on a
mesh without UVs).

.. list-table:: Parameters
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - ``filename``
     - string
     - the BRDF table (``.nc`` NetCDF or ``.zarr``), resolved like other scene files
   * - ``delta``
     - boolean
     - keep the flat ground's delta lobe (default true; false: the tabulated lobe only)

XML::

    <bsdf type="dimpled_multilayer">
        <string name="filename" value="brdf_table.nc"/>
    </bsdf>

``load_dict``::

    bsdf = mi.load_dict({"type": "dimpled_multilayer", "filename": "brdf_table.nc"})
"""
from __future__ import annotations

import math
import warnings

import numpy as np

from calidea_mi.jit_arrays import to_jit
from calidea_mi.multiscale.symmetry import apply_fold, domain_of, fold_azimuth, unapply_fold

from .brdf_file import BrdfFileError, BrdfTable
from ._common import RGB_WAVELENGTHS, LayerResponse, PluginError, _resolve, rgb_channel_weights

PLUGIN = "dimpled_multilayer"
PARAMETERS = {"filename": "string", "delta": "boolean"}


def _config(props) -> dict:
    """``filename`` (a resolved Path) and ``delta`` from Mitsuba Properties, or a PluginError."""
    keys = list(props.keys())
    for key in keys:
        if key not in PARAMETERS:
            raise PluginError(f"{PLUGIN}: unknown parameter '{key}' (allowed: {', '.join(PARAMETERS)})")
    if "filename" not in keys:
        raise PluginError(f"{PLUGIN}: parameter 'filename' (the BRDF table file) is required")
    if not isinstance(props["filename"], str) or not props["filename"]:
        raise PluginError(f"{PLUGIN}: parameter 'filename' must be the BRDF table file's name (a string), got "
                          f"{props['filename']!r}")
    delta = props["delta"] if "delta" in keys else True
    if not isinstance(delta, bool):
        raise PluginError(f"{PLUGIN}: parameter 'delta' must be a boolean, got {delta!r}")
    return {"filename": _resolve(props["filename"]), "delta": delta}


def delta_shares(table: BrdfTable) -> np.ndarray:
    """(n_ti, n_pi) visible flat share per incidence node: the file's flat_share (every part of
    the flat ground is lit and seen; the file check holds delta_weight to flat_share x the
    stack's bin-mean R). Its delta_weight over R at the bin centres had been 6 % off with 50-nm
    bins. 0 without a delta lobe."""
    if table.stack is None or not np.any(table.delta_weight > 0):
        return np.zeros(table.delta_weight.shape[:2])
    return np.full(table.delta_weight.shape[:2], table.flat_share)


def _sampling_arrays(table: BrdfTable):
    """Per node: the bins' sampling weights (n_nodes, n_bins), their alias table (n_nodes, n_bins,
    2: the probability of keeping the bin, the other bin as a float) and the node's total (its
    tabulated albedo averaged over wavelength)."""
    s = table.sampling_weights()
    n_ti, n_pi = s.shape[:2]
    pmf = s.reshape(n_ti * n_pi, -1)
    total = pmf.sum(axis=1)
    alias = np.stack([alias_table(row) for row in pmf])
    return pmf, alias, total


def alias_table(weights) -> np.ndarray:
    """Walker / Vose alias table of non-negative ``weights`` (n,): (n, 2) of (keep probability,
    alias index). Bin j = floor(u n) is kept if frac(u n) < keep[j], else the alias is taken;
    every bin then has probability weights / sum (all 1/n for an all-zero row)."""
    w = np.asarray(weights, dtype=np.float64)
    n = w.size
    total = w.sum()
    q = w * (n / total) if total > 0 else np.ones(n)
    keep, other = np.ones(n), np.arange(n, dtype=np.float64)
    small = [j for j in range(n) if q[j] < 1.0]
    large = [j for j in range(n) if q[j] >= 1.0]
    while small and large:
        j, k = small.pop(), large.pop()
        keep[j], other[j] = q[j], k
        q[k] -= 1.0 - q[j]
        (small if q[k] < 1.0 else large).append(k)
    return np.stack([keep, other], axis=-1)


def jit_floats(mi, values) -> "mi.Float":
    """``values`` as a Dr.Jit ``Float`` array in 64-byte aligned memory (packet gathers need it:
    see :mod:`calidea_mi.jit_arrays`)."""
    return to_jit(mi.Float, values, np.float32)


#: a table's incidences may stop this short of grazing, or of the azimuth domain's ends [deg]
#: (or their finest step), before the plugin says that it clamps beyond them
CLAMP_SLACK_DEG = 2.5


def _warn_if_clamped(table) -> None:
    """Warn where the file's incidence nodes stop short of what light can arrive at: beyond
    the last theta_i (or outside the phi_i nodes, in the folded domain) a path takes the end
    node's lobe (a 0 / 15 / 60-deg table gave the 60-deg lobe at 88 deg, with no word; the
    delta lobe's R_stack stays exact)."""
    from calidea_mi.spectrometer.forward import AccuracyWarning
    short = []
    for name, nodes, lo, hi in (("theta_i", table.theta_i_deg, 0.0, 90.0),
                                ("phi_i", table.phi_i_deg, 0.0, domain_of(table.symmetry))):
        nodes = np.asarray(nodes, dtype=np.float64)
        if name == "phi_i" and np.all(np.asarray(table.theta_i_deg) == 0):
            continue                                   # (normal incidence has no azimuth)
        slack = max(CLAMP_SLACK_DEG, float(np.diff(nodes).min()) if nodes.size > 1 else 0.0)
        if nodes.min() - lo > slack or hi - nodes.max() > slack:
            short.append(f"{name} {nodes.min():g}-{nodes.max():g} deg of {lo:g}-{hi:g}")
    if short:
        warnings.warn(f"{PLUGIN}: the table {str(table.path)!r} has incidences {' and '.join(short)}: light "
                      f"arriving beyond them takes the nearest node's lobe (clamped); measure the table there",
                      AccuracyWarning, stacklevel=2)


def make(mi):
    """The ``dimpled_multilayer`` BSDF class for variant module ``mi``."""
    import drjit as dr

    if mi.is_polarized or mi.variant().startswith("scalar"):
        class Refused(mi.BSDF):
            def __init__(self, props):
                raise PluginError(f"{PLUGIN}: variant {mi.variant()!r} is not supported: use a JIT, "
                                  f"unpolarized variant (llvm_ad_spectral, llvm_ad_rgb, cuda_ad_spectral, ...)")
        return Refused

    class DimpledMultilayerBSDF(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            cfg = _config(props)
            try:
                self.table = BrdfTable(cfg["filename"], PLUGIN)
            except BrdfFileError as e:
                raise PluginError(str(e)) from None
            _warn_if_clamped(self.table)
            try:
                self.lobes = _Lobes(mi, self.table, cfg["delta"])
            except ValueError as e:        # (the file's stack, e.g. a material short of Mitsuba's range)
                text = str(e).removeprefix(f"{PLUGIN}: ")
                raise PluginError(f"{PLUGIN}: parameter 'filename' {str(cfg['filename'])!r}: its stack_json: {text} "
                                  f"(or delta=false: the flat share's mirror lobe needs it)") from None
            flags = mi.BSDFFlags
            self.m_components = [flags.DeltaReflection | flags.FrontSide,
                                 flags.GlossyReflection | flags.FrontSide]
            self.m_flags = self.m_components[0] | self.m_components[1]

        def sample(self, ctx, si, sample1, sample2, active=True):
            return self.lobes.sample(ctx, si, sample1, sample2, active)

        def eval(self, ctx, si, wo, active=True):
            return self.lobes.eval_pdf(ctx, si, wo, active)[0]

        def pdf(self, ctx, si, wo, active=True):
            return self.lobes.eval_pdf(ctx, si, wo, active)[1]

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.lobes.eval_pdf(ctx, si, wo, active)

        def to_string(self):
            t = self.table
            return (f"DimpledMultilayerBSDF[filename = {str(t.path)!r}, shape = {t.shape}, "
                    f"flat_share = {t.flat_share:g}, delta = {self.lobes.has_delta}]")

    DimpledMultilayerBSDF.__name__ = DimpledMultilayerBSDF.__qualname__ = "DimpledMultilayerBSDF"
    return DimpledMultilayerBSDF


class _Axis:
    """Sorted nodes (or bin edges) on Dr.Jit: cells by arithmetic when the nodes are uniform
    (to 1e-6 of their range), else by binary search."""

    def __init__(self, mi, nodes):
        nodes = np.asarray(nodes, dtype=np.float64)
        self.mi, self.n = mi, len(nodes)
        self.lo, self.hi = float(nodes[0]), float(nodes[-1])
        steps = np.diff(nodes)
        self.uniform = self.n > 1 and float(np.ptp(steps)) <= 1e-6 * (self.hi - self.lo)
        self.step = float(steps.mean()) if self.n > 1 else 1.0
        self.data = jit_floats(mi, nodes)

    def cell(self, x):
        """Indices (i0, i1) and weight w of ``x`` between the nodes, clamped to the end nodes:
        the value there is v[i0] (1 - w) + v[i1] w."""
        import drjit as dr
        mi = self.mi
        if self.n == 1:
            return mi.UInt32(0), mi.UInt32(0), dr.zeros(mi.Float, dr.width(x))
        if self.uniform:
            t = (dr.clip(x, self.lo, self.hi) - self.lo) * (1.0 / self.step)
            i0 = dr.minimum(mi.UInt32(t), self.n - 2)
            return i0, i0 + 1, t - mi.Float(i0)
        i1 = dr.binary_search(1, self.n - 1, lambda k: dr.gather(mi.Float, self.data, k) <= x)
        x0, x1 = dr.gather(mi.Float, self.data, i1 - 1), dr.gather(mi.Float, self.data, i1)
        return i1 - 1, i1, dr.clip((x - x0) / (x1 - x0), 0.0, 1.0)

    def bin(self, x):
        """Index of the bin (between consecutive edges) holding ``x``, clamped."""
        import drjit as dr
        mi = self.mi
        if self.uniform:
            return dr.minimum(mi.UInt32(dr.maximum((x - self.lo) * (1.0 / self.step), 0.0)), self.n - 2)
        return dr.binary_search(0, self.n - 2, lambda j: dr.gather(mi.Float, self.data, j + 1) <= x)


#: Largest array of cell records [floats] (:class:`_CellRecords`); larger tables keep one value per
#: node, bin and channel (:class:`_NodeValues`, scalar gathers).
CELLS_MAX = 1 << 27


def _corners(a) -> np.ndarray:
    """(n_tc, n_pc, 4, ...) from a (n_ti, n_pi, ...): for each incidence cell (theta_i cell t,
    phi_i cell p) its corner nodes (t, p), (t + 1, p), (t, p + 1), (t + 1, p + 1), clamped."""
    t1 = a[1:] if a.shape[0] > 1 else a
    t0 = a[:-1] if a.shape[0] > 1 else a
    def cells(b):
        return (b[:, :-1], b[:, 1:]) if b.shape[1] > 1 else (b, b)
    (a00, a01), (a10, a11) = cells(t0), cells(t1)
    return np.stack([a00, a10, a01, a11], axis=2)


def cell_records(values, masses, psa) -> np.ndarray:
    """(n_tc, n_pc, n_bins, 1 + n_wl, 8) float32 records from values (n_ti, n_pi, n_bins, n_wl),
    masses (n_ti, n_pi, n_bins) and psa (n_bins,). Chunk 0: the 4 corners' masses, psa, 0, 0, 0;
    chunk 1 + k: the corners at wavelengths k and k + 1 (c0 k, c0 k+1, c1 k, ..., c3 k+1)."""
    m = _corners(masses)                                          # (n_tc, n_pc, 4, n_bins)
    head = np.zeros(m.shape[:2] + (m.shape[3], 8))
    head[..., :4] = np.moveaxis(m, 2, -1)
    head[..., 4] = psa
    v = np.moveaxis(_corners(values), 2, -2)                      # (n_tc, n_pc, n_bins, 4, n_wl)
    nxt = np.concatenate([v[..., 1:], v[..., -1:]], axis=-1)
    body = np.stack([v, nxt], axis=-1)                            # (..., 4, n_wl, 2)
    body = np.moveaxis(body, -3, -2).reshape(v.shape[:3] + (v.shape[-1], 8))
    return np.concatenate([head[..., None, :], body], axis=-2).astype(np.float32)


#: (variant, stack JSON) -> LayerResponse: the stack's response table is built once per process.
_RESPONSES: dict = {}


def _stack_response(mi, stack):
    """R_stack of the front side, shared by every BSDF of the same stack and variant: spectral,
    the R channel of the response table (when it meets its bound) alone; else the multilayer
    plugins' response (exact, or RGB / mono channel-weighted)."""
    key = (mi.variant(), stack.to_json(None))
    if key not in _RESPONSES:
        cfg = dict(stack=stack, transmission=False, method="table", table_step_nm=0.25,
                   table_cos_samples=512, rgb_wavelengths=RGB_WAVELENGTHS)
        response = LayerResponse(mi, PLUGIN, cfg)
        table = response.tables[0] if mi.is_spectral else None
        _RESPONSES[key] = _Reflectance(mi, table) if table is not None else response
    return _RESPONSES[key]


class _Reflectance:
    """R(lambda, cos theta) of a spectral response table, its R channel only on Dr.Jit, stored as
    the 4 corners of each (wavelength, cos) cell: one packet gather per wavelength (the table's
    own lookup does 4 per channel and also fetches T). Cells are cos-major: a path's wavelengths
    at one cos theta read one row (a few pages), not rows 8 kB apart."""

    def __init__(self, mi, table):
        from calidea_mi.optics.table import CHANNELS
        self.mi = mi
        self.wl = table.wavelength_nm
        self.n_cos = table.n_cos
        r = table.values[0][..., CHANNELS["unpolarized"].index("R")]          # (n_wl, n_cos)
        corners = np.stack([r[:-1, :-1], r[:-1, 1:], r[1:, :-1], r[1:, 1:]], axis=-1)
        self.data = jit_floats(mi, np.swapaxes(corners, 0, 1))                # (cos cell, wl cell, 4)

    def evaluate(self, wavelengths, cos_abs, front, active=True):
        """[R] per lane, as the multilayer response's ``evaluate`` returns [R, T]."""
        import drjit as dr
        from calidea_mi.optics.table import grid_cell, lerp
        mi = self.mi
        j, wj = grid_cell(cos_abs, self.n_cos)
        lanes = []
        for lane in range(len(wavelengths)):
            i, wi = grid_cell(wavelengths[lane], len(self.wl), float(self.wl[0]), float(self.wl[-1]))
            g = dr.gather(mi.Vector4f, self.data, j * (len(self.wl) - 1) + i, active)
            lanes.append(lerp(lerp(g.x, g.y, wj), lerp(g.z, g.w, wj), wi))
        return [mi.UnpolarizedSpectrum(*lanes)]


def _packet_type(mi):
    """The variant's dynamic-size float array (``drjit.<backend>.ad.ArrayXf``), for packet gathers
    of 8 floats."""
    import importlib
    return importlib.import_module(type(mi.Float()).__module__).ArrayXf


class _CellRecords:
    """A spectral tabulated lobe as :func:`cell_records` on Dr.Jit: per incidence cell and outgoing
    bin, 8-float packets. One packet gather gives a bin's masses and projected solid angle, one per
    path wavelength its value at the cell's 4 corner nodes and the 2 nearest table wavelengths."""

    def __init__(self, mi, records):
        self.mi = mi
        self.n_pc, self.n_bins, self.n_chunks = records.shape[1], records.shape[2], records.shape[3]
        self.data = jit_floats(mi, records)
        self.packet = _packet_type(mi)

    def chunk(self, cell, b, offset, active):
        """Packet ``offset`` (8 floats) of the record of ``cell`` = (t0, wt, p0, p1, wp), bin ``b``."""
        import drjit as dr
        index = ((cell[0] * self.n_pc + cell[2]) * self.n_bins + b) * self.n_chunks + offset
        return dr.gather(self.packet, self.data, index, active, shape=(8, dr.width(index)))

    def mass_psa(self, incidence, b, active):
        """The node mixture's sampling mass of bin ``b`` and the bin's projected solid angle."""
        import drjit as dr
        cell = incidence[1]
        wt, wp = cell[1], cell[4]
        g = self.chunk(cell, b, 0, active)
        return dr.lerp(dr.lerp(g[0], g[1], wt), dr.lerp(g[2], g[3], wt), wp), g[4]

    def value(self, si, incidence, b, active, wl_axis):
        """f(wi, wo) [1/sr] of bin ``b`` (no cosine): bilinear in the incidence cell (the node
        mixture), linear in wavelength between bin centres."""
        import drjit as dr
        mi = self.mi
        cell = incidence[1]
        wt, wp = cell[1], cell[4]
        def mix(v0, v1, v2, v3):
            return dr.lerp(dr.lerp(v0, v1, wt), dr.lerp(v2, v3, wt), wp)
        lanes = []
        for lane in range(len(si.wavelengths)):
            j0, _, w = wl_axis.cell(si.wavelengths[lane])
            g = self.chunk(cell, b, j0 + 1, active)
            lanes.append(mix(dr.lerp(g[0], g[1], w), dr.lerp(g[2], g[3], w),
                             dr.lerp(g[4], g[5], w), dr.lerp(g[6], g[7], w)))
        return mi.UnpolarizedSpectrum(*lanes)


class _NodeValues:
    """The tabulated lobe one value per node, bin and channel (tables too large for
    :class:`_CellRecords`), with the sampling masses and projected solid angles apart."""

    def __init__(self, mi, values, masses, psa, spectral: bool):
        self.mi, self.spectral = mi, spectral
        self.n_bins, self.n_ch = values.shape[2], values.shape[3]
        self.data, self.pmf, self.psa = jit_floats(mi, values), jit_floats(mi, masses), jit_floats(mi, psa)

    def at(self, node, b, ch, active):
        import drjit as dr
        return dr.gather(self.mi.Float, self.data, (node * self.n_bins + b) * self.n_ch + ch, active)

    def mass_psa(self, incidence, b, active):
        """The node mixture's sampling mass of bin ``b`` and the bin's projected solid angle."""
        import drjit as dr
        mass = sum(w * dr.gather(self.mi.Float, self.pmf, n * self.n_bins + b, active) for n, w in incidence[0])
        return mass, dr.gather(self.mi.Float, self.psa, b, active)

    def value(self, si, incidence, b, active, wl_axis):
        """f(wi, wo) [1/sr] of bin ``b`` (no cosine), the node mixture's."""
        import drjit as dr
        mi, nodes = self.mi, incidence[0]
        if not self.spectral:
            return mi.UnpolarizedSpectrum(*[sum(w * self.at(n, b, c, active) for n, w in nodes)
                                            for c in range(self.n_ch)])
        lanes = []
        for lane in range(len(si.wavelengths)):
            j0, j1, w = wl_axis.cell(si.wavelengths[lane])
            lanes.append(sum(wn * dr.lerp(self.at(n, b, j0, active), self.at(n, b, j1, active), w) for n, wn in nodes))
        return mi.UnpolarizedSpectrum(*lanes)


class _Lobes:
    """The two lobes on Dr.Jit arrays (one instance per BSDF)."""

    def __init__(self, mi, table: BrdfTable, delta: bool):
        self.mi = mi
        self.table = table
        self.spectral = bool(mi.is_spectral)
        n_ti, n_pi, n_wl, n_to, n_po = table.shape
        self.n_ti, self.n_pi, self.n_wl, self.n_to, self.n_po = n_ti, n_pi, n_wl, n_to, n_po
        self.n_bins = n_to * n_po
        self.dphi_deg = 360.0 / n_po
        values = table.brdf if self.spectral else table.channel_brdf(
            rgb_channel_weights(table.wavelength_nm, mono=bool(mi.is_monochromatic)))
        self.n_ch = values.shape[2]
        def F(values):
            return jit_floats(mi, values)
        flat = np.moveaxis(values, 2, -1).astype(np.float32).reshape(n_ti, n_pi, self.n_bins, self.n_ch)
        pmf, alias, total = _sampling_arrays(table)
        self.alias = F(alias)
        masses, psa = pmf.reshape(n_ti, n_pi, self.n_bins), table.psa.ravel()
        #: spectral: cell records (packet gathers) where they fit; RGB / mono tables are small
        #: (3 or 1 values per node and bin: a few MB, cache-resident) and keep one value per node
        cells = 8 * max(n_ti - 1, 1) * max(n_pi - 1, 1) * self.n_bins * (1 + self.n_ch)
        if self.spectral and cells <= CELLS_MAX:
            self.values = _CellRecords(mi, cell_records(flat, masses, psa))
        else:
            self.values = _NodeValues(mi, flat, masses, psa, self.spectral)
        self.theta_i, self.phi_i = _Axis(mi, table.theta_i_deg), _Axis(mi, table.phi_i_deg)
        self.wl = _Axis(mi, table.wavelength_nm)
        self.theta_edges = _Axis(mi, table.theta_o_edge_deg)
        self.sin2_edges = F(np.sin(np.radians(table.theta_o_edge_deg)) ** 2)
        self.has_delta = bool(delta and table.stack is not None and np.any(table.delta_weight > 0))
        share = delta_shares(table).ravel() if self.has_delta else np.zeros(n_ti * n_pi)
        delta_mean = table.delta_weight.mean(axis=-1).ravel() if self.has_delta else np.zeros(n_ti * n_pi)
        #: per node (tabulated albedo, delta albedo, visible flat share, 0): one packet gather
        self.node_data = F(np.stack([total, delta_mean, share, np.zeros_like(share)], -1))
        self.response = _stack_response(mi, table.stack) if self.has_delta else None

    # ------------------------------------------------------------ geometry
    def nodes(self, wi):
        """The lattice symmetry's fold of ``wi`` and its incidence nodes: (fold, [(node index,
        weight), ...], cell) with cell = (theta node, its weight, phi nodes, weight) and fold =
        (sign, shift), the operation phi -> sign phi + shift of
        :func:`calidea_mi.multiscale.symmetry.fold_azimuth` (the same code as the table's NumPy)."""
        import drjit as dr
        mi = self.mi
        theta = dr.acos(dr.clip(mi.Frame3f.cos_theta(wi), -1.0, 1.0)) * (180.0 / math.pi)
        folded, sign, shift = fold_azimuth(dr.atan2(wi.y, wi.x) * (180.0 / math.pi), dr, self.table.sector_deg)
        t0, t1, wt = self.theta_i.cell(theta)
        p0, p1, wp = self.phi_i.cell(folded)
        pairs = [(t0, p0, (1 - wt) * (1 - wp))]
        if self.n_ti > 1:
            pairs.append((t1, p0, wt * (1 - wp)))
        if self.n_pi > 1:
            pairs.append((t0, p1, (1 - wt) * wp))
            if self.n_ti > 1:
                pairs.append((t1, p1, wt * wp))
        return (sign, shift), [(t * self.n_pi + p, w) for t, p, w in pairs], (t0, wt, p0, p1, wp)

    def fold_out(self, fold, wo):
        """Folded outgoing azimuth [deg, 0..360) of ``wo`` under ``fold``."""
        import drjit as dr
        return apply_fold(dr.atan2(wo.y, wo.x) * (180.0 / math.pi), *fold, dr)

    def unfold_out(self, fold, phi_folded_deg):
        """World azimuth [rad] of a folded outgoing azimuth."""
        import drjit as dr
        return unapply_fold(phi_folded_deg, *fold, dr) * (math.pi / 180.0)

    def out_bin(self, fold, wo):
        """Outgoing bin index (theta bin x n_po + phi bin) of ``wo`` in the folded frame."""
        import drjit as dr
        mi = self.mi
        theta = dr.acos(dr.clip(mi.Frame3f.cos_theta(wo), -1.0, 1.0)) * (180.0 / math.pi)
        bt = self.theta_edges.bin(theta)
        bp = dr.minimum(mi.UInt32(self.fold_out(fold, wo) / self.dphi_deg), self.n_po - 1)
        return bt * self.n_po + bp

    # ------------------------------------------------------------ values
    def delta_value(self, si, per_node, active=True):
        """The delta lobe's weight: visible share x R_stack(|cos theta_i|, lambda)."""
        import drjit as dr
        mi = self.mi
        share = sum(w * g.z for _, w, g in per_node)
        cos_i = dr.abs(mi.Frame3f.cos_theta(si.wi))
        if isinstance(self.response, _Reflectance):      # masked: only the lanes that pick it
            R = self.response.evaluate(si.wavelengths, cos_i, mi.Bool(True), active)[0]
        else:
            R = self.response.evaluate(si.wavelengths, cos_i, mi.Bool(True))[0]
        return R * share

    def p_delta(self, ctx, nodes):
        """Probability of the delta lobe, the mixture's total tabulated weight sum_n w_n T_n, and
        the nodes as (index, weight, (T_n, D_n, share_n, 0))."""
        import drjit as dr
        mi = self.mi
        per_node = [(n, w, dr.gather(mi.Vector4f, self.node_data, n)) for n, w in nodes]
        T = sum(w * g.x for _, w, g in per_node)
        D = sum(w * g.y for _, w, g in per_node)
        has_d = self.has_delta and ctx.is_enabled(mi.BSDFFlags.DeltaReflection, 0)
        has_g = ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 1)
        if not has_g:
            return mi.Float(1.0 if has_d else 0.0), T, per_node
        if not has_d:
            return mi.Float(0.0), T, per_node
        return dr.select(D + T > 0, D / (D + T), 0.0), T, per_node

    def eval_pdf(self, ctx, si, wo, active=True):
        """The tabulated lobe's f cos(theta_o) and its pdf (1 - p_delta) x the node mixture's."""
        import drjit as dr
        mi = self.mi
        cos_i, cos_o = mi.Frame3f.cos_theta(si.wi), mi.Frame3f.cos_theta(wo)
        active = mi.Bool(active) & (cos_i > 0) & (cos_o > 0)
        if not ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 1):
            return dr.zeros(mi.Spectrum), mi.Float(0.0)
        fold, nodes, cell = self.nodes(si.wi)
        p_d, T, _ = self.p_delta(ctx, nodes)
        return self.tab_eval_pdf(si, self.out_bin(fold, wo), active, cos_o, (nodes, cell), p_d, T)

    def tab_eval_pdf(self, si, b, active, cos_o, incidence, p_d, T):
        """eval_pdf in outgoing bin ``b`` once the incidence's nodes and lobe probability are known."""
        import drjit as dr
        mi = self.mi
        mass, psa = self.values.mass_psa(incidence, b, active)
        pdf = (1.0 - p_d) * dr.select(T > 0, mass / T, 0.0) * cos_o / psa
        value = self.values.value(si, incidence, b, active, self.wl) * cos_o
        return dr.select(active, value, 0.0), dr.select(active, pdf, 0.0)

    def sample_tab(self, fold, per_node, T, u_node, sample2):
        """A direction from the tabulated lobe: a node (u_node), a bin (sample2.x, through the
        node's alias table), a point uniform in projected solid angle inside it (the alias
        step's remainder in sin^2 theta, sample2.y in phi)."""
        import drjit as dr
        mi = self.mi
        node, c = per_node[0][0], mi.Float(0.0)
        for n, w, g in per_node:
            q = w * g.x / dr.select(T > 0, T, 1.0)
            node = dr.select((u_node >= c) & (q > 0), n, node)
            c = c + q
        u = sample2.x * self.n_bins                      # the alias table: O(1), one packet gather
        j = dr.minimum(mi.UInt32(u), self.n_bins - 1)
        f = dr.clip(u - mi.Float(j), 0.0, 1.0)
        entry = dr.gather(mi.Point2f, self.alias, node * self.n_bins + j)
        kept = f < entry.x
        b = dr.select(kept, j, mi.UInt32(entry.y))
        u_t = dr.clip(dr.select(kept, f / dr.select(entry.x > 0, entry.x, 1.0),
                                (f - entry.x) / dr.select(entry.x < 1, 1.0 - entry.x, 1.0)), 0.0, 1.0)
        bt, bp = b // self.n_po, b % self.n_po
        s2 = dr.lerp(dr.gather(mi.Float, self.sin2_edges, bt), dr.gather(mi.Float, self.sin2_edges, bt + 1), u_t)
        phi = self.unfold_out(fold, (mi.Float(bp) + sample2.y) * self.dphi_deg)
        sin_t = dr.safe_sqrt(s2)
        return mi.Vector3f(sin_t * dr.cos(phi), sin_t * dr.sin(phi), dr.safe_sqrt(1.0 - s2))

    def sample(self, ctx, si, sample1, sample2, active=True):
        """Delta lobe with probability p_delta, else the tabulated lobe (see sample_tab)."""
        import drjit as dr
        mi = self.mi
        active = mi.Bool(active) & (mi.Frame3f.cos_theta(si.wi) > 0)
        bs = dr.zeros(mi.BSDFSample3f)
        fold, nodes, cell = self.nodes(si.wi)
        p_d, T, per_node = self.p_delta(ctx, nodes)
        pick_d = sample1 < p_d
        u_node = dr.clip((sample1 - p_d) / dr.select(p_d < 1, 1.0 - p_d, 1.0), 0.0, 1.0)
        wo_tab = self.sample_tab(fold, per_node, T, u_node, sample2)
        bs.wo = dr.select(pick_d, mi.reflect(si.wi), wo_tab)
        bs.eta = 1.0
        bs.sampled_component = dr.select(pick_d, mi.UInt32(0), mi.UInt32(1))
        bs.sampled_type = dr.select(pick_d, mi.UInt32(+mi.BSDFFlags.DeltaReflection),
                                    mi.UInt32(+mi.BSDFFlags.GlossyReflection))
        if ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 1):
            cos_o = mi.Frame3f.cos_theta(bs.wo)
            # the bin of the direction as eval and pdf see it (not the one drawn: a float32
            # direction drawn on a bin's edge can round into the neighbour, 2 in 2^18 samples)
            b = self.out_bin(fold, bs.wo)
            value, pdf = self.tab_eval_pdf(si, b, active & ~pick_d & (cos_o > 0), cos_o, (nodes, cell), p_d, T)
        else:
            value, pdf = dr.zeros(mi.Spectrum), mi.Float(0.0)
        bs.pdf = dr.select(pick_d, p_d, pdf)
        if self.has_delta:
            d_weight = self.delta_value(si, per_node, active & pick_d) / dr.select(p_d > 0, p_d, 1.0)
        else:
            d_weight = dr.zeros(mi.Spectrum)
        weight = dr.select(pick_d, d_weight, value / dr.select(pdf > 0, pdf, 1.0))
        ok = active & (bs.pdf > 0)
        bs.pdf = dr.select(ok, bs.pdf, 0.0)
        return bs, dr.select(ok, weight, 0.0)
