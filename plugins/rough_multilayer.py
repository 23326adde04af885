"""``rough_multilayer``: a multilayer on a rough surface (microfacet model, Walter et al. 2007).

The microfacet normals follow a GGX (or Beckmann) distribution of roughness ``alpha``; each facet
carries the planar stack, so Fresnel's reflectance of ``roughdielectric`` is replaced by the
stack's R(lambda, wi . m) and its transmission factor (1 - F) by the stack's T. Sampling uses
the distribution of visible normals; one lobe is chosen per path with probability
p = mean over the path's wavelengths of R, and ``pdf`` uses the same p, so ``sample``, ``eval``
and ``pdf`` are consistent. Like Mitsuba's ``roughdielectric`` it is depolarizing in polarized
variants (single scattering on facets averages the polarization state).

XML parameters: those of ``multilayer`` (see :mod:`calidea_mi.plugins.multilayer`), plus

=================  =======  ===========================================================
``alpha``          float    roughness (GGX alpha = RMS slope / sqrt 2), > 0 (default 0.1)
``distribution``   string   ``ggx`` (default) or ``beckmann``
=================  =======  ===========================================================

Example::

    <bsdf type="rough_multilayer">
        <float name="alpha" value="0.05"/>
        <string name="stack" value="paper_stack.json"/>
    </bsdf>
"""
from __future__ import annotations

from ._common import LayerResponse, PluginError, parse_stack

PLUGIN = "rough_multilayer"
EXTRA = {"alpha": "roughness", "distribution": "ggx or beckmann"}


