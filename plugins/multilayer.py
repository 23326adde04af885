""".. _bsdf-multilayer:

Smooth multilayer (``multilayer``)
----------------------------------

A smooth planar multilayer (thin-film stack) on a substrate, as a Mitsuba BSDF: delta
reflection and delta transmission (refraction into the substrate), like the built-in
``dielectric``, with the reflectance and transmittance of the whole stack from
:mod:`calidea_mi.optics` at each spectral sample. Hit from the back (inside the substrate), the
stack is seen reversed. One lobe is chosen per path with probability p = mean over the path's
wavelengths of R; each wavelength is weighted R / p (or T / (1 - p), times eta^2 in radiance
transport). Polarized variants return the Mueller matrices of r_s, r_p (t_s, t_p) rotated into
Mitsuba's Stokes frames as ``dielectric.cpp`` does; RGB / mono variants integrate the spectrum
over each channel's response (D65 x sRGB colour-matching functions), never one wavelength per
channel. With zero layers it is ``dielectric`` (same sampled directions, weights and Mueller
matrices; tested).

.. list-table:: Parameters (``P``: exposed by ``mi.traverse``, ``∂``: differentiable)
   :header-rows: 1

   * - Parameter
     - Type
     - Description
     - Flags
   * - ``stack``
     - string
     - JSON stack file (``calidea_mi.optics.Stack.save``), resolved like other scene files
     -
   * - ``stack_json``
     - string
     - the stack itself as JSON (``Stack.to_json``): any material, no file
     -
   * - ``layer_<i>_index``
     - float
     - real index n of layer i; 0 is the outermost layer (on the ``ext_ior`` side)
     - P, ∂
   * - ``layer_<i>_k``
     - float
     - extinction coefficient of layer i (default 0)
     - P, ∂
   * - ``layer_<i>_material``
     - string
     - built-in material of layer i (``chitin``, ``bk7``, ...: ``calidea_mi.builtin_names()``), instead of an index
     -
   * - ``layer_<i>_thickness_nm``
     - float
     - thickness of layer i [nm]
     - P, ∂
   * - ``repeat``
     - integer
     - repeats the inline layer list (default 1); refused when the layers would not fit in a
       quarter of the machine's memory
     -
   * - ``ext_ior``
     - float or string
     - exterior medium (the side the normal points to): an index or one of Mitsuba's named IORs
       (``air``, ``water``, ``bk7``, ... as ``dielectric``; default: the stack's, else 1.0)
     -
   * - ``int_ior``
     - float or string
     - substrate: an index or a named IOR (default: the stack's, else 1.56, chitin)
     -
   * - ``int_k``
     - float
     - substrate extinction; k > 0 drops the transmitted lobe
     -
   * - ``transmission``
     - boolean
     - keep the transmitted lobe (default: unless the substrate absorbs)
     -
   * - ``method``
     - string
     - ``table`` (default: precomputed R(lambda, cos theta), used where its measured error is
       below 1e-4, else exact) or ``exact`` (layer recursion per sample). While any traversed
       parameter has gradients enabled the plugin evaluates exactly, whatever ``method`` says
     -
   * - ``table_step_nm``
     - float
     - table wavelength step at 360 nm [nm] (default 0.25; nodes uniform in 1 / wavelength)
     -
   * - ``table_cos_samples``
     - integer
     - table cos(theta) nodes (default 512)
     -
   * - ``rgb_wavelengths``
     - integer
     - RGB/mono with ``exact``: quadrature points (default 64: within 2.5e-5 of the table's 1-nm integral)
     -
   * - ``table_interpolation``
     - string
     - spectral tables: ``stochastic`` (default: each path takes the wavelength row, and the
       cos node where nodes are separate gathers, above or below its point with the lerp's
       probabilities, from ``sample2``; unbiased, half or a quarter of the gathers) or
       ``bilinear`` (deterministic weights); no effect with ``exact`` or in RGB / mono
       variants
     -

Give the stack one way: inline ``layer_<i>_*`` (+ ``repeat``), ``stack_json`` or ``stack``.
``ext_ior`` and ``int_ior`` must be non-dispersive (one refraction direction per path); put
dispersive media in the layers.

Differentiation: ``layer_<i>_thickness_nm``, ``layer_<i>_index`` and ``layer_<i>_k`` are
differentiable in JIT variants. Integrators (tested on a flat film, gradient of an image loss
against finite differences): ``path`` works (within 3 %); ``prb`` / ``prb_projective`` do not
(path replay re-evaluates ``bsdf.eval``, which is 0 for delta lobes: Mitsuba raises "not
attached to the AD graph"), ``ptracer`` cannot reach a camera through a delta lobe, and
``direct_projective`` sees direct light only (gradient 0). For those use ``rough_multilayer``.

Substrate side (``method="table"``): with lossless layers the front table serves it by
reciprocity, looked up at the exterior (Snell-conjugate) angle, where the response has no
critical-angle kink: T and R = 1 - T; polarized (the substrate denser), R_s, R_p and
(t_s* t_p) f are the same from both sides and the table carries the reversed stack's
r_s* r_p as two more channels (mode ``reciprocal``: 8 channels, T = 1 - R). Beyond the
critical angle, where the layers' guided modes turn the phase of conj(r_s) r_p faster than any
table resolves, polarized hits run the exact recursion (a symbolic branch: packets without
such a hit skip it). Otherwise (absorbing layers) the substrate side has its own table on a
:class:`~calidea_mi.optics.table.CriticalAxis` (one node on the critical angle), joined with
the front's. Tables hold 16-bit values (two channels per 32-bit word) on nodes uniform in
1 / wavelength, and a hit gathers only the channels its lobes need (spectral: T, or R without
the transmitted lobe): 1.6 MiB spectral, 6.4 MiB polarized for the paper's stack.

Stochastic interpolation (``table_interpolation``, default ``stochastic``): a delta BSDF has
no use for ``sample2``, so each path uses it to pick, per wavelength, the table row above
its wavelength with probability w (the lerp's weight) or the row below, and likewise the cos
node where the two nodes are separate gathers (several channels: polarized, or R and T with
absorbing layers; one channel's word holds both nodes, lerped). The lobe's probability and
weight come from the same picked values, so the mean over ``sample2`` is the bilinear table's:
the render stays unbiased (tested: the mean over a grid of ``sample2`` is the bilinear value at
the grid's frequencies), with half the gathers for one channel (spectral, lossless layers) and
a quarter for several. Each sample deviates from the bilinear value by up to the change between
neighbouring nodes (the paper's stack: a pixel's standard deviation over seeds changed by 1e-4
of itself); ``bilinear`` gives deterministic weights.

Many layers: above 8 layers (JIT variants, no gradients) the exact recursion is one symbolic
loop over the layers, so a 1000-layer stack loads in 0.2 s and compiles one small kernel; a
table whose error is predicted far above its bound is not built. Table set-ups that take more
than about 2 s show a progress bar on stderr.

XML (the paper's 12-layer chitin mirror)::

    <bsdf type="multilayer">
        <float name="layer_0_index" value="1.56"/>
        <float name="layer_0_thickness_nm" value="90"/>
        <float name="layer_1_index" value="1.40"/>
        <float name="layer_1_thickness_nm" value="90"/>
        <integer name="repeat" value="6"/>
        <float name="int_ior" value="1.56"/>
    </bsdf>

``load_dict`` (any stack: :func:`calidea_mi.scenes.multilayer_bsdf` writes this dict)::

    import calidea_mi as cm, mitsuba as mi
    mi.set_variant("llvm_ad_spectral")
    bsdf = mi.load_dict({"type": "multilayer", "layer_0_index": 2.0, "layer_0_thickness_nm": 90.0,
                         "int_ior": "bk7", "ext_ior": "air"})
    bsdf = mi.load_dict(cm.scenes.multilayer_bsdf(cm.Stack.paper(), transmission=False))
"""
from __future__ import annotations

