""".. _bsdf-rough_multilayer:

Rough multilayer (``rough_multilayer``)
---------------------------------------

A multilayer on a rough surface (microfacet model, Walter et al. 2007). The microfacet normals
follow a GGX (or Beckmann) distribution of roughness ``alpha``; each facet carries the planar
stack, so Fresnel's reflectance of ``roughdielectric`` is replaced by the stack's R(lambda, wi . m)
and its transmission factor (1 - F) by the stack's T. Sampling uses the distribution of visible
normals; one lobe is chosen per path with probability p = mean over the path's wavelengths of R,
and ``pdf`` uses the same p, so ``sample``, ``eval`` and ``pdf`` are consistent (chi^2-tested).
Like Mitsuba's ``roughdielectric`` it is depolarizing in polarized variants. With zero layers it
is ``roughdielectric`` (tested).

.. list-table:: Parameters (``P``: exposed by ``mi.traverse``, ``∂``: differentiable)
   :header-rows: 1

   * - Parameter
     - Type
     - Description
     - Flags
   * - ``alpha``
     - float
     - roughness (GGX alpha = RMS slope / sqrt 2), in (0, 10) (default 0.1)
     -
   * - ``distribution``
     - string
     - ``ggx`` (default) or ``beckmann``
     -
   * - ``stack``, ``stack_json``, ``layer_<i>_index``, ``layer_<i>_k``, ``layer_<i>_material``,
       ``layer_<i>_thickness_nm``, ``repeat``, ``ext_ior``, ``int_ior``, ``int_k``,
       ``transmission``, ``method``, ``table_step_nm``, ``table_cos_samples``, ``rgb_wavelengths``
     - as ``multilayer``
     - see :mod:`calidea_mi.plugins.multilayer` (same types, defaults and checks)
     - ``layer_<i>_index``, ``_k``, ``_thickness_nm``: P, ∂

Differentiation: as ``multilayer`` (gradients enabled on a layer parameter switch the plugin
to the exact recursion). Being glossy, this BSDF works with ``path``, ``prb`` and
``direct_projective`` (tested: the same gradient of an image loss, within 3 % of finite
differences).

XML::

    <bsdf type="rough_multilayer">
        <float name="alpha" value="0.05"/>
        <string name="stack" value="paper_stack.json"/>
    </bsdf>

``load_dict``::

    import calidea_mi as cm, mitsuba as mi
    mi.set_variant("llvm_ad_spectral")
    bsdf = mi.load_dict(cm.scenes.multilayer_bsdf(cm.Stack.paper(), rough_alpha=0.05))
    bsdf = mi.load_dict({"type": "rough_multilayer", "alpha": 0.2, "int_ior": "water"})
"""
from __future__ import annotations

from ._common import LayerResponse, PluginError, choice, lobe_flags, negation, parse_stack

PLUGIN = "rough_multilayer"
EXTRA = {"alpha": "roughness", "distribution": "ggx or beckmann"}


def make(mi):
    """The ``rough_multilayer`` BSDF class for variant module ``mi``."""

    class RoughMultilayerBSDF(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            cfg = parse_stack(PLUGIN, props, EXTRA)
            self.alpha, self.distribution = _roughness(cfg)
            self.m_type = {"ggx": mi.MicrofacetType.GGX, "beckmann": mi.MicrofacetType.Beckmann}[self.distribution]
            self.response = LayerResponse(mi, PLUGIN, cfg)
            s = self.response.stack
            self.eta = s.substrate.n / s.incident.n
            self.m_components, self.m_flags = lobe_flags(mi, "Glossy", cfg["transmission"])

        def distr(self):
            return mi.MicrofacetDistribution(self.m_type, self.alpha, self.alpha, True)

        def facet_response(self, si, cos_im, front):
            """R, T (UnpolarizedSpectrum) of the stack at |wi . m| on the side of the hit."""
            import drjit as dr
            chans = self.response.evaluate(si.wavelengths, dr.abs(cos_im), front)
            if self.response.polarized:
                return 0.5 * (chans[0] + chans[1]), 0.5 * (chans[4] + chans[5])
            return chans[0], chans[1]

        def lobes(self, ctx):
            has_r = ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 0)
            return has_r, self.response.transmission and ctx.is_enabled(mi.BSDFFlags.GlossyTransmission, 1)

        def sample(self, ctx, si, sample1, sample2, active=True):
            return _sample(mi, self, ctx, si, sample1, sample2, active)

        def eval_pdf(self, ctx, si, wo, active=True):
            return _eval_pdf(mi, self, ctx, si, wo, active)

        def eval(self, ctx, si, wo, active=True):
            return self.eval_pdf(ctx, si, wo, active)[0]

        def pdf(self, ctx, si, wo, active=True):
            return self.eval_pdf(ctx, si, wo, active)[1]

        def traverse(self, cb):
            self.response.traverse(cb)

        def parameters_changed(self, keys=()):
            self.response.parameters_changed(keys)

        def to_string(self):
            return (f"RoughMultilayerBSDF[\n  distribution = {self.distribution}, alpha = {self.alpha},\n"
                    f"{self.response.describe()}\n]")

    RoughMultilayerBSDF.__name__ = RoughMultilayerBSDF.__qualname__ = "RoughMultilayerBSDF"
    return RoughMultilayerBSDF


def _roughness(cfg) -> tuple[float, str]:
    alpha = cfg.get("alpha", 0.1)
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not (0 < alpha < 10):
        raise PluginError(f"{PLUGIN}: parameter 'alpha' must be a number in (0, 10), got {alpha!r}")
    return float(alpha), choice(PLUGIN, "distribution", cfg.get("distribution", "ggx"), ("ggx", "beckmann"))


