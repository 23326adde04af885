<?xml version="1.0" encoding="utf-8"?>
<!--
  shield.xml: the whole shield of Calidea panaethiopica seen by eye (paper, Fig. 1), each pixel
  covering many dips: an elongated dome (a half ellipsoid 8 x 5 mm, 1.5 mm high; units: mm)
  whose cuticle is the macro-scale material `dimpled_multilayer`, reading the spectral BRDF
  table that the forward engine measured on the paper's lattice (a = 133 um, dips r = 44 um,
  the 12-layer chitin mirror), with three black bands across it as the dark markings across the
  insect's iridescent areas, under a small lamp (a sphere of radius 1.5 mm at 60 mm: 1.4 deg),
  against a black background. scenes/make_shield.py builds the meshes; shield_brdf.nc is a coarse table
  (see its attributes: incidence every 10 deg, 3 azimuths, 5 x 10 deg outgoing bins, 20-nm bins).

  Viewpoints (scene parameters, polar angle from the vertical and azimuth, 0: +x, the long axis):
    top      view_polar_deg=0  view_azimuth_deg=0    light_polar_deg=30 light_azimuth_deg=90
    oblique  view_polar_deg=40 view_azimuth_deg=180  light_polar_deg=40 light_azimuth_deg=0 (default)
    side     view_polar_deg=60 view_azimuth_deg=90   light_polar_deg=30 light_azimuth_deg=200

  What the images predict:
  * where the lamp's mirror image sits on the dome (the local incidence equals the local view
    angle), the flat ground between the dips returns the delta lobe: flat share x R_stack at
    that local angle: the Bragg band, yellow-green near normal incidence (~540-560 nm with the
    95-nm layers), shifting blue at larger local angles;
  * away from that highlight only the tabulated lobe reaches the eye: light reflected inside the
    dips (one bounce at the dip's tilted facets, and the two-bounce paths of Eq. 4) at higher
    local incidence on the dip walls: the bluer light of the dips, dimmer;
  * the bands stay black. tests/test_macro_scenes.py measures the dominant wavelength of pixels
    against the table's own spectra for those pixels' directions.

  Render with the CLI (calidea render scenes/shield.xml, with its options for the EXR, the
  spectral EXR and the PNG, and the parameters above as KEY=VALUE): see README.
-->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="width" value="512"/>
    <default name="height" value="384"/>
    <!-- the camera: polar angle from the vertical, azimuth, distance [mm], horizontal field of view -->
    <default name="view_polar_deg" value="40"/>
    <default name="view_azimuth_deg" value="180"/>
    <default name="camera_distance_mm" value="40"/>
    <default name="fov_deg" value="16"/>
    <!-- the lamp: a sphere of uniform spectral radiance lamp_radiance, radius lamp_radius_mm, at
         lamp_distance_mm from the shield's centre, light_polar_deg off the vertical -->
    <default name="light_polar_deg" value="40"/>
    <default name="light_azimuth_deg" value="0"/>
    <default name="lamp_distance_mm" value="60"/>
    <default name="lamp_radius_mm" value="1.5"/>
    <default name="lamp_radiance" value="400"/>
    <!-- the BRDF table (calidea brdf ... or calidea_mi.multiscale.brdf_table) -->
    <default name="brdf_table" value="shield_brdf.nc"/>
    <default name="max_depth" value="4"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="$fov_deg"/>
        <string name="fov_axis" value="x"/>
        <float name="near_clip" value="1"/>
        <float name="far_clip" value="1000"/>
        <transform name="to_world">
            <lookat origin="0, 0, $camera_distance_mm" target="0, 0, 0" up="-1, 0, 0"/>
            <rotate y="1" angle="$view_polar_deg"/>
            <rotate z="1" angle="$view_azimuth_deg"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <!-- replaced by a specfilm in calidea_mi.render (see microscope.xml) -->
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="rgb"/>
            <string name="component_format" value="float32"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <bsdf type="dimpled_multilayer" id="cuticle">
        <string name="filename" value="$brdf_table"/>
    </bsdf>

    <!-- the dark markings: melanized cuticle, an absorbing chitin surface (n = 1.56, k = 0.3)
         without layers, slightly rough: a 5 % glossy reflection near the lamp's mirror image, the rest absorbed -->
    <bsdf type="rough_multilayer" id="black">
        <float name="int_ior" value="1.56"/>
        <float name="int_k" value="0.3"/>
        <float name="alpha" value="0.08"/>
    </bsdf>

    <shape type="ply" id="dome">
        <string name="filename" value="shield_dome.ply"/>
        <boolean name="face_normals" value="false"/>
        <ref id="cuticle"/>
    </shape>
    <shape type="ply" id="bands">
        <string name="filename" value="shield_bands.ply"/>
        <boolean name="face_normals" value="false"/>
        <ref id="black"/>
    </shape>
    <shape type="sphere" id="lamp">
        <float name="radius" value="$lamp_radius_mm"/>
        <transform name="to_world">
            <translate z="$lamp_distance_mm"/>
            <rotate y="1" angle="$light_polar_deg"/>
            <rotate z="1" angle="$light_azimuth_deg"/>
        </transform>
        <emitter type="area">
            <spectrum name="radiance" type="uniform">
                <float name="value" value="$lamp_radiance"/>
            </spectrum>
        </emitter>
    </shape>
</scene>