from calidea_mi.optics.polarization import mitsuba_mueller, rotate_to_mitsuba_frames

from ._common import LayerResponse, choice, lobe_flags, parse_stack

PLUGIN = "multilayer"
EXTRA = {"table_interpolation": "stochastic or bilinear"}
INTERPOLATIONS = ("stochastic", "bilinear")


def make(mi):
    """The ``multilayer`` BSDF class for variant module ``mi``."""
    import drjit as dr

    class MultilayerBSDF(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            cfg = parse_stack(PLUGIN, props, EXTRA)
            interpolation = choice(PLUGIN, "table_interpolation", cfg.get("table_interpolation", "stochastic"),
                                   INTERPOLATIONS)
            self.stochastic = interpolation == "stochastic"
            self.response = LayerResponse(mi, PLUGIN, cfg)
            self.m_components, self.m_flags = lobe_flags(mi, "Delta", cfg["transmission"])

        def sample(self, ctx, si, sample1, sample2, active=True):
            samples = (sample2.x, sample2.y) if self.stochastic else None  # (unused by a delta lobe)
            return _sample(mi, self.response, ctx, si, sample1, active, samples)

        def eval(self, ctx, si, wo, active=True):
            return dr.zeros(mi.Spectrum)

        def pdf(self, ctx, si, wo, active=True):
            return mi.Float(0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return dr.zeros(mi.Spectrum), mi.Float(0.0)

        def traverse(self, cb):
            self.response.traverse(cb)

        def parameters_changed(self, keys=()):
            self.response.parameters_changed(keys)

        def to_string(self):
            mode = "stochastic" if self.stochastic else "bilinear"
            return f"MultilayerBSDF[\n{self.response.describe()},\n  table_interpolation = {mode}\n]"

    MultilayerBSDF.__name__ = MultilayerBSDF.__qualname__ = "MultilayerBSDF"
    return MultilayerBSDF


def _sample(mi, resp, ctx, si, sample1, active, samples=None):
    """One delta lobe per path (probability: the mean of R over the path's wavelengths) and its
    weight (R / p or T / (1 - p) x eta^2 in radiance transport; Mueller matrices if polarized).
    The lobe's probability and weight come from the same looked-up values (with ``samples``,
    interpolated stochastically), so the estimate's mean is the bilinear table's."""
    import drjit as dr
    cos_i = mi.Frame3f.cos_theta(si.wi)
    front = cos_i >= 0
    eta = resp.stack.substrate.n / resp.stack.incident.n
    _, cos_t, eta_it, eta_ti = mi.fresnel(cos_i, mi.Float(eta))
    has_r = ctx.is_enabled(mi.BSDFFlags.DeltaReflection, 0)
    has_t = resp.transmission and ctx.is_enabled(mi.BSDFFlags.DeltaTransmission, 1)
    bs = dr.zeros(mi.BSDFSample3f)
    if not (has_r or has_t):
        return bs, dr.zeros(mi.Spectrum)
    chans = resp.evaluate(si.wavelengths, dr.abs(cos_i), front, samples=samples)
    R = 0.5 * (chans[0] + chans[1]) if resp.polarized else chans[0]
    if has_r and has_t:
        p_r = dr.clip(dr.detach(dr.mean(R)), 0.0, 1.0)  # one lobe choice per path, for all its wavelengths
        # a lobe of zero probability is never chosen: keep 1 - p_r > 0 where chosen
        selected_r = ((sample1 <= p_r) & (p_r > 0) | (p_r >= 1)) & active
        bs.pdf = dr.select(selected_r, p_r, 1.0 - p_r)
    else:
        selected_r = mi.Bool(has_r) & active
        bs.pdf = mi.Float(1.0)
    bs.sampled_component = dr.select(selected_r, mi.UInt32(0), mi.UInt32(1))
    bs.sampled_type = dr.select(selected_r, mi.UInt32(+mi.BSDFFlags.DeltaReflection),
                                mi.UInt32(+mi.BSDFFlags.DeltaTransmission))
    bs.wo = dr.select(selected_r, mi.reflect(si.wi), mi.refract(si.wi, cos_t, eta_ti))
    bs.eta = dr.select(selected_r, 1.0, eta_it)
    weight = _weight(mi, resp, ctx, si, bs, chans, selected_r, eta_ti)
    ok = active & (bs.pdf > 0)
    bs.pdf = dr.select(ok, bs.pdf, 0.0)
    return bs, dr.select(ok, weight, dr.zeros(mi.Spectrum))


def _weight(mi, resp, ctx, si, bs, chans, selected_r, eta_ti):
    """The sampled lobe's value / pdf: a spectrum, or a Mueller matrix in Mitsuba's Stokes frames."""
    import drjit as dr
    pdf = dr.select(bs.pdf > 0, bs.pdf, 1.0)
    radiance = ctx.mode == mi.TransportMode.Radiance
    t_factor = dr.square(eta_ti) if radiance else 1.0
    if not resp.polarized:
        R, T = chans
        return dr.select(selected_r, R, T * t_factor) / pdf
    # the Mueller matrix is linear in its four channels: pick the lobe's channels and scale
    # them, then build one matrix (not two 4x4 matrices per wavelength and a select of both)
    scale = dr.select(selected_r, 1.0, t_factor) / pdf
    r_chans, t_chans = chans[0:4], chans[4:8]
    picked = [dr.select(selected_r, r, t) * scale for r, t in zip(r_chans, t_chans)]
    weight = mitsuba_mueller(mi, *picked)
    wo_hat = bs.wo if radiance else si.wi
    wi_hat = si.wi if radiance else bs.wo
    return rotate_to_mitsuba_frames(mi, weight, wo_hat, wi_hat)
