<?xml version="1.0" encoding="utf-8"?>
<!--
  probe.xml: a microspectrophotometer's point probe on the dimpled shield. One ray (Mitsuba's
  `radiancemeter`, no footprint) looks at the point (x_um, y_um, z_um) from incidence_deg off the
  cuticle normal (+z), towards azimuth azimuth_deg (0: the probe on the +x side). The scene is lit
  by a `constant` environment of uniform spectral radiance 1 (a float or RGB radiance would become
  D65 in a spectral variant), so the radiance the probe records is the reflection factor of that
  one specular path. In llvm_ad_spectral_polarized (as calidea_mi's probe() by default) s and p
  stay apart along it, as they do for unpolarized light: k reflections in one plane give
  (R_s^k + R_p^k) / 2. In llvm_ad_spectral it is the product of the unpolarized R at each
  reflection, the paper's polarization-free model (Eq. 4 for two): ~17 % low on the ring.

  Points on the shipped mesh (dip of radius R = 44 um centred at the origin, lattice 133 um):
    dip bottom        x_um=0      y_um=0   z_um=-44      (one reflection at the local incidence)
    the R/sqrt(2) ring x_um=31.113 y_um=0  z_um=-31.113  (incidence 0: two reflections at 45 deg)
    flat ground       x_um=60     y_um=60  z_um=0        (R_flat(lambda, incidence_deg))
  z_um must be the surface height at (x_um, y_um) for the ray to be aimed at that surface point
  (XML has no arithmetic; calidea_mi.spectrometer.probe.probe() computes it for you).

  Why not the spectrometer's `distant` sensor: the paper's spectrometer lights a 200-um spot with
  a collimated beam; by reciprocity that is a sensor whose rays all travel along the reversed
  beam, spread over the spot (a `distant` sensor: an average over the lattice). The probe sees one
  point along one direction: one ray, a `radiancemeter`.

  Output: a 1 x 1 specfilm of 40 box bands, 380-780 nm, 10 nm wide (band_0000 = 380-390 nm),
  float32; each channel is the integral of the radiance over its band: divide by 10 nm for the
  band mean. Noise comes only from the wavelength samples within a band (~1 / sqrt(spp / 40)).

  Units: micrometres, nm, degrees. Load with `import calidea_mi; mi.load_file("scenes/probe.xml",
  x_um=60, y_um=60, z_um=0, incidence_deg=15)` in a spectral variant. Aim within the central cell
  at a point the ray reaches (probe() checks both: it brings the ray onto the patch and refuses a
  hidden point; here a ray past the patch's edge measures the sky or a wall's back).
-->
<scene version="3.0.0">
    <default name="spp" value="65536"/>
    <!-- the aimed point [um] (default: the dip bottom) -->
    <default name="x_um" value="0"/>
    <default name="y_um" value="0"/>
    <default name="z_um" value="-44"/>
    <!-- where the probe looks from [deg]: polar angle from +z, azimuth from +x -->
    <default name="incidence_deg" value="0"/>
    <default name="azimuth_deg" value="0"/>
    <!-- thickness of every layer of the paper's 12-layer mirror [nm] (Sec. V: 90) -->
    <default name="layer_thickness_nm" value="90"/>
    <default name="max_depth" value="16"/>
    <default name="mesh" value="dimples_5x5.ply"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
        <!-- a specular path is deterministic: Russian roulette would only add noise -->
        <integer name="rr_depth" value="1000"/>
    </integrator>

    <!-- local +z turned to -z, lifted 1000 um above the point, tilted by the incidence about +y,
         turned by the azimuth about +z, moved onto the point -->
    <sensor type="radiancemeter">
        <transform name="to_world">
            <rotate x="1" angle="180"/>
            <translate z="1000"/>
            <rotate y="1" angle="$incidence_deg"/>
            <rotate z="1" angle="$azimuth_deg"/>
            <translate x="$x_um" y="$y_um" z="$z_um"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="specfilm">
            <integer name="width" value="1"/>
            <integer name="height" value="1"/>
            <string name="component_format" value="float32"/>
            <rfilter type="box"/>
            <spectrum name="band_0000" value="380:1, 390:1"/>
            <spectrum name="band_0001" value="390:1, 400:1"/>
            <spectrum name="band_0002" value="400:1, 410:1"/>
            <spectrum name="band_0003" value="410:1, 420:1"/>
            <spectrum name="band_0004" value="420:1, 430:1"/>
            <spectrum name="band_0005" value="430:1, 440:1"/>
            <spectrum name="band_0006" value="440:1, 450:1"/>
            <spectrum name="band_0007" value="450:1, 460:1"/>
            <spectrum name="band_0008" value="460:1, 470:1"/>
            <spectrum name="band_0009" value="470:1, 480:1"/>
            <spectrum name="band_0010" value="480:1, 490:1"/>
            <spectrum name="band_0011" value="490:1, 500:1"/>
            <spectrum name="band_0012" value="500:1, 510:1"/>
            <spectrum name="band_0013" value="510:1, 520:1"/>
            <spectrum name="band_0014" value="520:1, 530:1"/>
            <spectrum name="band_0015" value="530:1, 540:1"/>
            <spectrum name="band_0016" value="540:1, 550:1"/>
            <spectrum name="band_0017" value="550:1, 560:1"/>
            <spectrum name="band_0018" value="560:1, 570:1"/>
            <spectrum name="band_0019" value="570:1, 580:1"/>
            <spectrum name="band_0020" value="580:1, 590:1"/>
            <spectrum name="band_0021" value="590:1, 600:1"/>
            <spectrum name="band_0022" value="600:1, 610:1"/>
            <spectrum name="band_0023" value="610:1, 620:1"/>
            <spectrum name="band_0024" value="620:1, 630:1"/>
            <spectrum name="band_0025" value="630:1, 640:1"/>
            <spectrum name="band_0026" value="640:1, 650:1"/>
            <spectrum name="band_0027" value="650:1, 660:1"/>
            <spectrum name="band_0028" value="660:1, 670:1"/>
            <spectrum name="band_0029" value="670:1, 680:1"/>
            <spectrum name="band_0030" value="680:1, 690:1"/>
            <spectrum name="band_0031" value="690:1, 700:1"/>
            <spectrum name="band_0032" value="700:1, 710:1"/>
            <spectrum name="band_0033" value="710:1, 720:1"/>
            <spectrum name="band_0034" value="720:1, 730:1"/>
            <spectrum name="band_0035" value="730:1, 740:1"/>
            <spectrum name="band_0036" value="740:1, 750:1"/>
            <spectrum name="band_0037" value="750:1, 760:1"/>
            <spectrum name="band_0038" value="760:1, 770:1"/>
            <spectrum name="band_0039" value="770:1, 780:1"/>
        </film>
    </sensor>

    <!-- the paper's 12-layer chitin mirror (n = 1.56 / 1.40, air outside, substrate 1.56);
         transmission off: light refracted into the cuticle is absorbed there -->
    <shape type="ply" id="dimples">
        <string name="filename" value="$mesh"/>
        <bsdf type="multilayer">
            <float name="layer_0_index" value="1.56"/>
            <float name="layer_0_thickness_nm" value="$layer_thickness_nm"/>
            <float name="layer_1_index" value="1.40"/>
            <float name="layer_1_thickness_nm" value="$layer_thickness_nm"/>
            <integer name="repeat" value="6"/>
            <float name="ext_ior" value="1.0"/>
            <float name="int_ior" value="1.56"/>
            <boolean name="transmission" value="false"/>
            <string name="method" value="exact"/>
        </bsdf>
    </shape>

    <!-- the sky: uniform spectral radiance 1 in every direction -->
    <emitter type="constant">
        <spectrum name="radiance" type="uniform">
            <float name="value" value="1"/>
        </spectrum>
    </emitter>
</scene>