def make(mi):
    """The ``rough_multilayer`` BSDF class for variant module ``mi``."""
    import drjit as dr

    class RoughMultilayerBSDF(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            cfg = parse_stack(PLUGIN, props, EXTRA)
            alpha = cfg.get("alpha", 0.1)
            if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not (0 < alpha < 10):
                raise PluginError(f"{PLUGIN}: parameter 'alpha' must be a number in (0, 10), got {alpha!r}")
            dist = cfg.get("distribution", "ggx")
            types = {"ggx": mi.MicrofacetType.GGX, "beckmann": mi.MicrofacetType.Beckmann}
            if dist not in types:
                raise PluginError(f"{PLUGIN}: parameter 'distribution' must be 'ggx' or 'beckmann', got {dist!r}")
            self.alpha = float(alpha)
            self.distribution = dist
            self.m_type = types[dist]
            self.response = LayerResponse(mi, PLUGIN, cfg)
            s = self.response.stack
            self.eta = s.substrate.n / s.incident.n
            reflection = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
            components = [reflection]
            flags = reflection
            if cfg["transmission"]:
                trans = (mi.BSDFFlags.GlossyTransmission | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
                         | mi.BSDFFlags.NonSymmetric)
                components.append(trans)
                flags = flags | trans
            self.m_components = components
            self.m_flags = flags

        def _distr(self):
            return mi.MicrofacetDistribution(self.m_type, self.alpha, self.alpha, True)

        def _facet_response(self, si, cos_im, front):
            """R, T (UnpolarizedSpectrum) of the stack at |wi . m| on the side of the hit."""
            chans = self.response.evaluate(si.wavelengths, dr.abs(cos_im), front)
            if self.response.polarized:
                return 0.5 * (chans[0] + chans[1]), 0.5 * (chans[4] + chans[5])
            return chans[0], chans[1]

        def _lobe_prob(self, R, has_r, has_t):
            if has_r and has_t:
                return dr.clip(dr.detach(dr.mean(R)), 0.0, 1.0)
            return mi.Float(1.0 if has_r else 0.0)

        def sample(self, ctx, si, sample1, sample2, active=True):
            has_r = ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 0)
            has_t = self.response.transmission and ctx.is_enabled(mi.BSDFFlags.GlossyTransmission, 1)
            bs = dr.zeros(mi.BSDFSample3f)
            if not (has_r or has_t):
                return bs, dr.zeros(mi.Spectrum)
            cos_i = mi.Frame3f.cos_theta(si.wi)
            active = mi.Bool(active) & (cos_i != 0)
            front = cos_i > 0
            distr = self._distr()
            m, bs.pdf = distr.sample(dr.mulsign(si.wi, cos_i), sample2)
            active &= bs.pdf != 0
            cos_im = dr.dot(si.wi, m)
            _, cos_t, eta_it, eta_ti = mi.fresnel(cos_im, mi.Float(self.eta))
            R, T = self._facet_response(si, cos_im, front)
            p_r = self._lobe_prob(R, has_r, has_t)
            if has_r and has_t:
                selected_r = (sample1 <= p_r) & active
            else:
                selected_r = mi.Bool(has_r) & active
            selected_t = ~selected_r & active
            bs.pdf *= dr.select(selected_r, p_r, 1.0 - p_r)
            bs.eta = dr.select(selected_r, 1.0, eta_it)
            bs.sampled_component = dr.select(selected_r, mi.UInt32(0), mi.UInt32(1))
            bs.sampled_type = dr.select(selected_r, mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                                        mi.UInt32(+mi.BSDFFlags.GlossyTransmission))
            wo_r = mi.reflect(si.wi, m)
            wo_t = mi.refract(si.wi, m, cos_t, eta_ti)
            bs.wo = dr.select(selected_r, wo_r, wo_t)
            dot_om = dr.dot(bs.wo, m)
            dwh_dwo = dr.select(selected_r, dr.rcp(4.0 * dot_om),
                                dr.square(bs.eta) * dot_om / dr.square(cos_im + bs.eta * dot_om))
            bs.pdf *= dr.abs(dwh_dwo)
            radiance = ctx.mode == mi.TransportMode.Radiance
            t_factor = dr.square(eta_ti) if radiance else 1.0
            prob = dr.select(selected_r, p_r, 1.0 - p_r)
            prob = dr.select(prob > 0, prob, 1.0)
            weight = dr.select(selected_r, R, T * t_factor) / prob * distr.smith_g1(bs.wo, m)
            ok = active & (bs.pdf > 0)
            bs.pdf = dr.select(ok, bs.pdf, 0.0)
            return bs, self._spectrum(dr.select(ok, weight, 0.0))

        def _spectrum(self, value):
            """A depolarizing Mueller matrix (value in the top-left entry) in polarized variants."""
            if self.response.polarized:
                z = mi.UnpolarizedSpectrum(0.0)
                return mi.Spectrum(value, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z)
            return value

        def _geometry(self, si, wo):
            cos_i = mi.Frame3f.cos_theta(si.wi)
            cos_o = mi.Frame3f.cos_theta(wo)
            reflect = cos_i * cos_o > 0
            eta = dr.select(cos_i > 0, self.eta, 1.0 / self.eta)
            m = dr.normalize(si.wi + wo * dr.select(reflect, 1.0, eta))
            m = dr.mulsign(m, mi.Frame3f.cos_theta(m))
            return cos_i, cos_o, reflect, eta, m

        def eval_pdf(self, ctx, si, wo, active=True):
            has_r = ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 0)
            has_t = self.response.transmission and ctx.is_enabled(mi.BSDFFlags.GlossyTransmission, 1)
            cos_i, cos_o, reflect, eta, m = self._geometry(si, wo)
            active = mi.Bool(active) & (cos_i != 0)
            active &= (mi.Bool(has_r) & reflect) | (mi.Bool(has_t) & ~reflect)
            dot_im = dr.dot(si.wi, m)
            dot_om = dr.dot(wo, m)
            active &= (dot_im * cos_i > 0) & (dot_om * cos_o > 0)
            distr = self._distr()
            D = distr.eval(m)
            G = distr.G(si.wi, wo, m)
            R, T = self._facet_response(si, dot_im, cos_i > 0)
            radiance = ctx.mode == mi.TransportMode.Radiance
            scale = dr.square(1.0 / eta) if radiance else 1.0
            value_r = R * D * G / (4.0 * dr.abs(cos_i))
            value_t = dr.abs(scale * T * D * G * eta * eta * dot_im * dot_om
                             / (cos_i * dr.square(dot_im + eta * dot_om)))
            value = dr.select(active, dr.select(reflect, value_r, value_t), 0.0)
            p_r = self._lobe_prob(R, has_r, has_t)
            prob = distr.pdf(dr.mulsign(si.wi, cos_i), m) * dr.select(reflect, p_r, 1.0 - p_r)
            dwh_dwo = dr.select(reflect, dr.rcp(4.0 * dot_om),
                                eta * eta * dot_om / dr.square(dot_im + eta * dot_om))
            pdf = dr.select(active, prob * dr.abs(dwh_dwo), 0.0)
            return self._spectrum(value), pdf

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
