<?xml version="1.0" encoding="utf-8"?>
<!--
  flat_multilayer.xml: the specular reflection factor of a flat sample of the paper's 12-layer
  mirror, measured in reciprocal form (as calidea_mi.spectrometer.reciprocal builds it as a dict:
  calidea_mi.flat_spectrum(Stack.paper(), incidence_deg) gives the same numbers).

  A delta BSDF never connects to a collimated emitter in Mitsuba's path tracer, so the
  spectrometer runs backwards: a `distant` sensor sends rays along the source's beam (incidence
  incidence_deg from the normal, the source on the +x side), all through the point target at
  the origin; they reflect off the sample into an `area` disk emitter of uniform spectral
  radiance 1 that stands where the detector is (specular direction, 10 cm away, radius 2.5 cm:
  the paper's 5 cm aperture). The recorded radiance is then the fraction of the beam that
  reaches the detector: the reflection factor R(lambda, incidence_deg).

  Output: a 1 x 1 specfilm of 80 box bands, 380-780 nm, 5 nm wide (band_0000 = 380-385 nm, ...),
  float32. Each channel is the integral of the radiance over its band: divide by 5 nm for the
  band mean (calidea_mi.render does this, see render_scene).

  Units: micrometres, nm, degrees.
-->
<scene version="3.0.0">
    <!-- samples (one pixel: cheap; noise comes from the wavelength samples per band only) -->
    <default name="spp" value="65536"/>
    <!-- incidence of the source beam [deg] from the sample normal, source on +x -->
    <default name="incidence_deg" value="15"/>
    <!-- the detector (emitter) distance and radius [um] -->
    <default name="detector_distance_um" value="100000"/>
    <default name="detector_radius_um" value="25000"/>
    <!-- half the side of the square sample [um] -->
    <default name="half_size_um" value="1000"/>
    <default name="max_depth" value="3"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
        <integer name="rr_depth" value="1000"/>
    </integrator>

    <!-- rays along the beam direction -(sin t, 0, cos t): the local +z axis turned to -z,
         then tilted by the incidence about +y -->
    <sensor type="distant">
        <transform name="to_world">
            <rotate x="1" angle="180"/>
            <rotate y="1" angle="$incidence_deg"/>
        </transform>
        <point name="target" x="0" y="0" z="0"/>
        <sampler type="ldsampler">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="specfilm">
            <integer name="width" value="1"/>
            <integer name="height" value="1"/>
            <string name="component_format" value="float32"/>
            <rfilter type="box"/>
            <spectrum name="band_0000" value="380:1, 385:1"/>
            <spectrum name="band_0001" value="385:1, 390:1"/>
            <spectrum name="band_0002" value="390:1, 395:1"/>
            <spectrum name="band_0003" value="395:1, 400:1"/>
            <spectrum name="band_0004" value="400:1, 405:1"/>
            <spectrum name="band_0005" value="405:1, 410:1"/>
            <spectrum name="band_0006" value="410:1, 415:1"/>
            <spectrum name="band_0007" value="415:1, 420:1"/>
            <spectrum name="band_0008" value="420:1, 425:1"/>
            <spectrum name="band_0009" value="425:1, 430:1"/>
            <spectrum name="band_0010" value="430:1, 435:1"/>
            <spectrum name="band_0011" value="435:1, 440:1"/>
            <spectrum name="band_0012" value="440:1, 445:1"/>
            <spectrum name="band_0013" value="445:1, 450:1"/>
            <spectrum name="band_0014" value="450:1, 455:1"/>
            <spectrum name="band_0015" value="455:1, 460:1"/>
            <spectrum name="band_0016" value="460:1, 465:1"/>
            <spectrum name="band_0017" value="465:1, 470:1"/>
            <spectrum name="band_0018" value="470:1, 475:1"/>
            <spectrum name="band_0019" value="475:1, 480:1"/>
            <spectrum name="band_0020" value="480:1, 485:1"/>
            <spectrum name="band_0021" value="485:1, 490:1"/>
            <spectrum name="band_0022" value="490:1, 495:1"/>
            <spectrum name="band_0023" value="495:1, 500:1"/>
            <spectrum name="band_0024" value="500:1, 505:1"/>
            <spectrum name="band_0025" value="505:1, 510:1"/>
            <spectrum name="band_0026" value="510:1, 515:1"/>
            <spectrum name="band_0027" value="515:1, 520:1"/>
            <spectrum name="band_0028" value="520:1, 525:1"/>
            <spectrum name="band_0029" value="525:1, 530:1"/>
            <spectrum name="band_0030" value="530:1, 535:1"/>
            <spectrum name="band_0031" value="535:1, 540:1"/>
            <spectrum name="band_0032" value="540:1, 545:1"/>
            <spectrum name="band_0033" value="545:1, 550:1"/>
            <spectrum name="band_0034" value="550:1, 555:1"/>
            <spectrum name="band_0035" value="555:1, 560:1"/>
            <spectrum name="band_0036" value="560:1, 565:1"/>
            <spectrum name="band_0037" value="565:1, 570:1"/>
            <spectrum name="band_0038" value="570:1, 575:1"/>
            <spectrum name="band_0039" value="575:1, 580:1"/>
            <spectrum name="band_0040" value="580:1, 585:1"/>
            <spectrum name="band_0041" value="585:1, 590:1"/>
            <spectrum name="band_0042" value="590:1, 595:1"/>
            <spectrum name="band_0043" value="595:1, 600:1"/>
            <spectrum name="band_0044" value="600:1, 605:1"/>
            <spectrum name="band_0045" value="605:1, 610:1"/>
            <spectrum name="band_0046" value="610:1, 615:1"/>
            <spectrum name="band_0047" value="615:1, 620:1"/>
            <spectrum name="band_0048" value="620:1, 625:1"/>
            <spectrum name="band_0049" value="625:1, 630:1"/>
            <spectrum name="band_0050" value="630:1, 635:1"/>
            <spectrum name="band_0051" value="635:1, 640:1"/>
            <spectrum name="band_0052" value="640:1, 645:1"/>
            <spectrum name="band_0053" value="645:1, 650:1"/>
            <spectrum name="band_0054" value="650:1, 655:1"/>
            <spectrum name="band_0055" value="655:1, 660:1"/>
            <spectrum name="band_0056" value="660:1, 665:1"/>
            <spectrum name="band_0057" value="665:1, 670:1"/>
            <spectrum name="band_0058" value="670:1, 675:1"/>
            <spectrum name="band_0059" value="675:1, 680:1"/>
            <spectrum name="band_0060" value="680:1, 685:1"/>
            <spectrum name="band_0061" value="685:1, 690:1"/>
            <spectrum name="band_0062" value="690:1, 695:1"/>
            <spectrum name="band_0063" value="695:1, 700:1"/>
            <spectrum name="band_0064" value="700:1, 705:1"/>
            <spectrum name="band_0065" value="705:1, 710:1"/>
            <spectrum name="band_0066" value="710:1, 715:1"/>
            <spectrum name="band_0067" value="715:1, 720:1"/>
            <spectrum name="band_0068" value="720:1, 725:1"/>
            <spectrum name="band_0069" value="725:1, 730:1"/>
            <spectrum name="band_0070" value="730:1, 735:1"/>
            <spectrum name="band_0071" value="735:1, 740:1"/>
            <spectrum name="band_0072" value="740:1, 745:1"/>
            <spectrum name="band_0073" value="745:1, 750:1"/>
            <spectrum name="band_0074" value="750:1, 755:1"/>
            <spectrum name="band_0075" value="755:1, 760:1"/>
            <spectrum name="band_0076" value="760:1, 765:1"/>
            <spectrum name="band_0077" value="765:1, 770:1"/>
            <spectrum name="band_0078" value="770:1, 775:1"/>
            <spectrum name="band_0079" value="775:1, 780:1"/>
        </film>
    </sensor>

    <!-- the flat sample: transmission off (light refracted into the semi-infinite substrate
         never reaches the detector: work and noise the measurement does not need) -->
    <shape type="rectangle" id="sample">
        <transform name="to_world">
            <scale value="$half_size_um"/>
        </transform>
        <bsdf type="multilayer">
            <float name="layer_0_index" value="1.56"/>
            <float name="layer_0_thickness_nm" value="90"/>
            <float name="layer_1_index" value="1.40"/>
            <float name="layer_1_thickness_nm" value="90"/>
            <integer name="repeat" value="6"/>
            <float name="ext_ior" value="1.0"/>
            <float name="int_ior" value="1.56"/>
            <boolean name="transmission" value="false"/>
        </bsdf>
    </shape>

    <!-- the detector as an emitter: a disk facing the origin from the specular direction
         (-sin t, 0, cos t); rotating about -y by t is rotating about +y by -t. Below ~7 deg the
         beam passes through it on its way to the sample: a null BSDF lets the sensor's rays
         cross (one more path vertex, within max_depth 3 on a flat sample; one-sided, it emits
         nothing to them from behind); an opaque disk had made the image black there -->
    <shape type="disk" id="detector">
        <bsdf type="null"/>
        <transform name="to_world">
            <scale value="$detector_radius_um"/>
            <rotate x="1" angle="180"/>
            <translate z="$detector_distance_um"/>
            <rotate y="-1" angle="$incidence_deg"/>
        </transform>
        <emitter type="area">
            <spectrum name="radiance" type="uniform">
                <float name="value" value="1"/>
            </spectrum>
        </emitter>
    </shape>
</scene>