def _lobe_prob(mi, R, has_r, has_t):
    """Probability of the reflection lobe: the mean of R over the path's wavelengths."""
    import drjit as dr
    if has_r and has_t:
        return dr.clip(dr.detach(dr.mean(R)), 0.0, 1.0)
    return mi.Float(1.0 if has_r else 0.0)


def _spectrum(mi, bsdf, value):
    """A depolarizing Mueller matrix (value in the top-left entry) in polarized variants."""
    if bsdf.response.polarized:
        z = mi.UnpolarizedSpectrum(0.0)
        return mi.Spectrum(value, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z)
    return value


def _sample(mi, bsdf, ctx, si, sample1, sample2, active):
    """A visible normal, then reflection (probability p = mean R) or refraction through it."""
    import drjit as dr
    has_r, has_t = bsdf.lobes(ctx)
    bs = dr.zeros(mi.BSDFSample3f)
    if not (has_r or has_t):
        return bs, dr.zeros(mi.Spectrum)
    cos_i = mi.Frame3f.cos_theta(si.wi)
    active = mi.Bool(active) & (cos_i != 0)
    distr = bsdf.distr()
    m, bs.pdf = distr.sample(dr.mulsign(si.wi, cos_i), sample2)
    active &= bs.pdf != 0
    cos_im = dr.dot(si.wi, m)
    _, cos_t, eta_it, eta_ti = mi.fresnel(cos_im, mi.Float(bsdf.eta))
    R, T = bsdf.facet_response(si, cos_im, cos_i > 0)
    p_r = _lobe_prob(mi, R, has_r, has_t)
    selected_r = ((sample1 <= p_r) if (has_r and has_t) else mi.Bool(has_r)) & active
    prob = dr.select(selected_r, p_r, 1.0 - p_r)
    bs.pdf *= prob
    bs.eta = dr.select(selected_r, 1.0, eta_it)
    bs.sampled_component = dr.select(selected_r, mi.UInt32(0), mi.UInt32(1))
    bs.sampled_type = dr.select(selected_r, mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                                mi.UInt32(+mi.BSDFFlags.GlossyTransmission))
    bs.wo = dr.select(selected_r, mi.reflect(si.wi, m), mi.refract(si.wi, m, cos_t, eta_ti))
    dot_om = dr.dot(bs.wo, m)
    dwh_dwo = dr.select(selected_r, dr.rcp(4.0 * dot_om),
                        dr.square(bs.eta) * dot_om / dr.square(cos_im + bs.eta * dot_om))
    bs.pdf *= dr.abs(dwh_dwo)
    t_factor = dr.square(eta_ti) if ctx.mode == mi.TransportMode.Radiance else 1.0
    weight = dr.select(selected_r, R, T * t_factor) / dr.select(prob > 0, prob, 1.0) * distr.smith_g1(bs.wo, m)
    ok = active & (bs.pdf > 0)
    bs.pdf = dr.select(ok, bs.pdf, 0.0)
    return bs, _spectrum(mi, bsdf, dr.select(ok, weight, 0.0))


def _geometry(mi, bsdf, si, wo):
    import drjit as dr
    cos_i = mi.Frame3f.cos_theta(si.wi)
    cos_o = mi.Frame3f.cos_theta(wo)
    reflect = cos_i * cos_o > 0
    eta = dr.select(cos_i > 0, bsdf.eta, 1.0 / bsdf.eta)
    m = dr.normalize(si.wi + wo * dr.select(reflect, 1.0, eta))
    m = dr.mulsign(m, mi.Frame3f.cos_theta(m))
    return cos_i, cos_o, reflect, eta, m


def _eval_pdf(mi, bsdf, ctx, si, wo, active):
    """Walter et al.'s microfacet value (stack R, T on the half-vector facet) and its pdf."""
    import drjit as dr
    has_r, has_t = bsdf.lobes(ctx)
    cos_i, cos_o, reflect, eta, m = _geometry(mi, bsdf, si, wo)
    active = mi.Bool(active) & (cos_i != 0)
    refract = negation(reflect)
    active &= (mi.Bool(has_r) & reflect) | (mi.Bool(has_t) & refract)
    dot_im = dr.dot(si.wi, m)
    dot_om = dr.dot(wo, m)
    active &= (dot_im * cos_i > 0) & (dot_om * cos_o > 0)
    distr = bsdf.distr()
    D = distr.eval(m)
    G = distr.G(si.wi, wo, m)
    R, T = bsdf.facet_response(si, dot_im, cos_i > 0)
    scale = dr.square(1.0 / eta) if ctx.mode == mi.TransportMode.Radiance else 1.0
    value_r = R * D * G / (4.0 * dr.abs(cos_i))
    value_t = dr.abs(scale * T * D * G * eta * eta * dot_im * dot_om
                     / (cos_i * dr.square(dot_im + eta * dot_om)))
    value = dr.select(active, dr.select(reflect, value_r, value_t), 0.0)
    p_r = _lobe_prob(mi, R, has_r, has_t)
    prob = distr.pdf(dr.mulsign(si.wi, cos_i), m) * dr.select(reflect, p_r, 1.0 - p_r)
    dwh_dwo = dr.select(reflect, dr.rcp(4.0 * dot_om), eta * eta * dot_om / dr.square(dot_im + eta * dot_om))
    pdf = dr.select(active, prob * dr.abs(dwh_dwo), 0.0)
    return _spectrum(mi, bsdf, value), pdf
